"""``lerobot-pam-train --budget_minutes``: the schedule's length chosen from a measured step time
(lerobot_pam/budget.py for the math, lerobot_pam/train.py for the calibration run)."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from clis import pretrained, run, train_command
from lerobot.scripts import lerobot_train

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


def test_a_budget_that_cuts_the_run_says_what_would_run_all_of_it():
    minutes = budget.minutes_for(9000, 100, CAL, 1000)
    assert budget.steps_within(minutes * 60, 100, CAL, 1000, ceiling=9000) == 9000
    assert budget.steps_within((minutes - 1) * 60, 100, CAL, 1000, ceiling=9000) < 9000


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


# ── keeping the deadline ───────────────────────────────────────────────────────────────────


def test_no_checkpoint_but_the_last_where_save_freq_is_not_positive():
    assert budget.checkpoints(7000, 0) == budget.checkpoints(7000, -1) == 1
    assert budget.saved_by(700, 0) == 0 and budget.saved_by(700, 300) == 2
    assert budget.predicted_rest_s(CAL, 1000, 0) == 28.0 + 900 * 0.5 + 2.0


def test_the_pace_is_the_mean_of_the_recent_steps():
    assert budget.recent_step_s([9.0] + [1.0] * budget.WINDOW) == 1.0
    assert budget.recent_step_s([1.0, 2.0, 3.0], window=2) == 2.5
    with pytest.raises(BudgetError):
        budget.recent_step_s([])
    assert [budget.check_every(n) for n in (500, 100, 12)] == [100, 20, budget.MIN_FIRST_STEPS]


def test_a_run_on_pace_keeps_its_total_and_a_slower_one_ends_inside_the_budget():
    # at step 1,000 of 3,000, 1,000 s in, a checkpoint every 1,000 steps (2 to make, 10 s each), budget 3,600 s
    keep = dict(
        budget_s=3600.0, now_s=1000.0, step=1000, total=3000, save_s=10.0, save_freq=1000, ceiling=3000
    )
    assert budget.kept_steps(step_s=1.2, **keep) == 3000  # ends at 3,420 s: within 97.5%
    assert budget.kept_steps(step_s=1.25, **keep) < 3000  # 3,520 s: past 97.5% of 3,600
    steps = budget.kept_steps(step_s=1.5, **keep)
    end_s = 1000 + (steps - 1000) * 1.5 + (budget.checkpoints(steps, 1000) - 1) * 10
    assert end_s <= 3600 * (1 - budget.MARGIN) < end_s + 1.5 + 10  # the most steps that end by 95%
    assert budget.kept_steps(step_s=1.5, **{**keep, "now_s": 3500.0}) == 1000  # no step fits: end now


def test_a_run_that_sped_up_again_gets_steps_back_up_to_the_plans_total():
    # shortened to 2,500 earlier; at 1.0 s a step it would now end at 2,520 s, before 90% of the budget
    keep = dict(budget_s=3600.0, now_s=1000.0, step=1000, total=2500, save_s=10.0, save_freq=1000)
    steps = budget.kept_steps(step_s=1.0, ceiling=4000, **keep)
    assert 2500 < steps < 4000
    assert 1000 + (steps - 1000) + (budget.checkpoints(steps, 1000) - 1) * 10 <= 3600 * (1 - budget.MARGIN)
    assert budget.kept_steps(step_s=0.5, ceiling=3000, **keep) == 3000  # never past the loop's end
    assert budget.kept_steps(step_s=0.5, ceiling=2500, **keep) == 2500  # at it already: kept
    assert budget.kept_steps(step_s=1.5, ceiling=4000, **keep) == 2500  # 3,270 s: inside the band, kept


def test_a_shortened_schedule_is_continuous_and_still_ends_at_its_floor():
    total, at, new_total = 1000, 400, 700

    def cosine(step):
        return 0.5 * (1 + math.cos(math.pi * min(step, total) / total))

    factor = budget.rest_of_schedule(cosine, at, total, new_total)
    assert [factor(s) for s in range(at + 1)] == [cosine(s) for s in range(at + 1)]
    values = [factor(s) for s in range(at, new_total + 50)]
    assert max(abs(b - a) for a, b in zip(values, values[1:])) < 0.01  # no jump where it was cut
    assert all(b <= a for a, b in zip(values, values[1:]))
    assert factor(new_total) == pytest.approx(cosine(total)) == factor(new_total + 10)


class _Clock:
    def __init__(self, now: float):
        self.now = now

    def __call__(self) -> float:
        return self.now


def _loop(
    first: int, total: int, save_freq: int, step_s, plan: dict, clock: _Clock, stop_at=None, on_change=None
):
    """LeRobot's training loop as train() runs it (update, step, should-save, save), on a clock that moves by
    `step_s(step)` a step and 1 s a checkpoint; returns the keeper's record, the saved steps and lr factors
    (the lr after each step). `first`: the step it resumes from, with LeRobot's schedule rebuilt for `total`;
    `stop_at`: the process dies after that step."""
    parameter = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.SGD([parameter], lr=1.0)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, total) / total))
    )
    for _ in range(first):  # the first part's steps
        optimizer.step()
        scheduler.step()
    saved, factors = [], []

    def update_policy(tracker, *args, lr_scheduler=None, **kwargs):
        clock.now += step_s(lr_scheduler.last_epoch)
        optimizer.step()
        lr_scheduler.step()
        factors.append(optimizer.param_groups[0]["lr"])
        return tracker, {}

    def save_checkpoint(step, **kwargs):
        clock.now += 1.0
        saved.append(step)

    with (
        train.TRAIN_UPDATE_POLICY.patched(update_policy),
        train.TRAIN_SAVE_CHECKPOINT.patched(save_checkpoint),
        train.keep_deadline(plan, first, clock=clock, on_change=on_change) as kept,
    ):
        step = first
        try:
            for _ in range(step, total):  # the loop's range is fixed when it starts, as in train()
                lerobot_train.update_policy(None, lr_scheduler=scheduler)
                step += 1
                if lerobot_train.should_save_checkpoint(step, save_freq, total):
                    lerobot_train.save_checkpoint(step=step)
                if step == stop_at:
                    break
        except train._RunEndedError:
            pass
    return kept, saved, factors


def _plan(steps: int, first: int, save_freq: int) -> dict:
    calibration = {"steps": first, "step_s": 0.05, "save_s": 1.0}
    return dict(
        budget_minutes=100 / 60,
        started_at=0.0,
        steps=steps,
        save_freq=save_freq,
        check_every=20,
        calibration=calibration,
    )


def test_a_run_as_fast_as_planned_runs_its_total():
    clock = _Clock(10.0)
    kept, saved, _ = _loop(100, 1000, 200, lambda step: 0.05, _plan(1000, 100, 200), clock)
    assert kept == {"steps": 1000, "changes": []} and saved == [200, 400, 600, 800, 1000]
    assert clock.now < 100 * (1 - budget.MARGIN)


def test_a_machine_that_slows_down_ends_the_run_early_within_the_budget():
    """Planned at 0.05 s a step (ends at 60 s of 100); from step 400 a step takes 0.15 s (the whole run: 116 s)."""
    clock = _Clock(10.0)
    kept, saved, factors = _loop(
        100, 1000, 200, lambda step: 0.05 if step < 400 else 0.15, _plan(1000, 100, 200), clock
    )
    assert 400 < kept["steps"] < 1000 and kept["changes"] and kept["changes"][0]["from"] == 1000
    assert saved[-1] == kept["steps"] and saved[:2] == [200, 400]  # the last step saved its checkpoint
    assert clock.now <= 100  # within the budget
    assert len(factors) == kept["steps"] - 100  # no step past the new end
    assert factors[-1] == pytest.approx(0.0, abs=1e-6)  # the lr decayed to the schedule's floor
    assert max(abs(b - a) for a, b in zip(factors, factors[1:])) < 0.02  # and never jumped


def test_a_slow_spell_is_given_back_when_the_pace_recovers():
    """Planned at 0.08 s a step (ends at 87 s of 100); steps 300-399 take 0.3 s (a noisy neighbour): the run is
    shortened while the spell lasts, then lengthened again as the pace recovers, and ends near the target."""
    clock = _Clock(10.0)
    kept, saved, factors = _loop(
        100, 1000, 200, lambda step: 0.3 if 300 <= step < 400 else 0.08, _plan(1000, 100, 200), clock
    )
    directions = [change["to"] > change["from"] for change in kept["changes"]]
    assert False in directions and True in directions  # shortened, then lengthened
    assert kept["steps"] < 1000 and saved[-1] == kept["steps"]
    assert 100 * (1 - 2 * budget.MARGIN) <= clock.now <= 100  # the budget used, and kept
    assert factors[-1] == pytest.approx(0.0, abs=1e-6)
    assert max(abs(b - a) for a, b in zip(factors, factors[1:])) < 0.02


def test_a_part_that_stops_after_a_replan_resumes_with_its_lr_and_its_deadline():
    """The machine slows from step 400 (the run is shortened), the process dies at step 700 after its
    checkpoint at 600, and is resumed from 600 (LeRobot rebuilds the plan's cosine): the changes recorded so
    far are replayed, so the lr goes on as it was, and the run still ends inside the budget, at the floor."""
    slow = lambda step: 0.05 if step < 400 else 0.15  # noqa: E731
    plan = _plan(1000, 100, 200)
    _, _, unbroken = _loop(100, 1000, 200, slow, dict(plan), _Clock(10.0))
    records = []
    clock = _Clock(10.0)
    kept, saved, before = _loop(
        100, 1000, 200, slow, dict(plan), clock, stop_at=700, on_change=records.append
    )
    assert saved == [200, 400, 600] and kept["changes"] and records[-1] == kept
    clock.now += 3.0  # the restart
    resumed_plan = {**plan, "kept": json.loads(json.dumps(records[-1]))}  # as budget.json holds it
    kept_again, saved_again, after = _loop(600, 1000, 200, slow, resumed_plan, clock)
    assert after[:40] == pytest.approx(before[500:540])  # the lr goes on where the checkpoint left it
    assert after[:40] == pytest.approx(unbroken[500:540])  # until its own first check
    assert kept_again["changes"][: len(kept["changes"])] == kept["changes"]
    assert saved_again[-1] == kept_again["steps"] and clock.now <= 100
    assert after[-1] == pytest.approx(0.0, abs=1e-6)
    assert max(abs(b - a) for a, b in zip(after, after[1:])) < 0.02


def test_a_resume_of_a_budgeted_run_is_read_from_its_checkpoint_folder(tmp_path):
    folder = tmp_path / "checkpoints" / "000600" / "pretrained_model"
    folder.mkdir(parents=True)
    (tmp_path / "checkpoints" / "last").symlink_to("000600")
    last = tmp_path / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    assert train.resumed_step(["x", f"--config_path={last}", "--resume=true"]) == 600
    with pytest.raises(BudgetError, match="checkpoints/last/pretrained_model"):
        train.resumed_step(["x", "--config_path=recipe.json", "--resume=true"])


def test_a_schedule_without_lr_factors_cannot_be_shortened():
    with pytest.raises(BudgetError, match="StepLR has none"):
        train._lambda_scheduler(
            SimpleNamespace(
                scheduler=torch.optim.lr_scheduler.StepLR(
                    torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0), step_size=10
                )
            )
        )
    assert train._lambda_scheduler(None) is None


def test_the_resumed_parts_flag_is_taken_off_before_lerobot_parses():
    argv, plan = train.pop_plan(["x", "--resume=true", "--budget_plan=/runs/a/budget.json"])
    assert argv == ["x", "--resume=true"] and plan == Path("/runs/a/budget.json")
    assert train.pop_plan(["x"]) == (["x"], None)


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
    assert record["kept"] == {"steps": 24, "changes": []} and record["steps_run"] == 24  # on pace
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


def test_a_slower_machine_ends_the_run_early_at_a_checkpoint_within_the_budget(tmp_path):
    """The resumed part of a budgeted run whose budget has all but gone (a machine far slower than its first
    steps said): LeRobot's loop ends at its first check, at a checkpoint that says so; budget.json has why."""
    output = tmp_path / "train"
    repo_id, root = EMBEDDED_REPO_IDS[KEYPOINTS], embedded_dataset_root(KEYPOINTS)
    run(train_command(repo_id, root, output, 12, cli="lerobot-pam-train", save_freq=12))
    held_back = {"save_freq": 10, "save_checkpoint_to_hub": False, "push_to_hub": False}
    train_config = train.hand_on(output, 12, 60, held_back)  # as the first part of a 60-step plan hands it on
    plan = {
        "budget_minutes": 1.0,
        "started_at": time.time() - 59,  # 59 s of the minute gone: no step past the first check fits
        "steps": 60,
        "save_freq": 10,
        "check_every": 6,
        "calibration": {"steps": 12, "step_s": 0.01, "save_s": 0.5},
    }
    (output / "budget.json").write_text(json.dumps(plan))
    resume = train.resume_command(train_config, output)
    result = run([*resume, f"--budget_plan={output / 'budget.json'}"])
    kept = json.loads((output / "budget.json").read_text())["kept"]
    assert kept["steps"] == 24 and [(c["at_step"], c["from"], c["to"]) for c in kept["changes"]] == [
        (24, 60, 24)
    ]  # the first check: 6 steps timed after the first 6 of the resumed part
    assert "ending at step 24" in result.stderr
    assert sorted(p.name for p in (output / "checkpoints").iterdir()) == [
        "000012",
        "000020",
        "000024",
        "last",
    ]
    final = json.loads((pretrained(output, 24) / "train_config.json").read_text())
    assert final["steps"] == 24  # a --resume=true from it has no step left
    step = json.loads((output / "checkpoints" / "last" / "training_state" / "training_step.json").read_text())
    assert step["step"] == 24
