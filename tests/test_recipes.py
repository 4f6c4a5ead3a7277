"""The shipped CPU recipe (issue 25): it parses as lerobot-train's config with the documented values,
`--policy.use_amp=auto` resolves by device and CPU, and the README prints the benchmark's command."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import draccus
import pytest
from drivers import load_driver

import lerobot_policy_pam  # noqa: F401 (registers --policy.type=pam)
from lerobot_pam import precision, train
from lerobot_pam.recipes import recipe_path

ROOT = Path(__file__).resolve().parents[1]
RECIPE = "pusht_keypoints_cpu_hour"


hour = load_driver("pusht_hour")


def _parse(path: Path, *args: str):
    from lerobot.configs.train import TrainPipelineConfig

    return draccus.parse(config_class=TrainPipelineConfig, config_path=path, args=list(args))


def test_the_recipe_parses_as_lerobot_trains_config_with_the_documented_values():
    cfg = _parse(recipe_path(RECIPE), "--policy.use_amp=false")
    assert cfg.policy.type == "pam"
    assert (cfg.policy.n_layers, cfg.policy.dim_model, cfg.policy.n_heads) == (4, 128, 4)
    assert (cfg.policy.optimizer_lr, cfg.policy.scheduler_warmup_steps, cfg.policy.scheduler_name) == (
        3e-4,
        500,
        "cosine",
    )
    assert (cfg.steps, cfg.batch_size, cfg.save_freq, cfg.num_workers) == (7000, 256, 1000, 0)
    assert cfg.policy.compile_training and cfg.policy.use_sketch
    assert (cfg.policy.sampler, cfg.policy.num_inference_steps, cfg.policy.sketch_lead) == ("ddim", 16, 0.125)
    assert cfg.dataset.root == "data/pusht_keypoints" and cfg.dataset.episodes is None  # all 206
    assert not cfg.wandb.enable and cfg.env is None


def test_the_action_only_arm_is_one_flag_away():
    cfg = _parse(recipe_path(RECIPE), "--policy.use_sketch=false")
    assert not cfg.policy.use_sketch and cfg.steps == 7000


def test_an_unknown_recipe_names_the_shipped_ones():
    with pytest.raises(FileNotFoundError, match=RECIPE):
        recipe_path("pusht_on_a_toaster")


# ── --policy.use_amp=auto ────────────────────────────────────────────────────────────────


@pytest.mark.parametrize("native", [True, False])
def test_auto_amp_follows_the_cpus_bf16_units(monkeypatch, native):
    monkeypatch.setattr(precision, "native_bf16", lambda: native)
    argv = ["lerobot-pam-train", "--policy.device=cpu", "--policy.use_amp=auto", "--steps=3"]
    assert train.resolve_auto_amp(argv) == [
        "lerobot-pam-train",
        "--policy.device=cpu",
        f"--policy.use_amp={str(native).lower()}",
        "--steps=3",
    ]


def test_auto_amp_reads_the_device_from_the_config_file(monkeypatch, tmp_path):
    monkeypatch.setattr(precision, "native_bf16", lambda: False)
    config = tmp_path / "recipe.json"
    config.write_text(json.dumps({"policy": {"type": "pam", "device": "cuda"}}))
    argv = ["x", f"--config_path={config}", "--policy.use_amp", "auto"]
    assert train.resolve_auto_amp(argv) == ["x", f"--config_path={config}", "--policy.use_amp=true"]
    assert train.resolve_auto_amp([*argv, "--policy.device=cpu"])[2] == "--policy.use_amp=false"


@pytest.mark.parametrize("native", [True, False])
def test_auto_amp_inside_the_config_file_is_resolved_too(monkeypatch, tmp_path, native):
    """``"use_amp": "auto"`` in a --config_path file (no flag): the resolved flag is appended, and LeRobot's
    parser then takes the flag over the file's string; a flag on the command line still wins."""
    monkeypatch.setattr(precision, "native_bf16", lambda: native)
    recipe = json.loads(recipe_path(RECIPE).read_text())
    recipe["policy"]["use_amp"] = "auto"
    config = tmp_path / "recipe.json"
    config.write_text(json.dumps(recipe))
    argv = train.resolve_auto_amp(["x", f"--config_path={config}"])
    assert argv == ["x", f"--config_path={config}", f"--policy.use_amp={str(native).lower()}"]
    assert _parse(config, argv[-1]).policy.use_amp is native
    assert train.resolve_auto_amp(["x", f"--config_path={config}", "--policy.use_amp=true"])[-1] == (
        "--policy.use_amp=true"
    )


def test_auto_amp_in_a_checkpoints_config_is_resolved_for_a_fine_tune(monkeypatch, tmp_path):
    """A checkpoint whose config.json says "use_amp": "auto" (a recipe's choice carried with it): the
    fine-tune on this CPU gets the resolved flag; LeRobot (which hands --policy.* flags to the checkpoint's
    config without their prefix) takes it over the file's string."""
    from lerobot.configs.policies import PreTrainedConfig

    monkeypatch.setattr(precision, "native_bf16", lambda: False)
    checkpoint = tmp_path / "ckpt"
    checkpoint.mkdir()
    config = json.loads((ROOT / "benchmarks/checkpoints/pusht_keypoints/pam_seed0/config.json").read_text())
    (checkpoint / "config.json").write_text(json.dumps({**config, "use_amp": "auto", "device": "cpu"}))
    argv = train.resolve_auto_amp(["x", f"--policy.path={checkpoint}"])
    assert argv == ["x", f"--policy.path={checkpoint}", "--policy.use_amp=false"]
    parsed = PreTrainedConfig.from_pretrained(checkpoint, cli_overrides=[argv[-1].replace("--policy.", "--")])
    assert parsed.use_amp is False


def test_explicit_amp_values_pass_through_untouched(monkeypatch):
    monkeypatch.setattr(precision, "native_bf16", lambda: True)
    for argv in (["x", "--policy.use_amp=false"], ["x", "--policy.use_amp=true"], ["x", "--steps=1"]):
        assert train.resolve_auto_amp(argv) == argv


# ── benchmarks/pusht_hour.py ─────────────────────────────────────────────────────────────


def test_the_readme_prints_the_benchmarks_command():
    readme = (ROOT / "README.md").read_text()
    for arm in ("pam", "action_only"):
        assert hour.readme_command(arm) in readme, arm
    assert hour.readme_command("pam").startswith(f"lerobot-pam-train --config_path={hour.RECIPE}")


def _run(arm: str, coverages: list[float], minutes: list[float]) -> dict:
    checkpoints = {}
    for i, (coverage, minute) in enumerate(zip(coverages, minutes), start=1):
        rewards = [coverage] * 4
        checkpoints[str(500 * i)] = {
            "train_wall_s": 60.0 * minute,
            "avg_max_reward": coverage,
            "pc_success": 25.0 * i,
            "n": 4,
            "max_rewards": rewards,
            "successes": [j < i for j in range(4)],
            "eval_s": 90.0,
        }
    return {
        "arm": arm,
        "precision": "bf16",
        "cpu": "Test CPU",
        "cpu_tag": "amx",
        "s_per_step": 0.3,
        "train_wall_s": 60.0 * minutes[-1],
        "checkpoints": checkpoints,
    }


def test_milestones_are_the_first_checkpoint_past_the_target_and_the_last_inside_the_hour():
    run = _run("pam", [0.5, 0.86, 0.84, 0.9], [20, 40, 59, 61])
    found = hour.milestones(run)
    assert found["to_target_s"] == 40 * 60
    assert found["at_hour"]["avg_max_reward"] == 0.84
    assert found["final"]["avg_max_reward"] == 0.9
    never = hour.milestones(_run("pam", [0.5, 0.6], [70, 80]))
    assert never["to_target_s"] is None and never["at_hour"] is None


def test_the_report_pairs_the_arms_and_draws_the_figure(tmp_path):
    runs = {
        "amx/bf16/pam": _run("pam", [0.5, 0.9], [10, 20]),
        "amx/bf16/action_only": _run("action_only", [0.4, 0.8], [8, 15]),
    }
    table = "\n".join(hour.run_table(runs))
    assert "| 20.0 |" in table and "| - |" in table  # PAM reached 0.85 at 20 min; action-only never
    paired = "\n".join(hour.paired_rows(runs))
    assert "+0.100 [+0.100, +0.100]" in paired
    results = tmp_path / "pusht_hour.json"
    results.write_text(json.dumps({"runs": runs}))
    hour.report(results)
    assert (tmp_path / "pusht_hour.png").stat().st_size > 10_000


def test_a_suffix_names_a_run_apart_and_must_be_a_directory_name(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["pusht_hour.py", "--suffix", "_epyc-f23m1"])
    assert hour.parse_args().suffix == "_epyc-f23m1"
    monkeypatch.setattr(sys, "argv", ["pusht_hour.py", "--suffix", "../x"])
    with pytest.raises(SystemExit):
        hour.parse_args()
    assert "names a directory" in capsys.readouterr().err


def test_the_shipped_recipe_checkpoint_is_its_benchmark_row():
    from lerobot_pam.modeling_pam import PamPolicy

    folder = ROOT / "benchmarks" / "checkpoints" / "pusht_keypoints_cpu_hour" / "pam"
    reproduce = json.loads((folder / "reproduce.json").read_text())
    results = json.loads((ROOT / "benchmarks" / "results" / "pusht_hour.json").read_text())
    row = results["runs"][reproduce["run"]]["checkpoints"][str(reproduce["step"])]
    assert reproduce["expected"]["max_rewards"] == row["max_rewards"] and row["avg_max_reward"] >= hour.TARGET
    assert f"--policy.path={folder.relative_to(ROOT)}" in reproduce["eval_command"]
    assert hour.readme_command("pam", budget_minutes=None) == reproduce["train_command"]
    policy = PamPolicy.from_pretrained(folder)
    assert policy.average is None and policy.config.use_sketch
