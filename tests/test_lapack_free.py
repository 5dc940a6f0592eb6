"""The generic (reduced) route without LAPACK: util/smallmat.py against numpy.linalg, the
reduced route against the former LAPACK algorithm (Cholesky, triangular solve, eigh, redone
here in NumPy/SciPy) and the state-space route, gradients against central differences, no
LAPACK/cuSOLVER custom call in the lowered ``vmap(grad(rac_measure))``, and a short run of
scripts/vmap_grad_check.py (fresh subprocess, with a timeout).
"""

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla

import racjax
from racjax.batch.grid import generic_chunk
from racjax.rac.modal import partition
from racjax.util import smallmat

ROOT = Path(__file__).resolve().parents[1]
#: primitives that lower to LAPACK (CPU) / cuSOLVER (GPU) custom calls
LINALG_PRIMITIVES = {"cholesky", "triangular_solve", "eigh", "eig", "svd", "lu", "qr", "schur"}
LINALG_WORDS = ("lapack", "cusolver", "hipsolver", "custom_call")


# -- smallmat against numpy.linalg -----------------------------------------------------------
@pytest.mark.parametrize("n", [2, 3, 5])
def test_jacobi_eigh_against_numpy(n):
    rng = np.random.default_rng(n)
    A = rng.normal(size=(64, n, n)) * 10.0 ** rng.uniform(-3, 3, size=(64, 1, 1))
    A = A + np.swapaxes(A, 1, 2)
    lam, V = (np.asarray(x) for x in smallmat.jacobi_eigh(jnp.asarray(A)))
    ref = np.linalg.eigvalsh(A)
    scale = np.abs(ref).max(axis=1, keepdims=True)
    assert np.all(np.abs(lam - ref) <= 8 * np.finfo(float).eps * n * scale)
    assert np.all(np.diff(lam, axis=1) >= 0)
    np.testing.assert_allclose(
        np.swapaxes(V, 1, 2) @ V, np.broadcast_to(np.eye(n), A.shape), atol=1e-14
    )
    np.testing.assert_allclose(A @ V, V * lam[:, None, :], atol=1e-13 * scale.max())
    np.testing.assert_allclose(np.asarray(smallmat.eigvalsh(jnp.asarray(A))), lam, rtol=0, atol=0)


def test_jacobi_eigh_tiny_huge_and_float32():
    """Scaled inside: entries of 1e-170 or 1e150 neither underflow nor overflow; float32 works."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(16, 3, 3))
    A = A + np.swapaxes(A, 1, 2)
    ref = np.linalg.eigvalsh(A)
    for s in (1e-170, 1e150):
        np.testing.assert_allclose(
            np.asarray(smallmat.eigvalsh(jnp.asarray(A * s))) / s,
            ref,
            atol=1e-14 * np.abs(ref).max(),
        )
    lam32 = np.asarray(smallmat.eigvalsh(jnp.asarray(A, jnp.float32)))
    assert lam32.dtype == np.float32
    np.testing.assert_allclose(lam32, ref, atol=1e-5 * np.abs(ref).max())


def test_eigh2_against_numpy_and_double_eigenvalue_gradient():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(64, 2, 2))
    A = A + np.swapaxes(A, 1, 2)
    mu, U = smallmat.eigh2(*(jnp.asarray(A[:, i, j]) for i, j in ((0, 0), (0, 1), (1, 1))))
    np.testing.assert_allclose(np.stack(mu[::-1], -1), np.linalg.eigvalsh(A), atol=1e-14)
    for k in range(2):
        u = np.stack(U[k], -1)
        np.testing.assert_allclose(
            np.einsum("bij,bj->bi", A, u), np.asarray(mu[k])[:, None] * u, atol=1e-14
        )
    # at a double eigenvalue (p = q, r = 0) the gradient of mu_hi + mu_lo is finite (= 2)
    g = jax.grad(lambda p: sum(smallmat.eigh2(p, 0.0 * p, p)[0]))(1.0)
    assert np.isfinite(g) and abs(g - 2.0) < 1e-15


@pytest.mark.parametrize("tiny", [1e-3, 1e-8, 1e-12])
def test_singular_values_against_construction(tiny):
    """sigma of U diag(s) V^T (4 x 3) with known s: error ~eps sigma_max, as an SVD."""
    rng = np.random.default_rng(5)
    for _ in range(20):
        U, _ = np.linalg.qr(rng.normal(size=(4, 3)))
        W, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        s = np.array([tiny, 0.7, 2.0])
        Y = U @ np.diag(s) @ W.T
        cols = [[jnp.asarray(Y[i, c]) for i in range(4)] for c in range(3)]
        sv = np.array(smallmat.jacobi_singular_values(cols))
        np.testing.assert_allclose(sv, s, rtol=1e-14, atol=20 * np.finfo(float).eps * 2.0)


def test_ldl_solve_against_numpy():
    rng = np.random.default_rng(6)
    for n in (1, 4, 7):
        M = rng.normal(size=(8, n, n))
        M = M @ np.swapaxes(M, 1, 2) + 0.1 * np.eye(n)
        B = rng.normal(size=(8, n, 3))
        L, D = smallmat.ldl(smallmat.rows(jnp.asarray(M)))
        X = np.asarray(smallmat.from_rows(smallmat.ldl_solve(L, D, smallmat.rows(jnp.asarray(B)))))
        np.testing.assert_allclose(X, np.linalg.solve(M, B), rtol=1e-10, atol=1e-12)
        Lc = np.linalg.cholesky(M)  # L D^1/2 is the Cholesky factor
        for i in range(n):
            np.testing.assert_allclose(np.asarray(D[i]), Lc[:, i, i] ** 2, rtol=1e-13)


# -- the reduced route against the former LAPACK algorithm --------------------------------------
def lapack_reduced(robot, q):
    """The reduced route as it was with LAPACK (Cholesky, triangular solve, eigh), in SciPy,
    on M and J from racjax.rac.modal.partition: (omega, zeta, residues, R0, w)."""
    b = [np.asarray(x) for x in partition(robot, jnp.asarray(q))]
    M_pp, M_pa, M_aa, J_p, J_v = b
    m = M_pp.shape[0]
    L = np.linalg.cholesky(M_aa)
    Y = sla.solve_triangular(L, np.concatenate([M_pa.T, J_v.T], 1), lower=True)
    Y_p, Y_v = Y[:, :m], Y[:, m:]
    G, S, R0 = Y_v.T @ Y_p, M_pp - Y_p.T @ Y_p, Y_v.T @ Y_v
    kp, kv = np.asarray(robot.stiffness), np.asarray(robot.damping)
    ki = 1.0 / np.sqrt(kp)
    mu, V = np.linalg.eigh(ki[:, None] * S * ki[None, :])
    mu, V = mu[::-1], V[:, ::-1]
    omega = 1.0 / np.sqrt(mu)
    phi = ki[:, None] * V / np.sqrt(mu)[None, :]
    zeta = np.einsum("pi,p,pi->i", phi, kv, phi) / (2.0 * omega)
    c, bb = ((J_p - G) @ phi).T, (G @ phi).T
    R = -np.einsum("ik,il->ikl", c, bb)
    w = np.linalg.eigvalsh(R + np.swapaxes(R, 1, 2))[:, 0]
    return omega, zeta, R, R0, w


@pytest.fixture(scope="module")
def base3(paper):
    """The paper arm on a 3-joint flexible base (waist z, tilt x, roll y), proportional
    damping D = 2e-4 K (the reduction is then exact for m > 1): exercises the Jacobi m x m
    eigenproblem."""
    old = '<joint name="shoulder_x" type="continuous">\n    <parent link="torso"/>'
    assert old in paper.urdf
    extra = """<joint name="tilt" type="revolute">
    <parent link="torso"/><child link="girdle"/>
    <origin xyz="0.05 0.01 0.1" rpy="0 0 0.2"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="0" velocity="0"/>
  </joint>
  <link name="girdle"><inertial><origin xyz="0.08 0 0.05" rpy="0 0 0"/><mass value="4.0"/>
    <inertia ixx="0.02" ixy="0.001" ixz="0" iyy="0.03" iyz="0" izz="0.025"/></inertial></link>
  <joint name="roll" type="revolute">
    <parent link="girdle"/><child link="clavicle"/>
    <origin xyz="0.03 0 0.02" rpy="0.1 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" effort="0" velocity="0"/>
  </joint>
  <link name="clavicle"><inertial><origin xyz="0.04 0.01 0" rpy="0 0 0"/><mass value="2.5"/>
    <inertia ixx="0.01" ixy="0" ixz="0.002" iyy="0.012" iyz="0" izz="0.008"/></inertial></link>
  <joint name="shoulder_x" type="continuous">
    <parent link="clavicle"/>"""
    passive = {"waist": (3.0e4, 0.0), "tilt": (5.0e4, 0.0), "roll": (4.0e4, 0.0)}
    robot = racjax.parse_urdf(paper.urdf.replace(old, extra), passive=passive)
    assert robot.num_passive == 3
    return robot.replace(damping=2e-4 * robot.stiffness)


def _configs(robot, n, seed):
    rng = np.random.default_rng(seed)
    qs = rng.uniform(-np.pi, np.pi, size=(n, robot.num_joints))
    qs[:, list(robot.passive_index)] = np.asarray(robot.equilibrium)
    return qs


modes_b = jax.jit(
    jax.vmap(lambda r, q, m: racjax.modal_analysis(r, q, method=m), in_axes=(None, 0, None)),
    static_argnums=2,
)
measure_b = jax.jit(jax.vmap(racjax.rac_measure, in_axes=(None, 0)))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper", "arm7", "base3"])
def test_reduced_equals_former_lapack_route(name, paper, arm7, base3):
    robot = {"paper": paper, "arm7": arm7, "base3": base3}[name]
    qs = _configs(robot, 16, 7)
    if name == "paper":  # include 1e-3 rad from the gimbal lock and from the straight elbow
        qs[0, 2], qs[1, 4], qs[2, 2], qs[2, 4] = (
            np.pi / 2 - 1e-3,
            np.pi - 1e-3,
            -np.pi / 2 + 1e-3,
            1e-3,
        )
    red = modes_b(robot, jnp.asarray(qs), "reduced")
    w = np.asarray(measure_b(robot, jnp.asarray(qs)))
    assert not np.any(red.singular)
    for k, q in enumerate(qs):
        omega, zeta, R, R0, w_ref = lapack_reduced(robot, q)
        # ~1e-12 relative; the near-lock rows are conditioned ~eps / 3e-7 (both routes)
        rtol = 1e-12 if k > 2 or name != "paper" else 1e-8
        np.testing.assert_allclose(red.omega[k], omega, rtol=rtol)
        np.testing.assert_allclose(red.zeta[k], zeta, rtol=rtol)
        np.testing.assert_allclose(red.residues[k], R, rtol=rtol, atol=rtol * np.abs(R).max())
        np.testing.assert_allclose(
            red.rigid_residue[k], R0, rtol=rtol, atol=rtol * np.abs(R0).max()
        )
        # w of the m = 3 robot hangs on the Jacobi vs LAPACK eigenvectors: the LAPACK, Jacobi
        # and state-space routes and the SciPy oracle differ by up to 4e-12 among themselves
        w_rtol = 1e-11 if name == "base3" else rtol
        np.testing.assert_allclose(w[k], w_ref, rtol=w_rtol, atol=1e-14 * np.abs(R).max())


@pytest.mark.slow
def test_m3_equals_state_space_and_oracle(base3, oracle):
    """m = 3 (Jacobi eigenproblem) against the literal state-space route and the SciPy oracle."""
    qs = _configs(base3, 4, 8)
    red = modes_b(base3, jnp.asarray(qs), "reduced")
    ss = modes_b(base3, jnp.asarray(qs), "state_space")
    assert np.all(np.diff(np.asarray(red.omega), axis=-1) > 0)
    np.testing.assert_allclose(red.omega, ss.omega, rtol=1e-9)
    np.testing.assert_allclose(red.zeta, ss.zeta, rtol=1e-9)
    scale = np.abs(np.asarray(ss.residues)).max()
    np.testing.assert_allclose(red.residues, ss.residues, rtol=1e-8, atol=1e-10 * scale)
    omega, _, R, R0 = oracle.robot_modes(base3, qs[0])
    np.testing.assert_allclose(red.omega[0], omega, rtol=1e-9)
    np.testing.assert_allclose(red.residues[0], R, rtol=1e-8, atol=1e-10 * np.abs(R).max())
    np.testing.assert_allclose(red.rigid_residue[0], R0, rtol=1e-9, atol=1e-12 * np.abs(R0).max())


@pytest.mark.slow
def test_m3_gradient_against_central_differences(base3):
    q = jnp.asarray(_configs(base3, 1, 9)[0])
    jac = np.asarray(jax.jacrev(racjax.rac_measure, argnums=1)(base3, q))  # (m, N)
    assert np.isfinite(jac).all()
    w = jax.jit(racjax.rac_measure)
    h = 1e-6
    for j in range(base3.num_joints):
        e = jnp.zeros_like(q).at[j].set(h)
        fd = (np.asarray(w(base3, q + e)) - np.asarray(w(base3, q - e))) / (2 * h)
        np.testing.assert_allclose(jac[:, j], fd, rtol=1e-5, atol=1e-7 * np.abs(jac).max())


# -- no LAPACK in the lowered programs ------------------------------------------------------------
def _primitives(jaxpr, found=None):
    found = set() if found is None else found
    for eqn in jaxpr.eqns:
        found.add(eqn.primitive.name)
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            _primitives(sub, found)
    return found


def _assert_no_linalg(fun, *args):
    closed = jax.make_jaxpr(fun)(*args)
    prims = _primitives(closed.jaxpr)
    assert not prims & LINALG_PRIMITIVES, prims & LINALG_PRIMITIVES
    hlo = jax.jit(fun).lower(*args).as_text().lower()
    assert not [w for w in LINALG_WORDS if w in hlo]


@pytest.mark.parametrize(
    "name",
    [
        "paper",
        pytest.param("arm7", marks=pytest.mark.slow),
        pytest.param("base3", marks=pytest.mark.slow),
    ],
)
def test_vmap_grad_has_no_lapack_call(name, paper, arm7, base3):
    robot = {"paper": paper, "arm7": arm7, "base3": base3}[name]
    qs = jnp.zeros((4, robot.num_joints), robot.dtype)
    vg = jax.vmap(jax.grad(lambda q: racjax.rac_measure(robot, q)[0]))
    _assert_no_linalg(vg, qs)
    # gradients with respect to the robot's parameters too (design studies)
    _assert_no_linalg(
        jax.vmap(jax.grad(lambda r, q: racjax.rac_measure(r, q)[0]), in_axes=(None, 0)), robot, qs
    )
    _assert_no_linalg(jax.vmap(lambda q: racjax.modal_analysis(robot, q)), qs)


def test_primitive_scan_sees_lapack():
    """The check itself: the former route's calls are found (so the test above can fail)."""
    M = jnp.eye(3)[None].repeat(2, 0)
    with pytest.raises(AssertionError):
        _assert_no_linalg(jax.vmap(jnp.linalg.cholesky), M)
    with pytest.raises(AssertionError):
        _assert_no_linalg(jax.vmap(jnp.linalg.eigvalsh), M)


def test_generic_grid_chunk_has_no_lapack_call(paper):
    _assert_no_linalg(lambda t, p: generic_chunk(paper, t, p), jnp.zeros((2, 3)), jnp.zeros(3))
    r32 = paper.astype(jnp.float32)
    _assert_no_linalg(
        lambda t, p: generic_chunk(r32, t, p),
        jnp.zeros((2, 3), jnp.float32),
        jnp.zeros(3, jnp.float32),
    )


# -- vmap(grad) completes in a fresh process ----------------------------------------------------
@pytest.mark.slow
def test_vmap_grad_check_script_short():
    """scripts/vmap_grad_check.py, one run over 2000 configurations, with a timeout (the
    former LAPACK route hung here in most runs; the full check is 20 runs x 1e5)."""
    cmd = [
        sys.executable,
        str(ROOT / "scripts" / "vmap_grad_check.py"),
        "--runs",
        "1",
        "--configs",
        "2000",
        "--timeout",
        "240",
        "--src",
        str(ROOT / "src"),
    ]
    out = subprocess.run(cmd, capture_output=True, timeout=300, check=False)
    text = out.stdout.decode()
    assert out.returncode == 0, text + out.stderr.decode()
    assert "completed 1 of 1 runs" in text
    assert "2000/2000 finite gradients" in text, text
    assert json.loads(text.splitlines()[1].split("versions: ", 1)[1])["racjax_path"].startswith(
        str(ROOT / "src")
    )
