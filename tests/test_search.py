"""The arm-angle search (racjax.redundancy.search) on analytic periodic objectives, against
SciPy's bounded Brent search and closed forms (no robot: cheap to compile)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

from racjax.batch import general
from racjax.redundancy import search

# two-peak periodic objectives, one row per problem: F_b(x) = cos(x - a_b) + c_b cos(2 x - d_b)
A = np.array([0.3, -2.0, 1.1])
C = np.array([0.6, 0.9, 0.8])
D = np.array([1.0, 0.2, -2.5])
K = 24


def F(x):
    """Elementwise objective of x (3, S): row b is F_b."""
    a, c, d = (jnp.asarray(v)[:, None] for v in (A, C, D))
    return jnp.cos(x - a) + c * jnp.cos(2.0 * x - d)


def F_np(b, x):
    return np.cos(x - A[b]) + C[b] * np.cos(2.0 * x - D[b])


def slope_np(b, x):
    return -np.sin(x - A[b]) - 2.0 * C[b] * np.sin(2.0 * x - D[b])


def brent(b, centre, h):
    """The root of the closed-form F_b' in the bracket [centre - h, centre + h] (Brent)."""
    return brentq(lambda x: slope_np(b, x), centre - h, centre + h, xtol=1e-15, rtol=1e-15)


def _bracket(sign):
    h = 2 * np.pi / K
    grid = -np.pi + h * np.arange(K)
    f = sign * np.asarray(F(jnp.asarray(np.broadcast_to(grid, (3, K)))))
    vals, idx = search.largest(jnp.where(search.local_maxima(f), f, -jnp.inf), 2)
    fm, f0, fp = search.neighbours(f, idx)
    return h, grid, idx, vals, fm, f0, fp


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_refined_extrema_match_brent(sign):
    """Both local maxima (sign +1) or minima (-1) of each row, to 1e-12 rad of SciPy's Brent
    root of the closed-form slope, in a few Halley steps."""
    h, grid, idx, vals, fm, f0, fp = _bracket(sign)
    assert np.all(np.isfinite(np.asarray(vals)))  # every row has two peaks on this grid
    centre = jnp.asarray(grid)[idx]
    G = lambda x: sign * F(x)
    r = jax.jit(
        lambda fm, f0, fp, c: search.refine_samples(G, fm, f0, fp, c, h, xtol=1e-7, num_iter=60)
    )(fm, f0, fp, centre)
    assert np.all(np.asarray(r.converged)) and np.asarray(r.iterations).max() <= 6
    for b in range(3):
        for s in range(2):
            ref = brent(b, float(centre[b, s]), h)
            assert abs(float(r.x[b, s]) - ref) < 1e-12, (b, s, float(r.x[b, s]), ref)
            assert float(r.f[b, s]) >= sign * F_np(b, ref) - 1e-15


def test_vmap_over_problems_equals_the_batch():
    """One problem at a time under jax.vmap gives the batched result (pure elementwise jnp)."""
    h, grid, idx, _, fm, f0, fp = _bracket(1.0)
    centre = jnp.asarray(grid)[idx]
    batched = search.refine_samples(F, fm, f0, fp, centre, h, xtol=1e-7, num_iter=60)

    def one(b, fm, f0, fp, c):
        Fb = lambda x: jnp.cos(x - A[b]) + C[b] * jnp.cos(2.0 * x - D[b])
        return search.refine_samples(Fb, fm, f0, fp, c, h, xtol=1e-7, num_iter=60)

    per = [jax.vmap(lambda *a, b=b: one(b, *a))(fm[b], f0[b], fp[b], centre[b]) for b in range(3)]
    np.testing.assert_allclose(np.stack([p.x for p in per]), batched.x, rtol=0, atol=1e-12)


def test_derivatives_are_the_closed_form():
    x = jnp.asarray(np.linspace(-3.0, 3.0, 7))
    f, g, h, t = search.derivatives(jnp.sin, x, 3)
    np.testing.assert_array_equal(np.asarray(f), np.sin(x))
    np.testing.assert_allclose(np.asarray(g), np.cos(x), atol=1e-15)
    np.testing.assert_allclose(np.asarray(h), -np.sin(x), atol=1e-15)
    np.testing.assert_allclose(np.asarray(t), -np.cos(x), atol=1e-15)


def test_parabola_vertex_and_bracket_helpers():
    # exact for a parabola; 0 where it is not concave or the samples are not finite
    h, x0 = 0.1, 0.037
    p = lambda x: -3.0 * (x - x0) ** 2 + 1.0
    off = search.parabola_vertex(p(-h), p(0.0), p(h), h)
    assert abs(float(off) - x0) < 1e-15
    assert float(search.parabola_vertex(0.0, -1.0, 0.0, h)) == 0.0
    assert float(search.parabola_vertex(-np.inf, 0.0, -1.0, h)) == 0.0
    # largest: descending values and their indices, -inf padding
    v = jnp.asarray([[0.5, 2.0, -1.0, 3.0], [1.0, -jnp.inf, -jnp.inf, -jnp.inf]])
    vals, idx = search.largest(v, 2)
    np.testing.assert_array_equal(np.asarray(idx[0]), [3, 1])
    np.testing.assert_array_equal(np.asarray(vals), [[3.0, 2.0], [1.0, -np.inf]])
    # neighbours wrap around the period
    fm, f0, fp = search.neighbours(jnp.arange(4.0)[None], jnp.asarray([[0, 3]]))
    np.testing.assert_array_equal(np.asarray(f0), [[0.0, 3.0]])
    np.testing.assert_array_equal(np.asarray(fm), [[3.0, 2.0]])
    np.testing.assert_array_equal(np.asarray(fp), [[1.0, 0.0]])


def test_invalid_region_falls_back_to_bisection_inside_the_bracket():
    """F is NaN right of 0.05 (an unreachable arc): the steps that land there are refused, the
    search stays in its bracket and ends at the best valid point it can certify."""
    G = lambda x: jnp.where(x < 0.05, -((x - 0.2) ** 2), jnp.nan)
    h = 0.1
    samples = [G(jnp.asarray(v)) for v in (-h, 0.0, h)]
    r = search.refine_samples(
        G, *(s[None] for s in samples), jnp.zeros(1), h, xtol=1e-7, num_iter=60
    )
    assert -h <= float(r.x[0]) < 0.05 and np.isfinite(float(r.f[0]))
    assert float(r.f[0]) >= float(samples[1])  # never worse than the grid point
    # a sample that is not a finite peak is not searched
    r = search.refine_samples(
        G,
        jnp.zeros(1),
        jnp.full(1, -jnp.inf),
        jnp.zeros(1),
        jnp.ones(1),
        h,
        xtol=1e-7,
        num_iter=60,
    )
    assert float(r.x[0]) == 1.0 and int(r.iterations[0]) == 0


@pytest.mark.parametrize("side", [-1.0, 1.0])
@pytest.mark.parametrize("stencil", [False, True])
def test_a_maximum_at_the_end_of_an_arc_is_refined_to_that_end(side, stencil):
    """F is defined on one side of 0.2 * side only and still rises towards that end (its
    smooth maximum, at 0, lies beyond it): the search ends within EDGE_TOL of the end, on the
    defined side, with F there. Both sides (the arc to the right of the end and to its left),
    with jvp derivatives (finite up to the end) and with a 7-point stencil (NaN within 3 steps
    of the end, where the search has only values to compare). All four failed on the earlier
    search, which took a NaN derivative for "not rising" and kept no best point."""
    end = 0.2 * side
    G = lambda x: jnp.where(side * (x - end) >= 0, -(x**2), jnp.nan)
    F = G
    if stencil:  # the general route's 7-point stencils (racjax.batch.general)
        offsets = jnp.arange(-3.0, 4.0) * general.FD_STEP
        F = search.StencilObjective(
            G, lambda x: jax.vmap(lambda o: G(x + o))(offsets), general.stencil_derivative
        )
    h, centre = 0.1, 0.25 * side
    samples = [G(jnp.asarray(centre + d)) for d in (-h, 0.0, h)]
    r = search.refine_samples(
        F, *(v[None] for v in samples), jnp.full(1, centre), h, xtol=1e-10, num_iter=60
    )
    x = float(r.x[0])
    assert 0.0 <= side * (x - end) <= 2 * search.EDGE_TOL
    assert float(r.f[0]) == pytest.approx(-(end**2), abs=1e-9)
    assert bool(r.converged[0])


def test_a_missing_second_peak_stays_missing():
    """A row with one peak (cos x): ``largest`` still returns an index for the second candidate
    (a sample that is no peak, value -inf). Passed on with f0 = -inf it is not searched and
    comes back as -inf at its grid point, whatever F is nearby (the sweep route of
    racjax.optimal_measure once reported such a sample as a second peak)."""
    h = 2 * np.pi / K
    grid = -np.pi + h * np.arange(K)
    f = np.cos(grid)[None, :]
    vals, idx = search.largest(jnp.where(search.local_maxima(f), f, -jnp.inf), 2)
    assert np.isfinite(vals[0, 0]) and np.isneginf(vals[0, 1])
    fm, f0, fp = search.neighbours(f, idx)
    f0 = jnp.where(jnp.isfinite(vals), f0, -jnp.inf)
    centre = jnp.asarray(grid)[idx]
    r = search.refine_samples(jnp.cos, fm, f0, fp, centre, h, xtol=1e-7, num_iter=60)
    assert abs(float(r.x[0, 0])) < 1e-12 and float(r.f[0, 0]) == 1.0
    assert np.isneginf(float(r.f[0, 1])) and float(r.x[0, 1]) == float(centre[0, 1])
    assert not bool(r.converged[0, 1])


def test_a_stencil_objective_supplies_its_derivatives_from_one_evaluation():
    """search.derivatives takes F', F'', F''' from a StencilObjective's rule (not from jax.jvp),
    evaluating its stencil points once; the refinement on it reaches Brent's maxima."""
    calls = []
    step = 1e-3
    offsets = step * np.arange(-3, 4)
    weights = (
        np.array([-1.0, 9.0, -45.0, 0.0, 45.0, -9.0, 1.0]) / 60.0,
        np.array([2.0, -27.0, 270.0, -490.0, 270.0, -27.0, 2.0]) / 180.0,
        np.array([1.0, -8.0, 13.0, 0.0, -13.0, 8.0, -1.0]) / 8.0,
    )

    def points(x):
        calls.append(x.shape)
        return jnp.stack([F(x + o) for o in offsets])

    def rule(v, order):
        return (
            v[3]
            if order == 0
            else jnp.tensordot(jnp.asarray(weights[order - 1]), v, 1) / (step**order)
        )

    G = search.StencilObjective(F, points, rule)
    x = jnp.asarray(np.broadcast_to(np.linspace(-3.0, 3.0, 5), (3, 5)))
    f, g, h, t = search.derivatives(G, x, 3)
    assert len(calls) == 1  # one evaluation of the 7 points for every order
    xs = np.asarray(x)
    a, c, d = A[:, None], C[:, None], D[:, None]
    np.testing.assert_array_equal(np.asarray(f), np.asarray(F(x)))
    np.testing.assert_allclose(np.asarray(g), slope_np(np.arange(3)[:, None], xs), atol=1e-11)
    curvature = -np.cos(xs - a) - 4.0 * c * np.cos(2.0 * xs - d)
    np.testing.assert_allclose(np.asarray(h), curvature, atol=1e-8)
    third = np.sin(xs - a) + 8.0 * c * np.sin(2.0 * xs - d)
    np.testing.assert_allclose(np.asarray(t), third, atol=1e-4)
    h_, grid, idx, _, fm, f0, fp = _bracket(1.0)
    r = search.refine_samples(G, fm, f0, fp, jnp.asarray(grid)[idx], h_, xtol=1e-9, num_iter=40)
    for b in range(3):
        for j in range(2):
            centre = grid[int(idx[b, j])]
            np.testing.assert_allclose(float(r.x[b, j]), brent(b, centre, h_), atol=1e-9)
