"""A robot file of either format: URDF (root ``<robot>``) or MJCF (root ``<mujoco>``), told
apart by the file's content, not its name."""

from __future__ import annotations

import os
from collections.abc import Sequence

from .reduce import Chain, LockSpec
from .robot import Robot
from .tree import parse_xml, read_robot_file
from .urdf import PassiveSpec, parse_urdf, reduce_urdf

__all__ = ["load_robot_file", "reduce_robot_file", "robot_file_format"]

FORMATS = {"robot": "urdf", "mujoco": "mjcf"}


def robot_file_format(text: str, source: str = "robot file") -> str:
    """ "urdf" or "mjcf": the format of robot file text by its root element (ValueError for
    malformed XML, refused constructs or another root)."""
    root = parse_xml(text, source)
    if root.tag not in FORMATS:
        raise ValueError(
            f"{source}: root element is <{root.tag}>, expected <robot> (URDF) or <mujoco> (MJCF)"
        )
    return FORMATS[root.tag]


def load_robot_file(
    path: str | os.PathLike,
    passive: PassiveSpec | None = None,
    tip: str = "tip",
    gravity: Sequence[float] | None = None,
    locked: LockSpec = None,
    base: str | None = None,
    elbow: str | None = None,
) -> Robot:
    """The :class:`Robot` of a URDF or MJCF file, by its content (:func:`racjax.load_urdf`,
    :func:`racjax.load_mjcf`; the same options). ``gravity`` None: (0, 0, -9.81) for URDF, the
    file's ``<option gravity>`` for MJCF; ``passive`` None: refused for URDF, the chain's
    stiff joints for MJCF."""
    path = os.fspath(path)
    text = read_robot_file(path)
    if robot_file_format(text, path) == "mjcf":
        from .mjcf import load_mjcf

        return load_mjcf(
            path, passive=passive, tip=tip, gravity=gravity, locked=locked, base=base, elbow=elbow
        )
    return parse_urdf(
        text,
        passive=passive,
        tip=tip,
        gravity=(0.0, 0.0, -9.81) if gravity is None else gravity,
        source=path,
        locked=locked,
        base=base,
        elbow=elbow,
    )


def reduce_robot_file(
    path: str | os.PathLike, tip: str = "tip", locked: LockSpec = None, base: str | None = None
) -> tuple[Chain, dict]:
    """(the reduced chain, {joint: (k_p, k_v, rest)} of its stiff MJCF joints: the passive
    joints an MJCF file declares; {} for a URDF) of a robot file, no Robot built (what
    ``racjax robot`` shows)."""
    path = os.fspath(path)
    text = read_robot_file(path)
    if robot_file_format(text, path) == "urdf":
        return reduce_urdf(text, tip=tip, locked=locked, base=base, source=path), {}
    from .mjcf import reduce_mjcf

    chain, _, stiff = reduce_mjcf(path, tip=tip, locked=locked, base=base)
    return chain, stiff
