"""Benchmark drivers (`benchmarks/<name>.py`) loaded as modules, for their tests."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_driver(name: str):
    """`benchmarks/<name>.py` as the module `name`, with benchmarks/ on sys.path (the harness it imports),
    registered in sys.modules before it runs (dataclasses look their module up while the file executes)."""
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def save_like_lerobot(checkpoints: Path, step: int) -> Path:
    """A fake checkpoint saved the way `lerobot_train.py` saves one: its files first, then LeRobot's own
    `update_last_checkpoint` moves `last` to it. Returns its pretrained_model folder."""
    from lerobot.common.train_utils import update_last_checkpoint

    model = checkpoints / f"{step:06d}" / "pretrained_model"
    model.mkdir(parents=True)
    (model / "model.safetensors").write_text("weights")
    update_last_checkpoint(model.parent)
    return model
