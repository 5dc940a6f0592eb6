"""Arm structure of a chain: which joints form a spherical shoulder and an elbow.

A shoulder-elbow arm (the paper's robot) is: every joint before the shoulder passive (revolute
or prismatic); three consecutive active revolute joints with mutually orthogonal axes through
one point (no offset and no fixed rotation between them); one active revolute elbow joint
last, with the tip after it. Only the model's numbers are read (no kinematics), so the loaders
can detect the structure when they build a :class:`~racjax.model.robot.Robot`;
:mod:`racjax.ik.arm_angle` solves the arm-angle IK on it.

Every check returns a :class:`Found`: what it found, or the sentence saying why there is
nothing (the reasons ``racjax robot`` prints). Which evaluation route a robot takes is decided
from these checks once, by :func:`racjax.batch.route.route_of`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Generic, NamedTuple, TypeVar

import numpy as np

from .robot import Robot

T = TypeVar("T")


@dataclass(frozen=True)
class Found(Generic[T]):
    """The result of a structure check: ``value`` when found (``reason`` then ""), else None
    and ``reason``, a sentence saying why not. Not iterable (unpack ``value``); true when
    found."""

    value: T | None
    reason: str = ""

    def __bool__(self) -> bool:
        return self.value is not None

    def get(self, what: str) -> T:
        """``value``, or ValueError ``"{what}: {reason}"`` when there is none."""
        if self.value is None:
            raise ValueError(f"{what}: {self.reason}")
        return self.value


def missing(reason: str) -> Found[Any]:
    """A :class:`Found` without a value, saying why."""
    return Found(None, reason)


class GeneralArm(NamedTuple):
    """The joints of the general arm-angle IK (:mod:`racjax.ik.general`): ``active``, the four
    active joint indices in chain order, and ``elbow``, the index of the elbow point's joint."""

    active: tuple[int, ...]
    elbow: int


def find_arm_structure(robot: Robot) -> Found[tuple[int, int, int, int]]:
    """(shoulder1, shoulder2, shoulder3, elbow) indices of a spherical shoulder and an elbow,
    or the reason there are none."""
    leaves = robot.numpy()
    N = robot.num_joints
    passive = set(robot.passive_index)
    active = [i for i in range(N) if i not in passive]
    if len(active) != 4:
        return missing(f"the chain has {len(active)} active joints; a shoulder-elbow arm has 4")
    s1, s2, s3, el = active
    if active != list(range(s1, s1 + 4)) or el != N - 1:
        return missing("the four active joints must be consecutive and last in the chain")
    sliding = [robot.joint_names[j] for j in active if robot.prismatic[j]]
    if sliding:
        return missing(
            f"joint(s) {sliding} of the shoulder-elbow are prismatic: the arm-angle IK needs "
            "revolute shoulder and elbow joints"
        )
    for j in (s2, s3):
        if np.linalg.norm(leaves["origin_xyz"][j]) > 1e-12:
            return missing(
                f"joint {robot.joint_names[j]!r} is offset from the previous shoulder joint:"
                " the shoulder axes do not intersect"
            )
        if np.abs(leaves["origin_rot"][j] - np.eye(3)).max() > 1e-12:
            return missing(
                f"joint {robot.joint_names[j]!r} has a fixed rotation inside the shoulder"
            )
    a1, a2, a3 = leaves["axis"][[s1, s2, s3]]
    if abs(a1 @ a2) > 1e-9 or abs(a2 @ a3) > 1e-9 or abs(a1 @ a3) > 1e-9:
        return missing("the shoulder axes are not mutually orthogonal")
    u0, f0 = leaves["origin_xyz"][el], leaves["tip_xyz"]
    if np.linalg.norm(u0) < 1e-9 or np.linalg.norm(f0) < 1e-9:
        return missing("the upper arm or forearm has zero length")
    axis_e = leaves["origin_rot"][el] @ leaves["axis"][el]
    if np.linalg.norm(np.cross(axis_e, u0)) < 1e-9 * np.linalg.norm(u0):
        return missing("the elbow axis is parallel to the upper arm")
    return Found((s1, s2, s3, el))


def detect_arm(robot: Robot) -> Robot:
    """The robot with ``arm_joints`` filled in when it has a shoulder-elbow structure."""
    found = find_arm_structure(robot).value
    return robot.replace(arm_joints=found if found is not None else ())


def general_arm_joints(robot: Robot) -> Found[GeneralArm]:
    """The static part of :func:`find_general_arm` (names and joint types only: usable
    inside ``jax.jit`` where the numbers are traced)."""
    active = robot.active_index
    if len(active) != 4:
        return missing(f"the chain has {len(active)} active joints; the arm-angle IK needs 4")
    if robot.elbow_joint:
        if robot.elbow_joint not in robot.joint_names:
            return missing(f"elbow joint {robot.elbow_joint!r} is not a joint of the chain")
        elbow = robot.joint_names.index(robot.elbow_joint)
        if elbow not in active[1:]:
            return missing(
                f"elbow joint {robot.elbow_joint!r} must be one of the active joints after the "
                f"first: {[robot.joint_names[i] for i in active[1:]]}"
            )
    else:
        elbow = active[-1]
    return Found(GeneralArm(tuple(active), elbow))


def find_general_arm(robot: Robot) -> Found[GeneralArm]:
    """The :class:`GeneralArm` (four active joint indices, elbow joint index) of the general
    arm-angle IK (:mod:`racjax.ik.general`), or the reason the chain has none.

    Needs exactly four active joints (revolute or prismatic) and an elbow joint
    (``robot.elbow_joint``, default the last active one) that is active, after the first
    active joint, with a frame origin away from the shoulder point (the origin of the first
    active joint's frame) in the zero configuration of the joints between them.
    """
    found = general_arm_joints(robot)
    if found.value is None:
        return found
    active, elbow = found.value
    upper_arm = np.asarray(robot.origin_xyz)[active[0] + 1 : elbow + 1]
    sliding = any(robot.prismatic[i] for i in range(active[0] + 1, elbow))
    if not sliding and not np.any(np.abs(upper_arm) > 0):
        return missing("the elbow point coincides with the shoulder point (zero upper arm)")
    return found
