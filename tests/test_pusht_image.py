"""The image Push-T CPU recipe and its driver (issue 35): the recipe parses and builds a PAM on the
pixel features, the pilot and main runs are the recipe's command, and the report reads the results."""

from __future__ import annotations

import json
import sys
import types
from pathlib import Path

import draccus
import pytest
from drivers import load_driver, save_like_lerobot

import lerobot_policy_pam  # noqa: F401 (registers --policy.type=pam)
from lerobot_pam.recipes import recipe_path

ROOT = Path(__file__).resolve().parents[1]
RECIPE = "pusht_image_cpu"


driver = load_driver("pusht_image")


def _parse(*args: str):
    from lerobot.configs.train import TrainPipelineConfig

    return draccus.parse(config_class=TrainPipelineConfig, config_path=recipe_path(RECIPE), args=list(args))


def test_the_recipe_parses_with_the_cpu_encoder():
    cfg = _parse("--policy.use_amp=false")
    policy = cfg.policy
    assert policy.type == "pam" and policy.use_sketch
    assert (policy.n_obs_steps, policy.resize_shape, policy.crop_shape) == (1, (64, 64), (56, 56))
    assert (policy.vision_backbone_width, policy.vision_backbone_stages) == (32, 4)
    assert (policy.n_layers, policy.dim_model, policy.n_heads) == (4, 128, 4)
    assert cfg.batch_size == 64 and cfg.num_workers == 0 and cfg.env is None
    assert cfg.dataset.root == "data/pusht" and cfg.dataset.episodes is None  # all 206


def test_the_recipe_builds_a_pam_on_the_pixel_features():
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from lerobot_pam.configuration_pam import PamConfig
    from lerobot_pam.datasets import EMBEDDED_REPO_IDS, PIXELS, embedded_dataset_root

    spec = driver.recipe()["policy"]
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in spec.items() if k != "type"}
    meta = LeRobotDatasetMetadata(EMBEDDED_REPO_IDS[PIXELS], root=embedded_dataset_root(PIXELS))
    policy = make_policy(PamConfig(**fields), ds_meta=meta)
    encoder = policy.model.encoder.rgb_encoders[0]
    assert encoder.backbone[0].out_channels == 32
    assert sum(p.numel() for p in encoder.parameters()) < 3e6  # a quarter of ResNet18's 11.2 M


def _args(**overrides):
    base = dict(pilot=False, candidates=list(driver.CANDIDATES), pilot_steps=1500, pilot_save_freq=750,
                arms=["pam", "action_only"], seed=0, out=Path("/tmp/x"), steps=None, save_freq=None, candidate=None,
                continue_shipped=False, lr=1e-4, warmup=100)  # fmt: skip
    return types.SimpleNamespace(**{**base, **overrides})


def test_the_pilot_runs_each_candidate_for_both_arms_with_its_flags():
    runs = driver.plan(_args(pilot=True))
    assert len(runs) == 2 * len(driver.CANDIDATES)
    obs2 = [r for r in runs if "w32_64px_obs2" in r["key"]]
    assert [r["arm"] for r in obs2] == ["pam", "action_only"]
    assert "--policy.n_obs_steps=2" in obs2[0]["flags"] and "--steps=1500" in obs2[0]["flags"]
    command = driver.train_command("lerobot-pam-train", "action_only", Path("o"), obs2[1]["flags"])
    assert command[:4] == [
        "lerobot-pam-train",
        f"--config_path={driver.RECIPE}",
        "--policy.use_amp=auto",
        "--policy.use_sketch=false",
    ]


def test_the_main_runs_are_the_recipe_as_shipped():
    runs = driver.plan(_args())
    assert [r["arm"] for r in runs] == ["pam", "action_only"]
    assert all(r["flags"] == [] and r["steps"] == driver.recipe()["steps"] for r in runs)
    assert driver.plan(_args(seed=1))[0]["flags"] == ["--seed=1"]


def test_a_longer_main_run_is_its_own_run_with_its_own_cosine(monkeypatch, capsys):
    spec = driver.recipe()
    longer = spec["steps"] + 8000
    (pam, _) = driver.plan(_args(steps=longer))
    assert pam["steps"] == longer and pam["flags"] == [
        f"--steps={longer}",
        f"--save_freq={spec['save_freq']}",
    ]
    assert pam["key"].startswith(
        f"main/{longer}steps_b{spec['batch_size']}/"
    )  # beside the recipe's, not over it
    assert driver.plan(_args(steps=spec["steps"]))[0]["key"] == driver.plan(_args())[0]["key"]
    for argv, message in (
        (["--pilot", "--steps", "100"], "pilot-steps"),
        (["--steps", "0"], "positive"),
        (["--ship", "--steps", "20000"], "pusht_image_cpu.json"),
    ):
        monkeypatch.setattr(sys, "argv", ["pusht_image.py", *argv])
        with pytest.raises(SystemExit):
            driver.parse_args()
        assert message in capsys.readouterr().err


def test_a_candidate_encoders_main_run_is_its_own_run_on_the_recipe_and_never_ships(monkeypatch, capsys):
    spec = driver.recipe()
    (pam, ao) = driver.plan(_args(candidate="w32_96px_obs1", steps=12000))
    assert pam["key"].startswith(f"main/w32_96px_obs1_12000steps_b{spec['batch_size']}/")
    assert pam["flags"] == [
        *driver.CANDIDATES["w32_96px_obs1"],
        "--steps=12000",
        f"--save_freq={spec['save_freq']}",
    ]
    policy = _parse("--policy.use_amp=false", *pam["flags"]).policy
    assert (policy.resize_shape, policy.crop_shape) == (None, (84, 84))  # the native 96 x 96 frames
    assert policy.vision_backbone_width == 32 and policy.n_obs_steps == 1  # the rest is the recipe's
    recipe_run = {"arm": "pam", "train_wall_s": 1.0}
    records = {pam["key"]: recipe_run, driver.plan(_args())[0]["key"]: recipe_run}
    monkeypatch.setattr(driver, "load_results", lambda path: {"runs": records})
    assert list(driver.main_records(_args(results=None))) == [driver.plan(_args())[0]["key"]]
    for argv, message in (
        (["--candidate", "resnet152"], "unknown"),
        (["--candidate", "w32_96px_obs1", "--ship"], "only the recipe ships"),
        (["--candidate", "w32_96px_obs1", "--pilot"], "--candidates"),
    ):
        monkeypatch.setattr(sys, "argv", ["pusht_image.py", *argv])
        with pytest.raises(SystemExit):
            driver.parse_args()
        assert message in capsys.readouterr().err


def test_a_continued_run_trains_on_from_each_arms_shipped_checkpoint_under_its_own_cosine(
    monkeypatch, capsys
):
    (pam, ao) = driver.plan(_args(continue_shipped=True, steps=4000, lr=5e-5, warmup=50))
    assert pam["key"].startswith("main/continued_4000steps_b64_lr5e-05/") and pam["key"].endswith(
        "/seed0/pam"
    )
    for run in (pam, ao):
        shipped = driver.ship_dir(run["arm"])
        assert run["flags"] == [
            "--steps=4000",
            f"--save_freq={driver.recipe()['save_freq']}",
            f"--policy.path={shipped.relative_to(driver.REPO)}",  # each arm from its own checkpoint
            "--policy.use_ema=true",
            "--policy.optimizer_lr=5e-05",
            "--policy.scheduler_warmup_steps=50",
        ]
        assert run["continues"] == json.loads((shipped / "reproduce.json").read_text())["run"]
    assert not driver.main_records(_args(results=driver.RESULTS)).keys() & {
        pam["key"],
        ao["key"],
    }  # never ships
    (pam,) = driver.plan(_args(continue_shipped=True, steps=4000, arms=["pam"], candidate="w32_96px_obs1"))
    assert pam["key"].startswith("main/continued_w32_96px_obs1_4000steps_b64_lr0.0001/")
    assert pam["flags"][:2] == driver.CANDIDATES["w32_96px_obs1"]  # its input, on the shipped weights
    assert f"--policy.path={driver.ship_dir('pam').relative_to(driver.REPO)}" in pam["flags"]
    for argv in (
        ["--continue-shipped"],
        ["--continue-shipped", "--steps", "10", "--ship"],
        ["--continue-shipped", "--steps", "10", "--pilot"],
    ):
        monkeypatch.setattr(sys, "argv", ["pusht_image.py", *argv])
        with pytest.raises(SystemExit):
            driver.parse_args()
        assert "--continue-shipped" in capsys.readouterr().err


def test_the_report_pairs_a_continued_run_with_the_run_it_continues_and_leaves_it_off_the_figure():
    start = "main/20000steps_b64/avx2_fp32/seed0/pam"
    continued = {**_run("pam", [0.6, 0.7], [30, 60], [0.75]), "continues": start}
    runs = {
        start: _run("pam", [0.5, 0.6], [60, 120], [0.65]),
        "main/continued_4000steps_b64_lr0.0001/avx2_fp32/seed0/pam": continued,
    }
    ((label, arm, coverage, _, _),) = driver.continued_rows(runs)
    assert label == "main/continued_4000steps_b64_lr0.0001 − main/20000steps_b64" and arm == "PAM"
    assert coverage.startswith("+0.100")
    assert driver.continued_rows({start: runs[start]}) == []  # nothing continued, no row


def test_evaluation_uses_the_pixel_env():
    command = driver.eval_command(Path("ckpt"), Path("out"), 50, 100000, 50)
    assert "--env.obs_type=pixels_agent_pos" in command and "--seed=100000" in command


def _run(arm: str, coverages: list[float], minutes: list[float], final: list[float] | None = None) -> dict:
    def record(coverage: float, n: int) -> dict:
        return {"avg_max_reward": coverage, "pc_success": 50.0, "n": n, "max_rewards": [coverage] * n,
                "successes": [i % 2 == 0 for i in range(n)], "eval_s": 60.0, "first_env_seed": 100000}  # fmt: skip

    run = {
        "arm": arm, "cpu": "Test CPU", "cpu_tag": "avx2", "precision": "fp32", "threads": 1, "parallel": 2,
        "steps": 1000 * len(coverages), "train_wall_s": 60.0 * minutes[-1],
        "checkpoints": {str(1000 * (i + 1)): {"train_wall_s": 60.0 * m, **record(c, 4)}
                        for i, (c, m) in enumerate(zip(coverages, minutes))},
    }  # fmt: skip
    if final is not None:
        run["final"] = record(final[0], 8)
    return run


def test_time_to_a_target_is_the_first_checkpoint_past_it():
    run = _run("pam", [0.4, 0.65, 0.62, 0.75], [30, 60, 90, 120])
    assert driver.time_to(run, 0.6) == 60 and driver.time_to(run, 0.7) == 120
    assert driver.time_to(run, 0.8) is None


def test_the_report_pairs_the_arms_on_the_final_evaluation(tmp_path):
    from harness.results import write_json

    key = "main/16000steps_b64/avx2_fp32/seed0"
    runs = {f"{key}/pam": _run("pam", [0.5, 0.72], [60, 120], [0.7]),
            f"{key}/action_only": _run("action_only", [0.5, 0.6], [40, 80], [0.6])}  # fmt: skip
    rows = driver.paired_rows(runs)
    assert len(rows) == 1 and rows[0][1] == "8 (final)" and rows[0][2].startswith("+0.100")
    results = tmp_path / "pusht_image.json"
    write_json(results, {"runs": runs})
    driver.report(results)
    assert results.with_suffix(".png").exists()


def test_before_both_finals_the_report_pairs_the_arms_at_the_last_step_both_evaluated():
    key = "main/16000steps_b64/avx2_fp32/seed0"
    runs = {f"{key}/pam": _run("pam", [0.3, 0.5, 0.9], [30, 60, 90], [0.7]),  # trained and evaluated
            f"{key}/action_only": _run("action_only", [0.2, 0.4], [20, 40])}  # still training  # fmt: skip
    ((_, which, coverage, _, _),) = driver.paired_rows(runs)
    assert which == "4 (step 2,000)" and coverage.startswith("+0.100")  # 0.5 - 0.4, not the 0.9 of 3,000


def test_an_unknown_candidate_is_refused(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["pusht_image.py", "--pilot", "--candidates", "resnet152"])
    with pytest.raises(SystemExit):
        driver.parse_args()


def _main_args(tmp_path, **overrides):
    base = dict(pilot=False, arms=["pam", "action_only"], seed=0, out=tmp_path / "runs", eval_batch=50,
                results=tmp_path / "pusht_image.json", from_shipped=True, curve_episodes=50, steps=None, save_freq=None,
                candidate=None, continue_shipped=False, lr=1e-4, warmup=100)  # fmt: skip
    return types.SimpleNamespace(**{**base, **overrides})


def test_shipping_before_and_after_the_final_row_and_the_final_from_the_shipped_checkpoint(
    tmp_path, monkeypatch
):
    from harness.results import read_json, write_json

    key = f"main/{driver.recipe_tag()}/avx2_fp32/seed0/pam"
    args = _main_args(tmp_path)
    record = _run("pam", [0.5, 0.72], [60, 120])
    write_json(args.results, {"runs": {key: record}})
    pretrained = (
        args.out / key.replace("/", "_") / "checkpoints" / f"{record['steps']:06d}" / "pretrained_model"
    )
    pretrained.mkdir(parents=True)
    exported = []

    def export_checkpoint(source, dest, reproduce):  # the export itself is tested in test_export.py
        exported.append(source)
        dest.mkdir(parents=True, exist_ok=True)
        (dest / "model.safetensors").write_bytes(b"0" * 1000)
        write_json(dest / driver.REPRODUCE_FILE, reproduce)

    monkeypatch.setattr(driver, "SHIP_DIR", tmp_path / "shipped")
    monkeypatch.setattr(driver, "export_checkpoint", export_checkpoint)
    driver.ship(args)  # trained and on the curve, no final row yet: the weights ship, the row is pending
    reproduce = read_json(tmp_path / "shipped" / "pam" / driver.REPRODUCE_FILE)
    assert exported == [pretrained] and reproduce["run"] == key and reproduce["expected"] is None
    assert f"--policy.path={tmp_path / 'shipped' / 'pam'}" in reproduce["eval_command"]
    assert (
        "--seed=300000" in reproduce["eval_command"] and "--eval.n_episodes=200" in reproduce["eval_command"]
    )
    assert reproduce["train_command"] == (
        f"lerobot-pam-train --config_path={driver.RECIPE} --policy.use_amp=auto --output_dir=outputs/pusht_image/pam"
    )

    # a later session on another machine: the run directory is gone; the final row comes from the shipped export
    import shutil

    shutil.rmtree(args.out)
    evaluated = []

    def evaluate(run, checkpoint, step, episodes, seed, args, threads):
        evaluated.append((checkpoint, step, episodes, seed))
        return {k: (0.71 if k == "avg_max_reward" else v) for k, v in record["checkpoints"]["2000"].items()}

    monkeypatch.setattr(driver, "evaluate", evaluate)
    other_cpu = {"key": f"main/{driver.recipe_tag()}/amx_bf16/seed0/pam", "arm": "pam", "steps": record["steps"],
                 "run_dir": args.out / "elsewhere"}  # fmt: skip
    driver.train_and_evaluate(other_cpu, args, "lerobot-pam-train", 2)
    assert evaluated == [(tmp_path / "shipped" / "pam", record["steps"], 200, 300000)]
    final = read_json(args.results)["runs"][key]["final"]
    assert final["avg_max_reward"] == 0.71 and "shipped checkpoint" in final["evaluated_on"]
    driver.train_and_evaluate(other_cpu, args, "lerobot-pam-train", 2)  # measured once
    assert len(evaluated) == 1
    driver.ship(args)  # the export stays, its reproduce.json gets the row
    reproduce = read_json(tmp_path / "shipped" / "pam" / driver.REPRODUCE_FILE)
    assert len(exported) == 1 and reproduce["expected"]["avg_max_reward"] == 0.71


def test_the_final_from_a_shipped_checkpoint_needs_one(tmp_path, monkeypatch):
    monkeypatch.setattr(driver, "SHIP_DIR", tmp_path / "shipped")
    run = {"key": "k", "arm": "action_only", "steps": 16000, "run_dir": tmp_path / "gone"}
    with pytest.raises(SystemExit, match="no shipped action_only checkpoint.*drop --from-shipped"):
        driver.train_and_evaluate(run, _main_args(tmp_path), "lerobot-pam-train", 2)


def test_a_checkpoint_counts_as_saved_once_lerobots_last_link_names_it_or_a_later_one(tmp_path):
    from harness.early import checkpoint_saved

    checkpoints = tmp_path / "checkpoints"
    assert not checkpoint_saved(tmp_path, 2000)  # nothing on disk yet
    save_like_lerobot(checkpoints, 2000)
    (checkpoints / "004000" / "pretrained_model").mkdir(parents=True)  # being written: `last` still at 2000
    assert checkpoint_saved(tmp_path, 2000) and not checkpoint_saved(tmp_path, 4000)
    (checkpoints / "last").unlink()
    (checkpoints / "last").symlink_to("004000")  # a run resumed from 4000 names it at once
    assert checkpoint_saved(tmp_path, 2000) and checkpoint_saved(tmp_path, 4000)
    assert not checkpoint_saved(tmp_path, 3000)  # never saved: no folder


def test_a_main_run_evaluates_each_saved_checkpoint_while_it_trains_paused_and_records_the_curve_so_far(
    tmp_path, monkeypatch
):
    import threading
    import time
    from contextlib import contextmanager

    import harness.early
    from harness.results import read_json, write_json

    monkeypatch.setattr(harness.early, "POLL_S", 0.01)
    args = _main_args(tmp_path, arms=["pam"], from_shipped=False, parallel=1, steps=400, save_freq=100)
    (run,) = driver.plan(args)
    training, paused_now = threading.Event(), threading.Event()
    events: list[tuple] = []  # what happened, in order
    seen_mid_run: list[dict] = []  # the results file as a session ending mid-run would leave it

    def curve_on_record() -> dict:
        return read_json(args.results, {}).get("runs", {}).get(run["key"], {}).get("checkpoints", {})

    def train_timed(run_dir, steps, command, cli, threads):
        training.set()
        for step in (100, 200, 300, 400):
            save_like_lerobot(run["run_dir"] / "checkpoints", step)
            events.append(("saved", step))
            if step == 300:  # 100 to 300 are complete: wait until all three are on record
                deadline = time.time() + 20
                while len(curve_on_record()) < 3 and time.time() < deadline:
                    time.sleep(0.01)
                seen_mid_run.append(read_json(args.results)["runs"][run["key"]])
        training.clear()

    @contextmanager
    def paused(why, under=None):
        assert under == run["run_dir"] and "evaluating" in why
        paused_now.set()
        try:
            yield [under]
        finally:
            paused_now.clear()

    def evaluate(run_, checkpoint, step, episodes, seed, args_, threads):
        events.append(("evaluated", step, episodes, training.is_set(), paused_now.is_set()))
        return {"avg_max_reward": step / 1000, "pc_success": 0.0, "n": episodes, "max_rewards": [0.1] * episodes,
                "successes": [False] * episodes, "first_env_seed": seed, "eval_s": 1.0}  # fmt: skip

    monkeypatch.setattr(driver, "train_timed", train_timed)
    monkeypatch.setattr(driver, "paused", paused)
    monkeypatch.setattr(driver, "evaluate", evaluate)
    monkeypatch.setattr(driver, "record_checkpoints", lambda run_dir: None)
    monkeypatch.setattr(driver, "run_wall_times", lambda run_dir: {s: 6.0 * s for s in (100, 200, 300, 400)})
    driver.train_and_evaluate(run, args, "lerobot-pam-train", 2)

    early = [e[1] for e in events if e[0] == "evaluated" and e[3]]
    assert early == [100, 200, 300]  # each once LeRobot's `last` named it, with the training paused meanwhile
    assert all(e[4] for e in events if e[0] == "evaluated" and e[3])
    (mid_run,) = seen_mid_run
    assert mid_run["train_wall_s"] is None and list(mid_run["checkpoints"]) == ["100", "200", "300"]
    assert driver.run_rows({run["key"]: mid_run})[0][3:6] == ["300 of 400 (training)", "6.00", "30"]
    shipped_recipe = _main_args(tmp_path / "recipe", arms=["pam"])
    write_json(shipped_recipe.results, {"runs": {f"main/{driver.recipe_tag()}/avx2_fp32/seed0/pam": mid_run}})
    assert driver.main_records(shipped_recipe) == {}  # a run still training is not shipped
    record = read_json(args.results)["runs"][run["key"]]
    assert record["train_wall_s"] == 2400.0 and list(record["checkpoints"]) == ["100", "200", "300", "400"]
    assert record["final"]["n"] == 200


def test_the_report_skips_a_run_with_no_evaluated_checkpoint_yet():
    run = _run("pam", [0.5], [60])
    run["checkpoints"] = {}
    assert driver.run_rows({"main/x/avx2_fp32/seed0/pam": run}) == []


# the recipe's (pusht_image/) and an earlier length's (pusht_image_12000steps/, which the async success table used)
SHIPPED = sorted(path.parent for path in driver.SHIP_DIR.parent.glob("pusht_image*/*/reproduce.json"))


@pytest.mark.parametrize("folder", SHIPPED, ids=[f"{path.parent.name}/{path.name}" for path in SHIPPED])
def test_a_shipped_image_checkpoint_is_its_benchmark_run_small_and_ema_only(folder):
    import json

    from lerobot_pam.modeling_pam import PamPolicy

    reproduce = json.loads((folder / "reproduce.json").read_text())
    record = json.loads(driver.RESULTS.read_text())["runs"][reproduce["run"]]
    assert reproduce["step"] == record["steps"] and record["arm"] == folder.name
    assert f"--policy.path={folder.relative_to(ROOT)}" in reproduce["eval_command"]
    assert "--env.obs_type=pixels_agent_pos" in reproduce["eval_command"]
    # its train command trains its run: another length than the recipe's names its steps
    steps = [] if record["steps"] == driver.recipe()["steps"] else [f"--steps={record['steps']}"]
    train = driver.train_command(
        "lerobot-pam-train", record["arm"], Path("outputs") / "pusht_image" / record["arm"], steps
    )
    assert sorted(reproduce["train_command"].split()) == sorted(driver.as_typed(train).split())
    if reproduce["expected"] is not None:  # measured: the row is the results' final, value for value
        assert reproduce["expected"]["max_rewards"] == record["final"]["max_rewards"]
    assert (folder / "model.safetensors").stat().st_size <= 25e6
    policy = PamPolicy.from_pretrained(folder)
    assert policy.average is None and policy.config.use_sketch == (folder.name == "pam")
    assert (
        policy.config.image_features
        and policy.config.vision_backbone_width == driver.recipe()["policy"]["vision_backbone_width"]
    )


def test_a_second_training_seed_is_named_in_the_report_and_pooled_with_the_first(tmp_path):
    from harness.results import write_json

    cell = "main/20000steps_b64"
    runs = {f"{cell}/avx2_fp32/seed0/pam": _run("pam", [0.5], [60], [0.7]),
            f"{cell}/avx2_fp32/seed0/action_only": _run("action_only", [0.5], [60], [0.6]),
            f"{cell}/avx2_fp32/seed1/pam": {**_run("pam", [0.4], [90], [0.5]), "cpu": "Other CPU"},
            f"{cell}/avx2_fp32/seed1/action_only": _run("action_only", [0.4], [90], [0.6])}  # fmt: skip
    assert [row[0] for row in driver.run_rows(runs)] == [cell, cell, f"{cell}, seed 1", f"{cell}, seed 1"]
    assert [row[0] for row in driver.paired_rows(runs)] == [cell, f"{cell}, seed 1"]  # each seed its own twin
    pam, action_only, pooled = driver.seed_rows(runs)
    assert pam[1:5] == ["PAM", "0, 1", "0.700, 0.500", "0.600"]
    assert action_only[1:5] == ["action-only", "0, 1", "0.600, 0.600", "0.600"]
    # PAM - AO is +0.1 on seed 0 and -0.1 on seed 1: the pooled mean weighs each seed the same
    assert pooled[2] == "0, 1" and pooled[3].startswith("+0.000")
    assert driver.seed_rows({k: v for k, v in runs.items() if "seed1" not in k}) == []  # one seed: no row
    del runs[f"{cell}/avx2_fp32/seed1/action_only"]["final"]  # action-only's seed 1 not evaluated yet
    assert [row[1] for row in driver.seed_rows(runs)] == ["PAM"]  # PAM's seeds, nothing paired
    results = tmp_path / "pusht_image.json"
    write_json(results, {"runs": runs})
    driver.report(results)
    assert results.with_suffix(".png").exists()
