"""The one 1-D search of the arm angle: bracket a periodic objective on a grid, refine by
safeguarded Halley steps.

Every optimiser of the arm angle psi in racjax (:func:`racjax.best_arm_angle`, the sweep route
of :func:`racjax.optimal_measure`, the best / worst configuration of the paper reproduction)
is built from these pieces; only the batching around them differs.

Problem: for each of a batch of independent problems, a local maximum of a smooth objective
F(psi) on the circle psi in [0, 2 pi) (rad). A minimum of F is a maximum of -F: callers fold
a sign (+1 maximise, -1 minimise) into F and into the grid samples.

1. Bracket: F sampled on K equally spaced angles psi_k = psi_0 + h k (h = 2 pi / K). Each local
   maximum k of that periodic sequence (:func:`local_maxima`; the ``n`` highest:
   :func:`largest`) starts a search at the vertex of the parabola through its three samples
   (:func:`parabola_vertex`), inside the bracket [psi_k - h, psi_k + h] (:func:`start`).
2. Refinement (:func:`refine`): safeguarded Halley iteration for F'(psi) = 0, with F', F'' and
   F''' by nested forward-mode ``jax.jvp`` (:func:`derivatives`). A step is taken only where
   F'' < 0 (concave: a maximum) and it lands inside the current bracket, which shrinks with the
   sign of F'; otherwise the step is a bisection of the bracket. An entry is done after a step
   shorter than ``xtol`` (rad; with cubic convergence its error is then far smaller) or when
   its bracket is narrower than :func:`bracket_tol`. Where F has no derivative at the iterate
   (outside the arc where F is defined, or a stencil reaching past its end) the bracket
   shrinks by comparing F there with the best point seen so far (F = -inf beyond the arc), so
   a maximum at the end of an arc is refined to within :data:`EDGE_TOL` of that end; the
   result is the last iterate or, where F is not defined there, the best point
   (:func:`result`).
3. :func:`refine_samples` chains 1-2 for given grid samples and keeps the grid point when the
   refinement did not improve on it, so a result is never worse than the best sample.
   :func:`racjax.redundancy.resolver.refine_arm_angles` applies it to the RAC measure.

Everything is pure ``jax.numpy`` on arrays with the problems along the leading axes: it runs
under ``jax.jit`` and ``jax.vmap``. Angles are not wrapped here (x may leave [0, 2 pi) by up to
one grid step); callers wrap reported angles with :func:`racjax.ik.arm_angle.wrap_arm_angle`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike, DTypeLike

#: bracket width (rad) at which a bisection-only refinement counts as converged (float64; at
#: least 10 eps pi in lower precision, see :func:`bracket_tol`)
BRACKET_TOL = 1e-12

#: an elementwise objective: psi (rad, any shape) -> F(psi) of the same shape, each entry
#: depending on its own psi only (so that one forward-mode tangent of ones gives every
#: entry's derivative)
Objective1D = Callable[[jax.Array], jax.Array]


#: bracket width (rad) at which a comparison-only refinement (no derivative at the iterate: a
#: maximum at the end of the arc where F is defined) stops: closer to the arc's end the IK
#: behind F converges marginally (a turning point of the self-motion set), so that a point
#: 1e-12 from it may evaluate as valid in one batch and NaN in another
EDGE_TOL = 1e-9


def bracket_tol(dtype: DTypeLike) -> float:
    """:data:`BRACKET_TOL`, or the angle resolution near pi where that is coarser (float32)."""
    return max(BRACKET_TOL, 10.0 * float(jnp.finfo(dtype).eps) * np.pi)


class SearchState(NamedTuple):
    """State of the safeguarded refinement of a batch of candidate maxima, arrays of one shape.

    x: current angle, rad (not wrapped); lo, hi: bracket of the root of F' (rad); done: the
    entry has converged (or is not active); iterations: int32 steps taken; best_x, best_f:
    the point with the highest finite F seen so far (the bracket centre and its sample at the
    start) and that value: the result where F is not defined at the last iterate (outside
    the arc where F is defined).
    """

    x: jax.Array
    lo: jax.Array
    hi: jax.Array
    done: jax.Array
    iterations: jax.Array
    best_x: jax.Array
    best_f: jax.Array


def derivatives(F: Objective1D, x: jax.Array, order: int = 2) -> tuple[jax.Array, ...]:
    """(F(x), F'(x), ..., F^(order)(x)) for an elementwise F, by nested forward-mode ``jax.jvp``.

    x: angles, any shape, rad. For a scalar variable these are the numbers of ``jax.grad`` /
    ``jax.hessian`` (tests check that); each level costs one more forward-mode pass.

    An F with a ``derivatives(x, order)`` method (:class:`StencilObjective`) provides them
    itself: nested ``jax.jvp`` of a function whose derivatives are finite-difference stencils
    would evaluate the stencil points once per level.
    """
    provide = getattr(F, "derivatives", None)
    if provide is not None:
        return provide(x, order)
    ones = jnp.ones_like(x)

    def differentiate(f):
        return lambda y: jax.jvp(f, (y,), (ones,))[1]

    out = [F(x)]
    fun = F
    for _ in range(order):
        fun = differentiate(fun)
        out.append(fun(x))
    return tuple(out)


class StencilObjective(NamedTuple):
    """An elementwise objective F whose derivatives are finite-difference stencils of values
    computed at once: ``value(x)`` is F(x) (what calling it gives), ``values(x)`` F at the
    stencil points (P, *x.shape), ``rule(v, order)`` the ``order``-th derivative (0: the value)
    from them; :func:`derivatives` evaluates the points once for every order."""

    value: Objective1D
    values: Callable[[jax.Array], jax.Array]
    rule: Callable[[jax.Array, int], jax.Array]

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.value(x)

    def derivatives(self, x: jax.Array, order: int) -> tuple[jax.Array, ...]:
        v = self.values(x)
        return tuple(self.rule(v, k) for k in range(order + 1))


def refine(
    F: Objective1D, s: SearchState, xtol: float, num_iter: int, early_exit: bool = False
) -> SearchState:
    """Safeguarded Halley / Newton steps for a local max of F on [lo, hi] (module docstring).

    F: elementwise objective of angles shaped like ``s.x``. ``num_iter`` iterations: a fixed
    ``fori_loop`` (no per-iteration reduction over the batch) or, with ``early_exit``, a
    ``while_loop`` that stops once every entry is done (``num_iter`` may then be traced).
    Entries that are done stay put; ``iterations`` counts the steps of each entry.
    """

    def body(_, state):
        x, lo, hi, done, n, bx, bf = state
        f, g, h, t = derivatives(F, x, 3)
        f = jnp.where(jnp.isnan(f), -jnp.inf, f)
        # Without a derivative (x outside the arc where F is defined, or its stencil reaching
        # past the arc's end) the bracket shrinks by comparing F(x) with the best point: for a
        # unimodal F in the bracket (F = -inf beyond the arc's end), the maximum is on the
        # better point's side of the worse one. This refines a maximum at the end of an arc
        # (F still rising where it stops being defined) to that end.
        slope = jnp.isfinite(g)
        # x at the best point itself (a start at the bracket centre): nothing to compare with
        # yet; probe halfway to hi first, the bracket unchanged
        probe = ~slope & (x == bx)
        better = f >= bf
        right = x > bx
        rise = jnp.where(slope, g > 0, better == right)
        lo = jnp.where(rise & ~probe, jnp.where(slope | ~better, x, bx), lo)
        hi = jnp.where(rise | probe, hi, jnp.where(slope | ~better, x, bx))
        improved = ~done & (f > bf)
        bx, bf = jnp.where(improved, x, bx), jnp.where(improved, f, bf)
        concave = h < 0
        h_safe = jnp.where(concave, h, -1.0)
        newton = -g / h_safe
        # Halley: the Newton step corrected for the curvature of F' (cubic convergence).
        den = 1.0 + 0.5 * newton * t / h_safe
        step = jnp.where(den > 0.5, newton / jnp.where(den > 0.5, den, 1.0), newton)
        xn = x + step
        # A short step from a concave point has converged even if rounding puts it just
        # outside the bracket (at the root F' is rounding noise, and XLA may evaluate it in
        # two fusions with different signs: then the bracket update and the step disagree).
        small = concave & (jnp.abs(step) <= xtol)
        use_step = small | (concave & (xn >= lo) & (xn <= hi))
        tol = bracket_tol(x.dtype)
        finished = small | (hi - lo <= jnp.where(slope, tol, max(tol, EDGE_TOL)))
        xn = jnp.where(use_step, xn, jnp.where(probe, 0.5 * (x + hi), 0.5 * (lo + hi)))
        return SearchState(
            jnp.where(done, x, xn),
            jnp.where(done, state.lo, lo),
            jnp.where(done, state.hi, hi),
            done | finished,
            n + (~done).astype(jnp.int32),
            bx,
            bf,
        )

    if early_exit:
        first = s.iterations

        def cond(state):
            return (jnp.max(state.iterations - first) < num_iter) & ~jnp.all(state.done)

        return jax.lax.while_loop(cond, lambda st: body(0, st), s)
    return jax.lax.fori_loop(0, num_iter, body, s)


def parabola_vertex(fm: ArrayLike, f0: ArrayLike, fp: ArrayLike, h: ArrayLike) -> jax.Array:
    """Offset (rad, within (-h, h)) of the vertex of the parabola through (-h, fm), (0, f0),
    (h, fp); 0 where that parabola is not concave (or not finite). Arrays of one shape."""
    fm, f0, fp = jnp.asarray(fm), jnp.asarray(f0), jnp.asarray(fp)
    den = fm - 2.0 * f0 + fp
    off = 0.5 * h * (fm - fp) / jnp.where(den < 0, den, -1.0)
    ok = (den < 0) & jnp.isfinite(off)
    return jnp.where(ok, jnp.clip(off, -0.9 * h, 0.9 * h), 0.0)


def local_maxima(f: ArrayLike) -> jax.Array:
    """Local maxima of periodic sequences f (..., K) along the last axis: bool (..., K).

    Sample k is a maximum when f[k] >= f[k - 1] and f[k] > f[k + 1] (indices mod K: a plateau
    counts once, at its last sample); NaN and -inf samples are never maxima.
    """
    f = jnp.asarray(f)
    f = jnp.where(jnp.isnan(f), -jnp.inf, f)
    prev, nxt = jnp.roll(f, 1, axis=-1), jnp.roll(f, -1, axis=-1)
    return (f >= prev) & (f > nxt) & (f > -jnp.inf)


def largest(values: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
    """The n largest entries of each row of values (B, K), descending: (values, indices), both
    (B, n); -inf values where a row has fewer finite entries.

    Repeated argmax: for the few entries needed here several times cheaper than
    ``jax.lax.top_k`` on XLA:CPU (measured: 0.11 vs 1.9 us per row of 24 for n = 4).
    """
    col = jnp.arange(values.shape[1])[None, :]
    vals, idx = [], []
    for _ in range(n):
        i = jnp.argmax(values, axis=1)
        vals.append(jnp.take_along_axis(values, i[:, None], axis=1)[:, 0])
        idx.append(i)
        values = jnp.where(col == i[:, None], -jnp.inf, values)
    return jnp.stack(vals, 1), jnp.stack(idx, 1)


def neighbours(f: ArrayLike, idx: ArrayLike) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Samples (f[k - 1], f[k], f[k + 1]) of periodic rows f (B, K) at indices idx (B, C)
    (mod K): three (B, C) arrays."""
    f, idx = jnp.asarray(f), jnp.asarray(idx)
    K = f.shape[1]

    def take(i):
        return jnp.take_along_axis(f, i, axis=1)

    return take((idx - 1) % K), take(idx), take((idx + 1) % K)


def start(
    fm: jax.Array,
    f0: jax.Array,
    fp: jax.Array,
    centre: jax.Array,
    h: ArrayLike,
    done: jax.Array | None = None,
) -> SearchState:
    """Search state at the parabola vertex of the samples (fm, f0, fp) at (centre - h, centre,
    centre + h), bracket [centre - h, centre + h]; arrays of one shape, rad. ``done``: entries
    that are not searched (default none)."""
    x0 = centre + parabola_vertex(fm, f0, fp, h)
    done = jnp.zeros(x0.shape, bool) if done is None else done
    best = jnp.where(jnp.isnan(f0), -jnp.inf, f0)
    n = jnp.zeros(x0.shape, jnp.int32)
    at = jnp.broadcast_to(centre, x0.shape)
    return SearchState(x0, centre - h, centre + h, done, n, at, best)


class Refined(NamedTuple):
    """Result of :func:`refine_samples`, arrays of the candidates' shape.

    x: refined angle, rad, not wrapped (the grid point where the refinement did not improve on
    it); f: the objective there (the grid value f0 where F is not finite at the refined point);
    converged: the refinement met its tolerance and improved on the grid point; iterations:
    steps taken.
    """

    x: jax.Array
    f: jax.Array
    converged: jax.Array
    iterations: jax.Array


def refine_samples(
    F: Objective1D,
    fm: jax.Array,
    f0: jax.Array,
    fp: jax.Array,
    centre: jax.Array,
    h: ArrayLike,
    *,
    xtol: float,
    num_iter: int,
) -> Refined:
    """Local maxima of F started from grid samples: :func:`start` + :func:`refine` (early exit)
    + keep the grid point where the refinement is not better.

    F: elementwise objective of angles shaped like ``centre`` (to minimise, pass -F and the
    negated samples). fm, f0, fp: F at centre - h, centre, centre + h (rad); f0 must be >= its
    neighbours for the bracket to hold a maximum. ``num_iter``: most steps (0: the parabola
    vertex, checked against the grid point). Entries whose f0 is not finite (no sample peak
    there) are not searched: they return the grid point and f0.
    """
    s = start(fm, f0, fp, centre, h, done=~jnp.isfinite(f0))
    s = refine(F, s, xtol, num_iter, early_exit=True)
    x, f = result(s, F(s.x))
    better = jnp.isfinite(f) & (f >= f0) & jnp.isfinite(f0)  # not searched: grid point, f0
    return Refined(
        jnp.where(better, x, centre), jnp.where(better, f, f0), better & s.done, s.iterations
    )


def result(s: SearchState, f_last: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(x, F(x)) of a refined state: its last iterate s.x (F there: ``f_last``), or the best
    point seen where F is not finite there (a last midpoint past a maximum at the end of F's
    arc). A finite last iterate is kept even where an earlier iterate's F is higher by
    rounding: that one may be a step (up to ``xtol``) short of the maximum."""
    last = jnp.isfinite(f_last)
    return jnp.where(last, s.x, s.best_x), jnp.where(last, f_last, s.best_f)
