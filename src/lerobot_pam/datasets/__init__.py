"""Push-T data for lerobot-pam: the zarr -> LeRobotDataset v3 porter and a small embedded subset.

The embedded subset (4 real demonstrations, 229 frames, source episodes
``EMBEDDED_SOURCE_EPISODES``) ships inside the package in both observation types and loads
offline::

    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot_pam.datasets import EMBEDDED_REPO_IDS, embedded_dataset_root

    obs_type = "environment_state_agent_pos"  # or "pixels_agent_pos"
    ds = LeRobotDataset(EMBEDDED_REPO_IDS[obs_type], root=embedded_dataset_root(obs_type))

Regenerate it with ``lerobot-pam-port-pusht --embedded [--zarr-path ...]`` (or
``python -m lerobot_pam.datasets.pusht --embedded``), i.e. :func:`build_embedded_datasets`.
"""

from .pusht import (
    EMBEDDED_REPO_IDS,
    EMBEDDED_SOURCE_EPISODES,
    KEYPOINTS,
    OBS_TYPES,
    PIXELS,
    build_embedded_datasets,
    embedded_dataset_root,
    port_pusht,
)

__all__ = [
    "EMBEDDED_REPO_IDS",
    "EMBEDDED_SOURCE_EPISODES",
    "KEYPOINTS",
    "OBS_TYPES",
    "PIXELS",
    "build_embedded_datasets",
    "embedded_dataset_root",
    "port_pusht",
]
