"""A wall-clock budget for a training run: ``lerobot-pam-train --budget_minutes=60 ...``.

A recipe's step count fits its budget on one CPU and not on another (keypoint Push-T's 7,000 steps: 46
min with bf16 on an AMX Xeon, about 85 min in fp32 on an AVX2-only EPYC). With ``--budget_minutes`` the
run measures what a step costs on this machine, with this model, data and precision, and shortens the
schedule to what the budget buys:

1. **Calibrate**: the same command runs :data:`CALIBRATION_STEPS` steps in a temporary directory (no
   wandb, no hub, one checkpoint at its end), timed by LeRobot's own loop: the interval between two
   ``update_policy`` calls is one step (batch, processor, forward, backward, optimizer), and the one
   ``save_checkpoint`` call is a checkpoint. Its whole wall time holds everything a run pays once (data
   load, statistics, policy, ``torch.compile``).
2. **Choose**: the most steps, at most the command's ``--steps`` (the recipe's), rounded down to two
   significant digits, whose predicted end (:func:`predicted_s`) falls within the budget less
   :data:`MARGIN`, counted from the command's start (the calibration included).
3. **Run** the command with ``--steps`` set to that: the cosine decays over the steps that fit, instead
   of being cut off partway. ``budget.json`` in the output directory records the calibration, the choice,
   the prediction and when the run really ended.

The math here is pure (state passed in); ``lerobot_pam.train`` runs the calibration through LeRobot.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import asdict, dataclass

FLAG = "--budget_minutes"
CALIBRATION_STEPS = 30  # the calibration run's steps; the first third (compile, caches) is not timed
MARGIN = 0.05  # the run is planned to end by (1 - MARGIN) of the budget: shared machines are noisy


class BudgetError(ValueError):
    """A budget that cannot be kept, or a run it cannot be applied to; the message names the fix."""


@dataclass(frozen=True)
class Calibration:
    """What a short run of the same command measured on this machine."""

    steps: int  # optimizer steps it ran
    wall_s: float  # its whole run, from the call to its return: start-up, its steps, one checkpoint
    step_s: float  # median of its steady steps (one iteration of LeRobot's loop)
    save_s: float  # its one checkpoint save

    def as_dict(self) -> dict:
        return asdict(self)


def steady_step_s(call_times: list[float]) -> float:
    """Median interval between successive ``update_policy`` calls, leaving out the first third (compile)."""
    intervals = [b - a for a, b in zip(call_times, call_times[1:], strict=False)]
    if len(intervals) < 2:
        raise BudgetError(f"the calibration timed {len(call_times)} steps; it needs at least 3.")
    return statistics.median(intervals[len(intervals) // 3 :])


def checkpoints(steps: int, save_freq: int) -> int:
    """How many checkpoints LeRobot saves in a run of `steps`: every `save_freq` steps, and the last one."""
    return steps // save_freq + (1 if steps % save_freq else 0)


def predicted_s(calibration: Calibration, steps: int, save_freq: int) -> float:
    """A run of `steps` from start to return: the calibration's whole run, plus its steps' cost for the steps
    it did not take, plus its checkpoint's cost for the checkpoints it did not save."""
    more_steps = steps - calibration.steps
    more_saves = checkpoints(steps, save_freq) - 1
    return calibration.wall_s + more_steps * calibration.step_s + more_saves * calibration.save_s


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
    command's start, `spent_s` having gone already. Raises :class:`BudgetError` when not one step fits."""
    deadline_s = budget_s * (1 - MARGIN) - spent_s
    if predicted_s(calibration, ceiling, save_freq) <= deadline_s:
        return ceiling
    fits, too_many = 0, ceiling  # predicted_s grows with the steps: bisect for the last one that fits
    while too_many - fits > 1:
        middle = (fits + too_many) // 2
        if predicted_s(calibration, middle, save_freq) <= deadline_s:
            fits = middle
        else:
            too_many = middle
    steps = round_down(fits)
    if steps < 1:
        fixed_s = calibration.wall_s - calibration.steps * calibration.step_s
        raise BudgetError(
            f"{FLAG}={budget_s / 60:g} buys no training step: {spent_s:.0f} s have gone already, and a run's "
            f"start-up costs {fixed_s:.0f} s and a step {calibration.step_s:.3f} s here. "
            f"Raise {FLAG} (at least {minimum_minutes(spent_s, calibration, save_freq):g}) or leave it out."
        )
    return steps


def minimum_minutes(spent_s: float, calibration: Calibration, save_freq: int, steps: int = 100) -> float:
    """The budget, in whole minutes, that buys `steps` steps after `spent_s`."""
    return math.ceil((spent_s + predicted_s(calibration, steps, save_freq)) / (1 - MARGIN) / 60)


def parse_minutes(text: str) -> float:
    """The value of ``--budget_minutes``: a positive number of minutes."""
    try:
        minutes = float(text)
    except ValueError:
        minutes = float("nan")
    if not math.isfinite(minutes) or minutes <= 0:
        raise BudgetError(f"{FLAG}={text!r}: give the run's wall-clock budget in minutes, e.g. {FLAG}=60.")
    return minutes
