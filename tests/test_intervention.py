"""Sketch intervention (Figure 7): recording and replaying sketch denoising trajectories."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lerobot_pam.datasets import EMBEDDED_REPO_IDS, KEYPOINTS, embedded_dataset_root
from lerobot_pam.noise import DiffusionObjective
from lerobot_pam.sampler import discrete_schedule, staggered_sample

BIN = Path(sys.executable).parent


# ------------------------------------------------------------------ the sampler hook (fast)


def _toy_sampler(sketch_hook=None, sketch_start=0.0):
    """A denoiser whose action output reads the sketch: u_a = a - mean(z), u_z = z."""
    schedule = discrete_schedule(DiffusionObjective(sampler="ddim").inference_levels(8), 1 / 4)
    calls = []

    def denoise(z, a, call):
        calls.append((call.sketch_level, call.action_level))
        return 0.5 * z, 0.5 * (a - z.mean())

    def update(x, u, level, next_level):
        return x - u

    z, a = staggered_sample(
        denoise, update, torch.full((1, 3, 2), 1.0 + sketch_start), torch.ones(1, 4, 2), schedule, sketch_hook=sketch_hook
    )
    return z, a, calls, schedule


def test_hook_sees_every_call_and_identity_hook_changes_nothing():
    seen = []
    z, a, calls, schedule = _toy_sampler(lambda k, call, sketch: seen.append((k, call, sketch.clone())) or sketch)
    z0, a0, calls0, _ = _toy_sampler()
    assert [k for k, _, _ in seen] == list(range(len(schedule))) and len(calls) == len(calls0) == len(schedule)
    assert [call for _, call, _ in seen] == list(schedule)
    assert torch.equal(a, a0) and torch.equal(z, z0)


def test_replaying_a_recorded_trajectory_reproduces_and_a_donor_changes():
    from lerobot_pam.intervention import SketchRecorder, SketchReplay

    recorder, donor = SketchRecorder(), SketchRecorder()
    _, actions, _, _ = _toy_sampler(recorder)
    _, donor_actions, _, _ = _toy_sampler(donor, sketch_start=1.0)  # another sketch start
    _, replayed, _, _ = _toy_sampler(SketchReplay(recorder.trajectory), sketch_start=5.0)  # own start ignored
    _, transplanted, _, _ = _toy_sampler(SketchReplay(donor.trajectory))
    assert torch.equal(replayed, actions)
    assert torch.equal(transplanted, donor_actions) and not torch.equal(transplanted, actions)


# ------------------------------------------------------------------ a tiny trained checkpoint (slow)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """2 steps on the embedded keypoints data. lr 0.1 without warmup or EMA so the adaLN-zero gates
    leave zero after two steps; at the default warmup the actions depend on the sketch only below
    float32 resolution."""
    out = tmp_path_factory.mktemp("intervention") / "train"
    cmd = [
        str(BIN / "lerobot-train"), f"--dataset.repo_id={EMBEDDED_REPO_IDS[KEYPOINTS]}",
        f"--dataset.root={embedded_dataset_root(KEYPOINTS)}", "--policy.type=pam", "--policy.device=cpu",
        "--policy.n_layers=2", "--policy.dim_model=64", "--policy.n_heads=2", "--policy.num_inference_steps=4",
        "--policy.optimizer_lr=0.1", "--policy.scheduler_warmup_steps=0", "--policy.use_ema=false",
        "--steps=2", "--batch_size=4", "--save_freq=2", "--env_eval_freq=0", "--log_freq=1", "--num_workers=0",
        f"--output_dir={out}", "--wandb.enable=false",
    ]
    env = {**os.environ, "WANDB_MODE": "disabled", "HF_HUB_OFFLINE": "1", "PYTHONWARNINGS": "ignore"}
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert result.returncode == 0, result.stderr[-4000:]
    return out / "checkpoints" / "000002" / "pretrained_model"


@pytest.fixture(scope="module")
def setup(checkpoint):
    from lerobot_pam import intervention
    from lerobot_pam.viz import load_policy

    policy, pre, post = load_policy(checkpoint)
    dataset, keys = intervention.open_dataset(EMBEDDED_REPO_IDS[KEYPOINTS], embedded_dataset_root(KEYPOINTS), policy.config)
    batches = {i: pre(intervention.observation_window(dataset, i, keys)) for i in (30, 29, 59)}
    generator = torch.Generator().manual_seed(0)
    num = 3
    expand = lambda b: {k: v.expand(num, *v.shape[1:]) if torch.is_tensor(v) and v.ndim and v.shape[0] == 1 else v  # noqa: E731
                        for k, v in b.items()}
    noise = {
        "action": torch.randn(num, policy.config.horizon, 2, generator=generator),
        "action_other": torch.randn(num, policy.config.horizon, 2, generator=generator),
        "sketch": torch.randn(num, policy.config.num_control_points - 1, policy.config.sketch_dim, generator=generator),
    }
    return policy, post, {i: expand(b) for i, b in batches.items()}, noise


def _count_denoiser_calls(policy, fn):
    """Network evaluations: joint passes plus sketch-only passes (the calls that hold the actions)."""
    denoiser = policy.inference_model.denoiser
    calls = []
    handle = denoiser.register_forward_hook(lambda *_: calls.append(1))
    sketch_only = denoiser.forward_sketch
    denoiser.forward_sketch = lambda *args: (calls.append(1), sketch_only(*args))[1]
    try:
        out = fn()
    finally:
        handle.remove()
        del denoiser.forward_sketch
    return out, len(calls)


@pytest.mark.slow
def test_replaying_own_trajectory_is_bit_exact_and_nfe_unchanged(setup):
    from lerobot_pam.intervention import record_sketch, replay_sketch

    policy, _, batches, noise = setup
    policy.reset()
    native, native_calls = _count_denoiser_calls(
        policy, lambda: policy.predict_action_chunk(batches[30], noise=noise["action"], sketch_noise=noise["sketch"])
    )
    (recorded, trajectory), record_calls = _count_denoiser_calls(
        policy, lambda: record_sketch(policy, batches[30], noise["action"], noise["sketch"])
    )
    replayed, replay_calls = _count_denoiser_calls(policy, lambda: replay_sketch(policy, batches[30], noise["action"], trajectory))
    assert torch.equal(recorded, native) and torch.equal(replayed, native)
    assert native_calls == record_calls == replay_calls == policy.num_function_evaluations == len(trajectory)


@pytest.mark.slow
def test_a_different_donor_and_the_action_noise_change_the_actions(setup):
    from lerobot_pam.intervention import record_sketch, replay_sketch

    policy, _, batches, noise = setup
    native, own = record_sketch(policy, batches[30], noise["action"], noise["sketch"])
    _, donor = record_sketch(policy, batches[59], noise["action"], noise["sketch"])
    assert not torch.equal(donor, own)
    transplanted = replay_sketch(policy, batches[30], noise["action"], donor)
    assert (transplanted - native).abs().max() > 1e-6
    resampled = replay_sketch(policy, batches[30], noise["action_other"], own)
    assert (resampled - native).abs().max() > 1e-3


@pytest.mark.slow
def test_console_script_writes_table_json_and_plot(checkpoint, tmp_path, capsys):
    from lerobot_pam.intervention import main

    out = tmp_path / "out"
    assert main([
        f"--policy.path={checkpoint}", f"--dataset.root={embedded_dataset_root(KEYPOINTS)}",
        f"--dataset.repo_id={EMBEDDED_REPO_IDS[KEYPOINTS]}", "--frame-index=30", "--donor-different=+25",
        "--num-sketches=3", "--num-action-noises=2", f"--output-dir={out}",
    ]) == 0
    result = json.loads((out / "intervention.json").read_text())
    assert (out / "intervention.png").stat().st_size > 0
    assert {f["index"] for f in result["frames"].values()} == {30, 29, 55}
    assert set(result["displacement"]) == {"same_route", "different_route", "action_noise"}
    assert all(len(v) == 8 for v in result["displacement"].values()) and result["units"] == "pixels"
    assert result["displacement"]["action_noise"][7] > 0
    assert "| different route |" in capsys.readouterr().out
