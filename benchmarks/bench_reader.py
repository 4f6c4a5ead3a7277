"""Reader cost: LeRobotDataset vs FastLeRobotDataset on full keypoint Push-T with PAM's windows.

Both readers are built with the arguments lerobot-train's factory passes (PAM's delta windows
from ``resolve_delta_timestamps``, ``return_uint8=True``) and read the same random indices:
  - batch: a ``DataLoader`` (batch 64, ``num_workers=0``, default collate) over a fixed list of
    random indices, as ``lerobot-train`` reads with ``--num_workers=0``;
  - item: ``dataset[i]`` one index at a time.
Readers alternate repeat by repeat (ABAB...) so machine noise hits both alike; the report gives
medians of samples/s and their ratio, and checks the two readers' batches are equal.

    OMP_NUM_THREADS=1 python benchmarks/bench_reader.py --output benchmarks/results/reader.json
"""

from __future__ import annotations

import os
import platform
import random
import statistics
import time
from pathlib import Path

import torch
from harness import make_parser, write_json
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_pam.configuration_pam import PamConfig
from lerobot_pam.datasets import KEYPOINTS, port_pusht
from lerobot_pam.fast_dataset import FastLeRobotDataset

REPO = Path(__file__).resolve().parents[1]
ZARR = REPO.parent / "shared" / "data" / "pusht_cchi_v7_replay.zarr"


def ensure_dataset(root: Path, repo_id: str) -> None:
    if (root / "meta" / "info.json").exists():
        return
    if not ZARR.exists():
        raise SystemExit(f"Need the Push-T zarr at {ZARR} (or an already ported dataset at {root}).")
    port_pusht(ZARR, repo_id, root, KEYPOINTS, progress=False)


def build_readers(root: Path, repo_id: str) -> dict[str, LeRobotDataset]:
    delta_timestamps = resolve_delta_timestamps(
        PamConfig(device="cpu"), LeRobotDatasetMetadata(repo_id, root=root)
    )
    kwargs = {"root": root, "delta_timestamps": delta_timestamps, "return_uint8": True}
    return {"lerobot": LeRobotDataset(repo_id, **kwargs), "fast": FastLeRobotDataset(repo_id, **kwargs)}


def time_batches(dataset, indices: list[int], batch_size: int) -> float:
    """Samples/s reading ``indices`` through a DataLoader."""
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, sampler=indices, num_workers=0)
    start = time.perf_counter()
    for _ in loader:
        pass
    return len(indices) / (time.perf_counter() - start)


def time_items(dataset, indices: list[int]) -> float:
    """Samples/s reading ``indices`` one ``dataset[i]`` at a time."""
    start = time.perf_counter()
    for i in indices:
        dataset[i]
    return len(indices) / (time.perf_counter() - start)


def batches_equal(readers: dict, indices: list[int], batch_size: int) -> bool:
    batches = [
        next(iter(torch.utils.data.DataLoader(d, batch_size=batch_size, sampler=indices, num_workers=0)))
        for d in readers.values()
    ]
    a, b = batches
    return list(a) == list(b) and all(
        torch.equal(a[k], b[k]) if isinstance(a[k], torch.Tensor) else a[k] == b[k] for k in a
    )


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--root", type=Path, default=REPO / "data" / "pusht_keypoints")
    parser.add_argument("--repo-id", default="local/pusht_keypoints")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--batches", type=int, default=8, help="batches per repeat")
    parser.add_argument("--items", type=int, default=256, help="single items per repeat")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=REPO / "benchmarks" / "results" / "reader.json")
    args = parser.parse_args()

    torch.set_num_threads(1)
    ensure_dataset(args.root, args.repo_id)
    readers = build_readers(args.root, args.repo_id)
    rng = random.Random(args.seed)
    n = len(readers["fast"])
    rates: dict[str, dict[str, list[float]]] = {
        mode: {name: [] for name in readers} for mode in ("batch", "item")
    }
    for repeat in range(args.repeats):
        batch_indices = rng.sample(range(n), args.batch_size * args.batches)
        item_indices = rng.sample(range(n), args.items)
        order = list(readers) if repeat % 2 == 0 else list(reversed(readers))
        for name in order:
            rates["batch"][name].append(time_batches(readers[name], batch_indices, args.batch_size))
            rates["item"][name].append(time_items(readers[name], item_indices))
        latest = [
            f"{mode}/{name} {values[-1]:.0f}/s" for mode, r in rates.items() for name, values in r.items()
        ]
        print(f"repeat {repeat}: " + ", ".join(latest))

    summary = {}
    for mode, by_reader in rates.items():
        medians = {name: statistics.median(values) for name, values in by_reader.items()}
        summary[mode] = {
            "samples_per_s_median": medians,
            "ms_per_sample_median": {name: 1e3 / rate for name, rate in medians.items()},
            "ratio_fast_over_lerobot": medians["fast"] / medians["lerobot"],
            "ratio_per_repeat": [
                fast / slow for fast, slow in zip(by_reader["fast"], by_reader["lerobot"], strict=True)
            ],
            "samples_per_s_all": by_reader,
        }
    result = {
        "dataset": str(args.root),
        "frames": n,
        "delta_timestamps": readers["fast"].delta_timestamps,
        "batch_size": args.batch_size,
        "batches_per_repeat": args.batches,
        "items_per_repeat": args.items,
        "repeats": args.repeats,
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "torch_threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "batches_equal": batches_equal(readers, rng.sample(range(n), args.batch_size), args.batch_size),
        **summary,
    }
    write_json(args.output, result)
    for mode in ("batch", "item"):
        s = summary[mode]
        print(
            f"{mode}: LeRobotDataset {s['ms_per_sample_median']['lerobot']:.3f} ms/sample, "
            f"FastLeRobotDataset {s['ms_per_sample_median']['fast']:.4f} ms/sample, "
            f"ratio {s['ratio_fast_over_lerobot']:.1f}x"
        )
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
