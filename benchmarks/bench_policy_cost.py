"""What the sketch costs: PAM vs the action-only switch, measured side by side in one process.

For image and keypoint Push-T (the paper's default PAM size, 8 layers x 256):
  - seconds per training step at batch 64: preprocessor (normalization + on-the-fly sketch
    targets for PAM) + forward + backward + AdamW step, on real batches of the embedded data;
  - select_action latency per replan at batch 1 (a full chunk: encoder once + NFE denoiser calls),
    16-step DDIM, PAM at lead 1/8 (NFE 18) vs action-only (NFE 16);
  - where a replan's time goes: encoder, denoiser calls, the rest (sampler/scheduler Python).
Arms alternate step by step (ABAB...) so machine noise hits both alike; medians are reported.

    python benchmarks/bench_policy_cost.py --output benchmarks/results/policy_cost.json
"""

from __future__ import annotations

import platform
import statistics
import time
from pathlib import Path

import torch
from harness import make_parser, markdown_table, write_json
from harness.policy_cost import alternate, build_pam, real_batch, replan_timer, train_step_timer

from lerobot_pam.datasets import KEYPOINTS, PIXELS


def breakdown(policy, pre, frame, repeats: int) -> dict:
    """Median ms of: encoder, one denoiser call, whole replan; the rest is sampler overhead."""
    model = policy.inference_model
    timings = {"encoder": [], "denoiser_call": []}
    original_encode, original_denoise = model.encode, model.denoiser.forward

    def timed(name, fn):
        def wrapper(*args, **kwargs):
            start = time.perf_counter()
            out = fn(*args, **kwargs)
            timings[name].append(time.perf_counter() - start)
            return out

        return wrapper

    model.encode = timed("encoder", original_encode)
    model.denoiser.forward = timed("denoiser_call", original_denoise)
    replan = replan_timer(policy, pre, frame)
    totals = [replan() for _ in range(repeats)]
    model.encode, model.denoiser.forward = original_encode, original_denoise
    nfe = policy.num_function_evaluations
    encoder = statistics.median(timings["encoder"]) * 1e3
    call = statistics.median(timings["denoiser_call"]) * 1e3
    total = statistics.median(totals) * 1e3
    return {
        "nfe": nfe,
        "replan_ms": total,
        "encoder_ms": encoder,
        "denoiser_call_ms": call,
        "denoiser_total_ms": call * nfe,
        "other_ms": total - encoder - call * nfe,
        "other_per_call_ms": (total - encoder - call * nfe) / nfe,
    }


def bench_obs_type(obs_type: str, train_repeats: int, replan_repeats: int, batch_size: int) -> dict:
    arms = {"pam": build_pam(obs_type, True), "action_only": build_pam(obs_type, False)}
    batch = real_batch(obs_type, arms["pam"][0], batch_size)
    frame = {k: v[:1, -1] for k, v in batch.items() if k.startswith("observation.")}  # one current frame
    train = alternate({n: train_step_timer(p, pre, batch) for n, (_, p, pre) in arms.items()}, train_repeats)
    replan = alternate({n: replan_timer(p, pre, frame) for n, (_, p, pre) in arms.items()}, replan_repeats)
    detail = {n: breakdown(p, pre, frame, max(5, replan_repeats // 2)) for n, (_, p, pre) in arms.items()}
    nfe_ratio = arms["pam"][1].num_function_evaluations / arms["action_only"][1].num_function_evaluations
    return {
        "train_step_s": train,
        "train_ratio": train["pam"] / train["action_only"],
        "replan_ms": {k: v * 1e3 for k, v in replan.items()},
        "replan_ratio": replan["pam"] / replan["action_only"],
        "nfe_ratio": nfe_ratio,
        "replan_ratio_over_nfe_ratio": replan["pam"] / replan["action_only"] / nfe_ratio,
        "breakdown": detail,
        "params": {n: sum(p.numel() for p in pol.model.parameters()) for n, (_, pol, _) in arms.items()},
    }


def markdown(results: dict) -> str:
    def target(obs: str, r: dict) -> str:
        return f"train <= 1.25, replan <= {1.10 * r['nfe_ratio']:.3f}" if obs == "image" else "as measured"

    runs = results["runs"].items()
    lines = markdown_table(
        [
            "obs",
            "train s/step PAM",
            "action-only",
            "ratio",
            "replan ms PAM (NFE 18)",
            "action-only (NFE 16)",
            "ratio",
            "target",
        ],
        "lrrrrrrl",
        [
            [
                obs,
                f"{r['train_step_s']['pam']:.3f}",
                f"{r['train_step_s']['action_only']:.3f}",
                f"{r['train_ratio']:.3f}",
                f"{r['replan_ms']['pam']:.1f}",
                f"{r['replan_ms']['action_only']:.1f}",
                f"{r['replan_ratio']:.3f}",
                target(obs, r),
            ]
            for obs, r in runs
        ],
    )
    lines += [""] + markdown_table(
        [
            "obs",
            "arm",
            "NFE",
            "replan ms",
            "encoder ms",
            "denoiser ms/call",
            "denoiser total",
            "other (sampler, Python) per call",
        ],
        "llrrrrrr",
        [
            [
                obs,
                arm,
                d["nfe"],
                f"{d['replan_ms']:.1f}",
                f"{d['encoder_ms']:.1f}",
                f"{d['denoiser_call_ms']:.2f}",
                f"{d['denoiser_total_ms']:.1f}",
                f"{d['other_per_call_ms']:.2f}",
            ]
            for obs, r in runs
            for arm, d in r["breakdown"].items()
        ],
    )
    return "\n".join(lines)


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--obs-types", default="image,keypoints")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--train-repeats", type=int, default=10)
    parser.add_argument("--replan-repeats", type=int, default=20)
    parser.add_argument("--output", type=Path, default=Path("benchmarks/results/policy_cost.json"))
    args = parser.parse_args()
    torch.manual_seed(0)
    names = {"image": PIXELS, "keypoints": KEYPOINTS}
    runs = {}
    for obs in args.obs_types.split(","):
        runs[obs] = bench_obs_type(names[obs], args.train_repeats, args.replan_repeats, args.batch_size)
        print(f"{obs}: done", flush=True)
    results = {
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "threads": torch.get_num_threads(),
            "torch": torch.__version__,
        },
        "date": time.strftime("%Y-%m-%d"),
        "batch_size": args.batch_size,
        "runs": runs,
    }
    write_json(args.output, results)
    print(markdown(results))


if __name__ == "__main__":
    main()
