"""Training-episode statistics at scale: episode_stats on 10,000 episodes / 2,000,000 frames, one core.

``lerobot_pam.training_stats.episode_stats`` recomputes the numeric features' normalization stats
over the training episodes (``compute_episode_stats`` per episode, then ``aggregate_stats``). It
now slices each episode by its ``meta.episodes`` bounds mapped to ``hf_dataset`` rows; the old
code selected each episode with a full-column compare (``episode_index == episode``, then a
boolean gather per column), O(episodes x frames). This script times:
  - new: ``episode_stats`` over all episodes, and over a random subset of episodes loaded the way
    LeRobot loads ``episodes=[...]`` (rows = those episodes in file order, absolute indices mapped
    to rows by ``absolute_to_relative_idx``);
  - old vs new on the same ``--old-episodes`` episodes (spread evenly over the dataset), checking
    the per-episode stats are identical; the old algorithm over all episodes is that measured
    per-episode cost times the episode count: an extrapolation, reported as such;
  - the selection alone (rows of each episode, no statistics) for both algorithms.

The dataset is synthetic and built in memory, not with LeRobot's writer (``add_frame`` +
``save_episode`` took ~0.11 s an episode here, ~18 min for 10,000): ``episode_stats`` gets the
minimal object it reads - ``hf_dataset`` (a ``datasets.Dataset`` over an Arrow table with
LeRobot's own ``get_hf_features_from_features`` schema), ``meta.features``, ``meta.episodes`` (a
``datasets.Dataset`` of ``episode_index``/``dataset_from_index``/``dataset_to_index``),
``absolute_to_relative_idx`` (built as LeRobot's reader builds it) and ``repo_id``. Frames:
``observation.state`` (6,) and ``action`` (6,) float32 plus LeRobot's default columns
(timestamp, frame_index, episode_index, index, task_index); episode lengths uniform in [100, 300]
adjusted to sum to the frame count. Wall and process-CPU seconds are both recorded (the CPU time
is less sensitive to other processes on the machine).

    OMP_NUM_THREADS=1 python benchmarks/bench_training_stats.py \
        --output benchmarks/results/training_stats.json
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from types import SimpleNamespace

import datasets
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from harness import make_parser, write_json
from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
from lerobot.datasets.feature_utils import get_hf_features_from_features
from lerobot.utils.constants import DEFAULT_FEATURES

from lerobot_pam.fast_dataset import numeric_keys
from lerobot_pam.precision import cpu_name
from lerobot_pam.training_stats import episode_bounds, episode_rows, episode_stats

REPO = Path(__file__).resolve().parents[1]
VECTOR_FEATURES = {
    "observation.state": {"dtype": "float32", "shape": (6,), "names": None},
    "action": {"dtype": "float32", "shape": (6,), "names": None},
}
FPS = 10
NUM_TASKS = 4


# ── the synthetic dataset ──────────────────────────────────────────────────────────────────


def episode_lengths(num_episodes: int, num_frames: int, rng: np.random.Generator) -> np.ndarray:
    """(E,) lengths uniform in [100, 300], shifted evenly so they sum to ``num_frames``."""
    lengths = rng.integers(100, 301, size=num_episodes)  # (E,)
    shortfall = num_frames - int(lengths.sum())
    lengths += shortfall // num_episodes
    lengths[: shortfall % num_episodes] += 1
    if lengths.min() < 1 or lengths.sum() != num_frames:
        raise ValueError(f"cannot split {num_frames} frames into {num_episodes} episodes")
    return lengths


def frame_table(lengths: np.ndarray, rng: np.random.Generator) -> pa.Table:
    """The frames as an Arrow table in LeRobot's parquet schema, episode after episode."""
    num_frames = int(lengths.sum())
    starts = np.cumsum(lengths) - lengths  # (E,) first index of each episode
    episode = np.repeat(np.arange(len(lengths)), lengths)  # (N,)
    frame = np.arange(num_frames) - np.repeat(starts, lengths)  # (N,) frame within its episode
    columns = {
        key: pa.FixedSizeListArray.from_arrays(rng.normal(size=num_frames * 6).astype(np.float32), 6)
        for key in VECTOR_FEATURES
    }  # key -> (N, 6)
    columns.update(
        {
            "timestamp": (frame / FPS).astype(np.float32),
            "frame_index": frame,
            "episode_index": episode,
            "index": np.arange(num_frames),
            "task_index": episode % NUM_TASKS,
        }
    )
    features = get_hf_features_from_features({**VECTOR_FEATURES, **DEFAULT_FEATURES})
    return pa.table(columns).cast(features.arrow_schema)


def as_dataset(table: pa.Table, meta: SimpleNamespace, subset: bool) -> SimpleNamespace:
    """What ``episode_stats`` reads of a LeRobotDataset; ``subset``: rows are not absolute indices."""
    hf_dataset = datasets.Dataset(datasets.table.InMemoryTable(table))
    to_row = None
    if subset:  # LeRobot's DatasetReader._build_index_mapping
        indices = hf_dataset.data.column("index").to_numpy()
        to_row = dict(zip(indices.tolist(), range(len(indices)), strict=True))
    return SimpleNamespace(
        repo_id="synthetic/stats", meta=meta, hf_dataset=hf_dataset, absolute_to_relative_idx=to_row
    )


def build(num_episodes: int, num_frames: int, subset_size: int, seed: int):
    """(full dataset, subset dataset, subset episodes): the subset is a sorted random sample."""
    rng = np.random.default_rng(seed)
    lengths = episode_lengths(num_episodes, num_frames, rng)  # (E,)
    table = frame_table(lengths, rng)
    ends = np.cumsum(lengths)  # (E,)
    episodes = datasets.Dataset.from_dict(
        {
            "episode_index": np.arange(num_episodes),
            "dataset_from_index": ends - lengths,
            "dataset_to_index": ends,
        }
    )
    meta = SimpleNamespace(features={**VECTOR_FEATURES, **DEFAULT_FEATURES}, episodes=episodes)
    subset = np.sort(rng.choice(num_episodes, size=subset_size, replace=False)).tolist()
    subset_table = table.filter(pc.is_in(table["episode_index"], value_set=pa.array(subset)))
    return as_dataset(table, meta, subset=False), as_dataset(subset_table, meta, subset=True), subset


# ── the two algorithms, for comparison ─────────────────────────────────────────────────────


def read_columns(dataset) -> dict[str, np.ndarray]:
    """The column read both algorithms start with: the numeric columns, ``with_format("numpy")``."""
    keys = numeric_keys(dataset)
    return dataset.hf_dataset.with_format("numpy", columns=sorted({*keys, "episode_index"}))[:]


def old_rows(dataset, columns: dict, episodes: list[int]):
    """The old selection: one boolean mask (N,) per episode, from a full-column compare."""
    for episode in episodes:
        in_episode = columns["episode_index"] == episode  # (N,)
        if not in_episode.any():
            raise ValueError(f"episode {episode} has no frames in {dataset.repo_id}")
        yield in_episode


def new_rows(dataset, columns: dict, episodes: list[int]):
    """The new selection: ``episode_stats``'s checked row slice per episode."""
    episode_index = columns["episode_index"]  # (N,)
    frame_counts = np.bincount(episode_index)  # (E,)
    bounds = episode_bounds(dataset.meta)
    for episode in episodes:
        yield episode_rows(dataset, episode, bounds, episode_index, frame_counts)


def per_episode_stats(select, dataset, columns: dict, episodes: list[int]) -> list[dict]:
    """``compute_episode_stats`` of each episode's rows of ``columns`` as ``select`` picks them."""
    features = {key: dataset.meta.features[key] for key in numeric_keys(dataset)}
    return [
        compute_episode_stats({key: columns[key][rows] for key in features}, features)
        for rows in select(dataset, columns, episodes)
    ]


def old_episode_stats(dataset, episodes: list[int]) -> dict:
    """The previous ``episode_stats``: a full-column compare per episode, then LeRobot's stats."""
    return aggregate_stats(per_episode_stats(old_rows, dataset, read_columns(dataset), episodes))


def selected_frames(select, dataset, columns: dict, episodes: list[int]) -> int:
    """The selection alone (gathering every numeric column, no stats); returns the frames selected."""
    keys = numeric_keys(dataset)
    gathered = ({key: columns[key][rows] for key in keys} for rows in select(dataset, columns, episodes))
    return sum(len(frames["index"]) for frames in gathered)


# ── timing ─────────────────────────────────────────────────────────────────────────────────


def timed(fn, *args) -> tuple[object, float, float]:
    """(result, wall seconds, process CPU seconds) of ``fn(*args)``."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = fn(*args)
    return result, time.perf_counter() - wall, time.process_time() - cpu


def stats_identical(a: list[dict], b: list[dict]) -> bool:
    """Whether two lists of stats dicts (feature -> stat -> array) are equal array for array."""
    return len(a) == len(b) and all(
        x.keys() == y.keys()
        and all(x[k].keys() == y[k].keys() and all(np.array_equal(x[k][s], y[k][s]) for s in x[k]) for k in x)
        for x, y in zip(a, b, strict=True)
    )


def measure(full, subset, subset_episodes: list[int], sample: list[int]) -> tuple[dict, dict, dict]:
    """(wall seconds, CPU seconds, exactness checks) of each run.

    ``new_all``/``new_subset`` are ``episode_stats`` end to end (column read included); the
    ``*_loop_*`` and ``*_selection_*`` runs are the per-episode loops alone, over columns read once
    beforehand (``read_columns``): old on ``sample``, new on ``sample`` and on all episodes.
    """
    wall, cpu = {}, {}
    columns, wall["read_columns"], cpu["read_columns"] = timed(read_columns, full)
    all_episodes = list(range(len(full.meta.episodes)))
    runs = {
        "new_all": (episode_stats, full, all_episodes),
        "new_subset": (episode_stats, subset, subset_episodes),
        "old_loop_sample": (per_episode_stats, old_rows, full, columns, sample),
        "new_loop_sample": (per_episode_stats, new_rows, full, columns, sample),
        "new_loop_all": (per_episode_stats, new_rows, full, columns, all_episodes),
        "old_selection_sample": (selected_frames, old_rows, full, columns, sample),
        "new_selection_all": (selected_frames, new_rows, full, columns, all_episodes),
    }
    results = {}
    for name, (fn, *args) in runs.items():
        results[name], wall[name], cpu[name] = timed(fn, *args)
        print(f"{name}: {wall[name]:.2f} s wall, {cpu[name]:.2f} s CPU", flush=True)
    checks = {
        "per_episode_identical_on_sample": stats_identical(
            results["old_loop_sample"], results["new_loop_sample"]
        ),
        "aggregate_identical_on_sample": stats_identical(
            [old_episode_stats(full, sample)], [episode_stats(full, sample)]
        ),
        "frames_selected_all": results["new_selection_all"],
        "count_all": int(results["new_all"]["action"]["count"][0]),
        "count_subset": int(results["new_subset"]["action"]["count"][0]),
    }
    return wall, cpu, checks


def per_episode_ms(seconds: dict, episodes: int, sample: int) -> dict[str, float]:
    """Milliseconds an episode of each per-episode loop."""
    counts = {"old_loop_sample": sample, "new_loop_sample": sample, "new_loop_all": episodes}
    counts |= {"old_selection_sample": sample, "new_selection_all": episodes}
    return {name: 1e3 * seconds[name] / count for name, count in counts.items()}


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--episodes", type=int, default=10_000)
    parser.add_argument("--frames", type=int, default=2_000_000)
    parser.add_argument("--subset", type=int, default=9_000, help="episodes in the subset dataset")
    parser.add_argument("--old-episodes", type=int, default=200, help="episodes to time the old algorithm on")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=REPO / "benchmarks/results/training_stats.json")
    args = parser.parse_args()

    built, build_s, _ = timed(build, args.episodes, args.frames, args.subset, args.seed)
    full, subset, subset_episodes = built
    print(f"built {args.frames} frames, {args.episodes} episodes, subset {args.subset}: {build_s:.1f} s")
    sample = np.linspace(0, args.episodes - 1, args.old_episodes).round().astype(int).tolist()
    wall, cpu, checks = measure(full, subset, subset_episodes, sample)
    ms_wall, ms_cpu = (per_episode_ms(seconds, args.episodes, len(sample)) for seconds in (wall, cpu))
    extrapolated = {
        f"{name}_{clock}": seconds["read_columns"] + ms[loop] * args.episodes / 1e3
        for clock, seconds, ms in (("wall_s", wall, ms_wall), ("cpu_s", cpu, ms_cpu))
        for name, loop in (("old_all", "old_loop_sample"), ("old_selection_all", "old_selection_sample"))
    }
    extrapolated["how"] = "NOT measured: read_columns + old loop ms/episode (on the sample) x episodes"
    result = {
        "cpu": cpu_name(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "dataset": "synthetic in memory (see the docstring): state, action (6,) float32 + LeRobot's defaults",
        "episodes": args.episodes,
        "frames": args.frames,
        "subset_episodes": args.subset,
        "subset_frames": len(subset.hf_dataset),
        "old_sample_episodes": len(sample),
        "build_s": build_s,
        "wall_s": wall,
        "cpu_s": cpu,
        "ms_per_episode_wall": ms_wall,
        "ms_per_episode_cpu": ms_cpu,
        "old_extrapolated": extrapolated,
        "checks": checks,
    }
    write_json(args.output, result)
    print(
        f"{result['cpu']}: episode_stats {wall['new_all']:.1f} s (all {args.episodes}), "
        f"{wall['new_subset']:.1f} s (subset {args.subset}); old {ms_wall['old_loop_sample']:.2f} ms/episode "
        f"vs new {ms_wall['new_loop_sample']:.2f}; old over all ~{extrapolated['old_all_wall_s']:.0f} s "
        f"(extrapolated); {checks}"
    )
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
