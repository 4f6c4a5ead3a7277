"""The model-only training step on keypoint Push-T: a PAM built as lerobot-train builds it, batches
collated and preprocessed beforehand (no data cost), lerobot-train's update without Accelerate in fp32
or under bf16 autocast, and arms stepped alternately on the same batches."""

from __future__ import annotations

import contextlib
import os
import platform
import statistics
import time
from pathlib import Path

from lerobot_pam.precision import cpu_name, native_bf16

from .pusht import REPO_ID


def load_meta(root: Path):
    """The metadata of the keypoint Push-T port at `root`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata(REPO_ID, root=root)


def make_policy(meta, layers: int, dim: int, heads: int, warmup: int, seed: int):
    """A PAM policy built as lerobot-train builds it from the dataset's features, seeded."""
    import torch

    from .policy_cost import policy_for

    torch.manual_seed(seed)
    return policy_for(
        meta,
        n_layers=layers,
        dim_model=dim,
        n_heads=heads,
        num_inference_steps=16,
        sampler="ddim",
        scheduler_warmup_steps=warmup,
    )


def make_preprocessor(policy, meta):
    """PAM's preprocessor with the dataset's statistics."""
    from .policy_cost import processors_for

    return processors_for(policy.config, meta)[0]


def load_batches(
    root: Path, meta, policy, pre, batch_size: int, count: int, seed: int, desc: str
) -> list[dict]:
    """`count` shuffled training batches, collated and preprocessed once, kept in memory."""
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    dataset = LeRobotDataset(
        REPO_ID, root=root, delta_timestamps=resolve_delta_timestamps(policy.config, meta)
    )
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=True,
        drop_last=True,
        generator=torch.Generator().manual_seed(seed),
    )
    batches = []
    for batch in tqdm(loader, total=count, desc=desc, leave=False):
        batches.append(pre(batch))
        if len(batches) == count:
            break
    return batches


def precision_context(precision: str):
    """fp32: no context; bf16: CPU autocast to bfloat16 (what lerobot-train's use_amp runs)."""
    import torch

    if precision == "fp32":
        return contextlib.nullcontext()
    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    raise ValueError(f"Unknown precision {precision!r}: use fp32 or bf16.")


class TrainStep:
    """lerobot-train's update_policy without Accelerate: one optimizer step on a preprocessed batch."""

    def __init__(self, policy, precision: str, total_steps: int):
        self.policy, self.precision = policy, precision
        config = policy.config
        self.optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
        self.scheduler = config.get_scheduler_preset().build(self.optimizer, total_steps)
        self.clip = config.optimizer_grad_clip_norm

    def __call__(self, batch: dict) -> tuple[float, float]:
        """-> (loss, seconds)."""
        import torch

        start = time.perf_counter()
        self.policy.train()
        with precision_context(self.precision):
            loss, _ = self.policy.forward(batch)
        loss = loss.float()  # Accelerate's convert_outputs_to_fp32
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.clip)
        self.optimizer.step()
        self.optimizer.zero_grad()
        self.scheduler.step()
        self.policy.update()
        value = loss.item()
        return value, time.perf_counter() - start


def fresh_step(meta, args, precision: str, compile_target: str | None = None) -> TrainStep:
    """A TrainStep on a new policy of the `args` backbone and seed, its denoiser compiled if asked."""
    policy = make_policy(meta, args.layers, args.dim, args.heads, args.warmup, args.seed)
    if compile_target:
        compile_policy(policy, compile_target, training=True)
    return TrainStep(policy, precision, args.total_steps)


def compile_policy(policy, target: str, training: bool) -> None:
    """Compile in place: the denoiser (training weights or the EMA copy used at inference), or
    policy.forward as a whole (training only; it graph-breaks at the loss logging .item())."""
    import torch

    model = policy.model if training else policy.inference_model
    if target == "denoiser":
        model.denoiser.compile()
    elif target == "model":
        model.denoiser.compile()
        model.encoder.compile()
        model.denoiser.memory.compile()
    elif target == "forward" and training:
        policy.forward = torch.compile(policy.forward)
    else:
        raise ValueError(
            f"Unknown compile target {target!r}: use denoiser, model or forward (training only)."
        )


def interleaved(
    arms: dict, batches: list[dict], warmup: int, repeats: int, desc: str
) -> dict[str, list[float]]:
    """Step every arm on the same batches in alternating order (ABBA...); per-step seconds after warm-up."""
    from tqdm import tqdm

    names = list(arms)
    times = {name: [] for name in names}
    for i in tqdm(range(warmup + repeats), desc=desc, leave=False):
        order = names if i % 2 == 0 else names[::-1]
        for name in order:
            _, seconds = arms[name](batches[i % len(batches)])
            if i >= warmup:
                times[name].append(seconds)
    return times


def summary(seconds: list[float]) -> dict:
    """Median, minimum and count of step times."""
    return {"median_s": statistics.median(seconds), "min_s": min(seconds), "n": len(seconds)}


def model_step_times(meta, root: Path, args, batch_size: int, precisions: list[str], steps: int) -> dict:
    """Model-only step seconds per precision at one batch size, interleaved."""
    reference = make_policy(meta, args.layers, args.dim, args.heads, args.warmup, args.seed)
    pre = make_preprocessor(reference, meta)
    batches = load_batches(
        root, meta, reference, pre, batch_size, args.time_batches, args.seed, f"batches b{batch_size}"
    )
    arms = {p: fresh_step(meta, args, p) for p in precisions}
    times = interleaved(arms, batches, args.time_warmup, steps, f"step time b{batch_size}")
    return {p: summary(t) for p, t in times.items()}


def environment(args) -> dict:
    """Versions, CPU, thread count, bf16 support and backbone behind a timing."""
    import torch

    cpu = cpu_name()
    return {
        "torch": torch.__version__,
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "amx_bf16": "amx_bf16" in Path("/proc/cpuinfo").read_text(),
        "python": platform.python_version(),
        "onednn_max_cpu_isa": os.environ.get("ONEDNN_MAX_CPU_ISA"),
        "native_bf16": native_bf16(),
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "backbone": f"{args.layers} layers x {args.dim}, {args.heads} heads",
        "data": "Push-T keypoints, all 206 episodes",
    }
