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
