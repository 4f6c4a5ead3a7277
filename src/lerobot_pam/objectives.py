"""The two generative formulations as small objects over noise *levels* (Section 3.1, App. B.2).

A *level* is the objective's own noise coordinate, and means one of two things:
  - diffusion: an integer scheduler **timestep** k in 0..N-1 (N = 100 training steps), k = N-1
    the noisiest; `CLEAN` names the level after the last reverse step (x_0, abar = 1);
  - rectified flow: **gamma** in [0, 1], 1 pure noise and 0 the clean sample.
The denoiser embeds neither directly but a **network level** (`network_level`): the timestep as
a float, or N * gamma, so that both objectives condition the network on the same 0..N scale.
The sampler (sampler.py) passes levels around without reading them; only an objective does.

An objective answers four questions and knows nothing of observations or of the network:
  - `sample_levels`: one training level per example (Diffusion Forcing draws one per stream),
  - `corrupt` / `target`: x^gamma of Eq. 2 and the regression target u,
  - `inference_levels`: the K levels a sampler visits, noisiest first,
  - `update`: one reverse step of one stream from its current level to the next one.

Diffusion (PAM-DP): a 100-step cosine schedule with epsilon prediction; the reverse step is
DDIM's (eta = 0) or DDPM's update over the scheduler's alphas_cumprod, written out from the
pair (timestep, next timestep) so that nothing depends on the state `set_timesteps` leaves in a
diffusers scheduler (the result is bit-identical to diffusers' `step`; tests/test_frozen_reference.py).
Rectified flow (PAM-VLA recipe): x = (1 - gamma) x0 + gamma eps, velocity target eps - x0,
explicit Euler updates x <- x - (gamma_old - gamma_new) u.
"""

from __future__ import annotations

import enum

import torch
from diffusers import DDIMScheduler, DDPMScheduler
from diffusers.utils.torch_utils import randn_tensor
from torch import Tensor


class Clean(enum.Enum):
    """The level a stream reaches with its last discrete update: the clean sample x_0 (abar = 1)."""

    CLEAN = "clean"


CLEAN = Clean.CLEAN
Level = int | float  # a diffusion timestep or a flow gamma


class DiffusionObjective:
    """Cosine diffusion with epsilon prediction, DDPM / DDIM updates. Paper: App. B.2 (diffusion training)."""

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
        self.sampler = sampler
        self.train_scheduler = DDPMScheduler(**kwargs)
        # The sampler's scheduler gives the inference timesteps (its spacing), alphas_cumprod and
        # clipping; its step state (set_timesteps) is never read by `update`.
        self.sample_scheduler = DDIMScheduler(**kwargs) if sampler == "ddim" else DDPMScheduler(**kwargs)

    def sample_levels(self, batch_size: int, device: torch.device, generator=None) -> Tensor:
        """(B,) integer timesteps, uniform over the training schedule. Paper: Sec. 3.3, App. B.2."""
        return torch.randint(0, self.num_train_timesteps, (batch_size,), device=device, generator=generator)

    def corrupt(self, clean: Tensor, noise: Tensor, timesteps: Tensor) -> Tensor:
        """sqrt(abar_k) x0 + sqrt(1 - abar_k) eps for per-example timesteps k (B,). Paper: Eq. 2, App. B.2."""
        return self.train_scheduler.add_noise(clean, noise, timesteps)

    def target(self, clean: Tensor, noise: Tensor) -> Tensor:
        """The noise eps (epsilon prediction). Paper: App. B.2 (the U_s of Eq. 5)."""
        return noise

    def network_level(self, timesteps: Tensor) -> Tensor:
        """What the denoiser embeds: the scheduler timestep itself, as a float (B,)."""
        return timesteps.float()

    def inference_levels(self, num_steps: int) -> list[int]:
        """The K timesteps of the diffusers sampler's own spacing, noisiest first."""
        self.sample_scheduler.set_timesteps(num_steps)
        return [int(t) for t in self.sample_scheduler.timesteps]

    def update(
        self, sample: Tensor, eps: Tensor, timestep: int, next_timestep: int | Clean, generator=None
    ) -> Tensor:
        """One reverse step x_k -> x_k' from `timestep` k to `next_timestep` k' < k (CLEAN: to x_0).

        Both rules first estimate x_0 = (x_k - sqrt(1 - abar_k) eps) / sqrt(abar_k), clipped to
        +-clip_sample_range when the scheduler clips, then
          DDIM (eta = 0): x_k' = sqrt(abar_k') x_0 + sqrt(1 - abar_k') eps;
          DDPM: x_k' = the posterior mean of q(x_k' | x_k, x_0) plus sigma z, z ~ N(0, I) drawn
            with `generator` while k > 0, sigma^2 = (1 - abar_k') / (1 - abar_k) (1 - abar_k / abar_k').
        The arithmetic is diffusers' DDIMScheduler.step / DDPMScheduler.step, term for term.
        Paper: Alg. 1 UPDATE, DDPM / DDIM (App. B.2).
        """
        abar = self.sample_scheduler.alphas_cumprod
        if next_timestep is not CLEAN and not 0 <= next_timestep < timestep:
            raise ValueError(
                f"A reverse step goes from timestep {timestep} to a smaller one or to CLEAN, got {next_timestep}."
            )
        abar_t = abar[timestep]
        abar_next = abar.new_tensor(1.0) if next_timestep is CLEAN else abar[next_timestep]
        beta_t = 1 - abar_t
        clean = (sample - beta_t ** (0.5) * eps) / abar_t ** (0.5)  # x_0 estimate
        config = self.sample_scheduler.config
        if config.clip_sample:
            clean = clean.clamp(-config.clip_sample_range, config.clip_sample_range)
        if self.sampler == "ddim":
            return abar_next ** (0.5) * clean + (1 - abar_next) ** (0.5) * eps
        alpha_t = abar_t / abar_next  # the step's own alpha
        step_beta = 1 - alpha_t
        mean = (abar_next ** (0.5) * step_beta) / beta_t * clean + alpha_t ** (0.5) * (
            1 - abar_next
        ) / beta_t * sample
        if timestep == 0:
            return mean
        noise = randn_tensor(eps.shape, generator=generator, device=eps.device, dtype=eps.dtype)
        variance = torch.clamp((1 - abar_next) / (1 - abar_t) * (1 - abar_t / abar_next), min=1e-20)
        return mean + variance**0.5 * noise


class FlowObjective:
    discrete = False

    def __init__(self, num_train_timesteps: int = 100):
        self.level_scale = float(num_train_timesteps)  # network level = N * gamma, the timesteps' scale

    def sample_levels(self, batch_size: int, device: torch.device, generator=None) -> Tensor:
        """(B,) gamma ~ U(0, 1). Paper: Sec. 3.3, App. B.2 (rectified-flow training)."""
        return torch.rand((batch_size,), device=device, generator=generator)

    def corrupt(self, clean: Tensor, noise: Tensor, gammas: Tensor) -> Tensor:
        """(1 - gamma) x0 + gamma eps. Paper: Eq. 2 with alpha = 1 - gamma, sigma = gamma (App. B.2)."""
        gamma = gammas.view(-1, *([1] * (clean.ndim - 1))).to(clean.dtype)
        return (1.0 - gamma) * clean + gamma * noise

    def target(self, clean: Tensor, noise: Tensor) -> Tensor:
        """Velocity eps - x0. Paper: App. B.2 (rectified-flow target)."""
        return noise - clean

    def network_level(self, gammas: Tensor) -> Tensor:
        """What the denoiser embeds: N * gamma (B,)."""
        return gammas.float() * self.level_scale

    def update(
        self, sample: Tensor, velocity: Tensor, gamma: float, next_gamma: float, generator=None
    ) -> Tensor:
        """Explicit Euler step x <- x - (gamma - next_gamma) u. Paper: Alg. 1 UPDATE, Euler (App. B.2)."""
        return sample - (gamma - next_gamma) * velocity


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
