"""Pausing the training runs of this machine while something else is timed, without counting the pause.

The developers' practice on a shared 2-core machine: pause a long benchmark (SIGSTOP) while anything
else runs, then let it go on (SIGCONT). A run's wall times count from its segment's start to each
checkpoint on disk (`runs.train_wall_times`), so a pause would count as training time. `paused()`
records each pause in `<run>.pauses.json` beside the run's output dir, and `train_wall_times` takes
the recorded pauses out again.

    python benchmarks/pause_training.py -- .venv/bin/python -m pytest tests/test_x.py
"""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

import psutil

from .results import read_json, write_json

TRAINERS = ("lerobot-pam-train", "lerobot-train", "lerobot_pam.train", "lerobot_train")


def pauses_path(run_dir: Path) -> Path:
    """The pauses of a run: `<run>.pauses.json` beside its output dir (written only by `paused`)."""
    return run_dir.parent / f"{run_dir.name}.pauses.json"


def read_pauses(run_dir: Path) -> list[dict]:
    """The run's recorded pauses, [{"start": t0, "end": t1, "why": ...}, ...] (none: [])."""
    return read_json(pauses_path(run_dir), [])


def paused_seconds(pauses: list[dict], start: float, end: float) -> float:
    """The seconds of `pauses` that fall between `start` and `end`."""
    return sum(max(0.0, min(p["end"], end) - max(p["start"], start)) for p in pauses)


def trainer_run_dir(cmdline: list[str]) -> Path | None:
    """The output dir of a training command line (a LeRobot trainer with --output_dir=...; a resumed one,
    `--resume=true --config_path=<run>/checkpoints/<step>/pretrained_model/train_config.json`, names only
    its checkpoint's config), else None."""
    if not any(Path(arg).name in TRAINERS or arg in TRAINERS for arg in cmdline):
        return None
    dirs = [arg.split("=", 1)[1] for arg in cmdline if arg.startswith("--output_dir=")]
    if dirs:
        return Path(dirs[-1])
    configs = [Path(arg.split("=", 1)[1]) for arg in cmdline if arg.startswith("--config_path=")]
    if "--resume=true" in cmdline and configs and len(configs[-1].parents) > 3:
        checkpoints = configs[-1].parents[2]  # <run>/checkpoints/<step>/pretrained_model/train_config.json
        return checkpoints.parent if checkpoints.name == "checkpoints" else None
    return None


def running_trainers() -> list[tuple[psutil.Process, Path]]:
    """Each training process of this machine with its run's output dir; never this process or one of its
    parents (``pause_training.py -- lerobot-pam-train ...`` names a trainer in its own command line)."""
    own_line = {psutil.Process().pid, *(parent.pid for parent in psutil.Process().parents())}
    found = []
    for process in psutil.process_iter(["cmdline", "cwd"]):
        if process.pid in own_line:
            continue
        run_dir = trainer_run_dir(process.info["cmdline"] or [])
        if run_dir is not None:
            found.append((process, run_dir if run_dir.is_absolute() else Path(process.info["cwd"]) / run_dir))
    return found


def _signal_tree(process: psutil.Process, sig: int) -> None:
    for member in [process, *process.children(recursive=True)]:
        with suppress(psutil.NoSuchProcess):
            member.send_signal(sig)


def _stopped(process: psutil.Process) -> bool:
    with suppress(psutil.NoSuchProcess):
        return process.status() == psutil.STATUS_STOPPED
    return False


def _wait_until_stopped(process: psutil.Process, timeout: float = 2.0) -> None:
    """A SIGSTOP takes effect asynchronously: wait (briefly) until the kernel reports the process stopped."""
    deadline = time.time() + timeout
    with suppress(psutil.NoSuchProcess):
        while process.status() != psutil.STATUS_STOPPED and time.time() < deadline:
            time.sleep(0.01)


@contextmanager
def paused(why: str, under: Path | None = None) -> Iterator[list[Path]]:
    """Stop every training run of this machine (or those with their output dir `under` a folder), their
    workers with them, for the duration, then continue them; each pause is appended to its run's pauses
    file. A run already stopped (paused by another `paused`, whose SIGCONT is its to send, and whose record
    covers the time) is left alone. Yields the run dirs paused."""
    trainers = [
        (p, d)
        for p, d in running_trainers()
        if (under is None or d.is_relative_to(under)) and not _stopped(p)
    ]
    stopped: list[tuple[psutil.Process, Path]] = []  # those sent SIGSTOP: continued whatever happens next
    start = time.time()
    try:
        for process, run_dir in trainers:
            stopped.append((process, run_dir))  # first: a SIGCONT to a run not stopped yet is harmless
            _signal_tree(process, signal.SIGSTOP)
            _wait_until_stopped(process)  # an exit raised while waiting (a signal) still continues it
        yield [run_dir for _, run_dir in trainers]
    finally:
        end = time.time()
        for process, run_dir in stopped:
            _signal_tree(process, signal.SIGCONT)
            write_json(
                pauses_path(run_dir), [*read_pauses(run_dir), {"start": start, "end": end, "why": why}]
            )
