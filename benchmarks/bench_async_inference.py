"""LeRobot's async inference with PAM on the simulated Push-T robot: the control rate the robot achieves and
the server's latency per chunk, against `lerobot-rollout` sync and RTC on the same checkpoint and robot.

For each backbone size (--sizes) this trains, or reuses, the PAM image checkpoint of
harness.rollout (one step on the embedded Push-T images: timing does not depend on the
weights) and runs each configuration --repeats times, interleaved, for --duration seconds each,
exactly as a user would (a row is the median of its runs):

    sync, rtc:  lerobot-rollout --inference.type={sync,rtc} --robot.type=pusht_sim --fps=10 ...
                (harness.rollout.rollout, unchanged)
    async:      lerobot-pam-policy-server --host=127.0.0.1 --port=<free> --fps=10 --rename_map=...
                python -m lerobot.async_inference.robot_client --robot.type=pusht_sim --policy_type=pam \
                    --actions_per_chunk={8,15} --chunk_size_threshold=1.0 --fps=10 ...

The effective control rate is the robot's own (`achieved_hz`: its send_action timestamps, written on
disconnect); the client is stopped with Ctrl-C --duration seconds after its first chunk, and one
server per size serves every async run (a new client each time, as after a disconnect). The
server's latency per chunk is its log line `PAM chunk for observation #t: n actions in X ms` (from
the dequeued observation to the unnormalized chunk: preprocessing, sampling, postprocessing).
Client and server share this machine over loopback (no network time; they compete for its cores);
the policy side runs with --threads torch threads. PAM's defaults otherwise: K = 16 DDIM steps,
lead 1/8 (NFE 18); a chunk is 8 actions (n_action_steps) in lerobot-rollout sync, 15 (the horizon
from the current step) in RTC, and what the client asks for, up to 15, in async inference.

    python benchmarks/bench_async_inference.py     # both sizes, every loop, 3 runs of 15 s each: ~10 min
    python benchmarks/bench_async_inference.py --sizes 4x128 --modes async --actions-per-chunk 15

With --success it measures task success instead, on a trained checkpoint (--checkpoint, the shipped
image PAM): the same --episodes initial conditions (seeds from --first-seed) in every loop, paired,
at --fps in real time, each episode up to pusht_sim's 300 steps (ended early on success). The loops run
in blocks of --block consecutive seeds, one process each (lerobot-rollout sync or RTC, or a robot_client
against one server, with --actions-per-chunk's first value and --threshold), interleaved so that a load
change hits every loop alike; every finished episode is recorded at once, so the same command continues
where it stopped. Neither lerobot-rollout's base loop nor the async client knows that the simulator
reset itself (as with a real robot whose scene a person resets), so an episode's first actions can come
from a chunk planned in the previous one, alike in every loop. --report prints the table from the results.

    python benchmarks/bench_async_inference.py --success        # 50 ICs x 3 loops, ~85 min on 2 cores
    python benchmarks/bench_async_inference.py --success --report
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from harness import make_parser, markdown_table, parse_ints, parse_list, parse_sizes, read_json, write_json
from harness.robot_processes import free_port, launch, run_episodes, stop, wait_until
from harness.rollout import image_checkpoint, rollout, rollout_command

from lerobot_pam.precision import cpu_name
from lerobot_pam.remote_checks import accepts_connections

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
RESULTS = REPO / "benchmarks" / "results" / "async_inference.json"
SUCCESS_RESULTS = REPO / "benchmarks" / "results" / "async_success.json"
# the image PAM the success table was measured on: the 12,000-step recipe's (the shipped recipe now runs 20,000)
SHIPPED_IMAGE = REPO / "benchmarks" / "checkpoints" / "pusht_image_12000steps" / "pam"
RENAME = '{"observation.images.top": "observation.image"}'
CHUNK_MARKER = "PAM chunk for observation #"
RUN_KEYS = ("achieved_hz", "actions", "interval_ms_median", "interval_ms_p90", "interval_ms_max")


def chunk_latencies(text: str) -> list[float]:
    """Milliseconds per chunk, from the server's `PAM chunk for observation #t: n actions in X ms` lines."""
    lines = [line for line in text.splitlines() if CHUNK_MARKER in line]
    return [float(line.split(" actions in ")[1].split(" ms")[0]) for line in lines]


def intervals(summary: Path) -> dict:
    """The robot's time between consecutive actions (ms): median, p90, max (from its summary)."""
    data = json.loads(summary.read_text())
    return {key: data[key] for key in ("interval_ms_median", "interval_ms_p90", "interval_ms_max")}


@contextmanager
def policy_server(args, work: Path) -> Iterator[tuple[int, Path]]:
    """lerobot-pam-policy-server on a free loopback port for the duration of the block: (port, its log)."""
    port = free_port()
    server_log = work / f"server_{port}.log"
    server_cmd = [
        str(BIN / "lerobot-pam-policy-server"),
        "--host=127.0.0.1",
        f"--port={port}",
        f"--fps={args.fps:g}",
        f"--rename_map={RENAME}",
    ]
    server = launch(server_cmd, server_log, work, threads=args.threads)
    try:
        wait_until(lambda: accepts_connections(port), 120, "the policy server", server, server_log)
        yield port, server_log
    finally:
        stop(server, signal.SIGTERM)


def client_command(ckpt: Path, actions_per_chunk: int, port: int, args, summary: Path) -> list[str]:
    """LeRobot's robot_client on pusht_sim against the server on `port`, the robot's summary to `summary`."""
    return [
        sys.executable,
        "-m",
        "lerobot.async_inference.robot_client",
        "--robot.type=pusht_sim",
        f"--robot.summary_path={summary}",
        f"--robot.calibration_dir={args.work_dir / 'calibration'}",
        f"--server_address=127.0.0.1:{port}",
        "--policy_type=pam",
        f"--pretrained_name_or_path={ckpt}",
        "--policy_device=cpu",
        f"--actions_per_chunk={actions_per_chunk}",
        f"--chunk_size_threshold={args.threshold:g}",
        f"--fps={args.fps:g}",
    ]


def async_run(ckpt: Path, actions_per_chunk: int, server: tuple[int, Path], args, log: Path) -> dict:
    """LeRobot's robot_client on pusht_sim against the server for --duration s after its first chunk:
    the robot's rate and the latency of the chunks the server sent it."""
    (port, server_log), work = server, args.work_dir
    summary, offset = work / "summary_async.json", len(server_log.read_text())
    summary.unlink(missing_ok=True)
    client_cmd = client_command(ckpt, actions_per_chunk, port, args, summary)

    def first_chunk() -> bool:
        return CHUNK_MARKER in server_log.read_text()[offset:]

    client = launch(client_cmd, log, work, threads=args.threads)
    try:
        wait_until(first_chunk, 120, "the first chunk", client, log)
        time.sleep(args.duration)
    finally:
        stop(client, signal.SIGINT)  # LeRobot's client stops on Ctrl-C only; the robot writes its summary
    data = json.loads(summary.read_text())
    return {
        "achieved_hz": data["achieved_hz"],
        "actions": data["actions"],
        **intervals(summary),
        "chunk_ms": chunk_latencies(server_log.read_text()[offset:])[1:],  # the first one warms up
        "client_command": " ".join(client_cmd),
    }


def one_run(ckpt: Path, mode: str, actions_per_chunk: int | None, server, args, log: Path) -> dict:
    """One row's run: lerobot-rollout (sync, rtc) or async inference with `actions_per_chunk`."""
    if mode == "async":
        return async_run(ckpt, actions_per_chunk, server, args, log)
    summary = args.work_dir / f"summary_{mode}.json"
    return {**rollout(ckpt, mode, args.inference_steps, args, summary, log), **intervals(summary)}


def summarize(size: str, mode: str, actions_per_chunk: int | None, runs: list[dict]) -> dict:
    """Medians over the repeats (rate, gaps between actions); chunk latencies pooled over them."""
    row = {
        "size": size,
        "mode": mode,
        "runs": runs,
        **{key: float(np.median([run[key] for run in runs])) for key in RUN_KEYS},
    }
    row["achieved_hz_runs"] = [run["achieved_hz"] for run in runs]
    if mode == "async":
        latencies = [ms for run in runs for ms in run["chunk_ms"]]
        row.update(
            actions_per_chunk=actions_per_chunk,
            chunks=len(latencies),
            chunk_ms_median=float(np.median(latencies)),
            chunk_ms_p90=float(np.percentile(latencies, 90)),
        )
    return row


def rows_for(size: tuple[int, int], args, log: Path) -> list[dict]:
    """Every configuration on one checkpoint, the repeats interleaved (a load change hits all alike)."""
    layers, width = size
    ckpt = image_checkpoint(layers, width, args.work_dir, log)
    configs = [(mode, None) for mode in args.modes if mode != "async"]
    configs += [("async", chunk) for chunk in args.actions_per_chunk] if "async" in args.modes else []
    runs = {config: [] for config in configs}
    with policy_server(args, args.work_dir) as server:
        for _ in range(args.repeats):
            for mode, chunk in configs:
                runs[(mode, chunk)].append(one_run(ckpt, mode, chunk, server, args, log))
                hz = runs[(mode, chunk)][-1]["achieved_hz"]
                print(f"{layers}x{width} {mode:>5}{f' {chunk}' if chunk else ''}: {hz:.2f} Hz", flush=True)
    return [summarize(f"{layers}x{width}", mode, chunk, runs[(mode, chunk)]) for mode, chunk in configs]


def table(rows: list[dict]) -> list[str]:
    def cells(row):
        async_mode = row["mode"] == "async"
        mode = f"lerobot-rollout {row['mode']}"
        if async_mode:
            mode = f"async inference, {row['actions_per_chunk']} actions per chunk"
        latency = f"{row['chunk_ms_median']:.0f} / {row['chunk_ms_p90']:.0f}" if async_mode else "-"
        spread = f"{min(row['achieved_hz_runs']):.2f}-{max(row['achieved_hz_runs']):.2f}"
        gaps = f"{row['interval_ms_p90']:.0f} / {row['interval_ms_max']:.0f}"
        return [row["size"], mode, f"**{row['achieved_hz']:.2f}** ({spread})", gaps, latency]

    header = [
        "size",
        "loop",
        "achieved Hz of 10: median (range)",
        "ms between actions: p90 / max",
        "server ms per chunk: median / p90",
    ]
    return markdown_table(header, "llrrr", (cells(row) for row in rows))


# ---------------------------------------------------------------------------------- task success


MODES = ("sync", "rtc", "async")
SUCCESS_MODES = (*MODES, "async_latest")  # async_latest: the client keeps only the newest chunk's actions


def loop_names(args) -> list[str]:
    """The loops of the success protocol, as its results name them."""
    names = {"async": f"async_{args.success_chunk}", "async_latest": f"async_{args.success_chunk}_latest"}
    return [names.get(mode, mode) for mode in args.modes]


def block_command(loop: str, ckpt: Path, first_seed: int, port: int | None, args, summary: Path) -> list[str]:
    """The user's command for `loop` on pusht_sim from seed `first_seed`, until stopped."""
    robot = [f"--robot.seed={first_seed}", f"--robot.episode_length={args.episode_steps}"]
    if loop.startswith("async"):
        blend = ["--aggregate_fn_name=latest_only"] if loop.endswith("_latest") else []
        return client_command(ckpt, args.success_chunk, port, args, summary) + blend + robot
    return rollout_command(ckpt, loop, args.inference_steps, args, summary, duration=0) + robot


def missing_run(done: dict, seeds: list[int]) -> list[int]:
    """The consecutive seeds from the first of `seeds` not yet in `done` to the block's end ([] if none)."""
    first = next((seed for seed in seeds if str(seed) not in done), None)
    return [] if first is None else seeds[seeds.index(first) :]


def run_success(args, log: Path) -> dict:
    """Every loop on every initial condition, in interleaved blocks, each episode recorded as it finishes."""
    from harness import say

    ckpt = args.checkpoint.resolve()
    results = read_json(args.success_output, {}) or {
        "checkpoint": str(ckpt.relative_to(REPO)) if ckpt.is_relative_to(REPO) else str(ckpt),
        "cpu": cpu_name(),
        "vcpus": os.cpu_count(),
        "threads": args.threads,
        "fps": args.fps,
        "episode_steps": args.episode_steps,
        "chunk_size_threshold": args.threshold,
        "episodes": {},
        "blocks": [],
        "commands": {},
    }
    asked = {"checkpoint": str(ckpt.relative_to(REPO) if ckpt.is_relative_to(REPO) else ckpt)}
    asked.update(fps=args.fps, episode_steps=args.episode_steps, chunk_size_threshold=args.threshold)
    differ = {key: (results[key], value) for key, value in asked.items() if results[key] != value}
    if differ:
        raise SystemExit(
            f"{args.success_output} holds episodes measured with other settings (saved, asked): {differ}. "
            "Give another --success-output (or move that file away) to measure these."
        )
    seeds = list(range(args.first_seed, args.first_seed + args.episodes))
    loops = loop_names(args)
    with policy_server(args, args.work_dir) as (port, _):
        for start in range(0, len(seeds), args.block):
            for loop in loops:
                done = results["episodes"].setdefault(loop, {})
                todo = missing_run(done, seeds[start : start + args.block])
                if not todo:
                    continue
                summary = args.work_dir / f"summary_success_{loop}.json"
                cmd = block_command(loop, ckpt, todo[0], port, args, summary)
                timeout = len(todo) * args.episode_steps / args.fps * 2 + 240
                say(f"{loop}: seeds {todo[0]}-{todo[-1]}")
                block = run_episodes(cmd, summary, len(todo), timeout, log, args.work_dir, args.threads)
                for seed, episode in zip(todo, block["episodes"], strict=True):
                    if episode["seed"] != seed:
                        raise SystemExit(f"{loop}: the robot ran seed {episode['seed']}, expected {seed}")
                    done[str(seed)] = {key: episode[key] for key in ("max_reward", "success", "steps")}
                results["blocks"].append(
                    {
                        "loop": loop,
                        "seeds": [todo[0], todo[-1]],
                        "achieved_hz": block["achieved_hz"],
                        "wall_s": block["wall_s"],
                        "date": time.strftime("%Y-%m-%d %H:%M"),
                    }
                )
                results["commands"][loop] = " ".join(cmd)
                write_json(args.success_output, results)
                rewards = [done[str(seed)]["max_reward"] for seed in todo]
                say(f"{loop}: mean coverage {np.mean(rewards):.3f}, {block['achieved_hz']:.2f} Hz")
    return results


def loop_label(loop: str) -> str:
    """A results loop name as the table says it: "async_15" -> "async inference, 15 actions per chunk"."""
    if loop.startswith("async_"):
        chunk, _, latest = loop.removeprefix("async_").partition("_")
        blend = (
            "newest chunk only (latest_only)"
            if latest
            else "overlaps blended (weighted_average, the default)"
        )
        return f"async inference, {chunk} actions per chunk, {blend}"
    return f"lerobot-rollout {loop}"


def lerobot_eval_rewards(results: dict, seeds: list[int]) -> list[float] | None:
    """The checkpoint's own lerobot-eval max rewards on `seeds` (its reproduce.json), where it covers them."""
    expected = (read_json(REPO / results["checkpoint"] / "reproduce.json", {}) or {}).get("expected", {})
    first, rewards = expected.get("first_env_seed"), expected.get("max_rewards", [])
    if first is None or seeds[0] < first or seeds[-1] >= first + len(rewards):
        return None
    return [rewards[seed - first] for seed in seeds]


def success_table(results: dict) -> list[str]:
    """One row per loop on the initial conditions every loop has finished: coverage, success, the paired
    difference from sync and the robot's rate; lerobot-eval's own numbers on the same ICs as a reference."""
    from harness import fmt, wilson
    from harness.stats import bootstrap_ci, paired_difference

    episodes = results["episodes"]
    common = sorted(set.intersection(*(set(done) for done in episodes.values())), key=int)
    if not common:
        return ["(no initial condition finished in every loop yet)"]
    seeds = [int(seed) for seed in common]
    reward = {
        loop: np.array([done[seed]["max_reward"] for seed in common]) for loop, done in episodes.items()
    }
    success = {loop: np.array([done[seed]["success"] for seed in common]) for loop, done in episodes.items()}
    rates = {
        loop: float(np.median([b["achieved_hz"] for b in results["blocks"] if b["loop"] == loop]))
        for loop in episodes
    }
    reference = lerobot_eval_rewards(results, seeds)
    baseline = reward.get("sync")

    def row(name, rewards, successes, hz):
        low, high = bootstrap_ci(rewards)
        wins, n = int(np.sum(successes)), len(successes)
        win_low, win_high = wilson(wins, n)
        diff = "-"
        if baseline is not None and rewards is not baseline:
            d = paired_difference(rewards, baseline)
            diff = f"{d['mean']:+.3f} [{d['ci95'][0]:+.3f}, {d['ci95'][1]:+.3f}]"
        return [
            name,
            f"**{rewards.mean():.3f}** [{low:.3f}, {high:.3f}]",
            f"{100 * wins / n:.0f}% [{100 * win_low:.0f}, {100 * win_high:.0f}]",
            diff,
            fmt(hz, ".2f"),
        ]

    rows = [row(loop_label(loop), reward[loop], success[loop], rates[loop]) for loop in episodes]
    if reference is not None:
        reference = np.array(reference)  # success: max reward 1, i.e. coverage >= 0.95 (gym_pusht)
        rows.append(row("lerobot-eval (no clock; its 200-IC run)", reference, reference >= 1.0, None))
    header = [
        f"loop ({len(common)} ICs, seeds {seeds[0]}-{seeds[-1]})",
        "coverage: mean [95% CI]",
        "success [95% CI]",
        "coverage - sync, paired [95% CI]",
        "achieved Hz",
    ]
    return markdown_table(header, "lrrrr", rows)


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--sizes", default="4x128,8x256", help="LAYERSxWIDTH,...")
    parser.add_argument(
        "--modes",
        type=parse_list,
        default=list(MODES),
        help=f"of {list(MODES)}; with --success also async_latest (--aggregate_fn_name=latest_only)",
    )
    parser.add_argument(
        "--actions-per-chunk",
        type=parse_ints,
        default=[8, 15],
        help="robot_client --actions_per_chunk, one async row each (PAM gives at most 15)",
    )
    parser.add_argument(
        "--threshold",
        type=float,
        default=1.0,
        help="robot_client --chunk_size_threshold (1.0: every observation, as PAM's 2-frame history needs)",
    )
    parser.add_argument("--duration", type=float, default=15.0, help="seconds of control per run")
    parser.add_argument("--repeats", type=int, default=3, help="runs per row (interleaved); rows are medians")
    parser.add_argument("--fps", type=float, default=10.0)
    parser.add_argument("--threads", type=int, default=1, help="OMP_NUM_THREADS for the policy side")
    parser.add_argument("--inference-steps", type=int, default=16, help="K for lerobot-rollout (as saved)")
    parser.add_argument("--rtc-queue-threshold", type=int, default=8)
    parser.add_argument("--rtc-execution-horizon", type=int, default=8)
    parser.add_argument("--work-dir", type=Path, default=REPO / "bench_runs" / "async_inference")
    parser.add_argument("--output", type=Path, default=RESULTS)
    parser.add_argument("--success", action="store_true", help="measure task success (see above)")
    parser.add_argument("--report", action="store_true", help="with --success: the table from the results")
    parser.add_argument("--checkpoint", type=Path, default=SHIPPED_IMAGE, help="--success: the policy")
    parser.add_argument("--episodes", type=int, default=50, help="--success: initial conditions per loop")
    parser.add_argument("--first-seed", type=int, default=300000, help="--success: the first IC's seed")
    parser.add_argument("--block", type=int, default=10, help="--success: episodes per process")
    parser.add_argument(
        "--episode-steps",
        type=int,
        default=300,
        help="--success: pusht_sim's episode_length (Push-T's limit)",
    )
    parser.add_argument(
        "--success-chunk", type=int, default=15, help="--success: the async client's --actions_per_chunk"
    )
    parser.add_argument("--success-output", type=Path, default=SUCCESS_RESULTS)
    args = parser.parse_args()
    allowed = SUCCESS_MODES if args.success else MODES
    unknown = [mode for mode in args.modes if mode not in allowed]
    if unknown:
        parser.error(
            f"--modes {unknown}: choose from {list(allowed)}"
            + ("" if args.success else " (async_latest: with --success)")
        )
    args.work_dir.mkdir(parents=True, exist_ok=True)
    log = args.work_dir / "log.txt"
    if args.success:
        results = read_json(args.success_output, {}) if args.report else run_success(args, log)
        print("\n".join(success_table(results)))
        return
    load = os.getloadavg()[0]
    rows = [row for size in parse_sizes(args.sizes) for row in rows_for(size, args, log)]
    result = {
        "command": "python benchmarks/bench_async_inference.py " + " ".join(sys.argv[1:]),
        "rows": rows,
        "cpu": cpu_name(),
        "vcpus": os.cpu_count(),
        "threads": args.threads,
        "duration_s": args.duration,
        "repeats": args.repeats,
        "chunk_size_threshold": args.threshold,
        "load_average_1min_at_start": load,
        "load_average_1min_at_end": os.getloadavg()[0],
        "date": time.strftime("%Y-%m-%d"),
    }
    write_json(args.output, result)
    print("\n".join(table(rows)))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
