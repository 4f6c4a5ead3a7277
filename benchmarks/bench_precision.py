"""Precision and compilation on the CPU: bf16 autocast and torch.compile for PAM, model only.

On the full keypoint Push-T port, a 4 x 128 PAM (the CPU protocol's backbone), one torch thread:
  (a) one training step -- forward, backward, grad clip, AdamW (the policy's parameter groups
      and optimizer preset), LR scheduler, EMA update() -- on batches collated and passed through
      PAM's preprocessor beforehand (no data cost), fp32 vs bf16 autocast, interleaved, medians;
  (b) the loss curve over a few hundred steps, fp32 vs bf16, from the same initial weights on the
      same batches with the same noise draws (the global RNG is reseeded per step), plus both
      final models scored in fp32 on held-out batches with fixed noise;
  (c) torch.compile of the denoiser for training and for inference (predict_action_chunk at the
      batch sizes lerobot-eval and a robot loop use), cold compile time, speedup vs eager, and
      whether it pays for itself over a 20k-step training run and a 50-episode evaluation.

bf16 here is exactly what `lerobot-train --policy.use_amp=true` runs on the CPU: PamConfig's `dtype`
(a property, issue 37) is bfloat16 on a CPU with use_amp, lerobot-train hands it to Accelerate as
its mixed precision, and Accelerate wraps the policy's forward in torch.autocast("cpu", dtype=torch.bfloat16) with the
outputs cast back to fp32 (backward and the optimizer run outside autocast, no grad scaler).

    python benchmarks/bench_precision.py                      # ~10 min on a quiet 2-core VM
    python benchmarks/bench_precision.py --curve-steps 20 --time-steps 3 --skip-compile   # smoke
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from harness import make_parser, parse_ints, parse_list, write_json
from harness.loss_gap import gap_report, plot_loss_gap, smooth
from harness.model_step import (
    compile_policy,
    environment,
    fresh_step,
    interleaved,
    load_batches,
    load_meta,
    make_policy,
    make_preprocessor,
    model_step_times,
    precision_context,
    summary,
)
from harness.pusht import DATA_ROOT, ensure_pusht

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"


# ---------------------------------------------------------------------------------------- setup


def observation_batch(batch: dict, size: int) -> dict:
    """The first `size` examples' preprocessed observation keys (what lerobot-eval hands the policy)."""
    from lerobot_pam.processor_pam import SKETCH_MAX, SKETCH_MIN

    keys = [k for k in batch if k.startswith("observation.")]
    observation = {k: batch[k][:size] for k in keys}
    for key in (SKETCH_MIN, SKETCH_MAX):  # per-batch statistics the sketch decoder reads
        if key in batch:
            observation[key] = batch[key]
    return observation


# ------------------------------------------------------------------------------------ measures


def loss_curves(meta, root: Path, args) -> dict:
    """(b): fp32 vs bf16 from the same weights, batches and noise; per-step losses + fp32 held-out scores."""
    import torch
    from tqdm import tqdm

    arms = {p: fresh_step(meta, args, p) for p in ("fp32", "bf16")}
    pre = make_preprocessor(arms["fp32"].policy, meta)
    count = args.curve_steps + args.heldout_batches
    batches = load_batches(
        root, meta, arms["fp32"].policy, pre, args.curve_batch, count, args.seed + 1, "curve batches"
    )
    train, heldout = batches[: args.curve_steps], batches[args.curve_steps :]
    losses = {p: [] for p in arms}
    for step, batch in enumerate(tqdm(train, desc="loss curves", leave=False)):
        for precision, arm in arms.items():
            torch.manual_seed(args.seed * 1_000_003 + step)  # same levels, noise and dropout in both arms
            losses[precision].append(arm(batch)[0])
    scores = {}
    for precision, arm in arms.items():
        arm.policy.eval()
        values = []
        with torch.no_grad():
            for i, batch in enumerate(heldout):
                torch.manual_seed(10_000 + i)
                values.append(arm.policy.forward(batch)[0].item())
        scores[precision] = sum(values) / len(values)
    return {"losses": losses, "heldout_fp32_loss": scores}


def compile_training(meta, root: Path, args, precision: str) -> dict:
    """(c) training: eager vs compiled step, same batches, interleaved after the compile."""
    eager = fresh_step(meta, args, precision)
    compiled = fresh_step(meta, args, precision, compile_target=args.compile_target)
    pre = make_preprocessor(eager.policy, meta)
    batches = load_batches(
        root, meta, eager.policy, pre, args.compile_batch, args.time_batches, args.seed, "compile batches"
    )
    first = []
    for i in range(args.compile_warmup):  # the compile (forward and backward graphs) happens here
        first.append(compiled(batches[i % len(batches)])[1])
    for i in range(args.compile_warmup):
        eager(batches[i % len(batches)])
    times = interleaved(
        {"eager": eager, "compiled": compiled}, batches, 0, args.compile_steps, f"compile train {precision}"
    )
    eager_s, compiled_s = statistics.median(times["eager"]), statistics.median(times["compiled"])
    compile_s = sum(first) - len(first) * compiled_s
    return {
        "target": args.compile_target,
        "batch_size": args.compile_batch,
        "compile_s": compile_s,
        "first_steps_s": first,
        "eager": summary(times["eager"]),
        "compiled": summary(times["compiled"]),
        "speedup": eager_s / compiled_s,
        **payoff(compile_s, eager_s - compiled_s, args.payoff_train_steps, "steps"),
    }


def replan_timer(policy, observation: dict, precision: str):
    import torch

    policy.eval()

    def replan() -> tuple[object, float]:
        policy.reset()
        generator = torch.Generator().manual_seed(0)
        start = time.perf_counter()
        with torch.inference_mode(), precision_context(precision):
            actions = policy.predict_action_chunk(observation, generator=generator)
        return actions, time.perf_counter() - start

    return replan


def compile_inference(meta, root: Path, args) -> dict:
    """(c) inference: predict_action_chunk (encoder once + NFE denoiser calls) eager vs compiled."""
    import torch

    eager = make_policy(meta, args.layers, args.dim, args.heads, args.warmup, args.seed)
    with torch.no_grad():  # off the adaLN-zero init (outputs exactly 0), so eager/compiled outputs can differ
        generator = torch.Generator().manual_seed(args.seed)
        for param in eager.parameters():
            param.add_(0.02 * torch.randn(param.shape, generator=generator))
    compiled = copy.deepcopy(eager)
    compile_policy(
        compiled, "denoiser" if args.compile_target == "forward" else args.compile_target, training=False
    )
    pre = make_preprocessor(eager, meta)
    sizes = args.infer_batches
    batch = load_batches(root, meta, eager, pre, max(sizes), 1, args.seed, "inference batch")[0]
    results = {}
    for size in sizes:
        observation = observation_batch(batch, size)
        arms = {
            "eager": replan_timer(eager, observation, "fp32"),
            "compiled": replan_timer(compiled, observation, "fp32"),
        }
        if "bf16" in args.infer_precisions:
            arms["eager_bf16"] = replan_timer(eager, observation, "bf16")
        start = time.perf_counter()
        compiled_actions, _ = arms["compiled"]()  # compiles (or recompiles for a new batch size)
        compile_s = time.perf_counter() - start
        eager_actions, _ = arms["eager"]()
        times = {name: [] for name in arms}
        from tqdm import tqdm

        for i in tqdm(range(args.infer_repeats), desc=f"compile infer b{size}", leave=False):
            for name in list(arms) if i % 2 == 0 else list(arms)[::-1]:
                times[name].append(arms[name]()[1])
        eager_s, compiled_s = statistics.median(times["eager"]), statistics.median(times["compiled"])
        compile_s -= compiled_s
        replans = math.ceil(args.eval_episodes / size) * math.ceil(
            args.episode_length / eager.config.n_action_steps
        )
        row = {
            "compile_s": compile_s,
            "speedup": eager_s / compiled_s,
            "max_abs_action_diff": float((compiled_actions - eager_actions).abs().max()),
            **{name: summary(t) for name, t in times.items()},
            **payoff(compile_s, eager_s - compiled_s, replans, "replans"),
            "replans_in_eval": replans,
        }
        if "eager_bf16" in times:
            row["bf16_eager_speedup"] = eager_s / statistics.median(times["eager_bf16"])
        results[f"batch_{size}"] = row
    if (
        args.warm_cache_check
    ):  # what a second process (lerobot-eval per checkpoint) pays with the on-disk cache
        torch._dynamo.reset()
        again = copy.deepcopy(eager)
        compile_policy(
            again, "denoiser" if args.compile_target == "forward" else args.compile_target, training=False
        )
        observation = observation_batch(batch, sizes[0])
        timer = replan_timer(again, observation, "fp32")
        start = time.perf_counter()
        timer()
        results["warm_cache_compile_s"] = (
            time.perf_counter() - start - results[f"batch_{sizes[0]}"]["compiled"]["median_s"]
        )
    return results


def fmt_count(value: float | None) -> str:
    return "never" if value is None else f"{value:.0f}"


def payoff(compile_s: float, saving_s: float, count: int, unit: str) -> dict:
    """Net seconds saved over `count` steps/replans, and the break-even count."""
    return {
        f"break_even_{unit}": (compile_s / saving_s) if saving_s > 0 else None,
        f"net_saving_s_over_{count}_{unit}": count * saving_s - compile_s,
    }


def step_times(meta, args) -> dict:
    """(a) per batch size: fp32 and bf16 step times and the speedup, printed as they come."""
    rows = {}
    for size, steps in zip(args.batch_sizes, args.time_steps):
        row = model_step_times(meta, args.data_root, args, size, ["fp32", "bf16"], steps)
        row["bf16_speedup"] = row["fp32"]["median_s"] / row["bf16"]["median_s"]
        rows[f"batch_{size}"] = row
        print(
            f"(a) batch {size}: fp32 {row['fp32']['median_s'] * 1e3:.0f} ms, bf16 {row['bf16']['median_s'] * 1e3:.0f} ms,"
            f" speedup {row['bf16_speedup']:.2f}x",
            flush=True,
        )
    return rows


def loss_curve(meta, args) -> dict:
    """(b) both loss curves and their gap, with the figure at --plot."""
    curves = loss_curves(meta, args.data_root, args)
    report = gap_report(curves, args.final_window)
    row = {
        "batch_size": args.curve_batch,
        "steps": args.curve_steps,
        **report,
        "smoothing_window": args.smooth,
        "losses": curves["losses"],
        "smoothed": {p: smooth(v, args.smooth) for p, v in curves["losses"].items()},
    }
    args.plot.parent.mkdir(parents=True, exist_ok=True)
    plot_loss_gap(curves, report, args.smooth, args.plot, args.curve_batch)
    print(
        f"(b) final {report['final_window_steps']} steps: fp32 {report['final_window_mean_loss']['fp32']:.4f},"
        f" bf16 {report['final_window_mean_loss']['bf16']:.4f}, gap {report['relative_gap'] * 100:+.2f}%;"
        f" held-out fp32 score gap {report['heldout_relative_gap'] * 100:+.2f}%  plot: {args.plot}",
        flush=True,
    )
    return row


def compile_training_rows(meta, args) -> dict:
    """(c) training, per --compile-precisions entry, printed as they come."""
    rows = {}
    for precision in args.compile_precisions:
        row = rows[precision] = compile_training(meta, args.data_root, args, precision)
        print(
            f"(c) train {precision} b{args.compile_batch}: compile {row['compile_s']:.0f} s, eager "
            f"{row['eager']['median_s'] * 1e3:.0f} ms, compiled {row['compiled']['median_s'] * 1e3:.0f} ms "
            f"({row['speedup']:.2f}x), break-even {fmt_count(row['break_even_steps'])} steps",
            flush=True,
        )
    return rows


def compile_inference_rows(meta, args) -> dict:
    """(c) inference, per batch size, printed."""
    rows = compile_inference(meta, args.data_root, args)
    for name, row in rows.items():
        if isinstance(row, dict):
            print(
                f"(c) infer {name}: compile {row['compile_s']:.0f} s, eager {row['eager']['median_s'] * 1e3:.1f} ms,"
                f" compiled {row['compiled']['median_s'] * 1e3:.1f} ms ({row['speedup']:.2f}x),"
                f" net over a {args.eval_episodes}-episode eval {row[f'net_saving_s_over_{row["replans_in_eval"]}_replans']:.0f} s",
                flush=True,
            )
    return rows


# ----------------------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    p = make_parser(__doc__)
    p.add_argument("--data-root", type=Path, default=DATA_ROOT)
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--dim", type=int, default=128)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--warmup", type=int, default=50, help="LR scheduler warm-up steps")
    p.add_argument("--total-steps", type=int, default=2000, help="nominal run length for the cosine schedule")
    g = p.add_argument_group("(a) step time")
    g.add_argument("--batch-sizes", type=parse_ints, default=[64, 256])
    g.add_argument(
        "--time-steps", type=parse_ints, default=[30, 12], help="timed steps per arm, one per batch size"
    )
    g.add_argument("--time-warmup", type=int, default=3)
    g.add_argument("--time-batches", type=int, default=4, help="distinct batches cycled while timing")
    g = p.add_argument_group("(b) loss curve")
    g.add_argument("--curve-steps", type=int, default=300)
    g.add_argument("--curve-batch", type=int, default=64)
    g.add_argument("--heldout-batches", type=int, default=8)
    g.add_argument("--final-window", type=int, default=50)
    g.add_argument("--smooth", type=int, default=20)
    g = p.add_argument_group("(c) torch.compile")
    g.add_argument("--skip-compile", action="store_true")
    g.add_argument("--compile-target", default="denoiser", choices=["denoiser", "model", "forward"])
    g.add_argument("--compile-precisions", type=parse_list, default=["fp32", "bf16"])
    g.add_argument("--compile-batch", type=int, default=64)
    g.add_argument("--compile-warmup", type=int, default=3, help="compiled steps counted as compile time")
    g.add_argument("--compile-steps", type=int, default=20)
    g.add_argument("--infer-batches", type=parse_ints, default=[1, 10])
    g.add_argument(
        "--infer-precisions",
        type=parse_list,
        default=["fp32", "bf16"],
        help="bf16 adds an eager bf16-autocast arm (lerobot-eval's use_amp) for comparison",
    )
    g.add_argument("--infer-repeats", type=int, default=10)
    g.add_argument("--warm-cache-check", action=argparse.BooleanOptionalAction, default=True)
    g.add_argument("--payoff-train-steps", type=int, default=20_000)
    g.add_argument("--eval-episodes", type=int, default=50)
    g.add_argument(
        "--episode-length", type=int, default=300, help="Push-T's max episode steps in lerobot-eval"
    )
    p.add_argument("--output", type=Path, default=RESULTS / "precision.json")
    p.add_argument("--plot", type=Path, default=RESULTS / "precision_loss.png")
    p.add_argument("--replot", action="store_true", help="only redraw --plot from the curves in --output")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.replot:
        saved = json.loads(args.output.read_text())["loss_curve"]
        plot_loss_gap(saved, saved, saved["smoothing_window"], args.plot, saved["batch_size"])
        print(f"plot: {args.plot}")
        return 0
    if len(args.time_steps) == 1:
        args.time_steps = args.time_steps * len(args.batch_sizes)
    if len(args.time_steps) != len(args.batch_sizes):
        raise SystemExit("--time-steps needs one count, or one per --batch-sizes entry.")
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    os.environ.setdefault(
        "TORCHINDUCTOR_CACHE_DIR", tempfile.mkdtemp(prefix="pam_inductor_")
    )  # cold compiles
    import torch

    torch.set_num_threads(args.threads)
    ensure_pusht(args.data_root)
    meta = load_meta(args.data_root)
    out = {"environment": environment(args), "args": {k: str(v) for k, v in vars(args).items()}}
    wall = time.perf_counter()

    out["step_time"] = step_times(meta, args)
    if args.curve_steps > 0:
        out["loss_curve"] = loss_curve(meta, args)
    if not args.skip_compile:
        out["compile_training"] = compile_training_rows(meta, args)
        out["compile_inference"] = compile_inference_rows(meta, args)
    out["wall_s"] = time.perf_counter() - wall
    write_json(args.output, out)
    print(f"wrote {args.output} ({out['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
