"""Arm structure of a chain: which joints form a spherical shoulder and an elbow.

A shoulder-elbow arm (the paper's robot) is: every joint before the shoulder passive (revolute
or prismatic); three consecutive active revolute joints with mutually orthogonal axes through
one point (no offset and no fixed rotation between them); one active revolute elbow joint
last, with the tip after it. Only the model's numbers are read (no kinematics), so the loaders
can detect the structure when they build a :class:`~racjax.model.robot.Robot`;
:mod:`racjax.ik.arm_angle` solves the arm-angle IK on it.
"""

from __future__ import annotations

import numpy as np

from .robot import Robot


def find_arm_structure(robot: Robot) -> tuple[int, ...] | str:
    """(shoulder1, shoulder2, shoulder3, elbow) indices, or a string saying why there are none."""
    leaves = robot.numpy()
    N = robot.num_joints
    passive = set(robot.passive_index)
    active = [i for i in range(N) if i not in passive]
    if len(active) != 4:
        return f"the chain has {len(active)} active joints; a shoulder-elbow arm has 4"
    s1, s2, s3, el = active
    if active != list(range(s1, s1 + 4)) or el != N - 1:
        return "the four active joints must be consecutive and last in the chain"
    sliding = [robot.joint_names[j] for j in active if robot.prismatic[j]]
    if sliding:
        return (
            f"joint(s) {sliding} of the shoulder-elbow are prismatic: the arm-angle IK needs "
            "revolute shoulder and elbow joints"
        )
    for j in (s2, s3):
        if np.linalg.norm(leaves["origin_xyz"][j]) > 1e-12:
            return (
                f"joint {robot.joint_names[j]!r} is offset from the previous shoulder joint:"
                " the shoulder axes do not intersect"
            )
        if np.abs(leaves["origin_rot"][j] - np.eye(3)).max() > 1e-12:
            return f"joint {robot.joint_names[j]!r} has a fixed rotation inside the shoulder"
    a1, a2, a3 = leaves["axis"][[s1, s2, s3]]
    if abs(a1 @ a2) > 1e-9 or abs(a2 @ a3) > 1e-9 or abs(a1 @ a3) > 1e-9:
        return "the shoulder axes are not mutually orthogonal"
    u0, f0 = leaves["origin_xyz"][el], leaves["tip_xyz"]
    if np.linalg.norm(u0) < 1e-9 or np.linalg.norm(f0) < 1e-9:
        return "the upper arm or forearm has zero length"
    axis_e = leaves["origin_rot"][el] @ leaves["axis"][el]
    if np.linalg.norm(np.cross(axis_e, u0)) < 1e-9 * np.linalg.norm(u0):
        return "the elbow axis is parallel to the upper arm"
    return (s1, s2, s3, el)


def detect_arm(robot: Robot) -> Robot:
    """The robot with ``arm_joints`` filled in when it has a shoulder-elbow structure."""
    found = find_arm_structure(robot)
    return robot.replace(arm_joints=found if isinstance(found, tuple) else ())


def general_arm_joints(robot: Robot) -> tuple[tuple[int, ...], int] | str:
    """The static part of :func:`find_general_arm` (names and joint types only: usable
    inside ``jax.jit`` where the numbers are traced)."""
    active = robot.active_index
    if len(active) != 4:
        return f"the chain has {len(active)} active joints; the arm-angle IK needs 4"
    if robot.elbow_joint:
        if robot.elbow_joint not in robot.joint_names:
            return f"elbow joint {robot.elbow_joint!r} is not a joint of the chain"
        elbow = robot.joint_names.index(robot.elbow_joint)
        if elbow not in active[1:]:
            return (
                f"elbow joint {robot.elbow_joint!r} must be one of the active joints after the "
                f"first: {[robot.joint_names[i] for i in active[1:]]}"
            )
    else:
        elbow = active[-1]
    return tuple(active), elbow


def find_general_arm(robot: Robot) -> tuple[tuple[int, ...], int] | str:
    """(the four active joint indices, elbow joint index) of the general arm-angle IK
    (:mod:`racjax.ik.general`), or a string saying why the chain has none.

    Needs exactly four active joints (revolute or prismatic) and an elbow joint
    (``robot.elbow_joint``, default the last active one) that is active, after the first
    active joint, with a frame origin away from the shoulder point (the origin of the first
    active joint's frame) in the zero configuration of the joints between them.
    """
    found = general_arm_joints(robot)
    if isinstance(found, str):
        return found
    active, elbow = found
    upper_arm = np.asarray(robot.origin_xyz)[active[0] + 1 : elbow + 1]
    sliding = any(robot.prismatic[i] for i in range(active[0] + 1, elbow))
    if not sliding and not np.any(np.abs(upper_arm) > 0):
        return "the elbow point coincides with the shoulder point (zero upper arm)"
    return found
