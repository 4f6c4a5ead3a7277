"""The robot-configuration columns of a LeRobotDataset, indexed by global frame `index`.

Sketch targets need, for a frame t, the remaining configuration path q_t..q_T to the end of
t's episode. `ConfigurationTable` holds exactly that and nothing else: the configuration
column (minus excluded dimensions) and each frame's episode, read straight from the
dataset's parquet files (no videos decoded, no hub access).

The table holds every frame, so a target exists for any `index`; the *training statistics*
(the tolerance eps of Appendix A.1, the sketch normalizer, the capacity audit) come from its
training episodes only (Appendix A.3, C.2): `training_episodes`, None meaning all of them.
`training_anchors` is the one definition of the frames those statistics are taken over.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.dataset as pads
import torch

from lerobot_pam.sketch import default_eps


def resolve_excluded_dims(
    names: Sequence[str] | None, exclude: Sequence[int | str] | None, dim: int
) -> list[int]:
    """Indices of dimensions left out of the sketch.

    `exclude=None` drops every dimension whose name contains "gripper" (grippers stay in the
    action stream, Appendix A.1); otherwise each entry is an index or a feature name.
    """
    names = list(names) if names is not None else None
    if names is not None and len(names) != dim:
        names = None  # names that do not match the column are not trustworthy
    if exclude is None:
        return [i for i, name in enumerate(names or []) if "gripper" in str(name).lower()]
    indices = []
    for entry in exclude:
        if isinstance(entry, (int, np.integer)) or (isinstance(entry, str) and entry.lstrip("-").isdigit()):
            index = int(entry)
            if not -dim <= index < dim:
                raise ValueError(f"Excluded sketch dimension {index} is out of range for a {dim}-dim state.")
            indices.append(index % dim)
        elif names is not None and entry in names:
            indices.append(names.index(entry))
        else:
            raise ValueError(
                f"Excluded sketch dimension {entry!r} is neither an index nor a state name; "
                f"known names: {names}. Pass indices (e.g. [6, 13]) or names from the dataset's features."
            )
    return sorted(set(indices))


def read_state_names(root: str | Path, state_key: str) -> list[str] | None:
    """Per-dimension names of `state_key` from the dataset's meta/info.json, or None if absent.

    LeRobot stores `names` as a list, or (older exports) as a dict holding one list, e.g.
    {"motors": [...]}; anything else is treated as unnamed.
    """
    info_path = Path(root) / "meta" / "info.json"
    if not info_path.is_file():
        return None
    names = json.loads(info_path.read_text()).get("features", {}).get(state_key, {}).get("names")
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    return [str(name) for name in names] if isinstance(names, list) else None


@dataclass
class ConfigurationTable:
    configurations: np.ndarray  # (F, d_q) float64, row = global frame index - first_index
    episode_index: np.ndarray  # (F,) each frame's episode
    episode_end: np.ndarray  # (F,) int64, exclusive end row of each frame's episode
    first_index: int  # global `index` of row 0
    sketch_dims: list[int]  # state dimensions kept in the sketch
    training_episodes: list[int] | None  # the episodes statistics come from; None: every episode
    eps: float  # Appendix A.1 tolerance over the training episodes' configurations

    def digest(self) -> str:
        """sha256 of what the sketch statistics are fitted from: every frame's configuration (the sketch
        dimensions, float64) and episode, in frame order. A re-recorded or repaired dataset of the same
        size has another digest; one whose other columns (images, actions) changed has the same."""
        content = hashlib.sha256(np.ascontiguousarray(self.configurations, dtype=np.float64).tobytes())
        content.update(np.ascontiguousarray(self.episode_index, dtype=np.int64).tobytes())
        content.update(np.int64(self.first_index).tobytes())
        return content.hexdigest()

    @classmethod
    def from_dataset(
        cls,
        root: str | Path,
        state_key: str = "observation.state",
        exclude: Sequence[int | str] | None = None,
        state_names: Sequence[str] | None = None,
        training_episodes: Sequence[int] | None = None,
    ) -> ConfigurationTable:
        """Read `state_key`, `index` and `episode_index` from the dataset's parquet files under `root`.

        `state_names` default to the feature's names in meta/info.json, so the default exclusion
        (names containing "gripper") works on real datasets.
        """
        data_dir = Path(root) / "data"
        if not data_dir.is_dir():
            raise FileNotFoundError(
                f"No LeRobotDataset data under {data_dir}. Point the PAM sketch step at the dataset root "
                "(the folder holding meta/ and data/), e.g. --dataset.root=... when training."
            )
        parquet = pads.dataset(str(data_dir), format="parquet")
        if state_key not in parquet.schema.names:
            raise KeyError(
                f"The dataset at {root} has no column {state_key!r} (columns: {parquet.schema.names}). "
                "Set --policy.sketch_state_key to the robot-configuration feature."
            )
        table = parquet.to_table(columns=[state_key, "index", "episode_index"])
        if table.num_rows == 0:
            raise ValueError(
                f"The dataset at {root} has no frames; record or port episodes before building sketches."
            )
        if state_names is None:
            state_names = read_state_names(root, state_key)
        order = np.argsort(table.column("index").to_numpy())
        index = table.column("index").to_numpy()[order]
        episode = table.column("episode_index").to_numpy()[order]
        states = np.stack(table.column(state_key).to_numpy(zero_copy_only=False))[order].astype(np.float64)
        return cls.from_arrays(states, episode, int(index[0]), exclude, state_names, index, training_episodes)

    @classmethod
    def from_arrays(
        cls,
        states: np.ndarray,
        episode_index: np.ndarray,
        first_index: int = 0,
        exclude: Sequence[int | str] | None = None,
        state_names: Sequence[str] | None = None,
        index: np.ndarray | None = None,
        training_episodes: Sequence[int] | None = None,
    ) -> ConfigurationTable:
        """states (F, d) in frame order with their episode ids (F,); eps over `training_episodes`.

        Paper: App. A.1 (tolerance eps), App. C.2 (training episodes only).
        """
        states = np.asarray(states, dtype=np.float64).reshape(len(states), -1)
        episode_index = np.asarray(episode_index)
        if index is not None and not np.array_equal(index, first_index + np.arange(len(index))):
            raise ValueError(
                "Dataset frame indices are not contiguous; re-export the dataset with LeRobot's tools."
            )
        if len(episode_index) > 1 and np.any(np.diff(episode_index) < 0):
            raise ValueError(
                "Frames are not grouped by episode; the dataset's `index` order must follow episodes."
            )
        excluded = resolve_excluded_dims(state_names, exclude, states.shape[1])
        sketch_dims = [i for i in range(states.shape[1]) if i not in excluded]
        if not sketch_dims:
            raise ValueError("Every state dimension is excluded from the sketch; keep at least one.")
        configurations = states[:, sketch_dims]
        change = np.flatnonzero(np.diff(episode_index)) + 1  # first row of each later episode
        ends = np.r_[change, len(episode_index)]
        episode_end = np.repeat(ends, np.diff(np.r_[0, ends]))
        if training_episodes is not None:
            training_episodes = sorted({int(e) for e in training_episodes})
            missing = sorted(set(training_episodes) - set(np.unique(episode_index).tolist()))
            if not training_episodes or missing:
                raise ValueError(
                    f"Training episodes {missing or training_episodes} are not episodes of this dataset "
                    f"(it has {len(np.unique(episode_index))}, indices {int(episode_index.min())}.."
                    f"{int(episode_index.max())}); pass indices of the dataset's episodes, or None for all."
                )
        training = (
            np.ones(len(episode_index), bool)
            if training_episodes is None
            else np.isin(episode_index, training_episodes)
        )
        eps = default_eps(configurations[training])
        return cls(
            configurations, episode_index, episode_end, first_index, sketch_dims, training_episodes, eps
        )

    def __len__(self) -> int:
        return len(self.configurations)

    def remaining_paths(self, frame_index: torch.Tensor | np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Padded remaining paths for global frame indices (B,) -> paths (B, L, d_q), lengths (B,).

        L is the longest remaining path in the batch; rows past their length repeat the last
        configuration (the fitter ignores them anyway).
        """
        rows = np.asarray(torch.as_tensor(frame_index).reshape(-1).cpu(), dtype=np.int64) - self.first_index
        if rows.size and (rows.min() < 0 or rows.max() >= len(self)):
            raise IndexError(
                f"Frame index out of range for this dataset ({self.first_index}..{self.first_index + len(self) - 1}); "
                "the sketch step was built for a different dataset."
            )
        ends = self.episode_end[rows]  # (B,)
        lengths = ends - rows  # (B,)
        offsets = np.arange(int(lengths.max()) if rows.size else 1)  # (L,)
        gather = np.minimum(rows[:, None] + offsets[None], (ends - 1)[:, None])  # (B, L)
        return torch.from_numpy(self.configurations[gather]), torch.from_numpy(lengths)

    def training_rows(self) -> np.ndarray:
        """(F,) bool: the rows of the training episodes."""
        if self.training_episodes is None:
            return np.ones(len(self), dtype=bool)
        return np.isin(self.episode_index, self.training_episodes)

    def episode_paths(self) -> list[np.ndarray]:
        """Each training episode's configuration path (T_e, d_q)."""
        starts = np.r_[0, np.flatnonzero(np.diff(self.episode_end)) + 1]
        training = self.training_rows()
        return [self.configurations[s : self.episode_end[s]] for s in starts if training[s]]


def training_anchors(table: ConfigurationTable, drop_n_last_frames: int) -> np.ndarray:
    """Global frame indices a LeRobot EpisodeAwareSampler draws from the training episodes -> (A,) int64.

    Every frame of every training episode except its last `drop_n_last_frames`; episodes no
    longer than that contribute no anchor (the sampler skips them too). The sketch normalizer
    (processor_pam) and the capacity audit (audit) both fit over exactly these frames.
    Paper: App. A.3 (training-sampler anchors).
    """
    if drop_n_last_frames < 0:
        raise ValueError(f"drop_n_last_frames must be >= 0, got {drop_n_last_frames}.")
    rows = np.arange(len(table))  # (F,)
    anchors = rows[(rows < table.episode_end - drop_n_last_frames) & table.training_rows()]
    return anchors + table.first_index
