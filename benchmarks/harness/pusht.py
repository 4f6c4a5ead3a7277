"""Keypoint Push-T as a LeRobotDataset: ported once from Diffusion Policy's replay zarr, then read back; and
Diffusion Policy's train/validation split of its episodes, exactly."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .report import signed
from .stats import mcnemar_exact, paired_difference

REPO = Path(__file__).resolve().parents[2]
ZARR = REPO.parent / "shared" / "data" / "pusht_cchi_v7_replay.zarr"
REPO_ID = "local/pusht_keypoints"
OBS_TYPE = "environment_state_agent_pos"
DATA_ROOT = REPO / "data" / "pusht_keypoints"  # the full port the model-only timings read
DROP_N_LAST_FRAMES = 7  # PamConfig.drop_n_last_frames (the default; the runs do not change it)


def eval_command(
    cli: str,
    checkpoint: Path | str,
    out: Path | str,
    episodes: int,
    batch: int,
    seed: int,
    obs_type: str = OBS_TYPE,
) -> list[str]:
    """`lerobot-eval` of a Push-T checkpoint (keypoints, or `obs_type` pixels_agent_pos) on `episodes` initial
    conditions, env seeds seed.., with the checkpoint's own sampler, `batch` envs at a time (synchronous:
    lerobot-eval needs it for batch > 1)."""
    return [
        cli,
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--env.type=pusht",
        f"--env.obs_type={obs_type}",
        f"--eval.n_episodes={episodes}",
        f"--eval.batch_size={batch}",
        "--eval.use_async_envs=false",
        f"--seed={seed}",
        f"--output_dir={out}",
    ]


def paired_cells(pam: dict, ao: dict) -> list[str]:
    """PAM - action-only on two evaluation records of the same initial conditions, as table cells: coverage
    (max reward) and success in points, each with its paired bootstrap 95% interval, and the exact McNemar
    test of the successes (solved by PAM only vs by action-only only)."""
    cov = paired_difference(np.array(pam["max_rewards"]), np.array(ao["max_rewards"]))
    win = paired_difference(
        100.0 * np.array(pam["successes"], float), 100.0 * np.array(ao["successes"], float)
    )
    test = mcnemar_exact(np.array(pam["successes"]), np.array(ao["successes"]))
    return [
        signed(cov),
        signed(win, digits=1),
        f"{test['p']:.2f} ({test['first_only']} vs {test['second_only']})",
    ]


def ensure_pusht(root: Path) -> float | None:
    """Port keypoint Push-T into `root` if absent; returns the port's wall time (None when already there)."""
    if (root / "meta" / "info.json").exists():
        return None
    from lerobot_pam.datasets import port_pusht

    if not ZARR.exists():
        raise SystemExit(f"Need the Push-T zarr at {ZARR} (or an already ported dataset at {root}).")
    start = time.time()
    port_pusht(ZARR, REPO_ID, root, obs_type=OBS_TYPE)
    return time.time() - start


def episode_lengths(root: Path) -> list[int]:
    """Frames per episode of the port at `root`, by episode index."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(REPO_ID, root=root)
    episodes = meta.episodes
    order = np.argsort(episodes["episode_index"])
    return [int(episodes["length"][i]) for i in order]


def dp_val_mask(n_episodes: int, val_ratio: float, seed: int) -> np.ndarray:
    """diffusion_policy.common.sampler.get_val_mask."""
    val_mask = np.zeros(n_episodes, dtype=bool)
    if val_ratio <= 0:
        return val_mask
    n_val = min(max(1, round(n_episodes * val_ratio)), n_episodes - 1)
    val_mask[np.random.default_rng(seed=seed).choice(n_episodes, size=n_val, replace=False)] = True
    return val_mask


def dp_downsample_mask(mask: np.ndarray, max_n: int | None, seed: int) -> np.ndarray:
    """diffusion_policy.common.sampler.downsample_mask."""
    if max_n is None or mask.sum() <= max_n:
        return mask
    current = np.nonzero(mask)[0]
    chosen = current[np.random.default_rng(seed=seed).choice(len(current), size=int(max_n), replace=False)]
    train_mask = np.zeros_like(mask)
    train_mask[chosen] = True
    return train_mask


def dp_split(lengths: list[int], seed: int, val_ratio: float, max_train_episodes: int | None) -> dict:
    """Train/val episode indices, frames and anchors of Chi et al.'s split (PushTLowdimDataset)."""
    n = len(lengths)
    if not 0 <= val_ratio < 1:
        raise SystemExit(f"--val-ratio must lie in [0, 1), got {val_ratio}.")
    val_mask = dp_val_mask(n, val_ratio, seed)
    if max_train_episodes is not None and not 1 <= max_train_episodes <= n - val_mask.sum():
        raise SystemExit(
            f"--max-train-episodes must lie in [1, {n - val_mask.sum()}] for {n} episodes with "
            f"val_ratio {val_ratio}, got {max_train_episodes}."
        )
    train = np.nonzero(dp_downsample_mask(~val_mask, max_train_episodes, seed))[0].tolist()
    lengths_arr = np.asarray(lengths)
    return {
        "seed": seed,
        "val_ratio": val_ratio,
        "max_train_episodes": max_train_episodes,
        "val": np.nonzero(val_mask)[0].tolist(),
        "train": train,
        "frames": int(lengths_arr[train].sum()),
        "anchors": int(np.maximum(lengths_arr[train] - DROP_N_LAST_FRAMES, 0).sum()),
    }
