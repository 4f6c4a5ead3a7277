"""Masks proven by perturbation: what a token may not read cannot change its output."""

import pytest
import torch

from lerobot_pam.denoiser import JointDenoiser, target_masks

NUM_SKETCH, HORIZON, NUM_OBS = 5, 6, 2


def make_denoiser(attention: str, use_sketch: bool = True) -> JointDenoiser:
    torch.manual_seed(0)
    net = JointDenoiser(
        action_dim=2,
        horizon=HORIZON,
        obs_feature_dim=7,
        num_obs=NUM_OBS,
        sketch_dim=3 if use_sketch else None,
        num_sketch_tokens=NUM_SKETCH,
        dim=32,
        n_layers=2,
        n_heads=4,
        dropout=0.0,
        attention=attention,
    ).eval()
    with torch.no_grad():  # zero-initialized modulations/heads would make every output 0
        for param in net.parameters():
            param.normal_(std=0.3)
    return net


def run(net, sketch, action, obs):
    levels = torch.tensor([10.0, 50.0])
    return net(sketch, action, levels, levels + 3, net.encode_memory(obs))


def inputs():
    torch.manual_seed(1)
    return torch.randn(2, NUM_SKETCH, 3), torch.randn(2, HORIZON, 2), torch.randn(2, NUM_OBS, 7)


def test_block_causal_sketch_outputs_ignore_actions_bit_identically():
    net = make_denoiser("block_causal")
    sketch, action, obs = inputs()
    z1, a1 = run(net, sketch, action, obs)
    z2, a2 = run(net, sketch, action + torch.randn_like(action) * 5, obs)
    assert torch.equal(z1, z2)
    assert not torch.allclose(a1, a2)


def test_bidirectional_sketch_outputs_read_actions():
    net = make_denoiser("bidirectional")
    sketch, action, obs = inputs()
    z1, _ = run(net, sketch, action, obs)
    z2, _ = run(net, sketch, action + torch.randn_like(action) * 5, obs)
    assert not torch.allclose(z1, z2)


@pytest.mark.parametrize("attention", ["block_causal", "auxiliary_only"])
def test_causal_within_each_stream(attention):
    net = make_denoiser(attention)
    sketch, action, obs = inputs()
    z1, a1 = run(net, sketch, action, obs)
    later_sketch, later_action = sketch.clone(), action.clone()
    later_sketch[:, 3:] += 4.0
    later_action[:, 2:] += 4.0
    z2, a2 = run(net, later_sketch, later_action, obs)
    assert torch.equal(z1[:, :3], z2[:, :3]) and not torch.allclose(z1[:, 3:], z2[:, 3:])
    if attention == "auxiliary_only":  # actions read no sketch at all
        assert torch.equal(a1[:, :2], a2[:, :2])


def test_block_causal_actions_read_every_sketch_token_and_auxiliary_reads_none():
    sketch, action, obs = inputs()
    last_sketch = sketch.clone()
    last_sketch[:, -1] += 4.0
    for attention, should_change in [("block_causal", True), ("auxiliary_only", False)]:
        net = make_denoiser(attention)
        _, a1 = run(net, sketch, action, obs)
        _, a2 = run(net, last_sketch, action, obs)
        assert torch.equal(a1[:, :1], a2[:, :1]) != should_change


def test_action_queries_read_observations_up_to_their_time_index():
    net = make_denoiser("block_causal")
    sketch, action, obs = inputs()
    changed = obs.clone()
    changed[:, 1] += 3.0  # the second observation step
    z1, a1 = run(net, sketch, action, obs)
    z2, a2 = run(net, sketch, action, changed)
    assert not torch.allclose(z1, z2)  # sketch queries read all observation steps
    # action 0 is aligned with observation step 0; but it reads sketch tokens that read step 1
    self_mask, memory_mask = target_masks(NUM_SKETCH, HORIZON, NUM_OBS, "block_causal")
    assert memory_mask[:NUM_SKETCH].all()
    assert memory_mask[NUM_SKETCH].tolist() == [True, False]
    assert memory_mask[NUM_SKETCH + 1 :].all()
    aux = make_denoiser("auxiliary_only")
    _, a1 = run(aux, sketch, action, obs)
    _, a2 = run(aux, sketch, action, changed)
    assert torch.equal(a1[:, 0], a2[:, 0]) and not torch.allclose(a1[:, 1:], a2[:, 1:])


def test_mask_shapes_and_bidirectional_memory():
    self_mask, memory_mask = target_masks(NUM_SKETCH, HORIZON, NUM_OBS, "block_causal")
    assert self_mask.shape == (11, 11) and memory_mask.shape == (11, NUM_OBS)
    assert not self_mask[:NUM_SKETCH, NUM_SKETCH:].any()  # sketch never reads actions
    assert self_mask[NUM_SKETCH:, :NUM_SKETCH].all()  # actions read every sketch token
    self_mask, memory_mask = target_masks(NUM_SKETCH, HORIZON, NUM_OBS, "bidirectional")
    assert self_mask.all() and memory_mask.all()
    with pytest.raises(ValueError, match="Unknown attention"):
        target_masks(2, 2, 1, "sideways")


def test_zero_initialized_heads_and_modulations():
    torch.manual_seed(0)
    net = JointDenoiser(2, HORIZON, 7, NUM_OBS, 3, NUM_SKETCH, dim=32, n_layers=2, n_heads=4)
    sketch, action, obs = inputs()
    z, a = run(net, sketch, action, obs)
    assert torch.count_nonzero(z) == 0 and torch.count_nonzero(a) == 0
    for block in net.blocks:
        assert torch.count_nonzero(block.modulation[-1].weight) == 0


def test_action_only_backbone_has_no_sketch_parameters():
    net = make_denoiser("block_causal", use_sketch=False)
    assert not any("sketch" in name for name, _ in net.named_parameters())
    _, action, obs = inputs()
    z, a = net(None, action, None, torch.tensor([3.0, 4.0]), net.encode_memory(obs))
    assert z is None and a.shape == action.shape


@pytest.mark.parametrize("attention", ["block_causal", "auxiliary_only"])
def test_sketch_only_pass_matches_the_joint_pass(attention):
    net = make_denoiser(attention)
    sketch, action, obs = inputs()
    levels = torch.tensor([10.0, 50.0])
    memory = net.encode_memory(obs)
    joint, _ = net(sketch, action, levels, levels + 3, memory)
    torch.testing.assert_close(net.forward_sketch(sketch, levels, memory), joint, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="read no action"):
        make_denoiser("bidirectional").forward_sketch(sketch, levels, memory)


@pytest.mark.parametrize("attention", ["block_causal", "auxiliary_only", "bidirectional"])
def test_prepared_memory_gives_the_same_numbers_as_the_raw_memory(attention):
    # the sampler computes each block's cross-attention keys/values once per chunk and reuses them
    net = make_denoiser(attention)
    sketch, action, obs = inputs()
    levels = torch.tensor([10.0, 50.0])
    memory = net.encode_memory(obs)
    prepared = net.prepare_memory(memory)
    assert len(prepared) == len(net.blocks) and prepared[0][0].shape == (
        2,
        4,
        NUM_OBS,
        8,
    )  # (B, heads, S, D/h)
    for raw, reused in zip(
        net(sketch, action, levels, levels + 3, memory), net(sketch, action, levels, levels + 3, prepared)
    ):
        assert torch.equal(raw, reused)
    if attention != "bidirectional":
        assert torch.equal(
            net.forward_sketch(sketch, levels, memory), net.forward_sketch(sketch, levels, prepared)
        )


def test_attention_biases_are_the_masks():
    net = make_denoiser("block_causal")
    self_mask, memory_mask = target_masks(NUM_SKETCH, HORIZON, NUM_OBS, "block_causal")
    assert torch.equal(net.self_bias == 0, self_mask) and torch.equal(net.self_bias.isneginf(), ~self_mask)
    assert torch.equal(net.memory_bias == 0, memory_mask)
