"""float32 against float64 over 1000 random reachable (tip, arm angle) of the paper robot.

Measured on this sample (LAPACK-free route, racjax.util.smallmat), float32 IK + modes + measure
vs float64: relative error of w median 5.6e-7, 99th percentile 1.2e-5, max 7.3e-4; of omega max
1.9e-4; absolute error of w where |w| < 1e-3 m/N max 1.6e-8 m/N. The tail sits near the
shoulder gimbal lock, where the error grows like ~2 eps32 / (min LDL^T pivot / max diagonal of
M_aa) (that ratio is 3.7e-4 for the worst one, above the float32 threshold 1e-4; the task-space
mobility ratio of the Jacobian test is at least 0.076). The bounds asserted here are a few
times above those measurements.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import racjax
from racjax.rac.modal import partition, singularity_thresholds

N = 1000


def _evaluate(robot, tip, psi):
    q, ok = racjax.arm_angle_ik(robot, tip, psi)
    modes = racjax.modal_analysis(robot, q)
    blocks = partition(robot, q)
    return q, ok, racjax.measure_from_modes(modes), modes.omega, modes.singular, blocks


def _ratios(blocks):
    """The two singularity tests' ratios, in NumPy float64 (independent of racjax.util.smallmat):
    (min LDL^T pivot / max diagonal of M_aa, sigma_min / sigma_max of L^-1 J_v^T)."""
    M = np.asarray(blocks.M_aa, np.float64)
    J = np.asarray(blocks.J_v, np.float64)
    L = np.linalg.cholesky(M)  # pivots of L D L^T: squares of the Cholesky diagonal
    piv = np.diagonal(L, axis1=1, axis2=2) ** 2
    mass = piv.min(1) / np.diagonal(M, axis1=1, axis2=2).max(1)
    Y = np.linalg.solve(L, np.swapaxes(J, 1, 2))
    sv = np.linalg.svd(Y, compute_uv=False)
    return mass, sv[:, -1] / sv[:, 0]


evaluate = jax.jit(jax.vmap(_evaluate, in_axes=(None, 0, 0)))


@pytest.fixture(scope="module")
def sample(paper):
    rng = np.random.default_rng(2024)
    d = rng.normal(size=(N, 3))
    d *= (rng.uniform(0.06, 0.54, N) / np.linalg.norm(d, axis=1))[:, None]  # |l2-l3|..l2+l3
    tips = np.array([0.2, 0.0, 0.0]) + d
    psi = rng.uniform(-np.pi, np.pi, N)
    r32 = paper.astype(jnp.float32)
    res64 = evaluate(paper, jnp.asarray(tips), jnp.asarray(psi))
    res32 = evaluate(r32, jnp.asarray(tips, jnp.float32), jnp.asarray(psi, jnp.float32))
    out64 = [np.asarray(x) for x in res64[:5]] + list(_ratios(res64[5]))
    out32 = [np.asarray(x) for x in res32[:5]] + list(_ratios(res32[5]))
    return out64, out32


def test_float64_by_default(paper, sample):
    out64, _ = sample
    assert paper.dtype == jnp.float64 and out64[2].dtype == np.float64
    assert out64[1].all() and not out64[4].any()


def test_float32_stays_float32(paper, sample):
    _, out32 = sample
    assert paper.astype(jnp.float32).dtype == jnp.float32
    assert all(x.dtype == np.float32 for x in (out32[0], out32[2], out32[3]))
    assert out32[1].all() and not out32[4].any()  # all reachable, none flagged singular


def _errors(w32, om32, w64, om64):
    w32, om32 = w32[:, 0].astype(float), om32[:, 0].astype(float)
    w64, om64 = w64[:, 0], om64[:, 0]
    rel_w = np.abs(w32 - w64) / np.abs(w64)
    rel_om = np.abs(om32 - om64) / om64
    near = np.abs(w64) < 1e-3
    return rel_w, rel_om, np.abs(w32 - w64)[near], near.sum()


def test_float32_accuracy(sample):
    """IK + modes + measure in float32 against the same in float64."""
    out64, out32 = sample
    rel_w, rel_om, abs_near, n_near = _errors(out32[2], out32[3], out64[2], out64[3])
    assert np.isfinite(rel_w).all()
    assert n_near >= 10  # the sample reaches the RAC region (w -> 0)
    assert rel_w.max() < 1.5e-3
    assert np.quantile(rel_w, 0.99) < 5e-5 and np.median(rel_w) < 3e-6
    # the tail is the conditioning of M_aa near the shoulder gimbal lock
    eps32 = float(np.finfo(np.float32).eps)
    assert np.all(rel_w <= 1e-4 + 10 * eps32 / out64[5])
    assert rel_om.max() < 5e-4
    assert abs_near.max() < 1e-7
    # cancellation-free near w = 0: the relative error does not blow up as |w| -> 0
    smallest = np.argsort(np.abs(out64[2][:, 0]))[:10]
    assert rel_w[smallest].max() < 1e-4


def test_healthy_workspace_not_flagged(paper, sample):
    """The singularity thresholds leave a wide margin over the paper's reachable workspace."""
    out64, out32 = sample
    m64, j64 = singularity_thresholds(jnp.float64)
    m32, j32 = singularity_thresholds(jnp.float32)
    assert out64[5].min() > 100 * m64 and out64[6].min() > 100 * j64
    assert out32[5].min() > m32 and out32[6].min() > j32
