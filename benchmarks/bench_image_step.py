"""Image Push-T on a CPU (issue 35): where an image training step's time goes, and what each lever buys.

A PAM (4 x 128 denoiser, batch 64) is built as lerobot-train builds it on the embedded Push-T pixels
(96 x 96 camera + agent xy). Two measurements:

1. **The profile** of one step of the paper's encoder and of each candidate: reading the batch
   (FastLeRobotDataset from the full pixel port, torchcodec video decoding), the preprocessor,
   the encoder's forward and backward, the denoiser's forward and backward, AdamW and the EMA.
   The encoder's output is cut from the graph at the denoiser's input, so the denoiser's backward
   stops there and the encoder's backward runs on its own (no hooks, nothing added to the step).
2. **The lever table**: the plain training step of every variant, the variants stepped
   alternately (ABCABC...) so machine noise hits them alike; medians, s/step and samples/s.

Each variant changes one thing from the paper's encoder (Table 7: 2 observation steps, 84 x 84
random crops of the 96 x 96 frames, ResNet18 in full) or combines the cheap ones. The encoder is
already shared by the observation steps (one network per camera, run on every frame), so "a
shared encoder" is the default and not a lever.

    python benchmarks/bench_image_step.py --output benchmarks/results/image_step.json
    python benchmarks/bench_image_step.py --report          # the tables from the JSON
"""

from __future__ import annotations

import contextlib
import os
import platform
import statistics
import time
from pathlib import Path

import torch
from harness import make_parser, markdown_table, parse_list, read_json, say, write_json
from harness.policy_cost import build_pam, real_batch, train_step_timer

from lerobot_pam.datasets import PIXELS
from lerobot_pam.fast_dataset import FRAME_CACHE_DEFAULT_GB, FRAME_CACHE_ENV
from lerobot_pam.precision import cpu_name, native_bf16

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "image_step.json"
DENOISER = dict(n_layers=4, dim_model=128, n_heads=4)  # the CPU recipes' denoiser
SMALL_INPUT = dict(resize_shape=(64, 64), crop_shape=(56, 56))
VARIANTS: dict[str, dict] = {  # name -> PamConfig overrides of the paper's encoder
    "paper": {},  # 2 observation steps, 84 x 84 crops of 96 x 96, ResNet18 in full
    "obs1": dict(n_obs_steps=1),
    "obs1_64px": dict(n_obs_steps=1, **SMALL_INPUT),
    "obs1_stages3": dict(n_obs_steps=1, vision_backbone_stages=3),
    "obs1_width32": dict(n_obs_steps=1, vision_backbone_width=32),
    "obs1_channels_last": dict(n_obs_steps=1, channels_last=True),
    "obs1_64px_stages3": dict(n_obs_steps=1, vision_backbone_stages=3, **SMALL_INPUT),
    "obs1_64px_width32": dict(n_obs_steps=1, vision_backbone_width=32, **SMALL_INPUT),
    "obs2_64px_width32": dict(vision_backbone_width=32, **SMALL_INPUT),
    "obs1_64px_width32_stages3": dict(
        n_obs_steps=1, vision_backbone_width=32, vision_backbone_stages=3, **SMALL_INPUT
    ),
}
COMPILED = "compiled"  # suffix of a variant run with the whole training forward torch.compiled


def autocast(precision: str):
    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def build(variant: dict, use_sketch: bool = True, compiled: bool = False):
    """(policy, preprocessor, optimizer) of a variant; `compiled` compiles encoder and denoiser."""
    torch.manual_seed(0)
    config, policy, pre = build_pam(PIXELS, use_sketch, **DENOISER, **variant)
    if compiled:
        policy.model.encoder.forward = torch.compile(policy.model.encoder.forward)
        config.compile_training = True  # the denoiser, as lerobot-train compiles it
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)
    policy.train()
    return policy, pre, optimizer


def step_timer(policy, pre, optimizer, batch: dict, precision: str):
    """One plain training step (preprocessor, forward, backward, AdamW, EMA) in seconds."""
    return train_step_timer(policy, pre, batch, optimizer, autocast=lambda: autocast(precision))


class CutEncoder:
    """The encoder's forward with its output cut from the graph: the denoiser's backward stops there."""

    def __init__(self, encoder: torch.nn.Module):
        self.forward = encoder.forward
        self.seconds, self.output, self.leaf = 0.0, None, None

    def __call__(self, batch):
        start = time.perf_counter()
        self.output = self.forward(batch)  # (B, S, F)
        self.seconds = time.perf_counter() - start
        self.leaf = self.output.detach().requires_grad_()
        return self.leaf


def profile_step(policy, pre, optimizer, batch: dict, precision: str) -> dict:
    """Seconds of each phase of one training step."""
    cut = CutEncoder(policy.model.encoder)
    policy.model.encoder.forward = cut
    try:
        t0 = time.perf_counter()
        processed = pre(dict(batch))
        t1 = time.perf_counter()
        with autocast(precision):
            loss, _ = policy.forward(processed)
        t2 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t3 = time.perf_counter()
        cut.output.backward(cut.leaf.grad)
        t4 = time.perf_counter()
        optimizer.step()
        t5 = time.perf_counter()
        policy.update()
        t6 = time.perf_counter()
    finally:
        policy.model.encoder.forward = cut.forward
    return {
        "preprocessor": t1 - t0,
        "encoder forward": cut.seconds,
        "denoiser forward (+ loss)": t2 - t1 - cut.seconds,
        "denoiser backward": t3 - t2,
        "encoder backward": t4 - t3,
        "AdamW (zero_grad + step)": t5 - t4,
        "EMA": t6 - t5,
    }


@contextlib.contextmanager
def frame_budget(gib: float):
    """LEROBOT_PAM_FRAME_CACHE_GB set to `gib` inside the block, restored after."""
    previous = os.environ.get(FRAME_CACHE_ENV)
    os.environ[FRAME_CACHE_ENV] = str(gib)
    try:
        yield
    finally:
        if previous is None:
            del os.environ[FRAME_CACHE_ENV]
        else:
            os.environ[FRAME_CACHE_ENV] = previous


def reader_timer(variant: dict, batch_size: int, root: Path, cached: bool = True):
    """Seconds to read and collate one random batch with FastLeRobotDataset from the full pixel port,
    its frames decoded once in memory (`cached`) or per item by LeRobot's video reader."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from torch.utils.data import default_collate

    from lerobot_pam.fast_dataset import FastLeRobotDataset

    config, _, _ = build_pam(PIXELS, True, **DENOISER, **variant)
    meta = LeRobotDatasetMetadata("local/pusht", root=root)
    dataset = FastLeRobotDataset(
        "local/pusht", root=root, delta_timestamps=resolve_delta_timestamps(config, meta)
    )
    with frame_budget(FRAME_CACHE_DEFAULT_GB if cached else 0):
        start = time.perf_counter()
        dataset.load_tensors()
        load_s = time.perf_counter() - start
    assert bool(dataset.load_tensors().frames) == cached
    generator = torch.Generator().manual_seed(0)

    def read() -> float:
        indices = torch.randint(len(dataset), (batch_size,), generator=generator).tolist()
        start = time.perf_counter()
        default_collate(dataset.__getitems__(indices))
        return time.perf_counter() - start

    read.load_s = load_s
    return read


def alternate(timers: dict, repeats: int, warmup: int) -> dict[str, list[float]]:
    for _ in range(warmup):
        for timer in timers.values():
            timer()
    samples = {name: [] for name in timers}
    for _ in range(repeats):
        for name, timer in timers.items():
            samples[name].append(timer())
    return samples


def measure(args) -> dict:
    torch.set_num_threads(args.threads)
    results = {
        "cpu": cpu_name(),
        "native_bf16": native_bf16(),
        "threads": args.threads,
        "batch_size": args.batch_size,
        "denoiser": DENOISER,
        "machine": platform.machine(),
        "command": "python benchmarks/bench_image_step.py " + " ".join(args.argv),
        "variants": {name: VARIANTS[name] for name in args.variants},
        "precisions": {},
    }
    for precision in args.precisions:
        say(f"{precision}: building {len(args.variants)} variants")
        built = {name: build(VARIANTS[name]) for name in args.variants}
        batches = {name: real_batch(PIXELS, p.config, args.batch_size) for name, (p, _, _) in built.items()}
        timers = {name: step_timer(*built[name], batches[name], precision) for name in built}
        for name in args.action_only:
            policy, pre, optimizer = build(VARIANTS[name], use_sketch=False)
            timers[f"{name} [action-only]"] = step_timer(policy, pre, optimizer, batches[name], precision)
        for name in args.compiled:
            policy, pre, optimizer = build(VARIANTS[name], compiled=True)
            start = time.perf_counter()
            timers[f"{name} [{COMPILED}]"] = timer = step_timer(
                policy, pre, optimizer, batches[name], precision
            )
            timer()
            results.setdefault("compile_s", {})[f"{precision} {name}"] = round(time.perf_counter() - start, 1)
        say(f"{precision}: timing {len(timers)} steps alternately, {args.repeats} rounds")
        samples = alternate(timers, args.repeats, args.warmup)
        steps = {name: statistics.median(values) for name, values in samples.items()}
        say(f"{precision}: profiling {len(args.profile)} variants")
        profiles = {}
        for name in args.profile:
            policy, pre, optimizer = built[name]
            runs = [
                profile_step(policy, pre, optimizer, batches[name], precision) for _ in range(args.repeats)
            ]
            profiles[name] = {phase: statistics.median(r[phase] for r in runs) for phase in runs[0]}
        results["precisions"][precision] = {
            "step_s": steps,
            "step_samples": samples,
            "profile_s": profiles,
            "params": {
                name: sum(x.numel() for x in p.model.parameters()) for name, (p, _, _) in built.items()
            },
            "encoder_params": {
                name: sum(x.numel() for x in p.model.encoder.parameters())
                for name, (p, _, _) in built.items()
            },
        }
    results.update(measure_reader(args))
    return results


def measure_reader(args) -> dict:
    """The reader's batch time on the full pixel port, frames in memory against decoded per item."""
    results = {}
    if args.data_root.joinpath("meta", "info.json").exists():
        say("timing the reader on the full pixel port, frames in memory and decoded per item")
        readers = {}
        for name in args.profile:
            for cached, suffix in ((True, ""), (False, " [per item]")):
                readers[name + suffix] = reader_timer(VARIANTS[name], args.batch_size, args.data_root, cached)
        samples = alternate(readers, args.repeats, 1)
        results["reader_s"] = {name: statistics.median(v) for name, v in samples.items()}
        results["reader_load_s"] = {name: round(timer.load_s, 1) for name, timer in readers.items()}
    return results


def fmt_ms(seconds: float | None) -> str:
    return "-" if seconds is None else f"{1e3 * seconds:.0f}"


def report(results: dict) -> str:
    lines = [f"CPU: {results['cpu']}, native bf16: {results['native_bf16']}, {results['threads']} threads, "
             f"batch {results['batch_size']}", ""]  # fmt: skip
    for precision, r in results["precisions"].items():
        paper = r["step_s"][next(iter(results["variants"]))]
        rows = []
        for name, seconds in r["step_s"].items():
            base = name.split(" [")[0]
            rows.append(
                [
                    name,
                    precision,
                    f"{seconds:.3f}",
                    f"{results['batch_size'] / seconds:.0f}",
                    f"{paper / seconds:.2f}x",
                    f"{r['encoder_params'].get(base, 0) / 1e6:.2f} M" if base in r["encoder_params"] else "-",
                ]
            )
        lines += markdown_table(
            ["variant", "precision", "s/step", "samples/s", "vs paper", "encoder weights"], "llrrrr", rows
        )
        lines.append("")
        if r["profile_s"]:
            phases = list(next(iter(r["profile_s"].values())))
            header = ["phase (ms)", *r["profile_s"]]
            rows = [[p, *(f"{1e3 * prof[p]:.0f}" for prof in r["profile_s"].values())] for p in phases]
            rows.append(["sum", *(f"{1e3 * sum(prof.values()):.0f}" for prof in r["profile_s"].values())])
            if "reader_s" in results:
                rows.append(
                    [
                        "reader, frames decoded per item",
                        *(fmt_ms(results["reader_s"].get(f"{n} [per item]")) for n in r["profile_s"]),
                    ]
                )
                rows.append(
                    [
                        "reader, frames in memory",
                        *(fmt_ms(results["reader_s"].get(n)) for n in r["profile_s"]),
                    ]
                )
            lines += markdown_table(header, "l" + "r" * len(r["profile_s"]), rows)
            lines.append("")
    if "compile_s" in results:
        lines.append(
            "compile (first step): " + ", ".join(f"{k} {v:.0f} s" for k, v in results["compile_s"].items())
        )
    return "\n".join(lines)


def parse_args():
    parser = make_parser(__doc__)
    names = list(VARIANTS)
    parser.add_argument("--variants", type=parse_list, default=names)
    parser.add_argument("--profile", type=parse_list, default=["paper", "obs1_64px", "obs1_64px_width32"])
    parser.add_argument("--action-only", type=parse_list, default=["paper", "obs1_64px_width32"])
    parser.add_argument("--compiled", type=parse_list, default=["obs1", "obs1_64px_width32"])
    parser.add_argument(
        "--precisions", type=parse_list, default=None, help="fp32,bf16 (default: bf16 only where native)"
    )
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--data-root", type=Path, default=REPO / "data" / "pusht")
    parser.add_argument("--output", type=Path, default=RESULTS)
    parser.add_argument("--report", action="store_true")
    parser.add_argument("--reader-only", action="store_true", help="re-time only the reader, into --output")
    import sys

    args = parser.parse_args()
    args.argv = sys.argv[1:]
    if args.precisions is None:
        args.precisions = ["fp32", "bf16"] if native_bf16() else ["fp32"]
    unknown = {*args.variants, *args.profile, *args.action_only, *args.compiled} - set(VARIANTS)
    if unknown:
        parser.error(f"unknown variants {sorted(unknown)}; choose from {names}")
    return args


def main() -> None:
    args = parse_args()
    if args.reader_only:
        torch.set_num_threads(args.threads)
        write_json(args.output, {**read_json(args.output), **measure_reader(args)})
    elif not args.report:
        write_json(args.output, measure(args))
    print(report(read_json(args.output)))


if __name__ == "__main__":
    main()
