"""kept_scheduling: the main thread's policy and priority come back after a library changes them."""

from __future__ import annotations

import os
import threading

import pytest

from lerobot_pam.scheduling import kept_scheduling


def scheduling() -> tuple[int, os.sched_param]:
    return os.sched_getscheduler(os.getpid()), os.sched_getparam(os.getpid())


def test_the_policy_a_library_set_inside_the_block_is_undone_after_it():
    before = scheduling()
    with kept_scheduling():
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))  # allowed without root, as FIFO is not
        assert scheduling()[0] == os.SCHED_BATCH
    assert scheduling() == before


def test_the_main_threads_policy_is_restored_when_another_thread_changed_it():
    """SVT-AV1 sets the process's (the main thread's) policy, whichever thread encodes."""
    before = scheduling()
    with kept_scheduling():
        thread = threading.Thread(
            target=os.sched_setscheduler, args=(os.getpid(), os.SCHED_BATCH, os.sched_param(0))
        )
        thread.start()
        thread.join()
        assert scheduling()[0] == os.SCHED_BATCH
    assert scheduling() == before


def test_an_error_inside_the_block_still_restores_and_propagates():
    before = scheduling()
    with pytest.raises(RuntimeError, match="encoder failed"), kept_scheduling():
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
        raise RuntimeError("encoder failed")
    assert scheduling() == before
