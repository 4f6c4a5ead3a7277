"""lerobot-pam-export: the inference-only (EMA) copy samples exactly what the source samples."""

import json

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
