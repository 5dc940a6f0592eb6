"""Closed-form position IK of a four-joint arm with one joint free: every branch by construction.

The self-motion of a four-joint arm at a tip r_d is a curve in joint space. Taking the first
active joint's angle q_free as the curve's parameter (IKFast's "free joint"), the other three
joints solve a three-joint position IK, here in closed form with all its solutions, so every
configuration of the self-motion set is one of them at its q_free.

Decomposition (:func:`find_decomposition`): the four active joints (free, a, b, c) are revolute
and the axes of a and b intersect in a point c0 (TALOS, TIAGo, PR2, Romeo, the paper arm). In
product-of-exponentials form, with every active joint at zero and the passive joints at their
equilibrium (the *home* pose, world frame; a joint's axis is its frame's origin and axis there),

    tip(q) = X_free(q_free) X_a(q_a) X_b(q_b) X_c(q_c) tip_home,

``X_j(theta)`` the rotation by theta about joint j's axis. With q_free fixed the target
``p = X_free(-q_free) r_d`` must be reached by ``X_a X_b X_c``. Rotations about axes through c0
keep distances to c0, so ``|X_c(q_c) tip_home - c0| = |p - c0|``: an equation in q_c alone,
``A cos q_c + B sin q_c = C`` (Paden-Kahan subproblem 3; A, B from the home geometry, C from
|p - c0|), with the two solutions ``q_c = atan2(B, A) +- acos(C / rho)``, rho = sqrt(A^2 + B^2),
wherever the *elbow discriminant* ``rho - |C|`` is >= 0 (any offset of the elbow). Then the
two rotations about the intersecting axes a, b that take ``x = X_c(q_c) tip_home`` to p
(subproblem 2): ``z - c0 = alpha w_a + beta w_b +- gamma w_a x w_b``, two solutions wherever the
*shoulder discriminant* ``gamma^2 |w_a x w_b|^2`` is >= 0, and q_b, q_a from the rotations
taking x - c0 to z - c0 about w_b and z - c0 to p - c0 about w_a (subproblem 1).

Branch labels (stable, physical): ``label = 2 * e + s`` with ``e = 0`` for the elbow solution
``atan2(B, A) + acos(.)`` and 1 for ``- acos(.)``, ``s = 0`` for ``+gamma`` and 1 for
``-gamma``: :data:`BRANCH_NAMES`. A label is a branch of the three-joint IK at fixed q_free;
along q_free its configurations are continuous on the arcs where both discriminants are
positive, and at a fold (a discriminant's zero) two labels meet: at an elbow fold the labels
with e flipped (same s), at a shoulder fold those with s flipped (same e).

Everything here is pure, single-configuration and jit-able (batch with ``jax.vmap`` at the call
site, :mod:`racjax.batch.free_joint`); :func:`find_decomposition` reads the model's numbers
eagerly (NumPy, outside ``jax.jit``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model.robot import Robot
from ..model.structure import Found, find_general_arm, missing
from ..rbd.kinematics import forward_kinematics
from ..util.lanes import cross, dot, vadd, vscale, vsub
from .arm_angle import REFERENCE_DOWN, REFERENCE_FALLBACK

#: two axes intersect when their distance is at most this, m (URDF numbers are given to ~1e-9)
INTERSECT_TOL = 1e-9
#: axes are parallel (no intersection point) when |w_a x w_b| is below this
PARALLEL_TOL = 1e-6
#: a point is on an axis when its distance from it is below this, m (degenerate subproblem 3)
ON_AXIS_TOL = 1e-6
#: the four labels (:func:`solve`'s branch axis), ``label = 2 * elbow + shoulder``
BRANCH_NAMES = ("elbow+ shoulder+", "elbow+ shoulder-", "elbow- shoulder+", "elbow- shoulder-")
NUM_BRANCHES = 4


TWO_PI = 2.0 * np.pi


class Decomposition(NamedTuple):
    """Static description of the closed-form IK: joint indices into the chain.

    free: the free joint (the first active one); pair: the two joints with intersecting axes;
    last: the fourth active joint (subproblem 3); elbow: the elbow point's joint (the arm
    angle's e, ``robot.elbow_joint``); active: the four active joints in chain order.
    """

    free: int
    pair: tuple[int, int]
    last: int
    elbow: int
    active: tuple[int, int, int, int]


class Geometry(NamedTuple):
    """The home-pose geometry of a :class:`Decomposition` (world frame, m; traced arrays).

    points (4, 3), axes (4, 3): a point on and the unit direction of each active joint's axis
    (free, a, b, c order); centre (3,): c0, the intersection of axes a and b; tip (3,): the tip
    at home; elbow (3,): the elbow point at home; shoulder (3,): the shoulder point s.
    """

    points: jax.Array
    axes: jax.Array
    centre: jax.Array
    tip: jax.Array
    elbow: jax.Array
    shoulder: jax.Array


def _line_distance(p1, w1, p2, w2) -> tuple[float, np.ndarray]:
    """(distance between two lines, the midpoint of their common perpendicular) (NumPy)."""
    n = np.cross(w1, w2)
    nn = n @ n
    d = p2 - p1
    if nn < PARALLEL_TOL**2:
        return float(np.linalg.norm(np.cross(d, w1))), p1
    t1 = np.cross(d, w2) @ n / nn
    t2 = np.cross(d, w1) @ n / nn
    x1, x2 = p1 + t1 * w1, p2 + t2 * w2
    return float(np.linalg.norm(x1 - x2)), 0.5 * (x1 + x2)


def _home(robot: Robot, active) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    frames = forward_kinematics(robot, robot.rest_configuration())
    idx = list(active)
    return np.asarray(frames.W_p)[idx], np.asarray(frames.W_axis)[idx], np.asarray(frames.W_tip)


def find_decomposition(robot: Robot) -> Found[Decomposition]:
    """The :class:`Decomposition` of the robot's arm, or the reason there is none.

    Read from the model's numbers at the home pose (active joints at zero, passive ones at
    equilibrium), eagerly: four revolute active joints (:func:`racjax.model.structure.
    find_general_arm`), the axes of the second and third intersecting (distance <=
    :data:`INTERSECT_TOL`, not parallel), and neither the tip nor that intersection point on
    the fourth axis.
    """
    found = find_general_arm(robot)
    if found.value is None:
        return missing(found.reason)
    active, elbow = found.value
    names = [robot.joint_names[i] for i in active]
    sliding = [n for n, i in zip(names, active, strict=True) if robot.prismatic[i]]
    if sliding:
        return missing(
            f"prismatic active joint(s) {sliding}: the closed-form IK needs four revolute joints"
        )
    P, W, tip = _home(robot, active)
    dist, centre = _line_distance(P[1], W[1], P[2], W[2])
    if np.linalg.norm(np.cross(W[1], W[2])) < PARALLEL_TOL:
        return missing(
            f"the axes of {names[1]!r} and {names[2]!r} are parallel (no intersection point)"
        )
    if dist > INTERSECT_TOL:
        return missing(
            f"the axes of {names[1]!r} and {names[2]!r} do not intersect (distance {dist:.3g} m);"
            " the general three-joint IK (no intersecting pair) is not implemented"
        )
    for what, x in (("the tip", tip), ("the intersection point", centre)):
        off = x - P[3] - ((x - P[3]) @ W[3]) * W[3]
        if np.linalg.norm(off) < ON_AXIS_TOL:
            return missing(f"{what} lies on the axis of {names[3]!r}: its angle is not determined")
    a0, a1, a2, a3 = active
    return Found(Decomposition(a0, (a1, a2), a3, elbow, (a0, a1, a2, a3)))


def describe(robot: Robot) -> str:
    """One line for ``racjax robot``: which IK route the arm gets and why."""
    return describe_decomposition(find_decomposition(robot), robot.joint_names)


def describe_decomposition(found: Found[Decomposition], joint_names: tuple[str, ...]) -> str:
    """The line of :func:`describe` for a decomposition already found (or its reason)."""
    dec, n = found.value, joint_names
    if dec is None:
        return f"multi-start numerical IK (no closed-form free-joint decomposition: {found.reason})"
    return (
        f"closed-form free-joint IK: {n[dec.free]!r} free, the axes of {n[dec.pair[0]]!r} and "
        f"{n[dec.pair[1]]!r} intersect, {n[dec.last]!r} from the distance to their "
        "intersection (4 branches: elbow +-, shoulder +-)"
    )


def geometry(robot: Robot, dec: Decomposition) -> Geometry:
    """The home-pose :class:`Geometry` (traceable: depends on the robot's numbers)."""
    frames = forward_kinematics(robot, robot.rest_configuration())
    idx = jnp.asarray(dec.active)
    points, axes = frames.W_p[idx], frames.W_axis[idx]
    p1, w1, p2, w2 = points[1], axes[1], points[2], axes[2]
    n = jnp.cross(w1, w2)
    nn = n @ n
    d = p2 - p1
    x1 = p1 + (jnp.cross(d, w2) @ n / nn) * w1
    x2 = p2 + (jnp.cross(d, w1) @ n / nn) * w2
    return Geometry(
        points,
        axes,
        0.5 * (x1 + x2),
        frames.W_tip,
        frames.W_p[dec.elbow],
        frames.W_p[dec.free],
    )


class Solutions(NamedTuple):
    """The closed-form IK at one (tip, q_free), per branch label (leading axis 4, label order).

    q: (4, 4) active joints (free, a, b, c), rad, wrapped into [-pi, pi] (NaN never: where a
    branch does not exist its discriminant is clipped and q is the nearest fold's).
    exists: (4,) both discriminants >= 0. margin: (4,) min of the two discriminants, m^2
    (continuous in q_free; its sign is ``exists``): the function whose zeros are the folds.
    """

    q: jax.Array
    exists: jax.Array
    margin: jax.Array


# Vectors of the closed-form IK as tuples of three scalars (:mod:`racjax.util.lanes`): under
# ``vmap`` every component is a lane vector (structure of arrays), which XLA:CPU runs several
# times faster than (B, 3) arrays with their length-3 reductions.


def _vec(a: jax.Array) -> tuple:
    return a[..., 0], a[..., 1], a[..., 2]


def _rotated(point, axis, c, s, x) -> tuple:
    """x rotated about the line through point along the unit axis by the angle of cos c, sin s
    (Rodrigues: c v + s k x v + (1 - c) (k . v) k, v = x - point)."""
    v = vsub(x, point)
    turned = vadd(vadd(point, vscale(c, v)), vscale(s, cross(axis, v)))
    return vadd(turned, vscale((1.0 - c) * dot(axis, v), axis))


def _angle_about(axis, x, y):
    """The angle (rad) of the rotation about the unit axis (through the origin) taking the
    component of x normal to the axis onto that of y (Paden-Kahan subproblem 1)."""
    xp = vsub(x, vscale(dot(axis, x), axis))
    yp = vsub(y, vscale(dot(axis, y), axis))
    return jnp.arctan2(dot(axis, cross(xp, yp)), dot(xp, yp))


def solve_label(
    geo: Geometry, tip: jax.Array, q_free: jax.Array, label: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """The solution of one branch label () int (traceable) at the free joint's q_free () rad:
    (q (4,) rad wrapped into [-pi, pi], margin () m^2, >= 0 where the label exists), the
    label's row of :func:`solve`."""
    elbow_sign = 1.0 - 2.0 * (label // 2)
    shoulder_sign = 1.0 - 2.0 * (label % 2)
    pts = [_vec(geo.points[k]) for k in range(4)]
    axs = [_vec(geo.axes[k]) for k in range(4)]
    c0, tip_home, x = _vec(geo.centre), _vec(geo.tip), _vec(tip)
    p = _rotated(pts[0], axs[0], jnp.cos(q_free), -jnp.sin(q_free), x)
    # subproblem 3: |X_c(q_c) tip_home - c0| = |p - c0|
    wc, pc = axs[3], pts[3]
    t, c = vsub(tip_home, pc), vsub(c0, pc)
    ht, hc = dot(t, wc), dot(c, wc)
    tp, cp = vsub(t, vscale(ht, wc)), vsub(c, vscale(hc, wc))
    A, B = dot(cp, tp), dot(cp, cross(wc, tp))
    pc0 = vsub(p, c0)
    C = 0.5 * ((ht - hc) ** 2 + dot(tp, tp) + dot(cp, cp) - dot(pc0, pc0))
    rho = jnp.sqrt(A * A + B * B)
    elbow_margin = rho - jnp.abs(C)
    cos_spread = C / rho
    inside = jnp.abs(cos_spread) < 1.0
    at_fold = jnp.where(cos_spread > 0, 0.0, jnp.pi)
    spread = jnp.where(inside, jnp.arccos(jnp.where(inside, cos_spread, 0.0)), at_fold)
    q_c = jnp.arctan2(B, A) + elbow_sign * spread
    # subproblem 2: X_b(q_b) u = z = X_a(-q_a) v
    v = pc0
    wa, wb = axs[1], axs[2]
    ab = dot(wa, wb)
    normal = cross(wa, wb)
    cross2 = dot(normal, normal)
    u = vsub(_rotated(pc, wc, jnp.cos(q_c), jnp.sin(q_c), tip_home), c0)
    wbu, wav = dot(wb, u), dot(wa, v)
    alpha = (ab * wbu - wav) / (ab * ab - 1.0)
    beta = (ab * wav - wbu) / (ab * ab - 1.0)
    r2 = 0.5 * (dot(u, u) + dot(v, v))  # equal at a solution; the mean is symmetric in the two
    g2 = (r2 - alpha * alpha - beta * beta - 2.0 * alpha * beta * ab) / cross2
    # (a zero derivative, not NaN, where the branch does not exist: the margin's jvp)
    gamma = jnp.where(g2 > 0, jnp.sqrt(jnp.where(g2 > 0, g2, 1.0)), 0.0)
    z = vadd(vadd(vscale(alpha, wa), vscale(beta, wb)), vscale(shoulder_sign * gamma, normal))
    q_c = q_c - TWO_PI * jnp.round(q_c / TWO_PI)  # the others are in (-pi, pi] already
    q_f = q_free - TWO_PI * jnp.round(q_free / TWO_PI)
    q = jnp.stack([q_f, _angle_about(wa, z, v), _angle_about(wb, u, z), q_c])
    return q, jnp.minimum(elbow_margin, g2 * cross2)


def solve(geo: Geometry, tip: jax.Array, q_free: jax.Array) -> Solutions:
    """Every solution of the position IK ``tip(q) = tip`` (3,) m with the free joint at q_free
    () rad: :class:`Solutions` (module docstring), the four labels of :func:`solve_label`."""
    q, margin = jax.vmap(lambda lb: solve_label(geo, tip, q_free, lb))(jnp.arange(NUM_BRANCHES))
    return Solutions(q, margin >= 0, margin)


def _elbow(geo: Geometry, dec: Decomposition, q_active: jax.Array) -> tuple:
    x = _vec(geo.elbow)
    for k in reversed(range(4)):
        if dec.active[k] < dec.elbow:
            c, s = jnp.cos(q_active[k]), jnp.sin(q_active[k])
            x = _rotated(_vec(geo.points[k]), _vec(geo.axes[k]), c, s, x)
    return x


def elbow_point(geo: Geometry, dec: Decomposition, q_active: jax.Array) -> jax.Array:
    """(3,) the elbow point e of active joints q_active (4,) rad: the home elbow point moved
    by the active joints before the elbow joint (a joint does not move its own origin)."""
    return jnp.stack(_elbow(geo, dec, q_active))


def tip_point(geo: Geometry, q_active: jax.Array) -> jax.Array:
    """(3,) the tip of active joints q_active (4,) rad by the product of exponentials."""
    x = _vec(geo.tip)
    for k in reversed(range(4)):
        c, s = jnp.cos(q_active[k]), jnp.sin(q_active[k])
        x = _rotated(_vec(geo.points[k]), _vec(geo.axes[k]), c, s, x)
    return jnp.stack(x)


def arm_angle(
    robot: Robot, geo: Geometry, dec: Decomposition, tip: jax.Array, q_active: jax.Array
) -> jax.Array:
    """psi () rad, unwrapped, of a solution q_active (4,) for the desired tip (3,): the
    general IK's definition (:mod:`racjax.ik.general`, the elbow point about the line from the
    shoulder point to the desired tip; the reference direction and its fallback of
    :func:`racjax.ik.arm_angle.circle_basis`), in component form."""
    s = _vec(geo.shoulder)
    d = vsub(_vec(tip), s)
    d2 = dot(d, d)
    n = vscale(1.0 / jnp.sqrt(jnp.where(d2 > 0, d2, 1.0)), d)
    down, side = REFERENCE_DOWN, REFERENCE_FALLBACK
    nd = cross(n, down)
    vertical = dot(nd, nd) < 1e-12
    g = tuple(jnp.where(vertical, side[i], down[i]) for i in range(3))
    u = vsub(g, vscale(dot(g, n), n))
    u2 = dot(u, u)
    u = vscale(1.0 / jnp.sqrt(jnp.where(u2 > 0, u2, 1.0)), u)
    v = cross(n, u)
    es = vsub(_elbow(geo, dec, q_active), s)
    x = vsub(es, vscale(dot(es, n), n))
    return jnp.arctan2(dot(x, v), dot(x, u))
