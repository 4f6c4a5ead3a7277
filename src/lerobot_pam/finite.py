"""Finiteness guards: NaN / inf in training data is an error at set-up, naming where it is, and a
non-finite gradient stops training before the optimizer step (:func:`guard_optimizer_steps`).

`check_dataset_finite(meta, columns, episodes)` reads the dataset's parquet files with pyarrow
(images and videos are not parquet numbers and are never read) and raises one `ValueError`
listing, per bad column, how many values and frames are non-finite and the episode and
`frame_index` of the first one. `check_training_data_finite(config, meta)` picks the columns a
policy trains on (its input features and `action`) and the episodes it trains on.
"""

from __future__ import annotations

import weakref
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
from torch.optim.optimizer import register_optimizer_step_pre_hook

NON_NUMERIC_DTYPES = ("image", "video", "string")


@dataclass
class NonFinite:
    """Non-finite values of one column: counts and the first offending frame."""

    column: str
    values: int
    frames: int
    episode: int
    frame_index: int
    first_value: float

    def describe(self) -> str:
        return (
            f"column {self.column!r}: {self.values} non-finite value(s) in {self.frames} frame(s); "
            f"first at episode {self.episode}, frame_index {self.frame_index} (value {self.first_value})"
        )


def training_columns(config: Any, meta: Any) -> list[str]:
    """Numeric parquet columns the policy reads: its input features and outputs (`action`)."""
    features = meta.features
    names = [*config.input_features, *config.output_features]
    return [
        name for name in names if name in features and features[name].get("dtype") not in NON_NUMERIC_DTYPES
    ]


def check_training_data_finite(config: Any, meta: Any) -> None:
    """Raise if a column `config` trains on holds NaN/inf in the episodes trained on."""
    episodes = getattr(meta, "training_episodes", None)
    check_dataset_finite(
        meta.root, training_columns(config, meta), episodes if isinstance(episodes, list) else None
    )


def check_dataset_finite(
    root: str | Path, columns: Sequence[str], episodes: Iterable[int] | None = None
) -> None:
    """Raise ValueError naming every column of `columns` that holds NaN or inf (in `episodes`)."""
    files = sorted((Path(root) / "data").glob("**/*.parquet"))
    if not columns or not files:
        return
    keep = None if episodes is None else pa.array(sorted({int(e) for e in episodes}), pa.int64())
    found: dict[str, NonFinite] = {}
    for path in files:
        present = set(pq.read_schema(path).names)
        wanted = [c for c in columns if c in present]
        if not wanted:
            continue
        table = pq.read_table(path, columns=[*wanted, "episode_index", "frame_index"])
        if keep is not None:
            table = table.filter(pc.is_in(table["episode_index"].cast(pa.int64()), value_set=keep))
        for column in wanted:
            _merge(found, column, _scan(table, column))
    if found:
        listing = "\n  ".join(bad.describe() for bad in found.values())
        raise ValueError(
            f"The dataset at {root} holds NaN/inf in data the policy trains on:\n  {listing}\n"
            "Training on it gives a NaN loss and a useless checkpoint. Repair those frames, or leave the "
            "affected episodes out: lerobot-pam-train --dataset.episodes=[...] (plain lerobot-train refuses an "
            "episode subset for PAM)."
        )


def _scan(table: pa.Table, column: str) -> NonFinite | None:
    """Non-finite values of one (scalar or list-valued) float column of `table`."""
    array = table[column].combine_chunks()
    parents = np.arange(len(array))
    while (
        pa.types.is_list(array.type)
        or pa.types.is_fixed_size_list(array.type)
        or pa.types.is_large_list(array.type)
    ):
        parents = parents[np.asarray(pc.list_parent_indices(array))]
        array = pc.list_flatten(array)
    if not pa.types.is_floating(array.type):
        return None  # integers and booleans cannot be NaN
    values = array.to_numpy(zero_copy_only=False)  # nulls read as NaN: missing counts as non-finite
    bad = ~np.isfinite(values)
    if not bad.any():
        return None
    rows = parents[bad]  # row of each non-finite value
    first = int(np.argmax(bad))
    row = int(parents[first])
    return NonFinite(
        column=column,
        values=int(bad.sum()),
        frames=int(np.unique(rows).size),
        episode=int(table["episode_index"][row].as_py()),
        frame_index=int(table["frame_index"][row].as_py()),
        first_value=float(values[first]),
    )


def _merge(found: dict[str, NonFinite], column: str, bad: NonFinite | None) -> None:
    """Accumulate counts across parquet files, keeping the first occurrence."""
    if bad is None:
        return
    if column not in found:
        found[column] = bad
        return
    found[column].values += bad.values
    found[column].frames += bad.frames


# ----------------------------------------------------------------------------- gradients

GUARD_ATTRIBUTE = "_pam_gradient_guard"  # on each guarded parameter: its GuardTag
_HOOK: list = []  # the one global optimizer step pre-hook, once installed


class GuardTag:
    """What a guarded parameter carries: its state-dict name and a weak reference to its policy (for the
    step number in the error). It pickles and deep-copies with the policy (`torch.save(policy)`,
    spawned workers): the reference is stored as the policy itself, which pickle keeps once, and made
    weak again on load."""

    __slots__ = ("name", "policy")

    def __init__(self, policy: torch.nn.Module | None, name: str):
        self.name = name
        self.policy = weakref.ref(policy) if policy is not None else _no_policy

    def __getstate__(self) -> dict:
        return {"name": self.name, "policy": self.policy()}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["policy"], state["name"])


def _no_policy() -> None:
    return None


def guard_optimizer_steps(policy: torch.nn.Module) -> None:
    """Make any optimizer step over `policy.model`'s parameters refuse non-finite gradients.

    A finite loss can still give NaN/inf gradients (an overflow in backward); gradient clipping
    then turns every gradient NaN and the optimizer writes NaN weights, caught only when the
    checkpoint is loaded. LeRobot's trainer owns the optimizer, so the check is a global
    optimizer step pre-hook (installed once per process, on the first training forward) that
    acts only on optimizers holding parameters tagged here. It raises before the step, so the
    weights, the EMA and every checkpoint keep their last finite values.
    """
    for name, parameter in policy.model.named_parameters():
        if getattr(parameter, GUARD_ATTRIBUTE, None) is None:
            setattr(parameter, GUARD_ATTRIBUTE, GuardTag(policy, f"model.{name}"))  # its state-dict name
    if not _HOOK:
        _HOOK.append(register_optimizer_step_pre_hook(_refuse_non_finite_gradients))


def _refuse_non_finite_gradients(optimizer: torch.optim.Optimizer, args, kwargs) -> None:
    guarded = [
        (getattr(p, GUARD_ATTRIBUTE), p.grad)
        for group in optimizer.param_groups
        for p in group["params"]
        if p.grad is not None and getattr(p, GUARD_ATTRIBUTE, None) is not None
    ]
    if not guarded:
        return
    finite = torch.stack([grad.isfinite().all() for _, grad in guarded])  # (P,)
    if bool(finite.all()):
        return
    bad = [tag.name for (tag, _), ok in zip(guarded, finite.tolist(), strict=True) if not ok]
    policy = guarded[0][0].policy()
    step = int(policy.ema_step) + 1 if policy is not None and hasattr(policy, "ema_step") else "?"
    raise FloatingPointError(
        f"PAM's gradients went non-finite at training step {step}: the loss was finite, but NaN/inf in "
        f"{len(bad)} of {len(guarded)} parameter gradients (e.g. {bad[:3]}). Training stopped before the "
        "optimizer step, so the weights and every checkpoint stay finite. Lower --policy.optimizer_lr, train "
        "with --policy.use_amp=false if it was on, or resume from the last good checkpoint."
    )
