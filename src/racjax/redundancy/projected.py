"""General redundancy resolution (eq. 23) for any redundant chain: projected gradient ascent.

Maximise the objective f(q) = objective(w(q)) (:mod:`racjax.rac.objectives`, RAC measure of
:func:`racjax.rac_measure`, gradient from ``jax.grad``) over the self-motion set
{q : r(q) = r_d} inside box joint limits. Only the active joints move; the passive joints stay
at their equilibrium (the linearisation point of the paper, section II).

One iteration, all in ``jax.lax`` loops (jit- and vmap-able):

1. g = grad_{q_a} f; the search direction is its projection onto the null space of the tip
   Jacobian of the *free* joints, d = (I - J_f^+ J_f) g_f. A joint at a bound whose component of
   d points outward is fixed (active set, re-projected twice), so d is the projected gradient of
   the bound-constrained problem and |d| its stationarity measure.
2. Trial q + alpha d, clipped to the box, then Gauss-Newton return onto r(q) = r_d
   (dq = J_f^+ (r_d - r(q)), clipped, ``return_iters`` steps).
3. Armijo test on the returned point, f(trial) >= f(q) + c alpha |d|^2 with a tip residual
   below ``residual_tol``; otherwise alpha is halved (``max_backtracks``). The first alpha is
   the Barzilai-Borwein estimate from the previous step.
4. Stop when |d| <= ``gtol`` (converged) or after ``max_iter`` iterations, or when no step is
   accepted.

Every accepted step increases f, so the result is never worse than its start (after the start
has been returned onto the tip constraint). :func:`resolve_redundancy` runs several starts per
tip and returns the best converged one under the objective's ranking. By default it solves all
(tip, start) pairs with the batched engine of :mod:`racjax.redundancy.projected_batch` (a work
queue of lanes, projected Newton steps, a trust radius instead of the line search); the loop
described above is ``step="gradient-loop"`` (the earlier route, kept for comparison).
"""

from __future__ import annotations

from functools import partial
from typing import Literal, NamedTuple, TypeAlias

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from ..model.limits import JointLimits, LimitSpec, resolve_limits
from ..model.robot import Robot
from ..rac.measure import rac_measure
from ..rac.modal import run_after
from ..rac.objectives import Objective, ObjectiveKind, as_objective, select
from ..rbd.kinematics import tip_jacobian, tip_position
from .projected_batch import DEFAULT_LANES, solve_batch

#: Gauss-Newton steps that bring each start onto its tip before the ascent
START_RETURN_ITERS = 60
#: the ``step`` choices of :func:`resolve_redundancy`
Step: TypeAlias = Literal["newton", "gradient", "gradient-loop"]
STEPS: tuple[Step, ...] = ("newton", "gradient", "gradient-loop")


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


def _pinv_rows(J: jax.Array, free: jax.Array) -> jax.Array:
    """J_f^+ (n, 3) for the free columns of J (3, n) (fixed columns zeroed), damped 1e-14."""
    Jf = J * free[None, :]
    A = Jf @ Jf.T + 1e-14 * jnp.eye(3, dtype=J.dtype)
    return Jf.T @ jnp.linalg.solve(A, jnp.eye(3, dtype=J.dtype))


def _single(
    robot: Robot,
    objective: Objective,
    tip,
    q0,
    lower,
    upper,
    gtol,
    residual_tol,
    max_iter,
    return_iters,
    max_backtracks,
    armijo,
):
    a_idx = jnp.asarray(robot.active_index)
    q_rest = robot.rest_configuration()
    lo, hi = lower[a_idx], upper[a_idx]

    def full(qa):
        return q_rest.at[a_idx].set(qa)

    def f_modes(qa):
        return rac_measure(robot, full(qa))

    def f(qa):
        val = objective.primary(f_modes(qa))
        return jnp.where(jnp.isnan(val), -jnp.inf, val)

    def jac(qa):
        return tip_jacobian(robot, full(qa))[:, a_idx]

    def residual(qa):
        return tip - tip_position(robot, full(qa))

    def gn_return(qa, free, iters=return_iters):
        def step(_, x):
            P = _pinv_rows(jac(x), free)
            dq = P @ residual(x)
            # Far from the target (a start), limit the step to 0.5 rad: plain Gauss-Newton
            # overshoots there; near it the full step is taken (quadratic convergence).
            dq = dq * jnp.minimum(1.0, 0.5 / jnp.maximum(jnp.linalg.norm(dq), 1e-300))
            return jnp.clip(x + dq, lo, hi)

        return jax.lax.fori_loop(0, iters, step, qa)

    def direction(qa):
        g = jax.grad(lambda x: objective.primary(f_modes(x)))(qa)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        # run_after: the projection's LAPACK solves run after the gradient's (jaxlib CPU
        # deadlock of independent batched LAPACK calls, see racjax.rac.modal.run_after); g is never
        # NaN here, so the values are unchanged.
        J = run_after(jac(qa), g)
        free = jnp.ones_like(qa, dtype=bool)
        at_lo, at_hi = qa <= lo, qa >= hi
        d = g
        for _ in range(3):  # active set: fix joints at a bound that d pushes outward
            P = _pinv_rows(J, free)
            d = (g - P @ (J @ (g * free))) * free
            free = free & ~((at_lo & (d < 0)) | (at_hi & (d > 0)))
        return d, free, g

    qa0 = gn_return(jnp.clip(q0[a_idx], lo, hi), jnp.ones(a_idx.size, bool), START_RETURN_ITERS)
    f0 = f(qa0)
    d0, free0, _ = direction(run_after(qa0, f0))  # f0 is never NaN: ordering only

    def ok_point(x):
        return jnp.linalg.norm(residual(x)) <= residual_tol

    def cond(st):
        return (st[5] < max_iter) & ~st[6]

    def body(st):
        qa, fq, d, free, alpha, it, _ = st
        dn2 = d @ d

        def ls_cond(ls):
            return (ls[1] < max_backtracks) & ~ls[2]

        def ls_body(ls):
            a, k, _, _, _ = ls
            trial = gn_return(jnp.clip(qa + a * d, lo, hi), free)
            ft = f(trial)
            acc = ok_point(trial) & (ft >= fq + armijo * a * dn2) & (ft > fq)
            return jnp.where(acc, a, 0.5 * a), k + 1, acc, trial, ft

        a_acc, _, acc, trial, ft = jax.lax.while_loop(ls_cond, ls_body, (alpha, 0, False, qa, fq))
        a_used = jnp.where(acc, a_acc, alpha)
        qn = jnp.where(acc, trial, qa)
        fn = jnp.where(acc, ft, fq)
        dn, freen, _ = direction(qn)
        # Barzilai-Borwein step for the next line search (ascent: y = -(dn - d)).
        s = qn - qa
        y = d - dn
        sy = s @ y
        bb = jnp.where(sy > 0, (s @ s) / jnp.where(sy > 0, sy, 1.0), 2.0 * a_used)
        alpha_n = jnp.clip(bb, 1e-4, 1e4)
        converged = jnp.linalg.norm(dn) <= gtol
        stalled = ~acc
        return qn, fn, dn, freen, alpha_n, it + 1, converged | stalled

    init = (qa0, f0, d0, free0, jnp.asarray(1.0, q0.dtype), 0, jnp.linalg.norm(d0) <= gtol)
    qa, fq, d, _, _, it, _ = jax.lax.while_loop(cond, body, init)
    res = jnp.linalg.norm(residual(qa))
    pg = jnp.linalg.norm(d)
    inside = jnp.all((qa >= lo) & (qa <= hi))
    converged = (pg <= gtol) & (res <= residual_tol) & inside & jnp.isfinite(fq)
    return full(qa), fq, f_modes(qa), converged, it, res, pg, f0


@partial(jax.jit, static_argnames=("objective", "max_iter", "return_iters", "max_backtracks"))
def _batch(
    robot,
    tips,
    q0,
    lower,
    upper,
    gtol,
    residual_tol,
    armijo,
    *,
    objective,
    max_iter,
    return_iters,
    max_backtracks,
):
    one = partial(
        _single,
        robot,
        objective,
        lower=lower,
        upper=upper,
        gtol=gtol,
        residual_tol=residual_tol,
        max_iter=max_iter,
        return_iters=return_iters,
        max_backtracks=max_backtracks,
        armijo=armijo,
    )
    per_start = jax.vmap(lambda t, q: one(t, q), in_axes=(None, 0))
    q, fq, w, conv, it, res, pg, f0 = jax.vmap(per_start)(tips, q0)
    ok = conv & jnp.isfinite(fq)
    pick = select(objective, w, ok)
    # With no converged start, fall back to the best finite one.
    pick = jnp.where(jnp.any(ok, axis=1), pick, jnp.argmax(fq, axis=1))

    def take(x):
        return jnp.take_along_axis(x, pick.reshape((-1,) + (1,) * (x.ndim - 1)), axis=1)[:, 0]

    return (
        take(q),
        take(fq),
        take(w),
        take(conv),
        take(it),
        take(res),
        take(pg),
        take(f0),
        pick,
        q,
        fq,
        conv,
        it,
    )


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
        max_iter, return_iters, max_backtracks, armijo: iteration controls (module docstring).
        step: "newton" (default) or "gradient": the batched engine of
            :mod:`racjax.redundancy.projected_batch` with projected Newton or Barzilai-Borwein
            gradient steps; "gradient-loop": the per-start loop of this module (vmapped
            ``while_loop`` with an inner line search; the route before the batched engine).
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
    if step != "gradient-loop":
        out = solve_batch(
            robot,
            *arrays,
            objective=objective,
            newton=step == "newton",
            lanes=min(int(lanes or DEFAULT_LANES), T * q0.shape[1]),
            start_return_iters=START_RETURN_ITERS,
            **budget,
        )
    else:
        out = _batch(robot, *arrays, objective=objective, **budget)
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
