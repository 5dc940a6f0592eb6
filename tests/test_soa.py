"""The structure-of-arrays measure kernel (racjax.batch.soa) against the single-configuration
reference (modal_analysis + measure_from_factors, vmapped) on real robots.

Tolerance: w_i = -(c_i.b_i) - |c_i||b_i| with c_i = J_p phi_i - b_i computed by cancellation
(|c| is often ~1/100 of |b|), so both routes' rounding is ~eps |b_i|^2, and near an Euler
gimbal lock (paper robot) both grow like eps / (pivot ratio of M_aa) (racjax.rac.modal).
The test bound is |dw_i| <= (1e-13 + 8 eps / ratio) |b_i| (|b_i| + |c_i|) per configuration and,
where the pivot ratio exceeds 1e-2, 1e-13 of the batch's max|w|; the NaN masks must be
identical.
"""

import re
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from oracles import example_robot_data

import racjax
from racjax.batch import general as bg
from racjax.batch import soa
from racjax.ik import general as gik
from racjax.rac.modal import partition
from racjax.util import smallmat

ROBOTS = example_robot_data()
needs_data = pytest.mark.skipif(ROBOTS is None, reason="example-robot-data is not installed")
EPS = float(np.finfo(np.float64).eps)

#: name: (file, tip, passive, locked): four active joints each, the wrist locked
CASES = {
    "talos": (
        "talos_data/robots/talos_reduced.urdf",
        "gripper_left_base_link",
        {"torso_1_joint": (4.0e4, 8.0), "torso_2_joint": (6.0e4, 12.0)},
        {"arm_left_5_joint": 0.4, "arm_left_6_joint": -0.3, "arm_left_7_joint": 0.2},
    ),
    # three passive waist joints (m = 3: the Jacobi eigenproblem)
    "g1": (
        "g1_description/urdf/g1_29dof_rev_1_0.urdf",
        "left_rubber_hand",
        {
            "waist_yaw_joint": (5.0e4, 10.0),
            "waist_roll_joint": (3.0e4, 6.0),
            "waist_pitch_joint": (4.0e4, 8.0),
        },
        ["left_wrist_roll_joint", "left_wrist_pitch_joint", "left_wrist_yaw_joint"],
    ),
    # a prismatic passive torso lift off zero equilibrium (N/m, N s/m, m)
    "tiago": (
        "tiago_description/robots/tiago.urdf",
        "arm_tool_link",
        {"torso_lift_joint": (2.0e5, 40.0, 0.15)},
        {"head_1_joint": 0.3, "arm_5_joint": 0.5, "arm_6_joint": -0.4, "arm_7_joint": 0.3},
    ),
}


def load(name):
    if name == "paper":
        return racjax.paper_robot()
    file, tip, passive, locked = CASES[name]
    return racjax.load_urdf(ROBOTS / file, tip=tip, passive=passive, locked=locked)


#: distances (rad, or m) from a singular value at which :func:`configurations` puts joints
NEAR = [0.0, 1e-8, 1e-7, 1e-6, 3e-6, 1e-5, 1e-4, 1e-3]


_SINGULAR_POINTS: dict = {}


def singular_point(robot, starts=4):
    """(4,) active joints where the tip's mobility sigma_min / sigma_max of J_v is smallest
    (a kinematic singularity: the arm stretched), by BFGS on its log from a few starts."""
    import scipy.optimize

    active = jnp.asarray(robot.active_index)

    @jax.jit
    def log_ratio(a):
        J = racjax.tip_jacobian(robot, gik.with_active(robot, a))[:, active]
        lam = jnp.linalg.eigvalsh(J @ J.T)
        return jnp.log(lam[0] / lam[-1])

    if robot.name in _SINGULAR_POINTS:  # one search per robot and test session
        return _SINGULAR_POINTS[robot.name]
    grad = jax.jit(jax.grad(log_ratio))
    runs = [
        scipy.optimize.minimize(
            lambda x: float(log_ratio(jnp.asarray(x))),
            np.random.default_rng(s).uniform(-1, 1, 4),
            jac=lambda x: np.asarray(grad(jnp.asarray(x))),
            method="BFGS",
        )
        for s in range(starts)
    ]
    x = _SINGULAR_POINTS[robot.name] = min(runs, key=lambda r: r.fun).x
    return x


def configurations(robot, n, seed):
    """n random active configurations (rad, m for a prismatic one); the first 96 near-singular:
    at NEAR from :func:`singular_point` along two directions, the last active joint (the
    elbow) at NEAR from 0 (the paper robot's straight elbow) and the second at NEAR from pi/2
    (its gimbal lock), 16 of each kind (n >= 96)."""
    rng = np.random.default_rng(seed)
    qa = rng.uniform(-2.0, 2.0, (n, 4))
    x = singular_point(robot)
    u = rng.normal(size=(2, 4))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    for k, d in enumerate(NEAR):
        qa[2 * k : 2 * k + 2] = x + d * u
        qa[16 + k, 3] = qa[24 + k, 3] = d
        qa[32 + k, 1] = qa[40 + k, 1] = np.pi / 2 + d
    qa[48:96] = x + rng.uniform(-1e-5, 1e-5, (48, 4))
    return jnp.asarray(qa)


@jax.jit
def reference(robot, qa, keep):
    """(reference_batch, pivot ratio of M_aa (B,), |b_i| (|b_i| + |c_i|) (B, m)), one program."""

    def one(a):
        q = gik.with_active(robot, a)
        modes = racjax.modal_analysis(robot, q)
        M_aa = partition(robot, q).M_aa
        _, D = smallmat.ldl(smallmat.rows(M_aa))
        ratio = jnp.min(jnp.stack(D)) / jnp.max(jnp.diag(M_aa))
        nb, nc = jnp.linalg.norm(modes.b, axis=-1), jnp.linalg.norm(modes.c, axis=-1)
        return ratio, nb * (nb + nc)

    ratio, scale = jax.vmap(one)(qa)
    return soa.reference_batch(robot, qa, keep), ratio, scale


def check_equal(robot, qa, keep, chunk=soa.CHUNK):
    """Assert measure_batch == reference_batch (module docstring); returns the number of
    kept configurations the reference flags singular."""
    keep = keep.at[:96].set(True)
    ref, ratio, scale = (jax.tree_util.tree_map(np.asarray, x) for x in reference(robot, qa, keep))
    got = soa.measure_batch(robot, qa, keep, chunk=chunk)
    np.testing.assert_array_equal(np.asarray(got.valid), np.asarray(ref.valid))
    w, w_ref = np.asarray(got.w), np.asarray(ref.w)
    np.testing.assert_array_equal(np.isnan(w), np.isnan(w_ref))
    np.testing.assert_array_equal(np.isnan(got.omega), np.isnan(ref.omega))
    ok = np.asarray(ref.valid)
    err = np.abs(w - w_ref)[ok]
    bound = (1e-13 + 8 * EPS / ratio[ok, None]) * scale[ok]
    assert np.all(err <= bound), float(np.max(err / bound))
    conditioned = ratio[ok] > 1e-2  # the lanes whose M_aa does not amplify the rounding
    assert np.max(err[conditioned]) <= 1e-13 * np.max(np.abs(w_ref[ok]))
    om, om_ref = np.asarray(got.omega)[ok], np.asarray(ref.omega)[ok]
    assert np.all(np.abs(om - om_ref) <= (1e-12 + 8 * EPS / ratio[ok, None]) * om_ref)
    # the cheap regularity proof gives the exact test's flags
    exact = jax.jit(lambda q, k: soa.measure_lanes(robot, q.T, k, chunk, exact_everywhere=True))(
        qa, keep
    )[2]
    np.testing.assert_array_equal(np.asarray(keep) & ~np.asarray(exact), np.asarray(got.valid))
    return int(np.sum(np.asarray(keep) & ~ok))


@needs_data
def test_talos_equals_the_reference_near_singular_and_masked_lanes_included():
    robot = load("talos")
    qa = configurations(robot, 600, seed=0)
    keep = jnp.asarray(np.random.default_rng(1).uniform(size=600) > 0.2)
    singular = check_equal(robot, qa, keep, chunk=128)  # 5 chunks, the last one padded
    assert singular >= 5  # the near-singular lanes are there and flagged as the reference does


@pytest.mark.slow
@needs_data
def test_gradients_are_the_reference_ones():
    """jax.grad through measure_batch (robot traced, leaves folded nowhere) is the reference's,
    with respect to the configurations and a robot leaf."""
    robot = load("talos")
    qa = configurations(robot, 100, seed=2)[:40]
    keep = jnp.ones(qa.shape[0], bool)

    def total(fn, r, q):
        res = fn(r, q, keep)
        return jnp.sum(jnp.where(res.valid[:, None], res.w, 0.0))

    ours = jax.jit(jax.grad(lambda r, q: total(soa.measure_batch, r, q), argnums=(0, 1)))
    theirs = jax.jit(jax.grad(lambda r, q: total(soa.reference_batch, r, q), argnums=(0, 1)))
    (dr, dq), (dr_ref, dq_ref) = ours(robot, qa), theirs(robot, qa)
    np.testing.assert_allclose(np.asarray(dq), np.asarray(dq_ref), rtol=1e-12, atol=0)
    np.testing.assert_allclose(np.asarray(dr.link_mass), np.asarray(dr_ref.link_mass), rtol=1e-12)
    assert np.any(np.asarray(dr.stiffness) != 0)


@needs_data
def test_stored_intermediates_are_not_recomputed():
    """XLA keeps the kernel's stored intermediates (divides by the runtime ones) instead of
    copying their producers into every consumer: the optimised program has at most 1.6x the
    traced program's multiplies and computes each active joint's cos once (measured: 1540 ->
    2114 and 4 -> 4 on TALOS; without the stores 6559 multiplies)."""
    robot = load("talos")
    qa = configurations(robot, 256, seed=3)
    keep = jnp.ones(256, bool)
    lowered = jax.jit(lambda q, k: soa.measure_batch(robot, q, k, chunk=128)).lower(qa, keep)
    count = lambda text, op: len(re.findall(rf" {op}\(", text))
    traced, optimised = lowered.as_text(dialect="hlo"), lowered.compile().as_text()
    assert count(optimised, "multiply") <= 1.6 * count(traced, "multiply")
    assert count(optimised, "cosine") <= count(traced, "cosine") + 1
    assert count(traced, "cosine") == 4  # the passive joints' angles are folded constants


def test_bad_shapes_are_refused(paper):
    with pytest.raises(ValueError, match=r"shape \(B, 4\)"):
        soa.measure_batch(paper, jnp.zeros((3, 5)))
    with pytest.raises(ValueError, match="keep must have shape"):
        soa.measure_batch(paper, jnp.zeros((3, 4)), jnp.ones(2, bool))


@needs_data
def test_measure_solutions_equals_the_per_solution_reference():
    """The general route's batched measure stage (SoA kernel) against vmap(measure_solution),
    with unconverged lanes and the URDF limits (without them: the grid test, slow tier)."""
    robot = load("talos")
    qa = configurations(robot, 300, seed=4).reshape(3, 100, 4)
    ok = jnp.asarray(np.random.default_rng(5).uniform(size=(3, 100)) > 0.3)
    got = bg.measure_solutions(robot, qa, ok, in_limits=True)
    one = partial(bg.measure_solution, robot, in_limits=True)
    ref = jax.jit(jax.vmap(jax.vmap(one)))(qa, ok)
    np.testing.assert_array_equal(np.asarray(got.valid), np.asarray(ref.valid))
    np.testing.assert_array_equal(np.asarray(got.q), np.asarray(ref.q))
    np.testing.assert_allclose(got.measure, ref.measure, rtol=1e-11, atol=1e-16)
    np.testing.assert_allclose(got.omega, ref.omega, rtol=1e-12)
    # converged lanes outside the limits or singular are not valid, as in the reference
    assert 0 < int(np.sum(np.asarray(got.valid))) < int(np.sum(np.asarray(ok)))


# -- slow tier: every robot, bigger batches, float32, the whole grid ----------------------
@pytest.mark.slow
@needs_data
@pytest.mark.parametrize("name", ["paper", "talos", "g1", "tiago"])
def test_every_robot_equals_the_reference(name):
    robot = load(name)
    qa = configurations(robot, 20_000, seed=10)
    keep = jnp.asarray(np.random.default_rng(11).uniform(size=20_000) > 0.05)
    assert check_equal(robot, qa, keep) >= 10


@pytest.mark.slow
@needs_data
@pytest.mark.parametrize("name", ["talos", "g1"])
def test_float32_close_to_the_float64_reference(name):
    """float32 kernel against the float64 reference: w within 1e-4 of the batch's max|w|
    (measured ~5e-6 on TALOS), where both are valid; the flags may differ only where the
    float32 thresholds (1e-4) are stricter."""
    robot = load(name)
    qa = configurations(robot, 4000, seed=12)
    keep = jnp.ones(4000, bool)
    ref = jax.jit(soa.reference_batch)(robot, qa, keep)
    got = soa.measure_batch(robot.astype(jnp.float32), qa.astype(jnp.float32), keep)
    both = np.asarray(ref.valid) & np.asarray(got.valid)
    assert np.all(np.asarray(ref.valid) | ~np.asarray(got.valid))  # float32 flags more
    assert both.mean() > 0.8
    err = np.abs(np.asarray(got.w, np.float64) - np.asarray(ref.w))[both]
    assert np.max(err) <= 1e-4 * np.max(np.abs(np.asarray(ref.w)[both]))


@pytest.mark.slow
@needs_data
def test_grid_chunk_equals_the_per_configuration_route():
    """measure_on_grid's general program (SoA measure stage) against the same IK with the
    per-configuration reference measure (batch.general.evaluate vmapped): equal measures,
    valid masks and best configurations (the branch index may differ only where two slots
    hold the same solution, a tie broken by rounding)."""
    robot = load("talos")
    rng = np.random.default_rng(13)
    tips = jax.vmap(lambda a: racjax.tip_position(robot, gik.with_active(robot, a)))(
        jnp.asarray(rng.uniform(-1, 1, (8, 4)))
    )
    psi = jnp.linspace(0.0, 2 * np.pi, 12, endpoint=False)
    new = bg.grid_chunk(robot, tips, psi)

    @jax.jit
    def old(tips):
        def per_tip(tip):
            table = bg.tip_table(robot, tip)
            return jax.vmap(lambda p: bg.evaluate(robot, table, p))(psi)

        return jax.vmap(per_tip)(tips)

    ref = old(tips)
    np.testing.assert_array_equal(np.asarray(new.valid), np.asarray(ref.valid))
    np.testing.assert_allclose(new.measure, ref.measure, rtol=1e-11, atol=1e-16)
    np.testing.assert_allclose(new.omega, ref.omega, rtol=1e-12)
    np.testing.assert_allclose(new.q, ref.q, rtol=0, atol=1e-12)
