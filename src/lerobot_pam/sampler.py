"""Staggered denoising (Algorithm 1, Eq. 6, Appendix B.2): the sketch runs ahead of the actions.

A schedule is a precomputed list of `Call`s, one per network evaluation (NFE); each names the
level at which the network reads each stream and the level each stream moves to (None: the
stream is held; CLEAN: its last update, to the clean sample). A level is the objective's own
coordinate, a diffusion timestep or a flow gamma (objectives.py); the sampler never reads it. The
sampler is a loop over that list, hands each `Call` to `denoise`, and knows nothing of
observations.

Discrete (DDPM / DDIM over K inference timesteps tau_0 > ... > tau_{K-1}):
    k_lead = floor(eta K + 0.5); call k reads the sketch at tau_min(k, K-1) and the actions at
    tau_max(k - k_lead, 0); the sketch is updated for k < K, the actions for k >= k_lead.
    So: k_lead sketch-only updates with the action noise held, then K action updates with the
    sketch k_lead positions ahead; a finished sketch stays fixed, conditioned at tau_{K-1}.
    Exactly K updates per stream, K + k_lead calls.
Continuous (rectified flow, Euler): b runs from 1 + eta down by 1/K for K + ceil(eta K) calls,
    gamma_Z = clip(b - eta, 0, 1), gamma_A = clip(b, 0, 1); a stream whose level does not change
    is left as it is.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from torch import Tensor

from lerobot_pam.objectives import CLEAN, Clean, Level


@dataclass(frozen=True)
class Call:
    sketch_level: Level  # level at which the network reads the sketch (a timestep or a gamma)
    action_level: Level
    sketch_next: Level | Clean | None  # level after this call's update; CLEAN: x_0; None: held (identity)
    action_next: Level | Clean | None


def lead_offset(lead: float, num_steps: int) -> int:
    """k_lead = floor(eta K + 0.5) in {0..K}: half-integer offsets round up.

    Paper: App. B.2 (discrete sketch lead; NFE = K + k_lead).
    """
    return min(num_steps, int(math.floor(lead * num_steps + 0.5)))


def discrete_schedule(timesteps: Sequence[int], lead: float) -> list[Call]:
    """Schedule over K scheduler timesteps (noisiest first) with the discrete lead offset.

    Paper: Alg. 1 with k_lead / K in place of eta (App. B.2, discrete sketch lead).
    """
    num_steps = len(timesteps)
    k_lead = lead_offset(lead, num_steps)
    calls = []
    for k in range(num_steps + k_lead):
        sketch_pos, action_pos = min(k, num_steps - 1), k - k_lead
        sketch_next = (timesteps[k + 1] if k + 1 < num_steps else CLEAN) if k < num_steps else None
        action_next = None
        if action_pos >= 0:
            action_next = timesteps[action_pos + 1] if action_pos + 1 < num_steps else CLEAN
        calls.append(Call(timesteps[sketch_pos], timesteps[max(action_pos, 0)], sketch_next, action_next))
    return calls


def continuous_schedule(num_steps: int, lead: float) -> list[Call]:
    """Eq. 6 directly: K + ceil(eta K) Euler calls, identity where a level is unchanged.

    Paper: Eq. 6, Alg. 1 (lines 2-3), App. B.2 (rectified-flow sampling).
    """
    num_calls = num_steps + math.ceil(lead * num_steps - 1e-9)

    def levels(k: int) -> tuple[float, float]:
        b = 1.0 + lead - k / num_steps
        clip = lambda v: min(1.0, max(0.0, v))  # noqa: E731
        return clip(b - lead), clip(b)

    calls = []
    for k in range(num_calls):
        (z_now, a_now), (z_next, a_next) = levels(k), levels(k + 1)
        calls.append(
            Call(z_now, a_now, z_next if z_next != z_now else None, a_next if a_next != a_now else None)
        )
    return calls


def staggered_sample(
    denoise: Callable[[Tensor | None, Tensor, Call], tuple[Tensor | None, Tensor | None]],
    update: Callable[[Tensor, Tensor, Level, Level | Clean], Tensor],
    sketch: Tensor | None,
    action: Tensor,
    schedule: Sequence[Call],
    sketch_hook: Callable[[int, Call, Tensor], Tensor] | None = None,
) -> tuple[Tensor | None, Tensor]:
    """Run Algorithm 1. `sketch` may be None (action-only backbone): the sketch fields are ignored.

    denoise(sketch, action, call) -> (u_sketch, u_action): the network at call.sketch_level /
        call.action_level; u_action may be None where call.action_next is None (actions held)
    update(x, u, level, next_level) -> x at next_level
    sketch_hook(k, call, sketch) -> sketch: optional, sees the sketch state the network reads at
        call k (at call.sketch_level) and returns the one it reads instead; used to record a
        sketch denoising trajectory and to replay a donor's (the intervention of Figure 7).
    Paper: Alg. 1 (the loop, lines 2-7); the hook serves App. C.3.
    """
    for k, call in enumerate(schedule):
        if sketch_hook is not None and sketch is not None:
            sketch = sketch_hook(k, call, sketch)
        u_sketch, u_action = denoise(sketch, action, call)
        if sketch is not None and call.sketch_next is not None:
            sketch = update(sketch, u_sketch, call.sketch_level, call.sketch_next)
        if call.action_next is not None:
            action = update(action, u_action, call.action_level, call.action_next)
    return sketch, action
