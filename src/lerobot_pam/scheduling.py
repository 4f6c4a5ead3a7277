"""The caller's CPU scheduling, kept across LeRobot's video encoding.

LeRobot encodes dataset videos with SVT-AV1 (``libsvtav1``). Run as root (a container, a robot's own
computer), SVT-AV1 raises the process's main thread to SCHED_FIFO priority 99 and never lowers it: every
process started from it afterwards inherits real-time priority, and one busy thread of theirs then holds a
core against everything else, the kernel's own work aside (seen here: a policy server's threads starved a
two-core machine for 17 minutes). ``kept_scheduling`` puts the main thread's policy and priority back as
they were when the block began.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def kept_scheduling() -> Iterator[None]:
    """Restore the main thread's scheduling policy and priority on leaving the block (tid = pid: SVT-AV1
    sets the process's, whichever thread encodes)."""
    pid = os.getpid()
    policy, param = os.sched_getscheduler(pid), os.sched_getparam(pid)
    try:
        yield
    finally:
        if (os.sched_getscheduler(pid), os.sched_getparam(pid)) != (policy, param):
            os.sched_setscheduler(pid, policy, param)
