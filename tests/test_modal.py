"""Modal analysis (eqs. 8-17): reduced route vs the literal state-space route vs a plain
NumPy/SciPy implementation of the paper's equations written here, with M and J from Pinocchio.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla

import racjax
from racjax.modal import partition

pin = pytest.importorskip("pinocchio")

RTOL = 1e-9
N_CONFIGS = 12


# -- the oracle: eqs. 8-17 literally, NumPy/SciPy, M and J from Pinocchio ---------------------
def pin_M_J(robot, q):
    model = pin.buildModelFromXML(robot.urdf)
    data = model.createData()
    qp = np.zeros(model.nq)
    for k, name in enumerate(robot.joint_names):
        jm = model.joints[model.getJointId(name)]
        if jm.nq == 2:
            qp[jm.idx_q:jm.idx_q + 2] = np.cos(q[k]), np.sin(q[k])
        else:
            qp[jm.idx_q] = q[k]
    perm = [model.joints[model.getJointId(n)].idx_v for n in robot.joint_names]
    M = pin.crba(model, data, qp)
    M = np.triu(M) + np.triu(M, 1).T
    fid = model.getFrameId(robot.tip_name)
    J = pin.computeFrameJacobian(model, data, qp, fid, pin.LOCAL_WORLD_ALIGNED)[:3]
    return M[np.ix_(perm, perm)], J[:, perm]


def literal_abc(M, J, passive, kp, kv):
    """A (8), B (9), C (10) with state x = (qd, q - q_d)."""
    N = M.shape[0]
    active = [i for i in range(N) if i not in passive]
    D = np.zeros((N, N))
    K = np.zeros((N, N))
    D[passive, passive] = kv
    K[passive, passive] = kp
    Minv = np.linalg.inv(M)
    A = np.block([[-Minv @ D, -Minv @ K], [np.eye(N), np.zeros((N, N))]])
    sel = np.zeros((N, len(active)))
    sel[active, np.arange(len(active))] = 1.0
    B = np.vstack([Minv @ sel @ J[:, active].T, np.zeros((N, 3))])
    C = np.hstack([np.zeros((3, N)), J])
    return A, B, C


def literal_modes(M, J, passive, kp, kv):
    """(omega (m,), zeta (m,), R (m, 3, 3), R0 (3, 3)) by eqs. 12-17 with scipy.linalg.eig."""
    m = len(passive)
    A, B, C = literal_abc(M, J, passive, kp, kv)
    lam, VL, VR = sla.eig(A, left=True, right=True)
    # 2n poles at 0 (rigid mode, Jordan blocks) and m conjugate pairs; keep Im > 0 of the pairs
    vib = np.argsort(-np.abs(lam))[: 2 * m]
    vib = [k for k in vib if lam[k].imag > 0]
    assert len(vib) == m
    out = []
    for k in vib:
        u = VR[:, k]
        v_star = VL[:, k].conj() / (VL[:, k].conj() @ u)  # row of U^-1 (eq. 13)
        R = -2.0 * np.real(np.conj(lam[k]) * np.outer(C @ u, v_star @ B))  # eq. 17
        out.append((abs(lam[k]), -lam[k].real / abs(lam[k]), R))
    out.sort(key=lambda t: t[0])
    active = [i for i in range(M.shape[0]) if i not in passive]
    J_v = J[:, active]
    R0 = J_v @ np.linalg.solve(M[np.ix_(active, active)], J_v.T)  # eq. 16
    return (np.array([o[0] for o in out]), np.array([o[1] for o in out]),
            np.array([o[2] for o in out]), R0)


# -- configurations ---------------------------------------------------------------------------
def paper_configs(robot, n, seed):
    rng = np.random.default_rng(seed)
    s = np.array([0.2, 0.0, 0.0])
    qs = []
    while len(qs) < n:
        d = rng.normal(size=3)
        d *= rng.uniform(0.12, 0.5) / np.linalg.norm(d)
        q, ok = ik(robot, jnp.asarray(s + d), rng.uniform(-np.pi, np.pi))
        if bool(ok):
            qs.append(np.asarray(q))
    return np.array(qs)


def arm7_configs(robot, n, seed):
    rng = np.random.default_rng(seed)
    lo = np.maximum(np.asarray(robot.lower), -np.pi)
    hi = np.minimum(np.asarray(robot.upper), np.pi)
    qs = rng.uniform(lo, hi, size=(n, robot.num_joints))
    qs[:, list(robot.passive_index)] = np.asarray(robot.equilibrium)
    return qs


def _modes(method):
    return jax.jit(jax.vmap(lambda r, q: racjax.modal_analysis(r, q, method=method),
                            in_axes=(None, 0)))


reduced = _modes("reduced")
state_space = _modes("state_space")
transfer = jax.jit(racjax.transfer_matrix)
modal_transfer = jax.jit(racjax.modal_transfer_matrix)
ik = jax.jit(racjax.arm_angle_ik)


def _close(actual, expected, rtol=RTOL):
    expected = np.asarray(expected)
    np.testing.assert_allclose(np.asarray(actual), expected, rtol=rtol,
                               atol=rtol * np.abs(expected).max())


CASES = ["paper", "arm7_undamped", "arm7_proportional"]


@pytest.fixture(scope="module", params=CASES)
def case(request, paper, arm7):
    if request.param == "paper":
        robot, qs = paper, paper_configs(paper, N_CONFIGS, 11)  # m = 1 with its own damping
    else:
        alpha = 0.0 if request.param == "arm7_undamped" else 2e-4  # D_pp = alpha K_pp
        robot = arm7.replace(damping=alpha * arm7.stiffness)
        qs = arm7_configs(arm7, N_CONFIGS, 12)
    return request.param, robot, qs, reduced(robot, qs), state_space(robot, qs)


def test_not_singular(case):
    _, _, _, red, ss = case
    assert not np.any(red.singular) and not np.any(ss.singular)


def test_reduced_equals_state_space(case):
    _, robot, _, red, ss = case
    assert red.residues.shape == (N_CONFIGS, robot.num_passive, 3, 3)
    _close(red.omega, ss.omega)
    if np.asarray(robot.damping).any():
        _close(red.zeta, ss.zeta)
    else:  # undamped: the reduced route is exactly 0, eig gives round-off
        np.testing.assert_array_equal(np.asarray(red.zeta), 0.0)
        np.testing.assert_allclose(ss.zeta, 0.0, atol=1e-12)
    for k in range(N_CONFIGS):
        _close(red.residues[k], ss.residues[k])
        _close(red.rigid_residue[k], ss.rigid_residue[k])


def test_reduced_equals_literal_scipy(case):
    name, robot, qs, red, _ = case
    kp, kv = np.asarray(robot.stiffness), np.asarray(robot.damping)
    for k, q in enumerate(qs):
        M, J = pin_M_J(robot, q)
        omega, zeta, R, R0 = literal_modes(M, J, list(robot.passive_index), kp, kv)
        _close(red.omega[k], omega)
        if name == "arm7_undamped":
            np.testing.assert_array_equal(np.asarray(red.zeta[k]), 0.0)
            np.testing.assert_allclose(zeta, 0.0, atol=1e-10)
        else:
            _close(red.zeta[k], zeta)
        _close(red.residues[k], R)
        _close(red.rigid_residue[k], R0)


def test_residues_rank_one_and_factors(case):
    _, _, _, red, _ = case
    R = np.asarray(red.residues)
    np.testing.assert_allclose(R, -np.einsum("nik,nil->nikl", red.c, red.b), rtol=1e-14,
                               atol=1e-16)
    sv = np.linalg.svd(R, compute_uv=False)
    assert np.all(sv[..., 1] <= 1e-12 * sv[..., 0])


def test_modes_ordered(case):
    _, _, _, red, ss = case
    assert np.all(np.diff(np.asarray(red.omega), axis=-1) > 0)
    assert np.all(np.diff(np.asarray(ss.omega), axis=-1) > 0)


S_VALUES = [3.0 + 40.0j, 0.5 + 150.0j, 20.0 + 300.0j, -2.0 + 1000.0j, 80.0 - 250.0j, 5.0 + 0.0j]


def test_modal_sum_equals_transfer_matrix(case):
    _, robot, qs, red, _ = case
    modes0 = jax.tree_util.tree_map(lambda x: x[0], red)
    kp, kv = np.asarray(robot.stiffness), np.asarray(robot.damping)
    for k in (0, 1):
        modes = jax.tree_util.tree_map(lambda x, k=k: x[k], red)
        M, J = pin_M_J(robot, qs[k])
        A, B, C = literal_abc(M, J, list(robot.passive_index), kp, kv)
        for s in S_VALUES:
            direct = C @ np.linalg.solve(s * np.eye(A.shape[0]) - A, B)   # eq. 11, NumPy
            _close(transfer(robot, jnp.asarray(qs[k]), s), direct)
            _close(modal_transfer(modes, s), direct)         # eq. 15
    assert modes0.omega.shape == (robot.num_passive,)


def test_state_space_matrices_match_literal(arm7):
    q = arm7_configs(arm7, 1, 5)[0]
    A, B, C = racjax.state_space_matrices(arm7, jnp.asarray(q))
    M, J = pin_M_J(arm7, q)
    for mine, ref in zip((A, B, C), literal_abc(M, J, list(arm7.passive_index),
                                                np.asarray(arm7.stiffness),
                                                np.asarray(arm7.damping))):
        _close(mine, ref)


def test_nonproportional_damping_is_close(arm7):
    """arm7's own damping (2, 3) is not proportional: the reduction is approximate there."""
    qs = arm7_configs(arm7, N_CONFIGS, 13)
    red, ss = reduced(arm7, qs), state_space(arm7, qs)
    np.testing.assert_allclose(red.omega, ss.omega, rtol=1e-6)
    np.testing.assert_allclose(red.zeta, ss.zeta, rtol=1e-2)
    scale = np.abs(np.asarray(ss.residues)).max()
    np.testing.assert_allclose(red.residues, ss.residues, atol=1e-3 * scale)


def test_method_name_checked(paper):
    with pytest.raises(ValueError, match="method"):
        racjax.modal_analysis(paper, paper.rest_configuration(), method="eig")


# -- singular configurations ---------------------------------------------------------------
def _paper_singular_batch():
    """12 paper configurations: 4 singular, 6 near-singular, 2 healthy (batch of N_CONFIGS)."""
    base = np.array([0.0, 0.3, 0.2, 0.4, 1.0])
    rows = []
    for t3 in (np.pi / 2, -np.pi / 2):  # shoulder gimbal lock: shoulder_x || shoulder_rot
        rows.append(base.copy())
        rows[-1][2] = t3
    for t5 in (np.pi, 0.0):  # straight elbow, forearm folded onto the upper arm
        rows.append(base.copy())
        rows[-1][4] = t5
    for eps in (1e-2, 1e-3, 1e-4):
        rows.append(base.copy())
        rows[-1][2] = np.pi / 2 - eps
    for eps in (1e-3, 1e-4, 1e-5):
        rows.append(base.copy())
        rows[-1][4] = np.pi - eps
    rows += [base, base + 0.1]
    return np.array(rows)


def test_singular_configurations_flagged(paper):
    qs = _paper_singular_batch()
    assert qs.shape[0] == N_CONFIGS
    for modes in (reduced(paper, qs), state_space(paper, qs)):
        flag = np.asarray(modes.singular)
        assert list(flag) == [True] * 4 + [False] * 8
        for field in ("omega", "zeta", "residues", "rigid_residue", "c", "b"):
            x = np.asarray(getattr(modes, field))
            assert np.isnan(x[:4]).all(), field
        for field in ("omega", "zeta", "residues", "rigid_residue"):
            assert np.isfinite(np.asarray(getattr(modes, field))[4:]).all(), field
    w = np.asarray(jax.vmap(racjax.measure_from_modes)(reduced(paper, qs)))
    assert np.isnan(w[:4]).all() and np.isfinite(w[4:]).all() and np.all(w[4:] < 0)


def test_near_singular_values_are_accurate(paper):
    """Just outside the thresholds both routes agree and w varies smoothly toward the limit."""
    qs = _paper_singular_batch()
    red, ss = reduced(paper, qs), state_space(paper, qs)
    np.testing.assert_allclose(red.omega[4:], ss.omega[4:], rtol=1e-7)
    np.testing.assert_allclose(red.residues[4:], ss.residues[4:], rtol=1e-6,
                               atol=1e-8 * np.abs(np.asarray(ss.residues[4:])).max())
    w = np.asarray(jax.vmap(racjax.measure_from_modes)(red))[:, 0]
    gimbal, elbow = w[4:7], w[7:10]  # eps = 1e-2, 1e-3, 1e-4 / 1e-3, 1e-4, 1e-5
    for seq in (gimbal, elbow):
        steps = np.abs(np.diff(seq))
        assert steps[1] < steps[0]  # converging, no blow-up near the threshold


def test_partition_blocks(arm7):
    q = jnp.asarray(arm7_configs(arm7, 1, 9)[0])
    blocks = partition(arm7, q)
    M, J = racjax.mass_matrix(arm7, q), racjax.tip_jacobian(arm7, q)
    np.testing.assert_array_equal(blocks.M_pp, M[:2, :2])
    np.testing.assert_array_equal(blocks.M_pa, M[:2, 2:])
    np.testing.assert_array_equal(blocks.M_aa, M[2:, 2:])
    np.testing.assert_array_equal(blocks.J_p, J[:, :2])
    np.testing.assert_array_equal(blocks.J_v, J[:, 2:])
