"""The Insertion verdict over training seeds (benchmarks/pool_aloha_state.py) on synthetic results files."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))  # the driver imports the harness as a sibling

import pool_aloha_state as pool  # noqa: E402
from harness.stats import mcnemar_exact, stratified_paired_difference  # noqa: E402


def seed_file(tmp_path: Path, seed: int, pam: list[int], action_only: list[int], **protocol) -> Path:
    def arm(successes: list[int]) -> dict:
        outcome = {
            "successes": [bool(s) for s in successes],
            "max_rewards": [4.0 if s else 3.0 for s in successes],
        }
        curve = {"1600": {"pc_success": 0.0, "train_s": 60.0}, "3200": {"pc_success": 50.0, "train_s": 120.0}}
        return {**outcome, "extra_eval": outcome, "curve": curve}

    results = {
        "protocol": {"task_key": "insertion", "seed": seed, "policy": "4 x 128", **protocol},
        "arms": {"pam": arm(pam), "action_only": arm(action_only)},
    }
    path = tmp_path / f"seed{seed}.json"
    path.write_text(json.dumps(results))
    return path


def test_pooled_verdict_is_paired_per_seed_and_weighs_seeds_equally(tmp_path):
    first = seed_file(tmp_path, 1, pam=[1, 1, 1, 0], action_only=[0, 0, 1, 0])  # +0.5
    second = seed_file(tmp_path, 2, pam=[0, 0, 1, 1, 0, 0], action_only=[0, 0, 1, 1, 0, 0])  # +0.0
    runs = pool.load_seeds([first, second])
    verdict = pool.paired(runs)["extra"]
    assert verdict["per_seed"][0]["mcnemar"] == {"first_only": 2, "second_only": 0, "p": 0.5}
    assert verdict["pooled_success"]["mean"] == pytest.approx(
        0.25
    )  # mean of the seeds' means, not of 10 episodes
    assert verdict["pooled_success"]["strata"] == 2 and verdict["pooled_success"]["n"] == 10
    rows = pool.per_seed_rows(runs)
    assert [(r["seed"], r["arm"], r["extra"]["successes"]) for r in rows][:2] == [
        (1, "pam", 3),
        (1, "action_only", 1),
    ]
    assert rows[0]["train_s"] == 120.0
    pooled = pool.pooled_arms(runs)["pam"]["extra"]
    assert (pooled["successes"], pooled["n"], pooled["stages"]) == (5, 10, [0, 0, 0, 5, 5])
    assert pool.plot(runs, pool.pooled_arms(runs), tmp_path / "pooled")[0].exists()
    runs[1]["arms"]["pam"]["sketch_error"] = {
        "3200": {"single_median": 0.02, "best_of_8_median": 0.01},
        "800": {"single_median": 0.09, "best_of_8_median": 0.05},
    }
    assert pool.sketch_errors(runs) == {"800": {2: (0.09, 0.05)}, "3200": {2: (0.02, 0.01)}}  # by step


def test_pooling_refuses_other_protocols_and_repeated_seeds(tmp_path):
    first = seed_file(tmp_path, 1, pam=[1], action_only=[0])
    other = seed_file(tmp_path, 2, pam=[1], action_only=[0], policy="2 x 64")
    with pytest.raises(SystemExit, match=r"differs from .* in protocol \['policy'\]"):
        pool.load_seeds([first, other])
    again = tmp_path / "again.json"
    again.write_text(first.read_text())
    with pytest.raises(SystemExit, match="distinct training seed"):
        pool.load_seeds([first, again])


def test_stratified_interval_and_mcnemar_by_hand():
    assert mcnemar_exact(np.array([1, 0, 1]), np.array([1, 1, 1])) == {
        "first_only": 0,
        "second_only": 1,
        "p": 1.0,
    }
    same = stratified_paired_difference([(np.ones(5), np.ones(5))])
    assert same["mean"] == 0.0 and same["ci95"] == [0.0, 0.0]
    with pytest.raises(ValueError, match="at least one stratum"):
        stratified_paired_difference([])
