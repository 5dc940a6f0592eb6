"""URDF loader: serial chains of revolute/continuous and fixed joints -> :class:`Robot`.

Everything the model cannot represent raises a ``ValueError`` naming the offending element,
so a URDF is either loaded faithfully or refused: prismatic, floating, planar or unknown joint
types, branching trees, a moving link without ``<inertial>``, negative mass, a non-physical
inertia tensor, unknown tip or passive joint names.

A link of mass 0 is accepted only with an all-zero inertia tensor: that is an explicit
declaration of a massless frame (the gimbal frames of a spherical shoulder), not an omission.
"""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from importlib import resources

import jax.numpy as jnp
import numpy as np

from .robot import Robot
from .structure import detect_arm, find_arm_structure

SUPPORTED_JOINTS = ("revolute", "continuous", "fixed")
PassiveSpec = Mapping[str, "Sequence[float] | Mapping[str, float]"]


def rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) -> (3, 3) rotation Rz(y) Ry(p) Rx(r)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _floats(text: str | None, n: int, what: str, default: str) -> np.ndarray:
    text = default if text is None else text
    try:
        values = [float(v) for v in text.split()]
    except ValueError:
        raise ValueError(f"{what}: cannot parse {text!r} as {n} numbers") from None
    if len(values) != n or not np.all(np.isfinite(values)):
        raise ValueError(f"{what}: expected {n} finite numbers, got {text!r}")
    return np.array(values)


def _origin(element: ET.Element | None, what: str) -> np.ndarray:
    """(4, 4) homogeneous transform of an ``<origin>`` child (identity when absent)."""
    T = np.eye(4)
    if element is None:
        return T
    T[:3, 3] = _floats(element.get("xyz"), 3, f"{what} origin xyz", "0 0 0")
    T[:3, :3] = rpy_matrix(_floats(element.get("rpy"), 3, f"{what} origin rpy", "0 0 0"))
    return T


def _inertial(link: ET.Element) -> tuple[float, np.ndarray, np.ndarray] | None:
    """(mass, com (3,), inertia about com (3, 3)) of a link in the link frame, or None."""
    inertial = link.find("inertial")
    name = link.get("name")
    if inertial is None:
        return None
    what = f"link {name!r} <inertial>"
    mass_el = inertial.find("mass")
    if mass_el is None or mass_el.get("value") is None:
        raise ValueError(f"{what} has no <mass value=...>")
    mass = float(_floats(mass_el.get("value"), 1, f"{what} mass", "0")[0])
    inertia_el = inertial.find("inertia")
    if inertia_el is None:
        raise ValueError(f"{what} has no <inertia>")
    keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    missing = [k for k in keys if inertia_el.get(k) is None]
    if missing:
        raise ValueError(f"{what} <inertia> lacks {', '.join(missing)}")
    ixx, ixy, ixz, iyy, iyz, izz = (
        float(_floats(inertia_el.get(k), 1, f"{what} {k}", "0")[0]) for k in keys
    )
    inertia_local = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    T = _origin(inertial.find("origin"), what)
    if mass < 0.0:
        raise ValueError(f"{what} has negative mass {mass}")
    if mass == 0.0 and np.any(inertia_local != 0.0):
        raise ValueError(f"{what} has mass 0 but a non-zero inertia: not physical")
    principal = np.linalg.eigvalsh(inertia_local)
    scale = max(1.0, float(np.max(np.abs(principal))))
    tol = 1e-12 * scale
    a, b, c = principal
    if a < -tol or a + b < c - tol:
        raise ValueError(
            f"{what} inertia is not physical: principal moments {principal.tolist()} must be "
            "non-negative and satisfy the triangle inequality"
        )
    R = T[:3, :3]
    return mass, T[:3, 3].copy(), R @ inertia_local @ R.T


def _combine(bodies: list[tuple[float, np.ndarray, np.ndarray]]):
    """Composite (mass, com, inertia about com) of rigid bodies given in one frame."""
    mass = sum(m for m, _, _ in bodies)
    if mass == 0.0:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    com = sum(m * c for m, c, _ in bodies) / mass
    inertia = np.zeros((3, 3))
    for m, c, inertia_c in bodies:
        r = c - com
        inertia += inertia_c + m * (np.dot(r, r) * np.eye(3) - np.outer(r, r))
    return mass, com, inertia


def _transform_body(T: np.ndarray, body):
    m, c, inertia = body
    R = T[:3, :3]
    return m, R @ c + T[:3, 3], R @ inertia @ R.T


def _parse_passive(passive: PassiveSpec | None):
    spec = {} if passive is None else dict(passive)
    if not spec:
        raise ValueError(
            "passive: at least one passive visco-elastic joint is required "
            "(e.g. passive={'waist': (3.0e4, 2.0)})"
        )
    out = {}
    keys = ("stiffness", "damping", "equilibrium")
    for name, value in spec.items():
        if isinstance(value, Mapping):
            unknown = [k for k in value if k not in keys]
            if unknown:
                raise ValueError(
                    f"passive joint {name!r}: unknown key(s) {unknown}; expected {', '.join(keys)}"
                )
            if "stiffness" not in value:
                raise ValueError(f"passive joint {name!r}: stiffness is required")
            kp = value["stiffness"]
            kv = value.get("damping", 0.0)
            rest = value.get("equilibrium", 0.0)
        else:
            try:
                value = tuple(value)
            except TypeError:
                value = (value,)
            if len(value) not in (2, 3):
                raise ValueError(
                    f"passive joint {name!r}: expected (stiffness, damping"
                    f"[, equilibrium]), got {value!r}"
                )
            kp, kv, rest = (*value, 0.0)[:3]
        try:
            kp, kv, rest = float(kp), float(kv), float(rest)
        except (TypeError, ValueError):
            raise ValueError(
                f"passive joint {name!r}: stiffness, damping and equilibrium must "
                f"be numbers, got {(kp, kv, rest)!r}"
            ) from None
        if not (np.isfinite(kp) and kp > 0):
            raise ValueError(f"passive joint {name!r}: stiffness must be > 0, got {kp}")
        if not (np.isfinite(kv) and kv >= 0):
            raise ValueError(f"passive joint {name!r}: damping must be >= 0, got {kv}")
        if not np.isfinite(rest):
            raise ValueError(f"passive joint {name!r}: equilibrium must be finite, got {rest}")
        out[name] = (kp, kv, rest)
    return out


def parse_urdf(
    text: str,
    passive: PassiveSpec | None = None,
    tip: str = "tip",
    gravity: Sequence[float] = (0.0, 0.0, -9.81),
    source: str = "URDF",
    arm: str | Sequence[str] | None = "auto",
) -> Robot:
    """Build a :class:`Robot` from URDF text. See :func:`load_urdf`."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ValueError(f"{source}: malformed XML: {exc}") from None
    if root.tag != "robot":
        raise ValueError(f"{source}: root element is <{root.tag}>, expected <robot>")
    links = {}
    for link in root.findall("link"):
        name = link.get("name")
        if not name:
            raise ValueError(f"{source}: a <link> has no name")
        if name in links:
            raise ValueError(f"{source}: link {name!r} is defined twice")
        links[name] = link
    if not links:
        raise ValueError(f"{source}: no <link> elements")
    children: dict[str, list[ET.Element]] = {n: [] for n in links}
    parent_of: dict[str, str] = {}
    for joint in root.findall("joint"):
        jname = joint.get("name")
        jtype = joint.get("type")
        what = f"joint {jname!r}"
        if not jname:
            raise ValueError(f"{source}: a <joint> has no name")
        if jtype not in SUPPORTED_JOINTS:
            raise ValueError(
                f"{what} has type {jtype!r}: racjax supports only "
                f"{', '.join(SUPPORTED_JOINTS)} joints"
            )
        if jname in parent_of.values():
            raise ValueError(f"{what} is defined twice")
        if joint.find("mimic") is not None:
            raise ValueError(
                f"{what} has a <mimic> coupling, which racjax cannot represent "
                "(every joint is an independent coordinate)"
            )
        parent_el, child_el = joint.find("parent"), joint.find("child")
        if parent_el is None or child_el is None:
            raise ValueError(f"{what} lacks <parent> or <child>")
        parent, child = parent_el.get("link"), child_el.get("link")
        for role, ln in (("parent", parent), ("child", child)):
            if ln not in links:
                raise ValueError(f"{what} names unknown {role} link {ln!r}")
        if child in parent_of:
            raise ValueError(f"link {child!r} has two parent joints")
        parent_of[child] = jname
        children[parent].append(joint)
    roots = [n for n in links if n not in parent_of]
    if len(roots) != 1:
        raise ValueError(f"{source}: expected one root link, found {roots}")
    for name, kids in children.items():
        if len(kids) > 1:
            raise ValueError(
                f"link {name!r} has {len(kids)} child joints "
                f"({', '.join(j.get('name') for j in kids)}): racjax supports "
                "serial chains only, not branching trees"
            )
    if tip not in links:
        raise ValueError(f"tip frame {tip!r} is not a link of {source} (links: {', '.join(links)})")
    passive_spec = _parse_passive(passive)

    # Walk the chain from the root. `pending` accumulates the fixed transform from the current
    # moving frame (or the world) to the next joint's origin.
    origin_xyz, origin_rot, axes = [], [], []
    bodies: list[list] = []  # per moving joint: bodies in that joint's frame
    joint_names, link_names = [], []
    limits: list[tuple[float, float]] = []
    pending = np.eye(4)
    tip_T = None
    link = roots[0]
    if tip == link:
        tip_T = np.eye(4)
    while True:
        kids = children[link]
        if not kids:
            break
        joint = kids[0]
        jname, jtype = joint.get("name"), joint.get("type")
        child = joint.find("child").get("link")
        T = pending @ _origin(joint.find("origin"), f"joint {jname!r}")
        if jtype == "fixed":
            pending = T
            inertial = _inertial(links[child])
            if inertial is not None and bodies:
                bodies[-1].append(_transform_body(pending, inertial))
            if child == tip:
                tip_T = pending.copy()
        else:
            if tip_T is not None:
                raise ValueError(
                    f"joint {jname!r} moves links beyond the tip frame {tip!r}: "
                    "the tip must come after the last moving joint"
                )
            axis = _floats(
                None if joint.find("axis") is None else joint.find("axis").get("xyz"),
                3,
                f"joint {jname!r} axis",
                "1 0 0",
            )
            norm = np.linalg.norm(axis)
            if norm < 1e-12:
                raise ValueError(f"joint {jname!r} has a zero axis")
            inertial = _inertial(links[child])
            if inertial is None:
                raise ValueError(
                    f"link {child!r}, moved by joint {jname!r}, has no <inertial>; "
                    "declare a massless frame explicitly with mass 0 and a zero "
                    "inertia"
                )
            lo, hi = -np.inf, np.inf
            limit = joint.find("limit")
            if jtype == "revolute" and limit is not None:
                lo = float(_floats(limit.get("lower"), 1, f"joint {jname!r} limit lower", "0")[0])
                hi = float(_floats(limit.get("upper"), 1, f"joint {jname!r} limit upper", "0")[0])
                if not lo <= hi:
                    raise ValueError(f"joint {jname!r} has limit lower {lo} > upper {hi}")
            limits.append((lo, hi))
            origin_xyz.append(T[:3, 3].copy())
            origin_rot.append(T[:3, :3].copy())
            axes.append(axis / norm)
            bodies.append([inertial])
            joint_names.append(jname)
            link_names.append(child)
            pending = np.eye(4)
            if child == tip:
                tip_T = np.eye(4)
        link = child
    if not joint_names:
        raise ValueError(f"{source}: no revolute or continuous joint between root and tip")
    unknown = [n for n in passive_spec if n not in joint_names]
    if unknown:
        raise ValueError(f"passive joint(s) {unknown} not among the moving joints {joint_names}")
    composite = [_combine(b) for b in bodies]
    passive_index = tuple(sorted(joint_names.index(n) for n in passive_spec))
    order = [joint_names[i] for i in passive_index]
    kp, kv, rest = (np.array([passive_spec[n][k] for n in order]) for k in range(3))
    name = root.get("name") or "robot"
    as_array = lambda x: jnp.asarray(np.asarray(x, dtype=np.float64))
    robot = Robot(
        origin_xyz=as_array(origin_xyz),
        origin_rot=as_array(origin_rot),
        axis=as_array(axes),
        link_mass=as_array([c[0] for c in composite]),
        link_com=as_array([c[1] for c in composite]),
        link_inertia=as_array([c[2] for c in composite]),
        tip_xyz=as_array(tip_T[:3, 3]),
        tip_rot=as_array(tip_T[:3, :3]),
        stiffness=as_array(kp),
        damping=as_array(kv),
        equilibrium=as_array(rest),
        gravity=as_array(gravity),
        lower=as_array([lo for lo, _ in limits]),
        upper=as_array([hi for _, hi in limits]),
        joint_names=tuple(joint_names),
        link_names=tuple(link_names),
        passive_index=passive_index,
        tip_name=tip,
        urdf=text,
        name=name,
    )
    return _with_arm(robot, arm)


def _with_arm(robot: Robot, arm: str | Sequence[str] | None) -> Robot:
    if arm is None:
        return robot
    if isinstance(arm, str):
        if arm != "auto":
            raise ValueError(f"arm must be 'auto', None or four joint names, got {arm!r}")
        return detect_arm(robot)
    names = tuple(arm)
    unknown = [n for n in names if n not in robot.joint_names]
    if len(names) != 4 or unknown:
        raise ValueError(
            f"arm must name four joints (shoulder 1-3, elbow) of the chain; "
            f"got {names!r}" + (f", unknown: {unknown}" if unknown else "")
        )
    found = find_arm_structure(robot)
    declared = tuple(robot.joint_names.index(n) for n in names)
    if isinstance(found, str):
        raise ValueError(  # noqa: TRY004 - a bad value, not a bad type
            f"declared arm joints {names!r} do not form a spherical shoulder and an elbow: {found}"
        )
    if found != declared:
        raise ValueError(
            f"declared arm joints {names!r} differ from the chain's shoulder-elbow "
            f"joints {tuple(robot.joint_names[i] for i in found)!r}"
        )
    return robot.replace(arm_joints=found)


def load_urdf(
    path: str | os.PathLike,
    passive: PassiveSpec | None = None,
    tip: str = "tip",
    gravity: Sequence[float] = (0.0, 0.0, -9.81),
    arm: str | Sequence[str] | None = "auto",
) -> Robot:
    """Load a serial-chain URDF as a :class:`Robot` (float64 leaves).

    Args:
        path: URDF file.
        passive: ``{joint name: (stiffness N m/rad, damping N m s/rad[, equilibrium rad])}``
            (or a mapping with those keys) for the m >= 1 passive visco-elastic joints; they may
            sit anywhere in the chain.
        tip: name of the link whose frame origin is the controlled tip point.
        gravity: (3,) world gravity, m/s^2.
        arm: ``"auto"`` detects a spherical shoulder + elbow for the arm-angle IK
            (:mod:`racjax.ik.arm_angle`); four joint names declare it (validated); None skips it.

    Raises:
        ValueError: naming the element, for anything the model cannot represent faithfully.
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except OSError as exc:
        raise ValueError(f"cannot read robot file {path!r}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ValueError(f"robot file {path!r} is not UTF-8 text") from None
    return parse_urdf(text, passive=passive, tip=tip, gravity=gravity, source=path, arm=arm)


def paper_config() -> dict:
    """The embedded parameters of the paper's example (flexibility, gains, reported values)."""
    return json.loads(resources.files("racjax").joinpath("data/paper_robot.json").read_text())


def paper_robot() -> Robot:
    """The 4-DOF arm on a 1-DOF flexible waist of the paper (Table I, k_p1 = 3e4, k_v1 = 2)."""
    cfg = paper_config()
    text = resources.files("racjax").joinpath("data", cfg["urdf"]).read_text()
    return parse_urdf(
        text,
        passive=cfg["passive"],
        tip=cfg["tip"],
        gravity=cfg["gravity"],
        source="paper_robot.urdf",
    )
