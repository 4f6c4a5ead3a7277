"""Pure helpers of benchmarks/converged_pusht.py: DP's split, schedule, wall times, paired bootstrap."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from drivers import load_driver

ROOT = Path(__file__).resolve().parents[1]
ZARR = ROOT.parent / "shared" / "data" / "pusht_cchi_v7_replay.zarr"


bench = load_driver("converged_pusht")  # puts benchmarks/ on sys.path: the harness it runs on
from harness.converged_report import ablation_rows  # noqa: E402
from harness.curves import paired_rows, segment_walls  # noqa: E402
from harness.evals import eval_record  # noqa: E402
from harness.pusht import DROP_N_LAST_FRAMES, dp_split, dp_val_mask  # noqa: E402
from harness.recipe import Recipe, parse_grid, steps_for  # noqa: E402
from harness.results import read_json, write_json  # noqa: E402
from harness.runs import (  # noqa: E402
    checkpoint_dir,
    checkpoint_mtimes,
    checkpoint_steps,
    fresh_checkpoint_times,
    last_complete_step,
    train_wall_times,
    wait_for_checkpoint,
)
from harness.sketch_error import path_rmse, true_sketch_paths  # noqa: E402
from harness.stats import bootstrap_ci  # noqa: E402


def test_dp_val_mask_on_206_episodes_gives_chi_et_al_validation_episodes():
    assert np.nonzero(dp_val_mask(206, 0.02, 42))[0].tolist() == [18, 90, 134, 157]


def test_dp_split_keeps_val_out_and_sorts_train():
    split = dp_split([20] * 206, seed=42, val_ratio=0.02, max_train_episodes=90)
    assert len(split["train"]) == 90 and split["train"] == sorted(split["train"])
    assert not set(split["train"]) & set(split["val"])
    assert split["frames"] == 90 * 20 and split["anchors"] == 90 * (20 - DROP_N_LAST_FRAMES)


def test_dp_split_rejects_too_many_train_episodes():
    with pytest.raises(SystemExit, match="max-train-episodes"):
        dp_split([20] * 10, seed=42, val_ratio=0.2, max_train_episodes=9)


@pytest.mark.full_data
def test_dp_split_on_real_pusht_frames_and_anchors():
    if not ZARR.exists():
        pytest.skip(f"needs {ZARR}")
    import zarr

    ends = np.asarray(zarr.open(str(ZARR), mode="r")["meta/episode_ends"][:])
    split = dp_split(np.diff(np.concatenate([[0], ends])).tolist(), 42, 0.02, 90)
    assert split["val"] == [18, 90, 134, 157]
    assert (split["frames"], split["anchors"]) == (11356, 10726)


def test_steps_and_checkpoints():
    assert steps_for(200, 10726, 256) == 8380
    assert checkpoint_steps(8380, 419) == [419 * k for k in range(1, 21)]
    assert checkpoint_steps(7, 2) == [2, 4, 6, 7]


def test_checkpoint_dir_names_a_step_as_lerobot_train_saves_it(tmp_path):
    from lerobot.common.train_utils import get_step_checkpoint_dir

    for step, total in [(800, 0), (800, 8000), (20000, 20000), (5, 1_234_567), (1_234_567, 1_234_567)]:
        assert checkpoint_dir(tmp_path, step, total) == get_step_checkpoint_dir(tmp_path, max(total, 1), step)
    assert checkpoint_dir(tmp_path, 1600) == tmp_path / "checkpoints" / "001600"


def test_parse_grid_overrides_base_and_rejects_unknown_keys():
    base = Recipe()
    cells = parse_grid("lr=3e-4;lr=3e-4,dim=256", base)
    assert [(r.lr, r.dim, r.layers) for r in cells] == [(3e-4, 128, 4), (3e-4, 256, 4)]
    with pytest.raises(SystemExit, match="keys"):
        parse_grid("width=256", base)


def _job_args(**overrides):
    values = dict(
        layers=4,
        dim=128,
        heads=4,
        batch_size=256,
        lr=3e-4,
        warmup=500,
        epochs=150.0,
        arms="pam,action_only",
        seeds="0,1",
        jobs=None,
        pilot=False,
        checkpoints=15,
        save_freq=None,
        ddpm=True,
        out=Path("/runs"),
    )
    return argparse.Namespace(**{**values, **overrides})


def test_jobs_follow_an_explicit_list_in_order_with_eval_only_arms_last():
    split = {"anchors": 10726}
    default = [(j.arm, j.seed) for j in bench.make_jobs(_job_args(), split)]
    assert default == [("pam", 0), ("action_only", 0), ("pam", 1), ("action_only", 1)]
    jobs = bench.make_jobs(_job_args(jobs="zero_lead:0,pam:1,auxiliary_only:0"), split)
    assert [(j.arm, j.seed, j.run_dir.name) for j in jobs] == [
        ("pam", 1, "pam_seed1"),
        ("auxiliary_only", 0, "auxiliary_only_seed0"),
        ("zero_lead", 0, "pam_seed0"),
    ]
    for bad, message in [
        ("pam", "ARM:SEED"),
        ("pam:x", "ARM:SEED"),
        ("nope:0", "Unknown arms"),
        ("pam:1,pam:1", "without repeats"),
    ]:
        with pytest.raises(SystemExit, match=message):
            bench.parse_arms_and_seeds(_job_args(jobs=bad))
    with pytest.raises(SystemExit, match="--pilot"):
        bench.parse_arms_and_seeds(_job_args(jobs="pam:0", pilot=True))


def test_train_wall_times_across_an_interrupted_segment():
    # segment 1 starts at t=100, writes step 10 at 130 and step 20 at 160, then dies at 190;
    # segment 2 resumes from step 20 at t=1000 and writes step 30 at 1025.
    segments = [{"start": 100.0, "resume_step": 0}, {"start": 1000.0, "resume_step": 20}]
    walls = train_wall_times(segments, {"10": 130.0, "20": 160.0, "30": 1025.0})
    assert walls == {10: 30.0, 20: 60.0, 30: 85.0}


def test_stage_times_count_an_interrupted_segment_up_to_the_checkpoint_resumed_from():
    # the same two segments: the first died (no end) after step 20; the second ran from 1000 to 1030.
    meta = {
        "train_segments": [
            {"start": 100.0, "resume_step": 0, "end": None},
            {"start": 1000.0, "resume_step": 20, "end": 1030.0},
        ],
        "train_wall_s": {"10": 30.0, "20": 60.0, "30": 85.0},
    }
    assert segment_walls(meta) == [60.0, 30.0]
    running = {"train_segments": [{"start": 100.0, "resume_step": 0, "end": None}], "train_wall_s": {}}
    assert segment_walls(running) == []  # still training: nothing to count yet


def test_bootstrap_ci_brackets_the_mean_and_is_reproducible():
    values = np.random.default_rng(1).normal(0.1, 0.2, size=50)
    low, high = bootstrap_ci(values)
    assert low < values.mean() < high and (low, high) == bootstrap_ci(values)
    assert bootstrap_ci(np.full(50, 0.3)) == pytest.approx((0.3, 0.3))


def test_paired_rows_pairs_episodes_and_pools_seeds():
    def run(rewards_by_step):  # success: reward above 0.85 here
        return {
            "ddim16": {
                str(s): {"max_rewards": r, "successes": [v > 0.85 for v in r]}
                for s, r in rewards_by_step.items()
            }
        }

    steps = range(1, 7)
    runs = {
        "pam": {"0": run({s: [0.5, 0.9] for s in steps}), "1": run({s: [0.4, 0.8] for s in steps})},
        "action_only": {"0": run({s: [0.3, 0.9] for s in steps}), "1": run({s: [0.4, 0.6] for s in steps})},
    }
    rows = paired_rows(runs)
    assert rows["0"]["last5"]["mean"] == pytest.approx(0.1) and rows["0"]["last5"]["steps"] == [2, 3, 4, 5, 6]
    assert rows["1"]["last"]["mean"] == pytest.approx(0.1)
    assert rows["pooled"]["last5"]["mean"] == pytest.approx(0.1) and rows["pooled"]["last5"]["seeds"] == 2
    # success: seed 0 ties (both succeed on episode 2 only), seed 1 none vs none -> 0; pooled 0
    assert rows["0"]["success_last5"]["mean"] == 0.0 and rows["1"]["success_last5"]["mean"] == 0.0
    runs["pam"]["1"] = run({s: [0.4, 0.9] for s in steps})  # PAM now succeeds on episode 2 of seed 1
    assert paired_rows(runs)["1"]["success_last5"]["mean"] == pytest.approx(0.5)


def test_ablation_rows_take_the_last_five_checkpoints_and_pair_each_variant_with_pam():
    def run(rewards_by_step, ddpm=None):
        curve = {
            str(s): {"max_rewards": r, "avg_max_reward": sum(r) / len(r), "pc_success": 50.0 * (s % 2)}
            for s, r in rewards_by_step.items()
        }
        return {"ddim16": curve, **({"ddpm100": {"avg_max_reward": ddpm}} if ddpm is not None else {})}

    steps = range(1, 8)
    runs = {
        "pam": {"0": run({s: [0.6, 0.8] for s in steps}, ddpm=0.75)},
        "auxiliary_only": {"0": run({s: [0.5, 0.5 + 0.1 * (s % 2)] for s in steps})},
        "bidirectional": {"1": run({s: [0.1, 0.1] for s in steps})},
    }  # another seed: not in seed 0's table
    rows = ablation_rows(runs, seed=0)
    assert list(rows) == ["pam", "auxiliary_only"]
    aux = rows["auxiliary_only"]
    assert aux["steps"] == [3, 4, 5, 6, 7] and aux["last5_mean"] == pytest.approx(0.53)
    assert aux["last5_std"] == pytest.approx(np.std([0.55, 0.5, 0.55, 0.5, 0.55]))
    assert aux["success_last5"] == pytest.approx(30.0) and aux["ddpm100_last"] is None
    assert aux["vs_pam"]["mean"] == pytest.approx(0.53 - 0.7) and "vs_pam" not in rows["pam"]
    assert rows["pam"]["ddpm100_last"] == 0.75
    # zero_lead on the final checkpoint only, evaluated on another machine: paired with pam_rerun (same machine)
    runs["zero_lead"] = {"0": run({7: [0.9, 0.7]})}
    assert ablation_rows(runs)["zero_lead"]["vs_pam"]["mean"] == pytest.approx(0.8 - 0.7)  # no rerun: vs pam
    runs["pam_rerun"] = {"0": run({7: [0.7, 0.5]})}
    zero = ablation_rows(runs)["zero_lead"]
    assert (
        zero["steps"] == [7]
        and zero["reference"] == "pam_rerun"
        and zero["vs_pam"]["mean"] == pytest.approx(0.2)
    )


def test_sketch_error_wall_time_survives_a_rerun_that_finds_everything_cached(tmp_path, monkeypatch):
    run_dir = tmp_path / "pam_seed0"
    job = bench.Job("pam", 0, Recipe(), ("runs",), run_dir, 10, 5, ddpm=False)
    args = argparse.Namespace(
        eval_lead=0.125,
        data_root=tmp_path,
        sketch_stride=4,
        sketch_samples=8,
        split_seed=42,
        val_ratio=0.02,
        max_train_episodes=90,
        threads=1,
    )
    out = tmp_path / "sketch_error" / "pam_seed0_lead0.125"
    out.mkdir(parents=True)
    write_json(out / "000005.json", {"step": 5, "single_median": 50.0})  # legacy: no per-checkpoint time
    monkeypatch.setattr(bench, "run_logged", lambda cmd, log, threads: 2.0)  # every checkpoint already cached
    assert bench.sketch_errors(job, args, previous={"wall_s": 300.0})["wall_s"] == 300.0

    def compute(cmd, log, threads):  # a new checkpoint gets computed, with its own time
        write_json(out / "000010.json", {"step": 10, "single_median": 40.0, "wall_s": 120.0})
        return 125.0

    monkeypatch.setattr(bench, "run_logged", compute)
    result = bench.sketch_errors(job, args, previous={"wall_s": 300.0})
    assert result["wall_s"] == 125.0 and sorted(result["checkpoints"]) == ["10", "5"]
    write_json(out / "000005.json", {"step": 5, "single_median": 50.0, "wall_s": 200.0})
    monkeypatch.setattr(bench, "run_logged", lambda cmd, log, threads: 1.0)
    assert bench.sketch_errors(job, args, previous={"wall_s": 999.0})["wall_s"] == 320.0


def test_write_json_replaces_the_file_whole_and_ends_it_with_a_newline(tmp_path):
    path = tmp_path / "results" / "runs.json"
    write_json(path, {"runs": {"a": 1}})
    write_json(path, {"runs": {"a": 2}})
    assert path.read_text().endswith("}\n") and read_json(path) == {"runs": {"a": 2}}
    assert not path.with_name("runs.json.tmp").exists()


def test_eval_record_reads_lerobot_eval_per_episode_values():
    info = {
        "per_task": [
            {
                "task_group": "pusht",
                "task_id": 0,
                "metrics": {"max_rewards": [0.2, 1.0], "successes": [False, True], "sum_rewards": [1, 2]},
            }
        ],
        "overall": {"avg_max_reward": 0.6, "pc_success": 50.0, "n_episodes": 2, "eval_s": 9.0},
    }
    record = eval_record(info, None, 100000)
    assert record["max_rewards"] == [0.2, 1.0] and record["successes"] == [False, True]
    assert record["eval_s"] == 9.0 and record["first_env_seed"] == 100000


def test_fresh_checkpoint_times_skips_stale_dirs_and_keeps_recorded_values():
    # step 6 on disk is a stale leftover (written before the segment started at t=500);
    # step 4 was recorded at t=300 and has since been copied (disk mtime 900).
    on_disk = {"4": 900.0, "6": 400.0, "8": 620.0}
    merged = fresh_checkpoint_times({"4": 300.0}, on_disk, segment_start=500.0)
    assert merged == {"4": 300.0, "8": 620.0}


def test_true_sketch_paths_match_a_fitted_spline_decoded_like_the_policy():
    """The reference path and the policy's decoded sketch share the phase grid: a fit of the path itself is close."""
    from lerobot_pam.joint_paths import ConfigurationTable
    from lerobot_pam.sketch import decode_sketch, fit_sketch

    t = np.linspace(0, 1, 80)
    states = np.stack([200 + 150 * np.cos(3 * t), 250 + 120 * np.sin(2 * t)], axis=1)  # (80, 2) pixels
    table = ConfigurationTable.from_arrays(states, np.zeros(80, dtype=int))
    anchors = np.array([0, 20, 50])
    true, kept = true_sketch_paths(table, anchors, 64)
    assert kept.all() and true.shape == (3, 64, 2)
    np.testing.assert_allclose(true[:, 0], states[anchors])  # each path starts at the current configuration
    fitted = np.stack(
        [decode_sketch(fit_sketch(states[a:], 12, eps=table.eps), 64) + states[a] for a in anchors]
    )
    errors = path_rmse(fitted[None], true)  # (1, 3)
    assert errors.max() < 1.0
    assert path_rmse(fitted[None] + 10.0, true).min() == pytest.approx(10.0, abs=1.0)


def test_ship_run_exports_the_final_checkpoint_with_its_commands_and_expected_numbers(tmp_path, monkeypatch):
    import json

    sys.path.insert(0, str(ROOT / "tests"))
    from test_export import trained_checkpoint

    from lerobot_pam.modeling_pam import PamPolicy

    monkeypatch.setattr(bench, "SHIP_DIR", tmp_path / "shipped")
    monkeypatch.setattr(bench, "REPO", tmp_path)
    run_dir = tmp_path / "runs" / "pam_seed0"
    job = bench.Job("pam", 0, Recipe(), ("runs",), run_dir, steps=4, save_freq=2, ddpm=True)
    trained_checkpoint(run_dir / "checkpoints" / "000004" / "pretrained_model")
    (run_dir.parent / "pam_seed0.timing.json").write_text(
        json.dumps({"command": [f"{bench.BIN}/lerobot-pam-train", f"--output_dir={run_dir}", "--steps=4"]})
    )
    args = argparse.Namespace(
        eval_episodes=2, eval_batch=2, eval_seed=7, eval_lead=0.125, eval_episode_length=None
    )
    row = {
        "avg_max_reward": 0.5,
        "pc_success": 50.0,
        "n": 2,
        "first_env_seed": 7,
        "max_rewards": [0.2, 0.8],
        "successes": [False, True],
        "eval_s": 3.0,
    }
    assert (
        bench.ship_run(job, args, {"runs": {"pam": {"0": {"ddim16": {"2": row}}}}}) is None
    )  # final not evaluated
    results = {"runs": {"pam": {"0": {"ddim16": {"4": row}, "ddpm100": {"step": 4, **row}}}}}
    dest = bench.ship_run(job, args, results)

    assert dest == tmp_path / "shipped" / "pam_seed0"
    assert PamPolicy.from_pretrained(dest).average is None
    reproduce = json.loads((dest / "reproduce.json").read_text())
    assert reproduce["train_command"] == "lerobot-pam-train --output_dir=runs/pam_seed0 --steps=4"
    ddim = reproduce["rows"]["ddim16"]
    assert ddim["eval_command"].startswith("lerobot-eval --policy.path=shipped/pam_seed0 ")
    assert "--policy.num_inference_steps=16" in ddim["eval_command"] and "--seed=7" in ddim["eval_command"]
    assert ddim["expected"]["max_rewards"] == [0.2, 0.8] and "eval_s" not in ddim["expected"]
    assert (
        "--policy.sampler=ddpm --policy.num_inference_steps=100"
        in reproduce["rows"]["ddpm100"]["eval_command"]
    )


def _checkpoint(run_dir: Path, step: int, link: bool = True) -> Path:
    """A checkpoint dir as lerobot-train leaves it; `link`: it finished, so `last` points at it."""
    pretrained = run_dir / "checkpoints" / f"{step:06d}" / "pretrained_model"
    pretrained.mkdir(parents=True)
    (pretrained / "model.safetensors").write_bytes(b"")
    if link:
        last = run_dir / "checkpoints" / "last"
        last.unlink(missing_ok=True)
        last.symlink_to(f"{step:06d}")
    return pretrained


def test_a_checkpoint_counts_once_lerobot_train_moves_last_onto_it(tmp_path):
    from concurrent.futures import Future

    assert last_complete_step(tmp_path) == -1
    done = _checkpoint(tmp_path, 2)
    _checkpoint(tmp_path, 4, link=False)  # still being written
    assert last_complete_step(tmp_path) == 2 and sorted(checkpoint_mtimes(tmp_path)) == ["2"]
    assert wait_for_checkpoint(tmp_path, 2, None) == done
    with pytest.raises(SystemExit, match="never written.*Rerun the same command"):
        wait_for_checkpoint(tmp_path, 4, None)  # no trainer to wait for
    failed = Future()
    failed.set_exception(RuntimeError("lerobot-train exited with 1"))
    with pytest.raises(RuntimeError, match="exited with 1"):
        wait_for_checkpoint(tmp_path, 4, failed)  # the trainer's own error, not a timeout


def test_a_reader_between_unlinking_last_and_linking_it_anew_waits_for_the_new_link(tmp_path, monkeypatch):
    import harness.runs as runs

    _checkpoint(tmp_path, 2)
    _checkpoint(tmp_path, 4)
    real_readlink, calls = os.readlink, []

    def readlink(path):  # the first look falls in lerobot-train's gap: `last` unlinked, not yet linked anew
        calls.append(path)
        if len(calls) == 1:
            raise FileNotFoundError(path)
        return real_readlink(path)

    monkeypatch.setattr(runs.os, "readlink", readlink)
    assert last_complete_step(tmp_path) == 4 and len(calls) == 2
    (tmp_path / "checkpoints" / "last").unlink()  # a link that never comes back counts as none, after a while
    assert last_complete_step(tmp_path, settle_s=0.05) == -1


def test_eval_during_training_evaluates_each_checkpoint_as_the_trainer_writes_it(tmp_path, monkeypatch):
    import threading

    run_dir = tmp_path / "bidirectional_seed0"
    job = bench.Job("bidirectional", 0, Recipe(), ("runs",), run_dir, steps=4, save_freq=2, ddpm=True)
    release = {step: threading.Event() for step in (2, 4)}
    seen = []

    def train(job, args, split):  # writes checkpoint 2, waits until it was evaluated, then writes 4
        write_json(
            job.timing_path,
            {"command": [], "segments": [{"start": 0.0, "resume_step": 0, "end": None}], "checkpoints": {}},
        )
        for step in (2, 4):
            _checkpoint(run_dir, step)
            assert release[step].wait(10), f"checkpoint {step} was not evaluated while training ran"

    def evaluate(checkpoint, out, flags, args, log):
        seen.append((checkpoint.parent.name, out.parent.name))
        release.get(int(checkpoint.parent.name), threading.Event()).set()
        return {"avg_max_reward": 0.5, "pc_success": 0.0, "max_rewards": [0.5], "successes": [False]}

    monkeypatch.setattr(bench, "train", train)
    monkeypatch.setattr(bench, "evaluate", evaluate)
    monkeypatch.setattr(bench, "POLL_S", 0.01)
    args = argparse.Namespace(
        eval_lead=0.125,
        eval_episodes=50,
        eval_seed=100000,
        eval_episode_length=None,
        from_shipped=False,
        eval_during_training=True,
        amp=False,
        results=tmp_path / "results.json",
        sketch_error=False,
        pilot=False,
    )
    curve = bench.run_job(job, args, {})
    assert sorted(curve) == ["2", "4"]
    assert [s for s, _ in seen] == [
        "000002",
        "000004",
        "000004",
    ]  # DDIM-16 at each, then DDPM-100 on the last
    assert seen[-1][1].startswith("ddpm100") and seen[0][1].startswith("ddim16_lead0.125")
    meta = read_json(args.results)["runs"]["bidirectional"]["0"]["meta"]
    assert meta["steps"] == 4 and set(meta["train_wall_s"]) == {"2", "4"} and meta["amp_bf16"] is False
    assert meta["cpu"].endswith(" cores")


def test_from_shipped_evaluates_the_shipped_final_checkpoint_and_trains_nothing(tmp_path, monkeypatch):
    shipped = ROOT / "benchmarks" / "checkpoints" / "pusht_keypoints" / "pam_seed0"
    recipe = Recipe(4, 128, 4, 256, 3e-4, 500, 150.0)
    job = bench.Job(
        "zero_lead", 0, recipe, ("runs",), tmp_path / "pam_seed0", steps=6285, save_freq=419, ddpm=True
    )
    seen = []
    monkeypatch.setattr(bench, "train", lambda *a: pytest.fail("--from-shipped must not train"))
    monkeypatch.setattr(
        bench,
        "evaluate",
        lambda checkpoint, out, flags, args, log: (
            seen.append((checkpoint, out.parent.name, flags)) or {"avg_max_reward": 0.9}
        ),
    )
    args = argparse.Namespace(
        eval_lead=0.125,
        eval_episodes=50,
        eval_seed=100000,
        eval_episode_length=None,
        from_shipped=True,
        eval_during_training=False,
        results=tmp_path / "results.json",
        sketch_error=True,
        pilot=False,
    )
    write_json(
        args.results, {"runs": {"pam": {"0": {"meta": {"steps": 6285, "train_wall_s": {"6285": 9.0}}}}}}
    )
    assert list(bench.run_job(job, args, {})) == ["6285"]
    assert [(c, o) for c, o, _ in seen] == [
        (shipped, "ddim16_lead0_ep50_seed100000"),
        (shipped, "ddpm100_lead0_ep50_seed100000"),
    ]
    assert all("--policy.sketch_lead=0.0" in f for _, _, f in seen)
    meta = read_json(args.results)["runs"]["zero_lead"]["0"]["meta"]
    assert meta["source"] == "benchmarks/checkpoints/pusht_keypoints/pam_seed0" and meta["train_wall_s"] == {
        "6285": 9.0
    }
    with pytest.raises(SystemExit, match="not step 100"):
        bench.run_job(
            bench.Job("zero_lead", 0, recipe, ("runs",), tmp_path / "pam_seed0", 100, 50, True), args, {}
        )


def test_ship_keeps_one_copy_of_the_packaged_run_and_links_to_it(tmp_path, monkeypatch):
    """The packaged run's files live inside the package; SHIP_DIR/<arm>_seed<s> is a relative link to them,
    so the reproduce commands keep their path. Shipping again replaces both."""
    import lerobot_pam.checkpoints as packaged

    monkeypatch.setattr(bench, "SHIP_DIR", tmp_path / "shipped")
    monkeypatch.setattr(bench, "REPO", tmp_path)
    monkeypatch.setattr(packaged, "HERE", tmp_path / "package")
    job = bench.Job(
        "pam", 0, Recipe(), ("runs",), tmp_path / "runs" / "pam_seed0", steps=4, save_freq=2, ddpm=False
    )
    monkeypatch.setattr(bench, "make_jobs", lambda args, split: [job])

    exports = [0]

    def fake_ship_run(job, args, results):
        dest = bench.SHIP_DIR / f"{job.arm}_seed{job.seed}"
        if dest.is_symlink():
            dest.unlink()
        dest.mkdir(parents=True)
        exports[0] += 1
        (dest / "model.safetensors").write_text(f"weights {exports[0]}")
        return dest

    monkeypatch.setattr(bench, "ship_run", fake_ship_run)
    args = argparse.Namespace(results=tmp_path / "results.json")
    for version in (1, 2):
        bench.ship(args, {})
        link = tmp_path / "shipped" / "pam_seed0"
        inside = tmp_path / "package" / packaged.CONVERGED_PUSHT
        assert link.is_symlink() and not inside.is_symlink() and link.resolve() == inside.resolve()
        assert not Path(os.readlink(link)).is_absolute()
        assert (link / "model.safetensors").read_text() == f"weights {version}"
