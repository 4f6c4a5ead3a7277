"""Training and evaluation never go silently wrong: NaN/inf data, losses, weights and actions,
missing observation features, swallowed config messages and noisy decoder fallbacks all stop
with a message that names the problem and the fix."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from clis import BIN, run, train_command
from lerobot.configs.types import FeatureType
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.utils.feature_utils import dataset_to_policy_features
from test_policy import fake_batch, inference_obs, tiny_config

from lerobot_pam.checkpoints import shipped_checkpoint
from lerobot_pam.configuration_pam import PamConfig
from lerobot_pam.datasets import EMBEDDED_REPO_IDS, KEYPOINTS, PIXELS, embedded_dataset_root
from lerobot_pam.finite import check_dataset_finite
from lerobot_pam.modeling_pam import PamPolicy
from lerobot_pam.processor_pam import make_pam_pre_post_processors

BAD_EPISODE, BAD_FRAMES = 2, (5, 9)  # frame_index values poisoned in the `action` column


def poisoned_copy(tmp_path: Path, column: str = "action", value: float = float("nan")) -> Path:
    """A copy of the embedded keypoint dataset with `value` in `column` at BAD_EPISODE / BAD_FRAMES
    (same schema and metadata, only those values changed)."""
    root = tmp_path / "pusht_keypoints_nan"
    shutil.copytree(embedded_dataset_root(KEYPOINTS), root)
    path = next((root / "data").glob("**/*.parquet"))
    table = pq.read_table(path)
    values = np.stack(table[column].to_numpy(zero_copy_only=False)).astype(np.float32)  # (F, d)
    rows = (table["episode_index"].to_numpy() == BAD_EPISODE) & np.isin(
        table["frame_index"].to_numpy(), BAD_FRAMES
    )
    values[rows, 0] = value
    poisoned = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), pa.float32()), values.shape[1])
    index = table.schema.get_field_index(column)
    pq.write_table(table.set_column(index, table.schema.field(index), poisoned), path)
    return root


def dataset_config(meta) -> PamConfig:
    features = dataset_to_policy_features(meta.features)
    config = PamConfig(
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
        device="cpu",
    )
    config._runtime_dataset_meta = meta
    return config


def cli(cmd: list[str]) -> subprocess.CompletedProcess:
    """A CLI that is expected to fail: the test reads its exit code and messages."""
    return run(cmd, check=False)


def train_cmd(root: Path, output_dir: Path, steps: int, *extra: str) -> list[str]:
    """A tiny run on keypoint data at `root`, a checkpoint every step."""
    return train_command(EMBEDDED_REPO_IDS[KEYPOINTS], root, output_dir, steps, *extra, save_freq=1)


# ---------------------------------------------------------------------- 1. NaN/inf data at set-up


def test_nan_action_is_rejected_at_setup_naming_column_episode_and_frame(tmp_path):
    meta = LeRobotDatasetMetadata(EMBEDDED_REPO_IDS[KEYPOINTS], root=poisoned_copy(tmp_path))
    with pytest.raises(ValueError) as error:
        make_pam_pre_post_processors(dataset_config(meta), dataset_stats=meta.stats)
    message = str(error.value)
    assert "'action'" in message and "2 non-finite value(s) in 2 frame(s)" in message
    assert f"episode {BAD_EPISODE}, frame_index {BAD_FRAMES[0]} (value nan)" in message
    assert "observation.state" not in message  # only the poisoned column is named


def test_inf_in_an_input_feature_is_named_too(tmp_path):
    root = poisoned_copy(tmp_path, column="observation.environment_state", value=float("-inf"))
    with pytest.raises(ValueError, match=r"'observation.environment_state'.*frame_index 5 \(value -inf\)"):
        check_dataset_finite(root, ["observation.state", "observation.environment_state", "action"])


def test_only_the_training_episodes_are_checked(tmp_path):
    meta = LeRobotDatasetMetadata(EMBEDDED_REPO_IDS[KEYPOINTS], root=poisoned_copy(tmp_path))
    meta.training_episodes = [0, 1, 3]  # the poisoned episode is held out
    make_pam_pre_post_processors(dataset_config(meta), dataset_stats=meta.stats)
    meta.training_episodes = [BAD_EPISODE]
    with pytest.raises(ValueError, match=f"episode {BAD_EPISODE}, frame_index {BAD_FRAMES[0]}"):
        make_pam_pre_post_processors(dataset_config(meta), dataset_stats=meta.stats)


def test_clean_embedded_datasets_pass():
    check_dataset_finite(
        embedded_dataset_root(KEYPOINTS), ["observation.state", "observation.environment_state", "action"]
    )
    check_dataset_finite(embedded_dataset_root(PIXELS), ["observation.state", "action", "observation.image"])


# ---------------------------------------------------------------------- 2. non-finite loss


def poison(module: torch.nn.Module) -> None:
    with torch.no_grad():
        for param in module.parameters():
            param.fill_(float("nan"))


@pytest.mark.parametrize("use_ema", [True, False])
def test_non_finite_loss_names_the_step_and_the_stream(use_ema):
    policy = PamPolicy(tiny_config(use_ema=use_ema))
    batch = fake_batch(policy.config)
    for _ in range(3):  # three good optimizer steps
        policy.forward(batch)
        policy.update()
    poison(policy.model.denoiser.sketch_out)  # only the sketch stream's output head
    with pytest.raises(
        FloatingPointError, match=r"at training step 4: \{'sketch_loss': nan\} \(sketch stream\)"
    ):
        policy.forward(batch)
    restored = PamPolicy(tiny_config(use_ema=use_ema))  # the step count survives a save / resume
    restored.load_state_dict(policy.state_dict())
    poison(restored.model.denoiser)
    with pytest.raises(
        FloatingPointError, match=r"step 4: .*'action_loss': nan.*action stream and sketch stream"
    ):
        restored.forward(batch)


def test_a_diverging_optimizer_stops_at_the_first_bad_step():
    """A real divergence (absurd learning rate): the step count is right without EMA too."""
    policy = PamPolicy(tiny_config(use_ema=False, attention_dropout=0.0))
    optimizer = torch.optim.SGD(policy.parameters(), lr=1e30)
    batch = fake_batch(policy.config)
    with pytest.raises(FloatingPointError, match="non-finite at training step") as error:
        for _ in range(20):
            loss, _ = policy.forward(batch)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            policy.update()
    step = int(str(error.value).split("training step ")[1].split(":")[0])
    assert step == int(policy.ema_step) + 1 >= 2


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_a_non_finite_gradient_stops_the_optimizer_step_and_keeps_the_weights(bad):
    """A finite loss with a non-finite gradient (an overflow in backward): the optimizer step refuses it,
    whatever optimizer LeRobot built, and no weight changes."""
    policy = PamPolicy(tiny_config(use_ema=False))
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    batch = fake_batch(policy.config)
    loss, _ = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss)
    weight = policy.model.denoiser.action_out.weight
    weight.grad[0, 0] = bad
    before = {name: tensor.clone() for name, tensor in policy.state_dict().items()}
    with pytest.raises(
        FloatingPointError, match=r"gradients went non-finite at training step 1: the loss was finite"
    ):
        optimizer.step()
    assert all(torch.equal(before[name], tensor) for name, tensor in policy.state_dict().items())
    torch.nn.utils.clip_grad_norm_(
        policy.parameters(), 10.0
    )  # what LeRobot does first: every gradient NaN now
    with pytest.raises(
        FloatingPointError, match=r"in (1|68) of 68 parameter gradients \(e\.g\. \['model\.denoiser"
    ):
        optimizer.step()


def test_a_policy_pickles_and_its_copy_keeps_the_gradient_guard():
    """torch.save(policy) (spawned workers, some tooling) pickles the whole module, guard tags included; the
    loaded copy refuses a non-finite gradient as the original does, naming its own step."""
    import io

    policy = PamPolicy(tiny_config(use_ema=False))
    policy.ema_step.fill_(6)
    buffer = io.BytesIO()
    torch.save(policy, buffer)
    loaded = torch.load(io.BytesIO(buffer.getvalue()), weights_only=False)
    assert all(torch.equal(a, b) for a, b in zip(policy.state_dict().values(), loaded.state_dict().values()))
    weight = loaded.model.denoiser.action_out.weight
    assert weight._pam_gradient_guard.policy() is loaded
    del policy  # the copy's guard points at the copy, not at the original
    loss, _ = loaded.forward(fake_batch(loaded.config))
    loss.backward()
    weight.grad[0, 0] = float("nan")
    with pytest.raises(
        FloatingPointError, match=r"at training step 7: .*\['model\.denoiser\.action_out\.weight'\]"
    ):
        torch.optim.AdamW(loaded.get_optim_params(), lr=1e-3).step()


def test_an_optimizer_without_pam_parameters_is_left_alone():
    PamPolicy(tiny_config())  # installs the hook
    layer = torch.nn.Linear(2, 2)
    layer(torch.ones(1, 2)).sum().backward()
    layer.weight.grad[0, 0] = float("nan")
    torch.optim.SGD(layer.parameters(), lr=0.1).step()  # not PAM's: no error


# ---------------------------------------------------------------------- 3. checkpoint loading


@pytest.fixture
def checkpoint(tmp_path) -> Path:
    path = tmp_path / "checkpoint"
    PamPolicy(tiny_config()).save_pretrained(path)
    return path


def model_file_of(path: Path) -> Path:
    return path / "model.safetensors"


def test_non_finite_weights_are_an_error_naming_the_file(tmp_path):
    policy = PamPolicy(tiny_config())
    poison(policy.average.denoiser.action_out)
    policy.save_pretrained(tmp_path / "diverged")
    with pytest.raises(
        ValueError, match=r"diverged/model.safetensors holds NaN/inf weights .*average.denoiser.action_out"
    ):
        PamPolicy.from_pretrained(tmp_path / "diverged")


@pytest.mark.parametrize("fill", [b"\xff", b"\x00"])
def test_overwritten_middle_bytes_are_an_error_naming_the_file(checkpoint, fill):
    model_file = model_file_of(checkpoint)
    data = bytearray(model_file.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 512] = fill * 512  # header intact, weights altered
    model_file.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"checkpoint/model.safetensors is corrupt.*re-download it"):
        PamPolicy.from_pretrained(checkpoint)


def test_truncated_file_is_an_error_naming_the_file(checkpoint):
    model_file = model_file_of(checkpoint)
    model_file.write_bytes(model_file.read_bytes()[: model_file.stat().st_size // 2])
    with pytest.raises(
        ValueError, match=r"checkpoint/model.safetensors: it is corrupt or truncated.*Re-save it"
    ):
        PamPolicy.from_pretrained(checkpoint)


def test_intact_checkpoint_loads_to_the_same_weights(tmp_path):
    policy = PamPolicy(tiny_config())
    policy.update()
    policy.save_pretrained(tmp_path / "intact")
    restored = PamPolicy.from_pretrained(tmp_path / "intact").state_dict()
    assert restored.keys() == policy.state_dict().keys()
    assert all(torch.equal(restored[name], tensor) for name, tensor in policy.state_dict().items())


# ---------------------------------------------------------------------- 4. non-finite actions at inference


def test_non_finite_actions_never_leave_the_policy():
    policy = PamPolicy(tiny_config()).eval()
    obs = inference_obs(policy.config, fake_batch(policy.config))
    bad_obs = {**obs, "observation.environment_state": obs["observation.environment_state"].clone()}
    bad_obs["observation.environment_state"][0, 1] = float("nan")
    with pytest.raises(
        FloatingPointError, match=r"non-finite actions.*NaN/inf in \['observation.environment_state'\]"
    ):
        policy.select_action(bad_obs)
    policy.reset()
    poison(policy.inference_model.denoiser.action_out)
    with pytest.raises(FloatingPointError, match="observation is finite, so check the checkpoint's weights"):
        policy.predict_action_chunk(obs)


@pytest.mark.parametrize(
    "objective,sampler", [("diffusion", "ddim"), ("diffusion", "ddpm"), ("flow", "euler")]
)
@pytest.mark.parametrize("bad", [float("inf"), -float("inf"), float("nan")])
def test_infinite_actions_are_caught_before_the_clamp(monkeypatch, objective, sampler, bad):
    """The clamp to clip_sample_range would turn +-inf into a saturated, finite action: check before it."""
    policy = PamPolicy(tiny_config(objective=objective, sampler=sampler)).eval()
    obs = inference_obs(policy.config, fake_batch(policy.config))
    update = policy.objective.update

    def diverging(x, u, level, next_level, generator=None):
        out = update(x, u, level, next_level, generator=generator)
        return out.index_fill(-1, torch.tensor([0]), bad) if x.shape[-2] == policy.config.horizon else out

    monkeypatch.setattr(policy.objective, "update", diverging)
    with pytest.raises(FloatingPointError, match="PAM sampled non-finite actions; none was returned"):
        policy.select_action(obs)


# ---------------------------------------------------------------------- 6. missing observation features


def test_keypoint_policy_on_pixel_observations_says_which_feature_and_what_to_do():
    policy = PamPolicy(tiny_config()).eval()  # trained on observation.environment_state
    pixel_obs = {"observation.state": torch.rand(1, 2), "observation.image": torch.rand(1, 3, 64, 64)}
    for call in (policy.select_action, policy.predict_action_chunk):
        policy.reset()
        expected = r"lacks \['observation.environment_state'\].*--env.obs_type=environment_state_agent_pos.*--rename_map"
        with pytest.raises(ValueError, match=expected):
            call(pixel_obs)


def test_pixel_policy_on_keypoint_observations_points_to_pixels():
    policy = PamPolicy(tiny_config(images=True)).eval()
    with pytest.raises(ValueError, match=r"lacks \['observation.image'\].*--env.obs_type=pixels_agent_pos"):
        policy.select_action(
            {"observation.state": torch.rand(1, 2), "observation.environment_state": torch.rand(1, 4)}
        )


# ---------------------------------------------------------------------- 7. one quiet line for the PyAV fallback


def test_pyav_fallback_is_one_line_without_a_traceback(tmp_path):
    """torchcodec installed but unloadable (no FFmpeg): LeRobot's warning embeds torchcodec's traceback."""
    fake = tmp_path / "fake" / "torchcodec"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text(
        textwrap.dedent("""
        raise RuntimeError(
            "Could not load libtorchcodec. Likely causes:\\n  1. FFmpeg is not properly installed\\n"
            "[start of libtorchcodec loading traceback]\\nFFmpeg version 8:\\nTraceback (most recent call last):\\n"
            "  File \\"x.py\\", line 1\\nOSError: libavutil.so.60: cannot open shared object file: No such file or directory\\n"
            "[end of libtorchcodec loading traceback]."
        )
    """)
    )
    code = (
        "import logging; logging.basicConfig()\n"
        "import lerobot_policy_pam\n"
        "from lerobot.utils.import_utils import get_safe_default_video_backend\n"
        "assert get_safe_default_video_backend() == 'pyav'\n"
        "assert get_safe_default_video_backend() == 'pyav'\n"
    )
    env = {**os.environ, "PYTHONPATH": f"{fake.parent}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300
    )
    assert result.returncode == 0, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert "Traceback" not in result.stderr and len(lines) == 1, result.stderr
    assert "PyAV" in lines[0] and "libavutil.so.60" in lines[0] and "ffmpeg" in lines[0]


# ---------------------------------------------------------------------- through LeRobot's CLIs


@pytest.mark.slow
def test_lerobot_train_rejects_a_nan_dataset_at_setup(tmp_path):
    result = cli(train_cmd(poisoned_copy(tmp_path), tmp_path / "train", steps=2))
    assert result.returncode != 0
    first = f"first at episode {BAD_EPISODE}, frame_index {BAD_FRAMES[0]}"
    assert f"column 'action': 2 non-finite value(s) in 2 frame(s); {first}" in result.stderr
    assert not (tmp_path / "train" / "checkpoints").exists()


@pytest.mark.slow
def test_lerobot_train_stops_on_a_diverging_loss_without_saving_it(tmp_path):
    cmd = train_cmd(
        embedded_dataset_root(KEYPOINTS),
        tmp_path / "train",
        6,
        "--policy.optimizer_lr=1e30",
        "--policy.scheduler_warmup_steps=0",
        "--policy.optimizer_grad_clip_norm=1e30",
    )
    result = cli(cmd)
    assert result.returncode != 0
    assert "PAM's training loss went non-finite at training step" in result.stderr
    bad_step = int(result.stderr.split("non-finite at training step ")[1].split(":")[0])
    saved = sorted(p.name for p in (tmp_path / "train" / "checkpoints").glob("0*"))
    assert saved == [f"{step:06d}" for step in range(1, bad_step)], (bad_step, saved)


@pytest.mark.slow
def test_pam_config_messages_reach_lerobot_train_and_eval(tmp_path):
    result = cli(
        train_cmd(embedded_dataset_root(KEYPOINTS), tmp_path / "train", 1, "--policy.num_control_points=3")
    )
    assert result.returncode != 0
    assert (
        "num_control_points must be >= 4 for a clamped cubic B-spline, got 3" in result.stdout + result.stderr
    )
    result = cli(train_cmd(embedded_dataset_root(KEYPOINTS), tmp_path / "train", 1, "--policy.sampler=euler"))
    assert result.returncode != 0 and "sampler 'euler' does not fit objective 'diffusion'" in result.stderr

    checkpoint = shipped_checkpoint()  # a keypoint PAM checkpoint, n_obs_steps 2, horizon 16, 8 executed
    eval_cmd = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={checkpoint}",
        "--env.type=pusht",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        "--eval.use_async_envs=false",
        "--policy.device=cpu",
        "--env.episode_length=4",
    ]
    result = cli([*eval_cmd, "--policy.horizon=4", f"--output_dir={tmp_path / 'eval_bad_knob'}"])
    assert (
        result.returncode != 0
        and "n_action_steps=8 must be in [1, horizon - n_obs_steps + 1 = 3]" in result.stderr
    )

    # a keypoint checkpoint on the pixel env (the default obs_type): told what is missing and what to do
    result = cli([*eval_cmd, f"--output_dir={tmp_path / 'eval_pixels'}"])
    assert result.returncode != 0
    assert "lacks ['observation.environment_state']" in result.stderr
    assert "--env.obs_type=environment_state_agent_pos" in result.stderr
    assert "stack expects a non-empty TensorList" not in result.stderr
