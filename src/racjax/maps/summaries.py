"""Per-tile summaries of a workspace map: the reductions and the evaluators that produce them.

* arm-angle sweep: the kernel of :func:`racjax.measure_on_grid` over (T tips, K arm angles)
  reduced to the best / worst arm angle per tip (:func:`summarise_chunk`, whose jnp core
  :func:`reduce_arm_angles` is fused with the kernel and the IK of the best configuration into
  one XLA program, :func:`_summarise_tile`, so only per-tip results reach the host);
* projected gradient (robots without an arm-angle IK): :func:`racjax.resolve_redundancy` from
  S seeded starts per tip (:func:`summarise_projected`).

:func:`tile_evaluator` and :func:`projected_tile_evaluator` turn a tile's padded tips into a
``fetch`` callable (the runner's writer thread calls it, so the device keeps computing the next
tile meanwhile). Every tile is padded to one shape (:func:`pad_rows`) so one compilation serves
all tiles. The summaries' fields, and how the file stores them, are declared once in
:mod:`racjax.maps.mapfile` (:class:`~racjax.maps.mapfile.ChunkSummary`,
:class:`~racjax.maps.mapfile.ProjectedSummary`).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import TypeVar

import jax
import jax.numpy as jnp
import numpy as np

from ..batch import general as bg
from ..batch.chunks import call_rows
from ..batch.fast_kernel import fast_chunk
from ..batch.grid import GridResult, generic_chunk, measure_on_grid
from ..batch.route import Kernel, route_of
from ..ik.arm_angle import arm_angle_ik
from ..model.robot import Robot
from ..rac.modal import modal_analysis
from .job import ProjectedJob
from .mapfile import ChunkSummary, ProjectedSummary

#: a tile's per-tip fields (:mod:`racjax.maps.mapfile` declares them and how they are stored)
Summary = ChunkSummary | ProjectedSummary
#: what a tile evaluator's ``fetch()`` returns: (summary of P rows, measure (P, K, m) or None)
Fetch = Callable[[], tuple[Summary, "np.ndarray | None"]]


def padded_tips(tile_tips: int, chunk: int) -> int:
    """Tips per kernel call P >= ``tile_tips``: the fixed ``chunk`` for tiles of more than half
    a chunk (every large grid with the same K and chunk shares one compilation, also across
    runs through the persistent cache), else :func:`racjax.batch.chunks.call_rows`: the next
    power of two (small grids stay cheap)."""
    if 2 * tile_tips > chunk:
        return max(tile_tips, chunk)
    return call_rows(tile_tips, chunk)


_S = TypeVar("_S", ChunkSummary, ProjectedSummary)


def on_host(summary: _S) -> _S:
    """``summary`` with every field as a numpy array (the fields a job does not make stay
    None)."""
    return summary._replace(
        **{k: np.asarray(v) for k, v in summary._asdict().items() if v is not None}
    )


# -- arm-angle sweep ----------------------------------------------------------------------------
def _at(x: jax.Array, i: jax.Array) -> jax.Array:
    """x[t, i[t]] for x (T, K) or (T, K, ...) and indices i (T,)."""
    idx = i.reshape(i.shape + (1,) * (x.ndim - 1))
    return jnp.take_along_axis(x, idx, axis=1)[:, 0]


def _best_and_worst(measure: jax.Array, valid: jax.Array):
    """The map's best / worst rule on (T, K) samples: the highest / lowest mode-0 measure over
    the valid angles, first on ties. measure (T, K, m), valid (T, K) -> (ib (T,), iw (T,),
    reachable (T,) bool: some angle valid)."""
    w0 = measure[..., 0]
    ok = valid & ~jnp.isnan(w0)
    best_score = jnp.where(ok, w0, -jnp.inf)
    ib = jnp.argmax(best_score, axis=1)  # first maximum, as numpy
    iw = jnp.argmin(jnp.where(ok, w0, jnp.inf), axis=1)
    reachable = _at(best_score, ib) > -jnp.inf  # argmax lands on a valid angle when one exists
    return ib, iw, reachable


def reduce_arm_angles(
    robot: Robot,
    tips: jax.Array,
    arm_angles: jax.Array,
    measure: jax.Array,
    omega: jax.Array,
    valid: jax.Array,
) -> ChunkSummary:
    """Pure-jnp core of :func:`summarise_chunk` (jit-able, fused into the mapper's kernel).

    Args: tips (T, 3) m; arm_angles (K,) rad; measure, omega (T, K, m); valid (T, K) bool.
    Returns a :class:`racjax.maps.mapfile.ChunkSummary` of jax arrays (its seven fields of
    every map; shapes as documented there).
    """
    ib, iw, reachable = _best_and_worst(measure, valid)
    w0 = measure[..., 0]
    nan = jnp.asarray(jnp.nan, measure.dtype)
    psi_best = jnp.where(reachable, arm_angles[ib], jnp.nan)
    q, _ = jax.vmap(arm_angle_ik, in_axes=(None, 0, 0))(
        robot, tips.astype(robot.dtype), jnp.where(reachable, psi_best, 0.0).astype(robot.dtype)
    )
    return ChunkSummary(
        best_arm_angle=psi_best,
        best_measure=jnp.where(reachable, _at(w0, ib), nan),
        worst_arm_angle=jnp.where(reachable, arm_angles[iw], jnp.nan),
        worst_measure=jnp.where(reachable, _at(w0, iw), nan),
        best_joint_angles=jnp.where(reachable[:, None], q, jnp.nan),
        best_natural_frequency=jnp.where(reachable[:, None], _at(omega, ib), nan),
        reachable=reachable.astype(jnp.uint8),
    )


_reduce_jit = jax.jit(reduce_arm_angles)


@jax.jit
def _reduce_general_jit(robot, tips, arm_angles, measure, omega, valid):
    """:func:`reduce_general` from a GridResult's arrays (the reference route: a custom kernel
    or --refine): the best configuration and branch from the general route's branch tables at
    the best arm angle (the tables are deterministic, so this is the sweep's own q)."""
    T = tips.shape[0]
    ib, _, reachable = _best_and_worst(measure, valid)
    psi = jnp.where(reachable, arm_angles[ib], 0.0).astype(robot.dtype)
    q, branch = bg.q_at(robot, bg.tables(robot, tips), psi)
    ev = bg.Evaluation(
        measure,
        omega,
        valid,
        jnp.broadcast_to(branch[:, None], (T, arm_angles.shape[0])),
        jnp.broadcast_to(q[:, None, :], (T, arm_angles.shape[0], q.shape[-1])),
    )
    return reduce_general(tips, arm_angles, ev)


def reduce_general(tips: jax.Array, arm_angles: jax.Array, ev: bg.Evaluation) -> ChunkSummary:
    """:func:`reduce_arm_angles` for the general route: ``ev`` is
    :func:`racjax.batch.general.grid_chunk`'s (T, K) evaluation (the best branch per (tip,
    psi), with its q and branch index), so the best configuration is ``ev.q`` at the best angle,
    no second IK (the general IK's solution of the best branch, not a closed form), and
    ``best_branch`` (T,) its branch index (float; NaN where not reachable). Same best/worst
    rule: highest/lowest mode-0 measure, first on ties."""
    ib, iw, reachable = _best_and_worst(ev.measure, ev.valid)
    w0 = ev.measure[..., 0]
    dtype = ev.measure.dtype
    nan = jnp.asarray(jnp.nan, dtype)
    return ChunkSummary(
        best_arm_angle=jnp.where(reachable, arm_angles[ib], jnp.nan),
        best_measure=jnp.where(reachable, _at(w0, ib), nan),
        worst_arm_angle=jnp.where(reachable, arm_angles[iw], jnp.nan),
        worst_measure=jnp.where(reachable, _at(w0, iw), nan),
        best_joint_angles=jnp.where(reachable[:, None], _at(ev.q, ib), nan),
        best_natural_frequency=jnp.where(reachable[:, None], _at(ev.omega, ib), nan),
        reachable=reachable.astype(jnp.uint8),
        best_branch=jnp.where(reachable, _at(ev.branch, ib).astype(dtype), nan),
    )


def summarise_chunk(
    robot: Robot, tips: np.ndarray, arm_angles: np.ndarray, result: GridResult
) -> ChunkSummary:
    """Reduce a chunk of (T tips, K arm angles) to the best / worst arm angle per tip.

    Args:
        robot: the mapped robot (for the IK of the best configuration).
        tips: (T, 3) m; arm_angles: (K,) rad.
        result: :class:`racjax.GridResult` of ``measure_on_grid(robot, tips, arm_angles)``.

    Returns:
        :class:`racjax.maps.mapfile.ChunkSummary` of numpy arrays (with ``best_branch`` on a
        general four-joint arm).

    "Best" is the highest mode-0 measure over the valid angles, "worst" the lowest (ties: the
    first angle). The one place to extend with other objectives (:func:`reduce_arm_angles`,
    which the mapper fuses with the kernel: see :func:`_summarise_tile`).
    """
    reduce = _reduce_general_jit if route_of(robot).kind.general else _reduce_jit
    out = reduce(
        robot,
        jnp.asarray(tips, robot.dtype),
        jnp.asarray(np.asarray(arm_angles, np.float64)),
        jnp.asarray(result.measure),
        jnp.asarray(result.omega),
        jnp.asarray(result.valid, bool),
    )
    return on_host(out)


@partial(jax.jit, static_argnames=("kernel", "store_all"))
def _summarise_tile(
    robot: Robot,
    tips: jax.Array,
    arm_angles: jax.Array,
    cos_psi: jax.Array,
    sin_psi: jax.Array,
    kernel: Kernel,
    store_all: bool,
):
    """Kernel + :func:`reduce_arm_angles` in one XLA program for one padded tile.

    tips (P, 3) m; arm_angles, cos_psi, sin_psi (K,) (cos/sin computed on the host exactly as
    :func:`racjax.batch.grid.measure_chunks` does, so the values equal ``measure_on_grid``'s).
    Returns (ChunkSummary of (P, ...) arrays, measure (P, K, m) if ``store_all`` else None):
    only per-tip results leave the device unless the full measure is stored.
    """
    if kernel is Kernel.MULTISTART:
        ev = bg.evaluate_grid(robot, tips, arm_angles.astype(robot.dtype))
        return reduce_general(tips, arm_angles, ev), (ev.measure if store_all else None)
    if kernel is Kernel.FAST:
        w, om, ok = fast_chunk(robot, tips, cos_psi, sin_psi)
    else:
        w, om, ok = generic_chunk(robot, tips, arm_angles.astype(robot.dtype))
    return reduce_arm_angles(robot, tips, arm_angles, w, om, ok), (w if store_all else None)


# -- projected gradient -----------------------------------------------------------------------
_omega_batch = jax.jit(jax.vmap(lambda robot, q: modal_analysis(robot, q).omega, in_axes=(None, 0)))


def summarise_projected(
    robot: Robot, tips: np.ndarray, starts: np.ndarray, job: ProjectedJob
) -> ProjectedSummary:
    """:func:`racjax.resolve_redundancy` of tips (T, 3) m from the shared starts (S, N) rad, as
    ``job`` configures it (objective, ``job.solver``), reduced to the map's per-tip fields
    (:class:`racjax.maps.mapfile.ProjectedSummary`, numpy arrays; ``reachable``: converged with
    tip residual <= ``job.solver.reach_tol``).

    All T x S (tip, start) problems run in one compiled program (the batched engine of
    :mod:`racjax.redundancy.projected_batch`, projected Newton steps); the runner pads every
    tile to one T with :func:`pad_rows`, so a job compiles it once (persistent cache after)."""
    from ..redundancy.projected import resolve_redundancy

    solver = job.solver
    res = resolve_redundancy(
        robot,
        tips,
        starts,
        objective=job.objective,
        gtol=solver.gtol,
        residual_tol=solver.residual_tol,
        max_iter=solver.max_iter,
    )
    ok = res.converged & (res.residual <= solver.reach_tol) & np.isfinite(res.measure)
    omega = np.asarray(_omega_batch(robot, jnp.asarray(res.q, robot.dtype)))
    return ProjectedSummary(
        best_measure=np.where(ok, res.measure, np.nan),
        best_joint_angles=np.where(ok[:, None], res.q, np.nan),
        best_natural_frequency=np.where(ok[:, None], omega, np.nan),
        reachable=ok.astype(np.uint8),
        converged=res.converged.astype(np.uint8),
        tip_residual=res.residual,
        projected_gradient_norm=res.projected_gradient,
    )


def tile_evaluator(
    robot: Robot,
    angles: np.ndarray,
    padded: int,
    store_all: bool,
    summarise: Callable[..., Summary] | None = None,
    kernel: Callable[..., GridResult] | None = None,
) -> Callable[[np.ndarray], Fetch]:
    """``evaluate(tips (P, 3)) -> fetch``; ``fetch()`` gives (summary, measure or None) as
    numpy arrays of P rows.

    Fused route (default): :func:`_summarise_tile`, dispatched asynchronously, so the call
    returns at once and ``fetch`` (in the writer thread) waits for the device; only per-tip
    results (plus the (P, K, m) measure with ``store_all``) are copied to the host.
    Reference route, taken when a ``summarise`` other than :func:`summarise_chunk` is given
    (same signature; e.g. --refine's post-processing of the chunk's GridResult) or a
    ``kernel`` (a ``measure_on_grid``-compatible function; tests pass a stub): ``kernel`` then
    ``summarise`` in the writer thread. Both routes give the same numbers with the default
    reduction: the same kernel, cos/sin of the arm angles and reduction (tests/test_map_fused.py).
    """
    if kernel is not None or (summarise is not None and summarise is not summarise_chunk):
        summarise = summarise or summarise_chunk
        kernel = kernel or measure_on_grid

        def reference(tips: np.ndarray) -> Fetch:
            result = kernel(robot, tips, angles, chunk=padded)
            return lambda: (
                summarise(robot, tips, angles, result),
                np.asarray(result.measure) if store_all else None,
            )

        return reference
    sweep = route_of(robot).kernel()  # a map's measure: the multi-start route on general arms
    dtype = robot.dtype
    psi = np.asarray(angles, np.float64)
    args = (jnp.asarray(psi), jnp.asarray(np.cos(psi), dtype), jnp.asarray(np.sin(psi), dtype))

    def fused(tips: np.ndarray) -> Fetch:
        summary, measure = _summarise_tile(
            robot, jnp.asarray(tips, dtype), *args, kernel=sweep, store_all=store_all
        )
        return lambda: (on_host(summary), None if measure is None else np.asarray(measure))

    return fused


def projected_tile_evaluator(robot: Robot, job: ProjectedJob) -> Callable[[np.ndarray], Fetch]:
    """``evaluate(tips (P, 3)) -> fetch`` for projected-gradient maps: every tip starts from the
    same S seeded starts, so a tip's result does not depend on the tiling (resume-safe)."""
    from ..redundancy.projected import random_starts

    starts = random_starts(robot, 1, job.starts, seed=job.seed)[0]

    def evaluate(tips: np.ndarray) -> Fetch:
        summary = summarise_projected(robot, tips, starts, job)
        return lambda: (summary, None)

    return evaluate
