"""Keypoint Push-T as a LeRobotDataset: ported once from Diffusion Policy's replay zarr, then read back."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
ZARR = REPO.parent / "shared" / "data" / "pusht_cchi_v7_replay.zarr"
REPO_ID = "local/pusht_keypoints"
OBS_TYPE = "environment_state_agent_pos"
DATA_ROOT = REPO / "data" / "pusht_keypoints"  # the full port the model-only timings read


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
