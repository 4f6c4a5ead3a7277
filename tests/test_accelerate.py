"""Training under `accelerate launch` on 2 CPU processes (gloo), in the three launch forms users copy:
`-m lerobot_pam.train`, `$(which lerobot-train)` and `-m lerobot.scripts.lerobot_train`.

The launcher is `accelerate launch --multi_gpu --num_processes=2` with `--policy.device=cpu`: torchrun
starts the two processes and LeRobot builds a CPU Accelerator (gloo). `accelerate launch --cpu
--num_processes=2` starts one process unless MPI is set up (accelerate's simple launcher), so a run
would train alone; the checks below read "Effective batch size: 4 x 2".

Each rank fits the sketch statistics itself and PAM checks at set-up that every rank's are bitwise the
same, then at the first step that every rank logs the same metric keys (LeRobot all-reduces them by
position); rank 0 logs both checks and the precision of that step. The runs share work: PAM's CLI
fine-tunes the shipped checkpoint on an episode subset (bf16 from the launcher, LeRobot's frame made
unreadable: PAM is handed the config); lerobot-train's script trains afresh on another dataset; LeRobot's
module (`__name__` is `__main__` in each process) fine-tunes the first run back on all episodes
(`--policy.use_amp=true`) and refuses an episode subset. Every checkpoint loads and acts.

A 2-process run's weights are not those of a 1-process run at the same global batch (README, "More
than one GPU"): the samples of an optimizer step are the same, the noise drawn for them is not."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import tempfile
import warnings
from pathlib import Path

import pytest
import test_finetune
import torch
from clis import BIN, OFFLINE, broken_train_seam, pretrained, train_command
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_pre_post_processors
from test_finetune import REPO_B, fresh_step, sketch_step
from test_processor import pam_config

from lerobot_pam.checkpoints import shipped_checkpoint
from lerobot_pam.configuration_pam import PamConfig
from lerobot_pam.datasets import EMBEDDED_REPO_IDS, KEYPOINTS, embedded_dataset_root
from lerobot_pam.modeling_pam import PamPolicy
from lerobot_pam.precision import check_training_precision
from lerobot_pam.processor_pam import PamSketchTargetStep, make_pam_pre_post_processors

REPO, ROOT = EMBEDDED_REPO_IDS[KEYPOINTS], embedded_dataset_root(KEYPOINTS)
root_b = test_finetune.root_b  # the fixture: dataset B, the embedded data without its first two episodes
STEPS, BATCH = 2, 4  # per process: a global batch of 8
LAUNCH_TIMEOUT_S = 420  # a launch takes about 30 s alone on 2 cores
PAM_CLI = ["-m", "lerobot_pam.train"]
LEROBOT_SCRIPT = [str(BIN / "lerobot-train")]  # what $(which lerobot-train) gives
LEROBOT_MODULE = ["-m", "lerobot.scripts.lerobot_train"]
STATS_AGREE = "PAM sketch statistics (each rank fits them): identical on all 2 ranks"
KEYS_AGREE = "PAM's training metric keys: identical on all 2 ranks (['action_loss', 'sketch_loss'])"


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def accelerate(
    form: list[str],
    output_dir: Path,
    *extra: str,
    repo=REPO,
    root=ROOT,
    policy=None,
    precision="no",
    check=True,
    env=None,
):
    """`accelerate launch --multi_gpu --num_processes 2 --mixed_precision <precision> <form> <a tiny run>`:
    its exit code and output (stdout + stderr)."""
    args = train_command(
        repo, root, output_dir, STEPS, *extra, batch_size=BATCH, **({"policy": policy} if policy else {})
    )
    launcher = [
        str(BIN / "accelerate"),
        "launch",
        "--multi_gpu",  # torchrun's launcher; --cpu would start one process unless MPI is set up
        "--num_processes=2",
        "--num_machines=1",
        f"--mixed_precision={precision}",
        "--dynamo_backend=no",
        f"--main_process_port={free_port()}",
    ]
    return launch([*launcher, *form, *args[1:]], output_dir, check=check, env=env)


def launch(cmd: list[str], output_dir: Path, check: bool, env: dict | None) -> tuple[int, str]:
    """Run the launcher in its own process group: (exit code, output). A run that is still alive
    LAUNCH_TIMEOUT_S after its start with its final checkpoint complete and "End of training" logged
    hit torch's gloo teardown deadlock at exit (pytorch/pytorch#56297, seen once in ~15 launches here,
    README "More than one GPU"): it is killed and counts as finished, with a warning. Any other run
    that does not end in time fails the test."""
    env = {**(os.environ if env is None else env), **OFFLINE}
    with tempfile.TemporaryFile("w+") as out:
        process = subprocess.Popen(
            cmd, stdout=out, stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True
        )
        try:
            code = process.wait(timeout=LAUNCH_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
            code = None
        out.seek(0)
        log = out.read()
    if code is None:
        finished = (
            "End of training" in log
            and (output_dir / "checkpoints" / f"{STEPS:06d}" / "training_state").is_dir()
        )
        assert finished, f"{' '.join(cmd)} did not end in {LAUNCH_TIMEOUT_S} s:\n{log[-6000:]}"
        warnings.warn(
            "a 2-process run hung in gloo's teardown after training (pytorch#56297); killed", stacklevel=2
        )
        code = 0
    if check:
        assert code == 0, f"{' '.join(cmd)} failed (exit {code}):\n{log[-6000:]}"
    return code, log


def require_agreeing_ranks(log: str) -> None:
    assert STATS_AGREE in log and KEYS_AGREE in log, log[-3000:]
    assert "Effective batch size: 4 x 2 = 8" in log


def acts(checkpoint: Path) -> None:
    """The checkpoint loads with its processors and acts (a finite action) on a dataset frame."""
    policy = PamPolicy.from_pretrained(checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    frame = LeRobotDataset(REPO, root=ROOT)[10]
    batch = pre({k: v for k, v in frame.items() if k.startswith("observation.")})
    policy.reset()
    action = post(policy.select_action(batch))  # what lerobot-eval calls each env step
    assert action.shape == (1, 2) and torch.isfinite(action).all()


@pytest.fixture(scope="module")
def subset_run(tmp_path_factory) -> Path:
    """lerobot-pam-train under accelerate fine-tunes the shipped checkpoint on episodes 0-2, in bf16 as the
    launcher asks (use_amp is off), with LeRobot's `train(cfg)` frame unreadable (`broken_train_seam`):
    it hands PAM its config directly, so the refit still knows the run."""
    folder = tmp_path_factory.mktemp("accelerate")
    policy = (f"--policy.path={shipped_checkpoint()}",)
    env = broken_train_seam(folder)
    _, log = accelerate(
        PAM_CLI, folder / "subset", "--dataset.episodes=[0,1,2]", policy=policy, precision="bf16", env=env
    )
    require_agreeing_ranks(log)
    assert "PAM's first training step runs in bfloat16 on cpu." in log
    return pretrained(folder / "subset", STEPS)


@pytest.mark.slow
def test_lerobot_pam_train_refits_every_ranks_statistics_on_the_training_episodes(subset_run):
    meta = LeRobotDatasetMetadata(REPO, root=ROOT)
    meta.training_episodes = [0, 1, 2]
    pre, _ = make_pam_pre_post_processors(pam_config(meta), dataset_stats=meta.stats, dataset_meta=meta)
    one_process = next(step for step in pre.steps if isinstance(step, PamSketchTargetStep))
    saved = sketch_step(subset_run)
    assert saved.training_episodes == [0, 1, 2]
    assert torch.equal(saved.normalizer.minimum, one_process.normalizer.minimum)
    assert torch.equal(saved.normalizer.maximum, one_process.normalizer.maximum)
    acts(subset_run)


@pytest.mark.slow
def test_lerobot_train_script_fits_every_ranks_statistics_as_one_process(tmp_path, root_b):
    """`$(which lerobot-train)`, a fresh run on dataset B: each rank fits the statistics at set-up."""
    _, log = accelerate(LEROBOT_SCRIPT, tmp_path / "fresh", repo=REPO_B, root=root_b)
    require_agreeing_ranks(log)
    assert "PAM's first training step runs in float32 on cpu." in log
    saved = sketch_step(pretrained(tmp_path / "fresh", STEPS))
    one_process, _ = fresh_step(REPO_B, root_b)
    assert torch.equal(saved.normalizer.minimum, one_process.normalizer.minimum)
    assert torch.equal(saved.normalizer.maximum, one_process.normalizer.maximum)
    acts(pretrained(tmp_path / "fresh", STEPS))


@pytest.mark.slow
def test_lerobot_train_module_fine_tunes_refitting_as_in_one_process(tmp_path, subset_run):
    """`-m lerobot.scripts.lerobot_train` (its module is `__main__` in each process) fine-tunes the subset
    run on all of A with --policy.use_amp=true (LeRobot reads PamConfig.dtype: bf16 on a CPU)."""
    policy = (f"--policy.path={subset_run}", "--policy.use_amp=true")
    _, log = accelerate(LEROBOT_MODULE, tmp_path / "tuned", policy=policy)
    require_agreeing_ranks(log)
    assert "PAM's first training step runs in bfloat16 on cpu." in log
    tuned = sketch_step(pretrained(tmp_path / "tuned", STEPS))
    one_process, meta = fresh_step(REPO, ROOT)
    assert torch.equal(tuned.normalizer.minimum, one_process.normalizer.minimum)
    assert tuned._eps == one_process.configuration_table().eps
    assert tuned.training_episodes is None and tuned.fitted_on["total_episodes"] == meta.total_episodes
    acts(pretrained(tmp_path / "tuned", STEPS))


@pytest.mark.slow
def test_lerobot_train_module_under_accelerate_refuses_an_episode_subset(tmp_path):
    code, log = accelerate(LEROBOT_MODULE, tmp_path / "subset", "--dataset.episodes=[0,1]", check=False)
    assert code != 0
    assert "--dataset.episodes=[0,1]: plain lerobot-train does not tell the policy" in log, log[-3000:]


# ---------------------------------------------------------------------- precision


def test_lerobot_train_reads_the_precision_from_pam_configs_dtype():
    """lerobot-train builds accelerate's mixed precision from `policy.dtype` where a policy has one."""
    assert PamConfig(device="cpu").dtype is None  # accelerate launch --mixed_precision decides (default fp32)
    assert PamConfig(device="cpu", use_amp=True).dtype == "bfloat16"  # LeRobot's own use_amp choice on a CPU
    assert PamConfig(device="cpu", use_amp=True, amp_dtype="float16").dtype == "float16"
    with pytest.raises(ValueError, match="amp_dtype must be bfloat16, float16 or null"):
        PamConfig(device="cpu", use_amp=True, amp_dtype="fp8")


def test_a_training_step_outside_the_precision_asked_for_is_an_error():
    """E.g. fp16 on a CPU: accelerate autocasts only bf16 there, so the step would run in fp32 unnoticed."""
    with pytest.raises(ValueError, match=r"asks to train in float16 on cpu .*runs in float32"):
        check_training_precision("float16", "cpu")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert check_training_precision("bfloat16", "cpu") == "bfloat16"
    assert check_training_precision(None, "cpu") == "float32"  # nothing asked: the launcher's choice
