"""Pausing training runs while something else is timed (benchmarks/harness/pause.py): the trainer stops and
goes on, and its wall times leave the pause out."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
from drivers import load_driver

load_driver("pause_training")  # puts benchmarks/ on sys.path and checks the CLI imports
from harness.pause import paused, paused_seconds, read_pauses, trainer_run_dir  # noqa: E402
from harness.runs import train_wall_times  # noqa: E402


def test_a_training_command_line_names_its_run():
    assert (
        trainer_run_dir(
            [".venv/bin/python", "/x/bin/lerobot-pam-train", "--steps=3", "--output_dir=o/r"]
        ).name
        == "r"
    )
    assert (
        trainer_run_dir(["python", "-m", "lerobot_pam.train", "--output_dir=/abs/run"]).as_posix()
        == "/abs/run"
    )
    assert trainer_run_dir(["lerobot-eval", "--output_dir=o/eval"]) is None  # not a trainer
    assert trainer_run_dir(["lerobot-train", "--steps=3"]) is None  # no run dir to record in
    resumed = [
        "/x/bin/lerobot-pam-train",
        "--config_path=/abs/run/checkpoints/last/pretrained_model/train_config.json",
        "--resume=true",
        "--policy.device=cpu",
    ]  # fmt: skip  (harness.runs.resume_command)
    assert trainer_run_dir(resumed).as_posix() == "/abs/run"
    assert trainer_run_dir(["lerobot-train", "--config_path=recipes/x.json", "--resume=true"]) is None
    assert (
        trainer_run_dir(["lerobot-train", "--config_path=/r/checkpoints/last/pretrained_model/c.json"])
        is None
    )


def test_wall_times_leave_out_the_pauses_inside_each_checkpoint():
    segments = [{"start": 100.0, "resume_step": 0}]
    pauses = [{"start": 110.0, "end": 120.0}, {"start": 140.0, "end": 170.0}]  # the second spans step 20
    assert paused_seconds(pauses, 100.0, 150.0) == 20.0
    walls = train_wall_times(segments, {"10": 130.0, "20": 150.0, "30": 200.0}, pauses)
    assert walls == {10: 20.0, 20: 30.0, 30: 60.0}
    assert train_wall_times(segments, {"10": 130.0}) == {10: 30.0}  # no pauses: as before


def _fake_trainer(run_dir: Path) -> tuple[subprocess.Popen, psutil.Process]:
    """A process whose command line names a lerobot-pam-train run in `run_dir`, once it shows."""
    code = "import time\nwhile True: time.sleep(0.01)"
    child = subprocess.Popen([sys.executable, "-c", code, "lerobot-pam-train", f"--output_dir={run_dir}"])
    process = psutil.Process(child.pid)
    deadline = time.time() + 30
    while "lerobot-pam-train" not in process.cmdline() and time.time() < deadline:
        time.sleep(0.05)
    return child, process


def test_paused_stops_the_trainer_and_lets_it_go_on(tmp_path):
    run_dir = tmp_path / "run"
    child, process = _fake_trainer(run_dir)
    try:
        with paused("a test", under=tmp_path) as runs:
            assert runs == [run_dir]
            assert process.status() == psutil.STATUS_STOPPED  # paused() waits until it is
            with paused("inside", under=tmp_path) as inner:  # already paused: not this one's to continue
                assert inner == []
            time.sleep(0.2)
            assert process.status() == psutil.STATUS_STOPPED
        deadline = time.time() + 5
        while process.status() == psutil.STATUS_STOPPED and time.time() < deadline:  # SIGCONT lands async
            time.sleep(0.01)
        assert process.status() != psutil.STATUS_STOPPED
        (pause,) = read_pauses(run_dir)
        assert pause["why"] == "a test" and pause["end"] >= pause["start"]
    finally:
        child.kill()
        child.wait()


def test_pausing_to_run_a_training_command_does_not_pause_itself(tmp_path):
    """`pause_training.py -- lerobot-pam-train --output_dir=...` names a trainer in its own command line.
    `--under` keeps it off this machine's real training runs (a benchmark the suite runs beside)."""
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "pause_training.py"
    command = [
        sys.executable,
        str(script),
        "--under",
        str(tmp_path),
        "--",
        sys.executable,
        "-c",
        "print('ran')",
    ]
    result = subprocess.run(
        [*command, "lerobot-pam-train", f"--output_dir={tmp_path / 'run'}"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0 and "ran" in result.stdout, result.stderr[-2000:]


def test_pause_training_terminated_itself_continues_the_runs_and_records_the_pause(tmp_path):
    """Killing `pause_training.py` (pkill, a session's end) must not leave the training run stopped."""
    run_dir = tmp_path / "run"
    trainer, process = _fake_trainer(run_dir)
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "pause_training.py"
    pauser = None
    try:
        sleeper = [sys.executable, "-c", "import time; time.sleep(600)"]
        pauser = subprocess.Popen([sys.executable, str(script), "--under", str(tmp_path), "--", *sleeper])
        deadline = time.time() + 60
        while process.status() != psutil.STATUS_STOPPED and time.time() < deadline:
            time.sleep(0.05)
        assert process.status() == psutil.STATUS_STOPPED
        pauser.terminate()
        assert pauser.wait(timeout=30) == 128 + signal.SIGTERM
        deadline = time.time() + 5
        while process.status() == psutil.STATUS_STOPPED and time.time() < deadline:
            time.sleep(0.01)
        assert process.status() != psutil.STATUS_STOPPED
        (pause,) = read_pauses(run_dir)
        assert "time.sleep(600)" in pause["why"]
    finally:
        for child in (trainer, pauser):
            if child is not None and child.poll() is None:
                child.kill()
                child.wait()
