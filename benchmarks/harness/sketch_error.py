"""Sketch error of a PAM checkpoint: its decoded sketch against the true remaining path, held-out episodes.

Per anchor (every `stride`-th frame of the held-out episodes, the policy's drop_n_last_frames left
out of each), the DDIM-16 sketch decoded at `lead` against the true remaining path resampled by
arc length onto the same 64 phases: RMSE over phases and dimensions (E_rec's convention), median
and mean over the anchors, for one sample and the best of `samples`. The unit is the sketch's state
space's: pixels on Push-T, radians on ALOHA's joints.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .results import read_json, write_json

PHASES = 64


def path_rmse(predicted: np.ndarray, true: np.ndarray) -> np.ndarray:
    """(S, B, P, d) vs (B, P, d) -> (S, B): RMSE over phases and dimensions, E_rec's convention."""
    return np.sqrt(((predicted - true[None]) ** 2).mean(axis=(-2, -1)))


def true_sketch_paths(table, anchors: np.ndarray, num_phases: int) -> tuple[np.ndarray, np.ndarray]:
    """Remaining paths resampled by arc length onto `num_phases` phases, absolute (B, P, d); kept mask (B,)."""
    from lerobot_pam.sketch import resample_path

    paths, lengths = table.remaining_paths(anchors)
    resampled = [
        resample_path(p[:n].numpy(), num_phases, eps=table.eps) for p, n in zip(paths, lengths.tolist())
    ]
    kept = np.array([r is not None for r in resampled])
    true = np.stack([r + p[0].numpy() for r, p in zip(resampled, paths) if r is not None])
    return true, kept


def held_out_anchors(dataset, episodes: list[int], stride: int, drop_n_last_frames: int) -> np.ndarray:
    """Every `stride`-th frame index of `episodes`, the last `drop_n_last_frames` of each left out."""
    meta = dataset.meta.episodes
    bounds = {
        int(e): (int(a), int(b))
        for e, a, b in zip(meta["episode_index"], meta["dataset_from_index"], meta["dataset_to_index"])
    }
    return np.concatenate(
        [np.arange(bounds[e][0], bounds[e][1] - drop_n_last_frames, stride) for e in episodes]
    )


def sketch_error_of_checkpoint(
    checkpoint: Path,
    root: Path,
    repo_id: str,
    episodes: list[int],
    stride: int,
    samples: int,
    lead: float,
    training_episodes: list[int] | None = None,
) -> dict:
    """One and best-of-`samples` sketch error on every `stride`-th anchor of the held-out `episodes` of the
    dataset at `root`; the reference paths' resampling tolerance eps comes from `training_episodes` (None:
    every episode)."""
    import torch

    from lerobot_pam.intervention import observation_window, open_dataset, set_sampling
    from lerobot_pam.joint_paths import ConfigurationTable
    from lerobot_pam.viz_common import load_policy

    policy, pre, _ = load_policy(checkpoint)
    config = policy.config
    if not config.use_sketch:
        raise SystemExit(f"{checkpoint} has no sketch (use_sketch=false); its sketch error is undefined.")
    set_sampling(policy, "ddim", 16, lead)
    dataset, keys = open_dataset(repo_id, root, config)
    anchors = held_out_anchors(dataset, episodes, stride, config.drop_n_last_frames)
    table = ConfigurationTable.from_dataset(
        root,
        config.sketch_state_key,
        config.sketch_exclude_dims,
        config.sketch_state_names,
        training_episodes=training_episodes,
    )
    true, kept = true_sketch_paths(table, anchors, PHASES)
    windows = [observation_window(dataset, int(i), keys) for i in anchors[kept]]
    batch = pre({k: torch.cat([w[k] for w in windows]) for k in keys})
    predicted = []
    for sample in range(samples):
        policy.reset()
        generator = torch.Generator().manual_seed(sample)
        _, path = policy.predict_action_chunk(batch, return_sketch=True, generator=generator)  # (B, P, d)
        predicted.append(path.float().numpy())
    predicted = np.stack(predicted)
    if predicted.shape[2] != true.shape[1]:
        raise RuntimeError(f"Decoded sketch has {predicted.shape[2]} phases, the reference {true.shape[1]}.")
    errors = path_rmse(predicted, true)  # (S, B)
    return {
        "anchors": int(kept.sum()),
        "degenerate": int((~kept).sum()),
        "samples": samples,
        "stride": stride,
        "single_median": float(np.median(errors[0])),
        "single_mean": float(errors[0].mean()),
        f"best_of_{samples}_median": float(np.median(errors.min(0))),
        f"best_of_{samples}_mean": float(errors.min(0).mean()),
    }


def sketch_errors_of_run(run_dir: Path, out: Path, **kwargs) -> None:
    """sketch_error_of_checkpoint (`kwargs`) of every checkpoint of the lerobot-train run `run_dir`, one
    `<step>.json` per checkpoint under `out` with its wall time; checkpoints already there are skipped."""
    out.mkdir(parents=True, exist_ok=True)
    for ckpt in sorted((run_dir / "checkpoints").glob("[0-9]*")):
        target = out / f"{ckpt.name}.json"
        if not target.exists():
            start = time.time()
            result = sketch_error_of_checkpoint(ckpt / "pretrained_model", **kwargs)
            write_json(target, {"step": int(ckpt.name), **result, "wall_s": time.time() - start})


def collected(out: Path, cached: set[str], wall: float, previous: dict | None) -> dict:
    """The per-checkpoint results under `out` and their wall time: the sum of the checkpoints' own times, so a
    rerun that finds them all cached keeps the time they took; files written before per-checkpoint times
    were kept fall back to the `previous` record's total when nothing new was computed (none of the files
    is outside `cached`, the names there before this run), else to this run's `wall`."""
    files = sorted(out.glob("*.json"))
    checkpoints = {str(int(p.stem)): read_json(p) for p in files}
    if all("wall_s" in c for c in checkpoints.values()):
        wall = sum(c["wall_s"] for c in checkpoints.values())
    elif {p.name for p in files} <= cached and (previous or {}).get("wall_s"):
        wall = previous["wall_s"]
    return {"wall_s": wall, "checkpoints": checkpoints}
