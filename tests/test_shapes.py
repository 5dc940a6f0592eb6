"""The shape annotations of the public kernels (racjax._typing) hold: every annotated argument
and result is checked with jax.eval_shape on robots of two sizes (no compilation)."""

from __future__ import annotations

import typing

import jax
import jax.numpy as jnp
import pytest

import racjax

KERNELS = [
    racjax.forward_kinematics,
    racjax.tip_position,
    racjax.tip_jacobian,
    racjax.joint_positions,
    racjax.mass_matrix,
    racjax.potential_energy,
    racjax.gravity_torque,
    racjax.coriolis_centrifugal,
    racjax.kinetic_energy,
    racjax.rac_measure,
    racjax.modal_analysis,
    racjax.arm_angle_ik,
    racjax.arm_angle_of,
    racjax.other_branch,
    racjax.elbow_position,
    racjax.shoulder_frame,
    racjax.state_space_matrices,
    racjax.transfer_matrix,
]
#: kernels that need the arm-angle IK (robot.arm_joints)
ARM_KERNELS = (
    racjax.arm_angle_ik,
    racjax.arm_angle_of,
    racjax.other_branch,
    racjax.elbow_position,
    racjax.shoulder_frame,
)


def _shape(annotation, sizes: dict) -> tuple[int, ...] | None:
    """The concrete shape of a jaxtyping annotation (None: not a shaped array type)."""
    dims = getattr(annotation, "dim_str", None)
    if dims is None:
        return None
    out = []
    for token in dims.split():
        if token.isdigit():
            out.append(int(token))
        else:  # a dimension name or an expression of names: "N+1", "2*N"
            value = eval(token, {"__builtins__": {}}, dict(sizes))
            assert isinstance(value, int), token
            out.append(value)
    return tuple(out)


def _hints(fn) -> dict:
    return typing.get_type_hints(getattr(fn, "__wrapped__", fn))


@pytest.mark.parametrize("robot_name", ["paper", "arm7"])
@pytest.mark.parametrize("fn", KERNELS, ids=lambda f: f.__name__)
def test_annotated_shapes_hold(fn, robot_name, request):
    robot = request.getfixturevalue(robot_name)
    if fn in ARM_KERNELS and not len(robot.arm_joints):
        pytest.skip("no arm-angle IK on this robot")
    sizes = {"N": robot.num_joints, "m": robot.num_passive}
    hints = _hints(fn)
    args = []
    for name, annotation in hints.items():
        if name == "return":
            continue
        if annotation is racjax.Robot:
            args.append(robot)
        else:
            shape = _shape(annotation, sizes)
            if shape is None:  # an option (method: str, ...): its default
                break
            args.append(jax.ShapeDtypeStruct(shape, jnp.float64))
    result = jax.eval_shape(fn, *args)
    expected = hints["return"]
    parts = typing.get_args(expected) if typing.get_origin(expected) is tuple else None
    results, annotations = (result, parts) if parts else ((result,), (expected,))
    for value, annotation in zip(results, annotations, strict=True):
        shape = _shape(annotation, sizes)
        if shape is not None:
            assert value.shape == shape, f"{fn.__name__}: {value.shape} != {annotation}"


def test_the_check_reads_the_annotation():
    sizes = {"N": 5, "m": 1}
    hints = _hints(racjax.tip_jacobian)
    assert _shape(hints["return"], sizes) == (3, 5)
    assert _shape(_hints(racjax.joint_positions)["return"], sizes) == (6, 3)
    assert _shape(int, sizes) is None
    C = typing.get_args(_hints(racjax.state_space_matrices)["return"])[2]
    assert _shape(C, sizes) == (3, 10)  # "3 2*N"
