"""The policy's guards: checkpoint files that prove their integrity, and losses, actions and
observations that are checked, each failing with a message that names the cause and the fix.

`PamPolicy` calls these; they hold no state of their own (the policy, its config and the tensors
are passed in).
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import torch
from lerobot.utils.constants import OBS_ENV_STATE
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from lerobot_pam.configuration_pam import PamConfig

CHECKSUM_KEY = "pam_weights_sha256"  # model.safetensors metadata: detects bytes altered after saving
CHECKPOINT_FIX = "Re-save it, re-download it, or pick another checkpoint."


# ----------------------------------------------------------------------------- checkpoint files


def weights_checksum(tensors: dict[str, Tensor]) -> str:
    """SHA-256 over every tensor's name, dtype, shape and bytes, in name order."""
    digest = hashlib.sha256()
    for name in sorted(tensors):
        tensor = tensors[name].detach().cpu().contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def write_weights_checksum(model_file: Path) -> None:
    """Rewrite a saved safetensors file with the checksum of its weights in its metadata."""
    tensors = load_file(model_file)
    with safe_open(model_file, "pt") as handle:
        metadata = handle.metadata() or {}
    save_file(tensors, model_file, metadata={**metadata, CHECKSUM_KEY: weights_checksum(tensors)})


def require_intact_file(model_file: str) -> None:
    """Raise if the file's weights fail the checksum it was saved with (absent in older checkpoints)."""
    with safe_open(model_file, "pt") as handle:
        expected = (handle.metadata() or {}).get(CHECKSUM_KEY)
    if expected is not None and weights_checksum(load_file(model_file)) != expected:
        raise ValueError(
            f"The PAM checkpoint {model_file} is corrupt: its weights fail their checksum. {CHECKPOINT_FIX}"
        )


def unreadable_file(model_file: str, error: Exception) -> ValueError:
    """The error for a checkpoint file safetensors cannot read."""
    return ValueError(
        f"Cannot read the PAM checkpoint {model_file}: it is corrupt or truncated ({error}). {CHECKPOINT_FIX}"
    )


UNREADABLE = (SafetensorError, OSError)  # what reading a corrupt or truncated file raises


def require_finite_weights(model: nn.Module, model_file: str) -> None:
    """Raise if a loaded floating-point tensor holds NaN/inf."""
    weights = model.state_dict().items()
    bad = [name for name, tensor in weights if tensor.is_floating_point() and not tensor.isfinite().all()]
    if bad:
        raise ValueError(
            f"The PAM checkpoint {model_file} holds NaN/inf weights in {len(bad)} tensor(s) (e.g. {bad[:3]}): "
            "it was saved after training diverged or the file is corrupt. Pick an earlier checkpoint, "
            "re-download it, or retrain."
        )


# ----------------------------------------------------------------------------- training and inference


def require_finite_loss(info: dict[str, float], step: int, config: PamConfig) -> None:
    """A NaN/inf loss stops training before its optimizer step (`step`: this one), so no checkpoint saves it."""
    bad = {
        name: value for name, value in info.items() if isinstance(value, float) and not math.isfinite(value)
    }
    if bad:
        raise FloatingPointError(
            f"PAM's training loss went non-finite at training step {step}: {bad} "
            f"({' and '.join(name.removesuffix('_loss') + ' stream' for name in bad)}). Training stopped "
            "before the optimizer step. Check the data for NaN/inf, lower --policy.optimizer_lr "
            f"(now {config.optimizer_lr}), keep --policy.optimizer_grad_clip_norm finite, or resume "
            "from the last good checkpoint."
        )


def require_observation_features(config: PamConfig, batch: dict[str, Tensor]) -> None:
    """Every input feature the policy was trained on must be in the observation."""
    missing = [key for key in config.input_features if key not in batch]
    if not missing:
        return
    given = sorted(key for key in batch if key.startswith("observation."))
    fixes = []
    if OBS_ENV_STATE in missing:
        fixes.append(
            f"this policy was trained on {OBS_ENV_STATE} (keypoints): evaluate it with "
            "--env.obs_type=environment_state_agent_pos, or on a robot or env that provides it"
        )
    if any(key in config.image_features for key in missing):
        fixes.append(
            "this policy was trained on camera images: evaluate it with --env.obs_type=pixels_agent_pos, "
            "or on a robot whose cameras give those keys"
        )
    fixes.append(
        "or map the observation's names onto the policy's with --rename_map='{\"<given>\": \"<expected>\"}'"
    )
    raise ValueError(
        f"The observation lacks {missing}, which this PAM policy was trained on (it has {given}); "
        + "; ".join(fixes)
        + "."
    )


def require_finite_actions(actions: Tensor, observation: dict[str, Tensor]) -> None:
    """NaN/inf actions never leave the policy (nothing reaches an env or a robot)."""
    if actions.isfinite().all():
        return
    bad_inputs = [
        key
        for key, value in observation.items()
        if isinstance(value, Tensor) and value.is_floating_point() and not value.isfinite().all()
    ]
    cause = (
        f"the observation holds NaN/inf in {bad_inputs} (check the sensors / env and the normalization "
        "statistics: a zero-range min/max divides by zero)"
        if bad_inputs
        else "the observation is finite, so check the checkpoint's weights and its normalization statistics "
        "(policy_preprocessor/postprocessor *.safetensors)"
    )
    raise FloatingPointError(f"PAM sampled non-finite actions; none was returned: {cause}.")
