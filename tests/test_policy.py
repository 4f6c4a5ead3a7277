"""PamPolicy: config validation, DDP safety, EMA, overfitting, sampling and save/load."""

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_pam.configuration_pam import PamConfig
from lerobot_pam.modeling_pam import PamPolicy
from lerobot_pam.processor_pam import CONFIGURATION, SKETCH_MAX, SKETCH_MIN, SKETCH_TARGET

TINY = dict(n_layers=2, dim_model=32, n_heads=2, horizon=8, n_action_steps=4, attention_dropout=0.0)


def tiny_config(images: bool = False, **overrides) -> PamConfig:
    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (2,))}
    if images:
        inputs["observation.image"] = PolicyFeature(FeatureType.VISUAL, (3, 64, 64))
    else:
        inputs["observation.environment_state"] = PolicyFeature(FeatureType.ENV, (4,))
    kwargs = {**TINY, "crop_shape": (56, 56) if images else None, **overrides}
    return PamConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
        device="cpu",
        **kwargs,
    )


def fake_batch(config: PamConfig, num: int = 4, seed: int = 0) -> dict:
    gen = torch.Generator().manual_seed(seed)
    batch = {
        "observation.state": torch.rand(num, config.n_obs_steps, 2, generator=gen) * 2 - 1,
        "action": torch.rand(num, config.horizon, 2, generator=gen) * 2 - 1,
        SKETCH_TARGET: torch.rand(num, config.num_control_points - 1, 2, generator=gen) * 2 - 1,
    }
    if config.image_features:
        batch["observation.image"] = torch.rand(num, config.n_obs_steps, 3, 64, 64, generator=gen)
    else:
        batch["observation.environment_state"] = torch.rand(num, config.n_obs_steps, 4, generator=gen)
    return batch


def inference_obs(config: PamConfig, batch: dict) -> dict:
    obs = {k: v[:, -1] for k, v in batch.items() if k.startswith("observation.")}
    obs[SKETCH_MIN] = -torch.ones(config.num_control_points - 1, 2)
    obs[SKETCH_MAX] = torch.ones(config.num_control_points - 1, 2) * 3
    obs[CONFIGURATION] = torch.full((batch["action"].shape[0], 2), 100.0)
    return obs


@pytest.mark.parametrize(
    "overrides,match",
    [
        (dict(n_action_steps=20), "n_action_steps"),
        (dict(num_control_points=3), "num_control_points"),
        (dict(sketch_lead=1.5), "sketch_lead"),
        (dict(sampler="heun"), "sampler"),
        (dict(objective="flow", sampler="ddim"), "euler"),
        (dict(objective="score"), "objective"),
        (dict(attention="full"), "attention"),
        (dict(sketch_parameterization="speed"), "sketch_parameterization"),
    ],
)
def test_config_rejects_inconsistent_values(overrides, match):
    with pytest.raises(ValueError, match=match):
        tiny_config(**overrides)


def test_config_defaults_follow_table7():
    config = PamConfig()
    assert (config.n_obs_steps, config.horizon, config.n_action_steps) == (2, 16, 8)
    assert (config.n_layers, config.n_heads, config.dim_model) == (8, 4, 256)
    assert config.attention_dropout == 0.01 and config.crop_shape == (84, 84)
    assert config.optimizer_lr == 1e-4 and config.optimizer_betas == (0.9, 0.95)
    assert config.optimizer_weight_decay == 0.1 and config.optimizer_encoder_weight_decay == 1e-6
    assert config.scheduler_warmup_steps == 1000 and config.num_control_points == 12
    assert (config.sketch_loss_weight, config.action_loss_weight, config.sketch_lead) == (0.2, 1.0, 0.125)
    assert (config.sampler, config.num_inference_steps, config.sketch_lead_offset) == ("ddim", 16, 2)
    assert config.pretrained_backbone_weights is None
    assert PamConfig(objective="flow").sampler == "euler"


@pytest.mark.parametrize(
    "overrides", [{}, {"use_sketch": False}, {"objective": "flow"}, {"attention": "auxiliary_only"}]
)
def test_every_trainable_parameter_gets_a_gradient(overrides):
    """DDP safety: each forward uses every parameter."""
    config = tiny_config(images=True, **overrides)
    policy = PamPolicy(config)
    with torch.no_grad():  # zero-init heads/gates would block gradients to the layers before them
        for param in policy.model.parameters():
            param.add_(torch.randn_like(param) * 0.05)
    loss, _ = policy.forward(fake_batch(config))
    loss.backward()
    unused = [
        n
        for n, p in policy.model.named_parameters()
        if p.requires_grad and (p.grad is None or not p.grad.any())
    ]
    assert unused == []
    assert all(not p.requires_grad for p in policy.average.parameters())
    grouped = sum(len(g["params"]) for g in policy.get_optim_params())
    assert grouped == len(list(policy.model.parameters()))


@pytest.mark.parametrize("objective", ["diffusion", "flow"])
def test_tiny_model_overfits_a_handful_of_samples(objective):
    """Four samples with fixed levels and noise: the loss must fall by an order of magnitude."""
    torch.manual_seed(0)
    config = tiny_config(objective=objective, use_ema=False)
    policy = PamPolicy(config)
    batch = fake_batch(config, num=4)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=3e-3, weight_decay=0.0)

    def loss_at_fixed_draws():
        torch.manual_seed(7)  # the same levels and Gaussian noise at every step
        return policy.forward(batch)[0]

    with torch.no_grad():
        before = loss_at_fixed_draws().item()
    for _ in range(120):
        loss = loss_at_fixed_draws()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        assert loss_at_fixed_draws().item() < before / 10


def test_shared_time_training_ties_levels():
    for shared in (True, False):
        policy = PamPolicy(tiny_config(shared_time_training=shared))
        seen = {}
        original = policy.model.denoiser.forward

        def spy(sketch, action, sketch_level, action_level, memory):  # called within this iteration
            seen["levels"] = (sketch_level.clone(), action_level.clone())  # noqa: B023
            return original(sketch, action, sketch_level, action_level, memory)  # noqa: B023

        policy.model.denoiser.forward = spy
        policy.forward(fake_batch(policy.config, num=16))
        assert torch.equal(*seen["levels"]) == shared


def test_ema_tracks_weights_and_is_used_for_inference():
    config = tiny_config()
    policy = PamPolicy(config)
    before = [p.clone() for p in policy.average.parameters()]
    with torch.no_grad():
        for param in policy.model.parameters():
            param.add_(1.0)
    policy.update()  # first step: decay 1 - 2^-0.75 ~ 0.41
    moved = [(a - b).abs().mean().item() for a, b in zip(policy.average.parameters(), before)]
    assert all(0.3 < m < 0.8 for m in moved)
    assert int(policy.ema_step) == 1 and policy.inference_model is policy.average


def test_ema_copies_constant_buffers_instead_of_averaging_them():
    # the attention biases hold -inf, which an average turns into nan (and nan actions)
    config = tiny_config()
    policy = PamPolicy(config)
    for _ in range(3):
        policy.update()
    for (name, averaged), (_, live) in zip(
        policy.average.named_buffers(), policy.model.named_buffers(), strict=True
    ):
        assert torch.equal(averaged, live), name
    actions = policy.eval().predict_action_chunk(inference_obs(config, fake_batch(config, num=2)))
    assert torch.isfinite(actions).all()


def test_select_action_queues_and_decoded_sketch():
    config = tiny_config()
    policy = PamPolicy(config).eval()
    batch = fake_batch(config, num=2)
    calls = []
    joint, sketch_only = policy.average.denoiser.forward, policy.average.denoiser.forward_sketch
    policy.average.denoiser.forward = lambda *a: (calls.append(1), joint(*a))[1]
    policy.average.denoiser.forward_sketch = lambda *a: (calls.append(1), sketch_only(*a))[1]
    obs = inference_obs(config, batch)
    actions = [policy.select_action(obs) for _ in range(config.n_action_steps + 1)]
    assert actions[0].shape == (2, 2)
    assert len(calls) == 2 * policy.num_function_evaluations  # two replans of K + k_lead calls
    path = policy.last_sketch_path
    assert path.shape == (2, 64, 2)
    torch.testing.assert_close(path[:, 0], obs[CONFIGURATION])  # starts at the current configuration
    policy.reset()
    assert all(len(q) == 0 for q in policy._queues.values())


def test_predict_action_chunk_returns_sketch_and_is_seed_deterministic():
    config = tiny_config()
    policy = PamPolicy(config).eval()
    obs = inference_obs(config, fake_batch(config, num=3))
    a1, s1 = policy.predict_action_chunk(obs, return_sketch=True, generator=torch.Generator().manual_seed(5))
    a2, s2 = policy.predict_action_chunk(obs, return_sketch=True, generator=torch.Generator().manual_seed(5))
    assert a1.shape == (3, config.n_action_steps, 2) and s1.shape == (3, 64, 2)
    assert torch.equal(a1, a2) and torch.equal(s1, s2)
    assert a1.abs().max() <= 1.0
    with pytest.raises(KeyError, match="preprocessor"):
        policy.predict_action_chunk({k: v for k, v in obs.items() if k != SKETCH_MIN}, return_sketch=True)


def test_missing_sketch_target_gives_clear_error():
    config = tiny_config()
    batch = fake_batch(config)
    del batch[SKETCH_TARGET]
    with pytest.raises(KeyError, match="use_sketch=false"):
        PamPolicy(config).forward(batch)


def test_save_load_round_trip_gives_identical_actions(tmp_path):
    config = tiny_config()
    policy = PamPolicy(config)
    with torch.no_grad():
        for param in policy.model.parameters():
            param.add_(torch.randn_like(param) * 0.1)
    for _ in range(3):
        policy.update()
    policy.save_pretrained(tmp_path)
    loaded = PamPolicy.from_pretrained(tmp_path)
    policy.eval()
    obs = inference_obs(config, fake_batch(config, num=2))
    a1 = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    a2 = loaded.predict_action_chunk(obs, generator=torch.Generator().manual_seed(0))
    assert torch.equal(a1, a2)
    assert int(loaded.ema_step) == 3


@pytest.mark.parametrize("objective", ["diffusion", "flow"])
def test_sketch_only_calls_change_no_result(objective):
    """The k_lead calls that hold the actions run the sketch tokens alone; the chunk is unchanged."""
    config = tiny_config(objective=objective, sketch_lead=0.5)
    policy = PamPolicy(config).eval()
    with torch.no_grad():
        for param in policy.average.parameters():
            param.add_(torch.randn_like(param) * 0.1)
    obs = inference_obs(config, fake_batch(config, num=2))
    fast = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))
    policy.average.denoiser.sketch_reads_actions = True  # forces the joint pass on every call
    joint = policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(fast, joint, rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_compile_training_gives_the_eager_loss_and_gradients_and_keeps_the_state_dict():
    """compile_training compiles the training forward only: same loss and gradients, same keys."""
    eager, compiled = (PamPolicy(tiny_config(n_layers=1, compile_training=flag)) for flag in (False, True))
    compiled.load_state_dict(eager.state_dict())
    batch = fake_batch(eager.config)
    losses = []
    for policy in (eager, compiled):
        torch.manual_seed(3)
        loss, _ = policy.forward(batch)
        loss.backward()
        losses.append(loss)
    assert compiled._compiled_denoiser is not None and eager._compiled_denoiser is None
    torch.testing.assert_close(losses[1], losses[0], rtol=1e-5, atol=1e-6)
    for (name, p_eager), (_, p_compiled) in zip(eager.named_parameters(), compiled.named_parameters()):
        if p_eager.grad is not None:
            torch.testing.assert_close(p_compiled.grad, p_eager.grad, rtol=1e-4, atol=1e-6, msg=name)
    assert list(compiled.state_dict()) == list(eager.state_dict())


@pytest.mark.parametrize("use_sketch", [False, True])
def test_padding_mask_divides_the_action_loss_by_the_valid_steps(monkeypatch, use_sketch):
    """do_mask_loss_for_padding: padded steps count for nothing and the mean is over the valid ones
    (x d_a), as in LeRobot's diffusion policy, so frames near an episode end keep their full weight."""
    config = tiny_config(do_mask_loss_for_padding=True, use_sketch=use_sketch, sketch_loss_weight=0.5)
    policy = PamPolicy(config)
    batch = fake_batch(config)
    pad = torch.zeros(4, config.horizon, dtype=torch.bool)
    pad[0, -5:], pad[1, -2:] = True, True  # (B, H)
    batch["action_is_pad"] = pad
    errors = []
    mse = torch.nn.functional.mse_loss
    monkeypatch.setattr(
        torch.nn.functional, "mse_loss", lambda *a, **k: errors.append(mse(*a, **k)) or errors[-1]
    )
    loss, info = policy.forward(batch)
    action_error = errors[0]  # (B, H, d_a), the first call is the action stream's
    valid = ~pad
    action_loss = action_error[valid].sum() / (valid.sum() * action_error.shape[-1])
    expected = config.action_loss_weight * action_loss
    if use_sketch:
        expected = expected + config.sketch_loss_weight * errors[1].mean()
    torch.testing.assert_close(loss, expected)
    assert info["action_loss"] == pytest.approx(action_loss.item())
    # per example: each example's valid steps
    errors.clear()
    per_example, _ = policy.forward(batch, reduction="none")
    hand = torch.stack([errors[0][b][valid[b]].sum() / (valid[b].sum() * 2) for b in range(4)])
    if use_sketch:
        hand = hand + config.sketch_loss_weight * errors[1].mean(dim=(1, 2))
    torch.testing.assert_close(per_example, hand)


def test_padding_mask_without_the_pad_flags_names_the_fix():
    policy = PamPolicy(tiny_config(do_mask_loss_for_padding=True))
    with pytest.raises(ValueError, match="needs 'action_is_pad'.*do_mask_loss_for_padding=false"):
        policy.forward(fake_batch(policy.config))
