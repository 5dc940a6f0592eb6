"""The HDF5 layout of a racjax workspace map: building the file, checking what is read.

:mod:`racjax.maps.store` runs the crash-consistent journal and assembles the final file with
:func:`write_layout`; :mod:`racjax.maps.readers` opens maps and unfinished jobs for reading;
this module owns what a map file holds (docs/maps.md):

* coordinates ``x``, ``y``, ``z`` (m), ``arm_angle`` (rad), ``mode``, ``joint`` as netCDF-4
  dimension scales, so the file opens with xarray (engine h5netcdf) as a labelled dataset;
* the (x, y, z[, joint | mode]) variables of :data:`XYZ_VARIABLES` and, with ``store_all``,
  ``measure`` (x, y, z, arm_angle, mode); every variable carries ``units`` and ``long_name``;
  HDF5 chunks are the job's tiles (:func:`racjax.maps.spec.tile_shape`,
  :func:`racjax.maps.spec.tiles`), gzip + shuffle;
* ``progress/done`` (one flag per tile) and the root attributes (racjax version, command line,
  robot URDF and passive parameters, precision, grid, job fingerprint, ``complete``);
* the checks every reader makes (docs/troubleshooting.md): :func:`check_structure` (attributes,
  fingerprint, robot, coordinates, variables' dtypes, shapes and chunks, the
  :data:`LAYOUT_SHA256` digest that :func:`write_layout` stores) when a map is opened, and
  :func:`read_checked` on every chunk read (present, all filters, decodes, values as the
  layout allows); :func:`racjax.maps.readers.verify_map` reads a whole map that way;
* :func:`read_fingerprint`: a map file's job identity, for the runner.

Maps of ``--resolver projected-gradient`` have no ``arm_angle`` coordinate and the variables
of :data:`PROJECTED_VARIABLES` instead (root attributes ``resolver``, ``starts``).
"""

from __future__ import annotations

import datetime
import hashlib
import itertools
import json
from dataclasses import dataclass
from typing import Annotated, Any, NamedTuple, get_type_hints

import h5py
import jax
import numpy as np

from ..ik.arm_angle import ARM_ANGLE_CONVENTION
from ..model.robot import Robot
from ..util.files import require_regular_file
from .spec import GridSpec, num_tiles

#: gzip level of the map's datasets (with shuffle). Measured (scripts/map_benchmark.py, 40^3 tips
#: x 100 angles, --store-all, 51 MB of float64 measure): level 1 -> 19.3 MB, 0.74 s CPU; level 4
#: (h5py's default) -> 18.9 MB, 0.84 s; level 6 -> 18.8 MB, 0.93 s. float64 mantissas hardly
#: compress, so the cheapest level costs 2 % in size; summary-only maps are ~1 MB either way.
GZIP_LEVEL = 1

LAYOUT_VERSION = 1
#: layout versions this racjax reads
KNOWN_LAYOUT_VERSIONS = (1,)
PARTIAL_SUFFIX = ".partial"
#: root attribute: SHA-256 of the file's layout as written (:func:`layout_digest`), so that a
#: reader detects a changed attribute or coordinate; maps written before it was added lack it
LAYOUT_SHA256 = "layout_sha256"

OBJECTIVE = "best/worst: highest/lowest RAC measure of mode 0 over the K arm angles"


#: what h5py and json raise on damaged, truncated or foreign files, caught by every reader
#: (json.JSONDecodeError and UnicodeError are ValueErrors; AttributeError: an attribute of an
#: unexpected type; RecursionError, from deeply nested JSON, is a RuntimeError; OverflowError:
#: int(inf))
READ_ERRORS = (
    OSError,
    KeyError,
    ValueError,
    TypeError,
    RuntimeError,
    IndexError,
    AttributeError,
    ArithmeticError,
)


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
COORDINATES = {
    "x": ("m", "tip position x (world frame, lateral)"),
    "y": ("m", "tip position y (world frame, forward)"),
    "z": ("m", "tip position z (world frame, up)"),
    "arm_angle": ("rad", "arm angle psi (0: elbow lowest, right-handed about shoulder->tip)"),
    "mode": ("1", "vibration mode index (0: lowest natural frequency)"),
    "joint": ("1", "joint name, chain order"),
}
#: numpy arrays on the host, jax arrays inside a fused program
Arrays = np.ndarray | jax.Array
#: the grid dimensions every per-tip variable starts with
XYZ = ("x", "y", "z")


class Variable(NamedTuple):
    """How one variable is stored in a map file: ``dims`` (x, y, z, then ``joint``, ``mode`` or
    ``arm_angle`` and ``mode``), ``units``, ``long_name`` (the HDF5 attributes), ``flag``
    (uint8 0/1, 255 where not computed; otherwise the robot's float dtype, NaN where not
    computed) and ``job``: the option that adds it ("" always, "refine", "limits" with
    --refine and joint limits, "general" on general four-joint arms)."""

    dims: tuple[str, ...]
    units: str
    long_name: str
    flag: bool = False
    job: str = ""


class ChunkSummary(NamedTuple):
    """Per-tip fields of an arm-angle map for a chunk of T tips: the file's (x, y, z)
    variables, flattened (T, ...). This class is their one declaration: each field's
    annotation holds its :class:`Variable` (the file layout, :func:`build_layout`, is read from
    it); the fields of another ``job`` than "" are None where the job does not make them.

    best_arm_angle, worst_arm_angle: (T,) rad; best_measure, worst_measure: (T,) m/N (mode 0;
    with --refine the job's objective); best_joint_angles: (T, N) rad; best_natural_frequency:
    (T, m) rad/s; reachable: (T,) uint8. The rest (T,): see their long names. All NaN where
    ``reachable`` is 0.
    """

    best_arm_angle: Annotated[
        Arrays, Variable(XYZ, "rad", "arm angle of the highest mode-0 RAC measure")
    ]
    best_measure: Annotated[
        Arrays, Variable(XYZ, "m/N", "highest mode-0 RAC measure over the arm angles")
    ]
    worst_arm_angle: Annotated[
        Arrays, Variable(XYZ, "rad", "arm angle of the lowest mode-0 RAC measure")
    ]
    worst_measure: Annotated[
        Arrays, Variable(XYZ, "m/N", "lowest mode-0 RAC measure over the arm angles")
    ]
    best_joint_angles: Annotated[
        Arrays,
        Variable(
            (*XYZ, "joint"),
            "rad",
            "joint angles at the best arm angle (canonical branch, passive joints at equilibrium)",
        ),
    ]
    best_natural_frequency: Annotated[
        Arrays, Variable((*XYZ, "mode"), "rad/s", "natural frequencies at the best arm angle")
    ]
    reachable: Annotated[
        Arrays,
        Variable(XYZ, "1", "1 where some arm angle is reachable and non-singular, else 0", True),
    ]
    second_arm_angle: Annotated[
        Arrays | None,
        Variable(
            XYZ,
            "rad",
            "arm angle of the second robustness peak (refined), in [0, 2 pi); NaN: no second peak",
            job="refine",
        ),
    ] = None
    second_measure: Annotated[
        Arrays | None,
        Variable(
            XYZ,
            "m/N",
            "objective at the second robustness peak (refined); NaN: no second peak",
            job="refine",
        ),
    ] = None
    ambiguous: Annotated[
        Arrays | None,
        Variable(
            XYZ,
            "1",
            "1 where best and second peak are equal within the tie tolerance",
            job="refine",
        ),
    ] = None
    best_within_limits: Annotated[
        Arrays | None,
        Variable(
            XYZ, "1", "1 where the best configuration is inside the joint limits", job="limits"
        ),
    ] = None
    best_feasible_arm_angle: Annotated[
        Arrays | None,
        Variable(
            XYZ,
            "rad",
            "arm angle of the best configuration inside the limits, in [0, 2 pi); NaN: none found",
            job="limits",
        ),
    ] = None
    best_feasible_measure: Annotated[
        Arrays | None,
        Variable(
            XYZ,
            "m/N",
            "objective of the best configuration inside the limits; NaN: none found",
            job="limits",
        ),
    ] = None
    best_branch: Annotated[
        Arrays | None,
        Variable(
            XYZ,
            "1",
            "IK branch index of best_joint_angles (general route: the slot of the tip's branch "
            "table, racjax.batch.general); NaN where not reachable",
            job="general",
        ),
    ] = None


class ProjectedSummary(NamedTuple):
    """Per-tip fields of a ``--resolver projected-gradient`` map (no arm_angle coordinate) for a
    chunk of T tips, the best of S starts of :func:`racjax.resolve_redundancy`; their one
    declaration, as :class:`ChunkSummary`'s.

    best_measure: (T,) objective, m/N; best_joint_angles: (T, N) rad;
    best_natural_frequency: (T, m) rad/s (the three NaN where ``reachable`` is 0);
    reachable, converged: (T,) uint8; tip_residual: (T,) m; projected_gradient_norm: (T,)
    m/N/rad (the last three kept for every tip, as diagnostics).
    """

    best_measure: Annotated[
        Arrays,
        Variable(
            XYZ,
            "m/N",
            "objective (lowest-frequency-first: mode-0 RAC measure) of the best "
            "configuration found by projected gradient ascent",
        ),
    ]
    best_joint_angles: Annotated[
        Arrays,
        Variable(
            (*XYZ, "joint"),
            "rad",
            "joint angles of the best configuration (passive joints at equilibrium)",
        ),
    ]
    best_natural_frequency: Annotated[
        Arrays,
        Variable((*XYZ, "mode"), "rad/s", "natural frequencies at the best configuration"),
    ]
    reachable: Annotated[
        Arrays,
        Variable(
            XYZ, "1", "1 where the resolver converged with tip residual <= 1e-8 m, else 0", True
        ),
    ]
    converged: Annotated[
        Arrays,
        Variable(
            XYZ,
            "1",
            "1 where the chosen start converged, as racjax.resolve_redundancy means it: "
            "projected gradient norm <= gtol or the objective at its global maximum 0 (a RAC), "
            "with the tip residual <= residual_tol and the joints within their limits; else 0",
            True,
        ),
    ]
    tip_residual: Annotated[Arrays, Variable(XYZ, "m", "|r(q) - r_d| of the chosen start")]
    projected_gradient_norm: Annotated[
        Arrays, Variable(XYZ, "m/N/rad", "norm of the projected gradient at the chosen start")
    ]


def variables_of(summary: type[ChunkSummary] | type[ProjectedSummary]) -> dict[str, Variable]:
    """{field: :class:`Variable`} of a summary NamedTuple (:class:`ChunkSummary`,
    :class:`ProjectedSummary`), in field order: the metadata of the fields' annotations."""
    hints = get_type_hints(summary, include_extras=True)
    return {name: hints[name].__metadata__[0] for name in summary._fields}


#: the full measure of a ``store_all`` arm-angle map
MEASURE = Variable(
    (*XYZ, "arm_angle", "mode"),
    "m/N",
    "RAC measure w_i (eq. 22); NaN where unreachable or singular",
)
#: every variable an arm-angle map may hold (name: Variable), in file order
ARM_ANGLE_VARIABLES = {"measure": MEASURE, **variables_of(ChunkSummary)}
#: the (x, y, z) variables every arm-angle map holds
XYZ_VARIABLES = tuple(n for n, v in variables_of(ChunkSummary).items() if not v.job)
#: further (x, y, z) variables of an arm-angle map: --refine (second peak, ambiguous), --limits
#: (best_within_limits, best_feasible_*), general four-joint arms (best_branch)
EXTRA_VARIABLES = tuple(n for n, v in variables_of(ChunkSummary).items() if v.job)
#: the variables of a ``--resolver projected-gradient`` map (name: Variable)
PROJECTED_VARIABLES = variables_of(ProjectedSummary)
#: the uint8 flags
_FLAGS = frozenset(n for n, v in {**ARM_ANGLE_VARIABLES, **PROJECTED_VARIABLES}.items() if v.flag)


def job_variables(description: dict, store_all: bool) -> dict[str, Variable]:
    """The variables (name: :class:`Variable`, file order) of a map of the job
    ``description`` (:func:`racjax.maps.job.job_description`): the projected-gradient ones, or
    the arm-angle ones of the jobs it is (``measure`` with ``store_all``; --refine's, with
    limits theirs too, a general arm's)."""
    if job_resolver(description) == "projected-gradient":
        return dict(PROJECTED_VARIABLES)
    refine = description.get("refine")
    jobs = {""}
    if refine is not None:
        jobs.add("refine")
        if refine.get("limits") is not None:
            jobs.add("limits")
    if "general_arm" in description:
        jobs.add("general")
    return {
        name: v
        for name, v in ARM_ANGLE_VARIABLES.items()
        if v.job in jobs and (name != "measure" or store_all)
    }


PROJECTED_OBJECTIVE = (
    "best: highest objective (lowest-frequency-first) over S seeded random "
    "starts of projected gradient ascent on the self-motion set"
)


def job_resolver(description: dict) -> str:
    """ "arm-angle" or "projected-gradient" (the ``resolver`` entry of a job description)."""
    return description.get("resolver", {}).get("name", "arm-angle")


def job_objective(description: dict) -> str:
    """The mode-priority objective (racjax.rac.objectives) of a refined or projected-gradient job
    description; "lexicographic" for the plain sweep and for jobs that predate the option."""
    job = description.get("refine") or description.get("resolver") or {}
    return job.get("objective", "lexicographic")


@dataclass(frozen=True)
class Layout:
    """The layout of a map file (:func:`build_layout`): ``coords`` {name: [values]},
    ``variables`` {name: {"dims", "dtype", "units", "long_name"}} (file order), ``attrs``
    {name: value} (the root attributes). JSON-able (:meth:`as_dict`; a journal's job.json
    holds it, :meth:`from_dict` reads it back), so a map file, or an in-memory view of an
    unfinished job, is built from it without the robot."""

    coords: dict[str, list]
    variables: dict[str, dict[str, Any]]
    attrs: dict[str, Any]

    def as_dict(self) -> dict:
        """{"coords": ..., "variables": ..., "attrs": ...}."""
        return {"coords": self.coords, "variables": self.variables, "attrs": self.attrs}

    @classmethod
    def from_dict(cls, d: dict) -> Layout:
        """The layout of :meth:`as_dict` (KeyError or TypeError if ``d`` is not one)."""
        return cls(dict(d["coords"]), dict(d["variables"]), dict(d["attrs"]))

    def shape(self, name: str) -> tuple[int, ...]:
        """Shape of the variable ``name``."""
        return tuple(len(self.coords[d]) for d in self.variables[name]["dims"])


def build_layout(
    robot: Robot,
    grid: GridSpec,
    store_all: bool,
    description: dict,
    command: str,
) -> Layout:
    """The :class:`Layout` of a map: coordinates, variables (:func:`job_variables` of the job
    ``description``) and root attributes."""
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
    variables = {
        name: {
            "dims": list(v.dims),
            "dtype": "uint8" if v.flag else dtype,
            "units": v.units,
            "long_name": v.long_name,
        }
        for name, v in job_variables(description, store_all).items()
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
    return Layout(coords, variables, attrs)


#: root attributes stored with a fixed integer type (the rest: str or int64)
_INT_ATTRS = {"complete": np.int8, "starts": np.int64}


def write_layout(
    f: h5py.File, layout: Layout, tile: tuple[int, int, int], done: np.ndarray, complete: bool
) -> None:
    """Create the coordinates, the (empty, fill-valued) variables, ``progress/done`` (= ``done``)
    and the root attributes of ``layout`` in the empty file ``f``."""
    for dimid, (name, values) in enumerate(layout.coords.items()):
        if name == "joint":
            ds = f.create_dataset(name, data=np.array(values, object), dtype=h5py.string_dtype())
        else:
            ds = f.create_dataset(
                name, data=np.asarray(values, np.int64 if name == "mode" else float)
            )
        ds.make_scale(name)
        ds.attrs["units"], ds.attrs["long_name"] = COORDINATES[name]
        ds.attrs["_Netcdf4Dimid"] = np.int32(dimid)
    for name, v in layout.variables.items():
        shape = layout.shape(name)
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
    attrs = dict(layout.attrs, complete=int(complete))
    f.attrs.update({k: _INT_ATTRS[k](v) if k in _INT_ATTRS else v for k, v in attrs.items()})
    progress = f.create_group("progress")
    ds = progress.create_dataset("done", data=np.asarray(done, np.uint8))
    ds.attrs["tile_shape"] = np.array(tile, np.int64)
    ds.attrs["long_name"] = "1 where the chunk (tile of the x, y, z grid) is written"
    ds.attrs["units"] = "1"
    f.attrs[LAYOUT_SHA256] = layout_digest(f)


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def open_h5(path: str, mode: str) -> h5py.File:
    """h5py.File, with HDF5's lock conflict (another process writing it) as a MapFileError;
    anything but a regular file (a FIFO would block, /dev/zero never ends) is refused."""
    try:
        require_regular_file(path)
    except OSError as exc:
        raise MapFileError(f"{path}: {exc.strerror}") from None
    except ValueError as exc:  # a FIFO, a device, a folder
        raise MapFileError(f"{exc} (not a regular file, so not a racjax map)") from None
    try:
        return h5py.File(path, mode)
    except BlockingIOError:
        raise MapInUseError(
            f"{path} is open for writing in another process (a racjax map of "
            "it still running?); wait for it or stop it"
        ) from None


def read_fingerprint(path: str) -> tuple[str, dict, bool]:
    """(fingerprint, job description, complete) of a map file; MapFileError if unreadable
    (a fingerprint that is not its job's SHA-256 is returned as stored: as another job's, it
    is never taken for the caller's; :func:`racjax.maps.readers.verify_complete_map` reads a
    map in full)."""
    try:
        with open_h5(path, "r") as f:
            return (
                str(f.attrs["job_fingerprint"]),
                json.loads(f.attrs["job"]),
                bool(f.attrs.get("complete", 0)),
            )
    except MapFileError:  # in use, missing, or not a regular file
        raise
    except READ_ERRORS as exc:  # not HDF5, truncated, or not a racjax map
        raise MapFileError(
            f"{path} is not a readable racjax map ({exc.__class__.__name__}: {exc})".splitlines()[0]
        ) from None


def check_structure(f: h5py.File, path: str) -> None:
    """MapFileError (one line naming ``path`` and what is wrong) unless ``f`` holds a racjax map
    as the layout says; reads the attributes, coordinates, ``progress/done`` and the chunk
    index, not the variables' data (:func:`check_data` checks what a reader reads).

    Checked: the root attributes (names known, types, ``layout_version`` known, ``complete``
    in {0, 1} and 1 only with every tile done), ``job_fingerprint`` recomputed from ``job``
    and every attribute that ``job`` also records equal to it (URDF SHA-256, tip frame,
    gravity finite, passive joints, grid, precision), the robot rebuilt from ``robot_urdf``
    (its tip frame a link of it, its joints and modes the coordinates ``joint`` and
    ``mode``), the coordinates finite, strictly ascending and equal to the grid's, every
    variable of the layout present with its dtype, shape and chunks (tiles) and nothing else,
    and :data:`LAYOUT_SHA256` (where the file has it: maps written since it was added)
    recomputed and compared, which covers every stored coordinate value and attribute.
    """
    try:
        foreign = "job_fingerprint" not in f.attrs or "best_measure" not in f
    except READ_ERRORS as exc:  # an object header that does not decode
        raise MapFileError(
            f"{path} is a damaged HDF5 file ({exc.__class__.__name__}: {exc})".splitlines()[0]
        ) from None
    if foreign:
        raise MapFileError(f"{path} is not a racjax map (no job_fingerprint / best_measure)")
    version = f.attrs.get("layout_version")
    if _is_int(version) and int(version) not in KNOWN_LAYOUT_VERSIONS:
        raise MapFileError(
            f"{path} is a map made by another version of racjax (layout version "
            f"{int(version)}; this version reads {', '.join(map(str, KNOWN_LAYOUT_VERSIONS))})"
        )
    try:
        problem = _structure_problem(f)
    except RecursionError:
        problem = "a JSON attribute is nested too deeply"
    except READ_ERRORS as exc:
        problem = f"{exc.__class__.__name__}: {exc}"
    if problem:
        raise MapFileError(f"{path} is a damaged racjax map ({problem})".splitlines()[0])


#: root attributes of a map (build_layout, write_layout) that must be present, as text
_REQUIRED_TEXT = (
    "robot_urdf",
    "tip_frame",
    "passive_joints",
    "gravity",
    "precision",
    "grid",
    "job",
    "job_fingerprint",
)
_OPTIONAL_TEXT = (
    "title",
    "racjax_version",
    "command",
    "created",
    "completed",
    "robot_name",
    "arm_angle_convention",
    "objective",
    "resolver",
)
_KNOWN_ATTRS = set(_REQUIRED_TEXT + _OPTIONAL_TEXT) | {
    "layout_version",
    "complete",
    "starts",
    LAYOUT_SHA256,
}


def _structure_problem(f: h5py.File) -> str | None:
    """What is wrong with the structure of ``f`` (:func:`check_structure`), or None."""
    attrs = f.attrs
    unknown = sorted(set(attrs) - _KNOWN_ATTRS)
    if unknown:
        return f"unknown root attribute {unknown[0]!r}"
    text = {}
    for name in _REQUIRED_TEXT + _OPTIONAL_TEXT:
        if name not in attrs:
            if name in _REQUIRED_TEXT:
                return f"no {name!r} attribute"
            continue
        value = attrs[name]
        if isinstance(value, bytes):
            value = value.decode()
        if not isinstance(value, str):
            return f"attribute {name!r} is {type(value).__name__}, not text"
        text[name] = value
    version = attrs.get("layout_version")
    if not _is_int(version) or int(version) not in KNOWN_LAYOUT_VERSIONS:
        return f"layout_version {version!r}, this racjax reads {list(KNOWN_LAYOUT_VERSIONS)}"
    if "complete" not in attrs:
        return "no 'complete' attribute"
    complete = attrs["complete"]
    if not _is_int(complete) or int(complete) not in (0, 1):
        return f"attribute 'complete' is {complete!r}, not 0 or 1"
    job = json.loads(text["job"])
    if not isinstance(job, dict):
        return "attribute 'job' is not a JSON object"
    if job_fingerprint(job) != text["job_fingerprint"]:
        return "job_fingerprint differs from the SHA-256 of the stored job description"
    gravity = json.loads(text["gravity"])
    if not (
        isinstance(gravity, list)
        and len(gravity) == 3
        and all(isinstance(g, (int, float)) and np.isfinite(g) for g in gravity)
    ):
        return f"gravity {text['gravity'][:40]!r} is not three finite numbers (m/s^2)"
    recorded = {  # attribute: (its value, the job's record of it)
        "robot_urdf": (
            hashlib.sha256(text["robot_urdf"].encode()).hexdigest(),
            "robot_urdf_sha256",
        ),
        "tip_frame": (text["tip_frame"], "tip_frame"),
        "gravity": (gravity, "gravity"),
        "passive_joints": (json.loads(text["passive_joints"]), "passive_joints"),
        "grid": (json.loads(text["grid"]), "grid"),
        "precision": (text["precision"], "precision"),
        "layout_version": (int(version), "layout_version"),
    }
    for name, (value, key) in recorded.items():
        if key in job and job[key] != value:
            return f"attribute {name!r} differs from the job description's"
    if "resolver" in text and text["resolver"] != job_resolver(job):
        return "attribute 'resolver' differs from the job description's"
    projected = job_resolver(job) == "projected-gradient"
    if projected and not (_is_int(attrs.get("starts")) and int(attrs["starts"]) >= 1):
        return "attribute 'starts' is not a positive integer"
    if text["precision"] not in ("float64", "float32"):
        return f"precision {text['precision']!r} is not float64 or float32"
    robot = robot_of(text, job)
    if isinstance(robot, str):
        return robot
    grid = _grid_of(recorded["grid"][0])
    coords = {a: getattr(grid, a).values() for a in "xyz"}
    if not projected:
        coords["arm_angle"] = grid.arm_angles()
    for name, want in coords.items():
        if name not in f or not isinstance(f[name], h5py.Dataset):
            return f"no coordinate {name!r}"
        ds = f[name]
        if ds.dtype != np.float64 or ds.shape != want.shape:
            return f"coordinate {name!r} has dtype {ds.dtype}, shape {ds.shape}"
        got = ds[...]
        if not np.all(np.isfinite(got)) or np.any(np.diff(got) <= 0):
            return f"coordinate {name!r} is not finite and strictly ascending"
        if not np.allclose(got, want, rtol=0.0, atol=1e-9):
            return f"coordinate {name!r} differs from the grid attribute"
    if f["mode"].dtype != np.int64 or not np.array_equal(
        f["mode"][...], np.arange(robot.num_passive)
    ):
        return "coordinate 'mode' is not 0 .. m-1 of the robot's passive joints"
    joints = f["joint"]
    if joints.dtype.kind != "O" or [attr_text(j) for j in joints[...]] != list(robot.joint_names):
        return "coordinate 'joint' differs from the robot's joints"
    done = f["progress/done"]
    tile = tuple(int(c) for c in done.attrs["tile_shape"])
    shape = grid.shape
    if len(tile) != 3 or min(tile) < 1:
        return f"progress/done tile_shape {tile} is not three positive sizes"
    if done.dtype != np.uint8 or done.shape != (num_tiles(shape, (tile[0], tile[1], tile[2])),):
        return "progress/done does not have one uint8 flag per tile"
    flags = done[...]
    if not np.all((flags == 0) | (flags == 1)):
        return "progress/done holds values other than 0 and 1"
    if int(complete) == 1 and not np.all(flags == 1):
        return "complete = 1 but progress/done says tiles are missing"
    problem = _variables_problem(f, job, shape, tile, text["precision"], robot, grid)
    if problem:
        return problem
    if LAYOUT_SHA256 in attrs and attr_text(attrs[LAYOUT_SHA256]) != layout_digest(f):
        return f"{LAYOUT_SHA256} differs from the layout as stored (an attribute or coordinate)"
    return None


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def robot_of(text: dict, job: dict) -> Robot | str:
    """The robot rebuilt from the attributes, or what is wrong with them."""
    import warnings

    from ..model.urdf import parse_urdf

    reduction = job.get("robot_reduction") or {}
    elbow = (job.get("general_arm") or {}).get("elbow_joint")
    try:
        with warnings.catch_warnings():  # the map was checked when it was written
            warnings.simplefilter("ignore")
            return parse_urdf(
                text["robot_urdf"],
                passive=json.loads(text["passive_joints"]),
                tip=text["tip_frame"],
                gravity=json.loads(text["gravity"]),
                source="robot_urdf",
                locked=reduction.get("locked"),
                base=reduction.get("base") or None,
                elbow=elbow or None,
            )
    except (ValueError, KeyError, TypeError, AttributeError, UnicodeError) as exc:
        return f"robot_urdf / tip_frame / passive_joints do not build a robot: {exc}"


def _grid_of(d: dict) -> GridSpec:
    from .spec import Axis

    axes = []
    for a in "xyz":
        ax = d[a]
        if not (
            _is_int(ax["num"]) and all(isinstance(ax[k], (int, float)) for k in ("start", "stop"))
        ):
            raise ValueError(f"grid axis {a} is malformed")
        axes.append(Axis(float(ax["start"]), float(ax["stop"]), int(ax["num"])))
    if not _is_int(d["num_angles"]):
        raise ValueError("grid num_angles is not an integer")
    return GridSpec(axes[0], axes[1], axes[2], int(d["num_angles"]))


def expected_variables(job: dict, num_joints: int, num_modes: int, num_angles: int) -> dict:
    """{name: trailing shape after (x, y, z)} of the variables a map of ``job`` must hold."""
    if job_resolver(job) == "projected-gradient":
        names = list(PROJECTED_VARIABLES)
    else:
        names = [n for n in ARM_ANGLE_VARIABLES if n not in EXTRA_VARIABLES]
        names = [n for n in names if n != "measure" or job.get("store_all")]
    trailing = {"joint": (num_joints,), "mode": (num_modes,)}
    out = {}
    for n in names:
        dims = (PROJECTED_VARIABLES.get(n) or ARM_ANGLE_VARIABLES[n]).dims[3:]
        out[n] = sum((trailing.get(d, (num_angles,)) for d in dims), ())
    return out


def _variables_problem(
    f: h5py.File,
    job: dict,
    shape: tuple[int, int, int],
    tile: tuple[int, ...],
    precision: str,
    robot: Robot,
    grid: GridSpec,
) -> str | None:
    want = expected_variables(job, robot.num_joints, robot.num_passive, grid.num_angles)
    for name in f:
        if name in COORDINATES or name == "progress" or name in want:
            continue
        if name not in EXTRA_VARIABLES:
            return f"unexpected member {name!r}"
        want[name] = ()
    if set(f["progress"]) != {"done"}:
        return "unexpected members in progress/"
    for name, trailing in want.items():
        if name not in f or not isinstance(f[name], h5py.Dataset):
            return f"no variable {name!r}"
        ds = f[name]
        dtype = np.dtype(np.uint8 if name in _FLAGS else precision)
        if ds.dtype != dtype:
            return f"variable {name!r} has dtype {ds.dtype}, the layout says {dtype}"
        if ds.shape != shape + trailing or ds.chunks != tuple(tile) + trailing:
            return f"variable {name!r} has shape {ds.shape}, chunks {ds.chunks}"
    return None


def layout_digest(f: h5py.File) -> str:
    """SHA-256 of the layout of a map file as stored (:data:`LAYOUT_SHA256`): the canonical JSON
    of every root attribute but the digest itself, every coordinate's values, every variable's
    dtype, shape, chunks, filters and attributes (not their data, not ``progress/done``'s
    flags, which a job updates; DIMENSION_LIST references left out)."""
    doc: dict = {
        "attrs": {k: _plain(v) for k, v in f.attrs.items() if k != LAYOUT_SHA256},
        "members": sorted(f),
    }
    for name in sorted(f):
        obj = f[name]
        if not isinstance(obj, h5py.Dataset):
            continue
        entry = {
            "dtype": str(obj.dtype),
            "shape": list(obj.shape),
            "chunks": list(obj.chunks or ()),
            "filters": [obj.compression, _plain(obj.compression_opts), obj.shuffle, obj.fletcher32],
            "attrs": {k: _plain(v) for k, v in obj.attrs.items() if k not in _REFERENCE_ATTRS},
        }
        if name in COORDINATES:
            entry["values"] = _plain(obj[...])
        doc[name] = entry
    if "progress/done" in f:
        done = f["progress/done"]
        doc["progress"] = {
            "members": sorted(f["progress"]),
            "dtype": str(done.dtype),
            "shape": list(done.shape),
            "attrs": {k: _plain(v) for k, v in done.attrs.items()},
        }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


#: attributes of HDF5 dimension scales that hold object references (not JSON-able)
_REFERENCE_ATTRS = ("DIMENSION_LIST", "REFERENCE_LIST")


def _plain(value):
    """JSON-able form of an attribute or a small dataset's values."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value.tolist()] if value.dtype.kind == "O" else value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def attr_text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


#: variables holding RAC measures (m/N) or objectives of them, and arm angles (rad)
_MEASURES = ("measure", "best_measure", "worst_measure", "second_measure", "best_feasible_measure")
_ARM_ANGLES = ("best_arm_angle", "worst_arm_angle", "second_arm_angle", "best_feasible_arm_angle")


def measure_max(dtype) -> float:
    """Largest RAC measure a reader accepts (m/N): w = lambda_min(R + R^T) <= 0
    (racjax.rac.measure) up to rounding, allowed as sqrt(eps) of ``dtype`` (1.5e-8 for
    float64, 3.5e-4 for float32, far above any rounding of the generic eigenvalue route)."""
    return float(np.sqrt(np.finfo(dtype).eps))


def read_checked(
    f: h5py.File,
    path: str,
    names: list[str] | tuple[str, ...],
    region: tuple[slice, slice, slice] = (slice(None),) * 3,
) -> dict[str, np.ndarray]:
    """{name: values in ``region`` (x, y, z slices)} of variables of a map opened by
    :func:`racjax.maps.readers.open_map`, checked: each chunk read is in the file where its tile
    is done and stored with every filter of its dataset (HDF5's deflate verifies each chunk's
    zlib Adler-32 as it decodes: a failure is damage), and the values are what the layout
    allows (flags 0 or 1, 255 only in tiles not done; no infinite measure or angle; RAC
    measures <= 0; arm angles in [0, 2 pi]; in arm-angle maps best_measure finite exactly where
    reachable is 1).
    MapFileError naming the file, the variable and what is wrong otherwise."""
    shape = f["best_measure"].shape[:3]
    bounds = tuple(slice(*s.indices(n)) for s, n in zip(region, shape))
    done_mask = _done_mask(f, shape, bounds)
    objective = job_objective(json.loads(attr_text(f.attrs["job"])))
    out = {}
    for name in names:
        if name not in f:  # e.g. best_arm_angle of a projected-gradient map
            raise MapFileError(
                f"{path} has no variable {name} (a "
                f"{attr_text(f.attrs.get('resolver', 'arm-angle'))} map)"
            )
        ds = f[name]
        problem = _chunk_problem(f, ds, shape, bounds)
        if problem is None:
            try:
                values = ds[bounds]
            except READ_ERRORS as exc:
                problem = f"does not decode ({exc.__class__.__name__}: {exc})"
            else:
                problem = values_problem(name, values, done_mask, objective)
        if problem:
            raise MapFileError(f"{path} is a damaged racjax map (variable {name}: {problem})")
        out[name] = values
    if "reachable" in out and "best_measure" in out and "arm_angle" in f:
        reach, best = out["reachable"], out["best_measure"]
        if np.any(np.isfinite(best) != (reach == 1)):
            raise MapFileError(
                f"{path} is a damaged racjax map (best_measure is not finite exactly where "
                "reachable is 1)"
            )
    return out


def _tile_ranges(shape, tile, region) -> list[range]:
    return [
        range(s.start // t, (s.stop - 1) // t + 1) if s.stop > s.start else range(0)
        for s, t in zip(region, tile)
    ]


def _done_mask(f: h5py.File, shape, region) -> np.ndarray:
    """(x, y, z) bool array of ``region``: True where the tile is done."""
    done = f["progress/done"][...]
    tile = tuple(int(c) for c in f["progress/done"].attrs["tile_shape"])
    counts = [-(-n // t) for n, t in zip(shape, tile)]
    mask = np.zeros(tuple(s.stop - s.start for s in region), bool)
    for ix, iy, iz in itertools.product(*_tile_ranges(shape, tile, region)):
        if done[(ix * counts[1] + iy) * counts[2] + iz]:
            mask[
                tuple(
                    slice(max(i * t, s.start) - s.start, min((i + 1) * t, s.stop) - s.start)
                    for i, t, s in zip((ix, iy, iz), tile, region)
                )
            ] = True
    return mask


def _chunk_problem(f: h5py.File, ds: h5py.Dataset, shape, region) -> str | None:
    """What is wrong with the chunk index of ``ds`` over ``region``, or None."""
    done = f["progress/done"][...]
    tile = tuple(int(c) for c in f["progress/done"].attrs["tile_shape"])
    counts = [-(-n // t) for n, t in zip(shape, tile)]
    for ix, iy, iz in itertools.product(*_tile_ranges(shape, tile, region)):
        k = (ix * counts[1] + iy) * counts[2] + iz
        offset = (ix * tile[0], iy * tile[1], iz * tile[2]) + (0,) * (ds.ndim - 3)
        try:  # found as the read finds it (get_chunk_info may find a chunk a read does not)
            mask, _ = ds.id.read_direct_chunk(offset)
        except RuntimeError:  # HDF5: "chunk storage is not allocated"
            if done[k]:
                return f"tile {k} is done but the file has no chunk for it"
            continue
        if mask != 0:
            return f"the chunk of tile {k} is stored with filters skipped"
    whole = all(s.stop - s.start == n for s, n in zip(region, shape))
    complete = int(f.attrs["complete"]) == 1  # a partial may hold a chunk not yet flagged done
    stored, flagged = ds.id.get_num_chunks(), int(np.count_nonzero(done))
    if whole and (stored != flagged if complete else stored < flagged):
        return "the file has another number of chunks than of tiles done"
    return None


def values_problem(name: str, values: np.ndarray, done: np.ndarray, objective: str) -> str | None:
    """What about ``values`` (of variable ``name``; ``done``: (x, y, z) mask of tiles done)
    the layout does not allow, or None."""
    mask = done.reshape(done.shape + (1,) * (values.ndim - 3))
    if values.dtype == np.uint8:
        ok = np.where(mask, (values == 0) | (values == 1), values == 255)
        return None if np.all(ok) else "flags other than 0 and 1 (255 where not computed)"
    if np.any(np.isinf(values)):
        return "infinite values"
    finite = values[np.isfinite(values)]
    signed = name in _MEASURES and objective in ("lexicographic", "min")
    if signed and np.any(finite > measure_max(values.dtype)):
        return "positive RAC measures (w <= 0)"
    if name in _ARM_ANGLES and np.any((finite < -1e-9) | (finite > 2 * np.pi + 1e-9)):
        return "arm angles outside [0, 2 pi]"
    return None
