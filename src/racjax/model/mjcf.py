"""MJCF (MuJoCo) -> :class:`Robot`: the compiled ``MjModel`` as the same tree a URDF makes.

MuJoCo's own compiler reads the file (``mujoco`` is the optional extra ``racjax[mujoco]``), so
what racjax models is what MuJoCo simulates: the compiled body frames, joint anchors and axes,
``body_mass``, ``body_ipos`` and the principal inertia ``body_inertia`` in the frame
``body_iquat`` (also where MuJoCo computed them from geoms), ranges in radians whatever the
file's ``<compiler angle>``. :func:`mjcf_tree` turns the model into the
:class:`~racjax.model.tree.UrdfTree` the URDF reader makes, :func:`tree_urdf` writes that tree
as URDF text, and the Robot is built from that text by :func:`racjax.model.urdf.parse_urdf`:
chain, locking and lumping are the URDF loader's (:mod:`racjax.model.reduce`), and
``robot.urdf`` holds a URDF that rebuilds the same robot without MuJoCo (map files and lookup
tables store it).

Mapping (q is MuJoCo's ``qpos`` of each hinge and slide joint, same units, same zero):

* **Bodies** are links of the same name (unnamed ones ``#body<id>``); the world body is the
  root link ``world``. A body without joints hangs from its parent by a fixed joint
  ``<body>#fixed``.
* **hinge** -> revolute (``continuous`` when unlimited), **slide** -> prismatic. A hinge turns
  about its anchor ``pos``: the link frame is put at the anchor (the body's inertia and
  children are shifted to match). A joint's ``ref`` is folded into its origin, so q = qpos
  (MuJoCo turns a hinge by qpos - ref from the body as written). Several joints in one body
  become a chain of massless links ``<body>#<joint>``, the last one the body.
* **ball** joints become floating joints: off the chain they are locked at identity (the body
  as written); on the chain they are refused unless named in ``locked`` (at 0, identity).
* **free** joints (only at the top level) are the model's floating base: fixed joints where
  the file puts the body (``qpos0``), always (naming one in ``locked`` is refused); the chain
  is modelled on a fixed base.
* **Passive joints**: by default the chain's hinge and slide joints with nonzero
  ``stiffness``, with ``damping`` as k_v and ``springref`` as the rest value (MuJoCo's spring
  -stiffness (qpos - springref): N m/rad, N m s/rad, rad; N/m, N s/m, m for slides).
  ``passive=`` replaces that choice entirely. Stiffness and damping of other joints (locked,
  or active) are not used: an active joint is driven by the controller.
* **armature** (rotor inertia MuJoCo adds to M's diagonal) is not part of racjax's model: a
  chain joint with nonzero armature is refused, naming it (locked joints may have any).
* **Tip**: a body name (the tip point is the body frame origin) or a site name (the site's
  frame; a body of the same name wins).
* **Equality constraints** that couple a chain joint (``joint``) or weld / connect a body the
  chain moves are refused (active ones, ``eq_active0``); other equality constraints, tendons,
  actuators, ``frictionloss``, ``gravcomp`` and contacts are ignored.
* **Gravity**: the file's ``<option gravity>`` unless ``gravity=`` is given.

Locked hinge and slide joints sit at qpos = 0 unless ``locked`` gives a value (as for URDF).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeAlias
from xml.sax.saxutils import quoteattr

import numpy as np
from numpy.typing import ArrayLike

from .errors import OptionError
from .reduce import Chain, LockSpec, axis_angle, reduce_tree
from .robot import Robot
from .tree import Inertial, Joint, UrdfTree, read_robot_file, rpy_matrix, unit_axis
from .urdf import PassiveSpec, parse_urdf

if TYPE_CHECKING:
    import mujoco

#: what the MJCF functions take as ``path_or_xml``: a file path, MJCF text (starting with
#: ``<``) or a compiled ``mujoco.MjModel``
MjcfSource: TypeAlias = "str | os.PathLike[str] | mujoco.MjModel"

__all__ = [
    "MjcfModel",
    "MujocoMissingError",
    "compile_mjcf",
    "load_mjcf",
    "mjcf_tree",
    "quat_matrix",
    "reduce_mjcf",
    "rotation_rpy",
    "tree_urdf",
]

# mjtJoint
_FREE, _BALL, _SLIDE, _HINGE = 0, 1, 2, 3
# mjtEq
_CONNECT, _WELD, _JOINT = 0, 1, 2
# mjtObj
_OBJ_BODY, _OBJ_JOINT, _OBJ_SITE = 1, 3, 6


class MujocoMissingError(ImportError, ValueError):
    """The ``mujoco`` package is not installed (an ImportError, and a ValueError so that the
    command line reports it as one line like any other bad input)."""


def _mujoco():
    try:
        import mujoco
    except ImportError:
        raise MujocoMissingError(
            "reading MJCF needs the mujoco package: pip install 'racjax[mujoco]'"
        ) from None
    return mujoco


def quat_matrix(quat: Sequence[float] | np.ndarray) -> np.ndarray:
    """MuJoCo quaternion (w, x, y, z), any norm > 0 -> (3, 3) rotation matrix."""
    w, x, y, z = np.asarray(quat, np.float64) / np.linalg.norm(quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_rpy(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> URDF (roll, pitch, yaw) with ``rpy_matrix(rpy) == R`` to rounding
    (4.4e-16 over 20 000 random rotations, half of them within 1e-6 of gimbal lock), also at and
    near gimbal lock (pitch +-pi/2): yaw from the first column, roll from what is left once
    pitch and yaw are undone, so an error of yaw (ill-conditioned there) is taken up by roll."""
    R = np.asarray(R, np.float64)
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    yaw = math.atan2(R[1, 0], R[0, 0])  # atan2(0, 0) = 0 at gimbal lock: roll takes it up
    rest = rpy_matrix((0.0, pitch, yaw)).T @ R  # = Rx(roll)
    roll = math.atan2(rest[2, 1], rest[1, 1])
    return np.array([roll, pitch, yaw])


def _transform(xyz=None, R=None) -> np.ndarray:
    T = np.eye(4)
    if xyz is not None:
        T[:3, 3] = xyz
    if R is not None:
        T[:3, :3] = R
    return T


@dataclass(frozen=True)
class MjcfModel:
    """What racjax reads from a compiled ``MjModel``.

    tree: the model as a :class:`~racjax.model.tree.UrdfTree` (module docstring).
    stiff: {joint: (stiffness, damping, springref)} of the hinge and slide joints with nonzero
        stiffness (N m/rad, N m s/rad, rad; N/m, N s/m, m).
    armature: {joint: armature} of the hinge and slide joints with nonzero armature.
    kind: {joint: "hinge" | "slide" | "ball" | "free"} of every MuJoCo joint.
    free: the free joints (fixed joints in the tree: their body where the file puts it).
    gravity: (3,) the file's gravity, m/s^2.
    equality: ((what, joints, bodies), ...) of the active equality constraints that matter:
        the joints a ``joint`` constraint couples, the bodies a weld / connect holds.
    source: the file name or "MJCF".
    """

    tree: UrdfTree
    stiff: dict
    armature: dict
    kind: dict
    free: tuple
    gravity: np.ndarray
    equality: tuple
    source: str


def mujoco_qpos(model: mujoco.MjModel, robot: Robot, q: ArrayLike) -> np.ndarray:
    """(nq,) MuJoCo's qpos for racjax chain coordinates q (N,) of ``robot`` loaded from
    ``model`` (an ``MjModel``): ball and free joints at qpos0, hinge and slide joints at 0, the
    locked ones at their values, the chain at q (rad, m: racjax's coordinates are qpos)."""
    qpos = model.qpos0.copy()
    values = {model.joint(j).name: 0.0 for j in range(model.njnt) if model.jnt_type[j] >= 2}
    values |= dict(robot.locked_joints)
    values |= dict(zip(robot.joint_names, np.asarray(q).tolist()))
    for name, value in values.items():
        j = model.joint(name).id
        if model.jnt_type[j] >= 2:  # slide, hinge
            qpos[model.jnt_qposadr[j]] = value
    return qpos


def compile_mjcf(path_or_xml: MjcfSource, source: str | None = None) -> tuple[mujoco.MjModel, str]:
    """(``mujoco.MjModel``, source name) of an MJCF file, MJCF text or an ``MjModel``.

    A path is checked as every robot file is (a regular file of at most 64 MB, UTF-8;
    :func:`racjax.model.tree.read_robot_file`) and compiled by MuJoCo from the file, so
    ``<include>`` and mesh paths resolve relative to it. Text is anything that starts with
    ``<``. MuJoCo's compile error becomes a one-line ``ValueError``.
    """
    mujoco = _mujoco()
    if isinstance(path_or_xml, mujoco.MjModel):
        return path_or_xml, source or "MjModel"
    if isinstance(path_or_xml, str) and path_or_xml.lstrip().startswith("<"):
        name, compile_ = source or "MJCF", lambda: mujoco.MjModel.from_xml_string(path_or_xml)
    else:
        path = os.fspath(path_or_xml)
        read_robot_file(path)  # refuse devices, FIFOs, huge and non-UTF-8 files first
        name, compile_ = source or path, lambda: mujoco.MjModel.from_xml_path(path)
    try:
        return compile_(), name
    except ValueError as exc:
        message = " ".join(str(exc).split())
        raise ValueError(f"{name}: MuJoCo could not compile the model: {message}") from None


def _names(model, obj: int, count: int, prefix: str) -> list[str]:
    mujoco = _mujoco()
    return [mujoco.mj_id2name(model, obj, i) or f"#{prefix}{i}" for i in range(count)]


def _fixed(name: str, parent: str, child: str, origin: np.ndarray) -> Joint:
    return Joint(name, "fixed", parent, child, origin, np.array([1.0, 0.0, 0.0]), -np.inf,
                 np.inf, None)  # fmt: skip


def _body_inertial(model, b: int, offset: np.ndarray) -> Inertial | None:
    """Body b's compiled inertia in its link frame (``offset``: body frame in link frame)."""
    mass = float(model.body_mass[b])
    moments = np.asarray(model.body_inertia[b], np.float64)
    if mass == 0.0 and not np.any(moments):
        return None
    R = offset[:3, :3] @ quat_matrix(model.body_iquat[b])
    com = offset[:3, :3] @ np.asarray(model.body_ipos[b], np.float64) + offset[:3, 3]
    inertia = R @ np.diag(moments) @ R.T
    return Inertial(mass, com, 0.5 * (inertia + inertia.T))


def mjcf_tree(model: mujoco.MjModel, tip: str | None = None, source: str = "MJCF") -> MjcfModel:
    """The compiled ``MjModel`` as a :class:`MjcfModel` (its tree: module docstring). ``tip``
    naming a site (and no body) adds the site as a massless link fixed to its body."""
    body_names = _names(model, _OBJ_BODY, model.nbody, "body")
    body_names[0] = "world"
    joint_names = _names(model, _OBJ_JOINT, model.njnt, "joint")
    links: dict = {}
    joints: dict = {}
    parent_joint: dict = {}
    child_joints: dict = {}
    link_of: list[str] = [""] * model.nbody  # the URDF link of each body
    offset: list[np.ndarray] = [np.eye(4)] * model.nbody  # body frame in its link frame
    stiff, armature, kind, free = {}, {}, {}, []
    kinds = {_FREE: "free", _BALL: "ball", _SLIDE: "slide", _HINGE: "hinge"}

    def add_link(name: str, inertial: Inertial | None) -> None:
        if name in links:
            raise ValueError(
                f"{source}: link name {name!r} is used twice (a body named like a generated "
                "link: rename it)"
            )
        links[name] = inertial
        child_joints[name] = []

    def add_joint(joint: Joint) -> None:
        if joint.name in joints:
            raise ValueError(f"{source}: joint name {joint.name!r} is used twice")
        joints[joint.name] = joint
        parent_joint[joint.child] = joint.name
        child_joints[joint.parent].append(joint.name)

    link_of[0] = "world"
    add_link("world", _body_inertial(model, 0, np.eye(4)))
    bodies = []
    for b in range(1, model.nbody):
        parent = int(model.body_parentid[b])
        T = offset[parent] @ _transform(model.body_pos[b], quat_matrix(model.body_quat[b]))
        prev = link_of[parent]
        first, count = int(model.body_jntadr[b]), int(model.body_jntnum[b])
        if count == 0:
            add_link(body_names[b], None)
            add_joint(_fixed(f"{body_names[b]}#fixed", prev, body_names[b], T))
            prev, T = body_names[b], np.eye(4)
        for k, j in enumerate(range(first, first + count)):
            name, jtype = joint_names[j], int(model.jnt_type[j])
            kind[name] = kinds[jtype]
            child = body_names[b] if k == count - 1 else f"{body_names[b]}#{name}"
            add_link(child, None)
            what = f"{source}: joint {name!r}"
            axis = np.array([1.0, 0.0, 0.0])
            lo, hi, anchor = -np.inf, np.inf, np.zeros(3)
            if jtype == _FREE:  # the floating base, held where the file puts the body
                if parent != 0:
                    raise ValueError(f"{what} is a free joint below the top level")
                free.append(name)
                urdf_type, origin = "fixed", T
            elif jtype == _BALL:
                anchor = np.asarray(model.jnt_pos[j], np.float64)
                urdf_type, origin = "floating", T @ _transform(anchor)
            else:
                axis = unit_axis(np.asarray(model.jnt_axis[j], np.float64), what)
                ref = float(model.qpos0[model.jnt_qposadr[j]])
                limited = bool(model.jnt_limited[j])
                if limited:
                    lo, hi = (float(v) for v in model.jnt_range[j])
                if jtype == _HINGE:
                    anchor = np.asarray(model.jnt_pos[j], np.float64)
                    urdf_type = "revolute" if limited else "continuous"
                    origin = T @ _transform(anchor, axis_angle(axis, -ref))
                else:
                    urdf_type = "prismatic"
                    origin = T @ _transform(-axis * ref)
                dof = int(model.jnt_dofadr[j])
                if model.jnt_stiffness[j] != 0.0:
                    spring = float(model.qpos_spring[model.jnt_qposadr[j]])
                    stiff[name] = (
                        float(model.jnt_stiffness[j]),
                        float(model.dof_damping[dof]),
                        spring,
                    )
                if model.dof_armature[dof] != 0.0:
                    armature[name] = float(model.dof_armature[dof])
            add_joint(Joint(name, urdf_type, prev, child, origin, axis, lo, hi, None))
            prev, T = child, _transform(-anchor)
        link_of[b], offset[b] = prev, T
        bodies.append(b)
    for b in bodies:  # inertias once every offset is known
        links[link_of[b]] = _body_inertial(model, b, offset[b])
    if tip is not None and tip not in links:
        site_names = _names(model, _OBJ_SITE, model.nsite, "site")
        if tip in site_names:
            s = site_names.index(tip)
            b = int(model.site_bodyid[s])
            T = offset[b] @ _transform(model.site_pos[s], quat_matrix(model.site_quat[s]))
            add_link(tip, None)
            add_joint(_fixed(f"{tip}#site", link_of[b], tip, T))
    equality: list[tuple[str, tuple[str, ...], tuple[str, ...]]] = []
    for e in range(model.neq):
        if not model.eq_active0[e]:
            continue
        etype, a, c = int(model.eq_type[e]), int(model.eq_obj1id[e]), int(model.eq_obj2id[e])
        if etype == _JOINT:
            equality.append(("joint", tuple(joint_names[i] for i in (a, c) if i >= 0), ()))
        elif etype in (_CONNECT, _WELD):
            held = []
            for i in (a, c):
                if i < 0:
                    continue
                objtype = getattr(model, "eq_objtype", None)  # MuJoCo >= 3.2.3: sites too
                if objtype is not None and int(objtype[e]) == _OBJ_SITE:
                    i = int(model.site_bodyid[i])
                held.append(link_of[i])
            equality.append(("weld" if etype == _WELD else "connect", (), tuple(held)))
    names = bytes(model.names)  # the model name is the first name
    name = names[: names.index(b"\0")].decode() or "robot"
    tree = UrdfTree(
        name=name,
        links=links,
        joints=joints,
        root="world",
        parent_joint=parent_joint,
        child_joints={k: tuple(v) for k, v in child_joints.items()},
    )
    return MjcfModel(
        tree=tree,
        stiff=stiff,
        armature=armature,
        kind=kind,
        free=tuple(free),
        gravity=np.asarray(model.opt.gravity, np.float64).copy(),
        equality=tuple(equality),
        source=source,
    )


def _number(x: float) -> str:
    """A float64 as the shortest decimal that reads back to it (an ``xs:double``)."""
    text = repr(float(x))
    if not math.isfinite(float(x)):
        raise ValueError(f"not a finite number: {text}")
    return text


def _numbers(values) -> str:
    return " ".join(_number(v) for v in values)


def _origin_xml(T: np.ndarray) -> str:
    xyz, rpy = _numbers(T[:3, 3]), _numbers(rotation_rpy(T[:3, :3]))
    return f"<origin xyz={quoteattr(xyz)} rpy={quoteattr(rpy)}/>"


def tree_urdf(tree: UrdfTree, comment: str = "") -> str:
    """A :class:`~racjax.model.tree.UrdfTree` as URDF text that :func:`parse_tree` reads back
    to the same tree (numbers exactly; rotations as rpy, to rounding)."""
    lines = ['<?xml version="1.0"?>']
    if comment:
        lines.append(f"<!-- {comment.replace('--', '- -')} -->")
    lines.append(f"<robot name={quoteattr(tree.name)}>")
    for name, inertial in tree.links.items():
        if inertial is None:
            lines.append(f"  <link name={quoteattr(name)}/>")
            continue
        I = inertial.inertia
        components = {
            "ixx": I[0, 0], "ixy": I[0, 1], "ixz": I[0, 2],
            "iyy": I[1, 1], "iyz": I[1, 2], "izz": I[2, 2],
        }  # fmt: skip
        inertia = " ".join(f'{k}="{_number(v)}"' for k, v in components.items())
        lines += [
            f"  <link name={quoteattr(name)}><inertial>",
            f'    <origin xyz={quoteattr(_numbers(inertial.com))} rpy="0 0 0"/>',
            f'    <mass value="{_number(inertial.mass)}"/><inertia {inertia}/>',
            "  </inertial></link>",
        ]
    for joint in tree.joints.values():
        lines.append(f"  <joint name={quoteattr(joint.name)} type={quoteattr(joint.type)}>")
        lines.append(
            f"    <parent link={quoteattr(joint.parent)}/><child link={quoteattr(joint.child)}/>"
        )
        lines.append(f"    {_origin_xml(joint.origin)}")
        if joint.type in ("revolute", "continuous", "prismatic"):
            lines.append(f"    <axis xyz={quoteattr(_numbers(joint.axis))}/>")
        if joint.type in ("revolute", "prismatic") and np.isfinite(joint.lower):
            lines.append(
                f'    <limit lower="{_number(joint.lower)}" upper="{_number(joint.upper)}" '
                'effort="0" velocity="0"/>'
            )
        lines.append("  </joint>")
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def _with_locks(locked: LockSpec) -> dict | list | str | None:
    """``locked`` as reduce_tree takes it (a copy)."""
    if locked is None or isinstance(locked, str):
        return locked
    return dict(locked) if isinstance(locked, Mapping) else list(locked)


def _locked_names(locked: LockSpec) -> set:
    if locked is None:
        return set()
    if isinstance(locked, str):
        return {locked}
    return set(locked)


def _check_ball_joints(mj: MjcfModel, tip: str, base: str | None, locked: LockSpec) -> None:
    tree = mj.tree
    start = tree.root if base is None else base
    if tip not in tree.links or start not in tree.links:
        return  # reduce_tree names the unknown link
    held = _locked_names(locked)
    for name in tree.path(start, tip) or []:
        if mj.kind.get(name) == "ball" and name not in held:
            head = (
                f"joint {name!r} on the chain from {start!r} to {tip!r} is a MuJoCo ball "
                "joint: only hinge and slide joints can be chain joints (lock it at identity: "
            )
            raise OptionError(f"{head}locked=[{name!r}])", cli=f"{head}--lock {name})")


def _check_chain(mj: MjcfModel, chain: Chain) -> None:
    """Refuse what the chain model cannot represent: armature, coupling equality constraints."""
    for name in chain.joint_names:
        if name in mj.armature:
            raise ValueError(
                f"{mj.source}: chain joint {name!r} has armature {mj.armature[name]:g} (rotor "
                "inertia added to the mass matrix), which racjax's model does not have: set "
                "it to 0 in the file or lock the joint"
            )
    moved = set(chain.link_names) | {link for body in chain.lumped for link, _ in body}
    for what, joints, links in mj.equality:
        coupled = [j for j in joints if j in chain.joint_names]
        if coupled:
            raise ValueError(
                f"{mj.source}: an active <equality joint> constraint couples chain joint "
                f"{coupled[0]!r}: a coupled joint cannot be a chain coordinate (lock it)"
            )
        held = [ln for ln in links if ln in moved]
        if held:
            raise ValueError(
                f"{mj.source}: an active <equality {what}> constraint holds body {held[0]!r}, "
                "which the chain moves: a closed loop is not a serial chain"
            )


def _prepare(
    path_or_xml: MjcfSource, tip: str, locked: LockSpec, base: str | None, source: str | None
):
    """(MjcfModel, URDF text, Chain) of an MJCF model, checked (module docstring)."""
    mujoco = _mujoco()
    model, source = compile_mjcf(path_or_xml, source)
    mj = mjcf_tree(model, tip=tip, source=source)
    text = tree_urdf(
        mj.tree,
        comment=f"URDF translation by racjax of the MJCF model {mj.tree.name!r} as compiled "
        f"by MuJoCo {mujoco.__version__}",
    )
    if tip and tip not in mj.tree.links:
        bodies = _names(model, _OBJ_BODY, model.nbody, "body")[1:]
        sites = [n for n in _names(model, _OBJ_SITE, model.nsite, "site") if n[0] != "#"]
        listed = ", ".join(bodies[:12]) + (", ..." if len(bodies) > 12 else "")
        raise ValueError(
            f"tip {tip!r} is not a body or a site of {source} (bodies: {listed}; "
            f"{len(sites)} named sites{': ' + ', '.join(sites[:6]) if sites else ''}"
            f"{', ...' if len(sites) > 6 else ''})"
        )
    _check_ball_joints(mj, tip, base, locked)
    free_locked = sorted(_locked_names(locked) & set(mj.free))
    if free_locked:
        raise ValueError(
            f"locked joint {free_locked[0]!r} is a free joint: the floating base, always held "
            "where the file puts its body"
        )
    chain = reduce_tree(mj.tree, tip=tip, base=base, locked=_with_locks(locked))
    _check_chain(mj, chain)
    return mj, text, chain


def reduce_mjcf(
    path_or_xml: MjcfSource,
    tip: str = "tip",
    locked: LockSpec = None,
    base: str | None = None,
    source: str | None = None,
) -> tuple[Chain, str, dict]:
    """(chain, URDF text, {passive joint: (k_p, k_v, rest)} from the file's stiff chain joints)
    of an MJCF model, no Robot built (what ``racjax robot`` shows)."""
    mj, text, chain = _prepare(path_or_xml, tip, locked, base, source)
    return chain, text, {n: mj.stiff[n] for n in chain.joint_names if n in mj.stiff}


def load_mjcf(
    path_or_xml: MjcfSource,
    passive: PassiveSpec | None = None,
    tip: str = "tip",
    gravity: Sequence[float] | None = None,
    arm: str | Sequence[str] | None = "auto",
    locked: LockSpec = None,
    base: str | None = None,
    elbow: str | None = None,
    source: str | None = None,
) -> Robot:
    """Load an MJCF model (MuJoCo's compiler) as the :class:`Robot` of its chain from ``base``
    to ``tip`` (mapping rules: module docstring; reduction rules: :func:`racjax.load_urdf`).

    Args:
        path_or_xml: an MJCF file (a regular file of at most 64 MB), MJCF text (a string
            starting with ``<``) or a compiled ``mujoco.MjModel``. Anything MuJoCo compiles
            works, its URDF import included.
        passive: ``{joint: (stiffness, damping[, equilibrium])}`` (or mappings with those keys);
            default None: the chain's hinge and slide joints with nonzero ``stiffness``, with
            their ``damping`` and ``springref`` (N m/rad, N m s/rad, rad; N/m, N s/m, m).
        tip: a body (its frame origin) or a site (its frame).
        gravity: (3,) m/s^2 in the world frame; default: the file's ``<option gravity>``.
        arm, locked, base, elbow: as :func:`racjax.load_urdf` (``locked`` values are qpos:
            rad or m; a ball joint only at 0, identity). ``base`` names a body.
        source: the name error messages give the model (default: the path, or "MJCF").

    Returns:
        the Robot; its ``urdf`` is the URDF translation of the model (rebuilds the same robot
        through :func:`racjax.parse_urdf`, without MuJoCo).

    Raises:
        MujocoMissingError: (an ImportError) the ``mujoco`` package is not installed.
        ValueError: one line naming the element, for anything the model cannot represent.
    """
    mj, text, chain = _prepare(path_or_xml, tip, locked, base, source)
    if passive is None:
        passive = {n: mj.stiff[n] for n in chain.joint_names if n in mj.stiff}
        if not passive:
            head = (
                f"{mj.source}: no joint of the chain from {chain.base!r} to {tip!r} has a "
                "stiffness in the file: give a chain joint a stiffness, or declare the passive "
                "joints"
            )
            raise OptionError(
                f"{head} (passive={{joint: (stiffness, damping[, rest])}})",
                cli=f"{head} (--passive NAME=KP,KV[,REST])",
            )
    return parse_urdf(
        text,
        passive=passive,
        tip=tip,
        gravity=mj.gravity if gravity is None else gravity,
        source=mj.source,
        arm=arm,
        locked=_with_locks(locked),
        base=base,
        elbow=elbow,
    )
