"""Planning a map job: validation, identity (fingerprint), tile plan and size/time estimates.

:func:`plan_map` turns (robot, grid, output, options) into a :class:`MapJob` without touching
the disk: it refuses bad options, absurd grids and unusable output paths with a ValueError in
library terms (the CLI words its own messages), fixes the chunk policy and tile shape, builds
the job description whose hash is the fingerprint (:func:`job_description`) and the file
layout, and estimates the journal and output sizes and the run time (:class:`Estimate`).
:mod:`racjax.maps.runner` then runs it.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..batch.grid import (
    MAP_CHUNK_EVALUATIONS,
    MAP_FAST_CHUNK_EVALUATIONS,
    MAP_GENERAL_CHUNK_EVALUATIONS,
    tips_per_call,
)
from ..batch.route import Kernel, route_of
from ..model.errors import OptionError
from ..model.limits import resolve_limits
from ..model.robot import Robot
from ..rac.objectives import KINDS, ObjectiveKind
from .mapfile import LAYOUT_VERSION, PARTIAL_SUFFIX, Layout, build_layout, job_fingerprint
from .spec import (
    MAX_TIPS,
    GridSpec,
    count_geometrically_reachable,
    num_tiles,
    reach_shell,
    require_arm_angle_ik,
    tile_shape,
    tiles,
)
from .store import LOCK_SUFFIX

#: the mapper's redundancy resolvers: K-angle sweep (robots with an arm-angle IK) or
#: :func:`racjax.resolve_redundancy` from S starts per tip (any redundant chain)
RESOLVERS = ("arm-angle", "projected-gradient")
#: projected-gradient maps: starts per tip and tips per chunk
DEFAULT_STARTS = 8
PROJECTED_CHUNK = 64
MAX_STARTS = 10_000
#: rough single-core rates for the run-time estimate (README "Performance"; a machine's own
#: rate shows in the progress bar): evaluations/s of the fused fast route and the generic
#: route, tips/s of --refine, (tip, start) pairs/s of projected gradient
RATES = {
    "fast": 1e7,
    "generic": 1e5,
    "general": 1e3,
    "refine": 1e5,
    "general-refine": 1e1,
    "projected-gradient": 2e2,
}
#: first-run JIT compilation of a plain map's tile kernel (arm-angle sweep, no --refine), s,
#: per route: scripts/compile_times.py (a fresh process, compilation cache off, one tip x 36
#: arm angles minus the same map once compiled), CPU seconds of the process on the shared
#: 2-core machine, the larger of two runs, rounded up (fast 5.9 and 8.0, generic 6.5 and 10.4,
#: general 21.9 and 23.8 on TALOS's left arm, 20.6 on PR2's; load average 6-10 on 2 cores,
#: where the wall time was 1.8-3x these: docs/robots.md). The persistent compilation cache
#: turns a later run's into seconds.
COMPILE_SECONDS = {"fast": 8.0, "generic": 11.0, "general": 25.0}
COMPILE_MEASURED = (
    "CPU time on a 2-core machine with an empty compilation cache; more wall time on a busy one"
)
#: bytes of a tile file beyond its arrays (header), an upper bound
TILE_OVERHEAD = 2048
#: projected-gradient maps: seed of the starts, and the tip residual (m) below which a tip
#: counts as reached
PROJECTED_SEED = 0
REACH_TOL = 1e-8
#: how the projected-gradient starts are drawn (part of the job's identity)
START_DISTRIBUTION = "racjax.redundancy.projected.random_starts (uniform in [-pi, pi])"


@dataclass(frozen=True)
class RefineJob:
    """The --refine part of a map job: best / worst refined by :func:`racjax.best_arm_angle`
    under ``objective`` (:mod:`racjax.rac.objectives`); ``bounds``: the joint limits resolved
    (:func:`racjax.model.limits.resolve_limits`: (lower, upper) in rad or m, None where a
    joint is unlimited) or None when no joint is limited."""

    objective: str = "lexicographic"
    bounds: tuple[tuple[float | None, ...], tuple[float | None, ...]] | None = None

    @classmethod
    def of(cls, robot: Robot, limits=None, objective: str = "lexicographic") -> RefineJob:
        """The refine job of ``limits`` (None, "urdf", "human" or (lower, upper)) on ``robot``."""
        lim = resolve_limits(robot, limits)
        if lim is None:
            return cls(objective)
        lower, upper = (
            tuple(float(v) if np.isfinite(v) else None for v in np.asarray(b).tolist())
            for b in (lim.lower, lim.upper)
        )
        return cls(objective, (lower, upper))


@dataclass(frozen=True)
class ProjectedSolver:
    """The solver configuration of a projected-gradient map (the arguments of
    :func:`racjax.resolve_redundancy`, and the residual below which a tip counts as reached):
    ``gtol`` (projected gradient norm, m/N/rad), ``residual_tol`` (m), ``reach_tol`` (m),
    ``max_iter``."""

    gtol: float = 1e-10
    residual_tol: float = 1e-10
    reach_tol: float = REACH_TOL
    max_iter: int = 500


@dataclass(frozen=True)
class ProjectedJob:
    """The projected-gradient part of a map job: :func:`racjax.resolve_redundancy` per tip from
    ``starts`` seeded random starts (``seed``), best under ``objective``, solved as ``solver``
    says."""

    starts: int
    seed: int = PROJECTED_SEED
    objective: ObjectiveKind = "lexicographic"
    solver: ProjectedSolver = ProjectedSolver()


def job_description(
    robot: Robot,
    grid: GridSpec,
    store_all: bool,
    refine: RefineJob | None = None,
    resolver: ProjectedJob | None = None,
) -> dict:
    """Everything that determines the map's data (JSON-able): the job's identity, built here
    and only here from the robot, the grid and the job's parts; its hash is the fingerprint
    (:func:`racjax.maps.mapfile.job_fingerprint`). It is written down, never read back as
    configuration (the parts are). ``refine``: a --refine job (the entry is absent
    otherwise); ``resolver``: a projected-gradient job (absent: the arm-angle sweep, so older
    arm-angle maps keep their fingerprints)."""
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
    if resolver is None and route_of(robot).kind.general:  # absent for analytic arms' maps
        description["general_arm"] = general_description(robot)
    if robot.reduction():  # a chain reduced from a URDF tree (absent for plain chains)
        description["robot_reduction"] = robot.reduction()
    if refine is not None:
        description["refine"] = {
            "resolver": "arm-angle",
            "objective": refine.objective,
            "limits": None if refine.bounds is None else [list(b) for b in refine.bounds],
        }
    if resolver is not None:
        solver = resolver.solver
        description["resolver"] = {
            "name": "projected-gradient",
            "starts": int(resolver.starts),
            "seed": int(resolver.seed),
            "start_distribution": START_DISTRIBUTION,
            "objective": resolver.objective,
            "gtol": float(solver.gtol),
            "residual_tol": float(solver.residual_tol),
            "reach_tol": float(solver.reach_tol),
            "max_iter": int(solver.max_iter),
        }
    return description


def general_description(robot: Robot) -> dict:
    """JSON-able identity of the general arm-angle route of a map (:mod:`racjax.batch.general`):
    the active and elbow joints and the search's parameters (they decide which branches are
    found, hence the stored best)."""
    from ..batch import general as bg

    active, elbow = route_of(robot).general_joints()
    return {
        "route": "general",
        "active_joints": [robot.joint_names[i] for i in active],
        "elbow_joint": robot.joint_names[elbow],
        "search": bg.search_parameters(),
    }


def differences(a: dict, b: dict) -> str:
    """The top-level keys in which two job descriptions differ, comma-separated."""
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return ", ".join(keys) or "fingerprint"


class Estimate(NamedTuple):
    """Sizes (bytes) and run time (s) of a job, before it starts.

    journal_bytes: the tile files (uncompressed); output_bytes: the final file, an upper bound
    (gzip usually gives less); peak_bytes: both at once (the assembly, before the journal goes);
    seconds: at the rough :data:`RATES`, evaluation alone (JIT compilation, seconds to
    minutes on a first run, is not in it; :meth:`MapJob.summary_text` says so); rate_text: the
    rate used, in words.
    """

    journal_bytes: int
    output_bytes: int
    peak_bytes: int
    seconds: float
    rate_text: str


@dataclass(frozen=True)
class MapJob:
    """A planned map job (:func:`plan_map`): everything :func:`racjax.maps.runner.run_job` needs.

    out, partial, lock: the output map, its journal directory and its lock file; refine: the
    --refine part (:class:`RefineJob`) or None; resolver: the projected-gradient part
    (:class:`ProjectedJob`) or None (the arm-angle sweep); limits: the joint limits as given
    (what --refine's resolver is called with); tile: tile shape; chunk: tips per kernel call
    (before padding); per_tip: evaluations per tip (K, or S starts); route: the run-time
    estimate's label: the sweep's :class:`racjax.batch.route.Kernel` value ("fast", "generic",
    "general"), "refine", "general-refine" or "projected-gradient"; description,
    fingerprint: the job's identity (:func:`job_description` of the parts; never read back as
    configuration); layout: the file layout (:class:`racjax.maps.mapfile.Layout`).
    """

    robot: Robot
    grid: GridSpec
    out: str
    store_all: bool
    refine: RefineJob | None
    resolver: ProjectedJob | None
    limits: object
    objective: str
    chunk: int
    tile: tuple[int, int, int]
    per_tip: int
    route: str
    description: dict
    fingerprint: str
    layout: Layout
    estimate: Estimate

    @property
    def partial(self) -> str:
        return self.out + PARTIAL_SUFFIX

    @property
    def lock(self) -> str:
        return self.out + LOCK_SUFFIX

    @property
    def projected(self) -> bool:
        return self.resolver is not None

    @property
    def slices(self) -> list[tuple[slice, ...]]:
        return tiles(self.grid.shape, self.tile)

    def with_tile(self, tile: tuple[int, int, int]) -> MapJob:
        """The same job on another tile shape (a resumed journal keeps its own)."""
        import dataclasses

        return dataclasses.replace(self, tile=(int(tile[0]), int(tile[1]), int(tile[2])))

    def bytes_to_finish(self, held: float = 0.0) -> int:
        """Disk space (bytes, an upper bound) the job still needs when its journal already
        holds the fraction ``held`` of its tiles: the rest of the journal and the final file
        (assembled while the journal exists). ``held = 0``: the estimate's peak."""
        e = self.estimate
        return int(e.journal_bytes * (1.0 - min(max(held, 0.0), 1.0))) + e.output_bytes

    def compile_text(self) -> str:
        """The route's first-run compilation in words (:data:`COMPILE_SECONDS`)."""
        seconds = COMPILE_SECONDS.get(self.route)
        if seconds is None:  # refine and projected-gradient: not measured
            return "seconds to minutes on a first run"
        return f"~{seconds:.0f} s on a first run ({COMPILE_MEASURED})"

    def summary_text(self, free_bytes: int | None) -> str:
        """One line: evaluations, sizes, free space, estimated time."""
        e = self.estimate
        free = "" if free_bytes is None else f", {format_bytes(free_bytes)} free"
        return (
            f"racjax: {self.grid.num_tips} tips x {self.per_tip} = "
            f"{self.grid.num_tips * self.per_tip:.4g} evaluations in "
            f"{num_tiles(self.grid.shape, self.tile)} "
            f"chunks; output <= {format_bytes(e.output_bytes)}, "
            f"journal {format_bytes(e.journal_bytes)} "
            f"while running (peak {format_bytes(e.peak_bytes)}{free}); estimated run time "
            f"after compiling, {_duration(e.seconds)} at {e.rate_text} (JIT compilation comes "
            f"first and is not in it: {self.compile_text()}, seconds with the compilation "
            "cache)"
        )


def format_bytes(n: float) -> str:
    """``n`` bytes in words: "1.5 MB", "812 B"."""
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{int(n)} B"


def _duration(s: float) -> str:
    if s < 60:
        return f"~{max(s, 0.1):.2g} s"
    if s < 3600:
        return f"~{s / 60:.2g} min"
    if s < 86400 * 2:
        return f"~{s / 3600:.2g} h"
    return f"~{s / 86400:.3g} days"


def validate_output(out: str | os.PathLike) -> str:
    """The output path as a string; ValueError if it is empty, a directory, ends in a path
    separator or in the journal's / lock's suffix, or its directory is missing or not
    writable."""
    try:
        out = os.fspath(out)
    except TypeError:
        raise ValueError(f"output path {out!r}: expected a file name") from None
    if not out or not out.strip():
        raise ValueError("output path is empty")
    if "\0" in out:
        raise ValueError(f"output path {out!r}: contains a NUL byte")
    if out.endswith(os.sep) or os.path.isdir(out):
        raise ValueError(f"output path {out!r} is a directory; give a file name (e.g. map.h5)")
    for suffix in (PARTIAL_SUFFIX, LOCK_SUFFIX):
        if out.endswith(suffix):
            raise ValueError(f"output path {out!r}: the suffix {suffix} is the job's own")
    parent = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(parent):
        raise ValueError(f"output path {out!r}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"output path {out!r}: directory {parent} is not writable")
    return out


def plan_map(
    robot: Robot,
    grid: GridSpec,
    out: str | os.PathLike,
    *,
    store_all: bool = False,
    chunk: int | None = None,
    command: str = "",
    refine: bool = False,
    limits=None,
    resolver: str = "arm-angle",
    starts: int = DEFAULT_STARTS,
    objective: str = "lexicographic",
    custom_kernel: bool = False,
) -> MapJob:
    """Validate and plan a map job (arguments as :func:`racjax.map_workspace`); reads nothing
    from and writes nothing to the disk but the output directory's existence.

    The one place where a map's options are checked: ``racjax map`` parses its arguments and
    reports these errors (each a :class:`racjax.model.errors.OptionError` where an option is
    at fault, so the CLI words it in its own terms).

    Raises ValueError: a bad output path, unknown resolver or objective, more than
    :data:`MAX_TIPS` tips, options that do not combine (store_all, refine or limits with the
    projected-gradient resolver; limits without refine; an objective other than
    lexicographic on the plain sweep), starts < 1 or > :data:`MAX_STARTS`, chunk < 1, no
    arm-angle IK, or no tip of the grid within the arm's reach.
    """
    out = validate_output(out)
    if resolver not in RESOLVERS:
        raise ValueError(f"resolver {resolver!r}: expected one of {', '.join(RESOLVERS)}")
    projected = resolver == "projected-gradient"
    if grid.num_tips > MAX_TIPS:
        nx, ny, nz = grid.shape
        raise OptionError(
            f"the grid has {grid.num_tips:.3g} tips ({nx} x {ny} x {nz}); at most "
            f"{MAX_TIPS:.0e} per map (split the workspace)",
            cli=f"--x/--y/--z: {nx} x {ny} x {nz} = {grid.num_tips:.3g} tips; at most "
            f"{MAX_TIPS:.0e} per map (split the workspace)",
        )
    if projected and (store_all or refine or limits is not None):
        raise OptionError(
            "store_all, refine and limits apply to the arm-angle resolver only, not to "
            "the projected-gradient resolver",
            cli="--refine, --limits and --store-all apply to --resolver arm-angle only",
        )
    if not (limits is None or (isinstance(limits, str) and limits == "none")) and not refine:
        raise OptionError(
            f"limits={limits!r} needs refine=True (the plain sweep does not look at joint "
            "limits: it would ignore them)",
            cli="--limits needs --refine",
        )
    if objective not in KINDS:
        raise ValueError(f"objective must be one of {KINDS}, got {objective!r}")
    if objective != "lexicographic" and not (refine or projected):
        raise OptionError(
            "an objective other than lexicographic needs refine=True or the "
            "projected-gradient resolver (the plain sweep keeps the mode-0 best)",
            cli=f"--objective {objective} needs --refine or --resolver projected-gradient "
            "(the plain sweep keeps the mode-0 best)",
        )
    if not 1 <= int(starts) <= MAX_STARTS:
        raise OptionError(
            f"starts = {starts}: need 1 to {MAX_STARTS} starts per tip",
            cli=f"--starts {starts}: at most {MAX_STARTS} starts per tip"
            if int(starts) > MAX_STARTS
            else f"--starts {starts}: expected an integer S >= 1 (starts per tip)",
        )
    if chunk is not None and int(chunk) < 1:
        raise OptionError(
            f"chunk = {chunk}: need at least 1 tip per chunk",
            cli=f"--chunk {chunk}: expected an integer >= 1 (tips per chunk)",
        )
    if projected:
        grid = GridSpec(grid.x, grid.y, grid.z, num_angles=1)
    else:
        require_arm_angle_ik(robot)
    resolver_job = ProjectedJob(int(starts), objective=objective) if projected else None
    refine_job = RefineJob.of(robot, limits, objective) if refine else None
    general = not projected and route_of(robot).kind.general
    if not projected and count_geometrically_reachable(robot, grid) == 0:
        s, r_in, r_out = reach_shell(robot)
        raise ValueError(
            f"no tip of the grid is within reach: the arm reaches distances "
            f"{r_in:.4g} to {r_out:.4g} m from the shoulder "
            f"({s[0]:.4g}, {s[1]:.4g}, {s[2]:.4g}) m"
        )
    per_tip = int(starts) if projected else grid.num_angles
    # the sweep's kernel (a custom kernel on an analytic arm: full arrays, the generic budget)
    kernel = Kernel.GENERIC if projected or (custom_kernel and not general) else None
    kernel = kernel or route_of(robot).kernel()
    route = (
        "projected-gradient"
        if projected
        else ("general-refine" if general else "refine")
        if refine
        else kernel.value
    )
    if chunk is None:
        if projected:
            chunk = PROJECTED_CHUNK
        else:
            # the chunk budgets: racjax.batch.grid (one table for racjax)
            budget = {
                Kernel.FAST: MAP_FAST_CHUNK_EVALUATIONS,
                Kernel.MULTISTART: MAP_GENERAL_CHUNK_EVALUATIONS,
            }
            chunk = tips_per_call(budget.get(kernel, MAP_CHUNK_EVALUATIONS), per_tip)
    chunk = int(chunk)
    tile = tile_shape(grid.shape, chunk)
    description = job_description(robot, grid, store_all, refine_job, resolver_job)
    layout = build_layout(robot, grid, store_all, description, command)
    return MapJob(
        robot=robot,
        grid=grid,
        out=out,
        store_all=bool(store_all),
        refine=refine_job,
        resolver=resolver_job,
        limits=limits,
        objective=objective,
        chunk=chunk,
        tile=tile,
        per_tip=per_tip,
        route=route,
        description=description,
        fingerprint=job_fingerprint(description),
        layout=layout,
        estimate=estimate(layout, grid, tile, per_tip, route),
    )


def estimate(
    layout: Layout, grid: GridSpec, tile: tuple[int, int, int], per_tip: int, route: str
) -> Estimate:
    """Sizes and run time of a job (see :class:`Estimate`)."""
    sizes = {a: len(layout.coords[a]) for a in layout.coords}
    per_tip_bytes = 0
    for v in layout.variables.values():
        cells = math.prod(sizes[d] for d in v["dims"][3:])
        per_tip_bytes += cells * np.dtype(v["dtype"]).itemsize
    n_tiles = num_tiles(grid.shape, tile)
    journal = grid.num_tips * per_tip_bytes + n_tiles * TILE_OVERHEAD
    # gzip + shuffle never grows a chunk by more than ~0.1 %; coordinates and attributes ~1 MB
    output = int(journal * 1.002) + 2**20
    seconds, text = evaluation_seconds(grid.num_tips, per_tip, route)
    return Estimate(journal, output, journal + output, seconds, text)


def evaluation_seconds(num_tips: int, per_tip: int, route: str) -> tuple[float, str]:
    """(seconds, the rate in words) of a job's evaluations at the rough :data:`RATES` (JIT
    compilation not included: :data:`COMPILE_SECONDS`)."""
    rate = RATES[route]
    if route in ("refine", "general-refine"):
        return num_tips / rate, f"~{rate:.0e} tips/s (refined resolver)"
    return num_tips * per_tip / rate, f"~{rate:.0e} evaluations/s ({route} route, one CPU core)"


def run_time_estimate(robot: Robot, grid: GridSpec) -> dict:
    """The run time of a plain ``racjax map`` of ``grid`` (arm-angle sweep, no --refine), as
    :func:`plan_map` estimates it, plus the first run's compilation (JSON-able).

    Keys: route ("fast", "generic" or "general"); seconds: the evaluations at :data:`RATES`,
    s; rate: that rate in words; compile_seconds: :data:`COMPILE_SECONDS` of the route, s (a
    first run with an empty compilation cache; a later run loads the compiled kernel in
    seconds); text: both in words. ValueError without an arm-angle IK.
    """
    require_arm_angle_ik(robot)
    route = route_of(robot).kernel().value
    seconds, rate = evaluation_seconds(grid.num_tips, grid.num_angles, route)
    compile_s = COMPILE_SECONDS[route]
    return {
        "route": route,
        "seconds": seconds,
        "rate": rate,
        "compile_seconds": compile_s,
        "text": f"{_duration(seconds)} after compiling, at {rate}; a first run compiles for "
        f"~{compile_s:.0f} s before that ({COMPILE_MEASURED})",
    }


def free_bytes(path: str) -> int | None:
    """Free bytes on the file system of ``path``'s directory (None if unknown)."""
    try:
        return shutil.disk_usage(os.path.dirname(os.path.abspath(path))).free
    except OSError:
        return None
