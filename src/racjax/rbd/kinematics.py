"""Forward kinematics and Jacobians of one configuration (pure; vmap at the call site).

Frame-encoding names: ``W_R_i`` is the rotation of joint frame i in the world W, ``W_p_i``
the position of its origin. All positions in m, angles in rad. A prismatic joint
(``robot.prismatic``, static) translates its frame by ``q_i`` m along its axis instead of
rotating it; its Jacobian column is the axis (linear part) and zero (angular part).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._typing import JointVector, Point, StickFigure, TipJacobian
from ..model.robot import Robot


def axis_angle_matrix(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rodrigues: unit axis (..., 3), angle (...) rad -> rotation (..., 3, 3).

    ``R = cos(q) I + sin(q) [a]_x + (1 - cos(q)) a a^T``; batched over leading axes.
    """
    axis = jnp.asarray(axis)
    angle = jnp.asarray(angle, axis.dtype)
    c, s = jnp.cos(angle)[..., None, None], jnp.sin(angle)[..., None, None]
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = jnp.zeros_like(x)
    skew = jnp.stack(
        [jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1), jnp.stack([-y, x, zero], -1)],
        -2,
    )
    outer = axis[..., :, None] * axis[..., None, :]
    return c * jnp.eye(3, dtype=axis.dtype) + s * skew + (1.0 - c) * outer


class Frames(NamedTuple):
    """World poses of the joint frames of one configuration.

    W_R: (N, 3, 3) orientation of joint frame i (after its rotation q_i).
    W_p: (N, 3) origin of joint frame i, m.
    W_axis: (N, 3) joint axis i in the world (unit).
    W_com: (N, 3) centre of mass of link i, m.
    W_tip: (3,) tip point, m.
    W_R_tip: (3, 3) tip frame orientation.
    prismatic: (N,) bool, True for the prismatic joints (constant).
    """

    W_R: jax.Array
    W_p: jax.Array
    W_axis: jax.Array
    W_com: jax.Array
    W_tip: jax.Array
    W_R_tip: jax.Array
    prismatic: jax.Array


@jax.jit
def forward_kinematics(robot: Robot, q: JointVector) -> Frames:
    """World frames of every joint, link centre of mass and the tip. q: (N,) rad or m."""
    prismatic = robot.prismatic
    slide = jnp.asarray(prismatic)
    # parent_R_i for all joints at once (a prismatic joint does not rotate its frame); only
    # the composition along the chain is sequential
    angle = jnp.where(slide, 0.0, q)
    local_R = robot.origin_rot @ axis_angle_matrix(robot.axis, angle)  # (N, 3, 3)
    W_R = jnp.eye(3, dtype=local_R.dtype)
    W_p = jnp.zeros(3, local_R.dtype)
    Rs, ps = [], []
    for i in range(robot.num_joints):  # static unroll: N is small and fixed
        W_p = W_p + W_R @ robot.origin_xyz[i]
        if prismatic[i]:
            W_R = W_R @ robot.origin_rot[i]
            W_p = W_p + W_R @ (robot.axis[i] * q[i])
        else:
            W_R = W_R @ local_R[i]
        Rs.append(W_R)
        ps.append(W_p)
    W_R = jnp.stack(Rs)
    W_p = jnp.stack(ps)
    W_axis = jnp.einsum("nij,nj->ni", W_R, robot.axis)
    W_com = W_p + jnp.einsum("nij,nj->ni", W_R, robot.link_com)
    W_tip = W_p[-1] + W_R[-1] @ robot.tip_xyz
    return Frames(W_R, W_p, W_axis, W_com, W_tip, W_R[-1] @ robot.tip_rot, slide)


@jax.jit
def tip_position(robot: Robot, q: JointVector) -> Point:
    """(3,) tip position r(q) in the world, m."""
    return forward_kinematics(robot, q).W_tip


def point_jacobian(frames: Frames, point: jax.Array, upto: int) -> jax.Array:
    """(3, N) linear-velocity Jacobian of a world point rigidly attached to link ``upto``.

    Column j is ``W_axis_j x (point - W_p_j)`` (``W_axis_j`` for a prismatic joint) for
    j <= upto and zero beyond (serial chain).
    """
    n = frames.W_p.shape[0]
    cols = jnp.cross(frames.W_axis, point[None, :] - frames.W_p)
    cols = jnp.where(frames.prismatic[:, None], frames.W_axis, cols)
    mask = (jnp.arange(n) <= upto)[:, None]
    return jnp.where(mask, cols, 0.0).T


def angular_jacobian(frames: Frames, upto: int) -> jax.Array:
    """(3, N) angular-velocity Jacobian of link ``upto`` (zero columns for prismatic joints)."""
    n = frames.W_p.shape[0]
    mask = ((jnp.arange(n) <= upto) & ~frames.prismatic)[:, None]
    return jnp.where(mask, frames.W_axis, 0.0).T


def link_jacobians(frames: Frames) -> tuple[jax.Array, jax.Array]:
    """All links at once: (N, 3, N) CoM linear Jacobians and (N, 3, N) angular Jacobians.

    ``Jc[i]`` is :func:`point_jacobian` of link i's centre of mass, ``Jw[i]`` is
    :func:`angular_jacobian` of link i (joint j moves link i when j <= i).
    """
    n = frames.W_p.shape[0]
    moves = (jnp.arange(n)[None, :] <= jnp.arange(n)[:, None])[..., None]  # [i, j, 1]
    slide = frames.prismatic[None, :, None]  # [1, j, 1]
    lever = frames.W_com[:, None, :] - frames.W_p[None, :, :]  # [i, j, 3]
    linear = jnp.where(
        slide, frames.W_axis[None, :, :], jnp.cross(frames.W_axis[None, :, :], lever)
    )
    Jc = jnp.where(moves, linear, 0.0)
    Jw = jnp.where(moves & ~slide, frames.W_axis[None, :, :], 0.0)
    return jnp.swapaxes(Jc, 1, 2), jnp.swapaxes(Jw, 1, 2)


@jax.jit
def tip_jacobian(robot: Robot, q: JointVector) -> TipJacobian:
    """(3, N) tip Jacobian J = dr/dq^T in the world frame, m/rad (1 for prismatic; eq. 10's J)."""
    frames = forward_kinematics(robot, q)
    return point_jacobian(frames, frames.W_tip, robot.num_joints - 1)


@jax.jit
def joint_positions(robot: Robot, q: JointVector) -> StickFigure:
    """(N + 1, 3) joint origins followed by the tip: a stick figure of the arm, m."""
    frames = forward_kinematics(robot, q)
    return jnp.concatenate([frames.W_p, frames.W_tip[None]], axis=0)
