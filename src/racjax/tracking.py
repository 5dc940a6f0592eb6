"""Tracking a tip path with the arm angle scheduled from a lookup table (a controller's view).

The desired tip r_d(t) follows a path; the task-space PD of eq. 24 tracks it, and the
redundancy (the arm angle) is driven towards a reference configuration q_ref(t) by a PD
projected into the null space of the tip Jacobian. The active torque is::

    tau_a = -J_v^T (K_p y + K_v y_dot) + g_a(q_a) + P (K_n (q_ref - q)_a + D_n (qd_ref - qd)_a)

* ``y = r(q) - r_d(t)`` and ``y_dot = J(q) qd - r_d_dot(t)`` (the tip error and its rate; for a
  fixed r_d this is eq. 24 as printed: :func:`racjax.simulation.controller_torque`).
* ``P = I - J_v^+ J_v`` (n, n), with J_v the controller's tip Jacobian (passive joints assumed
  at rest, as in eq. 24): the null-space term moves the arm along its self-motion only. By
  ``J_v^+T P = 0`` it produces no static tip force, so it does not fight the task PD
  (:func:`racjax.simulation.null_space_torque`). With K_n = D_n = 0 (or ``schedule=None``) the
  loop is eq. 24 exactly.
* ``q_ref(t)`` is the schedule: the lookup table's best configuration at the current desired
  tip (:func:`table_schedule`: :class:`racjax.LookupTable`, its q at the interpolated best arm
  angle), or for comparison a fixed arm angle (:func:`fixed_schedule`) or the worst arm angle
  at each tip (:func:`worst_schedule`). The schedule is evaluated once, on ``samples`` points
  of the path (the table query, the IK), and interpolated linearly in time inside the
  integration: the vector field stays a pure, jit-able function of (t, x) and the table's IK
  does not run inside every solver stage. ``qd_ref`` is the slope of that interpolation.
  Revolute joint angles are unwrapped along the schedule (no 2 pi jumps).

The plant is the full nonlinear model of :mod:`racjax.simulation` (eqs. 1, 2: the flexible
base's passive joints with their springs and dampers), integrated by diffrax with adaptive
steps. Each run reports the tracking error |r(q) - r_d(t)|, the base vibration energy
``E_b = 1/2 sum k_p (theta - theta_bar)^2 + 1/2 theta_dot^T M_pp theta_dot`` (J: spring energy
plus the kinetic energy of the passive coordinates alone), the RAC measure along the run (mode
0, at the controller's view of q) and whether it stayed stable: it is ``diverged`` when the
tracking error exceeded ``stop_error`` (the integration stops there), and the frozen-time
linearisation (:func:`racjax.simulation.closed_loop_eigenvalues` with the null-space gains, at
each schedule point) gives ``linear_max_real``, the largest real part along the path.

Paths (:class:`TipPath`, a pytree of a time grid and tip positions, interpolated linearly):
:func:`line_path` (start to end in a minimum-jerk time law), :func:`circle_path` (one
revolution, minimum-jerk in angle), :func:`csv_path` (t, x, y, z rows), :func:`parse_path` (the
command line's ``line:...``, ``circle:...`` or a CSV file) and :func:`constant_path`. Before
the path's first time and after its last the target holds still.
"""

from __future__ import annotations

import math
import os
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .model.robot import Robot
from .rbd.dynamics import gravity_torque, mass_matrix
from .rbd.kinematics import tip_position
from .simulation import (
    _SOLVERS,
    arm_angle_route,
    closed_loop_eigenvalues,
    configurations_at,
    coriolis,
    gain_matrix,
    integrate,
    joint_gain_matrix,
    joint_torque,
    null_space_torque,
    solver_output,
)

#: default null-space stiffness and damping on each active joint, N m/rad and N m s/rad
DEFAULT_KN = 50.0
DEFAULT_DN = 5.0
#: default number of schedule points along the path
DEFAULT_SCHEDULE_SAMPLES = 41


# -- paths ----------------------------------------------------------------------------------


class TipPath(NamedTuple):
    """A desired tip path: t (K,) s strictly increasing, r (K, 3) m (world frame); linear
    between samples, held still before t[0] and after t[-1]."""

    t: jax.Array
    r: jax.Array


def _minimum_jerk(s: np.ndarray) -> np.ndarray:
    """10 s^3 - 15 s^4 + 6 s^5 on [0, 1]: zero velocity and acceleration at both ends."""
    return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


def _check_duration(duration: float) -> float:
    duration = float(duration)
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"path duration must be finite and > 0 s, got {duration}")
    return duration


def _point(p, name: str) -> np.ndarray:
    p = np.asarray(p, np.float64).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be 3 finite numbers, got {np.asarray(p).tolist()}")
    return p


def constant_path(r_d, duration: float = 1.0) -> TipPath:
    """A target that holds still at r_d (3,) m (two samples, 0 and ``duration`` s)."""
    r = _point(r_d, "r_d")
    return TipPath(jnp.asarray([0.0, _check_duration(duration)]), jnp.asarray(np.stack([r, r])))


def line_path(start, end, duration: float, samples: int = 1001) -> TipPath:
    """From ``start`` to ``end`` (3,) m in ``duration`` s, minimum-jerk along the segment (at
    rest at both ends)."""
    a, b = _point(start, "line start"), _point(end, "line end")
    t = np.linspace(0.0, _check_duration(duration), int(samples))
    s = _minimum_jerk(t / t[-1])
    return TipPath(jnp.asarray(t), jnp.asarray(a + s[:, None] * (b - a)))


def circle_path(
    centre, radius: float, duration: float, normal=(0.0, 0.0, 1.0), samples: int = 1001
) -> TipPath:
    """One revolution of radius ``radius`` m about ``centre`` (3,) m in the plane normal to
    ``normal`` (right-handed about it) in ``duration`` s, minimum-jerk in angle. It starts at
    ``centre + radius u``, u the unit vector of the world x (or y, when x is nearly along
    the normal) axis projected into the plane."""
    c, n = _point(centre, "circle centre"), _point(normal, "circle normal")
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"circle radius must be finite and > 0 m, got {radius}")
    if np.linalg.norm(n) == 0:
        raise ValueError("circle normal must not be zero")
    n = n / np.linalg.norm(n)
    axis = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = axis - (axis @ n) * n
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    t = np.linspace(0.0, _check_duration(duration), int(samples))
    phi = 2.0 * np.pi * _minimum_jerk(t / t[-1])
    r = c + radius * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v)
    return TipPath(jnp.asarray(t), jnp.asarray(r))


def csv_path(path: str | os.PathLike) -> TipPath:
    """Rows ``t, x, y, z`` (s, m) of a CSV file, times strictly increasing, at least two rows;
    a first row that is not numbers is a header. ValueError on anything else."""
    from .util.files import require_regular_file

    path = os.fspath(path)
    require_regular_file(path)
    rows: list[list[float]] = []
    with open(path, encoding="utf-8") as fh:
        for k, line in enumerate(fh):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            fields = [f.strip() for f in line.split(",")]
            try:
                values = [float(f) for f in fields]
            except ValueError:
                if not rows and k == 0:
                    continue  # a header
                raise ValueError(
                    f"{path}:{k + 1}: expected t,x,y,z numbers, got {line.strip()!r}"
                ) from None
            if len(values) != 4 or not all(math.isfinite(v) for v in values):
                raise ValueError(f"{path}:{k + 1}: expected 4 finite numbers t,x,y,z")
            rows.append(values)
    data = np.asarray(rows, np.float64).reshape(-1, 4)
    if data.shape[0] < 2:
        raise ValueError(f"{path}: a path needs at least two rows t,x,y,z")
    if not np.all(np.diff(data[:, 0]) > 0):
        raise ValueError(f"{path}: the times (first column) must be strictly increasing")
    return TipPath(jnp.asarray(data[:, 0]), jnp.asarray(data[:, 1:]))


def parse_path(spec: str) -> TipPath:
    """``line:X0,Y0,Z0:X1,Y1,Z1:T``, ``circle:CX,CY,CZ:R:T[:NX,NY,NZ]`` (m, s) or a CSV file
    (``csv:FILE`` or a name ending in .csv); ValueError with the expected syntax otherwise."""

    def numbers(text: str, count: int, what: str) -> list[float]:
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            values = []
        if len(values) != count or not all(math.isfinite(v) for v in values):
            raise ValueError(f"path {spec!r}: {what} must be {count} finite numbers")
        return values

    kind, _, rest = spec.partition(":")
    parts = rest.split(":") if rest else []
    if kind == "line":
        if len(parts) != 3:
            raise ValueError(f"path {spec!r}: expected line:X0,Y0,Z0:X1,Y1,Z1:T (m, s)")
        return line_path(
            numbers(parts[0], 3, "the start"),
            numbers(parts[1], 3, "the end"),
            numbers(parts[2], 1, "the duration T")[0],
        )
    if kind == "circle":
        if len(parts) not in (3, 4):
            raise ValueError(f"path {spec!r}: expected circle:CX,CY,CZ:R:T[:NX,NY,NZ] (m, s)")
        normal = numbers(parts[3], 3, "the normal") if len(parts) == 4 else (0.0, 0.0, 1.0)
        return circle_path(
            numbers(parts[0], 3, "the centre"),
            numbers(parts[1], 1, "the radius R")[0],
            numbers(parts[2], 1, "the duration T")[0],
            normal,
        )
    if kind == "csv":
        return csv_path(rest)
    if spec.lower().endswith(".csv"):
        return csv_path(spec)
    raise ValueError(
        f"path {spec!r}: expected line:X0,Y0,Z0:X1,Y1,Z1:T, circle:CX,CY,CZ:R:T[:NX,NY,NZ] "
        "or a CSV file of t,x,y,z (csv:FILE or FILE.csv)"
    )


def _interpolate(t_grid: jax.Array, values: jax.Array, t: jax.Array):
    """(value, rate) of the cubic Hermite interpolant through (t_grid (K,), values (K, ...))
    with the slopes of :func:`_slopes`, at t: C1 (no velocity jumps for the adaptive solver to
    resolve), held (rate 0) outside [t_grid[0], t_grid[-1]]. Written ``a + ...`` with every
    other term proportional to ``b - a`` or a slope, so a constant function is returned
    exactly."""
    K = t_grid.shape[0]
    slopes = _slopes(t_grid, values)
    k = jnp.clip(jnp.searchsorted(t_grid, t, side="right") - 1, 0, K - 2)
    t0, t1 = t_grid[k], t_grid[k + 1]
    h = t1 - t0
    a, b, va, vb = values[k], values[k + 1], slopes[k], slopes[k + 1]
    inside = (t >= t_grid[0]) & (t <= t_grid[-1])
    s = jnp.clip((t - t0) / h, 0.0, 1.0)
    h01 = s * s * (3.0 - 2.0 * s)
    h10 = s * (1.0 - s) ** 2
    h11 = s * s * (s - 1.0)
    value = a + h01 * (b - a) + h * (h10 * va + h11 * vb)
    d01 = 6.0 * s * (1.0 - s) / h
    d10 = (1.0 - s) * (1.0 - 3.0 * s)
    d11 = s * (3.0 * s - 2.0)
    rate = d01 * (b - a) + d10 * va + d11 * vb
    return value, jnp.where(inside, rate, jnp.zeros_like(a))


def _slopes(t_grid: jax.Array, values: jax.Array) -> jax.Array:
    """(K, ...) slopes at the samples: central differences inside, one-sided at the ends (the
    ends of the built-in paths are at rest: their sampled end slopes are ~0)."""
    d = (values[1:] - values[:-1]) / (t_grid[1:] - t_grid[:-1]).reshape(
        (-1,) + (1,) * (values.ndim - 1)
    )
    inner = 0.5 * (d[1:] + d[:-1])
    return jnp.concatenate([d[:1], inner, d[-1:]], axis=0)


def path_at(path: TipPath, t) -> tuple[jax.Array, jax.Array]:
    """(r_d (3,) m, r_d_dot (3,) m/s) of the path at time t (s); pure, jit-able."""
    return _interpolate(path.t, path.r, jnp.asarray(t, path.t.dtype))


# -- schedules ------------------------------------------------------------------------------


class Schedule(NamedTuple):
    """A reference configuration along the path (the redundancy's target).

    t: (K,) s. q: (K, N) rad (passive joints at equilibrium, r(q[k]) = r_d(t[k]); revolute
    joints unwrapped along t). arm_angle: (K,) rad in [0, 2 pi). measure: (K,) RAC measure of
    mode 0 at q, m/N. branch: (K,) int IK branch (-1 where none). name: what it is.
    """

    t: np.ndarray
    q: np.ndarray
    arm_angle: np.ndarray
    measure: np.ndarray
    branch: np.ndarray
    name: str


def schedule_times(path: TipPath, samples: int = DEFAULT_SCHEDULE_SAMPLES) -> np.ndarray:
    """(K,) s, ``samples`` equally spaced times over the path."""
    t = np.asarray(path.t)
    if int(samples) < 2:
        raise ValueError(f"schedule samples must be >= 2, got {samples}")
    return np.linspace(t[0], t[-1], int(samples))


def _tips(path: TipPath, times: np.ndarray) -> np.ndarray:
    return np.asarray(jax.vmap(lambda s: path_at(path, s)[0])(jnp.asarray(times)))


def _unwrap(robot: Robot, q: np.ndarray) -> np.ndarray:
    q = np.array(q, np.float64)
    revolute = ~np.asarray(robot.prismatic, bool)
    finite = np.all(np.isfinite(q), axis=1)
    if finite.any():
        q[np.ix_(finite, revolute)] = np.unwrap(q[np.ix_(finite, revolute)], axis=0)
    return q


def _finish(robot: Robot, times, q, psi, branch, name: str) -> Schedule:
    from .rac.measure import rac_measure

    q = np.asarray(q, np.float64)
    ok = np.all(np.isfinite(q), axis=1)
    if not ok.all():
        k = int(np.argmin(ok))
        raise ValueError(
            f"{name} schedule: no configuration at t = {times[k]:.4g} s (the desired tip is "
            "out of reach there, or outside the table)"
        )
    w = np.asarray(jax.jit(jax.vmap(lambda x: rac_measure(robot, x)[0]))(jnp.asarray(q)))
    return Schedule(
        np.asarray(times, np.float64),
        _unwrap(robot, q),
        np.mod(np.asarray(psi, np.float64), 2 * np.pi),
        w,
        np.asarray(branch, np.int64),
        name,
    )


def table_schedule(table, path: TipPath, samples: int = DEFAULT_SCHEDULE_SAMPLES) -> Schedule:
    """The lookup table's best configuration at the desired tip along the path
    (:class:`racjax.LookupTable`: interpolated best arm angle, its IK; general arms: the
    nearest corner's best branch), on ``samples`` times. ValueError where the path leaves the
    table or its reachable part."""
    times = schedule_times(path, samples)
    res = table(_tips(path, times))
    branch = np.where(np.asarray(res.valid), 0, -1)
    if getattr(table, "general", False):
        # the branch of each query is the nearest corner's: report the corner's stored index
        branch = np.where(np.asarray(res.valid), _nearest_branch(table, _tips(path, times)), -1)
    return _finish(table.robot, times, res.q, res.arm_angle, branch, "table best")


def _nearest_branch(table, tips: np.ndarray) -> np.ndarray:
    idx = [
        np.clip(np.searchsorted(np.asarray(c), tips[:, k]), 0, len(c) - 1)
        for k, c in enumerate((table.x, table.y, table.z))
    ]
    b = np.asarray(table.best_branch)[idx[0], idx[1], idx[2]]
    return np.where(np.isfinite(b), b, -1).astype(np.int64)


def fixed_schedule(
    robot: Robot, path: TipPath, arm_angle: float, samples: int = DEFAULT_SCHEDULE_SAMPLES
) -> Schedule:
    """The configuration at one fixed arm angle (rad) at every desired tip along the path."""
    times = schedule_times(path, samples)
    psi = np.full(times.shape, float(arm_angle))
    q, branch = configurations_at(robot, _tips(path, times), psi)
    return _finish(
        robot, times, q, psi, branch, f"fixed psi = {float(arm_angle) % (2 * np.pi):.3f}"
    )


def resolved_schedule(
    robot: Robot, path: TipPath, which: str = "worst", samples: int = DEFAULT_SCHEDULE_SAMPLES
) -> Schedule:
    """The best or worst arm angle (``which``) at each desired tip, refined
    (:func:`racjax.best_arm_angle`, the values a refined map stores per node), and its
    configuration (the worst's by :func:`racjax.simulation.configurations_at`)."""
    from .redundancy.resolver import best_arm_angle

    if which not in ("best", "worst"):
        raise ValueError(f"which must be 'best' or 'worst', got {which!r}")
    times = schedule_times(path, samples)
    tips = _tips(path, times)
    res = best_arm_angle(robot, tips)
    if which == "best":
        return _finish(robot, times, res.q, res.arm_angle, res.branch, "best (resolved)")
    psi = np.asarray(res.worst_arm_angle)
    q, branch = configurations_at(robot, tips, np.where(np.isfinite(psi), psi, 0.0))
    q = np.where(np.isfinite(psi)[:, None], q, np.nan)
    return _finish(robot, times, q, psi, branch, "worst")


def worst_schedule(robot: Robot, path: TipPath, samples: int = DEFAULT_SCHEDULE_SAMPLES):
    """:func:`resolved_schedule` of the worst arm angle."""
    return resolved_schedule(robot, path, "worst", samples)


def schedule_at(schedule_t: jax.Array, schedule_q: jax.Array, t) -> tuple[jax.Array, jax.Array]:
    """(q_ref (N,) rad, qd_ref (N,) rad/s) of a schedule (t (K,), q (K, N)) at time t."""
    return _interpolate(schedule_t, schedule_q, jnp.asarray(t, schedule_t.dtype))


# -- the closed loop ------------------------------------------------------------------------


def tracking_rhs(
    robot: Robot,
    t,
    x: jax.Array,
    path: TipPath,
    Kp: jax.Array,
    Kv: jax.Array,
    schedule: tuple[jax.Array, jax.Array] | None = None,
    Kn: jax.Array | None = None,
    Dn: jax.Array | None = None,
) -> jax.Array:
    """(2N,) x_dot of the tracking loop (module docstring) at time t (s), x = (q, qd) (2N,).

    ``schedule``: (t (K,), q (K, N)) of the reference configuration, or None for no null-space
    term (then the loop is eq. 24 with a moving target). Pure and jit-able.
    """
    N = robot.num_joints
    q, qd = x[:N], x[N:]
    r_d, r_d_dot = path_at(path, t)
    tau = joint_torque(robot, q, qd, r_d, Kp, Kv, r_d_dot)
    if schedule is not None:
        if Kn is None or Dn is None:
            raise ValueError("a schedule needs both null-space gains Kn and Dn")
        q_ref, qd_ref = schedule_at(schedule[0], schedule[1], t)
        tau = tau.at[jnp.asarray(robot.active_index)].add(
            null_space_torque(robot, q, qd, q_ref, qd_ref, Kn, Dn)
        )
    M, M_dot = jax.jvp(lambda z: mass_matrix(robot, z), (q,), (qd,))
    f = tau - coriolis(robot, q, qd, M_dot) - gravity_torque(robot, q)
    return jnp.concatenate([qd, jnp.linalg.solve(M, f)])


def _solve(
    robot, y0, path, Kp, Kv, schedule, Kn, Dn, ts, stop_error, rtol, atol, solver_name, max_steps
):
    N = robot.num_joints

    def rhs(t, x, args):
        return tracking_rhs(robot, t, x, path, Kp, Kv, schedule, Kn, Dn)

    def too_far(t, y, args, **kwargs):
        return jnp.linalg.norm(tip_position(robot, y[:N]) - path_at(path, t)[0]) > stop_error

    return integrate(rhs, too_far, y0, ts, rtol, atol, solver_name, max_steps)


_solve_jit = jax.jit(_solve, static_argnames=("solver_name", "max_steps"))


class Tracking(NamedTuple):
    """One tracking run.

    t: (T,) s. q, qd: (T, N) rad, rad/s. r_d: (T, 3) desired tip, m. tip_error: (T, 3)
    r(q) - r_d(t), m. base_energy: (T,) base vibration energy E_b, J. measure: (T,) RAC measure
    (mode 0) at the controller's view of q (passive joints at rest), m/N. arm_angle: (T,) rad
    in [0, 2 pi), the arm angle of the controller's view of q. schedule: the
    :class:`Schedule` followed (None: no null-space term). stats: solver statistics as in
    :class:`racjax.simulation.Simulation` plus ``Kn``, ``Dn``.
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    r_d: np.ndarray
    tip_error: np.ndarray
    base_energy: np.ndarray
    measure: np.ndarray
    arm_angle: np.ndarray
    schedule: Schedule | None
    stats: dict


def base_energy(robot: Robot, q: jax.Array, qd: jax.Array) -> jax.Array:
    """() E_b, J: spring energy of the passive joints plus the kinetic energy of their motion
    alone, ``1/2 theta_dot^T M_pp(q) theta_dot``."""
    p = jnp.asarray(robot.passive_index)
    spring = 0.5 * jnp.sum(robot.stiffness * (q[p] - robot.equilibrium) ** 2)
    M = mass_matrix(robot, q)
    return spring + 0.5 * qd[p] @ M[jnp.ix_(p, p)] @ qd[p]


def _observables(robot: Robot, q: jax.Array, qd: jax.Array, general_arm: bool):
    from .ik import arm_angle as analytic
    from .ik import general
    from .rac.measure import rac_measure
    from .simulation import controller_view

    seen = controller_view(robot, q)
    psi = (general if general_arm else analytic).arm_angle_of(robot, seen)
    return (
        tip_position(robot, q),
        base_energy(robot, q, qd),
        rac_measure(robot, seen)[0],
        analytic.wrap_arm_angle(psi),
    )


@partial(jax.jit, static_argnames=("general_arm",))
def _observe(robot: Robot, q: jax.Array, qd: jax.Array, general_arm: bool):
    return jax.vmap(lambda a, b: _observables(robot, a, b, general_arm))(q, qd)


def track(
    robot: Robot,
    path: TipPath,
    q0,
    qd0=None,
    schedule: Schedule | None = None,
    Kp=8.0e4,
    Kv=2.4e3,
    Kn=DEFAULT_KN,
    Dn=DEFAULT_DN,
    duration: float | None = None,
    samples: int = 501,
    solver: str = "tsit5",
    rtol: float = 1e-8,
    atol: float = 1e-10,
    max_steps: int = 400_000,
    stop_error: float = 0.1,
) -> Tracking:
    """Integrate the tracking loop (module docstring) on the full nonlinear model.

    Args:
        robot: the model (passive joints: the flexible base).
        path: the desired tip (:class:`TipPath`).
        q0, qd0: (N,) initial state, rad and rad/s (qd0 default zero).
        schedule: the reference configuration (:func:`table_schedule`, :func:`fixed_schedule`,
            :func:`worst_schedule`); None: no null-space term (eq. 24 with a moving target).
        Kp, Kv: eq. 24 gains, N/m and N s/m (scalar, (3,) or (3, 3)).
        Kn, Dn: null-space gains, N m/rad and N m s/rad (scalar, (n,) or (n, n)).
        duration: s (default: the path's end time plus half a second to settle).
        samples: output times in [0, duration]. solver, rtol, atol, max_steps, stop_error: as
            for :func:`racjax.simulation.simulate`.

    Returns:
        :class:`Tracking`.
    """
    if solver not in _SOLVERS:
        raise ValueError(f"solver must be one of {sorted(_SOLVERS)}, got {solver!r}")
    dtype = robot.dtype
    end = float(np.asarray(path.t)[-1]) + 0.5 if duration is None else float(duration)
    if not (math.isfinite(end) and end > 0):
        raise ValueError(f"duration must be finite and > 0 s, got {duration}")
    N, n = robot.num_joints, len(robot.active_index)
    q0 = jnp.asarray(q0, dtype)
    qd0 = jnp.zeros(N, dtype) if qd0 is None else jnp.asarray(qd0, dtype)
    if q0.shape != (N,) or qd0.shape != (N,):
        raise ValueError(f"q0 and qd0 must have shape ({N},), got {q0.shape}, {qd0.shape}")
    path = TipPath(jnp.asarray(path.t, dtype), jnp.asarray(path.r, dtype))
    ts = jnp.linspace(0.0, end, int(samples))
    sched = None
    Kn_m = Dn_m = None
    if schedule is not None:
        if schedule.q.shape[1:] != (N,):
            raise ValueError(f"schedule q must have shape (K, {N}), got {schedule.q.shape}")
        sched = (jnp.asarray(schedule.t, dtype), jnp.asarray(schedule.q, dtype))
        Kn_m, Dn_m = joint_gain_matrix(Kn, n, "Kn"), joint_gain_matrix(Dn, n, "Dn")
    ys, stats, result = _solve_jit(
        robot,
        jnp.concatenate([q0, qd0]),
        path,
        gain_matrix(Kp, "Kp"),
        gain_matrix(Kv, "Kv"),
        sched,
        Kn_m,
        Dn_m,
        ts,
        float(stop_error),
        float(rtol),
        float(atol),
        solver_name=solver,
        max_steps=int(max_steps),
    )
    t_out, q, qd, info = solver_output(robot, ts, ys, stats, result, max_steps)
    info.update(solver=solver, rtol=float(rtol), atol=float(atol), stop_error=float(stop_error))
    if schedule is not None:
        info.update(Kn=np.asarray(Kn_m), Dn=np.asarray(Dn_m))
    r_d = np.asarray(jax.vmap(lambda s: path_at(path, s)[0])(jnp.asarray(t_out)))
    if t_out.size:
        general_arm = arm_angle_route(robot).kind.general
        observed = _observe(robot, q, qd, general_arm)
        tips, energy, measure, psi = (np.asarray(a) for a in observed)
    else:
        tips, energy, measure, psi = np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0)
    return Tracking(t_out, q, qd, r_d, tips - r_d, energy, measure, psi, schedule, info)


# -- comparison -----------------------------------------------------------------------------


class RunSummary(NamedTuple):
    """Figures of one run: rms_error, max_error (m) of |r - r_d| over the run; max_energy,
    final_energy (J) of the base vibration energy; mean_measure (m/N) along the run;
    linear_max_real (1/s): the largest real part of the frozen-time linearisation over the
    schedule points (null-space gains included); diverged: the error passed stop_error;
    stable: not diverged and linear_max_real < 0."""

    rms_error: float
    max_error: float
    max_energy: float
    final_energy: float
    mean_measure: float
    linear_max_real: float
    diverged: bool
    stable: bool


def linear_max_real(robot: Robot, schedule: Schedule, Kp, Kv, Kn, Dn) -> np.ndarray:
    """(K,) largest real part of the loop linearised at each schedule point, 1/s (the
    reference configuration at rest, null-space term included)."""
    qs = np.array(schedule.q)
    p = np.asarray(robot.passive_index)
    qs[:, p] = np.asarray(robot.equilibrium)
    return np.array([closed_loop_eigenvalues(robot, q, Kp, Kv, Kn, Dn).max_real for q in qs])


def summarise(robot: Robot, run: Tracking, Kp, Kv, Kn, Dn) -> RunSummary:
    """The :class:`RunSummary` of a run."""
    err = np.linalg.norm(run.tip_error, axis=1)
    lam = (
        float(np.max(linear_max_real(robot, run.schedule, Kp, Kv, Kn, Dn)))
        if run.schedule is not None
        else math.nan
    )
    diverged = bool(run.stats["terminated"])
    return RunSummary(
        float(np.sqrt(np.mean(err**2))) if err.size else math.nan,
        float(err.max()) if err.size else math.nan,
        float(run.base_energy.max()) if err.size else math.nan,
        float(run.base_energy[-1]) if err.size else math.nan,
        float(np.nanmean(run.measure)) if err.size else math.nan,
        lam,
        diverged,
        (not diverged) and lam < 0,
    )


def compare_schedules(
    robot: Robot,
    path: TipPath,
    table,
    fixed_arm_angle: float | None = None,
    schedule_samples: int = DEFAULT_SCHEDULE_SAMPLES,
    **kwargs,
) -> dict[str, tuple[Tracking, RunSummary]]:
    """Track ``path`` three times: the arm angle scheduled from ``table`` (its best at the
    current desired tip), held at ``fixed_arm_angle`` (default: the table's best at the start
    of the path) and scheduled to the worst arm angle (:func:`worst_schedule`). Each run
    starts at rest on its own schedule's first configuration. ``kwargs`` go to :func:`track`
    (Kp, Kv, Kn, Dn, duration, samples, ...). Returns ``{"scheduled" | "fixed" | "worst":
    (Tracking, RunSummary)}``."""
    best = table_schedule(table, path, schedule_samples)
    psi0 = float(best.arm_angle[0]) if fixed_arm_angle is None else float(fixed_arm_angle)
    schedules = {
        "scheduled": best,
        "fixed": fixed_schedule(robot, path, psi0, schedule_samples),
        "worst": worst_schedule(robot, path, schedule_samples),
    }
    gains = {k: kwargs.get(k, d) for k, d in (("Kp", 8.0e4), ("Kv", 2.4e3))}
    null = {k: kwargs.get(k, d) for k, d in (("Kn", DEFAULT_KN), ("Dn", DEFAULT_DN))}
    out = {}
    for name, sched in schedules.items():
        run = track(robot, path, sched.q[0], schedule=sched, **kwargs)
        out[name] = (run, summarise(robot, run, gains["Kp"], gains["Kv"], null["Kn"], null["Dn"]))
    return out
