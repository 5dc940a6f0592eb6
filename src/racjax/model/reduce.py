"""A URDF tree -> the serial chain from a base link to a tip link, the rest locked and lumped.

The chain is the moving joints (revolute, continuous, prismatic) on the path from ``base`` to
``tip`` that are not named in ``locked``. Every other joint is locked at a constant value:
``locked[name]`` when given, else ``multiplier * value(master) + offset`` for a ``<mimic>``
joint, else 0 (floating and planar joints at identity). The rigid subtree a locked or fixed
joint carries is lumped into the chain body it hangs from (composite mass, centre of mass and
inertia: what ``pinocchio.buildReducedModel`` does); bodies on the fixed side of the first
chain joint (the base, the root and everything hanging from them) drop out, since they never
move. The joints between the root and the base are locked too and place the base: positions
stay in the root link's frame.

:func:`reduce_tree` returns a :class:`Chain`: the numbers of a
:class:`~racjax.model.robot.Robot` plus what was done (locked values, lumped links) for
``racjax robot`` to report.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .tree import Inertial, Joint, UrdfTree

LockSpec = "Mapping[str, float] | Sequence[str] | None"


@dataclass(frozen=True)
class Chain:
    """The reduced chain (N moving joints), frames and units of :class:`~racjax.Robot`.

    origin_xyz (N, 3), origin_rot (N, 3, 3), axis (N, 3), lower / upper (N,): joint i in the
    frame of joint i - 1 (the root link frame for i = 0); link_mass (N,), link_com (N, 3),
    link_inertia (N, 3, 3): the composite body moved by joint i in joint frame i; tip_T (4, 4):
    the tip link in the last joint frame. joint_types: URDF type per chain joint.
    locked: {joint: value} of every locked joint (rad or m; 0 for floating / planar).
    lumped: per chain joint, the (link, mass kg) of every link rigidly carried by it.
    dropped_mass: total mass on the fixed side (not part of the model), kg.
    """

    joint_names: tuple
    joint_types: tuple
    link_names: tuple
    origin_xyz: np.ndarray
    origin_rot: np.ndarray
    axis: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    link_mass: np.ndarray
    link_com: np.ndarray
    link_inertia: np.ndarray
    tip_T: np.ndarray
    base: str
    locked: dict
    lumped: tuple
    dropped_mass: float


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation about a unit axis (Rodrigues), NumPy."""
    x, y, z = axis
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def joint_transform(joint: Joint, value: float) -> np.ndarray:
    """(4, 4) child link frame in the parent link frame with the joint at ``value``."""
    motion = np.eye(4)
    if joint.type in ("revolute", "continuous"):
        motion[:3, :3] = axis_angle(joint.axis, value)
    elif joint.type == "prismatic":
        motion[:3, 3] = joint.axis * value
    return joint.origin @ motion


def combine(bodies: Sequence[tuple[float, np.ndarray, np.ndarray]]):
    """Composite (mass, com, inertia about com) of rigid bodies given in one frame."""
    mass = sum(m for m, _, _ in bodies)
    if mass == 0.0:  # massless bodies: only their rotational inertia (as written) adds up
        return 0.0, np.zeros(3), sum((i for _, _, i in bodies), np.zeros((3, 3)))
    com = sum(m * c for m, c, _ in bodies) / mass
    inertia = np.zeros((3, 3))
    for m, c, inertia_c in bodies:
        r = c - com
        inertia += inertia_c + m * (np.dot(r, r) * np.eye(3) - np.outer(r, r))
    return mass, com, 0.5 * (inertia + inertia.T)


def _in_frame(T: np.ndarray, body: Inertial):
    R = T[:3, :3]
    return body.mass, R @ body.com + T[:3, 3], R @ body.inertia @ R.T


def _check_body(joint: str, links: list, inertia: np.ndarray) -> None:
    """Refuse a chain body whose inertia is not positive semi-definite; warn when it violates
    the triangle inequality (physically impossible, numerically harmless)."""
    principal = np.linalg.eigvalsh(inertia)
    tol = 1e-12 * max(1.0, float(np.max(np.abs(principal))))
    a, b, c = principal
    names = ", ".join(ln if isinstance(ln, str) else ln[0] for ln in links)
    if a < -tol:
        raise ValueError(
            f"the body moved by joint {joint!r} (links {names}) has a non-physical inertia: "
            f"principal moments {principal.tolist()} kg m^2 must be non-negative"
        )
    if a + b < c - tol:
        warnings.warn(
            f"the body moved by joint {joint!r} (links {names}) has principal moments of "
            f"inertia {principal.tolist()} kg m^2 that violate the triangle inequality "
            "(not physical; used as written, as Pinocchio does)",
            stacklevel=4,
        )


def _lock_spec(tree: UrdfTree, locked) -> dict:
    if locked is None:
        return {}
    if isinstance(locked, str):
        locked = [locked]
    if isinstance(locked, Mapping):
        spec = dict(locked)
    else:
        spec = {}
        for name in locked:
            if not isinstance(name, str):
                raise ValueError(f"locked: expected joint names or {{name: value}}, got {name!r}")
            spec[name] = 0.0
    out = {}
    for name, value in spec.items():
        joint = tree.joints.get(name)
        if joint is None:
            raise ValueError(f"locked joint {name!r} is not a joint of the file")
        if joint.type == "fixed":
            raise ValueError(f"locked joint {name!r} is a fixed joint: nothing to lock")
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise ValueError(
                f"locked joint {name!r}: value must be a number, got {value!r}"
            ) from None
        if not np.isfinite(value):
            raise ValueError(f"locked joint {name!r}: value must be finite, got {value}")
        if joint.type in ("floating", "planar") and value != 0.0:
            raise ValueError(
                f"locked joint {name!r} is {joint.type}: it can only be locked at identity (0)"
            )
        out[name] = value
    return out


def _joint_values(tree: UrdfTree, chain: set, locked: dict) -> dict:
    """Value of every locked joint (not in ``chain``)."""
    values: dict = {}

    def value(name: str, trail: tuple = ()) -> float:
        if name in values:
            return values[name]
        joint = tree.joints[name]
        if name in locked:
            v = locked[name]
        elif joint.type in ("fixed", "floating", "planar"):
            v = 0.0
        elif joint.mimic is not None:
            master = joint.mimic.joint
            if master not in tree.joints:
                raise ValueError(
                    f"joint {name!r} mimics joint {master!r}, which is not in the file; "
                    f"lock {name!r} to give it a value"
                )
            if master in trail:
                raise ValueError(f"joint {name!r}: <mimic> joints form a cycle through {master!r}")
            if master in chain:
                raise ValueError(
                    f"joint {name!r} (locked, off the chain) mimics chain joint {master!r}: "
                    f"its value would follow a chain coordinate; lock {master!r} or {name!r}"
                )
            v = joint.mimic.multiplier * value(master, (*trail, name)) + joint.mimic.offset
        else:
            v = 0.0
        values[name] = v
        return v

    for name in tree.joints:
        if name not in chain:
            value(name)
    return values


def reduce_tree(tree: UrdfTree, tip: str, base: str | None = None, locked=None) -> Chain:
    """The chain from ``base`` (default: the root link) to ``tip``; see the module docstring.

    Raises ValueError naming the element: unknown tip or base, a tip not below the base, a
    floating / planar / mimic joint on the chain, a locked joint not in the file, a chain
    without moving joints.
    """
    base = tree.root if base is None else base
    for role, name in (("tip", tip), ("base", base)):
        if name not in tree.links:
            raise ValueError(
                f"{role} link {name!r} is not a link of the file "
                f"(links: {', '.join(list(tree.links)[:12])}"
                f"{', ...' if len(tree.links) > 12 else ''})"
            )
    path = tree.path(base, tip)
    if path is None:
        raise ValueError(f"tip link {tip!r} is not below the base link {base!r}")
    lock = _lock_spec(tree, locked)
    chain_joints = []
    for name in path:
        joint = tree.joints[name]
        if name in lock or joint.type == "fixed":
            continue
        if joint.type in ("floating", "planar"):
            raise ValueError(
                f"joint {name!r} on the chain from {base!r} to {tip!r} is {joint.type}: "
                "only revolute, continuous and prismatic joints can be chain joints "
                "(lock it to place the base)"
            )
        if joint.mimic is not None:
            raise ValueError(
                f"joint {name!r} on the chain mimics joint {joint.mimic.joint!r}: a coupled "
                f"joint cannot be a chain coordinate; lock {name!r} (and set its value)"
            )
        chain_joints.append(name)
    if not chain_joints:
        raise ValueError(
            f"no moving (revolute, continuous, prismatic) joint between {base!r} and {tip!r}"
        )
    index = {name: k for k, name in enumerate(chain_joints)}
    values = _joint_values(tree, set(chain_joints), lock)

    # body[link]: the chain joint whose body carries the link (-1: the fixed side);
    # frame[link]: (4, 4) link frame in that body's joint frame (the root frame for -1).
    body = {tree.root: -1}
    frame = {tree.root: np.eye(4)}
    stack = [tree.root]
    while stack:
        link = stack.pop()
        for jname in tree.child_joints[link]:
            joint = tree.joints[jname]
            if jname in index:
                body[joint.child], frame[joint.child] = index[jname], np.eye(4)
            else:
                body[joint.child] = body[link]
                frame[joint.child] = frame[link] @ joint_transform(joint, values[jname])
            stack.append(joint.child)

    N = len(chain_joints)
    origins = []
    for name in chain_joints:
        joint = tree.joints[name]
        origins.append(frame[joint.parent] @ joint.origin)
    members: list[list] = [[] for _ in range(N)]
    lumped: list[list] = [[] for _ in range(N)]
    dropped = 0.0
    for link, inertial in tree.links.items():
        k = body[link]
        mass = 0.0 if inertial is None else inertial.mass
        if k < 0:
            dropped += mass
            continue
        if inertial is not None:
            members[k].append(_in_frame(frame[link], inertial))
        if link != tree.joints[chain_joints[k]].child:
            lumped[k].append((link, mass))
    composite = [combine(b) for b in members]
    for k, (_, _, inertia) in enumerate(composite):
        _check_body(chain_joints[k], [tree.joints[chain_joints[k]].child, *lumped[k]], inertia)
    joints = [tree.joints[n] for n in chain_joints]
    return Chain(
        joint_names=tuple(chain_joints),
        joint_types=tuple(j.type for j in joints),
        link_names=tuple(j.child for j in joints),
        origin_xyz=np.array([T[:3, 3] for T in origins]),
        origin_rot=np.array([T[:3, :3] for T in origins]),
        axis=np.array([j.axis for j in joints]),
        lower=np.array([j.lower for j in joints]),
        upper=np.array([j.upper for j in joints]),
        link_mass=np.array([c[0] for c in composite]),
        link_com=np.array([c[1] for c in composite]),
        link_inertia=np.array([c[2] for c in composite]),
        tip_T=frame[tip].copy(),
        base=base,
        locked={n: v for n, v in values.items() if tree.joints[n].type != "fixed"},
        lumped=tuple(tuple(x) for x in lumped),
        dropped_mass=dropped,
    )
