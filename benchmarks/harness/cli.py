"""Command lines: a driver's parser, its comma-list argument types, and commands as a user types them."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def make_parser(doc: str | None) -> argparse.ArgumentParser:
    """An argument parser described by the first paragraph of the script's docstring."""
    return argparse.ArgumentParser(description=(doc or "").split("\n\n")[0])


def add_flags(parser: argparse.ArgumentParser, type=None, **defaults) -> None:
    """Add a flag `--<name>` (underscores as hyphens) per keyword, in their order: of `type`, with the
    keyword's value as its default and no help text."""
    for name, default in defaults.items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=type, default=default)


def parse_ints(text: str) -> list[int]:
    """An argparse `type`: '64,256' -> [64, 256] (empty items skipped)."""
    return [int(item) for item in text.split(",") if item]


def parse_list(text: str) -> list[str]:
    """An argparse `type`: 'fp32,bf16' -> ['fp32', 'bf16'] (empty items skipped)."""
    return [item for item in text.split(",") if item]


def parse_unique(spec: str, what: str, cast=str) -> list:
    """'0,1' -> [0, 1] with `cast`; an empty list, a repeat or a bad item exits naming the flag --`what`."""
    try:
        items = [cast(x.strip()) for x in spec.split(",") if x.strip()]
    except ValueError as error:
        raise SystemExit(f"Bad --{what} {spec!r}: {error}.") from None
    if not items or len(items) != len(set(items)):
        raise SystemExit(f"--{what} {spec!r} must be a non-empty comma-separated list without repeats.")
    return items


def parse_arm_seeds(spec: str, what: str) -> list[tuple[str, int]]:
    """'pam:1,auxiliary_only:0' -> [("pam", 1), ("auxiliary_only", 0)], in the order given; a repeat or an
    item that is not ARM:SEED exits naming the flag --`what`."""
    pairs = []
    for item in parse_unique(spec, what):
        arm, sep, seed = item.partition(":")
        if not sep or not seed.strip().lstrip("-").isdigit():
            raise SystemExit(f"Bad --{what} item {item!r}: write ARM:SEED, e.g. pam:1.")
        pairs.append((arm.strip(), int(seed)))
    return pairs


def parse_sizes(text: str | None) -> list[tuple[int | None, int | None]]:
    """'8x256,4x128' -> [(8, 256), (4, 128)]; None -> PamConfig's size (or --layers)."""
    if not text:
        return [(None, None)]
    try:
        return [tuple(int(v) for v in size.lower().split("x")) for size in text.split(",")]
    except ValueError as error:
        raise SystemExit(
            f"--sizes wants LAYERSxWIDTH items separated by commas (e.g. 8x256,4x128), got {text!r}."
        ) from error


def require_positive(args, names: list[str]) -> None:
    """Exit naming each flag among the dests `names` set below 1 (unset ones, None, pass)."""
    small = [
        f"--{n.replace('_', '-')}" for n in names if getattr(args, n) is not None and getattr(args, n) < 1
    ]
    if small:
        raise SystemExit(f"{', '.join(small)} must be >= 1.")


def as_typed(cmd: list[str], root: Path = REPO) -> str:
    """A command as a user types it from the repository `root`: root-relative paths, CLIs by name."""
    return shlex.join(map(str, cmd)).replace(f"{Path(sys.executable).parent}/", "").replace(f"{root}/", "")
