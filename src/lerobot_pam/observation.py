"""Per-step observation encoder (Appendix B.1): no temporal mixing.

Each observation step is encoded on its own: every camera through the RGB encoder
(``vision.RgbEncoder``: LeRobot's diffusion encoder, torchvision ResNet18 with GroupNorm in place of
BatchNorm, spatial softmax, random crop in training / center crop at inference, with a width and a
depth to choose), concatenated with the low-dimensional robot state and environment state.  Output (B, n_obs, feature_dim); the denoiser turns it into
cross-attention memory.
"""

from __future__ import annotations

import torch
from lerobot.utils.constants import OBS_ENV_STATE, OBS_IMAGES, OBS_STATE
from torch import Tensor, nn

from lerobot_pam.vision import RgbEncoder


class ObservationEncoder(nn.Module):
    """Each observation step encoded on its own (images + low-dim). Paper: App. B.1 (observation encoder)."""

    def __init__(self, config):
        super().__init__()
        self.camera_keys = list(config.image_features)
        self.use_state = config.robot_state_feature is not None
        self.use_env_state = config.env_state_feature is not None
        self.feature_dim = 0
        if self.use_state:
            self.feature_dim += config.robot_state_feature.shape[0]
        if self.use_env_state:
            self.feature_dim += config.env_state_feature.shape[0]
        if self.camera_keys:
            num_encoders = len(self.camera_keys) if config.use_separate_rgb_encoder_per_camera else 1
            self.rgb_encoders = nn.ModuleList(RgbEncoder(config) for _ in range(num_encoders))
            self.feature_dim += self.rgb_encoders[0].feature_dim * len(self.camera_keys)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """batch[OBS_STATE] (B, S, d_s), batch[OBS_IMAGES] (B, S, n_cams, C, H, W) -> (B, S, F)."""
        features = []
        if self.camera_keys:
            images = batch[OBS_IMAGES]
            batch_size, steps = images.shape[:2]
            flat = images.flatten(0, 1)  # (B*S, n_cams, C, H, W)
            per_camera = [
                self.rgb_encoders[min(i, len(self.rgb_encoders) - 1)](flat[:, i])
                for i in range(len(self.camera_keys))
            ]
            features.append(torch.cat(per_camera, dim=-1).unflatten(0, (batch_size, steps)))
        if self.use_state:
            features.append(batch[OBS_STATE])
        if self.use_env_state:
            features.append(batch[OBS_ENV_STATE])
        return torch.cat(features, dim=-1)
