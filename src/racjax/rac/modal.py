"""Modal analysis of the linearised task-space plant P(s) (eqs. 4-17), one configuration.

Two routes give the same natural frequencies omega_i, damping ratios zeta_i, vibration residues
R_i and rigid residue R_0 of eq. 15:

* ``method="reduced"`` (default): eliminate the active joints (they carry no stiffness) through
  the Schur complement of M_aa (the active accelerations are eliminated from the linearised
  equations of motion, leaving an m-dimensional passive system)::

      P(s) = J_v M_aa^-1 J_v^T / s^2 - (J_p - G) (S s^2 + D_pp s + K_pp)^-1 G^T
      G = J_v M_aa^-1 M_ap (3, m),   S = M_pp - M_pa M_aa^-1 M_ap (m, m)

  Exact for m = 1 with any damping and for m > 1 with proportional damping (D_pp a combination
  of S and K_pp); otherwise modal damping is approximated by phi_i^T D_pp phi_i. One LDL^T
  factorisation of M_aa and, for m > 1, a symmetric m x m eigenproblem (closed form for
  m = 2, Jacobi beyond), all unrolled into element-wise jnp (:mod:`racjax.util.smallmat`): no
  LAPACK or cuSOLVER custom calls, so ``vmap``/``grad`` of it cannot hit jaxlib's batched
  LAPACK (whose CPU ParallelBatchMap was seen to deadlock). Each residue is rank one,
  ``R_i = -c_i b_i^T`` with ``c_i = (J_p - G) phi_i`` and ``b_i = G phi_i``.
* ``method="state_space"``: the literal route of the paper: A, B, C of eqs. 8-10, eigenvalues
  with right and left eigenvectors (``jnp.linalg.eig``, CPU only, not differentiable),
  residues by eq. 17. The exact general reference, also for non-proportional damping.

Singular configurations (M_aa numerically singular, e.g. at the gimbal lock of an Euler-angle
shoulder, or the arm at a kinematic singularity, e.g. a straight elbow) are flagged:
``singular`` is True and every output is NaN. Thresholds by precision:
:func:`singularity_thresholds`
(:data:`MASS_RCOND_MIN`, :data:`JACOBIAN_RCOND_MIN` for float64, the ``_F32`` ones below).
"""

from __future__ import annotations

import functools
from functools import partial
from typing import Literal, NamedTuple, TypeAlias

import jax
import jax.numpy as jnp
from jax.typing import DTypeLike

from .._typing import (
    ComplexScalar,
    InputMatrix,
    JointVector,
    OutputMatrix,
    StateMatrix,
    TransferMatrix,
)
from ..model.robot import Robot
from ..rbd.dynamics import mass_matrix
from ..rbd.kinematics import tip_jacobian
from ..util import smallmat

# Singular flags (:func:`singularity_flag`) and where their thresholds sit. Measured on the
# paper robot (tests/test_modal.py, test_precision.py check the consequences):
#
# * Mass test, min LDL^T pivot / max diagonal of M_aa. M_aa is singular at the Euler gimbal
#   lock of the shoulder (theta_y = +-pi/2: shoulder_x || shoulder_rot), a coordinate artefact:
#   G, S, R_0 and the measure are regular there (the fast kernel, which uses other active
#   coordinates, gives the continuous value) but this route divides by the pivots, and the
#   relative error of w grows like ~2 eps / (pivot ratio) (measured against the fast kernel,
#   40 configurations per distance; the ratio is ~0.4 d^2 at a distance d (rad) from the lock).
#   The threshold is where that error would exceed ~5e-7 (float64: ratio 1e-9, |d| < 5e-5 rad
#   flagged) or ~3e-3 (float32: ratio 1e-4, |d| < 1.6e-2 rad flagged; float32 at 1e-5, the
#   former value, gave errors of 1e-2 and above). The random reachable sample of
#   tests/test_precision.py stays above 3.7e-4 (checked there), so ordinary
#   workspace is not flagged in either precision.
# * Jacobian test, sigma_min / sigma_max of the task-space mobility (sqrt of the eigenvalues of
#   R_0 = J_v M_aa^-1 J_v^T): 0.61 d at a distance d from the straight elbow, independent of
#   the shoulder angles. The measure itself stays regular through a straight elbow (c, b and S
#   do not involve J_v's rank), so this is a physical rather than a numerical limit: the
#   arm cannot move the tip along itself and the task-space controller the measure is for
#   loses a direction. The thresholds keep the flagged band narrow (float64: |d| < 1.6e-6 rad;
#   float32: |d| < 1.6e-4 rad, as the fast kernel's test) and far above the resolution of the
#   one-sided Jacobi singular values (~1e-16 and ~1e-7 of sigma_max). The former test on
#   sigma(J_v) itself flagged healthy configurations: next to a gimbal lock J_v's Euler-rate
#   columns are nearly parallel and sigma_min(J_v) ~ d_lock x d_elbow (1e-3 rad from both gave
#   ~1e-6 and NaN, where the fast route gives -0.123).

#: smallest accepted (min LDL^T pivot of M_aa) / (max diagonal entry of M_aa), float64
MASS_RCOND_MIN = 1e-9
#: smallest accepted sigma_min / sigma_max of the task-space mobility, float64
JACOBIAN_RCOND_MIN = 1e-6
#: the same thresholds for float32 (and lower) precision
MASS_RCOND_MIN_F32 = 1e-4
JACOBIAN_RCOND_MIN_F32 = 1e-4


#: the two routes of :func:`modal_analysis` (module docstring)
ModalMethod: TypeAlias = Literal["reduced", "state_space"]


def singularity_thresholds(dtype: DTypeLike) -> tuple[float, float]:
    """(mass, Jacobian) thresholds of :func:`singularity_flag` for computations in ``dtype``."""
    if jnp.finfo(dtype).eps < 1e-10:
        return MASS_RCOND_MIN, JACOBIAN_RCOND_MIN
    return MASS_RCOND_MIN_F32, JACOBIAN_RCOND_MIN_F32


class Modes(NamedTuple):
    """Modal decomposition of P(s) at one configuration (m vibration modes, 3-D task).

    omega: (m,) natural frequencies, rad/s, ascending.
    zeta: (m,) damping ratios.
    residues: (m, 3, 3) vibration residue matrices R_i (eq. 17), m/N.
    rigid_residue: (3, 3) R_0 = J_v M_aa^-1 J_v^T (eq. 16), m/(N s^2).
    c, b: (m, 3) rank-one factors, R_i = -c_i b_i^T (reduced route; NaN for state_space).
    singular: () bool, True where the configuration is singular (then all of the above NaN).
    """

    omega: jax.Array
    zeta: jax.Array
    residues: jax.Array
    rigid_residue: jax.Array
    c: jax.Array
    b: jax.Array
    singular: jax.Array


class Partition(NamedTuple):
    """M and J split into passive (p) and active (a) blocks at one configuration."""

    M_pp: jax.Array  # (m, m)
    M_pa: jax.Array  # (m, n)
    M_aa: jax.Array  # (n, n)
    J_p: jax.Array  # (3, m)
    J_v: jax.Array  # (3, n)


@jax.jit
def partition(robot: Robot, q: jax.Array) -> Partition:
    """Blocks of M(q) and J(q) for the passive and active joints."""
    M = mass_matrix(robot, q)
    J = tip_jacobian(robot, q)
    p = jnp.asarray(robot.passive_index)
    a = jnp.asarray(robot.active_index)
    return Partition(M[p][:, p], M[p][:, a], M[a][:, a], J[:, p], J[:, a])


def run_after(x: jax.Array, dependency: jax.Array) -> jax.Array:
    """x, made data-dependent on ``dependency`` (NaN where its first element is NaN).

    Orders independent LAPACK custom calls of one program (an ``optimization_barrier`` does
    not survive to the CPU runtime's scheduling): on jaxlib 0.10.2's CPU backend two
    independent batched LAPACK kernels of one vmapped program may start at once and each
    wait for the other's share of the intra-op thread pool (a deadlock; see
    :func:`singularity_flag`). Use it in your own jitted programs that vmap two independent
    modal analyses or other LAPACK calls: ``b = run_after(b, a_result)`` before the second.
    """
    return jnp.where(jnp.isnan(jnp.real(dependency.ravel()[0])), jnp.nan, x)


def singularity_flag(M_aa: jax.Array, J_v: jax.Array) -> jax.Array:
    """() bool: True where M_aa (n, n) is numerically singular or the arm is at a kinematic
    singularity (thresholds by precision: :func:`singularity_thresholds`).

    Two tests, without LAPACK (:mod:`racjax.util.smallmat`: this runs under ``vmap`` and
    ``grad``), on inputs under ``stop_gradient`` (a flag has no derivative):

    * mass: min LDL^T pivot of M_aa <= ``mass_min`` x max diagonal entry of M_aa (NaN counts
      as singular); for a symmetric positive definite matrix the smallest pivot is between
      lambda_min and the smallest diagonal entry, and it is what the factorisation divides by;
    * Jacobian: sigma_min / sigma_max <= ``jac_min`` for the singular values of
      ``D^-1/2 L^-1 J_v^T`` (n, 3), i.e. sqrt(lambda(R_0)) of the rigid residue
      R_0 = J_v M_aa^-1 J_v^T. R_0 is the task-space mobility of the arm and does not depend
      on how the active joints are parametrised, so the test sees the physical rank deficiency
      of J_v (straight or folded elbow) but not the Euler-angle artefact that makes J_v itself
      ill-conditioned next to a gimbal lock (sigma(J_v) ~ d_lock x d_elbow there). Singular
      values by one-sided Jacobi (accurate to ~eps sigma_max, as an SVD).
    """
    mass_min, jac_min = singularity_thresholds(M_aa.dtype)
    M_aa, J_v = jax.lax.stop_gradient(M_aa), jax.lax.stop_gradient(J_v)
    n = M_aa.shape[0]
    L, D = smallmat.ldl(smallmat.rows(M_aa))
    diag_max = functools.reduce(jnp.maximum, [M_aa[i, i] for i in range(n)])
    piv_min = functools.reduce(jnp.minimum, D)
    bad_m = ~(piv_min > mass_min * diag_max)  # NaN input counts as singular
    # Where M_aa is not positive definite the Jacobian test is meaningless (bad_m decides);
    # unit pivots keep it finite there.
    D = [jnp.where(bad_m, 1.0, d) for d in D]
    Z = smallmat.unit_lower_solve(L, smallmat.rows(J_v.T))  # L^-1 J_v^T (n, 3)
    cols = [[Z[i][k] / jnp.sqrt(D[i]) for i in range(n)] for k in range(3)]
    sv = smallmat.jacobi_singular_values(cols)
    bad_j = ~(sv[0] > jac_min * sv[-1])  # NaN counts as singular
    return bad_m | bad_j


def _nan_if(flag: jax.Array, x: jax.Array) -> jax.Array:
    return jnp.where(flag, jnp.nan, x)


def _mask(modes: Modes) -> Modes:
    s = modes.singular
    return Modes._make([*(_nan_if(s, x) for x in modes[:-1]), s])


def reduced_modes(robot: Robot, q: jax.Array) -> Modes:
    """Modes by the Schur-complement reduction (see module docstring); no LAPACK calls."""
    blocks = partition(robot, q)
    singular = singularity_flag(blocks.M_aa, blocks.J_v)
    # Guard the factorisation so that singular inputs give NaN outputs, not NaN gradients
    # leaking into neighbouring (vmapped) configurations.
    n = blocks.M_aa.shape[0]
    M_aa = jnp.where(singular, jnp.eye(n, dtype=q.dtype), blocks.M_aa)
    # M_aa = L D L^T (unrolled, smallmat.ldl); with Y = D^-1/2 L^-1 [M_ap, J_v^T] every product
    # below is a Gram matrix, so S and R0 come out exactly symmetric (R0 also PSD) and one
    # forward substitution serves them all. D > 0 here (the flag guarantees it).
    m = robot.num_passive
    L, D = smallmat.ldl(smallmat.rows(M_aa))
    rhs = jnp.concatenate([blocks.M_pa.T, blocks.J_v.T], 1)  # (n, m + 3)
    Z = smallmat.unit_lower_solve(L, smallmat.rows(rhs))
    Y = smallmat.from_rows([[z / jnp.sqrt(D[i]) for z in Z[i]] for i in range(n)])
    Y_p, Y_v = Y[:, :m], Y[:, m:]  # L^-T-weighted M_ap (n, m) and J_v^T (n, 3)
    G = Y_v.T @ Y_p  # J_v M_aa^-1 M_ap, (3, m)
    S = blocks.M_pp - Y_p.T @ Y_p  # Schur complement, (m, m)
    R0 = Y_v.T @ Y_v  # J_v M_aa^-1 J_v^T, (3, 3)
    kp, kv = robot.stiffness, robot.damping
    if m == 1:
        s = S[0, 0]
        omega = jnp.sqrt(kp / s)
        zeta = kv / (2.0 * s * omega)
        phi = (1.0 / jnp.sqrt(s)).reshape(1, 1)
    else:
        # K phi = omega^2 S phi, phi^T S phi = 1, via the symmetric matrix K^-1/2 S K^-1/2:
        # closed form for m = 2, cyclic Jacobi beyond (smallmat); eigenvalues mu = 1/omega^2
        # in descending order (ascending omega).
        k_isqrt = 1.0 / jnp.sqrt(kp)
        Ssym = k_isqrt[:, None] * S * k_isqrt[None, :]
        if m == 2:
            mu, U = smallmat.eigh2(Ssym[0, 0], Ssym[0, 1], Ssym[1, 1])
            mu, V = jnp.stack(mu), jnp.array([[U[0][0], U[1][0]], [U[0][1], U[1][1]]])
        else:
            lam, V = smallmat.jacobi_eigh(Ssym)
            mu, V = lam[::-1], V[:, ::-1]
        omega = 1.0 / jnp.sqrt(mu)
        phi = k_isqrt[:, None] * V / jnp.sqrt(mu)[None, :]
        zeta = jnp.einsum("pi,p,pi->i", phi, kv, phi) / (2.0 * omega)
    c = ((blocks.J_p - G) @ phi).T  # (m, 3)
    b = (G @ phi).T  # (m, 3)
    residues = -jnp.einsum("ik,il->ikl", c, b)
    return _mask(Modes(omega, zeta, residues, R0, c, b, singular))


@jax.jit
def state_space_matrices(
    robot: Robot, q: JointVector
) -> tuple[StateMatrix, InputMatrix, OutputMatrix]:
    """A (2N, 2N), B (2N, 3), C (3, 2N) of eqs. 8-10 with state x = (qd, q - q_d)."""
    M = mass_matrix(robot, q)
    J = tip_jacobian(robot, q)
    N = robot.num_joints
    p = jnp.asarray(robot.passive_index)
    a = jnp.asarray(robot.active_index)
    D = jnp.zeros((N, N), q.dtype).at[p, p].set(robot.damping)
    K = jnp.zeros((N, N), q.dtype).at[p, p].set(robot.stiffness)
    Minv = jnp.linalg.inv(M)
    A = jnp.block([[-Minv @ D, -Minv @ K], [jnp.eye(N, dtype=q.dtype), jnp.zeros((N, N), q.dtype)]])
    E_a = jnp.zeros((N, len(robot.active_index)), q.dtype).at[a, jnp.arange(a.size)].set(1.0)
    B = jnp.concatenate([Minv @ E_a @ J[:, a].T, jnp.zeros((N, 3), q.dtype)], axis=0)
    C = jnp.concatenate([jnp.zeros((3, N), q.dtype), J], axis=1)
    return A, B, C


def state_space_modes(robot: Robot, q: jax.Array) -> Modes:
    """Modes by the literal eigendecomposition of A (eqs. 12-17). CPU only."""
    A, B, C = state_space_matrices(robot, q)
    m = robot.num_passive
    lam, U = jnp.linalg.eig(A)
    lam_t, W = jnp.linalg.eig(run_after(A.T, lam))  # one LAPACK call at a time (run_after)
    # The 2m vibration poles are the non-zero ones; keep the upper half-plane member of each pair.
    order = jnp.argsort(-jnp.abs(lam))[: 2 * m]
    upper = order[jnp.argsort(-jnp.imag(lam[order]))][:m]
    lam_k = lam[upper]
    u = U[:, upper]
    # Left eigenvector w^T A = lam w^T: the right eigenvector of A^T with the same eigenvalue.
    match = jnp.argmin(jnp.abs(lam_t[None, :] - lam_k[:, None]), axis=1)
    w = W[:, match]
    r = jnp.einsum("ik,lk->kil", C @ u, (w.T @ B).T) / jnp.einsum("ik,ik->k", w, u)[:, None, None]
    residues = -2.0 * jnp.real(jnp.conj(lam_k)[:, None, None] * r)
    omega = jnp.abs(lam_k)
    zeta = -jnp.real(lam_k) / omega
    sort = jnp.argsort(omega)
    blocks = partition(robot, q)
    singular = singularity_flag(run_after(blocks.M_aa, lam_t), blocks.J_v)
    M_aa = jnp.where(singular, jnp.eye(blocks.M_aa.shape[0], dtype=q.dtype), blocks.M_aa)
    R0 = blocks.J_v @ jnp.linalg.solve(M_aa, blocks.J_v.T)
    nan = jnp.full((m, 3), jnp.nan, q.dtype)
    return _mask(
        Modes(omega[sort], zeta[sort], residues[sort], 0.5 * (R0 + R0.T), nan, nan, singular)
    )


@partial(jax.jit, static_argnames=("method",))
def modal_analysis(robot: Robot, q: JointVector, method: ModalMethod = "reduced") -> Modes:
    """Natural frequencies, damping ratios and residues of P(s, q) (eq. 15) at one configuration.

    Args:
        robot: the model.
        q: (N,) joint angles, rad (chain order; passive joints normally at equilibrium).
        method: ``"reduced"`` (default; differentiable, GPU) or ``"state_space"`` (literal).

    Returns:
        :class:`Modes` with modes ordered by natural frequency; NaN and ``singular=True`` at
        singular configurations.
    """
    if method == "reduced":
        return reduced_modes(robot, q)
    if method == "state_space":
        return state_space_modes(robot, q)
    raise ValueError(f"method must be 'reduced' or 'state_space', got {method!r}")


@jax.jit
def transfer_matrix(robot: Robot, q: JointVector, s: ComplexScalar) -> TransferMatrix:
    """(3, 3) complex P(s) = C (sI - A)^-1 B of eq. 11 at one complex frequency s."""
    A, B, C = state_space_matrices(robot, q)
    eye = jnp.eye(A.shape[0], dtype=jnp.result_type(A.dtype, jnp.complex64))
    return C @ jnp.linalg.solve(s * eye - A, B.astype(eye.dtype))


@jax.jit
def modal_transfer_matrix(modes: Modes, s: ComplexScalar) -> TransferMatrix:
    """(3, 3) complex P(s) rebuilt from the modal sum of eq. 15."""
    den = s**2 + 2.0 * modes.zeta * modes.omega * s + modes.omega**2
    return modes.rigid_residue / s**2 + jnp.einsum("i,ikl->kl", 1.0 / den, modes.residues)
