"""Box joint limits: from the URDF ``<limit>`` tags or a human-like preset; feasibility checks.

A configuration q (N,) rad is *feasible* when ``lower <= q <= upper`` for every joint (the
passive joints sit at their equilibrium in every configuration the resolvers produce, so their
limits only matter if they exclude it). Unlimited joints have ``-inf`` / ``+inf``.

Angles are compared as given, without wrapping: the arm-angle IK returns angles in (-pi, pi]
(canonical branch), the projected-gradient resolver keeps q continuous from its start.

The human-like preset :func:`human_like_limits` is for the paper's robot (joint names
``shoulder_x``, ``shoulder_y``, ``shoulder_rot``, ``elbow``; conventions of
docs/theory.md, canonical branch). It encodes the paper's remark that a human
does not take the "elbow in" optimum of r_d8..r_d10 (section V): the shoulder may adduct (move
the elbow medially, +shoulder_y) by at most 0.35 rad.
"""

from __future__ import annotations

from typing import Literal, NamedTuple, TypeAlias

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from .robot import Robot


class JointLimits(NamedTuple):
    """lower, upper: (N,) rad in chain order; +-inf where unlimited."""

    lower: jax.Array
    upper: jax.Array


#: what the public API takes as ``limits``: None or ``"none"`` (no limits), ``"urdf"`` (the
#: file's ``<limit>`` tags), ``"human"`` (:data:`HUMAN_LIKE`), or a (lower, upper) pair of (N,)
#: arrays, rad (a :class:`JointLimits` included)
LimitSpec: TypeAlias = (
    Literal["none", "urdf", "human"] | JointLimits | tuple[ArrayLike, ArrayLike] | None
)


#: (lower, upper) rad of the human-like preset, canonical branch of the paper robot:
#: shoulder_x flexion (+, arm forward) / extension (-); shoulder_y adduction (+, elbow toward
#: the body) / abduction (-); shoulder_rot about the upper arm (not limited beyond the
#: canonical range); elbow interior angle, 0.35 rad (~20 deg) fully flexed to pi straight.
HUMAN_LIKE = {
    "shoulder_x": (-1.0, np.pi),
    "shoulder_y": (-0.5 * np.pi, 0.35),
    "shoulder_rot": (-np.pi, np.pi),
    "elbow": (0.35, np.pi),
}


def urdf_limits(robot: Robot) -> JointLimits:
    """The limits parsed from the URDF ``<limit>`` tags (robot.lower / robot.upper)."""
    return JointLimits(jnp.asarray(robot.lower), jnp.asarray(robot.upper))


def human_like_limits(robot: Robot) -> JointLimits:
    """The human-like preset :data:`HUMAN_LIKE` for the paper robot; other joints unlimited.

    Raises ValueError when the robot lacks one of the preset's joint names.
    """
    missing = [name for name in HUMAN_LIKE if name not in robot.joint_names]
    if missing:
        raise ValueError(
            f"the human-like limit preset needs joints {sorted(HUMAN_LIKE)}; robot "
            f"{robot.name!r} has no {missing} (joints: {list(robot.joint_names)})"
        )
    lo = np.full(robot.num_joints, -np.inf)
    hi = np.full(robot.num_joints, np.inf)
    for name, (a, b) in HUMAN_LIKE.items():
        i = robot.joint_names.index(name)
        lo[i], hi[i] = a, b
    return JointLimits(jnp.asarray(lo, robot.dtype), jnp.asarray(hi, robot.dtype))


def resolve_limits(robot: Robot, limits: LimitSpec) -> JointLimits | None:
    """None (no limits), ``"urdf"``, ``"human"`` or a (lower, upper) pair -> JointLimits.

    Returns None when no joint is limited (so callers can skip the feasibility work).
    """
    if limits is None or (isinstance(limits, str) and limits == "none"):
        return None
    if isinstance(limits, str):
        if limits == "urdf":
            out = urdf_limits(robot)
        elif limits == "human":
            out = human_like_limits(robot)
        else:
            raise ValueError(
                f"limits must be None, 'none', 'urdf', 'human' or (lower, upper), got {limits!r}"
            )
    else:
        try:
            lo, hi = limits
        except (TypeError, ValueError):
            raise ValueError(
                f"limits must be None, 'urdf', 'human' or (lower, upper), got {limits!r}"
            ) from None
        out = JointLimits(jnp.asarray(lo, robot.dtype), jnp.asarray(hi, robot.dtype))
    N = robot.num_joints
    if out.lower.shape != (N,) or out.upper.shape != (N,):
        raise ValueError(
            f"limits lower / upper must have shape ({N},), got "
            f"{out.lower.shape} / {out.upper.shape}"
        )
    lo, hi = np.asarray(out.lower), np.asarray(out.upper)
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
        bad = [robot.joint_names[i] for i in np.flatnonzero(~(lo <= hi))]
        raise ValueError(f"limits have lower > upper (or NaN) for joints {bad}")
    if np.all(np.isinf(lo)) and np.all(np.isinf(hi)):
        return None
    return out


def limit_margin(limits: JointLimits, q: jax.Array) -> jax.Array:
    """Signed distance to the box, rad: min over joints of min(q - lower, upper - q), (...,).

    Positive inside, negative outside (the largest violation), +inf when nothing is limited,
    NaN when q has NaN.
    """
    q = jnp.asarray(q)
    m = jnp.minimum(q - limits.lower, limits.upper - q)
    return jnp.min(m, axis=-1)


def within_limits(limits: JointLimits | None, q: jax.Array, tol: float = 0.0) -> jax.Array:
    """(...,) bool: q (..., N) inside the box (to ``tol`` rad); True everywhere for None."""
    q = jnp.asarray(q)
    if limits is None:
        return ~jnp.any(jnp.isnan(q), axis=-1)
    return limit_margin(limits, q) >= -tol
