"""PAM on a robot control loop: does it hold Push-T's 10 Hz on this CPU with the action queue?

Two loops, both lerobot-rollout's own code on the simulated `pusht_sim` robot
(examples/lerobot_robot_pam_sim), `precise_sleep` to the next 100 ms tick as its strategies do:

  sync  (`--inference.type=sync`): each tick `robot.get_observation()` -> LeRobot's
        `SyncInferenceEngine` (prepare_observation_for_inference -> PAM preprocessor ->
        `select_action` -> postprocessor) -> `robot.send_action()`. PAM replans inline every
        n_action_steps = 8 ticks (encoder + K + k_lead denoiser calls) and pops its queue between.
  rtc   (`--inference.type=rtc`): LeRobot's `RTCInferenceEngine` replans in a background thread
        whenever <= `--rtc-queue-threshold` actions are left (chunks of 15 steps, guided onto the
        leftover); the control tick only pops the queue. A tick with an empty queue sends nothing.

Measured per observation type and loop, after `--warmup-replans` replans that are not counted:
replan latency (wall: median, p90, max; and the replanning thread's CPU time, which other
processes on the machine do not inflate), tick work (observation + engine + send_action) against
the 100 ms budget, the achieved rate (timed ticks / their wall time), ticks over budget and ticks
without an action.

The policy is untrained (timing does not depend on the weights) at PamConfig's defaults:
8 layers x 256, 4 heads, K = 16 DDIM steps, lead 1/8 (k_lead = 2, NFE 18), n_obs_steps 2,
horizon 16, n_action_steps 8. Features, normalization and sketch statistics come from the
embedded Push-T data. Keypoint observations (`observation.environment_state`) have no route
through lerobot-rollout, so for them the frame is built from `PushTSim.block_keypoints()` (what
an object tracker would report); images come from the robot's camera as in lerobot-rollout.

    python benchmarks/bench_robot_loop.py                    # keypoints + image, sync + rtc, ~2 min
    python benchmarks/bench_robot_loop.py --threads 1        # one torch thread (shared machines)
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from harness import make_parser, markdown_table, parse_sizes, write_json

RESULTS = Path(__file__).resolve().parent / "results" / "robot_loop.json"
OBS_TYPES = {"keypoints": "environment_state_agent_pos", "image": "pixels_agent_pos"}


def make_policy(obs_type: str, overrides: dict):
    """An untrained PAM (PamConfig defaults unless overridden) with processors fitted on the embedded data."""
    from harness.policy_cost import embedded_meta, policy_for, processors_for

    meta = embedded_meta(obs_type)
    policy = policy_for(meta, **overrides).eval()
    pre, post = processors_for(policy.config, meta)
    return policy, pre, post


def observation_frame(robot, raw: dict, obs_type: str, camera: str) -> dict:
    """What lerobot-rollout's build_dataset_frame hands the engine, in the policy's key names."""
    frame = {"observation.state": np.array([raw["x.pos"], raw["y.pos"]], dtype=np.float32)}
    if obs_type == OBS_TYPES["image"]:
        frame["observation.image"] = raw[camera]
    else:
        frame["observation.environment_state"] = robot.block_keypoints()
    return frame


def policy_summary(policy) -> dict:
    config = policy.config
    return {
        "n_layers": config.n_layers,
        "dim_model": config.dim_model,
        "num_inference_steps": config.num_inference_steps,
        "sketch_lead": config.sketch_lead,
        "nfe": policy.num_function_evaluations,
        "n_action_steps": config.n_action_steps,
        "parameters_m": sum(p.numel() for p in policy.model.parameters()) / 1e6,
    }


def loop_summary(
    replan_s: list[float], replan_cpu_s: list[float], work: list[float], ticks_wall: float, args
) -> dict:
    ms = lambda values, q: float(np.percentile(values, q) * 1e3) if values else float("nan")  # noqa: E731
    interval = 1.0 / args.fps
    achieved = len(work) / ticks_wall
    return {
        "ticks": len(work),
        "replans": len(replan_s),
        "replan_ms_median": ms(replan_s, 50),
        "replan_ms_p90": ms(replan_s, 90),
        "replan_ms_max": ms(replan_s, 100),
        "replan_cpu_ms_median": ms(replan_cpu_s, 50),
        "tick_work_ms_median": ms(work, 50),
        "tick_work_ms_p90": ms(work, 90),
        "ticks_over_budget": int(sum(w > interval for w in work)),
        "achieved_hz": achieved,
        "target_hz": args.fps,
        "holds_rate": bool(achieved >= 0.98 * args.fps),
    }


def make_robot(args):
    from lerobot_robot_pam_sim import PushTSim, PushTSimConfig

    robot = PushTSim(PushTSimConfig(calibration_dir=Path(args.scratch) / "calibration", episode_length=0))
    robot.connect()
    return robot


def run_sync(obs_name: str, args) -> dict:
    """lerobot-rollout --inference.type=sync: the replan runs inline, on the control tick."""
    from lerobot.rollout.inference.sync import SyncInferenceEngine
    from lerobot.utils.robot_utils import precise_sleep

    obs_type = OBS_TYPES[obs_name]
    policy, pre, post = make_policy(obs_type, policy_overrides(args))
    dataset_features = {"action": {"dtype": "float32", "shape": (2,), "names": ["x.pos", "y.pos"]}}
    engine = SyncInferenceEngine(
        policy, pre, post, dataset_features, ["x.pos", "y.pos"], task="", device="cpu", robot_type="pusht_sim"
    )
    robot = make_robot(args)
    engine.reset()
    interval = 1.0 / args.fps
    replan, replan_cpu, work, tick_start = [], [], [], []
    warmup_ticks = args.warmup_replans * policy.config.n_action_steps
    try:
        for tick in range(warmup_ticks + args.ticks):
            start = time.perf_counter()
            raw = robot.get_observation()
            frame = observation_frame(robot, raw, obs_type, robot.config.camera)
            replanning = len(policy._queues["action"]) == 0
            before, before_cpu = time.perf_counter(), time.thread_time()
            action = engine.get_action(frame)
            engine_s, engine_cpu_s = time.perf_counter() - before, time.thread_time() - before_cpu
            robot.send_action({"x.pos": float(action[0]), "y.pos": float(action[1])})
            busy = time.perf_counter() - start
            if tick >= warmup_ticks:
                if replanning:
                    replan.append(engine_s)
                    replan_cpu.append(engine_cpu_s)
                work.append(busy)
                tick_start.append(start)
            precise_sleep(max(interval - busy, 0.0))
        end = time.perf_counter()
    finally:
        robot.disconnect()
    return {
        "obs": obs_name,
        "mode": "sync",
        **policy_summary(policy),
        **loop_summary(replan, replan_cpu, work, end - tick_start[0], args),
    }


def run_rtc(obs_name: str, args) -> dict:
    """lerobot-rollout --inference.type=rtc: replans in a background thread while the loop pops the queue."""
    from lerobot.policies.rtc.configuration_rtc import RTCConfig
    from lerobot.rollout.inference.rtc import RTCInferenceEngine
    from lerobot.rollout.robot_wrapper import ThreadSafeRobot
    from lerobot.utils.robot_utils import precise_sleep

    obs_type = OBS_TYPES[obs_name]
    policy, pre, post = make_policy(obs_type, policy_overrides(args))
    rtc = RTCConfig(execution_horizon=args.rtc_execution_horizon)
    policy.config.rtc_config = rtc
    calls: list[tuple[float, float, float]] = []  # (start, wall s, thread cpu s) of each chunk
    sample = policy.predict_action_chunk

    def timed(*a, **kw):
        start, cpu = time.perf_counter(), time.thread_time()
        out = sample(*a, **kw)
        calls.append((start, time.perf_counter() - start, time.thread_time() - cpu))
        return out

    policy.predict_action_chunk = timed
    # The engine builds its frame with build_dataset_frame(hw_features, observation): name the
    # policy's keys directly (what --rename_map does in lerobot-rollout).
    hw_features = {"observation.state": {"dtype": "float32", "shape": (2,), "names": ["x.pos", "y.pos"]}}
    if obs_type == OBS_TYPES["image"]:
        hw_features["observation.image"] = {
            "dtype": "video",
            "shape": (96, 96, 3),
            "names": ["height", "width", "channels"],
        }
    else:
        names = [f"keypoint_{i}" for i in range(16)]
        hw_features["observation.environment_state"] = {"dtype": "float32", "shape": (16,), "names": names}
    robot = make_robot(args)
    engine = RTCInferenceEngine(
        policy,
        pre,
        post,
        ThreadSafeRobot(robot),
        rtc,
        hw_features,
        task="",
        fps=args.fps,
        device="cpu",
        rtc_queue_threshold=args.rtc_queue_threshold,
    )
    interval = 1.0 / args.fps
    work, tick_start, starved = [], [], 0
    try:
        engine.reset()
        engine.start()
        engine.resume()
        tick = 0
        while tick < args.ticks:
            start = time.perf_counter()
            raw = robot.get_observation()
            observation = dict(raw)
            if obs_type == OBS_TYPES["image"]:
                observation["observation.image"] = raw[robot.config.camera]
            else:
                observation.update({f"keypoint_{i}": float(v) for i, v in enumerate(robot.block_keypoints())})
            engine.notify_observation(observation)
            action = engine.get_action(None)
            warm = len(calls) > args.warmup_replans
            if action is not None:
                robot.send_action({"x.pos": float(action[0]), "y.pos": float(action[1])})
            busy = time.perf_counter() - start
            if warm:
                starved += action is None
                work.append(busy)
                tick_start.append(start)
                tick += 1
            precise_sleep(max(interval - busy, 0.0))
            if engine.failed:
                raise RuntimeError("the RTC inference thread failed (see the log)")
        end = time.perf_counter()
    finally:
        engine.stop()
        robot.disconnect()
    timed_calls = [c for c in calls if c[0] >= tick_start[0]]
    summary = loop_summary(
        [c[1] for c in timed_calls], [c[2] for c in timed_calls], work, end - tick_start[0], args
    )
    summary["starved_ticks"] = starved  # ticks with an empty queue: no action sent
    summary["holds_rate"] = bool(summary["holds_rate"] and starved == 0)
    return {
        "obs": obs_name,
        "mode": "rtc",
        "rtc_execution_horizon": args.rtc_execution_horizon,
        "rtc_queue_threshold": args.rtc_queue_threshold,
        **policy_summary(policy),
        **summary,
    }


def policy_overrides(args) -> dict:
    overrides = {"num_inference_steps": args.steps, "sketch_lead": args.lead}
    if args.layers:
        overrides["n_layers"] = args.layers
    if args.dim:
        overrides["dim_model"] = args.dim
    return overrides


def machine() -> dict:
    cpu = subprocess.run(
        ["sh", "-c", "grep -m1 'model name' /proc/cpuinfo | cut -d: -f2"], capture_output=True, text=True
    )
    return {
        "nproc": os.cpu_count(),
        "cpu_model": cpu.stdout.strip(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "torch_threads": torch.get_num_threads(),
    }


def table(rows: list[dict]) -> str:
    header = [
        "obs",
        "inference",
        "PAM",
        "NFE",
        "replan wall median / p90 / max (ms)",
        "replan CPU median (ms)",
        "tick work p90 (ms)",
        "achieved rate (Hz)",
        "ticks over 100 ms",
        "ticks without action",
    ]
    return "\n".join(
        markdown_table(
            header,
            "l" * len(header),
            [
                [
                    r["obs"],
                    r["mode"],
                    f"{r['n_layers']} x {r['dim_model']}, K={r['num_inference_steps']}, lead {r['sketch_lead']:g}",
                    r["nfe"],
                    f"{r['replan_ms_median']:.0f} / {r['replan_ms_p90']:.0f} / {r['replan_ms_max']:.0f}",
                    f"{r['replan_cpu_ms_median']:.0f}",
                    f"{r['tick_work_ms_p90']:.0f}",
                    f"{r['achieved_hz']:.2f} of {r['target_hz']:g}",
                    f"{r['ticks_over_budget']} of {r['ticks']}",
                    r.get("starved_ticks", 0),
                ]
                for r in rows
            ],
        )
    )


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--obs", nargs="+", choices=sorted(OBS_TYPES), default=["keypoints", "image"])
    parser.add_argument("--ticks", type=int, default=160, help="timed control ticks per observation type")
    parser.add_argument("--warmup-replans", type=int, default=2)
    parser.add_argument("--fps", type=float, default=10.0)
    parser.add_argument("--steps", type=int, default=16, help="K, base denoising steps")
    parser.add_argument("--lead", type=float, default=0.125, help="sketch lead eta")
    parser.add_argument("--layers", type=int, default=None, help="override n_layers (default: PamConfig's)")
    parser.add_argument("--dim", type=int, default=None, help="override dim_model (default: PamConfig's)")
    parser.add_argument(
        "--sizes", default=None, help="backbone sweep LAYERSxWIDTH,... (overrides --layers/--dim)"
    )
    parser.add_argument("--mode", nargs="+", choices=["sync", "rtc"], default=["sync", "rtc"])
    parser.add_argument(
        "--rtc-queue-threshold", type=int, default=12, help="RTC replans when this few actions are left"
    )
    parser.add_argument("--rtc-execution-horizon", type=int, default=8)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--scratch", default="/tmp/pam_bench_robot_loop")
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    load = os.getloadavg()[0]
    runners = {"sync": run_sync, "rtc": run_rtc}
    rows = []
    for layers, dim in parse_sizes(args.sizes):
        if args.sizes:
            args.layers, args.dim = layers, dim
        rows += [runners[mode](name, args) for name in args.obs for mode in args.mode]
    result = {
        "command": "python benchmarks/bench_robot_loop.py " + " ".join(sys.argv[1:]),
        "rows": rows,
        "load_average_1min_at_start": load,
        "load_average_1min_at_end": os.getloadavg()[0],
        "machine": machine(),
    }
    write_json(args.output, result)
    print(table(rows))
    print(
        f"\nload average (1 min) {load:.2f} -> {result['load_average_1min_at_end']:.2f}; wrote {args.output}"
    )


if __name__ == "__main__":
    main()
