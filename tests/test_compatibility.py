"""A checkpoint runs only where it belongs: its control rate, its robot's features, the LeRobot it was
built for, a precision that suits the CPU; and discovering the plugin changes nothing else."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import PushtEnv
from lerobot.policies.factory import make_policy

import lerobot_policy_pam  # noqa: F401  (registers "pam", as plugin discovery does)
from lerobot_pam import compatibility, precision
from lerobot_pam.checkpoints import shipped_checkpoint
from lerobot_pam.run_context import control_rate
from lerobot_pam.seams import lerobot_file

REPO = Path(__file__).resolve().parents[1]
TRANSFER_CUBE = (
    REPO / "benchmarks" / "checkpoints" / "aloha_state_transfer_cube" / "pam_k10"
)  # trained at 5 fps


def aloha_state(**overrides):
    from lerobot_env_aloha_state.configuration import AlohaStateEnvConfig

    return AlohaStateEnvConfig(task="AlohaTransferCube-v0", **overrides)


def load_for_env(checkpoint: Path, env_cfg, **config_overrides):
    """What lerobot-eval does: the checkpoint's config, then make_policy(cfg, env_cfg=...)."""
    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.pretrained_path = checkpoint
    config.device = "cpu"
    for name, value in config_overrides.items():
        setattr(config, name, value)
    return make_policy(cfg=config, env_cfg=env_cfg)


def test_a_checkpoint_run_at_another_rate_is_an_error_naming_both_rates_and_the_flag():
    with pytest.raises(
        ValueError,
        match=r"recorded at 5 fps, and lerobot-eval --env.type=aloha_state runs it at "
        r"50 fps.*\(--env.action_repeat=10\).*--policy.allow_rate_mismatch=true",
    ):
        load_for_env(TRANSFER_CUBE, aloha_state())  # the env's default: 50 Hz
    policy = load_for_env(TRANSFER_CUBE, aloha_state(action_repeat=10))
    assert policy.config.training_fps == 5


def test_allow_rate_mismatch_runs_it_with_a_loud_warning(caplog):
    with caplog.at_level(logging.WARNING, logger="lerobot_pam"):
        load_for_env(TRANSFER_CUBE, aloha_state(action_repeat=5), allow_rate_mismatch=True)
    assert "runs it at 10 fps" in caplog.text and "Running anyway" in caplog.text


def test_the_rollout_loop_rate_is_read_from_lerobot_rollout():
    """lerobot-rollout's --fps, as build_rollout_context holds it (its frame, reproduced here)."""
    namespace = {"__name__": "__main__", "control_rate": control_rate}  # found by its file, not its name
    source = "def build_rollout_context(cfg):\n    return control_rate(5.0)\n"
    exec(compile(source, lerobot_file("rollout/context.py"), "exec"), namespace)
    rate = namespace["build_rollout_context"](SimpleNamespace(fps=30))
    assert (rate.fps, rate.where, rate.flag) == (30.0, "lerobot-rollout", "--fps=5")
    assert control_rate(5.0) is None  # nobody is running a policy here


def test_a_checkpoint_of_another_robot_names_the_features_instead_of_a_state_dict_error():
    with pytest.raises(
        ValueError, match=r"trained for another robot or env: action: checkpoint \(14,\), here \(2,\)"
    ):
        load_for_env(TRANSFER_CUBE, PushtEnv(obs_type="environment_state_agent_pos"))
    with pytest.raises(ValueError, match=r"action: checkpoint \(2,\), here \(14,\)"):
        load_for_env(shipped_checkpoint(), aloha_state(action_repeat=5))
    # same robot, another task: the object state has other dimensions (TransferCube's cube vs Insertion's peg and socket)
    insertion = aloha_state(action_repeat=10)
    insertion.task = "AlohaInsertion-v0"
    insertion.__post_init__()
    with pytest.raises(ValueError, match=r"observation.environment_state: checkpoint \(7,\), here \(14,\)"):
        load_for_env(TRANSFER_CUBE, insertion)


def test_an_unsupported_lerobot_is_refused_with_the_supported_range(monkeypatch):
    compatibility.require_supported_lerobot()  # the installed one is supported
    with pytest.raises(
        RuntimeError, match=r"needs LeRobot 0\.6\.1.*found lerobot 0\.7\.0.*pip install 'lerobot==0\.6\.1'"
    ):
        compatibility.require_supported_lerobot("0.7.0")
    import lerobot

    from lerobot_pam import train

    monkeypatch.setattr(lerobot, "__version__", "0.6.9")
    monkeypatch.setattr("sys.argv", ["lerobot-pam-train", "--policy.type=pam"])
    with pytest.raises(RuntimeError, match="found lerobot 0.6.9"):
        train.main()


def test_bf16_on_a_cpu_without_native_bf16_warns_with_the_measured_slowdown(monkeypatch, caplog):
    monkeypatch.setattr(precision, "native_bf16", lambda: False)
    with caplog.at_level(logging.WARNING, logger="lerobot_pam"):
        assert precision.warn_if_slow_bf16(True, "cpu")
    assert "about 10x slower per training step" in caplog.text and "--policy.use_amp=false" in caplog.text
    assert "to lerobot-eval" in caplog.text  # the fix for an evaluation too, not only for training
    assert not precision.warn_if_slow_bf16(False, "cpu") and not precision.warn_if_slow_bf16(True, "cuda")
    monkeypatch.setattr(precision, "native_bf16", lambda: True)
    assert not precision.warn_if_slow_bf16(True, "cpu")


def test_the_demo_evaluates_in_fp32_only_where_bf16_is_emulated(monkeypatch):
    from lerobot_pam.demo import eval_command

    monkeypatch.setattr(precision, "native_bf16", lambda: False)
    command = eval_command(Path("ckpt"), Path("out"), 10)
    assert "--policy.use_amp=false" in command  # lerobot-eval's flag overrides the checkpoint's config.json
    monkeypatch.setattr(precision, "native_bf16", lambda: True)
    assert not any(
        flag.startswith("--policy.use_amp") for flag in eval_command(Path("ckpt"), Path("out"), 10)
    )


def test_native_bf16_follows_the_cpu_flags(monkeypatch):
    import torch

    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False, raising=False)
    monkeypatch.setattr(precision, "cpu_flags", lambda: {"avx2", "fma"})
    assert not precision.native_bf16()
    monkeypatch.setattr(precision, "cpu_flags", lambda: {"avx2", "amx_bf16"})
    assert precision.native_bf16()


def test_discovering_the_plugin_sets_no_environment_and_imports_no_mujoco():
    code = (
        "import os, sys\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "register_third_party_plugins()\n"
        "import lerobot_policy_pam\n"
        "print(os.environ.get('MUJOCO_GL'), 'lerobot_pam.aloha' in sys.modules, 'mujoco' in sys.modules)\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip().splitlines()[-1] == "None False False"


def test_a_onednn_isa_cap_below_bf16_counts_as_no_native_bf16(monkeypatch):
    monkeypatch.setattr(precision, "cpu_flags", lambda: {"amx_bf16"})
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert not precision.native_bf16()
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX512_CORE_AMX")
    assert precision.native_bf16()


def test_cpu_name_tells_apart_cpus_a_virtual_machine_names_alike(tmp_path):
    """Two EPYCs 2.6x apart in step time both call themselves "AMD EPYC": the family and model say which."""
    block = "processor\t: {n}\ncpu family\t: {family}\nmodel\t\t: {model}\nmodel name\t: AMD EPYC\nflags\t\t: avx2\n"
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(block.format(n=0, family=23, model=1) + "\n" + block.format(n=1, family=99, model=9))
    assert precision.cpu_name(cpuinfo) == "AMD EPYC (family 23, model 1)"  # the first processor's block
    cpuinfo.write_text("processor\t: 0\nmodel name\t: Some ARM core\n")
    assert precision.cpu_name(cpuinfo) == "Some ARM core"
    assert precision.cpu_name(tmp_path / "absent")  # platform's name, never empty


def test_camera_sizes_may_differ_from_the_training_data(tmp_path):
    """An env renders at its own size and the policy resizes: only non-camera shapes must match."""
    from lerobot_pam.compatibility import require_matching_features

    (tmp_path / "config.json").write_text(
        '{"input_features": {"observation.image": {"type": "VISUAL", "shape": [3, 96, 96]}}, "output_features": {}}'
    )
    namespace = {"__name__": "lerobot.policies.factory", "check": require_matching_features}
    exec("def make_policy(cfg, env_cfg=None, rename_map=None):\n    check(cfg.dir, cfg)\n", namespace)
    config = SimpleNamespace(dir=tmp_path, input_features={}, output_features={})
    namespace["make_policy"](
        config, env_cfg=PushtEnv(obs_type="pixels_agent_pos")
    )  # renders 384 x 384: no error


# ── the robot's features at its first observation ────────────────────────────────────────


def test_an_observation_of_another_shape_is_refused_before_normalization_naming_each_feature():
    """The preprocessor's observation check (both arms): another robot's state size or camera channels
    raise, naming the feature, the trained shape and names and the observed shape; another frame size
    (the policy resizes) and extra leading (batch, time) dimensions pass."""
    import torch
    from lerobot.lerobot_types import TransitionKey
    from test_policy import tiny_config

    from lerobot_pam.processor_pam import make_pam_pre_post_processors

    config = tiny_config(images=True, sketch_state_names=["x", "y"])
    step = compatibility.ObservationShapeCheckStep.for_config(config)
    assert step.shapes == {"observation.state": [2], "observation.image": [3, 64, 64]}

    def check(state, image):
        observation = {"observation.state": state, "observation.image": image}
        return step({TransitionKey.OBSERVATION: observation})

    check(torch.zeros(1, 2), torch.zeros(1, 3, 96, 96))
    check(torch.zeros(4, 2, 2), torch.zeros(4, 2, 3, 64, 64))  # training batches: (B, n_obs, ...)
    with pytest.raises(ValueError, match=r"observation.state: trained on \(2,\) \(x, y\), observed \(14,\)"):
        check(torch.zeros(1, 14), torch.zeros(1, 3, 96, 96))
    with pytest.raises(
        ValueError, match=r"observation.image: trained on channels \(3, 64, 64\), observed \(1, 64, 64\)"
    ):
        check(torch.zeros(1, 2), torch.zeros(1, 1, 64, 64))
    # in the pipeline: after the batch dimension, before the normalizer (the action-only arm here; PAM's
    # has the sketch step between them, test_e2e's checkpoint)
    arm = tiny_config(images=True, use_sketch=False)
    stats = {
        "observation.state": {"min": torch.zeros(2), "max": torch.ones(2)},
        "observation.image": {"mean": torch.zeros(3), "std": torch.ones(3)},
        "action": {"min": torch.zeros(2), "max": torch.ones(2)},
    }
    pre, _ = make_pam_pre_post_processors(arm, dataset_stats=stats)
    names = [type(s).__name__ for s in pre.steps]
    assert names.index("ObservationShapeCheckStep") < names.index("NormalizerProcessorStep")
    with pytest.raises(ValueError, match="trained for another robot or env"):
        pre({"observation.state": torch.zeros(14), "observation.image": torch.zeros(3, 64, 64)})
