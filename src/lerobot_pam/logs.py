"""One quiet log line, not a traceback, when LeRobot falls back from torchcodec to PyAV.

Without FFmpeg's shared libraries torchcodec cannot load, and LeRobot's
`get_safe_default_video_backend` logs torchcodec's whole loading traceback (one per FFmpeg
version, each time a config or dataset picks a decoder) before using PyAV. The filter below
turns the first such record into one line naming the missing library and the fix, and drops
the repeats. Installed on import of `lerobot_pam` (LeRobot's plugin discovery imports it).
"""

from __future__ import annotations

import logging
import re

FALLBACK_LOGGER = "lerobot.utils.import_utils"  # where get_safe_default_video_backend logs
_MISSING_LIBRARY = re.compile(r"(lib[\w.+-]+\.so[.\d]*): cannot open shared object file")


class PyAVFallbackFilter(logging.Filter):
    """Rewrites LeRobot's "torchcodec cannot be loaded, falling back to pyav" warning to one line."""

    def __init__(self):
        super().__init__()
        self.reported = False

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if "is installed but cannot be loaded" not in message:
            return True
        if self.reported:
            return False
        self.reported = True
        missing = _MISSING_LIBRARY.search(message)
        reason = f" ({missing.group(1)} and the like not found)" if missing else ""
        record.msg = (
            f"torchcodec cannot load FFmpeg's libraries{reason}; LeRobot decodes videos with PyAV instead. "
            "For torchcodec, install FFmpeg 4-8 (Debian/Ubuntu: apt-get install ffmpeg)."
        )
        record.args = ()
        return True


def quiet_pyav_fallback() -> None:
    """Install the filter once on LeRobot's import_utils logger."""
    logger = logging.getLogger(FALLBACK_LOGGER)
    if not any(isinstance(existing, PyAVFallbackFilter) for existing in logger.filters):
        logger.addFilter(PyAVFallbackFilter())
