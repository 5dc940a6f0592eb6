"""Real URDF trees (example-robot-data) against pinocchio.buildReducedModel + eqs. 8-17.

Each case loads a humanoid or mobile-manipulator tree with racjax (chain from a base to a tip,
the rest locked and lumped), builds the same reduction with Pinocchio (tests/oracles.py) and
compares the tip position, M, J, the RAC measures w_i and the natural frequencies omega_i of
the literal SciPy state space (conftest ``oracle``) at rtol 1e-9, for the default modal route
and ``method="state_space"``: TIAGo (prismatic passive torso) at a few configurations and the
full sweep, both in the slow tier; the quick tier loads TIAGo and TALOS and checks the lift
and the locks.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from oracles import PinChain, example_robot_data

import racjax
from racjax.batch.fast_kernel import fast_path_reason

pin = pytest.importorskip("pinocchio")
ROBOTS = example_robot_data()
needs_data = pytest.mark.skipif(ROBOTS is None, reason="example-robot-data is not installed")
RTOL = 1e-9

#: name: (file, tip, passive, locked, base). With m > 1 the damping is proportional to the
#: stiffness (k_v = 2e-4 s k_p), for which the default (reduced) modal route is exact; other
#: damping is the state-space route's domain (rac/modal.py) and is checked in test_modal.py.
CASES = {
    # mobile manipulator, prismatic passive torso lift (N/m, N s/m, m) and a passive shoulder
    "tiago": (
        "tiago_description/robots/tiago.urdf",
        "arm_tool_link",
        {"torso_lift_joint": (2.0e5, 40.0, 0.15), "arm_1_joint": (3.0e4, 6.0)},
        {"head_1_joint": 0.3},
        None,
    ),
    # humanoid, m = 3 (two torso joints and the first shoulder joint), wrist locked
    "talos": (
        "talos_data/robots/talos_reduced.urdf",
        "gripper_left_base_link",
        {
            "torso_1_joint": (4.0e4, 8.0),
            "torso_2_joint": (6.0e4, 12.0, 0.05),
            "arm_left_1_joint": (2.0e4, 4.0),
        },
        {"arm_left_5_joint": 0.4, "arm_left_6_joint": -0.3, "arm_left_7_joint": 0.2},
        None,
    ),
    # humanoid on a locked torso joint as the base: chain starts at torso_2_link
    "talos_base": (
        "talos_data/robots/talos_reduced.urdf",
        "gripper_left_base_link",
        {"arm_left_1_joint": (2.0e4, 4.0), "arm_left_2_joint": (2.5e4, 5.0)},
        {"torso_1_joint": 0.3, "torso_2_joint": -0.1},
        "torso_2_link",
    ),
    # humanoid with a three-joint flexible waist (m = 3), wrist locked as a list (at 0)
    "g1": (
        "g1_description/urdf/g1_29dof_rev_1_0.urdf",
        "left_rubber_hand",
        {
            "waist_yaw_joint": (5.0e4, 10.0),
            "waist_roll_joint": (3.0e4, 6.0),
            "waist_pitch_joint": (4.0e4, 8.0),
        },
        ["left_wrist_roll_joint", "left_wrist_pitch_joint", "left_wrist_yaw_joint"],
        None,
    ),
    "romeo": (
        "romeo_description/urdf/romeo.urdf",
        "l_wrist",
        {"TrunkYaw": (3.0e4, 5.0)},
        {"LWristRoll": 0.2},
        None,
    ),
    "icub": (
        "icub_description/robots/icub_reduced.urdf",
        "l_hand",
        {"torso_pitch": (2.0e4, 4.0), "torso_yaw": (1.0e4, 2.0)},
        None,
        None,
    ),
    "panda": (
        "panda_description/urdf/panda.urdf",
        "panda_hand_tcp",
        {"panda_joint1": (2.0e4, 3.0)},
        {"panda_finger_joint1": 0.02},
        None,
    ),
    # dual-arm torso: a passive first shoulder joint, one wrist joint and a prismatic finger
    # locked at a value (the other arm, the head and the grippers lumped into the torso)
    "baxter": (
        "baxter_description/urdf/baxter.urdf",
        "left_gripper",
        {"left_s0": (3.0e4, 6.0)},
        {"left_w1": 0.3, "l_gripper_l_finger_joint": 0.01},
        None,
    ),
    # six-joint arm with continuous joints (no limits), the first one passive
    "kinova": (
        "kinova_description/robots/kinova.urdf",
        "j2s6s200_end_effector",
        {"j2s6s200_joint_1": (2.0e4, 4.0)},
        None,
        None,
    ),
    "ur5": (
        "ur_description/urdf/ur5_robot.urdf",
        "ee_link",
        {"shoulder_pan_joint": (5.0e4, 10.0), "shoulder_lift_joint": (4.0e4, 8.0)},
        None,
        None,
    ),
}
QUICK = ("tiago",)


def load(case):
    file, tip, passive, locked, base = CASES[case]
    path = ROBOTS / file
    robot = racjax.load_urdf(path, passive=passive, tip=tip, locked=locked, base=base)
    lock = dict.fromkeys(locked, 0.0) if isinstance(locked, list) else dict(locked or {})
    return robot, PinChain(path.read_text(), list(robot.joint_names), tip, lock)


def configs(robot, n, seed):
    """n random chain configurations inside the limits, passive joints off equilibrium too."""
    rng = np.random.default_rng(seed)
    lo = np.maximum(np.asarray(robot.lower), -np.pi)
    hi = np.minimum(np.asarray(robot.upper), np.pi)
    return rng.uniform(lo, hi, size=(n, robot.num_joints))


@jax.jit
def ours(robot, qs):
    def one(q):
        return (
            racjax.tip_position(robot, q),
            racjax.mass_matrix(robot, q),
            racjax.tip_jacobian(robot, q),
            racjax.rac_measure(robot, q),
            racjax.modal_analysis(robot, q).omega,
            racjax.rac_measure(robot, q, method="state_space"),
            racjax.modal_analysis(robot, q, method="state_space").omega,
        )

    return jax.vmap(one)(qs)


def rel_err(actual, expected, floor):
    """max |a - e| / max(|e|, floor)."""
    actual, expected = np.asarray(actual), np.asarray(expected)
    return float(np.max(np.abs(actual - expected) / np.maximum(np.abs(expected), floor)))


def compare(case, n, seed, oracle):
    """Max relative errors {quantity: err} of racjax against Pinocchio + literal eqs. 8-17."""
    robot, ref = load(case)
    qs = configs(robot, n, seed)
    r, M, J, w, om, w_ss, om_ss = (np.asarray(x) for x in ours(robot, qs))
    assert np.all(np.isfinite(w)) and np.all(np.isfinite(w_ss)), f"{case}: singular configurations"
    p = list(robot.passive_index)
    kp, kv = np.asarray(robot.stiffness), np.asarray(robot.damping)
    errs = dict.fromkeys(("r", "M", "J", "w", "omega", "w_ss", "omega_ss"), 0.0)
    for k, q in enumerate(qs):
        r_ref, M_ref, J_ref = ref.tip_M_J(q)
        om_ref, _, R_ref, _ = oracle.literal_modes(M_ref, J_ref, p, kp, kv)
        w_ref = np.array([np.linalg.eigvalsh(R + R.T)[0] for R in R_ref])
        # w_i is a difference of terms of size |R_i|: its error floor is relative to |R_i|
        w_floor = np.array([np.abs(R).max() for R in R_ref])
        errs["r"] = max(errs["r"], rel_err(r[k], r_ref, np.abs(r_ref).max()))
        errs["M"] = max(errs["M"], rel_err(M[k], M_ref, np.abs(M_ref).max()))
        errs["J"] = max(errs["J"], rel_err(J[k], J_ref, np.abs(J_ref).max()))
        errs["w"] = max(errs["w"], rel_err(w[k], w_ref, w_floor))
        errs["w_ss"] = max(errs["w_ss"], rel_err(w_ss[k], w_ref, w_floor))
        errs["omega"] = max(errs["omega"], rel_err(om[k], om_ref, 0.0))
        errs["omega_ss"] = max(errs["omega_ss"], rel_err(om_ss[k], om_ref, 0.0))
    return robot, ref, errs


@pytest.fixture(scope="module", params=QUICK)
def quick(request, oracle):
    return compare(request.param, 3, seed=7, oracle=oracle)


@pytest.mark.slow
@needs_data
def test_quick_agreement_with_pinocchio(quick):
    robot, ref, errs = quick
    assert all(e < RTOL for e in errs.values()), errs
    np.testing.assert_allclose(float(np.sum(robot.link_mass)), ref.total_mass, rtol=1e-12)


@needs_data
def test_tiago_prismatic_passive_torso():
    robot, _ = load("tiago")
    k = robot.joint_names.index("torso_lift_joint")
    assert robot.joint_types[k] == "prismatic" and k in robot.passive_index
    assert robot.passive_parameters()["torso_lift_joint"]["equilibrium"] == 0.15
    # raising the torso by 0.1 m lifts the tip by 0.1 m along the (vertical) lift axis
    q0 = robot.rest_configuration()
    dr = racjax.tip_position(robot, q0.at[k].add(0.1)) - racjax.tip_position(robot, q0)
    np.testing.assert_allclose(np.asarray(dr), [0.0, 0.0, 0.1], atol=1e-12)
    assert fast_path_reason(robot) is not None


@needs_data
def test_talos_locks_and_lumps():
    robot, _ = load("talos")
    assert robot.num_passive == 3
    assert robot.joint_names[-1] == "arm_left_4_joint"  # wrist locked off the chain
    locked = dict(robot.locked_joints)
    assert locked["arm_left_5_joint"] == 0.4 and locked["leg_left_1_joint"] == 0.0


@needs_data
@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(CASES))
def test_sweep_agreement_with_pinocchio(case, oracle):
    robot, ref, errs = compare(case, 20, seed=11, oracle=oracle)
    assert all(e < RTOL for e in errs.values()), errs
    np.testing.assert_allclose(float(np.sum(robot.link_mass)), ref.total_mass, rtol=1e-12)


def test_paper_robot_with_implicit_massless_gimbal_links(paper):
    """The paper robot written with ``<link name="..."/>`` gimbal frames (no <inertial>) is
    the embedded paper robot, leaf for leaf."""
    text = paper.urdf
    for link in ("shoulder_x_link", "shoulder_y_link"):
        start = text.index(f'<link name="{link}">')
        end = text.index("</link>", start) + len("</link>")
        text = text[:start] + f'<link name="{link}"/>' + text[end:]
    assert text.count("<inertial>") == 3
    robot = racjax.parse_urdf(text, passive=paper.passive_parameters(), tip=paper.tip_name)
    mine, ref = robot.numpy(), paper.numpy()
    for name in ref:
        np.testing.assert_array_equal(mine[name], ref[name], err_msg=name)
    assert robot.arm_joints == paper.arm_joints and robot.joint_names == paper.joint_names
    assert fast_path_reason(robot) is None


def test_massless_and_point_mass_links_as_pinocchio_reads_them():
    """``<link name="x"/>`` is massless; ``<inertial>`` without ``<inertia>`` is a point mass at
    the inertial origin (what Pinocchio's URDF reader makes of it)."""
    text = """<robot name="r"><link name="world"/>
  <joint name="a" type="revolute"><parent link="world"/><child link="gimbal"/>
    <axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <link name="gimbal"/>
  <joint name="b" type="revolute"><parent link="gimbal"/><child link="arm"/>
    <axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <link name="arm"><inertial><origin xyz="0.1 0 -0.2"/><mass value="2.0"/></inertial></link>
  <joint name="c" type="prismatic"><parent link="arm"/><child link="slider"/>
    <origin xyz="0 0 -0.3"/><axis xyz="0 0 1"/>
    <limit lower="-0.2" upper="0.2" effort="1" velocity="1"/></joint>
  <link name="slider"><inertial><mass value="1.5"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.03"/></inertial></link>
  <joint name="t" type="fixed"><parent link="slider"/><child link="tip"/>
    <origin xyz="0 0.1 -0.1"/></joint><link name="tip"/>
</robot>"""
    robot = racjax.parse_urdf(text, passive={"a": (1e4, 1.0)})
    ref = PinChain(text, list(robot.joint_names), "tip")
    for q in ([0.3, -0.4, 0.05], [-0.7, 0.2, -0.1]):
        r, M, J = ref.tip_M_J(np.array(q))
        np.testing.assert_allclose(racjax.tip_position(robot, jnp.array(q)), r, atol=1e-15)
        np.testing.assert_allclose(racjax.mass_matrix(robot, jnp.array(q)), M, atol=1e-15)
        np.testing.assert_allclose(racjax.tip_jacobian(robot, jnp.array(q)), J, atol=1e-15)
