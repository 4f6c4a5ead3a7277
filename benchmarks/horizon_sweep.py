"""Horizon sweep (issue 22): does the sketch pay more as an episode takes more action chunks?

A cell is (task, control rate k, training seed): gym_aloha TransferCube or Insertion with object state,
recorded and controlled at k physics steps per action (50/k Hz), so an 8-s episode is 400/k control
steps and 50/k executed chunks of 8 actions (k = 2, 5, 10: 25, 10 and 5 chunks; k = 1, 50 chunks, the
issue's optional rate, comes last). The chunk (2 obs / 16
predicted / 8 executed), the backbone (4 x 128), the optimizer and M = 12 are the same in every cell.
Each cell is one `bench_aloha_state.py` run of both arms, PAM and action-only, side by side:

  - data: 50 scripted expert episodes recorded at that k (env seeds 0..49);
  - budget: **equal optimizer steps** at every k, for both arms: the step count the task's pilot chose
    (TransferCube 4,000 at k = 10; Insertion 8,000 at k = 5), batch 64. Every cell then costs the
    same training compute and draws the same number of samples from the same 50 demonstrations;
    equal epochs would give k = 2 five times the steps of k = 10 and mix the horizon with the compute;
  - M = 12 at every k, checked by each cell's audit (E_rec(12) / delta_step below 1; the reference
    delta_step shrinks with k, so the check is hardest at k = 2);
  - evaluation: every checkpoint (5) on 50 episodes, env seeds 100000-100049, and the final one on
    200 more, env seeds 300000-300199, the same initial conditions for both arms (paired).

Cells already measured by the same protocol are read where they are (Insertion at k = 5, issue 21's
three seeds).

Budget cells (issue 39: when is the sketch worth its cost?) extend a cell with options,
TASK:K:SEED:OPTION=VALUE:...:

  - ``steps=N``: N optimizer steps instead of the task's budget (``steps=12000``: convergence);
  - ``steps=equal``: as many steps as PAM's wall time buys (the cell's arms, normally
    ``arms=action_only``): the task's budget times PAM's over action-only's training time in the
    base cell (the same TASK:K:SEED, both arms side by side on one CPU), rounded to 100;
  - ``demos=D``: train on the first D of the 50 recorded demonstrations (env seeds 0..D-1);
  - ``arms=pam+action_only`` (default) or one arm.

Each is its own bench_aloha_state.py run (its own work dir and results file,
benchmarks/results/horizon/<cell>.json), evaluated as the base cells are. The report's budget
table pairs each with PAM at the task's budget where it trains action-only alone (equal wall time),
and else compares its own two arms; the sweep's table holds only the base cells. The rest run one after the other, in --cells' order; each resumes where it stopped
(bench_aloha_state.py skips what is on disk), so rerunning the same command continues the sweep.

    nohup .venv/bin/python benchmarks/horizon_sweep.py > bench_runs/horizon_sweep.log 2>&1 &
    nohup .venv/bin/python benchmarks/horizon_sweep.py --cells transfer_cube:10:1000:steps=equal:arms=action_only \
        > bench_runs/horizon_budget.log 2>&1 &                   # a budget cell (issue 39)
    .venv/bin/python benchmarks/horizon_sweep.py --report     # table, benchmarks/results/horizon_sweep.{json,png}
    .venv/bin/python benchmarks/horizon_sweep.py --list       # every cell, its command and whether it is done
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from harness import make_parser, markdown_table, say, write_json
from harness.aloha import GYM_TASKS
from harness.cli import as_typed
from harness.report import ARM_COLORS, fmt, pyplot, save_figure
from harness.results import read_json
from harness.runs import run_logged
from pool_aloha_state import VARYING, load_seeds, paired, pooled_arms

REPO = Path(__file__).resolve().parents[1]
STEPS = {"transfer_cube": 4000, "insertion": 8000}  # equal optimizer steps at every k (the pilots' budgets)
REPEATS, SEEDS = (1, 2, 5, 10), (1000, 1001)
DEMOS = 50  # recorded expert episodes per cell (env seeds 0..49)
EQUAL_TIME = "equal"  # steps=equal: the action-only steps that PAM's training time buys
NUM_CONTROL_POINTS, EPISODE_STEPS, EXECUTED = 12, 400, 8  # M; physics steps per episode (8 s); n_action_steps
MEASURED = {  # cells of this protocol measured before the sweep (issue 21)
    ("insertion", 5, 1000): "benchmarks/results/aloha_state_insertion.json",
    ("insertion", 5, 1001): "benchmarks/results/aloha_state_insertion_seed1001.json",
    ("insertion", 5, 1002): "benchmarks/results/aloha_state_insertion_seed1002.json",
}
DEFAULT_ORDER = (  # seed 1000 first, the widest contrast (k = 2 against 10) first within it; k = 1 last
    *(f"{task}:{k}:{seed}" for seed in SEEDS for task in STEPS for k in (2, 10, 5)),
    *(f"{task}:1:{seed}" for task in STEPS for seed in SEEDS),
)
ARMS = ("pam", "action_only")
# Seeds of a cell may come from different sessions' machines: bf16 autocast where the CPU has native bf16,
# fp32 elsewhere (bench_aloha_state.py's default), with the CPU and the date recorded per seed.
SEED_VARYING = VARYING | {"precision"}
SUMMARY = REPO / "benchmarks" / "results" / "horizon_sweep.json"


@dataclass(frozen=True)
class Cell:
    task: str
    repeat: int
    seed: int
    steps: int | str | None = None  # None: the task's STEPS; EQUAL_TIME: PAM's training time in steps
    demos: int = DEMOS
    arms: tuple[str, ...] = ARMS

    @property
    def name(self) -> str:
        name = f"{self.task}_k{self.repeat}_seed{self.seed}"
        if self.steps is not None:
            name += "_equal_time" if self.steps == EQUAL_TIME else f"_s{self.steps}"
        if self.demos != DEMOS:
            name += f"_d{self.demos}"
        if self.arms != ARMS:
            name += "_" + "+".join(self.arms)
        return name

    @property
    def is_base(self) -> bool:
        """A cell of the sweep itself: the task's budget, 50 demonstrations, both arms."""
        return self.steps is None and self.demos == DEMOS and self.arms == ARMS

    @property
    def base(self) -> Cell:
        """The sweep's cell of the same task, rate and seed, with this cell's demonstrations."""
        return Cell(self.task, self.repeat, self.seed, demos=self.demos)

    @property
    def chunks(self) -> float:
        return chunks_per_episode(self.repeat)


def chunks_per_episode(repeat: int) -> float:
    """Executed chunks per episode at `repeat` physics steps per action."""
    return EPISODE_STEPS / repeat / EXECUTED


def parse_cell(text: str) -> Cell:
    """'transfer_cube:2:1000' (or with options, 'transfer_cube:10:1000:steps=equal:arms=action_only') -> Cell;
    anything else exits, naming the form."""
    parts = text.split(":")
    form = (
        f"write TASK:K:SEED with TASK in {sorted(STEPS)}, e.g. insertion:2:1000, then any of :steps=N (or "
        f":steps={EQUAL_TIME}), :demos=D (1..{DEMOS}), :arms=pam+action_only"
    )
    if len(parts) < 3 or parts[0] not in STEPS or not parts[1].isdigit() or not parts[2].isdigit():
        raise SystemExit(f"Bad cell {text!r}: {form}.")
    options: dict = {}
    for option in parts[3:]:
        key, _, value = option.partition("=")
        if key in options or key not in ("steps", "demos", "arms") or not value:
            raise SystemExit(f"Bad cell {text!r}: option {option!r}; {form}.")
        if key == "steps" and value != EQUAL_TIME:
            if not value.isdigit() or int(value) < 1:
                raise SystemExit(f"Bad cell {text!r}: steps must be a positive number or {EQUAL_TIME!r}.")
            value = int(value)
        elif key == "demos":
            if not value.isdigit() or not 1 <= int(value) <= DEMOS:
                raise SystemExit(
                    f"Bad cell {text!r}: demos must be 1..{DEMOS} (the recorded demonstrations)."
                )
            value = int(value)
        elif key == "arms":
            value = tuple(value.split("+"))
            if not value or set(value) - set(ARMS) or len(set(value)) != len(value):
                raise SystemExit(f"Bad cell {text!r}: arms must be {'+'.join(ARMS)} or one of them.")
            value = tuple(arm for arm in ARMS if arm in value)
        options[key] = value
    return Cell(parts[0], int(parts[1]), int(parts[2]), **options)


def results_path(cell: Cell) -> Path:
    """A cell's results file: issue 21's for the sweep's own Insertion cells at k = 5, the sweep's folder for
    every other cell (a budget cell of the same task, rate and seed is its own run, never issue 21's)."""
    measured = MEASURED.get((cell.task, cell.repeat, cell.seed)) if cell.is_base else None
    return REPO / (measured or f"benchmarks/results/horizon/{cell.name}.json")


def is_done(results: dict | None, arms: tuple[str, ...] = ARMS) -> bool:
    """Each of `arms` holds a final evaluation on the 200 further episodes and a learning curve of 5 checkpoints."""
    found = (results or {}).get("arms", {})
    return all("extra_eval" in found.get(a, {}) and len(found[a].get("curve", {})) >= 5 for a in arms)


def final_train_s(result: dict) -> float:
    """An arm's training seconds at its last checkpoint (pauses left out; bench_aloha_state's curve)."""
    curve = result["curve"]
    return curve[max(curve, key=int)].get("train_s", 0.0)


def equal_time_steps(cell: Cell) -> int:
    """The steps that PAM's training time in the base cell buys action-only there: the task's budget times
    PAM's over action-only's training seconds (both trained side by side on one CPU), rounded to 100."""
    results = read_json(results_path(cell.base))
    if not is_done(results):
        raise SystemExit(
            f"{cell.name} needs the base cell {cell.base.name} finished first (both arms' training times); "
            f"run --cells {cell_text(cell.base)} first, or put it before this cell."
        )
    pam, action_only = (final_train_s(results["arms"][a]) for a in ARMS)
    if not pam > 0 < action_only:
        raise SystemExit(f"{results_path(cell.base)} records no training time for an arm; rerun its report.")
    return int(round(STEPS[cell.task] * pam / action_only, -2))


def cell_text(cell: Cell) -> str:
    text = f"{cell.task}:{cell.repeat}:{cell.seed}"
    if cell.steps is not None:
        text += f":steps={cell.steps}"
    if cell.demos != DEMOS:
        text += f":demos={cell.demos}"
    if cell.arms != ARMS:
        text += ":arms=" + "+".join(cell.arms)
    return text


def cell_steps(cell: Cell) -> int:
    if cell.steps is None:
        return STEPS[cell.task]
    return equal_time_steps(cell) if cell.steps == EQUAL_TIME else cell.steps


def checkpoints(steps: int) -> int:
    """A budget cell's checkpoints: at least 5 (the learning curve), a point every 1,000 steps at most
    (12,000 steps: 12, so a curve's steps to 80% are read to 1,000), and 12 at most (each costs an
    evaluation on the 50). The equal-time cells of 2026-12-22/23 ran with a point every 2,000 at most (5
    checkpoints); their results files say so."""
    return max(5, min(12, steps // 1000))


def cell_command(cell: Cell, work_root: Path) -> list[str]:
    """The bench_aloha_state.py command that measures `cell` (its arms)."""
    steps = cell_steps(cell)
    command = [
        sys.executable,
        str(REPO / "benchmarks" / "bench_aloha_state.py"),
        f"--task={cell.task}",
        f"--repeats={cell.repeat}",
        f"--repeat={cell.repeat}",
        f"--steps={steps}",
        f"--seed={cell.seed}",
        f"--num-control-points={NUM_CONTROL_POINTS}",
        "--curve-episodes=50",
        "--extra-eval-episodes=200",
        "--heldout-episodes=0",
        f"--work-dir={work_root / cell.name}",
        f"--results={results_path(cell)}",
    ]
    if not cell.is_base:  # the sweep's own cells keep the commands they ran with
        command += [
            f"--episodes={cell.demos}",
            f"--arms={','.join(cell.arms)}",
            f"--checkpoints={checkpoints(steps)}",
        ]
    return command


def run_cells(cells: list[Cell], work_root: Path) -> None:
    """Run every cell not done yet, one after the other; a failed cell stops the sweep, naming its log."""
    for i, cell in enumerate(cells, 1):
        if is_done(read_json(results_path(cell)), cell.arms):
            say(f"[{i}/{len(cells)}] {cell.name}: done ({results_path(cell).relative_to(REPO)})")
            continue
        say(f"[{i}/{len(cells)}] {cell.name}: {cell.chunks:g} chunks per episode, {cell_steps(cell)} steps")
        run_logged(cell_command(cell, work_root), work_root / f"{cell.name}.log", threads=1)
        say(f"[{i}/{len(cells)}] {cell.name}: finished; commit {results_path(cell).relative_to(REPO)}")


# ----------------------------------------------------------------------------- report


def summarize(task: str, repeat: int, runs: list[dict]) -> dict:
    """One (task, k) row: pooled success per arm, the paired PAM - action-only difference, costs and audit."""
    pooled, verdict = pooled_arms(runs), paired(runs)
    audit = checked_audit(task, repeat, runs)
    walls = [
        max(sum(r["arms"][a]["wall_s"].values()) for a in ARMS)
        for r in runs
        if all("wall_s" in r["arms"][a] for a in ARMS)
    ]
    return {
        "task": task,
        "repeat": repeat,
        "chunks_per_episode": chunks_per_episode(repeat),
        "seeds": [r["protocol"]["seed"] for r in runs],
        "machines": [f"{r['protocol'].get('cpu', '?')}, {r['protocol'].get('precision', '?')}" for r in runs],
        "steps": STEPS[task],
        "arms": pooled,
        "paired": verdict,
        "train_min": {
            a: [
                r["arms"][a]["curve"][max(r["arms"][a]["curve"], key=int)].get("train_s", 0) / 60
                for r in runs
            ]
            for a in ARMS
        },
        "cell_wall_min": [w / 60 for w in walls],
        "delta_step": audit.get("delta_step"),
        "normalized_error_m12": audit.get("rows", {}).get(str(NUM_CONTROL_POINTS)),
        "curves": {a: {str(r["protocol"]["seed"]): r["arms"][a]["curve"] for r in runs} for a in ARMS},
        "seed_success_pc": {
            a: [100 * float(np.mean(r["arms"][a]["extra_eval"]["successes"])) for r in runs] for a in ARMS
        },
    }


def checked_audit(task: str, repeat: int, runs: list[dict]) -> dict:
    """The audit of the (task, k) recording, the same in every seed, with E_rec(M)/delta_step below 1.

    M is fixed across k only while the audit passes: a row whose M fails is not reported."""
    audits = [r.get("audit", {}).get(f"k{repeat}") for r in runs]
    seeds = [r["protocol"]["seed"] for r in runs]
    if any(a is None for a in audits):
        raise SystemExit(
            f"{task} k={repeat}: a seed's results hold no audit (seeds {seeds}); rerun its cell."
        )
    if not all(same_rows(a["rows"], audits[0]["rows"]) for a in audits):
        raise SystemExit(
            f"{task} k={repeat}: the seeds' audits differ (seeds {seeds}), so they trained on different "
            "recordings; rerun the odd cell so that every seed records the same 50 expert episodes."
        )
    ratio = audits[0]["rows"].get(str(NUM_CONTROL_POINTS))
    if ratio is None or ratio >= 1:
        raise SystemExit(
            f"{task} k={repeat}: the audit fails at M = {NUM_CONTROL_POINTS} (E_rec/delta_step = {ratio}); "
            f"its recommendation is M = {audits[0].get('recommended')}. Raise NUM_CONTROL_POINTS for this k "
            "and say so in the report, or leave the cell out."
        )
    return audits[0]


def same_rows(rows: dict, reference: dict, rtol: float = 0.02) -> bool:
    """Two audits of one recording: the same M, errors equal to 2% (physics differs in the last digits
    between CPUs)."""
    return rows.keys() == reference.keys() and all(
        abs(rows[m] - reference[m]) <= rtol * abs(reference[m]) for m in rows
    )


def collect(cells: list[Cell]) -> list[dict]:
    """The rows of every (task, k) with at least one finished seed (the sweep's own cells only)."""
    cells = [c for c in cells if c.is_base]
    rows = []
    for task in STEPS:
        for repeat in sorted({c.repeat for c in cells if c.task == task}, reverse=True):
            paths = sorted({results_path(c) for c in cells if (c.task, c.repeat) == (task, repeat)})
            done = [p for p in paths if is_done(read_json(p))]
            if done:
                rows.append(summarize(task, repeat, load_seeds(done, SEED_VARYING)))
    return rows


def rate(arm: dict) -> str:
    return f"{100 * arm['successes'] / arm['n']:.1f} [{100 * arm['wilson95'][0]:.0f}, {100 * arm['wilson95'][1]:.0f}]"


def print_table(rows: list[dict]) -> None:
    header = [
        "task",
        "k (Hz)",
        "chunks / episode",
        "seeds",
        "E_rec(12)/delta_step",
        "PAM success % (200 x seeds)",
        "action-only success %",
        "PAM - AO, points [95%]",
        "McNemar p",
        "avg max reward PAM / AO",
        "success on the 50: PAM / AO",
        "train min PAM / AO",
        "cell wall min",
    ]
    table = []
    for row in rows:
        extra, test, diff = (row["arms"][a]["extra"] for a in ARMS), row["arms"], row["paired"]["extra"]
        pam, ao = extra
        d, m = diff["pooled_success"], diff["pooled_mcnemar"]
        table.append(
            [
                GYM_TASKS[row["task"]],
                f"{row['repeat']} ({50 // row['repeat']})",
                f"{row['chunks_per_episode']:g}",
                ",".join(map(str, row["seeds"])),
                fmt(row["normalized_error_m12"], ".2f"),
                rate(pam),
                rate(ao),
                f"{100 * d['mean']:+.1f} [{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}]",
                f"{m['p']:.2g} ({m['first_only']} vs {m['second_only']})",
                f"{pam['avg_max_reward']:.2f} / {ao['avg_max_reward']:.2f}",
                f"{test['pam']['test']['seed_mean_pc']:.0f} / {test['action_only']['test']['seed_mean_pc']:.0f}",
                " / ".join(f"{np.median(row['train_min'][a]):.0f}" for a in ARMS),
                ", ".join(f"{w:.0f}" for w in row["cell_wall_min"]) or "-",
            ]
        )
    print("\n".join(markdown_table(header, "llrlr" + "r" * (len(header) - 5), table)))
    for row in rows:
        machines = "; ".join(f"seed {s}: {m}" for s, m in zip(row["seeds"], row["machines"]))
        print(f"- {GYM_TASKS[row['task']]} k = {row['repeat']}: {machines}")


def plot(rows: list[dict], path: Path) -> None:
    """One column per task, against chunks per episode: final success (200 x seeds, Wilson 95%; small
    marks: each seed), the average final-stage reward, and PAM - action-only (paired, bootstrap 95%;
    small marks: each seed)."""
    plt = pyplot()
    from matplotlib.ticker import NullLocator

    tasks = [t for t in STEPS if any(r["task"] == t for r in rows)]
    fig, axes = plt.subplots(3, len(tasks), figsize=(5.2 * len(tasks), 9.0), squeeze=False)
    ticks = [chunks_per_episode(k) for k in sorted(REPEATS, reverse=True)]
    for col, task in enumerate(tasks):
        mine = sorted((r for r in rows if r["task"] == task), key=lambda r: r["chunks_per_episode"])
        x = np.array([r["chunks_per_episode"] for r in mine])
        for i, arm in enumerate(ARMS):
            shift = x * (1 + 0.06 * (i - 0.5))
            cells = [r["arms"][arm]["extra"] for r in mine]
            y = np.array([100 * c["successes"] / c["n"] for c in cells])
            low, high = (np.array([100 * c["wilson95"][j] for c in cells]) for j in (0, 1))
            axes[0, col].errorbar(
                shift, y, yerr=[y - low, high - y], fmt="o-", capsize=3, color=ARM_COLORS[arm], label=arm
            )
            for xs, r in zip(shift, mine):
                seeds = r["seed_success_pc"][arm]
                axes[0, col].plot([xs] * len(seeds), seeds, "x", ms=5, color=ARM_COLORS[arm], alpha=0.6)
            axes[1, col].plot(
                shift, [c["avg_max_reward"] for c in cells], "o-", color=ARM_COLORS[arm], label=arm
            )
        diffs = [r["paired"]["extra"]["pooled_success"] for r in mine]
        d = np.array([100 * v["mean"] for v in diffs])
        low, high = (np.array([100 * v["ci95"][j] for v in diffs]) for j in (0, 1))
        axes[2, col].errorbar(x, d, yerr=[d - low, high - d], fmt="s-", capsize=3, color="tab:green")
        for xs, r in zip(x, mine):
            per_seed = [100 * s["success"]["mean"] for s in r["paired"]["extra"]["per_seed"]]
            axes[2, col].plot([xs] * len(per_seed), per_seed, "x", ms=5, color="tab:green", alpha=0.6)
        axes[2, col].axhline(0, color="gray", lw=0.8)
        seeds = sorted({len(r["seeds"]) for r in mine})
        axes[0, col].set_title(
            f"{GYM_TASKS[task]} ({'/'.join(map(str, seeds))} seed(s) per point; x: a seed)"
        )
        axes[0, col].set_ylim(0, 100)
        axes[0, col].set_ylabel("success % (env seeds 300000+)")
        axes[1, col].set_ylim(0, 4)
        axes[1, col].set_ylabel("avg final-stage reward (0-4)")
        axes[2, col].set_ylabel("PAM - action-only (points)")
        axes[2, col].set_xlabel(
            f"executed chunks per episode (k = {', '.join(str(k) for k in sorted(REPEATS, reverse=True))})"
        )
        for ax in axes[:, col]:
            ax.set_xscale("log")
            ax.set_xlim(ticks[0] / 1.4, ticks[-1] * 1.4)
            ax.xaxis.set_minor_locator(NullLocator())
            ax.set_xticks(ticks, [f"{v:g}" for v in ticks])
            ax.grid(alpha=0.3)
        axes[0, col].legend()
    save_figure(fig, path)


def plot_curves(rows: list[dict], path: Path) -> None:
    """Success on the 50 episodes against training step, one panel per (task, k), every seed."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(rows), figsize=(3.4 * len(rows), 3.2), squeeze=False, sharey=True)
    for ax, row in zip(axes[0], rows):
        for arm in ARMS:
            for seed, curve in row["curves"][arm].items():
                steps = sorted(curve, key=int)
                ax.plot(
                    [int(s) for s in steps],
                    [curve[s]["pc_success"] for s in steps],
                    "o-",
                    ms=3,
                    color=ARM_COLORS[arm],
                    alpha=0.75,
                    label=f"{arm} {seed}",
                )
        ax.set_title(
            f"{GYM_TASKS[row['task']].removeprefix('Aloha').removesuffix('-v0')}, k = {row['repeat']}",
            fontsize=9,
        )
        ax.set_xlabel("training step")
        ax.set_ylim(0, 100)
    axes[0, 0].set_ylabel("success (%), 50 episodes")
    axes[0, 0].legend(fontsize=6)
    save_figure(fig, path)


# ----------------------------------------------------------------------------- budget cells (issue 39)


def comparison(cell: Cell) -> str:
    """What a budget cell compares, in words."""
    parts = []
    if cell.steps == EQUAL_TIME:
        parts.append("equal wall time (PAM at the budget)")
    elif cell.steps is not None:
        parts.append(f"{cell.steps:,} steps")
    if cell.demos != DEMOS:
        parts.append(f"{cell.demos} demos")
    return ", ".join(parts) or "the budget"


def budget_run(cell: Cell) -> dict | None:
    """A finished budget cell as one seed's run of both arms: an arm it did not train is the base cell's
    (equal wall time: PAM at the task's budget), on the same evaluation episodes. None until finished."""
    results = read_json(results_path(cell))
    if not is_done(results, cell.arms):
        return None
    precision = results["protocol"].get("precision", "?")  # each arm's: the machines differ between cells
    arms = {a: {**arm, "precision": precision} for a, arm in results["arms"].items()}
    missing = [a for a in ARMS if a not in cell.arms]
    if missing:
        base = read_json(results_path(cell.base))
        if not is_done(base, tuple(missing)):
            raise SystemExit(f"{cell.name} is paired with {cell.base.name}, which is not finished; run it.")
        base_precision = base["protocol"].get("precision", "?")
        arms |= {a: {**base["arms"][a], "precision": base_precision} for a in missing}
    for arm in ARMS:
        if arms[arm]["extra_eval"].get("first_seed") != arms[ARMS[0]]["extra_eval"].get("first_seed"):
            raise SystemExit(
                f"{cell.name}: the arms were evaluated on different episodes; they cannot be paired."
            )
    return {"protocol": results["protocol"], "arms": arms}


REACH = 80.0  # success % on the 50 whose first checkpoint a convergence row reports (issue 39)


def first_reaching(result: dict, threshold: float = REACH) -> dict | None:
    """An arm's first checkpoint at `threshold` % success on the 50: its step and training minutes (pauses
    left out); None where no checkpoint reached it."""
    for step in sorted(result["curve"], key=int):
        point = result["curve"][step]
        if point["pc_success"] >= threshold:
            return {"step": int(step), "minutes": point.get("train_s", 0.0) / 60}
    return None


def last_points(result: dict, count: int = 3) -> list[float]:
    """An arm's success on the 50 at its last `count` checkpoints (is the curve flat at the end?)."""
    curve = result["curve"]
    return [curve[step]["pc_success"] for step in sorted(curve, key=int)[-count:]]


def collect_budgets(cells: list[Cell]) -> list[dict]:
    """One row per budget comparison (task, k, steps, demos, arms) with at least one finished seed."""
    groups: dict[tuple, list[Cell]] = {}
    for cell in cells:
        if not cell.is_base:
            groups.setdefault((cell.task, cell.repeat, cell.steps, cell.demos, cell.arms), []).append(cell)
    rows = []
    for (task, repeat, _, demos, _), group in groups.items():
        runs = [run for run in (budget_run(c) for c in sorted(group, key=lambda c: c.seed)) if run]
        if not runs:
            continue
        rows.append(
            {
                "task": task,
                "repeat": repeat,
                "comparison": comparison(group[0]),
                "demos": demos,
                "seeds": [r["protocol"]["seed"] for r in runs],
                "steps": {a: [int(max(r["arms"][a]["curve"], key=int)) for r in runs] for a in ARMS},
                "train_min": {a: [final_train_s(r["arms"][a]) / 60 for r in runs] for a in ARMS},
                "reach": {a: [first_reaching(r["arms"][a]) for r in runs] for a in ARMS},
                "last_points": {a: [last_points(r["arms"][a]) for r in runs] for a in ARMS},
                "precision": {a: sorted({r["arms"][a]["precision"] for r in runs}) for a in ARMS},
                "arms": pooled_arms(runs),
                "paired": paired(runs),
            }
        )
    return rows


def reached(point: dict | None) -> str:
    return "not reached" if point is None else f"{point['step']:,} ({point['minutes']:.0f})"


def print_budget_table(rows: list[dict]) -> None:
    header = [
        "task",
        "k (Hz)",
        "comparison",
        "seeds",
        "steps PAM / AO",
        "PAM success % (200 x seeds)",
        "action-only success %",
        "PAM - AO, points [95%]",
        "McNemar p",
        "train min PAM / AO",
        f"to {REACH:.0f}% on the 50, PAM / AO: step (min) per seed",
        "precision PAM / AO",
    ]
    table = []
    for row in rows:
        pam, ao = (row["arms"][a]["extra"] for a in ARMS)
        d, m = row["paired"]["extra"]["pooled_success"], row["paired"]["extra"]["pooled_mcnemar"]
        table.append(
            [
                GYM_TASKS[row["task"]],
                f"{row['repeat']} ({50 // row['repeat']})",
                row["comparison"],
                ",".join(map(str, row["seeds"])),
                " / ".join("/".join(f"{s:,}" for s in sorted(set(row["steps"][a]))) for a in ARMS),
                rate(pam),
                rate(ao),
                f"{100 * d['mean']:+.1f} [{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}]",
                f"{m['p']:.2g} ({m['first_only']} vs {m['second_only']})",
                " / ".join(f"{np.median(row['train_min'][a]):.0f}" for a in ARMS),
                " / ".join(", ".join(map(reached, row["reach"][a])) for a in ARMS),
                " / ".join(",".join(p.replace(" autocast", "") for p in row["precision"][a]) for a in ARMS),
            ]
        )
    print("\n".join(markdown_table(header, "lllr" + "r" * (len(header) - 5) + "l", table)))


def plot_budgets(rows: list[dict], base_rows: list[dict], path: Path) -> None:
    """Success on the 200 x seeds against median training minutes, both arms, one panel per (task, k),
    one marker per demonstration count; the sweep's own cell (50 demos, the budget) included."""
    plt = pyplot()
    panels = sorted({(r["task"], r["repeat"]) for r in rows})
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.8), squeeze=False)
    markers = {10: "v", 25: "s", DEMOS: "o"}
    for ax, (task, repeat) in zip(axes[0], panels):
        mine = [r for r in rows if (r["task"], r["repeat"]) == (task, repeat)]
        mine += [r for r in base_rows if (r["task"], r["repeat"]) == (task, repeat)]
        for arm in ARMS:
            for demos in sorted({r.get("demos", DEMOS) for r in mine}):
                points = sorted(
                    (
                        float(np.median(r["train_min"][arm])),
                        100 * r["arms"][arm]["extra"]["successes"] / r["arms"][arm]["extra"]["n"],
                    )
                    for r in mine
                    if r.get("demos", DEMOS) == demos
                )
                ax.plot(
                    *zip(*points),
                    marker=markers.get(demos, "D"),
                    ls="-",
                    color=ARM_COLORS[arm],
                    label=f"{arm}, {demos} demos",
                )
        ax.set_title(f"{GYM_TASKS[task]}, k = {repeat}", fontsize=9)
        ax.set_xlabel("training wall time (min, median over seeds)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("success % (env seeds 300000+)")
    axes[0, 0].legend(fontsize=7)
    save_figure(fig, path)


def demo_curves(cells: list[Cell]) -> dict:
    """The budget cells' learning curves, per (task, k) and demonstration count: for each run (its steps
    option, its arm) the mean success on the 50 over seeds at each checkpoint, against the median training
    minutes there, and the final success on the 200 x seeds. Only cells trained here (not the sweep's own),
    so every curve of a panel comes from one CPU kind's runs."""
    panels: dict[tuple, dict] = {}
    for cell in cells:
        results = read_json(results_path(cell))
        if cell.is_base or not is_done(results, cell.arms):
            continue
        for arm in cell.arms:
            runs = panels.setdefault((cell.task, cell.repeat), {}).setdefault(cell.demos, {})
            runs.setdefault((cell.steps, arm), []).append(results["arms"][arm])
    out: dict[tuple, dict] = {}
    for key, by_demos in panels.items():
        for demos, runs in by_demos.items():
            for (steps, arm), seeds in runs.items():
                # the i-th checkpoint of each seed (the steps differ where the seeds' step counts do)
                curves = [[r["curve"][c] for c in sorted(r["curve"], key=int)] for r in seeds]
                extra = [r["extra_eval"]["successes"] for r in seeds]
                out.setdefault(key, {}).setdefault(demos, []).append(
                    {
                        "arm": arm,
                        "steps": steps,
                        "seeds": len(seeds),
                        "minutes": [
                            float(np.median([point["train_s"] / 60 for point in points]))
                            for points in zip(*curves)
                        ],
                        "success_50": [
                            float(np.mean([point["pc_success"] for point in points]))
                            for points in zip(*curves)
                        ],
                        "success_200": 100 * sum(map(sum, extra)) / sum(map(len, extra)),
                    }
                )
    return out


def plot_demos(curves: dict, path: Path) -> None:
    """Success against training wall time per demonstration count (issue 39's figure): one panel per count,
    both arms; lines are the curves on the 50 (solid: the task's budget, dashed: equal wall time, dotted: a
    longer budget), the large marker the final checkpoint on the 200 x seeds."""
    plt = pyplot()
    keys = [
        (key, demos) for key in sorted(curves) if set(curves[key]) != {DEMOS} for demos in sorted(curves[key])
    ]
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.6), squeeze=False, sharey=True)
    for ax, ((task, repeat), demos) in zip(axes[0], keys):
        for run in sorted(curves[(task, repeat)][demos], key=lambda r: (r["arm"], str(r["steps"]))):
            equal = run["steps"] == EQUAL_TIME
            steps = STEPS[task] if run["steps"] is None else run["steps"]
            label = f"{run['arm']}, " + ("equal wall time" if equal else f"{steps:,} steps")
            ls = "--" if equal else ("-" if steps == STEPS[task] else ":")  # dotted: a longer budget
            ax.plot(
                run["minutes"],
                run["success_50"],
                ls,
                marker="o",
                ms=3,
                color=ARM_COLORS[run["arm"]],
                label=label,
            )
            ax.plot(run["minutes"][-1], run["success_200"], "*", ms=11, color=ARM_COLORS[run["arm"]])
        ax.set_title(f"{GYM_TASKS[task]}, k = {repeat}: {demos} demos", fontsize=9)
        ax.set_xlabel("training wall time (min, median over seeds)")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    axes[0, 0].set_ylabel("success %: lines on the 50, stars on the 200")
    save_figure(fig, path)


def report(cells: list[Cell], summary: Path) -> None:
    rows = collect(cells)
    if not rows:
        raise SystemExit("No cell is finished yet; run the sweep first (see --list).")
    budget_rows = collect_budgets(cells)
    write_json(
        summary,
        {
            "rows": rows,
            "budget_rows": budget_rows,
            "budget_cells": sorted(cell_text(c) for c in cells if not c.is_base),  # kept for later reports
            "steps": STEPS,
            "num_control_points": NUM_CONTROL_POINTS,
        },
    )
    print_table(rows)
    plot(rows, summary.with_suffix(".png"))
    plot_curves(rows, summary.with_name(summary.stem + "_curves.png"))
    if budget_rows:
        print("\nbudget cells (issue 39):")
        print_budget_table(budget_rows)
        plot_budgets(budget_rows, rows, summary.with_name(summary.stem + "_budgets.png"))
    curves = demo_curves(cells)
    if any(demos != DEMOS for by_demos in curves.values() for demos in by_demos):
        plot_demos(curves, summary.with_name(summary.stem + "_demos.png"))


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument(
        "--cells",
        default=",".join(DEFAULT_ORDER),
        help="TASK:K:SEED items, run in this order (default: seed 1000's cells, then seed 1001's)",
    )
    parser.add_argument("--work-root", type=Path, default=REPO / "bench_runs" / "horizon")
    parser.add_argument("--summary", type=Path, default=SUMMARY)
    parser.add_argument("--report", action="store_true", help="only the table and the figures")
    parser.add_argument("--list", action="store_true", help="only print each cell, its state and its command")
    args = parser.parse_args()
    cells = [parse_cell(item) for item in args.cells.split(",") if item]
    if len(set(cells)) != len(cells):
        raise SystemExit(f"--cells repeats a cell: {args.cells}")
    known = [parse_cell(item) for item in DEFAULT_ORDER] + [Cell(*key) for key in MEASURED]
    known += [parse_cell(text) for text in (read_json(args.summary) or {}).get("budget_cells", [])]
    report_cells = cells + [c for c in dict.fromkeys(known) if c not in cells]  # the summary holds every cell
    if args.list:
        for cell in report_cells:
            state = "done" if is_done(read_json(results_path(cell)), cell.arms) else "to run"
            where = results_path(cell).relative_to(REPO)
            how = (
                f"measured in issue 21: {where}"
                if cell.is_base and (cell.task, cell.repeat, cell.seed) in MEASURED
                else None
            )
            print(f"{cell.name}: {state}\n    {how or as_typed(cell_command(cell, args.work_root))}")
        return
    if not args.report:
        run_cells(cells, args.work_root)
    report(report_cells, args.summary)


if __name__ == "__main__":
    main()
