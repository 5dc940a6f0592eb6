"""General redundancy resolution (eq. 23) for any redundant chain: projected gradient ascent.

Maximise the objective f(q) = objective(w(q)) (:mod:`racjax.rac.objectives`, RAC measure of
:func:`racjax.rac_measure`, gradient from ``jax.grad``) over the self-motion set
{q : r(q) = r_d} inside box joint limits. Only the active joints move; the passive joints stay
at their equilibrium (the linearisation point of the paper, section II).

:func:`resolve_redundancy` runs several starts per tip and returns the best converged one
under the objective's ranking. It solves all (tip, start) pairs with the batched engine of
:mod:`racjax.redundancy.projected_batch` (a work queue of lanes; its module docstring gives
the iteration): each start is first returned onto its tip by Gauss-Newton steps, then the
ascent direction is the gradient projected onto the null space of the tip Jacobian of the free
joints (an active set at the box bounds), with projected Newton steps (``step="newton"``, the
default) or Barzilai-Borwein gradient steps (``step="gradient"``) inside a trust radius, each
trial returned onto the tip and accepted only if it increases f, so the result is never worse
than its start.
"""

from __future__ import annotations

from typing import Literal, NamedTuple, TypeAlias

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from ..model.limits import JointLimits, LimitSpec, resolve_limits
from ..model.robot import Robot
from ..rac.objectives import Objective, ObjectiveKind, as_objective
from .projected_batch import DEFAULT_LANES, solve_batch

#: Gauss-Newton steps that bring each start onto its tip before the ascent
START_RETURN_ITERS = 60
#: the ``step`` choices of :func:`resolve_redundancy`
Step: TypeAlias = Literal["newton", "gradient"]
STEPS: tuple[Step, ...] = ("newton", "gradient")


class RedundancyResult(NamedTuple):
    """Result of :func:`resolve_redundancy` (NumPy arrays; T tips, S starts, N joints, m modes).

    q: (T, N) best configuration, rad (passive joints at equilibrium).
    measure: (T,) objective value there; mode_measure: (T, m) per-mode RAC measure, m/N.
    converged: (T,) projected gradient below ``gtol``, or (batched engine) the objective at
        its global maximum 0, a RAC, to ``RAC_RTOL`` of its start's value
        (:data:`racjax.redundancy.projected_batch.RAC_RTOL`), with the tip on target.
    iterations: (T,) ascent iterations of the chosen start.
    residual: (T,) |r(q) - r_d|, m.
    projected_gradient: (T,) |d| at q (stationarity measure, m/N/rad).
    start_measure: (T,) objective at the chosen start after its return onto the target.
    start: (T,) index of the chosen start.
    all_q, all_measure, all_converged, all_iterations: (T, S, N), (T, S), (T, S), (T, S)
    every start's result.
    """

    q: np.ndarray
    measure: np.ndarray
    mode_measure: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    residual: np.ndarray
    projected_gradient: np.ndarray
    start_measure: np.ndarray
    start: np.ndarray
    all_q: np.ndarray
    all_measure: np.ndarray
    all_converged: np.ndarray
    all_iterations: np.ndarray


def resolve_redundancy(
    robot: Robot,
    tip: ArrayLike,
    q0: ArrayLike,
    *,
    objective: Objective | ObjectiveKind | None = None,
    limits: LimitSpec = None,
    gtol: float = 1e-10,
    residual_tol: float = 1e-10,
    max_iter: int = 500,
    return_iters: int = 6,
    max_backtracks: int = 30,
    armijo: float = 1e-4,
    step: Step = "newton",
    lanes: int | None = None,
) -> RedundancyResult:
    """Most robust configuration on the self-motion set of each tip, by projected gradient.

    Args:
        robot: any model (no arm-angle IK needed); redundancy n - 3 >= 1.
        tip: (3,) or (T, 3) desired tip positions, world frame, m.
        q0: start configurations (N,), (S, N) shared by all tips, or (T, S, N), rad; their
            passive entries are ignored (held at equilibrium). Each start is first returned
            onto its tip by :data:`START_RETURN_ITERS` Gauss-Newton steps (starts that do not
            reach it stay unconverged).
        objective: mode priority (:mod:`racjax.rac.objectives`; default lexicographic).
        limits: None, "urdf", "human" or (lower, upper) (N,) rad: box for the active joints.
        gtol: stationarity tolerance on the projected-gradient norm, m/N/rad.
        residual_tol: accepted tip error, m.
        max_iter, return_iters, max_backtracks, armijo: iteration controls
            (:mod:`racjax.redundancy.projected_batch`).
        step: "newton" (default) or "gradient": the batched engine of
            :mod:`racjax.redundancy.projected_batch` with projected Newton or Barzilai-Borwein
            gradient steps.
        lanes: problems in flight in the batched engine (default
            :data:`~racjax.redundancy.projected_batch.DEFAULT_LANES`, at most T x S).

    Returns:
        :class:`RedundancyResult` (the best start per tip, and every start's result).
    """
    objective = as_objective(objective)
    dtype = robot.dtype
    if np.ndim(tip) not in (1, 2) or np.shape(tip)[-1] != 3:
        raise ValueError(f"tip must have shape (3,) or (T, 3), got {np.shape(tip)}")
    tips = np.asarray(tip, dtype).reshape(-1, 3)
    T, N = tips.shape[0], robot.num_joints
    q0 = np.asarray(q0, dtype)
    if q0.shape[-1:] != (N,) or q0.ndim > 3:
        raise ValueError(
            f"q0 must have shape (N,), (S, N) or (T, S, N) with N = {N}, got {q0.shape}"
        )
    if q0.ndim == 1:
        q0 = q0[None]
    if q0.ndim == 2:
        q0 = np.broadcast_to(q0, (T,) + q0.shape)
    if q0.shape[0] != T:
        raise ValueError(f"q0 has starts for {q0.shape[0]} tips, tip has {T}")
    if len(robot.active_index) < 4:
        raise ValueError(
            f"robot {robot.name!r} has {len(robot.active_index)} active joints: "
            "no redundancy for a 3-D tip"
        )
    lim = resolve_limits(robot, limits)
    if lim is None:
        lim = JointLimits(jnp.full(N, -jnp.inf, dtype), jnp.full(N, jnp.inf, dtype))
    if step not in STEPS:
        raise ValueError(f"step must be one of {STEPS}, got {step!r}")
    if lanes is not None and not (isinstance(lanes, int) and lanes >= 1):
        raise ValueError(f"lanes must be a positive integer, got {lanes!r}")
    arrays = (
        jnp.asarray(tips),
        jnp.asarray(q0),
        lim.lower,
        lim.upper,
        jnp.asarray(gtol, dtype),
        jnp.asarray(residual_tol, dtype),
        jnp.asarray(armijo, dtype),
    )
    budget = {
        "max_iter": int(max_iter),
        "return_iters": int(return_iters),
        "max_backtracks": int(max_backtracks),
    }
    out = solve_batch(
        robot,
        *arrays,
        objective=objective,
        newton=step == "newton",
        lanes=min(int(lanes or DEFAULT_LANES), T * q0.shape[1]),
        start_return_iters=START_RETURN_ITERS,
        **budget,
    )
    return RedundancyResult(*(np.asarray(x) for x in out))


def arm_angle_starts(robot: Robot, tips: ArrayLike, num_starts: int) -> np.ndarray:
    """(T, S, N) starts at S equally spaced arm angles (robots with an arm-angle IK)."""
    from ..ik.arm_angle import arm_angle_ik

    psi = -np.pi + 2 * np.pi * (np.arange(num_starts) + 0.5) / num_starts
    ik = jax.vmap(jax.vmap(lambda t, p: arm_angle_ik(robot, t, p)[0], (None, 0)), (0, None))
    q = np.asarray(
        ik(jnp.asarray(np.asarray(tips, robot.dtype).reshape(-1, 3)), jnp.asarray(psi, robot.dtype))
    )
    return np.where(np.isnan(q), np.asarray(robot.rest_configuration())[None, None], q)


def random_starts(
    robot: Robot, num_tips: int, num_starts: int, seed: int = 0, limits: LimitSpec = None
) -> np.ndarray:
    """(T, S, N) random active angles (uniform in the limits, else in [-pi, pi])."""
    rng = np.random.default_rng(seed)
    lim = resolve_limits(robot, limits)
    lo = (
        np.full(robot.num_joints, -np.pi)
        if lim is None
        else np.maximum(np.asarray(lim.lower), -np.pi)
    )
    hi = (
        np.full(robot.num_joints, np.pi)
        if lim is None
        else np.minimum(np.asarray(lim.upper), np.pi)
    )
    q = rng.uniform(lo, hi, size=(num_tips, num_starts, robot.num_joints))
    p = list(robot.passive_index)
    q[..., p] = np.asarray(robot.equilibrium)
    return q
