"""Inference-time levers of an image Push-T checkpoint: the sampler and the replanning rate, no retraining.

A trained checkpoint is evaluated with `lerobot-eval` under each setting on the same initial conditions
(env seeds 100000-100049 by default, paired across settings), with the setting passed as `--policy.*`
overrides, so each row is one command a user can run. Settings:
- `ddim16`: the recipe's own (DDIM, 16 steps, the sketch lead 1/8): the baseline;
- `ddim32`, `ddpm100`: more denoising steps (DDPM with the training's 100 steps, as Diffusion Policy samples);
- `replan4`, `replan12`: `n_action_steps` 4 or 12 of the 16-step chunk executed before the next replan
  (the recipe: 8);
- `lead0`, `lead1_4`, `lead1`: DDIM-16 with the sketch lead eta 0, 1/4 or 1 (k_lead 0, 4, 16; NFE 16, 20,
  32) instead of the recipe's 1/8 (k_lead 2, NFE 18): the paper's Table 6 sweep.

    python benchmarks/pusht_image_sampling.py --policy.path=benchmarks/checkpoints/pusht_image/pam
    python benchmarks/pusht_image_sampling.py --policy.path=... --settings ddim16,ddpm100 --episodes 200 --seed 300000

Resumable: a setting already evaluated (its `eval_info.json` under `--out`) is read back, not run again.
Writes the rows to benchmarks/results/pusht_image_sampling.json under the checkpoint's name; `--report`
prints the table (coverage, success, the paired difference to `ddim16` with its 95% interval, seconds).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from harness.cli import make_parser, parse_unique
from harness.evals import cached_eval, eval_record
from harness.machine import cpu_tag
from harness.pusht import eval_command
from harness.report import markdown_table, signed
from harness.results import load_results, set_result
from harness.runs import BIN
from harness.stats import paired_difference

OBS_TYPE = "pixels_agent_pos"
BASELINE = "ddim16"
DDIM16 = ["--policy.sampler=ddim", "--policy.num_inference_steps=16"]  # the recipe's sampler
SETTINGS = {  # name -> the --policy.* overrides of lerobot-eval
    "ddim16": DDIM16,
    "ddim32": ["--policy.sampler=ddim", "--policy.num_inference_steps=32"],
    "ddpm100": ["--policy.sampler=ddpm", "--policy.num_inference_steps=100"],
    "replan4": DDIM16 + ["--policy.n_action_steps=4"],
    "replan12": DDIM16 + ["--policy.n_action_steps=12"],
    "lead0": DDIM16 + ["--policy.sketch_lead=0"],
    "lead1_4": DDIM16 + ["--policy.sketch_lead=0.25"],
    "lead1": DDIM16 + ["--policy.sketch_lead=1"],
}


def parse_args(argv=None):
    parser = make_parser(__doc__)
    parser.add_argument(
        "--policy.path", dest="policy_path", type=Path, help="a checkpoint's pretrained_model folder"
    )
    parser.add_argument("--name", default=None, help="its row's name (default: the folder's path)")
    parser.add_argument("--settings", default=",".join(SETTINGS), help=f"comma list of {', '.join(SETTINGS)}")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=100000, help="first env seed")
    parser.add_argument("--eval-batch", type=int, default=50)
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    parser.add_argument("--out", type=Path, default=Path("bench_runs/pusht_image_sampling"))
    parser.add_argument("--results", type=Path, default=Path("benchmarks/results/pusht_image_sampling.json"))
    parser.add_argument("--report", action="store_true", help="print the recorded table and stop")
    args = parser.parse_args(argv)
    args.settings = parse_unique(args.settings, "settings")
    unknown = [s for s in args.settings if s not in SETTINGS]
    if unknown:
        raise SystemExit(f"Unknown --settings {unknown}: choose from {', '.join(SETTINGS)}.")
    if not args.report and (args.policy_path is None or not (args.policy_path / "config.json").is_file()):
        raise SystemExit(
            f"--policy.path={args.policy_path} holds no config.json: pass a pretrained_model folder."
        )
    return args


def evaluate(args, name: str, setting: str) -> dict:
    """One setting of the checkpoint on `args.episodes` initial conditions from `args.seed`."""
    out = args.out / name.replace("/", "_") / f"{setting}_n{args.episodes}_s{args.seed}"
    command = eval_command(str(BIN / "lerobot-eval"), args.policy_path, out, args.episodes, args.eval_batch,
                           args.seed, OBS_TYPE) + SETTINGS[setting]  # fmt: skip
    print(f"{name}: {setting} on {args.episodes} episodes from env seed {args.seed}", flush=True)
    info, wall = cached_eval(command, out, out.parent / "eval.log", args.threads)
    return {**eval_record(info, wall, args.seed), "flags": SETTINGS[setting], "cpu": cpu_tag()}


def rows(results: dict) -> list[list[str]]:
    """One row per (checkpoint, setting, initial conditions); the paired difference is to `ddim16` on the same."""
    table = []
    for name, cells in results.items():
        for key, cell in cells.items():
            setting, seeds = key.split("@")
            base, diff = cells.get(f"{BASELINE}@{seeds}"), "-"
            if base is not None and setting != BASELINE:
                d = paired_difference(np.array(cell["max_rewards"]), np.array(base["max_rewards"]))
                diff = signed(d)
            seconds = f"{cell['eval_s']:.0f}" if cell.get("eval_s") else "-"
            table.append([name, setting, seeds, f"{cell['avg_max_reward']:.3f}", f"{cell['pc_success']:.0f}%", diff,
                          seconds])  # fmt: skip
    return table


def report(path: Path) -> None:
    results = load_results(path)
    if not results:
        raise SystemExit(f"{path} holds no rows yet; run this script without --report first.")
    header = [
        "checkpoint",
        "setting",
        "initial conditions",
        "coverage",
        "success",
        "vs ddim16 (paired)",
        "eval s",
    ]
    print("\n".join(markdown_table(header, "lllrrrr", rows(results))))


def main(argv=None) -> None:
    args = parse_args(argv)
    if not args.report:
        name = args.name or str(args.policy_path)
        for setting in args.settings:
            key = f"{setting}@{args.seed}-{args.seed + args.episodes - 1}"
            set_result(args.results, [name, key], evaluate(args, name, setting))
    report(args.results)


if __name__ == "__main__":
    main()
