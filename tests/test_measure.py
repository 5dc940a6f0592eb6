"""The RAC measure (eq. 22) and the positive-realness tests (theorem, Definitions 1 and 2).

Oracles: eigenvalues of R + R^T by NumPy, a 50-digit Decimal evaluation of the rank-one
formula, central finite differences, Python loops, and a direct NumPy evaluation of
lambda_min(G(jw) + G^H(jw)) from the state-space matrices of eqs. 8-11.
"""

from decimal import Decimal, getcontext

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

import racjax
from racjax.rac.modal import Modes

TIP = jnp.array([0.2, 0.4, -0.2])

w_fn = jax.jit(racjax.rac_measure)
# one batched compilation per robot gives both w (B, m) and the Modes of the batch
evalb = jax.jit(
    jax.vmap(
        lambda r, q: (racjax.rac_measure(r, q), racjax.modal_analysis(r, q)), in_axes=(None, 0)
    )
)


def w_batch(robot, qs):
    return evalb(robot, jnp.asarray(qs))[0]


def modes_at(robot, qs, k):
    return jax.tree_util.tree_map(lambda x: x[k], evalb(robot, jnp.asarray(qs))[1])


# (Robot of (m, ...) leaves, (m, N)): one compilation per robot serves both gradient tests
dw = jax.jit(jax.jacrev(racjax.rac_measure, argnums=(0, 1)))
rank_one = jax.jit(racjax.rank_one_measure)
literal = jax.jit(racjax.measure_from_residue)
ik = jax.jit(jax.vmap(racjax.arm_angle_ik, in_axes=(None, None, 0)))


@pytest.fixture(scope="module")
def paper_qs(paper):
    """Configurations of the Fig. 3 tip: psi = 1.92 is near the best (c.b < 0 branch)."""
    q, ok = ik(paper, TIP, jnp.array([1.92, -1.58, 0.3, 2.8, -0.7, 1.0]))
    assert bool(jnp.all(ok))
    return np.asarray(q)


@pytest.fixture(scope="module")
def arm7_qs(arm7):
    rng = np.random.default_rng(21)
    lo = np.maximum(np.asarray(arm7.lower), -np.pi)
    hi = np.minimum(np.asarray(arm7.upper), np.pi)
    qs = rng.uniform(lo, hi, size=(6, arm7.num_joints))
    qs[:, list(arm7.passive_index)] = 0.0
    return qs


# -- w <= 0, w = 0 exactly for symmetric PSD residues -------------------------------------
vec3 = st.lists(
    st.floats(-1e3, 1e3, allow_nan=False, allow_subnormal=False), min_size=3, max_size=3
).map(np.array)


@settings(max_examples=150, deadline=None, database=None)
@given(vec3, vec3)
@example(np.array([0.0, 1.0, 4.57832070338195e-156]), np.array([4.57832070338195e-156, 0.0, 2.0]))
def test_rank_one_nonpositive_and_equals_eigenvalue(c, b):
    w = float(rank_one(jnp.asarray(c), jnp.asarray(b)))
    assert w <= 0.0
    R = -np.outer(c, b)
    ref = _eigvalsh_min(R + R.T)
    assert abs(w - ref) <= 1e-12 * max(np.abs(R).max(), 1e-300) + 1e-300


def _eigvalsh_min(S):
    """lambda_min of a symmetric S by LAPACK, on S scaled to unit size with entries below 1e-290
    of it set to 0 (their effect on lambda_min is below 1e-289 |S|). LAPACK loses ~1e-11
    relative accuracy on subnormal entries (c = (0, 1, 4.6e-156), b = (4.6e-156, 0, 2): -2 is
    exact, eigvalsh gave -2.000000000008459)."""
    scale = np.abs(S).max()
    if scale == 0:
        return 0.0
    S = S / scale
    return float(np.linalg.eigvalsh(np.where(np.abs(S) < 1e-290, 0.0, S))[0]) * scale


@settings(max_examples=100, deadline=None, database=None)
@given(vec3, st.floats(1e-3, 1e3))
def test_zero_for_symmetric_psd_residue(b, alpha):
    """R = alpha b b^T (c = -alpha b) is symmetric PSD: w = 0 exactly (rank-one form)."""
    c = -alpha * b
    w = float(rank_one(jnp.asarray(c), jnp.asarray(b)))
    # 0 up to eps^2 |c||b|: XLA may contract the cross product with an FMA
    assert w <= 0.0 and abs(w) <= 1e-30 * alpha * (b @ b)
    if np.count_nonzero(b) == 1:
        assert w == 0.0
    R = alpha * np.outer(b, b)
    w_lit = float(literal(jnp.asarray(R)))
    assert abs(w_lit) <= 1e-14 * max(np.abs(R).max(), 1e-300)


def test_strictly_negative_unless_antiparallel():
    rng = np.random.default_rng(0)
    for _ in range(200):
        c, b = rng.normal(size=3), rng.normal(size=3)
        assert float(rank_one(jnp.asarray(c), jnp.asarray(b))) < 0.0
        c2 = 2.0 * b  # parallel but not anti-parallel: R = -2 b b^T, negative definite part
        np.testing.assert_allclose(
            float(rank_one(jnp.asarray(c2), jnp.asarray(b))), -4.0 * b @ b, rtol=1e-14
        )


def _decimal_w(c, b):
    getcontext().prec = 50
    c, b = [Decimal(float(x)) for x in c], [Decimal(float(x)) for x in b]
    cb = sum(x * y for x, y in zip(c, b))
    n = (sum(x * x for x in c) * sum(y * y for y in b)).sqrt()
    return float(-cb - n)


def test_cancellation_free_near_rac():
    """Near w -> 0 the rank-one form is accurate to its conditioning (50-digit reference).

    w(c, b) itself has relative condition ~ |c||b| / |c x b| = 1 / sin(angle); the plain
    formula -(c.b) - |c||b| loses ~1 / angle^2 instead (checked to fail here).
    """
    rng = np.random.default_rng(1)
    eps = np.finfo(float).eps
    for delta in (1e-2, 1e-5, 1e-8, 1e-11):
        for _ in range(20):
            b = rng.normal(size=3)
            c = -rng.uniform(0.1, 10.0) * b + delta * rng.normal(size=3)
            ref = _decimal_w(c, b)
            cond = np.linalg.norm(c) * np.linalg.norm(b) / np.linalg.norm(np.cross(c, b))
            got = float(rank_one(jnp.asarray(c), jnp.asarray(b)))
            assert abs(got - ref) <= 8 * eps * cond * abs(ref)
            if delta <= 1e-5:
                naive = -(c @ b) - np.linalg.norm(c) * np.linalg.norm(b)
                assert abs(naive - ref) > 8 * eps * cond * abs(ref)


@pytest.mark.slow
def test_rac_measure_nonpositive_on_robots(paper, arm7, paper_qs, arm7_qs):
    for robot, qs in ((paper, paper_qs), (arm7, arm7_qs)):
        w = np.asarray(w_batch(robot, qs))
        assert w.shape == (len(qs), robot.num_passive)
        assert np.all(w <= 0.0) and np.all(np.isfinite(w))


# -- gradients against central finite differences ----------------------------------------
def _fd(f, x, h):
    x = np.asarray(x, dtype=float)
    out = []
    for k in range(x.size):
        e = np.zeros_like(x).ravel()
        e[k] = h
        e = e.reshape(x.shape)
        out.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(out, axis=-1)  # (..., x.size)


@pytest.mark.parametrize("name", ["paper", pytest.param("arm7", marks=pytest.mark.slow)])
def test_grad_wrt_q(name, paper, arm7, paper_qs, arm7_qs):
    robot, qs = (paper, paper_qs[:3]) if name == "paper" else (arm7, arm7_qs[:2])
    for q in qs:
        g = np.asarray(dw(robot, jnp.asarray(q))[1])
        fd = _fd(lambda x: w_fn(robot, jnp.asarray(x)), q, 1e-5)
        assert np.all(np.isfinite(g))
        np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-7 * np.abs(fd).max())


def test_grad_near_rac_on_cancellation_branch(paper, paper_qs):
    q = paper_qs[0]
    modes = modes_at(paper, paper_qs, 0)
    assert float(jnp.sum(modes.c * modes.b)) < 0  # the c.b < 0 (cross-product) branch
    g = np.asarray(dw(paper, jnp.asarray(q))[1])
    fd = _fd(lambda x: w_fn(paper, jnp.asarray(x)), q, 1e-6)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8 * np.abs(fd).max())


@pytest.mark.parametrize("leaf", ["link_mass", "link_com", "stiffness", "origin_xyz"])
@pytest.mark.parametrize("name", ["paper", pytest.param("arm7", marks=pytest.mark.slow)])
def test_grad_wrt_robot_leaves(name, leaf, paper, arm7, paper_qs, arm7_qs):
    robot, q = (paper, paper_qs[1]) if name == "paper" else (arm7, arm7_qs[0])
    q = jnp.asarray(q)
    g = np.asarray(getattr(dw(robot, q)[0], leaf))  # (m, *leaf.shape)
    x0 = np.asarray(getattr(robot, leaf))
    h = 1e-6 * max(np.abs(x0).max(), 1.0) if leaf != "stiffness" else 1e-4 * x0.min()
    fd = _fd(lambda x: w_fn(robot.replace(**{leaf: jnp.asarray(x)}), q), x0, h)
    fd = fd.reshape(g.shape)
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7 * max(np.abs(fd).max(), 1e-12))
    if name == "paper" and leaf == "stiffness":
        # m = 1: R_1 = -(J_p - G) G^T / S does not depend on k_p at all
        np.testing.assert_allclose(g, 0.0, atol=1e-18)


# -- batching ---------------------------------------------------------------------------
def test_vmap_equals_loop(paper, arm7, paper_qs, arm7_qs):
    for robot, qs in ((paper, paper_qs), (arm7, arm7_qs)):
        batched = np.asarray(w_batch(robot, qs))
        loop = np.array([np.asarray(w_fn(robot, jnp.asarray(q))) for q in qs])
        np.testing.assert_allclose(batched, loop, rtol=1e-12, atol=1e-18)


def test_singular_in_batch_does_not_poison_neighbours(paper, paper_qs):
    qs = np.array(paper_qs)
    qs[1, 2] = np.pi / 2  # shoulder gimbal lock
    w = np.asarray(w_batch(paper, qs))
    assert np.isnan(w[1]).all() and np.isfinite(np.delete(w, 1, axis=0)).all()
    np.testing.assert_allclose(
        np.delete(w, 1, axis=0),
        np.delete(np.asarray(w_batch(paper, paper_qs)), 1, axis=0),
        rtol=1e-14,
    )
    _, g_q = dw(paper, jnp.asarray(qs[1]))  # NaN there, but no exception
    assert np.isnan(np.asarray(g_q)).all() or np.isfinite(np.asarray(g_q)).all()


# -- theorem conditions and Definitions 1, 2 ------------------------------------------------
def test_positive_real_conditions_constructed():
    rng = np.random.default_rng(3)
    b = rng.uniform(0.5, 2.0, size=(2, 3))
    sym = np.einsum("ik,il->ikl", b, b) * np.array([1.0, 3.0])[:, None, None]
    pr = racjax.positive_real_conditions(jnp.asarray(sym))
    assert np.all(pr.symmetric) and np.all(pr.positive_diagonal) and bool(pr.positive_real)
    general = -np.einsum("ik,il->ikl", rng.normal(size=(2, 3)), b)
    pr = racjax.positive_real_conditions(jnp.asarray(general))
    assert not np.any(pr.symmetric) and not bool(pr.positive_real)
    neg = sym.copy()
    neg[1, 2, 2] = -1e-3  # symmetric, one negative diagonal element
    pr = racjax.positive_real_conditions(jnp.asarray(neg))
    assert np.all(pr.symmetric)
    assert list(np.asarray(pr.positive_diagonal)) == [True, False]
    assert not bool(pr.positive_real)


def test_positive_real_conditions_direct(paper, arm7, paper_qs, arm7_qs):
    """Against a direct NumPy reading of the theorem on the residues of real configurations."""
    for robot, qs in ((paper, paper_qs), (arm7, arm7_qs)):
        for k in range(len(qs)):
            R = np.asarray(modes_at(robot, qs, k).residues)
            pr = racjax.positive_real_conditions(jnp.asarray(R))
            sym = np.abs(R - np.swapaxes(R, 1, 2)).max(axis=(1, 2)) <= 1e-9 * np.abs(R).max(
                axis=(1, 2)
            )
            diag = np.all(np.diagonal(R, axis1=1, axis2=2) > 0, axis=1)
            assert list(np.asarray(pr.symmetric)) == list(sym)
            assert list(np.asarray(pr.positive_diagonal)) == list(diag)
            assert bool(pr.positive_real) == bool(np.all(sym & diag))


def _direct_index(robot, qs, k, freqs, oracle):
    """lambda_min of He G_i(jw) (eq. 20) and of He jw C (jwI - A)^-1 B (eqs. 11, 18)."""
    modes = modes_at(robot, qs, k)
    A, B, C = oracle.robot_abc(robot, qs[k])  # Pinocchio M, J; NumPy eqs. 8-10
    om, ze, R = (np.asarray(x) for x in (modes.omega, modes.zeta, modes.residues))
    per_mode, total = [], []
    for w in freqs:
        s = 1j * w
        Gi = [s / (s * s + 2 * ze[i] * om[i] * s + om[i] ** 2) * R[i] for i in range(len(om))]
        per_mode.append([np.linalg.eigvalsh(G + G.conj().T)[0] for G in Gi])
        G = s * C @ np.linalg.solve(s * np.eye(A.shape[0]) - A, B)
        total.append(np.linalg.eigvalsh(G + G.conj().T)[0])
    return modes, np.array(per_mode), np.array(total)


@pytest.mark.parametrize("name", ["paper", "arm7"])
def test_passivity_index_direct(name, paper, arm7, paper_qs, arm7_qs, oracle):
    if name == "paper":
        robot, qs, k = paper, paper_qs, 1
    else:  # proportional damping: the modal sum is exact (test_modal)
        robot, qs, k = arm7.replace(damping=2e-4 * arm7.stiffness), arm7_qs, 0
    freqs = np.concatenate([np.geomspace(1.0, 3e3, 60), [100.0, 297.0, 313.0]])
    modes, per_mode, total = _direct_index(robot, qs, k, freqs, oracle)
    idx = racjax.passivity_index(modes, jnp.asarray(freqs))
    assert idx.per_mode.shape == (freqs.size, robot.num_passive)
    assert idx.total.shape == (freqs.size,)
    np.testing.assert_allclose(
        idx.per_mode, per_mode, rtol=1e-9, atol=1e-9 * np.abs(per_mode).max()
    )
    np.testing.assert_allclose(idx.total, total, rtol=1e-7, atol=1e-9 * np.abs(total).max())


def _modes_of(c, b, omega, zeta):
    c, b = np.atleast_2d(c), np.atleast_2d(b)
    R = -np.einsum("ik,il->ikl", c, b)
    R0 = np.diag([0.3, 0.2, 0.1])
    return Modes(*(jnp.asarray(x) for x in (omega, zeta, R, R0, c, b)), jnp.asarray(False))


def test_passivity_index_min_over_frequency_is_w_over_2_zeta_omega():
    """min_w lambda_min(G_i(jw) + G_i^H(jw)) = w_i / (2 zeta_i omega_i), attained at omega_i.

    Proof sketch: G_i(jw) = g R_i with g = 1 / (2 zeta omega_i + j beta) on a circle,
    |g|^2 = Re(g) / (2 zeta omega_i); for R_i = -c b^T the minimum eigenvalue is
    (1/(2 zeta omega_i)) (t|c.b|... ) decreasing in t = 2 zeta omega_i Re g in (0, 1].
    """
    rng = np.random.default_rng(4)
    for k in range(40):
        b = rng.normal(size=3)
        c = (
            rng.normal(size=3)
            if k % 2
            else -1.3 * b + 10.0 ** rng.uniform(-6, 0) * rng.normal(size=3)
        )
        omega, zeta = 10 ** rng.uniform(1.5, 3), 10 ** rng.uniform(-4, -1)
        modes = _modes_of(c, b, [omega], [zeta])
        band = omega * (1 + np.linspace(-30 * zeta, 30 * zeta, 601))
        freqs = np.sort(
            np.concatenate([np.geomspace(omega / 100, omega * 100, 400), band, [omega]])
        )
        idx = np.asarray(racjax.passivity_index(modes, jnp.asarray(freqs)).per_mode[:, 0])
        w = float(racjax.rank_one_measure(jnp.asarray(c), jnp.asarray(b)))
        bound = w / (2 * zeta * omega)
        scale = np.linalg.norm(c) * np.linalg.norm(b) / (2 * zeta * omega)
        assert np.all(idx <= 1e-12 * scale)  # never positive
        assert np.all(idx >= bound - 1e-12 * scale)  # never below w / (2 zeta omega)
        np.testing.assert_allclose(idx[freqs == omega][0], bound, atol=1e-12 * scale)


def test_passivity_index_zero_at_rac_negative_otherwise():
    rng = np.random.default_rng(5)
    b = rng.normal(size=(2, 3))
    freqs = jnp.asarray(np.geomspace(1.0, 1e4, 300))
    rac = _modes_of(-np.array([[0.7], [2.0]]) * b, b, [120.0, 250.0], [0.01, 0.02])
    idx = racjax.passivity_index(rac, freqs)
    scale = np.abs(np.asarray(rac.residues)).max() / (2 * 0.01 * 120.0)
    np.testing.assert_allclose(idx.per_mode, 0.0, atol=1e-13 * scale)
    np.testing.assert_allclose(idx.total, 0.0, atol=1e-13 * scale)  # m = 2 < 3: singular PSD
    off = _modes_of(rng.normal(size=(2, 3)), b, [120.0, 250.0], [0.01, 0.02])
    idx = racjax.passivity_index(off, freqs)
    assert np.all(np.asarray(idx.per_mode) < 0) and np.all(np.asarray(idx.total) < 0)
