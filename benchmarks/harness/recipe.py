"""Training recipes: a PAM decoder size, batch, optimizer schedule and epoch budget; a --pilot-grid of them;
the steps a budget takes."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace


@dataclass(frozen=True)
class Recipe:
    """A PAM training recipe: decoder size, batch, learning rate and warmup, and the budget in epochs of
    training anchors (the defaults: converged Push-T's)."""

    layers: int = 4
    dim: int = 128
    heads: int = 4
    batch: int = 256
    lr: float = 3e-4
    warmup: int = 500
    epochs: float = 150.0

    @property
    def name(self) -> str:
        """The recipe as a results key, e.g. 4x128_b256_lr0.0003_w500_e150."""
        return f"{self.layers}x{self.dim}_b{self.batch}_lr{self.lr:g}_w{self.warmup}_e{self.epochs:g}"

    def validate(self) -> None:
        """Exit naming every value that cannot train."""
        problems = [
            msg
            for bad, msg in [
                (self.layers < 1 or self.dim < 1 or self.heads < 1, "layers, dim and heads must be >= 1"),
                (
                    self.dim % max(self.heads, 1) != 0,
                    f"dim {self.dim} must be divisible by heads {self.heads}",
                ),
                (self.batch < 1, "batch size must be >= 1"),
                (not self.lr > 0, "lr must be > 0"),
                (self.warmup < 0, "warmup must be >= 0"),
                (not self.epochs > 0, "epochs must be > 0"),
            ]
            if bad
        ]
        if problems:
            raise SystemExit(f"Bad recipe {asdict(self)}: " + "; ".join(problems) + ".")


def steps_for(epochs: float, anchors: int, batch: int) -> int:
    """Training steps for `epochs` passes over `anchors` training anchors at `batch` (at least one)."""
    return max(1, math.ceil(epochs * anchors / batch))


GRID_KEYS = {"lr": float, "warmup": int, "dim": int, "layers": int, "heads": int, "batch": int}


def parse_grid(spec: str, base: Recipe) -> list[Recipe]:
    """'lr=1e-4;lr=3e-4,dim=256' -> one Recipe per ';'-separated cell, overriding `base`."""
    recipes = []
    for cell in filter(None, (c.strip() for c in spec.split(";"))):
        overrides = {}
        for item in cell.split(","):
            key, sep, value = item.partition("=")
            if not sep or key.strip() not in GRID_KEYS:
                raise SystemExit(
                    f"Bad --pilot-grid cell {cell!r}: use key=value pairs with keys {list(GRID_KEYS)}."
                )
            overrides[key.strip()] = GRID_KEYS[key.strip()](value)
        recipes.append(replace(base, **overrides))
    if not recipes:
        raise SystemExit("--pilot-grid is empty; give at least one cell, e.g. 'lr=1e-4;lr=3e-4'.")
    return recipes
