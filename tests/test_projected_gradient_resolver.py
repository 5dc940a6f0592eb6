"""resolve_redundancy: tip constraint, stationarity, monotonicity, limits; agreement with the
arm-angle resolver on the paper robot; the m = 2 arm7 with redundancy 4."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import racjax
from racjax.model.limits import human_like_limits, within_limits
from racjax.redundancy.projected import arm_angle_starts, random_starts, resolve_redundancy
from racjax.redundancy.projected_batch import RAC_RTOL

GTOL = 1e-10


def _tip_error(robot, res, tips):
    fk = jax.vmap(lambda q: racjax.tip_position(robot, q))
    return np.linalg.norm(np.asarray(fk(jnp.asarray(res.q))) - tips, axis=1)


def _check_common(robot, res, tips, limits=None):
    assert res.converged.all()
    assert np.all(_tip_error(robot, res, tips) <= 1e-10)
    assert np.all(res.residual <= 1e-10)
    # stationary, or at the objective's global maximum 0 (a RAC, often a kink of w)
    at_rac = res.measure >= -RAC_RTOL * np.abs(res.start_measure)
    assert np.all((res.projected_gradient <= GTOL) | at_rac)
    assert np.all(res.measure >= res.start_measure)
    p = list(robot.passive_index)
    np.testing.assert_array_equal(
        res.q[:, p], np.broadcast_to(robot.equilibrium, (len(tips), len(p)))
    )
    if limits is not None:
        assert np.all(np.asarray(within_limits(limits, jnp.asarray(res.q))))


@pytest.fixture(scope="module")
def paper_tips():
    """The paper's r_d1..r_d10 (section V)."""
    return np.linspace([0.2, 0.1, -0.1], [0.2, 0.3, -0.4], 10)


@pytest.mark.slow
def test_agrees_with_arm_angle_resolver(paper, paper_tips):
    res = resolve_redundancy(paper, paper_tips, arm_angle_starts(paper, paper_tips, 8))
    _check_common(paper, res, paper_tips)
    # 128 rows: the batch size of tests/test_arm_angle_resolver.py, so the session compiles it once.
    padded = np.concatenate([paper_tips, np.repeat(paper_tips[-1:], 128 - len(paper_tips), 0)])
    ref = racjax.best_arm_angle(paper, padded)
    ref = type(ref)(*(x[: len(paper_tips)] for x in ref))
    np.testing.assert_allclose(res.measure, ref.measure, rtol=1e-9, atol=1e-13)
    psi = np.asarray(jax.vmap(lambda q: racjax.arm_angle_of(paper, q))(jnp.asarray(res.q)))
    dpsi = np.pi - np.mod(np.pi - (psi - ref.arm_angle), 2 * np.pi)
    assert np.all(np.abs(dpsi) <= 1e-6)
    # The chosen start is the best of the converged ones.
    assert res.all_converged.mean() > 0.8
    assert np.all(
        np.where(res.all_converged, res.all_measure, -np.inf) <= res.measure[:, None] + 1e-15
    )


@pytest.mark.slow
def test_human_limits_respected(paper, paper_tips):
    lim = human_like_limits(paper)
    starts = arm_angle_starts(paper, paper_tips, 8)
    res = resolve_redundancy(paper, paper_tips, starts, limits="human")
    ok = res.converged
    assert ok.sum() >= 8
    assert np.all(np.asarray(within_limits(lim, jnp.asarray(res.all_q[ok]), tol=0.0)))
    assert np.all(_tip_error(paper, res, paper_tips)[ok] <= 1e-10)
    assert np.all(res.measure[ok] >= res.start_measure[ok])
    ref = racjax.best_arm_angle(paper, paper_tips, limits="human")
    # A local, feasible result can not beat the best feasible arm angle.
    assert np.all(res.measure[ok] <= ref.best_feasible_measure[ok] + 1e-9)


@pytest.fixture(scope="module")
def arm7_case(arm7):
    rng = np.random.default_rng(7)
    q = random_starts(arm7, 3, 1, seed=3)[:, 0]
    tips = np.asarray(jax.vmap(lambda x: racjax.tip_position(arm7, x))(jnp.asarray(q)))
    starts = random_starts(arm7, 3, 3, seed=int(rng.integers(1000)))
    starts[:, 0] = q  # one start on the target already
    return tips, starts


@pytest.mark.slow
def test_arm7_redundancy_four(arm7, arm7_case):
    tips, starts = arm7_case
    assert arm7.num_passive == 2 and len(arm7.active_index) - 3 == 4
    res = resolve_redundancy(arm7, tips, starts)
    _check_common(arm7, res, tips)
    assert res.mode_measure.shape == (3, 2)
    # Lexicographic (default): the objective is the lowest-frequency mode's measure.
    np.testing.assert_array_equal(res.measure, res.mode_measure[:, 0])
    # The start on target: never worse than its own measure.
    w_start = np.asarray(
        jax.vmap(lambda x: racjax.rac_measure(arm7, x))(jnp.asarray(starts[:, 0]))
    )[:, 0]
    assert np.all(res.all_measure[:, 0] >= w_start - 1e-15)


@pytest.mark.slow
def test_arm7_optimum_is_a_rac_by_the_literal_oracle(arm7, arm7_case, oracle):
    """With redundancy 4 the lowest mode's measure reaches its bound 0 (a RAC: the residue
    R_1 = -c b^T with c anti-parallel to b takes two conditions). Checked independently: the
    literal state space of eqs. 8-17 (Pinocchio M, J; SciPy eig; damping included) has a
    positive semi-definite R_1 + R_1^T there, to rounding, while the starts do not."""
    tips, starts = arm7_case
    res = resolve_redundancy(arm7, tips, starts)
    for q_opt, q_start in zip(res.q, starts[:, 0]):
        _, _, R, _ = oracle.robot_modes(arm7, q_opt)
        scale = np.abs(R[0]).max()
        assert np.linalg.eigvalsh(R[0] + R[0].T)[0] >= -1e-6 * scale
        _, _, R, _ = oracle.robot_modes(arm7, q_start)
        assert np.linalg.eigvalsh(R[0] + R[0].T)[0] < -1e-2 * np.abs(R[0]).max()


def test_errors(paper):
    with pytest.raises(ValueError, match="q0"):
        resolve_redundancy(paper, [0.2, 0.4, -0.2], np.zeros(3))
    with pytest.raises(ValueError, match="tip"):
        resolve_redundancy(paper, np.zeros((2, 2)), np.zeros(5))
    # the per-start loop that preceded the batched engine is gone: two step rules remain
    with pytest.raises(ValueError, match=r"step must be one of \('newton', 'gradient'\)"):
        resolve_redundancy(paper, [0.2, 0.4, -0.2], np.zeros(5), step="gradient-loop")


@pytest.mark.slow
def test_arm7_starts_that_reach_a_kink_rac_are_converged(arm7, oracle):
    """Some arm7 starts ascend to a RAC where a residue factor vanishes (w_1 ~ -|c|: a kink,
    the projected gradient stays ~1e-2). The engine calls them converged once w_1 is 0 to
    RAC_RTOL of the start's value; the literal state space (Pinocchio, SciPy) confirms each such
    configuration is a RAC (R_1 + R_1^T positive semi-definite to 1e-6 of R_1's size at the
    start), and the projected gradient,
    recomputed here by jax.grad and the tip Jacobian's null space, shows they are not
    stationary."""
    q = random_starts(arm7, 12, 1, seed=11)[:, 0]
    tips = np.asarray(jax.vmap(lambda x: racjax.tip_position(arm7, x))(jnp.asarray(q)))
    starts = random_starts(arm7, 1, 8, seed=0)[0]
    res = resolve_redundancy(arm7, tips, starts)
    active = jnp.asarray(arm7.active_index)

    def projected_gradient(x):
        g = jax.grad(lambda y: racjax.rac_measure(arm7, y)[0])(x)[active]
        J = racjax.tip_jacobian(arm7, x)[:, active]
        return g - J.T @ jnp.linalg.solve(J @ J.T, J @ g)

    qs = jnp.asarray(res.all_q.reshape(-1, arm7.num_joints))
    pg = np.linalg.norm(np.asarray(jax.vmap(projected_gradient)(qs)), axis=1)
    conv = res.all_converged.reshape(-1)
    at_kink = conv & (pg > 1e3 * GTOL)
    assert at_kink.sum() >= 2, (conv.sum(), np.sort(pg))
    assert conv.mean() > 0.95
    start_of = np.broadcast_to(starts[None], res.all_q.shape).reshape(qs.shape)
    for x, x0 in zip(np.asarray(qs)[at_kink], start_of[at_kink]):
        # the scale of R_1 on this problem: its start (R_1 itself nearly vanishes at the kink,
        # where the oracle's damped R_1 is a rounding-level residue of either sign)
        _, _, R0, _ = oracle.robot_modes(arm7, x0)
        _, _, R, _ = oracle.robot_modes(arm7, x)
        assert np.linalg.eigvalsh(R[0] + R[0].T)[0] >= -1e-6 * np.abs(R0[0]).max()
