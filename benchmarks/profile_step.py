"""Where a PAM training step's time goes on the CPU (issue 25), against the CPU's matmul throughput.

The model-only step of the CPU recipe (4 x 128 PAM on keypoint Push-T, batch 256, batches already in
memory) is split three ways:

* phases of the update: forward, backward, gradient clip, AdamW (step + zero_grad), LR scheduler, EMA;
* inside forward and backward, the denoiser's parts, timed by module hooks (forward pre/post hooks and
  full backward pre/post hooks): self-attention, cross-attention, feed-forward MLP, adaLN modulation,
  layer norms, observation memory, stream in/out layers; the rest of the policy's forward (noise,
  loss, the observation encoder) is "other";
* the step's FLOPs (torch.utils.flop_counter over forward and backward) divided by its time, against
  a plain GEMM of the MLP's shape and of 2048^3 in the same precision and thread count.

Hooks run in eager mode; the recipe compiles the denoiser, so the compiled step (timed here too) is the
one to set against the matmul ceiling. One command, both precisions, medians of `--steps` steps:

    python benchmarks/profile_step.py --output benchmarks/results/profile_step.json
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import defaultdict
from pathlib import Path

from harness.cli import make_parser, parse_list
from harness.model_step import (
    TrainStep,
    compile_policy,
    environment,
    load_batches,
    load_meta,
    make_policy,
    make_preprocessor,
    precision_context,
)
from harness.report import markdown_table
from harness.results import write_json
from harness.runs import REPO

BACKBONE = (4, 128, 4, 500)  # the recipe's layers, width, heads and warm-up steps
SCHEDULE_STEPS = 4000  # the LR schedule's length: it sets only the LR value, not the timings

PARTS = {  # denoiser module attribute (per block or on the denoiser) -> part
    "self_attention": "self-attention",
    "cross_attention": "cross-attention",
    "feed_forward": "feed-forward MLP",
    "modulation": "adaLN modulation",
    "norm_self": "layer norms",
    "norm_cross": "layer norms",
    "norm_ff": "layer norms",
    "memory": "observation memory",
    "action_in": "stream in/out layers",
    "action_level": "stream in/out layers",
    "action_out": "stream in/out layers",
    "sketch_in": "stream in/out layers",
    "sketch_level": "stream in/out layers",
    "sketch_out": "stream in/out layers",
    "final": "stream in/out layers",
}


class PartTimer:
    """Forward and backward seconds per denoiser part, from module hooks (CPU: ops run synchronously)."""

    def __init__(self, denoiser):
        self.seconds = defaultdict(float)  # (part, "forward" | "backward") -> seconds
        self.handles = []
        modules = [(name, getattr(denoiser, name)) for name in PARTS if hasattr(denoiser, name)]
        for block in denoiser.blocks:
            modules += [(name, getattr(block, name)) for name in PARTS if hasattr(block, name)]
        for name, module in modules:
            self._hook(PARTS[name], module)

    def _hook(self, part: str, module) -> None:
        started = {}

        def start(key):
            return lambda *_: started.__setitem__(key, time.perf_counter())

        def stop(key):
            def record(*_):
                self.seconds[(part, key)] += time.perf_counter() - started.pop(key)

            return record

        self.handles += [
            module.register_forward_pre_hook(start("forward")),
            module.register_forward_hook(stop("forward")),
            module.register_full_backward_pre_hook(start("backward")),
            module.register_full_backward_hook(stop("backward")),
        ]

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()


def phased_step(step: TrainStep, batch: dict) -> dict[str, float]:
    """One TrainStep update, timed phase by phase (the same calls in the same order)."""
    import torch

    policy, marks = step.policy, [time.perf_counter()]
    policy.train()
    with precision_context(step.precision):
        loss, _ = policy.forward(batch)
    marks.append(time.perf_counter())
    loss.float().backward()
    marks.append(time.perf_counter())
    torch.nn.utils.clip_grad_norm_(policy.parameters(), step.clip)
    marks.append(time.perf_counter())
    step.optimizer.step()
    step.optimizer.zero_grad()
    marks.append(time.perf_counter())
    step.scheduler.step()
    marks.append(time.perf_counter())
    policy.update()
    marks.append(time.perf_counter())
    names = ["forward", "backward", "grad clip", "AdamW", "LR scheduler", "EMA"]
    return {name: marks[i + 1] - marks[i] for i, name in enumerate(names)}


def step_flops(step: TrainStep, batch: dict) -> int:
    """FLOPs of one forward + backward (matmuls, attention, convolutions: torch's flop counter)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter, precision_context(step.precision):
        loss, _ = step.policy.forward(batch)
        loss.float().backward()
    step.optimizer.zero_grad()
    return counter.get_total_flops()


def gemm_gflops(shape: tuple[int, int, int], precision: str, repeats: int = 20) -> float:
    """GFLOP/s of an (m x k) @ (k x n) matmul in `precision`: the median over `repeats` after 3 warm-ups."""
    import torch

    m, k, n = shape
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    a, b = torch.randn(m, k, dtype=dtype), torch.randn(k, n, dtype=dtype)
    times = []
    for i in range(repeats + 3):
        start = time.perf_counter()
        a @ b
        if i >= 3:
            times.append(time.perf_counter() - start)
    return 2 * m * k * n / statistics.median(times) / 1e9


OPTIMIZERS = {
    "loop (torch's CPU default)": {"foreach": False},
    "foreach": {"foreach": True},
    "fused": {"fused": True},
}


def optimizer_variants(meta, args, repeats: int = 30) -> dict:
    """AdamW's step + zero_grad and the gradient clip on PAM's parameter groups, per implementation: the
    median seconds, and the largest parameter difference from the default after `repeats` equal steps."""
    import torch

    config = make_policy(meta, *BACKBONE, args.seed).config
    grads = None
    result = {}
    finals = {}
    for name, kwargs in OPTIMIZERS.items():
        policy = make_policy(meta, *BACKBONE, args.seed)
        params = [p for p in policy.parameters() if p.requires_grad]
        if grads is None:
            generator = torch.Generator().manual_seed(args.seed)
            grads = [[torch.randn(p.shape, generator=generator) * 1e-2 for p in params] for _ in range(3)]
        optimizer = torch.optim.AdamW(
            policy.get_optim_params(), lr=config.optimizer_lr, betas=config.optimizer_betas,
            eps=config.optimizer_eps, **kwargs,
        )  # fmt: skip
        step_s, clip_s = [], []
        for i in range(repeats):
            for param, grad in zip(params, grads[i % 3]):
                param.grad = grad.clone()
            start = time.perf_counter()
            torch.nn.utils.clip_grad_norm_(params, 10.0, foreach=kwargs != {"foreach": False})
            clip_s.append(time.perf_counter() - start)
            start = time.perf_counter()
            optimizer.step()
            optimizer.zero_grad()
            step_s.append(time.perf_counter() - start)
        finals[name] = torch.cat([p.detach().flatten() for p in params])
        result[name] = {"adamw_s": statistics.median(step_s[3:]), "clip_s": statistics.median(clip_s[3:])}
    reference = finals[next(iter(OPTIMIZERS))]
    for name in OPTIMIZERS:
        result[name]["max_param_diff"] = float((finals[name] - reference).abs().max())
    return result


def compiled_step_s(precision: str, batches: list[dict], meta, args) -> float:
    """Median step of the same policy with its denoiser compiled (the recipe's compile_training)."""
    compiled = TrainStep(make_policy(meta, *BACKBONE, args.seed), precision, SCHEDULE_STEPS)
    compile_policy(compiled.policy, "denoiser", training=True)
    for batch in batches[: args.warmup]:
        compiled(batch)
    return statistics.median(compiled(batches[i % len(batches)])[1] for i in range(args.steps))


def profile(precision: str, batches: list[dict], meta, args) -> dict:
    """Phases, parts, FLOPs and the compiled step of one precision."""
    step = TrainStep(make_policy(meta, *BACKBONE, args.seed), precision, SCHEDULE_STEPS)
    for batch in batches[: args.warmup]:
        step(batch)
    timer = PartTimer(step.policy.model.denoiser)
    phases, parts = defaultdict(list), defaultdict(list)
    for i in range(args.steps):
        timer.seconds.clear()
        for name, seconds in phased_step(step, batches[i % len(batches)]).items():
            phases[name].append(seconds)
        for key, seconds in timer.seconds.items():
            parts[key].append(seconds)
    timer.remove()
    plain = [step(batches[i % len(batches)])[1] for i in range(args.steps)]  # no hooks
    flops = step_flops(step, batches[0])
    compiled_s = None if args.skip_compile else compiled_step_s(precision, batches, meta, args)
    step_s = statistics.median(plain)
    tokens = step.policy.model.denoiser.num_sketch + step.policy.config.horizon
    mlp_shape = (args.batch * tokens, 128, 512)
    return {
        "step_s": step_s,
        "compiled_step_s": compiled_s,
        "phases_s": {name: statistics.median(v) for name, v in phases.items()},
        "parts_s": {f"{part} ({way})": statistics.median(v) for (part, way), v in sorted(parts.items())},
        "gflop_per_step": flops / 1e9,
        "achieved_gflops": flops / step_s / 1e9,
        "achieved_gflops_compiled": compiled_s and flops / compiled_s / 1e9,
        "gemm_gflops": {
            f"{mlp_shape[0]}x{mlp_shape[1]}x{mlp_shape[2]} (the MLP's first layer)": gemm_gflops(
                mlp_shape, precision
            ),
            "2048x2048x2048": gemm_gflops((2048, 2048, 2048), precision, repeats=5),
        },
    }


def print_report(result: dict) -> None:
    rows = [
        [name, f"{1000 * r['adamw_s']:.1f}", f"{1000 * r['clip_s']:.1f}", f"{r['max_param_diff']:.1e}"]
        for name, r in result["optimizers"].items()
    ]
    print("\n".join(markdown_table(["AdamW / clip", "AdamW ms", "clip ms", "max param diff"], "lrrr", rows)))
    for precision, r in result["precisions"].items():
        compiled = "-" if r["compiled_step_s"] is None else f"{1000 * r['compiled_step_s']:.0f}"
        print(f"\n{precision}: step {1000 * r['step_s']:.0f} ms eager, {compiled} ms compiled")
        rows = [
            [name, f"{1000 * s:.1f}", f"{100 * s / r['step_s']:.0f}%"] for name, s in r["phases_s"].items()
        ]
        print("\n".join(markdown_table(["phase", "ms", "of the step"], "lrr", rows)))
        rows = [
            [name, f"{1000 * s:.1f}", f"{100 * s / r['step_s']:.0f}%"] for name, s in r["parts_s"].items()
        ]
        print("\n".join(markdown_table(["denoiser part", "ms", "of the step"], "lrr", rows)))
        gemms = ", ".join(f"{shape}: {g:.0f}" for shape, g in r["gemm_gflops"].items())
        print(
            f"{r['gflop_per_step']:.1f} GFLOP a step: {r['achieved_gflops']:.0f} GFLOP/s eager, "
            f"{r['achieved_gflops_compiled'] or 0:.0f} compiled; GEMM GFLOP/s {gemms}"
        )


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--data-root", type=Path, default=REPO / "data" / "pusht_keypoints")
    parser.add_argument("--precisions", type=parse_list, default=["bf16", "fp32"])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-compile", action="store_true")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--output", type=Path, default=REPO / "benchmarks" / "results" / "profile_step.json")
    args = parser.parse_args()
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    meta = load_meta(args.data_root)
    reference = make_policy(meta, *BACKBONE, args.seed)
    batches = load_batches(
        args.data_root,
        meta,
        reference,
        make_preprocessor(reference, meta),
        args.batch,
        4,
        args.seed,
        "batches",
    )
    result = {
        "environment": environment(argparse.Namespace(layers=4, dim=128, heads=4)),
        "batch": args.batch,
        "steps": args.steps,
        "precisions": {p: profile(p, batches, meta, args) for p in args.precisions},
        "optimizers": optimizer_variants(meta, args),
    }
    write_json(args.output, result)
    print_report(result)
    print(f"\nwrote {args.output}")


if __name__ == "__main__":
    main()
