"""A wall-clock budget for a training run: ``lerobot-pam-train --budget_minutes=60 ...``.

A recipe's step count fits its budget on one CPU and not on another (keypoint Push-T's 7,000 steps: 46
min with bf16 on an AMX Xeon, about 85 min in fp32 on an AVX2-only EPYC). With ``--budget_minutes`` the
run measures what a step costs on this machine, with this model, data and precision, and sets the
schedule's length to what the budget buys:

1. **The first steps, timed**: the command runs its lr warm-up (:func:`first_steps`; the schedule does
   not depend on the total there) to a checkpoint in its own output directory, timed by LeRobot's own loop: the interval between two ``update_policy`` calls is one step
   (batch, processor, forward, backward, optimizer), the one ``save_checkpoint`` call a checkpoint.
2. **Choose**: the most steps, at most the command's ``--steps`` (the recipe's), rounded down to two
   significant digits, whose predicted end (:func:`predicted_rest_s`) falls within the budget less
   :data:`MARGIN`, counted from the command's start.
3. **Resume** from that checkpoint, in a fresh process, with ``--steps`` set to that: the cosine decays
   over the steps that fit instead of being cut off partway, and no step is thrown away. ``budget.json``
   in the output directory records the timing, the choice, the prediction and when the run really ended.
4. **Keep the deadline**: the resumed part checks its own pace as it runs (:func:`kept_steps`); where the
   machine slowed down enough that the total would end past the budget, it ends the run earlier, at a
   checkpoint, with the lr decayed over the steps that were left (:func:`rest_of_schedule`); where it sped
   up again, it gives back steps, up to the plan's total.

The math here is pure (state passed in); ``lerobot_pam.train`` runs the two parts through LeRobot.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import asdict, dataclass

FLAG = "--budget_minutes"
FIRST_STEPS = 100  # the timed first part where the warm-up's length is not known
MIN_FIRST_STEPS = 6  # the first third of the first part is not timed: the compile, the caches
MARGIN = 0.05  # the run is planned to end by (1 - MARGIN) of the budget: shared machines are noisy


class BudgetError(ValueError):
    """A budget that cannot be kept, or a run it cannot be applied to; the message names the fix."""


def first_steps(ceiling: int, warmup: int | None) -> int:
    """How many steps the timed first part runs: the whole lr warm-up (`warmup` steps; FIRST_STEPS where it is
    not known), at most half the command's `ceiling`. A long window times the steady step, not the first."""
    steps = min(warmup or FIRST_STEPS, ceiling // 2)
    if steps < MIN_FIRST_STEPS:
        raise BudgetError(
            f"--steps={ceiling} is too short to time ({MIN_FIRST_STEPS} steps, half the run, at least); "
            f"leave {FLAG} out."
        )
    return steps


@dataclass(frozen=True)
class Calibration:
    """What the first steps of the run measured on this machine."""

    steps: int  # optimizer steps of the timed first part
    launch_s: float  # the process's start to the first part's start (imports, the command line)
    wall_s: float  # the first part, from the call to its return: start-up, its steps, its checkpoint
    step_s: float  # mean of its steady steps (one iteration of LeRobot's loop)
    save_s: float  # its one checkpoint save

    @property
    def restart_s(self) -> float:
        """What the resumed process pays once: imports, data load, statistics, policy, compile."""
        return self.launch_s + self.wall_s - self.steps * self.step_s - self.save_s

    def as_dict(self) -> dict:
        return {**asdict(self), "restart_s": self.restart_s}


def steady_step_s(call_times: list[float]) -> float:
    """Mean interval between successive ``update_policy`` calls, leaving out the first third (compile, caches).
    The mean, not the median: a run's length is the sum of its steps, slow ones included."""
    intervals = [b - a for a, b in zip(call_times, call_times[1:], strict=False)]
    if len(intervals) < 2:
        raise BudgetError(f"the first part timed {len(call_times)} steps; it needs at least 3.")
    return statistics.fmean(intervals[len(intervals) // 3 :])


def checkpoints(steps: int, save_freq: int) -> int:
    """How many checkpoints LeRobot saves in a run of `steps`: every `save_freq` steps (none where it is not
    positive), and the last one."""
    if save_freq <= 0:
        return 1
    return steps // save_freq + (1 if steps % save_freq else 0)


def saved_by(step: int, save_freq: int) -> int:
    """The periodic checkpoints a run has saved by `step` (every `save_freq` steps; none where not positive)."""
    return step // save_freq if save_freq > 0 else 0


def predicted_rest_s(calibration: Calibration, steps: int, save_freq: int) -> float:
    """Seconds from the end of the first part to the end of a run of `steps`: one restart, the steps and the
    checkpoints (every `save_freq` steps and the last) the first part did not make."""
    more_steps = steps - calibration.steps
    more_saves = checkpoints(steps, save_freq) - saved_by(calibration.steps, save_freq)
    return calibration.restart_s + more_steps * calibration.step_s + more_saves * calibration.save_s


def minutes_for(steps: int, spent_s: float, calibration: Calibration, save_freq: int) -> int:
    """The least whole ``--budget_minutes`` a run of `steps` is planned to fit (MARGIN kept), `spent_s` having
    gone by the end of the first part: what to pass for a run the budget cut short."""
    return math.ceil((spent_s + predicted_rest_s(calibration, steps, save_freq)) / 60 / (1 - MARGIN))


def round_down(steps: int) -> int:
    """`steps` rounded down to two significant digits (4,637 -> 4,600; 537 -> 530; 53 -> 53)."""
    if steps < 100:
        return steps
    unit = 10 ** (len(str(steps)) - 2)
    return steps // unit * unit


def steps_within(
    budget_s: float, spent_s: float, calibration: Calibration, save_freq: int, ceiling: int
) -> int:
    """The most steps, at most `ceiling` and rounded down, that end within `budget_s` (less MARGIN) of the
    command's start, `spent_s` having gone by the end of the first part. Raises :class:`BudgetError` when the
    budget buys no step past the first part."""
    deadline_s = budget_s * (1 - MARGIN) - spent_s
    if predicted_rest_s(calibration, ceiling, save_freq) <= deadline_s:
        return ceiling
    # the rest grows with the steps: bisect for the last step count that fits
    fits, too_many = calibration.steps, ceiling
    while too_many - fits > 1:
        middle = (fits + too_many) // 2
        if predicted_rest_s(calibration, middle, save_freq) <= deadline_s:
            fits = middle
        else:
            too_many = middle
    steps = round_down(fits)
    if steps <= calibration.steps:
        least = minutes_for(10 * calibration.steps, spent_s, calibration, save_freq)
        raise BudgetError(
            f"{FLAG}={budget_s / 60:g} buys no step past the first {calibration.steps}: {spent_s:.0f} s have "
            f"gone, a restart costs {calibration.restart_s:.0f} s and a step {calibration.step_s:.3f} s here. "
            f"Raise {FLAG} (at least {least} for {10 * calibration.steps:,} steps), or leave it out."
        )
    return steps


def parse_minutes(text: str) -> float:
    """The value of ``--budget_minutes``: a positive number of minutes."""
    try:
        minutes = float(text)
    except ValueError:
        minutes = float("nan")
    if not math.isfinite(minutes) or minutes <= 0:
        raise BudgetError(f"{FLAG}={text!r}: give the run's wall-clock budget in minutes, e.g. {FLAG}=60.")
    return minutes


# ── keeping the deadline while the rest runs ───────────────────────────────────────────────────────────
# A plan made from the first steps cannot see the machine's pace change later (a shared VM's steps drift by
# a third within an hour). The resumed part checks its own pace every `check_every` steps; where the
# current total would end outside a band around the plan's target (past the budget less MARGIN / 2, or
# before the budget less 2 MARGIN), it re-plans to the steps that end by the budget less MARGIN, at most
# the plan's total (LeRobot's loop runs to that), and decays the lr over the steps left.

WINDOW = (
    200  # the pace is the mean of the last WINDOW steps: recent enough to see a slowdown, long enough to hold
)


def check_every(first: int) -> int:
    """How often (steps) the resumed part checks its pace: every 100 steps, sooner in a short run (a fifth of
    its timed first part, at least MIN_FIRST_STEPS)."""
    return max(MIN_FIRST_STEPS, min(100, first // 5))


def recent_step_s(step_seconds: list[float], window: int = WINDOW) -> float:
    """Mean of the last `window` step times (seconds; checkpoint saves taken out)."""
    if not step_seconds:
        raise BudgetError("no step timed yet")
    return statistics.fmean(step_seconds[-window:])


def kept_steps(
    budget_s: float,
    now_s: float,
    step: int,
    total: int,
    step_s: float,
    save_s: float,
    save_freq: int,
    ceiling: int,
) -> int:
    """The total a run at `step` of `total` keeps, `now_s` after the command's start, at `step_s` a step and
    `save_s` a checkpoint: `total` where it ends between the budget less 2 MARGIN and the budget less
    MARGIN / 2; else the most steps, at most `ceiling`, that end by the budget less MARGIN (`step`, stop now,
    where none does)."""

    def end_s(steps: int) -> float:
        saves = checkpoints(steps, save_freq) - saved_by(step, save_freq)
        return now_s + (steps - step) * step_s + saves * save_s

    if budget_s * (1 - 2 * MARGIN) <= end_s(total) <= budget_s * (1 - MARGIN / 2) or (
        total >= ceiling and end_s(total) <= budget_s * (1 - MARGIN / 2)
    ):
        return total
    if end_s(ceiling) <= budget_s * (1 - MARGIN):
        return ceiling
    fits, too_many = step, ceiling
    while too_many - fits > 1:
        middle = (fits + too_many) // 2
        if end_s(middle) <= budget_s * (1 - MARGIN):
            fits = middle
        else:
            too_many = middle
    return fits


def rest_of_schedule(lr_lambda, at: int, total: int, new_total: int):
    """`lr_lambda` (LambdaLR's factor of the step) for a run re-planned at step `at` from `total` steps to
    `new_total` (fewer or more): unchanged before `at`, then a half cosine from its factor at `at` to its
    factor at `total` (the schedule's floor) over the `new_total - at` steps left: the lr stays continuous
    and still ends at the floor."""
    start, floor, span = lr_lambda(at), lr_lambda(total), new_total - at

    def factor(step: int) -> float:
        if step <= at:
            return lr_lambda(step)
        done = min(step - at, span) / span if span > 0 else 1.0
        return floor + (start - floor) * 0.5 * (1 + math.cos(math.pi * done))

    return factor
