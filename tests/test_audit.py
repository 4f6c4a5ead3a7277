"""Capacity audit (Appendix A.3): the pure function on data with known answers, and the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lerobot_pam.audit import audit_capacity, delta_step, main, recommend
from lerobot_pam.joint_paths import ConfigurationTable, training_anchors
from lerobot_pam.sketch import decode_sketch, default_eps, fit_sketch, resample_path

CLI = Path(sys.executable).with_name("lerobot-pam-audit")
CANDIDATES = [4, 6, 8, 12, 16, 24]


def straight_line_episodes(seed=0):
    """Three straight-line episodes at varying speed with pauses -> states (F, 2), episode ids, steps (F-3, 2)."""
    rng = np.random.default_rng(seed)
    states, episodes = [], []
    for e, direction in enumerate([np.array([1.0, 0.0]), np.array([0.6, -0.8]), np.array([-2.0, 1.0])]):
        speeds = rng.uniform(0.0, 3.0, size=29) * (rng.uniform(size=29) > 0.3)  # ~30% stationary steps
        positions = np.concatenate([[0.0], np.cumsum(speeds)])[:, None] * direction + rng.normal(size=2)
        states.append(positions)
        episodes.append(np.full(30, e))
    return np.concatenate(states), np.concatenate(episodes)


def brute_force_e_rec(
    table: ConfigurationTable, anchors: np.ndarray, m: int, parameterization="arc_length"
) -> float:
    """E_rec(M) one anchor at a time with the NumPy sketch path (independent of the batched fitter)."""
    squared, count = 0.0, 0
    for anchor in anchors:
        row = anchor - table.first_index
        path = table.configurations[row : table.episode_end[row]]
        targets = resample_path(path, 64, table.eps, parameterization)
        targets = np.zeros((64, path.shape[1])) if targets is None else targets
        decoded = decode_sketch(fit_sketch(path, m, 64, table.eps, parameterization), 64)
        squared += float(np.sum((decoded - targets) ** 2))
        count += targets.size
    return float(np.sqrt(squared / count))


# ----------------------------------------------------------------------------- pure function


def test_training_anchors_follow_the_sampler():
    episode = np.repeat([0, 1, 2], [10, 5, 8])
    table = ConfigurationTable.from_arrays(np.arange(23.0)[:, None], episode, first_index=50)
    np.testing.assert_array_equal(training_anchors(table, 7), [50, 51, 52, 65])  # ep 1 (5 frames) gives none
    np.testing.assert_array_equal(training_anchors(table, 0), np.arange(50, 73))
    with pytest.raises(ValueError):
        training_anchors(table, -1)


def test_straight_lines_reconstruct_exactly_and_delta_step_closed_form():
    """A straight line is linear in arc-length phase, hence in every cubic spline space: E_rec = 0 for M >= 4."""
    states, episode = straight_line_episodes()
    table = ConfigurationTable.from_arrays(states, episode)
    result = audit_capacity(table, CANDIDATES)
    steps = np.concatenate([np.diff(states[episode == e], axis=0) for e in range(3)])  # (87, 2), pauses kept
    assert result["delta_step"] == pytest.approx(np.sqrt(np.sum(steps**2) / (87 * 2)), rel=1e-12)
    for row in result["candidates"]:
        assert row["e_rec"] < 1e-12 * np.ptp(states)
        assert row["normalized_error"] == pytest.approx(row["e_rec"] / result["delta_step"])
    assert result["recommended_num_control_points"] == 4
    assert result["num_anchors"] == 3 * (30 - 7) and result["num_degenerate_anchors"] == 0
    assert [row["num_control_points"] for row in result["candidates"]] == CANDIDATES


def test_delta_step_of_uniform_steps():
    """Unit steps along x in 2-D with one pause per episode: delta_step = sqrt(moving / (pairs * 2))."""
    path = np.array([[0, 0], [1, 0], [2, 0], [2, 0], [3, 0]], dtype=float)
    table = ConfigurationTable.from_arrays(np.concatenate([path, path + 10]), np.repeat([0, 1], 5))
    assert delta_step(table) == pytest.approx(
        np.sqrt(6 / (8 * 2)), rel=1e-15
    )  # the 10-jump between episodes is not a step


@pytest.mark.parametrize("parameterization", ["arc_length", "time"])
def test_matches_per_anchor_numpy_computation(parameterization):
    rng = np.random.default_rng(3)
    lengths = [40, 12, 25, 9]
    states = np.concatenate([np.cumsum(rng.normal(size=(n, 3)), axis=0) for n in lengths])
    states[5:9] = states[5]  # a pause
    table = ConfigurationTable.from_arrays(states, np.repeat(np.arange(4), lengths))
    result = audit_capacity(
        table, [4, 7, 12], parameterization=parameterization, drop_n_last_frames=3, batch_size=16
    )
    anchors = training_anchors(table, 3)
    for row in result["candidates"]:
        expected = brute_force_e_rec(table, anchors, row["num_control_points"], parameterization)
        assert row["e_rec"] == pytest.approx(expected, rel=1e-10)
    errors = {row["num_control_points"]: row["e_rec"] for row in result["candidates"]}
    assert result["recommended_num_control_points"] == recommend(errors, result["delta_step"])


def test_zero_sketch_anchors_count_with_zero_error():
    """Stationary tails give degenerate anchors; they weigh like any other anchor (error 0)."""
    line = np.concatenate([np.arange(10.0), np.full(10, 9.0)])[:, None]  # frames 9..19 all at 9.0
    table = ConfigurationTable.from_arrays(line, np.zeros(20, dtype=int))
    result = audit_capacity(table, [4], drop_n_last_frames=0)
    assert result["num_anchors"] == 20 and result["num_degenerate_anchors"] == 11
    assert result["candidates"][0]["e_rec"] < 1e-12


def test_recommend_picks_smallest_passing_candidate():
    assert recommend({4: 3.0, 6: 0.99, 8: 1.2, 12: 0.5}, 1.0) == 6
    assert recommend({4: 3.0, 6: 1.0}, 1.0) is None  # strict inequality
    assert recommend({12: 0.1, 4: 0.2}, 1.0) == 4


def test_audit_errors():
    table = ConfigurationTable.from_arrays(np.arange(5.0)[:, None], np.zeros(5, dtype=int))
    with pytest.raises(ValueError, match="No anchors"):
        audit_capacity(table, [4], drop_n_last_frames=5)
    with pytest.raises(ValueError, match="M >= 4"):
        audit_capacity(table, [3], drop_n_last_frames=0)
    with pytest.raises(ValueError, match="parameterization"):
        audit_capacity(table, [4], parameterization="speed")
    still = ConfigurationTable.from_arrays(np.ones((5, 1)), np.zeros(5, dtype=int))
    with pytest.raises(ValueError, match="delta_step = 0"):
        audit_capacity(still, [4], drop_n_last_frames=0)


# ----------------------------------------------------------------------------- CLI on a tiny LeRobotDataset


def circle_episodes():
    """Two episodes tracing 1.5 turns of a circle (radius 50, 120 frames) plus a jumpy gripper -> (240, 3)."""
    angle = np.linspace(0, 3 * np.pi, 120)
    states = []
    for center in (0.0, 100.0):
        xy = np.stack([center + 50 * np.cos(angle), 50 * np.sin(angle)], 1)
        gripper = 1000.0 * (np.arange(120) % 2)[:, None]  # would dominate delta_step if it were kept
        states.append(np.concatenate([xy, gripper], 1))
    return np.concatenate(states).astype(np.float32)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    """A real LeRobot 0.6.1 dataset (parquet + meta) with a gripper-named state dimension."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("tiny") / "circle"
    features = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "gripper"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
    }
    dataset = LeRobotDataset.create(
        "local/pam_circle", fps=10, features=features, root=root, use_videos=False
    )
    states = circle_episodes()
    for episode in states.reshape(2, 120, 3):
        for state in episode:
            dataset.add_frame({"observation.state": state, "action": state[:2], "task": "trace"})
        dataset.save_episode()
    dataset.finalize()
    return root, states


def run_cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "MPLBACKEND": "Agg"}
    return subprocess.run([str(CLI), *args], capture_output=True, text=True, env=env, timeout=120)


@pytest.mark.slow
def test_cli_writes_json_png_and_recommends(tiny_dataset, tmp_path):
    root, states = tiny_dataset
    out = tmp_path / "audit"
    process = run_cli(
        f"--dataset.root={root}",
        "--dataset.repo_id=local/pam_circle",
        "--num-control-points=4,6,8,10,12,16",
        f"--output-dir={out}",
    )
    assert process.returncode == 0, process.stderr
    result = json.loads((out / "audit.json").read_text())
    assert (out / "audit.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert result["sketch_dims"] == [0, 1]  # gripper excluded by its name
    xy = states[:, :2].astype(np.float64).reshape(2, 120, 2)
    assert result["delta_step"] == pytest.approx(np.sqrt(np.mean(np.diff(xy, axis=1) ** 2)), rel=1e-9)
    errors = {row["num_control_points"]: row["e_rec"] for row in result["candidates"]}
    passing = [m for m in sorted(errors) if errors[m] < result["delta_step"]]
    assert errors[4] > result["delta_step"], "M = 4 cannot follow 1.5 turns of a circle"
    assert result["recommended_num_control_points"] == passing[0] != 4
    assert result["num_anchors"] == 2 * (120 - 7)
    assert f"recommended M = {passing[0]}" in process.stdout
    table = ConfigurationTable.from_dataset(root)  # the CLI wraps the pure function
    expected = audit_capacity(table, [4, 6, 8, 10, 12, 16])
    assert [row["e_rec"] for row in result["candidates"]] == pytest.approx(
        [row["e_rec"] for row in expected["candidates"]]
    )


def test_cli_exclusion_and_anchor_flags(tiny_dataset, tmp_path, capsys):
    """The same `main` in-process (the console script's start-up is dominated by importing LeRobot)."""
    root, _ = tiny_dataset
    out = tmp_path / "audit"
    assert (
        main(
            [
                f"--dataset.root={root}",
                "--exclude=",
                "--drop-n-last-frames=0",
                "--num-control-points=[12]",
                "--parameterization=time",
                f"--output-dir={out}",
            ]
        )
        == 0
    )
    result = json.loads((out / "audit.json").read_text())
    assert result["sketch_dims"] == [0, 1, 2] and result["num_anchors"] == 240
    assert result["parameterization"] == "time" and result["delta_step"] > 300  # the gripper jumps are in
    assert (
        main(
            [f"--dataset.root={root}", "--exclude=x,gripper", "--num-control-points=4", f"--output-dir={out}"]
        )
        == 0
    )
    assert json.loads((out / "audit.json").read_text())["sketch_dims"] == [1]
    assert "| 4 |" in capsys.readouterr().out


def test_cli_errors_name_the_fix(tmp_path, tiny_dataset):
    with pytest.raises(SystemExit, match="does not exist.*--dataset.root"):
        main([f"--dataset.root={tmp_path / 'nope'}", f"--output-dir={tmp_path / 'out'}"])
    assert not (tmp_path / "out").exists()
    with pytest.raises(SystemExit, match="No LeRobotDataset data"):
        main([f"--dataset.root={tmp_path}"])
    with pytest.raises(SystemExit, match="observation.joints"):
        main([f"--dataset.root={tiny_dataset[0]}", "--state-key=observation.joints"])
    with pytest.raises(SystemExit, match="--dataset.root"):
        main([])
    with pytest.raises(SystemExit):  # argparse: not integers
        main([f"--dataset.root={tiny_dataset[0]}", "--num-control-points=four"])


def test_anchors_and_statistics_follow_the_training_episodes():
    """One anchor definition: held-out episodes give no anchor, no eps range, no delta_step pair."""
    episode = np.repeat([0, 1, 2], [10, 5, 8])
    states = np.r_[np.arange(10.0), 100 + 10 * np.arange(5.0), np.arange(8.0)][:, None]
    table = ConfigurationTable.from_arrays(states, episode, first_index=50, training_episodes=[2, 0])
    assert table.training_episodes == [0, 2]
    np.testing.assert_array_equal(training_anchors(table, 7), [50, 51, 52, 65])
    np.testing.assert_array_equal(training_anchors(table, 0), np.r_[50:60, 65:73])
    assert table.eps == default_eps(np.r_[np.arange(10.0), np.arange(8.0)][:, None])  # range 9, not 140
    assert delta_step(table) == 1.0  # episode 1's steps of 10 are held out
    assert len(table) == 23 and table.remaining_paths(np.array([55]))[1].tolist() == [5]  # every frame stays
    with pytest.raises(ValueError, match=r"Training episodes \[3\] are not episodes"):
        ConfigurationTable.from_arrays(states, episode, training_episodes=[0, 3])


def test_cli_audits_the_training_episodes(tiny_dataset, tmp_path):
    root, _ = tiny_dataset
    out = tmp_path / "audit"
    assert (
        main(
            [
                f"--dataset.root={root}",
                "--dataset.episodes=1",
                "--num-control-points=12",
                f"--output-dir={out}",
            ]
        )
        == 0
    )
    result = json.loads((out / "audit.json").read_text())
    assert (
        result["num_episodes"] == 1
        and result["num_anchors"] == 120 - 7
        and result["training_episodes"] == [1]
    )
