"""Run a command with every training run of this machine paused (SIGSTOP), and the pause kept out of the
runs' wall times (harness/pause.py). Its exit status is the command's. Terminated itself (SIGTERM, SIGHUP,
Ctrl-C), it stops the command and still continues the runs and records the pause, so no run is left stopped.

    python benchmarks/pause_training.py -- .venv/bin/python -m pytest tests/test_pusht_image.py
    python benchmarks/pause_training.py --under bench_runs/horizon -- COMMAND   # only the runs in that folder
"""

from __future__ import annotations

import shlex
import signal
import subprocess
import sys
from pathlib import Path

from harness.pause import paused
from harness.runs import say


def _exit_on_signal(signum, frame) -> None:
    raise SystemExit(128 + signum)  # unwinds through `paused`: the runs continue, the pause is recorded


def main() -> int:
    for signum in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, _exit_on_signal)
    args, under = sys.argv[1:], None
    if args[:1] == ["--under"] and len(args) > 1:
        under, args = Path(args[1]).resolve(), args[2:]
    if args[:1] == ["--"]:
        args = args[1:]
    if not args or args[0] in ("-h", "--help"):
        raise SystemExit(
            __doc__
            if args
            else "usage: python benchmarks/pause_training.py [--under DIR] -- COMMAND [ARGS...]"
        )
    with paused(shlex.join(args), under=under) as runs:
        say(f"paused {len(runs)} training run(s): {', '.join(r.name for r in runs) or 'none running'}")
        code = subprocess.call(args)
    say(f"continued {len(runs)} training run(s)")
    return code


if __name__ == "__main__":
    sys.exit(main())
