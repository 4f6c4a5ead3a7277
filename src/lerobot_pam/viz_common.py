"""What the rollout visualizations share (viz.py: Push-T and the CLI; viz_aloha.py: ALOHA).

The overlay colors, the record of one rendered rollout, loading a checkpoint with its saved
processors, and a contact sheet of a rollout video. Nothing here knows an environment.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

SKETCH_COLOR = (255, 140, 0)  # orange: the sketch (remaining path, never executed)
CHUNK_COLOR = (0, 170, 255)  # blue: the action chunk that is executed


@dataclass
class RolloutResult:
    video_path: Path
    max_reward: float
    success: bool
    steps: int
    replans: int


def load_policy(checkpoint: str | Path, device: str = "cpu"):
    """A PAM checkpoint with its saved pre/post processors."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_pam.modeling_pam import PamPolicy

    policy = PamPolicy.from_pretrained(str(checkpoint))
    policy.config.device = device
    policy.to(device).eval()
    overrides = {"device_processor": {"device": device}}
    pre, post = make_pre_post_processors(
        policy.config, pretrained_path=str(checkpoint), preprocessor_overrides=overrides
    )
    return policy, pre, post


def write_contact_sheet(
    video_path: str | Path, output_path: str | Path, count: int = 4, max_height: int = 320
) -> Path:
    """`count` evenly spaced frames of a rollout video side by side in one PNG, each labelled with its step.

    Frames taller than `max_height` are shrunk to it (ALOHA's 480x640 would make a 2560-pixel sheet)."""
    import av

    try:
        with av.open(str(video_path)) as container:
            frames = [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]
    except av.FFmpegError as error:
        raise ValueError(
            f"{video_path} is not a readable video ({error}); pass the .mp4 the rollout wrote."
        ) from error
    if not frames:
        raise ValueError(f"{video_path} holds no video frames.")
    picks = np.unique(np.linspace(0, len(frames) - 1, count).round().astype(int))
    tiles = []
    for index in picks:
        tile = np.ascontiguousarray(frames[index])
        if tile.shape[0] > max_height:
            width = round(tile.shape[1] * max_height / tile.shape[0])
            tile = cv2.resize(tile, (width, max_height), interpolation=cv2.INTER_AREA)
        cv2.putText(
            tile, f"step {index}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA
        )
        tiles.append(tile)
    output_path = Path(output_path)
    output_path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(output_path), cv2.cvtColor(np.hstack(tiles), cv2.COLOR_RGB2BGR))
    return output_path
