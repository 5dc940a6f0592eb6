"""The free-joint route: every IK branch of a four-joint arm by construction, searched on its own
curve.

For arms with a closed-form free-joint decomposition (:mod:`racjax.ik.free_joint`: the first
active joint free, the axes of the second and third intersecting), the self-motion set of a tip
is the union of the four branch labels' curves ``q_l(x)`` over the free joint's angle x. Per tip
(:func:`tip_curves`):

1. the free joint is sampled at ``NUM_SAMPLES`` angles over its range (a full turn, or with
   limits its URDF interval) and the closed-form IK gives every label's configuration there;
   a label *exists* at a sample where both discriminants are >= 0 (and, with limits, the other
   joints are inside theirs, revolute ones modulo 2 pi);
2. the ends of the arcs (folds, where a discriminant changes sign and two labels meet, and the
   points where a joint leaves its limits) inside a sample interval are located by bisection
   on the continuous margin (:data:`END_BISECTIONS` steps; up to :data:`MAX_ENDS` per tip);
3. each label's curve is then the ordered sequence of its samples and arc ends, 2
   ``NUM_SAMPLES`` points (sample j, then the end inside interval j where there is one).

:func:`best_on_curves` measures every point, takes the local maxima (and minima) of each
label's sequence, interior peaks and arc ends alike, and refines the ``num_peaks`` highest
(``num_troughs`` lowest) on their own label by a safeguarded parabolic search in the free joint
(:func:`_refine`, ``REFINE_STEPS`` steps, the best point kept): best, second peak and worst per
tip, with the label as ``branch``. :func:`solve_at_arm_angles` finds, on every label's curve,
the free-joint angles where psi(x) equals given arm angles (brackets from the sequence,
bracketed Newton through the closed-form IK) for maps.

The measure of a configuration is computed in one place, :func:`measure_configurations`
(``modal_analysis`` + ``measure_from_factors`` through
:func:`racjax.batch.general.measure_solution`), so a faster kernel can replace it. All kernels are
pure single-tip functions batched with ``jax.vmap`` in the jitted entry points.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from ..ik import free_joint as fj
from ..ik.arm_angle import angle_difference, wrap_arm_angle
from ..ik.general import with_active
from ..model.robot import Robot
from ..rac.objectives import Objective, select, ties
from . import soa
from .chunks import call_rows, in_blocks, pad_rows
from .general import measure_solution

TWO_PI = 2.0 * np.pi
#: free-joint samples per tip (spacing 2 pi / NUM_SAMPLES on a full turn)
NUM_SAMPLES = 48
#: bisection steps that locate an arc end inside a sample interval (interval / 2^40)
END_BISECTIONS = 40
#: the margin is also evaluated at HUMP_POINTS - 1 points inside each sample interval (closed
#: form only, no measure) to find islands
HUMP_POINTS = 4
#: arc ends located per tip (over the four labels); more are dropped (``Curves.overflow``)
MAX_ENDS = 40
#: safeguarded parabolic steps per refined extremum
REFINE_STEPS = 20
#: bracketed Newton steps per arm-angle root of :func:`solve_at_arm_angles`
ROOT_STEPS = 16
#: a root's arm angle is accepted within this, rad
ROOT_TOL = 1e-9
#: the Newton steps of a root stop early once its arm angle is within this, rad
ROOT_STOP = 1e-14
#: local maxima (minima) of the sampled curves refined per tip, the highest (lowest) first: a
#: sharp peak near a fold can sit between samples well below it (TIAGo), so more than the
#: few true extrema
NUM_PEAKS = 8
NUM_TROUGHS = 8
_GOLDEN = 0.3819660112501051


class Curves(NamedTuple):
    """The four labels' curves of one tip, 2 S points each (S = NUM_SAMPLES), in free-joint order.

    x: (4, 2S) free-joint angle of each point, rad (samples at even positions, the arc end
    inside the following interval at odd ones; unwrapped, increasing except at invalid points).
    q: (4, 2S, 4) active joints (free, a, b, c), rad. psi: (4, 2S) arm angle, rad, in
    [0, 2 pi). ok: (4, 2S) the point exists (and is inside the limits). point: (4, 2S) the
    position holds a point (every sample; an odd position only where an arc end or an island
    was found). fold: (4, 2S) the point is an arc end at a fold (two labels meet there; not
    an end of the self-motion curve). island: (4, 2S) the point is the only one of a short
    arc inside a sample interval. overflow: () more than MAX_ENDS arc ends and islands (some
    were dropped). odd_label, odd_position, odd_ok: (MAX_ENDS,) where the odd points are (the
    only odd positions that hold one).
    """

    x: jax.Array
    q: jax.Array
    psi: jax.Array
    ok: jax.Array
    point: jax.Array
    fold: jax.Array
    island: jax.Array
    overflow: jax.Array
    odd_label: jax.Array
    odd_position: jax.Array
    odd_ok: jax.Array


def neighbours(curves: Curves) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """(left, right) position indices (4, 2S) of each point's neighbours on its label's
    sequence (odd positions without an arc end are skipped) and their free-joint angles
    (4, 2S), unwrapped across the full turn's seam."""
    S2 = curves.x.shape[1]
    k = jnp.arange(S2)
    prev1, next1 = (k - 1) % S2, (k + 1) % S2
    left = jnp.where(curves.point[:, prev1], prev1, (k - 2) % S2)
    right = jnp.where(curves.point[:, next1], next1, (k + 2) % S2)
    rows = jnp.arange(4)[:, None]
    xl = curves.x[rows, left] - jnp.where(left > k, TWO_PI, 0.0)
    xr = curves.x[rows, right] + jnp.where(right < k, TWO_PI, 0.0)
    return left, right, xl, xr


class Setup(NamedTuple):
    """What the per-tip kernels need from the robot (a pytree; ``dec`` static via closure)."""

    geo: fj.Geometry
    lower: jax.Array | None  # (4,) active joints' limits, rad (None: not limited)
    upper: jax.Array | None
    x0: jax.Array  # () first free-joint sample, rad
    span: jax.Array  # () free-joint range covered by the samples, rad


def setup(robot: Robot, dec: fj.Decomposition, limited: bool) -> Setup:
    """The free-joint range (its limits when ``limited`` and finite, else a full turn) and the
    other joints' limits (only when ``limited``; None otherwise, so that a margin then needs
    only the discriminants, not the joint angles)."""
    geo = fj.geometry(robot, dec)
    if not limited:
        return Setup(geo, None, None, jnp.asarray(-jnp.pi, robot.dtype),
                     jnp.asarray(TWO_PI, robot.dtype))  # fmt: skip
    idx = jnp.asarray(dec.active)
    lower, upper = robot.lower[idx], robot.upper[idx]
    lo, hi = lower[0], upper[0]
    finite = jnp.isfinite(lo) & jnp.isfinite(hi) & (hi - lo < TWO_PI)
    x0 = jnp.where(finite, lo, -jnp.pi)
    span = jnp.where(finite, hi - lo, TWO_PI)
    return Setup(geo, lower, upper, x0, span)


def _limit_fit(st: Setup, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(margin (...) rad, q moved into the box by 2 pi where that helps) for active joints q
    (..., 4); the free joint's own range is the sampling's, not checked here. Without limits
    (``st.lower`` None) the margin is +inf and q unchanged."""
    if st.lower is None or st.upper is None:
        return jnp.full(q.shape[:-1], jnp.inf, q.dtype), q
    cands = q[..., None] + TWO_PI * jnp.asarray([0.0, -1.0, 1.0])  # (..., 4, 3)
    m = jnp.minimum(cands - st.lower[:, None], st.upper[:, None] - cands)
    best = jnp.argmax(m, axis=-1)
    q_in = jnp.take_along_axis(cands, best[..., None], -1)[..., 0]
    margin = jnp.take_along_axis(m, best[..., None], -1)[..., 0]
    return jnp.min(margin[..., 1:], axis=-1), q_in


def _labels_at(st: Setup, tip: jax.Array, x: jax.Array):
    """Every label at free-joint angle x (): (q (4, 4), margin (4,) >= 0 where the label
    exists inside the limits, fold (4,) the discriminants' part of the margin is the smaller;
    the margin mixes the discriminants' m^2 and the limits' rad: only its sign and continuity
    matter)."""
    sol = fj.solve(st.geo, tip, x)
    lim, q = _limit_fit(st, sol.q)
    q = q.at[:, 0].set(x)
    return q, jnp.minimum(sol.margin, lim), sol.margin <= lim


def _label_at(st: Setup, tip: jax.Array, x: jax.Array, label: jax.Array):
    """One label () int at free-joint angle x (): (q (4,), margin ()) of :func:`_labels_at`."""
    q, disc = fj.solve_label(st.geo, tip, x, label)
    lim, q = _limit_fit(st, q)
    return q.at[0].set(x), jnp.minimum(disc, lim)


class Samples(NamedTuple):
    """Step 1 of :func:`tip_curves` for one tip: the labels at the free-joint samples and the
    sample intervals whose arc end (or island) is to be located (S = NUM_SAMPLES, E = MAX_ENDS).

    xs (S,) the samples, rad; h () their spacing, rad; periodic () a full turn; q_s (4, S, 4),
    ok_s (4, S) the labels there. The E slots, the arc ends first, then the islands by height:
    use (E,) the slot holds one; label, j (E,) its label and sample interval; is_end (E,) an
    arc end (else an island); a, width (E,) the interval to search, rad; inside_lo (E,) an
    end's valid side is the interval's start. overflow () more than E were wanted."""

    xs: jax.Array
    h: jax.Array
    periodic: jax.Array
    q_s: jax.Array
    ok_s: jax.Array
    use: jax.Array
    label: jax.Array
    j: jax.Array
    is_end: jax.Array
    a: jax.Array
    width: jax.Array
    inside_lo: jax.Array
    overflow: jax.Array


def curve_samples(st: Setup, tip: jax.Array) -> Samples:
    """The :class:`Samples` of one tip (3,) m: every label at NUM_SAMPLES free-joint angles, and
    the intervals holding an arc end (a label valid at one sample and not at the next) or an
    island (neither valid, but the margin's derivative falls from > 0 to < 0 inside, at one of
    HUMP_POINTS - 1 interior points too, and the tangents there meet above 0)."""
    S = NUM_SAMPLES
    dtype = st.x0.dtype
    periodic = st.span >= TWO_PI
    h = jnp.where(periodic, st.span / S, st.span / (S - 1))
    xs = st.x0 + h * jnp.arange(S, dtype=dtype)
    margin_of = lambda x: _labels_at(st, tip, x)[1]
    q_s, g_s, _ = jax.vmap(lambda x: _labels_at(st, tip, x))(xs)  # (S, 4, 4), (S, 4)
    dg_s = jax.vmap(lambda x: jax.jvp(margin_of, (x,), (jnp.ones_like(x),))[1])(xs).T
    q_s, g_s, ok_s = jnp.swapaxes(q_s, 0, 1), g_s.T, (g_s >= 0).T  # (4, S, 4), (4, S)
    # interval j: from sample j to j + 1 (the last one to sample 0 + 2 pi on a full turn,
    # none on a limited range)
    ok_next = jnp.roll(ok_s, -1, axis=1)
    has_interval = periodic | (jnp.arange(S) < S - 1)
    end = (ok_s != ok_next) & has_interval[None, :]  # (4, S)
    # humps: the margin and its derivative at HUMP_POINTS - 1 points inside each interval
    # too (closed-form IK only), so that a hump followed by a dip is seen
    P = HUMP_POINTS
    sub = xs[:, None] + h * jnp.arange(1, P, dtype=dtype) / P  # (S, P - 1)
    with_slope = lambda x: jax.jvp(margin_of, (x,), (jnp.ones_like(x),))
    g_in, dg_in = jax.vmap(jax.vmap(with_slope))(sub)  # (S, P - 1, 4)
    g_n, dg_n = jnp.roll(g_s, -1, axis=1), jnp.roll(dg_s, -1, axis=1)
    g_pts = jnp.concatenate([g_s[..., None], jnp.moveaxis(g_in, 2, 0), g_n[..., None]], -1)
    dg_pts = jnp.concatenate([dg_s[..., None], jnp.moveaxis(dg_in, 2, 0), dg_n[..., None]], -1)
    g0, g1, d0, d1 = g_pts[..., :-1], g_pts[..., 1:], dg_pts[..., :-1], dg_pts[..., 1:]
    up_down = (d0 > 0) & (d1 < 0)  # (4, S, P): a maximum inside sub-interval i
    hs = h / P
    t_meet = (g1 - g0 - d1 * hs) / jnp.where(up_down, d0 - d1, 1.0)
    sub_height = jnp.where(up_down, g0 + d0 * jnp.clip(t_meet, 0.0, hs), -jnp.inf)
    # an interior point already inside: a hump for sure
    sub_height = jnp.where(jnp.maximum(g0, g1) >= 0, jnp.inf, sub_height)
    best_sub = jnp.argmax(sub_height, axis=-1)  # (4, S)
    height = jnp.max(sub_height, axis=-1)
    hump = ~ok_s & ~ok_next & (height > -jnp.inf) & has_interval
    wanted = end | hump
    # ends first, then the humps by the height where the tangents around them meet
    rank = jnp.where(end, jnp.inf, jnp.where(hump, height, -jnp.inf)).reshape(-1)
    rank = jnp.where(wanted.reshape(-1), rank, -jnp.inf)
    order = jax.lax.top_k(rank, MAX_ENDS)[1]  # descending, ties by index (a stable sort)
    label, j = order // S, order % S
    is_end = end.reshape(-1)[order]
    # a hump: the sub-interval holding the maximum; where a point inside already has the
    # label, the bisection on the derivative still climbs to the maximum of that sub-interval
    a = xs[j] + jnp.where(is_end, 0, best_sub.reshape(-1)[order]) * hs
    return Samples(
        xs, h, periodic, q_s, ok_s, wanted.reshape(-1)[order], label, j, is_end, a,
        jnp.where(is_end, h, hs), ok_s[label, j], jnp.sum(wanted) > MAX_ENDS,
    )  # fmt: skip


def locate_end(st: Setup, tip: jax.Array, label, a, width, is_end, inside_lo) -> jax.Array:
    """The free-joint angle () rad of one slot of :class:`Samples` (its fields () each): an arc
    end, the last point where the label exists, by :data:`END_BISECTIONS` bisections of [a, a +
    width] on the sign of the margin; an island, its highest point, by bisections on the sign of
    the margin's derivative."""

    def bisect(_, ab):
        lo, hi = ab
        mid = 0.5 * (lo + hi)
        gm, dgm = jax.jvp(lambda y: _label_at(st, tip, y, label)[1], (mid,), (jnp.ones_like(mid),))
        # an end: keep the sign change; a hump: keep the derivative's sign change
        move_lo = jnp.where(is_end, (gm >= 0) == inside_lo, dgm > 0)
        return jnp.where(move_lo, mid, lo), jnp.where(move_lo, hi, mid)

    lo, hi = jax.lax.fori_loop(0, END_BISECTIONS, bisect, (a, a + width))
    return jnp.where(is_end & ~inside_lo, hi, lo)  # an end: the last valid point


def _slots_located(st: Setup, tip: jax.Array, sm: Samples) -> jax.Array:
    """(E,) :func:`locate_end` of every slot of one tip's :class:`Samples`."""
    slot = lambda *z: locate_end(st, tip, *z)
    return jax.vmap(slot)(sm.label, sm.a, sm.width, sm.is_end, sm.inside_lo)


def assemble_curves(robot, dec, st: Setup, tip: jax.Array, sm: Samples, x_found) -> Curves:
    """Step 3 of :func:`tip_curves`: the :class:`Curves` of one tip from its :class:`Samples`
    and the located slots x_found (E,) rad (any value where ``sm.use`` is False)."""
    S = NUM_SAMPLES
    dtype = robot.dtype
    label, j, use, is_end = sm.label, sm.j, sm.use, sm.is_end
    q_o, g_o, fold_o = jax.vmap(lambda m: _labels_at(st, tip, m))(x_found)
    pick = jnp.arange(MAX_ENDS), label
    q_o, ok_o, fold_o = q_o[pick], use & (g_o[pick] >= 0), fold_o[pick] & is_end
    # scatter into the odd positions
    x_odd = jnp.broadcast_to(sm.xs + 0.5 * sm.h, (4, S))
    x_odd = x_odd.at[label, j].set(jnp.where(use, x_found, x_odd[label, j]))
    q_odd = jnp.zeros((4, S, 4), dtype).at[label, j].set(jnp.where(use[:, None], q_o, 0.0))
    ok_odd = jnp.zeros((4, S), bool).at[label, j].set(ok_o)
    pt_odd = jnp.zeros((4, S), bool).at[label, j].set(ok_o)
    # a limited range does not wrap: an invalid point after its last sample ends every arc
    pt_odd = pt_odd.at[:, S - 1].set(pt_odd[:, S - 1] | ~sm.periodic)
    fold = jnp.zeros((4, S), bool).at[label, j].set(ok_o & fold_o)
    island = jnp.zeros((4, S), bool).at[label, j].set(ok_o & ~is_end)
    inter = lambda even, odd: jnp.stack([even, odd], axis=2).reshape((4, 2 * S) + even.shape[2:])
    no = jnp.zeros((4, S), bool)
    q = inter(sm.q_s, q_odd)
    psi = jax.vmap(jax.vmap(lambda qa: fj.arm_angle(robot, st.geo, dec, tip, qa)))(q)
    return Curves(
        inter(jnp.broadcast_to(sm.xs, (4, S)), x_odd),
        q,
        wrap_arm_angle(psi),
        inter(sm.ok_s, ok_odd),
        inter(jnp.ones((4, S), bool), pt_odd),
        inter(no, fold),
        inter(no, island),
        sm.overflow,
        label,
        2 * j + 1,
        ok_o,
    )


def tip_curves(robot: Robot, dec: fj.Decomposition, st: Setup, tip: jax.Array) -> Curves:
    """The :class:`Curves` of one tip (3,) m (module docstring, steps 1-3): the single-tip
    reference of :func:`chunk_curves` (:func:`curve_samples`, :func:`locate_end` at every slot,
    :func:`assemble_curves`).

    An odd position holds the arc end inside its sample interval (one sample of the label
    valid, the other not) or, where neither is valid but the margin has a local maximum
    inside (its derivative falls from > 0 to < 0) that is >= 0, that maximum: a short arc
    (an *island*) between two samples.
    """
    sm = curve_samples(st, tip)
    return assemble_curves(robot, dec, st, tip, sm, _slots_located(st, tip, sm))


#: slots located per call of :func:`_locate_block` (the last block padded): one compiled
#: program per robot and limits, whatever the number of tips
LOCATE_BLOCK = 1024


@partial(jax.jit, static_argnames=("dec", "limited"))
def _stage_samples(robot: Robot, tips: jax.Array, *, dec, limited: bool) -> Samples:
    st = setup(robot, dec, limited)
    return jax.vmap(lambda tip: curve_samples(st, tip))(tips)


@partial(jax.jit, static_argnames=("dec", "limited"))
def _locate_block(robot: Robot, tips, label, a, width, is_end, inside_lo, *, dec, limited):
    st = setup(robot, dec, limited)
    return jax.vmap(lambda tip, *z: locate_end(st, tip, *z))(
        tips, label, a, width, is_end, inside_lo
    )


@partial(jax.jit, static_argnames=("dec", "limited"))
def _stage_assemble(robot: Robot, tips, sm: Samples, x_found, *, dec, limited: bool):
    st = setup(robot, dec, limited)
    return jax.vmap(lambda tip, s, x: assemble_curves(robot, dec, st, tip, s, x))(tips, sm, x_found)


def chunk_curves(robot: Robot, tips: jax.Array, *, dec, limited: bool) -> Curves:
    """:func:`tip_curves` of every tip of tips (T, 3) m (leading axis T), in three compiled
    stages: the samples of every tip; only the slots in use (on average ~8 of the MAX_ENDS
    slots of a TALOS tip on a full turn, ~2 with limits) located, gathered over the chunk in
    blocks of :data:`LOCATE_BLOCK`; the curves assembled."""
    opts = {"dec": dec, "limited": limited}
    sm = _stage_samples(robot, tips, **opts)
    use = np.asarray(sm.use)
    x_found = np.array(sm.a)  # unused slots: any value (masked by use)
    t_i, e_i = np.nonzero(use)
    if t_i.size:
        slots = [np.asarray(f)[t_i, e_i] for f in (sm.label, sm.a, sm.width, sm.is_end,
                                                     sm.inside_lo)]  # fmt: skip
        locate = lambda *z: (_locate_block(robot, *z, **opts),)
        (found,) = in_blocks(locate, [np.asarray(tips)[t_i], *slots], LOCATE_BLOCK)
        x_found[t_i, e_i] = found
    return _stage_assemble(robot, tips, sm, jnp.asarray(x_found), **opts)


# ------------------------------------------------------------------------------------------
# the measure: the one place that evaluates it


class Measured(NamedTuple):
    """The RAC measure of configurations: measure (..., m) m/N, omega (..., m) rad/s, valid
    (...), q (..., N) (NaN where not valid)."""

    measure: jax.Array
    omega: jax.Array
    valid: jax.Array
    q: jax.Array


def measure_configurations(robot: Robot, q_active: jax.Array, ok: jax.Array) -> Measured:
    """The measure of active-joint configurations q_active (..., 4) where ok (...): the
    single-configuration :func:`racjax.batch.general.measure_solution`, vmapped over every
    leading axis (not valid where singular or not ok). The reference (traceable,
    differentiable) of :func:`measure_blocks`."""
    shape = ok.shape
    qa = q_active.reshape(-1, 4)
    ev = jax.vmap(lambda a, g: measure_solution(robot, a, g))(qa, ok.reshape(-1))
    return Measured(
        ev.measure.reshape(shape + ev.measure.shape[1:]),
        ev.omega.reshape(shape + ev.omega.shape[1:]),
        ev.valid.reshape(shape),
        ev.q.reshape(shape + ev.q.shape[1:]),
    )


#: configurations per call of the structure-of-arrays kernel in :func:`measure_blocks`: every
#: batch is cut into blocks of this size, so the kernel compiles once per robot
MEASURE_BLOCK = 4096


def measure_blocks(robot: Robot, q_active, ok) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The measure of a flat batch q_active (L, 4) rad where ok (L,), on the host: (w (L, m)
    m/N, omega (L, m) rad/s, valid (L,)), NaN where not valid.

    The structure-of-arrays kernel (:func:`racjax.batch.soa.measure_batch`, equal to
    :func:`measure_configurations` to ~1e-14 of max|w|, the same valid mask) on blocks of
    :data:`MEASURE_BLOCK` configurations (:func:`racjax.batch.chunks.in_blocks`), with the
    robot's leaves folded in: one compiled program per robot, whatever L."""
    keep = np.asarray(ok, bool).reshape(-1)
    qa = np.where(keep[:, None], np.asarray(q_active, robot.dtype).reshape(-1, 4), 0.0)
    kernel = lambda q, k: tuple(soa.measure_batch(robot, jnp.asarray(q), jnp.asarray(k)))
    w, om, valid = in_blocks(kernel, [qa, keep], MEASURE_BLOCK)
    return w, om, valid


# ------------------------------------------------------------------------------------------
# best arm angle: extrema on each label's own curve, in stages
#
# The closed-form parts (curves, brackets, the refinement's steps) are small jitted programs of
# a chunk of tips; every measure goes through :func:`measure_blocks` between them, so the
# measure kernel is compiled once and the refinement stops when every bracket has converged.


class Candidates(NamedTuple):
    """Per tip: the extrema of the measure on the labels' curves to refine, C = P peaks then W
    troughs (their searches start from the :class:`Bracket` of :func:`_tip_candidates`).
    label (C,); sign (C,) +1 for a peak, -1 for a trough; fold (C,) b0 is a fold's arc end;
    b0, fb0 (C,) the unrefined point, rad, and its signed value (sign * the objective's
    primary measure; -inf: no candidate); position (C,) b0's index on its label's sequence."""

    label: jax.Array
    sign: jax.Array
    fold: jax.Array
    b0: jax.Array
    fb0: jax.Array
    position: jax.Array


class Bracket(NamedTuple):
    """The state of the safeguarded parabolic search (:func:`_propose`, :func:`_accept`), each
    (T, C): the bracket a <= b <= c (rad) and its signed values, the last two step lengths
    d1, d2 (rad) and the smallest step tiny (rad)."""

    a: jax.Array
    b: jax.Array
    c: jax.Array
    fa: jax.Array
    fb: jax.Array
    fc: jax.Array
    d1: jax.Array
    d2: jax.Array
    tiny: jax.Array


class AtBest(NamedTuple):
    """What was measured at each search's best point b, (T, C, ...): w (m,) m/N, omega (m,)
    rad/s, valid (), q (4,) rad (the active joints)."""

    w: jax.Array
    omega: jax.Array
    valid: jax.Array
    q: jax.Array


def _odd_points(curves: Curves):
    """The points of a tip's curves that are measured: the samples (4, S) and the odd points
    found (MAX_ENDS,), as (q (4 S + MAX_ENDS, 4), ok (4 S + MAX_ENDS,))."""
    q_even, ok_even = curves.q[:, ::2].reshape(-1, 4), curves.ok[:, ::2].reshape(-1)
    q_odd = curves.q[curves.odd_label, curves.odd_position]
    return jnp.concatenate([q_even, q_odd]), jnp.concatenate([ok_even, curves.odd_ok])


@jax.jit
def _points_to_measure(curves: Curves):
    return jax.vmap(_odd_points)(curves)


def _stage_curves(robot: Robot, tips: jax.Array, *, dec, limited: bool):
    """tips (T, 3) -> (:class:`Curves` with leading axis T, the points to measure q (T, P, 4)
    and ok (T, P), P = 4 S + MAX_ENDS)."""
    curves = chunk_curves(robot, tips, dec=dec, limited=limited)
    return (curves, *_points_to_measure(curves))


def _tip_candidates(
    curves: Curves, f0, valid, num_peaks: int, num_troughs: int
) -> tuple[Candidates, Bracket]:
    """The local maxima (minima) of one tip's primary measure f0 (4, 2S) along each label's
    point sequence (valid (4, 2S)), the ``num_peaks`` highest (``num_troughs`` lowest), and the
    start of their searches: brackets a <= b0 <= c, the neighbours on the label's sequence
    (a == b0 or b0 == c at an arc end), with the signed values there (-inf where not
    defined)."""
    S2 = curves.x.shape[1]
    left, right, xl, xr = neighbours(curves)
    rows = jnp.arange(4)[:, None]
    okl, okr = valid[rows, left], valid[rows, right]
    parts = []
    for sgn, count in ((1.0, num_peaks), (-1.0, num_troughs)):
        f = jnp.where(valid, sgn * f0, -jnp.inf)
        fl, fr = f[rows, left], f[rows, right]
        is_max = valid & (f >= fl) & (f > fr)  # a plateau counts once, at its last point
        score = jnp.where(is_max, f, -jnp.inf).reshape(-1)
        top = jax.lax.top_k(score, count)[1]
        lb, k = top // S2, top % S2
        b = curves.x[lb, k]
        # an island's bracket is its sample interval (the points there are not valid)
        wide_l = okl[lb, k] | curves.island[lb, k]
        wide_r = okr[lb, k] | curves.island[lb, k]
        fb = jnp.where(score[top] > -jnp.inf, f[lb, k], -jnp.inf)
        parts.append(
            (
                jnp.where(wide_l, xl[lb, k], b),
                b,
                jnp.where(wide_r, xr[lb, k], b),
                jnp.where(okl[lb, k], fl[lb, k], -jnp.inf),
                fb,
                jnp.where(okr[lb, k], fr[lb, k], -jnp.inf),
                lb,
                jnp.full(count, sgn),
                curves.fold[lb, k],
                k,
            )
        )
    a, b, c, fa, fb, fc, label, sign, fold, k = (
        jnp.concatenate(z) for z in zip(*parts, strict=True)
    )
    big = jnp.full_like(a, jnp.inf)
    tiny = 1e-10 * (c - a) + 1e-13
    return Candidates(label, sign, fold, b, fb, k), Bracket(a, b, c, fa, fb, fc, big, big, tiny)


@partial(jax.jit, static_argnames=("objective", "num_peaks", "num_troughs"))
def _stage_candidates(
    curves: Curves, w, omega, valid, *, objective, num_peaks: int, num_troughs: int
):
    """The measured points w, omega (T, P, m), valid (T, P) of :func:`_stage_curves` -> the
    :class:`Candidates` (T, C), the start of their search (:class:`Bracket`) and what was
    measured there (:class:`AtBest`)."""
    S = curves.x.shape[2] // 2

    def one(c, w, omega, valid):
        def merge(e, o):  # samples (4, S, ...) and odd points (MAX_ENDS, ...) -> (4, 2S, ...)
            full = jnp.repeat(e, 2, axis=1)
            full = full.at[:, 1::2].set(jnp.zeros_like(e) if e.dtype != bool else False)
            return full.at[c.odd_label, c.odd_position].set(o)

        n = 4 * S
        ws = merge(w[:n].reshape(4, S, -1), w[n:])
        oms = merge(omega[:n].reshape(4, S, -1), omega[n:])
        ok = merge(valid[:n].reshape(4, S), valid[n:])
        cand, start = _tip_candidates(c, objective.primary(ws), ok, num_peaks, num_troughs)
        lb, k = cand.label, cand.position
        return cand, start, AtBest(ws[lb, k], oms[lb, k], ok[lb, k], c.q[lb, k])

    return jax.vmap(one)(curves, w, omega, valid)


def _propose(s: Bracket) -> jax.Array:
    """The next point of the safeguarded parabolic maximisation on [a, c], after Brent: the
    vertex of the parabola through the three points, or a golden-section step into the larger
    side where the vertex is not strictly inside, too close to b, or not shorter than half the
    step before the last."""
    a, b, c, fa, fb, fc, tiny = s.a, s.b, s.c, s.fa, s.fb, s.fc, s.tiny
    p = (b - a) * (fb - fc)
    r = (b - c) * (fb - fa)
    den = 2.0 * (p - r)
    num = (b - a) * p - (b - c) * r
    u = b - num / jnp.where(den != 0, den, 1.0)
    ok = jnp.isfinite(fa) & jnp.isfinite(fc) & (den != 0) & (a < b) & (b < c)
    ok = ok & (u > a + tiny) & (u < c - tiny) & (jnp.abs(u - b) < 0.5 * s.d2)
    right = (c - b) >= (b - a)
    gold = jnp.where(right, b + _GOLDEN * (c - b), b - _GOLDEN * (b - a))
    u = jnp.where(ok, u, gold)
    return jnp.where(jnp.abs(u - b) < tiny, b + jnp.where(right, tiny, -tiny), u)


def _accept(s: Bracket, u: jax.Array, fu: jax.Array) -> Bracket:
    """The bracket after the value fu at the proposed point u (NaN counts as -inf)."""
    a, b, c, fa, fb, fc = s.a, s.b, s.c, s.fa, s.fb, s.fc
    fu = jnp.where(jnp.isnan(fu), -jnp.inf, fu)
    up = fu > fb
    left = u < b
    na = jnp.where(up, jnp.where(left, a, b), jnp.where(left, u, a))
    nfa = jnp.where(up, jnp.where(left, fa, fb), jnp.where(left, fu, fa))
    nc = jnp.where(up, jnp.where(left, b, c), jnp.where(left, c, u))
    nfc = jnp.where(up, jnp.where(left, fb, fc), jnp.where(left, fc, fu))
    nb, nfb = jnp.where(up, u, b), jnp.where(up, fu, fb)
    return Bracket(na, nb, nc, nfa, nfb, nfc, jnp.abs(u - b), s.d1, s.tiny)


def _labels_at_points(robot: Robot, dec, limited: bool, tips, x, label):
    """Each candidate's label at free-joint angles x (T, C): (q (T, C, 4) rad, exists (T, C))."""
    st = setup(robot, dec, limited)

    def one(tip, x, label):
        q, g = jax.vmap(lambda y, lb: _label_at(st, tip, y, lb))(x, label)
        return q, g >= 0

    return jax.vmap(one)(tips, x, label)


@partial(jax.jit, static_argnames=("dec", "limited"))
def _stage_propose(robot: Robot, tips, s: Bracket, label, *, dec, limited: bool):
    """The first proposal: (u (T, C) rad, its configurations q (T, C, 4), exists (T, C))."""
    u = _propose(s)
    return (u, *_labels_at_points(robot, dec, limited, tips, u, label))


@partial(jax.jit, static_argnames=("dec", "limited", "objective"))
def _stage_step(
    robot: Robot, tips, s: Bracket, at: AtBest, u, qu, w, omega, valid, cand, *, dec, limited,
    objective,
):  # fmt: skip
    """One step of every candidate's search: the measure w, omega (T, C, m), valid (T, C) at
    the proposal u with configurations qu (T, C, 4) -> (the new :class:`Bracket` and
    :class:`AtBest`, the next proposal and its configurations (as :func:`_stage_propose`), the
    largest unconverged bracket () rad)."""
    fu = jnp.where(valid, cand.sign * objective.primary(w), -jnp.inf)
    new = _accept(s, u, fu)
    up = new.b != s.b
    keep = lambda x, y: jnp.where(up.reshape(up.shape + (1,) * (x.ndim - 2)), y, x)
    at = AtBest(*(keep(x, y) for x, y in zip(at, (w, omega, valid, qu), strict=True)))
    u = _propose(new)
    active = cand.fb0 > -jnp.inf
    widest = jnp.max(jnp.where(active, new.c - new.a, 0.0))
    return (new, at, u, *_labels_at_points(robot, dec, limited, tips, u, cand.label), widest)


@partial(jax.jit, static_argnames=("dec", "objective", "num_peaks"))
def _stage_select(robot: Robot, tips, cand, s: Bracket, at: AtBest, *, dec, objective,
                  num_peaks: int) -> dict:  # fmt: skip
    """Per tip the best, the second peak and the worst of the refined candidates: the dict of
    :func:`best_chunk`."""
    geo = fj.geometry(robot, dec)
    P = num_peaks
    nan = jnp.asarray(jnp.nan, robot.dtype)

    def one(tip, cand, s, at):
        qa, w, omega, valid = at.q, at.w, at.omega, at.valid
        value = jnp.where(cand.fb0 > -jnp.inf, s.fb, -jnp.inf)
        fold_end = cand.fold & (s.b == cand.b0)
        psi = jax.vmap(lambda q: wrap_arm_angle(fj.arm_angle(robot, geo, dec, tip, q)))(qa)
        full = jax.vmap(lambda q: with_active(robot, q))(qa)
        conf = Configuration(
            jnp.where(valid, psi, nan), jnp.where(valid[:, None], full, nan), w, omega, valid
        )
        ok = valid & (value > -jnp.inf)
        pk_ok = ok[:P]
        i_best = select(objective, w[:P], pk_ok)
        same = (cand.label[:P] == cand.label[i_best]) & (jnp.abs(s.b[:P] - s.b[i_best]) < 1e-6)
        rest = pk_ok & ~same & ~fold_end[:P]
        i_second = select(objective, w[:P], rest)
        tr_value = jnp.where(ok[P:], value[P:], -jnp.inf)
        i_worst = P + jnp.argmax(tr_value)
        take = lambda i: jax.tree.map(lambda z: z[i], conf)
        return {
            "best": take(i_best),
            "second": take(i_second),
            "worst": take(i_worst),
            "best_label": cand.label[i_best],
            "second_label": cand.label[i_second],
            "worst_label": cand.label[i_worst],
            "best_ok": pk_ok[i_best],
            "second_ok": rest[i_second],
            "worst_ok": ok[i_worst],
            "converged": (s.c - s.a)[i_best] < CONVERGED_WIDTH,
        }

    return jax.vmap(one)(tips, cand, s, at)


class Configuration(NamedTuple):
    """A configuration on a label's curve: psi () rad in [0, 2 pi), q (N,), measure (m,),
    omega (m,), valid ()."""

    psi: jax.Array
    q: jax.Array
    measure: jax.Array
    omega: jax.Array
    valid: jax.Array


#: refined extrema whose final bracket is narrower than this (rad) count as converged
CONVERGED_WIDTH = 1e-5
#: the refinement stops early once every candidate's bracket is narrower than this, rad
#: (the measure is flat to ~1e-20 relative there; at most REFINE_STEPS steps)
STOP_WIDTH = 1e-10


def best_chunk(
    robot: Robot,
    tips: jax.Array,
    *,
    dec: fj.Decomposition,
    limited: bool,
    objective: Objective,
    num_peaks: int = NUM_PEAKS,
    num_troughs: int = NUM_TROUGHS,
) -> dict:
    """tips (B, 3) m -> per tip the best, the second peak and the worst configuration on the
    labels' curves: a dict of arrays with leading axis B: ``best``, ``second``, ``worst``
    (:class:`Configuration`), ``best_label``, ``second_label``, ``worst_label``, ``best_ok``,
    ``second_ok``, ``worst_ok``, ``converged``, ``overflow``; and ``steps`` (), the
    refinement steps taken.

    Stages: the labels' curves (:func:`tip_curves`) and the measure at their points; the local
    maxima (``num_peaks`` highest) and minima (``num_troughs`` lowest) of each label's sequence
    (:func:`_tip_candidates`); each refined on its own label by the safeguarded parabolic
    search (:func:`_propose`, :func:`_accept`) for at most REFINE_STEPS steps, until every
    bracket is narrower than STOP_WIDTH. The best and the second are ranked by ``objective``
    among the refined peaks (the second: another configuration, not a fold's arc end); the
    worst is the lowest primary measure among the refined troughs."""
    opts: dict = {"dec": dec, "limited": limited}
    curves, q, ok = _stage_curves(robot, tips, **opts)
    T, P = ok.shape
    w, om, valid = measure_blocks(robot, q.reshape(-1, 4), ok.reshape(-1))
    cand, s, at = _stage_candidates(
        curves, w.reshape(T, P, -1), om.reshape(T, P, -1), valid.reshape(T, P),
        objective=objective, num_peaks=num_peaks, num_troughs=num_troughs,
    )  # fmt: skip
    u, qu, ex = _stage_propose(robot, tips, s, cand.label, **opts)
    C = cand.label.shape[1]
    steps = 0
    while steps < REFINE_STEPS:
        steps += 1
        w, om, valid = measure_blocks(robot, qu.reshape(-1, 4), ex.reshape(-1))
        s, at, u, qu, ex, widest = _stage_step(
            robot, tips, s, at, u, qu, w.reshape(T, C, -1), om.reshape(T, C, -1),
            valid.reshape(T, C), cand, objective=objective, **opts,
        )  # fmt: skip
        if float(widest) < STOP_WIDTH:
            break
    out = _stage_select(robot, tips, cand, s, at, dec=dec, objective=objective, num_peaks=num_peaks)
    return out | {"overflow": curves.overflow, "steps": steps}


# ------------------------------------------------------------------------------------------
# maps: the configurations at given arm angles


@jax.jit
def _with_right_neighbours(curves: Curves):
    def one(c):
        _, right, _, xr = neighbours(c)
        rows = jnp.arange(4)[:, None]
        return c.x, c.psi, c.ok, xr, c.psi[rows, right], c.ok[rows, right]

    return jax.vmap(one)(curves)


def curves_chunk(robot: Robot, tips: jax.Array, *, dec, limited: bool):
    """tips (T, 3) -> (x, psi, ok), each (T, 4, 2S), and the right neighbours' (x, psi, ok):
    the labels' point sequences (:func:`chunk_curves`) as the maps' root search needs them."""
    return _with_right_neighbours(chunk_curves(robot, tips, dec=dec, limited=limited))


def _root(robot, dec, st, tip, psi_k, label, a, b, fa, fb):
    """The free-joint angle in [a, b] (rad) where the label's arm angle equals psi_k () rad,
    from the signed differences fa, fb (opposite signs) at the ends: bracketed Newton steps
    (the derivative by ``jax.jvp`` through the closed-form IK), a false-position step where
    Newton leaves the bracket (the end kept has its value halved), at most ROOT_STEPS, until
    the arm angle is within ROOT_STOP. Returns (q (4,), ok ())."""

    def g(x):
        q, _ = _label_at(st, tip, x, label)
        return angle_difference(fj.arm_angle(robot, st.geo, dec, tip, q) - psi_k)

    def step(s):
        a, b, ga, gb, x, best, g_best, k = s
        gx, dg = jax.jvp(g, (x,), (jnp.ones_like(x),))
        closer = jnp.abs(gx) < g_best
        best, g_best = jnp.where(closer, x, best), jnp.where(closer, jnp.abs(gx), g_best)
        same = jnp.sign(gx) == jnp.sign(ga)
        a, ga, b, gb = (
            jnp.where(same, x, a), jnp.where(same, gx, 0.5 * ga),
            jnp.where(same, b, x), jnp.where(same, 0.5 * gb, gx),
        )  # fmt: skip
        xn = x - gx / jnp.where(dg != 0, dg, 1.0)
        inside = (dg != 0) & ((xn - jnp.minimum(a, b)) * (jnp.maximum(a, b) - xn) > 0)
        den = jnp.where(gb != ga, gb - ga, 1.0)
        falsi = jnp.where(gb != ga, (a * gb - b * ga) / den, 0.5 * (a + b))
        x = jnp.where(inside & jnp.isfinite(xn), xn, falsi)
        return a, b, ga, gb, x, best, g_best, k + 1

    start = (a, b, fa, fb, 0.5 * (a + b), a, jnp.abs(fa), 0)
    unsolved = lambda s: (s[7] < ROOT_STEPS) & (s[6] > ROOT_STOP)
    x = jax.lax.while_loop(unsolved, step, start)[5]
    q, margin = _label_at(st, tip, x, label)
    psi = fj.arm_angle(robot, st.geo, dec, tip, q)
    return q, (margin >= 0) & (jnp.abs(angle_difference(psi - psi_k)) < ROOT_TOL)


@partial(jax.jit, static_argnames=("dec", "limited"))
def roots_flat(
    robot: Robot,
    tips: jax.Array,
    psi: jax.Array,
    label: jax.Array,
    a: jax.Array,
    b: jax.Array,
    fa: jax.Array,
    fb: jax.Array,
    *,
    dec: fj.Decomposition,
    limited: bool,
) -> tuple[jax.Array, jax.Array]:
    """:func:`_root` of a flat batch (L,) of brackets (tips (L, 3)): (q (L, 4), ok (L,))."""
    st = setup(robot, dec, limited)
    one = lambda *z: _root(robot, dec, st, *z)
    return jax.vmap(one)(tips, psi, label, a, b, fa, fb)


def _bucket(n: int) -> int:
    """Padded size of a flat batch of n: a power of two (few compilations), at least 256."""
    return call_rows(max(n, 256))


def _padded(a: np.ndarray, n: int) -> jax.Array:
    out = np.zeros((n,) + a.shape[1:], a.dtype)
    out[: a.shape[0]] = a
    if a.shape[0]:
        out[a.shape[0] :] = a[0]
    return jnp.asarray(out)


def grid_measure(
    robot: Robot,
    dec: fj.Decomposition,
    tips: ArrayLike,
    arm_angles: ArrayLike,
    limited: bool = False,
    objective: Objective | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The best configuration per (tip, arm angle) over every label's curve: tips (T, 3) m,
    arm_angles (K,) rad -> (measure (T, K, m), omega (T, K, m), valid (T, K), branch (T, K)
    label, -1 where none, q (T, K, N)), NumPy.

    The labels' point sequences come from :func:`curves_chunk`; the brackets (consecutive
    existing points of a label between which the wrapped arm-angle difference changes sign,
    not by its jump at +-pi) are collected on the host, solved flat (:func:`roots_flat`), and
    only the configurations found are measured (:func:`measure_blocks`); the best per (tip,
    arm angle) by the objective's primary measure (default: mode 0)."""
    tips = np.asarray(tips, robot.dtype)
    psi_k = np.asarray(arm_angles, robot.dtype).reshape(-1)
    T, K = tips.shape[0], psi_k.shape[0]
    m, N = robot.num_passive, robot.num_joints
    x, psi, ok, xr, psir, okr = (
        np.asarray(z) for z in curves_chunk(robot, jnp.asarray(tips), dec=dec, limited=limited)
    )
    pair = ok & okr  # (T, 4, 2S)
    t_i, l_i, p_i = np.nonzero(pair)
    d0 = np.angle(np.exp(1j * (psi[t_i, l_i, p_i][:, None] - psi_k[None, :])))  # (P, K)
    d1 = np.angle(np.exp(1j * (psir[t_i, l_i, p_i][:, None] - psi_k[None, :])))
    change = ((np.sign(d0) != np.sign(d1)) & (np.abs(d0 - d1) < np.pi)) | (d0 == 0)
    r_i, k_i = np.nonzero(change)
    tt, ll, pp = t_i[r_i], l_i[r_i], p_i[r_i]
    L = tt.size
    n = _bucket(L)
    q, good = roots_flat(
        robot,
        _padded(tips[tt], n),
        _padded(psi_k[k_i], n),
        _padded(ll.astype(np.int32), n),
        _padded(x[tt, ll, pp], n),
        _padded(xr[tt, ll, pp], n),
        _padded(d0[r_i, k_i], n),
        _padded(d1[r_i, k_i], n),
        dec=dec,
        limited=limited,
    )
    q, good = np.asarray(q)[:L], np.asarray(good)[:L]
    w, omega, valid = measure_blocks(robot, q, good)
    q_full = np.where(valid[:, None], np.asarray(robot.rest_configuration()), np.nan)
    q_full[:, list(dec.active)] = np.where(valid[:, None], q, np.nan)
    primary = w[:, 0] if objective is None else np.asarray(objective.primary(jnp.asarray(w)))
    primary = np.where(np.isnan(primary), -np.inf, primary)
    # the best per (tip, angle): sort by value, keep the last per cell
    cell = tt * K + k_i
    order = np.lexsort((primary, cell))
    last = np.ones(L, bool)
    last[:-1] = cell[order][1:] != cell[order][:-1]
    pick = order[last]
    pick = pick[primary[pick] > -np.inf]
    out_w = np.full((T * K, m), np.nan)
    out_om = np.full((T * K, m), np.nan)
    out_q = np.full((T * K, N), np.nan)
    branch = np.full(T * K, -1, np.int32)
    out_w[cell[pick]] = w[pick]
    out_om[cell[pick]] = omega[pick]
    out_q[cell[pick]] = q_full[pick]
    branch[cell[pick]] = ll[pick]
    valid = branch >= 0
    return (
        out_w.reshape(T, K, m),
        out_om.reshape(T, K, m),
        valid.reshape(T, K),
        branch.reshape(T, K),
        out_q.reshape(T, K, N),
    )


def within_limits_mod_2pi(
    robot: Robot, dec: fj.Decomposition, lower: ArrayLike, upper: ArrayLike, q: ArrayLike
) -> np.ndarray:
    """(T,) bool: the active joints of configurations q (T, N) inside [lower, upper] (N,),
    a revolute joint's angle modulo 2 pi (NumPy; NaN rows are False)."""
    idx = list(dec.active)
    qa = np.asarray(q)[:, idx]
    lo, hi = np.asarray(lower)[idx], np.asarray(upper)[idx]
    cands = qa[..., None] + TWO_PI * np.array([0.0, -1.0, 1.0])
    inside = (cands >= lo[:, None]) & (cands <= hi[:, None])
    return np.all(np.any(inside, axis=-1), axis=-1)


def best_arm_angles(
    robot: Robot,
    dec: fj.Decomposition,
    tips: np.ndarray,
    *,
    limited: bool,
    objective: Objective,
    tie_tol: float,
    chunk: int,
    num_peaks: int = NUM_PEAKS,
    num_troughs: int = NUM_TROUGHS,
    on_chunk: Callable[[int], object] | None = None,
) -> dict:
    """Per-tip best, second and worst of tips (T, 3) m on the free-joint route: a dict of NumPy
    arrays named as the fields of :class:`racjax.redundancy.resolver.ArmAngleResult` (without
    the ``best_feasible_*`` and ``best_within_limits`` fields). ``limited``: the free joint's
    range and the other joints' arcs cut by ``robot.lower``/``robot.upper``. Chunks of
    ``chunk`` tips (the last padded), :func:`best_chunk` each; ``on_chunk(n)`` after each."""
    T = tips.shape[0]
    chunk = call_rows(T, chunk)
    parts, steps = [], []
    for s0 in range(0, max(T, 1), chunk):
        block = tips[s0 : s0 + chunk] if T else np.zeros((1, 3), robot.dtype)
        res = best_chunk(
            robot, jnp.asarray(pad_rows(block, chunk)), dec=dec, limited=limited,
            objective=objective, num_peaks=num_peaks, num_troughs=num_troughs,
        )  # fmt: skip
        n = min(chunk, T - s0) if T else 0
        steps.append(np.full(n, res.pop("steps"), np.int32))
        parts.append(jax.tree.map(lambda a, n=n: np.asarray(a)[:n], res))
        if on_chunk is not None:
            on_chunk(n)
    out = jax.tree.map(lambda *a: np.concatenate(a), *parts)
    nan = np.nan
    best_ok, second_ok, worst_ok = out["best_ok"], out["second_ok"], out["worst_ok"]
    b, s, w = out["best"], out["second"], out["worst"]
    primary = lambda m: np.asarray(objective.primary(jnp.asarray(m)))
    col = lambda ok: ok[:, None]
    fields = {
        "arm_angle": np.where(best_ok, b.psi, nan),
        "mode_measure": np.where(col(best_ok), b.measure, nan),
        "natural_frequency": np.where(col(best_ok), b.omega, nan),
        "q": np.where(col(best_ok), b.q, nan),
        "valid": best_ok,
        "converged": best_ok & out["converged"],
        "iterations": np.concatenate(steps),
        "second_arm_angle": np.where(second_ok, s.psi, nan),
        "second_mode_measure": np.where(col(second_ok), s.measure, nan),
        "second_valid": second_ok,
        "worst_arm_angle": np.where(worst_ok, w.psi, nan),
        "worst_measure": np.where(worst_ok, primary(w.measure), nan),
        "branch": np.where(best_ok, out["best_label"], -1).astype(np.int32),
        "overflow": out["overflow"],
    }
    fields["measure"] = primary(fields["mode_measure"])
    fields["second_measure"] = primary(fields["second_mode_measure"])
    fields["ambiguous"] = second_ok & np.asarray(
        ties(objective, jnp.asarray(fields["mode_measure"]),
             jnp.asarray(fields["second_mode_measure"]), tie_tol)
    )  # fmt: skip
    return fields
