"""The general arm-angle route: measure at (tip, psi) for four-joint arms without a spherical
shoulder, best over the IK branches.

Per tip, a *branch table* is built once (:func:`tip_table`): the IK branches at the first of
``TABLE_SIZE`` equally spaced arm angles by multi-start (:func:`racjax.ik.general.find_branches`),
then followed around the circle by continuation (a few Levenberg-Marquardt steps per table
angle, each started from the previous angle's solution). A measure at any arm angle psi
(:func:`evaluate`) starts every branch from the table entry nearest to psi, takes
``REFINE_STEPS`` more steps, and evaluates the RAC measure (:func:`racjax.modal_analysis`) of
every converged branch; the result is the best branch under the objective (default
lexicographic, lowest-frequency mode first) and its index ``branch`` (the table slot; the
branches of a tip keep their index along the circle).

A branch that does not exist at the table's first arm angle (it appears only on an arc of the
circle) is not found; an arm angle where no branch converges is NaN (``valid`` False), as an
unreachable one. All functions are pure and single-tip; :func:`grid_chunk` is the one vmapped,
jitted program.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import DTypeLike

from ..ik import general as ik
from ..model.limits import JointLimits, limit_margin
from ..model.robot import Robot
from ..rac.measure import measure_from_factors
from ..rac.modal import modal_analysis
from ..rac.objectives import Objective, select
from . import soa

#: arm angles of the per-tip branch table (spacing 2 pi / TABLE_SIZE)
TABLE_SIZE = 24
#: fresh multi-start searches around the circle (every TABLE_SIZE / SEGMENTS table angles);
#: the entries between them by continuation, forward and backward (:func:`tip_table`)
SEGMENTS = 24
#: Levenberg-Marquardt steps of a fresh multi-start from each seed
SEED_STEPS = 30
#: Levenberg-Marquardt steps from one table angle to the next (continuation)
TABLE_STEPS = 8
#: steps from the nearest table entry to the requested arm angle
REFINE_STEPS = 6
#: branches kept per tip
MAX_BRANCHES = 6
TWO_PI = 2.0 * np.pi
#: the ranking of branches unless told otherwise (lexicographic, lowest frequency first)
DEFAULT_OBJECTIVE = Objective()


class BranchTable(NamedTuple):
    """Per-tip IK branches on the table angles ``psi_k = 2 pi k / TABLE_SIZE``.

    tip: (3,) m. q: (B, K, 4) active joints per branch and table angle (rad or m; NaN where not
    converged). ok: (B, K) converged.
    """

    tip: jax.Array
    q: jax.Array
    ok: jax.Array


def table_angles(dtype: DTypeLike = jnp.float64) -> jax.Array:
    """(TABLE_SIZE,) the table's arm angles, rad."""
    return jnp.arange(TABLE_SIZE, dtype=dtype) * (TWO_PI / TABLE_SIZE)


def _merge(robot: Robot, q, ok, q_new, found):
    """Put the solutions q_new (F, 4) (where ``found``) that are not yet among the slots
    q (B, 4) (where ``ok``) into the free slots, in order; returns the updated (q, ok)."""
    slots = jnp.arange(q.shape[0])
    for j in range(q_new.shape[0]):
        known = jnp.any(ok & ik.same_solution(robot, q, q_new[j][None]))
        free = ~ok
        put = found[j] & ~known & jnp.any(free)
        into = put & (slots == jnp.argmax(free))
        q = jnp.where(into[:, None], q_new[j][None], q)
        ok = ok | into
    return q, ok


def _fill_lap(robot: Robot, tip: jax.Array, q: jax.Array, order: np.ndarray, start: jax.Array):
    """One continuation lap over the table angles ``order`` (indices into the table), filling
    the empty entries of q (K, B, 4) (NaN) of every branch from its previous angle's solution
    (``start`` (B, 4), NaN where none); a filled entry equal to another branch's entry at that
    angle is dropped (the continuation jumped onto it). Returns the updated q."""
    dtype = robot.dtype
    psi_all = table_angles(dtype)

    def step(q_prev, k):
        have = ~jnp.isnan(q[k][:, 0])  # (B,) already in the table
        alive = ~jnp.isnan(q_prev[:, 0])
        sol, ok = jax.vmap(lambda s: ik.solve(robot, tip, psi_all[k], s, TABLE_STEPS))(
            jnp.where(alive[:, None], q_prev, 0.0)
        )
        ok = ok & alive & ~have
        others = jnp.where(have[:, None], q[k], jnp.nan)  # (B, 4) the entries found before
        dup = jnp.any(ik.same_solution(robot, sol[:, None, :], others[None, :, :]), axis=1)
        # two continued branches landing on one solution: keep the lower slot
        same = ik.same_solution(robot, sol[:, None, :], sol[None, :, :])
        earlier = jnp.arange(sol.shape[0])[None, :] < jnp.arange(sol.shape[0])[:, None]
        dup = dup | jnp.any(same & earlier & ok[None, :], axis=1)
        ok = ok & ~dup
        entry = jnp.where(have[:, None], q[k], jnp.where(ok[:, None], sol, jnp.nan))
        return entry, entry

    _, filled = jax.lax.scan(step, start, jnp.asarray(order))
    return q.at[jnp.asarray(order)].set(filled)


def tip_table(robot: Robot, tip: jax.Array, max_branches: int = MAX_BRANCHES) -> BranchTable:
    """The branch table of one tip (3,) m (module docstring).

    Lap 1 goes forward around the table angles, a fresh multi-start
    (:func:`racjax.ik.general.find_branches`) at every ``TABLE_SIZE / SEGMENTS``-th angle merged
    into the branch slots, continuation in between. Lap 2 (forward, from the last angle's
    solutions) and lap 3 (backward) fill the entries before a branch's first multi-start and
    across the circle's seam by continuation alone.
    """
    dtype = robot.dtype
    tip = jnp.asarray(tip, dtype)
    angles = table_angles(dtype).reshape(SEGMENTS, TABLE_SIZE // SEGMENTS)

    def follow(carry, psi):
        q_prev, alive = carry
        q, ok = jax.vmap(lambda s: ik.solve(robot, tip, psi, s, TABLE_STEPS))(
            jnp.where(alive[:, None], q_prev, 0.0)
        )
        ok = ok & alive
        # a branch lost at one angle restarts from its last good solution at the next
        return (jnp.where(ok[:, None], q, q_prev), alive), (jnp.where(ok[:, None], q, jnp.nan))

    def segment(carry, seg):
        (q, alive), first = follow(carry, seg[0])
        ok = ~jnp.isnan(first[:, 0])
        q_new, found = ik.find_branches(robot, tip, seg[0], max_branches, SEED_STEPS)
        first, ok = _merge(robot, jnp.where(ok[:, None], first, 0.0), ok, q_new, found)
        alive = alive | ok
        q = jnp.where(ok[:, None], first, q)
        carry, rest = jax.lax.scan(follow, (q, alive), seg[1:])
        return carry, jnp.concatenate([jnp.where(ok[:, None], first, jnp.nan)[None], rest])

    B = max_branches
    init = (jnp.zeros((B, 4), dtype), jnp.zeros(B, bool))
    _, q = jax.lax.scan(segment, init, angles)  # (SEGMENTS, K / SEGMENTS, B, 4)
    q = q.reshape(TABLE_SIZE, B, 4)
    if SEGMENTS < TABLE_SIZE:
        forward = np.arange(TABLE_SIZE)
        q = _fill_lap(robot, tip, q, forward, q[-1])
        q = _fill_lap(robot, tip, q, forward[::-1], q[0])
    q = jnp.swapaxes(q, 0, 1)  # (B, K, 4)
    return BranchTable(tip, q, ~jnp.isnan(q[..., 0]))


class BranchEvaluation(NamedTuple):
    """Every branch at one (tip, psi): q (B, N), measure (B, m) m/N, omega (B, m) rad/s,
    valid (B,) (converged and not singular; NaN fields where not)."""

    q: jax.Array
    measure: jax.Array
    omega: jax.Array
    valid: jax.Array


def solve_branches(robot: Robot, table: BranchTable, psi: jax.Array):
    """Every branch of a tip at arm angle psi () rad, solved from the nearest table entry:
    (q_active (B, 4) rad or m, converged (B,))."""
    dtype = robot.dtype
    psi = jnp.asarray(psi, dtype)
    x = jnp.mod(psi, TWO_PI) / (TWO_PI / TABLE_SIZE)
    near = jnp.round(x).astype(jnp.int32) % TABLE_SIZE
    other = jnp.where(jnp.round(x) > x, jnp.floor(x), jnp.ceil(x)).astype(jnp.int32) % TABLE_SIZE
    # each branch starts from the nearest table entry, or the other neighbour where that is empty
    near_ok = table.ok[:, near]
    start = jnp.where(near_ok[:, None], table.q[:, near], table.q[:, other])
    start_ok = near_ok | table.ok[:, other]
    start = jnp.where(start_ok[:, None], start, 0.0)
    qa, ok = jax.vmap(lambda s: ik.solve(robot, table.tip, psi, s, REFINE_STEPS))(start)
    return qa, ok & start_ok


def evaluate_branches(
    robot: Robot, table: BranchTable, psi: jax.Array, in_limits: bool = False
) -> BranchEvaluation:
    """All branches of a tip at arm angle psi () rad, started from the nearest table entry.

    ``in_limits``: a branch whose configuration is outside ``robot.lower``/``robot.upper``
    counts as not valid (the best branch is then the best feasible one).
    """
    qa, ok = solve_branches(robot, table, psi)
    return jax.vmap(lambda a, good: measure_solution(robot, a, good, in_limits))(qa, ok)


def measure_solution(
    robot: Robot, q_active: jax.Array, converged: jax.Array, in_limits: bool = False
) -> BranchEvaluation:
    """The RAC measure of one IK solution: active joints q_active (4,) rad or m, converged ()
    -> :class:`BranchEvaluation` fields without the branch axis (q (N,), measure (m,), omega
    (m,), valid ()); not valid (NaN fields) where not converged, singular, or with
    ``in_limits`` outside ``robot.lower``/``robot.upper``. The single-configuration reference
    of :func:`measure_solutions`."""
    dtype = robot.dtype
    q = ik.with_active(robot, jnp.where(converged, q_active, 0.0))
    modes = modal_analysis(robot, jnp.where(converged, q, robot.rest_configuration()))
    valid = converged & ~modes.singular
    if in_limits:
        valid = valid & (limit_margin(JointLimits(robot.lower, robot.upper), q) >= 0)
    nan = jnp.asarray(jnp.nan, dtype)
    return BranchEvaluation(
        jnp.where(valid, q, nan),
        jnp.where(valid, measure_from_factors(modes), nan),
        jnp.where(valid, modes.omega, nan),
        valid,
    )


def measure_solutions(
    robot: Robot, q_active: jax.Array, converged: jax.Array, in_limits: bool = False
) -> BranchEvaluation:
    """:func:`measure_solution` of a whole batch at once, q_active (..., 4), converged (...)
    -> :class:`BranchEvaluation` with leading axes (...), by the structure-of-arrays kernel
    (:func:`racjax.batch.soa.measure_batch`: equal to the reference to ~1e-14 of max|w|, the
    same valid mask, the reference's derivatives). Call it on the flat batch of every
    solution of a program, not under ``vmap`` (which would turn the kernel's chunked
    ``lax.map`` and its skipped singular test into per-lane work)."""
    lead = converged.shape
    qa = q_active.reshape(-1, 4)
    ok = converged.reshape(-1)
    res = soa.measure_batch(robot, jnp.where(ok[:, None], qa, 0.0), ok)
    q = jax.vmap(lambda a: ik.with_active(robot, a))(jnp.where(ok[:, None], qa, 0.0))
    valid = res.valid
    if in_limits:
        limits = JointLimits(robot.lower, robot.upper)
        valid = valid & (jax.vmap(lambda x: limit_margin(limits, x))(q) >= 0)
    nan = jnp.asarray(jnp.nan, robot.dtype)
    ev = BranchEvaluation(
        jnp.where(valid[:, None], q, nan),
        jnp.where(valid[:, None], res.w, nan),
        jnp.where(valid[:, None], res.omega, nan),
        valid,
    )
    return jax.tree_util.tree_map(lambda x: x.reshape(lead + x.shape[1:]), ev)


class Evaluation(NamedTuple):
    """The best branch at one (tip, psi): measure (m,), omega (m,), valid (), branch () int
    (-1 where not valid), q (N,)."""

    measure: jax.Array
    omega: jax.Array
    valid: jax.Array
    branch: jax.Array
    q: jax.Array


def best_branch(objective: Objective, ev: BranchEvaluation) -> Evaluation:
    """The best of the branches of ``ev`` under ``objective`` (NaN and branch -1 if none)."""
    i = select(objective, ev.measure, ev.valid)
    ok = ev.valid[i]
    return Evaluation(ev.measure[i], ev.omega[i], ok, jnp.where(ok, i, -1), ev.q[i])


def evaluate(
    robot: Robot,
    table: BranchTable,
    psi: jax.Array,
    objective: Objective = DEFAULT_OBJECTIVE,
    in_limits: bool = False,
) -> Evaluation:
    """Best branch at arm angle psi () rad for a tip's table (:func:`evaluate_branches`)."""
    return best_branch(objective, evaluate_branches(robot, table, psi, in_limits))


def search_parameters() -> dict:
    """JSON-able parameters of the branch search and refinement (a map's job identity)."""
    return {
        "table_size": TABLE_SIZE,
        "segments": SEGMENTS,
        "table_steps": TABLE_STEPS,
        "refine_steps": REFINE_STEPS,
        "max_branches": MAX_BRANCHES,
        "seeds": len(ik.SEEDS),
        "seed_steps": SEED_STEPS,
        "tip_tol": ik.TIP_TOL,
        "same_branch_tol": ik.SAME_BRANCH_TOL,
    }


@partial(jax.jit, static_argnames=("objective",))
def grid_chunk(
    robot: Robot, tips: jax.Array, arm_angles: jax.Array, objective: Objective = DEFAULT_OBJECTIVE
) -> Evaluation:
    """tips (T, 3) x arm_angles (K,) -> :class:`Evaluation` with leading axes (T, K)."""

    def per_tip(tip):
        table = tip_table(robot, tip)
        return jax.vmap(lambda p: solve_branches(robot, table, p))(arm_angles)

    qa, ok = jax.vmap(per_tip)(tips)  # (T, K, B, 4), (T, K, B)
    ev = measure_solutions(robot, qa, ok)  # one flat batch through the SoA kernel
    return jax.vmap(jax.vmap(partial(best_branch, objective)))(ev)


def evaluate_grid(robot: Robot, tips: jax.Array, arm_angles: jax.Array) -> Evaluation:
    """Traceable :func:`grid_chunk` (default objective): tips (T, 3) x arm_angles (K,) ->
    :class:`Evaluation` with leading axes (T, K)."""
    return grid_chunk(robot, tips, arm_angles)


@jax.jit
def tables(robot: Robot, tips: jax.Array) -> BranchTable:
    """Branch tables of tips (B, 3), leading axis B."""
    return jax.vmap(lambda t: tip_table(robot, t))(tips)


#: step (rad) of the 7-point central differences that give the psi-derivatives of the measure
FD_STEP = 1e-3
#: Levenberg-Marquardt steps from the solution at psi to a stencil point psi + j FD_STEP
#: (Newton-like that close: 1e-3 rad -> 1e-7 -> 1e-14 m)
STENCIL_STEPS = 3
_OFFSETS = np.arange(-3, 4)
#: 7-point central stencils (offsets -3..3) of the first, second and third derivatives
_STENCILS = (
    np.array([-1.0, 9.0, -45.0, 0.0, 45.0, -9.0, 1.0]) / 60.0,
    np.array([2.0, -27.0, 270.0, -490.0, 270.0, -27.0, 2.0]) / 180.0,
    np.array([1.0, -8.0, 13.0, 0.0, -13.0, 8.0, -1.0]) / 8.0,
)


def _plain_measure(robot: Robot, tables_: BranchTable, psi: jax.Array, in_limits: bool = False):
    """(w (B, Q, m), omega (B, Q, m)) of the best branch at per-tip arm angles psi (B, Q)."""
    one = lambda tb, x: evaluate(robot, tb, x, in_limits=in_limits)[:2]
    return jax.vmap(jax.vmap(one, in_axes=(None, 0)))(tables_, psi)


def _stencil_one(robot: Robot, table: BranchTable, psi: jax.Array, in_limits: bool):
    """(w (7, m), omega (7, m)) of one tip: every branch at psi, then the best one at the six
    offsets, each from its solution at psi (:data:`STENCIL_STEPS` steps)."""
    ev = evaluate_branches(robot, table, psi, in_limits)
    best = best_branch(DEFAULT_OBJECTIVE, ev)
    active = jnp.asarray(ik._structure(robot)[0])
    start = jnp.where(best.valid, best.q[active], 0.0)
    offsets = jnp.asarray(_OFFSETS[_OFFSETS != 0] * FD_STEP, robot.dtype)

    def at(o):
        qa, ok = ik.solve(robot, table.tip, psi + o, start, STENCIL_STEPS)
        return measure_solution(robot, qa, ok & best.valid, in_limits)

    side = jax.vmap(at)(offsets)
    w = jnp.concatenate([side.measure[:3], best.measure[None], side.measure[3:]])
    om = jnp.concatenate([side.omega[:3], best.omega[None], side.omega[3:]])
    return w, om


def stencil_measure(robot: Robot, tables_: BranchTable, psi: jax.Array, in_limits: bool = False):
    """(w, omega), each (7, B, Q, m): the measure at ``psi + j FD_STEP``, j = -3..3, for per-tip
    arm angles psi (B, Q) (index 3 is psi itself, the best branch there): the points of the
    stencils of :func:`stencil_derivative`.

    The six offset points are on the branch that is best at psi, solved from its solution at
    psi (:data:`STENCIL_STEPS` Newton-like steps for 1e-3 rad), not the best of every branch:
    where no other branch overtakes within 3 ``FD_STEP`` this is the same measure at a sixth of
    the cost; where one does (a kink of the best-branch measure, whose derivatives do not exist
    there) the derivatives are the current branch's, one-sided, which is what the safeguarded
    search's bracket update needs.
    """
    one = lambda tb, x: _stencil_one(robot, tb, x, in_limits)
    w, om = jax.vmap(jax.vmap(one, in_axes=(None, 0)))(tables_, psi)  # (B, Q, 7, m)
    return jnp.moveaxis(w, 2, 0), jnp.moveaxis(om, 2, 0)


def stencil_derivative(values: jax.Array, order: int) -> jax.Array:
    """The ``order``-th psi-derivative (1, 2 or 3; 0: the value) from the 7 stencil values
    (7, ...) of :func:`stencil_measure` (or of any function of them taken pointwise)."""
    if order == 0:
        return values[3]
    c = jnp.asarray(_STENCILS[order - 1] / FD_STEP**order, values.dtype)
    return jnp.tensordot(c, values, 1)


def measure_at(robot: Robot, tables_: BranchTable, psi: jax.Array, in_limits: bool = False):
    """Measure at per-tip arm angles psi (B, Q) (or (1, Q) shared) for tables with leading axis
    B: (w (B, Q, m), omega (B, Q, m), valid (B, Q)), best branch under the default objective.

    Derivatives with respect to psi (``jax.jvp``, nested up to three times) are 7-point central
    differences with step :data:`FD_STEP` on the branch that is best at psi
    (:func:`stencil_measure`), not derivatives through the Newton iterations (whose
    forward-mode programs take many minutes to compile). Errors, relative to the measure's
    scale: ~1e-13 (first derivative), ~1e-10 (second), ~1e-7 (third); the fourth and higher
    are zero. The resolver takes all three from one :func:`stencil_measure` instead
    (:class:`racjax.redundancy.search.StencilObjective`).
    """
    psi = jnp.broadcast_to(psi, (tables_.tip.shape[0], psi.shape[1]))
    plain = partial(_plain_measure, robot, tables_, in_limits=in_limits)

    def derivative(order):
        def values(p):
            w, om = stencil_measure(robot, tables_, p, in_limits)
            return stencil_derivative(w, order), stencil_derivative(om, order)

        return values

    d1, d2, d3 = (jax.custom_jvp(derivative(k)) for k in (1, 2, 3))
    smooth = jax.custom_jvp(plain)

    def chain(f, df):
        def rule(primals, tangents):
            (p,), (dp,) = primals, tangents
            return f(p), tuple(x * dp[..., None] for x in df(p))

        return rule

    zero = lambda p: tuple(jnp.zeros_like(x) for x in d3(p))
    smooth.defjvp(chain(smooth, d1))
    d1.defjvp(chain(d1, d2))
    d2.defjvp(chain(d2, d3))
    d3.defjvp(chain(d3, zero))
    w, om = smooth(psi)
    return w, om, ~jnp.isnan(w[..., 0])


def q_at(
    robot: Robot, tables_: BranchTable, psi: jax.Array, in_limits: bool = False
) -> tuple[jax.Array, jax.Array]:
    """(q (B, N), branch (B,)) of the best branch at per-tip arm angles psi (B,)."""
    ev = jax.vmap(lambda tb, p: evaluate(robot, tb, p, in_limits=in_limits))(tables_, psi)
    return ev.q, ev.branch
