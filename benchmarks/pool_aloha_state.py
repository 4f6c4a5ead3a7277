"""Pool the training seeds of one `bench_aloha_state.py` protocol: the verdict over seeds.

Each results file is one training seed of both arms (PAM, action-only), run with the same protocol
(`bench_aloha_state.py --seed S --results ...`); only the seed may differ, and the files are refused
otherwise. The verdict is paired over initial conditions: both arms of a seed are evaluated on the
same env seeds, so per seed an exact McNemar test counts the initial conditions that only one arm
solved, and the pooled difference (mean over seeds) gets a bootstrap interval that resamples
initial conditions inside each seed. Wilson intervals are given per arm and seed and for the pooled
counts (which treat the seeds' episodes as one sample).

    .venv/bin/python benchmarks/pool_aloha_state.py \\
        benchmarks/results/aloha_state_insertion.json \\
        benchmarks/results/aloha_state_insertion_seed1001.json \\
        benchmarks/results/aloha_state_insertion_seed1002.json \\
        --out benchmarks/results/aloha_state_insertion_pooled.json

writes the pooled JSON, prints the markdown tables, and draws `<out>_curves.png` (success against
training steps and training time, every seed) and `<out>_stages.png` (furthest reward stage).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from harness import ARM_COLORS, make_parser, markdown_table, stage_counts, wilson, write_json
from harness.aloha import GYM_TASKS, PAPER, STAGES
from harness.report import signed
from harness.stats import mcnemar_exact, paired_difference, stratified_paired_difference

ARMS = ("pam", "action_only")
VARYING = {"seed", "train", "date", "cpu", "pilot"}  # protocol keys that may differ between seeds
SETS = {
    "test": "env seeds 100000.. (the 50 of every checkpoint)",
    "extra": "env seeds 300000.. (the verdict's)",
}


def load_seeds(paths: list[Path], varying: set[str] = VARYING) -> list[dict]:
    """The results files, checked to share one protocol (all keys but `varying`) and to hold both arms'
    final evaluations."""
    runs = [json.loads(p.read_text()) for p in paths]
    reference = runs[0]["protocol"]
    for path, run in zip(paths, runs):
        differing = sorted(
            k
            for k in set(reference) | set(run["protocol"])
            if k not in varying and run["protocol"].get(k) != reference.get(k)
        )
        if differing:
            raise SystemExit(
                f"{path} differs from {paths[0]} in protocol {differing}; pool only seeds of one protocol."
            )
        missing = [a for a in ARMS if "extra_eval" not in run.get("arms", {}).get(a, {})]
        if missing:
            raise SystemExit(
                f"{path}: arms {missing} have no final evaluation on further episodes yet; finish the run."
            )
    seeds = [run["protocol"].get("seed") for run in runs]
    if None in seeds or len(set(seeds)) != len(seeds):
        raise SystemExit(f"Each file must be one distinct training seed; protocols say {seeds}.")
    return runs


def outcome(run: dict, arm: str, which: str) -> dict:
    result = run["arms"][arm]
    return result if which == "test" else result["extra_eval"]


def per_seed_rows(runs: list[dict]) -> list[dict]:
    rows = []
    for run in runs:
        for arm in ARMS:
            row = {"seed": run["protocol"]["seed"], "arm": arm}
            for which in SETS:
                r = outcome(run, arm, which)
                row[which] = {
                    "successes": int(sum(r["successes"])),
                    "n": len(r["successes"]),
                    "wilson95": list(wilson(int(sum(r["successes"])), len(r["successes"]))),
                    "avg_max_reward": float(np.mean(r["max_rewards"])),
                    "stages": stage_counts(r["max_rewards"]),
                }
            curve = run["arms"][arm]["curve"]
            row["train_s"] = curve[max(curve, key=int)].get("train_s")
            rows.append(row)
    return rows


def pooled_arms(runs: list[dict]) -> dict:
    pooled = {}
    for arm in ARMS:
        pooled[arm] = {}
        for which in SETS:
            successes = [s for run in runs for s in outcome(run, arm, which)["successes"]]
            rewards = [m for run in runs for m in outcome(run, arm, which)["max_rewards"]]
            pooled[arm][which] = {
                "successes": int(sum(successes)),
                "n": len(successes),
                "wilson95": list(wilson(int(sum(successes)), len(successes))),
                "seed_mean_pc": float(
                    np.mean([100 * np.mean(outcome(r, arm, which)["successes"]) for r in runs])
                ),
                "avg_max_reward": float(np.mean(rewards)),
                "stages": stage_counts(rewards),
            }
    return pooled


def paired(runs: list[dict]) -> dict:
    """PAM - action-only on each set: per seed (McNemar, bootstrap) and pooled (stratified bootstrap)."""
    verdict = {}
    for which in SETS:
        pairs = [
            (
                np.asarray(outcome(r, "pam", which)["successes"], float),
                np.asarray(outcome(r, "action_only", which)["successes"], float),
            )
            for r in runs
        ]
        rewards = [
            (
                np.asarray(outcome(r, "pam", which)["max_rewards"]),
                np.asarray(outcome(r, "action_only", which)["max_rewards"]),
            )
            for r in runs
        ]
        verdict[which] = {
            "per_seed": [
                {
                    "seed": r["protocol"]["seed"],
                    "success": paired_difference(*p),
                    "mcnemar": mcnemar_exact(*p),
                }
                for r, p in zip(runs, pairs)
            ],
            "pooled_success": stratified_paired_difference(pairs),
            "pooled_max_reward": stratified_paired_difference(rewards),
            "pooled_mcnemar": mcnemar_exact(
                np.concatenate([a for a, _ in pairs]), np.concatenate([b for _, b in pairs])
            ),
        }
    return verdict


def print_tables(runs: list[dict], rows: list[dict], pooled: dict, verdict: dict) -> None:
    def rate(r: dict) -> str:
        return f"{100 * r['successes'] / r['n']:.1f}% [{100 * r['wilson95'][0]:.0f}, {100 * r['wilson95'][1]:.0f}]"

    header = [
        "seed",
        "arm",
        "success, 50 (100000..)",
        "success, 200 (300000..)",
        "avg max reward (200)",
        "stages 0/1/2/3/4 (200)",
        "train time",
    ]
    table = [
        [
            row["seed"],
            row["arm"],
            rate(row["test"]),
            rate(row["extra"]),
            f"{row['extra']['avg_max_reward']:.2f}",
            "/".join(map(str, row["extra"]["stages"])),
            f"{row['train_s'] / 60:.0f} min" if row["train_s"] else "-",
        ]
        for row in rows
    ]
    table += [
        [
            "pooled",
            arm,
            rate(pooled[arm]["test"]),
            rate(pooled[arm]["extra"]),
            f"{pooled[arm]['extra']['avg_max_reward']:.2f}",
            "/".join(map(str, pooled[arm]["extra"]["stages"])),
            "",
        ]
        for arm in ARMS
    ]
    print("\n".join(markdown_table(header, "llrrrlr", table)))
    print("\npaired PAM - action-only (points of success; 95% bootstrap over initial conditions):")
    header = [
        "episodes",
        *(f"seed {s['seed']}" for s in verdict["test"]["per_seed"]),
        "pooled (mean of seeds)",
        "pooled max reward",
    ]

    def cell(d: dict, m: dict) -> str:
        return f"{signed(d, 100, 1)}, McNemar p = {m['p']:.2f} ({m['first_only']} vs {m['second_only']})"

    print(
        "\n".join(
            markdown_table(
                header,
                "l" + "r" * (len(header) - 1),
                [
                    [
                        SETS[which],
                        *(cell(s["success"], s["mcnemar"]) for s in v["per_seed"]),
                        cell(v["pooled_success"], v["pooled_mcnemar"]),
                        signed(v["pooled_max_reward"], digits=2),
                    ]
                    for which, v in verdict.items()
                ],
            )
        )
    )
    print(
        f"\nstages: {', '.join(f'{i} = {s}' for i, s in enumerate(STAGES[runs[0]['protocol']['task_key']]))}; paper: {PAPER}"
    )


def sketch_errors(runs: list[dict]) -> dict:
    """{step: {seed: (one-sample median, best-of-8 median)}} of the PAM runs that measured it (radians)."""
    table: dict = {}
    for run in runs:
        for step, error in run["arms"]["pam"].get("sketch_error", {}).items():
            table.setdefault(step, {})[run["protocol"]["seed"]] = (
                error["single_median"],
                error["best_of_8_median"],
            )
    return dict(sorted(table.items(), key=lambda item: int(item[0])))


def print_sketch_errors(table: dict, runs: list[dict]) -> None:
    if not table:
        return
    seeds = [run["protocol"]["seed"] for run in runs]
    print("\nsketch error on held-out demonstrations, median over anchors (rad): one sample / best of 8")
    rows = [
        [f"{int(step):,}", *(f"{cells[s][0]:.4f} / {cells[s][1]:.4f}" if s in cells else "-" for s in seeds)]
        for step, cells in table.items()
    ]
    print("\n".join(markdown_table(["step", *(f"seed {s}" for s in seeds)], "l" + "r" * len(seeds), rows)))


def plot(runs: list[dict], pooled: dict, stem: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    task = runs[0]["protocol"]["task_key"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
    for run, style in zip(runs, ["o-", "s--", "^:", "d-."]):
        for arm in ARMS:
            curve = run["arms"][arm]["curve"]
            steps = sorted(curve, key=int)
            rates = [curve[s]["pc_success"] for s in steps]
            label = f"{arm}, seed {run['protocol']['seed']}"
            axes[0].plot([int(s) for s in steps], rates, style, color=ARM_COLORS[arm], label=label, alpha=0.8)
            if all("train_s" in curve[s] for s in steps):
                axes[1].plot(
                    [curve[s]["train_s"] / 60 for s in steps], rates, style, color=ARM_COLORS[arm], alpha=0.8
                )
    axes[0].set_xlabel("training step")
    axes[1].set_xlabel("training time (min, side by side on 2 cores)")
    axes[0].set_ylabel("success (%), 50 episodes")
    axes[0].set_ylim(0, 100)
    axes[0].legend(fontsize=7, ncol=2)
    fig.suptitle(f"{GYM_TASKS[task]} (object state): learning curves, every training seed")
    fig.tight_layout()
    curves = stem.with_name(stem.name + "_curves.png")
    fig.savefig(curves, dpi=120)
    plt.close(fig)

    stages = STAGES[task]
    fig, ax = plt.subplots(figsize=(7, 3.4))
    for i, arm in enumerate(ARMS):
        xs = [s + (i - 0.5) * 0.4 for s in range(len(stages))]
        r = pooled[arm]["extra"]
        ax.bar(
            xs,
            r["stages"],
            0.4,
            color=ARM_COLORS[arm],
            label=f"{arm} ({100 * r['successes'] / r['n']:.1f}% of {r['n']})",
        )
    ax.set_xticks(range(len(stages)), [label.replace(" (", "\n(") for label in stages])
    ax.set_ylabel("episodes")
    ax.set_title(f"Furthest stage, final checkpoints of {len(runs)} seeds on env seeds 300000..")
    ax.legend()
    fig.tight_layout()
    histogram = stem.with_name(stem.name + "_stages.png")
    fig.savefig(histogram, dpi=120)
    plt.close(fig)
    return [curves, histogram]


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument(
        "results", type=Path, nargs="+", help="one bench_aloha_state results file per training seed"
    )
    parser.add_argument("--out", type=Path, required=True, help="the pooled JSON; figures beside it")
    args = parser.parse_args()
    runs = load_seeds(args.results)
    rows, pooled, verdict, errors = per_seed_rows(runs), pooled_arms(runs), paired(runs), sketch_errors(runs)
    write_json(
        args.out,
        {
            "inputs": [str(p) for p in args.results],
            "per_seed": rows,
            "pooled": pooled,
            "paired": verdict,
            "sketch_error": errors,
        },
    )
    print_tables(runs, rows, pooled, verdict)
    print_sketch_errors(errors, runs)
    for figure in plot(runs, pooled, args.out.with_suffix("")):
        print(f"figure: {figure}")


if __name__ == "__main__":
    sys.exit(main())
