"""The grid of a workspace map: tip axes, arm angles, the default box, tiles, sane bounds.

:class:`GridSpec` is the grid: inclusive linspaces of tip positions (m, world frame) and K
arm angles ``psi_k = 2 pi k / K`` (rad, ``[0, 2 pi)``; psi = 0 puts the elbow lowest, the
convention of :mod:`racjax.ik.arm_angle`). A job cuts the grid into tiles of whole z columns
(:func:`tile_shape`, :func:`tiles`), one kernel call and one journal entry each.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from ..ik.arm_angle import arm_lengths, shoulder_frame
from ..model.errors import OptionError
from ..model.robot import Robot
from ..model.structure import find_arm_structure, find_general_arm

#: default grid: points per axis over the shoulder-centred box of half-width l2 + l3
DEFAULT_POINTS = 23
DEFAULT_ANGLES = 36
#: sane bounds of a job: tips of the grid and arm angles per tip (refused above them, before
#: anything is allocated or written; 1e9 tips are ~100 GB of summary fields alone)
MAX_TIPS = 10**9
MAX_ANGLES = 100_000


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

    ``name`` starts every error message (the CLI passes its option, e.g. ``"--x"``). Raises
    ValueError for non-numbers, NaN/inf, NUM < 1, START > STOP, START == STOP with NUM > 1,
    START != STOP with NUM = 1, and NUM > :data:`MAX_TIPS`.
    """
    parts = text.split(":")
    if len(parts) == 1:
        parts = [parts[0], parts[0], "1"]
    what = f"{name} {text!r}"
    if len(parts) != 3:
        raise ValueError(f"{what}: expected START:STOP:NUM or a single VALUE")
    try:
        start, stop = float(parts[0]), float(parts[1])
    except ValueError:
        raise ValueError(f"{what}: START and STOP must be numbers (m)") from None
    try:
        num = int(parts[2])
    except ValueError:
        raise ValueError(f"{what}: NUM must be an integer") from None
    if not (math.isfinite(start) and math.isfinite(stop)):
        raise ValueError(f"{what}: START and STOP must be finite")
    if num < 1:
        raise ValueError(f"{what}: NUM must be >= 1 (the range is empty)")
    if num > MAX_TIPS:
        raise ValueError(f"{what}: NUM must be <= {MAX_TIPS:.0e} points")
    if start > stop:
        raise ValueError(f"{what}: START > STOP; write the range ascending")
    if num > 1 and start == stop:
        raise ValueError(f"{what}: START == STOP with NUM > 1 repeats one point")
    if num == 1 and start != stop:
        raise ValueError(f"{what}: NUM = 1 needs START == STOP (or write one VALUE)")
    return Axis(start, stop, num)


@dataclass(frozen=True)
class GridSpec:
    """Tip grid x, y, z (m, world frame) times ``num_angles`` arm angles in [0, 2 pi).

    ValueError unless 1 <= num_angles <= :data:`MAX_ANGLES` and every axis has >= 1 point.
    """

    x: Axis
    y: Axis
    z: Axis
    num_angles: int

    def __post_init__(self):
        if not 1 <= int(self.num_angles) <= MAX_ANGLES:
            raise ValueError(
                f"num_angles = {self.num_angles}: need 1 to {MAX_ANGLES} arm angles per tip"
            )
        for a in "xyz":
            if int(getattr(self, a).num) < 1:
                raise ValueError(f"axis {a}: needs at least 1 point")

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


def is_general_arm(robot: Robot) -> bool:
    """True where the robot maps through the general route (:mod:`racjax.batch.general`): no
    spherical shoulder (``robot.arm_joints`` not set) but four active joints and an elbow."""
    from ..batch.grid import resolve_method

    try:
        return resolve_method(robot, "auto") == "general"
    except ValueError:
        return False


def general_reach(robot: Robot) -> float:
    """Reach of a general four-joint arm, m: an upper bound of |tip - s| (s: the shoulder point,
    :func:`racjax.ik.general.shoulder_point`) over every configuration of the active joints.

    The sum of the link lengths from the first active joint to the tip (the joint origins and
    the tip offset), plus the largest finite travel of each prismatic joint after it; a
    prismatic joint without finite limits gets 1 m (its reach is unbounded)."""
    active, _ = general_arm_joints_or_raise(robot)
    first = active[0]
    origins = np.asarray(robot.origin_xyz)[first + 1 :]
    reach = float(np.sum(np.linalg.norm(origins, axis=-1)))
    reach += float(np.linalg.norm(np.asarray(robot.tip_xyz)))
    lower, upper = np.asarray(robot.lower), np.asarray(robot.upper)
    for i in range(first, robot.num_joints):
        if robot.prismatic[i]:
            travel = max(abs(lower[i]), abs(upper[i]))
            reach += travel if np.isfinite(travel) else 1.0
    return reach


def general_arm_joints_or_raise(robot: Robot) -> tuple[tuple[int, ...], int]:
    found = find_general_arm(robot)
    if isinstance(found, str):
        raise ValueError(f"robot {robot.name!r} has no arm-angle IK: {found}")
    return found


def general_shoulder_point(robot: Robot) -> np.ndarray:
    """(3,) the general arm's shoulder point s, m, in NumPy (no compilation): the first active
    joint's frame origin with the joints before it at rest (the passive ones at equilibrium,
    the others at 0), as :func:`racjax.ik.general.shoulder_point`."""
    active, _ = general_arm_joints_or_raise(robot)
    q = np.zeros(robot.num_joints)
    q[list(robot.passive_index)] = np.asarray(robot.equilibrium)
    xyz, rot = np.asarray(robot.origin_xyz, np.float64), np.asarray(robot.origin_rot, np.float64)
    axes = np.asarray(robot.axis, np.float64)
    R, p = np.eye(3), np.zeros(3)
    for i in range(active[0] + 1):
        p = p + R @ xyz[i]
        R = R @ rot[i]
        if i == active[0]:
            break
        if robot.prismatic[i]:
            p = p + R @ (axes[i] * q[i])
        else:  # Rodrigues: rotation by q_i about the unit axis
            k = axes[i] / np.linalg.norm(axes[i])
            K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            R = R @ (np.eye(3) + np.sin(q[i]) * K + (1 - np.cos(q[i])) * (K @ K))
    return p


def reach_shell(robot: Robot) -> tuple[np.ndarray, float, float]:
    """(shoulder point (3,) m, inner radius m, outer radius m) of the tips the arm can reach:
    the analytic arm's |l2 - l3| .. l2 + l3 about its shoulder, or 0 .. :func:`general_reach`
    about the general arm's shoulder point."""
    if is_general_arm(robot):
        s = general_shoulder_point(robot)
        return s, 0.0, general_reach(robot)
    s = np.asarray(shoulder_frame(robot)[0], np.float64)
    l2, l3 = (float(v) for v in arm_lengths(robot))
    return s, abs(l2 - l3), l2 + l3


def default_grid(
    robot: Robot, points: int = DEFAULT_POINTS, num_angles: int = DEFAULT_ANGLES
) -> GridSpec:
    """Cube centred on the shoulder with half-width the reach, ``points`` per axis.

    Analytic arms: shoulder frame origin, reach l2 + l3; for the paper robot (shoulder
    (0.2, 0, 0) m, reach 0.55 m): x -0.35..0.75, y and z -0.55..0.55, 23 points (0.05 m
    spacing, containing the paper's r_d = (0.2, 0.4, -0.2)). General four-joint arms
    (:func:`is_general_arm`): the first active joint's origin and :func:`general_reach`.
    Robots without an arm-angle IK have no shoulder to centre it on
    (:func:`require_arm_angle_ik`'s error).
    """
    require_arm_angle_ik(robot)
    s, _, reach = reach_shell(robot)
    x, y, z = (Axis(round(float(c) - reach, 9), round(float(c) + reach, 9), points) for c in s)
    return GridSpec(x, y, z, num_angles=num_angles)


def arm_angle_ik_problem(robot: Robot) -> str | None:
    """Why the robot has no arm-angle IK (e.g. "robot 'x' has no arm-angle IK (the chain has 7
    active joints; ...)"), or None when it has one: a spherical shoulder and elbow
    (``robot.arm_joints``) or a general four-joint arm (:func:`is_general_arm`)."""
    if len(robot.arm_joints) == 4 or is_general_arm(robot):
        return None
    why = find_arm_structure(robot)
    why = why if isinstance(why, str) else "arm_joints not set (load with arm='auto')"
    general = find_general_arm(robot)
    if isinstance(general, str):
        why = f"{why}; no general four-joint arm either: {general}"
    return f"robot {robot.name!r} has no arm-angle IK ({why})"


def require_arm_angle_ik(robot: Robot) -> None:
    """:class:`racjax.model.errors.OptionError` (a ValueError saying why, and what to use
    instead, in library and in CLI terms) unless the robot has an arm-angle IK."""
    problem = arm_angle_ik_problem(robot)
    if problem is not None:
        raise OptionError(
            f"{problem}; arm-angle maps need one. For a general redundant chain use the "
            "projected-gradient resolver (racjax.resolve_redundancy; "
            "map_workspace(resolver='projected-gradient') with an explicit grid)",
            cli=f"{problem}; arm-angle maps need one. For a general redundant chain use "
            "--resolver projected-gradient --starts S with explicit --x/--y/--z",
        )


def count_geometrically_reachable(robot: Robot, grid: GridSpec) -> int:
    """Tips with r_in < |r - s| < r_out (:func:`reach_shell`: |l2 - l3| and l2 + l3 about the
    shoulder of an analytic arm), without visiting every tip.

    The longest axis is searched (sorted squared offsets from the shoulder, ``searchsorted``)
    for every point of the other two, so the work is O(n_a n_b log n_c) with n_c the largest
    axis: about 1e6 searches for a 1000^3 grid, 1e8 for a 10000^3 grid (seconds).
    """
    s, r_in, r_out = reach_shell(robot)
    lo2, hi2 = r_in**2, r_out**2
    axes = [grid.x.values(), grid.y.values(), grid.z.values()]
    c = int(np.argmax([len(v) for v in axes]))
    a, b = (k for k in range(3) if k != c)
    d = axes[c] - s[c]
    halves = [np.sort(d[d >= 0] ** 2), np.sort(d[d < 0] ** 2)]
    da2 = (axes[a] - s[a]) ** 2
    db2 = (axes[b] - s[b]) ** 2
    count = 0
    step = max(1, 2**20 // len(db2))  # ~1e6 searches per block
    for start in range(0, len(da2), step):
        r2 = (da2[start : start + step, None] + db2[None, :]).ravel()
        for t2 in halves:  # count t2 with lo2 - r2 < t2 < hi2 - r2
            count += int(
                np.sum(
                    np.searchsorted(t2, hi2 - r2, "left") - np.searchsorted(t2, lo2 - r2, "right")
                )
            )
    return count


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


def num_tiles(shape: tuple[int, int, int], tile: tuple[int, int, int]) -> int:
    """len(tiles(shape, tile)), without listing them."""
    return math.prod(-(-n // c) for n, c in zip(shape, tile))


def tile_size(sl: tuple[slice, ...]) -> int:
    """Tips of one tile."""
    return int(np.prod([s.stop - s.start for s in sl]))


def tile_tips(grid: GridSpec, sl: tuple[slice, ...]) -> np.ndarray:
    """(T, 3) tips of one tile, C order over (x, y, z), m."""
    xs, ys, zs = (ax.values()[s] for ax, s in zip((grid.x, grid.y, grid.z), sl))
    return np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)
