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

Inertia checks, on every link that enters a chain body (before lumping, which could hide a
bad link inside a physical composite) and on every composite body: an inertia that is not
positive semi-definite (a principal moment below zero) is refused, naming the link or body;
principal moments that violate the triangle inequality are accepted with a warning (not
physical, but used as written, as Pinocchio does). A chain whose mass matrix is singular at
every configuration (e.g. all bodies massless: every measure would be NaN) is refused
(:func:`_check_mass_matrix`).

:func:`reduce_tree` returns a :class:`Chain`: the numbers of a
:class:`~racjax.model.robot.Robot` plus what was done (locked values, lumped links) for
``racjax robot`` to report.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TypeAlias

import numpy as np

from .tree import Inertial, Joint, UrdfTree

#: what the loaders take as ``locked``: {joint: value} (rad or m), joint names (locked at 0;
#: one name as a string), or None
LockSpec: TypeAlias = Mapping[str, float] | Sequence[str] | None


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


def inertia_problem(inertia: np.ndarray) -> str | None:
    """What is unphysical about a (3, 3) symmetric inertia (kg m^2): "negative" (a principal
    moment below zero), "triangle" (principal moments a <= b <= c with a + b < c), or None;
    both tests allow a rounding of 1e-12 of the largest moment."""
    a, b, c = np.linalg.eigvalsh(inertia)
    tol = 1e-12 * max(1.0, abs(a), abs(c))
    if a < -tol:
        return "negative"
    return "triangle" if a + b < c - tol else None


def check_inertia(inertia: np.ndarray, what: str) -> str | None:
    """Refuse (ValueError) an inertia that is not positive semi-definite; warn (UserWarning)
    when it violates the triangle inequality. ``what`` names the body. Returns
    :func:`inertia_problem`'s verdict ("triangle" or None)."""
    problem = inertia_problem(inertia)
    moments = np.linalg.eigvalsh(inertia).tolist() if problem else []
    if problem == "negative":
        raise ValueError(
            f"{what} has a non-physical inertia: principal moments {moments} kg m^2 "
            "must be non-negative"
        )
    if problem == "triangle":
        warnings.warn(
            f"{what} has principal moments of inertia {moments} kg m^2 that violate the "
            "triangle inequality (not physical; used as written, as Pinocchio does)",
            stacklevel=3,
        )
    return problem


def _check_body(tree: UrdfTree, joint: str, links: list, inertia: np.ndarray) -> None:
    """Refuse a chain body whose inertia is not positive semi-definite; warn when it violates
    the triangle inequality (physically impossible, numerically harmless), unless a link of it
    already did (each link is checked before lumping, :func:`check_inertia`)."""
    names = [ln if isinstance(ln, str) else ln[0] for ln in links]
    if inertia_problem(inertia) == "triangle" and any(
        tree.links[ln] is not None and inertia_problem(tree.links[ln].inertia) == "triangle"
        for ln in names
    ):
        return
    check_inertia(inertia, f"the body moved by joint {joint!r} (links {', '.join(names)})")


def _check_mass_matrix(names: list, joints: list, origins: list, composite: list) -> None:
    """Refuse a chain whose mass matrix M(q) is singular at every configuration (every RAC
    measure would be NaN: the modal analysis needs M_aa and the passive Schur complement
    positive definite). Exact necessary conditions on the diagonal M_kk(q) > 0, in the root
    frame at q = 0 (joint k moves the bodies k..N-1):

    * the bodies moved by joint k have some mass or inertia (else M_kk = 0 everywhere);
    * a prismatic joint moves some mass (M_kk is that mass);
    * the last joint, revolute, has inertia about its own axis (M_kk is that, constant).
    """
    W_T = np.eye(4)
    world = []  # (mass, com (3,), inertia (3, 3)) of each body in the root frame
    frames = []
    for T, (mass, com, inertia) in zip(origins, composite, strict=True):
        W_T = W_T @ T
        frames.append(W_T.copy())
        R = W_T[:3, :3]
        world.append((mass, R @ com + W_T[:3, 3], R @ inertia @ R.T))
    N = len(names)
    for k in range(N):
        mass, com, inertia = combine(world[k:])
        moved = [j.child for j in joints[k:]]
        links = ", ".join(moved[:6]) + (", ..." if len(moved) > 6 else "")
        why = None
        if mass == 0.0 and not np.any(inertia):
            why = f"moves no mass and no inertia (links {links})"
        elif joints[k].type == "prismatic" and mass == 0.0:
            why = f"is prismatic and moves no mass (links {links})"
        elif k == N - 1 and joints[k].type != "prismatic":
            a = frames[k][:3, :3] @ joints[k].axis
            r = com - frames[k][:3, 3]
            about_axis = a @ inertia @ a + mass * float(np.sum(np.cross(r, a) ** 2))
            if about_axis <= 1e-12 * (np.trace(inertia) + mass * float(r @ r)):
                why = f"moves no inertia about its axis (links {links})"
        if why is not None:
            raise ValueError(
                f"chain joint {names[k]!r} {why}: the mass matrix is singular at every "
                "configuration, so no RAC measure is defined; give the chain bodies "
                "mass and inertia"
            )


def _lock_spec(tree: UrdfTree, locked: LockSpec) -> dict:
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


def reduce_tree(
    tree: UrdfTree, tip: str, base: str | None = None, locked: LockSpec = None
) -> Chain:
    """The chain from ``base`` (default: the root link) to ``tip``; see the module docstring.

    Raises ValueError naming the element: unknown (or empty) tip or base, a tip not below the
    base, a floating / planar / mimic joint on the chain, a locked joint not in the file, a
    chain without moving joints, a non-physical inertia, a chain whose mass matrix is singular
    everywhere (module docstring).
    """
    base = tree.root if base is None else base
    for role, name in (("tip", tip), ("base", base)):
        if name == "":
            raise ValueError(f"{role} link: the name is empty (name a link of the file)")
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
            check_inertia(inertial.inertia, f"link {link!r}")  # before lumping hides it
            members[k].append(_in_frame(frame[link], inertial))
        if link != tree.joints[chain_joints[k]].child:
            lumped[k].append((link, mass))
    composite = [combine(b) for b in members]
    for k, (_, _, inertia) in enumerate(composite):
        _check_body(
            tree, chain_joints[k], [tree.joints[chain_joints[k]].child, *lumped[k]], inertia
        )
    joints = [tree.joints[n] for n in chain_joints]
    _check_mass_matrix(chain_joints, joints, origins, composite)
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
