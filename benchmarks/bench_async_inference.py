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
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from harness import make_parser, markdown_table, parse_ints, parse_list, parse_sizes, write_json
from harness.rollout import image_checkpoint, rollout

from lerobot_pam.precision import cpu_name
from lerobot_pam.remote_checks import accepts_connections

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
RESULTS = REPO / "benchmarks" / "results" / "async_inference.json"
RENAME = '{"observation.images.top": "observation.image"}'
CHUNK_MARKER = "PAM chunk for observation #"
RUN_KEYS = ("achieved_hz", "actions", "interval_ms_median", "interval_ms_p90", "interval_ms_max")


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def launch(cmd: list[str], log: Path, cwd: Path, threads: int) -> subprocess.Popen:
    """Start `cmd` in `cwd` (LeRobot's server and client write ./logs there), output appended to `log`."""
    env = {
        **os.environ,
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
        "HF_HUB_OFFLINE": "1",
        "PYTHONWARNINGS": "ignore",
    }
    with log.open("a") as handle:
        handle.write(f"\n$ {' '.join(cmd)}\n")
        handle.flush()
        return subprocess.Popen(cmd, stdout=handle, stderr=subprocess.STDOUT, env=env, cwd=cwd)


def wait_until(condition, timeout: float, what: str, process: subprocess.Popen, log: Path) -> None:
    """Poll `condition` until true; a timeout, or `process` exiting first, raises naming `what` and `log`."""
    deadline = time.monotonic() + timeout
    while not condition():
        if process.poll() is not None or time.monotonic() > deadline:
            raise SystemExit(f"gave up waiting for {what} (exit {process.poll()}); see {log}")
        time.sleep(0.2)


def stop(process: subprocess.Popen, sig: int, timeout: float = 30) -> None:
    if process.poll() is None:
        process.send_signal(sig)
    try:
        process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(10)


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


def async_run(ckpt: Path, actions_per_chunk: int, server: tuple[int, Path], args, log: Path) -> dict:
    """LeRobot's robot_client on pusht_sim against the server for --duration s after its first chunk:
    the robot's rate and the latency of the chunks the server sent it."""
    (port, server_log), work = server, args.work_dir
    summary, offset = work / "summary_async.json", len(server_log.read_text())
    summary.unlink(missing_ok=True)
    client_cmd = [
        sys.executable,
        "-m",
        "lerobot.async_inference.robot_client",
        "--robot.type=pusht_sim",
        f"--robot.summary_path={summary}",
        f"--robot.calibration_dir={work / 'calibration'}",
        f"--server_address=127.0.0.1:{port}",
        "--policy_type=pam",
        f"--pretrained_name_or_path={ckpt}",
        "--policy_device=cpu",
        f"--actions_per_chunk={actions_per_chunk}",
        f"--chunk_size_threshold={args.threshold:g}",
        f"--fps={args.fps:g}",
    ]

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


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--sizes", default="4x128,8x256", help="LAYERSxWIDTH,...")
    parser.add_argument("--modes", type=parse_list, default=["sync", "rtc", "async"])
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
    args = parser.parse_args()
    args.work_dir.mkdir(parents=True, exist_ok=True)
    log = args.work_dir / "log.txt"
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
