"""Real-time chunking (RTC; Black et al. 2025) for PAM, through LeRobot's `RTCProcessor`.

`lerobot-rollout --inference.type=rtc` runs the policy in a background thread and calls
`predict_action_chunk(batch, inference_delay=d, prev_chunk_left_over=Y)`, where Y (T, d_a) are
the normalized actions of the previous chunk not yet executed when this observation was taken
and d the control ticks the call is expected to take. The new chunk is steered so that its first
steps agree with Y (weight 1 on the first d, decaying to 0 at `execution_horizon`): ΠGDM-style
inpainting on the clean estimate, applied to the network output at every action update.

LeRobot's `RTCProcessor.denoise_step` is written for a rectified-flow velocity: time t runs
1 (noise) -> 0, x_t = (1 - t) x_0 + t eps, v = eps - x_0, clean estimate x_0 = x_t - t v, and a
guidance weight that is a function of t alone. That is PAM's flow objective exactly (level gamma
= t, network output u = v), so the flow path hands it (a, u_A, gamma_A) unchanged.

The diffusion objective (epsilon prediction, DDIM/DDPM over integer timesteps k) is not in that
form, which is why the processor cannot be applied to it verbatim: x_k = alpha x_0 + sigma eps
with alpha = sqrt(abar_k), sigma = sqrt(1 - abar_k), and the output is eps, not a velocity.
It is the same probability path up to a rescaling, though: with s = alpha + sigma,
    x~ = x_k / s,   t = sigma / s,   x~ = (1 - t) x_0 + t eps,   v = eps - x_0(eps),
so we map (x_k, eps) to flow coordinates, guide v there with the same processor, and map back
to the epsilon that gives the guided clean estimate: eps' = (x_k - alpha x_0') / sigma (x_0'
clipped first when the scheduler clips, or its clip would pair a clipped x_0 with an eps that no
longer matches it and undo most of the guidance). The DDIM/DDPM step then runs unchanged on
eps'; where the prefix weight is zero eps is left exactly as it was. Both formulations are
therefore supported.

Only the action stream is guided. The sketch is never executed, has no previous-chunk prefix to
agree with, and under the block-causal mask does not read the actions, so it is sampled exactly
as without RTC; the actions still read it.

Two more things differ from `select_action` and live here:
  - observation history: RTC never calls `select_action`, so each RTC call pushes its
    observation into PAM's n_obs_steps queues, skipping a repeat of the newest one (the RTC
    thread may run several inferences on one control tick's observation). When a replan takes
    longer than a tick, the previous observation in the history is the one the previous replan
    saw, ceil(latency / tick) ticks back, not the previous tick's as in training;
  - chunk length: RTC calls return every predicted step from the current one (horizon -
    n_obs_steps + 1, 15 at the defaults), not n_action_steps, so the leftover of one chunk can
    cover the next call's delay plus `--inference.rtc.execution_horizon` (keep that <= the chunk
    length minus the delay: LeRobot zero-pads a shorter leftover and would guide toward zeros).
"""

from __future__ import annotations

from collections import deque

import torch
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.policies.rtc.modeling_rtc import RTCProcessor
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION
from torch import Tensor


def push_new_observation(queues: dict[str, deque], batch: dict[str, Tensor]) -> dict[str, deque]:
    """Append this observation to the observation queues unless it repeats the newest one."""
    keys = [key for key in queues if key != ACTION and key in batch]
    repeated = keys and all(
        len(queues[key]) > 0
        and queues[key][-1].shape == batch[key].shape
        and torch.equal(queues[key][-1], batch[key])
        for key in keys
    )
    if repeated:
        return queues
    return populate_queues(queues, batch, exclude_keys=[ACTION])


class ActionPrefixGuide:
    """u_A -> RTC-guided u_A for the executable part of the action horizon (positions start..H-1)."""

    def __init__(
        self,
        objective,
        processor: RTCProcessor,
        prefix: Tensor,
        inference_delay: int,
        execution_horizon: int | None,
        start: int,
    ):
        self.objective = objective
        self.processor = processor
        self.prefix = prefix
        self.inference_delay = int(inference_delay or 0)
        self.execution_horizon = execution_horizon
        self.start = start  # horizon position of the current step (n_obs_steps - 1)

    def __call__(self, action: Tensor, u_action: Tensor, level) -> Tensor:
        """`level`: the action stream's level, a diffusion timestep or a flow gamma (objectives.py)."""
        x, u = action[:, self.start :], u_action[:, self.start :]
        if self.objective.discrete:
            guided = self._guide_epsilon(x, u, int(level))
        else:
            guided = self._guide_velocity(x, u, float(level), lambda _: u)
        return torch.cat([u_action[:, : self.start], guided.to(u_action.dtype)], dim=1)

    def _guide_velocity(self, x: Tensor, v: Tensor, time: float, velocity) -> Tensor:
        return self.processor.denoise_step(
            x_t=x,
            prev_chunk_left_over=self.prefix[..., : x.shape[-2], :].to(x.device, x.dtype),
            inference_delay=self.inference_delay,
            time=time,
            original_denoise_step_partial=velocity,
            execution_horizon=self.execution_horizon,
        )

    def _guide_epsilon(self, x: Tensor, eps: Tensor, timestep: int) -> Tensor:
        abar = self.objective.sample_scheduler.alphas_cumprod[timestep].to(x.device, torch.float64)
        alpha, sigma = abar.sqrt(), (1.0 - abar).sqrt()
        x64, eps64 = x.double(), eps.double()
        clean = (x64 - sigma * eps64) / alpha
        scale = alpha + sigma
        time = float(sigma / scale)
        x_flow, velocity = (x64 / scale).float(), (eps64 - clean).float()
        guided_velocity = self._guide_velocity(x_flow, velocity, time, lambda _: velocity).double()
        guided_clean = x_flow.double() - time * guided_velocity
        scheduler = self.objective.sample_scheduler.config
        if scheduler.clip_sample:  # clip here, so that the step's own clip cannot split x_0 from eps
            guided_clean = guided_clean.clamp(-scheduler.clip_sample_range, scheduler.clip_sample_range)
        guided_eps = (x64 - alpha * guided_clean) / sigma
        unguided = guided_velocity == velocity.double()  # zero prefix weight: leave eps exactly as it was
        return torch.where(unguided, eps64, guided_eps).float()


def make_action_guide(
    policy, prev_chunk_left_over: Tensor | None, inference_delay: int | None, execution_horizon: int | None
):
    """The guide for one RTC call, or None (first chunk: nothing to agree with; or RTC disabled)."""
    config: RTCConfig = getattr(policy.config, "rtc_config", None) or RTCConfig()
    if prev_chunk_left_over is None or not config.enabled or prev_chunk_left_over.numel() == 0:
        return None
    return ActionPrefixGuide(
        objective=policy.objective,
        processor=RTCProcessor(config),
        prefix=prev_chunk_left_over,
        inference_delay=inference_delay or 0,
        execution_horizon=execution_horizon,
        start=policy.config.n_obs_steps - 1,
    )
