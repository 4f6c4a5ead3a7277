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
from lerobot_pam.configuration_pam import PamConfig
from lerobot_pam.datasets import EMBEDDED_REPO_IDS, KEYPOINTS, embedded_dataset_root

# a first part of 100 steps: 10 s to launch, 70 s in all (18 s start-up, 0.5 s a step, a 2-s checkpoint)
CAL = Calibration(steps=100, launch_s=10.0, wall_s=70.0, step_s=0.5, save_s=2.0)


# ── the math ───────────────────────────────────────────────────────────────────────────────


def test_checkpoints_are_every_save_freq_steps_and_the_last():
    assert budget.checkpoints(7000, 1000) == 7
    assert budget.checkpoints(4650, 1000) == 5
    assert budget.checkpoints(30, 30) == 1


def test_the_rest_of_a_run_is_one_restart_and_the_steps_and_checkpoints_still_to_make():
    assert CAL.restart_s == 10.0 + 70.0 - 100 * 0.5 - 2.0
    assert budget.predicted_rest_s(CAL, 1000, 1000) == 28.0 + 900 * 0.5 + 1 * 2.0
    assert budget.predicted_rest_s(CAL, 2500, 50) == 28.0 + 2400 * 0.5 + (50 - 2) * 2.0  # 2 saved already


def test_steps_are_rounded_down_to_two_significant_digits():
    assert [budget.round_down(n) for n in (4637, 537, 53, 100, 12_345)] == [4600, 530, 53, 100, 12_000]


def test_the_first_part_is_the_warm_up_at_most_half_the_run():
    assert budget.first_steps(7000, warmup=500) == 500
    assert budget.first_steps(400, warmup=500) == 200
    assert budget.first_steps(7000, warmup=None) == budget.FIRST_STEPS
    with pytest.raises(BudgetError, match="too short to time"):
        budget.first_steps(10, warmup=500)


def test_a_ceiling_that_fits_is_kept():
    assert budget.steps_within(3600, 100, CAL, 1000, ceiling=3000) == 3000


def test_a_budget_too_short_for_the_ceiling_buys_the_steps_that_end_inside_it():
    steps = budget.steps_within(3600, 100, CAL, 1000, ceiling=9000)
    deadline = 3600 * (1 - budget.MARGIN)
    assert 100 + budget.predicted_rest_s(CAL, steps, 1000) <= deadline
    assert 100 + budget.predicted_rest_s(CAL, steps + 100, 1000) > deadline - 100 * CAL.step_s
    assert steps == budget.round_down(steps) == 6600  # 6,656 fit


def test_the_checkpoint_a_step_past_save_freq_adds_is_counted():
    cal = Calibration(steps=100, launch_s=0.0, wall_s=150.0, step_s=1.0, save_s=50.0)  # restart 0
    assert budget.predicted_rest_s(cal, 1000, 1000) == 900 + 50  # the step-1,000 checkpoint
    assert budget.predicted_rest_s(cal, 1001, 1000) == 901 + 100  # and the last
    steps = budget.steps_within(990 / (1 - budget.MARGIN), 0, cal, 1000, ceiling=1500)
    assert steps == 1000


def test_a_budget_that_buys_no_step_past_the_first_part_says_what_would():
    with pytest.raises(
        BudgetError, match=r"--budget_minutes=1.5 buys no step past the first 100.*at least \d+"
    ):
        budget.steps_within(90, 80, CAL, 1000, ceiling=7000)


def test_the_step_time_is_the_mean_after_the_first_third():
    calls = [0.0, 30.0, 31.0, 32.0, 34.0, 35.0, 36.0]  # the first interval compiles; one slow step counts
    assert budget.steady_step_s(calls) == 1.25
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


def test_the_warm_up_is_read_from_the_flag_the_recipe_or_pams_default(tmp_path):
    recipe = tmp_path / "recipe.json"
    recipe.write_text(json.dumps({"policy": {"type": "pam", "scheduler_warmup_steps": 500}}))
    assert train._warmup_steps(["x", f"--config_path={recipe}"]) == 500
    assert train._warmup_steps(["x", f"--config_path={recipe}", "--policy.scheduler_warmup_steps=200"]) == 200
    assert train._warmup_steps(["x", "--policy.type=pam"]) == PamConfig.scheduler_warmup_steps
    assert train._warmup_steps(["x", "--policy.type=act"]) is None  # the parsed config is checked instead


def test_a_budget_refuses_before_anything_runs_what_it_cannot_plan(monkeypatch, tmp_path):
    monkeypatch.setattr(train, "run_first_steps", lambda *a: pytest.fail("trained a refused run"))
    with pytest.raises(BudgetError, match="resumed run keeps the schedule"):
        train.run_within_budget(["x", "--resume=true"], minutes=60)
    with pytest.raises(BudgetError, match="exists"):
        train.run_within_budget(["x", f"--output_dir={tmp_path}"], minutes=60)
    with pytest.raises(BudgetError, match="drop --save_checkpoint=false"):
        train.run_within_budget(["x", "--save_checkpoint=false"], minutes=60)
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(BudgetError, match="2-process launch"):
        train.run_within_budget(["x"], minutes=60)


def _cfg(**overrides):
    fields = {"env": None, "env_eval_freq": 20_000, "eval_steps": 0}
    fields["scheduler"] = SimpleNamespace(num_warmup_steps=500)
    return SimpleNamespace(**{**fields, **overrides})


def test_the_first_part_refuses_what_it_cannot_time():
    check = train._refuse_what_the_first_steps_cannot_time
    with pytest.raises(BudgetError, match="--env_eval_freq=0"):
        check(_cfg(env=object(), env_eval_freq=5000), 500)
    with pytest.raises(BudgetError, match="--eval_steps=0"):
        check(_cfg(eval_steps=100), 500)
    with pytest.raises(BudgetError, match="warms up over 50 steps"):
        check(_cfg(scheduler=SimpleNamespace(num_warmup_steps=50)), 100)
    with pytest.raises(BudgetError, match="warms up over None steps"):
        check(_cfg(scheduler=SimpleNamespace()), 100)  # a schedule without a warm-up
    check(_cfg(), 500)  # no env: no evaluation
    check(_cfg(scheduler=None), 100)  # a constant lr does not depend on the total


# ── end to end ─────────────────────────────────────────────────────────────────────────────


def test_a_budget_calibrates_then_trains_the_steps_that_fit(tmp_path):
    """The first 12 steps timed by LeRobot's loop, then resumed to the command's 24 (a generous budget)."""
    output = tmp_path / "train"
    repo_id, root = EMBEDDED_REPO_IDS[KEYPOINTS], embedded_dataset_root(KEYPOINTS)
    cmd = train_command(
        repo_id, root, output, 24, "--budget_minutes=30", cli="lerobot-pam-train", save_freq=6
    )
    result = run(cmd)
    record = json.loads((output / "budget.json").read_text())
    calibration = record["calibration"]
    assert calibration["steps"] == 12 and calibration["step_s"] > 0 and calibration["save_s"] > 0
    assert calibration["restart_s"] > 0  # imports, start-up and compile are in it
    assert (record["steps_asked"], record["steps"], record["save_freq"]) == (24, 24, 6)
    assert record["ended_s"] >= record["first_part_end_s"] and record["within_budget"]
    assert "all 24 steps fit" in result.stderr and "budget.json" in result.stderr
    assert sorted(p.name for p in (output / "checkpoints").iterdir()) == [
        "000012",
        "000018",
        "000024",
        "last",
    ]
    final = json.loads((pretrained(output, 24) / "train_config.json").read_text())
    assert (final["steps"], final["save_freq"], final["resume"]) == (24, 6, True)
    first = json.loads((pretrained(output, 12) / "train_config.json").read_text())
    assert (first["steps"], first["save_freq"]) == (
        24,
        6,
    )  # handed on: a plain --resume=true finishes the run
    step = json.loads((output / "checkpoints" / "last" / "training_state" / "training_step.json").read_text())
    assert step["step"] == 24
