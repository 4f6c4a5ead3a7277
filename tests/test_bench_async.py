"""The async benchmark's success protocol (benchmarks/bench_async_inference.py --success): blocks of
episodes stopped once the robot's summary shows them done, resumed at the first missing seed, and a
table paired over the initial conditions every loop finished."""

from __future__ import annotations

import json
import sys
import textwrap
from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest
from drivers import load_driver

bench = load_driver("bench_async_inference")
from harness.robot_processes import run_episodes  # noqa: E402

# A robot process as the simulated robots behave: an episode done every 0.2 s, its summary rewritten
# at each episode's end, the last summary on Ctrl-C (the partial episode not done).
FAKE_ROBOT = textwrap.dedent(
    """
    import json, sys, time
    summary, seed, episodes = sys.argv[1], int(sys.argv[2]), []

    def write():
        with open(summary + ".tmp", "w") as handle:
            json.dump({"achieved_hz": 10.0, "episodes": episodes}, handle)
        __import__("os").replace(summary + ".tmp", summary)

    try:
        while True:
            episodes.append({"seed": seed, "max_reward": (seed % 7) / 7, "success": seed % 7 == 6,
                             "steps": 300, "done": False})
            time.sleep(0.2)
            episodes[-1]["done"], seed = True, seed + 1
            write()
    except KeyboardInterrupt:
        write()
    """
)


def test_a_block_is_stopped_once_its_episodes_are_done_and_reads_them(tmp_path):
    robot, summary = tmp_path / "robot.py", tmp_path / "summary.json"
    robot.write_text(FAKE_ROBOT)
    cmd = [sys.executable, str(robot), str(summary), "300004"]
    block = run_episodes(cmd, summary, 3, 30, tmp_path / "log.txt", tmp_path, threads=1)
    assert [episode["seed"] for episode in block["episodes"]] == [300004, 300005, 300006]
    assert block["achieved_hz"] == 10.0
    final = json.loads(summary.read_text())["episodes"]
    assert not final[-1]["done"] or len(final) == 3  # stopped during the next episode, or at its start
    with pytest.raises(SystemExit, match=r"ended \(exit 1\).*after 0 of 2 episodes"):
        run_episodes(
            [sys.executable, "-c", "raise SystemExit(1)"], summary, 2, 30, tmp_path / "log.txt", tmp_path, 1
        )


def test_a_block_resumes_at_the_first_missing_seed():
    seeds = list(range(300000, 300005))
    assert bench.missing_run({}, seeds) == seeds
    assert bench.missing_run({"300000": {}, "300001": {}}, seeds) == seeds[2:]
    assert bench.missing_run({str(seed): {} for seed in seeds}, seeds) == []


def episodes(rewards: dict[int, float]) -> dict[str, dict]:
    return {str(seed): {"max_reward": r, "success": r >= 1.0, "steps": 300} for seed, r in rewards.items()}


def test_the_table_pairs_the_initial_conditions_every_loop_finished():
    shipped = load_driver("bench_async_inference").SHIPPED_IMAGE
    expected = json.loads((shipped / "reproduce.json").read_text())["expected"]
    first = expected["first_env_seed"]
    results = {
        "checkpoint": str(shipped.relative_to(bench.REPO)),
        "episodes": {
            "sync": episodes({first: 0.5, first + 1: 1.0, first + 2: 0.2}),
            "async_15": episodes({first: 0.3, first + 1: 1.0}),  # the third not yet run
        },
        "blocks": [{"loop": "sync", "achieved_hz": 9.8}, {"loop": "async_15", "achieved_hz": 9.9}],
    }
    lines = bench.success_table(results)
    assert lines[0].startswith(f"| loop (2 ICs, seeds {first}-{first + 1})")
    sync, async_row, reference = lines[2:]
    assert (
        sync.startswith("| lerobot-rollout sync | **0.750**")
        and "| 50% [" in sync
        and sync.endswith("| 9.80 |")
    )
    assert async_row.startswith(
        "| async inference, 15 actions per chunk, overlaps blended (weighted_average, the default) | **0.650**"
    )
    assert "| -0.100 [-0.200, +0.000] |" in async_row  # paired: only the two common ICs
    own = np.mean(expected["max_rewards"][:2])
    assert reference.startswith(f"| lerobot-eval (no clock; its 200-IC run) | **{own:.3f}**")
    assert bench.success_table({**results, "episodes": {"sync": {}, "rtc": episodes({first: 0.1})}}) == [
        "(no initial condition finished in every loop yet)"
    ]


def test_results_of_other_settings_are_not_mixed_in(tmp_path):
    output = tmp_path / "success.json"
    saved = {"checkpoint": "elsewhere/pam", "fps": 10.0, "episode_steps": 300, "chunk_size_threshold": 1.0}
    output.write_text(json.dumps({**saved, "episodes": {}, "blocks": [], "commands": {}}))
    args = Namespace(
        checkpoint=bench.SHIPPED_IMAGE, success_output=output, fps=10.0, episode_steps=300, threshold=1.0
    )
    with pytest.raises(
        SystemExit, match=r"other settings.*'checkpoint': \('elsewhere/pam'.*another --success-output"
    ):
        bench.run_success(args, Path(tmp_path / "log.txt"))


def test_the_latest_only_loop_asks_the_client_to_keep_the_newest_chunk(tmp_path):
    args = Namespace(
        modes=["sync", "async", "async_latest"],
        success_chunk=15,
        work_dir=tmp_path,
        threshold=1.0,
        fps=10.0,
        episode_steps=300,
    )
    assert bench.loop_names(args) == ["sync", "async_15", "async_15_latest"]
    latest = bench.block_command("async_15_latest", tmp_path, 300000, 5555, args, tmp_path / "s.json")
    blended = bench.block_command("async_15", tmp_path, 300000, 5555, args, tmp_path / "s.json")
    assert "--aggregate_fn_name=latest_only" in latest and not any("aggregate" in a for a in blended)
    assert "--robot.seed=300000" in latest and "--actions_per_chunk=15" in latest
    assert "newest chunk only" in bench.loop_label("async_15_latest")
    assert "weighted_average" in bench.loop_label("async_15")
