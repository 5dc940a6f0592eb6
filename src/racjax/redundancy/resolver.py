"""Arm-angle redundancy resolution (eq. 23): the arm angle psi that maximises the RAC measure.

For each desired tip r_d the self-motion set of a shoulder-elbow arm is the circle of arm angles
psi (:mod:`racjax.ik.arm_angle`). :func:`best_arm_angle` finds, per tip,

* the best arm angle (the global maximum of the objective), its measure and configuration;
* the second robustness peak (the other local maximum: the paper's "second best configuration"
  to fall back on under joint limits) and whether the two are equal within ``tie_tol``
  (``ambiguous``: then either is right);
* the worst arm angle (global minimum);
* with joint limits: whether the best is feasible and the best feasible configuration.

Method, batched over tips (every step is a fused structure-of-arrays computation), in three
jitted stages:

1. Bracket and refine with the arm-angle search of :mod:`racjax.redundancy.search`: the
   objective on K equally spaced arm angles (``num_bracket``); the local maxima of that
   periodic sequence (the ``num_peaks`` highest) and its local minima (the ``num_troughs``
   lowest) are the candidates. Refinement: safeguarded Halley iteration for dF/dpsi = 0
   inside the bracket [psi_k - h, psi_k + h] around each, started at the vertex of the
   parabola through the three grid values, derivatives by nested ``jax.jvp`` (the worst is a
   maximum of -F). A candidate has converged after a step below ``xtol`` (rad). This stage
   runs ``fast_iter`` steps for the first ``SLOTS`` (4) candidates of each tip, as one fixed
   loop over (tips, slots).
2. Second pass: the candidates beyond the slots (tips with 3 or 4 peaks) and those not yet
   converged continue, flattened to one candidate per row, with early exit, until ``max_iter``
   steps. Stages 1-2 only change how the work is batched: every candidate gets the same
   iteration (the results agree to rounding; a test checks).
3. Selection of best / second among the refined peaks by the :mod:`racjax.rac.objectives` rule and
   of the worst among the troughs. Limits (:mod:`racjax.model.limits`): a configuration is feasible
   when either joint branch lies in the box. The best feasible configuration is the best of:
   the refined peaks that are feasible, the boundaries of the feasible arcs found on the
   bracket (located by bisection on the limit margin), and the best feasible bracket point.
   Feasible arcs narrower than the bracket spacing can be missed.

The measure comes from the kernel of the robot's route (:func:`racjax.batch.route.route_of`,
the ``method=`` option mapped by :meth:`racjax.batch.route.Route.kernel`): the fused kernel of
:mod:`racjax.batch.fast_kernel` (``method="fast"``, the default when it applies) or
:func:`racjax.arm_angle_ik` + :func:`racjax.modal_analysis` (``"generic"``), ``q`` then from
:func:`racjax.arm_angle_ik` (canonical branch); on general arms the multi-start branch tables
of :mod:`racjax.batch.general` (the stages above, the best branch at each arm angle) or the
free-joint route of :mod:`racjax.batch.free_joint` (its own search on each branch's curve).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from ..batch import fast_kernel as fk
from ..batch import free_joint as fjr
from ..batch import general as gen
from ..batch.arguments import count, tip_array, tolerance
from ..batch.chunks import call_rows, pad_rows
from ..batch.grid import evaluate
from ..batch.route import Kernel, route_of
from ..ik import free_joint as fj
from ..ik.arm_angle import angle_difference, arm_angle_ik, other_branch, wrap_arm_angle
from ..model.limits import JointLimits, LimitSpec, limit_margin, resolve_limits
from ..model.robot import Robot
from ..rac.objectives import Objective, ObjectiveKind, as_objective, select, ties
from ..util.progress import Progress
from .search import (
    SearchState,
    StencilObjective,
    largest,
    local_maxima,
    neighbours,
    refine,
    refine_samples,
    result,
    start,
)

TWO_PI = 2.0 * np.pi
#: candidate extrema per tip refined in the main pass (most tips have at most 2 peaks and 2
#: troughs; further candidates go to the second pass). Affects speed only, not results.
SLOTS = 4
#: candidates per call of the second pass (those not converged after ``fast_iter`` steps)
REPAIR_BATCH = 1024
#: default step tolerance of the refinement, rad (see ``xtol`` of :func:`best_arm_angle`)
XTOL = 1e-7


class ArmAngleResult(NamedTuple):
    """Per-tip result of :func:`best_arm_angle` (NumPy arrays; T tips, m modes, N joints).

    Angles in rad, in [0, 2 pi) (:func:`racjax.ik.arm_angle.wrap_arm_angle`); measures in m/N.
    NaN in a float field means "not there": the tip is not valid (unreachable or singular on
    the whole circle), for the ``second_*`` fields that the objective has a single peak, for
    ``best_feasible_*`` that no arm angle inside the joint limits was found.

    arm_angle, measure: (T,) best arm angle and its objective value (for m = 1 the RAC measure).
    mode_measure, natural_frequency: (T, m) per-mode measure and omega (rad/s) at the best.
    q: (T, N) best configuration, canonical branch, passive joints at equilibrium.
    valid: (T,) a valid (reachable, non-singular) arm angle exists.
    converged: (T,) the Newton refinement of the best met ``xtol``.
    iterations: (T,) refinement steps taken (the most over the refined peaks and the worst).
    second_arm_angle, second_measure, second_mode_measure: the other local maximum (T,), (T,),
        (T, m); NaN where the objective has a single peak ("no second peak").
    second_valid: (T,) a second peak exists.
    ambiguous: (T,) best and second are equal within ``tie_tol`` (either is right).
    worst_arm_angle, worst_measure: (T,) global minimum.
    best_within_limits: (T,) the best configuration is feasible (True without limits).
    best_feasible_arm_angle, best_feasible_measure: (T,) best feasible; equal to the best
        without limits; NaN where no feasible arm angle was found.
    best_feasible_q: (T, N) its configuration (on a joint branch inside the limits).
    best_feasible_valid: (T,) a feasible arm angle was found.
    branch: (T,) int, the IK branch of ``q``: on the general route's free-joint IK the label
        ``2 e + s`` (e = 0 / 1 for the elbow solution + / - acos, s = 0 / 1 for the shoulder
        solution + / - gamma, :data:`racjax.ik.free_joint.BRANCH_NAMES`; stable, physical),
        on its multi-start route the branch slot (:mod:`racjax.batch.general`); 0 on the
        analytic routes' canonical branch; -1 where not valid.
    """

    arm_angle: np.ndarray
    measure: np.ndarray
    mode_measure: np.ndarray
    natural_frequency: np.ndarray
    q: np.ndarray
    valid: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    second_arm_angle: np.ndarray
    second_measure: np.ndarray
    second_mode_measure: np.ndarray
    second_valid: np.ndarray
    ambiguous: np.ndarray
    worst_arm_angle: np.ndarray
    worst_measure: np.ndarray
    best_within_limits: np.ndarray
    best_feasible_arm_angle: np.ndarray
    best_feasible_measure: np.ndarray
    best_feasible_q: np.ndarray
    best_feasible_valid: np.ndarray
    branch: np.ndarray


# ------------------------------------------------------------------------------------------
# the measure at per-tip arm angles


class Measure(NamedTuple):
    """The measure an arm-angle search evaluates (hashable: a static argument of the jitted
    stages): ``kernel``, :attr:`~racjax.batch.route.Kernel.FAST`, ``GENERIC`` or ``MULTISTART``
    (the free-joint route has its own search, :mod:`racjax.batch.free_joint`); ``in_limits``:
    on the multi-start route, only the branches inside ``robot.lower``/``robot.upper`` (the
    search for the best feasible configuration)."""

    kernel: Kernel
    in_limits: bool = False


def _measure_context(robot: Robot, tips: jax.Array, measure: Measure):
    """What the measure at arm angles of these tips needs: a pytree with a leading tip axis
    (per-tip coefficients of the fused kernel, the branch tables of the multi-start route, or
    the tips themselves for the generic route), so that ``jax.tree.map(lambda a: a[rows],
    ctx)`` selects tips."""
    if measure.kernel is Kernel.MULTISTART:
        return gen.tables(robot, tips)
    return fk.tip_coefficients(robot, tips) if measure.kernel is Kernel.FAST else tips


def _measure(robot: Robot, measure: Measure, ctx, psi: jax.Array):
    """Measure at per-tip arm angles psi (B, Q), or (1, Q) shared by all B tips of ``ctx``.

    Returns (w (B, Q, m) m/N, omega (B, Q, m) rad/s, good (B, Q)), NaN where not valid.
    """
    if measure.kernel is Kernel.FAST:
        return fk.psi_stage(ctx, jnp.cos(psi), jnp.sin(psi))
    if measure.kernel is Kernel.MULTISTART:
        return gen.measure_at(robot, ctx, psi, in_limits=measure.in_limits)
    psi = jnp.broadcast_to(psi, (ctx.shape[0], psi.shape[1]))
    per = jax.vmap(jax.vmap(evaluate, in_axes=(None, None, 0)), in_axes=(None, 0, 0))
    return per(robot, ctx, psi)


def measure_function(robot: Robot, tips: jax.Array, kernel: Kernel):
    """The measure at per-tip arm angles, the function every arm-angle search evaluates.

    tips: (B, 3) m, world frame; kernel: :attr:`~racjax.batch.route.Kernel.FAST` (fused
    kernel, per-tip coefficients computed here once), ``GENERIC``
    (:func:`racjax.batch.grid.evaluate`) or ``MULTISTART`` (the best branch of
    :mod:`racjax.batch.general`), e.g. ``route_of(robot).kernel()``. Returns psi (B, Q) rad
    (or (1, Q) shared by all tips) -> (w (B, Q, m) m/N, omega (B, Q, m) rad/s, good (B, Q)
    bool), NaN where not valid; each entry depends on its own psi only (elementwise in psi:
    nested ``jax.jvp`` gives the per-entry derivatives).
    """
    measure = Measure(kernel)
    ctx = _measure_context(robot, tips, measure)
    return lambda psi: _measure(robot, measure, ctx, psi)


def _feasibility(robot: Robot, limits: JointLimits, tips: jax.Array, psi: jax.Array):
    """Limit margin (B, Q) (best of the two joint branches) and the feasible branch's q."""
    ik = jax.vmap(
        jax.vmap(lambda tip, p: arm_angle_ik(robot, tip, p)[0], in_axes=(None, 0)), in_axes=(0, 0)
    )
    q = ik(tips, jnp.broadcast_to(psi, (tips.shape[0], psi.shape[1])))
    q_other = jax.vmap(jax.vmap(lambda x: other_branch(robot, x)))(q)
    m1, m2 = limit_margin(limits, q), limit_margin(limits, q_other)
    margin = jnp.maximum(m1, m2)
    q_feasible = jnp.where((m1 >= m2)[..., None], q, q_other)
    return jnp.where(jnp.isnan(margin), -jnp.inf, margin), q_feasible


def _take(x, idx):
    """x (B, Q, ...) at per-row index idx (B,) -> (B, ...)."""
    return jnp.take_along_axis(x, idx.reshape(idx.shape + (1,) * (x.ndim - 1)), axis=1)[:, 0]


def _take_rows(x, idx):
    """x (B, K) at indices idx (B, Q) -> (B, Q)."""
    return jnp.take_along_axis(x, idx, axis=1)


@partial(jax.jit, static_argnames=("kernel", "mode", "num_iter"))
def refine_arm_angles(
    robot: Robot,
    tips: jax.Array,
    fm: jax.Array,
    f0: jax.Array,
    fp: jax.Array,
    centre: jax.Array,
    sign: jax.Array,
    h: float,
    *,
    kernel: Kernel,
    mode: int = 0,
    num_iter: int = 60,
) -> tuple[jax.Array, jax.Array]:
    """Sampled extrema of the measure of mode ``mode`` refined by the arm-angle search.

    For callers that sample w themselves (:func:`racjax.optimal_measure`'s sweep route, the
    paper reproduction): :func:`racjax.redundancy.search.refine_samples` on F = sign * w_mode,
    the measure of :func:`measure_function` (``kernel``). tips (B, 3) m; centre (B, S) rad,
    S sampled extrema per tip with spacing h (rad) to their neighbours; fm, f0, fp (B, S):
    sign * w at centre - h, centre, centre + h (f0 the largest of the three; not finite: not
    searched); sign (B, S) or broadcastable: +1 for a maximum of w, -1 for a minimum.
    ``num_iter``: most safeguarded Halley steps (step tolerance that of :func:`best_arm_angle`).

    Returns (psi (B, S) rad, not wrapped; w (B, S) m/N there), never worse than the sample.
    """
    w = measure_function(robot, tips, kernel)
    xtol = max(XTOL, float(np.sqrt(np.finfo(robot.dtype).eps)))
    r = refine_samples(
        lambda psi: sign * w(psi)[0][..., mode], fm, f0, fp, centre, h, xtol=xtol, num_iter=num_iter
    )
    return r.x, sign * r.f


# ------------------------------------------------------------------------------------------
# the three stages of best_arm_angle (module docstring): bracket + refine, repair, select


def _bracket_grid(K: int, dtype):
    """Spacing h (rad) and the K bracket angles -pi + h k, (1, K): shared by all tips."""
    h = TWO_PI / K
    return h, (-jnp.pi + h * jnp.arange(K, dtype=dtype))[None, :]


def _objective_of(objective: Objective, robot: Robot, measure: Measure, ctx, sign):
    """F(psi) = sign * objective(measure(psi)), arrays (B, C).

    On the multi-start route F carries its stencil derivatives (:class:`StencilObjective`):
    each refinement step evaluates the 7 points of :func:`racjax.batch.general.stencil_measure`
    once for F', F'' and F''' together, where nested ``jax.jvp`` of
    :func:`racjax.batch.general.measure_at` (the same stencils) would evaluate them per level.
    """
    value = lambda psi: sign * objective.primary(_measure(robot, measure, ctx, psi)[0])
    if measure.kernel is Kernel.MULTISTART:
        in_limits = measure.in_limits
        points = lambda psi: (
            sign * objective.primary(gen.stencil_measure(robot, ctx, psi, in_limits)[0])
        )
        return StencilObjective(value, points, gen.stencil_derivative)
    return value


class Bracketed(NamedTuple):
    """Stage 1's result for B tips and C = P + NW candidates (P peaks then NW troughs), device
    arrays: what stages 2 and 3 need.

    ctx: the measure's per-tip context (:func:`_measure_context`); search: the refinement
    state (B, C); active: (B, C) the candidate exists; sign: (1, C) +1 for a peak, -1 for a
    trough; centre: (B, C) its bracket angle, rad; f0: (B, C) sign * objective there;
    w_c (B, C, m) m/N, om_c (B, C, m) rad/s, good_c (B, C): the measure at the bracket angle;
    f_grid: (B, K) the objective on the bracket (-inf where not valid).
    """

    ctx: Any
    search: SearchState
    active: jax.Array
    sign: jax.Array
    centre: jax.Array
    f0: jax.Array
    w_c: jax.Array
    om_c: jax.Array
    good_c: jax.Array
    f_grid: jax.Array


@partial(
    jax.jit,
    static_argnames=(
        "measure",
        "num_bracket",
        "num_peaks",
        "num_troughs",
        "objective",
        "xtol",
        "num_iter",
        "num_slots",
    ),
)
def _bracket_and_refine(
    robot: Robot,
    tips: jax.Array,
    *,
    measure: Measure,
    num_bracket: int,
    num_peaks: int,
    num_troughs: int,
    objective: Objective,
    xtol: float,
    num_iter: int,
    num_slots: int,
) -> Bracketed:
    """Stage 1: bracket on K arm angles, candidates (P peaks then NW troughs, C = P + NW per
    tip), ``num_iter`` fixed refinement steps for up to ``num_slots`` of them per tip."""
    dtype = robot.dtype
    K, P, NW = num_bracket, min(num_peaks, num_bracket), min(num_troughs, num_bracket)
    ctx = _measure_context(robot, tips, measure)
    h, grid = _bracket_grid(K, dtype)
    w_grid, om_grid, good_grid = _measure(robot, measure, ctx, grid)
    f_grid = objective.primary(w_grid)
    f_grid = jnp.where(jnp.isnan(f_grid), -jnp.inf, f_grid)
    is_peak = local_maxima(f_grid)
    peak_val, peak_idx = largest(jnp.where(is_peak, f_grid, -jnp.inf), P)
    # minima of the valid samples (-f = +inf at invalid ones: their neighbours are no minima)
    is_trough = local_maxima(-f_grid) & (f_grid > -jnp.inf)
    trough_val, trough_idx = largest(jnp.where(is_trough, -f_grid, -jnp.inf), NW)
    idx = jnp.concatenate([peak_idx, trough_idx], axis=1)  # (B, C)
    active = jnp.concatenate([peak_val, trough_val], axis=1) > -jnp.inf
    sign = jnp.concatenate([jnp.ones(P, dtype), -jnp.ones(NW, dtype)])[None, :]
    fm, f0, fp = (sign * f for f in neighbours(f_grid, idx))
    centre = grid[0][idx]
    search = start(fm, f0, fp, centre, h, done=~active)
    # The first S active candidates of each tip are refined in S slots (a fixed loop over
    # (B, S)); the others (tips with more than S extrema: few) are left to stage 2.
    S = min(num_slots, P + NW)
    count = jnp.sum(active, axis=1)
    rank = jnp.cumsum(active, axis=1) - 1
    slot = jnp.stack([jnp.argmax(active & (rank == k), axis=1) for k in range(S)], 1)
    used = jnp.arange(S)[None, :] < count[:, None]
    sub = SearchState(*(jnp.take_along_axis(a, slot, axis=1) for a in search))
    sub = sub._replace(done=sub.done | ~used)
    slot_sign = jnp.take_along_axis(jnp.broadcast_to(sign, active.shape), slot, axis=1)
    sub = refine(_objective_of(objective, robot, measure, ctx, slot_sign), sub, xtol, num_iter)
    rows = jnp.arange(tips.shape[0])[:, None]
    dest = jnp.where(used, slot, P + NW)  # out of range: dropped
    search = SearchState(*(a.at[rows, dest].set(b, mode="drop") for a, b in zip(search, sub)))
    take = lambda a: jnp.take_along_axis(a, idx[..., None], axis=1)
    return Bracketed(
        ctx=ctx,
        search=search,
        active=active,
        sign=sign,
        centre=centre,
        f0=f0,
        w_c=take(w_grid),
        om_c=take(om_grid),
        good_c=_take_rows(good_grid, idx),
        f_grid=f_grid,
    )


@partial(jax.jit, static_argnames=("measure", "objective", "xtol"))
def _continue_refinement(
    robot: Robot,
    ctx,
    search: SearchState,
    sign,
    rows,
    cols,
    num_iter,
    *,
    measure: Measure,
    objective: Objective,
    xtol: float,
) -> SearchState:
    """Stage 2: up to ``num_iter`` (traced) more steps (early exit) for the candidates
    (rows, cols) (n,) of ``search`` (B, C), one candidate per row; returns the updated (B, C)
    state. Repeated (row, col) pairs (padding) are allowed: they compute the same values."""
    sub_ctx = jax.tree.map(lambda a: a[rows], ctx)
    sub = SearchState(*(a[rows, cols][:, None] for a in search))
    F = _objective_of(objective, robot, measure, sub_ctx, sign[0, cols][:, None])
    sub = refine(F, sub, xtol, num_iter, early_exit=True)
    return SearchState(*(a.at[rows, cols].set(b[:, 0]) for a, b in zip(search, sub)))


def _repair(
    robot: Robot,
    stage: Bracketed,
    *,
    measure: Measure,
    objective: Objective,
    xtol: float,
    num_iter: int,
) -> Bracketed:
    """Candidates not converged in stage 1 (those beyond the slots, and slow ones: bisection
    fallbacks mostly) get up to ``num_iter`` more steps, flattened to one candidate per row, in
    rounds of growing step budgets (4, 8, 16, ...), so that the long tail of slow candidates
    does not hold up the many that need a few steps."""
    search = stage.search
    budget = 4
    while num_iter > 0:
        rows, cols = np.nonzero(np.asarray(stage.active & ~search.done))
        if rows.size == 0:
            break
        steps = min(budget, num_iter)
        for r0 in range(0, rows.size, REPAIR_BATCH):
            # two shapes (padded by repeating entries), so two compilations serve every call:
            # the later rounds hold few candidates
            n = min(REPAIR_BATCH, rows.size - r0)
            size = REPAIR_BATCH // 8 if n <= REPAIR_BATCH // 8 else REPAIR_BATCH
            r = np.resize(rows[r0 : r0 + n], size)
            c = np.resize(cols[r0 : r0 + n], size)
            search = _continue_refinement(
                robot,
                stage.ctx,
                search,
                stage.sign,
                r,
                c,
                np.int32(steps),
                measure=measure,
                objective=objective,
                xtol=xtol,
            )
        num_iter -= steps
        budget *= 2
    return stage._replace(search=search)


class Feasible(NamedTuple):
    """The best configuration inside the joint limits, per tip (the ``best_within_limits`` and
    ``best_feasible_*`` fields of :class:`ArmAngleResult`): within_limits (T,) the best is
    feasible; arm_angle (T,) rad; measure (T,) m/N; q (T, N) rad; valid (T,)."""

    within_limits: Any
    arm_angle: Any
    measure: Any
    q: Any
    valid: Any


#: the fields of :class:`ArmAngleResult` that do not depend on joint limits
UNLIMITED_FIELDS = tuple(
    f for f in ArmAngleResult._fields if f != "best_within_limits" and "feasible" not in f
)


def _with_feasible(fields, feasible: Feasible) -> ArmAngleResult:
    """The :class:`ArmAngleResult` of the unlimited fields (a mapping by name, extra entries
    ignored) and the limits' :class:`Feasible` part."""
    return ArmAngleResult(
        **{name: fields[name] for name in UNLIMITED_FIELDS},
        best_within_limits=feasible.within_limits,
        best_feasible_arm_angle=feasible.arm_angle,
        best_feasible_measure=feasible.measure,
        best_feasible_q=feasible.q,
        best_feasible_valid=feasible.valid,
    )


def _unlimited(fields, ones) -> Feasible:
    """The :class:`Feasible` part without limits: the best itself (``ones``: all True)."""
    return Feasible(ones, fields["arm_angle"], fields["measure"], fields["q"], fields["valid"])


@partial(
    jax.jit,
    static_argnames=(
        "measure",
        "num_peaks",
        "objective",
        "tie_tol",
        "num_boundaries",
        "num_bracket",
    ),
)
def _select(
    robot: Robot,
    tips: jax.Array,
    stage: Bracketed,
    lower,
    upper,
    *,
    measure: Measure,
    num_bracket: int,
    num_peaks: int,
    objective: Objective,
    tie_tol: float,
    num_boundaries: int,
) -> ArmAngleResult:
    """Stage 3: the refined candidates -> best, second, worst (and best feasible): an
    :class:`ArmAngleResult` of device arrays."""
    dtype = robot.dtype
    B, K = tips.shape[0], num_bracket
    P = min(num_peaks, K)
    ctx, s, active, sign = stage.ctx, stage.search, stage.active, stage.sign
    centre, f0 = stage.centre, stage.f0
    # the last iterate, or the best point the search saw where F is not defined there
    x, _ = result(s, sign * objective.primary(_measure(robot, measure, ctx, s.x)[0]))
    w_ref, om_ref, good_ref = _measure(robot, measure, ctx, x)
    f_ref = sign * objective.primary(w_ref)
    # Keep the bracket point if the refinement did not improve on it (never worse than the grid).
    better = jnp.isfinite(f_ref) & (f_ref >= f0)
    x = jnp.where(better, x, centre)
    f_ref = jnp.where(better, f_ref, f0)
    w_ref = jnp.where(better[..., None], w_ref, stage.w_c)
    om_ref = jnp.where(better[..., None], om_ref, stage.om_c)
    good_ref = jnp.where(better, good_ref, stage.good_c)
    conv = s.done & active
    psi = wrap_arm_angle(x)
    peak_ok, trough_ok = active[:, :P], active[:, P:]
    # Peaks: drop refined duplicates (two bracket maxima that converged to the same point).
    pk_psi, pk_w, pk_ok = psi[:, :P], w_ref[:, :P], peak_ok & good_ref[:, :P]
    for a in range(1, P):
        for b in range(a):
            same = jnp.abs(angle_difference(pk_psi[:, a] - pk_psi[:, b])) < 1e-6
            pk_ok = pk_ok.at[:, a].set(pk_ok[:, a] & ~(same & pk_ok[:, b]))
    i_best = select(objective, pk_w, pk_ok)
    tr_ok = trough_ok & good_ref[:, P:]
    i_worst = jnp.argmax(jnp.where(tr_ok, f_ref[:, P:], -jnp.inf), axis=1)
    worst_ok = _take(tr_ok, i_worst)
    best_ok = _take(pk_ok, i_best)
    rest_ok = pk_ok & (jnp.arange(P)[None, :] != i_best[:, None])
    i_second = select(objective, pk_w, rest_ok)
    second_ok = _take(rest_ok, i_second)
    nan = jnp.asarray(jnp.nan, dtype)
    w_best, w_second = _take(pk_w, i_best), _take(pk_w, i_second)
    out = {
        "arm_angle": jnp.where(best_ok, _take(pk_psi, i_best), nan),
        "mode_measure": jnp.where(best_ok[:, None], w_best, nan),
        "natural_frequency": jnp.where(best_ok[:, None], _take(om_ref[:, :P], i_best), nan),
        "valid": best_ok,
        "iterations": jnp.max(s.iterations, axis=1),
        "converged": best_ok & _take(conv[:, :P] & better[:, :P], i_best),
        "second_arm_angle": jnp.where(second_ok, _take(pk_psi, i_second), nan),
        "second_mode_measure": jnp.where(second_ok[:, None], w_second, nan),
        "second_valid": second_ok,
        "ambiguous": second_ok & ties(objective, w_best, w_second, tie_tol),
        "worst_arm_angle": jnp.where(worst_ok, _take(psi[:, P:], i_worst), nan),
        "worst_measure": jnp.where(worst_ok, -_take(f_ref[:, P:], i_worst), nan),
    }
    out["measure"] = objective.primary(out["mode_measure"])
    out["second_measure"] = objective.primary(out["second_mode_measure"])
    psi_best = jnp.where(best_ok, out["arm_angle"], 0.0)
    if measure.kernel is Kernel.MULTISTART:
        q_best, branch = gen.q_at(robot, ctx, psi_best, in_limits=measure.in_limits)
    else:
        q_best = jax.vmap(lambda tip, p: arm_angle_ik(robot, tip, p)[0])(tips, psi_best)
        branch = jnp.zeros(B, jnp.int32)
    out["q"] = jnp.where(best_ok[:, None], q_best, nan)
    out["branch"] = jnp.where(best_ok, branch, -1)
    if lower is None:
        return _with_feasible(out, _unlimited(out, jnp.ones(B, bool)))
    limits = JointLimits(lower, upper)
    h, grid = _bracket_grid(K, dtype)
    f_grid = stage.f_grid
    # Candidates: refined peaks, arc boundaries, the best feasible bracket point.
    marg_pk, q_pk = _feasibility(robot, limits, tips, pk_psi)
    marg_grid, _ = _feasibility(robot, limits, tips, grid)
    feas_grid = marg_grid >= 0
    change = feas_grid != jnp.roll(feas_grid, -1, axis=1)  # between k and k + 1
    score = jnp.maximum(f_grid, jnp.roll(f_grid, -1, axis=1))
    _, bidx = largest(jnp.where(change, score, -jnp.inf), min(num_boundaries, K))
    b_ok = _take_rows(change, bidx)
    a_lo = grid[0][bidx]
    inside_lo = _take_rows(feas_grid, bidx)  # the feasible end is lo (else hi = lo + h)

    def bisect(_, ab):
        a, b = ab
        mid = 0.5 * (a + b)
        mf = _feasibility(robot, limits, tips, mid)[0] >= 0
        keep_a = mf == inside_lo  # mid on the same side as lo: move lo
        return jnp.where(keep_a, mid, a), jnp.where(keep_a, b, mid)

    lo_b, hi_b = jax.lax.fori_loop(0, 40, bisect, (a_lo, a_lo + h))
    b_psi = wrap_arm_angle(jnp.where(inside_lo, lo_b, hi_b))  # the feasible end
    marg_b, q_b = _feasibility(robot, limits, tips, b_psi)
    w_b, _, good_b = _measure(robot, measure, ctx, b_psi)
    g_idx = jnp.argmax(jnp.where(feas_grid, f_grid, -jnp.inf), axis=1)[:, None]
    g_psi = grid[0][g_idx]
    marg_g, q_g = _feasibility(robot, limits, tips, g_psi)
    w_g, _, good_g = _measure(robot, measure, ctx, g_psi)
    cand_psi = jnp.concatenate([pk_psi, b_psi, wrap_arm_angle(g_psi)], axis=1)
    cand_w = jnp.concatenate([pk_w, w_b, w_g], axis=1)
    cand_q = jnp.concatenate([q_pk, q_b, q_g], axis=1)
    cand_ok = jnp.concatenate(
        [pk_ok & (marg_pk >= 0), b_ok & good_b & (marg_b >= 0), good_g & (marg_g >= 0)], axis=1
    )
    i_f = select(objective, cand_w, cand_ok)
    f_ok = _take(cand_ok, i_f)
    feasible = Feasible(
        within_limits=best_ok & _take(marg_pk >= 0, i_best),
        arm_angle=jnp.where(f_ok, _take(cand_psi, i_f), nan),
        measure=jnp.where(f_ok, objective.primary(_take(cand_w, i_f)), nan),
        q=jnp.where(f_ok[:, None], _take(cand_q, i_f), nan),
        valid=f_ok,
    )
    return _with_feasible(out, feasible)


@dataclass(frozen=True)
class SearchOptions:
    """The validated settings of one :func:`best_arm_angle` call (its arguments of the same
    names, counts as ints and tolerances as floats), passed on to the route that runs it."""

    num_bracket: int
    num_peaks: int
    num_troughs: int
    objective: Objective
    tie_tol: float
    xtol: float
    fast_iter: int
    max_iter: int
    num_boundaries: int
    chunk: int
    progress: bool


def best_arm_angle(
    robot: Robot,
    tips: ArrayLike,
    *,
    num_bracket: int = 24,
    num_peaks: int = 4,
    num_troughs: int = 4,
    objective: Objective | ObjectiveKind | None = None,
    limits: LimitSpec = None,
    tie_tol: float = 1e-12,
    xtol: float = XTOL,
    fast_iter: int = 3,
    max_iter: int = 60,
    num_boundaries: int = 4,
    chunk: int = 8192,
    method: str = "auto",
    progress: bool = False,
) -> ArmAngleResult:
    """Best, second-best and worst arm angle per tip, refined by Newton steps (eq. 23).

    Args:
        robot: a model with an arm-angle IK (``robot.arm_joints``, or a general four-joint
            arm: :func:`racjax.batch.route.route_of`).
        tips: (T, 3) desired tip positions, world frame, m; (3,) for one tip (T = 1).
        num_bracket: K, arm angles of the coarse bracket (peaks closer than ~2 pi / K may
            merge). The counts (``num_bracket`` >= 3, ``num_peaks``, ``num_troughs``,
            ``chunk`` >= 1, ``fast_iter``, ``max_iter``, ``num_boundaries`` >= 0) must be
            integers, ``xtol`` finite and > 0, ``tie_tol`` finite and >= 0: anything else is
            a ValueError naming the argument (:mod:`racjax.batch.arguments`).
        num_peaks: local maxima of the bracket that are refined (>= 2 for a second peak; the
            measure has up to four peaks for tips above the shoulder).
        num_troughs: local minima of the bracket refined for the worst arm angle.
        objective: mode priority for m > 1 (:mod:`racjax.rac.objectives`; default lexicographic,
            lowest frequency first).
        limits: None, ``"urdf"``, ``"human"`` or (lower, upper) (N,) rad
            (:func:`racjax.model.limits.resolve_limits`).
        tie_tol: best and second peak within this (m/N) are flagged ``ambiguous``.
        xtol: a refinement step shorter than this (rad) ends the iteration (the error after
            it is far smaller: Halley steps converge cubically). At least sqrt(eps) of the
            robot's precision is used (3.5e-4 rad in float32, where F' at the root is rounding
            noise above 1e-7; float64 keeps the default).
        fast_iter: refinement steps of the main pass (a fixed loop over the first ``SLOTS``
            candidates of every tip).
        max_iter: most steps in all; the other candidates and those not converged after
            ``fast_iter`` continue (flattened to one per row, early exit) up to this.
        num_boundaries: feasible-arc boundaries refined per tip (with limits).
        chunk: tips per jitted call (the last chunk is padded).
        method: the measure route (:data:`racjax.batch.route.METHODS`, mapped by
            :meth:`racjax.batch.route.Route.kernel` with ``search=True``): ``"auto"``,
            ``"fast"``, ``"generic"``, ``"general"`` (on a general arm the free-joint route
            where the arm has the decomposition, else the multi-start one), ``"free-joint"``
            or ``"general-multistart"``. On the general routes the measure at each arm angle
            is that of the best IK branch (default objective), ``branch`` says which, and with
            limits the best feasible configuration comes from a second search over the
            branches inside the limits only.
        progress: a :class:`racjax.util.progress.Progress` bar on stderr: "compiling" with the
            elapsed time until the first chunk is done, then tips, rate (tips/s of evaluation,
            compile time excluded) and ETA.

    Returns:
        :class:`ArmAngleResult` of NumPy arrays.

    Raises:
        ValueError: no arm-angle IK or a method that does not apply (saying why), a bad
            argument (naming it).
    """
    route = route_of(robot)
    kernel = route.kernel(method, search=True)
    tips = tip_array(tips, robot.dtype)  # the shape, before any work (ValueError naming it)
    xtol, tie_tol = tolerance(xtol, "xtol"), tolerance(tie_tol, "tie_tol", zero_ok=True)
    options = SearchOptions(
        num_bracket=count(num_bracket, "num_bracket", 3),
        num_peaks=count(num_peaks, "num_peaks", 1),
        num_troughs=count(num_troughs, "num_troughs", 1),
        objective=as_objective(objective),
        tie_tol=float(tie_tol),
        xtol=float(xtol),
        fast_iter=count(fast_iter, "fast_iter", 0),
        max_iter=count(max_iter, "max_iter", 0),
        num_boundaries=count(num_boundaries, "num_boundaries", 0),
        chunk=count(chunk, "chunk", 1),
        progress=bool(progress),
    )
    lim = resolve_limits(robot, limits)
    if kernel is Kernel.FREE_JOINT:
        assert route.decomposition is not None  # Route.kernel checked it
        return _free_joint_route(robot, route.decomposition, tips, lim, options)
    if kernel is Kernel.MULTISTART and lim is not None:
        return _general_with_limits(robot, tips, lim, options)
    return _search(robot, tips, lim, Measure(kernel), options)


def _search(
    robot: Robot, tips: np.ndarray, lim: JointLimits | None, measure: Measure, opt: SearchOptions
) -> ArmAngleResult:
    """best_arm_angle's three stages (module docstring) on tips (T, 3) m, chunk by chunk."""
    T = tips.shape[0]
    chunk = call_rows(T, opt.chunk)
    lower = None if lim is None else lim.lower
    upper = None if lim is None else lim.upper
    fast_iter = min(opt.fast_iter, opt.max_iter)
    xtol = max(opt.xtol, float(np.sqrt(np.finfo(robot.dtype).eps)))
    bracket = {"num_bracket": opt.num_bracket, "num_peaks": opt.num_peaks}
    objective = opt.objective

    def dispatch(block: np.ndarray):
        """Dispatch stage 1 of one chunk (asynchronous)."""
        n = block.shape[0]
        padded = jnp.asarray(pad_rows(block, chunk))
        stage = _bracket_and_refine(
            robot,
            padded,
            num_troughs=max(1, opt.num_troughs),
            num_iter=fast_iter,
            num_slots=SLOTS,
            measure=measure,
            objective=objective,
            xtol=xtol,
            **bracket,
        )
        return n, padded, stage

    def finish(n: int, block: jax.Array, stage: Bracketed) -> ArmAngleResult:
        """Stages 2 and 3 of one chunk; NumPy fields of its n tips."""
        stage = _repair(
            robot,
            stage,
            num_iter=opt.max_iter - fast_iter,
            measure=measure,
            objective=objective,
            xtol=xtol,
        )
        out = _select(
            robot,
            block,
            stage,
            lower,
            upper,
            measure=measure,
            objective=objective,
            tie_tol=opt.tie_tol,
            num_boundaries=opt.num_boundaries,
            **bracket,
        )
        return ArmAngleResult(*(np.asarray(v)[:n] for v in out))

    if T == 0:
        empty = finish(*dispatch(np.zeros((1, 3), robot.dtype)))
        return ArmAngleResult(*(v[:0] for v in empty))
    # One chunk ahead: stage 1 of chunk k + 1 runs while the host waits for chunk k.
    parts = []
    bar = Progress(T, "best_arm_angle", "tips", enabled=opt.progress)
    ahead = dispatch(tips[:chunk])
    for s0 in range(chunk, T + chunk, chunk):
        nxt = dispatch(tips[s0 : s0 + chunk]) if s0 < T else None
        parts.append(finish(*ahead))
        bar.update(len(parts[-1].valid))
        ahead = nxt
    bar.close()
    return ArmAngleResult(*(np.concatenate(field) for field in zip(*parts)))


def _free_joint_route(
    robot: Robot,
    dec: fj.Decomposition,
    tips: np.ndarray,
    lim: JointLimits | None,
    opt: SearchOptions,
) -> ArmAngleResult:
    """best_arm_angle on the free-joint route (:mod:`racjax.batch.free_joint`): the extrema of
    each branch label's own curve over a full turn of the free joint; with limits a second
    search over the free joint's limited range, the other joints' arcs cut at their limits,
    gives the best feasible configuration."""
    T = tips.shape[0]
    runs = 1 if lim is None else 2
    bar = Progress(T * runs, "best_arm_angle", "tips", enabled=opt.progress)
    search = partial(
        fjr.best_arm_angles,
        objective=opt.objective,
        tie_tol=opt.tie_tol,
        chunk=opt.chunk,
        num_peaks=max(fjr.NUM_PEAKS, opt.num_peaks),
        num_troughs=max(fjr.NUM_TROUGHS, opt.num_troughs),
        on_chunk=bar.update,
    )
    free = search(robot, dec, tips, limited=False)
    if lim is None:
        bar.close()
        return _with_feasible(free, _unlimited(free, np.ones(T, bool)))
    bounded_robot = robot.replace(lower=lim.lower, upper=lim.upper)
    bounded = search(bounded_robot, dec, tips, limited=True)
    bar.close()
    inside = fjr.within_limits_mod_2pi(robot, dec, lim.lower, lim.upper, free["q"])
    return _with_feasible(free, _unlimited(bounded, free["valid"] & inside))


def _general_with_limits(
    robot: Robot, tips: np.ndarray, lim: JointLimits, opt: SearchOptions
) -> ArmAngleResult:
    """best_arm_angle on the multi-start route with joint limits: the unlimited search for the
    best, second and worst, and a search restricted to the branches inside the limits for the
    best feasible configuration."""
    free = _search(robot, tips, None, Measure(Kernel.MULTISTART), opt)
    bounded_robot = robot.replace(lower=lim.lower, upper=lim.upper)
    bounded = _search(bounded_robot, tips, None, Measure(Kernel.MULTISTART, in_limits=True), opt)
    margin = np.asarray(limit_margin(lim, jnp.asarray(free.q)))
    return free._replace(
        best_within_limits=free.valid & (np.nan_to_num(margin, nan=-1.0) >= 0),
        best_feasible_arm_angle=bounded.arm_angle,
        best_feasible_measure=bounded.measure,
        best_feasible_q=bounded.q,
        best_feasible_valid=bounded.valid,
    )
