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
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from collections.abc import Callable
from pathlib import Path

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
    """Overwrites the sketch stream with a recorded trajectory, call by call."""

    def __init__(self, trajectory: Tensor):
        self.trajectory = trajectory
        self.calls = 0

    def __call__(self, k: int, call: Call, sketch: Tensor) -> Tensor:
        if k >= len(self.trajectory):
            raise ValueError(f"The recorded trajectory has {len(self.trajectory)} calls; the schedule has more.")
        self.calls += 1
        return self.trajectory[k].to(device=sketch.device, dtype=sketch.dtype)


def record_sketch(policy, batch: dict, action_noise: Tensor, sketch_noise: Tensor) -> tuple[Tensor, Tensor]:
    """Sample once; returns (normalized actions (B, n, d_a), sketch trajectory (calls, B, M-1, d_q))."""
    recorder = SketchRecorder()
    policy.reset()
    actions = policy.predict_action_chunk(batch, noise=action_noise, sketch_noise=sketch_noise, sketch_hook=recorder)
    return actions, recorder.trajectory


def replay_sketch(policy, batch: dict, action_noise: Tensor, trajectory: Tensor) -> Tensor:
    """Sample at `batch` with `action_noise`, the sketch stream replaced by `trajectory`."""
    replay = SketchReplay(trajectory)
    policy.reset()
    # the sketch noise is overwritten at the first call; pass the recorded start to draw nothing
    actions = policy.predict_action_chunk(batch, noise=action_noise, sketch_noise=trajectory[0], sketch_hook=replay)
    if replay.calls != len(trajectory):
        raise RuntimeError(f"Replayed {replay.calls} calls of a {len(trajectory)}-call trajectory.")
    return actions


# ------------------------------------------------------------------ the policy and the frames


def set_sampling(policy, sampler: str | None = None, num_inference_steps: int | None = None, lead: float | None = None):
    """Change a loaded PAM policy's sampler / K / lead; rebuilds its objective and schedule."""
    from lerobot_pam.noise import make_objective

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


def episode_bounds(dataset, index: int) -> tuple[int, int, int]:
    """(episode_index, first global index, end global index) of the episode holding `index`."""
    episodes = dataset.meta.episodes
    for episode, start, end in zip(
        episodes["episode_index"], episodes["dataset_from_index"], episodes["dataset_to_index"], strict=True
    ):
        if start <= index < end:
            return int(episode), int(start), int(end)
    raise SystemExit(f"Frame index {index} is outside the dataset (0..{dataset.meta.total_frames - 1}).")


def frame_info(dataset, index: int) -> dict:
    episode, start, _ = episode_bounds(dataset, index)
    return {"index": index, "episode": episode, "frame_in_episode": index - start}


def resolve_donor(dataset, target: int, spec: str | int) -> int:
    """'+k' / '-k': k frames from the target in its episode (clamped to the episode); 'n': global index n."""
    spec = str(spec)
    if spec[0] in "+-":
        _, start, end = episode_bounds(dataset, target)
        return min(max(target + int(spec), start), end - 1)
    index = int(spec)
    episode_bounds(dataset, index)
    return index


# ------------------------------------------------------------------ the experiment


def unnormalized_positions(post, actions: Tensor) -> Tensor:
    """Normalized actions (B, n, d_a) -> the action in its own units (B, n, d_a)."""
    num, steps, dim = actions.shape
    return post(actions.reshape(num * steps, dim)).reshape(num, steps, dim).float()


def rms_displacement(first: Tensor, second: Tensor) -> Tensor:
    """sqrt(mean over pairs of ||a - b||^2) per action step; inputs (pairs, n, d)."""
    return (first - second).pow(2).sum(-1).mean(0).sqrt()


def run_intervention(
    policy, pre, post, frames: dict[str, dict[str, Tensor]], num_sketches: int = 20, num_action_noises: int = 10,
    seed: int = 0,
) -> dict:
    """Record each set's sketch trajectories, replay them at the target and measure displacements.

    `frames` maps 'native' (the target), 'same_route' and 'diff_route' to raw observation windows.
    Returns the per-step RMS displacements and the predicted actions, all in the action's units.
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
        return {k: v.expand(num, *v.shape[1:]) if torch.is_tensor(v) and v.ndim and v.shape[0] == 1 else v
                for k, v in batch.items()}

    # 1. record: one run per sketch noise at each donor observation (the action noise is held: eps_0)
    trajectories = {}
    for name, batch in batches.items():
        _, trajectories[name] = record_sketch(
            policy, expand(batch, num_sketches), action_noise[:1].expand(num_sketches, *action_shape), sketch_noise
        )
    # 2. replay every (sketch i, action noise j) at the target observation; row = i * J + j
    pairs = num_sketches * num_action_noises
    target = expand(batches["native"], pairs)
    noise = action_noise.repeat(num_sketches, 1, 1)
    positions = {}
    for name, trajectory in trajectories.items():
        actions = replay_sketch(policy, target, noise, trajectory.repeat_interleave(num_action_noises, dim=1))
        positions[name] = unnormalized_positions(post, actions).reshape(num_sketches, num_action_noises, -1, action_shape[1])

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


def plot(result: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {
        "different_route": "different-route donors (transplanted sets)",
        "action_noise": "action-noise resampling (sketch fixed)",
        "same_route": "same-route donor vs native",
    }
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for comparison, label in labels.items():
        values = result["displacement"][comparison]
        ax.plot(range(1, len(values) + 1), values, marker="o", label=label)
    ax.set_xlabel("action step")
    ax.set_ylabel(f"RMS displacement ({result['units']})")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="lerobot-pam-intervene",
        description="Sketch dependence (PAM Figure 7): replace the sketch denoising trajectory with donor "
        "sketches at matching noise levels and measure how far the predicted actions move.",
    )
    parser.add_argument("--policy.path", dest="policy_path", required=True, help="PAM pretrained_model folder")
    parser.add_argument("--dataset.root", dest="dataset_root", required=True)
    parser.add_argument("--dataset.repo_id", dest="repo_id", default=None, help="default: local/<root folder name>")
    parser.add_argument("--frame-index", type=int, required=True, help="global dataset index of the target frame")
    parser.add_argument("--donor-same-offset", type=int, default=-1, help="same-route donor, frames from the target")
    parser.add_argument("--donor-different", default="+40",
                        help="different-route donor: '+k'/'-k' frames within the episode, or a global index")
    parser.add_argument("--num-sketches", type=int, default=20)
    parser.add_argument("--num-action-noises", type=int, default=10)
    parser.add_argument("--action-steps", type=int, default=None,
                        help="predicted steps to compare (default: the chunk, n_action_steps; at most horizon - n_obs + 1)")
    parser.add_argument("--num-inference-steps", type=int, default=None, help="default: the checkpoint's")
    parser.add_argument("--sketch-lead", type=float, default=None, help="default: the checkpoint's")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sketch and action noises")
    parser.add_argument("--units", default=None, help="label of the action units (default: pixels for Push-T)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--output-dir", type=Path, default=Path("outputs/intervention"))
    args = parser.parse_args(argv)

    from lerobot_pam.viz_common import load_policy

    if not (Path(args.policy_path) / "config.json").exists():
        parser.error(f"{args.policy_path} is not a checkpoint folder (no config.json); pass .../pretrained_model.")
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

    repo_id = args.repo_id or f"local/{Path(args.dataset_root).name}"
    dataset, keys = open_dataset(repo_id, args.dataset_root, config)
    target = args.frame_index
    episode, start, end = episode_bounds(dataset, target)
    same = resolve_donor(dataset, target, f"{args.donor_same_offset:+d}")
    different = resolve_donor(dataset, target, args.donor_different)
    indices = {"native": target, "same_route": same, "diff_route": different}
    frames = {name: observation_window(dataset, index, keys) for name, index in indices.items()}

    began = time.perf_counter()
    result = run_intervention(policy, pre, post, frames, args.num_sketches, args.num_action_noises, args.seed)
    is_pusht = "pusht" in f"{repo_id} {args.dataset_root}".lower()
    units = args.units or ("pixels" if is_pusht else "action units")
    result.update({
        "checkpoint": str(args.policy_path), "dataset": {"repo_id": repo_id, "root": str(args.dataset_root)},
        "frames": {name: frame_info(dataset, index) for name, index in indices.items()},
        "num_sketches": args.num_sketches, "num_action_noises": args.num_action_noises, "seed": args.seed,
        "sampler": f"{config.sampler} K={config.num_inference_steps}, lead {config.sketch_lead}",
        "units": units, "action_steps": steps, "seconds": time.perf_counter() - began,
        "pairing": "sketch noise xi_i shared by the three sets, action noise eps_j shared by all; "
                   "action_noise pairs (i, j) with (i, j') for all j < j'",
    })
    args.output_dir.mkdir(parents=True, exist_ok=True)
    (args.output_dir / "intervention.json").write_text(json.dumps(result, indent=2))
    checkpoint = Path(args.policy_path).resolve()
    name = checkpoint.name
    if name == "pretrained_model":  # <run>/checkpoints/<step>/pretrained_model
        name = f"{checkpoint.parents[2].name} step {checkpoint.parent.name}"
    title = (f"{name}: frame {target} (episode {episode}, step {target - start}); "
             f"donors {same} / {different}")
    plot(result, args.output_dir / "intervention.png", title)

    step = min(REPORT_STEP, steps)
    print(f"frame {target} (episode {episode}, frames {start}..{end - 1}); same-route donor {same}, "
          f"different-route donor {different}; NFE {result['nfe']}")
    print(f"\n| comparison | RMS displacement at action step {step} ({units}) |\n|---|---:|")
    for comparison in ("different_route", "action_noise", "same_route"):
        print(f"| {comparison.replace('_', ' ')} | {result['displacement'][comparison][step - 1]:.2f} |")
    print(f"\nwrote {args.output_dir / 'intervention.json'} and {args.output_dir / 'intervention.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
