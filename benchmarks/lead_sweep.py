"""Lead sweep (the paper's Table 6, Appendix C.2): coverage and cost of the sketch lead eta.

One PAM checkpoint, deterministic 16-step DDIM, leads 0, 1/16, 1/8, 1/4, 1/2, 1. For each lead:
the discrete offset k_lead = floor(eta K + 0.5), NFE = K + k_lead, coverage (Push-T avg max
reward) as mean +- std over three sampler-noise seeds, each on the same N initial conditions
(env seeds 4300000.., Appendix C.2), and latency per action chunk (batch 1, median ms).

Paired noise: the initial action and sketch noise of a replan is drawn from a generator seeded
by (sampler seed, env seed of the episode, decision step), so under one sampler seed every lead
starts each episode's k-th replan from the same noise. (DDIM is deterministic, so nothing else
is random.) Rollouts run in-process with LeRobot's own `rollout` (what lerobot-eval runs), all
episodes of a batch in one SyncVectorEnv; coverage and success use lerobot-eval's masking.

    python benchmarks/lead_sweep.py --policy.path=bench_runs/cpu_protocol/pam_seed0/checkpoints/003000/pretrained_model
    python benchmarks/lead_sweep.py --policy.path=... --episodes 10 --sampler-seeds 0   # quick look

Resumable: cells (sampler seed, lead) already in the output JSON for the same protocol are
skipped. Writes benchmarks/results/lead_sweep.json and lead_sweep.md (the table).
"""

from __future__ import annotations

import statistics
import time
from fractions import Fraction
from pathlib import Path

import numpy as np
import torch
from harness import fmt, load_results, make_parser, markdown_table, write_json
from harness.evals import Rollouts
from tqdm import tqdm

from lerobot_pam.intervention import set_sampling
from lerobot_pam.sampler import lead_offset
from lerobot_pam.viz import _obs_type_of
from lerobot_pam.viz_common import load_policy

DEFAULT_LEADS = "0,1/16,1/8,1/4,1/2,1"


class PairedNoise:
    """Stands in for `policy.predict_action_chunk`: injects noise keyed by (seed, episode, decision step)."""

    def __init__(self, policy, sampler_seed: int):
        self.policy = policy
        self.predict = type(policy).predict_action_chunk.__get__(policy)  # the class's own method
        self.sampler_seed = sampler_seed
        self.episodes: list[int] = []
        self.step = 0
        self.chunk_seconds: list[float] = []
        config = policy.config
        self.action_shape = (config.horizon, config.action_feature.shape[0])
        self.sketch_shape = (config.num_control_points - 1, config.sketch_dim)

    def start(self, episode_seeds: list[int]) -> None:
        self.episodes, self.step = list(episode_seeds), 0

    def noise(self, episode: int, step: int) -> tuple[torch.Tensor, torch.Tensor]:
        seed = int(np.random.SeedSequence([self.sampler_seed, episode, step]).generate_state(1)[0])
        generator = torch.Generator().manual_seed(seed)
        return torch.randn(self.action_shape, generator=generator), torch.randn(
            self.sketch_shape, generator=generator
        )

    def __call__(self, batch, noise=None, return_sketch=False, sketch_noise=None, generator=None, **kwargs):
        if len(self.episodes) != _batch_size(batch):
            raise RuntimeError(
                f"PairedNoise.start got {len(self.episodes)} episodes for a batch of {_batch_size(batch)}."
            )
        pairs = [self.noise(episode, self.step) for episode in self.episodes]
        device = self.policy.config.device
        action_noise = torch.stack([a for a, _ in pairs]).to(device)
        sketch_noise = torch.stack([z for _, z in pairs]).to(device)
        self.step += 1
        start = time.perf_counter()
        out = self.predict(
            batch, noise=action_noise, return_sketch=return_sketch, sketch_noise=sketch_noise, **kwargs
        )
        _sync(device)
        self.chunk_seconds.append(time.perf_counter() - start)
        return out


def _batch_size(batch: dict) -> int:
    return next(v.shape[0] for k, v in batch.items() if k.startswith("observation.") and torch.is_tensor(v))


def _sync(device) -> None:
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def parse_leads(text: str) -> list[float]:
    return [float(Fraction(part.strip())) for part in text.split(",")]


def lead_label(lead: float) -> str:
    return str(Fraction(lead).limit_denominator(64))


def measure_latency(policy, observation: dict, schedules: dict, repeats: int, warmup: int = 2) -> dict:
    """Median ms of one action chunk (encoder + NFE calls) at batch 1, leads interleaved ABCABC."""
    samples = {lead: [] for lead in schedules}
    generator = torch.Generator().manual_seed(0)
    device = policy.config.device
    for rep in range(warmup + repeats):
        for lead, schedule in schedules.items():
            policy.schedule = schedule
            policy.reset()
            start = time.perf_counter()
            with torch.inference_mode():
                policy.predict_action_chunk(dict(observation), generator=generator)
            _sync(device)
            if rep >= warmup:
                samples[lead].append(time.perf_counter() - start)
    return {lead: statistics.median(values) * 1e3 for lead, values in samples.items()}


def summarize(cells: dict, leads: list[float], seeds: list[int], latency: dict) -> list[dict]:
    rows = []
    for lead in leads:
        key = lead_label(lead)
        per_seed = [cells[f"{seed}:{key}"] for seed in seeds if f"{seed}:{key}" in cells]
        coverage = [float(np.mean(c["max_reward"])) for c in per_seed]
        success = [100.0 * float(np.mean(c["success"])) for c in per_seed]
        zero = [cells.get(f"{seed}:{lead_label(leads[0])}") for seed in seeds if f"{seed}:{key}" in cells]
        paired = [
            float(np.mean(np.subtract(c["max_reward"], z["max_reward"]))) for c, z in zip(per_seed, zero) if z
        ]
        rows.append(
            {
                "lead": key,
                "eta": lead,
                "k_lead": per_seed[0]["k_lead"] if per_seed else None,
                "nfe": per_seed[0]["nfe"] if per_seed else None,
                "seeds": len(per_seed),
                "coverage_per_seed": coverage,
                "coverage_mean": float(np.mean(coverage)) if coverage else None,
                "coverage_std": float(np.std(coverage, ddof=1)) if len(coverage) > 1 else None,
                "success_pct_mean": float(np.mean(success)) if success else None,
                f"paired_delta_vs_lead_{lead_label(leads[0])}": float(np.mean(paired)) if paired else None,
                "latency_ms_batch1": latency.get(key),
                "chunk_ms_in_rollout_median": float(np.median([c["chunk_ms_median"] for c in per_seed]))
                if per_seed
                else None,
            }
        )
    return rows


def markdown(rows: list[dict], meta: dict) -> str:
    delta_key = next(k for k in rows[0] if k.startswith("paired_delta"))
    lines = [
        f"Lead sweep: {meta['checkpoint']} | {meta['sampler']} | {meta['episodes']} episodes (env seeds "
        f"{meta['env_seeds']}) x sampler seeds {meta['sampler_seeds']} | {meta['machine']}",
        "",
    ]

    def coverage(r: dict) -> str:
        std = f" ± {r['coverage_std']:.3f}" if r["coverage_std"] is not None else ""
        return f"{r['coverage_mean']:.3f}{std}" if r["coverage_mean"] is not None else "-"

    header = [
        "lead eta",
        "offset k_lead",
        "NFE",
        "coverage (mean ± std over seeds)",
        "success %",
        f"paired Δ vs lead {delta_key.removeprefix('paired_delta_vs_lead_')}",
        "latency per chunk, ms (batch 1, median)",
    ]
    lines += markdown_table(
        header,
        "lrrlrrr",
        [
            [
                r["lead"],
                r["k_lead"],
                r["nfe"],
                coverage(r),
                fmt(r["success_pct_mean"], ".1f"),
                fmt(r[delta_key], "+.3f"),
                fmt(r["latency_ms_batch1"], ".1f"),
            ]
            for r in rows
        ],
    )
    return "\n".join(lines)


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument(
        "--policy.path", dest="policy_path", required=True, help="PAM pretrained_model folder"
    )
    parser.add_argument("--leads", default=DEFAULT_LEADS)
    parser.add_argument("--sampler-seeds", default="0,1,2")
    parser.add_argument(
        "--episodes", type=int, default=50, help="initial conditions per (lead, sampler seed)"
    )
    parser.add_argument(
        "--start-seed", type=int, default=4300000, help="env seed of the first initial condition"
    )
    parser.add_argument("--batch-size", type=int, default=50, help="envs stepped together (SyncVectorEnv)")
    parser.add_argument("--num-inference-steps", type=int, default=16, help="K of the DDIM base budget")
    parser.add_argument("--max-steps", type=int, default=300, help="episode length (gym_pusht default 300)")
    parser.add_argument("--latency-repeats", type=int, default=20)
    parser.add_argument("--env.obs_type", dest="obs_type", default=None, help="default: from the checkpoint")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--output", type=Path, default=Path("benchmarks/results/lead_sweep.json"))
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    checkpoint = Path(args.policy_path)
    if not (checkpoint / "config.json").exists():
        parser.error(f"{checkpoint} is not a checkpoint folder (no config.json); pass .../pretrained_model.")
    policy, pre, post = load_policy(checkpoint, args.device)
    if not policy.config.use_sketch or policy.config.objective != "diffusion":
        raise SystemExit("The lead sweep needs a PAM diffusion checkpoint with a sketch (use_sketch=true).")
    leads, seeds = parse_leads(args.leads), [int(s) for s in args.sampler_seeds.split(",")]
    schedules = {}
    for lead in leads:
        set_sampling(policy, "ddim", args.num_inference_steps, lead)
        schedules[lead_label(lead)] = policy.schedule
    obs_type = args.obs_type or _obs_type_of(checkpoint)
    env_seeds = list(range(args.start_seed, args.start_seed + args.episodes))
    protocol = {
        "checkpoint": str(checkpoint),
        "sampler": f"DDIM K={args.num_inference_steps} (deterministic), EMA weights",
        "episodes": args.episodes,
        "env_seeds": f"{env_seeds[0]}..{env_seeds[-1]}",
        "obs_type": obs_type,
        "max_steps": args.max_steps,
        "noise_pairing": "initial action + sketch noise from "
        "torch.Generator(SeedSequence([sampler_seed, env_seed, decision_step]))",
    }
    previous = load_results(args.output)
    cells = previous.get("cells", {}) if previous.get("protocol") == protocol else {}
    machine = f"{args.device}, {torch.get_num_threads()} torch threads"

    rollouts = Rollouts(policy, pre, post, obs_type, args.max_steps)
    paired = PairedNoise(policy, 0)
    policy.predict_action_chunk = paired  # the rollout's select_action calls this
    todo = [(seed, lead) for seed in seeds for lead in leads if f"{seed}:{lead_label(lead)}" not in cells]
    progress = tqdm(total=len(todo) * args.episodes, desc="lead sweep (episodes)", unit="ep")
    try:
        for seed, lead in todo:
            key = lead_label(lead)
            policy.schedule, paired.sampler_seed, paired.chunk_seconds = schedules[key], seed, []
            started, max_reward, success = time.perf_counter(), [], []
            for first in range(0, args.episodes, args.batch_size):
                batch_seeds = env_seeds[first : first + args.batch_size]
                paired.start(batch_seeds)
                rewards, successes = rollouts.run(batch_seeds)
                max_reward += rewards
                success += successes
                progress.update(len(batch_seeds))
            cells[f"{seed}:{key}"] = {
                "sampler_seed": seed,
                "lead": key,
                "k_lead": lead_offset(lead, args.num_inference_steps),
                "nfe": len(schedules[key]),
                "max_reward": max_reward,
                "success": success,
                "coverage": float(np.mean(max_reward)),
                "chunk_ms_median": 1e3 * statistics.median(paired.chunk_seconds),
                "seconds": time.perf_counter() - started,
            }
            progress.set_postfix(seed=seed, lead=key, coverage=f"{cells[f'{seed}:{key}']['coverage']:.3f}")
            write_json(args.output, {"protocol": protocol, "cells": cells})
        progress.close()
        policy.predict_action_chunk = type(policy).predict_action_chunk.__get__(policy)
        observation = rollouts.first_observation(env_seeds[0])
        latency = measure_latency(policy, observation, schedules, args.latency_repeats)
    finally:
        rollouts.close()
    rows = summarize(cells, leads, seeds, latency)
    meta = {**protocol, "sampler_seeds": seeds, "machine": machine}
    table = markdown(rows, meta)
    write_json(
        args.output,
        {
            "protocol": protocol,
            "sampler_seeds": seeds,
            "machine": machine,
            "date": time.strftime("%Y-%m-%d"),
            "latency_repeats": args.latency_repeats,
            "notes": "coverage_std: sample std (ddof=1) of the per-seed coverages; paired delta: mean over seeds of the "
            "per-episode max-reward difference to the first lead, same noise; latency: batch 1, leads interleaved",
            "rows": rows,
            "cells": cells,
        },
    )
    args.output.with_suffix(".md").write_text(table + "\n")
    print(table)
    print(f"\nwrote {args.output} and {args.output.with_suffix('.md')}")


if __name__ == "__main__":
    main()
