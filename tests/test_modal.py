"""Modal analysis (eqs. 8-17): reduced route vs the literal state-space route vs a plain
NumPy/SciPy implementation of the paper's equations with M and J from Pinocchio (the
``oracle`` fixture of conftest.py).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import racjax

RTOL = 1e-9
N_CONFIGS = 12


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
    return jax.jit(
        jax.vmap(lambda r, q: racjax.modal_analysis(r, q, method=method), in_axes=(None, 0))
    )


reduced = _modes("reduced")
state_space = _modes("state_space")
transfer = jax.jit(racjax.transfer_matrix)
abc = jax.jit(racjax.state_space_matrices)
measure = jax.jit(jax.vmap(racjax.measure_from_modes))
modal_transfer = jax.jit(racjax.modal_transfer_matrix)
ik = jax.jit(racjax.arm_angle_ik)


def _close(actual, expected, rtol=RTOL):
    expected = np.asarray(expected)
    np.testing.assert_allclose(
        np.asarray(actual), expected, rtol=rtol, atol=rtol * np.abs(expected).max()
    )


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


# the undamped arm7 case alone is in the slow tier (indirect: the same module-scoped fixture)
@pytest.mark.parametrize(
    "case",
    [c if c != "arm7_undamped" else pytest.param(c, marks=pytest.mark.slow) for c in CASES],
    indirect=True,
)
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


def test_measure_both_routes(case):
    """Rank-one w of the reduced route vs lambda_min(R + R^T) of the state-space residues."""
    _, _, _, red, ss = case
    w, w_lit = np.asarray(measure(red)), np.asarray(measure(ss))
    assert np.all(np.isnan(np.asarray(ss.c)))  # the state-space route takes the eq. 22 path
    np.testing.assert_allclose(w, w_lit, rtol=1e-8, atol=1e-12 * np.abs(w_lit).max())
    assert np.all(w <= 0)


def test_reduced_equals_literal_scipy(case, oracle):
    name, robot, qs, red, _ = case
    for k, q in enumerate(qs):
        omega, zeta, R, R0 = oracle.robot_modes(robot, q)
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
    np.testing.assert_allclose(R, -np.einsum("nik,nil->nikl", red.c, red.b), rtol=1e-14, atol=1e-16)
    sv = np.linalg.svd(R, compute_uv=False)
    assert np.all(sv[..., 1] <= 1e-12 * sv[..., 0])


def test_modes_ordered(case):
    _, _, _, red, ss = case
    assert np.all(np.diff(np.asarray(red.omega), axis=-1) > 0)
    assert np.all(np.diff(np.asarray(ss.omega), axis=-1) > 0)


S_VALUES = [3.0 + 40.0j, 0.5 + 150.0j, 20.0 + 300.0j, -2.0 + 1000.0j, 80.0 - 250.0j, 5.0 + 0.0j]


def test_modal_sum_equals_transfer_matrix(case, oracle):
    _, robot, qs, red, _ = case
    modes0 = jax.tree_util.tree_map(lambda x: x[0], red)
    for k in (0, 1):
        modes = jax.tree_util.tree_map(lambda x, k=k: x[k], red)
        A, B, C = oracle.robot_abc(robot, qs[k])
        for s in S_VALUES:
            direct = C @ np.linalg.solve(s * np.eye(A.shape[0]) - A, B)  # eq. 11, NumPy
            _close(transfer(robot, jnp.asarray(qs[k]), s), direct)
            _close(modal_transfer(modes, s), direct)  # eq. 15
    assert modes0.omega.shape == (robot.num_passive,)


def test_state_space_matrices_match_literal(arm7, oracle):
    q = arm7_configs(arm7, 1, 5)[0]
    for mine, ref in zip(abc(arm7, jnp.asarray(q)), oracle.robot_abc(arm7, q)):
        _close(mine, ref)


def test_nonproportional_damping_is_close(arm7):
    """arm7's own damping (2, 3) is not proportional: the reduction is approximate there."""
    qs = arm7_configs(arm7, N_CONFIGS, 13)
    red, ss = reduced(arm7, qs), state_space(arm7, qs)
    np.testing.assert_allclose(red.omega, ss.omega, rtol=1e-7)  # measured 1.4e-8
    np.testing.assert_allclose(red.zeta, ss.zeta, rtol=1e-7)  # 1.7e-8; residues 2.7e-4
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
    w = np.asarray(measure(reduced(paper, qs)))
    assert np.isnan(w[:4]).all() and np.isfinite(w[4:]).all() and np.all(w[4:] < 0)


def test_near_singular_values_are_accurate(paper):
    """Just outside the thresholds both routes agree and w varies smoothly toward the limit."""
    qs = _paper_singular_batch()
    red, ss = reduced(paper, qs), state_space(paper, qs)
    np.testing.assert_allclose(red.omega[4:], ss.omega[4:], rtol=1e-7)
    np.testing.assert_allclose(
        red.residues[4:],
        ss.residues[4:],
        rtol=1e-6,
        atol=1e-8 * np.abs(np.asarray(ss.residues[4:])).max(),
    )
    w = np.asarray(measure(red))[:, 0]
    gimbal, elbow = w[4:7], w[7:10]  # eps = 1e-2, 1e-3, 1e-4 / 1e-3, 1e-4, 1e-5
    for seq in (gimbal, elbow):
        steps = np.abs(np.diff(seq))
        assert steps[1] < steps[0]  # converging, no blow-up near the threshold


# -- near-singular but healthy configurations (issue 12 item 7) -----------------------------------
def _lock_elbow(t3, t5):
    q = np.array([0.0, 0.3, 0.2, 0.4, 1.0])
    if t3 is not None:
        q[2] = t3
    if t5 is not None:
        q[4] = t5
    return q


D = 1e-3
#: 1e-3 rad from the gimbal lock (theta_y = +-pi/2), from the straight (pi) or folded (0) elbow,
#: and from both at once
NEAR = np.array(
    [
        _lock_elbow(np.pi / 2 - D, None),
        _lock_elbow(-np.pi / 2 + D, None),
        _lock_elbow(None, np.pi - D),
        _lock_elbow(None, D),
    ]
    + [_lock_elbow(s3 * (np.pi / 2 - D), t5) for s3 in (1, -1) for t5 in (np.pi - D, D, -D)]
)
#: exactly at, or closer than the thresholds to, a singularity
AT = np.array(
    [
        _lock_elbow(np.pi / 2, None),
        _lock_elbow(-np.pi / 2 + 1e-5, None),  # pivot ratio ~4e-11 < 1e-9
        _lock_elbow(None, np.pi),
        _lock_elbow(None, np.pi - 1e-7),  # mobility ratio ~6e-8 < 1e-6
        _lock_elbow(None, 0.0),
        _lock_elbow(np.pi / 2, np.pi),
    ]
)


def _fast_route(robot, qs):
    """(w (B, m), valid (B,)) of the fused kernel at the (tip, psi) of each configuration."""
    from racjax.batch.fast_kernel import psi_stage, tip_coefficients

    tips = jax.vmap(lambda q: racjax.tip_position(robot, q))(jnp.asarray(qs))
    psi = jax.vmap(lambda q: racjax.arm_angle_of(robot, q))(jnp.asarray(qs))
    coef = tip_coefficients(robot, tips)
    w, _, ok = psi_stage(coef, jnp.cos(psi)[:, None], jnp.sin(psi)[:, None])
    return np.asarray(w[:, 0]), np.asarray(ok[:, 0])


@pytest.mark.slow
def test_near_singular_healthy_not_flagged(paper, oracle):
    """1e-3 rad from the gimbal lock, the straight elbow, or both: not flagged by either route,
    and the reduced route equals the state-space route, the fast kernel (which has no gimbal
    lock) and the SciPy/Pinocchio oracle. The former Jacobian test on sigma(J_v) flagged the
    'both at once' rows (sigma_min(J_v) ~ d_lock x d_elbow, an Euler-rate artefact)."""
    qs = np.concatenate([NEAR, NEAR[: N_CONFIGS - len(NEAR)]])  # one compiled batch size
    red, ss = reduced(paper, qs), state_space(paper, qs)
    assert not np.any(red.singular) and not np.any(ss.singular)
    w = np.asarray(measure(red))
    w_fast, ok_fast = _fast_route(paper, qs)
    assert ok_fast.all()
    # conditioning ~2 eps / (pivot ratio ~4e-7) near the lock: ~1e-9 relative, asserted 1e-7
    np.testing.assert_allclose(w, w_fast, rtol=1e-7)
    np.testing.assert_allclose(w, np.asarray(measure(ss)), rtol=1e-7)
    for k in range(len(NEAR)):
        omega, _, R, _ = oracle.robot_modes(paper, qs[k])
        np.testing.assert_allclose(red.omega[k], omega, rtol=1e-8)
        np.testing.assert_allclose(red.residues[k], R, rtol=1e-6, atol=1e-8 * np.abs(R).max())
    assert np.all(w < 0)


def test_truly_singular_flagged(paper):
    """At a singularity (or inside the thresholds) the configuration is flagged by the reduced
    and the state-space routes; the fast kernel flags the elbow ones too (it has no lock)."""
    qs = np.concatenate([AT, AT[: N_CONFIGS - len(AT)]])
    for modes in (reduced(paper, qs), state_space(paper, qs)):
        assert np.asarray(modes.singular).all()
        assert np.isnan(np.asarray(modes.omega)).all()
    _, ok_fast = _fast_route(paper, AT)
    elbow = np.array([False, False, True, True, True, True])
    assert not ok_fast[elbow].any() and ok_fast[~elbow].all()


def test_float32_flags_the_wider_lock_band(paper):
    """float32 flags |d| < ~1e-2 rad around the lock (where its error would exceed ~3e-3) but
    not the elbow at 1e-3 rad, nor the lock at 5e-2 rad."""
    r32 = paper.astype(jnp.float32)
    qs = np.array(
        [_lock_elbow(np.pi / 2 - 1e-3, None), _lock_elbow(None, np.pi - 1e-3)]
        + [_lock_elbow(np.pi / 2 - 5e-2, None)] * (N_CONFIGS - 2)
    )
    flag = np.asarray(reduced(r32, jnp.asarray(qs, jnp.float32)).singular)
    assert flag[0] and not flag[1:].any()
