"""Timing a policy on the embedded Push-T data, in process: a PAM built on its features, a real batch,
timers of one training step and one replan, and arms timed alternately (ABAB...) so machine noise hits
all alike; medians."""

from __future__ import annotations

import contextlib
import statistics
import time

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy

from lerobot_pam.configuration_pam import PamConfig
from lerobot_pam.datasets import EMBEDDED_REPO_IDS, embedded_dataset_root
from lerobot_pam.modeling_pam import PamPolicy
from lerobot_pam.processor_pam import make_pam_pre_post_processors


def policy_for(meta: LeRobotDatasetMetadata, **overrides) -> PamPolicy:
    """A CPU PAM on the dataset's features, built by LeRobot's own `make_policy` as lerobot-train builds it
    (features, sketch state names), with PamConfig `overrides`; the config is `policy.config`."""
    return make_policy(PamConfig(device="cpu", **overrides), ds_meta=meta)


def processors_for(config: PamConfig, meta: LeRobotDatasetMetadata):
    """(preprocessor, postprocessor) with the dataset's statistics."""
    return make_pam_pre_post_processors(config, dataset_stats=meta.stats, dataset_meta=meta)


def embedded_meta(obs_type: str) -> LeRobotDatasetMetadata:
    return LeRobotDatasetMetadata(EMBEDDED_REPO_IDS[obs_type], root=embedded_dataset_root(obs_type))


def build_pam(obs_type: str, use_sketch: bool, **overrides):
    """(config, policy, preprocessor) of a PAM on the embedded `obs_type` data's features, PamConfig `overrides`."""
    meta = embedded_meta(obs_type)
    policy = policy_for(meta, use_sketch=use_sketch, **overrides)
    return policy.config, policy, processors_for(policy.config, meta)[0]


def real_batch(obs_type: str, config: PamConfig, batch_size: int) -> dict:
    """One shuffled (seed 0) batch of the embedded data with the windows `config` reads."""
    fps = 10
    delta = {k: [i / fps for i in config.observation_delta_indices] for k in config.input_features}
    delta["action"] = [i / fps for i in config.action_delta_indices]
    dataset = LeRobotDataset(
        EMBEDDED_REPO_IDS[obs_type], root=embedded_dataset_root(obs_type), delta_timestamps=delta
    )
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=True, generator=torch.Generator().manual_seed(0)
    )
    return next(iter(loader))


def train_step_timer(policy, pre, batch, optimizer=None, autocast=contextlib.nullcontext):
    """A function timing one step: preprocessor, forward, backward, AdamW, EMA update (seconds).
    `optimizer`: the one to step (default: a fresh AdamW); `autocast`: a context factory around the forward."""
    optimizer = optimizer or torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)
    policy.train()

    def step() -> float:
        start = time.perf_counter()
        with autocast():
            loss, _ = policy.forward(pre(dict(batch)))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        policy.update()
        return time.perf_counter() - start

    return step


def replan_timer(policy, pre, frame):
    """A function timing one replan: select_action on the preprocessed `frame` after a reset (seconds)."""
    policy.eval()
    observation = pre({k: v for k, v in frame.items() if k.startswith("observation.")})

    def replan() -> float:
        policy.reset()
        start = time.perf_counter()
        with torch.inference_mode():
            policy.select_action(dict(observation))
        return time.perf_counter() - start

    return replan


def alternate(timers: dict, repeats: int, warmup: int = 2) -> dict:
    """Median seconds of each timer over `repeats` rounds, every timer once a round, after `warmup` rounds."""
    for _ in range(warmup):
        for timer in timers.values():
            timer()
    samples = {name: [] for name in timers}
    for _ in range(repeats):
        for name, timer in timers.items():
            samples[name].append(timer())
    return {name: statistics.median(values) for name, values in samples.items()}
