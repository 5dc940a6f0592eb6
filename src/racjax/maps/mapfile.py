"""The HDF5 layout of a racjax workspace map: creating the file, checking it, reading it.

:mod:`racjax.maps.runner` runs the job (chunks, resume, crash consistency; see its docstring);
this module owns what is on disk:

* coordinates ``x``, ``y``, ``z`` (m), ``arm_angle`` (rad), ``mode``, ``joint`` as netCDF-4
  dimension scales, so the file opens with xarray (engine h5netcdf) as a labelled dataset;
* the (x, y, z[, joint | mode]) variables of :data:`XYZ_VARIABLES` and, with ``store_all``,
  ``measure`` (x, y, z, arm_angle, mode); every variable carries ``units`` and ``long_name``;
  HDF5 chunks are the job's tiles (:func:`tile_shape`, :func:`tiles`), gzip + shuffle;
* ``progress/done`` (one flag per tile) and the root attributes (racjax version, command line,
  robot URDF and passive parameters, precision, grid, job fingerprint, ``complete``);
* readers (:func:`open_map`, :func:`map_summary`, :func:`read_slice`) that accept complete and
  unfinished (``.partial``) maps with bounded memory.

Maps of ``--resolver projected-gradient`` have no ``arm_angle`` coordinate and the variables
of :data:`PROJECTED_VARIABLES` instead (root attributes ``resolver``, ``starts``).

Everything here is re-exported by :mod:`racjax.maps.runner` (``from racjax.maps.runner import ...``
keeps working).
"""

from __future__ import annotations

import datetime
import hashlib
import itertools
import json
import os
from collections.abc import Iterator
from typing import TYPE_CHECKING, NamedTuple

import h5py
import numpy as np

from ..ik.arm_angle import ARM_ANGLE_CONVENTION
from ..model.robot import Robot

if TYPE_CHECKING:
    from .runner import GridSpec

#: gzip level of the map's datasets (with shuffle). Measured (scripts/map_benchmark.py, 40^3 tips
#: x 100 angles, --store-all, 51 MB of float64 measure): level 1 -> 19.3 MB, 0.74 s CPU; level 4
#: (h5py's default) -> 18.9 MB, 0.84 s; level 6 -> 18.8 MB, 0.93 s. float64 mantissas hardly
#: compress, so the cheapest level costs 2 % in size; summary-only maps are ~1 MB either way.
GZIP_LEVEL = 1

LAYOUT_VERSION = 1
PARTIAL_SUFFIX = ".partial"

XYZ_VARIABLES = (
    "best_arm_angle",
    "best_measure",
    "worst_arm_angle",
    "worst_measure",
    "best_joint_angles",
    "best_natural_frequency",
    "reachable",
)
OBJECTIVE = "best/worst: highest/lowest RAC measure of mode 0 over the K arm angles"


#: what h5py raises on damaged, truncated or foreign files
_READ_ERRORS = (OSError, KeyError, ValueError, TypeError, RuntimeError, IndexError)


class MapFileError(ValueError):
    """An output file conflict or an unreadable map file (message names the file)."""


class MapInUseError(MapFileError):
    """The file is open for writing in another process (HDF5 file lock)."""


def tile_shape(shape: tuple[int, int, int], tips_per_chunk: int) -> tuple[int, int, int]:
    """Tile of at most ``tips_per_chunk`` tips: whole z columns first, then y, then x."""
    n = max(1, int(tips_per_chunk))
    nx, ny, nz = shape
    cz = min(nz, n)
    cy = min(ny, max(1, n // cz))
    cx = min(nx, max(1, n // (cz * cy)))
    return (cx, cy, cz)


def tiles(shape: tuple[int, int, int], tile: tuple[int, int, int]) -> list[tuple[slice, ...]]:
    """The (x, y, z) slices of every tile, C order (tile index = position in this list)."""
    starts = itertools.product(*(range(0, n, c) for n, c in zip(shape, tile)))
    return [
        tuple(slice(i, min(i + c, n)) for i, c, n in zip(start, tile, shape)) for start in starts
    ]


def job_fingerprint(description: dict) -> str:
    """sha256 of the canonical JSON of :func:`job_description`."""
    return hashlib.sha256(json.dumps(description, sort_keys=True).encode()).hexdigest()


# -- file layout --------------------------------------------------------------------------------
_COORDS = {
    "x": ("m", "tip position x (world frame, lateral)"),
    "y": ("m", "tip position y (world frame, forward)"),
    "z": ("m", "tip position z (world frame, up)"),
    "arm_angle": ("rad", "arm angle psi (0: elbow lowest, right-handed about shoulder->tip)"),
    "mode": ("1", "vibration mode index (0: lowest natural frequency)"),
    "joint": ("1", "joint name, chain order"),
}
_VARIABLES = {  # name: (dims, units, long_name)
    "measure": (
        ("x", "y", "z", "arm_angle", "mode"),
        "m/N",
        "RAC measure w_i (eq. 22); NaN where unreachable or singular",
    ),
    "best_arm_angle": (("x", "y", "z"), "rad", "arm angle of the highest mode-0 RAC measure"),
    "best_measure": (("x", "y", "z"), "m/N", "highest mode-0 RAC measure over the arm angles"),
    "worst_arm_angle": (("x", "y", "z"), "rad", "arm angle of the lowest mode-0 RAC measure"),
    "worst_measure": (("x", "y", "z"), "m/N", "lowest mode-0 RAC measure over the arm angles"),
    "best_joint_angles": (
        ("x", "y", "z", "joint"),
        "rad",
        ("joint angles at the best arm angle (canonical branch, passive joints at equilibrium)"),
    ),
    "best_natural_frequency": (
        ("x", "y", "z", "mode"),
        "rad/s",
        "natural frequencies at the best arm angle",
    ),
    "reachable": (
        ("x", "y", "z"),
        "1",
        "1 where some arm angle is reachable and non-singular, else 0",
    ),
}


#: variables of a ``--resolver projected-gradient`` map (no arm_angle coordinate): per tip, the
#: best of S starts of :func:`racjax.resolve_redundancy` (name: (dims, units, long_name))
PROJECTED_VARIABLES = {
    "best_measure": (
        ("x", "y", "z"),
        "m/N",
        (
            "objective (lowest-frequency-first: mode-0 RAC measure) of the best "
            "configuration found by projected gradient ascent"
        ),
    ),
    "best_joint_angles": (
        ("x", "y", "z", "joint"),
        "rad",
        ("joint angles of the best configuration (passive joints at equilibrium)"),
    ),
    "best_natural_frequency": (
        ("x", "y", "z", "mode"),
        "rad/s",
        "natural frequencies at the best configuration",
    ),
    "reachable": (
        ("x", "y", "z"),
        "1",
        "1 where the resolver converged with tip residual <= 1e-8 m, else 0",
    ),
    "converged": (
        ("x", "y", "z"),
        "1",
        "1 where the chosen start converged (projected gradient below tolerance)",
    ),
    "tip_residual": (("x", "y", "z"), "m", "|r(q) - r_d| of the chosen start"),
    "projected_gradient_norm": (
        ("x", "y", "z"),
        "m/N/rad",
        "norm of the projected gradient at the chosen start",
    ),
}
PROJECTED_OBJECTIVE = (
    "best: highest objective (lowest-frequency-first) over S seeded random "
    "starts of projected gradient ascent on the self-motion set"
)
_FLAGS = ("reachable", "converged")


def job_resolver(description: dict) -> str:
    """ "arm-angle" or "projected-gradient" (the ``resolver`` entry of a job description)."""
    return description.get("resolver", {}).get("name", "arm-angle")


def job_objective(description: dict) -> str:
    """The mode-priority objective (racjax.rac.objectives) of a refined or projected-gradient job
    description; "lexicographic" for the plain sweep and for jobs that predate the option."""
    job = description.get("refine") or description.get("resolver") or {}
    return job.get("objective", "lexicographic")


def _create_file(
    path: str,
    robot: Robot,
    grid: GridSpec,
    store_all: bool,
    tile: tuple[int, int, int],
    description: dict,
    command: str,
) -> h5py.File:
    projected = job_resolver(description) == "projected-gradient"
    f = h5py.File(path, "w")
    coords = {
        "x": grid.x.values(),
        "y": grid.y.values(),
        "z": grid.z.values(),
        "arm_angle": grid.arm_angles(),
        "mode": np.arange(robot.num_passive),
        "joint": np.array(robot.joint_names, dtype=object),
    }
    if projected:
        del coords["arm_angle"]
    for dimid, (name, values) in enumerate(coords.items()):
        dtype = h5py.string_dtype() if values.dtype == object else values.dtype
        ds = f.create_dataset(name, data=values, dtype=dtype)
        ds.make_scale(name)
        ds.attrs["units"], ds.attrs["long_name"] = _COORDS[name]
        ds.attrs["_Netcdf4Dimid"] = np.int32(dimid)
    sizes = {k: len(v) for k, v in coords.items()}
    for name, (dims, units, long_name) in (
        PROJECTED_VARIABLES if projected else _VARIABLES
    ).items():
        if name == "measure" and not store_all:
            continue
        shape = tuple(sizes[d] for d in dims)
        dtype = np.uint8 if name in _FLAGS else robot.dtype
        ds = f.create_dataset(
            name,
            shape=shape,
            dtype=dtype,
            chunks=tile + shape[3:],
            compression="gzip",
            compression_opts=GZIP_LEVEL,
            shuffle=True,
            fillvalue=255 if name in _FLAGS else np.nan,
        )
        for k, d in enumerate(dims):
            ds.dims[k].attach_scale(f[d])
        ds.attrs["units"], ds.attrs["long_name"] = units, long_name
        if name in _FLAGS:
            ds.attrs["flag_values"] = np.array([0, 1], np.uint8)
            ds.attrs["flag_meanings"] = (
                "unreachable reachable" if name == "reachable" else "not_converged converged"
            )
    from .._version import __version__

    attrs = {
        "title": "racjax RAC workspace map",
        "racjax_version": __version__,
        "command": command,
        "created": _now(),
        "robot_name": robot.name,
        "robot_urdf": robot.urdf,
        "tip_frame": robot.tip_name,
        "passive_joints": json.dumps(robot.passive_parameters()),
        "gravity": json.dumps([float(g) for g in np.asarray(robot.gravity)]),
        "precision": str(np.dtype(robot.dtype)),
        "grid": json.dumps(grid.as_dict()),
        "arm_angle_convention": ARM_ANGLE_CONVENTION,
        "objective": OBJECTIVE,
        "resolver": job_resolver(description),
        "job": json.dumps(description, sort_keys=True),
        "job_fingerprint": job_fingerprint(description),
        "layout_version": LAYOUT_VERSION,
        "complete": np.int8(0),
    }
    if projected:
        del attrs["arm_angle_convention"]
        attrs["objective"] = PROJECTED_OBJECTIVE
        attrs["starts"] = np.int64(description["resolver"]["starts"])
    kind = job_objective(description)
    if kind != "lexicographic":  # best/worst measure are that objective's values
        attrs["objective"] = (
            f"{attrs['objective']}; objective {kind!r} over the modes "
            "(racjax.rac.objectives), not lowest-frequency-first"
        )
    f.attrs.update(attrs)
    progress = f.create_group("progress")
    done = progress.create_dataset("done", data=np.zeros(len(tiles(grid.shape, tile)), np.uint8))
    done.attrs["tile_shape"] = np.array(tile, np.int64)
    done.attrs["long_name"] = "1 where the chunk (tile of the x, y, z grid) is written"
    done.attrs["units"] = "1"
    f.flush()
    return f


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _open_h5(path: str, mode: str) -> h5py.File:
    """h5py.File, with HDF5's lock conflict (another process writing it) as a MapFileError."""
    try:
        return h5py.File(path, mode)
    except BlockingIOError:
        raise MapInUseError(
            f"{path} is open for writing in another process (a racjax map of "
            "it still running?); wait for it or stop it"
        ) from None


def _read_fingerprint(path: str) -> tuple[str, dict, bool]:
    """(fingerprint, job description, complete) of a map file; MapFileError if unreadable."""
    try:
        with _open_h5(path, "r") as f:
            return (
                str(f.attrs["job_fingerprint"]),
                json.loads(f.attrs["job"]),
                bool(f.attrs.get("complete", 0)),
            )
    except MapInUseError:
        raise
    except _READ_ERRORS as exc:  # not HDF5, truncated, or not a racjax map
        raise MapFileError(
            f"{path} is not a readable racjax map ({exc.__class__.__name__}: {exc})"
        ) from None


def _verify_partial(f: h5py.File) -> np.ndarray:
    """The done mask, after reading back every done tile of the (x, y, z) variables."""
    done = f["progress/done"][...].astype(bool)
    tile = tuple(int(c) for c in f["progress/done"].attrs["tile_shape"])
    shape = f["reachable"].shape
    for k, sl in enumerate(tiles(shape, tile)):
        if not done[k]:
            continue
        reach = f["reachable"][sl]
        if not np.isin(reach, (0, 1)).all():
            raise MapFileError(f"chunk {k} is flagged done but its data is missing")
        for name in (*XYZ_VARIABLES[:-1], *PROJECTED_VARIABLES):
            if name in f and name not in _FLAGS:
                f[name][sl]
    return done


# -- reading ------------------------------------------------------------------------------------
def resolve_map_path(path: str | os.PathLike) -> str:
    """``path``, or ``path.partial`` when only the unfinished job exists; MapFileError if none."""
    path = os.fspath(path)
    if os.path.exists(path):
        return path
    if os.path.exists(path + PARTIAL_SUFFIX):
        return path + PARTIAL_SUFFIX
    raise MapFileError(f"{path}: no such map file")


def open_map(path: str | os.PathLike) -> h5py.File:
    """Open a map (complete or partial) read-only; MapFileError if it is not a racjax map."""
    path = resolve_map_path(path)
    try:
        f = _open_h5(path, "r")
    except MapInUseError:
        raise
    except _READ_ERRORS as exc:
        raise MapFileError(f"{path} is not a readable HDF5 file ({exc})") from None
    if "job_fingerprint" not in f.attrs or "best_measure" not in f:
        f.close()
        raise MapFileError(f"{path} is not a racjax map (no job_fingerprint / best_measure)")
    return f


def iter_blocks(ds: h5py.Dataset, max_elements: int = 2**22) -> Iterator[np.ndarray]:
    """Blocks of whole x planes of an (x, y, z, ...) dataset, each <= ``max_elements``."""
    per_plane = max(1, int(np.prod(ds.shape[1:])))
    step = max(1, max_elements // per_plane)
    for i in range(0, ds.shape[0], step):
        yield ds[i : i + step]


def map_summary(path: str | os.PathLike) -> dict:
    """Summary of a map file (streamed, bounded memory): metadata, progress, value ranges."""
    with open_map(path) as f:
        done = f["progress/done"][...].astype(bool)
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        stats: dict = {}
        n_reach = n_seen = 0
        for block in iter_blocks(f["reachable"]):
            n_reach += int(np.count_nonzero(block == 1))
            n_seen += int(np.count_nonzero(block != 255))
        for name in (
            "best_measure",
            "worst_measure",
            "best_arm_angle",
            "best_natural_frequency",
            "tip_residual",
            "projected_gradient_norm",
        ):
            if name not in f:  # arm-angle fields of projected-gradient maps and vice versa
                continue
            lo, hi = np.inf, -np.inf
            for block in iter_blocks(f[name]):
                vals = block[..., 0] if block.ndim == 4 else block
                vals = vals[np.isfinite(vals)]
                if vals.size:
                    lo, hi = min(lo, vals.min()), max(hi, vals.max())
            stats[name] = (float(lo), float(hi), str(f[name].attrs["units"])) if hi >= lo else None
        return {
            "path": f.filename,
            "attrs": attrs,
            "complete": bool(attrs.get("complete", 0)),
            "grid": json.loads(attrs["grid"]),
            "joints": [j.decode() if isinstance(j, bytes) else j for j in f["joint"][...]],
            "chunks_done": int(done.sum()),
            "chunks_total": int(done.size),
            "tips_computed": n_seen,
            "tips_reachable": n_reach,
            "variables": sorted(k for k in f if isinstance(f[k], h5py.Dataset)),
            "stats": stats,
            "size_bytes": os.path.getsize(f.filename),
        }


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
        coords = f[axis][...]
        k = len(coords) // 2 if value is None else int(np.argmin(np.abs(coords - value)))
        others = [a for a in "xyz" if a != axis]
        index = tuple(k if a == axis else slice(None) for a in "xyz")
        missing = [n for n in names if n not in f]
        if missing:  # e.g. best_arm_angle of a projected-gradient map
            raise MapFileError(
                f"{f.filename} has no variable {', '.join(missing)} (a "
                f"{f.attrs.get('resolver', 'arm-angle')} map)"
            )
        fields = {n: f[n][index] for n in names}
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
            {n: str(f[n].attrs["units"]) for n in names},
            attrs,
        )
