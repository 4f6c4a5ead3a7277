"""The GPU protocol's commands (benchmarks/gpu_protocol.py): both arms train through lerobot-pam-train's
module by default, with the same extra PamConfig flags, and evaluate on the pixel env."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from drivers import load_driver

ROOT = Path(__file__).resolve().parents[1]


protocol = load_driver("gpu_protocol")


def _args(monkeypatch, *flags: str):
    monkeypatch.setattr(sys, "argv", ["gpu_protocol.py", *flags])
    captured = {}

    def stop(args):
        captured["args"] = args
        raise SystemExit(0)

    monkeypatch.setattr(protocol, "ensure_dataset", lambda args: stop(args))
    with pytest.raises(SystemExit):
        protocol.main()
    return captured["args"]


def test_both_arms_train_through_lerobot_pam_train_with_the_extra_flags(monkeypatch):
    flags = ["--policy-flag=--policy.n_obs_steps=1", "--policy-flag=--policy.vision_backbone_width=32"]
    args = _args(monkeypatch, *flags)
    pam = protocol.train_command("pam", args, Path("data"), Path("out/pam"))
    action_only = protocol.train_command("action_only", args, Path("data"), Path("out/ao"))
    assert pam[1:3] == ["-m", "lerobot_pam.train"]
    for command in (pam, action_only):
        assert "--policy.n_obs_steps=1" in command and "--policy.vision_backbone_width=32" in command
    assert "--policy.use_sketch=false" in action_only and "--policy.use_sketch=false" not in pam


def test_plain_lerobot_train_is_one_flag_away(monkeypatch):
    args = _args(monkeypatch, "--trainer=lerobot.scripts.lerobot_train")
    assert protocol.train_command("pam", args, Path("d"), Path("o"))[2] == "lerobot.scripts.lerobot_train"
    evaluation = protocol.eval_command(Path("ckpt"), args, Path("e"))
    assert "--env.obs_type=pixels_agent_pos" in evaluation and "--seed=100000" in evaluation
