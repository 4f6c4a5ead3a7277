"""lerobot-pam-export: the inference-only (EMA) copy samples exactly what the source samples."""

import json
import logging

import pytest
import torch
from test_policy import fake_batch, inference_obs, tiny_config

from lerobot_pam.export import export, main
from lerobot_pam.modeling_pam import PamPolicy

PROCESSOR_FILES = {
    "policy_preprocessor.json": b'{"steps": []}',
    "policy_postprocessor_step_0_x.safetensors": b"\x01\x02",
}


def trained_checkpoint(path, steps: int = 3):
    """A tiny policy after a few AdamW steps at a high lr, so its EMA differs from its weights."""
    torch.manual_seed(0)
    policy = PamPolicy(tiny_config())
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-2)
    for step in range(steps):
        loss, _ = policy.forward(fake_batch(policy.config, num=8, seed=step))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
    policy.save_pretrained(path)
    for name, data in PROCESSOR_FILES.items():  # export copies them byte for byte
        (path / name).write_bytes(data)
    return policy.eval()


def chunk(policy, seed: int = 5):
    obs = inference_obs(policy.config, fake_batch(policy.config, num=2))
    return policy.predict_action_chunk(obs, return_sketch=True, generator=torch.Generator().manual_seed(seed))


def test_export_keeps_only_ema_weights_and_samples_identically(tmp_path):
    source = trained_checkpoint(tmp_path / "source")
    assert not all(torch.equal(a, b) for a, b in zip(source.model.parameters(), source.average.parameters()))
    export(tmp_path / "source", tmp_path / "export")

    exported = PamPolicy.from_pretrained(tmp_path / "export").eval()
    assert exported.average is None and not exported.config.use_ema
    assert not any(name.startswith("average.") for name in exported.state_dict())
    assert int(exported.ema_step) == 3
    source_actions, source_sketch = chunk(PamPolicy.from_pretrained(tmp_path / "source").eval())
    actions, sketch = chunk(exported)
    assert torch.equal(actions, source_actions) and torch.equal(sketch, source_sketch)
    # the trained (non-EMA) weights would sample something else: the export is the EMA, not a copy of `model`
    source.average = None
    assert not torch.equal(chunk(source)[0], actions)

    for name, data in PROCESSOR_FILES.items():
        assert (tmp_path / "export" / name).read_bytes() == data
    size = lambda d: (tmp_path / d / "model.safetensors").stat().st_size  # noqa: E731
    assert size("export") < 0.6 * size("source")
    provenance = json.loads((tmp_path / "export" / "export.json").read_text())
    assert provenance["weights"] == "EMA" and provenance["optimizer_steps"] == 3


def test_export_refuses_bad_folders_and_loses_nothing(tmp_path):
    with pytest.raises(SystemExit, match="no config.json"):
        export(tmp_path, tmp_path / "out")
    trained_checkpoint(tmp_path / "source", steps=1)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "keep.txt").write_text("mine")
    with pytest.raises(SystemExit, match="not empty"):
        main([f"--policy.path={tmp_path / 'source'}", f"--output-dir={tmp_path / 'busy'}"])
    assert (tmp_path / "busy" / "keep.txt").read_text() == "mine"
    for name in PROCESSOR_FILES:
        (tmp_path / "source" / name).unlink()
    with pytest.raises(SystemExit, match="no saved processors"):
        export(tmp_path / "source", tmp_path / "out")


def same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    return all(
        torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True)
    )


def test_an_export_loaded_with_ema_on_averages_from_its_own_weights(tmp_path, caplog):
    """`--policy.use_ema=true` on an EMA-only export: the average starts from the export's weights, not
    from the freshly built model's random ones (which the decay would then keep for thousands of steps),
    and LeRobot warns of no missing keys (the average's are expected to be absent)."""
    source = trained_checkpoint(tmp_path / "source")
    export(tmp_path / "source", tmp_path / "export")
    config = PamPolicy.config_class.from_pretrained(tmp_path / "export")
    config.use_ema = True
    with caplog.at_level(logging.WARNING):
        loaded = PamPolicy.from_pretrained(tmp_path / "export", config=config)
    assert loaded.average is not None
    assert same_weights(loaded.average, source.average) and same_weights(loaded.model, source.average)
    assert not [r for r in caplog.records if "key(s) when loading" in r.getMessage()], caplog.text


@pytest.mark.parametrize("resume", [False, True])
def test_fine_tuning_restarts_the_ema_from_the_evaluated_weights_and_resuming_continues_it(tmp_path, resume):
    """A training run that loads a checkpoint without --resume (fine-tuning) trains on from its EMA
    weights and averages anew from step 0; --resume keeps both weight sets and the step count; a full
    checkpoint and its export fine-tune from the same weights."""
    from types import SimpleNamespace

    from lerobot_pam.run_context import hand_over, release

    source = trained_checkpoint(tmp_path / "source")
    export(tmp_path / "source", tmp_path / "export")
    outside = PamPolicy.from_pretrained(tmp_path / "source")  # no training run: loaded as saved
    assert same_weights(outside.model, source.model) and int(outside.ema_step) == 3
    hand_over(SimpleNamespace(resume=resume))  # what lerobot-pam-train hands PAM
    try:
        loaded = PamPolicy.from_pretrained(tmp_path / "source")
        config = PamPolicy.config_class.from_pretrained(tmp_path / "export")
        config.use_ema = True
        from_export = PamPolicy.from_pretrained(tmp_path / "export", config=config)
    finally:
        release()
    if resume:
        assert same_weights(loaded.model, source.model) and same_weights(loaded.average, source.average)
        assert int(loaded.ema_step) == 3
    else:
        assert same_weights(loaded.model, source.average) and same_weights(loaded.average, source.average)
        assert int(loaded.ema_step) == 0 == int(from_export.ema_step)
        assert same_weights(from_export.model, loaded.model) and same_weights(
            from_export.average, loaded.average
        )


def test_n_fine_tuning_steps_leave_the_ema_a_fresh_run_would_have():
    """N optimizer steps from a loaded checkpoint: its saved EMA equals a fresh EMA (warm-up from step 0,
    started at the weights fine-tuning starts from) tracked beside it over the same N steps."""
    import copy
    import tempfile
    from pathlib import Path
    from types import SimpleNamespace

    from lerobot_pam.ema import ema_decay, update_average
    from lerobot_pam.run_context import hand_over, release

    with tempfile.TemporaryDirectory() as folder:
        trained_checkpoint(Path(folder), steps=5)
        hand_over(SimpleNamespace(resume=False))
        try:
            policy = PamPolicy.from_pretrained(folder)
        finally:
            release()
    policy.train()
    fresh = copy.deepcopy(policy.model)
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-2)
    config = policy.config
    for step in range(1, 9):
        loss, _ = policy.forward(fake_batch(config, num=8, seed=100 + step))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
        update_average(fresh, policy.model, ema_decay(step, config.ema_power, config.ema_max_decay))
    assert int(policy.ema_step) == 8
    assert same_weights(policy.average, fresh)
    assert not same_weights(policy.average, policy.model)


def test_a_checkpoint_trained_at_another_image_size_loads_with_this_configs_grid(tmp_path, caplog):
    """Fine-tuning at a larger input (e.g. 84 x 84 crops after 56 x 56 ones): every learned weight loads, and
    each spatial softmax keeps the coordinate grid of the new feature map, not the checkpoint's."""
    torch.manual_seed(0)
    source = PamPolicy(tiny_config(images=True, crop_shape=(32, 32), vision_backbone_stages=3))  # a 2 x 2 map
    source.save_pretrained(tmp_path / "small")
    config = PamPolicy.config_class.from_pretrained(tmp_path / "small")
    config.crop_shape = None  # the whole 64 x 64 frame: a 4 x 4 map
    with caplog.at_level(logging.INFO):
        loaded = PamPolicy.from_pretrained(tmp_path / "small", config=config)
    fresh = PamPolicy(config)
    saved, kept = source.state_dict(), loaded.state_dict()
    grids = [key for key in saved if key.endswith(".pos_grid")]  # the model's and its average's
    assert grids and all(saved[key].shape == (4, 2) and kept[key].shape == (16, 2) for key in grids)
    assert all(torch.equal(kept[key], fresh.state_dict()[key]) for key in grids)
    assert all(torch.equal(kept[key], value) for key, value in saved.items() if key not in grids)
    assert "trained at another image size" in caplog.text
    chunk(loaded)  # and it samples at the new size
    caplog.clear()
    with caplog.at_level(logging.INFO):
        PamPolicy.from_pretrained(tmp_path / "small")
    assert "another image size" not in caplog.text
