"""Run a command with every training run of this machine paused (SIGSTOP), and the pause kept out of the
runs' wall times (harness/pause.py). Its exit status is the command's.

    python benchmarks/pause_training.py -- .venv/bin/python -m pytest tests/test_pusht_image.py
"""

from __future__ import annotations

import shlex
import subprocess
import sys

from harness.pause import paused
from harness.runs import say


def main() -> int:
    args = sys.argv[1:]
    if args[:1] == ["--"]:
        args = args[1:]
    if not args or args[0] in ("-h", "--help"):
        raise SystemExit(
            __doc__ if args else "usage: python benchmarks/pause_training.py -- COMMAND [ARGS...]"
        )
    with paused(shlex.join(args)) as runs:
        say(f"paused {len(runs)} training run(s): {', '.join(r.name for r in runs) or 'none running'}")
        code = subprocess.call(args)
    say(f"continued {len(runs)} training run(s)")
    return code


if __name__ == "__main__":
    sys.exit(main())
