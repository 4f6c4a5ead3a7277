"""Video decode speed of LeRobot's two backends, torchcodec vs PyAV, on the embedded Push-T pixels.

The workload is the one lerobot-train puts on the decoder: for random anchor frames of the
embedded pixel dataset (4 episodes, 229 frames of 96x96 AV1 in one mp4), decode the
n_obs_steps = 2 frames [t - 1, t] through `lerobot.datasets.video_utils.decode_video_frames`,
one query at a time, one thread. Both backends decode the same queries and must return the
same frames; a backend that cannot load (torchcodec without FFmpeg's libraries) is reported as
unavailable. torchcodec keeps LeRobot's decoder cache (the file is opened once), as in training.
The backends alternate pass by pass; the best pass is the figure least disturbed by other load.

    OMP_NUM_THREADS=1 python benchmarks/bench_video_decode.py --output benchmarks/results/video_decode.json
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np
import torch
from harness import make_parser, write_json
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.datasets.video_utils import decode_video_frames

from lerobot_pam.datasets import EMBEDDED_REPO_IDS, PIXELS, embedded_dataset_root

BACKENDS = ("torchcodec", "pyav")


def queries(meta: LeRobotDatasetMetadata, num: int, seed: int) -> list[list[float]]:
    """`num` random [t - 1/fps, t] timestamp pairs inside one episode each (the mp4 is shared)."""
    rng = np.random.default_rng(seed)
    lengths = np.asarray(meta.episodes["length"])
    starts = np.asarray(meta.episodes["videos/observation.image/from_timestamp"])
    out = []
    for episode in rng.integers(0, len(lengths), size=num):
        frame = int(rng.integers(1, lengths[episode]))
        t = float(starts[episode]) + frame / meta.fps
        out.append([t - 1 / meta.fps, t])
    return out


def ffmpeg_libraries() -> str:
    try:
        import torchcodec

        return str(torchcodec._core.get_ffmpeg_library_versions())
    except Exception as error:  # noqa: BLE001  (reported, not raised: the benchmark then skips torchcodec)
        return f"unavailable: {type(error).__name__}"


def time_query_pass(path: Path, batch: list[list[float]], tolerance_s: float, backend: str):
    """Seconds per query of one pass over `batch`, and the decoded frames (Q, 2, C, H, W)."""
    start = time.perf_counter()
    frames = [decode_video_frames(path, stamps, tolerance_s, backend=backend) for stamps in batch]
    return (time.perf_counter() - start) / len(batch), torch.stack(frames)


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)

    root = embedded_dataset_root(PIXELS)
    meta = LeRobotDatasetMetadata(EMBEDDED_REPO_IDS[PIXELS], root=root)
    path = root / meta.get_video_file_path(0, "observation.image")
    batch = queries(meta, args.queries, args.seed)
    tolerance_s = 1e-4  # LeRobotDataset's default tolerance_s
    results, frames, seconds = {}, {}, {}
    for backend in BACKENDS:  # warm-up (opens / caches the file); an unloadable backend is reported
        try:
            decode_video_frames(path, batch[0], tolerance_s, backend=backend)
            seconds[backend] = []
        except Exception as error:  # noqa: BLE001  (torchcodec without FFmpeg's libraries)
            results[backend] = {"available": False, "error": f"{type(error).__name__}: {str(error)[:200]}"}
    for _ in range(args.repeats):  # backends interleaved, so both see the same machine load
        for backend in seconds:
            elapsed, frames[backend] = time_query_pass(path, batch, tolerance_s, backend)
            seconds[backend].append(elapsed)
    for backend, times in seconds.items():
        best = min(times)
        results[backend] = {
            "available": True,
            "ms_per_query_best": round(1e3 * best, 3),
            "ms_per_query_median": round(1e3 * statistics.median(times), 3),
            "frames_per_second_best": round(2 / best, 1),
        }
    if len(frames) == 2:
        difference = (frames["torchcodec"] - frames["pyav"]).abs().max().item()
        results["max_abs_pixel_difference"] = difference
        results["torchcodec_speedup_over_pyav"] = round(
            results["pyav"]["ms_per_query_best"] / results["torchcodec"]["ms_per_query_best"], 2
        )
    report = {
        "workload": f"{args.queries} random [t-1, t] frame pairs, {args.repeats} repeats, 1 thread",
        "video": {
            "file": str(path.relative_to(root)),
            **{
                k: meta.features["observation.image"]["info"][k]
                for k in ("video.codec", "video.height", "video.width", "video.fps")
            },
        },
        "ffmpeg_libraries": ffmpeg_libraries(),
        "results": results,
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "load_average_1min": os.getloadavg()[0],
            "commit": subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
            ).stdout.strip(),
        },
    }
    print(json.dumps(report, indent=2))
    if args.output is not None:
        write_json(args.output, report)


if __name__ == "__main__":
    main()
