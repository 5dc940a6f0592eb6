"""URDF -> :class:`Robot`: any URDF tree, reduced to the chain from a base link to a tip link.

Three steps, one module each: :func:`racjax.model.tree.parse_tree` reads the XML (safely) into a
plain tree description; :func:`racjax.model.reduce.reduce_tree` makes the chain of moving joints
from ``base`` to ``tip`` and locks and lumps the rest; this module adds the passive joints and
the arm structure and builds the :class:`Robot`. Everything the model cannot represent raises a
``ValueError`` naming the offending element.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from importlib import resources

import jax.numpy as jnp
import numpy as np

from .errors import OptionError
from .reduce import Chain, LockSpec, reduce_tree
from .robot import Robot
from .structure import detect_arm, find_arm_structure
from .tree import parse_tree, read_robot_file, rpy_matrix

__all__ = ["load_urdf", "paper_config", "paper_robot", "parse_urdf", "reduce_urdf", "rpy_matrix"]

PassiveSpec = Mapping[str, "Sequence[float] | Mapping[str, float]"]


def _parse_passive(passive: PassiveSpec | None):
    spec = {} if passive is None else dict(passive)
    if not spec:
        need = "at least one passive visco-elastic joint is required"
        raise OptionError(
            f"passive: {need} (e.g. passive={{'waist': (3.0e4, 2.0)}})",
            cli=f"{need}: --passive NAME=KP,KV[,REST] (e.g. --passive waist=3e4,2)",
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
                numbers: tuple = tuple(value)
            except TypeError:
                numbers = (value,)
            if len(numbers) not in (2, 3):
                raise ValueError(
                    f"passive joint {name!r}: expected (stiffness, damping"
                    f"[, equilibrium]), got {numbers!r}"
                )
            kp, kv, rest = (*numbers, 0.0)[:3]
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


def reduce_urdf(
    text: str,
    tip: str = "tip",
    locked: LockSpec = None,
    base: str | None = None,
    source: str = "URDF",
) -> Chain:
    """The reduced chain of URDF text (:class:`racjax.model.reduce.Chain`), no Robot built."""
    return reduce_tree(parse_tree(text, source=source), tip=tip, base=base, locked=locked)


def _check_passive(chain: Chain, tree, tip: str, passive_spec: dict) -> None:
    path = tree.path(chain.base, tip) or []
    for name in passive_spec:
        if name in chain.joint_names:
            continue
        if name not in tree.joints:
            raise ValueError(f"passive joint {name!r} is not a joint of the file")
        if name not in path:
            why = "is not on the chain"
        elif tree.joints[name].type == "fixed":
            why = "is a fixed joint of the chain"
        else:
            why = "is locked on the chain"
        raise ValueError(
            f"passive joint {name!r} {why} from {chain.base!r} to {tip!r} "
            f"(chain joints: {', '.join(chain.joint_names)})"
        )


def parse_urdf(
    text: str,
    passive: PassiveSpec | None = None,
    tip: str = "tip",
    gravity: Sequence[float] = (0.0, 0.0, -9.81),
    source: str = "URDF",
    arm: str | Sequence[str] | None = "auto",
    locked: LockSpec = None,
    base: str | None = None,
    elbow: str | None = None,
) -> Robot:
    """Build a :class:`Robot` from URDF text. See :func:`load_urdf`."""
    tree = parse_tree(text, source=source)
    passive_spec = _parse_passive(passive)
    chain = reduce_tree(tree, tip=tip, base=base, locked=locked)
    _check_passive(chain, tree, tip, passive_spec)
    joint_names = list(chain.joint_names)
    passive_index = tuple(sorted(joint_names.index(n) for n in passive_spec))
    order = [joint_names[i] for i in passive_index]
    kp, kv, rest = (np.array([passive_spec[n][k] for n in order]) for k in range(3))
    as_array = lambda x: jnp.asarray(np.asarray(x, dtype=np.float64))
    robot = Robot(
        origin_xyz=as_array(chain.origin_xyz),
        origin_rot=as_array(chain.origin_rot),
        axis=as_array(chain.axis),
        link_mass=as_array(chain.link_mass),
        link_com=as_array(chain.link_com),
        link_inertia=as_array(chain.link_inertia),
        tip_xyz=as_array(chain.tip_T[:3, 3]),
        tip_rot=as_array(chain.tip_T[:3, :3]),
        stiffness=as_array(kp),
        damping=as_array(kv),
        equilibrium=as_array(rest),
        gravity=as_array(gravity),
        lower=as_array(chain.lower),
        upper=as_array(chain.upper),
        joint_names=chain.joint_names,
        link_names=chain.link_names,
        passive_index=passive_index,
        tip_name=tip,
        urdf=text,
        name=tree.name,
        joint_types=chain.joint_types,
        base_name="" if chain.base == tree.root else chain.base,
        locked_joints=tuple((n, float(v)) for n, v in chain.locked.items()),
    )
    if elbow is not None:
        if elbow not in robot.joint_names:
            raise ValueError(
                f"elbow joint {elbow!r} is not a joint of the chain "
                f"(chain joints: {', '.join(robot.joint_names)})"
            )
        if elbow not in robot.active_names:
            raise ValueError(f"elbow joint {elbow!r} is passive: the elbow must be an active joint")
        robot = robot.replace(elbow_joint=elbow)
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
    structure = find_arm_structure(robot)
    declared = tuple(robot.joint_names.index(n) for n in names)
    found = structure.get(
        f"declared arm joints {names!r} do not form a spherical shoulder and an elbow"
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
    locked: LockSpec = None,
    base: str | None = None,
    elbow: str | None = None,
) -> Robot:
    """Load a URDF tree as the :class:`Robot` of its chain from ``base`` to ``tip``.

    The chain is the moving joints on the path from ``base`` to ``tip`` not named in
    ``locked``; every other joint is locked and its rigid subtree lumped into the chain body
    it hangs from (:mod:`racjax.model.reduce`; reading rules: :mod:`racjax.model.tree`).

    Args:
        path: URDF file (a regular file of at most 64 MB).
        passive: ``{joint name: (stiffness, damping[, equilibrium])}`` (or a mapping with those
            keys) for the m >= 1 passive visco-elastic joints of the chain, anywhere in it:
            N m/rad, N m s/rad, rad for revolute joints; N/m, N s/m, m for prismatic ones.
        tip: the link whose frame origin is the controlled tip point.
        gravity: (3,) gravity in the root link frame, m/s^2.
        arm: ``"auto"`` detects a spherical shoulder + elbow for the arm-angle IK
            (:mod:`racjax.ik.arm_angle`); four joint names declare it (validated); None skips it.
        locked: ``{joint: value}`` (rad or m) or a list of joint names (locked at 0): joints
            held fixed; a chain joint named here leaves the chain. Unnamed joints off the
            chain are locked at 0 (``<mimic>`` joints at multiplier * master + offset).
        base: the link the chain starts from (default: the root link). The joints between the
            root and the base are locked; positions stay in the root link frame.
        elbow: the joint whose frame origin is the elbow point of the general arm-angle IK
            (:mod:`racjax.ik.general`, arms without a spherical shoulder); default: the last
            active joint.

    Raises:
        ValueError: naming the element, for anything the model cannot represent faithfully.
    """
    path = os.fspath(path)
    text = read_robot_file(path)
    return parse_urdf(
        text,
        passive=passive,
        tip=tip,
        gravity=gravity,
        source=path,
        arm=arm,
        locked=locked,
        base=base,
        elbow=elbow,
    )


def paper_config() -> dict:
    """The embedded parameters of the paper's example (flexibility, gains, reported values)."""
    return json.loads(resources.files("racjax").joinpath("data/paper_robot.json").read_text())


def paper_robot() -> Robot:
    """The 4-DOF arm on a 1-DOF flexible waist of the paper (Table I, k_p1 = 3e4, k_v1 = 2)."""
    cfg = paper_config()
    text = (resources.files("racjax") / "data" / cfg["urdf"]).read_text()
    return parse_urdf(
        text,
        passive=cfg["passive"],
        tip=cfg["tip"],
        gravity=cfg["gravity"],
        source="paper_robot.urdf",
    )
