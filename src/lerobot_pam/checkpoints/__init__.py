"""Converged PAM checkpoints that ship inside the package (inference-only EMA weights, safetensors).

``converged_pusht``: the seed-0 PAM of the converged keypoints Push-T benchmark (issue 12 in
BENCHMARKS.md), exported with ``lerobot-pam-export``; its folder's ``export.json`` names the run
and the command that made it. It loads offline like any LeRobot checkpoint::

    lerobot-eval --policy.path=$(python -c "from lerobot_pam.checkpoints import shipped_checkpoint; print(shipped_checkpoint())") ...
"""

from __future__ import annotations

from pathlib import Path

CONVERGED_PUSHT = "converged_pusht"
HERE = Path(__file__).resolve().parent


def shipped_checkpoint(name: str = CONVERGED_PUSHT) -> Path:
    """The folder of a shipped checkpoint, ready for ``--policy.path``."""
    folder = HERE / name
    if not (folder / "config.json").exists() or not (folder / "model.safetensors").exists():
        available = sorted(path.name for path in HERE.iterdir() if (path / "config.json").exists())
        raise FileNotFoundError(
            f"No shipped checkpoint '{name}' in {HERE} (available: {available or 'none'}). "
            "Reinstall lerobot_policy_pam, or pass a checkpoint of your own."
        )
    return folder
