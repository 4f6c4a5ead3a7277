"""What a camera observation of ALOHA costs to render on a CPU: before (gym_aloha's frame) and after.

gym_aloha renders its top camera at 480 x 640 with a 4096^2 shadow map and 4x multisampling; a
policy trained on a CPU reads a small frame. Rows, each through `AlohaStateEnv` (gym_aloha's own
MuJoCo model and camera), timed as `physics.render` of the top camera at one TransferCube state:

  - before: 480 x 640, gym_aloha's settings (what `--env.type=aloha` renders, then resizes);
  - 96 x 128 with gym_aloha's settings (rendered small, same look);
  - 96 x 128 without multisampling, without shadows, and without both (the camera env's default,
    `--env.obs_type=pixels_agent_pos`).

Each row builds its own env (the settings are read when the GL context is made), renders --warmup
frames, then times --frames renders; the table gives the median and the 10th-90th percentiles in
ms, and one k = 10 control step of the camera env (10 physics steps and one frame) for scale.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_aloha_render.py   # -> results/aloha_render.json, ~1 min
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np
from harness import make_parser, markdown_table, write_json

from lerobot_pam.aloha import ensure_mujoco_gl

RESULTS = Path(__file__).resolve().parent / "results" / "aloha_render.json"
# label, (height, width), shadows, multisampling
ROWS = (
    ("before: gym_aloha's frame", (480, 640), True, True),
    ("96 x 128, gym_aloha's settings", (96, 128), True, True),
    ("96 x 128, no multisampling", (96, 128), True, False),
    ("96 x 128, no shadows", (96, 128), False, True),
    ("after: 96 x 128, neither (the camera env's default)", (96, 128), False, False),
)


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def time_renders(
    size: tuple[int, int], shadows: bool, antialias: bool, warmup: int, frames: int
) -> list[float]:
    """Milliseconds of each of `frames` top-camera renders at `size`, after `warmup` untimed ones."""
    from lerobot_pam.aloha.state_env import AlohaStateEnv

    env = AlohaStateEnv(
        "transfer_cube",
        obs_type="pixels_agent_pos",
        observation_height=size[0],
        observation_width=size[1],
        render_shadows=shadows,
        render_antialias=antialias,
    )
    env.reset(seed=0)
    for _ in range(warmup):
        env._frame(*size)
    times = []
    for _ in range(frames):
        start = time.perf_counter()
        env._frame(*size)
        times.append(1e3 * (time.perf_counter() - start))
    env.close()
    return times


def time_control_steps(steps: int) -> list[float]:
    """Milliseconds of each of `steps` k = 10 steps of the camera env (physics and its one frame)."""
    from lerobot_pam.aloha.state_env import AlohaStateEnv

    env = AlohaStateEnv("transfer_cube", action_repeat=10, obs_type="pixels_agent_pos")
    observation, _ = env.reset(seed=0)
    action = observation["agent_pos"].astype(np.float32)  # hold still: no contact events to vary the cost
    env.step(action)
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        env.step(action)
        times.append(1e3 * (time.perf_counter() - start))
    env.close()
    return times


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--frames", type=int, default=60, help="timed renders per row")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args()
    backend = ensure_mujoco_gl()
    from lerobot_pam.precision import cpu_name

    rows = []
    for label, size, shadows, antialias in ROWS:
        times = time_renders(size, shadows, antialias, args.warmup, args.frames)
        rows.append(
            {
                "label": label,
                "size": list(size),
                "shadows": shadows,
                "multisampling": antialias,
                "median_ms": statistics.median(times),
                "p10_ms": percentile(times, 10),
                "p90_ms": percentile(times, 90),
            }
        )
    step = time_control_steps(args.frames)
    payload = {
        "cpu": cpu_name(),
        "mujoco_gl": backend,
        "frames": args.frames,
        "rows": rows,
        "control_step_k10_ms": {
            "median": statistics.median(step),
            "p10": percentile(step, 10),
            "p90": percentile(step, 90),
        },
    }
    write_json(args.output, payload)
    before = rows[0]["median_ms"]
    table = markdown_table(
        ["frame", "median ms", "p10-p90 ms", "vs before"],
        "lrrr",
        [
            [
                r["label"],
                f"{r['median_ms']:.1f}",
                f"{r['p10_ms']:.1f}-{r['p90_ms']:.1f}",
                f"{before / r['median_ms']:.1f}x",
            ]
            for r in rows
        ],
    )
    print(f"{payload['cpu']}, MUJOCO_GL={backend}, {args.frames} frames a row")
    print("\n".join(table))
    s = payload["control_step_k10_ms"]
    print(f"one k = 10 control step of the camera env: {s['median']:.1f} ms ({s['p10']:.1f}-{s['p90']:.1f})")


if __name__ == "__main__":
    main()
