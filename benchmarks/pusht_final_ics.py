"""Converged Push-T on 500 initial conditions (issue 22): every final checkpoint, paired between arms.

A 50-episode evaluation moves by about +-0.04 with the sampler's noise alone, and the shipped seed-0
checkpoints score 0.80-0.92 on different ranges of 50 initial conditions. So each shipped final
checkpoint of the converged runs (`benchmarks/checkpoints/pusht_keypoints/<arm>_seed<s>`, written by
`converged_pusht.py --ship`) is evaluated with `lerobot-eval` on env seeds 300000-300499 with its own
sampler (DDIM-16, lead 1/8), and PAM - action-only is paired over those initial conditions: per
seed, and pooled over seeds (each seed weighs the same; the interval resamples initial conditions
inside each seed).

Resumable: an evaluation whose eval_info.json is on disk is not run again; a checkpoint whose weights
changed since its result was recorded is evaluated again. Evaluations run --parallel at a time, one
torch thread each.

    python benchmarks/pusht_final_ics.py                 # seeds 0, 1, 2 of both arms (those shipped)
    python benchmarks/pusht_final_ics.py --report        # the table from the results
"""

from __future__ import annotations

import hashlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from harness import load_results, make_parser, markdown_table, parse_ints, say, set_result
from harness.evals import cached_eval, eval_record
from harness.pusht import eval_command
from harness.report import signed
from harness.runs import BIN, REPO
from harness.stats import mcnemar_exact, paired_difference, stratified_paired_difference, wilson

from lerobot_pam.precision import cpu_name

ARMS = ("pam", "action_only")
SHIPPED = REPO / "benchmarks" / "checkpoints" / "pusht_keypoints"
RESULTS = REPO / "benchmarks" / "results" / "pusht_final_ics.json"


def weights_digest(checkpoint: Path) -> str:
    return hashlib.sha256((checkpoint / "model.safetensors").read_bytes()).hexdigest()[:16]


def evaluate(arm: str, seed: int, args) -> dict | None:
    """The record of `arm`'s seed-`seed` checkpoint on the initial conditions (evaluated unless recorded
    for these weights); None, with a note, when that checkpoint is not shipped yet."""
    name, checkpoint = f"{arm}_seed{seed}", SHIPPED / f"{arm}_seed{seed}"
    if not (checkpoint / "model.safetensors").exists():
        say(f"{name}: not shipped yet; train it (converged_pusht.py --seeds {seed}), then --ship")
        return None
    key = f"{args.episodes}_from{args.first_seed}"
    digest = weights_digest(checkpoint)
    recorded = load_results(args.results).get(key, {}).get(name)
    if recorded and recorded["weights_sha256_16"] == digest:
        return recorded
    out = args.out / key / name
    if recorded:  # other weights than those evaluated: the cached rollouts are stale too
        say(f"{name}: the checkpoint changed since its evaluation; evaluating again")
        (out / "eval_info.json").unlink(missing_ok=True)
    say(
        f"{name}: {args.episodes} episodes, env seeds {args.first_seed}..{args.first_seed + args.episodes - 1}"
    )
    cmd = eval_command(str(BIN / "lerobot-eval"), checkpoint, out, args.episodes, args.batch, args.first_seed)
    record = eval_record(*cached_eval(cmd, out, args.out / f"{name}.eval.log", 1), args.first_seed)
    record.update(weights_sha256_16=digest, cpu=cpu_name(), checkpoint=str(checkpoint.relative_to(REPO)))
    set_result(args.results, [key, name], record)
    say(f"{name}: coverage {record['avg_max_reward']:.3f}, success {record['pc_success']:.1f}%")
    return record


def report(args) -> None:
    records = load_results(args.results).get(f"{args.episodes}_from{args.first_seed}", {})
    seeds = [s for s in args.seeds if all(f"{a}_seed{s}" in records for a in ARMS)]
    if not seeds:
        raise SystemExit(
            f"No seed of {args.seeds} has both arms evaluated in {args.results}; run the evaluations first."
        )
    rows, pairs = [], {"coverage": [], "success": []}
    for seed in seeds:
        pam, ao = (records[f"{a}_seed{seed}"] for a in ARMS)
        for arm, r in zip(ARMS, (pam, ao)):
            low, high = wilson(sum(r["successes"]), len(r["successes"]))
            rows.append(
                [
                    seed,
                    arm,
                    f"{r['avg_max_reward']:.3f}",
                    f"{r['pc_success']:.1f} [{100 * low:.0f}, {100 * high:.0f}]",
                    "",
                    "",
                ]
            )
        coverage = (np.asarray(pam["max_rewards"]), np.asarray(ao["max_rewards"]))
        success = (np.asarray(pam["successes"], float), np.asarray(ao["successes"], float))
        pairs["coverage"].append(coverage)
        pairs["success"].append(success)
        d, m = paired_difference(*coverage), mcnemar_exact(*success)
        s = paired_difference(*success)
        rows.append(
            [
                seed,
                "PAM - AO (paired)",
                signed(d, 1, 3),
                signed(s, 100, 1),
                f"{m['p']:.2f} ({m['first_only']} vs {m['second_only']})",
                "",
            ]
        )
    cov, suc = (stratified_paired_difference(pairs[k]) for k in ("coverage", "success"))
    for arm in ARMS:
        cover = np.mean([records[f"{arm}_seed{s}"]["avg_max_reward"] for s in seeds])
        successes = [x for s in seeds for x in records[f"{arm}_seed{s}"]["successes"]]
        low, high = wilson(sum(successes), len(successes))
        rows.append(
            [
                "pooled",
                arm,
                f"{cover:.3f}",
                f"{100 * np.mean(successes):.1f} [{100 * low:.0f}, {100 * high:.0f}]",
                "",
                f"{len(seeds)} seeds",
            ]
        )
    rows.append(
        [
            "pooled",
            "PAM - AO (paired)",
            signed(cov, 1, 3),
            signed(suc, 100, 1),
            "",
            "mean of seeds; bootstrap within seeds",
        ]
    )
    header = ["seed", "arm", "coverage [95%]", "success % [95%]", "McNemar p (PAM only vs AO only)", "note"]
    print(
        f"{args.episodes} initial conditions, env seeds {args.first_seed}..{args.first_seed + args.episodes - 1}:"
    )
    print("\n".join(markdown_table(header, "llrrll", rows)))


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--seeds", type=parse_ints, default=[0, 1, 2], help="training seeds")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--first-seed", type=int, default=300000, help="env seed of the first episode")
    parser.add_argument("--batch", type=int, default=50, help="--eval.batch_size")
    parser.add_argument("--parallel", type=int, default=2, help="evaluations at a time (one thread each)")
    parser.add_argument("--out", type=Path, default=REPO / "bench_runs" / "pusht_final_ics")
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--report", action="store_true", help="only the table")
    args = parser.parse_args()
    if args.episodes < 1 or args.batch < 1 or args.parallel < 1:
        raise SystemExit("--episodes, --batch and --parallel must be >= 1.")
    if not args.report:
        jobs = [(arm, seed) for seed in args.seeds for arm in ARMS]
        with ThreadPoolExecutor(max_workers=args.parallel) as pool:
            list(pool.map(lambda job: evaluate(*job, args), jobs))
    report(args)


if __name__ == "__main__":
    main()
