"""measure_on_grid (fast kernel and generic route) against the per-configuration reference.

Oracle: ``racjax.arm_angle_ik`` + ``racjax.modal_analysis`` + ``racjax.measure_from_modes`` per
(tip, arm angle), vmapped over flattened pairs here (independent of racjax.batch.grid and of the
fast kernel's reduction). Robots: the paper robot; the same with changed masses, centres of
mass, full inertia tensors, a rotated elbow frame, an offset tip and a non-zero passive
equilibrium; and a paper arm on a 2-joint flexible base (m = 2). Shapes are padded to one size
per robot so that each jitted function compiles once.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import racjax
from racjax.batch.fast_kernel import fast_path_reason
from racjax.batch.grid import measure_chunks
from racjax.batch.route import Kernel, route_of
from racjax.util.smallmat import eigh2

T_PAD, K_PAD, P_PAD = 64, 8, 512
RTOL = 1e-10


@jax.jit
def _oracle(robot, tips, psis):
    """Per-pair reference: tips (P, 3), psis (P,) -> measure (P, m), omega (P, m), valid (P,)."""

    def one(tip, psi):
        q, reachable = racjax.arm_angle_ik(robot, tip, psi)
        modes = racjax.modal_analysis(robot, jnp.where(reachable, q, robot.rest_configuration()))
        return racjax.measure_from_modes(modes), modes.omega, reachable & ~modes.singular

    return jax.vmap(one)(tips, psis)


def oracle(robot, tips, angles):
    """Reference on the (T, K) grid, computed pair by pair (padded to P_PAD pairs)."""
    T, K = len(tips), len(angles)
    pt = np.repeat(np.asarray(tips), K, axis=0)
    pp = np.tile(np.asarray(angles), T)
    P = pt.shape[0]
    assert P <= P_PAD
    pt = np.concatenate([pt, np.repeat(pt[-1:], P_PAD - P, axis=0)])
    pp = np.concatenate([pp, np.repeat(pp[-1:], P_PAD - P)])
    w, om, ok = (np.asarray(x)[:P] for x in _oracle(robot, jnp.asarray(pt), jnp.asarray(pp)))
    m = robot.num_passive
    return w.reshape(T, K, m), om.reshape(T, K, m), ok.reshape(T, K)


def grid(robot, tips, angles, **kw):
    """measure_on_grid with tips padded to T_PAD and angles to K_PAD (one compilation)."""
    T, K = len(tips), len(angles)
    tips = np.concatenate([tips, np.repeat(tips[-1:], T_PAD - T, axis=0)])
    angles = np.concatenate([angles, np.repeat(angles[-1:], K_PAD - K)])
    res = racjax.measure_on_grid(robot, tips, angles, **kw)
    return res.measure[:T, :K], res.omega[:T, :K], res.valid[:T, :K]


def sample_tips(robot, n, seed):
    """Tips around the shoulder at distances from 0 to beyond reach, plus special points."""
    rng = np.random.default_rng(seed)
    s = np.asarray(racjax.shoulder_frame(robot)[0])
    l2 = np.linalg.norm(np.asarray(robot.origin_xyz[robot.arm_joints[3]]))
    l3 = np.linalg.norm(np.asarray(robot.tip_xyz))
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radii = rng.uniform(0.0, 1.15 * (l2 + l3), size=n)
    special = np.array(
        [
            s,  # at the shoulder: unreachable
            s + [0.0, 0.0, -0.8 * (l2 + l3)],  # straight down: fallback basis
            s + [0.0, 0.0, 0.7 * (l2 + l3)],  # straight up
            s + [0.0, 0.0, 0.5 * abs(l2 - l3)],  # too close to the shoulder
            s + [0.0, 1.05 * (l2 + l3), 0.0],  # too far
        ]
    )
    return np.concatenate([special, s + radii[:, None] * dirs])


def assert_matches(got, ref, m):
    w, om, ok = got
    w_ref, om_ref, ok_ref = ref
    np.testing.assert_array_equal(ok, ok_ref)
    assert np.all(np.isnan(w[~ok])) and np.all(np.isnan(om[~ok]))
    assert np.all(np.isfinite(w[ok])) and np.all(np.isfinite(om[ok]))
    assert w.shape[-1] == om.shape[-1] == m
    scale = np.abs(w_ref[ok_ref]).max()
    np.testing.assert_allclose(w[ok], w_ref[ok_ref], rtol=RTOL, atol=1e-12 * scale)
    np.testing.assert_allclose(om[ok], om_ref[ok_ref], rtol=RTOL)


ANGLES = np.linspace(-np.pi, np.pi, K_PAD, endpoint=False) + 0.1


def _rot(axis, angle):
    return np.asarray(racjax.rbd.kinematics.axis_angle_matrix(jnp.asarray(axis, float), angle))


@pytest.fixture(scope="module")
def modified(paper):
    """Paper robot with other masses, off-axis centres of mass, full inertia tensors, a rotated
    elbow frame, an offset tip and a non-zero passive equilibrium."""
    el = paper.arm_joints[3]
    s3 = paper.arm_joints[2]
    mass = np.asarray(paper.link_mass).copy()
    com = np.asarray(paper.link_com).copy()
    inertia = np.asarray(paper.link_inertia).copy()
    mass[[0, s3, el]] = [14.0, 5.5, 3.2]
    com[0] = [0.05, -0.03, 0.1]
    com[s3] = [0.01, -0.02, -0.12]
    com[el] = [-0.015, 0.01, 0.14]
    for i, (ax, ang) in zip((0, s3, el), (([1, 2, 3], 0.4), ([0, 1, 1], 0.7), ([1, 0, 2], -0.5))):
        R = _rot(np.asarray(ax) / np.linalg.norm(ax), ang)
        inertia[i] = R @ inertia[i] @ R.T
    origin_rot = np.asarray(paper.origin_rot).copy()
    origin_rot[el] = _rot([0.0, 0.0, 1.0], 0.3)  # keeps the elbow axis normal to the links
    return paper.replace(
        link_mass=jnp.asarray(mass),
        link_com=jnp.asarray(com),
        link_inertia=jnp.asarray(inertia),
        origin_rot=jnp.asarray(origin_rot),
        tip_xyz=jnp.asarray([0.03, 0.0, 0.25]),
        equilibrium=jnp.asarray([0.4]),
        stiffness=jnp.asarray([4.1e4]),
    )


def test_paper_matches_reference(paper):
    tips = sample_tips(paper, 40, seed=0)
    got = grid(paper, tips, ANGLES)
    ref = oracle(paper, tips, ANGLES)
    assert_matches(got, ref, 1)
    assert 10 < ref[2].any(axis=1).sum() < len(tips) - 3  # both reachable and unreachable tips
    assert not ref[2][[0, 3, 4]].any() and ref[2][[1, 2]].all()


def test_modified_robot_matches_reference(modified):
    assert fast_path_reason(modified) is None
    tips = sample_tips(modified, 40, seed=1)
    assert_matches(grid(modified, tips, ANGLES), oracle(modified, tips, ANGLES), 1)


@pytest.mark.slow
def test_two_passive_joints_match_reference(base2):
    assert route_of(base2).kernel() is Kernel.FAST
    tips = sample_tips(base2, 40, seed=2)
    got = grid(base2, tips, ANGLES)
    ref = oracle(base2, tips, ANGLES)
    assert_matches(got, ref, 2)
    assert np.all(np.diff(got[1][got[2]], axis=-1) > 0)  # modes ascending in frequency


def test_eigh2_closed_form():
    """The fast kernel's closed-form 2 x 2 symmetric eigenproblem against numpy.linalg.eigh."""
    rng = np.random.default_rng(5)
    A = rng.normal(size=(200, 2, 2))
    A = A @ np.swapaxes(A, -1, -2) + 1e-3 * np.eye(2)
    A[:5] = [
        [[1.0, 0.0], [0.0, 1.0]],
        [[2.0, 0.0], [0.0, 1.0]],
        [[1.0, 0.0], [0.0, 2.0]],
        [[1.0, 1e-9], [1e-9, 1.0]],
        [[3.0, -1.0], [-1.0, 3.0]],
    ]
    mu, U = eigh2(jnp.asarray(A[:, 0, 0]), jnp.asarray(A[:, 0, 1]), jnp.asarray(A[:, 1, 1]))
    mu_ref, U_ref = np.linalg.eigh(A)
    np.testing.assert_allclose(np.stack(mu, -1), mu_ref[:, ::-1], rtol=1e-13, atol=1e-15)
    for mode, ref_col in ((0, 1), (1, 0)):
        u = np.stack(U[mode], -1)
        np.testing.assert_allclose(np.linalg.norm(u, axis=-1), 1.0, rtol=1e-14)
        np.testing.assert_allclose(
            np.abs(np.sum(u * U_ref[:, :, ref_col], -1))[1:], 1.0, rtol=1e-12
        )  # [0] is a double eigenvalue: any basis
        np.testing.assert_allclose(
            np.einsum("bij,bj->bi", A, u), np.stack(mu, -1)[:, mode, None] * u, atol=1e-12
        )


def test_generic_route_and_chunking(paper):
    tips = sample_tips(paper, 40, seed=3)
    fast = grid(paper, tips, ANGLES)
    generic = grid(paper, tips, ANGLES, method="generic")
    assert_matches(fast, generic, 1)
    # Chunking: 2 chunks of T_PAD tips (the last one padded) give the same as one call each.
    more = np.concatenate([tips, sample_tips(paper, 30, seed=6)])
    chunked = racjax.measure_on_grid(paper, more, ANGLES, chunk=T_PAD)
    second = grid(paper, more[T_PAD:], ANGLES)
    for a, b, c in zip(chunked, fast, second):
        np.testing.assert_array_equal(a[: len(tips)], b)
        np.testing.assert_array_equal(a[T_PAD:], c)
    blocks = list(measure_chunks(paper, more, ANGLES, chunk=T_PAD))
    assert [(a, b) for a, b, _ in blocks] == [(0, T_PAD), (T_PAD, len(more))]


def test_gimbal_lock_is_regular_in_fast_kernel(paper):
    """At the Euler gimbal lock (shoulder_y = pi/2) the generic route flags the configuration
    singular (its Euler-rate M_aa is singular); the fast kernel, in angular-velocity coordinates,
    returns the value that is continuous with the neighbouring arm angles."""
    q = jnp.array([0.0, 0.3, np.pi / 2, 0.4, 2.0])
    tip = np.asarray(racjax.tip_position(paper, q))
    psi = float(racjax.arm_angle_of(paper, q))
    delta = 1e-3
    angles = psi + delta * np.array([0.0, -1.0, 1.0, -2.0, 2.0])
    w_ref, _, ok_ref = oracle(paper, tip[None], angles)
    w, _, ok = grid(paper, tip[None], angles)
    assert not ok_ref[0, 0] and ok_ref[0, 1:].all()  # generic: singular at the lock only
    assert ok.all()
    np.testing.assert_allclose(w[0, 1:], w_ref[0, 1:], rtol=1e-7)
    # Continuity: Richardson extrapolation of the generic neighbours to psi (error O(delta^4)).
    mean1 = 0.5 * (w_ref[0, 1] + w_ref[0, 2])
    mean2 = 0.5 * (w_ref[0, 3] + w_ref[0, 4])
    np.testing.assert_allclose(w[0, 0], (4.0 * mean1 - mean2) / 3.0, rtol=1e-6)


def test_float32(paper):
    tips = sample_tips(paper, 40, seed=4)
    w64, om64, ok64 = grid(paper, tips, ANGLES)
    w32, om32, ok32 = grid(paper.astype(jnp.float32), tips, ANGLES)
    assert w32.dtype == np.float32
    both = ok64 & ok32
    assert both.sum() > 0.95 * ok64.sum()
    scale = np.abs(w64[both]).max()
    np.testing.assert_allclose(w32[both], w64[both], rtol=1e-3, atol=1e-4 * scale)
    np.testing.assert_allclose(om32[both], om64[both], rtol=1e-4)


def test_method_selection(paper):
    heavy_gimbal = paper.replace(link_mass=paper.link_mass.at[paper.arm_joints[0]].set(0.5))
    assert "gimbal" in fast_path_reason(heavy_gimbal)
    assert route_of(heavy_gimbal).kernel() is Kernel.GENERIC
    with pytest.raises(ValueError, match="method='fast'"):
        racjax.measure_on_grid(heavy_gimbal, np.zeros((1, 3)), [0.0], method="fast")
    with pytest.raises(ValueError, match="method must be"):
        racjax.measure_on_grid(paper, np.zeros((1, 3)), [0.0], method="quick")
    with pytest.raises(ValueError, match="tips must have shape"):
        racjax.measure_on_grid(paper, np.zeros((2, 2)), [0.0])
    empty = racjax.measure_on_grid(paper, np.zeros((0, 3)), [0.0, 1.0])
    assert empty.measure.shape == (0, 2, 1) and empty.valid.shape == (0, 2)


def test_non_finite_tips_and_arm_angles_are_invalid(paper):
    """NaN / +-inf tips or arm angles: NaN and valid False on both routes (the generic route's
    arm_angle_ik returned valid=True with NaN q for them), the other entries unchanged; no
    NumPy warning from the fast route's cos / sin."""
    import warnings

    tips = sample_tips(paper, 10, seed=7)
    tips[[2, 5, 8]] = [[np.nan, 0.0, 0.0], [0.1, np.inf, 0.0], [0.1, 0.0, -np.inf]]
    angles = ANGLES.copy()
    angles[[1, 4, 6]] = [np.nan, np.inf, -np.inf]
    finite = grid(paper, np.nan_to_num(tips, posinf=0.0, neginf=0.0), np.nan_to_num(angles))
    bad = np.zeros((len(tips), len(angles)), bool)
    bad[[2, 5, 8]], bad[:, [1, 4, 6]] = True, True
    assert finite[2][~bad].any()
    for method in ("fast", "generic"):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            w, om, ok = grid(paper, tips, angles, method=method)
        assert not ok[bad].any() and np.isnan(w[bad]).all() and np.isnan(om[bad]).all()
        ref = (
            finite
            if method == "fast"
            else grid(paper, np.nan_to_num(tips), np.nan_to_num(angles), method="generic")
        )
        np.testing.assert_array_equal(ok[~bad], ref[2][~bad])
        np.testing.assert_array_equal(w[~bad], ref[0][~bad])


def test_one_tip_of_shape_3(paper):
    tips = sample_tips(paper, 4, seed=8)
    one = racjax.measure_on_grid(paper, tips[1], ANGLES, chunk=T_PAD)
    rows = grid(paper, tips, ANGLES)
    assert one.measure.shape == (1, K_PAD, 1)
    np.testing.assert_array_equal(one.measure[0], rows[0][1])
