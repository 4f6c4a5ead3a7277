"""Results files: JSON written atomically, read back, updated in place by parallel stages; stage wall times."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

RESULTS_LOCK = threading.Lock()  # stages finish in parallel threads; one read-modify-write at a time


def write_json(path: Path, payload: dict) -> None:
    """Write `payload` (indent 2, a final newline) to `path`, parents made, through a temporary file
    beside it (`<name>.tmp`): an interrupted run leaves the previous results, never half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    tmp.replace(path)


def read_json(path: Path, default=None):
    """The JSON at `path`, or `default` when there is no file."""
    return json.loads(path.read_text()) if path.exists() else default


def load_results(path: Path) -> dict:
    """A results file, or {} before its first stage."""
    return read_json(path, {})


def update_results(path: Path, **entries) -> dict:
    """Merge top-level `entries` into the results at `path` (a dict value updates the dict already there,
    any other value replaces it); returns the results written."""
    with RESULTS_LOCK:
        results = load_results(path)
        for key, value in entries.items():
            if isinstance(value, dict) and isinstance(results.get(key), dict):
                results[key].update(value)
            else:
                results[key] = value
        write_json(path, results)
    return results


def set_result(path: Path, keys: list[str], value) -> None:
    """Set results[keys[0]][keys[1]]...[keys[-1]] = value in the file at `path`, making the levels between."""
    with RESULTS_LOCK:
        results = load_results(path)
        node = results
        for key in keys[:-1]:
            node = node.setdefault(key, {})
        node[keys[-1]] = value
        write_json(path, results)


def add_stage_wall(wall: dict, stage: str, start: float) -> None:
    """Add the seconds since `start` (rounded) to wall[stage], the stage's time summed over the invocations
    that ran it; under 5 s it was found done, not run, and counts nothing."""
    if time.time() - start > 5:
        wall[stage] = wall.get(stage, 0) + round(time.time() - start)
