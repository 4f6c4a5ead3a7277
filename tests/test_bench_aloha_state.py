"""benchmarks/bench_aloha_state.py --ship: the arms' final checkpoints, exported, with their commands."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pytest
from drivers import load_driver, save_like_lerobot

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))  # the driver imports the harness and bench_aloha
sys.path.insert(0, str(ROOT / "tests"))


bench = load_driver("bench_aloha_state")


def test_ship_exports_each_arm_with_the_commands_it_ran_and_its_episodes(tmp_path, monkeypatch):
    from harness.runs import BIN
    from test_export import trained_checkpoint

    from lerobot_pam.modeling_pam import PamPolicy

    monkeypatch.setattr(bench, "REPO", tmp_path)
    work = tmp_path / "bench_runs" / "aloha_state_transfer_cube"
    trained_checkpoint(work / "pam" / "checkpoints" / "000040" / "pretrained_model")
    (work / "pam.train.log").write_text(
        f"\n$ {BIN}/lerobot-train --output_dir={work / 'pam'} --steps=40\nlog\n"
        f"$ {BIN}/lerobot-train --resume=true\n"
    )
    results = tmp_path / "results.json"
    results.write_text(
        json.dumps(
            {
                "pilot": {"chosen": {"repeat": 10, "steps": 40}},
                "protocol": {"cpu": "AMD EPYC", "cpu_budget": "1 torch thread(s) per run, arms side by side"},
                "arms": {
                    "pam": {
                        "checkpoint": "bench_runs/aloha_state_transfer_cube/pam/checkpoints/000040/pretrained_model",
                        "pc_success": 50.0,
                        "wilson95": [0.1, 0.9],
                        "n_episodes": 2,
                        "first_seed": 100000,
                        "successes": [True, False],
                        "max_rewards": [4.0, 1.0],
                        "curve": {},
                    }
                },
            }
        )
    )
    args = argparse.Namespace(
        results=results,
        task="transfer_cube",
        obs_type="state",
        repeat=None,
        work_dir=work,
        interpolation="linear",
        episode_seconds=8,
        eval_batch=10,
        arms="pam,action_only",
        ship_name=None,
        device="cpu",
    )
    bench.ship(args)

    dest = tmp_path / "benchmarks" / "checkpoints" / "aloha_state_transfer_cube" / "pam_k10"
    assert PamPolicy.from_pretrained(dest).average is None
    reproduce = json.loads((dest / "reproduce.json").read_text())
    assert (
        reproduce["train_command"]
        == "lerobot-train --output_dir=bench_runs/aloha_state_transfer_cube/pam --steps=40"
    )
    command = reproduce["eval_command"]
    assert command.startswith(
        "lerobot-eval --policy.path=benchmarks/checkpoints/aloha_state_transfer_cube/pam_k10 "
    )
    for flag in (
        "--env.type=aloha_state",
        "--env.action_repeat=10",
        "--env.episode_length=40",
        "--seed=100000",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
    ):
        assert flag in command
    assert reproduce["expected"]["successes"] == [True, False]
    use_amp = json.loads((dest / "config.json").read_text())["use_amp"]
    assert (
        reproduce["measured_on"] == f"AMD EPYC, OMP_NUM_THREADS=1, {'bf16 autocast' if use_amp else 'fp32'}"
    )


def test_measured_on_names_the_cpu_the_threads_and_the_precision():
    from harness.ship import measured_on

    assert (
        measured_on({"cpu": "Intel Xeon", "threads": 2}, True)
        == "Intel Xeon, OMP_NUM_THREADS=2, bf16 autocast"
    )
    old_run = {
        "cpu": None,
        "cpu_budget": "1 torch thread(s) per run, arms side by side, on a 2-core shared CPU VM",
    }
    assert measured_on(old_run, False) == "a CPU not recorded, OMP_NUM_THREADS=1, fp32"
    on_gpu = {
        "cpu": "AMD EPYC",
        "threads": None,
        "cpu_budget": "--device cuda, arms side by side, 2 jobs at once",
    }
    assert measured_on(on_gpu, False) == "AMD EPYC, --device cuda, arms side by side, 2 jobs at once, fp32"


def test_start_command_is_the_last_fresh_start_of_the_log(tmp_path):
    log = tmp_path / "x.log"
    log.write_text("no commands here\n")
    with pytest.raises(SystemExit, match="records no command that starts a run"):
        bench.start_command(log)
    log.write_text(
        "$ lerobot-pam-train --policy.num_control_points=4 --steps=10\nkilled before a checkpoint\n"
        "$ lerobot-pam-train --policy.num_control_points=12 --steps=10\n...\n"
        "$ lerobot-pam-train --config_path=run/checkpoints/last/pretrained_model/train_config.json --resume=true\n"
    )
    assert bench.start_command(log) == ["lerobot-pam-train", "--policy.num_control_points=12", "--steps=10"]


SHIPPED_ALOHA = sorted((ROOT / "benchmarks" / "checkpoints").glob("aloha_*/*_k*"))


@pytest.mark.parametrize("folder", SHIPPED_ALOHA, ids=[f"{p.parent.name}/{p.name}" for p in SHIPPED_ALOHA])
def test_shipped_aloha_checkpoints_are_the_benchmark_rows_and_name_their_training(folder):
    """Each shipped state or camera checkpoint: its results file is benchmarks/results/<its folder>.json."""
    reproduce = json.loads((folder / "reproduce.json").read_text())
    arm = folder.name.rsplit("_k", 1)[0]
    results = json.loads((ROOT / "benchmarks" / "results" / f"{folder.parent.name}.json").read_text())
    row = results["arms"][arm]
    expected = reproduce["expected"]
    assert (expected["successes"], expected["max_rewards"]) == (row["successes"], row["max_rewards"])
    assert f"--policy.path={folder.relative_to(ROOT)}" in reproduce["eval_command"]
    config = json.loads((folder / "config.json").read_text())
    from harness.ship import measured_on

    assert reproduce["measured_on"] == measured_on(results["protocol"], config["use_amp"])  # threads: one
    assert "OMP_NUM_THREADS=1" in reproduce["measured_on"]
    train = reproduce["train_command"]
    assert f"--policy.num_control_points={config['num_control_points']}" in train
    assert ("--policy.use_sketch=false" in train) == (not config["use_sketch"]) == (arm == "action_only")


def test_an_evaluation_on_other_episodes_is_not_reused_and_its_record_has_a_wilson_interval(tmp_path):
    from harness.evals import finished_eval, success_record, success_summary
    from harness.results import write_json

    assert finished_eval(tmp_path, 2) is None
    metrics = {"successes": [True, False], "max_rewards": [4.0, 1.0]}
    write_json(tmp_path / "eval_info.json", {"per_task": [{"metrics": metrics}]})
    with pytest.raises(SystemExit, match="holds an evaluation on 2 episodes, not 3"):
        finished_eval(tmp_path, 3)
    record = success_record(finished_eval(tmp_path, 2), first_seed=100000)
    assert (record["pc_success"], record["avg_max_reward"], record["first_seed"]) == (50.0, 2.5, 100000)
    assert record["wilson95"][0] < 0.5 < record["wilson95"][1]
    assert "first_seed" not in success_summary(record)


def test_training_resumes_from_the_last_checkpoint_else_starts_afresh(tmp_path, monkeypatch):
    import harness.runs as runs

    commands = []
    monkeypatch.setattr(runs, "run_logged", lambda cmd, log, threads: commands.append(cmd))
    run = tmp_path / "pam"
    (run / "stale").mkdir(parents=True)  # killed before its first checkpoint
    final = runs.train_resumable(run, 10, "train", ["train", "--fresh"], tmp_path / "log", 1)
    assert commands == [["train", "--fresh"]] and not run.exists()
    config = run / "checkpoints" / "000004" / "pretrained_model" / "train_config.json"
    config.parent.mkdir(parents=True)
    config.write_text("{}")
    (run / "checkpoints" / "last").symlink_to("000004")
    runs.train_resumable(run, 10, "train", ["train", "--fresh"], tmp_path / "log", 1)
    assert commands[-1][0] == "train" and "--resume=true" in commands[-1]
    final.mkdir(parents=True)
    runs.train_resumable(run, 10, "train", ["train", "--fresh"], tmp_path / "log", 1)
    assert len(commands) == 2  # done: nothing run


def test_camera_mode_records_trains_and_evaluates_through_the_camera_env(tmp_path, monkeypatch):
    """--obs-type camera: the recorder's camera frames at --image-size, the image encoder's flags, the eval
    env's matching observation, both arms in the pilot, and its own work dir and results."""
    monkeypatch.setattr(sys, "argv", ["bench_aloha_state.py", "--obs-type=camera"])
    args = bench.parse_args()
    assert (args.repeats, args.pilot_arms) == ([10], ["pam", "action_only"])
    assert args.pilot_budgets == [4000, 8000]  # 8,000 camera steps side by side fill about 3 h
    assert args.work_dir.name == "aloha_camera_transfer_cube"
    assert args.results.name == "aloha_camera_transfer_cube.json"
    assert bench.repo_id(args, 10) == "local/aloha_camera_transfer_cube_k10"
    flags = bench.policy_flags(args, 12)
    for flag in (
        "--policy.n_obs_steps=1",
        "--policy.crop_shape=[88,120]",
        "--policy.vision_backbone_width=32",
    ):
        assert flag in flags
    command = bench.eval_command("lerobot-eval", "ckpt", "out", args, 10, 50, 100000)
    for flag in (
        "--env.obs_type=pixels_agent_pos",
        "--env.observation_height=96",
        "--env.observation_width=128",
    ):
        assert flag in command
    recorded = []

    def fake_recording(root, wanted, cmd, message, log, threads):
        recorded.append((wanted, cmd))
        return wanted

    monkeypatch.setattr(bench, "ensure_recording", fake_recording)
    args.work_dir = tmp_path
    bench.ensure_data(args, 10)
    wanted, cmd = recorded[0]
    assert wanted["obs_type"] == "camera" and wanted["image_size"] == [96, 128]
    assert "--obs-type=camera" in cmd and "--image-size=96x128" in cmd

    monkeypatch.setattr(sys, "argv", ["bench_aloha_state.py"])  # object state: as the sweep ran it
    state = bench.parse_args()
    assert (state.repeats, state.pilot_arms, state.work_dir.name, state.pilot_budgets) == (
        [5, 10],
        ["action_only"],
        "aloha_state_transfer_cube",
        [4000, 8000, 16000],
    )
    assert not any("obs_type" in flag for flag in bench.eval_command("e", "c", "o", state, 5, 2, 0))
    assert (
        bench.pilot_name("action_only", 5, 4000) == "k5_s4000"
        and bench.pilot_name("pam", 5, 4000) == "pam_k5_s4000"
    )


def test_camera_mode_refuses_a_crop_larger_than_the_frame(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["bench_aloha_state.py", "--obs-type=camera", "--crop=100x120"])
    with pytest.raises(SystemExit):
        bench.parse_args()
    assert "--crop 100x120 does not fit --image-size 96x128" in capsys.readouterr().err


def test_the_gpu_command_trains_and_evaluates_on_the_device_in_bf16_and_the_cpu_command_is_unchanged(
    monkeypatch,
):
    """--device cuda (BENCHMARKS.md's GPU command): both the training and the evaluation name the device,
    autocast defaults on in bf16 (not CUDA's fp16 default), and the dataloader workers follow the flag; the
    default keeps the CPU runs' commands as they ran (a pilot run is adopted only on an identical command)."""
    monkeypatch.setattr(sys, "argv", ["bench_aloha_state.py", "--obs-type=camera"])
    cpu = bench.parse_args()
    cpu_train = bench.train_command(cpu, "pam", "pam", 10, 4000, 12)
    assert "--policy.device=cpu" in cpu_train and "--num_workers=0" in cpu_train
    assert not any(flag.startswith("--policy.amp_dtype") for flag in cpu_train)
    monkeypatch.setattr(
        sys, "argv", ["bench_aloha_state.py", "--obs-type=camera", "--device=cuda", "--num-workers=4"]
    )
    gpu = bench.parse_args()
    train = bench.train_command(gpu, "pam", "pam", 10, 4000, 12)
    for flag in (
        "--policy.device=cuda",
        "--policy.use_amp=true",
        "--policy.amp_dtype=bfloat16",
        "--num_workers=4",
    ):
        assert flag in train
    assert "--policy.device=cuda" in bench.eval_command("lerobot-eval", "c", "o", gpu, 10, 50, 100000)
    assert [f for f in train if "device" not in f and "amp" not in f and "workers" not in f] == [
        f for f in cpu_train if "device" not in f and "amp" not in f and "workers" not in f
    ]


def test_a_second_driver_on_the_same_work_dir_is_refused_naming_the_flag(tmp_path, monkeypatch):
    """Two drivers on one work dir would start two trainers on the same run: the second exits, naming
    --work-dir, before it records or trains anything."""
    from harness.runs import lock_out_dir

    held = lock_out_dir(tmp_path, "bench_aloha_state.py", "--work-dir")
    monkeypatch.setattr(
        sys, "argv", ["bench_aloha_state.py", f"--work-dir={tmp_path}", "--repeat=10", "--steps=40"]
    )
    monkeypatch.setattr(
        bench, "ensure_data", lambda *a, **k: pytest.fail("recorded while another driver ran")
    )
    with pytest.raises(
        SystemExit, match="Another bench_aloha_state.py is running on .*pass another --work-dir"
    ):
        bench.run(bench.parse_args())
    held.close()


def test_training_time_is_read_at_checkpoints_between_log_lines(tmp_path):
    """A budget cell checkpoints every 1,180 steps and logs every 200; its last 100 steps log no line."""
    from harness.train_log import train_seconds

    lines = ["$ lerobot-pam-train --steps=590 --log_freq=200"]
    lines += [f"INFO step:{200 * i} updt_s:{0.1 * i:.1f} data_s:0.0" for i in (1, 2)]  # 0.1 then 0.2 s a step
    lines += ["Checkpoint policy after step 590"]
    log = tmp_path / "train.log"
    log.write_text("\n".join(lines) + "\n")
    found = train_seconds(log, [200, 300, 400, 590])
    assert found == {200: 20.0, 300: 40.0, 400: 60.0, 590: 60.0 + 190 * 0.2}
    with pytest.raises(ValueError, match=r"no interval holding steps \[700\]"):
        train_seconds(log, [700])


def test_an_arm_evaluates_its_saved_checkpoints_on_the_core_the_other_arm_freed(tmp_path, monkeypatch):
    import threading
    import time

    from harness.evals import success_record

    monkeypatch.setattr(bench, "POLL_S", 0.01)
    monkeypatch.setattr(bench, "train_seconds", lambda log, steps: {s: float(s) for s in steps})
    lock, busy, peak = threading.Lock(), [0], [0]  # trainings and evaluations running at once
    evaluated: list[tuple[str, bool]] = []  # (evaluation folder, while PAM trained)
    pam_training, action_only_trained = threading.Event(), threading.Event()
    action_only_training = threading.Event()  # its core held: real checkpoints come minutes after both start

    def holding_a_core(work):
        with lock:
            busy[0] += 1
            peak[0] = max(peak[0], busy[0])
        try:
            return work()
        finally:
            with lock:
                busy[0] -= 1

    def train(args, name, arm, repeat, steps, num_control_points):
        def run():
            if arm == "pam":  # a loaded machine may start action-only's thread late: its core still untaken
                action_only_training.wait(20)
            for step in (100, 200, 300, 400, 500):
                model = save_like_lerobot(args.work_dir / arm / "checkpoints", step)
                if arm == "pam" and step == 300:  # 100 to 300 are complete: wait for their early evaluation
                    deadline = time.time() + 20
                    while len([o for o, early in evaluated if early]) < 3 and time.time() < deadline:
                        time.sleep(0.01)
            return model

        (pam_training if arm == "pam" else action_only_training).set()
        try:
            return holding_a_core(run)
        finally:
            (pam_training.clear if arm == "pam" else action_only_trained.set)()

    def evaluate(args, repeat, run, checkpoint, out, episodes, seed):
        if out not in [o for o, _ in evaluated]:  # bench_aloha_state skips a finished evaluation
            assert checkpoint.parent.name in out or "final" in out
            early = pam_training.is_set() and out.startswith("pam/")
            assert action_only_trained.is_set() or not early, "an early evaluation took a training's core"
            evaluated.append((out, early))
            holding_a_core(lambda: time.sleep(0.05))
        metrics = {"successes": [True, False], "max_rewards": [4.0, 2.0]}
        return success_record({"per_task": [{"metrics": metrics}]}, seed)

    monkeypatch.setattr(bench, "train", train)
    monkeypatch.setattr(bench, "evaluate", evaluate)
    args = argparse.Namespace(
        work_dir=tmp_path,
        results=tmp_path / "results.json",
        checkpoints=5,
        curve_episodes=2,
        eval_episodes=2,
        eval_seed=100000,
        extra_eval_episodes=2,
        extra_eval_seed=300000,
        heldout_episodes=0,
        jobs=0,
        arms="pam,action_only",
    )
    cores = threading.BoundedSemaphore(2)
    with bench.ThreadPoolExecutor(max_workers=2) as pool:
        runs = [pool.submit(bench.run_arm, arm, args, 10, 500, 12, cores) for arm in ("pam", "action_only")]
        results = dict(zip(("pam", "action_only"), (run.result(timeout=60) for run in runs)))
    early = [out for out, while_training in evaluated if while_training]
    # on action-only's core, once LeRobot's `last` named each (400 too if a poll caught it before 500)
    assert early[:3] == ["pam/000100_n2", "pam/000200_n2", "pam/000300_n2"]
    assert set(early) <= {"pam/000100_n2", "pam/000200_n2", "pam/000300_n2", "pam/000400_n2"}
    assert peak[0] == 2  # never more runs than cores
    outs = [out for out, _ in evaluated]
    assert len(outs) == len(set(outs)) == 2 * (4 + 2)  # each curve checkpoint, final and extra, once
    assert list(results["pam"]["curve"]) == ["100", "200", "300", "400", "500"]
    assert results["pam"]["extra_eval"]["first_seed"] == 300000
    assert json.loads(args.results.read_text())["arms"].keys() == {"pam", "action_only"}


def test_the_pilot_stops_at_the_first_budget_where_an_arm_reaches_the_target(tmp_path, monkeypatch):
    from harness.evals import success_record

    trained = []

    def train(args, name, arm, repeat, steps, num_control_points):
        trained.append(name)
        return tmp_path / name

    def evaluate(args, repeat, run, checkpoint, out, episodes, seed):
        solved = run == "pilot_k10_s200"  # only action-only at k = 10 after 200 steps
        metrics = {"successes": [solved, solved], "max_rewards": [4.0, 4.0]}
        return success_record({"per_task": [{"metrics": metrics}]}, seed)

    monkeypatch.setattr(bench, "train", train)
    monkeypatch.setattr(bench, "evaluate", evaluate)
    monkeypatch.setattr(bench, "control_points", lambda args, audit: 12)
    args = argparse.Namespace(
        results=tmp_path / "results.json",
        repeats=[5, 10],
        pilot_arms=["pam", "action_only"],
        pilot_budgets=[100, 200, 400],
        pilot_episodes=2,
        pilot_seed=200000,
        parallel=2,
        target=0.5,
    )
    chosen = bench.pilot(args, {5: {}, 10: {}})
    assert (chosen["repeat"], chosen["steps"], chosen["reached_target"]) == (10, 200, True)
    assert not [name for name in trained if name.endswith("_s400")]  # stopped at the budget that reached it
    assert len(json.loads(args.results.read_text())["pilot"]["runs"]) == 2 * 2 * 2  # budgets x k x arms


def test_the_pilots_run_at_the_chosen_budget_is_the_arms_run_when_its_command_matches(tmp_path, monkeypatch):
    """The camera pilot trains both arms as the final runs would (same flags, budget, seed, side by side):
    the final arm takes the pilot's checkpoints (hard links) and log instead of training them again."""
    import shutil

    monkeypatch.setattr(sys, "argv", ["bench_aloha_state.py", "--obs-type=camera", f"--work-dir={tmp_path}"])
    args = bench.parse_args()
    args.results = tmp_path / "results.json"
    name = f"pilot_{bench.pilot_name('pam', 10, 4000)}"
    weights = tmp_path / name / "checkpoints" / "004000" / "pretrained_model" / "model.safetensors"
    weights.parent.mkdir(parents=True)
    weights.write_text("weights")
    (tmp_path / name / "checkpoints" / "last").symlink_to("004000")
    log = tmp_path / f"{name}.train.log"

    def logged(cmd: list[str]) -> None:
        log.write_text(f"\n$ {' '.join(cmd)}\nINFO step:400 updt_s:1.3 data_s:0.0\n")

    logged(bench.train_command(args, name, "pam", 10, 4000, 12))
    assert bench.adopt_pilot_run(args, "pam", 10, 3000, 12) is None  # another budget: no such pilot run
    assert bench.adopt_pilot_run(args, "pam", 10, 4000, 4) is None  # another M: another command
    assert not (tmp_path / "pam").exists()
    assert bench.adopt_pilot_run(args, "pam", 10, 4000, 12) == name
    adopted = tmp_path / "pam" / "checkpoints" / "004000" / "pretrained_model" / "model.safetensors"
    assert (
        adopted.samefile(weights) and (tmp_path / "pam" / "checkpoints" / "last").resolve().name == "004000"
    )
    assert (tmp_path / "pam.train.log").read_text() == log.read_text()
    assert json.loads(args.results.read_text())["adopted_pilot_runs"] == {"pam": name}
    assert bench.adopt_pilot_run(args, "pam", 10, 4000, 12) is None  # once: the arm's run is there now
    shutil.rmtree(tmp_path / "pam")
    (tmp_path / "pam.train.log").unlink()
    args.seed = 7  # a pilot trained with another seed is not the arm's run
    logged(bench.train_command(args, name, "pam", 10, 4000, 12))
    args.seed = 1000
    assert bench.adopt_pilot_run(args, "pam", 10, 4000, 12) is None and not (tmp_path / "pam").exists()
