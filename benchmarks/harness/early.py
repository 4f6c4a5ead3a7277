"""Evaluating a run's saved checkpoints while it trains, so the curve grows with the run.

Two drivers use it, with two ways to make room for an evaluation:
- runs side by side, one core each (`bench_aloha_state.py`): an evaluation takes a core another run has
  freed (`free_core`), and waits while every core trains;
- one run owning every core (`pusht_image.py`): the training is paused while the checkpoint is evaluated
  (`harness.pause.paused`, the pause kept out of its wall times), so a session that ends mid-run has
  the curve so far on record.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path

from lerobot.utils.constants import LAST_CHECKPOINT_LINK

from .runs import checkpoint_dir

POLL_S = 20.0  # how often a run in training is looked at for a saved checkpoint to evaluate


class EarlyEvaluations:
    """While a run trains, evaluate its saved curve checkpoints whenever `hold()` makes room.

    `saved(step)` says the checkpoint's files are complete (`checkpoint_saved`).
    `hold()` returns a context manager to evaluate inside (a free core, or the training paused), or
    None when there is no room now. Leaving the block waits for the evaluation in flight, so none runs
    twice; what is left is evaluated after training. An error (of an evaluation, or of `saved`) is raised
    again on leaving (training goes on meanwhile)."""

    def __init__(
        self,
        steps: list[int],
        saved: Callable[[int], bool],
        evaluate: Callable[[int], object],
        hold: Callable[[], AbstractContextManager | None],
        poll_s: float | None = None,
    ):
        self.pending, self.saved, self.evaluate, self.hold = list(steps), saved, evaluate, hold
        self.poll_s = POLL_S if poll_s is None else poll_s
        self.stop, self.thread = threading.Event(), threading.Thread(target=self._loop, daemon=True)
        self.error: BaseException | None = None

    def __enter__(self) -> EarlyEvaluations:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()
        if self.error is not None and exc[0] is None:
            raise self.error

    def _loop(self) -> None:
        try:
            while self.pending and not self.stop.wait(self.poll_s):
                self._evaluate_ready()
        except BaseException as error:  # raised again when the training ends
            self.error = error

    def _evaluate_ready(self) -> None:
        """Evaluate the saved checkpoints, one at a time, while `hold()` gives room."""
        ready = [step for step in self.pending if self.saved(step)]
        while ready and not self.stop.is_set():
            room = self.hold()
            if room is None:
                return
            step = ready.pop(0)
            with room:
                self.evaluate(step)
            self.pending.remove(step)


def free_core(cores: threading.Semaphore) -> Callable[[], AbstractContextManager | None]:
    """A `hold` for runs side by side: one of `cores` when one is free now (released after), else None."""

    @contextmanager
    def holding():
        try:
            yield
        finally:
            cores.release()

    def hold() -> AbstractContextManager | None:
        return holding() if cores.acquire(blocking=False) else None

    return hold


def checkpoint_saved(run_dir: Path, step: int) -> bool:
    """Whether LeRobot has finished writing `run_dir`'s checkpoint of `step`: `lerobot_train.py` points
    `checkpoints/last` at a checkpoint only after `save_checkpoint` wrote it, so `step` is complete once `last`
    names it or a later step (a resumed run's `last` names the checkpoint it resumed from)."""
    try:
        newest = Path(os.readlink(run_dir / "checkpoints" / LAST_CHECKPOINT_LINK)).name
    except OSError:  # no `last` yet, or LeRobot between unlinking it and linking it again: not now
        return False
    return newest.isdigit() and int(newest) >= step and checkpoint_dir(run_dir, step).is_dir()
