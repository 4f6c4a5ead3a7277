"""Each formulation's corruption and training target match their definitions (Eq. 2, App. B.2)."""

import torch

from lerobot_pam.objectives import CLEAN, DiffusionObjective, FlowObjective


def test_diffusion_corruption_and_epsilon_target():
    objective = DiffusionObjective(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2")
    clean, noise = torch.randn(3, 4, 2), torch.randn(3, 4, 2)
    levels = torch.tensor([0, 37, 99])
    abar = objective.train_scheduler.alphas_cumprod[levels].view(-1, 1, 1)
    expected = abar.sqrt() * clean + (1 - abar).sqrt() * noise
    torch.testing.assert_close(objective.corrupt(clean, noise, levels), expected)
    assert torch.equal(objective.target(clean, noise), noise)
    # cosine schedule: nearly clean at k=0, nearly pure noise at k=99
    assert objective.train_scheduler.alphas_cumprod[0] > 0.99
    assert objective.train_scheduler.alphas_cumprod[99] < 1e-3


def test_diffusion_levels_uniform_integers():
    objective = DiffusionObjective()
    levels = objective.sample_levels(20_000, torch.device("cpu"), torch.Generator().manual_seed(0))
    assert levels.dtype == torch.long and levels.min() == 0 and levels.max() == 99
    counts = torch.bincount(levels, minlength=100).float()
    assert counts.std() / counts.mean() < 0.15


def test_flow_interpolation_and_velocity_target():
    objective = FlowObjective()
    clean, noise = torch.randn(3, 4, 2), torch.randn(3, 4, 2)
    gamma = torch.tensor([0.0, 0.25, 1.0])
    corrupted = objective.corrupt(clean, noise, gamma)
    torch.testing.assert_close(corrupted[0], clean[0])
    torch.testing.assert_close(corrupted[2], noise[2])
    torch.testing.assert_close(corrupted[1], 0.75 * clean[1] + 0.25 * noise[1])
    torch.testing.assert_close(objective.target(clean, noise), noise - clean)


def test_euler_update_integrates_the_exact_velocity():
    objective = FlowObjective()
    clean, noise = torch.randn(5, 2), torch.randn(5, 2)
    x = noise.clone()
    levels = torch.linspace(1, 0, 9).tolist()
    for old, new in zip(levels[:-1], levels[1:]):
        x = objective.update(x, noise - clean, old, new)  # the true velocity is constant
    torch.testing.assert_close(x, clean)


def test_ddim_update_with_true_noise_recovers_clean_sample():
    objective = DiffusionObjective(sampler="ddim", clip_sample=False)
    clean, noise = torch.randn(4, 2) * 0.5, torch.randn(4, 2)
    timesteps = objective.inference_levels(16)
    x = objective.corrupt(clean, noise, torch.full((4,), timesteps[0]))
    for t, next_t in zip(timesteps, [*timesteps[1:], CLEAN]):
        x = objective.update(x, noise, t, next_t)
    torch.testing.assert_close(x, clean, atol=1e-4, rtol=1e-4)
