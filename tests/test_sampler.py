"""The staggered schedule visits exactly the documented levels and counts its calls."""

import math

import pytest
import torch

from lerobot_pam.objectives import DiffusionObjective
from lerobot_pam.sampler import continuous_schedule, discrete_schedule, lead_offset, staggered_sample

LEADS_K16 = {0.0: 16, 1 / 16: 17, 1 / 8: 18, 1 / 4: 20, 1 / 2: 24, 1.0: 32}


@pytest.mark.parametrize("lead,expected_calls", LEADS_K16.items())
def test_discrete_call_counts_k16(lead, expected_calls):
    timesteps = DiffusionObjective(sampler="ddim").inference_levels(16)
    assert len(discrete_schedule(timesteps, lead)) == expected_calls


def test_ddpm_100_lead_eighth_is_113_calls():
    timesteps = DiffusionObjective(sampler="ddpm").inference_levels(100)
    assert lead_offset(1 / 8, 100) == 13  # 12.5 rounds up
    assert len(discrete_schedule(timesteps, 1 / 8)) == 113


def test_lead_offset_rounds_half_up():
    assert [lead_offset(lead, 16) for lead in LEADS_K16] == [0, 1, 2, 4, 8, 16]
    assert lead_offset(0.5 / 16 * 1, 16) == 1  # 0.5 -> 1
    assert lead_offset(1.5 / 16, 16) == 2  # 1.5 -> 2


@pytest.mark.parametrize("lead", list(LEADS_K16))
def test_discrete_levels_are_the_documented_ones(lead):
    timesteps = DiffusionObjective(sampler="ddim").inference_levels(16)
    k_lead = lead_offset(lead, 16)
    calls = discrete_schedule(timesteps, lead)
    sketch_updates = [c for c in calls if c.sketch_next is not None]
    action_updates = [c for c in calls if c.action_next is not None]
    # exactly K updates per stream, each visiting the K timesteps in order
    assert [c.sketch_level for c in sketch_updates] == timesteps
    assert [c.action_level for c in action_updates] == timesteps
    # first k_lead calls: sketch-only, actions held at the first (noisiest) timestep
    for call in calls[:k_lead]:
        assert call.action_next is None and call.action_level == timesteps[0]
    # after the sketch finished, it is read at the final index and never updated again
    for call in calls[16:]:
        assert call.sketch_next is None and call.sketch_level == timesteps[-1]
    # during action updates the sketch is k_lead positions ahead
    for k, call in enumerate(calls[k_lead:16], start=k_lead):
        assert call.sketch_level == timesteps[k] and call.action_level == timesteps[k - k_lead]


@pytest.mark.parametrize("lead,num_steps", [(0.0, 8), (1 / 8, 8), (1 / 8, 16), (0.3, 10), (1.0, 4)])
def test_continuous_schedule_follows_eq6(lead, num_steps):
    calls = continuous_schedule(num_steps, lead)
    assert len(calls) == num_steps + math.ceil(lead * num_steps)
    for k, call in enumerate(calls):
        b = 1 + lead - k / num_steps
        assert call.sketch_level == pytest.approx(min(1, max(0, b - lead)))
        assert call.action_level == pytest.approx(min(1, max(0, b)))
    assert calls[-1].action_next == pytest.approx(0.0)
    assert min(c.sketch_next for c in calls if c.sketch_next is not None) == pytest.approx(0.0)
    # identity exactly where the level does not change: the action is held while b > 1
    held = [c for c in calls if c.action_next is None]
    assert all(c.action_level == 1.0 for c in held)
    assert len(held) == sum(1 for k in range(len(calls)) if 1 + lead - (k + 1) / num_steps >= 1)


def test_sampler_calls_network_once_per_call_and_updates_only_active_streams():
    timesteps = DiffusionObjective(sampler="ddim").inference_levels(16)
    schedule = discrete_schedule(timesteps, 1 / 8)
    seen = []

    def denoise(z, a, call):
        seen.append((call.sketch_level, call.action_level))
        return torch.zeros_like(z), torch.zeros_like(a)

    updates = {"sketch": 0, "action": 0}

    def update(x, u, level, next_level):
        updates["sketch" if x.shape[1] == 11 else "action"] += 1
        return x + 1

    z, a = staggered_sample(denoise, update, torch.zeros(1, 11, 2), torch.zeros(1, 16, 2), schedule)
    assert len(seen) == 18
    assert updates == {"sketch": 16, "action": 16}
    assert float(z[0, 0, 0]) == 16 and float(a[0, 0, 0]) == 16


def test_action_only_sampling_ignores_sketch():
    schedule = discrete_schedule(DiffusionObjective(sampler="ddim").inference_levels(16), 0.0)
    z, a = staggered_sample(
        lambda z, a, call: (None, torch.ones_like(a)),
        lambda x, u, level, next_level: x + u,
        None,
        torch.zeros(1, 4, 2),
        schedule,
    )
    assert z is None and float(a[0, 0, 0]) == 16
