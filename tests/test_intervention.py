"""Sketch intervention (Figure 7): recording and replaying sketch denoising trajectories."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest
import torch
from clis import pretrained, run, train_command

from lerobot_pam.datasets import EMBEDDED_REPO_IDS, KEYPOINTS, embedded_dataset_root
from lerobot_pam.objectives import DiffusionObjective
from lerobot_pam.sampler import discrete_schedule, staggered_sample

# ------------------------------------------------------------------ the sampler hook (fast)


def _toy_sampler(sketch_hook=None, sketch_start=0.0):
    """A denoiser whose action output reads the sketch: u_a = a - mean(z), u_z = z."""
    schedule = discrete_schedule(DiffusionObjective(sampler="ddim").inference_levels(8), 1 / 4)
    calls = []

    def denoise(z, a, call):
        calls.append((call.sketch_level, call.action_level))
        return 0.5 * z, 0.5 * (a - z.mean())

    def update(x, u, level, next_level):
        return x - u

    z, a = staggered_sample(
        denoise,
        update,
        torch.full((1, 3, 2), 1.0 + sketch_start),
        torch.ones(1, 4, 2),
        schedule,
        sketch_hook=sketch_hook,
    )
    return z, a, calls, schedule


def test_hook_sees_every_call_and_identity_hook_changes_nothing():
    seen = []
    z, a, calls, schedule = _toy_sampler(
        lambda k, call, sketch: seen.append((k, call, sketch.clone())) or sketch
    )
    z0, a0, calls0, _ = _toy_sampler()
    assert [k for k, _, _ in seen] == list(range(len(schedule))) and len(calls) == len(calls0) == len(
        schedule
    )
    assert [call for _, call, _ in seen] == list(schedule)
    assert torch.equal(a, a0) and torch.equal(z, z0)


def test_replaying_a_recorded_trajectory_reproduces_and_a_donor_changes():
    from lerobot_pam.intervention import SketchRecorder, SketchReplay

    recorder, donor = SketchRecorder(), SketchRecorder()
    _, actions, _, _ = _toy_sampler(recorder)
    _, donor_actions, _, _ = _toy_sampler(donor, sketch_start=1.0)  # another sketch start
    _, replayed, _, _ = _toy_sampler(SketchReplay(recorder.trajectory), sketch_start=5.0)  # own start ignored
    _, transplanted, _, _ = _toy_sampler(SketchReplay(donor.trajectory))
    assert torch.equal(replayed, actions)
    assert torch.equal(transplanted, donor_actions) and not torch.equal(transplanted, actions)


# ------------------------------------------------------------------ a tiny trained checkpoint (slow)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """2 steps on the embedded keypoints data. lr 0.1 without warmup or EMA so the adaLN-zero gates
    leave zero after two steps; at the default warmup the actions depend on the sketch only below
    float32 resolution."""
    out = tmp_path_factory.mktemp("intervention") / "train"
    no_warmup = ("--policy.optimizer_lr=0.1", "--policy.scheduler_warmup_steps=0", "--policy.use_ema=false")
    run(train_command(EMBEDDED_REPO_IDS[KEYPOINTS], embedded_dataset_root(KEYPOINTS), out, 2, *no_warmup))
    return pretrained(out, 2)


@pytest.fixture(scope="module")
def setup(checkpoint):
    from lerobot_pam import intervention
    from lerobot_pam.viz import load_policy

    policy, pre, post = load_policy(checkpoint)
    dataset, keys = intervention.open_dataset(
        EMBEDDED_REPO_IDS[KEYPOINTS], embedded_dataset_root(KEYPOINTS), policy.config
    )
    batches = {i: pre(intervention.observation_window(dataset, i, keys)) for i in (30, 29, 59)}
    generator = torch.Generator().manual_seed(0)
    num = 3

    def expand(b):
        return {
            k: v.expand(num, *v.shape[1:]) if torch.is_tensor(v) and v.ndim and v.shape[0] == 1 else v
            for k, v in b.items()
        }

    noise = {
        "action": torch.randn(num, policy.config.horizon, 2, generator=generator),
        "action_other": torch.randn(num, policy.config.horizon, 2, generator=generator),
        "sketch": torch.randn(
            num, policy.config.num_control_points - 1, policy.config.sketch_dim, generator=generator
        ),
    }
    return policy, post, {i: expand(b) for i, b in batches.items()}, noise


def _count_denoiser_calls(policy, fn):
    """Network evaluations: joint passes plus sketch-only passes (the calls that hold the actions)."""
    denoiser = policy.inference_model.denoiser
    calls = []
    handle = denoiser.register_forward_hook(lambda *_: calls.append(1))
    sketch_only = denoiser.forward_sketch
    denoiser.forward_sketch = lambda *args: (calls.append(1), sketch_only(*args))[1]
    try:
        out = fn()
    finally:
        handle.remove()
        del denoiser.forward_sketch
    return out, len(calls)


@pytest.mark.slow
def test_replaying_own_trajectory_is_bit_exact_and_nfe_unchanged(setup):
    from lerobot_pam.intervention import record_sketch, replay_sketch

    policy, _, batches, noise = setup
    policy.reset()
    native, native_calls = _count_denoiser_calls(
        policy,
        lambda: policy.predict_action_chunk(batches[30], noise=noise["action"], sketch_noise=noise["sketch"]),
    )
    (recorded, trajectory), record_calls = _count_denoiser_calls(
        policy, lambda: record_sketch(policy, batches[30], noise["action"], noise["sketch"])
    )
    replayed, replay_calls = _count_denoiser_calls(
        policy, lambda: replay_sketch(policy, batches[30], noise["action"], trajectory)
    )
    assert torch.equal(recorded, native) and torch.equal(replayed, native)
    assert native_calls == record_calls == replay_calls == policy.num_function_evaluations == len(trajectory)


@pytest.mark.slow
def test_a_different_donor_and_the_action_noise_change_the_actions(setup):
    from lerobot_pam.intervention import record_sketch, replay_sketch

    policy, _, batches, noise = setup
    native, own = record_sketch(policy, batches[30], noise["action"], noise["sketch"])
    _, donor = record_sketch(policy, batches[59], noise["action"], noise["sketch"])
    assert not torch.equal(donor, own)
    transplanted = replay_sketch(policy, batches[30], noise["action"], donor)
    assert (transplanted - native).abs().max() > 1e-6
    resampled = replay_sketch(policy, batches[30], noise["action_other"], own)
    assert (resampled - native).abs().max() > 1e-3


@pytest.mark.slow
def test_console_script_writes_table_json_and_plot(checkpoint, tmp_path, capsys):
    from lerobot_pam.intervention import main

    out = tmp_path / "out"
    assert (
        main(
            [
                f"--policy.path={checkpoint}",
                f"--dataset.root={embedded_dataset_root(KEYPOINTS)}",
                f"--dataset.repo_id={EMBEDDED_REPO_IDS[KEYPOINTS]}",
                "--frame-index=30",
                "--donor-different=+25",
                "--num-sketches=3",
                "--num-action-noises=2",
                f"--output-dir={out}",
            ]
        )
        == 0
    )
    result = json.loads((out / "intervention.json").read_text())
    assert (out / "intervention.png").stat().st_size > 0
    assert {f["index"] for f in result["frames"].values()} == {30, 29, 55}
    assert set(result["displacement"]) == {"same_route", "different_route", "action_noise"}
    assert all(len(v) == 8 for v in result["displacement"].values()) and result["units"] == "pixels"
    assert result["displacement"]["action_noise"][7] > 0
    assert "| different route |" in capsys.readouterr().out


# ------------------------------------------------------------------ many frames: drawing the targets (fast)


BOUNDS = {0: (0, 60), 1: (60, 124), 2: (124, 180), 3: (180, 229)}  # the embedded keypoints episodes


def _donor_is_clean(bounds, target, spec):
    """A donor resolves inside the target's episode without clamping and is not the target."""
    episode = next(e for e, (start, end) in bounds.items() if start <= target < end)
    start, end = bounds[episode]
    donor = target + int(spec) if str(spec)[0] in "+-" else int(spec)
    inside = start <= donor < end if str(spec)[0] in "+-" else True
    return inside and donor != target


def test_drawn_frames_cover_the_episodes_round_robin_and_follow_the_seed():
    from lerobot_pam.intervention import draw_targets, locate

    targets = draw_targets(BOUNDS, None, 8, 0, -1, "+25")
    episodes = [locate(BOUNDS, t)[0] for t in targets]
    assert (
        sorted(episodes) == [0, 0, 1, 1, 2, 2, 3, 3] and len(set(targets)) == 8 and targets == sorted(targets)
    )
    assert draw_targets(BOUNDS, None, 8, 0, -1, "+25") == targets
    assert draw_targets(BOUNDS, None, 8, 1, -1, "+25") != targets
    three = [locate(BOUNDS, t)[0] for t in draw_targets(BOUNDS, None, 3, 0, -1, "+25")]
    assert len(set(three)) == 3  # fewer frames than episodes: one episode each
    chosen = [locate(BOUNDS, t)[0] for t in draw_targets(BOUNDS, [1, 3], 5, 0, -1, "+25")]
    assert set(chosen) == {1, 3} and sorted(Counter(chosen).values()) == [2, 3]


@pytest.mark.parametrize("same, different", [(-1, "+40"), (-1, "+25"), (2, "-30"), (-1, "100"), (-3, "+48")])
def test_drawn_frames_never_clamp_a_donor_nor_reuse_the_target(same, different):
    from lerobot_pam.intervention import draw_targets, valid_targets

    for start, end in BOUNDS.values():
        expected = [
            t
            for t in range(start, end)
            if _donor_is_clean(BOUNDS, t, f"{same:+d}") and _donor_is_clean(BOUNDS, t, different)
        ]
        assert valid_targets(start, end, same, different).tolist() == expected
    for seed in range(5):
        for target in draw_targets(BOUNDS, [0, 1, 2], 6, seed, same, different):
            assert _donor_is_clean(BOUNDS, target, f"{same:+d}") and _donor_is_clean(
                BOUNDS, target, different
            )


def test_drawing_rejects_impossible_requests_with_the_fix():
    from lerobot_pam.intervention import draw_targets

    with pytest.raises(
        ValueError, match=r"episode 3, which has only 8 valid target frames.*lower --num-frames"
    ):
        draw_targets(BOUNDS, [3], 9, 0, -1, "+40")
    with pytest.raises(ValueError, match=r"Episode 3 .*has no frame whose.*leave it out of --episodes"):
        draw_targets(BOUNDS, [3], 1, 0, -1, "+49")
    with pytest.raises(ValueError, match="has no frame"):
        draw_targets(BOUNDS, [0], 1, 0, 0, "+10")  # offset 0: the same-route donor is the target
    with pytest.raises(ValueError, match=r"--episodes \[7\] are not in the dataset"):
        draw_targets(BOUNDS, [0, 7], 2, 0, -1, "+10")
    with pytest.raises(ValueError, match="at least 1"):
        draw_targets(BOUNDS, None, 0, 0, -1, "+10")


def _cli_error(capsys, *flags) -> str:
    from lerobot_pam.intervention import main

    with pytest.raises(SystemExit) as exit_info:
        main(
            [
                "--policy.path=/nonexistent",
                f"--dataset.root={embedded_dataset_root(KEYPOINTS)}",
                f"--dataset.repo_id={EMBEDDED_REPO_IDS[KEYPOINTS]}",
                *flags,
            ]
        )
    assert exit_info.value.code == 2
    return capsys.readouterr().err


def test_cli_rejects_bad_frame_selections_before_loading_the_checkpoint(capsys):
    assert "not both" in _cli_error(capsys, "--frame-index=30", "--num-frames=3")
    assert "name the target frames" in _cli_error(capsys)
    assert "use them with --num-frames" in _cli_error(capsys, "--frame-index=30,40", "--episodes=0,1")
    assert "lower --num-frames" in _cli_error(capsys, "--num-frames=30", "--episodes=3")
    assert "leave it out of --episodes" in _cli_error(capsys, "--num-frames=2", "--donor-different=+59")
    assert "outside the dataset (0..228)" in _cli_error(capsys, "--frame-index=30,229")
    assert "comma-separated list of integers" in _cli_error(capsys, "--frame-index=30;40")
    assert "repeats an index" in _cli_error(capsys, "--frame-index=30,30")
    # a valid selection gets as far as the checkpoint check
    assert "is not a checkpoint folder" in _cli_error(capsys, "--num-frames=3", "--frame-seed=2")


# ------------------------------------------------------------------ many frames: aggregation (fast)


def _frame(episode, different, noise, same):
    return {
        "episode": episode,
        "displacement": {"different_route": different, "action_noise": noise, "same_route": same},
    }


def test_aggregate_gives_exact_median_quartiles_ratio_and_counts():
    from lerobot_pam.intervention import aggregate

    frames = [  # two action steps; at step 2 different_route is 1, 2, 3, 10 over the frames
        _frame(0, [0.0, 1.0], [9.0, 2.0], [1.0, 0.5]),
        _frame(0, [4.0, 2.0], [0.0, 1.0], [2.0, 0.0]),
        _frame(2, [8.0, 3.0], [7.0, 4.0], [3.0, 1.0]),
        _frame(5, [1.0, 10.0], [1.0, 9.0], [4.0, 2.0]),
    ]
    summary = aggregate(frames, step=2)
    different = summary["displacement"]["different_route"]
    assert (
        different["median"] == [2.5, 2.5]
        and different["q25"] == [0.75, 1.75]
        and different["q75"] == [5.0, 4.75]
    )
    assert different["min"] == [0.0, 1.0] and different["max"] == [8.0, 10.0]
    assert summary["displacement"]["same_route"]["median"] == [2.5, 0.75]
    ratio = summary["ratio_different_over_same_route"]
    assert ratio["per_frame"] == [2.0, None, 3.0, 5.0] and ratio["median"] == 3.0
    assert ratio["q25"] == 2.5 and ratio["q75"] == 4.0
    assert summary["counts"] == {
        "frames": 4,
        "different_over_same_route": 4,
        "different_over_action_noise": 2,
        "different_over_both": 2,
    }
    assert summary["episodes"] == [0, 2, 5] and summary["num_frames"] == 4 and summary["report_step"] == 2


def test_aggregate_of_one_frame_is_that_frame():
    from lerobot_pam.intervention import aggregate

    summary = aggregate([_frame(1, [1.0, 2.0], [3.0, 4.0], [0.5, 0.25])], step=2)
    for key in ("median", "q25", "q75", "min", "max"):
        assert summary["displacement"]["action_noise"][key] == [3.0, 4.0]
    assert summary["ratio_different_over_same_route"]["per_frame"] == [8.0]


# ------------------------------------------------------------------ many frames: the command (slow)


@pytest.mark.slow
def test_console_script_over_drawn_frames_writes_per_frame_results_aggregate_and_plot(
    checkpoint, tmp_path, capsys
):
    import numpy as np

    from lerobot_pam.intervention import main

    common = [
        f"--policy.path={checkpoint}",
        f"--dataset.root={embedded_dataset_root(KEYPOINTS)}",
        f"--dataset.repo_id={EMBEDDED_REPO_IDS[KEYPOINTS]}",
        "--donor-different=+25",
        "--num-sketches=2",
        "--num-action-noises=2",
    ]
    assert main([*common, "--num-frames=3", "--frame-seed=1", f"--output-dir={tmp_path / 'drawn'}"]) == 0
    out, err = capsys.readouterr()
    result = json.loads((tmp_path / "drawn" / "intervention.json").read_text())
    assert (tmp_path / "drawn" / "intervention.png").stat().st_size > 0
    frames = result["per_frame"]
    assert len(frames) == 3 and len({f["episode"] for f in frames}) == 3
    for frame in frames:
        assert frame["donors"]["same_route"]["index"] == frame["index"] - 1
        assert frame["donors"]["diff_route"]["index"] == frame["index"] + 25
        assert frame["donors"]["diff_route"]["episode"] == frame["episode"]
        assert set(frame["displacement"]) == {"same_route", "different_route", "action_noise"}
    summary = result["aggregate"]
    assert summary["num_frames"] == 3 and summary["episodes"] == sorted(f["episode"] for f in frames)
    noise = np.array([f["displacement"]["action_noise"] for f in frames])  # (frames, steps)
    assert np.allclose(summary["displacement"]["action_noise"]["median"], np.median(noise, 0))
    assert summary["displacement"]["action_noise"]["median"][7] > 0
    assert "| comparison | median at step 8 (pixels) | IQR | min-max over frames |" in out
    assert "different route > same route in" in out and "3/3" in err  # the table and the progress bar

    # named frames: each frame's numbers are those of its own single-frame run (the same noises per frame)
    first, second = frames[0]["index"], frames[2]["index"]
    assert main([*common, f"--frame-index={second},{first}", f"--output-dir={tmp_path / 'named'}"]) == 0
    named = json.loads((tmp_path / "named" / "intervention.json").read_text())
    assert [f["index"] for f in named["per_frame"]] == [second, first]
    assert named["per_frame"][1]["displacement"] == frames[0]["displacement"]
    assert main([*common, f"--frame-index={first}", f"--output-dir={tmp_path / 'single'}"]) == 0
    single = json.loads((tmp_path / "single" / "intervention.json").read_text())
    assert single["displacement"] == frames[0]["displacement"] == single["per_frame"][0]["displacement"]
    assert single["frames"]["native"]["index"] == first and "| different route |" in capsys.readouterr().out
