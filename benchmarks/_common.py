"""Plumbing the benchmark scripts share: their argument parser and its comma-list types, JSON
results, markdown tables, and running a CLI stage into a log.

Scripts run as `python benchmarks/<name>.py`, so this folder is on sys.path and they import
`from _common import ...`. Nothing here measures anything.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from collections.abc import Iterable, Sequence
from pathlib import Path


def make_parser(doc: str | None) -> argparse.ArgumentParser:
    """An argument parser described by the first paragraph of the script's docstring."""
    return argparse.ArgumentParser(description=(doc or "").split("\n\n")[0])


def parse_ints(text: str) -> list[int]:
    """An argparse `type`: '64,256' -> [64, 256] (empty items skipped)."""
    return [int(item) for item in text.split(",") if item]


def parse_list(text: str) -> list[str]:
    """An argparse `type`: 'fp32,bf16' -> ['fp32', 'bf16'] (empty items skipped)."""
    return [item for item in text.split(",") if item]


def write_json(path: Path, payload: dict) -> None:
    """Write `payload` (indent 2) to `path`, parents made, through a temporary file beside it
    (`<name>.tmp`): an interrupted run leaves the previous results, never half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    tmp.replace(path)


def markdown_table(header: Sequence[str], align: str, rows: Iterable[Sequence[object]]) -> list[str]:
    """The lines of a markdown table; `align` has one letter per column, "l" (left) or "r" (right)."""
    if len(align) != len(header) or set(align) - {"l", "r"}:
        raise ValueError(f"align needs one 'l' or 'r' per column ({len(header)}), got {align!r}.")
    separator = "|" + "".join("---:|" if a == "r" else "---|" for a in align)
    return [_row(header), separator, *(_row(row) for row in rows)]


def _row(cells: Sequence[object]) -> str:
    return "| " + " | ".join(str(cell) for cell in cells) + " |"


def _die_with_parent() -> None:
    """Linux prctl(PR_SET_PDEATHSIG, SIGTERM): a killed driver takes its stage along (no orphan on a run dir)."""
    import ctypes
    import signal

    ctypes.CDLL(None).prctl(1, signal.SIGTERM)


REPO = Path(__file__).resolve().parents[1]


def as_typed(cmd: list[str], root: Path = REPO) -> str:
    """A command as a user types it from the repository `root`: root-relative paths, CLIs by name."""
    import shlex
    import sys

    return shlex.join(map(str, cmd)).replace(f"{Path(sys.executable).parent}/", "").replace(f"{root}/", "")


def run_logged(cmd: list[str], log: Path, threads: int) -> float:
    """Run `cmd` from the repository root with `threads` torch threads, offline, appending its output to
    `log`; returns its wall time in seconds. A failure raises, naming the program and the log."""
    env = {
        **os.environ,
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
        "WANDB_MODE": "disabled",
        "HF_HUB_OFFLINE": "1",
        "PYTHONWARNINGS": "ignore",
    }
    log.parent.mkdir(parents=True, exist_ok=True)
    start = time.time()
    with log.open("a") as handle:
        handle.write(f"\n$ {' '.join(map(str, cmd))}\n")
        handle.flush()
        result = subprocess.run(
            cmd, stdout=handle, stderr=subprocess.STDOUT, env=env, cwd=REPO, preexec_fn=_die_with_parent
        )
    if result.returncode != 0:
        program = Path(cmd[1] if Path(cmd[0]).name.startswith("python") else cmd[0]).name
        raise RuntimeError(f"{program} failed (exit {result.returncode}); see {log}")
    return time.time() - start
