"""Parallel test runs (pytest-xdist): the cores are shared out between the workers.

pyproject runs the suite with `-n logical --dist loadfile`: one worker per logical CPU, each test
file on one worker (so a module-scoped fixture, such as a trained checkpoint, is built once). Most
of the suite's time is LeRobot CLIs run as subprocesses, so every worker and the subprocesses it
starts get cores // workers torch threads: two workers on 2 cores run one thread each instead of
four threads fighting over two cores. An OMP_NUM_THREADS set by the user wins. `-n 0` runs serially.
"""

from __future__ import annotations

import os

import pytest

from lerobot_pam.scheduling import kept_scheduling


def pytest_configure(config):
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers <= 1 or "OMP_NUM_THREADS" in os.environ:
        return
    threads = str(max(1, (os.cpu_count() or 1) // workers))
    os.environ["OMP_NUM_THREADS"] = threads  # inherited by the CLIs the tests start
    os.environ["MKL_NUM_THREADS"] = threads
    import torch

    torch.set_num_threads(int(threads))


@pytest.fixture(autouse=True)
def _no_training_run_left_over():
    """A test that calls lerobot-pam-train's dataset factory hands PAM a run's config: let go of it after."""
    yield
    from lerobot_pam.run_context import release

    release()


@pytest.fixture(autouse=True)
def _kept_scheduling():
    """A test that writes a dataset through LeRobot itself, run as root, leaves its worker at SCHED_FIFO 99
    (SVT-AV1: lerobot_pam.scheduling), which every CLI a later test starts would inherit: put it back."""
    with kept_scheduling():
        yield
