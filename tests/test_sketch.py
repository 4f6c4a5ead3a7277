"""Properties of the proprioceptive sketch (paper Section 3.2, Appendix A.1-A.3).

Every test here can fail: each compares `lerobot_pam.sketch` against the paper's definition,
an independent re-implementation (own Cox-de Boor basis, own KKT solve), or an invariance the
paper proves (retiming, pauses, scale).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from lerobot_pam.sketch import (
    MACHINE_EPS,
    BatchedSketchFitter,
    SketchNormalizer,
    basis_matrix,
    decode_sketch,
    default_eps,
    fit_operator,
    fit_sketch,
    knot_vector,
    phase_grid,
    resample_path,
)

FAST = settings(max_examples=40, deadline=None)
N = 64

# ----------------------------------------------------------------------------- strategies

control_points = st.integers(min_value=4, max_value=24)
parameterizations = st.sampled_from(["arc_length", "time"])
unit_floats = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False, allow_infinity=False)


@st.composite
def polylines(draw, min_vertices=2, max_vertices=12, max_dim=4):
    """Vertices (K, d) of a polyline whose segments are all >= 0.1 long (no numerically repeated samples)."""
    dim = draw(st.integers(1, max_dim))
    count = draw(st.integers(min_vertices, max_vertices))
    raw = draw(hnp.arrays(np.float64, (count - 1, dim), elements=unit_floats))
    steps = raw + 0.1 * np.where(raw >= 0, 1.0, -1.0)  # every component |.| >= 0.1
    start = draw(hnp.arrays(np.float64, (1, dim), elements=unit_floats))
    return np.concatenate([start, start + np.cumsum(steps, axis=0)], axis=0)


@st.composite
def random_paths(draw, max_len=30, max_dim=3):
    """Arbitrary (T >= 1, d) paths, with pauses (repeated samples) mixed in."""
    dim = draw(st.integers(1, max_dim))
    length = draw(st.integers(1, max_len))
    path = draw(hnp.arrays(np.float64, (length, dim), elements=unit_floats))
    repeats = draw(hnp.arrays(np.int64, (length,), elements=st.integers(1, 3)))
    return np.repeat(path, repeats, axis=0)


def scale_of(path: np.ndarray) -> float:
    """Tolerance scale: the largest per-coordinate range of the path (>= 1e-300)."""
    return max(float(np.max(np.ptp(path, axis=0))), 1e-300)


def retime(vertices: np.ndarray, inserts: list[int], pauses: list[int]) -> np.ndarray:
    """The same polyline sampled at more time points: `inserts[i]` extra points on segment i, each
    sample (vertex or inserted) repeated `pauses[...]` times (stationary pauses)."""
    samples = [vertices[0]]
    for i in range(len(vertices) - 1):
        for j in range(1, inserts[i] + 1):
            fraction = j / (inserts[i] + 1)
            samples.append(vertices[i] + fraction * (vertices[i + 1] - vertices[i]))
        samples.append(vertices[i + 1])
    samples = np.stack(samples)  # (K', d)
    repeats = np.asarray([pauses[k % len(pauses)] for k in range(len(samples))])
    return np.repeat(samples, repeats, axis=0)


# ----------------------------------------------------------------------------- independent reference


def cox_de_boor(knots: np.ndarray, degree: int, x: float) -> np.ndarray:
    """All B_{m,degree}(x) by the Cox-de Boor recursion; the last non-empty span is closed at x = knots[-1]."""
    num_basis = len(knots) - degree - 1
    last_span = max(i for i in range(len(knots) - 1) if knots[i] < knots[i + 1])
    values = np.array(
        [
            1.0 if (knots[i] <= x < knots[i + 1]) or (i == last_span and x == knots[-1]) else 0.0
            for i in range(len(knots) - 1)
        ]
    )
    for p in range(1, degree + 1):
        nxt = np.zeros(len(knots) - p - 1)
        for i in range(len(nxt)):
            left = knots[i + p] - knots[i]
            right = knots[i + p + 1] - knots[i + 1]
            a = (x - knots[i]) / left * values[i] if left > 0 else 0.0
            b = (knots[i + p + 1] - x) / right * values[i + 1] if right > 0 else 0.0
            nxt[i] = a + b
        values = nxt
    assert len(values) == num_basis
    return values


def reference_basis(num_control_points: int, phases: np.ndarray) -> np.ndarray:
    """(P, M) basis from the paper's knots, built without scipy."""
    interior = [j / (num_control_points - 3) for j in range(1, num_control_points - 3)]
    knots = np.array([0.0] * 4 + interior + [1.0] * 4)
    return np.stack([cox_de_boor(knots, 3, float(x)) for x in phases])


def reference_resample(path: np.ndarray, num_phase_samples: int) -> np.ndarray:
    """Arc-length resampling for paths without numerically repeated samples, by explicit loops."""
    relative = path - path[0]
    arc = [0.0]
    for u in range(1, len(path)):
        arc.append(arc[-1] + float(np.sqrt(np.sum((path[u] - path[u - 1]) ** 2))))
    phase = np.asarray(arc) / arc[-1]
    out = np.zeros((num_phase_samples, path.shape[1]))
    for n in range(num_phase_samples):
        target = n / (num_phase_samples - 1)
        k = min(int(np.searchsorted(phase, target, side="right")), len(phase) - 1)
        k = max(k, 1)
        w = (target - phase[k - 1]) / (phase[k] - phase[k - 1])
        out[n] = relative[k - 1] + min(max(w, 0.0), 1.0) * (relative[k] - relative[k - 1])
    out[0], out[-1] = 0.0, relative[-1]
    return out


def kkt_sketch(targets: np.ndarray, num_control_points: int) -> np.ndarray:
    """Equality-constrained least squares (Eq. 7) through its KKT system -> (M, d)."""
    basis = reference_basis(num_control_points, np.arange(len(targets)) / (len(targets) - 1))  # (N, M)
    constraint = np.zeros((2, num_control_points))
    constraint[0, 0] = constraint[1, -1] = 1.0
    kkt = np.block([[2 * basis.T @ basis, constraint.T], [constraint, np.zeros((2, 2))]])
    coeffs = []
    for j in range(targets.shape[1]):
        rhs = np.concatenate([2 * basis.T @ targets[:, j], [0.0, targets[-1, j]]])
        coeffs.append(np.linalg.solve(kkt, rhs)[:num_control_points])
    return np.stack(coeffs, axis=1)


# ----------------------------------------------------------------------------- knots and basis


@pytest.mark.parametrize("m", [4, 5, 6, 12, 16, 24])
def test_knot_vector_matches_appendix_a2(m):
    expected = np.array([0.0] * 4 + [j / (m - 3) for j in range(1, m - 3)] + [1.0] * 4)
    knots = knot_vector(m)
    assert knots.shape == (m + 4,)
    np.testing.assert_array_equal(knots, expected)


@pytest.mark.parametrize("m", [3, 2, 1, 0, -5, 4.5])
def test_too_few_control_points_raise(m):
    with pytest.raises(ValueError, match="M >= 4"):
        knot_vector(m)
    with pytest.raises(ValueError, match="M >= 4"):
        fit_sketch(np.zeros((3, 2)), m)
    with pytest.raises(ValueError, match="M >= 4"):
        BatchedSketchFitter(m)


@FAST
@given(m=control_points, phases=hnp.arrays(np.float64, st.integers(1, 50), elements=st.floats(0.0, 1.0)))
def test_basis_is_a_nonnegative_local_partition_of_unity(m, phases):
    basis = basis_matrix(m, phases)  # (P, M)
    assert basis.shape == (len(phases), m)
    np.testing.assert_allclose(basis.sum(axis=1), 1.0, rtol=0, atol=1e-13)
    assert np.all(basis >= -1e-15)
    assert np.all((np.abs(basis) > 0).sum(axis=1) <= 4)  # cubic: at most 4 active functions


def test_basis_end_rows_are_exact_unit_vectors():
    """Clamped knots: B_0(0) = 1 and B_{M-1}(1) = 1 bit-exactly (scipy alone gives 1 - 1ulp at M = 24)."""
    for m in range(4, 41):
        ends = basis_matrix(m, np.array([0.0, 1.0]))
        np.testing.assert_array_equal(ends, np.eye(m)[[0, m - 1]])
        np.testing.assert_array_equal(fit_operator(m, N).basis[[0, -1]], np.eye(m)[[0, m - 1]])


@pytest.mark.parametrize("m", [4, 7, 12, 24])
def test_basis_matches_own_cox_de_boor(m):
    phases = np.concatenate([np.linspace(0, 1, 101), np.random.default_rng(m).uniform(0, 1, 50)])
    np.testing.assert_allclose(basis_matrix(m, phases), reference_basis(m, phases), rtol=0, atol=1e-13)


def test_phase_grid_includes_both_ends():
    grid = phase_grid(64)
    assert grid.shape == (64,) and grid[0] == 0.0 and grid[-1] == 1.0
    np.testing.assert_allclose(np.diff(grid), 1 / 63, atol=1e-15)
    with pytest.raises(ValueError):
        phase_grid(1)


def test_unknown_parameterization_raises():
    with pytest.raises(ValueError, match="parameterization"):
        fit_sketch(np.zeros((3, 2)), 6, parameterization="speed")
    with pytest.raises(ValueError, match="parameterization"):
        BatchedSketchFitter(6, parameterization="speed")


# ----------------------------------------------------------------------------- invariance


@FAST
@given(
    vertices=polylines(),
    inserts=st.lists(st.integers(0, 4), min_size=11, max_size=11),
    pauses=st.lists(st.integers(1, 4), min_size=1, max_size=7),
    m=control_points,
)
def test_sketch_invariant_to_retiming_and_pauses(vertices, inserts, pauses, m):
    retimed = retime(vertices, inserts, pauses)
    tolerance = 1e-9 * scale_of(vertices)
    np.testing.assert_allclose(resample_path(retimed), resample_path(vertices), rtol=0, atol=tolerance)
    np.testing.assert_allclose(fit_sketch(retimed, m), fit_sketch(vertices, m), rtol=0, atol=tolerance)


@FAST
@given(path=random_paths(max_len=20), copies=st.integers(1, 5), m=control_points)
def test_exact_duplicates_do_not_change_the_sketch(path, copies, m):
    doubled = np.repeat(path, copies + 1, axis=0)  # every sample held for copies+1 frames
    eps = default_eps(path)
    np.testing.assert_allclose(
        fit_sketch(doubled, m, eps=eps), fit_sketch(path, m, eps=eps), rtol=0, atol=1e-9 * scale_of(path)
    )


def test_resampling_a_polyline_at_more_time_points_keeps_the_sketch():
    """A polyline through a smooth curve, re-sampled at extra time points and paused at some vertices."""
    t = np.linspace(0, 1, 40)
    vertices = np.stack([np.cos(3 * t), np.sin(2 * t), t**2], 1)
    slow = retime(vertices, [3] * 39, [1, 1, 2, 5, 1])
    np.testing.assert_allclose(fit_sketch(slow, 12), fit_sketch(vertices, 12), rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- endpoints


@FAST
@given(path=random_paths(), m=control_points, parameterization=parameterizations)
def test_endpoints_hold_exactly(path, m, parameterization):
    coeffs = fit_sketch(path, m, parameterization=parameterization)
    assert coeffs.shape == (m, path.shape[1])
    np.testing.assert_array_equal(coeffs[0], 0.0)
    decoded = decode_sketch(coeffs, np.array([0.0, 1.0]))
    np.testing.assert_array_equal(decoded[0], 0.0)
    if resample_path(path, parameterization=parameterization) is None:  # degenerate: zero sketch
        np.testing.assert_array_equal(coeffs, 0.0)
        return
    np.testing.assert_array_equal(coeffs[-1], path[-1] - path[0])
    np.testing.assert_array_equal(decoded[1], path[-1] - path[0])


@FAST
@given(path=random_paths(), m=control_points)
def test_batched_endpoints_hold_exactly(path, m):
    coeffs = BatchedSketchFitter(m)(
        torch.from_numpy(path)[None], torch.tensor([len(path)]), eps=default_eps(path)
    )[0]
    np.testing.assert_array_equal(coeffs[0].numpy(), 0.0)
    if resample_path(path) is not None:
        np.testing.assert_array_equal(coeffs[-1].numpy(), path[-1] - path[0])


def test_decode_int_phase_count_and_batch_shapes():
    coeffs = np.random.default_rng(0).normal(size=(5, 12, 3))
    assert decode_sketch(coeffs, 64).shape == (5, 64, 3)
    decoded_t = decode_sketch(torch.from_numpy(coeffs), 17)
    assert torch.is_tensor(decoded_t) and decoded_t.shape == (5, 17, 3)
    np.testing.assert_allclose(decoded_t.numpy(), decode_sketch(coeffs, 17), atol=1e-13)


# ----------------------------------------------------------------------------- degenerate and extreme inputs


def assert_finite_zero(coeffs, m, dim):
    assert coeffs.shape == (m, dim)
    assert np.all(np.isfinite(coeffs))
    np.testing.assert_array_equal(coeffs, 0.0)


@pytest.mark.parametrize("parameterization", ["arc_length", "time"])
def test_degenerate_paths_give_zero_sketch(parameterization):
    kwargs = dict(parameterization=parameterization)
    assert_finite_zero(fit_sketch(np.full((30, 3), 7.25), 12, **kwargs), 12, 3)  # constant path
    assert_finite_zero(fit_sketch(np.ones((1, 2)), 12, **kwargs), 12, 2)  # single sample
    dataset = np.array([[0.0, 0.0], [10.0, 5.0]])  # R = 10 -> eps = 1e-7
    tiny = np.cumsum(np.full((20, 2), 1e-9), axis=0)  # L = 20 * 1.41e-9 < eps
    assert_finite_zero(fit_sketch(tiny, 12, eps=default_eps(dataset), **kwargs), 12, 2)
    assert resample_path(tiny, eps=default_eps(dataset), **kwargs) is None
    fitter = BatchedSketchFitter(12, parameterization=parameterization)
    batch = torch.zeros(3, 20, 2, dtype=torch.float64)
    batch[2] = torch.from_numpy(tiny)
    coeffs = fitter(batch, torch.tensor([1, 20, 20]), eps=default_eps(dataset))
    assert torch.isfinite(coeffs).all() and (coeffs == 0).all()


@pytest.mark.parametrize("parameterization", ["arc_length", "time"])
@pytest.mark.parametrize(
    "length, zero", [(0.3, True), (0.7, True), (np.nextafter(1.0, 0.0), True), (1.0, False), (1.2, False)]
)
def test_zero_sketch_exactly_when_total_length_below_eps(parameterization, length, zero):
    """L < eps -> zero sketch; L >= eps keeps the endpoint even if every sample is dropped."""
    path = np.array([[0.0, 0.0], [0.6 * length, 0.0], [0.6 * length, 0.4 * length]])  # L = length, eps = 1
    coeffs = fit_sketch(path, 6, eps=1.0, parameterization=parameterization)
    batched = BatchedSketchFitter(6, parameterization=parameterization)(
        torch.from_numpy(path)[None], torch.tensor([3]), eps=1.0
    )[0].numpy()
    np.testing.assert_allclose(batched, coeffs, atol=1e-15)
    if zero:
        np.testing.assert_array_equal(coeffs, 0.0)
    else:
        np.testing.assert_array_equal(coeffs[-1], path[-1])


def test_repeated_samples_stay_finite():
    path = np.repeat(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]), [5, 9, 3], axis=0)
    for m in (4, 12, 24):
        coeffs = fit_sketch(path, m)
        assert np.all(np.isfinite(coeffs))
        np.testing.assert_array_equal(coeffs[-1], [1.0, 1.0])


@FAST
@given(vertices=polylines(max_dim=3), scale=st.sampled_from([1e-12, 1e-6, 1e6, 1e12]), m=control_points)
def test_sketch_scales_with_the_path(vertices, scale, m):
    """eps is relative to the range, so huge and tiny paths give the scaled sketch, all finite."""
    coeffs = fit_sketch(vertices * scale, m)
    assert np.all(np.isfinite(coeffs))
    np.testing.assert_allclose(
        coeffs, scale * fit_sketch(vertices, m), rtol=0, atol=1e-9 * scale * scale_of(vertices)
    )
    batched = BatchedSketchFitter(m)(
        torch.from_numpy(vertices * scale)[None],
        torch.tensor([len(vertices)]),
        eps=default_eps(vertices * scale),
    )[0].numpy()
    np.testing.assert_allclose(batched, coeffs, rtol=0, atol=1e-10 * scale * scale_of(vertices))


def test_default_eps_follows_appendix_a1():
    array = np.array([[0.0, 5.0], [3.0, -1.0]])  # ranges 3 and 6 -> R = 6
    assert default_eps(array) == pytest.approx(6e-8, rel=1e-15)
    assert default_eps(np.zeros((4, 2))) == MACHINE_EPS
    assert default_eps(np.array([[0.0], [1e-12]])) == MACHINE_EPS  # 1e-20 < machine eps
    assert default_eps(torch.tensor([[0.0], [2.0]])) == pytest.approx(2e-8)
    with pytest.raises(ValueError, match="NaN"):
        default_eps(np.array([[0.0], [np.nan]]))
    with pytest.raises(ValueError, match="NaN"):
        fit_sketch(np.array([[0.0], [np.inf]]), 6)


# ----------------------------------------------------------------------------- independent solve


@FAST
@given(vertices=polylines(max_vertices=25), m=st.integers(4, 20))
def test_matches_independent_kkt_least_squares(vertices, m):
    targets = reference_resample(vertices, N)
    np.testing.assert_allclose(resample_path(vertices), targets, rtol=0, atol=1e-12 * scale_of(vertices))
    expected = kkt_sketch(targets, m)
    np.testing.assert_allclose(fit_sketch(vertices, m), expected, rtol=0, atol=1e-10 * scale_of(vertices))


@pytest.mark.parametrize("m", [4, 12, 24])
def test_fit_operator_solves_the_eliminated_problem(m):
    """interior = lstsq(B_interior, y - B_end z_end), with y random (not necessarily a path)."""
    rng = np.random.default_rng(m)
    targets = rng.normal(size=(N, 3))
    targets[0] = 0.0
    operator = fit_operator(m, N)
    basis = reference_basis(m, np.arange(N) / (N - 1))
    expected = np.linalg.lstsq(basis[:, 1:-1], targets - np.outer(basis[:, -1], targets[-1]), rcond=None)[0]
    interior = operator.interior_pinv @ targets - np.outer(operator.endpoint_gain, targets[-1])
    np.testing.assert_allclose(interior, expected, rtol=0, atol=1e-10)
    np.testing.assert_allclose(interior, kkt_sketch(targets, m)[1:-1], rtol=0, atol=1e-10)


# ----------------------------------------------------------------------------- NumPy vs batched torch


@st.composite
def path_batches(draw, max_paths=6, max_len=25):
    """A list of 1..max_paths paths of one dimension d, lengths 1..max_len, some with pauses."""
    dim = draw(st.integers(1, 3))
    paths = []
    for _ in range(draw(st.integers(1, max_paths))):
        length = draw(st.integers(1, max_len))
        path = draw(hnp.arrays(np.float64, (length, dim), elements=unit_floats))
        repeats = draw(hnp.arrays(np.int64, (length,), elements=st.integers(1, 3)))
        paths.append(np.repeat(path, repeats, axis=0))
    return paths


@FAST
@given(paths=path_batches(), m=control_points, parameterization=parameterizations)
def test_batched_fitter_matches_numpy_on_padded_batches(paths, m, parameterization):
    dim = paths[0].shape[1]
    lengths = np.array([len(p) for p in paths])
    eps = default_eps(np.concatenate(paths))
    padded = np.full((len(paths), lengths.max(), dim), 1e6)  # garbage past each length must be ignored
    for i, p in enumerate(paths):
        padded[i, : len(p)] = p
    fitter = BatchedSketchFitter(m, parameterization=parameterization)
    batched = fitter(torch.from_numpy(padded), torch.from_numpy(lengths), eps=eps).numpy()
    assert batched.shape == (len(paths), m, dim) and batched.dtype == np.float64
    for i, p in enumerate(paths):
        expected = fit_sketch(p, m, eps=eps, parameterization=parameterization)
        np.testing.assert_allclose(batched[i], expected, rtol=0, atol=1e-10 * max(scale_of(p), 1.0))
    resampled, degenerate = fitter.resample(torch.from_numpy(padded), torch.from_numpy(lengths), eps=eps)
    for i, p in enumerate(paths):
        reference = resample_path(p, eps=eps, parameterization=parameterization)
        assert bool(degenerate[i]) == (reference is None)
        if reference is not None:
            np.testing.assert_allclose(
                resampled[i].numpy(), reference, rtol=0, atol=1e-12 * max(scale_of(p), 1.0)
            )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fit_sketch_torch_input_returns_torch(dtype):
    path = np.cumsum(np.random.default_rng(1).normal(size=(40, 3)), axis=0)
    result = fit_sketch(torch.tensor(path, dtype=dtype), 12)
    assert torch.is_tensor(result) and result.dtype == dtype and result.shape == (12, 3)
    expected = fit_sketch(np.asarray(torch.tensor(path, dtype=dtype), dtype=np.float64), 12)
    np.testing.assert_allclose(
        result.double().numpy(), expected, rtol=1e-6 if dtype == torch.float32 else 1e-12, atol=1e-6
    )


def test_batched_fitter_handles_all_single_sample_batch():
    coeffs = BatchedSketchFitter(6)(
        torch.ones(3, 1, 2, dtype=torch.float64), torch.ones(3, dtype=torch.long), eps=1e-8
    )
    assert coeffs.shape == (3, 6, 2) and (coeffs == 0).all()


# ----------------------------------------------------------------------------- retention rule


RETENTION_PATH = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.5], [2.0, 0.5]])  # increments 1, 0.5, 1; L = 2.5


@pytest.mark.parametrize("eps, kept", [(0.5, [0, 1, 3]), (np.nextafter(0.5, 0.0), [0, 1, 2, 3])])
def test_retention_drops_increments_at_most_eps(eps, kept):
    """Increment == eps is dropped, increment just above eps is kept; phases use the full arc length."""
    phase_all = np.array([0.0, 1.0, 1.5, 2.5]) / 2.5
    grid = phase_grid(N)
    expected = np.stack([np.interp(grid, phase_all[kept], RETENTION_PATH[kept, j]) for j in range(2)], 1)
    expected[-1] = RETENTION_PATH[-1]
    np.testing.assert_allclose(resample_path(RETENTION_PATH, eps=eps), expected, rtol=0, atol=1e-15)
    batched, _ = BatchedSketchFitter(12).resample(
        torch.from_numpy(RETENTION_PATH)[None], torch.tensor([4]), eps=eps
    )
    np.testing.assert_allclose(batched[0].numpy(), expected, rtol=0, atol=1e-15)


def test_retention_changes_the_sketch():
    dropped = fit_sketch(RETENTION_PATH, 12, eps=0.5)
    kept = fit_sketch(RETENTION_PATH, 12, eps=0.49)
    assert np.abs(dropped - kept).max() > 1e-2


def test_retention_compares_with_the_preceding_original_sample():
    """A slow drift of sub-eps steps is dropped entirely even though it adds up to more than eps."""
    drift = np.array([[0.0], [0.4], [0.8], [1.2]])  # each increment 0.4 <= eps = 0.5, L = 1.2 > eps
    resampled = resample_path(drift, eps=0.5)
    np.testing.assert_array_equal(resampled[:-1], 0.0)  # only q_t retained, then the endpoint
    assert resampled[-1, 0] == pytest.approx(1.2)
    batched, degenerate = BatchedSketchFitter(6).resample(
        torch.from_numpy(drift)[None], torch.tensor([4]), eps=0.5
    )
    assert not degenerate[0]
    np.testing.assert_allclose(batched[0].numpy(), resampled, atol=1e-15)


# ----------------------------------------------------------------------------- time-indexed ablation


def test_time_variant_differs_for_non_uniform_speed():
    u = np.linspace(0, 1, 50)
    curve = np.stack([np.cos(np.pi * u**3), np.sin(np.pi * u**3)], 1)  # fast at the end
    arc = fit_sketch(curve, 12, parameterization="arc_length")
    timed = fit_sketch(curve, 12, parameterization="time")
    assert np.abs(arc - timed).max() > 0.05
    np.testing.assert_array_equal(arc[-1], timed[-1])  # same endpoint constraint
    paused = np.repeat(curve, [1] * 25 + [10] + [1] * 24, axis=0)
    assert np.abs(fit_sketch(paused, 12, parameterization="time") - timed).max() > 0.05  # timing-dependent
    np.testing.assert_allclose(fit_sketch(paused, 12), arc, atol=1e-12)  # arc length is not


@pytest.mark.parametrize("length", [2, 3, 17, 80])
def test_time_variant_equals_arc_length_at_constant_speed(length):
    direction = np.array([0.3, -1.2, 2.0])
    line = np.arange(length)[:, None] * direction + np.array([5.0, 1.0, -2.0])
    np.testing.assert_allclose(
        fit_sketch(line, 12, parameterization="time"), fit_sketch(line, 12), rtol=0, atol=1e-12
    )


# ----------------------------------------------------------------------------- normalizer


@FAST
@given(
    targets=hnp.arrays(
        np.float32,
        st.tuples(st.integers(2, 30), st.integers(3, 11), st.integers(1, 3)),
        elements=st.floats(-1000, 1000, width=32),
    ),
    constant_entry=st.booleans(),
)
def test_normalizer_round_trip_and_range(targets, constant_entry):
    targets = torch.from_numpy(targets.copy())
    if constant_entry:
        targets[:, 0, 0] = 3.5
    normalizer = SketchNormalizer.from_targets(targets)
    normalized = normalizer.normalize(targets)
    assert normalized.dtype == targets.dtype
    value_range = (targets.amax(0) - targets.amin(0)).double()
    constant = value_range <= max(1e-8 * float(value_range.max()), MACHINE_EPS)
    free = ~constant
    np.testing.assert_allclose(normalized.amin(0)[free].numpy(), -1.0, atol=1e-6)
    np.testing.assert_allclose(normalized.amax(0)[free].numpy(), 1.0, atol=1e-6)
    assert (normalized[:, free].abs() <= 1 + 1e-6).all()
    shifted = targets - targets.amin(0)
    np.testing.assert_allclose(normalized[:, constant].numpy(), shifted[:, constant].numpy(), atol=1e-6)
    if constant_entry:
        assert bool(constant[0, 0]) and (normalized[:, 0, 0] == 0).all()
    np.testing.assert_allclose(
        normalizer.unnormalize(normalized).numpy(), targets.numpy(), rtol=1e-5, atol=1e-3
    )


def test_normalizer_float64_round_trip_is_tight():
    targets = torch.randn(100, 11, 2, dtype=torch.float64) * torch.tensor([1.0, 1e3])
    normalizer = SketchNormalizer.from_targets(targets)
    values = torch.randn(7, 11, 2, dtype=torch.float64)
    np.testing.assert_allclose(
        normalizer.unnormalize(normalizer.normalize(values)).numpy(), values.numpy(), atol=1e-12
    )


def test_normalizer_constant_entries_keep_unit_scale():
    targets = torch.zeros(5, 3, 1)
    targets[:, 1, 0] = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])
    targets[:, 2, 0] = 10.0
    normalizer = SketchNormalizer.from_targets(targets)
    probe = torch.tensor([[[0.5], [3.0], [12.0]]])
    out = normalizer.normalize(probe)
    np.testing.assert_allclose(
        out.numpy().ravel(), [0.5, 0.0, 2.0], atol=1e-7
    )  # unit scale, minimum subtracted
    np.testing.assert_allclose(normalizer.unnormalize(out).numpy(), probe.numpy(), atol=1e-6)


def test_normalizer_rejects_bad_targets():
    with pytest.raises(ValueError):
        SketchNormalizer.from_targets(torch.zeros(0, 11, 2))
    with pytest.raises(ValueError):
        SketchNormalizer.from_targets(torch.zeros(11, 2))
