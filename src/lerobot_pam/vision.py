"""The per-camera RGB encoder (Appendix B.1): resize, crop, a ResNet trunk, spatial softmax.

The paper's encoder is LeRobot's ``DiffusionRgbEncoder``: torchvision's ResNet18 up to its last
stage, BatchNorm replaced by GroupNorm (``num_features // 16`` groups), a spatial softmax over the
last feature map, a linear layer and a ReLU; a random crop in training and a center crop at
inference. This module builds the same network from the same parts, with two more knobs that
LeRobot's class cannot express and that decide what an image step costs on a CPU:

- ``stages``: how many of the four residual stages are kept (4: ResNet18 in full; 3 drops the
  512-channel stage and 75% of the weights);
- ``width``: the channels of the first stage (64 in torchvision; 32 quarters the FLOPs).

With ``stages=4, width=64`` the trunk *is* torchvision's ``resnet18`` (same modules, same
initialization, same state-dict keys as LeRobot's encoder); other widths are assembled from
torchvision's ``BasicBlock`` and initialized as torchvision initializes a ResNet.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torchvision
from lerobot.policies.diffusion.modeling_diffusion import SpatialSoftmax
from torch import Tensor, nn
from torchvision.models.resnet import BasicBlock, conv1x1

TORCHVISION_WIDTH = 64  # channels of torchvision's first residual stage
BASIC_BLOCK_DEPTHS = {"resnet18": (2, 2, 2, 2), "resnet34": (3, 4, 6, 3)}  # blocks per stage


def resnet_trunk(backbone: str, weights: str | None, width: int, stages: int) -> nn.Sequential:
    """A ResNet up to (and including) residual stage `stages`: stem, then `stages` stages.

    Output channels: ``width * 2 ** (stages - 1)`` (times 4 for bottleneck ResNets at width 64).
    """
    if width == TORCHVISION_WIDTH:
        model = getattr(torchvision.models, backbone)(weights=weights)
        return nn.Sequential(*list(model.children())[: 4 + stages])  # conv1, bn1, relu, maxpool, layer1..
    if backbone not in BASIC_BLOCK_DEPTHS or weights is not None:
        raise ValueError(
            f"vision_backbone_width={width} builds a {backbone} from scratch out of BasicBlocks: use "
            f"{' or '.join(BASIC_BLOCK_DEPTHS)} without pretrained weights, or width {TORCHVISION_WIDTH}."
        )
    return basic_block_trunk(backbone, width, stages)


def basic_block_trunk(backbone: str, width: int, stages: int) -> nn.Sequential:
    """torchvision's ResNet layout (stem, stages of BasicBlocks) at any first-stage `width`."""
    layers: list[nn.Module] = [
        nn.Conv2d(3, width, kernel_size=7, stride=2, padding=3, bias=False),
        nn.BatchNorm2d(width),
        nn.ReLU(inplace=True),
        nn.MaxPool2d(kernel_size=3, stride=2, padding=1),
    ]
    in_channels = width
    for stage, depth in enumerate(BASIC_BLOCK_DEPTHS[backbone][:stages]):
        channels, stride = width * 2**stage, 1 if stage == 0 else 2
        downsample = None
        if stride != 1 or in_channels != channels:
            downsample = nn.Sequential(conv1x1(in_channels, channels, stride), nn.BatchNorm2d(channels))
        blocks = [BasicBlock(in_channels, channels, stride, downsample)]
        blocks += [BasicBlock(channels, channels) for _ in range(depth - 1)]
        layers.append(nn.Sequential(*blocks))
        in_channels = channels
    trunk = nn.Sequential(*layers)
    _torchvision_init(trunk)
    return trunk


def _torchvision_init(module: nn.Module) -> None:
    """torchvision's ResNet initialization: Kaiming-normal convolutions (fan out), unit norms."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
            nn.init.constant_(m.weight, 1)
            nn.init.constant_(m.bias, 0)


def batch_norm_to_group_norm(module: nn.Module) -> nn.Module:
    """Every BatchNorm2d replaced by GroupNorm with num_features // 16 groups (at least 1), in place."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            groups = max(1, child.num_features // 16)
            setattr(module, name, nn.GroupNorm(num_groups=groups, num_channels=child.num_features))
        else:
            batch_norm_to_group_norm(child)
    return module


class RgbEncoder(nn.Module):
    """One camera's image (B, C, H, W) in [0, 1] -> a feature (B, 2 * num_keypoints)."""

    def __init__(self, config):
        super().__init__()
        self.resize = torchvision.transforms.Resize(config.resize_shape) if config.resize_shape else None
        self.crop_shape = config.crop_shape
        if config.crop_shape is not None:
            self.center_crop = torchvision.transforms.CenterCrop(config.crop_shape)
            random = torchvision.transforms.RandomCrop(config.crop_shape)
            self.train_crop = random if config.crop_is_random else self.center_crop
        self.backbone = resnet_trunk(
            config.vision_backbone,
            config.pretrained_backbone_weights,
            config.vision_backbone_width,
            config.vision_backbone_stages,
        )
        if config.use_group_norm:
            batch_norm_to_group_norm(self.backbone)
        self.channels_last = config.channels_last
        channels, height, width = next(iter(config.image_features.values())).shape
        size = config.crop_shape or config.resize_shape or (height, width)
        with torch.no_grad():
            feature_map = self.backbone(torch.zeros(1, channels, *size))  # (1, C', h, w)
        self.pool = SpatialSoftmax(tuple(feature_map.shape[1:]), num_kp=config.spatial_softmax_num_keypoints)
        self.feature_dim = config.spatial_softmax_num_keypoints * 2
        self.out = nn.Linear(self.feature_dim, self.feature_dim)
        self.relu = nn.ReLU()
        if self.channels_last:
            self.backbone.to(memory_format=torch.channels_last)

    def forward(self, image: Tensor) -> Tensor:
        """image (B, C, H, W) -> (B, feature_dim); a random crop in training, the center crop otherwise."""
        if self.resize is not None:
            image = self.resize(image)
        if self.crop_shape is not None:
            image = self.train_crop(image) if self.training else self.center_crop(image)
        if self.channels_last:
            image = image.contiguous(memory_format=torch.channels_last)
        feature_map = self.backbone(image)  # (B, C', h, w)
        return self.relu(self.out(torch.flatten(self.pool(feature_map), start_dim=1)))


@contextmanager
def grids_of_checkpoint(model: nn.Module, saved_shapes: dict[str, tuple[int, ...]]) -> Iterator[list[str]]:
    """While a checkpoint trained at another input size loads into `model`: each spatial softmax whose
    ``pos_grid`` the checkpoint saved in another shape takes that shape, so the weights load; on leaving,
    it gets back the grid of `model`'s own input size. The grid is not learned (it is the (h * w, 2)
    coordinates in [-1, 1] of the last feature map's cells), so the weights keep their meaning: each
    keypoint is still a softmax-weighted mean position on the map, now over more (or fewer) cells.

    `saved_shapes`: the checkpoint's key -> shape. Yields the names of the modules whose grid differs."""
    kept = {}
    for name, module in model.named_modules():
        saved = saved_shapes.get(f"{name}.pos_grid")
        if isinstance(module, SpatialSoftmax) and saved is not None and tuple(saved) != module.pos_grid.shape:
            kept[name] = module.pos_grid
            module.pos_grid = torch.empty(
                tuple(saved), dtype=module.pos_grid.dtype, device=module.pos_grid.device
            )
    try:
        yield sorted(kept)
    finally:
        for name, grid in kept.items():
            model.get_submodule(name).pos_grid = grid
