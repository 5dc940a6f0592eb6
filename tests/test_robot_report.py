"""``racjax robot``'s reach report and a general arm's default map box (NumPy only: nothing
compiles).

Checks: the report's fields and units on the paper robot against the paper's numbers
(shoulder (0.2, 0, 0) m, l2 + l3 = 0.55 m, |l2 - l3| = 0.05 m) and a plain count over every
tip of the box; the paper robot's default grid unchanged; on general arms (TALOS, Alex from
example-robot-data) the NumPy forward kinematics and Jacobian against Pinocchio's reduced
model (tests/oracles.py), the shoulder point and the reach against Pinocchio-sampled tips, the
default box containing every tip of an independent Pinocchio-sampled set, the reachable
fraction of the new box well above the old cube's (a Levenberg-Marquardt test from the
nearest Pinocchio-sampled configurations, every reached tip confirmed by Pinocchio), the
report's own fraction agreeing with that oracle, and the estimate being ``racjax map``'s.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from oracles import PinChain, example_robot_data

import racjax
from racjax.cli.main import main
from racjax.maps import job as mj
from racjax.maps import spec

ROBOTS = example_robot_data()
needs_data = pytest.mark.skipif(ROBOTS is None, reason="example-robot-data is not installed")

#: general arms: file, tip, passive joints, locked joints (wrists locked, as docs/robots.md)
GENERAL = {
    "talos": (
        "talos_data/robots/talos_reduced.urdf",
        "gripper_left_base_link",
        {"torso_1_joint": (4.0e4, 8.0), "torso_2_joint": (6.0e4, 12.0)},
        {"arm_left_5_joint": 0.4, "arm_left_6_joint": -0.3, "arm_left_7_joint": 0.2},
    ),
    "alex": (
        "alex_description/urdf/alex_nub_hands.urdf",
        "LeftGripperYawLink",
        {"SpineYaw": (3.0e4, 6.0), "SpinePitch": (4.0e4, 8.0)},
        {"SpineRoll": 0.0, "LeftWristYaw": 0.0, "LeftWristRoll": 0.0, "LeftGripperYaw": 0.0},
    ),
}


def load(case):
    file, tip, passive, locked = GENERAL[case]
    robot = racjax.load_urdf(ROBOTS / file, tip=tip, passive=passive, locked=locked)
    ref = PinChain((ROBOTS / file).read_text(), list(robot.joint_names), tip, locked)
    return robot, ref


def pin_tips(robot, ref, qa):
    """(S, 3) tips by Pinocchio at active joints qa (S, 4), passive joints at equilibrium."""
    q = np.tile(np.asarray(robot.rest_configuration()), (len(qa), 1))
    q[:, list(robot.active_index)] = qa
    return np.array([ref.tip_M_J(x)[0] for x in q])


def pin_shoulder(robot, ref):
    pin = ref.pin
    pin.forwardKinematics(ref.model, ref.data, ref.q(np.asarray(robot.rest_configuration())))
    first = robot.joint_names[robot.active_index[0]]
    return ref.data.oMi[ref.model.getJointId(first)].translation.copy()


def grid_tips(grid, n, seed):
    rng = np.random.default_rng(seed)
    ijk = rng.integers(0, np.array(grid.shape), (n, 3))
    axes = (grid.x.values(), grid.y.values(), grid.z.values())
    return np.stack([axes[a][ijk[:, a]] for a in range(3)], -1)


def reached(robot, ref, targets, cloud_q, cloud_t, starts=12, steps=50):
    """(T,) bool: Levenberg-Marquardt on tip(q) = target (NumPy kinematics, checked against
    Pinocchio in test_numpy_kinematics_against_pinocchio) from the ``starts`` configurations
    of the Pinocchio-sampled cloud whose tips are nearest; each tip reported reached is
    confirmed by Pinocchio's forward kinematics at the configuration found."""
    d2 = np.sum((targets[:, None] - cloud_t[None]) ** 2, -1)
    q = cloud_q[np.argsort(d2, axis=1)[:, :starts]].reshape(-1, 4)
    goal = np.repeat(targets, starts, axis=0)
    for _ in range(steps):
        t, J = spec.general_tips(robot, q)
        r = t - goal
        A = np.einsum("sij,sik->sjk", J, J) + (np.sum(r * r, -1) + 1e-12)[:, None, None] * np.eye(4)
        dq = -np.linalg.solve(A, np.einsum("sij,si->sj", J, r)[..., None])[..., 0]
        q = q + dq * np.minimum(1.0, 0.5 / np.maximum(np.abs(dq).max(1, keepdims=True), 1e-300))
    err = np.linalg.norm(spec.general_tips(robot, q)[0] - goal, axis=1).reshape(-1, starts)
    ok = err.min(axis=1) < 1e-9
    best = q.reshape(-1, starts, 4)[np.arange(len(targets)), err.argmin(axis=1)]
    confirmed = np.linalg.norm(pin_tips(robot, ref, best[ok]) - targets[ok], axis=1)
    assert np.all(confirmed < 1e-8)
    return ok


# -- the paper robot ---------------------------------------------------------------------------
def test_paper_report_fields_and_units(capsys):
    assert main(["robot", "paper", "--passive", "waist=3e4,2", "--json"]) == 0
    reach = json.loads(capsys.readouterr().out)["reach"]
    assert reach["general_arm"] is False
    np.testing.assert_allclose(reach["shoulder_m"], [0.2, 0.0, 0.0], atol=1e-12)
    assert reach["inner_radius_m"] == pytest.approx(0.05, abs=1e-12)
    assert reach["outer_radius_m"] == pytest.approx(0.55, abs=1e-12)
    box = reach["default_box"]  # the paper robot's default grid, unchanged
    assert [(box[a]["start"], box[a]["stop"], box[a]["num"]) for a in "xyz"] == [
        (-0.35, 0.75, 23),
        (-0.55, 0.55, 23),
        (-0.55, 0.55, 23),
    ]
    assert box["num_angles"] == 36 and box["tips"] == 23**3
    assert box["evaluations"] == 23**3 * 36
    # the fraction: a plain count of the tips strictly inside the shell
    axes = [np.linspace(box[a]["start"], box[a]["stop"], 23) for a in "xyz"]
    tips = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    d = np.linalg.norm(tips - [0.2, 0.0, 0.0], axis=1)
    # grid points on the spheres (e.g. (0.2, 0.3, 0.4) + ... at 0.55 m) are ties: either count
    strict = int(np.sum((d > 0.05 + 1e-9) & (d < 0.55 - 1e-9)))
    loose = int(np.sum((d > 0.05 - 1e-9) & (d < 0.55 + 1e-9)))
    assert strict < loose  # there are ties
    assert strict <= reach["reachable"]["reached"] <= loose
    assert reach["reachable"]["tested"] == 23**3
    assert reach["reachable"]["fraction"] == reach["reachable"]["reached"] / 23**3
    est = reach["estimate"]
    assert est["route"] == "fast"
    assert est["seconds"] == pytest.approx(23**3 * 36 / mj.RATES["fast"])
    assert est["compile_seconds"] == mj.COMPILE_SECONDS["fast"] > 0
    assert "after compiling" in est["text"] and "compiles for ~" in est["text"]


def test_paper_report_text(capsys):
    assert main(["robot", "paper", "--passive", "waist=3e4,2"]) == 0
    out = capsys.readouterr().out
    assert "shoulder point: (0.2, 0, 0) m" in out
    assert "reach: 0.05 to 0.55 m from the shoulder point" in out
    assert "default map box: x -0.35..0.75, y -0.55..0.55, z -0.55..0.55 m; 23 x 23 x 23" in out
    assert "likely reachable:" in out and "estimated map time: ~" in out


def test_no_reach_report_without_an_arm_angle_route(capsys, tmp_path):
    from test_robot_files import mini

    path = tmp_path / "mini.urdf"
    path.write_text(mini())
    assert main(["robot", str(path), "--passive", "base=1e4,1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["reach"] is None


def test_paper_default_grid_unchanged(paper):
    g = spec.default_grid(paper)
    assert (g.x, g.y, g.z) == (
        spec.Axis(-0.35, 0.75, 23),
        spec.Axis(-0.55, 0.55, 23),
        spec.Axis(-0.55, 0.55, 23),
    )


# -- general arms ------------------------------------------------------------------------------
@needs_data
@pytest.mark.parametrize("case", ["talos", "alex"])
def test_numpy_kinematics_against_pinocchio(case):
    robot, ref = load(case)
    qa = np.random.default_rng(4).uniform(-np.pi, np.pi, (20, 4))
    tips, J = spec.general_tips(robot, qa)
    np.testing.assert_allclose(tips, pin_tips(robot, ref, qa), atol=1e-12)
    cols = list(robot.active_index)
    for k in range(5):
        q = np.asarray(robot.rest_configuration()).copy()
        q[cols] = qa[k]
        np.testing.assert_allclose(J[k], ref.tip_M_J(q)[2][:, cols], atol=1e-12)
    np.testing.assert_allclose(spec.general_shoulder_point(robot), pin_shoulder(robot, ref))


@needs_data
@pytest.mark.parametrize("case", ["talos", "alex"])
def test_general_default_box_contains_every_sampled_tip(case):
    """An independent Pinocchio-sampled set of 2000 reachable tips (another generator than the
    box's) lies inside the default box and inside the reach shell; the shell is not loose."""
    robot, ref = load(case)
    qa = np.random.default_rng(123).uniform(-np.pi, np.pi, (2000, 4))
    tips = pin_tips(robot, ref, qa)
    g = spec.default_grid(robot)
    for a, axis in enumerate((g.x, g.y, g.z)):
        assert axis.start < tips[:, a].min() and tips[:, a].max() < axis.stop
        assert axis.num == spec.DEFAULT_POINTS
        # each face is near a sampled tip: within the margin and 5 % of the reach
        assert tips[:, a].min() - axis.start < 0.05 * np.ptp(tips[:, a]) + 0.02
        assert axis.stop - tips[:, a].max() < 0.05 * np.ptp(tips[:, a]) + 0.02
    s, r_in, r_out = spec.reach_shell(robot)
    np.testing.assert_allclose(s, pin_shoulder(robot, ref), atol=1e-12)
    d = np.linalg.norm(tips - s, axis=1)
    assert r_in < d.min() and d.max() < r_out < 1.05 * d.max()
    assert r_out <= spec.general_reach(robot) * (1 + spec.REACH_MARGIN) + 1e-12
    first = spec.sampled_reach(robot)
    spec._REACH_CACHE.clear()  # deterministic: computed again, the same box
    again = spec.sampled_reach(robot)
    np.testing.assert_array_equal(again.lower, first.lower)
    np.testing.assert_array_equal(again.upper, first.upper)


def old_cube(robot):
    """The default box before: a cube of half-width general_reach about the shoulder point."""
    s, r = spec.general_shoulder_point(robot), spec.general_reach(robot)
    return spec.GridSpec(*(spec.Axis(c - r, c + r, spec.DEFAULT_POINTS) for c in s), 36)


@needs_data
@pytest.mark.parametrize("case, ratio", [("talos", 1.1), ("alex", 1.5)])
def test_general_default_box_is_mostly_reachable(case, ratio):
    """200 grid tips of each box: the new box's reachable fraction is well above the old
    cube's (TALOS ~36 % -> ~44 %, Alex ~21 % -> ~41 % with 400 tips), and the report's own
    estimate agrees with the oracle on the new box."""
    robot, ref = load(case)
    cloud_q = np.random.default_rng(99).uniform(-np.pi, np.pi, (3000, 4))
    cloud_t = pin_tips(robot, ref, cloud_q)
    new, old = spec.default_grid(robot), old_cube(robot)
    f_new = reached(robot, ref, grid_tips(new, 200, 5), cloud_q, cloud_t).mean()
    f_old = reached(robot, ref, grid_tips(old, 200, 5), cloud_q, cloud_t).mean()
    assert f_new > ratio * f_old and f_new > 0.35
    hits, tested = spec.sampled_reachable_fraction(robot, new)
    assert tested == spec.REACH_TEST_TIPS
    assert abs(hits / tested - f_new) < 0.1  # two samples of the same box


@needs_data
def test_general_report_fields_and_estimate(capsys, tmp_path):
    file, tip, passive, locked = GENERAL["talos"]
    argv = ["robot", str(ROBOTS / file), "--tip", tip, "--json"]
    argv += [f"--passive={k}={','.join(map(str, v))}" for k, v in passive.items()]
    argv += [f"--lock={k}={v}" for k, v in locked.items()]
    assert main(argv) == 0
    reach = json.loads(capsys.readouterr().out)["reach"]
    robot, ref = load("talos")
    assert reach["general_arm"] is True
    np.testing.assert_allclose(reach["shoulder_m"], pin_shoulder(robot, ref), atol=1e-12)
    g = spec.default_grid(robot)
    assert {a: reach["default_box"][a] for a in "xyz"} == {a: g.as_dict()[a] for a in "xyz"}
    assert 0 <= reach["inner_radius_m"] < reach["outer_radius_m"] < 1.0  # m, not mm
    ok = reach["reachable"]
    assert ok["tested"] == spec.REACH_TEST_TIPS and 0 < ok["fraction"] < ok["shell_fraction"]
    # the estimate is the one racjax map prints for that box, plus the route's compile time
    job = mj.plan_map(robot, g, tmp_path / "t.h5")
    assert reach["estimate"]["seconds"] == pytest.approx(job.estimate.seconds)
    assert reach["estimate"]["compile_seconds"] == mj.COMPILE_SECONDS["general"]
    assert job.compile_text() in job.summary_text(None)
