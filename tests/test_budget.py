"""``lerobot-pam-train --budget_minutes``: the schedule's length chosen from a measured step time
(lerobot_pam/budget.py for the math, lerobot_pam/train.py for the calibration run)."""

from __future__ import annotations

import json
import sys
from types import SimpleNamespace

import pytest
from clis import pretrained, run, train_command

from lerobot_pam import budget, train
from lerobot_pam.budget import BudgetError, Calibration
from lerobot_pam.datasets import EMBEDDED_REPO_IDS, KEYPOINTS, embedded_dataset_root

# 30 calibration steps in 40 s: 10 s once (start-up, compile), 0.5 s a step, 2 s a checkpoint
CAL = Calibration(steps=30, wall_s=40.0, step_s=1.0, save_s=2.0)


# ── the math ───────────────────────────────────────────────────────────────────────────────


def test_checkpoints_are_every_save_freq_steps_and_the_last():
    assert budget.checkpoints(7000, 1000) == 7
    assert budget.checkpoints(4650, 1000) == 5
    assert budget.checkpoints(30, 30) == 1


def test_a_prediction_extends_the_calibration_by_its_missing_steps_and_checkpoints():
    assert budget.predicted_s(CAL, 30, 1000) == 40.0  # the calibration itself
    assert budget.predicted_s(CAL, 2000, 1000) == 40.0 + 1970 * 1.0 + 1 * 2.0


def test_steps_are_rounded_down_to_two_significant_digits():
    assert [budget.round_down(n) for n in (4637, 537, 53, 100, 12_345)] == [4600, 530, 53, 100, 12_000]


def test_a_ceiling_that_fits_is_kept():
    assert budget.steps_within(3600, 20, CAL, 1000, ceiling=3000) == 3000


def test_a_budget_too_short_for_the_ceiling_buys_the_steps_that_end_inside_it():
    steps = budget.steps_within(3600, 20, CAL, 1000, ceiling=7000)
    deadline = 3600 * (1 - budget.MARGIN)
    assert 20 + budget.predicted_s(CAL, steps, 1000) <= deadline
    assert steps == budget.round_down(steps) and steps >= 3200  # 3,390 fit; rounded down to 3,300
    assert 20 + budget.predicted_s(CAL, steps + 100, 1000) > deadline - 100 * 1.0


def test_the_checkpoint_a_step_past_save_freq_adds_is_counted():
    cal = Calibration(steps=30, wall_s=30.0, step_s=1.0, save_s=500.0)  # a checkpoint costs 500 steps
    deadline = 1400.0
    assert budget.predicted_s(cal, 1000, 1000) == 1000.0  # one checkpoint, the calibration's
    assert budget.predicted_s(cal, 1001, 1000) == 1501.0  # a second checkpoint: over the deadline
    steps = budget.steps_within(deadline / (1 - budget.MARGIN), 0, cal, 1000, ceiling=1500)
    assert steps == 1000


def test_a_budget_that_buys_no_step_says_what_would():
    with pytest.raises(BudgetError, match=r"--budget_minutes=0.5 buys no training step.*at least \d+"):
        budget.steps_within(30, 25, CAL, 1000, ceiling=7000)


def test_the_step_time_is_the_median_after_the_first_third():
    calls = [0.0, 30.0, 31.0, 32.0, 33.5, 34.5, 35.5]  # the first interval compiles
    assert budget.steady_step_s(calls) == 1.0
    with pytest.raises(BudgetError, match="at least 3"):
        budget.steady_step_s([0.0, 1.0])


# ── the flag ───────────────────────────────────────────────────────────────────────────────


@pytest.mark.parametrize("form", [["--budget_minutes=45"], ["--budget_minutes", "45"]])
def test_the_flag_is_taken_off_before_lerobot_parses(form):
    argv, minutes = train.pop_budget(["lerobot-pam-train", "--steps=10", *form, "--batch_size=4"])
    assert argv == ["lerobot-pam-train", "--steps=10", "--batch_size=4"] and minutes == 45.0


@pytest.mark.parametrize("value", ["0", "-5", "an hour", "nan", "inf"])
def test_a_budget_that_is_not_a_positive_number_of_minutes_is_refused(value):
    with pytest.raises(BudgetError, match="in minutes"):
        train.pop_budget(["lerobot-pam-train", f"--budget_minutes={value}"])


def test_the_cli_refuses_a_bad_budget_before_anything_runs(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["lerobot-pam-train", "--budget_minutes=soon"])
    with pytest.raises(SystemExit, match="lerobot-pam-train: --budget_minutes='soon'"):
        train.main()


# ── the plan ───────────────────────────────────────────────────────────────────────────────


def test_the_plan_sets_steps_from_the_calibration_and_the_recipes_ceiling(monkeypatch, tmp_path):
    recipe = tmp_path / "recipe.json"
    recipe.write_text(json.dumps({"steps": 7000, "save_freq": 1000}))
    calibrated = []
    monkeypatch.setattr(train, "calibrate", lambda argv, steps: calibrated.append(steps) or CAL)
    monkeypatch.setattr(train, "seconds_since_start", lambda: 20.0)
    argv, plan = train.plan_within_budget(["x", f"--config_path={recipe}"], minutes=60)
    assert calibrated == [budget.CALIBRATION_STEPS]
    assert argv[-1] == f"--steps={plan['steps']}" and plan["steps_asked"] == 7000
    assert plan["steps"] == budget.steps_within(3600, 20.0, CAL, 1000, 7000) < 7000
    assert plan["predicted_end_s"] <= 3600 * (1 - budget.MARGIN)
    argv, plan = train.plan_within_budget(["x", f"--config_path={recipe}", "--steps=500"], minutes=60)
    assert plan["steps"] == 500 and argv[-1] == "--steps=500"  # the command's own --steps is the ceiling


def test_a_budget_refuses_a_resume_an_existing_output_dir_and_a_multi_process_launch(monkeypatch, tmp_path):
    monkeypatch.setattr(train, "calibrate", lambda argv, steps: pytest.fail("calibrated a refused run"))
    with pytest.raises(BudgetError, match="resumed run keeps the schedule"):
        train.plan_within_budget(["x", "--resume=true"], minutes=60)
    with pytest.raises(BudgetError, match="exists"):
        train.plan_within_budget(["x", f"--output_dir={tmp_path}"], minutes=60)
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(BudgetError, match="2-process launch"):
        train.plan_within_budget(["x"], minutes=60)


def test_a_budget_refuses_evaluations_it_cannot_time():
    with pytest.raises(BudgetError, match="--env_eval_freq=0"):
        train._refuse_evaluations(SimpleNamespace(env=object(), env_eval_freq=5000, eval_steps=0))
    with pytest.raises(BudgetError, match="--eval_steps=0"):
        train._refuse_evaluations(SimpleNamespace(env=None, env_eval_freq=5000, eval_steps=100))
    train._refuse_evaluations(
        SimpleNamespace(env=None, env_eval_freq=20_000, eval_steps=0)
    )  # no env: no eval


# ── end to end ─────────────────────────────────────────────────────────────────────────────


def test_a_budget_calibrates_then_trains_the_steps_that_fit(tmp_path):
    """A real calibration through LeRobot's loop; a generous budget keeps the command's 12 steps."""
    output = tmp_path / "train"
    repo_id, root = EMBEDDED_REPO_IDS[KEYPOINTS], embedded_dataset_root(KEYPOINTS)
    cmd = train_command(
        repo_id, root, output, 12, "--budget_minutes=30", cli="lerobot-pam-train", save_freq=6
    )
    result = run(cmd)
    record = json.loads((output / "budget.json").read_text())
    calibration = record["calibration"]
    assert calibration["steps"] == 12 and calibration["step_s"] > 0 and calibration["save_s"] > 0
    assert calibration["wall_s"] > 12 * calibration["step_s"]  # start-up and the checkpoint are in it
    assert (record["steps_asked"], record["steps"], record["save_freq"]) == (12, 12, 6)
    assert record["ended_s"] >= record["calibrated_by_s"] and record["within_budget"]
    assert "all 12 steps fit" in result.stderr and "budget.json" in result.stderr
    assert sorted(p.name for p in (output / "checkpoints").iterdir()) == ["000006", "000012", "last"]
    assert (pretrained(output, 12) / "model.safetensors").exists()
    assert not list(tmp_path.glob("**/calibration"))  # the calibration's directory is gone
