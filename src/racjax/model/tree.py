"""URDF text -> a plain description of the kinematic tree (no model building here).

:func:`parse_tree` reads the XML and returns a :class:`UrdfTree`: every link with its inertial
(or None), every joint with its type, parent, child, origin, unit axis, limits and ``<mimic>``,
and the tree structure (root, parent joint of each link, child joints of each link). What a
model is made of it (which joints move, what is lumped) is :mod:`racjax.model.reduce`'s job.

Reading rules (those of Pinocchio's URDF reader):

* A link without ``<inertial>`` is massless. An ``<inertial>`` without ``<inertia>`` is a point
  mass: its mass at its ``<origin>``, zero rotational inertia. An ``<inertial>`` without
  ``<mass value>`` or with an incomplete ``<inertia>`` is refused.
* ``<visual>``, ``<collision>`` (meshes, ``package://`` paths), ``<transmission>``,
  ``<gazebo>`` and any other element are ignored.
* Joint types: revolute, continuous, prismatic, fixed, floating, planar. Continuous joints are
  unlimited; revolute and prismatic ones take ``<limit lower upper>`` (unlimited without it).
  A missing ``<axis>`` is (1, 0, 0). Axes are normalised (scaled by their largest component
  first, so ``0 1e308 1e308`` normalises and only an exactly zero axis is refused).

Numbers: every number attribute (mass, inertia, origin ``xyz`` / ``rpy``, axis, limits,
``<mimic>`` multiplier and offset) is read by :func:`parse_numbers` as the XML Schema
``xs:double`` lexical form (:data:`XML_NUMBER`): optional sign, ASCII digits with an optional
``.``, optional exponent, separated by XML whitespace (space, tab, CR, LF). Python's
``float()`` leniencies are refused (``1_0``, non-ASCII digits such as ``"٣"``, Unicode
spaces, ``inf``, ``nan``, ``infinity``); ``xs:double``'s ``INF``, ``-INF`` and ``NaN`` are
numbers of the grammar but refused as not finite (no URDF number may be infinite). The error
names the element and attribute (``joint 'elbow' <limit upper>``) and quotes the value.

Safety for untrusted files: the XML goes through ``defusedxml`` (no entity expansion, no
external entities or DTD retrieval), robot files must be regular files of at most
:data:`MAX_FILE_BYTES` (checked before reading: /dev/zero, FIFOs and directories are refused
without being read), masses above :data:`MAX_MASS`, inertias above :data:`MAX_INERTIA` and
lengths above :data:`MAX_LENGTH` are refused as absurd. Every refusal is one ``ValueError``
that names the element.
"""

from __future__ import annotations

import os
import re
import stat
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from defusedxml import DefusedXmlException
from defusedxml import ElementTree as SafeET

#: largest robot file read, bytes
MAX_FILE_BYTES = 64 * 1024 * 1024
#: largest accepted link mass, kg (anything heavier is a units or typing error)
MAX_MASS = 1.0e6
#: largest accepted principal moment of inertia, kg m^2
MAX_INERTIA = 1.0e6
#: largest accepted |coordinate| of an origin, m
MAX_LENGTH = 1.0e4

#: the XML Schema ``xs:double`` lexical form of a finite number (ASCII digits: [0-9], not \d)
XML_NUMBER = re.compile(r"[+-]?([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][+-]?[0-9]+)?")
#: the ``xs:double`` spellings of the special values (numbers of the grammar, not finite)
XML_SPECIAL = ("INF", "+INF", "-INF", "NaN")
#: XML whitespace (``str.split()`` would also split on Unicode spaces such as U+00A0)
XML_SPACE = re.compile(r"[ \t\r\n]+")

JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed", "floating", "planar")
MOVING_TYPES = ("revolute", "continuous", "prismatic")


@dataclass(frozen=True)
class Inertial:
    """Rigid-body inertia in a link frame: mass kg, com (3,) m, inertia (3, 3) kg m^2 about the
    centre of mass, link-frame axes."""

    mass: float
    com: np.ndarray
    inertia: np.ndarray


@dataclass(frozen=True)
class Mimic:
    """``<mimic joint multiplier offset>``: value = multiplier * value(joint) + offset."""

    joint: str
    multiplier: float
    offset: float


@dataclass(frozen=True)
class Joint:
    """One URDF joint. origin: (4, 4) child frame in the parent link frame at zero motion;
    axis: (3,) unit, child frame; lower / upper: rad or m (+-inf when unlimited)."""

    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    lower: float
    upper: float
    mimic: Mimic | None


@dataclass(frozen=True)
class UrdfTree:
    """A validated URDF tree: one root, one parent per link, no cycles.

    links: {name: Inertial or None (massless)}, document order.
    joints: {name: Joint}, document order.
    root: the root link.
    parent_joint: {link: name of the joint whose child it is} (every link but the root).
    child_joints: {link: names of the joints whose parent it is}, document order.
    """

    name: str
    links: dict
    joints: dict
    root: str
    parent_joint: dict
    child_joints: dict

    def path(self, base: str, tip: str) -> list[str] | None:
        """Joint names from link ``base`` down to link ``tip``, or None if tip is not below."""
        out, link = [], tip
        while link != base:
            joint = self.parent_joint.get(link)
            if joint is None:
                return None
            out.append(joint)
            link = self.joints[joint].parent
        return out[::-1]


def rpy_matrix(rpy: Sequence[float] | np.ndarray) -> np.ndarray:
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


def unit_axis(axis: np.ndarray, what: str) -> np.ndarray:
    """(3,) axis / |axis| without overflow or underflow (scaled by max |component| first)."""
    scale = float(np.max(np.abs(axis)))
    if not scale > 0.0:
        raise ValueError(f"{what} has a zero axis")
    a = np.asarray(axis, np.float64) / scale
    return a / np.linalg.norm(a)


def parse_numbers(text: str, n: int, what: str) -> np.ndarray:
    """(n,) finite float64 numbers of a URDF attribute value, XML whitespace separated.

    Each number must match :data:`XML_NUMBER` (module docstring); ``what`` names the element and
    attribute in the one-line ``ValueError`` otherwise (or when the count is not ``n``, or a
    number is not finite: ``INF``, ``NaN``, or beyond the float64 range like ``1e400``).
    """
    tokens = [t for t in XML_SPACE.split(text) if t]
    for token in tokens:
        if token in XML_SPECIAL:
            raise ValueError(f"{what}: expected {n} finite numbers, got {text!r}")
        if not XML_NUMBER.fullmatch(token):
            raise ValueError(
                f"{what}: {token!r} in {text!r} is not a number (URDF numbers are XML decimals: "
                "sign, ASCII digits, '.', exponent)"
            )
    if len(tokens) != n:
        raise ValueError(f"{what}: expected {n} numbers, got {len(tokens)} in {text!r}")
    values = np.array([float(t) for t in tokens], dtype=np.float64)
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{what}: expected {n} finite numbers, got {text!r}")
    return values


def _floats(text: str | None, n: int, what: str, default: str) -> np.ndarray:
    return parse_numbers(default if text is None else text, n, what)


def _scalar(text: str | None, what: str, default: str) -> float:
    return float(_floats(text, 1, what, default)[0])


def _origin(element, what: str) -> np.ndarray:
    """(4, 4) homogeneous transform of an ``<origin>`` child (identity when absent)."""
    T = np.eye(4)
    if element is None:
        return T
    xyz = _floats(element.get("xyz"), 3, f"{what} <origin xyz>", "0 0 0")
    if np.max(np.abs(xyz)) > MAX_LENGTH:
        raise ValueError(f"{what} <origin xyz> {xyz.tolist()}: absurd length (> {MAX_LENGTH:g} m)")
    T[:3, 3] = xyz
    T[:3, :3] = rpy_matrix(_floats(element.get("rpy"), 3, f"{what} <origin rpy>", "0 0 0"))
    return T


def _inertial(link) -> Inertial | None:
    inertial = link.find("inertial")
    if inertial is None:
        return None
    what = f"link {link.get('name')!r} <inertial>"
    mass_el = inertial.find("mass")
    if mass_el is None or mass_el.get("value") is None:
        raise ValueError(f"{what} has no <mass value=...>")
    mass = _scalar(mass_el.get("value"), f"{what} <mass value>", "0")
    if mass < 0.0:
        raise ValueError(f"{what} has negative mass {mass}")
    if mass > MAX_MASS:
        raise ValueError(f"{what} has an absurd mass {mass:g} kg (> {MAX_MASS:g} kg)")
    T = _origin(inertial.find("origin"), what)
    inertia_el = inertial.find("inertia")
    if inertia_el is None:  # a point mass, as Pinocchio reads it
        return Inertial(mass, T[:3, 3].copy(), np.zeros((3, 3)))
    keys = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    missing = [k for k in keys if inertia_el.get(k) is None]
    if missing:
        raise ValueError(f"{what} <inertia> lacks {', '.join(missing)}")
    ixx, ixy, ixz, iyy, iyz, izz = (
        _scalar(inertia_el.get(k), f"{what} <inertia {k}>", "0") for k in keys
    )
    local = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    if np.max(np.abs(local)) > MAX_INERTIA:
        raise ValueError(
            f"{what} has an absurd inertia (|component| {np.max(np.abs(local)):g} > "
            f"{MAX_INERTIA:g} kg m^2)"
        )
    R = T[:3, :3]
    return Inertial(mass, T[:3, 3].copy(), R @ local @ R.T)


def _joint(joint, links: dict) -> Joint:
    name, jtype = joint.get("name"), joint.get("type")
    what = f"joint {name!r}"
    if jtype not in JOINT_TYPES:
        raise ValueError(
            f"{what} has type {jtype!r}: URDF joint types are {', '.join(JOINT_TYPES)}"
        )
    parent_el, child_el = joint.find("parent"), joint.find("child")
    if parent_el is None or child_el is None:
        raise ValueError(f"{what} lacks <parent> or <child>")
    parent, child = parent_el.get("link"), child_el.get("link")
    for role, ln in (("parent", parent), ("child", child)):
        if ln not in links:
            raise ValueError(f"{what} names unknown {role} link {ln!r}")
    axis_el = joint.find("axis")
    axis = np.array([1.0, 0.0, 0.0])
    if jtype in MOVING_TYPES:
        raw = _floats(
            None if axis_el is None else axis_el.get("xyz"), 3, f"{what} <axis xyz>", "1 0 0"
        )
        axis = unit_axis(raw, what)
    lo, hi = -np.inf, np.inf
    limit = joint.find("limit")
    if jtype in ("revolute", "prismatic") and limit is not None:
        lo = _scalar(limit.get("lower"), f"{what} <limit lower>", "0")
        hi = _scalar(limit.get("upper"), f"{what} <limit upper>", "0")
        if not lo <= hi:
            raise ValueError(f"{what} has limit lower {lo} > upper {hi}")
    mimic = None
    mimic_el = joint.find("mimic")
    if mimic_el is not None:
        master = mimic_el.get("joint")
        if not master:
            raise ValueError(f"{what} has a <mimic> without joint=...")
        mimic = Mimic(
            master,
            _scalar(mimic_el.get("multiplier"), f"{what} <mimic multiplier>", "1"),
            _scalar(mimic_el.get("offset"), f"{what} <mimic offset>", "0"),
        )
    origin = _origin(joint.find("origin"), what)
    return Joint(name, jtype, parent, child, origin, axis, lo, hi, mimic)


def parse_xml(text: str, source: str = "robot file"):
    """The root element of robot file text, parsed safely (defusedxml); ValueError naming
    ``source`` for malformed XML or a refused construct (entities, external references)."""
    try:
        return SafeET.fromstring(text)
    except DefusedXmlException as exc:
        raise ValueError(
            f"{source}: refused XML construct ({type(exc).__name__}: entity declarations and "
            "external references are not allowed in robot files)"
        ) from None
    except SafeET.ParseError as exc:
        raise ValueError(f"{source}: malformed XML: {exc}") from None


def parse_tree(text: str, source: str = "URDF") -> UrdfTree:
    """Parse URDF text into a validated :class:`UrdfTree` (ValueError naming the element)."""
    root = parse_xml(text, source)
    if root.tag != "robot":
        raise ValueError(f"{source}: root element is <{root.tag}>, expected <robot>")
    links: dict = {}
    for link in root.findall("link"):
        name = link.get("name")
        if not name:
            raise ValueError(f"{source}: a <link> has no name")
        if name in links:
            raise ValueError(f"{source}: link {name!r} is defined twice")
        links[name] = link
    if not links:
        raise ValueError(f"{source}: no <link> elements")
    joints: dict = {}
    parent_joint: dict = {}
    child_joints: dict = {n: [] for n in links}
    for element in root.findall("joint"):
        jname = element.get("name")
        if not jname:
            raise ValueError(f"{source}: a <joint> has no name")
        if jname in joints:
            raise ValueError(f"joint {jname!r} is defined twice")
        joint = _joint(element, links)
        if joint.child in parent_joint:
            raise ValueError(
                f"link {joint.child!r} has two parent joints "
                f"({parent_joint[joint.child]!r}, {jname!r})"
            )
        joints[jname] = joint
        parent_joint[joint.child] = jname
        child_joints[joint.parent].append(jname)
    roots = [n for n in links if n not in parent_joint]
    if len(roots) != 1:
        if not roots:
            raise ValueError(f"{source}: no root link (the joints form a cycle)")
        raise ValueError(f"{source}: expected one root link, found {len(roots)}: {roots}")
    # every link must hang from the root (a cycle elsewhere leaves links unreachable)
    seen, stack = {roots[0]}, [roots[0]]
    while stack:
        for j in child_joints[stack.pop()]:
            child = joints[j].child
            if child not in seen:
                seen.add(child)
                stack.append(child)
    cut = [n for n in links if n not in seen]
    if cut:
        raise ValueError(
            f"{source}: links {cut} are not below the root {roots[0]!r} (the joints form a cycle)"
        )
    return UrdfTree(
        name=root.get("name") or "robot",
        links={n: _inertial(el) for n, el in links.items()},
        joints=joints,
        root=roots[0],
        parent_joint=parent_joint,
        child_joints={n: tuple(v) for n, v in child_joints.items()},
    )


def read_robot_file(path: str | os.PathLike) -> str:
    """The text of a robot file: a regular file of at most :data:`MAX_FILE_BYTES`, UTF-8.

    Devices, FIFOs, sockets and directories are refused before anything is read (the file is
    opened non-blocking, so a FIFO without a writer cannot hang the caller).
    """
    path = os.fspath(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise ValueError(f"cannot read robot file {path!r}: {exc.strerror or exc}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            kind = "a directory" if stat.S_ISDIR(info.st_mode) else "not a regular file"
            raise ValueError(f"robot file {path!r} is {kind}")
        if info.st_size > MAX_FILE_BYTES:
            raise ValueError(
                f"robot file {path!r} is {info.st_size} bytes, more than the "
                f"{MAX_FILE_BYTES // 2**20} MB a robot file may have"
            )
        chunks, total = [], 0
        while True:  # read to EOF, never past the bound (the file may grow meanwhile)
            chunk = os.read(fd, min(1 << 20, MAX_FILE_BYTES + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
            if total > MAX_FILE_BYTES:
                raise ValueError(f"robot file {path!r} is larger than {MAX_FILE_BYTES // 2**20} MB")
    except OSError as exc:
        raise ValueError(f"cannot read robot file {path!r}: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    try:
        return b"".join(chunks).decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"robot file {path!r} is not UTF-8 text") from None
