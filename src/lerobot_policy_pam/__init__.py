"""Entry module that LeRobot's ``register_third_party_plugins()`` imports.

LeRobot discovers plugins by distribution name (``lerobot_policy_*``) and imports the
module of the same name; this registers the ``"pam"`` policy config and PAM's processor step,
warns when the installed LeRobot is not the one PAM's seams were written against (they refuse
when read), and does nothing else: no environment variable is set and no ALOHA/MuJoCo module is
imported (MuJoCo's GL backend is chosen where an ALOHA env or renderer is made, ``lerobot_pam.aloha``).
"""

from lerobot_pam.configuration_pam import PamConfig  # noqa: F401  (registers "pam")
from lerobot_pam.processor_pam import PamSketchTargetStep  # noqa: F401  (registers "pam_sketch_targets")
from lerobot_pam.seams import warn_if_unsupported_lerobot

warn_if_unsupported_lerobot()
