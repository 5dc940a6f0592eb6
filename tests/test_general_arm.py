"""The general arm-angle IK (racjax.ik.general) on TALOS's left arm, checked by Pinocchio.

TALOS (example-robot-data): two passive torso joints (proportional damping), the wrist
locked, four active arm joints whose shoulder axes do not intersect. The IK's solutions are
checked against Pinocchio's forward kinematics of pinocchio.buildReducedModel (tests/oracles.py)
and a literal NumPy evaluation of the arm-angle definition; on the paper robot the general
definition is checked against the closed-form IK. The heavy route tests are in
test_general_arm_oracle.py (slow).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import perturbed
from oracles import PinChain, example_robot_data

import racjax
from racjax.batch.route import Kernel, route_of
from racjax.ik import arm_angle as analytic
from racjax.ik import general as gik
from racjax.model.structure import find_general_arm

pin = pytest.importorskip("pinocchio")
ROBOTS = example_robot_data()
needs_data = pytest.mark.skipif(ROBOTS is None, reason="example-robot-data is not installed")

TALOS_FILE = "talos_data/robots/talos_reduced.urdf"
TALOS_TIP = "gripper_left_base_link"
TALOS_PASSIVE = {"torso_1_joint": (4.0e4, 8.0), "torso_2_joint": (6.0e4, 12.0)}
TALOS_LOCKED = {"arm_left_5_joint": 0.4, "arm_left_6_joint": -0.3, "arm_left_7_joint": 0.2}


def talos(**kw):
    return racjax.load_urdf(
        ROBOTS / TALOS_FILE, tip=TALOS_TIP, passive=TALOS_PASSIVE, locked=TALOS_LOCKED, **kw
    )


def talos_pin(robot):
    return PinChain(
        (ROBOTS / TALOS_FILE).read_text(), list(robot.joint_names), TALOS_TIP, TALOS_LOCKED
    )


def literal_arm_angle(ref: PinChain, robot, q, elbow_name):
    """psi by NumPy from Pinocchio's joint placements: the angle of (e - s) about the line
    s -> tip, zero towards -z (the component of -z normal to the line), right-handed."""
    model, data = ref.model, ref.data
    first_active = robot.joint_names[robot.active_index[0]]
    rest = np.asarray(robot.rest_configuration())
    pin.forwardKinematics(model, data, ref.q(rest))
    s = data.oMi[model.getJointId(first_active)].translation.copy()
    pin.forwardKinematics(model, data, ref.q(q))
    pin.updateFramePlacements(model, data)
    e = data.oMi[model.getJointId(elbow_name)].translation.copy()
    tip = data.oMf[ref.fid].translation.copy()
    n = (tip - s) / np.linalg.norm(tip - s)
    g = np.array([0.0, 0.0, -1.0])
    u = g - (g @ n) * n
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    x = e - s
    return np.mod(np.arctan2(x @ v, x @ u), 2 * np.pi), tip


def tip_of(robot, qa):
    return np.asarray(racjax.tip_position(robot, gik.with_active(robot, jnp.asarray(qa))))


@needs_data
def test_structure_detection_and_elbow_option(arm7):
    robot = talos()
    assert robot.arm_joints == ()  # no spherical shoulder: the analytic route does not apply
    active, elbow = find_general_arm(robot).value
    assert [robot.joint_names[i] for i in active] == [f"arm_left_{k}_joint" for k in (1, 2, 3, 4)]
    assert robot.joint_names[elbow] == "arm_left_4_joint"
    assert route_of(robot).kernel() is Kernel.MULTISTART  # maps: the multi-start route
    declared = talos(elbow="arm_left_3_joint")
    assert declared.joint_names[find_general_arm(declared).value.elbow] == "arm_left_3_joint"
    with pytest.raises(ValueError, match="elbow joint 'nope' is not a joint of the chain"):
        talos(elbow="nope")
    with pytest.raises(ValueError, match="is passive"):
        talos(elbow="torso_2_joint")
    with pytest.raises(ValueError, match="must be one of the active joints after the first"):
        gik.shoulder_point(robot.replace(elbow_joint="arm_left_1_joint"))
    assert find_general_arm(arm7).value is None
    assert "7 active joints" in find_general_arm(arm7).reason
    with pytest.raises(ValueError, match="7 active joints"):
        route_of(arm7).kernel()


def test_definition_reduces_to_the_analytic_one_on_the_paper_robot(paper):
    """The closed-form IK at (tip, psi) has general arm angle psi, and the general IK from a
    nearby start returns the closed-form configuration."""
    rng = np.random.default_rng(3)
    s = np.asarray(analytic.shoulder_frame(paper)[0])
    tips = s + rng.uniform(-0.35, 0.35, (6, 3))
    psis = rng.uniform(0, 2 * np.pi, 6)
    ik = jax.jit(jax.vmap(lambda t, p: analytic.arm_angle_ik(paper, t, p)))
    q, ok = ik(jnp.asarray(tips), jnp.asarray(psis))
    assert np.all(np.asarray(ok))
    psi_general = jax.vmap(lambda x: gik.arm_angle_of(paper, x))(q)
    np.testing.assert_allclose(np.asarray(psi_general), psis, atol=1e-10)
    qa = np.asarray(q)[:, list(paper.active_index)]
    solve = jax.jit(jax.vmap(lambda t, p, q0: gik.solve(paper, t, p, q0)))
    sol, conv = solve(jnp.asarray(tips), jnp.asarray(psis), jnp.asarray(qa + 0.05))
    assert np.all(np.asarray(conv))
    np.testing.assert_allclose(np.asarray(sol), qa, atol=1e-9)


@pytest.mark.slow
@needs_data
def test_branches_solve_the_equations_by_pinocchio():
    """Every branch find_branches returns meets tip and psi by Pinocchio's kinematics; the two
    branches of this tip are different link poses with different measures (literal oracle)."""
    robot = talos()
    ref = talos_pin(robot)
    qa_true = np.array([0.3, 0.5, -0.4, -0.9])
    tip = tip_of(robot, qa_true)
    psi = float(gik.arm_angle_of(robot, gik.with_active(robot, jnp.asarray(qa_true))))
    qa, found = jax.jit(lambda t, p: gik.find_branches(robot, t, p))(jnp.asarray(tip), psi)
    qa, found = np.asarray(qa), np.asarray(found)
    assert found.sum() >= 2
    sols = qa[found]
    assert any(np.allclose(x, qa_true, atol=1e-8) for x in sols)
    ws = []
    for x in sols:
        q = np.asarray(gik.with_active(robot, jnp.asarray(x)))
        psi_ref, tip_ref = literal_arm_angle(ref, robot, q, "arm_left_4_joint")
        np.testing.assert_allclose(tip_ref, tip, atol=1e-9)
        assert abs(np.angle(np.exp(1j * (psi_ref - psi)))) < 1e-8
        ws.append(float(racjax.rac_measure(robot, jnp.asarray(q))[0]))
    # different configurations (elbow flip), different measures: branches matter
    assert np.max(np.abs(np.angle(np.exp(1j * (sols[0] - sols[1]))))) > 0.5
    assert np.ptp(ws) > 1e-4 * np.max(np.abs(ws))


@needs_data
def test_closed_form_jacobian_equals_forward_mode():
    """The IK's closed-form Jacobian (one FK pass) against jax.jacfwd of the residual."""
    robot = talos()
    rng = np.random.default_rng(11)
    qa = jnp.asarray(rng.uniform(-1.2, 1.2, (6, 4)))
    tip = jnp.asarray(tip_of(robot, np.array([0.3, 0.5, -0.4, -0.9])))
    psi = jnp.asarray(rng.uniform(0, 2 * np.pi, 6))
    both = jax.jit(jax.vmap(lambda x, p: gik.residual_and_jacobian(robot, x, tip, p)))
    ad = jax.jit(jax.vmap(lambda x, p: jax.jacfwd(lambda y: gik.residual(robot, y, tip, p))(x)))
    r, J = both(qa, psi)
    r_ref = jax.vmap(lambda x, p: gik.residual(robot, x, tip, p))(qa, psi)
    np.testing.assert_allclose(np.asarray(r), np.asarray(r_ref), atol=1e-14)
    np.testing.assert_allclose(np.asarray(J), np.asarray(ad(qa, psi)), rtol=1e-10, atol=1e-12)


@pytest.mark.slow
@needs_data
def test_resolver_stencil_derivatives_equal_nested_jvp_of_the_measure():
    """best_arm_angle's general route takes the first three psi-derivatives of the best-branch
    measure from one evaluation of the 7 stencil points (search.StencilObjective); nested
    jax.jvp of batch.general.measure_at (the measure's custom derivative rules, the same
    stencils) must give the same numbers."""
    from racjax.batch import general as bg
    from racjax.rac.objectives import Objective
    from racjax.redundancy import resolver, search

    robot = talos()
    tips = jnp.asarray(
        [tip_of(robot, [0.3, 0.5, -0.4, -0.9]), tip_of(robot, [-0.2, 0.8, 0.3, -1.3])]
    )
    psi = jnp.asarray([[0.4, 2.0, 4.5], [1.1, 3.3, 5.9]])
    sign = jnp.asarray([[1.0, -1.0, 1.0]])

    def both(tips, psi):
        tables = bg.tables(robot, tips)
        measure = resolver.Measure(Kernel.MULTISTART)
        F = resolver._objective_of(Objective(), robot, measure, tables, sign)
        assert isinstance(F, search.StencilObjective)
        nested = lambda p: sign * bg.measure_at(robot, tables, p)[0][..., 0]
        return search.derivatives(F, psi, 3), search.derivatives(nested, psi, 3)

    provided, reference = jax.jit(both)(tips, psi)
    assert np.all(np.isfinite(np.asarray(reference[3])))
    for a, b in zip(provided, reference):
        scale = np.max(np.abs(np.asarray(b)))
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12 * scale)


@pytest.mark.slow
@needs_data
def test_design_gradient_through_the_implicit_ik_against_re_solved_differences():
    """design.general_arm_objective differentiates the numerical IK's solution by the
    implicit function theorem: its gradient equals central differences in which the IK is
    solved again (Newton from the unperturbed solution) for each perturbed robot; holding the
    configuration fixed instead misses the leaves that move the solution (the test can fail)."""
    from racjax.design import general_arm_objective

    robot = talos()
    qa = np.array([0.3, 0.5, -0.4, -0.9])
    tip = jnp.asarray(tip_of(robot, qa))
    psi = gik.arm_angle_of(robot, gik.with_active(robot, jnp.asarray(qa)))
    grad = jax.jit(jax.grad(lambda r: general_arm_objective(r, tip, psi, jnp.asarray(qa))))(robot)
    held = jax.jit(
        jax.grad(lambda r: racjax.rac_measure(r, gik.with_active(r, jnp.asarray(qa)))[0])
    )(robot)

    @jax.jit
    def re_solved(r):
        q, ok = gik.solve(r, tip, psi, jnp.asarray(qa), num_steps=12)
        return racjax.rac_measure(r, gik.with_active(r, q))[0], ok

    moved = {"origin_xyz", "equilibrium"}
    for leaf, index, h in [
        ("link_mass", (5,), 1e-4),
        ("link_com", (5, 0), 1e-5),
        ("stiffness", (0,), 10.0),
        ("origin_xyz", (5, 2), 1e-5),
        ("equilibrium", (1,), 1e-5),
    ]:
        vals = []
        for d in (h, -h):
            w, ok = re_solved(perturbed(robot, leaf, index, d))
            assert bool(ok), (leaf, d)
            vals.append(float(w))
        fd = (vals[0] - vals[1]) / (2 * h)
        g = float(np.asarray(getattr(grad, leaf))[index])
        assert abs(fd) > 1e-9, (leaf, fd)
        np.testing.assert_allclose(g, fd, rtol=1e-5, err_msg=f"{leaf}{index}")
        g_held = float(np.asarray(getattr(held, leaf))[index])
        if leaf in moved:
            assert abs(g_held - fd) > 1e-3 * abs(fd), (leaf, g_held, fd)
