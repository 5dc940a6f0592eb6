"""Rigid-body dynamics of one configuration: M(q), g(q), h(q, qd) of eq. 1 (pure functions).

``tau = M(q) qdd + h(q, qd) + g(q)``; torques in N m, angles in rad.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._typing import JointMatrix, JointVector, Scalar
from ..model.robot import Robot
from .kinematics import forward_kinematics, link_jacobians


@jax.jit
def mass_matrix(robot: Robot, q: JointVector) -> JointMatrix:
    """(N, N) joint-space inertia matrix M(q), kg m^2.

    ``M = sum_i m_i Jc_i^T Jc_i + Jw_i^T (W_R_i I_i W_R_i^T) Jw_i`` over the links.
    """
    frames = forward_kinematics(robot, q)
    Jc, Jw = link_jacobians(frames)  # (N, 3, N) each
    W_I = frames.W_R @ robot.link_inertia @ jnp.swapaxes(frames.W_R, -1, -2)
    M = jnp.einsum("i,iaj,iak->jk", robot.link_mass, Jc, Jc) + jnp.einsum(
        "iaj,iab,ibk->jk", Jw, W_I, Jw
    )
    return 0.5 * (M + M.T)


@jax.jit
def potential_energy(robot: Robot, q: JointVector) -> Scalar:
    """Gravitational potential energy (scalar, J) relative to the world origin."""
    frames = forward_kinematics(robot, q)
    return -jnp.sum(robot.link_mass * (frames.W_com @ robot.gravity))


@jax.jit
def gravity_torque(robot: Robot, q: JointVector) -> JointVector:
    """(N,) g(q) = dV/dq, the joint torque that holds the arm against gravity, N m."""
    Jc, _ = link_jacobians(forward_kinematics(robot, q))
    return -jnp.einsum("i,iaj,a->j", robot.link_mass, Jc, robot.gravity)


@jax.jit
def coriolis_centrifugal(robot: Robot, q: JointVector, qd: JointVector) -> JointVector:
    """(N,) h(q, qd) = Mdot(q, qd) qd - 1/2 d(qd^T M(q) qd)/dq, N m (Christoffel form)."""
    _, Mdot = jax.jvp(lambda x: mass_matrix(robot, x), (q,), (qd,))
    dKdq = jax.grad(lambda x: qd @ mass_matrix(robot, x) @ qd)(q)
    return Mdot @ qd - 0.5 * dKdq


@jax.jit
def kinetic_energy(robot: Robot, q: JointVector, qd: JointVector) -> Scalar:
    """1/2 qd^T M(q) qd (scalar, J)."""
    return 0.5 * qd @ mass_matrix(robot, q) @ qd
