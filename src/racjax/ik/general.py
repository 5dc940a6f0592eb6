"""Numerical arm-angle IK for any chain with four active joints and a 3-D tip.

Structure (:func:`racjax.model.structure.find_general_arm`): exactly four active joints
(revolute or prismatic, anywhere in the chain), the passive joints held at their equilibrium.
The shoulder point s is the origin of the first active joint's frame (it depends only on the
passive joints before it, so it is fixed); the elbow point e is the origin of the elbow joint's
frame (``robot.elbow_joint``, default the last active joint).

Arm angle (the convention of :mod:`racjax.ik.arm_angle`, one definition): for a tip r_d,
``n = (r_d - s) / |r_d - s|`` and the basis ``(u, v) = circle_basis(n)`` (u points to the
reference "down" direction projected on the plane normal to n, v = n x u), psi is the angle of
the component of ``e - s`` normal to n, ``atan2((e - s).v, (e - s).u)``, wrapped into
[0, 2 pi). For an arm with a spherical shoulder it is the analytic route's psi (tests check).

Equations: the four unknowns q_a (active joints) solve ``tip(q) = r_d`` (3) and
``psi(q) = psi_d`` (1). :func:`solve` takes a fixed number of Levenberg-Marquardt steps
``(J^T J + mu I) dq = -J^T r`` with ``mu = |r|^2`` (J in closed form from one forward
kinematics pass, :func:`residual_and_jacobian`) (quadratic convergence near a regular
solution, robust far from it), the step clipped to ``MAX_STEP``; the 4 x 4 system is solved by
an unrolled Cholesky factorisation (no LAPACK call). Pure and single-configuration: batch with
``jax.vmap`` at the call site (:mod:`racjax.batch.general`).

Branches: a tip and arm angle generally have several solutions (shoulder and elbow flips); once
the shoulder is not spherical they are different link poses with different measures.
:func:`find_branches` runs :func:`solve` from ``len(SEEDS)`` fixed seeds and keeps up to
``max_branches`` distinct converged solutions, in seed order (the branch index).
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from ..model.robot import Robot
from ..model.structure import GeneralArm, general_arm_joints
from ..rbd.kinematics import forward_kinematics, point_jacobian
from ..util import smallmat
from .arm_angle import angle_difference, circle_basis, wrap_arm_angle

#: largest joint step per iteration, rad (m for a prismatic joint)
MAX_STEP = 0.5
#: a solution is converged when |tip error| <= TIP_TOL m and the arm-angle error times the
#: elbow's distance from the shoulder->tip line <= TIP_TOL m
TIP_TOL = 1e-9
#: two converged solutions are the same branch when their active joints differ by less than this
SAME_BRANCH_TOL = 1e-5
#: seeds of :func:`find_branches`: the 16 sign patterns of +-0.8 on the four active joints (rad;
#: scaled by 0.1 for prismatic joints, m), then the zero configuration
SEEDS = np.array(
    [np.array(s) * 0.8 for s in itertools.product((1.0, -1.0), repeat=4)] + [np.zeros(4)]
)


def _structure(robot: Robot) -> GeneralArm:
    return general_arm_joints(robot).get(f"robot {robot.name!r} has no general arm-angle IK")


def _normalise(x: jax.Array) -> jax.Array:
    n2 = jnp.sum(x * x)
    return x / jnp.sqrt(jnp.where(n2 > 0, n2, 1.0))


def shoulder_point(robot: Robot) -> jax.Array:
    """(3,) shoulder point s, m: the first active joint's frame origin, passive joints at rest."""
    active, _ = _structure(robot)
    return forward_kinematics(robot, robot.rest_configuration()).W_p[active[0]]


def with_active(robot: Robot, q_active: jax.Array) -> jax.Array:
    """(N,) configuration: the passive joints at equilibrium, the active ones q_active (4,)."""
    active, _ = _structure(robot)
    return robot.rest_configuration().at[jnp.asarray(active)].set(q_active)


def _arm_angle(robot: Robot, s: jax.Array, e: jax.Array, tip: jax.Array):
    """(psi () rad unwrapped, radius () m) of elbow point e about the line s -> tip."""
    n = _normalise(tip - s)
    u, v = circle_basis(n)
    x = e - s - ((e - s) @ n) * n
    return jnp.arctan2(x @ v, x @ u), jnp.sqrt(x @ x)


def arm_angle_of(robot: Robot, q: jax.Array) -> jax.Array:
    """Arm angle psi (rad, [0, 2 pi)) of a configuration q (N,) (passive joints at rest)."""
    _, elbow = _structure(robot)
    frames = forward_kinematics(robot, q)
    s = shoulder_point(robot)
    psi, _ = _arm_angle(robot, s, frames.W_p[elbow], frames.W_tip)
    return wrap_arm_angle(psi)


def residual(robot: Robot, q_active: jax.Array, tip: jax.Array, psi: jax.Array) -> jax.Array:
    """(4,) residual of the IK equations: tip error (3,) m and the arm-angle error times the
    elbow radius (m), the latter measured about the desired line s -> tip."""
    _, elbow = _structure(robot)
    frames = forward_kinematics(robot, with_active(robot, q_active))
    s = shoulder_point(robot)
    angle, radius = _arm_angle(robot, s, frames.W_p[elbow], tip)
    return jnp.concatenate([frames.W_tip - tip, (radius * angle_difference(angle - psi))[None]])


def residual_and_jacobian(
    robot: Robot, q_active: jax.Array, tip: jax.Array, psi: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """(:func:`residual` (4,), its Jacobian (4, 4) with respect to q_active) from one forward
    kinematics pass: the tip rows are the geometric point Jacobian of the tip; the arm-angle row
    is ``d(radius * dpsi) = dpsi * d radius + radius * d angle`` with, for the elbow point's
    in-plane coordinates a = (e - s).u, b = (e - s).v, ``d radius = (a u + b v) / radius . de``
    and ``d angle = (a v - b u) / radius^2 . de``, de the elbow point's geometric Jacobian
    (the basis u, v depends on the desired tip only, not on q)."""
    active, elbow = _structure(robot)
    idx = jnp.asarray(active)
    frames = forward_kinematics(robot, with_active(robot, q_active))
    s = shoulder_point(robot)
    n = _normalise(tip - s)
    u, v = circle_basis(n)
    x = frames.W_p[elbow] - s
    a, b = x @ u, x @ v
    r2 = a * a + b * b
    r2 = jnp.where(r2 > 0, r2, 1.0)
    radius = jnp.sqrt(r2)
    dpsi = angle_difference(jnp.arctan2(b, a) - psi)
    J_tip = point_jacobian(frames, frames.W_tip, robot.num_joints - 1)[:, idx]  # (3, 4)
    J_e = point_jacobian(frames, frames.W_p[elbow], elbow)[:, idx]  # (3, 4)
    g = dpsi * (a * u + b * v) / radius + (a * v - b * u) / radius
    r = jnp.concatenate([frames.W_tip - tip, (radius * dpsi)[None]])
    return r, jnp.concatenate([J_tip, (g @ J_e)[None]])


def solve(
    robot: Robot, tip: jax.Array, psi: jax.Array, q0: jax.Array, num_steps: int = 12
) -> tuple[jax.Array, jax.Array]:
    """Active joints q_a (4,) and converged () from the start q0 (4,) after ``num_steps``.

    tip (3,) m in the world frame, psi () rad (any real value). Revolute results are wrapped
    into (-pi, pi]. Levenberg-Marquardt steps (module docstring); the last step's residual
    decides ``converged`` (:data:`TIP_TOL`).
    """
    active, _ = _structure(robot)
    prismatic = jnp.asarray([robot.prismatic[i] for i in active])
    dtype = robot.dtype
    tip = jnp.asarray(tip, dtype)
    psi = jnp.asarray(psi, dtype)

    def step(_, qa):
        r, J = residual_and_jacobian(robot, qa, tip, psi)
        mu = r @ r
        A = J.T @ J + mu * jnp.eye(4, dtype=dtype)
        dq = -smallmat.spd_solve(A, J.T @ r)
        size = jnp.max(jnp.abs(dq))
        dq = dq * jnp.minimum(1.0, MAX_STEP / jnp.where(size > 0, size, 1.0))
        return qa + dq

    qa = jax.lax.fori_loop(0, num_steps, step, jnp.asarray(q0, dtype))
    qa = jnp.where(prismatic, qa, jnp.arctan2(jnp.sin(qa), jnp.cos(qa)))
    r = residual(robot, qa, tip, psi)
    converged = jnp.all(jnp.isfinite(r)) & (jnp.max(jnp.abs(r)) <= TIP_TOL)
    return qa, converged


def seeds(robot: Robot) -> jax.Array:
    """(S, 4) start configurations of the active joints for :func:`find_branches`."""
    active, _ = _structure(robot)
    scale = np.array([0.1 if robot.prismatic[i] else 1.0 for i in active])
    return jnp.asarray(SEEDS * scale, robot.dtype)


def same_solution(robot: Robot, a: jax.Array, b: jax.Array) -> jax.Array:
    """(...) True where active-joint vectors a, b (..., 4) (broadcast) are the same solution:
    every joint within :data:`SAME_BRANCH_TOL` (revolute ones modulo 2 pi)."""
    active, _ = _structure(robot)
    prismatic = jnp.asarray([robot.prismatic[i] for i in active])
    diff = a - b
    diff = jnp.where(prismatic, diff, angle_difference(diff))
    return jnp.max(jnp.abs(diff), axis=-1) < SAME_BRANCH_TOL


def distinct(robot: Robot, qa: jax.Array, ok: jax.Array) -> jax.Array:
    """(S,) True for the first occurrence of each converged solution among qa (S, 4)."""
    same = same_solution(robot, qa[:, None, :], qa[None, :, :])  # (S, S)
    S = qa.shape[0]
    earlier = jnp.arange(S)[None, :] < jnp.arange(S)[:, None]  # [i, j]: j before i
    dup = jnp.any(same & earlier & ok[None, :], axis=1)
    return ok & ~dup


def find_branches(
    robot: Robot, tip: jax.Array, psi: jax.Array, max_branches: int = 4, num_steps: int = 40
) -> tuple[jax.Array, jax.Array]:
    """Up to ``max_branches`` distinct IK solutions of (tip (3,) m, psi () rad).

    Returns (q_a (max_branches, 4), found (max_branches,) bool): the distinct converged
    solutions from :func:`seeds`, in seed order; unused slots are NaN and False.
    """
    starts = seeds(robot)
    qa, ok = jax.vmap(lambda q0: solve(robot, tip, psi, q0, num_steps))(starts)
    keep = distinct(robot, qa, ok)
    order = jnp.argsort(~keep, stable=True)[:max_branches]  # kept ones first, seed order
    found = keep[order]
    return jnp.where(found[:, None], qa[order], jnp.nan), found
