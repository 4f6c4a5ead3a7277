"""The converged Push-T checkpoints on many initial conditions (benchmarks/pusht_final_ics.py), with
lerobot-eval replaced by a recorder of its commands."""

import json
import shlex
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))  # the driver imports the harness as a sibling

import pusht_final_ics as final  # noqa: E402

OUTCOMES = {  # per checkpoint: (max reward, success) of episodes 0..3
    "pam_seed0": [(1.0, True), (1.0, True), (0.5, False), (0.9, False)],
    "action_only_seed0": [(1.0, True), (0.2, False), (0.5, False), (0.9, False)],
    "pam_seed1": [(1.0, True), (0.8, False), (0.7, False), (0.9, False)],
    "action_only_seed1": [(1.0, True), (0.8, False), (0.7, False), (0.9, False)],
}


@pytest.fixture
def shipped(tmp_path, monkeypatch):
    """Four shipped checkpoints (seeds 0 and 1) and an evaluator that writes their outcomes."""
    monkeypatch.setattr(final, "SHIPPED", tmp_path / "checkpoints")
    monkeypatch.setattr(final, "REPO", tmp_path)
    for name in OUTCOMES:
        (tmp_path / "checkpoints" / name).mkdir(parents=True)
        (tmp_path / "checkpoints" / name / "model.safetensors").write_bytes(name.encode())
    commands = []

    def fake_eval(cmd, out, log, threads):
        commands.append(cmd)
        name = Path(next(a for a in cmd if a.startswith("--policy.path=")).split("=", 1)[1]).name
        rewards, successes = zip(*OUTCOMES[name])
        metrics = {"max_rewards": list(rewards), "successes": list(successes)}
        overall = {"avg_max_reward": sum(rewards) / 4, "pc_success": 25.0 * sum(successes), "n_episodes": 4}
        return {"per_task": [{"metrics": metrics}], "overall": overall}, 1.0

    monkeypatch.setattr(final, "cached_eval", fake_eval)
    return tmp_path, commands


def run(tmp_path, *flags):
    argv = [
        "pusht_final_ics.py",
        "--episodes=4",
        "--first-seed=7",
        f"--results={tmp_path / 'r.json'}",
        *flags,
    ]
    sys.argv = argv
    final.main()


def test_evaluates_each_shipped_checkpoint_once_and_pairs_the_arms(shipped, capsys):
    tmp_path, commands = shipped
    run(tmp_path, "--seeds=0,1,2", f"--out={tmp_path / 'runs'}")
    out = capsys.readouterr().out
    assert "pam_seed2: not shipped yet" in out and len(commands) == 4
    flags = shlex.join(commands[0])
    assert "--eval.n_episodes=4" in flags and "--seed=7" in flags and "--eval.use_async_envs=false" in flags
    recorded = json.loads((tmp_path / "r.json").read_text())["4_from7"]
    assert recorded["pam_seed0"]["successes"] == [True, True, False, False]
    assert "| 0 | PAM - AO (paired) | +0.200 [" in out  # (0 + 0.8 + 0 + 0) / 4
    assert "| pooled | PAM - AO (paired) | +0.100 [" in out  # the mean of seed 0's +0.2 and seed 1's 0
    assert "| pooled | pam | 0.850 | 37.5 [" in out
    run(tmp_path, "--seeds=0,1")  # recorded for these weights: nothing evaluated again
    assert len(commands) == 4
    (tmp_path / "checkpoints" / "pam_seed1" / "model.safetensors").write_bytes(b"retrained")
    run(tmp_path, "--seeds=0,1")
    assert len(commands) == 5 and "changed since its evaluation" in capsys.readouterr().out


def test_report_without_evaluations_names_the_fix(shipped):
    tmp_path, _ = shipped
    with pytest.raises(SystemExit, match="run the evaluations first"):
        run(tmp_path, "--report")
