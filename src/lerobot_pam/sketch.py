"""The proprioceptive sketch (paper Section 3.2 and Appendix A).

A sketch is the matrix of M control points of a clamped cubic B-spline that fits the
robot's *remaining* configuration path q_t..q_T, expressed relative to q_t and indexed by
arc-length phase (so it carries geometry, not timing). This module is pure math: it knows
nothing of LeRobot or of the network.

Recipe (Appendix A, followed to the letter):
  1. relative path  dq_u = q_u - q_t
  2. cumulative Euclidean arc length s_u (equal weight per dimension), L = s_T, phase s_u / L
  3. retain the first sample and every sample whose increment from the preceding *original*
     sample exceeds eps = max(1e-8 * R, machine eps), R the largest per-coordinate range of the
     configurations supplied
  4. linear interpolation onto N = 64 uniform phase samples n/(N-1), both ends included;
     first and last samples set to 0 and q_T - q_t
  5. clamped cubic B-spline, four repeated knots at 0 and 1, interior knots j/(M-3)
  6. endpoint-constrained least squares (z_0 = 0, z_{M-1} = q_T - q_t) through a precomputed
     pseudoinverse per (M, N)
  7. zero sketch when the path has one sample or L < eps.

Two implementations give the same numbers: a readable NumPy one for a single path
(`fit_sketch`) and a batched torch one over padded paths (`BatchedSketchFitter`), used by the
training preprocessor. `fit_sketch` accepts torch tensors too and routes them to the latter.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np
import torch
from scipy.interpolate import BSpline

Parameterization = Literal["arc_length", "time"]
PARAMETERIZATIONS: tuple[str, ...] = ("arc_length", "time")
DEFAULT_NUM_PHASE_SAMPLES = 64
SPLINE_DEGREE = 3
MACHINE_EPS = float(np.finfo(np.float64).eps)


# ----------------------------------------------------------------------------- basis


def _check_num_control_points(num_control_points: int) -> None:
    if int(num_control_points) != num_control_points or num_control_points < 4:
        raise ValueError(
            f"A clamped cubic B-spline sketch needs num_control_points M >= 4, got {num_control_points}. "
            "Choose M with `lerobot-pam-audit` (the paper uses M = 12 on Push-T)."
        )


def _check_parameterization(parameterization: str) -> None:
    if parameterization not in PARAMETERIZATIONS:
        raise ValueError(
            f"Unknown sketch parameterization {parameterization!r}; use one of {PARAMETERIZATIONS} "
            "('time' is the paper's time-indexed ablation)."
        )


def knot_vector(num_control_points: int) -> np.ndarray:
    """Clamped cubic knots: 0,0,0,0, 1/(M-3), ..., (M-4)/(M-3), 1,1,1,1 -> (M + 4,).

    Paper: App. A.2 (knot vector).
    """
    _check_num_control_points(num_control_points)
    interior = np.arange(1, num_control_points - 3) / (num_control_points - 3)
    return np.concatenate([np.zeros(4), interior, np.ones(4)])


def basis_matrix(num_control_points: int, phase: np.ndarray) -> np.ndarray:
    """Cox-de Boor cubic basis B_{m,3}(phase) as a dense (P, M) matrix (scipy's design matrix).

    Paper: Eq. 4, App. A.2 (basis B_{m,3}).
    """
    phase = np.clip(np.asarray(phase, dtype=np.float64), 0.0, 1.0)
    knots = knot_vector(num_control_points)
    basis = BSpline.design_matrix(phase, knots, SPLINE_DEGREE).toarray()
    # Clamped knots interpolate the end control points: B_0(0) = 1 and B_{M-1}(1) = 1 exactly.
    # scipy's recursion can return 1 - 1 ulp at phase 1 (e.g. M = 24), which would make the
    # decoded endpoint differ from q_T - q_t; pin both end rows to the exact unit vectors.
    basis[phase == 0.0] = np.eye(1, num_control_points, 0)
    basis[phase == 1.0] = np.eye(1, num_control_points, num_control_points - 1)
    return basis


def phase_grid(num_phase_samples: int = DEFAULT_NUM_PHASE_SAMPLES) -> np.ndarray:
    """Uniform phase samples n / (N - 1), n = 0..N-1, both ends included -> (N,).

    Paper: App. A.1 / A.2 (N = 64 phase samples phi_n = n/(N-1)).
    """
    if num_phase_samples < 2:
        raise ValueError(f"num_phase_samples must be >= 2 (the paper uses 64), got {num_phase_samples}.")
    return np.linspace(0.0, 1.0, num_phase_samples)


@dataclass(frozen=True)
class FitOperator:
    """Precomputed endpoint-constrained least-squares operator for one (M, N).

    z_interior = interior_pinv @ y - endpoint_gain[:, None] * z_end, with z_0 = 0 fixed.
    Paper: Eq. 7 (endpoint contribution subtracted, interior solved by pseudoinverse).
    """

    basis: np.ndarray  # (N, M) basis at the phase grid
    interior_pinv: np.ndarray  # (M-2, N) pseudoinverse of the interior columns
    endpoint_gain: np.ndarray  # (M-2,) interior_pinv @ basis[:, M-1]


@lru_cache(maxsize=32)
def fit_operator(num_control_points: int, num_phase_samples: int = DEFAULT_NUM_PHASE_SAMPLES) -> FitOperator:
    """The FitOperator of (M, N), computed once and cached. Paper: App. A.2 (precomputed per M and N)."""
    basis = basis_matrix(num_control_points, phase_grid(num_phase_samples))  # (N, M)
    interior_pinv = np.linalg.pinv(basis[:, 1:-1])  # (M-2, N)
    endpoint_gain = interior_pinv @ basis[:, -1]  # (M-2,)
    for array in (basis, interior_pinv, endpoint_gain):
        array.setflags(write=False)
    return FitOperator(basis, interior_pinv, endpoint_gain)


# ----------------------------------------------------------------------------- tolerance


def default_eps(configurations: np.ndarray | torch.Tensor) -> float:
    """eps = max(1e-8 * R, machine eps), R the largest per-coordinate range of `configurations` (T, d).

    Paper: App. A.1 (retention tolerance eps).
    """
    array = np.asarray(configurations.detach().cpu() if torch.is_tensor(configurations) else configurations)
    array = array.reshape(-1, array.shape[-1]).astype(np.float64)
    if array.shape[0] == 0:
        return MACHINE_EPS
    largest_range = float(np.max(np.ptp(array, axis=0)))
    if not np.isfinite(largest_range):
        raise ValueError("Configurations contain NaN or inf; clean the state column before fitting sketches.")
    return max(1e-8 * largest_range, MACHINE_EPS)


# ----------------------------------------------------------------------------- NumPy path


def resample_path(
    path: np.ndarray,
    num_phase_samples: int = DEFAULT_NUM_PHASE_SAMPLES,
    eps: float | None = None,
    parameterization: Parameterization = "arc_length",
) -> np.ndarray | None:
    """Relative path q_u - q_t resampled onto the phase grid -> (N, d), or None if degenerate.

    Paper: Eq. 3 (arc-length phase), App. A.1 (retention, interpolation, endpoints, L < eps); "time": Table 5.
    """
    _check_parameterization(parameterization)
    path = _as_path(path)
    eps = default_eps(path) if eps is None else float(eps)
    relative = path - path[0]  # (T, d)
    increments = np.linalg.norm(np.diff(path, axis=0), axis=1)  # (T-1,)
    arc_length = np.concatenate([[0.0], np.cumsum(increments)])  # (T,)
    total_length = arc_length[-1]
    if path.shape[0] < 2 or total_length < eps:
        return None
    if parameterization == "arc_length":
        keep = np.concatenate([[True], increments > eps])
        source_phase = arc_length[keep] / total_length
        source_points = relative[keep]
    else:  # uniform time: sample u sits at (u - t) / (T - t)
        source_phase = np.arange(path.shape[0]) / (path.shape[0] - 1)
        source_points = relative
    grid = phase_grid(num_phase_samples)
    resampled = np.stack(
        [np.interp(grid, source_phase, source_points[:, j]) for j in range(path.shape[1])], 1
    )
    resampled[0] = 0.0
    resampled[-1] = relative[-1]
    return resampled


def fit_sketch(
    path: np.ndarray | torch.Tensor,
    num_control_points: int,
    num_phase_samples: int = DEFAULT_NUM_PHASE_SAMPLES,
    eps: float | None = None,
    parameterization: Parameterization = "arc_length",
) -> np.ndarray | torch.Tensor:
    """Fit the sketch of a remaining path q_t..q_T (T, d) -> all M control points (M, d), z_0 = 0.

    `eps` defaults to the tolerance computed from `path` itself; pass the dataset-wide value to
    reproduce training targets. Torch input returns a torch tensor (via BatchedSketchFitter).
    Paper: Eq. 7 (endpoint-constrained least squares), Sec. 3.2 (z_0 = 0, z_{M-1} = q_T - q_t).
    """
    _check_num_control_points(num_control_points)
    if torch.is_tensor(path):
        fitter = BatchedSketchFitter(
            num_control_points, num_phase_samples, parameterization, device=path.device
        )
        eps = default_eps(path) if eps is None else eps
        padded = path.to(torch.float64)[None]
        lengths = torch.tensor([path.shape[0]], device=path.device)
        return fitter(padded, lengths, eps=eps)[0].to(
            path.dtype if path.is_floating_point() else torch.float64
        )
    path = _as_path(path)
    resampled = resample_path(path, num_phase_samples, eps, parameterization)
    coeffs = np.zeros((num_control_points, path.shape[1]))
    if resampled is None:
        return coeffs
    operator = fit_operator(num_control_points, num_phase_samples)
    z_end = resampled[-1]  # (d,)
    coeffs[1:-1] = operator.interior_pinv @ resampled - np.outer(operator.endpoint_gain, z_end)
    coeffs[-1] = z_end
    return coeffs


def decode_sketch(coeffs: np.ndarray | torch.Tensor, phase: np.ndarray | int) -> np.ndarray | torch.Tensor:
    """Evaluate the relative path sum_m B_m(phase) z_m.  coeffs (..., M, d) -> (..., P, d).

    `phase` is an array of phases in [0, 1] or an int P for P uniform phases.
    Paper: Eq. 4 (relative path Delta q_hat(phi)).
    """
    num_control_points = coeffs.shape[-2]
    phase = phase_grid(phase) if isinstance(phase, int) else np.asarray(phase, dtype=np.float64)
    basis = basis_matrix(num_control_points, phase)  # (P, M)
    if torch.is_tensor(coeffs):
        basis_t = torch.as_tensor(basis, dtype=coeffs.dtype, device=coeffs.device)
        return torch.einsum("pm,...md->...pd", basis_t, coeffs)
    return np.einsum("pm,...md->...pd", basis, np.asarray(coeffs))


def _as_path(path: np.ndarray) -> np.ndarray:
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[0] < 1:
        raise ValueError(
            f"A remaining path must be a (T >= 1, d) array of configurations, got shape {path.shape}."
        )
    if not np.all(np.isfinite(path)):
        raise ValueError(
            "The remaining path contains NaN or inf; clean the state column before fitting sketches."
        )
    return path


# ----------------------------------------------------------------------------- batched torch path


class BatchedSketchFitter:
    """Fits sketches of many padded remaining paths at once, in torch (float64 inside).

    paths (B, L, d) hold q_t..q_T of each row in [:length]; entries past a row's length are
    ignored. Identical numbers to `fit_sketch` (same retention rule, interpolation and operator);
    interpolation over the *retained* samples is done by forward-filling dropped samples with the
    last retained one, which leaves piecewise-linear interpolation unchanged.
    Paper: Eq. 3, App. A.1 and Eq. 7, batched (the training targets).
    """

    def __init__(
        self,
        num_control_points: int,
        num_phase_samples: int = DEFAULT_NUM_PHASE_SAMPLES,
        parameterization: Parameterization = "arc_length",
        device: torch.device | str = "cpu",
    ):
        _check_num_control_points(num_control_points)
        _check_parameterization(parameterization)
        operator = fit_operator(num_control_points, num_phase_samples)
        self.num_control_points = num_control_points
        self.parameterization = parameterization
        as_tensor = lambda array: torch.tensor(array, dtype=torch.float64, device=device)  # noqa: E731
        self.grid = as_tensor(phase_grid(num_phase_samples))  # (N,)
        self.interior_pinv = as_tensor(operator.interior_pinv)  # (M-2, N)
        self.endpoint_gain = as_tensor(operator.endpoint_gain)  # (M-2,)

    @torch.no_grad()
    def __call__(self, paths: torch.Tensor, lengths: torch.Tensor, eps: float) -> torch.Tensor:
        """paths (B, L, d), lengths (B,) -> coefficients (B, M, d) float64, z_0 = 0."""
        resampled, degenerate = self.resample(paths, lengths, eps)
        return self.fit(resampled, degenerate)

    @torch.no_grad()
    def resample(
        self, paths: torch.Tensor, lengths: torch.Tensor, eps: float
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Phase-resampled relative paths (B, N, d) float64 and the degenerate mask (B,) (zero sketch)."""
        num_paths, max_len, dim = paths.shape
        lengths = lengths.to(self.grid.device).long()
        if max_len < 2:  # give the interpolation a segment to index
            paths = torch.cat([paths, paths[:, -1:]], dim=1)
            max_len = 2
        positions = torch.arange(max_len, device=self.grid.device)  # (L,)
        clamped = torch.minimum(positions[None], (lengths - 1)[:, None])  # (B, L)
        path = torch.gather(paths.to(self.grid), 1, clamped[..., None].expand(-1, -1, dim))  # (B, L, d)
        relative = path - path[:, :1]  # (B, L, d)
        increments = torch.linalg.vector_norm(path.diff(dim=1), dim=-1)  # (B, L-1)
        arc_length = torch.cat([increments.new_zeros(num_paths, 1), increments.cumsum(1)], 1)  # (B, L)
        total_length = arc_length[:, -1]  # (B,)
        degenerate = (lengths < 2) | (total_length < eps)  # (B,)
        if self.parameterization == "arc_length":
            keep = torch.cat([torch.ones_like(increments[:, :1], dtype=torch.bool), increments > eps], 1)
            source_phase = arc_length / torch.where(degenerate, 1.0, total_length)[:, None]
        else:
            keep = positions[None] < lengths[:, None]
            source_phase = clamped.to(torch.float64) / (lengths - 1).clamp(min=1)[:, None]
        resampled = self._interpolate(source_phase, relative, keep)  # (B, N, d)
        resampled[:, 0] = 0.0
        resampled[:, -1] = relative[:, -1]  # q_T - q_t
        return torch.where(degenerate[:, None, None], 0.0, resampled), degenerate

    def fit(self, resampled: torch.Tensor, degenerate: torch.Tensor) -> torch.Tensor:
        """Endpoint-constrained least squares: resampled (B, N, d) -> coefficients (B, M, d)."""
        z_end = resampled[:, -1]  # (B, d)
        interior = torch.einsum("mn,bnd->bmd", self.interior_pinv, resampled)
        interior = interior - self.endpoint_gain[None, :, None] * z_end[:, None, :]
        coeffs = torch.cat([torch.zeros_like(z_end[:, None]), interior, z_end[:, None]], 1)  # (B, M, d)
        return torch.where(degenerate[:, None, None], 0.0, coeffs)

    def _interpolate(
        self, source_phase: torch.Tensor, points: torch.Tensor, keep: torch.Tensor
    ) -> torch.Tensor:
        """Piecewise-linear interpolation of retained (phase, point) pairs onto the grid -> (B, N, d)."""
        positions = torch.arange(keep.shape[1], device=keep.device)
        last_kept = torch.where(keep, positions, 0).cummax(dim=1).values  # (B, L) forward fill
        phase = torch.gather(source_phase, 1, last_kept)  # (B, L), non-decreasing
        points = torch.gather(points, 1, last_kept[..., None].expand_as(points))  # (B, L, d)
        query = self.grid.expand(phase.shape[0], -1).contiguous()  # (B, N)
        upper = torch.searchsorted(phase.contiguous(), query, right=True).clamp(1, phase.shape[1] - 1)
        lower = upper - 1
        phase_lo, phase_hi = torch.gather(phase, 1, lower), torch.gather(phase, 1, upper)  # (B, N)
        width = phase_hi - phase_lo
        weight = torch.where(width > 0, (query - phase_lo) / torch.where(width > 0, width, 1.0), 0.0)
        weight = weight.clamp(0.0, 1.0)[..., None]  # (B, N, 1)
        index = lambda i: i[..., None].expand(-1, -1, points.shape[-1])  # noqa: E731
        point_lo, point_hi = torch.gather(points, 1, index(lower)), torch.gather(points, 1, index(upper))
        return point_lo + weight * (point_hi - point_lo)


# ----------------------------------------------------------------------------- normalization


@dataclass
class SketchNormalizer:
    """Per-coefficient, per-dimension min/max normalization of the M-1 predicted coefficients.

    Non-constant entries map [min, max] -> [-1, 1]; nearly constant entries keep unit scale and
    only subtract the minimum (Appendix A.3). min/max are the only state; the rest is derived.
    Paper: App. A.3 (training-set min/max normalization of the sketch).
    """

    minimum: torch.Tensor  # (M-1, d)
    maximum: torch.Tensor  # (M-1, d)

    @classmethod
    def from_targets(cls, targets: torch.Tensor) -> SketchNormalizer:
        """targets (num_targets, M-1, d) predicted coefficients, z_0 excluded."""
        if targets.ndim != 3 or targets.shape[0] == 0:
            raise ValueError(
                f"Need (num_targets > 0, M-1, d) sketch targets to fit the normalizer, got {tuple(targets.shape)}."
            )
        return cls(targets.amin(0).to(torch.float32), targets.amax(0).to(torch.float32))

    def _affine(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        minimum = self.minimum.to(like.device, torch.float64)
        value_range = self.maximum.to(like.device, torch.float64) - minimum
        constant = value_range <= max(1e-8 * float(value_range.max().clamp(min=0)), MACHINE_EPS)
        scale = torch.where(constant, 1.0, 2.0 / torch.where(constant, 1.0, value_range))
        shift = torch.where(constant, 0.0, -1.0)
        return minimum, scale, shift

    def normalize(self, coeffs: torch.Tensor) -> torch.Tensor:
        """(..., M-1, d) physical -> normalized."""
        minimum, scale, shift = self._affine(coeffs)
        return ((coeffs.to(torch.float64) - minimum) * scale + shift).to(coeffs.dtype)

    def unnormalize(self, normalized: torch.Tensor) -> torch.Tensor:
        """(..., M-1, d) normalized -> physical."""
        minimum, scale, shift = self._affine(normalized)
        return ((normalized.to(torch.float64) - shift) / scale + minimum).to(normalized.dtype)
