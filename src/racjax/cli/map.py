"""``racjax map``: evaluate the RAC measure over a grid of tips x arm angles into HDF5.

With only ``--out`` it maps the paper robot over the default workspace of
:func:`racjax.maps.spec.default_grid` (a cube of half-width l2 + l3 = 0.55 m around the shoulder,
23 points per axis, 36 arm angles: 438 012 evaluations). General four-joint arms without a
spherical shoulder (e.g. TALOS with ``--lock`` on its wrist) map through the general route
(:mod:`racjax.batch.general`; default box around the first active joint's origin, half-width
the reach). ``--resolver projected-gradient
--starts S`` maps robots without an arm-angle IK (:func:`racjax.resolve_redundancy` per tip).
"""

from __future__ import annotations

import argparse
import math
import re
import shlex

from .._config import enable_compilation_cache
from ..batch.grid import (
    MAP_CHUNK_EVALUATIONS,
    MAP_FAST_CHUNK_EVALUATIONS,
    MAP_GENERAL_CHUNK_EVALUATIONS,
)
from ..maps.distributed import ClusterStartError, DistributedUnavailable
from ..maps.job import DEFAULT_STARTS, PROJECTED_CHUNK, RESOLVERS, validate_output
from ..maps.mapfile import MapConflictError
from ..maps.runner import map_workspace
from ..maps.spec import (
    DEFAULT_ANGLES,
    DEFAULT_POINTS,
    MAX_ANGLES,
    GridSpec,
    default_grid,
    parse_axis,
)
from ..model.robot import Robot
from ..rac.objectives import KINDS
from ..util.files import OutputRefusedError
from .main import CliError
from .robot_options import add_robot_arguments

# let "--x -0.35:0.75:23" through (argparse otherwise takes "-0.35:..." for an option)
_NEGATIVE_VALUE = re.compile(r"^-(\d|\.\d)")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "map",
        help="map the RAC measure over a workspace grid into HDF5",
        description="Evaluate the RAC measure for every tip of an (x, y, z) grid times K arm "
        "angles and write the map to HDF5 (resumable: run the same command again after an "
        "interruption). Ranges are START:STOP:NUM (inclusive linspace, m) or one VALUE. "
        f"Defaults: paper robot; a cube of half-width l2 + l3 around the shoulder, "
        f"{DEFAULT_POINTS} points per axis; {DEFAULT_ANGLES} arm angles.",
    )
    add_robot_arguments(p)
    for axis in "xyz":
        p.add_argument(
            f"--{axis}",
            metavar="START:STOP:NUM",
            help=f"tip {axis} range, m (default: around the shoulder)",
        )
    p.add_argument(
        "--angles",
        default=str(DEFAULT_ANGLES),
        metavar="K",
        help=f"number of arm angles 2 pi k / K (default {DEFAULT_ANGLES})",
    )
    p.add_argument(
        "--store-all", action="store_true", help="also store measure (x, y, z, arm_angle, mode)"
    )
    p.add_argument(
        "--chunk",
        default=None,
        metavar="N",
        help=f"tips per chunk; default {MAP_FAST_CHUNK_EVALUATIONS} / K on the fast kernel, "
        f"{MAP_CHUNK_EVALUATIONS} / K on the generic route, {MAP_GENERAL_CHUNK_EVALUATIONS} / K "
        f"for a general arm (numerical IK), {PROJECTED_CHUNK} with --resolver "
        "projected-gradient; --refine keeps its route's default",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary line")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace whatever map or unfinished job is at --out (the old map "
        "stays until the new one is complete)",
    )
    p.add_argument("--out", required=True, metavar="FILE.h5", help="output map")
    p.add_argument(
        "--refine",
        action="store_true",
        help="refine best / worst by Newton steps on the arm angle "
        "(racjax.best_arm_angle) and add the second robustness peak",
    )
    p.add_argument(
        "--limits",
        default=None,
        choices=("urdf", "human"),
        help="with --refine: joint limits (URDF <limit> tags or the human-like "
        "preset of the paper robot); adds best_feasible_* fields",
    )
    p.add_argument(
        "--resolver",
        default="arm-angle",
        choices=RESOLVERS,
        help="arm-angle (default: sweep of K arm angles; needs an arm-angle IK) or "
        "projected-gradient (racjax.resolve_redundancy from --starts seeded "
        "starts per tip; any redundant chain; needs --x, --y and --z; "
        f"default chunk {PROJECTED_CHUNK} tips)",
    )
    p.add_argument(
        "--objective",
        default="lexicographic",
        choices=KINDS,
        help="with --refine or --resolver projected-gradient, for m > 1 passive "
        "joints: lexicographic (default: lowest natural frequency first), "
        "weighted (sum of the modes' measures) or min (the least robust mode)",
    )
    p.add_argument(
        "--starts",
        default=str(DEFAULT_STARTS),
        metavar="S",
        help=f"with --resolver projected-gradient: starts per tip (default {DEFAULT_STARTS})",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers",
        default=None,
        metavar="N",
        help="compute the chunks on N local worker processes (a Dask LocalCluster, one "
        "thread each; needs racjax[distributed]); the map is the same as without",
    )
    where.add_argument(
        "--scheduler",
        default=None,
        metavar="tcp://HOST:PORT",
        help="compute the chunks on the workers of this running Dask scheduler (racjax "
        "installed on them); this process writes the file",
    )
    if hasattr(p, "_negative_number_matcher"):
        p._negative_number_matcher = _NEGATIVE_VALUE
    p.set_defaults(func=run)


def parse_lock(items: list[str]) -> dict[str, float]:
    """``["head=0.3", "wrist"]`` -> ``{"head": 0.3, "wrist": 0.0}``; CliError on bad syntax."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            number = float(value) if sep else 0.0
        except ValueError:
            number = math.nan
        if not name or not math.isfinite(number):
            raise CliError(f"--lock {item!r}: expected NAME or NAME=VALUE with a finite number")
        if name in out:
            raise CliError(f"--lock: joint {name!r} given twice")
        out[name] = number
    return out


def parse_passive(items: list[str]) -> dict[str, tuple[float, ...]]:
    """``["waist=3e4,2"]`` -> ``{"waist": (3e4, 2.0)}``; CliError on bad syntax or numbers."""
    out: dict[str, tuple[float, ...]] = {}
    for item in items:
        name, sep, values = item.partition("=")
        try:
            numbers = tuple(float(v) for v in values.split(","))
        except ValueError:
            numbers = ()
        if (
            not sep
            or not name
            or len(numbers) not in (2, 3)
            or not all(math.isfinite(v) for v in numbers)
        ):
            raise CliError(f"--passive {item!r}: expected NAME=KP,KV[,REST] with finite numbers")
        if name in out:
            raise CliError(f"--passive: joint {name!r} given twice")
        out[name] = numbers
    return out


def load_robot(
    spec: str,
    passive: list[str],
    tip: str | None,
    lock: list[str] | None = None,
    base: str | None = None,
    elbow: str | None = None,
) -> Robot:
    """The robot of ``--robot/--passive/--tip/--lock/--base/--elbow`` (CliError on a bad file
    or parameters)."""
    from ..model.load import load_robot_file
    from ..model.urdf import paper_config, paper_robot, parse_urdf

    params = parse_passive(passive)
    locked = parse_lock(lock or [])
    try:
        if spec == "paper":
            if not params and tip is None and not locked and base is None and elbow is None:
                return paper_robot()
            from importlib import resources

            cfg = paper_config()
            text = (resources.files("racjax") / "data" / cfg["urdf"]).read_text()
            return parse_urdf(
                text,
                passive=params or cfg["passive"],
                tip=tip or cfg["tip"],
                gravity=cfg["gravity"],
                source="paper_robot.urdf",
                locked=locked or None,
                base=base,
                elbow=elbow,
            )
        return load_robot_file(
            spec,
            passive=params or None,
            tip=tip or "tip",
            locked=locked or None,
            base=base,
            elbow=elbow,
        )
    except ValueError as exc:
        raise CliError(str(exc).splitlines()[0]) from None


def grid_from_args(robot: Robot, args: argparse.Namespace) -> GridSpec:
    try:
        angles = int(args.angles)
    except ValueError:
        raise CliError(f"--angles {args.angles!r}: expected an integer K >= 1") from None
    if angles < 1:
        raise CliError(f"--angles {angles}: need at least 1 arm angle")
    if angles > MAX_ANGLES:
        raise CliError(f"--angles {angles}: at most {MAX_ANGLES} arm angles per tip")
    base = None
    if getattr(args, "resolver", "arm-angle") == "projected-gradient":
        missing = [f"--{a}" for a in "xyz" if getattr(args, a) is None]
        if missing:  # the default box is built around the shoulder of an arm-angle arm
            raise CliError(
                f"--resolver projected-gradient needs explicit tip ranges "
                f"(missing {', '.join(missing)})"
            )
        angles = 1  # no arm-angle coordinate
    elif any(getattr(args, a) is None for a in "xyz"):
        try:  # around the arm-angle shoulder (a robot without one: plan_map's own error)
            base = default_grid(robot, num_angles=angles)
        except ValueError as exc:
            raise CliError(str(exc).splitlines()[0]) from None
    try:
        axes = {
            a: parse_axis(getattr(args, a), f"--{a}")
            if getattr(args, a) is not None
            else getattr(base, a)
            for a in "xyz"
        }
    except ValueError as exc:
        raise CliError(str(exc)) from None
    return GridSpec(**axes, num_angles=angles)


def check_output(out: str) -> str:
    """``--out`` checked before any work (empty, a directory, missing or read-only folder)."""
    try:
        return validate_output(out)
    except ValueError as exc:
        raise CliError(str(exc).replace("output path", "--out", 1)) from None


def canonical_command(args: argparse.Namespace, grid: GridSpec) -> str:
    """The explicit command line that reproduces this job (defaults filled in)."""
    words = ["racjax", "map", "--robot", args.robot]
    for item in args.passive:
        words += ["--passive", item]
    if args.tip:
        words += ["--tip", args.tip]
    for item in getattr(args, "lock", []):
        words += ["--lock", item]
    if getattr(args, "base", None):
        words += ["--base", args.base]
    if getattr(args, "elbow", None):
        words += ["--elbow", args.elbow]
    for a in "xyz":
        words.append(f"--{a}={getattr(grid, a).text()}")
    projected = getattr(args, "resolver", "arm-angle") == "projected-gradient"
    if projected:
        words += ["--resolver", "projected-gradient", "--starts", str(args.starts)]
    else:
        words += ["--angles", str(grid.num_angles)]
    words += [
        flag
        for flag, on in (
            ("--store-all", args.store_all),
            ("--quiet", args.quiet),
            ("--overwrite", args.overwrite),
        )
        if on
    ]
    if args.chunk is not None:
        words += ["--chunk", str(args.chunk)]
    if getattr(args, "refine", False):
        words.append("--refine")
    if getattr(args, "limits", None):
        words += ["--limits", args.limits]
    if getattr(args, "objective", "lexicographic") != "lexicographic":
        words += ["--objective", args.objective]
    return shlex.join(words + ["--out", args.out])


def _positive_int(text: str, message: str) -> int:
    """int(text) when it is an integer >= 1, else CliError(message)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise CliError(message)
    return value


def distribution_from_args(args: argparse.Namespace) -> tuple[int | None, str | None]:
    """``--workers N`` / ``--scheduler ADDRESS`` parsed (CliError: not a count >= 1, not an
    address); whether dask.distributed is installed, map_workspace checks."""
    workers = getattr(args, "workers", None)
    scheduler = getattr(args, "scheduler", None)
    if workers is not None:
        workers = _positive_int(workers, f"--workers {workers!r}: expected an integer N >= 1")
    if scheduler is not None and not re.match(r"^[a-z][a-z0-9+.-]*://\S+$", scheduler):
        raise CliError(f"--scheduler {scheduler!r}: expected an address like tcp://HOST:PORT")
    return workers, scheduler


def run(args: argparse.Namespace) -> int:
    """Parse the options, map (the job is validated once, by racjax.maps.job.plan_map, whose
    errors are reported here in CLI terms), report."""
    check_output(args.out)  # plan_map's rule, applied first: before the robot is even read
    enable_compilation_cache()  # before anything compiles
    chunk = (
        None
        if args.chunk is None
        else _positive_int(
            args.chunk, f"--chunk {args.chunk!r}: expected an integer >= 1 (tips per chunk)"
        )
    )
    workers, scheduler = distribution_from_args(args)
    robot = load_robot(
        args.robot, args.passive, args.tip, args.lock, args.base, getattr(args, "elbow", None)
    )
    starts = _positive_int(
        args.starts, f"--starts {args.starts!r}: expected an integer S >= 1 (starts per tip)"
    )
    grid = grid_from_args(robot, args)
    try:
        report = map_workspace(
            robot,
            grid,
            args.out,
            store_all=args.store_all,
            chunk=chunk,
            overwrite=args.overwrite,
            progress=not args.quiet,
            command=canonical_command(args, grid),
            refine=args.refine,
            limits=args.limits,
            resolver=args.resolver,
            starts=starts,
            objective=args.objective,
            workers=workers,
            scheduler=scheduler,
        )
    except MapConflictError as exc:
        raise CliError(
            f"{exc.subject}; use --overwrite to replace it, or choose another --out"
        ) from None
    except OutputRefusedError as exc:  # a link, FIFO or foreign file at --out
        advice = "use --overwrite to replace it, or " if exc.fixable else ""
        raise CliError(f"{exc.subject}; {advice}choose another --out") from None
    except ClusterStartError as exc:  # --workers: the local Dask cluster did not start
        raise CliError(str(exc).splitlines()[0]) from None
    except DistributedUnavailable as exc:  # --workers / --scheduler without dask.distributed
        raise CliError(str(exc)) from None
    except ValueError as exc:  # plan_map's refusals (OptionError: in CLI terms), MapFileError
        raise CliError(str(exc).splitlines()[0]) from None
    except OSError as exc:  # cannot create or write the files (finished tiles are kept)
        raise CliError(f"--out {args.out}: {exc}".splitlines()[0]) from None
    if not args.quiet:
        print(report.message)
    return 0
