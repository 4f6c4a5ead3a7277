"""lerobot-pam: Proprioceptive Action Models as a LeRobot policy plugin.

Kept import-light: the "pam" config and the PAM processor step register when
`lerobot_pam.configuration_pam` / `lerobot_pam.processor_pam` are imported, which the
entry module `lerobot_policy_pam` (imported by LeRobot's plugin discovery) does.
"""

__version__ = "0.1.0"

from lerobot_pam.logs import quiet_pyav_fallback

quiet_pyav_fallback()  # LeRobot's torchcodec -> PyAV fallback: one line, not a traceback
