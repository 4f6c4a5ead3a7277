"""lerobot-eval runs: one per output dir, skipped when its eval_info.json is there, and what they measured."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from .results import read_json, write_json
from .runs import run_logged


def cached_eval(cmd: list[str], out: Path, log: Path, threads: int) -> tuple[dict, float | None]:
    """eval_info.json of the lerobot-eval `cmd` writing to `out`, run (after clearing a partial `out`) only when
    it is not there yet; and the run's wall time, kept in `out/stage.json` (None for runs from before it)."""
    info_path, stage_path = out / "eval_info.json", out / "stage.json"
    if not info_path.exists():
        if out.exists():
            shutil.rmtree(out)
        write_json(stage_path, {"wall_s": run_logged(cmd, log, threads)})
    return json.loads(info_path.read_text()), read_json(stage_path, {}).get("wall_s")


def eval_record(info: dict, wall_s: float | None, first_seed: int) -> dict:
    """Coverage, success and the per-episode values (episode i has env seed first_seed + i) of a one-task
    eval_info.json; `wall_s` (else lerobot-eval's own eval_s) is the evaluation's time."""
    (task,) = info["per_task"]
    metrics, overall = task["metrics"], info["overall"]
    return {
        "avg_max_reward": overall["avg_max_reward"],
        "pc_success": overall["pc_success"],
        "n": overall["n_episodes"],
        "max_rewards": [float(v) for v in metrics["max_rewards"]],
        "successes": [bool(v) for v in metrics["successes"]],
        "first_env_seed": first_seed,
        "eval_s": wall_s if wall_s is not None else overall.get("eval_s"),
        "rollout_s": overall.get("eval_s"),  # inside lerobot-eval, without its start-up
    }
