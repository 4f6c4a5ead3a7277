"""The horizon sweep's driver (benchmarks/horizon_sweep.py): its cells, their commands and the report."""

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))  # the driver imports the harness as a sibling

import horizon_sweep as sweep  # noqa: E402


def test_cells_parse_and_refuse_bad_items():
    assert sweep.parse_cell("insertion:2:1000") == sweep.Cell("insertion", 2, 1000)
    assert sweep.Cell("transfer_cube", 2, 1000).chunks == 25  # 400 physics steps / k / 8 executed
    assert [sweep.Cell("insertion", k, 0).chunks for k in (1, 5, 10)] == [50, 10, 5]
    order = [sweep.parse_cell(item) for item in sweep.DEFAULT_ORDER]
    assert len(set(order)) == len(order) == 16  # 2 tasks x 4 rates x 2 seeds
    assert {c.repeat for c in order[-4:]} == {1}  # the optional rate last
    for bad in ("pusht:2:1000", "insertion:2", "insertion:two:1000"):
        with pytest.raises(SystemExit, match="TASK:K:SEED"):
            sweep.parse_cell(bad)


def test_every_cell_of_a_task_has_the_same_budget_and_protocol(tmp_path):
    def flags(cell):
        return {a.split("=")[0]: a.split("=", 1)[1] for a in sweep.cell_command(cell, tmp_path)[2:]}

    short, long = flags(sweep.Cell("insertion", 10, 1001)), flags(sweep.Cell("insertion", 2, 1001))
    assert short["--steps"] == long["--steps"] == "8000"  # equal optimizer steps at every k
    assert (long["--repeat"], long["--seed"], long["--num-control-points"]) == ("2", "1001", "12")
    assert (long["--curve-episodes"], long["--extra-eval-episodes"]) == ("50", "200")
    assert long["--work-dir"] == str(tmp_path / "insertion_k2_seed1001")
    assert flags(sweep.Cell("transfer_cube", 2, 1000))["--steps"] == "4000"
    measured = sweep.results_path(sweep.Cell("insertion", 5, 1001))
    assert measured == ROOT / "benchmarks/results/aloha_state_insertion_seed1001.json"  # issue 21's seed
    assert sweep.results_path(sweep.Cell("insertion", 2, 1001)).name == "insertion_k2_seed1001.json"
    longer = sweep.parse_cell("insertion:5:1001:steps=16000")  # a budget cell: its own run, not issue 21's
    assert sweep.results_path(longer) == ROOT / "benchmarks/results/horizon/insertion_k5_seed1001_s16000.json"


def cell_results(seed: int, repeat: int, pam: list[int], action_only: list[int]) -> dict:
    def arm(successes: list[int]) -> dict:
        outcome = {
            "successes": [bool(s) for s in successes],
            "max_rewards": [4.0 if s else 2.0 for s in successes],
        }
        curve = {
            str(s): {"pc_success": 10.0 * i, "train_s": 60.0 * i}
            for i, s in enumerate(range(800, 4001, 800), 1)
        }
        return {**outcome, "extra_eval": outcome, "curve": curve, "wall_s": {"train": 600, "eval": 300}}

    return {
        "protocol": {"task_key": "transfer_cube", "seed": seed, "control": f"k={repeat}"},
        "audit": {f"k{repeat}": {"delta_step": 0.02 * repeat, "rows": {"12": 0.3}}},
        "arms": {"pam": arm(pam), "action_only": arm(action_only)},
    }


def test_report_pools_seeds_per_k_pairs_the_arms_and_draws(tmp_path, monkeypatch, capsys):
    files = {
        ("transfer_cube", 2, 1000): cell_results(1000, 2, pam=[1, 1, 1, 0], action_only=[0, 0, 1, 0]),
        ("transfer_cube", 2, 1001): cell_results(1001, 2, pam=[1, 1, 0, 0], action_only=[1, 1, 0, 0]),
        ("transfer_cube", 10, 1000): cell_results(1000, 10, pam=[1, 1, 1, 1], action_only=[1, 1, 1, 1]),
    }
    unfinished = cell_results(1001, 10, pam=[1], action_only=[1])
    del unfinished["arms"]["pam"]["extra_eval"]  # still running: left out of the report
    files[("transfer_cube", 10, 1001)] = unfinished
    for key, results in files.items():
        (tmp_path / f"{sweep.Cell(*key).name}.json").write_text(json.dumps(results))
    monkeypatch.setattr(sweep, "results_path", lambda cell: tmp_path / f"{cell.name}.json")
    cells = [sweep.Cell(*key) for key in files]
    assert [sweep.is_done(json.loads((tmp_path / f"{c.name}.json").read_text())) for c in cells] == [
        True,
        True,
        True,
        False,
    ]
    sweep.report(cells, tmp_path / "horizon_sweep.json")
    rows = json.loads((tmp_path / "horizon_sweep.json").read_text())["rows"]
    assert [(r["repeat"], r["seeds"], r["chunks_per_episode"]) for r in rows] == [
        (10, [1000], 5.0),
        (2, [1000, 1001], 25.0),
    ]
    long = rows[1]
    assert long["paired"]["extra"]["pooled_success"]["mean"] == pytest.approx(0.25)  # mean of +0.5 and 0
    assert (long["arms"]["pam"]["extra"]["successes"], long["arms"]["pam"]["extra"]["n"]) == (5, 8)
    assert long["normalized_error_m12"] == 0.3 and long["cell_wall_min"] == [15.0, 15.0]
    assert long["train_min"]["pam"] == [5.0, 5.0]
    assert long["seed_success_pc"] == {"pam": [75.0, 50.0], "action_only": [25.0, 50.0]}  # each seed's 200
    table = capsys.readouterr().out
    assert "| AlohaTransferCube-v0 | 2 (25) | 25 | 1000,1001 | 0.30 | 62.5 [31, 86] | 37.5" in table
    assert (tmp_path / "horizon_sweep.png").exists() and (tmp_path / "horizon_sweep_curves.png").exists()


def test_report_without_a_finished_cell_says_what_to_run(tmp_path, monkeypatch):
    monkeypatch.setattr(sweep, "results_path", lambda cell: tmp_path / f"{cell.name}.json")
    with pytest.raises(SystemExit, match="No cell is finished yet"):
        sweep.report([sweep.Cell("insertion", 2, 1000)], tmp_path / "summary.json")


@pytest.mark.parametrize(
    "second_rows, message",
    [({"12": 1.4}, "the audit fails at M = 12"), ({"12": 0.5}, "the seeds' audits differ")],
)
def test_report_refuses_a_failed_or_inconsistent_audit(tmp_path, monkeypatch, second_rows, message):
    first = cell_results(1000, 2, pam=[1, 0], action_only=[0, 0])
    second = cell_results(1001, 2, pam=[1, 0], action_only=[0, 1])
    second["audit"]["k2"]["rows"] = second_rows
    if message.startswith("the audit fails"):  # the same failing recording in both seeds
        first["audit"]["k2"]["rows"] = second_rows
    for results in (first, second):
        cell = sweep.Cell("transfer_cube", 2, results["protocol"]["seed"])
        (tmp_path / f"{cell.name}.json").write_text(json.dumps(results))
    monkeypatch.setattr(sweep, "results_path", lambda cell: tmp_path / f"{cell.name}.json")
    cells = [sweep.Cell("transfer_cube", 2, s) for s in (1000, 1001)]
    with pytest.raises(SystemExit, match=message):
        sweep.report(cells, tmp_path / "summary.json")
    assert not (tmp_path / "summary.json").exists()  # nothing half-written


def test_budget_cells_parse_name_and_refuse_bad_options():
    cell = sweep.parse_cell("transfer_cube:10:1000:steps=equal:arms=action_only")
    assert (cell.steps, cell.demos, cell.arms) == ("equal", 50, ("action_only",))
    assert cell.name == "transfer_cube_k10_seed1000_equal_time_action_only" and not cell.is_base
    assert cell.base == sweep.Cell("transfer_cube", 10, 1000) and cell.base.is_base
    few = sweep.parse_cell("transfer_cube:10:1001:demos=10:steps=12000")
    assert few.name == "transfer_cube_k10_seed1001_s12000_d10" and few.arms == sweep.ARMS
    assert sweep.parse_cell(sweep.cell_text(cell)) == cell and sweep.parse_cell(sweep.cell_text(few)) == few
    assert sweep.parse_cell("insertion:5:1000:arms=action_only+pam").arms == sweep.ARMS  # arms in one order
    for bad, message in (
        ("transfer_cube:10:1000:steps=0", "steps must be a positive number"),
        ("transfer_cube:10:1000:demos=60", "demos must be 1..50"),
        ("transfer_cube:10:1000:arms=diffusion", "arms must be"),
        ("transfer_cube:10:1000:lr=3", "option 'lr=3'"),
        ("transfer_cube:10:1000:demos=10:demos=25", "option 'demos=25'"),
    ):
        with pytest.raises(SystemExit, match=message):
            sweep.parse_cell(bad)


def test_a_budget_cells_command_trains_its_arms_on_its_demos_for_its_steps(tmp_path, monkeypatch):
    monkeypatch.setattr(sweep, "results_path", lambda cell: tmp_path / f"{cell.name}.json")

    def flags(cell):
        return {a.split("=")[0]: a.split("=", 1)[1] for a in sweep.cell_command(cell, tmp_path)[2:]}

    few = flags(sweep.parse_cell("transfer_cube:10:1000:demos=10:steps=12000"))
    assert (few["--steps"], few["--episodes"], few["--arms"], few["--checkpoints"]) == (
        "12000",
        "10",
        "pam,action_only",
        "12",  # a point every 1,000 steps: steps to 80% read to 1,000
    )
    assert [sweep.checkpoints(steps) for steps in (4000, 6100, 12000, 16000)] == [5, 6, 12, 12]
    assert "--episodes" not in flags(sweep.Cell("transfer_cube", 10, 1000))  # the sweep's cells: as they ran
    equal = sweep.parse_cell("transfer_cube:10:1000:steps=equal:arms=action_only")
    with pytest.raises(SystemExit, match="needs the base cell transfer_cube_k10_seed1000 finished first"):
        sweep.cell_command(equal, tmp_path)
    base = cell_results(1000, 10, pam=[1, 1], action_only=[0, 1])
    for point in base["arms"]["pam"]["curve"].values():
        point["train_s"] *= 1.47  # PAM's step costs 1.47x action-only's, side by side
    (tmp_path / "transfer_cube_k10_seed1000.json").write_text(json.dumps(base))
    assert flags(equal)["--steps"] == "5900" and flags(equal)["--arms"] == "action_only"


def test_report_pairs_an_equal_time_cell_with_pam_at_the_budget(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sweep, "results_path", lambda cell: tmp_path / f"{cell.name}.json")
    base = sweep.Cell("transfer_cube", 10, 1000)
    equal = sweep.parse_cell("transfer_cube:10:1000:steps=equal:arms=action_only")
    (tmp_path / f"{base.name}.json").write_text(
        json.dumps(cell_results(1000, 10, pam=[1, 1, 1, 0], action_only=[0, 0, 1, 0]))
    )
    longer = cell_results(1000, 10, pam=[], action_only=[1, 0, 1, 0])
    del longer["arms"]["pam"]
    longer["protocol"]["precision"] = "fp32"  # trained on another machine than the base cell
    longer["arms"]["action_only"]["curve"] = {"6000": {"pc_success": 50.0, "train_s": 900.0}} | {
        str(s): {"pc_success": 10.0, "train_s": 1.0} for s in (1200, 2400, 3600, 4800)
    }
    (tmp_path / f"{equal.name}.json").write_text(json.dumps(longer))
    summary = tmp_path / "horizon_sweep.json"
    sweep.report([base, equal], summary)
    (row,) = json.loads(summary.read_text())["budget_rows"]
    assert row["comparison"] == "equal wall time (PAM at the budget)"
    assert row["steps"] == {"pam": [4000], "action_only": [6000]}
    assert row["precision"] == {"pam": ["?"], "action_only": ["fp32"]}  # each arm's own run's
    assert row["paired"]["extra"]["pooled_success"]["mean"] == pytest.approx(0.25)  # 3 of 4 against 2 of 4
    assert json.loads(summary.read_text())["budget_cells"] == [sweep.cell_text(equal)]
    assert "equal wall time (PAM at the budget) | 1000 | 4,000 / 6,000 | 75.0" in capsys.readouterr().out
    assert (tmp_path / "horizon_sweep_budgets.png").exists()


def test_demo_curves_average_the_seeds_checkpoint_by_checkpoint_and_draw_one_panel_per_count(
    tmp_path, monkeypatch
):
    monkeypatch.setattr(sweep, "results_path", lambda cell: tmp_path / f"{cell.name}.json")
    few = [sweep.parse_cell(f"transfer_cube:10:{seed}:demos=10") for seed in (1000, 1001)]
    full = sweep.parse_cell("transfer_cube:10:1000:steps=4000")
    for cell, pam in zip([*few, full], ([1, 1, 1, 0], [1, 0, 0, 0], [1, 1, 1, 1])):
        results = cell_results(cell.seed, 10, pam=pam, action_only=[0, 0, 1, 0])
        if cell.seed == 1001:
            for point in results["arms"]["pam"]["curve"].values():
                point["pc_success"] += 20.0  # seed 1001's PAM 20 points higher at every checkpoint
                point["train_s"] *= 3.0
        (tmp_path / f"{cell.name}.json").write_text(json.dumps(results))
    unfinished = sweep.parse_cell("transfer_cube:10:1000:demos=25")
    (tmp_path / f"{unfinished.name}.json").write_text(json.dumps({"protocol": {}, "arms": {}}))
    curves = sweep.demo_curves([sweep.Cell("transfer_cube", 10, 1000), *few, full, unfinished])
    assert sorted(curves[("transfer_cube", 10)]) == [10, 50]  # the base cell and the unfinished one left out
    pam = next(r for r in curves[("transfer_cube", 10)][10] if r["arm"] == "pam")
    assert pam["seeds"] == 2 and pam["success_50"] == [20.0, 30.0, 40.0, 50.0, 60.0]  # means of the seeds
    assert pam["minutes"] == [2.0, 4.0, 6.0, 8.0, 10.0]  # medians: (1 + 3) / 2 min at the first checkpoint
    assert pam["success_200"] == pytest.approx(100 * 4 / 8)
    sweep.plot_demos(curves, tmp_path / "demos.png")
    assert (tmp_path / "demos.png").stat().st_size > 0


def test_a_convergence_row_reports_each_seeds_first_checkpoint_at_80_percent_and_its_last_points(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.setattr(sweep, "results_path", lambda cell: tmp_path / f"{cell.name}.json")
    cells = [sweep.parse_cell(f"transfer_cube:10:{seed}:steps=12000") for seed in (1000, 1001)]
    climbs = {"pam": [40, 85, 90, 92], "action_only": [20, 60, 79, 81]}
    for cell, late in zip(cells, (0, 1)):
        results = cell_results(cell.seed, 10, pam=[1, 1, 0, 0], action_only=[1, 0, 0, 0])
        for arm, successes in climbs.items():
            curve = {
                str(3000 * i): {"pc_success": float(s - 30 * late), "train_s": 600.0 * i}
                for i, s in enumerate(successes, 1)
            } | {"1000": {"pc_success": 0.0, "train_s": 200.0}}
            results["arms"][arm]["curve"] = curve
        (tmp_path / f"{cell.name}.json").write_text(json.dumps(results))
    base = sweep.Cell("transfer_cube", 10, 1000)
    (tmp_path / f"{base.name}.json").write_text(json.dumps(cell_results(1000, 10, [1, 0], [0, 0])))
    assert sweep.first_reaching(results["arms"]["pam"], 60.0) == {"step": 9000, "minutes": 30.0}
    assert sweep.first_reaching(results["arms"]["pam"]) is None  # seed 1001 peaks at 62
    sweep.report([base, *cells], tmp_path / "horizon_sweep.json")
    rows = json.loads((tmp_path / "horizon_sweep.json").read_text())["budget_rows"]
    (row,) = [r for r in rows if r["comparison"] == "12,000 steps"]
    assert row["reach"]["pam"] == [{"step": 6000, "minutes": 20.0}, None]
    assert row["reach"]["action_only"] == [{"step": 12000, "minutes": 40.0}, None]
    assert row["last_points"]["action_only"] == [[60.0, 79.0, 81.0], [30.0, 49.0, 51.0]]
    assert "6,000 (20), not reached / 12,000 (40), not reached" in capsys.readouterr().out
