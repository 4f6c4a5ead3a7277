"""Task benchmark, GPU protocol (issue 4, item 2): PAM vs the action-only switch on image Push-T,
the paper's full configuration (Table 7: the PamConfig defaults, batch 64), on one H100-class GPU,
inside 10 minutes of wall time.

Both arms train at once on the one GPU with `lerobot-pam-train` (`-m lerobot_pam.train`: LeRobot's
training loop reading through FastLeRobotDataset, whose decoded frames, 709 MB for Push-T, the 8
dataloader workers of each arm share by fork; the 16 cores of the device machine), for `--steps` steps or until `--train-budget-s` runs out, whichever
comes first, saving every `--save-freq` steps. Each arm's checkpoint at the largest step that
*both* arms reached is then evaluated with `lerobot-eval` (50 episodes, env seeds 100000..100049,
all 50 envs in one SyncVectorEnv), both evaluations at once. The lr schedule is the cosine over
`--steps`: a run stopped by the budget has not finished its decay (the JSON says so).

Results: $OUT/gpu_protocol.json (plus the four logs) when $OUT is set, else
benchmarks/results/gpu_protocol.json.

The device machine has PyTorch but none of LeRobot's stack, and receives only the working tree
(not ../shared), at most 64 MiB a call. So, once, here (CPU machine, repo root):

    lerobot-pam-port-pusht --zarr-path ../shared/data/pusht_cchi_v7_replay.zarr --repo-id local/pusht \\
        --root bench_runs/gpu_protocol/data/pusht --obs-type pixels_agent_pos      # 11 MB, ~3 min
    bash benchmarks/gpu_protocol_wheels.sh        # .whl/pam_a (PyAV, 40 MB), .whl/pam_b (the rest, ~25 MB)

Then two device calls back to back (the machine stays warm only 30 s; /tmp/site lives on it):

    run(carry=[".whl/pam_a"], timeout_s=120, command=
        "python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/pam_a/*.whl && echo installed")
    run(carry=[".whl/pam_b", "bench_runs/gpu_protocol/data/pusht"], timeout_s=600, command=
        "python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/pam_b/*.whl
         && export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1
         && python3 -m pip install -q --no-index --no-deps --no-build-isolation --target /tmp/site .
         && python3 benchmarks/gpu_protocol.py --dataset-root bench_runs/gpu_protocol/data/pusht")

(one line each in the call). Without a pre-ported dataset, pass `--zarr-path <copy inside the repo>`
to port it there first (needs zarr + numcodecs among the wheels and ~1 min of the budget).

`--policy-flag` (repeatable) adds PamConfig flags to both arms. What the CPU pilot learned (BENCHMARKS.md,
"Image Push-T on a CPU") gives the cheap variant to try on the device beside the paper's:

    python3 benchmarks/gpu_protocol.py --dataset-root bench_runs/gpu_protocol/data/pusht \
        --policy-flag=--policy.n_obs_steps=1 --policy-flag=--policy.resize_shape=[64,64] \
        --policy-flag=--policy.crop_shape=[56,56] --policy-flag=--policy.vision_backbone_width=32

CPU check of the plumbing (what was run without a GPU):

    python benchmarks/gpu_protocol.py --device cpu --steps 2 --episodes 2 --num-workers 0 \\
        --dataset-root bench_runs/gpu_protocol/data/pusht --output /tmp/gpu_protocol_cpu.json
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from harness import checkpoint_dir, make_parser, write_json

REPO = Path(__file__).resolve().parents[1]
PIXELS = "pixels_agent_pos"
ARMS = {"pam": [], "action_only": ["--policy.use_sketch=false"]}
LOG_TAIL_BYTES = 200_000


def ensure_dataset(args) -> Path:
    root = Path(args.dataset_root)
    if (root / "meta" / "info.json").exists():
        return root
    if args.zarr_path is None:
        raise SystemExit(
            f"No LeRobotDataset at {root}; pass --zarr-path to port pusht_cchi_v7_replay.zarr there."
        )
    from lerobot_pam.datasets import port_pusht

    port_pusht(Path(args.zarr_path), args.repo_id, root, obs_type=PIXELS)
    return root


def environment(args) -> dict:
    env = {**os.environ, "WANDB_MODE": "disabled", "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1"}
    if args.threads:
        env.update(OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    return env


def train_command(arm: str, args, root: Path, out: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        args.trainer,
        f"--dataset.repo_id={args.repo_id}",
        f"--dataset.root={root}",
        "--policy.type=pam",
        f"--policy.device={args.device}",
        *ARMS[arm],
        *args.policy_flag,
        f"--batch_size={args.batch_size}",
        f"--steps={args.steps}",
        f"--save_freq={args.save_freq}",
        "--env_eval_freq=0",
        f"--log_freq={args.log_freq}",
        f"--num_workers={args.num_workers}",
        f"--seed={args.seed}",
        f"--output_dir={out}",
        "--wandb.enable=false",
    ]


def eval_command(checkpoint: Path, args, out: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "lerobot.scripts.lerobot_eval",
        f"--policy.path={checkpoint}",
        f"--policy.device={args.device}",
        "--env.type=pusht",
        f"--env.obs_type={PIXELS}",
        f"--env.episode_length={args.episode_length}",
        f"--eval.n_episodes={args.episodes}",
        f"--eval.batch_size={min(args.eval_batch_size, args.episodes)}",
        "--eval.use_async_envs=false",
        f"--seed={args.eval_seed}",
        f"--output_dir={out}",
    ]


def start(cmd: list[str], log: Path, env: dict) -> subprocess.Popen:
    log.parent.mkdir(parents=True, exist_ok=True)
    handle = log.open("w")
    handle.write("$ " + " ".join(cmd) + "\n")
    handle.flush()
    # own process group: a budget stop reaches the dataloader workers too
    return subprocess.Popen(
        cmd, stdout=handle, stderr=subprocess.STDOUT, env=env, cwd=REPO, start_new_session=True
    )


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


def wait_all(processes: dict[str, subprocess.Popen], deadline: float) -> dict[str, str]:
    """Wait until all exit or the deadline passes; stop those still running. Returns how each ended."""
    while time.monotonic() < deadline and any(p.poll() is None for p in processes.values()):
        time.sleep(1.0)
    ended = {}
    for name, process in processes.items():
        if process.poll() is None:
            stop(process)
            ended[name] = "stopped at the time budget"
        else:
            ended[name] = "finished" if process.returncode == 0 else f"failed (exit {process.returncode})"
    return ended


def saved_steps(run_dir: Path) -> list[int]:
    """Steps with a complete checkpoint (training_state/ is written after pretrained_model/)."""
    folder = run_dir / "checkpoints"
    if not folder.is_dir():
        return []
    return sorted(
        int(p.name) for p in folder.iterdir() if p.name.isdigit() and (p / "training_state").is_dir()
    )


def copy_log_tail(log: Path, target: Path) -> None:
    data = log.read_bytes() if log.exists() else b""
    target.write_bytes(data[-LOG_TAIL_BYTES:])


def gpu_name(device: str) -> str:
    try:
        import torch

        return (
            torch.cuda.get_device_name(0)
            if device.startswith("cuda") and torch.cuda.is_available()
            else "cpu"
        )
    except Exception as error:  # noqa: BLE001
        return f"unknown ({error})"


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--dataset-root", default="bench_runs/gpu_protocol/data/pusht")
    parser.add_argument("--repo-id", default="local/pusht")
    parser.add_argument(
        "--zarr-path", default=None, help="port pusht_cchi_v7_replay.zarr from here if the dataset is missing"
    )
    parser.add_argument("--device", default="cuda")
    parser.add_argument(
        "--trainer",
        default="lerobot_pam.train",
        choices=["lerobot_pam.train", "lerobot.scripts.lerobot_train"],
        help="the training module: lerobot-pam-train (in-memory reader) or plain lerobot-train",
    )
    parser.add_argument(
        "--policy-flag", action="append", default=[], help="a PamConfig flag for both arms (repeatable)"
    )
    parser.add_argument(
        "--steps", type=int, default=3000, help="step budget (and the cosine schedule's length)"
    )
    parser.add_argument(
        "--train-budget-s", type=float, default=240.0, help="wall seconds the two trainings get"
    )
    parser.add_argument("--save-freq", type=int, default=500)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--num-workers", type=int, default=8)
    parser.add_argument("--log-freq", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0, help="training seed (both arms)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--eval-batch-size", type=int, default=50)
    parser.add_argument("--eval-seed", type=int, default=100000)
    parser.add_argument("--episode-length", type=int, default=300)
    parser.add_argument(
        "--wall-budget-s", type=float, default=570.0, help="the whole script, evaluation included"
    )
    parser.add_argument("--threads", type=int, default=None, help="OMP threads per process (default: unset)")
    parser.add_argument("--work-dir", type=Path, default=REPO / "bench_runs" / "gpu_protocol" / "runs")
    parser.add_argument(
        "--output",
        type=Path,
        default=None,
        help="default: $OUT/gpu_protocol.json if $OUT is set, else benchmarks/results/gpu_protocol.json",
    )
    args = parser.parse_args()
    began = time.monotonic()
    out_dir = Path(os.environ["OUT"]) if os.environ.get("OUT") else None
    output = args.output or (
        out_dir / "gpu_protocol.json" if out_dir else REPO / "benchmarks" / "results" / "gpu_protocol.json"
    )
    env = environment(args)
    if args.save_freq > args.steps:
        args.save_freq = args.steps

    root = ensure_dataset(args)
    ported_s = time.monotonic() - began
    if args.work_dir.exists():
        shutil.rmtree(args.work_dir)  # a fresh run: lerobot-train refuses an existing output_dir
    runs = {arm: args.work_dir / arm for arm in ARMS}
    logs = {f"{arm}_train": args.work_dir / f"{arm}_train.log" for arm in ARMS}
    print(f"training both arms for {args.steps} steps or {args.train_budget_s:.0f} s", flush=True)
    train_began = time.monotonic()
    training = {
        arm: start(train_command(arm, args, root, runs[arm]), logs[f"{arm}_train"], env) for arm in ARMS
    }
    train_ended = wait_all(training, train_began + args.train_budget_s)
    train_s = time.monotonic() - train_began
    steps = {arm: saved_steps(run) for arm, run in runs.items()}
    common = sorted(set.intersection(*(set(s) for s in steps.values())))
    print(f"training: {train_ended}; checkpoints {steps}", flush=True)

    evals, eval_ended, eval_s = {}, {}, 0.0
    if common:
        step = common[-1]
        eval_dirs = {arm: args.work_dir / f"{arm}_eval" for arm in ARMS}
        for arm in ARMS:
            logs[f"{arm}_eval"] = args.work_dir / f"{arm}_eval.log"
        eval_began = time.monotonic()
        processes = {
            arm: start(
                eval_command(checkpoint_dir(runs[arm], step) / "pretrained_model", args, eval_dirs[arm]),
                logs[f"{arm}_eval"],
                env,
            )
            for arm in ARMS
        }
        eval_ended = wait_all(processes, began + args.wall_budget_s)
        eval_s = time.monotonic() - eval_began
        for arm, folder in eval_dirs.items():
            info = folder / "eval_info.json"
            if info.exists():
                overall = json.loads(info.read_text())["overall"]
                evals[arm] = {
                    k: overall.get(k)
                    for k in ("avg_max_reward", "pc_success", "avg_sum_reward", "n_episodes")
                }
    else:
        step = None

    result = {
        "protocol": {
            "data": f"image Push-T, all episodes ({root})",
            "config": "PamConfig defaults (Table 7): 8 layers x 256, "
            "4 heads, M=12, lead 1/8, DDIM K=16 at inference, EMA",
            "policy_flags": args.policy_flag,
            "trainer": args.trainer,
            "batch_size": args.batch_size,
            "num_workers": args.num_workers,
            "steps_planned": args.steps,
            "train_budget_s": args.train_budget_s,
            "save_freq": args.save_freq,
            "seed": args.seed,
            "concurrent": "both arms train, then evaluate, at once on one GPU",
            "eval": f"lerobot-eval, {args.episodes} episodes, env seeds {args.eval_seed}..{args.eval_seed + args.episodes - 1}, "
            f"batch {min(args.eval_batch_size, args.episodes)}, episode length {args.episode_length}",
        },
        "device": gpu_name(args.device),
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "evaluated_step": step,
        "saved_steps": steps,
        "training": train_ended,
        "evaluation": eval_ended,
        "lr_schedule_complete": step == args.steps,
        "steps_per_s_incl_startup": {arm: (max(s) / train_s if s else None) for arm, s in steps.items()},
        "results": evals,
        "seconds": {"port": ported_s, "train": train_s, "eval": eval_s, "total": time.monotonic() - began},
    }
    write_json(output, result)
    if out_dir:
        for name, log in logs.items():
            copy_log_tail(log, out_dir / f"{name}.log")
    print(json.dumps({k: result[k] for k in ("device", "evaluated_step", "results", "seconds")}, indent=2))
    for arm, r in evals.items():
        print(f"{arm}: coverage {r['avg_max_reward']:.3f}, success {r['pc_success']:.1f}% at step {step}")
    print(f"wrote {output}")
    if not evals:
        raise SystemExit("no evaluation finished: see the logs")


if __name__ == "__main__":
    main()
