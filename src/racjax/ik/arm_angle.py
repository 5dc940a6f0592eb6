"""Arm-angle inverse kinematics for arms with a spherical shoulder and an elbow.

Structure (detected by :func:`racjax.model.structure.detect_arm`, or declared): every joint before
the shoulder is passive (held at its equilibrium for the linearisation); three active joints with
mutually orthogonal axes through one point (zero offsets and no fixed rotation between them) form
the shoulder; one active elbow joint follows, and the tip comes after it. The paper's robot is of
this kind.

Arm angle psi (the convention of this package): for a tip r_d, shoulder centre s, d = r_d - s,
n = d / |d|, the elbow lies on the circle ``e(psi) = s + a n + h (cos psi u + sin psi v)`` with
``u = normalise(g - (g.n) n)``, ``v = n x u``, reference ``g = (0, 0, -1)`` (``(0, 1, 0)`` when
|n x g| < 1e-6). psi = 0 puts the elbow lowest; psi grows right-handed about n.

Every arm angle racjax reports (results of the resolver, design, lookup tables, maps, CLI
output) lies in [0, 2 pi) (:func:`wrap_arm_angle`; :data:`ARM_ANGLE_CONVENTION` is the text
written into map and lookup files). The IK takes any real psi (it is 2 pi-periodic).

Canonical joint branch: the shoulder angles (t1, t2, t3) solve
``E^T R E = Rx(t1) Ry(t2) Rz(sigma t3)`` with ``E = [a1, a2, a1 x a2]`` and t2 in [-pi/2, pi/2];
the elbow takes the solution ``atan2(B, A) - acos(.)`` (theta5 in (0, pi) for the paper robot).
The other shoulder branch is ``(t1 + pi, pi - t2, t3 + pi)`` (:func:`other_branch`).
"""

from __future__ import annotations

from typing import overload

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from .._typing import Flag, JointVector, Point, Rotation, Scalar
from ..model.robot import Robot
from ..model.structure import find_arm_structure
from ..rbd.kinematics import axis_angle_matrix, forward_kinematics

REFERENCE_DOWN = (0.0, 0.0, -1.0)
REFERENCE_FALLBACK = (0.0, 1.0, 0.0)
TWO_PI = 2.0 * np.pi
#: the arm-angle convention in words (stored as an attribute of maps and lookup tables)
ARM_ANGLE_CONVENTION = (
    "psi = 0: elbow lowest (reference direction -z, or +y when the "
    "shoulder->tip line is vertical); psi grows right-handed about the "
    "shoulder->tip line; psi in [0, 2 pi) rad"
)


# a jax.Array is also ArrayLike (it has __array__): the first overload wins, as at run time
@overload
def wrap_arm_angle(psi: jax.Array) -> jax.Array: ...  # type: ignore[overload-overlap]
@overload
def wrap_arm_angle(psi: ArrayLike) -> np.ndarray: ...
def wrap_arm_angle(psi: ArrayLike | jax.Array) -> np.ndarray | jax.Array:
    """Arm angle(s) in rad wrapped into [0, 2 pi), the interval of every reported arm angle.

    Works on NumPy and JAX arrays (and Python floats: returns NumPy), elementwise, any shape;
    NaN stays NaN. Exact (the same bits) for inputs already in [0, 2 pi).
    """
    xp = jnp if isinstance(psi, jax.Array) else np
    psi = xp.asarray(psi)
    r = xp.mod(psi, TWO_PI)
    # mod of a tiny negative angle rounds to exactly 2 pi: that is 0 on the circle
    return xp.where(r >= TWO_PI, xp.zeros_like(r), r)


# a jax.Array is also ArrayLike (it has __array__): the first overload wins, as at run time
@overload
def angle_difference(delta: jax.Array) -> jax.Array: ...  # type: ignore[overload-overlap]
@overload
def angle_difference(delta: ArrayLike) -> np.ndarray: ...
def angle_difference(delta: ArrayLike | jax.Array) -> np.ndarray | jax.Array:
    """Signed circular difference: an angle difference (rad) wrapped into [-pi, pi].

    For comparing or interpolating arm angles across the 0 / 2 pi seam (``angle_difference(a -
    b)``). NumPy or JAX arrays, elementwise; exact for inputs already in (-pi, pi).
    """
    xp = jnp if isinstance(delta, jax.Array) else np
    delta = xp.asarray(delta)
    return delta - TWO_PI * xp.round(delta / TWO_PI)


def _require_arm(robot: Robot) -> tuple[int, int, int, int]:
    if len(robot.arm_joints) != 4:
        why = find_arm_structure(robot).reason or "arm_joints was not set (use detect_arm)"
        raise ValueError(
            f"robot {robot.name!r} has no arm-angle IK: {why}. Use "
            "racjax.resolve_redundancy for general redundant chains."
        )
    s1, s2, s3, elbow = robot.arm_joints
    return s1, s2, s3, elbow


def _normalise(x: jax.Array) -> jax.Array:
    n2 = jnp.sum(x * x)
    return x / jnp.sqrt(jnp.where(n2 > 0, n2, 1.0))


def shoulder_frame(robot: Robot) -> tuple[Point, Rotation]:
    """Shoulder centre s (3,) m and base orientation W_R_base (3, 3) at the rest passive pose."""
    s1 = _require_arm(robot)[0]
    frames = forward_kinematics(robot, robot.rest_configuration())
    return frames.W_p[s1], frames.W_R[s1]  # joint s1 is at 0 in the rest configuration


def arm_lengths(robot: Robot) -> tuple[jax.Array, jax.Array]:
    """Upper-arm length l2 (shoulder -> elbow) and forearm length l3 (elbow -> tip), m."""
    el = _require_arm(robot)[3]
    return jnp.linalg.norm(robot.origin_xyz[el]), jnp.linalg.norm(robot.tip_xyz)


def circle_basis(n: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(u, v) of the arm-angle convention for a unit shoulder->tip direction n (3,)."""
    g = jnp.asarray(REFERENCE_DOWN, n.dtype)
    g = jnp.where(
        jnp.linalg.norm(jnp.cross(n, g)) < 1e-6, jnp.asarray(REFERENCE_FALLBACK, n.dtype), g
    )
    u = _normalise(g - (g @ n) * n)
    return u, jnp.cross(n, u)


def elbow_position(robot: Robot, tip: Point, psi: Scalar) -> tuple[Point, Flag]:
    """(elbow point e (3,) m, reachable ()) for a tip (3,) m and arm angle psi (rad)."""
    s, _ = shoulder_frame(robot)
    l2, l3 = arm_lengths(robot)
    d = tip - s
    dist2 = jnp.sum(d * d)
    dist = jnp.sqrt(jnp.where(dist2 > 0, dist2, 1.0))
    reachable = (dist > jnp.abs(l2 - l3)) & (dist < l2 + l3) & (dist2 > 0)
    n = d / dist
    u, v = circle_basis(n)
    a = (l2**2 - l3**2 + dist**2) / (2.0 * dist)
    h2 = l2**2 - a**2
    h = jnp.sqrt(jnp.where(reachable & (h2 > 0), h2, 0.0))
    return s + a * n + h * (jnp.cos(psi) * u + jnp.sin(psi) * v), reachable


def _triad(x: jax.Array, y: jax.Array) -> jax.Array:
    """Orthonormal columns (t1 along x, t2 in the x-y plane, t3 = t1 x t2)."""
    t1 = _normalise(x)
    t2 = _normalise(y - (y @ t1) * t1)
    return jnp.stack([t1, t2, jnp.cross(t1, t2)], axis=1)


def arm_angle_ik(robot: Robot, tip: Point, psi: Scalar) -> tuple[JointVector, Flag]:
    """Joint vector (N,) rad and validity () bool for a tip (3,) m at arm angle psi (rad).

    Passive joints sit at their equilibrium; the joints are on the canonical branch (module
    docstring). ``valid`` is False (and q NaN) where the tip is unreachable
    (|l2 - l3| < |r_d - s| < l2 + l3 must hold strictly) or the tip or psi is not finite
    (NaN, +-inf). Pure: vmap over tips and angles.
    """
    s1, s2, s3, el = _require_arm(robot)
    dtype = robot.dtype
    tip = jnp.asarray(tip, dtype)
    psi = jnp.asarray(psi, dtype)
    s, W_R_base = shoulder_frame(robot)
    e, reachable = elbow_position(robot, tip, psi)
    u0, R_e, a_e, f0 = robot.origin_xyz[el], robot.origin_rot[el], robot.axis[el], robot.tip_xyz
    l2, l3 = arm_lengths(robot)
    # Elbow: |u0 + R_e Rot(a_e, q5) f0|^2 = |d|^2  <=>  A cos q5 + B sin q5 = rhs.
    u_e = R_e.T @ u0
    along = (a_e @ u_e) * (a_e @ f0)
    A = u_e @ f0 - along
    B = u_e @ jnp.cross(a_e, f0)
    d = tip - s
    rhs = 0.5 * (d @ d - l2**2 - l3**2) - along
    rho = jnp.sqrt(A**2 + B**2)
    q5 = jnp.arctan2(B, A) - jnp.arccos(jnp.clip(rhs / rho, -1.0, 1.0))
    q5 = jnp.arctan2(jnp.sin(q5), jnp.cos(q5))
    # Shoulder: the rotation taking the body vectors (upper arm, shoulder->tip) to the world ones.
    body_tip = u0 + R_e @ axis_angle_matrix(a_e, q5) @ f0
    R_sh = W_R_base.T @ _triad(e - s, d) @ _triad(u0, body_tip).T
    a1, a2, a3 = robot.axis[s1], robot.axis[s2], robot.axis[s3]
    a12 = jnp.cross(a1, a2)
    sigma = jnp.sign(a3 @ a12)
    E = jnp.stack([a1, a2, a12], axis=1)
    Q = E.T @ R_sh @ E  # = Rx(t1) Ry(t2) Rz(sigma t3)
    t2 = jnp.arctan2(Q[0, 2], jnp.sqrt(Q[0, 0] ** 2 + Q[0, 1] ** 2))
    t1 = jnp.arctan2(-Q[1, 2], Q[2, 2])
    t3 = sigma * jnp.arctan2(-Q[0, 1], Q[0, 0])
    q = robot.rest_configuration().at[jnp.array([s1, s2, s3, el])].set(jnp.stack([t1, t2, t3, q5]))
    # a NaN or infinite psi (or tip) has no configuration: the elbow circle point is NaN
    valid = reachable & jnp.isfinite(psi) & jnp.all(jnp.isfinite(tip))
    return jnp.where(valid, q, jnp.nan), valid


def other_branch(robot: Robot, q: JointVector) -> JointVector:
    """The same physical configuration on the other shoulder branch (t1+pi, pi-t2, t3+pi)."""
    s1, s2, s3, _ = _require_arm(robot)
    wrap = lambda x: jnp.arctan2(jnp.sin(x), jnp.cos(x))
    return (
        q.at[s1]
        .set(wrap(q[s1] + jnp.pi))
        .at[s2]
        .set(wrap(jnp.pi - q[s2]))
        .at[s3]
        .set(wrap(q[s3] + jnp.pi))
    )


def arm_angle_of(robot: Robot, q: JointVector) -> Scalar:
    """Arm angle psi (rad, in [0, 2 pi)) of a configuration q (N,), passive joints at rest."""
    _, _, _, el = _require_arm(robot)
    frames = forward_kinematics(robot, q)
    s, _ = shoulder_frame(robot)
    e = frames.W_p[el]
    d = frames.W_tip - s
    n = _normalise(d)
    u, v = circle_basis(n)
    x = e - s - ((e - s) @ n) * n
    return wrap_arm_angle(jnp.arctan2(x @ v, x @ u))
