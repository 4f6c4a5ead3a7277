"""Checks that the training processes agree, where ``accelerate launch`` runs one per device.

Under accelerate every process (rank) runs LeRobot's whole ``train()``: it builds its own dataset,
policy and processors, so each rank fits PAM's sketch statistics itself from the same data
(deterministic, no broadcast to wait for). LeRobot all-reduces the training metrics by position in
a list of keys, so the ranks must also log the same keys. Both are cheap to check once, and a rank
that disagrees would train on other targets or mix up the logged losses without a word; so
:func:`require_same_on_every_rank` compares them across ranks and raises. Outside a multi-process
run it does nothing.
"""

from __future__ import annotations

import hashlib
import logging
from typing import Any

import torch


def world_size() -> int:
    """The number of training processes (1 without an initialized torch.distributed group)."""
    distributed = torch.distributed
    return distributed.get_world_size() if distributed.is_available() and distributed.is_initialized() else 1


def digest(*tensors: torch.Tensor | float | None) -> str:
    """A short sha256 of the values (bytes of each tensor, repr of each number): equal iff bitwise equal."""
    hasher = hashlib.sha256()
    for value in tensors:
        if isinstance(value, torch.Tensor):
            hasher.update(value.detach().cpu().contiguous().numpy().tobytes())
        else:
            hasher.update(repr(value).encode())
    return hasher.hexdigest()[:16]


def require_same_on_every_rank(what: str, value: Any) -> int:
    """Raise unless `value` (picklable, compared with ==) is equal on every rank; return the rank count.

    A collective: every rank must call it at the same point of the run (set-up, the first step).
    """
    size = world_size()
    if size == 1:
        return 1
    values: list[Any] = [None] * size
    torch.distributed.all_gather_object(values, value)
    differ = {rank: other for rank, other in enumerate(values) if other != values[0]}
    if differ:
        raise RuntimeError(
            f"{what} differ across the {size} training processes: rank 0 has {values[0]!r}, "
            + ", ".join(f"rank {rank} has {other!r}" for rank, other in differ.items())
            + ". Every rank must read the same dataset (same --dataset.root on every machine) and run the "
            "same lerobot-pam and LeRobot versions."
        )
    if torch.distributed.get_rank() == 0:
        logging.getLogger("lerobot_pam").info(f"{what}: identical on all {size} ranks ({values[0]}).")
    return size
