"""Exponential moving average of the weights (Diffusion Policy / diffusers EMAModel warmup).

decay(step) = min(max_decay, 1 - (1 + step) ** -power): small at first so the average
follows the fast-moving early weights, approaching `max_decay` later.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


def ema_decay(step: int, power: float, max_decay: float) -> float:
    """min(max_decay, 1 - (1 + step) ** -power), 0 before the first step. Paper: Table 7 (EMA)."""
    if step <= 0:
        return 0.0
    return min(max_decay, 1.0 - (1.0 + step) ** -power)


def make_average(model: nn.Module) -> nn.Module:
    """A frozen copy of `model` that holds the averaged weights."""
    average = copy.deepcopy(model)
    average.requires_grad_(False)
    average.eval()
    return average


@torch.no_grad()
def update_average(average: nn.Module, model: nn.Module, decay: float) -> None:
    """average <- decay * average + (1 - decay) * model for the parameters; buffers are copied.

    PAM's buffers are constants (attention biases with -inf entries, stream indices), which an
    average would only corrupt (-inf lerp -inf is nan).
    """
    average_params = list(average.parameters())
    model_params = list(model.parameters())
    torch._foreach_lerp_(average_params, model_params, 1.0 - decay)
    for average_buffer, buffer in zip(average.buffers(), model.buffers(), strict=True):
        average_buffer.copy_(buffer)
