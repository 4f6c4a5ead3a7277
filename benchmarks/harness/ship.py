"""Shipping a run: its final checkpoint exported (EMA weights only) with the commands that reproduce it.

A shipped checkpoint is a folder under benchmarks/checkpoints/ holding the exported policy and
`reproduce.json` (train and eval commands, the numbers they gave). A checkpoint that also ships
inside the package keeps one copy there; its folder under benchmarks/checkpoints/ is a relative
link to it, so the reproduce commands keep their path.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

from .results import write_json

REPRODUCE_FILE = "reproduce.json"


def measured_on(protocol: dict, use_amp: bool) -> str:
    """reproduce.json's "measured_on" for a row of a driver's `protocol`: the CPU, the torch threads its
    evaluations ran with and the precision (the checkpoint's `use_amp`, which lerobot-eval follows). A replay
    is exact only on a like CPU with the same thread count: the threads set the order of the sums."""
    threads = protocol.get("threads")
    if threads is None:  # runs recorded before "threads": their budget line says it
        found = re.match(r"(\d+) torch thread", protocol.get("cpu_budget") or "")
        threads = int(found.group(1)) if found else None
    cpu = protocol.get("cpu") or "a CPU not recorded"
    where = f"OMP_NUM_THREADS={threads}" if threads else protocol.get("cpu_budget", "threads not recorded")
    return f"{cpu}, {where}, {'bf16 autocast' if use_amp else 'fp32'}"


def export_checkpoint(pretrained: Path, dest: Path, reproduce: dict) -> Path:
    """Export the `pretrained` model dir to `dest` (replacing what is there, a link included) and write its
    reproduce.json; returns `dest`."""
    from lerobot_pam.export import export

    if dest.is_symlink():  # a packaged run: its files live inside the package (see move_into_package)
        dest.unlink()
    elif dest.exists():
        shutil.rmtree(dest)
    export(pretrained, dest)
    write_json(dest / REPRODUCE_FILE, reproduce)
    return dest


def move_into_package(shipped: Path, inside: Path) -> None:
    """Move the shipped folder to `inside` (the package's copy, replaced) and leave a relative link in its place."""
    if inside.exists():
        shutil.rmtree(inside)
    shutil.move(shipped, inside)
    shipped.symlink_to(os.path.relpath(inside, shipped.parent), target_is_directory=True)
