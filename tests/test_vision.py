"""The RGB encoder (vision.py): the default is LeRobot's diffusion encoder; width and depth shrink it."""

from __future__ import annotations

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionRgbEncoder
from torchvision.models.resnet import BasicBlock

from lerobot_pam.configuration_pam import PamConfig
from lerobot_pam.vision import RgbEncoder, basic_block_trunk, resnet_trunk

IMAGE = {"observation.image": PolicyFeature(type=FeatureType.VISUAL, shape=(3, 96, 96))}
STATE = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(2,))}
ACTION = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))}


def pam_config(**overrides) -> PamConfig:
    return PamConfig(device="cpu", input_features={**IMAGE, **STATE}, output_features=ACTION, **overrides)


def test_default_encoder_is_lerobots_diffusion_encoder():
    """Same seed -> the same modules, weights and features as DiffusionRgbEncoder (paper default)."""
    config = pam_config()
    reference_config = DiffusionConfig(
        input_features={**IMAGE, **STATE},
        output_features=ACTION,
        crop_shape=(84, 84),
        use_group_norm=True,
        pretrained_backbone_weights=None,
    )
    torch.manual_seed(0)
    ours = RgbEncoder(config).eval()
    torch.manual_seed(0)
    reference = DiffusionRgbEncoder(reference_config).eval()
    ours_state, reference_state = ours.state_dict(), reference.state_dict()
    assert list(ours_state) == list(reference_state)
    for key, value in reference_state.items():
        assert torch.equal(ours_state[key], value), key
    image = torch.rand(3, 3, 96, 96)
    torch.testing.assert_close(ours(image), reference(image), rtol=0, atol=0)


@pytest.mark.parametrize(
    ("width", "stages", "channels"), [(64, 3, 256), (32, 4, 256), (32, 3, 128), (16, 2, 32)]
)
def test_trunk_width_and_stages(width, stages, channels):
    trunk = resnet_trunk("resnet18", None, width, stages)
    assert len(trunk) == 4 + stages
    assert all(isinstance(block, BasicBlock) for stage in trunk[4:] for block in stage)
    assert trunk(torch.zeros(1, 3, 84, 84)).shape[1] == channels


def test_basic_block_trunk_has_torchvisions_layout():
    """At width 64 the hand-assembled trunk has resnet18's keys and shapes: only the width changes."""
    built = basic_block_trunk("resnet18", 64, 4).state_dict()
    reference = resnet_trunk("resnet18", None, 64, 4).state_dict()
    assert {k: v.shape for k, v in built.items()} == {k: v.shape for k, v in reference.items()}


def test_smaller_encoders_cost_fewer_weights():
    sizes = {
        (w, s): sum(
            p.numel()
            for p in RgbEncoder(pam_config(vision_backbone_width=w, vision_backbone_stages=s)).parameters()
        )
        for w, s in [(64, 4), (64, 3), (32, 4), (32, 3)]
    }
    assert sizes[64, 4] > sizes[64, 3] > sizes[32, 3]
    assert sizes[64, 4] > sizes[32, 4] > sizes[32, 3]
    assert sizes[64, 4] / sizes[32, 4] > 3.5  # width halves -> about a quarter of the weights


def test_resize_then_crop_and_channels_last():
    config = pam_config(
        resize_shape=(64, 64), crop_shape=(56, 56), channels_last=True, vision_backbone_stages=3
    )
    encoder = RgbEncoder(config)
    features = encoder.train()(torch.rand(4, 3, 96, 96))
    assert features.shape == (4, 64)
    encoder.eval()
    torch.testing.assert_close(encoder(torch.rand(2, 3, 96, 96)).shape, torch.Size([2, 64]))
    plain = RgbEncoder(pam_config(resize_shape=(64, 64), crop_shape=(56, 56), vision_backbone_stages=3))
    plain.load_state_dict(encoder.state_dict())
    image = torch.rand(2, 3, 96, 96)
    torch.testing.assert_close(plain.eval()(image), encoder(image), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (dict(vision_backbone_width=24), "multiple of 16"),
        (dict(vision_backbone_stages=5), "vision_backbone_stages must be 1-4"),
        (
            dict(vision_backbone_width=32, pretrained_backbone_weights="IMAGENET1K_V1", use_group_norm=False),
            "width",
        ),
    ],
)
def test_bad_encoder_settings_are_refused(overrides, message):
    with pytest.raises(ValueError, match=message):
        pam_config(**overrides)


def test_bottleneck_resnet_at_narrow_width_is_refused():
    with pytest.raises(ValueError, match="BasicBlocks"):
        resnet_trunk("resnet50", None, 32, 4)
