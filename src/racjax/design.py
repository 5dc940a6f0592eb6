"""Design gradients of the optimal RAC measure, by the envelope theorem.

For a tip r_d and robot parameters p (the numeric leaves of :class:`~racjax.Robot`: link masses,
centres of mass, inertias, link offsets, stiffness, damping, ...), the best measure over the
self-motion circle is

    w*(r_d; p) = max_psi w(IK(r_d, psi; p); p),

the objective of eq. 23 with the arm angle psi as the redundancy coordinate. At an interior,
isolated maximum psi*(p), d w / d psi = 0, so the total derivative is the partial one
(envelope theorem):

    d w* / d p = d/dp w(IK(r_d, psi*, p); p)   with psi* held fixed.

:func:`optimal_measure_grad` evaluates exactly that: one ``jax.grad`` with respect to the robot
pytree at the resolved optimum. It does not differentiate through optimiser iterations, so it
costs one reverse pass per tip whatever resolver found psi*. It is exact where w* is
differentiable: the best peak must be isolated (not tied with the second peak, where w* has a
kink) and the configuration regular.

Only the parametrisation matters through IK: a change of link length moves the elbow circle, and
psi is a coordinate on that moving circle; the envelope theorem holds for any smooth
parametrisation of the self-motion set.

Parameters the arm-angle IK assumes (zero offsets between the three shoulder axes: joints 2
and 3 of the paper robot) are not seen by the IK, so the gradient with respect to them is that
of w at a configuration whose tip moves, not d w*/d p at a fixed tip: do not use those
entries. The fused kernel (``route="fast"``) also assumes massless gimbal links and returns 0
for their mass and inertia; the default generic route differentiates them exactly.

General arms (four active joints without a spherical shoulder, :mod:`racjax.ik.general`):
the configuration at (r_d, psi*) is the numerical IK's solution on the best branch, q*(p),
defined implicitly by F(q, p) = 0 (tip position and arm angle). Its derivative is that of the
implicit function theorem, dq*/dp = -(dF/dq)^-1 dF/dp, obtained without differentiating the
solver: w is evaluated after one Newton step from the converged q* with dF/dq held constant
(:func:`general_arm_objective`), whose value is w(q*) (F = 0 to the solver's tolerance) and
whose derivative is exactly that. The branch is a discrete choice, locally constant where
the best branch is not tied with another, so the envelope argument holds across branches
too.

Measure units: m/N. For robots with several passive joints (m > 1) the objective is the
measure of one mode, ``mode`` (0 = lowest natural frequency, the paper's priority).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .batch import general as general_batch
from .batch.chunks import pad_rows
from .batch.fast_kernel import fast_chunk
from .batch.route import Kernel, route_of
from .ik import general as general_ik
from .ik.arm_angle import angle_difference, arm_angle_ik, wrap_arm_angle
from .model.robot import Robot
from .rac.measure import measure_from_factors
from .rac.modal import modal_analysis
from .redundancy.resolver import best_arm_angle, refine_arm_angles
from .redundancy.search import largest, local_maxima, neighbours
from .util import smallmat

TWO_PI = 2.0 * np.pi


def arm_angle_objective(
    robot: Robot, tip: jax.Array, psi: jax.Array, mode: int = 0, fast: bool = False
) -> jax.Array:
    """w_mode at the configuration IK(tip (3,) m, psi rad): scalar, m/N; NaN where invalid.

    Differentiable in ``robot`` (every numeric leaf), ``tip`` and ``psi``. ``fast`` (static):
    use the fused kernel of :mod:`racjax.batch.fast_kernel` (pure elementwise jnp, no LAPACK calls;
    only for robots whose ``route_of(robot).analytic_kernel`` is ``Kernel.FAST``,
    :func:`racjax.batch.route.route_of`), else the arm-angle IK + :func:`racjax.modal_analysis`.
    """
    if fast:
        psi = jnp.asarray(psi, robot.dtype)
        w, _, ok = fast_chunk(
            robot, jnp.asarray(tip, robot.dtype)[None], jnp.cos(psi)[None], jnp.sin(psi)[None]
        )
        return jnp.where(ok[0, 0], w[0, 0, mode], jnp.nan)
    q, reachable = arm_angle_ik(robot, tip, psi)
    modes = modal_analysis(robot, jnp.where(reachable, q, robot.rest_configuration()))
    w = measure_from_factors(modes)[mode]
    return jnp.where(reachable & ~modes.singular, w, jnp.nan)


def general_arm_objective(
    robot: Robot, tip: jax.Array, psi: jax.Array, q_active: jax.Array, mode: int = 0
) -> jax.Array:
    """w_mode at the general arm-angle IK's solution (tip (3,) m, psi () rad) on the branch
    through ``q_active`` (4,), a converged solution of that IK for this robot's values (e.g.
    the best branch's, from :func:`racjax.best_arm_angle`): scalar, m/N; NaN where singular.

    Differentiable in ``robot`` as the solution q*(robot) is (implicit function theorem,
    module docstring): one Newton step from ``q_active`` with the IK Jacobian held constant,
    solved by an unrolled factorisation of the normal equations (no LAPACK call). Its value is
    w(q*) to the IK's tolerance; ``q_active`` itself is not differentiated.
    """
    q_active = jax.lax.stop_gradient(jnp.asarray(q_active, robot.dtype))
    r, J = general_ik.residual_and_jacobian(robot, q_active, tip, psi)
    J = jax.lax.stop_gradient(J)
    q_a = q_active - smallmat.spd_solve(J.T @ J, J.T @ r)
    modes = modal_analysis(robot, general_ik.with_active(robot, q_a))
    w = measure_from_factors(modes)[mode]
    return jnp.where(~modes.singular, w, jnp.nan)


class OptimalMeasure(NamedTuple):
    """Best (and second-best) local peak of w over the arm-angle circle, per tip.

    arm_angle: (T,) psi* in [0, 2 pi), rad (NaN where not valid).
    measure: (T,) w* = w(psi*), m/N (NaN where the tip is unreachable).
    second_arm_angle: (T,) arm angle of the best other local peak, rad, in [0, 2 pi); NaN means
        "no second peak" (w has one local maximum on the circle) or an invalid tip.
    second_measure: (T,) its measure, m/N (NaN when there is no second peak).
    valid: (T,) bool, reachable tip with a finite optimum.
    """

    arm_angle: np.ndarray
    measure: np.ndarray
    second_arm_angle: np.ndarray
    second_measure: np.ndarray
    valid: np.ndarray


_objective_pairs = jax.jit(
    jax.vmap(arm_angle_objective, in_axes=(None, 0, 0, None, None)), static_argnums=(3, 4)
)


def objective_on_pairs(
    robot: Robot, tips, arm_angles, mode: int = 0, chunk: int = 4096
) -> np.ndarray:
    """w_mode at the pairs (tips[i] (3,) m, arm_angles[i] rad): (P, 3), (P,) -> (P,) m/N.

    NaN where the pair is unreachable or singular. Jitted in padded chunks of ``chunk`` pairs.
    """
    tips = np.asarray(tips, dtype=np.float64).reshape(-1, 3)
    psi = np.asarray(arm_angles, dtype=np.float64).reshape(-1)
    if psi.shape[0] != tips.shape[0]:
        raise ValueError(f"arm_angles has {psi.shape[0]} entries for {tips.shape[0]} tips")
    _check_mode(robot, mode)
    fast = route_of(robot).analytic_kernel is Kernel.FAST
    return np.asarray(
        _in_chunks(lambda t, p: _objective_pairs(robot, t, p, mode, fast), robot, chunk, tips, psi)
    )


def optimal_measure(
    robot: Robot,
    tips,
    *,
    num_angles: int = 180,
    newton_steps: int = 60,
    mode: int = 0,
    chunk: int = 16,
    method: str = "resolver",
) -> OptimalMeasure:
    """Best arm angle and best measure w* per tip.

    ``method="resolver"`` (default): :func:`racjax.best_arm_angle` (objective mode 0 only, so
    ``mode`` must be 0 there; another mode takes the sweep route). ``method="sweep"``: the
    measure of mode ``mode`` sampled on ``num_angles`` arm angles (through
    :func:`objective_on_pairs`), its two highest local maxima refined by the same arm-angle
    search as the resolver's (:mod:`racjax.redundancy.search`). For mode 0 it is a slower route
    to the same numbers (a finer bracket, batched per tip instead of the resolver's fused
    stages; results agree to the search's tolerance, tests check that); it is the route for
    ``mode`` > 0. Independent checks of the optimum are in the tests (dense sweeps, SciPy).

    Args:
        robot: a model with an arm-angle IK.
        tips: (T, 3) tip positions, m, world frame.
        num_angles: sweep resolution over [-pi, pi) (peaks narrower than 2 pi / num_angles may
            be missed).
        newton_steps: most refinement (safeguarded Halley) steps per peak; most peaks need 3.
        mode: the mode whose measure is maximised (0 = lowest natural frequency).
        chunk: tips per jitted refinement call (padded to it: one compilation for all sizes).
        method: ``"resolver"`` or ``"sweep"`` (above).

    Returns:
        :class:`OptimalMeasure` with (T,) arrays.
    """
    tips = np.asarray(tips, dtype=np.float64).reshape(-1, 3)
    _check_mode(robot, mode)
    if method not in ("resolver", "sweep"):
        raise ValueError(f"method must be 'resolver' or 'sweep', got {method!r}")
    if method == "resolver" and mode == 0:
        r = best_arm_angle(robot, tips)
        second = np.asarray(r.second_valid, bool)
        return OptimalMeasure(
            np.asarray(r.arm_angle),  # already in [0, 2 pi)
            np.asarray(r.measure),
            np.where(second, r.second_arm_angle, np.nan),
            np.where(second, r.second_measure, np.nan),
            np.asarray(r.valid, bool),
        )
    T, K = tips.shape[0], int(num_angles)
    if K < 3:
        raise ValueError(f"num_angles must be >= 3, got {num_angles}")
    grid = np.linspace(-np.pi, np.pi, K, endpoint=False)
    step = TWO_PI / K
    sampled = objective_on_pairs(robot, np.repeat(tips, K, axis=0), np.tile(grid, T), mode)
    w = jnp.asarray(np.where(np.isnan(sampled), -np.inf, sampled).reshape(T, K))
    # the two highest local maxima of the periodic sampled curve (-inf where absent)
    peak, k = largest(jnp.where(local_maxima(w), w, -jnp.inf), 2)
    fm, f0, fp = (np.asarray(x) for x in neighbours(w, k))
    # a tip with fewer than two sampled peaks: ``largest`` still returns an index (of a sample
    # that is no peak); f0 = -inf leaves that candidate unsearched and reported absent
    f0 = np.where(np.isfinite(np.asarray(peak)), f0, -np.inf)
    # the analytic arm's kernel (without one, objective_on_pairs has raised: arm_angle_ik)
    kernel = route_of(robot).analytic_kernel or Kernel.GENERIC
    psi, f = _in_chunks(
        lambda t, *a: refine_arm_angles(
            robot, t, *a, 1.0, step, kernel=kernel, mode=mode, num_iter=int(newton_steps)
        ),
        robot,
        chunk,
        tips,
        fm,
        f0,
        fp,
        grid[np.asarray(k)],
    )
    psi, f = np.asarray(psi), np.asarray(f)
    f = np.where(np.isnan(f), -np.inf, f)
    order = np.argsort(-f, axis=1, kind="stable")  # refinement may reorder near-equal peaks
    psi, f = np.take_along_axis(psi, order, 1), np.take_along_axis(f, order, 1)
    valid = np.isfinite(f[:, 0])
    has2 = np.isfinite(f[:, 1]) & (np.abs(angle_difference(psi[:, 1] - psi[:, 0])) > 0.5 * step)
    nan = np.nan
    return OptimalMeasure(
        np.where(valid, wrap_arm_angle(psi[:, 0]), nan),
        np.where(valid, f[:, 0], nan),
        np.where(has2, wrap_arm_angle(psi[:, 1]), nan),
        np.where(has2, f[:, 1], nan),
        valid,
    )


def _in_chunks(fn, robot: Robot, chunk: int, *arrays):
    """fn over fixed-size blocks of the leading axis (the last block padded, so that one
    compilation serves every call with the same chunk), outputs concatenated (pytrees too)."""
    T = arrays[0].shape[0]
    outs = []
    for start in range(0, T, chunk):
        blocks = []
        for a in arrays:
            blocks.append(jnp.asarray(pad_rows(a[start : start + chunk], chunk), robot.dtype))
        n = min(chunk, T - start)
        outs.append(jax.tree_util.tree_map(lambda x, n=n: x[:n], fn(*blocks)))
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *outs)


def _check_mode(robot: Robot, mode: int) -> None:
    if not 0 <= mode < robot.num_passive:
        raise ValueError(
            f"mode must be in [0, {robot.num_passive}) for robot {robot.name!r} "
            f"with {robot.num_passive} passive joint(s), got {mode}"
        )


class OptimalMeasureGrad(NamedTuple):
    """w* and its gradient with respect to the robot's numeric leaves.

    measure: (T,) w* per tip, or () its mean over tips (``reduce="mean"``), m/N.
    arm_angle: (T,) the optima psi* at which the gradient was taken, rad.
    grad: a :class:`~racjax.Robot` whose leaves hold d w* / d leaf (same units as w* per unit of
        the leaf), with a leading (T,) axis when ``reduce="none"``. Static metadata copied.
    """

    measure: jax.Array
    arm_angle: jax.Array
    grad: Robot


def _value_and_grad_one(robot: Robot, tip, psi, mode: int, fast: bool):
    return jax.value_and_grad(lambda r: arm_angle_objective(r, tip, psi, mode, fast))(robot)


_value_and_grad = jax.jit(
    jax.vmap(_value_and_grad_one, in_axes=(None, 0, 0, None, None)), static_argnums=(3, 4)
)


def _general_value_and_grad_one(robot: Robot, tip, psi, q_active, mode: int):
    return jax.value_and_grad(lambda r: general_arm_objective(r, tip, psi, q_active, mode))(robot)


_general_value_and_grad = jax.jit(
    jax.vmap(_general_value_and_grad_one, in_axes=(None, 0, 0, 0, None)), static_argnums=(4,)
)


def _general_optimum(robot: Robot, tips: np.ndarray, arm_angles: np.ndarray | None, mode: int):
    """(psi* (T,), q_active (T, 4)) of a general arm: resolved by :func:`best_arm_angle` (its
    general route), or the best branch's configuration at the given (checked) arm angles."""
    if mode != 0:
        raise ValueError(
            f"robot {robot.name!r} takes the general arm-angle route, which resolves the "
            "lowest mode's measure (mode 0) only"
        )
    active = list(robot.active_index)
    if arm_angles is None:
        r = best_arm_angle(robot, tips)
        return np.asarray(r.arm_angle), np.asarray(r.q)[:, active]
    tables = general_batch.tables(robot, jnp.asarray(tips, robot.dtype))
    q, _ = general_batch.q_at(robot, tables, jnp.asarray(arm_angles, robot.dtype))
    return arm_angles, np.asarray(q)[:, active]


def optimal_measure_grad(
    robot: Robot,
    tips,
    arm_angles=None,
    *,
    reduce: str = "mean",
    mode: int = 0,
    num_angles: int = 180,
    chunk: int = 16,
    method: str = "resolver",
    route: str = "generic",
) -> OptimalMeasureGrad:
    """Gradient of the optimal measure w*(tip; robot) with respect to the robot pytree.

    Envelope theorem (module docstring): ``jax.grad`` of w(IK(tip, psi*, robot), robot) with the
    optimum psi* held fixed. For a general arm (no spherical shoulder: the general arm-angle
    route) the IK is the numerical one on the best branch, differentiated by the implicit
    function theorem (:func:`general_arm_objective`); psi* and the branch come from
    :func:`racjax.best_arm_angle`, or, when ``arm_angles`` is given, the best branch at those
    angles (``mode`` 0 only there; ``num_angles``, ``method`` and ``route`` do not apply).

    Args:
        robot: a model with an arm-angle IK (analytic or general); its numeric leaves are the
            design parameters.
        tips: (T, 3) tip positions, m, world frame.
        arm_angles: (T,) optima psi*, rad, if already resolved (they must be interior maxima of
            w over psi for the result to be d w*/d p); by default resolved here by
            :func:`optimal_measure`.
        reduce: ``"mean"`` (gradient of the mean of w* over tips) or ``"none"`` (per tip).
        mode: mode whose measure is the objective (0 = lowest natural frequency).
        num_angles: sweep resolution when resolving psi*.
        chunk: tips per jitted call (padded to it).
        method: how psi* is resolved when not given (:func:`optimal_measure`).
        route: the measure that is differentiated: ``"generic"`` (default: arm-angle IK +
            :func:`racjax.modal_analysis`) or ``"fast"`` (the fused kernel, where it applies;
            ``"auto"`` picks it then). Both give the same gradient except for the leaves the
            fused kernel does not model (module docstring; tests compare them). The reverse
            pass of the generic route is the smaller program: on the paper robot, 2 cores,
            ``scripts/design_gradient_benchmark.py`` measured 5.5 s vs 26.3 s for the first
            call and 1.9e4 vs 5.6e3 tips/s after it.

    Returns:
        :class:`OptimalMeasureGrad`.

    Raises:
        ValueError: bad ``reduce`` / ``mode`` / shapes, or (``reduce="mean"``) an unreachable or
            singular tip, named by its index.
    """
    if reduce not in ("mean", "none"):
        raise ValueError(f"reduce must be 'mean' or 'none', got {reduce!r}")
    _check_mode(robot, mode)
    tips = np.asarray(tips, dtype=np.float64).reshape(-1, 3)
    if arm_angles is not None:
        arm_angles = np.asarray(arm_angles, dtype=np.float64).reshape(-1)
        if arm_angles.shape[0] != tips.shape[0]:
            raise ValueError(
                f"arm_angles has {arm_angles.shape[0]} entries for {tips.shape[0]} tips"
            )
    r = route_of(robot)
    if r.kernel().general:  # (a ValueError where the robot has no arm-angle IK)
        if route == "fast":  # the option parsed: the general arm's own differentiation
            raise ValueError(
                f"route='fast' needs the fused kernel, which robot {robot.name!r} (a general "
                "arm without a spherical shoulder) has not; use the default route"
            )
        arm_angles, q_active = _general_optimum(robot, tips, arm_angles, mode)
        w, g = _in_chunks(
            lambda t, p, qa: _general_value_and_grad(robot, t, p, qa, mode),
            robot,
            chunk,
            tips,
            arm_angles,
            q_active,
        )
        return _reduced(w, arm_angles, g, reduce, tips.shape[0])
    if arm_angles is None:
        arm_angles = np.asarray(
            optimal_measure(
                robot, tips, num_angles=num_angles, mode=mode, chunk=chunk, method=method
            ).arm_angle,
            dtype=np.float64,
        )
    fast = r.kernel(route) is Kernel.FAST
    w, g = _in_chunks(
        lambda t, p: _value_and_grad(robot, t, p, mode, fast), robot, chunk, tips, arm_angles
    )
    return _reduced(w, arm_angles, g, reduce, tips.shape[0])


def _reduced(w, arm_angles, g, reduce: str, num_tips: int) -> OptimalMeasureGrad:
    """The per-tip values and gradients, or their mean over tips (``reduce="mean"``; a
    ValueError names the unreachable or singular tips)."""
    if reduce == "none":
        return OptimalMeasureGrad(w, jnp.asarray(arm_angles), g)
    bad = np.flatnonzero(~np.isfinite(np.asarray(w)))
    if bad.size:
        raise ValueError(
            f"tips {bad[:10].tolist()} (of {num_tips}) are unreachable or "
            "singular: no optimal measure to differentiate"
        )
    return OptimalMeasureGrad(
        jnp.mean(w),
        jnp.asarray(arm_angles),
        jax.tree_util.tree_map(lambda x: jnp.mean(x, axis=0), g),
    )
