"""benchmarks/bench_aloha_state.py --ship: the arms' final checkpoints, exported, with their commands."""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))  # the driver imports the harness and bench_aloha
sys.path.insert(0, str(ROOT / "tests"))


def _load():
    spec = importlib.util.spec_from_file_location(
        "bench_aloha_state", ROOT / "benchmarks" / "bench_aloha_state.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


bench = _load()


def test_ship_exports_each_arm_with_the_commands_it_ran_and_its_episodes(tmp_path, monkeypatch):
    from test_export import trained_checkpoint

    from lerobot_pam.modeling_pam import PamPolicy

    monkeypatch.setattr(bench, "REPO", tmp_path)
    work = tmp_path / "bench_runs" / "aloha_state_transfer_cube"
    trained_checkpoint(work / "pam" / "checkpoints" / "000040" / "pretrained_model")
    (work / "pam.train.log").write_text(
        f"\n$ {bench.BIN}/lerobot-train --output_dir={work / 'pam'} --steps=40\nlog\n"
        f"$ {bench.BIN}/lerobot-train --resume=true\n"
    )
    results = tmp_path / "results.json"
    results.write_text(
        json.dumps(
            {
                "pilot": {"chosen": {"repeat": 10, "steps": 40}},
                "arms": {
                    "pam": {
                        "checkpoint": "bench_runs/aloha_state_transfer_cube/pam/checkpoints/000040/pretrained_model",
                        "pc_success": 50.0,
                        "wilson95": [0.1, 0.9],
                        "n_episodes": 2,
                        "first_seed": 100000,
                        "successes": [True, False],
                        "max_rewards": [4.0, 1.0],
                        "curve": {},
                    }
                },
            }
        )
    )
    args = argparse.Namespace(
        results=results,
        task="transfer_cube",
        repeat=None,
        work_dir=work,
        interpolation="linear",
        episode_seconds=8,
        eval_batch=10,
    )
    bench.ship(args)

    dest = tmp_path / "benchmarks" / "checkpoints" / "aloha_state_transfer_cube" / "pam_k10"
    assert PamPolicy.from_pretrained(dest).average is None
    reproduce = json.loads((dest / "reproduce.json").read_text())
    assert (
        reproduce["train_command"]
        == "lerobot-train --output_dir=bench_runs/aloha_state_transfer_cube/pam --steps=40"
    )
    command = reproduce["eval_command"]
    assert command.startswith(
        "lerobot-eval --policy.path=benchmarks/checkpoints/aloha_state_transfer_cube/pam_k10 "
    )
    for flag in (
        "--env.type=aloha_state",
        "--env.action_repeat=10",
        "--env.episode_length=40",
        "--seed=100000",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
    ):
        assert flag in command
    assert reproduce["expected"]["successes"] == [True, False]


def test_first_command_names_a_log_without_one(tmp_path):
    log = tmp_path / "x.log"
    log.write_text("no commands here\n")
    with pytest.raises(SystemExit, match="records no command"):
        bench.first_command(log)
