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
from typing import NamedTuple

import numpy as np

from ..batch.route import route_of
from ..ik.arm_angle import arm_lengths, shoulder_frame
from ..model.errors import OptionError
from ..model.robot import Robot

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


def general_reach(robot: Robot) -> float:
    """Reach of a general four-joint arm, m: an upper bound of |tip - s| (s: the shoulder point,
    :func:`racjax.ik.general.shoulder_point`) over every configuration of the active joints.

    The sum of the link lengths from the first active joint to the tip (the joint origins and
    the tip offset), plus the largest finite travel of each prismatic joint after it; a
    prismatic joint without finite limits gets 1 m (its reach is unbounded)."""
    active, _ = route_of(robot).general_joints()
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


def general_shoulder_point(robot: Robot) -> np.ndarray:
    """(3,) the general arm's shoulder point s, m, in NumPy (no compilation): the first active
    joint's frame origin with the joints before it at rest (the passive ones at equilibrium,
    the others at 0), as :func:`racjax.ik.general.shoulder_point`."""
    active, _ = route_of(robot).general_joints()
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


#: a general arm's reach by sampling (:func:`sampled_reach`): random configurations of the four
#: active joints (fixed seed), starts and steps of the local refinement of each extreme, and the
#: safety margin added outside every bound (a fraction of the outer radius)
REACH_SAMPLES = 2**14
REACH_SEED = 0
REACH_REFINE_STARTS = 8
REACH_REFINE_STEPS = 200
REACH_MARGIN = 0.02
#: travel sampled for a prismatic active joint without finite limits, m (as :func:`general_reach`)
UNLIMITED_TRAVEL = 1.0


class SampledReach(NamedTuple):
    """A general arm's reachable tips, sampled (:func:`sampled_reach`); m, world frame.

    shoulder: (3,) the shoulder point s (:func:`general_shoulder_point`); r_in, r_out: the
    smallest and largest |tip - s| found, widened by the margin (r_in >= 0); lower, upper: (3,)
    corners of the bounding box of the tips found, widened by the margin and rounded outwards
    to 1 mm; samples: configurations sampled; margin: the margin, m; configurations: (S, 4)
    the sampled active joints (rad; m if prismatic); tips: (S, 3) their tips, m.
    """

    shoulder: np.ndarray
    r_in: float
    r_out: float
    lower: np.ndarray
    upper: np.ndarray
    samples: int
    margin: float
    configurations: np.ndarray
    tips: np.ndarray


def general_tips(robot: Robot, q_active: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tip positions and tip Jacobians of a general arm in NumPy (no compilation).

    q_active: (S, 4) the active joints (rad; m for a prismatic joint), the passive joints at
    their equilibrium. Returns tips (S, 3), m, world frame, and J (S, 3, 4) = d tip / d q_active
    (m/rad; 1 for a prismatic joint). The same kinematics as
    :func:`racjax.rbd.kinematics.forward_kinematics`, batched over S.
    """
    active, _ = route_of(robot).general_joints()
    leaves = robot.numpy()
    q_active = np.asarray(q_active, np.float64).reshape(-1, 4)
    S = q_active.shape[0]
    q = np.zeros((S, robot.num_joints))
    q[:, list(robot.passive_index)] = leaves["equilibrium"]
    q[:, list(active)] = q_active
    xyz, rot, axes = leaves["origin_xyz"], leaves["origin_rot"], leaves["axis"]
    R = np.broadcast_to(np.eye(3), (S, 3, 3))
    p = np.zeros((S, 3))
    frames = {}
    for i in range(robot.num_joints):
        p = p + R @ xyz[i]
        R = R @ rot[i]
        a = R @ axes[i]  # (S, 3) the joint axis in the world
        if i in active:
            frames[i] = (p, a)
        if robot.prismatic[i]:
            p = p + a * q[:, i, None]
        else:  # Rodrigues, as racjax.rbd.kinematics.axis_angle_matrix
            x, y, z = axes[i]
            K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
            c, sn = np.cos(q[:, i])[:, None, None], np.sin(q[:, i])[:, None, None]
            R = R @ (c * np.eye(3) + sn * K + (1.0 - c) * np.outer(axes[i], axes[i]))
    tip = p + R @ leaves["tip_xyz"]
    J = np.empty((S, 3, 4))
    for col, i in enumerate(active):
        pi, a = frames[i]
        J[:, :, col] = a if robot.prismatic[i] else np.cross(a, tip - pi)
    return tip, J


def _active_ranges(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """(4,) lower and upper bounds of the sampled active joints: a full turn [-pi, pi] for a
    revolute joint (maps ignore joint limits unless --limits asks for them), the finite URDF
    limits of a prismatic joint (+-:data:`UNLIMITED_TRAVEL` m where unlimited)."""
    active, _ = route_of(robot).general_joints()
    lower, upper = np.asarray(robot.lower), np.asarray(robot.upper)
    lo, hi = np.full(4, -np.pi), np.full(4, np.pi)
    for k, i in enumerate(active):
        if robot.prismatic[i]:
            lo[k] = lower[i] if np.isfinite(lower[i]) else -UNLIMITED_TRAVEL
            hi[k] = upper[i] if np.isfinite(upper[i]) else UNLIMITED_TRAVEL
    return lo, hi


def _sliding(robot: Robot) -> np.ndarray:
    """(4,) True for the prismatic active joints."""
    return np.array([robot.prismatic[i] for i in route_of(robot).general_joints()[0]])


_REACH_CACHE: dict = {}


def sampled_reach(
    robot: Robot, samples: int = REACH_SAMPLES, seed: int = REACH_SEED
) -> SampledReach:
    """A general arm's reach, by sampling its forward kinematics in NumPy (no compilation).

    ``samples`` random configurations of the active joints (uniform over
    :func:`_active_ranges`: full turns, as maps ignore joint limits by default; generator
    ``numpy.random.default_rng(seed)``, so the result is deterministic), the passive joints at
    equilibrium; each of the eight extremes (min and max tip x, y, z, min and max |tip - s|)
    is then refined by :data:`REACH_REFINE_STEPS` steps of normalised gradient ascent (analytic
    Jacobian, step grown x1.5 on success, halved on failure) from the
    :data:`REACH_REFINE_STARTS` best samples. Every bound is widened by the margin
    :data:`REACH_MARGIN` r_out (about 16 mm for a 0.8 m arm), so tips the sampling missed by
    less than that stay inside. About 0.1 s; results are cached per robot.
    """
    leaves = robot.numpy()
    key = (
        robot.joint_names,
        robot.prismatic,
        robot.passive_index,
        robot.elbow_joint,
        int(samples),
        int(seed),
    ) + tuple(
        leaves[f].tobytes()
        for f in ("origin_xyz", "origin_rot", "axis", "tip_xyz", "equilibrium", "lower", "upper")
    )
    if key in _REACH_CACHE:
        return _REACH_CACHE[key]
    s = general_shoulder_point(robot)
    lo, hi = _active_ranges(robot)
    rng = np.random.default_rng(seed)
    q = lo + (hi - lo) * rng.random((int(samples), 4))
    tips, _ = general_tips(robot, q)
    # objectives d . tip + c |tip - s|^2, to maximise: -x, +x, -y, +y, -z, +z, -r, +r
    d = np.zeros((8, 3))
    d[np.arange(6), np.repeat(np.arange(3), 2)] = np.tile([-1.0, 1.0], 3)
    c = np.array([0, 0, 0, 0, 0, 0, -1.0, 1.0])

    def objective(t, dd, cc):
        return t @ dd if cc == 0 else cc * np.sum((t - s) ** 2, axis=-1)

    n = REACH_REFINE_STARTS
    starts = [q[np.argsort(-objective(tips, d[k], c[k]))[:n]] for k in range(8)]
    x = np.concatenate(starts)  # (8 n, 4)
    dd, cc = np.repeat(d, n, axis=0), np.repeat(c, n)

    def value_and_grad(x):
        t, J = general_tips(robot, x)
        f = np.sum(t * dd, -1) + cc * np.sum((t - s) ** 2, -1)
        g = np.einsum("sij,si->sj", J, dd + 2.0 * cc[:, None] * (t - s))
        return t, f, g

    t, f, g = value_and_grad(x)
    alpha = np.full(len(x), 0.2)
    sliding = _sliding(robot)
    for _ in range(REACH_REFINE_STEPS):
        step = alpha[:, None] * g / np.maximum(np.linalg.norm(g, axis=1), 1e-300)[:, None]
        xn = np.where(sliding, np.clip(x + step, lo, hi), x + step)  # revolute: periodic
        tn, fn, gn = value_and_grad(xn)
        better = fn > f
        x = np.where(better[:, None], xn, x)
        t = np.where(better[:, None], tn, t)
        f, g = np.where(better, fn, f), np.where(better[:, None], gn, g)
        alpha = np.where(better, 1.5 * alpha, 0.5 * alpha)
    found = np.concatenate([tips, t])
    r = np.linalg.norm(found - s, axis=1)
    margin = REACH_MARGIN * float(r.max())
    reach = SampledReach(
        shoulder=s,
        r_in=max(0.0, float(r.min()) - margin),
        r_out=float(r.max()) + margin,
        lower=np.floor((found.min(axis=0) - margin) * 1e3) / 1e3,
        upper=np.ceil((found.max(axis=0) + margin) * 1e3) / 1e3,
        samples=int(samples),
        margin=margin,
        configurations=q,
        tips=tips,
    )
    if len(_REACH_CACHE) > 64:
        _REACH_CACHE.clear()
    _REACH_CACHE[key] = reach
    return reach


def reach_shell(robot: Robot) -> tuple[np.ndarray, float, float]:
    """(shoulder point (3,) m, inner radius m, outer radius m) of the tips the arm can reach:
    the analytic arm's |l2 - l3| .. l2 + l3 about its shoulder, or the general arm's sampled
    r_in .. r_out about its shoulder point (:func:`sampled_reach`, margin included)."""
    if route_of(robot).kind.general:
        reach = sampled_reach(robot)
        return reach.shoulder, reach.r_in, reach.r_out
    s = np.asarray(shoulder_frame(robot)[0], np.float64)
    l2, l3 = (float(v) for v in arm_lengths(robot))
    return s, abs(l2 - l3), l2 + l3


def default_grid(
    robot: Robot, points: int = DEFAULT_POINTS, num_angles: int = DEFAULT_ANGLES
) -> GridSpec:
    """The default map box, ``points`` per axis.

    Analytic arms: the cube centred on the shoulder frame origin with half-width the reach
    l2 + l3; for the paper robot (shoulder (0.2, 0, 0) m, reach 0.55 m): x -0.35..0.75, y and
    z -0.55..0.55, 23 points (0.05 m spacing, containing the paper's r_d = (0.2, 0.4, -0.2)).
    General four-joint arms (their route, :func:`racjax.batch.route.route_of`): the bounding
    box of the tips the arm reaches (:func:`sampled_reach`: sampled forward kinematics, margin
    included, rounded outwards to 1 mm), so that its corners are not mostly out of reach.
    Robots without an arm-angle IK have no shoulder to centre it on
    (:func:`require_arm_angle_ik`'s error).
    """
    require_arm_angle_ik(robot)
    if route_of(robot).kind.general:
        box = sampled_reach(robot)
        x, y, z = (Axis(float(a), float(b), points) for a, b in zip(box.lower, box.upper))
        return GridSpec(x, y, z, num_angles=num_angles)
    s, _, reach = reach_shell(robot)
    x, y, z = (Axis(round(float(c) - reach, 9), round(float(c) + reach, 9), points) for c in s)
    return GridSpec(x, y, z, num_angles=num_angles)


def arm_angle_ik_problem(robot: Robot) -> str | None:
    """Why the robot has no arm-angle IK (e.g. "robot 'x' has no arm-angle IK (the chain has 7
    active joints; ...)"), or None when it has one: a spherical shoulder and elbow
    (``robot.arm_joints``) or a general four-joint arm
    (:attr:`racjax.batch.route.Route.problem`)."""
    return route_of(robot).problem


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
    shoulder of an analytic arm, the sampled shell of a general arm), without visiting every
    tip.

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


#: :func:`sampled_reachable_fraction`: tips tested, starts per tip (the sampled configurations
#: whose tips are nearest), Levenberg-Marquardt steps, and the tip tolerance of a reached tip, m
REACH_TEST_TIPS = 256
REACH_TEST_STARTS = 8
REACH_TEST_STEPS = 40
REACH_TEST_TOL = 1e-9


def sampled_reachable_fraction(
    robot: Robot, grid: GridSpec, tips: int = REACH_TEST_TIPS, seed: int = REACH_SEED
) -> tuple[int, int]:
    """(reached, tested): how many of ``tested`` tips of a general arm's grid its active
    joints reach, in NumPy (no compilation; about 0.5 s).

    ``tips`` grid points drawn with ``numpy.random.default_rng(seed)`` (every point when the
    grid has no more); for each, :data:`REACH_TEST_STEPS` Levenberg-Marquardt steps
    ``(J^T J + (|r|^2 + 1e-12) I) dq = -J^T r`` on the position equations tip(q) = r (no arm
    angle, no joint limits: what the map's route can reach at some arm angle) from the
    :data:`REACH_TEST_STARTS` sampled configurations of :func:`sampled_reach` whose tips are
    nearest; reached: |tip(q) - r| <= :data:`REACH_TEST_TOL` m from some start. An estimate: a
    tip missed by every start counts as unreachable (on TALOS, TIAGo, PR2, Alex and G1 the
    map's own route found exactly the tips a 32-start version of this test reached;
    docs/robots.md).
    """
    reach = sampled_reach(robot)
    axes = [grid.x.values(), grid.y.values(), grid.z.values()]
    if grid.num_tips <= tips:
        points = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    else:
        flat = np.random.default_rng(seed).choice(grid.num_tips, int(tips), replace=False)
        i, j, k = np.unravel_index(flat, grid.shape)
        points = np.stack([axes[0][i], axes[1][j], axes[2][k]], -1)
    n = REACH_TEST_STARTS
    d2 = np.sum((points[:, None, :] - reach.tips[None, :, :]) ** 2, -1)  # (T, S)
    near = np.argpartition(d2, n - 1, axis=1)[:, :n]
    q = reach.configurations[near].reshape(-1, 4)
    target = np.repeat(points, n, axis=0)
    lo, hi = _active_ranges(robot)
    sliding = _sliding(robot)
    for _ in range(REACH_TEST_STEPS):
        t, J = general_tips(robot, q)
        r = t - target
        mu = np.sum(r * r, -1) + 1e-12  # J^T J (4 x 4) has rank <= 3: mu > 0 always
        A = np.einsum("sij,sik->sjk", J, J) + mu[:, None, None] * np.eye(4)
        dq = -np.linalg.solve(A, np.einsum("sij,si->sj", J, r)[..., None])[..., 0]
        big = np.max(np.abs(dq), axis=1, keepdims=True)
        q = q + dq * np.minimum(1.0, 0.5 / np.maximum(big, 1e-300))
        q = np.where(sliding, np.clip(q, lo, hi), q)  # prismatic joints keep their travel
    err = np.linalg.norm(general_tips(robot, q)[0] - target, axis=1).reshape(-1, n)
    return int(np.sum(err.min(axis=1) <= REACH_TEST_TOL)), len(points)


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
