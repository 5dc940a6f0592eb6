"""MuJoCo as the nonlinear judge of the eq.-24 closed loop (racjax.mujoco_judge, docs/mujoco.md).

The paper robot in MJCF, released as ``racjax simulate`` does (tip 2 mm off r_d, at rest) at
the best and the worst arm angle, integrated for 0.5 s by racjax (diffrax Tsit5, rtol 1e-8)
and by MuJoCo (its own mass matrix, bias forces, springs and dampers, RK4 at 1e-4 s, the
control evaluated at each RK4 stage). Measured: racjax and MuJoCo agree to 3.5e-11 rad
(best) and 1.6e-7 rad (worst, where the error grows at +11.7 1/s) in q and to 3e-9 m in the
tip; halving MuJoCo's step changes its result by 2.2e-11 and 1.7e-7 rad. The tolerance below
(1e-6 rad, 1e-8 m) bounds both; a waist 10 % stiffer in MuJoCo than in racjax breaks it.
"""

from __future__ import annotations

import numpy as np
import pytest

import racjax
from racjax.mujoco_judge import PAPER_ARM_MJCF, judge_model, judge_release, simulate_in_mujoco
from racjax.simulation import operating_point, release_state, simulate

mujoco = pytest.importorskip("mujoco")
TARGET = (0.2, 0.4, -0.2)
Q_TOL, TIP_TOL = 1e-6, 1e-8  # rad, m: racjax against MuJoCo over 0.5 s


@pytest.fixture(scope="module")
def robot():
    return racjax.load_mjcf(PAPER_ARM_MJCF, tip="tip")


def test_judge_model_is_the_robot_in_mujoco(robot):
    """The passive waist a MuJoCo spring and damper at the robot's values, nothing else."""
    model = judge_model(robot, PAPER_ARM_MJCF, 1e-4)
    waist = model.joint("waist").id
    assert model.jnt_stiffness[waist] == 3e4 and model.dof_damping[waist] == 2.0
    assert np.count_nonzero(model.jnt_stiffness) == 1 and np.count_nonzero(model.dof_damping) == 1
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4 and model.opt.timestep == 1e-4
    np.testing.assert_array_equal(model.opt.gravity, np.asarray(robot.gravity))
    with pytest.raises(ValueError, match="multiple of"):
        simulate_in_mujoco(robot, PAPER_ARM_MJCF, TARGET, np.zeros(5), duration=0.00015)


@pytest.mark.slow
@pytest.mark.parametrize("choice, linear", [("best", "stable"), ("worst", "unstable")])
def test_mujoco_agrees_with_racjax(robot, choice, linear):
    res = judge_release(robot, PAPER_ARM_MJCF, TARGET, choice, duration=0.5, samples=501)
    assert res["samples_compared"] == 501  # neither run stopped early
    assert res["linear"] == linear
    assert res["verdicts"] == (linear, linear)
    if linear == "unstable":  # the fitted growth of the tip error: the same in both
        assert res["growth"][0] == pytest.approx(res["growth"][1], rel=1e-3)
        assert res["growth"][0] == pytest.approx(res["linear_max_real"], rel=0.05)
    assert res["q_difference"] < Q_TOL and res["tip_difference"] < TIP_TOL
    assert res["q_halving"] < Q_TOL and res["tip_halving"] < TIP_TOL
    # the tolerance is far below the motion: the tip moves by millimetres
    assert res["max_tip_error"] > 1e-3


@pytest.mark.slow
def test_tolerance_catches_a_wrong_spring(robot):
    """A waist 10 % stiffer in MuJoCo than in racjax: far outside the tolerance."""
    stiffer = racjax.load_mjcf(PAPER_ARM_MJCF, tip="tip", passive={"waist": (3.3e4, 2.0)})
    op = operating_point(robot, TARGET, "best")
    q0 = np.asarray(release_state(robot, op.q, np.array([1.0, 1.0, -1.0]) * 0.002 / np.sqrt(3)))
    ours = simulate(robot, TARGET, q0, duration=0.5, samples=501)
    theirs = simulate_in_mujoco(stiffer, PAPER_ARM_MJCF, TARGET, q0, duration=0.5, samples=501)
    assert np.abs(ours.q - theirs.q).max() > 100 * Q_TOL


@pytest.mark.slow
def test_talos_from_mjcf_agrees_with_racjax(tmp_path):
    """TALOS converted to MJCF by MuJoCo's compiler (tests/test_mjcf.py), torso passive, the
    wrist locked at 0, a general four-joint arm: racjax and MuJoCo agree to 5e-11 rad over
    0.5 s at the best and the worst arm angle. The linearised loop is unstable at both
    (+0.084 and +0.068 1/s: gravity on the self-motion, tests/test_simulation.py), far too
    slowly to show in 0.5 s: both runs converge there."""
    from oracles import example_robot_data
    from test_mjcf import urdf_to_mjcf

    from racjax.rbd.kinematics import tip_position

    root = example_robot_data()
    if root is None:
        pytest.skip("example-robot-data is not installed")
    _, mjcf = urdf_to_mjcf((root / "talos_data/robots/talos_reduced.urdf").read_text(), tmp_path)
    robot = racjax.load_mjcf(
        mjcf,
        tip="gripper_left_base_link",
        passive={"torso_1_joint": (4.0e4, 8.0), "torso_2_joint": (6.0e4, 12.0)},
        locked=dict.fromkeys(("arm_left_5_joint", "arm_left_6_joint", "arm_left_7_joint"), 0.0),
    )
    q = np.array(robot.rest_configuration())
    q[np.asarray(robot.active_index)] = (0.3, 0.5, -0.4, -0.9)
    target = np.asarray(tip_position(robot, q))
    for choice in ("best", "worst"):
        res = judge_release(robot, mjcf, target, choice, duration=0.5, samples=501)
        assert res["samples_compared"] == 501
        assert res["linear"] == "unstable" and 0 < res["linear_max_real"] < 0.1
        assert res["verdicts"] == ("stable", "stable")
        assert res["q_difference"] < Q_TOL and res["tip_difference"] < TIP_TOL
        assert res["q_halving"] < Q_TOL and res["tip_halving"] < TIP_TOL


@pytest.mark.slow
def test_hand_written_model_with_free_ball_ref_and_slide():
    """tests/test_mjcf.py's hand-written MJCF: a free-joint base and a ball joint off the chain
    (removed, welded at qpos0), joint refs, a passive slide and hinge with springref, a site
    tip, gravity -9.5: racjax and MuJoCo agree over 0.2 s (a non-redundant 3-joint arm, the
    release near a configuration with r_d the tip there). Measured: 2.8e-9 rad and 1.2e-10 m
    at 1e-4 s, 1.3e-10 rad at 5e-5 s (RK4's fourth order); the joints move by 0.032 rad."""
    from test_mjcf import HAND

    from racjax.rbd.kinematics import tip_position

    robot = racjax.load_mjcf(HAND, tip="tool")
    q_d = np.asarray(robot.rest_configuration()) + np.array([0.0, 0.0, 0.3, -0.2, 0.8])
    r_d = np.asarray(tip_position(robot, q_d))
    q0 = np.asarray(release_state(robot, q_d, np.array([0.002, -0.001, 0.001])))
    ours = simulate(robot, r_d, q0, duration=0.2, samples=201)
    theirs = simulate_in_mujoco(robot, HAND, r_d, q0, duration=0.2, samples=201)
    assert len(ours.t) == len(theirs.t) == 201
    assert np.abs(ours.q - theirs.q).max() < Q_TOL
    assert np.abs(ours.tip_error - theirs.tip_error).max() < TIP_TOL
    assert np.abs(ours.q - q0).max() > 1e-3  # it moves
