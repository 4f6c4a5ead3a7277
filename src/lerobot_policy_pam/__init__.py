"""Entry module that LeRobot's ``register_third_party_plugins()`` imports.

LeRobot discovers plugins by distribution name (``lerobot_policy_*``) and imports the
module of the same name; this registers the ``"pam"`` policy config and PAM's processor step.
"""

import lerobot_pam.aloha  # noqa: F401  (headless MUJOCO_GL when unset, before any env imports mujoco)
from lerobot_pam.configuration_pam import PamConfig  # noqa: F401  (registers "pam")
from lerobot_pam.processor_pam import PamSketchTargetStep  # noqa: F401  (registers "pam_sketch_targets")
