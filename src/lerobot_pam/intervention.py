"""Sketch dependence, offline (the paper's Figure 7 and Appendix C.3): do the actions read the sketch?

At one dataset frame the observation and the initial action noise are held fixed, and the
sketch denoising trajectory is replaced by a donor's at matching noise levels:

1. Record. Sample with a donor observation and its own sketch noise, keeping the sketch state
   (normalized, relative to the current configuration, at its noise level) that the network
   reads at every call of the staggered schedule.
2. Replay. Sample at the target observation with a fixed action noise and overwrite the sketch
   stream with the recorded state at every call, so the sketch's own updates never take effect.
   (Replaying at every call is the same, for the actions, as replaying at each action-updating
   call: the calls that hold the actions discard the action output.)

Three sketch sets, each `--num-sketches` sketch noises xi_i (shared by the sets) times
`--num-action-noises` action noises eps_j (shared by all):
  native      donor = the target frame itself
  same_route  donor = `--donor-same-offset` frames away in the same episode (default: the preceding one)
  diff_route  donor = `--donor-different`, a frame whose remaining route differs (a later frame or
              another episode)
Comparisons, as the RMS Euclidean displacement between paired predicted action positions
(unnormalized: pixels for Push-T) at each action step:
  same route     native(xi_i, eps_j)     vs same_route(xi_i, eps_j)
  different route same_route(xi_i, eps_j) vs diff_route(xi_i, eps_j)  (the two transplanted sets)
  action noise   native(xi_i, eps_j)     vs native(xi_i, eps_j') for j < j' (sketch fixed)

    lerobot-pam-intervene --policy.path=<pretrained_model> --dataset.root=data/pusht_keypoints \\
        --dataset.repo_id=local/pusht_keypoints --frame-index=120 --donor-different=+40

Many frames (the spread over observations, PAM issue 12): `--frame-index=60,400,1210` names them, or
`--num-frames=12 [--episodes=0,3,7] [--frame-seed=0]` draws them. Drawing visits the episodes in a
seeded random order, round-robin, so 12 frames over 206 episodes come from 12 episodes; within an
episode it takes distinct frames uniformly among those whose two donors stay inside the episode
without clamping (never the target itself). Every frame is run with the same `--seed`, i.e. the same
sketch and action noises (common random numbers): the frames differ only in their observations, so
the spread over frames is the observation's, not a fresh noise draw's. Per comparison and action step
the output gives the median over frames, the 25-75 % interquartile range and min/max, and per frame
the ratio different_route / same_route at action step 8.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from lerobot_pam.sampler import Call

SketchHook = Callable[[int, Call, Tensor], Tensor]
COMPARISONS = {
    "same_route": ("native", "same_route"),
    "different_route": ("same_route", "diff_route"),
    "action_noise": ("native", "native"),  # pairs differ in the action noise only
}
REPORT_STEP = 8  # the paper reports the displacement at action step 8


# ------------------------------------------------------------------ recording and replay


class SketchRecorder:
    """Keeps the sketch state read at every call; `trajectory` is (num_calls, B, M-1, d_q)."""

    def __init__(self):
        self.states: list[Tensor] = []

    def __call__(self, k: int, call: Call, sketch: Tensor) -> Tensor:
        self.states.append(sketch.clone())
        return sketch

    @property
    def trajectory(self) -> Tensor:
        return torch.stack(self.states)


class SketchReplay:
    """Overwrites the sketch stream with a recorded trajectory, call by call. Paper: App. C.3 (donor replay)."""

    def __init__(self, trajectory: Tensor):
        self.trajectory = trajectory
        self.calls = 0

    def __call__(self, k: int, call: Call, sketch: Tensor) -> Tensor:
        if k >= len(self.trajectory):
            raise ValueError(
                f"The recorded trajectory has {len(self.trajectory)} calls; the schedule has more."
            )
        self.calls += 1
        return self.trajectory[k].to(device=sketch.device, dtype=sketch.dtype)


def record_sketch(policy, batch: dict, action_noise: Tensor, sketch_noise: Tensor) -> tuple[Tensor, Tensor]:
    """Sample once; returns (normalized actions (B, n, d_a), sketch trajectory (calls, B, M-1, d_q))."""
    recorder = SketchRecorder()
    policy.reset()
    actions = policy.predict_action_chunk(
        batch, noise=action_noise, sketch_noise=sketch_noise, sketch_hook=recorder
    )
    return actions, recorder.trajectory


def replay_sketch(policy, batch: dict, action_noise: Tensor, trajectory: Tensor) -> Tensor:
    """Sample at `batch` with `action_noise`, the sketch stream replaced by `trajectory`."""
    replay = SketchReplay(trajectory)
    policy.reset()
    # the sketch noise is overwritten at the first call; pass the recorded start to draw nothing
    actions = policy.predict_action_chunk(
        batch, noise=action_noise, sketch_noise=trajectory[0], sketch_hook=replay
    )
    if replay.calls != len(trajectory):
        raise RuntimeError(f"Replayed {replay.calls} calls of a {len(trajectory)}-call trajectory.")
    return actions


# ------------------------------------------------------------------ the policy and the frames


def set_sampling(
    policy, sampler: str | None = None, num_inference_steps: int | None = None, lead: float | None = None
):
    """Change a loaded PAM policy's sampler / K / lead; rebuilds its objective and schedule."""
    from lerobot_pam.objectives import make_objective

    if sampler is not None:
        policy.config.sampler = sampler
    if num_inference_steps is not None:
        policy.config.num_inference_steps = num_inference_steps
    if lead is not None:
        policy.config.sketch_lead = lead
    policy.objective = make_objective(policy.config)
    policy.schedule = policy._build_schedule()
    return policy


def observation_window(dataset, index: int, keys: list[str]) -> dict[str, Tensor]:
    """The frame's n_obs_steps observation window (1, n_obs, ...) for `keys` (dataset with delta_timestamps)."""
    frame = dataset[index]
    return {key: frame[key][None] for key in keys}


def open_dataset(repo_id: str, root: str | Path, config):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    keys = list(config.input_features)
    missing = [k for k in keys if k not in meta.features]
    if missing:
        raise SystemExit(f"The dataset at {root} lacks the policy's inputs {missing}.")
    delta = {key: [i / meta.fps for i in config.observation_delta_indices] for key in keys}
    return LeRobotDataset(repo_id, root=root, delta_timestamps=delta), keys


def episode_table(meta) -> dict[int, tuple[int, int]]:
    """episode_index -> (first global index, end global index) from LeRobot dataset metadata."""
    episodes = meta.episodes
    return {
        int(episode): (int(start), int(end))
        for episode, start, end in zip(
            episodes["episode_index"],
            episodes["dataset_from_index"],
            episodes["dataset_to_index"],
            strict=True,
        )
    }


def locate(bounds: dict[int, tuple[int, int]], index: int) -> tuple[int, int, int]:
    """(episode_index, first global index, end global index) of the episode holding `index`."""
    for episode, (start, end) in bounds.items():
        if start <= index < end:
            return episode, start, end
    total = max(end for _, end in bounds.values())
    raise ValueError(
        f"Frame index {index} is outside the dataset (0..{total - 1}); pass a global index in that range."
    )


def episode_bounds(dataset, index: int) -> tuple[int, int, int]:
    """(episode_index, first global index, end global index) of the episode holding `index`."""
    return locate(episode_table(dataset.meta), index)


def frame_info(dataset, index: int) -> dict:
    episode, start, _ = episode_bounds(dataset, index)
    return {"index": index, "episode": episode, "frame_in_episode": index - start}


def parse_donor(spec: str | int) -> tuple[bool, int]:
    """'+k' / '-k' -> (True, +-k), frames from the target in its episode; 'n' -> (False, n), global index n."""
    text = str(spec).strip()
    try:
        value = int(text)
    except ValueError:
        raise ValueError(
            f"Donor {text!r} is neither '+k'/'-k' (frames from the target) nor a global index."
        ) from None
    return text[:1] in ("+", "-"), value


def resolve_donor(dataset, target: int, spec: str | int) -> int:
    """'+k' / '-k': k frames from the target in its episode (clamped to the episode); 'n': global index n."""
    relative, value = parse_donor(spec)
    if relative:
        _, start, end = episode_bounds(dataset, target)
        return min(max(target + value, start), end - 1)
    episode_bounds(dataset, value)
    return value


def donor_indices(dataset, target: int, same_offset: int, different: str | int) -> dict[str, int]:
    """The three sets' observation frames; warns (stderr) where a donor leaves the episode and is clamped."""
    indices = {"native": target}
    for name, spec in (("same_route", f"{same_offset:+d}"), ("diff_route", different)):
        indices[name] = resolve_donor(dataset, target, spec)
        relative, value = parse_donor(spec)
        if relative and indices[name] != target + value:
            same = " = the target, so this comparison measures nothing" if indices[name] == target else ""
            print(
                f"warning: frame {target}: the {name} donor {spec} leaves the episode; clamped to "
                f"{indices[name]}{same}. Use --num-frames to draw frames whose donors stay inside.",
                file=sys.stderr,
            )
    return indices


# ------------------------------------------------------------------ choosing the target frames


def parse_indices(text: str) -> list[int]:
    """'60,400,1210' -> [60, 400, 1210]: the argparse type of --frame-index and --episodes."""
    try:
        values = [int(part) for part in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a comma-separated list of integers (e.g. 60,400,1210)."
        ) from None
    if len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"{text!r} repeats an index; list each one once.")
    return values


def valid_targets(start: int, end: int, same_offset: int, different: str | int) -> np.ndarray:
    """Global indices in the episode [start, end) whose two donors resolve, unclamped, to frames other than
    the target: a relative donor ('+k'/'-k') must land inside the episode; a global one must not be the target."""
    targets = np.arange(start, end)  # (frames,)
    valid = np.ones(len(targets), dtype=bool)  # (frames,)
    for spec in (f"{same_offset:+d}", different):
        relative, value = parse_donor(spec)
        donors = targets + value if relative else np.full_like(targets, value)  # (frames,)
        valid &= donors != targets
        if relative:
            valid &= (start <= donors) & (donors < end)
    return targets[valid]


def draw_targets(
    bounds: dict[int, tuple[int, int]],
    episodes: list[int] | None,
    num_frames: int,
    seed: int,
    same_offset: int,
    different: str | int,
) -> list[int]:
    """`num_frames` distinct target frames (sorted global indices), round-robin over `episodes` (default: all)
    visited in a seeded random order; within an episode uniformly among its `valid_targets`."""
    episodes = list(bounds) if episodes is None else list(episodes)
    unknown = sorted(set(episodes) - set(bounds))
    if unknown:
        raise ValueError(
            f"--episodes {unknown} are not in the dataset (episodes {min(bounds)}..{max(bounds)})."
        )
    if num_frames < 1:
        raise ValueError(f"--num-frames must be at least 1 (got {num_frames}).")
    rng = np.random.default_rng(seed)
    order = [episodes[i] for i in rng.permutation(len(episodes))]
    shares = Counter(order[i % len(order)] for i in range(num_frames))  # episode -> frames to draw there
    targets = []
    for episode, count in shares.items():
        start, end = bounds[episode]
        candidates = valid_targets(start, end, same_offset, different)  # (valid,)
        if len(candidates) == 0:
            raise ValueError(
                f"Episode {episode} (global frames {start}..{end - 1}) has no frame whose same-route donor "
                f"({same_offset:+d}) and different-route donor ({different}) both stay inside the episode and differ "
                "from the target; leave it out of --episodes or shorten --donor-same-offset / --donor-different."
            )
        if len(candidates) < count:
            raise ValueError(
                f"--num-frames {num_frames} puts {count} frames in episode {episode}, which has only {len(candidates)} "
                "valid target frames (both donors inside the episode); lower --num-frames or add episodes (--episodes)."
            )
        targets += rng.choice(candidates, count, replace=False).tolist()
    return sorted(targets)


def choose_targets(args, bounds: dict[int, tuple[int, int]]) -> list[int]:
    """The target frames named by --frame-index (in the given order) or drawn by --num-frames."""
    relative, value = parse_donor(args.donor_different)
    if not relative:
        locate(bounds, value)
    if args.frame_index is not None:
        for index in args.frame_index:
            locate(bounds, index)
        return list(args.frame_index)
    return draw_targets(
        bounds,
        args.episodes,
        args.num_frames,
        args.frame_seed or 0,
        args.donor_same_offset,
        args.donor_different,
    )


# ------------------------------------------------------------------ the experiment


def unnormalized_positions(post, actions: Tensor) -> Tensor:
    """Normalized actions (B, n, d_a) -> the action in its own units (B, n, d_a)."""
    num, steps, dim = actions.shape
    return post(actions.reshape(num * steps, dim)).reshape(num, steps, dim).float()


def rms_displacement(first: Tensor, second: Tensor) -> Tensor:
    """sqrt(mean over pairs of ||a - b||^2) per action step; inputs (pairs, n, d)."""
    return (first - second).pow(2).sum(-1).mean(0).sqrt()


def run_intervention(
    policy,
    pre,
    post,
    frames: dict[str, dict[str, Tensor]],
    num_sketches: int = 20,
    num_action_noises: int = 10,
    seed: int = 0,
) -> dict:
    """Record each set's sketch trajectories, replay them at the target and measure displacements.

    `frames` maps 'native' (the target), 'same_route' and 'diff_route' to raw observation windows.
    Returns the per-step RMS displacements and the predicted actions, all in the action's units.
    Paper: App. C.3, Fig. 7 (sketch intervention).
    """
    config = policy.config
    if not config.use_sketch:
        raise SystemExit("This checkpoint has no sketch (use_sketch=false): there is nothing to replace.")
    device = torch.device(config.device)
    generator = torch.Generator().manual_seed(seed)
    action_shape = (config.horizon, config.action_feature.shape[0])
    sketch_shape = (config.num_control_points - 1, config.sketch_dim)
    sketch_noise = torch.randn((num_sketches, *sketch_shape), generator=generator).to(device)
    action_noise = torch.randn((num_action_noises, *action_shape), generator=generator).to(device)
    batches = {name: pre(dict(window)) for name, window in frames.items()}

    def expand(batch: dict, num: int) -> dict:
        return {
            k: v.expand(num, *v.shape[1:]) if torch.is_tensor(v) and v.ndim and v.shape[0] == 1 else v
            for k, v in batch.items()
        }

    # 1. record: one run per sketch noise at each donor observation (the action noise is held: eps_0)
    trajectories = {}
    for name, batch in batches.items():
        _, trajectories[name] = record_sketch(
            policy,
            expand(batch, num_sketches),
            action_noise[:1].expand(num_sketches, *action_shape),
            sketch_noise,
        )
    # 2. replay every (sketch i, action noise j) at the target observation; row = i * J + j
    pairs = num_sketches * num_action_noises
    target = expand(batches["native"], pairs)
    noise = action_noise.repeat(num_sketches, 1, 1)
    positions = {}
    for name, trajectory in trajectories.items():
        actions = replay_sketch(policy, target, noise, trajectory.repeat_interleave(num_action_noises, dim=1))
        positions[name] = unnormalized_positions(post, actions).reshape(
            num_sketches, num_action_noises, -1, action_shape[1]
        )

    displacement = {}
    for comparison, (first, second) in COMPARISONS.items():
        a, b = positions[first], positions[second]
        if comparison == "action_noise":
            j, k = zip(*itertools.combinations(range(num_action_noises), 2), strict=True)
            a, b = a[:, list(j)], b[:, list(k)]
        displacement[comparison] = rms_displacement(a.flatten(0, 1), b.flatten(0, 1)).tolist()
    return {
        "displacement": displacement,
        "nfe": policy.num_function_evaluations,
        "positions": {name: value.tolist() for name, value in positions.items()},
    }


# ------------------------------------------------------------------ many frames: aggregation (pure)


def stack_curves(per_frame: list[dict]) -> dict[str, np.ndarray]:
    """Per comparison, every frame's RMS displacement curve: (frames, action steps)."""
    return {
        comparison: np.array([frame["displacement"][comparison] for frame in per_frame], dtype=float)
        for comparison in COMPARISONS
    }


def spread(curves: np.ndarray) -> dict[str, list[float]]:
    """Per action step over frames: median, 25 % and 75 % quantiles (linear interpolation), min, max.
    curves (frames, steps) -> lists of length steps."""
    q25, median, q75 = np.percentile(curves, [25, 50, 75], axis=0)  # each (steps,)
    return {
        "median": median.tolist(),
        "q25": q25.tolist(),
        "q75": q75.tolist(),
        "min": curves.min(0).tolist(),
        "max": curves.max(0).tolist(),
    }


def route_ratio(curves: dict[str, np.ndarray], step: int) -> list[float | None]:
    """Per frame, different_route / same_route at action `step` (1-based); None where same_route is 0."""
    different = curves["different_route"][:, step - 1]  # (frames,)
    same = curves["same_route"][:, step - 1]  # (frames,)
    return [float(d / s) if s > 0 else None for d, s in zip(different, same, strict=True)]


def exceed_counts(curves: dict[str, np.ndarray], step: int) -> dict[str, int]:
    """How many frames have different_route above same_route, above action_noise, and above both at `step`."""
    different = curves["different_route"][:, step - 1]  # (frames,)
    over_same = different > curves["same_route"][:, step - 1]  # (frames,)
    over_noise = different > curves["action_noise"][:, step - 1]  # (frames,)
    return {
        "frames": len(different),
        "different_over_same_route": int(over_same.sum()),
        "different_over_action_noise": int(over_noise.sum()),
        "different_over_both": int((over_same & over_noise).sum()),
    }


def aggregate(per_frame: list[dict], step: int) -> dict:
    """The spread of the displacement curves over frames, the route ratio and the counts at `step`."""
    curves = stack_curves(per_frame)
    ratio = route_ratio(curves, step)
    finite = [r for r in ratio if r is not None]
    q25, median, q75 = np.percentile(finite, [25, 50, 75]).tolist() if finite else (None, None, None)
    return {
        "num_frames": len(per_frame),
        "episodes": sorted({frame["episode"] for frame in per_frame}),
        "report_step": step,
        "displacement": {comparison: spread(values) for comparison, values in curves.items()},
        "ratio_different_over_same_route": {"per_frame": ratio, "median": median, "q25": q25, "q75": q75},
        "counts": exceed_counts(curves, step),
    }


# ------------------------------------------------------------------ plots and tables


LABELS = {
    "different_route": "different-route donors (transplanted sets)",
    "action_noise": "action-noise resampling (sketch fixed)",
    "same_route": "same-route donor vs native",
}


def _axes():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt, *plt.subplots(figsize=(5.5, 3.8))


def _finish(plt, fig, ax, path: Path, title: str, units: str) -> None:
    ax.set_xlabel("action step")
    ax.set_ylabel(f"RMS displacement ({units})")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot(result: dict, path: Path, title: str) -> None:
    """One frame: the three displacement curves."""
    plt, fig, ax = _axes()
    for comparison, label in LABELS.items():
        values = result["displacement"][comparison]
        ax.plot(range(1, len(values) + 1), values, marker="o", label=label)
    _finish(plt, fig, ax, path, title, result["units"])


def plot_frames(per_frame: list[dict], summary: dict, path: Path, title: str, units: str) -> None:
    """Many frames: per comparison the median curve, a shaded 25-75 % band and thin per-frame lines."""
    plt, fig, ax = _axes()
    curves = stack_curves(per_frame)
    for color, (comparison, label) in enumerate(LABELS.items()):
        stats = summary["displacement"][comparison]
        steps = np.arange(1, curves[comparison].shape[1] + 1)  # (steps,)
        ax.plot(steps, curves[comparison].T, color=f"C{color}", linewidth=0.6, alpha=0.35)
        ax.fill_between(steps, stats["q25"], stats["q75"], color=f"C{color}", alpha=0.2, linewidth=0)
        ax.plot(steps, stats["median"], color=f"C{color}", marker="o", linewidth=2, label=f"{label}, median")
    _finish(plt, fig, ax, path, title, units)


def print_single(frame: dict, bounds: tuple[int, int], step: int, units: str) -> None:
    start, end = bounds
    same, different = frame["donors"]["same_route"]["index"], frame["donors"]["diff_route"]["index"]
    print(
        f"frame {frame['index']} (episode {frame['episode']}, frames {start}..{end - 1}); same-route donor {same}, "
        f"different-route donor {different}; NFE {frame['nfe']}"
    )
    print(f"\n| comparison | RMS displacement at action step {step} ({units}) |\n|---|---:|")
    for comparison in ("different_route", "action_noise", "same_route"):
        print(f"| {comparison.replace('_', ' ')} | {frame['displacement'][comparison][step - 1]:.2f} |")


def print_aggregate(summary: dict, units: str) -> None:
    step, counts, ratio = (
        summary["report_step"],
        summary["counts"],
        summary["ratio_different_over_same_route"],
    )
    print(f"{summary['num_frames']} frames from {len(summary['episodes'])} episodes {summary['episodes']}")
    print(
        f"\n| comparison | median at step {step} ({units}) | IQR | min-max over frames |\n|---|---:|---:|---:|"
    )
    for comparison in ("different_route", "action_noise", "same_route"):
        stats = {key: values[step - 1] for key, values in summary["displacement"][comparison].items()}
        print(
            f"| {comparison.replace('_', ' ')} | {stats['median']:.2f} | {stats['q25']:.2f}-{stats['q75']:.2f} "
            f"| {stats['min']:.2f}-{stats['max']:.2f} |"
        )
    frames = counts["frames"]
    print(
        f"\ndifferent route > same route in {counts['different_over_same_route']}/{frames} frames, "
        f"> action noise in {counts['different_over_action_noise']}/{frames}, "
        f"> both in {counts['different_over_both']}/{frames}"
    )
    if ratio["median"] is not None:
        print(
            f"different / same route at step {step}: median {ratio['median']:.2f} "
            f"(IQR {ratio['q25']:.2f}-{ratio['q75']:.2f})"
        )


# ------------------------------------------------------------------ the command


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lerobot-pam-intervene",
        description="Sketch dependence (PAM Figure 7): replace the sketch denoising trajectory with donor "
        "sketches at matching noise levels and measure how far the predicted actions move.",
    )
    parser.add_argument(
        "--policy.path", dest="policy_path", required=True, help="PAM pretrained_model folder"
    )
    parser.add_argument("--dataset.root", dest="dataset_root", required=True)
    parser.add_argument(
        "--dataset.repo_id", dest="repo_id", default=None, help="default: local/<root folder name>"
    )
    parser.add_argument(
        "--frame-index",
        type=parse_indices,
        default=None,
        help="global dataset index of the target frame, or several, comma-separated (60,400,1210)",
    )
    parser.add_argument(
        "--num-frames",
        type=int,
        default=None,
        help="instead of --frame-index: draw this many target frames, round-robin over --episodes",
    )
    parser.add_argument(
        "--episodes",
        type=parse_indices,
        default=None,
        help="with --num-frames: episodes to draw from, comma-separated (default: all)",
    )
    parser.add_argument(
        "--frame-seed", type=int, default=None, help="with --num-frames: seed of the draw (default 0)"
    )
    parser.add_argument(
        "--donor-same-offset", type=int, default=-1, help="same-route donor, frames from the target"
    )
    parser.add_argument(
        "--donor-different",
        default="+40",
        help="different-route donor: '+k'/'-k' frames within the episode, or a global index",
    )
    parser.add_argument("--num-sketches", type=int, default=20)
    parser.add_argument("--num-action-noises", type=int, default=10)
    parser.add_argument(
        "--action-steps",
        type=int,
        default=None,
        help="predicted steps to compare (default: the chunk, n_action_steps; at most horizon - n_obs + 1)",
    )
    parser.add_argument("--num-inference-steps", type=int, default=None, help="default: the checkpoint's")
    parser.add_argument("--sketch-lead", type=float, default=None, help="default: the checkpoint's")
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the sketch and action noises (the same at every frame)"
    )
    parser.add_argument(
        "--units", default=None, help="label of the action units (default: pixels for Push-T)"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--output-dir", type=Path, default=Path("outputs/intervention"))
    return parser


def check_frame_flags(args, parser: argparse.ArgumentParser) -> None:
    if args.frame_index is not None and args.num_frames is not None:
        parser.error(
            "pass either --frame-index (the target frames by global index) or --num-frames "
            "(frames drawn over --episodes), not both."
        )
    if args.frame_index is None and args.num_frames is None:
        parser.error(
            "name the target frames: --frame-index=60[,400,...] or --num-frames=N "
            "[--episodes=E1,E2,...] [--frame-seed=S]."
        )
    if args.frame_index is not None and (args.episodes is not None or args.frame_seed is not None):
        parser.error(
            "--episodes and --frame-seed choose drawn frames; use them with --num-frames, not --frame-index."
        )


def run_frames(policy, pre, post, dataset, keys: list[str], targets: list[int], args) -> list[dict]:
    """`run_intervention` at every target frame with the same seed; one record per frame."""
    from tqdm import tqdm

    per_frame = []
    for target in tqdm(targets, desc="intervention frames", unit="frame"):
        indices = donor_indices(dataset, target, args.donor_same_offset, args.donor_different)
        windows = {name: observation_window(dataset, index, keys) for name, index in indices.items()}
        began = time.perf_counter()
        result = run_intervention(
            policy, pre, post, windows, args.num_sketches, args.num_action_noises, args.seed
        )
        donors = {name: frame_info(dataset, indices[name]) for name in ("same_route", "diff_route")}
        per_frame.append(
            {
                **frame_info(dataset, target),
                "donors": donors,
                **result,
                "seconds": time.perf_counter() - began,
            }
        )
    return per_frame


def checkpoint_name(policy_path: str) -> str:
    checkpoint = Path(policy_path).resolve()
    if checkpoint.name == "pretrained_model":  # <run>/checkpoints/<step>/pretrained_model
        return f"{checkpoint.parents[2].name} step {checkpoint.parent.name}"
    return checkpoint.name


def load_sampling_policy(args, parser: argparse.ArgumentParser):
    """The checkpoint with deterministic sampling and `--action-steps` compared steps: (policy, pre, post)."""
    from lerobot_pam.viz_common import load_policy

    if not (Path(args.policy_path) / "config.json").exists():
        parser.error(
            f"{args.policy_path} is not a checkpoint folder (no config.json); pass .../pretrained_model."
        )
    policy, pre, post = load_policy(args.policy_path, args.device)
    config = policy.config
    # deterministic sampling (the paper: EMA weights, deterministic 16-step DDIM); DDPM would add noise per step
    sampler = "ddim" if config.sampler == "ddpm" else None
    set_sampling(policy, sampler, args.num_inference_steps, args.sketch_lead)
    limit = config.horizon - config.n_obs_steps + 1
    steps = args.action_steps or config.n_action_steps
    if not 1 <= steps <= limit:
        parser.error(f"--action-steps must be in 1..{limit} (horizon - n_obs_steps + 1).")
    config.n_action_steps = steps
    return policy, pre, post


def write_outputs(result: dict, dataset, args) -> None:
    """intervention.json, intervention.png and the table: one frame as before, many frames as their spread."""
    per_frame, summary, units = result["per_frame"], result["aggregate"], result["units"]
    name = checkpoint_name(args.policy_path)
    args.output_dir.mkdir(parents=True, exist_ok=True)
    if len(per_frame) == 1:  # the single-frame record as before, at the top level
        frame = per_frame[0]
        _, start, end = episode_bounds(dataset, frame["index"])
        result.update(
            frames={"native": frame_info(dataset, frame["index"]), **frame["donors"]},
            displacement=frame["displacement"],
            positions=frame["positions"],
            seconds=frame["seconds"],
        )
        title = (
            f"{name}: frame {frame['index']} (episode {frame['episode']}, step {frame['frame_in_episode']}); "
            f"donors {frame['donors']['same_route']['index']} / {frame['donors']['diff_route']['index']}"
        )
        plot(result, args.output_dir / "intervention.png", title)
        print_single(frame, (start, end), summary["report_step"], units)
    else:
        title = (
            f"{name}: {len(per_frame)} frames from {len(summary['episodes'])} episodes; donors "
            f"{args.donor_same_offset:+d} / {args.donor_different}\nmedian, 25-75 % band, thin lines: single frames"
        )
        plot_frames(per_frame, summary, args.output_dir / "intervention.png", title, units)
        print_aggregate(summary, units)
        save_positions(per_frame, args.output_dir / "positions.npz")  # the bulk; the JSON stays readable
    (args.output_dir / "intervention.json").write_text(json.dumps(result, indent=2))
    print(f"\nwrote {args.output_dir / 'intervention.json'} and {args.output_dir / 'intervention.png'}")


def save_positions(per_frame: list[dict], path: Path) -> None:
    """Move each frame's predicted positions out of its JSON record into one float32 npz,
    keyed '<frame index>/<set>' with shape (sketches, action noises, steps, dims)."""
    arrays = {
        f"{frame['index']}/{name}": np.asarray(value, dtype=np.float32)
        for frame in per_frame
        for name, value in frame.pop("positions").items()
    }
    np.savez_compressed(path, **arrays)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    check_frame_flags(args, parser)
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    repo_id = args.repo_id or f"local/{Path(args.dataset_root).name}"
    bounds = episode_table(LeRobotDatasetMetadata(repo_id, root=args.dataset_root))
    try:  # bad frame choices fail here, before the checkpoint loads
        targets = choose_targets(args, bounds)
    except ValueError as error:
        parser.error(str(error))
    policy, pre, post = load_sampling_policy(args, parser)
    config = policy.config
    dataset, keys = open_dataset(repo_id, args.dataset_root, config)
    per_frame = run_frames(policy, pre, post, dataset, keys, targets, args)
    is_pusht = "pusht" in f"{repo_id} {args.dataset_root}".lower()
    result = {
        "checkpoint": str(args.policy_path),
        "dataset": {"repo_id": repo_id, "root": str(args.dataset_root)},
        "selection": {
            "frame_index": args.frame_index,
            "num_frames": args.num_frames,
            "episodes": args.episodes,
            "frame_seed": None if args.frame_index is not None else args.frame_seed or 0,
            "donor_same_offset": args.donor_same_offset,
            "donor_different": args.donor_different,
        },
        "num_sketches": args.num_sketches,
        "num_action_noises": args.num_action_noises,
        "seed": args.seed,
        "sampler": f"{config.sampler} K={config.num_inference_steps}, lead {config.sketch_lead}",
        "nfe": policy.num_function_evaluations,
        "units": args.units or ("pixels" if is_pusht else "action units"),
        "action_steps": config.n_action_steps,
        "pairing": "sketch noise xi_i shared by the three sets, action noise eps_j shared by all; "
        "action_noise pairs (i, j) with (i, j') for all j < j'; the same noises (--seed) at every frame",
        "per_frame": per_frame,
        "aggregate": aggregate(per_frame, min(REPORT_STEP, config.n_action_steps)),
    }
    write_outputs(result, dataset, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
