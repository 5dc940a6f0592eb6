"""The robot options shared by ``racjax map``, ``racjax robot`` and ``racjax simulate``.

``--robot FILE`` ('paper' or a URDF/MJCF file), ``--passive NAME=KP,KV[,REST]``, ``--tip LINK``,
``--lock NAME[=VALUE]``, ``--base LINK`` and ``--elbow JOINT``: registered here once, read by
:func:`racjax.cli.map.load_robot`.
"""

from __future__ import annotations

from .main import link_name


def add_robot_arguments(p) -> None:
    """``--robot``, ``--passive``, ``--tip``, ``--lock``, ``--base`` and ``--elbow`` (the
    robot of :func:`racjax.cli.map.load_robot`)."""
    p.add_argument("--robot", default="paper", help="'paper' (default) or a URDF file")
    p.add_argument(
        "--passive",
        action="append",
        default=[],
        metavar="NAME=KP,KV[,REST]",
        help="passive joint: stiffness N m/rad, damping N m s/rad, rest angle rad "
        "(repeatable; replaces the paper's waist parameters)",
    )
    p.add_argument("--tip", type=link_name, help="tip frame (URDF link; default 'tip')")
    add_reduction_arguments(p)
    p.add_argument(
        "--elbow",
        default=None,
        metavar="JOINT",
        help="the joint whose frame origin is the elbow point of the arm angle on arms "
        "without a spherical shoulder (default: the last active joint)",
    )


def add_reduction_arguments(p) -> None:
    """``--lock NAME[=VALUE]`` (repeatable) and ``--base LINK``: how a URDF tree is reduced."""
    p.add_argument(
        "--lock",
        action="append",
        default=[],
        metavar="NAME[=VALUE]",
        help="hold a joint fixed at VALUE (rad or m; default 0), also a joint of the chain "
        "(repeatable). Joints off the base-tip chain are locked at 0 anyway",
    )
    p.add_argument(
        "--base",
        default=None,
        metavar="LINK",
        help="URDF link the chain starts from (default: the root link); the joints above it "
        "are locked and place it",
    )
