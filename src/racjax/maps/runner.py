"""Workspace maps: an (x, y, z) grid of tips times K arm angles, evaluated in chunks into HDF5.

The job
-------
:class:`GridSpec` is the grid: inclusive linspaces of tip positions (m, world frame) and K
arm angles ``psi_k = 2 pi k / K`` (rad, ``[0, 2 pi)``; psi = 0 puts the elbow lowest, see
``../shared/reference-model.md``). :func:`map_workspace` cuts the grid into tiles of whole
z columns ("chunks"), evaluates each tile with the kernel of :func:`racjax.measure_on_grid`,
reduces it over the arm angles (:func:`summarise_chunk`, whose jnp core
:func:`reduce_arm_angles` is fused with the kernel and the IK of the best configuration into
one XLA program, :func:`_summarise_tile`, so only per-tip results reach the host) and writes it
to the file, so memory is bounded by one tile whatever the grid size; ``store_all`` also keeps
the full (x, y, z, arm_angle, mode) measure, still written tile by tile. The file layout and
the readers are in :mod:`racjax.maps.mapfile` (re-exported here).

Crash consistency and resume
----------------------------
The job writes to ``OUT.partial``; ``OUT`` itself appears only when the map is complete
(root attribute ``complete = 1``, then an atomic ``os.replace``), so a reader can never
mistake an unfinished map for a finished one. Per tile: write the data, flush, set
``progress/done[tile] = 1``, flush again, so a set flag always follows data that reached the
OS. A stopped job (Ctrl-C, kill -9) started again with the same job computes only the tiles
not flagged done. On resume the partial file is opened and every done tile of the (x, y, z)
variables is read back; if that fails (an HDF5 file killed mid-write can be damaged) the
partial file is discarded with a message and the job starts over. "Same job" means the same
:func:`job_fingerprint`: robot (URDF text, tip frame, gravity, passive-joint parameters),
grid, number of arm angles, ``store_all``, precision. A different job into an existing file
(complete or partial) is refused unless ``overwrite``; the old complete file is replaced only
when the new one is complete.

Projected-gradient maps (``resolver="projected-gradient"``, robots without an arm-angle IK):
the same job loop with another per-tile evaluator, :func:`_projected_tile_evaluator`
(:func:`racjax.resolve_redundancy` from S seeded starts per tip, :class:`ProjectedSummary`);
the resolver, S, the seed and the tolerances join the fingerprint.

Test hook (tests only): ``RACJAX_TEST_STOP="N:MODE"`` stops after N tiles of this run, MODE
``interrupt`` (raise KeyboardInterrupt), ``exit`` (``os._exit(137)``, as kill -9) or ``mid``
(``os._exit(137)`` after writing tile N + 1's data but before its done flag).
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import h5py
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from ..batch import grid as _grid
from ..batch.fast_kernel import fast_chunk
from ..batch.grid import GridResult, _generic_chunk, measure_on_grid, resolve_method
from ..ik.arm_angle import arm_angle_ik, arm_lengths, shoulder_frame
from ..model.robot import Robot
from ..model.structure import find_arm_structure
from ..rac.modal import modal_analysis
from ..rac.objectives import KINDS
from .mapfile import (  # noqa: F401  (re-exported: the file layout and readers live there)
    _READ_ERRORS,
    ARM_ANGLE_CONVENTION,
    GZIP_LEVEL,
    LAYOUT_VERSION,
    OBJECTIVE,
    PARTIAL_SUFFIX,
    PROJECTED_VARIABLES,
    XYZ_VARIABLES,
    MapFileError,
    MapInUseError,
    MapSlice,
    _create_file,
    _now,
    _open_h5,
    _read_fingerprint,
    _verify_partial,
    iter_blocks,
    job_fingerprint,
    map_summary,
    open_map,
    read_slice,
    resolve_map_path,
    tile_shape,
    tiles,
)

#: default evaluations (tips x arm angles) per chunk on the fused fast route, where only
#: per-tip results reach the host (scripts/map_benchmark.py: 2**19 halves the per-chunk overhead
#: of 2**17; the device buffers are a few (P, K) arrays of 4 MB)
DEFAULT_CHUNK_EVALUATIONS = 2**19
#: ... on the generic route (vmapped 5 x 5 LAPACK, ~1e5 evaluations/s) and the reference route
#: (full (P, K, m) arrays on the host); both keep the older, smaller chunks
SMALL_CHUNK_EVALUATIONS = 2**17
#: default grid: points per axis over the shoulder-centred box of half-width l2 + l3
DEFAULT_POINTS = 23
DEFAULT_ANGLES = 36
#: the mapper's redundancy resolvers: K-angle sweep (robots with an arm-angle IK) or
#: :func:`racjax.resolve_redundancy` from S starts per tip (any redundant chain)
RESOLVERS = ("arm-angle", "projected-gradient")
#: projected-gradient maps: starts per tip, their seed, tips per chunk, reach tolerance (m)
DEFAULT_STARTS = 8
PROJECTED_SEED = 0
PROJECTED_CHUNK = 64
REACH_TOL = 1e-8


# -- the grid -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Axis:
    """Inclusive linspace ``start..stop`` with ``num`` points, m.

    Values are rounded to 1e-12 m, so ``0.1:0.5:3`` gives exactly 0.3 (not 0.30000000000000004)
    and labelled selection (``ds.sel(y=0.3)``) works.
    """

    start: float
    stop: float
    num: int

    def values(self) -> np.ndarray:
        return np.round(np.linspace(self.start, self.stop, self.num), 12)

    def text(self) -> str:
        return f"{self.start!r}:{self.stop!r}:{self.num}"


def parse_axis(text: str, name: str = "range") -> Axis:
    """``"START:STOP:NUM"`` (inclusive linspace) or ``"VALUE"`` (one point) -> :class:`Axis`.

    Raises ValueError for non-numbers, NaN/inf, NUM < 1, START > STOP, START == STOP with
    NUM > 1, and START != STOP with NUM = 1.
    """
    parts = text.split(":")
    if len(parts) == 1:
        parts = [parts[0], parts[0], "1"]
    if len(parts) != 3:
        raise ValueError(f"--{name} {text!r}: expected START:STOP:NUM or a single VALUE")
    try:
        start, stop = float(parts[0]), float(parts[1])
    except ValueError:
        raise ValueError(f"--{name} {text!r}: START and STOP must be numbers (m)") from None
    try:
        num = int(parts[2])
    except ValueError:
        raise ValueError(f"--{name} {text!r}: NUM must be an integer") from None
    if not (math.isfinite(start) and math.isfinite(stop)):
        raise ValueError(f"--{name} {text!r}: START and STOP must be finite")
    if num < 1:
        raise ValueError(f"--{name} {text!r}: NUM must be >= 1 (the range is empty)")
    if start > stop:
        raise ValueError(f"--{name} {text!r}: START > STOP; write the range ascending")
    if num > 1 and start == stop:
        raise ValueError(f"--{name} {text!r}: START == STOP with NUM > 1 repeats one point")
    if num == 1 and start != stop:
        raise ValueError(f"--{name} {text!r}: NUM = 1 needs START == STOP (or write one VALUE)")
    return Axis(start, stop, num)


@dataclass(frozen=True)
class GridSpec:
    """Tip grid x, y, z (m, world frame) times ``num_angles`` arm angles in [0, 2 pi)."""

    x: Axis
    y: Axis
    z: Axis
    num_angles: int

    def __post_init__(self):
        if int(self.num_angles) < 1:
            raise ValueError(f"--angles {self.num_angles}: need at least 1 arm angle")

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.x.num, self.y.num, self.z.num)

    @property
    def num_tips(self) -> int:
        return self.x.num * self.y.num * self.z.num

    @property
    def num_evaluations(self) -> int:
        return self.num_tips * self.num_angles

    def arm_angles(self) -> np.ndarray:
        """(K,) arm angles 2 pi k / K, rad."""
        return 2.0 * np.pi * np.arange(self.num_angles) / self.num_angles

    def as_dict(self) -> dict:
        return {
            a: {
                "start": getattr(self, a).start,
                "stop": getattr(self, a).stop,
                "num": getattr(self, a).num,
            }
            for a in "xyz"
        } | {"num_angles": self.num_angles}


def default_grid(
    robot: Robot, points: int = DEFAULT_POINTS, num_angles: int = DEFAULT_ANGLES
) -> GridSpec:
    """Cube centred on the shoulder with half-width l2 + l3 (the reach), ``points`` per axis.

    For the paper robot (shoulder (0.2, 0, 0) m, reach 0.55 m): x -0.35..0.75, y and z
    -0.55..0.55, 23 points (0.05 m spacing, containing the paper's r_d = (0.2, 0.4, -0.2)).
    """
    s = np.asarray(shoulder_frame(robot)[0])
    reach = float(sum(np.asarray(v) for v in arm_lengths(robot)))
    axes = [Axis(round(float(c) - reach, 9), round(float(c) + reach, 9), points) for c in s]
    return GridSpec(*axes, num_angles=num_angles)


def require_arm_angle_ik(robot: Robot) -> None:
    """ValueError (saying why, and what to use instead) unless the robot has an arm-angle IK."""
    if len(robot.arm_joints) == 4:
        return
    why = find_arm_structure(robot)
    why = why if isinstance(why, str) else "arm_joints not set (load with arm='auto')"
    raise ValueError(
        f"robot {robot.name!r} has no arm-angle IK ({why}); arm-angle maps need "
        "one. For a general redundant chain use the projected-gradient resolver "
        "(racjax map --resolver projected-gradient --starts S with explicit "
        "--x/--y/--z; racjax.resolve_redundancy)"
    )


def count_geometrically_reachable(robot: Robot, grid: GridSpec) -> int:
    """Tips with |l2 - l3| < |r - s| < l2 + l3 (cheap, one x plane at a time)."""
    s = np.asarray(shoulder_frame(robot)[0])
    l2, l3 = (float(v) for v in arm_lengths(robot))
    dy2 = (grid.y.values() - s[1])[:, None] ** 2 + (grid.z.values() - s[2])[None, :] ** 2
    count = 0
    for x in grid.x.values():
        dist = np.sqrt((x - s[0]) ** 2 + dy2)
        count += int(np.count_nonzero((dist > abs(l2 - l3)) & (dist < l2 + l3)))
    return count


# -- tiles (tile_shape, tiles: racjax.maps.mapfile) ---------------------------------------------------
def tile_tips(grid: GridSpec, sl: tuple[slice, ...]) -> np.ndarray:
    """(T, 3) tips of one tile, C order over (x, y, z), m."""
    xs, ys, zs = (a.values()[s] for a, s in zip((grid.x, grid.y, grid.z), sl))
    return np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)


# -- per-chunk reduction ------------------------------------------------------------------------
class ChunkSummary(NamedTuple):
    """Per-tip fields of one chunk of T tips (the file's (x, y, z) variables, flattened).

    best_arm_angle, worst_arm_angle: (T,) rad; best_measure, worst_measure: (T,) m/N (mode 0);
    best_joint_angles: (T, N) rad, canonical branch; best_natural_frequency: (T, m) rad/s;
    reachable: (T,) uint8, 1 where some arm angle is reachable and non-singular.
    All NaN where ``reachable`` is 0.
    """

    best_arm_angle: np.ndarray
    best_measure: np.ndarray
    worst_arm_angle: np.ndarray
    worst_measure: np.ndarray
    best_joint_angles: np.ndarray
    best_natural_frequency: np.ndarray
    reachable: np.ndarray


_ik_batch = jax.jit(jax.vmap(arm_angle_ik, in_axes=(None, 0, 0)))


def reduce_arm_angles(
    robot: Robot,
    tips: jax.Array,
    arm_angles: jax.Array,
    measure: jax.Array,
    omega: jax.Array,
    valid: jax.Array,
) -> ChunkSummary:
    """Pure-jnp core of :func:`summarise_chunk` (jit-able, fused into the mapper's kernel).

    Args: tips (T, 3) m; arm_angles (K,) rad; measure, omega (T, K, m); valid (T, K) bool.
    Returns a :class:`ChunkSummary` of jax arrays (fields and shapes as documented there).
    """
    w0 = measure[..., 0]
    ok = valid & ~jnp.isnan(w0)
    best_score = jnp.where(ok, w0, -jnp.inf)
    ib = jnp.argmax(best_score, axis=1)  # first maximum, as numpy
    iw = jnp.argmin(jnp.where(ok, w0, jnp.inf), axis=1)

    def at(x, i):  # x[t, i[t]] for (T, K) or (T, K, m) x
        idx = i.reshape(i.shape + (1,) * (x.ndim - 1))
        return jnp.take_along_axis(x, idx, axis=1)[:, 0]

    reachable = at(best_score, ib) > -jnp.inf  # argmax lands on a valid angle when one exists
    nan = jnp.asarray(jnp.nan, measure.dtype)
    psi_best = jnp.where(reachable, arm_angles[ib], jnp.nan)
    q, _ = jax.vmap(arm_angle_ik, in_axes=(None, 0, 0))(
        robot, tips.astype(robot.dtype), jnp.where(reachable, psi_best, 0.0).astype(robot.dtype)
    )
    return ChunkSummary(
        best_arm_angle=psi_best,
        best_measure=jnp.where(reachable, at(w0, ib), nan),
        worst_arm_angle=jnp.where(reachable, arm_angles[iw], jnp.nan),
        worst_measure=jnp.where(reachable, at(w0, iw), nan),
        best_joint_angles=jnp.where(reachable[:, None], q, jnp.nan),
        best_natural_frequency=jnp.where(reachable[:, None], at(omega, ib), nan),
        reachable=reachable.astype(jnp.uint8),
    )


_reduce_jit = jax.jit(reduce_arm_angles)


def summarise_chunk(
    robot: Robot, tips: np.ndarray, arm_angles: np.ndarray, result: GridResult
) -> ChunkSummary:
    """Reduce a chunk of (T tips, K arm angles) to the best / worst arm angle per tip.

    Args:
        robot: the mapped robot (for the IK of the best configuration).
        tips: (T, 3) m; arm_angles: (K,) rad.
        result: :class:`racjax.GridResult` of ``measure_on_grid(robot, tips, arm_angles)``.

    Returns:
        :class:`ChunkSummary` of numpy arrays.

    "Best" is the highest mode-0 measure over the valid angles, "worst" the lowest (ties: the
    first angle). The one place to extend with other objectives (:func:`reduce_arm_angles`,
    which the mapper fuses with the kernel: see :func:`_summarise_tile`).
    """
    out = _reduce_jit(
        robot,
        jnp.asarray(tips, robot.dtype),
        jnp.asarray(np.asarray(arm_angles, np.float64)),
        jnp.asarray(result.measure),
        jnp.asarray(result.omega),
        jnp.asarray(result.valid, bool),
    )
    return ChunkSummary(*(np.asarray(x) for x in out))


@partial(jax.jit, static_argnames=("route", "store_all"))
def _summarise_tile(
    robot: Robot,
    tips: jax.Array,
    arm_angles: jax.Array,
    cos_psi: jax.Array,
    sin_psi: jax.Array,
    route: str,
    store_all: bool,
):
    """Kernel + :func:`reduce_arm_angles` in one XLA program for one padded tile.

    tips (P, 3) m; arm_angles, cos_psi, sin_psi (K,) (cos/sin computed on the host exactly as
    :func:`racjax.batch.grid.measure_chunks` does, so the values equal ``measure_on_grid``'s).
    Returns (ChunkSummary of (P, ...) arrays, measure (P, K, m) if ``store_all`` else None):
    only per-tip results leave the device unless the full measure is stored.
    """
    if route == "fast":
        w, om, ok = fast_chunk(robot, tips, cos_psi, sin_psi)
    else:
        w, om, ok = _generic_chunk(robot, tips, arm_angles.astype(robot.dtype))
    return reduce_arm_angles(robot, tips, arm_angles, w, om, ok), (w if store_all else None)


# -- the projected-gradient resolver's per-tile evaluation ---------------------------------------
class ProjectedSummary(NamedTuple):
    """Per-tip fields of a projected-gradient map (:data:`racjax.maps.mapfile.PROJECTED_VARIABLES`).

    best_measure: (T,) objective (lowest-frequency-first: mode-0 RAC measure), m/N;
    best_joint_angles: (T, N) rad; best_natural_frequency: (T, m) rad/s; reachable: (T,) uint8,
    1 where the chosen start converged with tip residual <= :data:`REACH_TOL` (the three best_*
    fields are NaN where it is 0); converged: (T,) uint8; tip_residual: (T,) m;
    projected_gradient_norm: (T,) m/N/rad (the last three kept for every tip, as diagnostics).
    """

    best_measure: np.ndarray
    best_joint_angles: np.ndarray
    best_natural_frequency: np.ndarray
    reachable: np.ndarray
    converged: np.ndarray
    tip_residual: np.ndarray
    projected_gradient_norm: np.ndarray


_omega_batch = jax.jit(jax.vmap(lambda robot, q: modal_analysis(robot, q).omega, in_axes=(None, 0)))


def projected_description(
    starts: int, seed: int = PROJECTED_SEED, objective: str = "lexicographic"
) -> dict:
    """JSON-able identity of a projected-gradient job (part of the map's job fingerprint)."""
    return {
        "name": "projected-gradient",
        "starts": int(starts),
        "seed": int(seed),
        "start_distribution": "racjax.redundancy.projected.random_starts (uniform in [-pi, pi])",
        "objective": objective,
        "gtol": 1e-10,
        "residual_tol": 1e-10,
        "reach_tol": REACH_TOL,
        "max_iter": 500,
    }


def summarise_projected(
    robot: Robot, tips: np.ndarray, starts: np.ndarray, job: dict
) -> ProjectedSummary:
    """:func:`racjax.resolve_redundancy` of tips (T, 3) m from the shared starts (S, N) rad,
    reduced to the map's per-tip fields (:class:`ProjectedSummary`, numpy arrays)."""
    from ..redundancy.projected import resolve_redundancy

    res = resolve_redundancy(
        robot,
        tips,
        starts,
        objective=job["objective"],
        gtol=job["gtol"],
        residual_tol=job["residual_tol"],
        max_iter=job["max_iter"],
    )
    ok = res.converged & (res.residual <= job["reach_tol"]) & np.isfinite(res.measure)
    omega = np.asarray(_omega_batch(robot, jnp.asarray(res.q, robot.dtype)))
    return ProjectedSummary(
        best_measure=np.where(ok, res.measure, np.nan),
        best_joint_angles=np.where(ok[:, None], res.q, np.nan),
        best_natural_frequency=np.where(ok[:, None], omega, np.nan),
        reachable=ok.astype(np.uint8),
        converged=res.converged.astype(np.uint8),
        tip_residual=res.residual,
        projected_gradient_norm=res.projected_gradient,
    )


def _projected_tile_evaluator(robot: Robot, job: dict) -> Callable[[np.ndarray], Fetch]:
    """``evaluate(tips (P, 3)) -> fetch`` for projected-gradient maps: every tip starts from the
    same S seeded starts, so a tip's result does not depend on the tiling (resume-safe)."""
    from ..redundancy.projected import random_starts

    starts = random_starts(robot, 1, job["starts"], seed=job["seed"])[0]

    def evaluate(tips: np.ndarray) -> Fetch:
        summary = summarise_projected(robot, tips, starts, job)
        return lambda: (summary, None)

    return evaluate


# -- job identity -------------------------------------------------------------------------------
def job_description(
    robot: Robot,
    grid: GridSpec,
    store_all: bool,
    refine: dict | None = None,
    resolver: dict | None = None,
) -> dict:
    """Everything that determines the map's data (JSON-able); its hash is the fingerprint.
    ``refine``: :func:`racjax.maps.refine.refine_description` of a --refine job (else absent);
    ``resolver``: :func:`projected_description` of a projected-gradient job (absent: the
    arm-angle sweep, so older arm-angle maps keep their fingerprints)."""
    description = {
        "layout_version": LAYOUT_VERSION,
        "robot_urdf_sha256": hashlib.sha256(robot.urdf.encode()).hexdigest(),
        "tip_frame": robot.tip_name,
        "gravity": [float(g) for g in np.asarray(robot.gravity)],
        "passive_joints": robot.passive_parameters(),
        "arm_joints": [robot.joint_names[i] for i in robot.arm_joints],
        "grid": grid.as_dict(),
        "store_all": bool(store_all),
        "precision": str(np.dtype(robot.dtype)),
    }
    if robot.reduction():  # a chain reduced from a URDF tree (absent for plain chains)
        description["robot_reduction"] = robot.reduction()
    if refine is not None:
        description["refine"] = refine
    if resolver is not None:
        description["resolver"] = resolver
    return description


def _differences(a: dict, b: dict) -> str:
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return ", ".join(keys) or "fingerprint"


# -- the job ------------------------------------------------------------------------------------
class MapReport(NamedTuple):
    """What :func:`map_workspace` did: chunks computed now / already on disk, evaluations."""

    path: str
    chunks_total: int
    chunks_computed: int
    chunks_reused: int
    evaluations: int
    seconds: float
    message: str


def _test_hook() -> tuple[int, str] | None:
    spec = os.environ.get("RACJAX_TEST_STOP")
    if not spec:
        return None
    n, mode = spec.split(":")
    return int(n), mode


def _open_job(
    out: str,
    partial: str,
    robot: Robot,
    grid: GridSpec,
    store_all: bool,
    tile: tuple[int, int, int],
    overwrite: bool,
    command: str,
    log: Callable[[str], None],
    refine: dict | None = None,
    resolver: dict | None = None,
) -> tuple[h5py.File, np.ndarray]:
    description = job_description(robot, grid, store_all, refine, resolver)
    fingerprint = job_fingerprint(description)
    if os.path.exists(partial) and not overwrite:
        try:
            fp, old, _ = _read_fingerprint(partial)
        except MapInUseError:
            raise
        except MapFileError as exc:
            log(f"racjax: {exc}; discarding it and starting over")
            fp = None
        if fp is not None and fp != fingerprint:
            raise MapFileError(
                f"{partial} holds an unfinished different job (differs in: "
                f"{_differences(old, description)}); use --overwrite to "
                "discard it, or choose another --out"
            )
        if fp == fingerprint:
            try:
                f = _open_h5(partial, "r+")
                try:
                    done = _verify_partial(f)
                    stored = tuple(int(c) for c in f["progress/done"].attrs["tile_shape"])
                except BaseException:
                    f.close()
                    raise
            except MapInUseError:
                raise
            except _READ_ERRORS as exc:
                log(f"racjax: the unfinished map {partial} is damaged ({exc}); starting over")
            else:
                if stored != tile:
                    log(
                        f"racjax: resuming with the file's chunk shape {stored} "
                        f"(not {tile} from --chunk)"
                    )
                return f, done
    if os.path.exists(partial):
        try:
            _open_h5(partial, "r").close()  # refuse to delete another process's running job
        except MapInUseError:
            raise
        except _READ_ERRORS:
            pass
        os.remove(partial)
    f = _create_file(partial, robot, grid, store_all, tile, description, command)
    return f, f["progress/done"][...].astype(bool)


def map_workspace(
    robot: Robot,
    grid: GridSpec,
    out: str | os.PathLike,
    *,
    store_all: bool = False,
    chunk: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    command: str = "",
    log: Callable[[str], None] | None = None,
    refine: bool = False,
    limits=None,
    resolver: str = "arm-angle",
    starts: int = DEFAULT_STARTS,
    objective: str = "lexicographic",
) -> MapReport:
    """Evaluate the RAC measure over ``grid`` and write (or resume) the HDF5 map ``out``.

    Args:
        robot: a model with an arm-angle IK (float64 for maps meant to be compared).
        grid: tips and number of arm angles.
        out: the map file; the job works in ``out + ".partial"`` until complete.
        store_all: also store ``measure`` (x, y, z, arm_angle, mode).
        chunk: tips per chunk (default: about 524288 / K on the fast route, 131072 / K
            otherwise; at least 1).
        overwrite: replace an existing map or unfinished job of another grid/robot.
        progress: tqdm bar on stderr (evaluations, rate, ETA).
        command: the command line, stored as the ``command`` attribute.
        log: where notes go (default: stderr).
        refine: best / worst refined by :func:`racjax.best_arm_angle` (Newton on psi, not the
            nearest of the K angles), plus ``second_arm_angle`` / ``second_measure`` /
            ``ambiguous``; with ``limits`` (None, "urdf", "human" or (lower, upper)) also
            ``best_within_limits`` and ``best_feasible_arm_angle`` / ``_measure``.
        resolver: "arm-angle" (the K-angle sweep above) or "projected-gradient":
            :func:`racjax.resolve_redundancy` per tip from ``starts`` seeded random starts
            (any redundant chain, no arm-angle IK needed; ``grid.num_angles`` is ignored, there
            is no arm_angle coordinate; fields :class:`ProjectedSummary`; not with
            ``store_all``, ``refine`` or ``limits``; default chunk :data:`PROJECTED_CHUNK`).
        objective: mode priority for m > 1 (:mod:`racjax.rac.objectives`: "lexicographic",
            the default, lowest frequency first; "weighted"; "min") of the refined or
            projected-gradient best and worst (then ``best_measure`` / ``worst_measure`` hold
            that objective); part of the job fingerprint. The plain sweep keeps the mode-0
            best (ValueError otherwise).

    Raises:
        MapFileError: ``out`` or its partial file holds a different job (and not
            ``overwrite``), or ``out`` exists and is not a readable racjax map.
        ValueError: no arm-angle IK, or no tip of the grid within the arm's reach.
    """
    log = log or (lambda msg: print(msg, file=sys.stderr))
    out = os.fspath(out)
    partial = out + PARTIAL_SUFFIX
    if resolver not in RESOLVERS:
        raise ValueError(f"--resolver {resolver!r}: expected one of {', '.join(RESOLVERS)}")
    projected = resolver == "projected-gradient"
    if projected:
        if store_all or refine or limits is not None:
            raise ValueError(
                "--store-all, --refine and --limits apply to the arm-angle "
                "resolver only, not to --resolver projected-gradient"
            )
        if int(starts) < 1:
            raise ValueError(f"--starts {starts}: need at least 1 start per tip")
        grid = GridSpec(grid.x, grid.y, grid.z, num_angles=1)
    else:
        require_arm_angle_ik(robot)
    if objective not in KINDS:
        raise ValueError(f"objective must be one of {KINDS}, got {objective!r}")
    if objective != "lexicographic" and not (refine or projected):
        raise ValueError(
            "an objective other than lexicographic needs refine=True or the "
            "projected-gradient resolver (the plain sweep keeps the mode-0 best)"
        )
    resolver_job = projected_description(starts, objective=objective) if projected else None
    parent = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(parent):
        raise MapFileError(f"--out {out}: directory {parent} does not exist")
    from . import refine as _refine  # --refine (lazy: imports the resolver, which compiles)

    refine_job = _refine.refine_description(robot, limits, objective) if refine else None
    description = job_description(robot, grid, store_all, refine_job, resolver_job)
    if os.path.exists(out) and not overwrite:
        fp, old, complete = _read_fingerprint(out)
        if fp == job_fingerprint(description) and complete:
            return MapReport(
                out, 0, 0, 0, 0, 0.0, f"{out} already holds this complete map; nothing to do"
            )
        raise MapFileError(
            f"{out} exists and holds a different map (differs in: "
            f"{_differences(old, description)}); use --overwrite to replace "
            "it, or choose another --out"
        )
    if not projected and count_geometrically_reachable(robot, grid) == 0:
        s = np.asarray(shoulder_frame(robot)[0])
        l2, l3 = (float(v) for v in arm_lengths(robot))
        raise ValueError(
            f"no tip of the grid is within reach: the arm reaches distances "
            f"{abs(l2 - l3):.4g} to {l2 + l3:.4g} m from the shoulder "
            f"({s[0]:.4g}, {s[1]:.4g}, {s[2]:.4g}) m"
        )
    K = resolver_job["starts"] if projected else grid.num_angles  # evaluations per tip
    if chunk is None and projected:
        chunk = PROJECTED_CHUNK
    if chunk is None:
        fused_fast = not _reference_route() and resolve_method(robot, "auto") == "fast"
        chunk = max(1, (DEFAULT_CHUNK_EVALUATIONS if fused_fast else SMALL_CHUNK_EVALUATIONS) // K)
    chunk = int(chunk)
    if chunk < 1:
        raise ValueError(f"--chunk {chunk}: must be >= 1")
    tile = tile_shape(grid.shape, chunk)
    f, done = _open_job(
        out,
        partial,
        robot,
        grid,
        store_all,
        tile,
        overwrite,
        command,
        log,
        refine_job,
        resolver_job,
    )
    if refine:  # the datasets --refine adds (created on a fresh file, present on resume)
        for name, (units, long_name) in _refine.refined_variable_names(
            refine_job["limits"] is not None
        ).items():
            if name not in f:
                ref = f["best_measure"]
                ds = f.create_dataset(
                    name,
                    shape=ref.shape,
                    dtype=ref.dtype,
                    chunks=ref.chunks,
                    compression="gzip",
                    compression_opts=GZIP_LEVEL,
                    shuffle=True,
                    fillvalue=np.nan,
                )
                for k, d in enumerate(("x", "y", "z")):
                    ds.dims[k].attach_scale(f[d])
                ds.attrs["units"], ds.attrs["long_name"] = units, long_name
    t0 = time.perf_counter()
    hook = _test_hook()
    with f:
        tile = tuple(int(c) for c in f["progress/done"].attrs["tile_shape"])
        slices = tiles(grid.shape, tile)
        angles = grid.arm_angles()
        padded = _padded_tips(int(np.prod(tile)), chunk)
        summarise = _refine.make_refine_summary(limits, objective) if refine else None
        evaluate = (
            _projected_tile_evaluator(robot, resolver_job)
            if projected
            else _tile_evaluator(robot, angles, padded, store_all, summarise)
        )
        reused = int(done.sum())
        todo = [k for k in range(len(slices)) if not done[k]]
        done_evals = sum(_tile_size(slices[k]) for k in range(len(slices)) if done[k]) * K
        bar = tqdm(
            total=grid.num_tips * K,
            initial=done_evals,
            unit="eval",
            unit_scale=True,
            disable=not progress,
            desc="racjax map",
            file=sys.stderr,
            dynamic_ncols=True,
            smoothing=0.1,
        )
        # The kernel of chunk k + 1 runs (dispatched asynchronously) while a writer thread
        # fetches and stores chunk k (XLA and HDF5 release the GIL); at most two chunks are in
        # flight. One writer keeps the stores in order; leaving the `with` waits for it, so an
        # interrupt never abandons a half-flagged chunk.
        with bar, ThreadPoolExecutor(max_workers=1) as writer:
            pending: list = []  # the chunk being stored: (future, evaluations)

            def wait_for_store() -> None:
                if pending:
                    future, n = pending.pop()
                    future.result()  # re-raises a failed store
                    bar.update(n)

            for count, k in enumerate(todo):
                if hook and hook[0] == count and hook[1] in ("interrupt", "exit"):
                    wait_for_store()
                    if hook[1] == "exit":
                        os._exit(137)
                    raise KeyboardInterrupt
                fetch = evaluate(_padded_tile_tips(grid, slices[k], padded))
                wait_for_store()
                mid = bool(hook and hook[0] == count and hook[1] == "mid")
                pending.append(
                    (
                        writer.submit(_store_tile, f, k, slices[k], fetch, mid),
                        _tile_size(slices[k]) * K,
                    )
                )
            wait_for_store()
        f.attrs["complete"] = np.int8(1)
        f.attrs["completed"] = _now()
    os.replace(partial, out)
    seconds = time.perf_counter() - t0
    evals = sum(_tile_size(slices[k]) for k in todo) * K
    return MapReport(
        out,
        len(slices),
        len(todo),
        reused,
        evals,
        seconds,
        f"wrote {out}: {len(todo)} chunks computed ({evals} evaluations in "
        f"{seconds:.1f} s, JIT compilation included), {reused} resumed from disk",
    )


def _tile_size(sl: tuple[slice, ...]) -> int:
    return int(np.prod([s.stop - s.start for s in sl]))


def _padded_tips(tile_tips: int, chunk: int) -> int:
    """Tips per kernel call P >= ``tile_tips``: the fixed ``chunk`` for tiles of more than half
    a chunk (every large grid with the same K and chunk shares one compilation, also across
    runs through the persistent cache), else the next power of two (small grids stay cheap)."""
    if 2 * tile_tips > chunk:
        return max(tile_tips, chunk)
    return 1 << max(0, (tile_tips - 1).bit_length())


def _padded_tile_tips(grid: GridSpec, sl: tuple[slice, ...], padded: int) -> np.ndarray:
    """(P, 3) tips of one tile padded to P = ``padded`` by repeating the last tip, so every
    kernel call has the same shape (one compilation for all tiles, edge tiles included)."""
    tips = tile_tips(grid, sl)
    return np.concatenate([tips, np.repeat(tips[-1:], padded - tips.shape[0], axis=0)])


def _reference_route() -> bool:
    """True when ``racjax.maps.runner.measure_on_grid`` has been replaced (tests stub the kernel)."""
    return measure_on_grid is not _grid.measure_on_grid


Fetch = Callable[[], tuple[ChunkSummary, "np.ndarray | None"]]


def _tile_evaluator(
    robot: Robot,
    angles: np.ndarray,
    padded: int,
    store_all: bool,
    summarise: Callable[..., ChunkSummary] | None = None,
) -> Callable[[np.ndarray], Fetch]:
    """``evaluate(tips (P, 3)) -> fetch``; ``fetch()`` gives (ChunkSummary, measure or None) as
    numpy arrays of P rows.

    Fused route (default): :func:`_summarise_tile`, dispatched asynchronously, so the call
    returns at once and ``fetch`` (in the writer thread) waits for the device; only per-tip
    results (plus the (P, K, m) measure with ``store_all``) are copied to the host.
    Reference route, taken when ``racjax.maps.runner.measure_on_grid`` has been replaced (tests
    stub the kernel that way) or when a ``summarise`` other than :func:`summarise_chunk` is
    given (same signature; e.g. a post-processing of the chunk's GridResult): ``measure_on_grid``
    then ``summarise`` in the writer thread. Both routes give the same numbers with the default
    reduction: the same kernel, cos/sin of the arm angles and reduction (tests/test_map_fused.py).
    """
    if _reference_route() or (summarise is not None and summarise is not summarise_chunk):
        summarise = summarise or summarise_chunk

        def reference(tips: np.ndarray) -> Fetch:
            result = measure_on_grid(robot, tips, angles, chunk=padded)
            return lambda: (
                summarise(robot, tips, angles, result),
                np.asarray(result.measure) if store_all else None,
            )

        return reference
    route = resolve_method(robot, "auto")
    dtype = robot.dtype
    psi = np.asarray(angles, np.float64)
    args = (jnp.asarray(psi), jnp.asarray(np.cos(psi), dtype), jnp.asarray(np.sin(psi), dtype))

    def fused(tips: np.ndarray) -> Fetch:
        summary, measure = _summarise_tile(
            robot, jnp.asarray(tips, dtype), *args, route=route, store_all=store_all
        )
        return lambda: (
            ChunkSummary(*(np.asarray(x) for x in summary)),
            None if measure is None else np.asarray(measure),
        )

    return fused


def _store_tile(f: h5py.File, k: int, sl: tuple[slice, ...], fetch: Fetch, mid: bool) -> None:
    """Fetch chunk k's results, write its fields, flush, then flag it done and flush
    (crash-consistent order)."""
    shape = tuple(s.stop - s.start for s in sl)
    n = int(np.prod(shape))
    summary, measure = fetch()
    for name, values in summary._asdict().items():
        f[name][sl] = values[:n].reshape(shape + values.shape[1:])
    if measure is not None:
        f["measure"][sl] = measure[:n].reshape(shape + measure.shape[1:])
    f.flush()
    if mid:  # test hook: killed between a chunk's data and its done flag
        os._exit(137)
    f["progress/done"][k] = 1
    f.flush()
