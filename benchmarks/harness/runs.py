"""Stages as subprocesses: a CLI run into a log, training that resumes and times itself, checkpoints.

A training run is a lerobot-train output dir plus `<run>.timing.json` beside it: the command that
started it, one segment per invocation (start, the step it resumed from, end) and each checkpoint's
time. A checkpoint's training wall time is the wall time of the checkpoint its segment resumed from
plus (checkpoint mtime - segment start), so time lost after the last checkpoint of an interrupted
segment is not counted, nor are the pauses recorded in `<run>.pauses.json` (harness/pause.py).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from concurrent.futures import Future
from pathlib import Path

from .pause import paused_seconds, read_pauses
from .results import read_json, write_json

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
POLL_S = 10.0  # how often an evaluator waiting beside its trainer looks for the next checkpoint
TIMING_LOCK = threading.RLock()  # a run's timing file: its trainer and an evaluator beside it
RUN_LOCKS: dict[str, threading.Lock] = {}  # one trainer per run dir (an eval-only arm waits for its source)


def say(message: str) -> None:
    """A progress line with the time of day."""
    print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)


def _die_with_parent() -> None:
    """Linux prctl(PR_SET_PDEATHSIG, SIGTERM): a killed driver takes its stage along (no orphan on a run dir)."""
    import ctypes
    import signal

    ctypes.CDLL(None).prctl(1, signal.SIGTERM)


def run_logged(cmd: list[str], log: Path, threads: int) -> float:
    """Run `cmd` from the repository root with `threads` torch threads, offline, appending its output to
    `log`; returns its wall time in seconds. A failure raises, naming the program and the log."""
    env = {
        **os.environ,
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
        "WANDB_MODE": "disabled",
        "HF_HUB_OFFLINE": "1",
        "PYTHONWARNINGS": "ignore",
    }
    log.parent.mkdir(parents=True, exist_ok=True)
    start = time.time()
    with log.open("a") as handle:
        handle.write(f"\n$ {' '.join(map(str, cmd))}\n")
        handle.flush()
        result = subprocess.run(
            cmd, stdout=handle, stderr=subprocess.STDOUT, env=env, cwd=REPO, preexec_fn=_die_with_parent
        )
    if result.returncode != 0:
        program = Path(cmd[1] if Path(cmd[0]).name.startswith("python") else cmd[0]).name
        raise RuntimeError(f"{program} failed (exit {result.returncode}); see {log}")
    return time.time() - start


def resolve_cli(name: str) -> str:
    """The path of CLI `name`: next to this Python, else on PATH (a `pip install --target` puts it in
    <target>/bin, which the device machine's commands put on PATH)."""
    path = BIN / name if (BIN / name).exists() else shutil.which(name)
    if path is None:
        raise SystemExit(
            f"CLI {name!r} not found next to {sys.executable} or on PATH; install the project "
            "(pip install -e .) or put the folder of its console scripts on PATH."
        )
    return str(path)


def lock_out_dir(out: Path, driver: str, flag: str = "--out"):
    """One `driver` per work dir `out` (given by `flag`): a second one would start a second trainer on the
    same run dir. Returns the open lock file; the lock holds while it stays open."""
    import fcntl

    handle = (out / ".driver.lock").open("w")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise SystemExit(
            f"Another {driver} is running on {out}; wait for it or pass another {flag}."
        ) from None
    return handle


# ── Checkpoints ──────────────────────────────────────────────────────────────────────────


def checkpoint_dir(run_dir: Path, step: int, total_steps: int = 0) -> Path:
    """The folder lerobot-train saves `run_dir`'s step `step` in: zero-padded to six digits, more where the
    run's `total_steps` has more (train_utils.get_step_identifier; not imported, it pulls in the trainer)."""
    return run_dir / "checkpoints" / f"{step:0{max(6, len(str(total_steps)))}d}"


def checkpoint_steps(steps: int, save_freq: int) -> list[int]:
    """The steps lerobot-train saves at: every save_freq and always the last (train_utils.should_save_checkpoint)."""
    saved = list(range(save_freq, steps + 1, save_freq))
    return saved if saved and saved[-1] == steps else [*saved, steps]


def resume_command(run_dir: Path, cli: str) -> list[str] | None:
    """`cli` (lerobot-train or a wrapper) resuming `run_dir` from checkpoints/last; None before its first."""
    config = run_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    if not config.exists():
        return None
    return [cli, f"--config_path={config}", "--resume=true", "--policy.device=cpu"]


def train_resumable(run_dir: Path, steps: int, cli: str, fresh: list[str], log: Path, threads: int) -> Path:
    """The final pretrained_model of `run_dir`, training it first: resumed from checkpoints/last with `cli`,
    else (after removing a run killed before its first checkpoint: lerobot-train refuses an existing output
    dir) started with the command `fresh`; output appended to `log`."""
    final = checkpoint_dir(run_dir, steps) / "pretrained_model"
    if final.exists():
        return final
    cmd = resume_command(run_dir, cli)
    if cmd is not None:
        say(
            f"{run_dir.name}: resuming training from step {(run_dir / 'checkpoints' / 'last').resolve().name}"
        )
    else:
        if run_dir.exists():
            shutil.rmtree(run_dir)
        say(f"{run_dir.name}: training {steps} steps")
        cmd = fresh
    run_logged(cmd, log, threads)
    return final


def start_command(log: Path) -> list[str]:
    """The command that started the run a stage log ends with: its last `$ <cmd>` line (run_logged writes
    one before each run) that is not a `--resume=true`. An earlier start whose run was discarded before its
    first checkpoint (the driver then starts afresh) is not it."""
    commands = [line[2:].split(" ") for line in log.read_text().splitlines() if line.startswith("$ ")]
    starts = [cmd for cmd in commands if "--resume=true" not in cmd]
    if not starts:
        raise SystemExit(f"{log} records no command that starts a run; was the stage run by this driver?")
    return starts[-1]


def last_complete_step(run_dir: Path, settle_s: float = 1.0) -> int:
    """The newest checkpoint lerobot-train has finished: it moves `checkpoints/last` only after writing all of
    one (model, processors, training state); -1 before the first.

    It moves the link by unlinking it and linking anew (lerobot/common/train_utils.py,
    `update_last_checkpoint`), so a reader can fall in between: with checkpoints on disk, a missing link
    is looked up again for up to `settle_s` before it counts as none."""
    last = run_dir / "checkpoints" / "last"
    deadline = time.monotonic() + settle_s
    while True:
        try:
            return int(Path(os.readlink(last)).name)
        except FileNotFoundError:
            if time.monotonic() > deadline or not any((run_dir / "checkpoints").glob("[0-9]*")):
                return -1
            time.sleep(0.001)


def checkpoint_mtimes(run_dir: Path) -> dict[str, float]:
    """Each finished checkpoint's step -> the mtime of its newest file."""
    found, complete = {}, last_complete_step(run_dir)
    for ckpt in (run_dir / "checkpoints").glob("[0-9]*"):
        if int(ckpt.name) > complete:
            continue  # still being written, or cut short by a kill
        files = [p.stat().st_mtime for p in ckpt.rglob("*") if p.is_file()]
        if files:
            found[str(int(ckpt.name))] = max(files)
    return found


def wait_for_checkpoint(run_dir: Path, step: int, trainer: Future | None, poll_s: float = POLL_S) -> Path:
    """The step's pretrained_model once lerobot-train has finished that checkpoint, waiting while `trainer`
    runs (looking every `poll_s` seconds). No trainer: it must be on disk already."""
    checkpoint = checkpoint_dir(run_dir, step)
    while last_complete_step(run_dir) < step or not checkpoint.exists():
        if trainer is None or trainer.done():
            if trainer is not None:
                trainer.result()  # the trainer's own error, if it failed
            raise SystemExit(
                f"{checkpoint} was never written: its run ended before step {step}. Rerun the same "
                "command to resume it."
            )
        time.sleep(poll_s)
    return checkpoint / "pretrained_model"


# ── Training wall time (the timing file) ─────────────────────────────────────────────────


def timing_path(run_dir: Path) -> Path:
    """The timing file of a run: `<run>.timing.json` beside its output dir."""
    return run_dir.parent / f"{run_dir.name}.timing.json"


def fresh_checkpoint_times(recorded: dict, on_disk: dict, segment_start: float) -> dict:
    """Add the checkpoints the latest segment wrote (mtime after its start) to `recorded`, keeping values
    already there (a copied run dir gets new mtimes; the recorded ones stay right)."""
    merged = dict(recorded)
    for step, mtime in on_disk.items():
        if mtime >= segment_start:
            merged.setdefault(step, mtime)
    return merged


def record_checkpoints(run_dir: Path) -> dict:
    """Add the checkpoints the run's latest segment has finished to its timing file; returns the timing."""
    with TIMING_LOCK:
        timing = read_json(timing_path(run_dir))
        if timing["segments"]:
            timing["checkpoints"] = fresh_checkpoint_times(
                timing["checkpoints"], checkpoint_mtimes(run_dir), timing["segments"][-1]["start"]
            )
        write_json(timing_path(run_dir), timing)
        return timing


def train_wall_times(
    segments: list[dict], checkpoint_mtimes: dict, pauses: list[dict] = ()
) -> dict[int, float]:
    """Cumulative training wall time at each checkpoint (see the module docstring), without the `pauses`
    (harness/pause.py) that fall in it."""
    walls: dict[int, float] = {0: 0.0}
    starts = sorted(segments, key=lambda s: s["start"])
    for step in sorted(int(s) for s in checkpoint_mtimes):
        mtime = checkpoint_mtimes[str(step)]
        producers = [seg for seg in starts if seg["start"] <= mtime]
        if producers and producers[-1]["resume_step"] in walls:
            segment = producers[-1]
            trained = mtime - segment["start"] - paused_seconds(list(pauses), segment["start"], mtime)
            walls[step] = walls[segment["resume_step"]] + trained
    walls.pop(0)
    return walls


def run_wall_times(run_dir: Path) -> dict[int, float]:
    """The training wall time at each recorded checkpoint of `run_dir`, its recorded pauses taken out."""
    timing = read_json(timing_path(run_dir))
    return train_wall_times(timing["segments"], timing["checkpoints"], read_pauses(run_dir))


def check_resumable(run_dir: Path, command: list[str]) -> None:
    """A run dir started with another command than `command` cannot be continued: say so up front."""
    timing = read_json(timing_path(run_dir))
    if timing is None:
        if (run_dir / "checkpoints").exists():
            raise SystemExit(
                f"{run_dir} has checkpoints but no {timing_path(run_dir).name} (not started by this "
                "script), so neither its command nor its wall times are known; pass a new --out."
            )
        return
    if timing["command"] != command:
        changed = sorted(set(timing["command"]) ^ set(command))
        raise SystemExit(
            f"{run_dir} was started with a different command (differs in {changed}). "
            "Rerun with the original flags, or pass a new --out."
        )


def train_timed(run_dir: Path, steps: int, command: list[str], cli: str, threads: int) -> None:
    """Train `run_dir` to `steps` with `command` (the `cli` lerobot-train), or resume it from checkpoints/last,
    logging to `<run>.log` and timing each segment; done when the final checkpoint is there."""
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    with RUN_LOCKS.setdefault(str(run_dir), threading.Lock()):
        final = checkpoint_dir(run_dir, steps) / "pretrained_model" / "model.safetensors"
        if final.exists():
            return
        cmd = resume_command(run_dir, cli)
        if cmd is None:
            if run_dir.exists():  # killed before its first checkpoint: nothing to resume
                shutil.rmtree(run_dir)
            cmd, resume_step = command, 0
            write_json(timing_path(run_dir), {"command": cmd, "segments": [], "checkpoints": {}})
        else:
            state = run_dir / "checkpoints" / "last" / "training_state" / "training_step.json"
            resume_step = json.loads(state.read_text())["step"]
        timing = record_checkpoints(run_dir)  # those of a segment whose driver was killed
        # checkpoints past the resume point belong to a lost segment and will be written again
        timing["checkpoints"] = {k: v for k, v in timing["checkpoints"].items() if int(k) <= resume_step}
        timing["segments"].append({"start": time.time(), "resume_step": resume_step, "end": None})
        write_json(timing_path(run_dir), timing)
        try:
            run_logged(cmd, run_dir.parent / f"{run_dir.name}.log", threads)
        finally:
            with TIMING_LOCK:
                timing = record_checkpoints(run_dir)
                timing["segments"][-1]["end"] = time.time()
                write_json(timing_path(run_dir), timing)
