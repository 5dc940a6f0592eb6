"""The closed-form free-joint IK (racjax.ik.free_joint) on TALOS, TIAGo and the paper arm.

Checks, each independent of the closed form: every solution reaches the tip (forward
kinematics of the chain, racjax's and Pinocchio's); completeness: at random (tip, q_free) the
set of closed-form solutions equals the set a brute-force multi-start of Levenberg-Marquardt
steps on the position equations at fixed q_free finds (256 seeds); the arm angle of a solution
is the general IK's (:func:`racjax.ik.general.arm_angle_of`); the structure detection says why
it does not apply.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from oracles import PinChain, example_robot_data

import racjax
from racjax.ik import free_joint as fj
from racjax.ik import general as gik
from racjax.ik.arm_angle import angle_difference

ROBOTS = example_robot_data()
needs_data = pytest.mark.skipif(ROBOTS is None, reason="example-robot-data is not installed")

TALOS = (
    "talos_data/robots/talos_reduced.urdf",
    "gripper_left_base_link",
    {"torso_1_joint": (4.0e4, 8.0), "torso_2_joint": (6.0e4, 12.0)},
    {"arm_left_5_joint": 0.4, "arm_left_6_joint": -0.3, "arm_left_7_joint": 0.2},
)
TIAGO = (
    "tiago_description/robots/tiago.urdf",
    "arm_tool_link",
    {"torso_lift_joint": (2.0e5, 40.0, 0.15)},
    {"head_1_joint": 0.3, "arm_5_joint": 0.3, "arm_6_joint": -0.2, "arm_7_joint": 0.1},
)
CASES = {"talos": TALOS, "tiago": TIAGO}


def load(case):
    file, tip, passive, locked = CASES[case]
    return racjax.load_urdf(ROBOTS / file, tip=tip, passive=passive, locked=locked)


def random_tips(robot, n, seed):
    """(n, 3) reachable tips (random active joints in [-1.5, 1.5] rad) and those joints."""
    qa = np.random.default_rng(seed).uniform(-1.5, 1.5, (n, 4))
    tips = jax.vmap(lambda x: racjax.tip_position(robot, gik.with_active(robot, x)))(
        jnp.asarray(qa)
    )
    return np.asarray(tips), qa


def closed_form(robot, tips, q_free):
    dec = fj.find_decomposition(robot).value
    geo = fj.geometry(robot, dec)
    sol = jax.jit(jax.vmap(lambda t, q0: fj.solve(geo, t, q0)))(
        jnp.asarray(tips), jnp.asarray(q_free)
    )
    return np.asarray(sol.q), np.asarray(sol.exists), np.asarray(sol.margin)


def multistart(robot, tip, q_free, seeds, steps=60):
    """Brute force: LM steps (J^T J + |r|^2 I) dq = -J^T r on tip(q) = tip over the three
    non-free joints, J the general IK's closed-form tip Jacobian, from every seed (S, 3)."""

    def one(q3):
        def step(_, x):
            qa = jnp.concatenate([q_free[None], x])
            r, J = gik.residual_and_jacobian(robot, qa, tip, jnp.asarray(0.0))
            r, J = r[:3], J[:3, 1:]
            dq = -jnp.linalg.solve(J.T @ J + (r @ r) * jnp.eye(3), J.T @ r)
            return x + dq * jnp.minimum(1.0, 0.5 / jnp.maximum(jnp.max(jnp.abs(dq)), 1e-300))

        x = jax.lax.fori_loop(0, steps, step, q3)
        qa = jnp.concatenate([q_free[None], x])
        err = jnp.linalg.norm(racjax.tip_position(robot, gik.with_active(robot, qa)) - tip)
        return jnp.arctan2(jnp.sin(qa), jnp.cos(qa)), err < 1e-11

    return jax.vmap(one)(seeds)


_multistart = jax.jit(jax.vmap(multistart, in_axes=(None, 0, 0, None)))


def distinct_rows(q, tol=1e-6):
    out = []
    for x in q:
        if all(np.max(np.abs(angle_difference(x - y))) > tol for y in out):
            out.append(x)
    return out


@needs_data
@pytest.mark.parametrize("case", ["talos", "tiago"])
def test_solutions_reach_the_tip_by_pinocchio(case):
    robot = load(case)
    file, tip_name, _, locked = CASES[case]
    tips, qa = random_tips(robot, 200, seed=1)
    q_free = np.where(np.arange(200) < 100, qa[:, 0], np.linspace(-np.pi, np.pi, 200))
    q, exists, _ = closed_form(robot, tips, q_free)
    assert exists.any(axis=1)[:100].all()  # the generating configuration is reachable
    fk = jax.vmap(jax.vmap(lambda x: racjax.tip_position(robot, gik.with_active(robot, x))))
    err = np.linalg.norm(np.asarray(fk(jnp.asarray(q))) - tips[:, None], axis=-1)
    assert err[exists].max() < 1e-10
    assert err[~exists].min() > 1e-6  # where a branch does not exist its q misses the tip
    # Pinocchio's forward kinematics of the reduced model, some solutions
    ref = PinChain((ROBOTS / file).read_text(), list(robot.joint_names), tip_name, locked)
    for t, b in list(zip(*np.nonzero(exists)))[:20]:
        full = np.asarray(gik.with_active(robot, jnp.asarray(q[t, b])))
        np.testing.assert_allclose(ref.tip_M_J(full)[0], tips[t], atol=1e-10)
    # the generating configuration is one of the solutions at its own q_free
    d = np.abs(angle_difference(q[:100] - qa[:100, None])).max(-1)
    assert d.min(axis=1).max() < 1e-7


@needs_data
@pytest.mark.parametrize("case", ["talos", "tiago"])
def test_complete_against_a_brute_force_multistart(case):
    robot = load(case)
    n = 12
    tips, qa = random_tips(robot, n, seed=2)
    rng = np.random.default_rng(3)
    q_free = np.where(np.arange(n) < n // 2, qa[:, 0] + rng.normal(0, 0.3, n), qa[:, 0])
    q, exists, margin = closed_form(robot, tips, q_free)
    seeds = jnp.asarray(rng.uniform(-np.pi, np.pi, (256, 3)))
    q_ms, ok = _multistart(robot, jnp.asarray(tips), jnp.asarray(q_free), seeds)
    q_ms, ok = np.asarray(q_ms), np.asarray(ok)
    compared = 0
    for t in range(n):
        if np.any(np.abs(margin[t]) < 1e-6):
            continue  # at a fold two solutions merge: the multi-start cannot tell them apart
        ours = distinct_rows(q[t][exists[t]])
        theirs = distinct_rows(q_ms[t][ok[t]])
        assert len(ours) == len(theirs), (t, len(ours), len(theirs))
        for x in theirs:
            assert min(np.max(np.abs(angle_difference(x - y))) for y in ours) < 1e-7
        compared += 1
    assert compared >= n - 2


def test_paper_arm_solutions_and_arm_angle(paper):
    """The paper arm (spherical shoulder) decomposes too; the closed form contains the
    analytic IK's configuration at its own shoulder_x, with the same arm angle."""
    dec = fj.find_decomposition(paper).value
    assert not isinstance(dec, str) and dec.free == paper.arm_joints[0]
    rng = np.random.default_rng(4)
    qa = rng.uniform(-1.2, 1.2, (50, 4))
    qa[:, 3] = rng.uniform(0.3, 2.8, 50)
    tips = np.asarray(
        jax.vmap(lambda x: racjax.tip_position(paper, gik.with_active(paper, x)))(jnp.asarray(qa))
    )
    q, exists, _ = closed_form(paper, tips, qa[:, 0])
    d = np.abs(angle_difference(q - qa[:, None])).max(-1)
    assert d.min(axis=1).max() < 1e-8
    geo = fj.geometry(paper, dec)
    psi = jax.vmap(jax.vmap(lambda t, x: fj.arm_angle(paper, geo, dec, t, x), (None, 0)))(
        jnp.asarray(tips), jnp.asarray(q)
    )
    psi_general = jax.vmap(jax.vmap(lambda x: gik.arm_angle_of(paper, gik.with_active(paper, x))))(
        jnp.asarray(q)
    )
    diff = np.abs(angle_difference(np.asarray(psi) - np.asarray(psi_general)))
    assert diff[exists].max() < 1e-9


@needs_data
def test_structure_detection_says_why():
    robot = load("talos")
    assert "closed-form free-joint IK" in fj.describe(robot)
    # a prismatic active joint: TIAGo with its lift active and arm_4 locked
    file, tip, _, _ = TIAGO
    lifted = racjax.load_urdf(
        ROBOTS / file,
        tip=tip,
        passive={"arm_1_joint": (3.0e4, 6.0)},
        locked={"head_1_joint": 0.3, "arm_5_joint": 0.0, "arm_6_joint": 0.0, "arm_7_joint": 0.0},
    )
    assert lifted.active_names[0] == "torso_lift_joint"
    assert "prismatic" in fj.find_decomposition(lifted).reason
    # no intersecting pair: TALOS with arm_left_3 locked and the wrist's first joint active
    file, tip, passive, _ = TALOS
    offset = racjax.load_urdf(
        ROBOTS / file,
        tip=tip,
        passive=passive,
        locked={"arm_left_3_joint": 0.2, "arm_left_6_joint": -0.3, "arm_left_7_joint": 0.2},
    )
    found = fj.find_decomposition(offset)
    assert found.value is None and not found and "do not intersect" in found.reason
    assert "multi-start" in fj.describe(offset)
