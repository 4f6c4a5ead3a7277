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
from lerobot.configs.types import FeatureType
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_pam.configuration_pam import PamConfig
from lerobot_pam.datasets import EMBEDDED_REPO_IDS, KEYPOINTS, PIXELS, embedded_dataset_root
from lerobot_pam.modeling_pam import PamPolicy
from lerobot_pam.processor_pam import make_pam_pre_post_processors


def build(obs_type: str, use_sketch: bool, **overrides):
    meta = LeRobotDatasetMetadata(EMBEDDED_REPO_IDS[obs_type], root=embedded_dataset_root(obs_type))
    features = dataset_to_policy_features(meta.features)
    config = PamConfig(
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
        device="cpu",
        use_sketch=use_sketch,
        **overrides,
    )
    config.set_dataset_feature_metadata(meta.features)
    policy = PamPolicy(config)
    pre, _ = make_pam_pre_post_processors(config, dataset_stats=meta.stats, dataset_meta=meta)
    return config, policy, pre


def real_batch(obs_type: str, config: PamConfig, batch_size: int) -> dict:
    fps = 10
    delta = {k: [i / fps for i in config.observation_delta_indices] for k in config.input_features}
    delta["action"] = [i / fps for i in config.action_delta_indices]
    dataset = LeRobotDataset(
        EMBEDDED_REPO_IDS[obs_type], root=embedded_dataset_root(obs_type), delta_timestamps=delta
    )
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=True, generator=torch.Generator().manual_seed(0)
    )
    return next(iter(loader))


def train_step_timer(policy, pre, batch):
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)
    policy.train()

    def step() -> float:
        start = time.perf_counter()
        loss, _ = policy.forward(pre(dict(batch)))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        policy.update()
        return time.perf_counter() - start

    return step


def replan_timer(policy, pre, frame):
    policy.eval()
    observation = pre({k: v for k, v in frame.items() if k.startswith("observation.")})

    def replan() -> float:
        policy.reset()
        start = time.perf_counter()
        with torch.inference_mode():
            policy.select_action(dict(observation))
        return time.perf_counter() - start

    return replan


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


def alternate(timers: dict, repeats: int, warmup: int = 2) -> dict:
    for _ in range(warmup):
        for timer in timers.values():
            timer()
    samples = {name: [] for name in timers}
    for _ in range(repeats):
        for name, timer in timers.items():
            samples[name].append(timer())
    return {name: statistics.median(values) for name, values in samples.items()}


def bench_obs_type(obs_type: str, train_repeats: int, replan_repeats: int, batch_size: int) -> dict:
    arms = {"pam": build(obs_type, True), "action_only": build(obs_type, False)}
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
