"""The two generative formulations as small objects over noise *levels* (Section 3.1, App. B.2).

An objective answers four questions and knows nothing of observations or of the network:
  - `sample_levels`: one training level per example (Diffusion Forcing draws one per stream),
  - `corrupt` / `target`: x^gamma of Eq. 2 and the regression target u,
  - `inference_levels`: the K levels a sampler visits, noisiest first,
  - `update`: one reverse step of one stream from its current level.

Diffusion (PAM-DP): a 100-step cosine schedule with epsilon prediction; levels are integer
scheduler timesteps; the reverse step is diffusers' DDPM or DDIM update.
Rectified flow (PAM-VLA recipe): levels gamma in [0, 1], x = (1 - gamma) x0 + gamma eps,
velocity target eps - x0, explicit Euler updates x <- x - (gamma_old - gamma_new) u.
"""

from __future__ import annotations

import torch
from diffusers import DDIMScheduler, DDPMScheduler
from torch import Tensor


class DiffusionObjective:
    discrete = True

    def __init__(
        self,
        num_train_timesteps: int = 100,
        beta_schedule: str = "squaredcos_cap_v2",
        sampler: str = "ddim",
        clip_sample: bool = True,
        clip_sample_range: float = 1.0,
    ):
        kwargs = dict(
            num_train_timesteps=num_train_timesteps,
            beta_schedule=beta_schedule,
            prediction_type="epsilon",
            clip_sample=clip_sample,
            clip_sample_range=clip_sample_range,
        )
        self.num_train_timesteps = num_train_timesteps
        self.train_scheduler = DDPMScheduler(**kwargs)
        self.sample_scheduler = DDIMScheduler(**kwargs) if sampler == "ddim" else DDPMScheduler(**kwargs)

    def sample_levels(self, batch_size: int, device: torch.device, generator=None) -> Tensor:
        """(B,) integer timesteps, uniform over the training schedule."""
        return torch.randint(0, self.num_train_timesteps, (batch_size,), device=device, generator=generator)

    def corrupt(self, clean: Tensor, noise: Tensor, levels: Tensor) -> Tensor:
        """sqrt(abar_k) x0 + sqrt(1 - abar_k) eps for per-example timesteps k (B,)."""
        return self.train_scheduler.add_noise(clean, noise, levels)

    def target(self, clean: Tensor, noise: Tensor) -> Tensor:
        return noise

    def network_level(self, levels: Tensor) -> Tensor:
        """What the denoiser embeds: the scheduler timestep itself."""
        return levels.float()

    def inference_levels(self, num_steps: int) -> list[int]:
        self.sample_scheduler.set_timesteps(num_steps)
        return [int(t) for t in self.sample_scheduler.timesteps]

    def update(self, sample: Tensor, model_output: Tensor, level, next_level, generator=None) -> Tensor:
        """One DDPM/DDIM step from timestep `level` (the scheduler knows the next one)."""
        return self.sample_scheduler.step(model_output, level, sample, generator=generator).prev_sample


class FlowObjective:
    discrete = False

    def __init__(self, num_train_timesteps: int = 100):
        self.level_scale = float(num_train_timesteps)  # embed gamma on the same scale as timesteps

    def sample_levels(self, batch_size: int, device: torch.device, generator=None) -> Tensor:
        """(B,) gamma ~ U(0, 1)."""
        return torch.rand((batch_size,), device=device, generator=generator)

    def corrupt(self, clean: Tensor, noise: Tensor, levels: Tensor) -> Tensor:
        gamma = levels.view(-1, *([1] * (clean.ndim - 1))).to(clean.dtype)
        return (1.0 - gamma) * clean + gamma * noise

    def target(self, clean: Tensor, noise: Tensor) -> Tensor:
        return noise - clean

    def network_level(self, levels: Tensor) -> Tensor:
        return levels.float() * self.level_scale

    def update(self, sample: Tensor, model_output: Tensor, level, next_level, generator=None) -> Tensor:
        """Explicit Euler step x <- x - (gamma_old - gamma_new) u."""
        return sample - (level - next_level) * model_output


def make_objective(config) -> DiffusionObjective | FlowObjective:
    if config.objective == "flow":
        return FlowObjective(config.num_train_timesteps)
    return DiffusionObjective(
        num_train_timesteps=config.num_train_timesteps,
        beta_schedule=config.beta_schedule,
        sampler=config.sampler,
        clip_sample=config.clip_sample,
        clip_sample_range=config.clip_sample_range,
    )
