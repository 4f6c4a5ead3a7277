"""LeRobot's and the project's CLIs as the tests start them: one process each, offline, with the
command and the tail of its output in the failure message; `train_command` spells a tiny PAM run."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent  # the CLIs installed beside this interpreter
OFFLINE = {"WANDB_MODE": "disabled", "HF_HUB_OFFLINE": "1", "PYTHONWARNINGS": "ignore"}
SMALL_POLICY = (
    "--policy.n_layers=2",
    "--policy.dim_model=64",
    "--policy.n_heads=2",
    "--policy.num_inference_steps=4",
)


def run(
    cmd: list[str], timeout: int = 600, check: bool = True, env: dict | None = None
) -> subprocess.CompletedProcess:
    """Run `cmd` offline (on top of `env`, default this process's); `check`: fail the test unless it exits 0."""
    env = {**(os.environ if env is None else env), **OFFLINE}
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    if check:
        assert result.returncode == 0, (
            f"{' '.join(cmd)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-6000:]}"
        )
    return result


def train_command(
    repo_id: str,
    root: Path,
    output_dir: Path,
    steps: int,
    *extra: str,
    cli: str = "lerobot-train",
    batch_size: int = 4,
    save_freq: int | None = None,
    policy: tuple[str, ...] = ("--policy.type=pam", *SMALL_POLICY),
) -> list[str]:
    """A tiny PAM run on the CPU (`policy`: a fresh SMALL_POLICY, or `--policy.path=...` to fine-tune):
    no evaluation, no wandb, a checkpoint every `save_freq` steps (default: only the last); `extra`
    flags are appended."""
    return [
        str(BIN / cli),
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        *policy,
        "--policy.device=cpu",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={save_freq or steps}",
        "--env_eval_freq=0",
        "--log_freq=1",
        "--num_workers=0",
        f"--output_dir={output_dir}",
        "--wandb.enable=false",
        *extra,
    ]


def pretrained(output_dir: Path, step: int) -> Path:
    """The policy folder lerobot-train saves at `step`."""
    return output_dir / "checkpoints" / f"{step:06d}" / "pretrained_model"


RENAMED_TRAIN_CFG = "cfg_of_a_later_lerobot"  # what a process with `broken_train_seam` looks for


def broken_train_seam(folder: Path) -> dict:
    """The environment of a process whose LeRobot renamed `train(cfg)`'s `cfg`: a sitecustomize in `folder`
    makes PAM look for `RENAMED_TRAIN_CFG` instead, what a later LeRobot would do to the frame lookup."""
    (folder / "sitecustomize.py").write_text(
        "import dataclasses\nfrom lerobot_pam import seams\n"
        "seams.TRAIN_SEAM = dataclasses.replace(seams.TRAIN_SEAM, "
        f"local={RENAMED_TRAIN_CFG!r})\n"
    )
    return {**os.environ, "PYTHONPATH": str(folder)}


def record_aloha(root: Path, repo_id: str, obs_type: str, episodes: int, subsample: int) -> str:
    """`lerobot-pam-record-aloha` (in this process) of `episodes` TransferCube demos from seed 0 into `root`;
    returns what it printed, after checking that it kept every episode it tried."""
    import contextlib
    import io

    from lerobot_pam.aloha.record import main

    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(
            [
                f"--obs-type={obs_type}",
                f"--repo-id={repo_id}",
                f"--root={root}",
                f"--num-episodes={episodes}",
                "--task=transfer_cube",
                "--seed=0",
                f"--subsample={subsample}",
            ]
        )
    printed = stdout.getvalue()
    assert code == 0 and f"Kept {episodes} successful episodes of {episodes} tried" in printed, printed
    return printed


def aloha_eval_command(checkpoint: Path, out: Path, repeat: int, *env_flags: str) -> list[str]:
    """`lerobot-eval` of `checkpoint` on 2 TransferCube episodes of the `aloha_state` env at `repeat`, with
    small videos, into `out`; `env_flags` add to or override the env's."""
    return [
        str(BIN / "lerobot-eval"),
        f"--policy.path={checkpoint}",
        "--env.type=aloha_state",
        "--env.task=AlohaTransferCube-v0",
        f"--env.action_repeat={repeat}",
        "--env.visualization_width=160",
        "--env.visualization_height=120",
        *env_flags,
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        "--eval.use_async_envs=false",
        "--policy.device=cpu",
        "--seed=100000",
        f"--output_dir={out}",
    ]
