"""The HDF5 layout of a racjax workspace map: building the file, reading it.

:mod:`racjax.maps.store` runs the crash-consistent journal and assembles the final file with
:func:`write_layout`; this module owns what a map file holds (docs/maps.md):

* coordinates ``x``, ``y``, ``z`` (m), ``arm_angle`` (rad), ``mode``, ``joint`` as netCDF-4
  dimension scales, so the file opens with xarray (engine h5netcdf) as a labelled dataset;
* the (x, y, z[, joint | mode]) variables of :data:`XYZ_VARIABLES` and, with ``store_all``,
  ``measure`` (x, y, z, arm_angle, mode); every variable carries ``units`` and ``long_name``;
  HDF5 chunks are the job's tiles (:func:`tile_shape`, :func:`tiles`), gzip + shuffle;
* ``progress/done`` (one flag per tile) and the root attributes (racjax version, command line,
  robot URDF and passive parameters, precision, grid, job fingerprint, ``complete``);
* readers (:func:`open_map`, :func:`map_summary`, :func:`read_slice`) that accept complete maps
  and unfinished jobs (``FILE.h5.partial``: a journal directory, shown through an in-memory
  view of its finished tiles; or an HDF5 partial file of racjax before the journal) with
  bounded memory, and refuse anything else with a :class:`MapFileError` naming the file.

Maps of ``--resolver projected-gradient`` have no ``arm_angle`` coordinate and the variables
of :data:`PROJECTED_VARIABLES` instead (root attributes ``resolver``, ``starts``).
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
import stat
from collections.abc import Iterator
from typing import NamedTuple

import h5py
import numpy as np

from ..ik.arm_angle import ARM_ANGLE_CONVENTION
from ..model.robot import Robot
from .spec import GridSpec, num_tiles, tile_shape, tiles  # noqa: F401  (re-exported)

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


#: what h5py and json raise on damaged, truncated or foreign files (json.JSONDecodeError and
#: UnicodeDecodeError are ValueErrors; AttributeError: an attribute of an unexpected type)
_READ_ERRORS = (OSError, KeyError, ValueError, TypeError, RuntimeError, IndexError, AttributeError)


class MapFileError(ValueError):
    """An output file conflict or an unreadable map file (message names the file)."""


class MapConflictError(MapFileError):
    """The output (or its journal) holds another job; ``subject`` says which, without advice
    (the library advises ``overwrite=True``; the CLI words its own)."""

    def __init__(self, subject: str):
        super().__init__(f"{subject}; pass overwrite=True to replace it, or choose another output")
        self.subject = subject


class MapInUseError(MapFileError):
    """The file is open for writing in another process (HDF5 file lock)."""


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
        "1 where the chosen start converged (projected gradient below tolerance, or the "
        "objective at its bound 0: a RAC)",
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


def build_layout(
    robot: Robot,
    grid: GridSpec,
    store_all: bool,
    description: dict,
    command: str,
    extra_variables: dict | None = None,
) -> dict:
    """The JSON-able layout of a map: coordinates, variables and root attributes.

    ``extra_variables``: {name: (units, long_name)} of further (x, y, z) variables of the
    robot's dtype (--refine's fields). The journal stores this dict (job.json), so a map file
    (or an in-memory view of an unfinished job) is built from it without the robot.
    Returns {"coords": {name: [values]}, "variables": {name: {"dims", "dtype", "units",
    "long_name"}}, "attrs": {name: value}}.
    """
    projected = job_resolver(description) == "projected-gradient"
    coords = {
        "x": grid.x.values().tolist(),
        "y": grid.y.values().tolist(),
        "z": grid.z.values().tolist(),
        "arm_angle": grid.arm_angles().tolist(),
        "mode": list(range(robot.num_passive)),
        "joint": list(robot.joint_names),
    }
    if projected:
        del coords["arm_angle"]
    dtype = str(np.dtype(robot.dtype))
    variables = {}
    for name, (dims, units, long_name) in (
        PROJECTED_VARIABLES if projected else _VARIABLES
    ).items():
        if name == "measure" and not store_all:
            continue
        variables[name] = {
            "dims": list(dims),
            "dtype": "uint8" if name in _FLAGS else dtype,
            "units": units,
            "long_name": long_name,
        }
    for name, (units, long_name) in (extra_variables or {}).items():
        variables[name] = {
            "dims": ["x", "y", "z"],
            "dtype": dtype,
            "units": units,
            "long_name": long_name,
        }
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
        "precision": dtype,
        "grid": json.dumps(grid.as_dict()),
        "arm_angle_convention": ARM_ANGLE_CONVENTION,
        "objective": OBJECTIVE,
        "resolver": job_resolver(description),
        "job": json.dumps(description, sort_keys=True),
        "job_fingerprint": job_fingerprint(description),
        "layout_version": LAYOUT_VERSION,
    }
    if projected:
        del attrs["arm_angle_convention"]
        attrs["objective"] = PROJECTED_OBJECTIVE
        attrs["starts"] = int(description["resolver"]["starts"])
    kind = job_objective(description)
    if kind != "lexicographic":  # best/worst measure are that objective's values
        attrs["objective"] = (
            f"{attrs['objective']}; objective {kind!r} over the modes "
            "(racjax.rac.objectives), not lowest-frequency-first"
        )
    return {"coords": coords, "variables": variables, "attrs": attrs}


def variable_shape(layout: dict, name: str) -> tuple[int, ...]:
    """Shape of a variable of ``layout`` (:func:`build_layout`)."""
    return tuple(len(layout["coords"][d]) for d in layout["variables"][name]["dims"])


#: root attributes stored with a fixed integer type (the rest: str or int64)
_INT_ATTRS = {"complete": np.int8, "starts": np.int64}


def write_layout(
    f: h5py.File, layout: dict, tile: tuple[int, int, int], done: np.ndarray, complete: bool
) -> None:
    """Create the coordinates, the (empty, fill-valued) variables, ``progress/done`` (= ``done``)
    and the root attributes of ``layout`` in the empty file ``f``."""
    for dimid, (name, values) in enumerate(layout["coords"].items()):
        if name == "joint":
            ds = f.create_dataset(name, data=np.array(values, object), dtype=h5py.string_dtype())
        else:
            ds = f.create_dataset(
                name, data=np.asarray(values, np.int64 if name == "mode" else float)
            )
        ds.make_scale(name)
        ds.attrs["units"], ds.attrs["long_name"] = _COORDS[name]
        ds.attrs["_Netcdf4Dimid"] = np.int32(dimid)
    for name, v in layout["variables"].items():
        shape = variable_shape(layout, name)
        flag = v["dtype"] == "uint8"
        ds = f.create_dataset(
            name,
            shape=shape,
            dtype=np.dtype(v["dtype"]),
            chunks=tuple(tile) + shape[3:],
            compression="gzip",
            compression_opts=GZIP_LEVEL,
            shuffle=True,
            fillvalue=255 if flag else np.nan,
        )
        for k, d in enumerate(v["dims"]):
            ds.dims[k].attach_scale(f[d])
        ds.attrs["units"], ds.attrs["long_name"] = v["units"], v["long_name"]
        if flag:
            ds.attrs["flag_values"] = np.array([0, 1], np.uint8)
            ds.attrs["flag_meanings"] = (
                "unreachable reachable" if name == "reachable" else "not_converged converged"
            )
    attrs = dict(layout["attrs"], complete=int(complete))
    f.attrs.update({k: _INT_ATTRS[k](v) if k in _INT_ATTRS else v for k, v in attrs.items()})
    progress = f.create_group("progress")
    ds = progress.create_dataset("done", data=np.asarray(done, np.uint8))
    ds.attrs["tile_shape"] = np.array(tile, np.int64)
    ds.attrs["long_name"] = "1 where the chunk (tile of the x, y, z grid) is written"
    ds.attrs["units"] = "1"


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _open_h5(path: str, mode: str) -> h5py.File:
    """h5py.File, with HDF5's lock conflict (another process writing it) as a MapFileError;
    anything but a regular file (a FIFO would block, /dev/zero never ends) is refused."""
    try:
        regular = stat.S_ISREG(os.stat(path).st_mode)
    except OSError as exc:
        raise MapFileError(f"{path}: {exc.strerror}") from None
    if not regular:
        raise MapFileError(f"{path} is not a regular file (not a racjax map)")
    try:
        return h5py.File(path, mode)
    except BlockingIOError:
        raise MapInUseError(
            f"{path} is open for writing in another process (a racjax map of "
            "it still running?); wait for it or stop it"
        ) from None


def read_fingerprint(path: str) -> tuple[str, dict, bool]:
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
    """Open a map read-only: a complete map, an HDF5 partial file, or an unfinished job's
    journal (an in-memory HDF5 view of its finished tiles, :func:`racjax.maps.store.journal_view`).

    Raises MapFileError (one line naming the file) when it is missing, not HDF5, truncated, not
    a racjax map, or its essential attributes and coordinates are malformed.
    """
    path = resolve_map_path(path)
    if os.path.isdir(path):
        from .store import journal_view  # the journal builds the view with write_layout

        return journal_view(path)
    try:
        f = _open_h5(path, "r")
    except MapInUseError:
        raise
    except _READ_ERRORS as exc:
        raise MapFileError(f"{path} is not a readable HDF5 file ({exc})") from None
    try:
        check_structure(f, path)
    except BaseException:
        f.close()
        raise
    return f


def check_structure(f: h5py.File, path: str) -> None:
    """MapFileError unless ``f`` has a racjax map's attributes, coordinates and progress flags
    with consistent shapes (reads only small datasets)."""
    if "job_fingerprint" not in f.attrs or "best_measure" not in f:
        raise MapFileError(f"{path} is not a racjax map (no job_fingerprint / best_measure)")
    try:
        grid = json.loads(_text(f.attrs["grid"]))
        json.loads(_text(f.attrs["job"]))
        json.loads(_text(f.attrs["passive_joints"]))
        shape = (int(grid["x"]["num"]), int(grid["y"]["num"]), int(grid["z"]["num"]))
        coords = tuple(f[a].shape[0] for a in "xyz")
        done = f["progress/done"]
        tile = tuple(int(c) for c in done.attrs["tile_shape"])
        t = (tile + (1, 1, 1))[:3]
        ok = (
            coords == shape
            and f["best_measure"].shape[:3] == shape
            and f["reachable"].shape[:3] == shape
            and len(tile) == 3
            and min(tile) >= 1
            and done.shape == (num_tiles(shape, (t[0], t[1], t[2])),)
        )
    except _READ_ERRORS as exc:
        raise MapFileError(
            f"{path} is a damaged racjax map ({exc.__class__.__name__}: {exc})"
        ) from None
    if not ok:
        raise MapFileError(f"{path} is a damaged racjax map (grid, coordinates or tiles disagree)")


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def iter_blocks(ds: h5py.Dataset, max_elements: int = 2**22) -> Iterator[np.ndarray]:
    """Blocks of whole x planes of an (x, y, z, ...) dataset, each <= ``max_elements``."""
    per_plane = max(1, int(np.prod(ds.shape[1:])))
    step = max(1, max_elements // per_plane)
    for i in range(0, ds.shape[0], step):
        yield ds[i : i + step]


def map_summary(path: str | os.PathLike) -> dict:
    """Summary of a map file (streamed, bounded memory): metadata, progress, value ranges.

    Every value is read, so a damaged dataset is found here: MapFileError (one line) then.
    """
    with open_map(path) as f:
        name = os.fspath(resolve_map_path(path))
        try:
            return _summary(f, name)
        except _READ_ERRORS as exc:
            raise MapFileError(
                f"{name} is a damaged racjax map ({exc.__class__.__name__}: {exc})"
            ) from None


def _summary(f: h5py.File, path: str) -> dict:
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
        stats[name] = (float(lo), float(hi), _text(f[name].attrs["units"])) if hi >= lo else None
    if "measure" in f:  # read (and so check) the full measure too
        for _ in iter_blocks(f["measure"]):
            pass
    return {
        "path": path,
        "attrs": attrs,
        "complete": bool(attrs.get("complete", 0)),
        "grid": json.loads(attrs["grid"]),
        "job": json.loads(attrs["job"]),
        "passive": json.loads(attrs["passive_joints"]),
        "joints": [_text(j) for j in f["joint"][...]],
        "chunks_done": int(done.sum()),
        "chunks_total": int(done.size),
        "tips_computed": n_seen,
        "tips_reachable": n_reach,
        "variables": sorted(k for k in f if isinstance(f[k], h5py.Dataset)),
        "stats": stats,
        "size_bytes": _disk_size(path),
    }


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
            return _slice(f, axis, value, names)
        except _READ_ERRORS as exc:
            raise MapFileError(
                f"{resolve_map_path(path)} is a damaged racjax map "
                f"({exc.__class__.__name__}: {exc})"
            ) from None


def _slice(f: h5py.File, axis: str, value: float | None, names: tuple[str, ...]) -> MapSlice:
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
        {n: _text(f[n].attrs["units"]) for n in names},
        attrs,
    )
