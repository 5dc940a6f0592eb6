"""Closed-loop task-space control of the arm on its flexible base: nonlinear and linearised.

The plant is eq. 1, ``M(q) qdd + h(q, qd) + g(q) = tau``, with the passive visco-elastic torque
of eq. 2 on the passive joints, ``tau_p = k_p (theta_bar - theta) - k_v theta_dot``, and the
Jacobian-transpose PD controller of eq. 24 on the active joints::

    tau_a = -J_v^T (K_p y + K_v y_dot) + g_a(q_a)

How racjax reads eq. 24 (the controller does not know the passive angles q_p):

* ``y = r(q) - r_d`` and ``y_dot = J(q) qd`` use the *real* tip, as a camera on the tip measures
  it (J the full (3, N) tip Jacobian, base motion included).
* ``J_v`` is the Jacobian of ``r_v(q_a)``, the tip with the base at rest (eq. 5): the (3, n)
  active block of ``J`` evaluated at ``(q_p = theta_bar, q_a)``, the measured active angles.
* ``g_a(q_a)`` is the active part of the gravity torque ``g(q)`` evaluated at the same point
  ``(q_p = theta_bar, q_a)``. For the paper's robot the passive waist turns about the vertical,
  so g does not depend on q_p and the compensation is exact; for other robots it is exact at
  ``q_p = theta_bar`` only, and the gravity residual enters the linearisation (included below).
* No Coriolis compensation (the paper: "not related to the closed loop stability").

State ``x = (q, qd)`` (2N,) in chain order, rad and rad/s. The linearisation is about the rest
state ``(q_d, 0)`` (passive joints at theta_bar, ``r(q_d) = r_d``), where the closed-loop
equations are ``M dqdd + D_c dqd + K_c dq = 0`` with::

    K_c = K + E_a J_v^T K_p J + dg/dq - E_a dg_a^comp/dq,   D_c = D + E_a J_v^T K_v J

(``E_a`` scatters active torques into the N joints). A redundant arm under ``J^T`` control has
self-motions: directions ``n`` with ``K_c n = D_c n = 0`` (the passive joints still, the tip
still, ``J n = 0``). Each gives a double zero eigenvalue (a 2x2 Jordan block: the arm drifts
along its self-motion, unopposed), which numerically splits into +-sqrt(eps) and would spoil a
"maximum real part". :func:`closed_loop_eigenvalues` removes them exactly: ``span{(n, 0),
(0, n)}`` is an invariant subspace of the state matrix, so the remaining eigenvalues are those of
the state matrix compressed onto its orthogonal complement (``(W, 0), (0, W)`` with W an
orthonormal basis of ``null([K_c; D_c])``'s complement). For the paper's arm the self-motion
space has dimension n - 3 = 1 and eight eigenvalues remain.
"""

from __future__ import annotations

from typing import NamedTuple

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from .batch.route import Route, route_of
from .model.robot import Robot
from .rbd.dynamics import gravity_torque, kinetic_energy, mass_matrix, potential_energy
from .rbd.kinematics import tip_jacobian, tip_position

#: relative singular-value threshold deciding which directions are self-motions
SELF_MOTION_RTOL = 1e-9


# -- gains and torques ----------------------------------------------------------------------


def gain_matrix(gain, name: str = "gain") -> jax.Array:
    """A (3, 3) task-space gain from a scalar, a (3,) diagonal or a (3, 3) matrix."""
    g = jnp.asarray(gain, dtype=jnp.float64)
    if g.ndim == 0:
        return g * jnp.eye(3)
    if g.shape == (3,):
        return jnp.diag(g)
    if g.shape == (3, 3):
        return g
    raise ValueError(
        f"{name} must be a scalar, a (3,) diagonal or a (3, 3) matrix; got shape {g.shape}"
    )


def _scatter(robot: Robot, passive: jax.Array, active: jax.Array) -> jax.Array:
    tau = jnp.zeros(robot.num_joints, jnp.result_type(passive, active))
    return (
        tau.at[jnp.asarray(robot.passive_index)]
        .set(passive)
        .at[jnp.asarray(robot.active_index)]
        .set(active)
    )


def controller_view(robot: Robot, q: jax.Array) -> jax.Array:
    """(N,) what the controller believes: the measured active angles, the passive at rest."""
    return q.at[jnp.asarray(robot.passive_index)].set(robot.equilibrium)


def passive_torque(robot: Robot, q: jax.Array, qd: jax.Array) -> jax.Array:
    """(m,) eq. 2: ``k_p (theta_bar - theta) - k_v theta_dot`` on the passive joints, N m."""
    p = jnp.asarray(robot.passive_index)
    return robot.stiffness * (robot.equilibrium - q[p]) - robot.damping * qd[p]


def controller_torque(
    robot: Robot,
    q: jax.Array,
    qd: jax.Array,
    r_d: jax.Array,
    Kp: jax.Array,
    Kv: jax.Array,
    r_d_dot: jax.Array | None = None,
) -> jax.Array:
    """(n,) eq. 24 on the active joints, N m (module docstring: the reading of J_v and g_a).

    q, qd: (N,) rad, rad/s; r_d: (3,) m; Kp (3, 3) N/m; Kv (3, 3) N s/m. ``r_d_dot`` (3,) m/s,
    the desired tip velocity of a moving target (:mod:`racjax.tracking`): then
    ``y_dot = J qd - r_d_dot``; None (a fixed r_d) is eq. 24 as printed.
    """
    a = jnp.asarray(robot.active_index)
    y = tip_position(robot, q) - r_d
    y_dot = tip_jacobian(robot, q) @ qd
    if r_d_dot is not None:
        y_dot = y_dot - r_d_dot
    q_seen = controller_view(robot, q)
    J_v = tip_jacobian(robot, q_seen)[:, a]
    g_a = gravity_torque(robot, q_seen)[a]
    return -J_v.T @ (Kp @ y + Kv @ y_dot) + g_a


def joint_torque(
    robot: Robot,
    q: jax.Array,
    qd: jax.Array,
    r_d: jax.Array,
    Kp: jax.Array | None,
    Kv: jax.Array | None,
    r_d_dot: jax.Array | None = None,
) -> jax.Array:
    """(N,) tau of eq. 1: eq. 2 on passive joints, eq. 24 on active ones (zero when Kp and Kv
    are None: no controller; giving only one of them is a ValueError). ``r_d_dot`` (3,) m/s:
    the target's velocity (:func:`controller_torque`)."""
    tau_p = passive_torque(robot, q, qd)
    if Kp is None or Kv is None:
        if Kp is not None or Kv is not None:
            raise ValueError("Kp and Kv must both be given or both be None (no controller)")
        tau_a = jnp.zeros(len(robot.active_index), q.dtype)
    else:
        tau_a = controller_torque(robot, q, qd, r_d, Kp, Kv, r_d_dot)
    return _scatter(robot, tau_p, tau_a)


def closed_loop_rhs(
    robot: Robot,
    x: jax.Array,
    r_d: jax.Array,
    Kp: jax.Array | None,
    Kv: jax.Array | None,
    control: float | jax.Array = 1.0,
) -> jax.Array:
    """(2N,) x_dot = (qd, qdd) of the full nonlinear closed loop; x = (q, qd) (2N,).

    ``control`` scales the active torque (1: eq. 24; 0: free arm, active joints unactuated).
    """
    N = robot.num_joints
    q, qd = x[:N], x[N:]
    tau = joint_torque(robot, q, qd, r_d, Kp, Kv)
    tau = tau.at[jnp.asarray(robot.active_index)].multiply(control)
    M, M_dot = jax.jvp(lambda z: mass_matrix(robot, z), (q,), (qd,))
    f = tau - coriolis(robot, q, qd, M_dot) - gravity_torque(robot, q)
    return jnp.concatenate([qd, jnp.linalg.solve(M, f)])


def coriolis(robot: Robot, q: jax.Array, qd: jax.Array, M_dot: jax.Array | None = None):
    """(N,) h(q, qd) = Mdot qd - 1/2 d(qd^T M qd)/dq by forward-mode derivatives of M only.

    The same quantity as :func:`racjax.coriolis_centrifugal` (tested), but without a
    reverse-mode pass, which keeps the compile time of the simulation short. ``M_dot`` (N, N),
    the time derivative of M along qd, may be passed when already computed.
    """
    dM = jax.jacfwd(lambda x: mass_matrix(robot, x))(q)  # (N, N, N): dM_ij / dq_k
    if M_dot is None:
        M_dot = dM @ qd
    return M_dot @ qd - 0.5 * jnp.einsum("jki,j,k->i", dM, qd, qd)


def total_energy(robot: Robot, q: jax.Array, qd: jax.Array) -> jax.Array:
    """Kinetic + gravitational + spring energy (scalar, J); conserved when kv = 0, tau_a = 0."""
    p = jnp.asarray(robot.passive_index)
    spring = 0.5 * jnp.sum(robot.stiffness * (q[p] - robot.equilibrium) ** 2)
    return kinetic_energy(robot, q, qd) + potential_energy(robot, q) + spring


# -- linearised closed loop -----------------------------------------------------------------


def null_space_projector(robot: Robot, q: jax.Array) -> jax.Array:
    """(n, n) ``I - J_v^+ J_v``: active joint motions (and torques) that leave the tip seen by
    the controller (``J_v`` at :func:`controller_view`) unchanged; symmetric."""
    a = jnp.asarray(robot.active_index)
    J_v = tip_jacobian(robot, controller_view(robot, q))[:, a]
    return jnp.eye(a.size, dtype=q.dtype) - jnp.linalg.pinv(J_v) @ J_v


def null_space_torque(
    robot: Robot,
    q: jax.Array,
    qd: jax.Array,
    q_ref: jax.Array,
    qd_ref: jax.Array,
    Kn: jax.Array,
    Dn: jax.Array,
) -> jax.Array:
    """(n,) the redundancy term of :mod:`racjax.tracking`, N m:
    ``P (Kn (q_ref - q)_a + Dn (qd_ref - qd)_a)`` with P :func:`null_space_projector`.

    A PD on the active joints' error to a reference configuration (the lookup table's best),
    projected into the null space of J_v: by ``J_v^+T P = 0`` it exerts no static tip force, so
    eq. 24 keeps the tip and this term only moves the arm along its self-motion (the arm
    angle). q, qd, q_ref, qd_ref: (N,) rad, rad/s (only the active entries are used);
    Kn (n, n) N m/rad, Dn (n, n) N m s/rad.
    """
    a = jnp.asarray(robot.active_index)
    P = null_space_projector(robot, q)
    return P @ (Kn @ (q_ref[a] - q[a]) + Dn @ (qd_ref[a] - qd[a]))


def closed_loop_matrices(robot: Robot, q: jax.Array, Kp, Kv, Kn=None, Dn=None):
    """M (N, N), D_c (N, N), K_c (N, N) of the loop linearised about the rest state (q, 0).

    ``q`` (N,) must have the passive joints at equilibrium; the desired tip is ``r(q)``.
    D_c and K_c follow the module docstring; the gravity terms are obtained by ``jax.jacfwd``.
    ``Kn``, ``Dn`` (n, n) (N m/rad, N m s/rad; None: none): the null-space term of
    :func:`null_space_torque` with its reference at q. Its linearisation is exact and simple:
    the PD error vanishes at rest, so the derivative of the projector P drops out and the term
    adds ``E_a P Kn E_a^T`` to K_c and ``E_a P Dn E_a^T`` to D_c (the self-motion is then
    opposed: no self-motion subspace remains for Kn > 0).
    """
    Kp, Kv = gain_matrix(Kp, "Kp"), gain_matrix(Kv, "Kv")
    N = robot.num_joints
    p = jnp.asarray(robot.passive_index)
    a = jnp.asarray(robot.active_index)
    M = mass_matrix(robot, q)
    J = tip_jacobian(robot, q)
    J_v = tip_jacobian(robot, controller_view(robot, q))[:, a]
    E_a = jnp.zeros((N, a.size), q.dtype).at[a, jnp.arange(a.size)].set(1.0)
    D = jnp.zeros((N, N), q.dtype).at[p, p].set(robot.damping)
    K = jnp.zeros((N, N), q.dtype).at[p, p].set(robot.stiffness)

    def gravity_residual(x):  # g(x) minus the controller's compensation
        comp = gravity_torque(robot, controller_view(robot, x))[a]
        return gravity_torque(robot, x) - E_a @ comp

    K_c = K + E_a @ J_v.T @ Kp @ J + jax.jacfwd(gravity_residual)(q)
    D_c = D + E_a @ J_v.T @ Kv @ J
    if Kn is not None or Dn is not None:
        P = null_space_projector(robot, q)
        zero = jnp.zeros((a.size, a.size), q.dtype)
        Kn = zero if Kn is None else jnp.asarray(Kn, q.dtype)
        Dn = zero if Dn is None else jnp.asarray(Dn, q.dtype)
        K_c = K_c + E_a @ P @ Kn @ E_a.T
        D_c = D_c + E_a @ P @ Dn @ E_a.T
    return M, D_c, K_c


def closed_loop_state_matrix(robot: Robot, q: jax.Array, Kp, Kv) -> jax.Array:
    """(2N, 2N) A_cl with ``d/dt (dq, dqd) = A_cl (dq, dqd)`` about the rest state (q, 0)."""
    M, D_c, K_c = closed_loop_matrices(robot, q, Kp, Kv)
    N = robot.num_joints
    Minv = jnp.linalg.inv(M)
    return jnp.block(
        [[jnp.zeros((N, N), q.dtype), jnp.eye(N, dtype=q.dtype)], [-Minv @ K_c, -Minv @ D_c]]
    )


class ClosedLoopEigen(NamedTuple):
    """Eigenvalues of the linearised closed loop at one configuration.

    eigenvalues: (2(N - k),) complex, 1/s, self-motion modes removed, sorted by real part
        (descending).
    max_real: () the largest real part among them, 1/s (< 0: locally asymptotically stable
        apart from the self-motion drift).
    self_motion_dim: k, the dimension of the removed self-motion subspace (n - 3 = 1 for a
        4-joint arm on a 3-D tip task).
    all_eigenvalues: (2N,) complex eigenvalues of the full A_cl, including the near-zero
        self-motion pairs (for reference).
    """

    eigenvalues: np.ndarray
    max_real: float
    self_motion_dim: int
    all_eigenvalues: np.ndarray


@jax.jit
def _loop_parts(robot: Robot, q: jax.Array, Kp: jax.Array, Kv: jax.Array, Kn=None, Dn=None):
    return closed_loop_matrices(robot, q, Kp, Kv, Kn, Dn)


def joint_gain_matrix(gain, n: int, name: str = "gain") -> jax.Array:
    """An (n, n) joint-space gain from a scalar, an (n,) diagonal or an (n, n) matrix."""
    g = jnp.asarray(gain, dtype=jnp.float64)
    if g.ndim == 0:
        return g * jnp.eye(n)
    if g.shape == (n,):
        return jnp.diag(g)
    if g.shape == (n, n):
        return g
    raise ValueError(
        f"{name} must be a scalar, a ({n},) diagonal or a ({n}, {n}) matrix; got shape {g.shape}"
    )


def self_motion_basis(K_c: np.ndarray, D_c: np.ndarray, rtol: float = SELF_MOTION_RTOL):
    """(N, k) orthonormal self-motions (null([K_c; D_c])) and (N, N - k) their complement."""
    stacked = np.concatenate([K_c, D_c], axis=0)
    _, s, Vt = np.linalg.svd(stacked)
    rank = int(np.sum(s > rtol * s[0]))
    return Vt[rank:].T, Vt[:rank].T


def reduced_state_matrix(
    M: np.ndarray, D_c: np.ndarray, K_c: np.ndarray, W: np.ndarray
) -> np.ndarray:
    """(2r, 2r) the state matrix compressed onto ``(W, 0), (0, W)``, W (N, r) orthonormal."""
    Minv = np.linalg.inv(M)
    r = W.shape[1]
    return np.block([[np.zeros((r, r)), np.eye(r)], [-W.T @ Minv @ K_c @ W, -W.T @ Minv @ D_c @ W]])


def closed_loop_eigenvalues(robot: Robot, q, Kp, Kv, Kn=None, Dn=None) -> ClosedLoopEigen:
    """Eigenvalues of the eq.-24 loop linearised about the rest state (q, 0), self-motion removed.

    Args:
        robot: the model.
        q: (N,) configuration with the passive joints at equilibrium, rad; r_d = r(q).
        Kp: task stiffness, N/m: scalar, (3,) diagonal or (3, 3).
        Kv: task damping, N s/m: same forms.
        Kn, Dn: the null-space term of :func:`null_space_torque` (N m/rad, N m s/rad: scalar,
            (n,) or (n, n); None: none), with its reference configuration at q.

    Returns:
        :class:`ClosedLoopEigen`. The self-motion subspace (module docstring) is found as the
        null space of ``[K_c; D_c]`` (singular values below ``SELF_MOTION_RTOL`` times the
        largest) and projected out exactly, so no threshold is applied to eigenvalues.
    """
    q = jnp.asarray(q, robot.dtype)
    _check_rest(robot, q)
    n = len(robot.active_index)
    null = [
        None if g is None else joint_gain_matrix(g, n, name) for g, name in ((Kn, "Kn"), (Dn, "Dn"))
    ]
    M, D_c, K_c = (
        np.asarray(x)
        for x in _loop_parts(robot, q, gain_matrix(Kp, "Kp"), gain_matrix(Kv, "Kv"), *null)
    )
    Nn, W = self_motion_basis(K_c, D_c)
    lam = np.linalg.eigvals(reduced_state_matrix(M, D_c, K_c, W))
    lam = lam[np.argsort(-lam.real)]
    N = robot.num_joints
    A_full = np.block(
        [[np.zeros((N, N)), np.eye(N)], [-np.linalg.solve(M, K_c), -np.linalg.solve(M, D_c)]]
    )
    return ClosedLoopEigen(lam, float(lam.real.max()), Nn.shape[1], np.linalg.eigvals(A_full))


def _check_rest(robot: Robot, q: jax.Array) -> None:
    if q.shape != (robot.num_joints,):
        raise ValueError(f"q must have shape ({robot.num_joints},), got {q.shape}")
    p = np.asarray(robot.passive_index)
    off = np.abs(np.asarray(q)[p] - np.asarray(robot.equilibrium))
    if np.any(~np.isfinite(np.asarray(q))):
        raise ValueError("q contains NaN or inf (unreachable tip?)")
    if off.max() > 1e-9:
        raise ValueError(
            "the linearisation point must have the passive joints at their "
            f"equilibrium {np.asarray(robot.equilibrium).tolist()}, got "
            f"{np.asarray(q)[p].tolist()}"
        )


class _GainFamily:
    """The loop matrices of one configuration for gains (alpha Kp, alpha Kv), affine in alpha."""

    def __init__(self, robot: Robot, q, Kp, Kv):
        q = jnp.asarray(q, robot.dtype)
        _check_rest(robot, q)
        zero = jnp.zeros((3, 3))
        self.M, self.D0, self.K0 = (np.asarray(x) for x in _loop_parts(robot, q, zero, zero))
        _, D1, K1 = (
            np.asarray(x)
            for x in _loop_parts(robot, q, gain_matrix(Kp, "Kp"), gain_matrix(Kv, "Kv"))
        )
        self.dD, self.dK = D1 - self.D0, K1 - self.K0
        _, self.W = self_motion_basis(K1, D1)

    def max_real(self, alpha: float) -> float:
        A = reduced_state_matrix(
            self.M, self.D0 + alpha * self.dD, self.K0 + alpha * self.dK, self.W
        )
        return float(np.linalg.eigvals(A).real.max())


def max_real_over_gains(robot: Robot, q, Kp, Kv, alphas) -> np.ndarray:
    """(A,) largest real part (1/s, self-motion excluded) for gains (alpha Kp, alpha Kv)."""
    family = _GainFamily(robot, q, Kp, Kv)
    return np.array([family.max_real(float(a)) for a in np.asarray(alphas).reshape(-1)])


def stability_margin(
    robot: Robot, q, Kp, Kv, lo: float = 1e-3, cap: float = 1e3, scan: int = 49, iters: int = 30
) -> float:
    """Largest alpha such that gains (alpha' Kp, alpha' Kv) keep the linearised loop stable for
    every alpha' in [lo, alpha] (dimensionless).

    The loop is checked on a log grid of ``scan`` multipliers from ``lo`` to ``cap``; the first
    unstable one and its stable predecessor bracket the margin, refined by ``iters`` bisection
    steps in log(alpha). Returns ``cap`` when stable over the whole grid and ``lo`` when already
    unstable at ``lo`` (the result is clipped to [lo, cap]). Stability need not be monotone in
    alpha (the paper's worst configuration is unstable for about 0.06 < alpha < 8.5 and stable
    again above), hence "the first crossing". "Stable": largest real part < -1e-9 1/s.
    """
    family = _GainFamily(robot, q, Kp, Kv)

    def stable(alpha: float) -> bool:
        return family.max_real(alpha) < -1e-9

    grid = np.geomspace(lo, cap, scan)
    if not stable(grid[0]):
        return float(lo)
    prev = grid[0]
    for alpha in grid[1:]:
        if not stable(alpha):
            a, b = np.log(prev), np.log(alpha)
            for _ in range(iters):
                mid = 0.5 * (a + b)
                a, b = (mid, b) if stable(np.exp(mid)) else (a, mid)
            return float(np.exp(a))
        prev = alpha
    return float(cap)


# -- nonlinear simulation -------------------------------------------------------------------


class Simulation(NamedTuple):
    """A closed-loop trajectory.

    t: (T,) s. q: (T, N) rad. qd: (T, N) rad/s. tip_error: (T, 3) r(q) - r_d, m, world frame.
    stats: solver statistics (num_steps, num_accepted_steps, num_rejected_steps, result,
        result, solver, rtol, atol, stop_error; terminated: the tip error exceeded
        ``stop_error`` and the integration stopped early, t ends at the last sample before).
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    tip_error: np.ndarray
    stats: dict


def release_state(robot: Robot, q_d, tip_offset) -> jax.Array:
    """(N,) a configuration near q_d whose tip is ~``tip_offset`` (3,) m from r(q_d).

    The active joints move by the minimum-norm ``J_v^+ tip_offset``; the passive joints stay at
    equilibrium. Released with zero velocity this is the "tip released from the neighbourhood
    of the desired position" of Figs. 6 and 7.
    """
    q_d = jnp.asarray(q_d, robot.dtype)
    a = jnp.asarray(robot.active_index)
    J_v = tip_jacobian(robot, q_d)[:, a]
    dq_a = jnp.linalg.pinv(J_v) @ jnp.asarray(tip_offset, robot.dtype)
    return q_d.at[a].add(dq_a)


_RESULT_NAMES = {int(item._value): name for name, item in diffrax.RESULTS._name_to_item.items()}

_SOLVERS = {
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
    "dopri8": diffrax.Dopri8,
    "kvaerno5": diffrax.Kvaerno5,
}


def integrate(rhs, too_far, y0, ts, rtol, atol, solver_name: str, max_steps: int):
    """Integrate ``x' = rhs(t, x, args)`` from ``y0`` (2N,) over ``ts`` (S,) s with the adaptive
    solver ``solver_name``, stopping where ``too_far(t, y, args)`` turns true (the state then
    NaN); (ys (S, 2N), solver stats, diffrax result code). Shared by :func:`simulate` and the
    tracking loop (:mod:`racjax.tracking`)."""
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(rhs),
        _SOLVERS[solver_name](),
        t0=ts[0],
        t1=ts[-1],
        dt0=1e-5,
        y0=y0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        max_steps=max_steps,
        throw=False,
        event=diffrax.Event(too_far),
    )
    return sol.ys, sol.stats, sol.result._value


def _solve(
    robot, y0, r_d, Kp, Kv, control, ts, stop_error, rtol, atol, solver_name: str, max_steps: int
):
    # ``control`` (0 or 1, traced) scales the active torque: one compilation serves both the
    # controlled loop and the free arm.
    N = robot.num_joints

    def rhs(t, x, args):
        return closed_loop_rhs(robot, x, r_d, Kp, Kv, control)

    def too_far(t, y, args, **kwargs):
        return jnp.linalg.norm(tip_position(robot, y[:N]) - r_d) > stop_error

    return integrate(rhs, too_far, y0, ts, rtol, atol, solver_name, max_steps)


_solve_jit = jax.jit(_solve, static_argnames=("solver_name", "max_steps"))


def simulate(
    robot: Robot,
    r_d,
    q0,
    qd0=None,
    duration: float = 0.5,
    samples: int = 501,
    Kp=8.0e4,
    Kv=2.4e3,
    controlled: bool = True,
    solver: str = "tsit5",
    rtol: float = 1e-8,
    atol: float = 1e-10,
    max_steps: int = 200_000,
    stop_error: float = 0.1,
) -> Simulation:
    """Integrate the nonlinear closed loop (eqs. 1, 2, 24) with diffrax, adaptive steps.

    Args:
        robot: the model.
        r_d: (3,) desired tip, m.
        q0, qd0: (N,) initial angles (rad) and velocities (rad/s; default zero).
        duration: s; samples: number of equally spaced output times in [0, duration].
        Kp, Kv: eq. 24 gains (scalar, (3,) or (3, 3)), N/m and N s/m.
        controlled: False applies zero torque to the active joints (free arm on its spring).
        solver: "tsit5" (default, explicit 5th order), "dopri5", "dopri8" or "kvaerno5" (stiff).
        rtol, atol: the PID step-size controller's tolerances on the state (rad, rad/s).
        max_steps: solver step budget (``stats["result"]`` says if it ran out).
        stop_error: stop early when |r(q) - r_d| exceeds this, m (a diverging loop).

    Returns:
        :class:`Simulation`.
    """
    if solver not in _SOLVERS:
        raise ValueError(f"solver must be one of {sorted(_SOLVERS)}, got {solver!r}")
    if not duration > 0:
        raise ValueError(f"duration must be > 0 s, got {duration}")
    N = robot.num_joints
    q0 = jnp.asarray(q0, robot.dtype)
    qd0 = jnp.zeros(N, robot.dtype) if qd0 is None else jnp.asarray(qd0, robot.dtype)
    if q0.shape != (N,) or qd0.shape != (N,):
        raise ValueError(f"q0 and qd0 must have shape ({N},), got {q0.shape}, {qd0.shape}")
    r_d = jnp.asarray(r_d, robot.dtype)
    ts = jnp.linspace(0.0, float(duration), int(samples))
    ys, stats, result = _solve_jit(
        robot,
        jnp.concatenate([q0, qd0]),
        r_d,
        gain_matrix(Kp, "Kp"),
        gain_matrix(Kv, "Kv"),
        1.0 if controlled else 0.0,
        ts,
        float(stop_error),
        float(rtol),
        float(atol),
        solver_name=solver,
        max_steps=int(max_steps),
    )
    t_out, q, qd, info = solver_output(robot, ts, ys, stats, result, max_steps)
    info.update(
        controlled=bool(controlled),
        solver=solver,
        rtol=float(rtol),
        atol=float(atol),
        stop_error=float(stop_error),
    )
    tips = np.asarray(jax.vmap(lambda x: tip_position(robot, x))(jnp.asarray(q)))
    return Simulation(t_out, q, qd, tips - np.asarray(r_d), info)


def solver_output(robot: Robot, ts, ys, stats, result, max_steps: int):
    """(t (T,), q (T, N), qd (T, N), stats dict) of a diffrax solve saved at ``ts``, the
    samples after an early stop dropped (``stats["terminated"]``); RuntimeError when diffrax
    failed (e.g. out of steps)."""
    N = robot.num_joints
    ys = np.asarray(ys)
    # After an early stop (stop_error) diffrax fills the later samples with inf: drop them.
    finite = np.all(np.isfinite(ys), axis=1)
    keep = int(np.argmin(finite)) if not finite.all() else ys.shape[0]
    t_out, ys = np.asarray(ts)[:keep], ys[:keep]
    q, qd = ys[:, :N], ys[:, N:]
    info: dict[str, object] = {
        k: int(np.asarray(stats[k]))
        for k in ("num_steps", "num_accepted_steps", "num_rejected_steps")
    }
    code = int(np.asarray(result))
    info.update(result=_RESULT_NAMES.get(code, str(code)), terminated=keep < len(finite))
    if info["result"] not in ("successful", "event_occurred"):
        raise RuntimeError(
            f"diffrax stopped with {info['result']!r} after {info['num_steps']} "
            f"steps (max_steps={max_steps}); try solver='kvaerno5' or looser "
            "tolerances"
        )
    return t_out, q, qd, info


# -- operating points -----------------------------------------------------------------------


class OperatingPoint(NamedTuple):
    """Where the arm rests at a desired tip: r_d (3,) m, q (N,) rad (passive joints at
    equilibrium, r(q) = r_d), arm_angle () rad in [0, 2 pi), branch (the IK branch: the
    general route's branch index, 0 on the analytic route's canonical branch), route
    (the arm kind's family, :attr:`racjax.batch.route.ArmKind.family`: ``"analytic"``,
    spherical shoulder, :func:`racjax.arm_angle_ik`; ``"general"``, the numerical IK of
    :mod:`racjax.batch.general`), measure () the RAC measure at q (mode 0,
    lowest frequency), m/N, and choice ("best", "worst" or "given")."""

    r_d: np.ndarray
    q: np.ndarray
    arm_angle: float
    branch: int
    route: str
    measure: float
    choice: str


def arm_angle_route(robot: Robot) -> Route:
    """The robot's :class:`racjax.batch.route.Route` (``route.kind.family``: ``"analytic"``,
    a spherical shoulder, or ``"general"``, a general four-joint arm), or ValueError saying
    why the robot has no arm-angle IK."""
    route = route_of(robot)
    if route.problem is not None:
        raise ValueError(route.problem)
    return route


def configurations_at(robot: Robot, tips, arm_angles) -> tuple[np.ndarray, np.ndarray]:
    """(q (T, N) rad, branch (T,) int) at tips (T, 3) m and arm angles (T,) rad: the analytic
    arm-angle IK (branch 0), or on a general arm the best IK branch at that arm angle (the
    general route's branch tables, :func:`racjax.batch.general.q_at`). NaN and branch -1 where
    the tip is not reached at that angle."""
    from .batch import general as gen
    from .ik.arm_angle import arm_angle_ik

    tips = jnp.asarray(tips, robot.dtype).reshape(-1, 3)
    psi = jnp.asarray(arm_angles, robot.dtype).reshape(-1)
    if arm_angle_route(robot).kind.general:
        q, branch = gen.q_at(robot, gen.tables(robot, tips), psi)
        return np.asarray(q), np.asarray(branch, np.int64)
    q_ik, ok_ik = jax.jit(jax.vmap(lambda t, p: arm_angle_ik(robot, t, p)))(tips, psi)
    ok = np.asarray(ok_ik)
    return np.where(ok[:, None], np.asarray(q_ik), np.nan), np.where(ok, 0, -1).astype(np.int64)


def operating_point(robot: Robot, r_d, arm_angle="best") -> OperatingPoint:
    """The rest configuration at the desired tip r_d (3,) m for ``arm_angle``.

    ``"best"`` / ``"worst"``: the maximum / minimum of the RAC measure over the arm angle
    (:func:`racjax.best_arm_angle`, refined by Newton steps; q of the best from its result;
    the worst's q from :func:`configurations_at`, on a general arm the best branch at that
    angle); a number: that arm angle, rad (any real; reported in [0, 2 pi)). Works for every
    robot with an arm-angle IK, general four-joint arms included (:func:`arm_angle_route`).

    Raises:
        ValueError: no arm-angle IK, bad ``arm_angle``, or r_d not reached.
    """
    from .ik.arm_angle import wrap_arm_angle
    from .rac.measure import rac_measure
    from .redundancy.resolver import best_arm_angle

    route = arm_angle_route(robot)
    tip = np.asarray(r_d, np.float64).reshape(-1)
    if tip.shape != (3,) or not np.all(np.isfinite(tip)):
        raise ValueError(f"r_d must be 3 finite numbers (m), got {np.asarray(r_d).tolist()}")
    if isinstance(arm_angle, str) and arm_angle in ("best", "worst"):
        res = best_arm_angle(robot, tip[None])
        if not bool(res.valid[0]):
            raise ValueError(f"r_d {tip.tolist()}: no valid (reachable, non-singular) arm angle")
        if arm_angle == "best":
            psi, q, branch = float(res.arm_angle[0]), np.asarray(res.q[0]), int(res.branch[0])
        else:
            psi = float(res.worst_arm_angle[0])
            qs, branches = configurations_at(robot, tip[None], [psi])
            q, branch = qs[0], int(branches[0])
        choice = arm_angle
    else:
        try:
            psi = float(arm_angle)
        except (TypeError, ValueError):
            raise ValueError(
                f"arm_angle {arm_angle!r}: expected 'best', 'worst' or a number (rad)"
            ) from None
        if not np.isfinite(psi):
            raise ValueError(f"arm_angle {arm_angle!r} is not finite")
        qs, branches = configurations_at(robot, tip[None], [psi])
        q, branch, choice = qs[0], int(branches[0]), "given"
    if branch < 0 or not np.all(np.isfinite(q)):
        raise ValueError(
            f"r_d {tip.tolist()} is out of reach of {robot.name!r} at arm angle {psi:.6g} rad"
        )
    measure = float(np.asarray(jax.jit(rac_measure)(robot, jnp.asarray(q)))[0])
    label = route.kind.family
    return OperatingPoint(tip, q, float(wrap_arm_angle(psi)), branch, label, measure, choice)
