"""The robot side as a user runs it: processes launched into a log, stopped with the signal a user sends,
and blocks of episodes on the simulated robots, recorded as they finish.

A block is one process (`lerobot-rollout`, or LeRobot's `robot_client` against a policy server) on
consecutive seeds from the robot's `--robot.seed`. The simulated robot (`lerobot_robot_pam_sim`)
writes its summary at the end of every episode, so the block is stopped with Ctrl-C as soon as the
summary shows `count` episodes done, and whatever a block finished before it failed is still read.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

POLL_S = 0.5  # how often a block's summary is read


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def default_sigint() -> None:
    """In the child before exec: Ctrl-C back to its default, unblocked. A child inherits SIGINT's disposition
    when ignored (a shell ignores it for every `cmd &`, so for a `nohup ... &` benchmark and its whole tree)
    and the signal mask of the thread that started it; with SIGINT ignored Python installs no
    KeyboardInterrupt handler, and a blocked SIGINT never arrives, so the Ctrl-C that ends a block would be
    lost and the process killed instead, without its final summary."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def launch(cmd: list[str], log: Path, cwd: Path, threads: int) -> subprocess.Popen:
    """Start `cmd` in `cwd` (LeRobot's server and client write ./logs there), output appended to `log`,
    with Ctrl-C deliverable (:func:`default_sigint`)."""
    env = {
        **os.environ,
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
        "HF_HUB_OFFLINE": "1",
        "PYTHONWARNINGS": "ignore",
    }
    with log.open("a") as handle:
        handle.write(f"\n$ {' '.join(cmd)}\n")
        handle.flush()
        return subprocess.Popen(
            cmd, stdout=handle, stderr=subprocess.STDOUT, env=env, cwd=cwd, preexec_fn=default_sigint
        )


def wait_until(condition, timeout: float, what: str, process: subprocess.Popen, log: Path) -> None:
    """Poll `condition` until true; a timeout, or `process` exiting first, raises naming `what` and `log`."""
    deadline = time.monotonic() + timeout
    while not condition():
        if process.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"gave up waiting for {what} (exit {process.poll()}); see {log}")
        time.sleep(0.2)


def stop(process: subprocess.Popen, sig: int, timeout: float = 30) -> None:
    if process.poll() is None:
        process.send_signal(sig)
    try:
        process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(10)


def finished_episodes(summary: Path) -> list[dict]:
    """The episodes a simulated robot's summary marks done (none before its first episode ends)."""
    if not summary.exists():
        return []
    return [episode for episode in json.loads(summary.read_text())["episodes"] if episode["done"]]


def run_episodes(
    cmd: list[str], summary: Path, count: int, timeout_s: float, log: Path, cwd: Path, threads: int
) -> dict:
    """Run `cmd` (a robot writing `summary`) until `count` episodes are done, then Ctrl-C it: those
    episodes, the robot's achieved control rate and the block's wall time. A process that exits or
    overruns `timeout_s` first raises, naming how far it got and its log."""
    summary.unlink(missing_ok=True)
    start = time.monotonic()
    process = launch(cmd, log, cwd, threads)
    try:
        while len(finished_episodes(summary)) < count:
            if process.poll() is not None or time.monotonic() - start > timeout_s:
                done = len(finished_episodes(summary))
                raise SystemExit(
                    f"{Path(cmd[0]).name} ended (exit {process.poll()}) or ran past {timeout_s:.0f} s after "
                    f"{done} of {count} episodes; see {log}"
                )
            time.sleep(POLL_S)
    finally:
        stop(process, signal.SIGINT)  # the robot writes its final summary on disconnect
    data = json.loads(summary.read_text())
    return {
        "episodes": finished_episodes(summary)[:count],
        "achieved_hz": data.get("achieved_hz"),
        "wall_s": round(time.monotonic() - start, 1),
    }
