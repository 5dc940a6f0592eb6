"""Reading racjax map files and unfinished jobs: :func:`open_map`, :func:`map_summary`,
:func:`read_slice`, :func:`verify_map`.

They accept complete maps and unfinished jobs (``FILE.h5.partial``: a journal directory, shown
through an in-memory view of its finished tiles, :func:`racjax.maps.store.journal_view`) with
bounded memory, and refuse anything else with a :class:`racjax.maps.mapfile.MapFileError`
naming the file (a regular file at ``FILE.h5.partial``: made by another version of racjax).
Every file is checked as :mod:`racjax.maps.mapfile` says (its ``check_structure`` when opened,
``read_checked`` on every chunk read). This module sits above both the layout
(:mod:`racjax.maps.mapfile`) and the journal (:mod:`racjax.maps.store`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from typing import NamedTuple

import h5py
import numpy as np

from .mapfile import (
    COORDINATES,
    PARTIAL_SUFFIX,
    READ_ERRORS,
    MapConflictError,
    MapFileError,
    MapInUseError,
    attr_text,
    check_structure,
    open_h5,
    read_checked,
    robot_of,
)
from .store import journal_view


def verify_complete_map(path: str) -> None:
    """Before a job says "nothing to do" for the complete map ``path`` of its own job: read it
    all (:func:`verify_map`); a damaged one raises :class:`MapConflictError` (the caller offers
    ``overwrite``, which recomputes it), so a rerun never keeps a damaged map as done."""
    try:
        verify_map(path)
    except MapInUseError:
        raise
    except MapFileError as exc:
        raise MapConflictError(f"{exc}; it holds this job's map, but damaged") from None


def resolve_map_path(path: str | os.PathLike) -> str:
    """``path``, or ``path.partial`` when only the unfinished job exists; MapFileError if none."""
    path = os.fspath(path)
    if os.path.exists(path):
        return path
    if os.path.exists(path + PARTIAL_SUFFIX):
        return path + PARTIAL_SUFFIX
    raise MapFileError(f"{path}: no such map file")


def open_map(path: str | os.PathLike) -> h5py.File:
    """Open a map read-only: a complete map or an unfinished job's journal (an in-memory HDF5
    view of its finished tiles, :func:`racjax.maps.store.journal_view`).

    Raises MapFileError (one line naming the file) when it is missing, not HDF5, truncated, not
    a racjax map, its essential attributes and coordinates are malformed, or it is a
    ``.partial`` that is not a journal folder (racjax writes no map of that name).
    """
    path = resolve_map_path(path)
    if os.path.isdir(path):
        view = journal_view(path)
        try:
            check_structure(view, path)
        except BaseException:
            view.close()
            raise
        return view
    if path.endswith(PARTIAL_SUFFIX):
        raise MapFileError(
            f"{path} is not a racjax job journal (a file, not a folder): an unfinished map made "
            "by another version of racjax, which this version does not read"
        )
    try:
        f = open_h5(path, "r")
    except MapFileError:
        raise
    except READ_ERRORS as exc:
        raise MapFileError(f"{path} is not a readable HDF5 file ({exc})") from None
    try:
        check_structure(f, path)
    except BaseException:
        f.close()
        raise
    return f


def map_summary(path: str | os.PathLike) -> dict:
    """Summary of a map file (streamed, bounded memory): metadata, progress, value ranges.

    The file is verified first and in full (:func:`check_structure`, then every chunk of every
    variable through :func:`read_checked`): MapFileError (one line naming the file and what is
    wrong) on any damage, so a printed summary is one of an intact map.
    """
    with open_map(path) as f:
        name = os.fspath(resolve_map_path(path))
        try:
            return _summary(f, name)
        except READ_ERRORS as exc:
            if isinstance(exc, MapFileError):
                raise
            raise MapFileError(
                f"{name} is a damaged racjax map ({exc.__class__.__name__}: {exc})"
            ) from None


def verify_map(path: str | os.PathLike) -> None:
    """Read a whole map and check it (:func:`map_summary`); MapFileError if it is damaged."""
    map_summary(path)


#: the variables whose ranges a summary shows
_SUMMARY_STATS = (
    "best_measure",
    "worst_measure",
    "best_arm_angle",
    "best_natural_frequency",
    "tip_residual",
    "projected_gradient_norm",
    "best_feasible_measure",
    "best_feasible_arm_angle",
)


def _summary(f: h5py.File, path: str) -> dict:
    done = f["progress/done"][...].astype(bool)
    attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    variables = sorted(k for k in f if isinstance(f[k], h5py.Dataset) and k not in COORDINATES)
    ranges = {n: [np.inf, -np.inf] for n in _SUMMARY_STATS if n in f}
    n_reach = n_seen = n_within = 0
    for region in x_blocks(f):
        block = read_checked(f, path, variables, region)
        reach = block["reachable"]
        n_reach += int(np.count_nonzero(reach == 1))
        n_seen += int(np.count_nonzero(reach != 255))
        if "best_within_limits" in block:
            n_within += int(np.count_nonzero((reach == 1) & (block["best_within_limits"] == 1)))
        for name, lo_hi in ranges.items():
            vals = block[name]
            vals = vals[..., 0] if vals.ndim == 4 else vals
            vals = vals[np.isfinite(vals)]
            if vals.size:
                lo_hi[0], lo_hi[1] = min(lo_hi[0], vals.min()), max(lo_hi[1], vals.max())
    stats = {
        name: (float(lo), float(hi), attr_text(f[name].attrs["units"])) if hi >= lo else None
        for name, (lo, hi) in ranges.items()
    }
    job = json.loads(attrs["job"])
    robot = robot_of(attrs, job)  # rebuilt as check_structure did: the joint types
    prismatic = (
        []
        if isinstance(robot, str)
        else [n for n, lin in zip(robot.joint_names, robot.prismatic, strict=True) if lin]
    )
    return {
        "path": path,
        "attrs": attrs,
        "complete": bool(attrs.get("complete", 0)),
        "grid": json.loads(attrs["grid"]),
        "job": job,
        "passive": json.loads(attrs["passive_joints"]),
        "prismatic_joints": prismatic,
        "joints": [attr_text(j) for j in f["joint"][...]],
        "chunks_done": int(done.sum()),
        "chunks_total": int(done.size),
        "tips_computed": n_seen,
        "tips_reachable": n_reach,
        # reachable tips whose best configuration is inside the joint limits (refined maps
        # with limits; None for others)
        "tips_best_within_limits": n_within if "best_within_limits" in f else None,
        "variables": sorted(k for k in f if isinstance(f[k], h5py.Dataset)),
        "stats": stats,
        "size_bytes": _disk_size(path),
    }


def x_blocks(f: h5py.File, max_elements: int = 2**21) -> Iterator[tuple[slice, slice, slice]]:
    """(x, y, z) regions of whole x planes, whole tiles along x, each holding at most about
    ``max_elements`` values of the map's largest variable (bounded memory)."""
    shape = f["best_measure"].shape[:3]
    tile_x = int(f["progress/done"].attrs["tile_shape"][0])
    per_plane = max(
        int(np.prod(f[n].shape[1:]))
        for n in f
        if isinstance(f[n], h5py.Dataset) and n not in COORDINATES
    )
    step = tile_x * max(1, max_elements // max(1, per_plane * tile_x))
    for i in range(0, shape[0], step):
        yield (slice(i, min(i + step, shape[0])), slice(None), slice(None))


def _disk_size(path: str) -> int:
    """Bytes of a map file, or of every file of a journal directory."""
    if not os.path.isdir(path):
        return os.path.getsize(path)
    return sum(
        os.path.getsize(os.path.join(root, n)) for root, _, names in os.walk(path) for n in names
    )


class MapSlice(NamedTuple):
    """One plane of a map: ``axis`` fixed at ``value`` (the nearest grid value to ``requested``).

    h, v: names of the plane's horizontal and vertical axes; h_values (H,), v_values (V,) m;
    fields: name -> (H, V) array (NaN where unreachable or not yet computed); units: name -> str.
    """

    axis: str
    value: float
    requested: float
    h: str
    v: str
    h_values: np.ndarray
    v_values: np.ndarray
    fields: dict
    units: dict
    attrs: dict


def read_slice(
    path: str | os.PathLike,
    axis: str = "z",
    value: float | None = None,
    names: tuple[str, ...] = ("best_measure", "best_arm_angle", "reachable"),
) -> MapSlice:
    """The plane ``axis = value`` (nearest grid value; the middle one when value is None)."""
    if axis not in ("x", "y", "z"):
        raise ValueError(f"slice axis must be x, y or z, got {axis!r}")
    with open_map(path) as f:
        try:
            return _slice(f, os.fspath(resolve_map_path(path)), axis, value, names)
        except READ_ERRORS as exc:
            if isinstance(exc, MapFileError):
                raise
            raise MapFileError(
                f"{resolve_map_path(path)} is a damaged racjax map "
                f"({exc.__class__.__name__}: {exc})"
            ) from None


def _slice(
    f: h5py.File, path: str, axis: str, value: float | None, names: tuple[str, ...]
) -> MapSlice:
    coords = f[axis][...]
    k = len(coords) // 2 if value is None else int(np.argmin(np.abs(coords - value)))
    others = [a for a in "xyz" if a != axis]
    index = tuple(0 if a == axis else slice(None) for a in "xyz")
    sx, sy, sz = (slice(k, k + 1) if a == axis else slice(None) for a in "xyz")
    read = read_checked(f, path, names, (sx, sy, sz))
    fields = {n: v[index] for n, v in read.items()}
    attrs = {k2: (v.decode() if isinstance(v, bytes) else v) for k2, v in f.attrs.items()}
    return MapSlice(
        axis,
        float(coords[k]),
        float(coords[k] if value is None else value),
        others[0],
        others[1],
        f[others[0]][...],
        f[others[1]][...],
        fields,
        {n: attr_text(f[n].attrs["units"]) for n in names},
        attrs,
    )
