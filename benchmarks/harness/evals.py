"""Evaluation episodes: lerobot-eval runs (one per output dir, skipped when its eval_info.json is there) and
what they measured, or the same rollouts in process (Rollouts, Push-T)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from .results import read_json, write_json
from .runs import run_logged
from .stats import wilson

SUMMARY_KEYS = ("pc_success", "wilson95", "avg_max_reward", "n_episodes", "successes", "max_rewards")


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


def finished_eval(out: Path, episodes: int) -> dict | None:
    """The eval_info.json in `out`, None before its evaluation; one on another number of episodes than
    `episodes` exits (move it away to re-evaluate)."""
    info = read_json(out / "eval_info.json")
    if info is not None:
        cached = len(info["per_task"][0]["metrics"]["successes"])
        if cached != episodes:
            raise SystemExit(
                f"{out} holds an evaluation on {cached} episodes, not {episodes}; move it away to re-evaluate."
            )
    return info


def success_record(info: dict, first_seed: int) -> dict:
    """The per-episode successes and max rewards of a one-task eval_info.json (episode i has env seed
    first_seed + i), the success rate with its 95% Wilson interval and the mean max reward."""
    metrics = info["per_task"][0]["metrics"]
    successes = [bool(s) for s in metrics["successes"]]
    low, high = wilson(sum(successes), len(successes))
    return {
        "successes": successes,
        "max_rewards": metrics["max_rewards"],
        "n_episodes": len(successes),
        "pc_success": 100.0 * sum(successes) / len(successes),
        "wilson95": [round(low, 4), round(high, 4)],
        "avg_max_reward": sum(metrics["max_rewards"]) / len(successes),
        "first_seed": first_seed,
    }


def success_summary(record: dict) -> dict:
    """A success_record without its first seed: a learning-curve point or a pilot run."""
    return {key: record[key] for key in SUMMARY_KEYS}


class Rollouts:
    """Push-T vector envs as lerobot-eval builds them, and episodes run with LeRobot's `rollout`."""

    def __init__(self, policy, pre, post, obs_type: str, max_steps: int):
        from lerobot.envs.configs import PushtEnv
        from lerobot.envs.factory import make_env_pre_post_processors

        self.policy, self.pre, self.post = policy, pre, post
        self.env_cfg = PushtEnv(obs_type=obs_type, episode_length=max_steps)
        self.env_pre, self.env_post = make_env_pre_post_processors(self.env_cfg, policy.config)
        self.envs = {}

    def env(self, num: int):
        from lerobot.envs.factory import make_env

        if num not in self.envs:
            self.envs[num] = next(
                iter(make_env(self.env_cfg, n_envs=num, use_async_envs=False)[self.env_cfg.type].values())
            )
        return self.envs[num]

    def run(self, seeds: list[int]) -> tuple[list[float], list[bool]]:
        """(max reward, success) per episode, masked after the first done exactly as lerobot-eval does."""
        import torch
        from lerobot.scripts.lerobot_eval import rollout

        with torch.no_grad():
            data = rollout(
                self.env(len(seeds)),
                self.policy,
                self.env_pre,
                self.env_post,
                self.pre,
                self.post,
                seeds=seeds,
            )
        steps = data["done"].shape[1]
        done_at = torch.argmax(data["done"].to(int), dim=1)
        mask = (torch.arange(steps)[None] <= (done_at + 1)[:, None]).int()
        max_reward = (data["reward"] * mask).max(dim=1).values
        success = (data["success"] * mask).any(dim=1)
        return max_reward.tolist(), success.tolist()

    def first_observation(self, seed: int) -> dict:
        """One preprocessed observation (batch 1), for the latency measurement."""
        from lerobot.envs.utils import preprocess_observation

        observation, _ = self.env(1).reset(seed=[seed])
        return self.pre(self.env_pre(preprocess_observation(observation)))

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
