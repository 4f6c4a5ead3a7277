"""What PAM costs next to LeRobot's own `diffusion` policy (issue 4, item 7), in one process.

Three arms on image Push-T (the embedded demonstrations, real batches), matched horizon 16 /
n_action_steps 8 / 2 observation steps, ResNet18 + spatial softmax from scratch, crop 84:
  pam          PAM at its paper size (8 layers x 256), lead 1/8: NFE 18
  action_only  the same backbone without the sketch: NFE 16
  diffusion    LeRobot 0.6.1's DiffusionPolicy, its default conditional UNet (down_dims 512/1024/2048),
               DDIM with 16 inference steps: NFE 16
Measured: seconds per training step at batch 64 (preprocessor + forward + backward + optimizer
step, plus PAM's EMA update: LeRobot's diffusion keeps no EMA) and select_action latency per
replan at batch 1 (a whole chunk). Arms alternate call by call (ABCABC...) so machine noise
hits all alike; medians are reported, with ratios to action-only and to diffusion.

    python benchmarks/bench_cost_vs_diffusion.py --output benchmarks/results/cost_vs_diffusion.json
    python benchmarks/bench_cost_vs_diffusion.py --train-repeats 1 --replan-repeats 2 --warmup 1 \\
        --output /tmp/cost_smoke.json                                   # smoke run
"""

from __future__ import annotations

import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import make_parser, markdown_table, write_json
from harness.policy_cost import alternate, build_pam, real_batch, replan_timer, train_step_timer

from lerobot_pam.datasets import EMBEDDED_REPO_IDS, PIXELS, embedded_dataset_root  # noqa: E402

HORIZON, N_ACTION_STEPS, INFERENCE_STEPS = 16, 8, 16


def build_diffusion(pam_config):
    """LeRobot's DiffusionPolicy on the same features, horizon and encoder settings as PAM."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    config = DiffusionConfig(
        input_features=dict(pam_config.input_features),
        output_features=dict(pam_config.output_features),
        device="cpu",
        n_obs_steps=pam_config.n_obs_steps,
        horizon=HORIZON,
        n_action_steps=N_ACTION_STEPS,
        pretrained_backbone_weights=None,
        use_group_norm=True,
        crop_shape=pam_config.crop_shape,
        noise_scheduler_type="DDIM",
        num_inference_steps=INFERENCE_STEPS,
    )
    meta = LeRobotDatasetMetadata(EMBEDDED_REPO_IDS[PIXELS], root=embedded_dataset_root(PIXELS))
    policy = DiffusionPolicy(config)
    pre, _ = make_pre_post_processors(config, dataset_stats=meta.stats)
    if not hasattr(policy, "update"):
        policy.update = lambda: None  # no EMA in LeRobot's diffusion; train_step_timer calls update()
    return config, policy, pre


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--train-repeats", type=int, default=10)
    parser.add_argument("--replan-repeats", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=2, help="untimed rounds per arm first")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--output", type=Path, default=Path("benchmarks/results/cost_vs_diffusion.json"))
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    pam = build_pam(
        PIXELS, True, horizon=HORIZON, n_action_steps=N_ACTION_STEPS, num_inference_steps=INFERENCE_STEPS
    )
    arms = {
        "pam": pam,
        "action_only": build_pam(
            PIXELS, False, horizon=HORIZON, n_action_steps=N_ACTION_STEPS, num_inference_steps=INFERENCE_STEPS
        ),
        "diffusion": build_diffusion(pam[0]),
    }
    batch = real_batch(PIXELS, pam[0], args.batch_size)
    frame = {k: v[:1, -1] for k, v in batch.items() if k.startswith("observation.")}  # one current frame
    began = time.perf_counter()
    train = alternate(
        {n: train_step_timer(p, pre, batch) for n, (_, p, pre) in arms.items()},
        args.train_repeats,
        args.warmup,
    )
    print("train steps: done", flush=True)
    replan = alternate(
        {n: replan_timer(p, pre, frame) for n, (_, p, pre) in arms.items()}, args.replan_repeats, args.warmup
    )
    nfe = {
        "pam": arms["pam"][1].num_function_evaluations,
        "action_only": arms["action_only"][1].num_function_evaluations,
        "diffusion": INFERENCE_STEPS,
    }
    results = {
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "threads": torch.get_num_threads(),
            "torch": torch.__version__,
        },
        "date": time.strftime("%Y-%m-%d"),
        "data": "embedded image Push-T (4 demonstrations), real batches",
        "batch_size": args.batch_size,
        "train_repeats": args.train_repeats,
        "replan_repeats": args.replan_repeats,
        "seconds": time.perf_counter() - began,
        "nfe": nfe,
        "params": {
            n: sum(p.numel() for p in policy.parameters() if p.requires_grad)
            for n, (_, policy, _) in arms.items()
        },
        "train_step_s": train,
        "replan_ms": {k: v * 1e3 for k, v in replan.items()},
        "ratios": {
            "train_pam_over_action_only": train["pam"] / train["action_only"],
            "train_pam_over_diffusion": train["pam"] / train["diffusion"],
            "train_action_only_over_diffusion": train["action_only"] / train["diffusion"],
            "replan_pam_over_action_only": replan["pam"] / replan["action_only"],
            "replan_pam_over_diffusion": replan["pam"] / replan["diffusion"],
            "replan_action_only_over_diffusion": replan["action_only"] / replan["diffusion"],
        },
    }
    write_json(args.output, results)
    print(markdown(results))
    print(f"\nwrote {args.output}")


def markdown(r: dict) -> str:
    lines = [
        f"Image Push-T, batch {r['batch_size']} (train) / 1 (replan); medians of {r['train_repeats']} / "
        f"{r['replan_repeats']} interleaved repeats; {r['machine']['cpu']}, {r['machine']['threads']} threads",
        "",
    ]
    lines += markdown_table(
        ["arm", "trainable params", "NFE", "train s/step", "replan ms", "train / PAM", "replan / PAM"],
        "lrrrrrr",
        [
            [
                arm,
                f"{r['params'][arm] / 1e6:.1f} M",
                r["nfe"][arm],
                f"{r['train_step_s'][arm]:.3f}",
                f"{r['replan_ms'][arm]:.1f}",
                f"{r['train_step_s'][arm] / r['train_step_s']['pam']:.2f}",
                f"{r['replan_ms'][arm] / r['replan_ms']['pam']:.2f}",
            ]
            for arm in ("pam", "action_only", "diffusion")
        ],
    )
    q = r["ratios"]
    lines += [
        "",
        f"PAM / action-only: train {q['train_pam_over_action_only']:.3f}, replan {q['replan_pam_over_action_only']:.3f}; "
        f"PAM / diffusion: train {q['train_pam_over_diffusion']:.3f}, replan {q['replan_pam_over_diffusion']:.3f}",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
