"""A LeRobotDataset whose numeric columns live in memory as torch tensors.

LeRobot 0.6.1's reader (``DatasetReader.get_item``) answers each sample with one ``datasets`` row
query plus one column query per delta-timestamp key (``hf_dataset[key][indices]``), and every
query deep-copies the dataset's ``Features``: ~3.8 ms a sample on keypoint Push-T, which makes the
reader, not the model, set the pace of training.

``FastLeRobotDataset`` is a drop-in subclass (same constructor, same ``meta``, ``episodes``,
``num_frames``, ``absolute_to_relative_idx``, ``hf_dataset``, ... as ``LeRobotDataset``). On the
first item or batch it reads the numeric columns once (``with_format("numpy")``) and keeps them as
tensors (a dataset constructed and never read holds none); a batch of samples is then gathered
with one indexing step per key, and delta-timestamp windows are clamped to the episode bounds and
padded exactly as ``DatasetReader._get_query_indices`` does (an out-of-episode step repeats the
edge frame and is flagged in ``<key>_is_pad``).

Video frames are decoded once too when they fit in memory: every RGB frame of the loaded
episodes, as uint8, at most ``LEROBOT_PAM_FRAME_CACHE_GB`` (default 4 GiB; 0 turns it off). They
are decoded by LeRobot's own ``decode_video_frames`` at the timestamps ``DatasetReader._query_videos``
would ask for, so an item holds the same frames; a batch then costs an indexing step instead of
a video seek per sample (the full 96 x 96 Push-T port: 709 MB, ~80 ms a batch of 64 saved).
Larger datasets, and depth videos, are decoded per item by ``DatasetReader._query_videos``.
Everything else it does not hold as a tensor goes through LeRobot's own code: parquet images and
language columns are read from ``hf_dataset``, then image transforms, depth units and ``task``
follow ``DatasetReader.get_item``. Items equal ``LeRobotDataset``'s key by key (same
keys, order, dtypes, shapes and values); ``tests/test_fast_dataset.py`` checks it. The reader's
internals read here are seams of :mod:`lerobot_pam.seams` (``READER_SEAMS``, ``DECODE_VIDEO_FRAMES``),
checked once when the tensors are built: a later LeRobot without one is an error naming it.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass

import numpy as np
import torch
from lerobot.configs import DEPTH_METER_UNIT
from lerobot.datasets.depth_utils import MM_PER_METRE
from lerobot.datasets.language import is_language_column
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from tqdm import tqdm

from lerobot_pam.seams import DATASET_READER, DECODE_VIDEO_FRAMES, READER_SEAMS

NON_NUMERIC_DTYPES = ("image", "video", "string", "language")
FRAME_CACHE_ENV = "LEROBOT_PAM_FRAME_CACHE_GB"  # decoded-frame budget in GiB; 0: decode per item
FRAME_CACHE_DEFAULT_GB = 4.0


def frame_cache_bytes() -> int:
    """The decoded-frame budget from LEROBOT_PAM_FRAME_CACHE_GB (GiB), default 4; a bad value raises."""
    text = os.environ.get(FRAME_CACHE_ENV, str(FRAME_CACHE_DEFAULT_GB))
    try:
        gib = float(text)
    except ValueError:
        raise ValueError(
            f"{FRAME_CACHE_ENV}={text!r} is not a number of GiB; set it to e.g. 4, or 0 to decode per item."
        ) from None
    if not gib >= 0:
        raise ValueError(f"{FRAME_CACHE_ENV}={text!r} must be >= 0 (0 decodes per item).")
    return int(gib * 2**30)


def numeric_keys(dataset: LeRobotDataset) -> list[str]:
    """Parquet columns of numeric features (not images, videos or text), in column order."""
    return [
        key
        for key in dataset.hf_dataset.column_names
        if not is_language_column(key)
        and key in dataset.meta.features
        and dataset.meta.features[key]["dtype"] not in NON_NUMERIC_DTYPES
    ]


def torch_dtype_like_lerobot(dtype: np.dtype) -> torch.dtype:
    """The dtype LeRobot's ``hf_transform_to_torch`` gives a column (``torch.tensor`` of Python
    scalars): floats -> the default float dtype, integers -> int64, booleans -> bool."""
    if dtype.kind == "f":
        return torch.get_default_dtype()
    if dtype.kind in "iu":
        return torch.int64
    if dtype.kind == "b":
        return torch.bool
    raise TypeError(f"column dtype {dtype} is not numeric")


@dataclass(frozen=True)
class ColumnTensors:
    """What ``FastLeRobotDataset`` serves items from, built from ``hf_dataset`` and ``meta``."""

    column_names: list[str]  # hf_dataset's columns, in order (an item's key order)
    columns: dict[str, torch.Tensor]  # numeric key -> (N, ...), one row per loaded frame
    hf_only_keys: list[str]  # columns not held as tensors (parquet images, text): read via hf_dataset
    episode_from: torch.Tensor  # (E,) first absolute index of each episode
    episode_to: torch.Tensor  # (E,) exclusive end absolute index of each episode
    row_of_index: torch.Tensor | None  # (max index + 1,) absolute index -> row, -1: not loaded; None: same
    offsets: dict[str, torch.Tensor]  # delta-timestamp key -> (n,) frame offsets
    task_names: list[str]  # task_index -> task
    frames: dict[str, torch.Tensor]  # RGB video key -> (N, C, H, W) uint8, one per loaded row; {}: per item


class FastLeRobotDataset(LeRobotDataset):
    """``LeRobotDataset`` serving the same items from numeric columns held as tensors.

    The tensors are built on first use (the first item or batch, or :meth:`load_tensors`), so a
    dataset that is constructed and dropped, as LeRobot's ``make_train_eval_datasets`` drops its
    full dataset under ``--dataset.eval_split``, costs what a ``LeRobotDataset`` costs.
    """

    def __init__(self, *args, **kwargs):
        self._tensors: ColumnTensors | None = None
        super().__init__(*args, **kwargs)

    @property
    def tensors_loaded(self) -> bool:
        """Whether the in-memory tensors have been built."""
        return getattr(self, "_tensors", None) is not None

    def load_tensors(self) -> ColumnTensors:
        """The in-memory tensors, read from ``hf_dataset`` now if not yet built.

        Calling it before a ``DataLoader`` forks its workers (``--dataloader_multiprocessing_context=fork``)
        lets them share one copy instead of each building its own on its first batch.
        """
        if not self.tensors_loaded:
            self._tensors = self._build_tensors()
        return self._tensors

    @property
    def _columns(self) -> dict[str, torch.Tensor]:
        """Numeric key -> (N, ...) column tensor (builds the tensors if needed)."""
        return self.load_tensors().columns

    def _build_tensors(self) -> ColumnTensors:
        hf_dataset = self.hf_dataset  # creates the reader where LeRobot made it lazily
        reader = DATASET_READER.of(self)
        for seam in READER_SEAMS:  # the reader's internals read here and per item: a missing one is named now
            seam.of(reader)
        column_names = list(hf_dataset.column_names)
        columns = self._numeric_columns(hf_dataset)  # key -> (N, ...)
        for key in ("index", "episode_index", "timestamp", "task_index"):
            if key not in columns:
                raise ValueError(f"{self.repo_id}: column {key!r} is missing or not numeric; it is required.")
        episodes = self.meta.episodes
        episode_to = torch.as_tensor(np.asarray(episodes["dataset_to_index"]), dtype=torch.long)  # (E,)
        delta_indices = self.reader.delta_indices or {}
        return ColumnTensors(
            column_names=column_names,
            columns=columns,
            hf_only_keys=[key for key in column_names if key not in columns],
            episode_from=torch.as_tensor(np.asarray(episodes["dataset_from_index"]), dtype=torch.long),
            episode_to=episode_to,
            row_of_index=self._row_lookup(columns["index"], episode_to),
            offsets={key: torch.tensor(deltas, dtype=torch.long) for key, deltas in delta_indices.items()},
            task_names=list(self.meta.tasks.index) if self.meta.tasks is not None else [],
            frames=self._decoded_frames(columns),
        )

    def _decoded_frames(self, columns: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Every frame of the RGB videos as uint8 (N, C, H, W), row-aligned; {} when over the budget.

        Each episode is one ``decode_video_frames`` call at the timestamps ``_query_videos`` shifts
        by the episode's ``from_timestamp``, with the reader's backend and tolerance.
        """
        keys = list(self.meta.video_keys)
        if not keys or any(key in self.meta.depth_keys for key in keys):
            return {}
        num_rows = len(columns["index"])
        need = num_rows * sum(math.prod(self.meta.features[key]["shape"]) for key in keys)
        budget = frame_cache_bytes()
        if need > budget:
            if budget > 0:
                logging.info(
                    f"FastLeRobotDataset: {need / 2**30:.1f} GiB of decoded frames exceed {FRAME_CACHE_ENV}="
                    f"{budget / 2**30:g}; decoding video per item."
                )
            return {}
        order = torch.argsort(columns["episode_index"], stable=True)  # (N,) rows grouped by episode
        episodes, counts = torch.unique_consecutive(columns["episode_index"][order], return_counts=True)
        groups = list(zip(episodes.tolist(), order.split(counts.tolist())))  # (episode, its rows (T,))
        frames: dict[str, torch.Tensor] = {}
        for key in keys:
            decoded = [
                self._decode_episode(key, episode, columns["timestamp"][rows].tolist())  # (T, C, H, W)
                for episode, rows in tqdm(groups, desc=f"decoding {key}", leave=False)
            ]
            frames[key] = torch.empty((num_rows, *decoded[0].shape[1:]), dtype=torch.uint8)
            frames[key][order] = torch.cat(decoded)
        return frames

    def _decode_episode(self, key: str, episode: int, timestamps: list[float]) -> torch.Tensor:
        """uint8 frames (T, C, H, W) of `key` at episode-relative `timestamps`, as ``_query_videos`` decodes."""
        reader, ep = self.reader, self.meta.episodes[episode]
        from_timestamp = ep[f"videos/{key}/from_timestamp"]
        return DECODE_VIDEO_FRAMES.resolve()(
            self.root / self.meta.get_video_file_path(episode, key),
            [from_timestamp + ts for ts in timestamps],
            reader._tolerance_s,
            reader._video_backend,
            return_uint8=True,
        )

    def _numeric_columns(self, hf_dataset) -> dict[str, torch.Tensor]:
        candidates = numeric_keys(self)
        arrays = hf_dataset.with_format("numpy", columns=candidates)[:] if candidates else {}
        columns = {}
        for key in candidates:
            array = arrays[key]
            if isinstance(array, np.ndarray) and array.dtype.kind in "biuf" and len(array) == len(hf_dataset):
                tensor = torch.from_numpy(np.ascontiguousarray(array))  # (N, ...)
                columns[key] = tensor.to(torch_dtype_like_lerobot(array.dtype))
        return columns

    def _row_lookup(self, index: torch.Tensor, episode_to: torch.Tensor) -> torch.Tensor | None:
        """Dense absolute-index -> row table mirroring ``absolute_to_relative_idx`` (-1: not loaded).

        ``index``: (N,) absolute index of each row; ``episode_to``: (E,) episode ends.
        """
        if self.absolute_to_relative_idx is None:
            return None
        size = int(max(index.max().item() + 1, episode_to.max().item())) if len(index) else 0
        lookup = torch.full((size,), -1, dtype=torch.long)
        lookup[index] = torch.arange(len(index))
        return lookup

    # ── reading ───────────────────────────────────────────────────────────────────────────────

    def __getitem__(self, idx):
        if self.writer is not None:  # recording or write-mode arguments: LeRobot's reader
            return super().__getitem__(idx)
        if isinstance(idx, slice):
            return self.__getitems__(list(range(*idx.indices(len(self)))))
        return self.__getitems__([idx])[0]

    def __getitems__(self, indices) -> list[dict]:
        """Items for a list of (relative) indices, as ``[dataset[i] for i in indices]``.

        ``torch.utils.data.DataLoader`` calls this with each batch's indices.
        """
        if self.writer is not None:
            return [LeRobotDataset.__getitem__(self, i) for i in indices]
        tensors = self.load_tensors()
        rows = self._rows(indices)  # (B,)
        batch = {key: column[rows] for key, column in tensors.columns.items()}  # key -> (B, ...)
        query_rows, padding, windows = self._delta_windows(tensors, batch["index"], batch["episode_index"])
        batch.update(windows)  # key -> (B, n, ...)
        per_item = {key: value.unbind(0) for key, value in {**batch, **padding}.items()}
        return [
            self._finish_item(
                tensors, int(rows[b]), {key: values[b] for key, values in per_item.items()}, query_rows, b
            )
            for b in range(len(rows))
        ]

    def _rows(self, indices) -> torch.Tensor:
        rows = torch.as_tensor(indices, dtype=torch.long).reshape(-1)
        n = len(self)
        if len(rows) and (rows.min() < -n or rows.max() >= n):
            bad = rows[(rows < -n) | (rows >= n)][0].item()
            raise IndexError(f"index {bad} is out of range for a dataset of {n} frames")
        return torch.where(rows < 0, rows + n, rows)

    def _delta_windows(self, tensors: ColumnTensors, abs_index: torch.Tensor, episode: torch.Tensor):
        """Clamped window rows, ``<key>_is_pad`` masks and gathered windows, as LeRobot's reader.

        Returns (query_rows: key -> (B, n) rows, padding: key_is_pad -> (B, n), windows: key -> (B, n, ...)).
        """
        start = tensors.episode_from[episode][:, None]  # (B, 1)
        end = tensors.episode_to[episode][:, None]  # (B, 1), exclusive
        query_rows, padding, windows = {}, {}, {}
        for key, offsets in tensors.offsets.items():
            wanted = abs_index[:, None] + offsets  # (B, n) absolute indices
            padding[f"{key}_is_pad"] = (wanted < start) | (wanted >= end)
            clamped = torch.maximum(start, torch.minimum(end - 1, wanted))
            query_rows[key] = self._relative(tensors.row_of_index, clamped)
            if key in tensors.columns:
                windows[key] = tensors.columns[key][query_rows[key]]
        return query_rows, padding, windows

    def _relative(self, row_of_index: torch.Tensor | None, abs_index: torch.Tensor) -> torch.Tensor:
        """Rows of absolute indices ``abs_index`` (B, n) through ``row_of_index`` (None: the same)."""
        if row_of_index is None:
            return abs_index
        inside = abs_index < len(row_of_index)
        rows = torch.where(inside, row_of_index[abs_index.clamp(max=len(row_of_index) - 1)], -1)
        if (rows < 0).any():
            missing = abs_index[rows < 0][0].item()
            raise KeyError(f"frame {missing} is not in the loaded episodes {self.episodes}")
        return rows

    def _finish_item(self, tensors: ColumnTensors, row: int, values: dict, query_rows: dict, b: int) -> dict:
        """One item in ``DatasetReader.get_item``'s key order, with LeRobot's own decoding of the rest."""
        hf_row = self.hf_dataset[row] if tensors.hf_only_keys else {}
        item = {key: values[key] if key in values else hf_row[key] for key in tensors.column_names}
        item.update({key: value for key, value in values.items() if key not in item})  # <key>_is_pad
        for key in tensors.hf_only_keys:
            if key in query_rows:
                item[key] = torch.stack(self.hf_dataset[query_rows[key][b].tolist()][key])
        if tensors.frames:
            item = {**self._cached_frames(tensors, row, query_rows, b), **item}
        elif self.meta.video_keys:
            item = {**self._decode_videos(tensors, item, query_rows, b), **item}
        if self.image_transforms is not None:
            for cam in self.meta.camera_keys:
                if cam not in self.meta.depth_keys:
                    item[cam] = self.image_transforms(item[cam])
        for key, stored_unit in self.reader._image_depth_units.items():
            if key in item and stored_unit is not None and stored_unit != self.depth_output_unit:
                to_mm = stored_unit == DEPTH_METER_UNIT
                item[key] = item[key] * MM_PER_METRE if to_mm else item[key] / MM_PER_METRE
        item["task"] = tensors.task_names[item["task_index"].item()]
        return item

    def _cached_frames(
        self, tensors: ColumnTensors, row: int, query_rows: dict, b: int
    ) -> dict[str, torch.Tensor]:
        """The decoded frames ``_query_videos`` would return: (n, C, H, W), or (C, H, W) for one
        timestamp (its ``squeeze(0)``); float32 in [0, 1] unless the reader returns uint8."""
        out = {}
        for key, frames in tensors.frames.items():
            window = (
                frames[query_rows[key][b]] if key in query_rows else frames[row : row + 1]
            )  # (n, C, H, W)
            window = window.squeeze(0)
            out[key] = window if self.reader._return_uint8 else (window / 255.0).type(torch.float32)
        return out

    def _decode_videos(
        self, tensors: ColumnTensors, item: dict, query_rows: dict, b: int
    ) -> dict[str, torch.Tensor]:
        """Frames decoded by LeRobot's ``DatasetReader._query_videos`` at the same timestamps."""
        timestamps = {
            key: tensors.columns["timestamp"][query_rows[key][b]].tolist()
            if key in query_rows
            else [item["timestamp"].item()]
            for key in self.meta.video_keys
        }
        return self.reader._query_videos(timestamps, item["episode_index"].item())
