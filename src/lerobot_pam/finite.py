"""Finiteness guards: NaN / inf in training data is an error at set-up, naming where it is.

`check_dataset_finite(meta, columns, episodes)` reads the dataset's parquet files with pyarrow
(images and videos are not parquet numbers and are never read) and raises one `ValueError`
listing, per bad column, how many values and frames are non-finite and the episode and
`frame_index` of the first one. `check_training_data_finite(config, meta)` picks the columns a
policy trains on (its input features and `action`) and the episodes it trains on.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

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
    return [name for name in names if name in features and features[name].get("dtype") not in NON_NUMERIC_DTYPES]


def check_training_data_finite(config: Any, meta: Any) -> None:
    """Raise if a column `config` trains on holds NaN/inf in the episodes trained on."""
    episodes = getattr(meta, "training_episodes", None)
    check_dataset_finite(meta.root, training_columns(config, meta), episodes if isinstance(episodes, list) else None)


def check_dataset_finite(root: str | Path, columns: Sequence[str], episodes: Iterable[int] | None = None) -> None:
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
            "affected episodes out (--dataset.episodes=[...])."
        )


def _scan(table: pa.Table, column: str) -> NonFinite | None:
    """Non-finite values of one (scalar or list-valued) float column of `table`."""
    array = table[column].combine_chunks()
    parents = np.arange(len(array))
    while pa.types.is_list(array.type) or pa.types.is_fixed_size_list(array.type) or pa.types.is_large_list(array.type):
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
