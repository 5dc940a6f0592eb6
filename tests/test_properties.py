"""Property tests (hypothesis): the arm-angle IK round trip and the bounds of the RAC measure.

Oracles: the forward kinematics and the arm angle of the configuration the IK returns, NumPy's
``eigvalsh`` of R + R^T, and the exact identities of a rank-one residue R = -c b^T:
lambda(R + R^T) = {-(c.b) - |c||b|, 0, -(c.b) + |c||b|}, so -2|c||b| <= w <= 0, w = 0 exactly
when R is symmetric PSD (c = -alpha b, alpha >= 0) and w = -2|c||b| when c = alpha b.
Every jitted function takes one configuration, so each compiles once; ``max_examples`` is small.
"""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import racjax
from racjax.util import smallmat

SETTINGS = settings(
    max_examples=30,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
EPS = np.finfo(float).eps

finite = {"allow_nan": False, "allow_infinity": False, "allow_subnormal": False}
direction = st.tuples(*[st.floats(-1.0, 1.0, **finite)] * 3).map(np.array)
angle = st.floats(-np.pi, np.pi, **finite)
fraction = st.floats(0.01, 0.99, **finite)  # of the reachable distance range |l2-l3|..l2+l3


@jax.jit
def _round_trip(robot, tip, psi):
    q, ok = racjax.arm_angle_ik(robot, tip, psi)
    return q, ok, racjax.tip_position(robot, q), racjax.arm_angle_of(robot, q)


@jax.jit
def _modes_and_w(robot, tip, psi):
    q, ok = racjax.arm_angle_ik(robot, tip, psi)
    return ok, racjax.modal_analysis(robot, q), racjax.rac_measure(robot, q)


def _tip(robot, d, f):
    """A reachable tip: the shoulder centre plus a distance fraction f of the reach along d."""
    s = np.asarray(racjax.shoulder_frame(robot)[0])
    l2 = float(np.linalg.norm(np.asarray(robot.origin_xyz[robot.arm_joints[3]])))
    l3 = float(np.linalg.norm(np.asarray(robot.tip_xyz)))
    lo, hi = abs(l2 - l3), l2 + l3
    return s + (lo + f * (hi - lo)) * d / np.linalg.norm(d)


def _off_vertical(d) -> bool:
    """d at least 1e-3 rad away from the vertical: there the arm angle's reference direction
    (world -z, documented fallback +y within 1e-6 rad) makes psi ill-conditioned, ~eps / angle
    (d = (0, 1e-6, 1) loses 1.7e-9 rad in psi and 2.3e-11 m in the tip on the round trip)."""
    d = np.asarray(d, float)
    return np.linalg.norm(np.cross(d, [0.0, 0.0, 1.0])) > 1e-3 * np.linalg.norm(d)


def _wrap(x):
    return (x + np.pi) % (2 * np.pi) - np.pi


@SETTINGS
@given(d=direction, f=fraction, psi=angle)
def test_ik_round_trip(paper, d, f, psi):
    """arm_angle_ik then tip_position and arm_angle_of give back the tip and the arm angle."""
    assume(np.linalg.norm(d) > 1e-3 and _off_vertical(d))
    tip = _tip(paper, d, f)
    q, ok, tip_back, psi_back = (np.asarray(x) for x in _round_trip(paper, tip, psi))
    assert ok and np.isfinite(q).all()
    np.testing.assert_allclose(tip_back, tip, rtol=0, atol=1e-12)
    np.testing.assert_allclose(q[list(paper.passive_index)], np.asarray(paper.equilibrium))
    # the arm angle is defined by the elbow's offset from the shoulder-tip line: it is
    # ill-conditioned only when that circle shrinks to a point (at the reach limits), which
    # f in [0.01, 0.99] keeps well away from
    assert abs(_wrap(float(psi_back) - psi)) < 1e-9


@SETTINGS
@given(d=direction, f=fraction, psi=angle)
def test_ik_round_trip_m2(base2, d, f, psi):
    """The same on the paper arm on a 2-joint flexible base (non-zero passive equilibrium)."""
    assume(np.linalg.norm(d) > 1e-3 and _off_vertical(d))
    tip = _tip(base2, d, f)
    _, ok, tip_back, psi_back = (np.asarray(x) for x in _round_trip(base2, tip, psi))
    assert ok
    np.testing.assert_allclose(tip_back, tip, rtol=0, atol=1e-12)
    assert abs(_wrap(float(psi_back) - psi)) < 1e-9


@SETTINGS
@given(d=direction, f=fraction, psi=angle)
def test_measure_bounds_on_robot(base2, d, f, psi):
    """At reachable configurations: -2|c||b| <= w_i <= 0 and w_i = lambda_min(R_i + R_i^T)."""
    assume(np.linalg.norm(d) > 1e-3)
    ok, modes, w = _modes_and_w(base2, _tip(base2, d, f), psi)
    assume(bool(ok) and not bool(modes.singular))
    w = np.asarray(w)
    c, b, R = (np.asarray(x) for x in (modes.c, modes.b, modes.residues))
    bound = 2 * np.linalg.norm(c, axis=1) * np.linalg.norm(b, axis=1)
    assert np.all(w <= 0.0)
    assert np.all(w >= -bound * (1 + 8 * EPS))
    ref = np.linalg.eigvalsh(R + np.swapaxes(R, 1, 2))[:, 0]
    np.testing.assert_allclose(w, ref, rtol=1e-9, atol=1e-13 * np.abs(R).max())


vec3 = st.tuples(*[st.floats(-1e3, 1e3, **finite)] * 3).map(np.array)
rank_one = jax.jit(racjax.rank_one_measure)
literal = jax.jit(racjax.measure_from_residue)


@SETTINGS
@given(b=vec3, alpha=st.floats(0.0, 1e3, **finite))
def test_measure_zero_iff_symmetric_psd(b, alpha):
    """c = -alpha b (R = alpha b b^T, symmetric PSD): w = 0 by both forms; c = +alpha b:
    w = -2 alpha |b|^2, the lower bound; rotating c off -b makes w strictly negative."""
    assume(np.linalg.norm(b) > 1e-6)
    w0 = float(rank_one(jnp.asarray(-alpha * b), jnp.asarray(b)))
    assert w0 <= 0.0 and abs(w0) <= 4 * EPS**2 * alpha * (b @ b)
    R = alpha * np.outer(b, b)
    assert abs(float(literal(jnp.asarray(R)))) <= 8 * EPS * max(np.abs(R).max(), 1e-300)
    if alpha > 1e-6:
        w_par = float(rank_one(jnp.asarray(alpha * b), jnp.asarray(b)))
        np.testing.assert_allclose(w_par, -2 * alpha * (b @ b), rtol=1e-14)
        perp = np.cross(b, [1.0, 0.0, 0.0] if abs(b[0]) < 0.9 * np.linalg.norm(b) else [0, 1, 0])
        c = -alpha * b + 1e-3 * alpha * np.linalg.norm(b) * perp / np.linalg.norm(perp)
        assert float(rank_one(jnp.asarray(c), jnp.asarray(b))) < 0.0


@SETTINGS
@given(c=vec3, b=vec3, scale=st.floats(1e-6, 1e6, **finite))
def test_measure_homogeneous_and_literal_agrees(c, b, scale):
    """w(s c, b) = s w(c, b) for s > 0 (w is 1-homogeneous in each factor), and the literal
    lambda_min(R + R^T) (Jacobi, smallmat) equals NumPy's for R = -c b^T."""
    w = float(rank_one(jnp.asarray(c), jnp.asarray(b)))
    ws = float(rank_one(jnp.asarray(scale * c), jnp.asarray(b)))
    R = -np.outer(c, b)
    tol = 1e-12 * max(np.abs(R).max(), 1e-300)
    assert abs(ws - scale * w) <= 1e-12 * scale * max(np.abs(R).max(), 1e-300)
    ref = np.linalg.eigvalsh(R + R.T)[0]
    assert abs(float(literal(jnp.asarray(R))) - ref) <= tol
    assert abs(w - ref) <= tol


sym3 = st.lists(st.floats(-1e3, 1e3, **finite), min_size=6, max_size=6)
eig3 = jax.jit(smallmat.eigvalsh)


@SETTINGS
@given(entries=sym3)
def test_jacobi_eigvalsh_matches_numpy(entries):
    """Any symmetric 3 x 3: Jacobi eigenvalues equal NumPy's to ~eps max|A| (sorted)."""
    a, b, c, d, e, f = entries
    A = np.array([[a, b, c], [b, d, e], [c, e, f]])
    lam = np.asarray(eig3(jnp.asarray(A)))
    ref = np.linalg.eigvalsh(A)
    assert np.all(np.diff(lam) >= 0)
    assert np.abs(lam - ref).max() <= 16 * EPS * max(np.abs(A).max(), 1e-300)
