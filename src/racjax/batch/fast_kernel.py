"""Fused batch kernel of the RAC measure over (tip, arm angle) pairs for shoulder-elbow arms.

The generic route (:func:`racjax.arm_angle_ik` + :func:`racjax.modal_analysis`, vmapped) builds
a 5 x 5 mass matrix and calls small LAPACK routines per configuration. This module computes
the same reduced quantities as :func:`racjax.rac.modal.reduced_modes`,

    G = J_v M_aa^-1 M_ap (3, m),  S = M_pp - M_pa M_aa^-1 M_ap (m, m),  J_p (3, m),

with scalar arithmetic on structure-of-arrays batches (every intermediate is a (B,) or (B, K)
array that XLA fuses into one loop), and shares almost all work across arm angles.

Why it is exact (each step is checked against the generic route in tests/test_grid.py):

1. G, S (and R_0) are invariant under an invertible reparametrisation of the active
   coordinates, q_a_dot = T q_a'_dot. The kernel uses the angular velocity of the upper arm
   relative to the base, in upper-arm axes, plus the elbow rate: no Euler-angle gimbal lock.
2. With the spherical shoulder free (zero active torque), a passive twist (Omega_j, V_j) taken at
   the shoulder centre s acts on the arm only through the translation V_j of s: the Omega part
   is absorbed by the shoulder. Hence ``S = S_base + V^T A V`` with A (3, 3) the articulated
   inertia of the arm at s, ``J_p - G = (I - H) V`` and ``G = Omega x (r - s) + H V`` with
   ``H = J_v M_aa^-1 C_V`` (3, 3).
3. For a fixed tip the whole arm rotates rigidly about n = (r - s)/|r - s| as psi varies, so
   M_aa, its factorisation, H and A are per-tip quantities; only the passive twists, seen from
   the arm, rotate by -psi. Every per-(tip, psi) input is therefore ``y0 + cos(psi) y1 +
   sin(psi) y2`` with per-tip vectors y0, y1, y2, and cos/sin are per arm angle.

Per (tip, psi) and m = 1 this leaves ~60 flops, two square roots and two divisions. For m > 1
the m x m problem K phi = omega^2 S phi is solved per (tip, psi): in closed form for m = 2
(:func:`racjax.util.smallmat.eigh2`), by batched ``jnp.linalg.eigh`` for m > 2 (slower, same
formulas).

Requirements (:func:`fast_path_reason` says why a robot does not qualify): ``arm_joints`` set,
all passive joints before the shoulder (joints 0..m-1), and massless gimbal links between the
three shoulder axes (true for the paper's robot and for any URDF that models a spherical joint
by massless frames).

Singular flags (the fast and generic routes differ only here; see :func:`fast_chunk`):
    * unreachable tip: same strict test as :func:`racjax.arm_angle_ik`;
    * J_v rank deficiency (straight or folded elbow): sigma_min/sigma_max of J_v in the
      coordinates above <= the Jacobian threshold of :func:`racjax.rac.modal.singularity_thresholds`
      (by precision); the generic route tests the mass-weighted J_v (the task-space
      mobility, see :func:`racjax.rac.modal.singularity_flag`), so the two flags differ in a
      thin band at the workspace boundary;
    * M_aa degenerate (only for pathological inertias): smallest LDL^T pivot <=
      the mass threshold of the same function x largest diagonal entry;
    * NOT the Euler gimbal lock of the shoulder joints, which the generic route flags (there its
      Euler-rate M_aa is singular) but which is a coordinate artefact: the physical
      configuration and its measure are regular there and the kernel returns the continuous value.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..ik.arm_angle import REFERENCE_DOWN, REFERENCE_FALLBACK
from ..model.robot import Robot
from ..rac.modal import singularity_thresholds
from ..rbd.kinematics import angular_jacobian, forward_kinematics, point_jacobian
from ..util import smallmat
from ..util.smallmat import eigh2

# ------------------------------------------------------------------------------------------
# small structure-of-arrays helpers: a "vector" is a tuple of 3 arrays of the batch shape


def _dot(x, y):
    return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]


def _cross(x, y):
    return (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])


def _add(*vs):
    return tuple(sum(v[i] for v in vs) for i in range(3))


def _scale(a, x):
    return (a * x[0], a * x[1], a * x[2])


def _matvec(M, x):
    """M: 3x3 nested tuples (rows) of arrays or floats, x: vector."""
    return tuple(M[i][0] * x[0] + M[i][1] * x[1] + M[i][2] * x[2] for i in range(3))


def _const_vec(x):
    return tuple(x[i] for i in range(3))


def fast_path_reason(robot: Robot) -> str | None:
    """None when :func:`fast_chunk` applies to ``robot``, else a sentence saying why not."""
    if len(robot.arm_joints) != 4:
        return "robot.arm_joints is not set (no spherical shoulder + elbow detected)"
    sliding = [n for n, p in zip(robot.joint_names, robot.prismatic) if p]
    if sliding:
        return f"the fused kernel assumes revolute joints; {sliding} are prismatic"
    s1, s2, _s3, _el = robot.arm_joints
    if tuple(robot.passive_index) != tuple(range(s1)):
        return "the passive joints are not exactly the joints before the shoulder"
    leaves = robot.numpy()
    for j in (s1, s2):
        if leaves["link_mass"][j] != 0.0 or np.any(leaves["link_inertia"][j] != 0.0):
            return f"the shoulder gimbal link moved by {robot.joint_names[j]!r} has mass or inertia"
    return None


# ------------------------------------------------------------------------------------------
# robot constants (tip independent; traced, so gradients w.r.t. robot leaves still flow)


class ArmConstants(NamedTuple):
    """Tip-independent constants of a shoulder-elbow arm for the fused kernel (traced leaves, so
    gradients with respect to the robot's leaves flow through them)."""

    s: jax.Array  #: (3,) shoulder centre s at the passive rest, world, m
    M_pp_base: jax.Array  #: (m, m) passive-block inertia of the base links alone, kg m^2
    Omega: jax.Array  #: (m, 3) passive joint axes, world
    V: jax.Array  #: (m, 3) velocity of s per unit passive rate, m/rad
    u0: jax.Array  #: (3,) elbow origin in the upper-arm frame (upper arm vector), m
    l2: jax.Array  #: () upper-arm length, m
    l3: jax.Array  #: () forearm length, m
    along: jax.Array  #: () elbow-IK constant (a_e.u_e)(a_e.f0), m^2
    A_over_rho: jax.Array  #: () elbow-IK constant A / rho
    B_over_rho: jax.Array  #: () elbow-IK constant B / rho
    rho: jax.Array  #: () elbow-IK constant sqrt(A^2 + B^2), m^2
    F: tuple[
        jax.Array, jax.Array, jax.Array
    ]  #: 3 x (3, 3): forearm rotation F(q5) = F0 + cos q5 F1 + sin q5 F2
    f0: jax.Array  #: (3,) tip in the forearm frame, m
    a_u: jax.Array  #: (3,) elbow axis in upper-arm axes
    m_u: jax.Array  #: () upper-arm mass, kg
    m_f: jax.Array  #: () forearm mass, kg
    c_u: jax.Array  #: (3,) upper-arm centre of mass, upper-arm frame, m
    I_uu: jax.Array  #: (3, 3) upper-arm inertia about s, kg m^2
    c_f: jax.Array  #: (3,) forearm centre of mass, forearm frame, m
    I_f: jax.Array  #: (3, 3) forearm inertia about its centre of mass, kg m^2
    Ifa: jax.Array  #: (3,) I_f a_e, kg m^2
    t_f0: jax.Array  #: (3,) forearm CoM velocity per unit elbow rate, forearm axes, m/rad
    m55: jax.Array  #: () elbow diagonal of the active inertia, kg m^2
    stiffness: jax.Array  #: (m,) passive stiffness, N m/rad


class TipFrame(NamedTuple):
    """Per-tip quantities of the fused kernel; every entry (B,) or nested tuples of (B,).

    n, u, v: the circle basis of the arm angle (world); n_u, u_u, v_u: the same in upper-arm axes;
    r_u: the tip relative to s in upper-arm axes (m); H: J_v M_aa^-1 C_V (3 x 3); A: the arm's
    articulated inertia at s (3 x 3, kg); ok: reachable and regular; reachable: within reach.
    """

    n: Any
    u: Any
    v: Any
    n_u: Any
    u_u: Any
    v_u: Any
    r_u: Any
    H: Any
    A: Any
    ok: Any
    reachable: Any


class TipCoefficients(NamedTuple):
    """Per-tip coefficients of the per-(tip, psi) inputs (see :func:`tip_coefficients`); a pytree
    whose leaves all have the leading tip axis (B,)."""

    c: Any  #: [m][3 (y0, y1, y2)][3 components] of (B,)
    b: Any  #: the same for b_j
    S: Any  #: {(i, j), i <= j: 6-tuple of (B,)}: coefficients of the reduced passive mass
    ok: Any  #: (B,) bool, reachable and regular
    stiffness: Any  #: (B, m) the robot's stiffness, repeated


def _robot_constants(robot: Robot) -> ArmConstants:
    s1, _s2, s3, el = robot.arm_joints
    m = robot.num_passive
    dtype = robot.dtype
    fr = forward_kinematics(robot, robot.rest_configuration())
    s = fr.W_p[s1]
    # M_pp of the base links alone (the arm's share is added per configuration).
    M_pp_base = jnp.zeros((m, m), dtype)
    for k in range(s1):
        Jc = point_jacobian(fr, fr.W_com[k], k)[:, :m]
        Jw = angular_jacobian(fr, k)[:, :m]
        W_I = fr.W_R[k] @ robot.link_inertia[k] @ fr.W_R[k].T
        M_pp_base = M_pp_base + robot.link_mass[k] * Jc.T @ Jc + Jw.T @ W_I @ Jw
    Omega = fr.W_axis[:m]  # (m, 3) passive axes, world
    V = jnp.cross(Omega, s[None, :] - fr.W_p[:m])  # (m, 3) velocity of s per unit passive rate
    u0, R_e, a_e, f0 = robot.origin_xyz[el], robot.origin_rot[el], robot.axis[el], robot.tip_xyz
    l2, l3 = jnp.linalg.norm(u0), jnp.linalg.norm(f0)
    # Elbow IK constants (as in arm_angle_ik): A cos q5 + B sin q5 = rhs.
    u_e = R_e.T @ u0
    along = (a_e @ u_e) * (a_e @ f0)
    A = u_e @ f0 - along
    B = u_e @ jnp.cross(a_e, f0)
    rho = jnp.sqrt(A**2 + B**2)
    # F(q5) = R_e Rot(a_e, q5) = F0 + cos q5 F1 + sin q5 F2.
    aa = jnp.outer(a_e, a_e)
    F0 = R_e @ aa
    F1 = R_e @ (jnp.eye(3, dtype=dtype) - aa)
    ax = jnp.array([[0.0, -a_e[2], a_e[1]], [a_e[2], 0.0, -a_e[0]], [-a_e[1], a_e[0], 0.0]], dtype)
    F2 = R_e @ ax  # R_e [a_e]_x
    m_u, m_f = robot.link_mass[s3], robot.link_mass[el]
    c_u, I_u = robot.link_com[s3], robot.link_inertia[s3]
    I_uu = I_u + m_u * (c_u @ c_u * jnp.eye(3, dtype=dtype) - jnp.outer(c_u, c_u))
    c_f, I_f = robot.link_com[el], robot.link_inertia[el]
    t_f0 = jnp.cross(a_e, c_f)  # forearm CoM velocity per unit elbow rate, forearm axes
    return ArmConstants(
        s=s,
        M_pp_base=M_pp_base,
        Omega=Omega,
        V=V,
        u0=u0,
        l2=l2,
        l3=l3,
        along=along,
        A_over_rho=A / rho,
        B_over_rho=B / rho,
        rho=rho,
        F=(F0, F1, F2),
        f0=f0,
        a_u=R_e @ a_e,
        m_u=m_u,
        m_f=m_f,
        c_u=c_u,
        I_uu=I_uu,
        c_f=c_f,
        I_f=I_f,
        Ifa=I_f @ a_e,
        t_f0=t_f0,
        m55=m_f * (t_f0 @ t_f0) + a_e @ I_f @ a_e,
        stiffness=robot.stiffness,
    )


# ------------------------------------------------------------------------------------------
# per-tip stage: IK at psi = 0 and the arm's reduced quantities in upper-arm axes


def _per_tip(k: ArmConstants, tips: jax.Array) -> TipFrame:
    """Per-tip quantities, every entry of shape (B,). See the module docstring."""
    dtype = tips.dtype
    one = jnp.ones(tips.shape[:1], dtype)
    s, l2, l3 = k.s, k.l2, k.l3
    d = tuple(tips[:, i] - s[i] for i in range(3))
    dist2 = _dot(d, d)
    dist = jnp.sqrt(jnp.where(dist2 > 0, dist2, 1.0))
    reachable = (dist > jnp.abs(l2 - l3)) & (dist < l2 + l3) & (dist2 > 0)
    # Unreachable tips get a harmless stand-in (mid-range distance) so every intermediate is
    # finite; their outputs are masked at the end.
    dist = jnp.where(reachable, dist, 0.5 * (jnp.abs(l2 - l3) + l2 + l3))
    n = _scale(1.0 / dist, d)
    n = tuple(
        jnp.where(reachable, n[i], 0.0) + jnp.where(reachable, 0.0, 1.0 if i == 0 else 0.0)
        for i in range(3)
    )
    # Circle basis of the arm-angle convention (u: elbow lowest at psi = 0).
    g_down = _const_vec(REFERENCE_DOWN)
    g_fall = _const_vec(REFERENCE_FALLBACK)
    nxg = _cross(n, g_down)
    use_fall = jnp.sqrt(_dot(nxg, nxg)) < 1e-6
    g = tuple(jnp.where(use_fall, g_fall[i], g_down[i]) * one for i in range(3))
    gn = _dot(g, n)
    uu = _add(g, _scale(-gn, n))
    uu = _scale(1.0 / jnp.sqrt(_dot(uu, uu)), uu)
    vv = _cross(n, uu)
    a = (l2**2 - l3**2 + dist**2) / (2.0 * dist)
    h = jnp.sqrt(jnp.maximum(l2**2 - a**2, 0.0))
    # Elbow angle without transcendental functions: q5 = atan2(B, A) - acos(x).
    x = jnp.clip((0.5 * (dist**2 - l2**2 - l3**2) - k.along) / k.rho, -1.0, 1.0)
    sx = jnp.sqrt(jnp.maximum(1.0 - x * x, 0.0))
    ca, sa = k.A_over_rho, k.B_over_rho
    c5 = ca * x + sa * sx
    s5 = sa * x - ca * sx
    F0, F1, F2 = k.F
    F = tuple(tuple(F0[i, j] + c5 * F1[i, j] + s5 * F2[i, j] for j in range(3)) for i in range(3))
    u0 = _const_vec(k.u0)
    Ff0 = _matvec(F, _const_vec(k.f0))
    r_u = _add(u0, Ff0)  # tip relative to s, upper-arm axes
    # Upper-arm axes of the world circle basis: n_u = r_u/|r|, u_u = (h t1 - a t2)/l2 with the
    # body triad t1 = u0/l2, t2 = normalise(r_u - (r_u.t1) t1) (cf. arm_angle_ik's _triad).
    t1 = _scale(1.0 / l2, u0)
    rt = _dot(r_u, t1)
    t2 = _add(r_u, _scale(-rt, t1))
    t2 = _scale(1.0 / jnp.sqrt(_dot(t2, t2)), t2)
    n_u = _add(_scale(a / l2, t1), _scale(h / l2, t2))
    u_u = _add(_scale(h / l2, t1), _scale(-a / l2, t2))
    v_u = _cross(n_u, u_u)
    r_u = _scale(dist, n_u)  # same point; keeps |r_u| consistent with the stand-in distance
    # Arm inertia about s in upper-arm axes; active coordinates (omega_rel (3), q5_dot).
    m_u, m_f = k.m_u, k.m_f
    c_u = _const_vec(k.c_u)
    rho_f = _add(u0, _matvec(F, _const_vec(k.c_f)))  # forearm CoM
    I_f = k.I_f
    FI = tuple(
        tuple(sum(F[i][p] * I_f[p, q] for p in range(3)) for q in range(3)) for i in range(3)
    )
    I_fu = tuple(
        tuple(sum(FI[i][q] * F[j][q] for q in range(3)) for j in range(3)) for i in range(3)
    )
    rf2 = _dot(rho_f, rho_f)
    I_oo = [
        [
            k.I_uu[i, j] + I_fu[i][j] + m_f * ((rf2 if i == j else 0.0) - rho_f[i] * rho_f[j])
            for j in range(3)
        ]
        for i in range(3)
    ]
    t_f = _matvec(F, _const_vec(k.t_f0))  # forearm CoM velocity per unit elbow rate
    rxt = _cross(rho_f, t_f)
    Ifa = _matvec(F, _const_vec(k.Ifa))
    c5o = [m_f * rxt[i] + Ifa[i] for i in range(3)]
    hm = _add(_scale(m_u, c_u), _scale(m_f, rho_f))  # first mass moment about s
    M = [
        [I_oo[0][0], I_oo[0][1], I_oo[0][2], c5o[0]],
        [I_oo[1][0], I_oo[1][1], I_oo[1][2], c5o[1]],
        [I_oo[2][0], I_oo[2][1], I_oo[2][2], c5o[2]],
        [c5o[0], c5o[1], c5o[2], k.m55 * one],
    ]
    # C_V (4, 3): coupling of the active coordinates with a translation of s.
    CV = [
        [0.0 * one, -hm[2], hm[1]],
        [hm[2], 0.0 * one, -hm[0]],
        [-hm[1], hm[0], 0.0 * one],
        [m_f * t_f[0], m_f * t_f[1], m_f * t_f[2]],
    ]
    L, D = smallmat.ldl(M)  # LDL^T of M (4 x 4), unrolled
    diag_max = jnp.maximum(jnp.maximum(M[0][0], M[1][1]), jnp.maximum(M[2][2], M[3][3]))
    piv_min = jnp.minimum(jnp.minimum(D[0], D[1]), jnp.minimum(D[2], D[3]))
    mass_min, jac_min = singularity_thresholds(dtype)
    bad_mass = ~(piv_min > mass_min * diag_max)  # NaN counts as singular
    X = smallmat.ldl_solve(L, D, CV)  # M^-1 C_V (4, 3)
    # J_v = [-[r_u]_x, j5], j5 = a_u x (r_u - u0) = F (a_e x f0).
    j5 = _cross(_const_vec(k.a_u), Ff0)
    H: list[list[Any]] = [[None] * 3 for _ in range(3)]  # H = J_v X (3, 3)
    for c in range(3):
        col = _add(_cross((X[0][c], X[1][c], X[2][c]), r_u), _scale(X[3][c], j5))
        for i in range(3):
            H[i][c] = col[i]
    m_tot = m_u + m_f
    Aa = [
        [(m_tot if i == j else 0.0) - sum(CV[p][i] * X[p][j] for p in range(4)) for j in range(3)]
        for i in range(3)
    ]
    Aa = [[0.5 * (Aa[i][j] + Aa[j][i]) for j in range(3)] for i in range(3)]
    # sigma(J_v)^2: eigenvalues of dist^2 (I - n n^T) + j5 j5^T, in closed form.
    alpha = _dot(j5, n_u)
    tr = _dot(j5, j5) + dist**2
    det = alpha * alpha * dist**2
    root = jnp.sqrt(jnp.maximum(tr * tr - 4.0 * det, 0.0))
    lam_min = jnp.minimum(2.0 * det / (tr + root), dist**2)
    lam_max = 0.5 * (tr + root)
    bad_jac = ~(lam_min > (jac_min**2) * lam_max)  # no cancellation: det uses alpha
    ok = reachable & ~bad_mass & ~bad_jac
    return TipFrame(
        n=n, u=uu, v=vv, n_u=n_u, u_u=u_u, v_u=v_u, r_u=r_u, H=H, A=Aa, ok=ok, reachable=reachable
    )


def _rotating(t: TipFrame, x) -> tuple:
    """(y0, y1, y2): the world vector x (3,) seen in upper-arm axes at arm angle psi is
    y0 + cos(psi) y1 + sin(psi) y2 (the arm turns by +psi about n, so x turns by -psi)."""
    xn = _dot(x, t.n)
    xu = _dot(x, t.u)
    xv = _dot(x, t.v)
    n_u, u_u, v_u = t.n_u, t.u_u, t.v_u
    y0 = _scale(xn, n_u)
    y1 = _add(_scale(xu, u_u), _scale(xv, v_u))
    y2 = _add(_scale(xv, u_u), _scale(-xu, v_u))
    return y0, y1, y2


def _lin(M, x):
    return tuple(M[i][0] * x[0] + M[i][1] * x[1] + M[i][2] * x[2] for i in range(3))


def _rank_one(c, b):
    """lambda_min(R + R^T) for R = -c b^T (cancellation-free, as racjax.rank_one_measure)."""
    cb = _dot(c, b)
    norms = jnp.sqrt(_dot(c, c) * _dot(b, b))
    cx = _cross(c, b)
    near = cb < 0
    return jnp.where(near, -_dot(cx, cx) / jnp.where(near, norms - cb, 1.0), -cb - norms)


def tip_coefficients(robot: Robot, tips: jax.Array) -> TipCoefficients:
    """Per-tip coefficients of the per-(tip, psi) inputs (module docstring, step 3).

    Every per-(tip, psi) input is a trigonometric polynomial of psi with per-tip coefficients:
    c_j, b_j (3-vectors, j < m) are ``y0 + cos(psi) y1 + sin(psi) y2`` and the reduced passive
    mass S_ij is ``e0 + c e1 + s e2 + c^2 e11 + s^2 e22 + c s e12`` (m/N per unit passive
    rate, as the generic route's S).

    Args:
        robot: a model for which :func:`fast_path_reason` is None.
        tips: (B, 3) desired tip positions, world frame, m.

    Returns:
        :class:`TipCoefficients` (c, b, S, ok, stiffness): a pytree whose leaves all have the
        leading tip axis, so ``jax.tree.map(lambda a: a[rows], coef)`` selects tips.
    """
    k = _robot_constants(robot)
    t = _per_tip(k, tips)
    m = robot.num_passive
    Ht, At, r_u = t.H, t.A, t.r_u
    IminusH = [[(1.0 if i == j else 0.0) - Ht[i][j] for j in range(3)] for i in range(3)]
    # Per passive joint j: coefficients (per tip) of c_j, b_j and A V_j in (1, cos, sin).
    cs, bs, Vs, AVs = [], [], [], []
    for j in range(m):
        Vy = _rotating(t, _const_vec(k.V[j]))
        Oy = _rotating(t, _const_vec(k.Omega[j]))
        cs.append([_lin(IminusH, y) for y in Vy])
        bs.append([_add(_cross(oy, r_u), _lin(Ht, vy)) for oy, vy in zip(Oy, Vy)])
        Vs.append(Vy)
        AVs.append([_lin(At, y) for y in Vy])
    # S_ij(psi) = S_base_ij + (V_i0 + c V_i1 + s V_i2)^T A (V_j0 + c V_j1 + s V_j2).
    S = {}
    for i in range(m):
        for j in range(i, m):
            e = [[_dot(Vs[i][p], AVs[j][q]) for q in range(3)] for p in range(3)]
            S[i, j] = (
                k.M_pp_base[i, j] + e[0][0],
                e[0][1] + e[1][0],
                e[0][2] + e[2][0],
                e[1][1],
                e[2][2],
                e[1][2] + e[2][1],
            )
    stiffness = jnp.broadcast_to(k.stiffness, (tips.shape[0], m))
    return TipCoefficients(c=cs, b=bs, S=S, ok=t.ok, stiffness=stiffness)


def psi_stage(coef: TipCoefficients, cos_psi: jax.Array, sin_psi: jax.Array, eig: str = "auto"):
    """RAC measure from per-tip coefficients at arm angles given by their cos and sin.

    Args:
        coef: :func:`tip_coefficients` of B tips (leaves (B,)).
        cos_psi, sin_psi: arrays broadcastable against (B, 1): (1, K) for K arm angles shared by
            all tips (the sweep of :func:`fast_chunk`), (B, Q) for per-tip angles (the Newton
            iterations of :mod:`racjax.redundancy.resolver`).
        eig: the m x m eigenproblem for m > 1, ``"auto"`` (closed form for m = 2, batched
            ``eigh`` beyond) or ``"eigh"`` (always batched ``eigh``; for checking the closed
            form).

    Returns:
        (measure (B, Q, m) m/N, omega (B, Q, m) rad/s, valid (B, Q) bool), NaN where not valid.
    """
    m = len(coef.c)
    cp, sp = cos_psi, sin_psi
    dtype = jnp.result_type(cp)
    stiffness = coef.stiffness[:, None, :]  # (B, 1, m)

    def expand(y):  # (y0, y1, y2) per tip -> vector of (B, Q)
        y0, y1, y2 = y
        return tuple(y0[i][:, None] + cp * y1[i][:, None] + sp * y2[i][:, None] for i in range(3))

    c2, s2, csp = cp * cp, sp * sp, cp * sp
    S: list[list[Any]] = [[None] * m for _ in range(m)]
    for i in range(m):
        for j in range(i, m):
            e0, e1, e2, e11, e22, e12 = (x[:, None] for x in coef.S[i, j])
            S[i][j] = S[j][i] = e0 + cp * e1 + sp * e2 + c2 * e11 + s2 * e22 + csp * e12
    c_vec = [expand(coef.c[j]) for j in range(m)]
    b_vec = [expand(coef.b[j]) for j in range(m)]
    okk = coef.ok[:, None]
    nan = jnp.asarray(jnp.nan, dtype)
    if m == 1:
        Sv = S[0][0]
        good = okk & (Sv > 0)
        inv_S = 1.0 / jnp.where(good, Sv, 1.0)  # phi^2: R = -(c phi)(b phi)^T
        w = _rank_one(c_vec[0], b_vec[0]) * inv_S
        om = jnp.sqrt(stiffness[..., 0] * inv_S)
        return (jnp.where(good, w, nan)[..., None], jnp.where(good, om, nan)[..., None], good)
    # m > 1: K phi = omega^2 S phi via the symmetric K^-1/2 S K^-1/2 (as modal.reduced_modes):
    # eigenvalues mu = 1/omega^2, taken in descending order (omega ascending).
    kis = 1.0 / jnp.sqrt(stiffness)
    if m == 2 and eig == "auto":
        k0, k1 = kis[..., 0], kis[..., 1]
        mu, U = eigh2(S[0][0] * k0**2, S[0][1] * k0 * k1, S[1][1] * k1**2)
        good = okk & jnp.isfinite(mu[1]) & (mu[1] > 0)
        mu = [jnp.where(good, x, 1.0) for x in mu]
        phi = [
            [kis[..., j] * U[mode][j] / jnp.sqrt(mu[mode]) for mode in range(2)] for j in range(2)
        ]
        om = jnp.stack([1.0 / jnp.sqrt(x) for x in mu], -1)
    else:
        Smat = jnp.stack([jnp.stack([S[i][j] for j in range(m)], -1) for i in range(m)], -2)
        Ssym = kis[..., :, None] * Smat * kis[..., None, :]
        good = okk & jnp.all(jnp.isfinite(Ssym), axis=(-1, -2))
        Ssym = jnp.where(good[..., None, None], Ssym, jnp.eye(m, dtype=dtype))
        mu_a, U_a = jnp.linalg.eigh(Ssym)
        mu_a, U_a = mu_a[..., ::-1], U_a[..., ::-1]
        good = good & (mu_a[..., -1] > 0)
        mu_a = jnp.where(good[..., None], mu_a, 1.0)
        phi_a = kis[..., :, None] * U_a / jnp.sqrt(mu_a)[..., None, :]  # (B, Q, joint, mode)
        phi = [[phi_a[..., j, mode] for mode in range(m)] for j in range(m)]
        om = 1.0 / jnp.sqrt(mu_a)
    ws = []
    for mode in range(m):
        cm = tuple(sum(c_vec[j][i] * phi[j][mode] for j in range(m)) for i in range(3))
        bm = tuple(sum(b_vec[j][i] * phi[j][mode] for j in range(m)) for i in range(3))
        ws.append(_rank_one(cm, bm))
    w = jnp.where(good[..., None], jnp.stack(ws, -1), nan)
    return w, jnp.where(good[..., None], om, nan), good


def fast_chunk(
    robot: Robot, tips: jax.Array, cos_psi: jax.Array, sin_psi: jax.Array, eig: str = "auto"
):
    """RAC measure for tips (B, 3) m x arm angles given by cos_psi, sin_psi (K,).

    Returns (measure (B, K, m) m/N, omega (B, K, m) rad/s, valid (B, K) bool), NaN where not
    valid. Pure jnp: jit it (``fast_chunk_jit``, ``eig`` static); runs unchanged on CPU and GPU.
    ``eig``: as :func:`psi_stage`.
    """
    return psi_stage(tip_coefficients(robot, tips), cos_psi[None, :], sin_psi[None, :], eig)


fast_chunk_jit = jax.jit(fast_chunk, static_argnames=("eig",))
