"""MJCF robots (racjax.load_mjcf) against MuJoCo itself and against the same robots' URDF.

Two independent checks of the loader (src/racjax/model/mjcf.py):

* **MuJoCo as a dynamics oracle**: M(q) against ``mujoco.mj_fullM`` and the tip Jacobian and
  position against ``mujoco.mj_jac`` / ``mj_jacSite`` (and the gravity torque against
  ``qfrc_bias`` at rest) of the same compiled model, at random configurations: racjax's chain
  coordinates are MuJoCo's qpos of those joints, locked joints sit at their lock values (0 by
  default), ball and free joints at ``qpos0``.
* **The URDF route**: example-robot-data robots converted to MJCF by MuJoCo's own compiler
  (the URDF without ``<visual>`` / ``<collision>``, ``fusestatic="false"`` so every link stays
  a body, ``mj_saveLastXML`` at 17 digits, or the compiled model where this MuJoCo cannot)
  load to the same Robot as from their URDF: every leaf, M, J and the RAC measure at random
  configurations to 1e-12; converted with ``fusestatic="true"``, MuJoCo's merged bodies equal
  racjax's lumping.

Quick tier: the hand-written models and G1 (no measures); slow tier: G1, TALOS (from the root
and from a locked torso as the base) and TIAGo (prismatic passive torso) with measures, and
the fused conversions of G1 and TALOS.
"""

from __future__ import annotations

import ctypes
import json
import os
import re
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from oracles import example_robot_data

import racjax
from racjax.cli.main import CliError, main
from racjax.cli.map import load_robot
from racjax.model.load import load_robot_file, robot_file_format
from racjax.model.mjcf import MujocoMissingError, mujoco_qpos, rotation_rpy
from racjax.model.tree import rpy_matrix
from racjax.mujoco_judge import PAPER_ARM_MJCF

mujoco = pytest.importorskip("mujoco")
ROBOTS = example_robot_data()
needs_data = pytest.mark.skipif(ROBOTS is None, reason="example-robot-data is not installed")
RTOL = 1e-12

#: a hand-written MJCF with what MuJoCo adds over URDF: degrees, a free-joint base, joint
#: anchors (pos) and ref, two joints in one body, a slide, a ball joint off the chain, a site
#: tip, stiff joints (the passive ones) and damping
HAND = """<mujoco model="hand">
  <compiler angle="degree"/>
  <option gravity="0 0 -9.5"/>
  <worldbody>
    <body name="base" pos="0.2 -0.1 0.5" euler="0 0 30">
      <freejoint name="float"/>
      <geom type="box" size="0.2 0.2 0.1" mass="20"/>
      <body name="waist" pos="0 0 0.15">
        <joint name="waist_yaw" axis="0 0 1" stiffness="3e4" damping="2" springref="5"
               range="-30 30"/>
        <geom type="cylinder" size="0.08 0.1" mass="4"/>
        <body name="lift" pos="0 0 0.1" euler="10 0 0">
          <joint name="lift" type="slide" axis="0 0 1" stiffness="2e5" damping="40"
                 springref="0.02" ref="0.01" range="-0.1 0.1"/>
          <geom type="box" size="0.05 0.05 0.2" pos="0 0 0.2" mass="6"/>
          <body name="head" pos="0 0 0.45">
            <joint name="neck" type="ball"/>
            <geom type="sphere" size="0.1" mass="1.5"/>
          </body>
          <body name="upper" pos="0.1 0.1 0.35" quat="0.9 0.1 0.3 0.2">
            <joint name="sh_x" axis="1 0 0" pos="0 0.02 0" ref="20"/>
            <joint name="sh_y" axis="0 1 0.2" pos="0.01 0 0"/>
            <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.04" mass="2"/>
            <body name="fore" pos="0.3 0 0">
              <joint name="elbow" axis="0 0 1" range="-120 120" damping="0.5"/>
              <geom type="capsule" fromto="0 0 0 0.25 0 0.02" size="0.03" mass="1.2"/>
              <site name="tool" pos="0.3 0.01 0.02" euler="0 90 0"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


# -- MuJoCo as the oracle -------------------------------------------------------------------


def mujoco_oracle(model, robot, q):
    """(tip position (3,), M (N, N), tip Jacobian (3, N), gravity torque (N,)) of MuJoCo in
    racjax's chain order."""
    data = mujoco.MjData(model)
    data.qpos[:] = mujoco_qpos(model, robot, q)
    mujoco.mj_forward(model, data)
    dofs = [model.jnt_dofadr[model.joint(n).id] for n in robot.joint_names]
    M = np.zeros((model.nv, model.nv))
    try:
        mujoco.mj_fullM(model, data, M)  # MuJoCo 4
    except TypeError:
        mujoco.mj_fullM(model, M, data.qM)  # MuJoCo 3
    jacp = np.zeros((3, model.nv))
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, robot.tip_name)
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, robot.tip_name) < 0 and site >= 0:
        mujoco.mj_jacSite(model, data, jacp, None, site)
        tip = data.site_xpos[site].copy()
    else:
        body = model.body(robot.tip_name).id
        tip = data.xpos[body].copy()
        mujoco.mj_jac(model, data, jacp, None, tip, body)
    return tip, M[np.ix_(dofs, dofs)], jacp[:, dofs], data.qfrc_bias[dofs].copy()


@jax.jit
def kinematics(robot, qs):
    """(tip position, M, J, gravity torque) at each configuration of qs (n, N)."""

    def one(q):
        return (
            racjax.tip_position(robot, q),
            racjax.mass_matrix(robot, q),
            racjax.tip_jacobian(robot, q),
            racjax.gravity_torque(robot, q),
        )

    return jax.vmap(one)(qs)


@jax.jit
def measures(robot, qs):
    return jax.vmap(lambda q: racjax.rac_measure(robot, q))(qs)


def configs(robot, n, seed):
    rng = np.random.default_rng(seed)
    lo = np.maximum(np.asarray(robot.lower), -np.pi)
    hi = np.minimum(np.asarray(robot.upper), np.pi)
    return rng.uniform(lo, hi, size=(n, robot.num_joints))


def rel(actual, expected) -> float:
    """max |a - e| / max |e|."""
    expected = np.asarray(expected)
    return float(np.max(np.abs(np.asarray(actual) - expected)) / np.max(np.abs(expected)))


def against_mujoco(model, robot, qs) -> dict:
    """Largest relative differences {quantity: err} of racjax and MuJoCo over qs."""
    r, M, J, g = (np.asarray(x) for x in kinematics(robot, jnp.asarray(qs)))
    errs = dict.fromkeys(("r", "M", "J", "g"), 0.0)
    for k, q in enumerate(qs):
        ref = mujoco_oracle(model, robot, q)
        for key, mine, theirs in zip(errs, (r[k], M[k], J[k], g[k]), ref):
            errs[key] = max(errs[key], rel(mine, theirs))
    return errs


@pytest.fixture(scope="module")
def hand():
    return mujoco.MjModel.from_xml_string(HAND), racjax.load_mjcf(HAND, tip="tool", arm=None)


def test_hand_written_passive_joints_from_the_file(hand):
    _, robot = hand
    assert robot.joint_names == ("waist_yaw", "lift", "sh_x", "sh_y", "elbow")
    assert robot.joint_types == ("revolute", "prismatic", "continuous", "continuous", "revolute")
    params = robot.passive_parameters()
    assert list(params) == ["waist_yaw", "lift"]  # the stiff joints; elbow's damping alone: no
    np.testing.assert_allclose(
        [list(params[n].values()) for n in params],
        [[3e4, 2.0, np.deg2rad(5.0)], [2e5, 40.0, 0.02]],
        rtol=1e-15,
    )
    np.testing.assert_array_equal(np.asarray(robot.gravity), [0.0, 0.0, -9.5])
    np.testing.assert_allclose(np.asarray(robot.upper)[[0, 4]], np.deg2rad([30.0, 120.0]))
    assert dict(robot.locked_joints) == {"neck": 0.0}  # the ball joint, at identity
    # the free joint is the base, held where the file puts the body; the ball joint's head
    # (off the chain) is lumped into the lift's body
    assert "float" not in dict(robot.locked_joints)
    np.testing.assert_allclose(float(robot.link_mass[1]), 6.0 + 1.5, rtol=1e-14)


def test_hand_written_against_mujoco(hand):
    model, robot = hand
    errs = against_mujoco(model, robot, configs(robot, 20, seed=1))
    assert all(e < RTOL for e in errs.values()), errs


def test_hand_written_passive_override_and_locks(hand):
    model, _ = hand
    robot = racjax.load_mjcf(
        HAND, tip="fore", passive={"sh_x": (1e4, 1.0)}, locked={"lift": 0.05}, arm=None
    )
    assert robot.passive_names == ("sh_x",) and "lift" not in robot.joint_names
    assert dict(robot.locked_joints)["lift"] == 0.05
    errs = against_mujoco(model, robot, configs(robot, 10, seed=2))
    assert all(e < RTOL for e in errs.values()), errs


def test_urdf_translation_rebuilds_the_robot(hand):
    """robot.urdf (what map files store) rebuilds the robot leaf for leaf without MuJoCo."""
    _, robot = hand
    rebuilt = racjax.parse_urdf(
        robot.urdf,
        passive=robot.passive_parameters(),
        tip=robot.tip_name,
        gravity=np.asarray(robot.gravity),
        arm=None,
        locked=robot.reduction().get("locked"),
    )
    mine, ref = rebuilt.numpy(), robot.numpy()
    for name in ref:
        np.testing.assert_array_equal(mine[name], ref[name], err_msg=name)
    assert rebuilt.joint_names == robot.joint_names
    assert rebuilt.locked_joints == robot.locked_joints


#: the paper's robot in MJCF (racjax.mujoco_judge, docs/robots.md)
PAPER_ARM = PAPER_ARM_MJCF


def test_paper_robot_in_mjcf_is_the_paper_robot(paper):
    robot = racjax.load_mjcf(PAPER_ARM, tip="tip")
    mine, ref = robot.numpy(), paper.numpy()
    for name in ref:
        np.testing.assert_array_equal(mine[name], ref[name], err_msg=name)
    assert robot.joint_names == paper.joint_names and robot.arm_joints == paper.arm_joints
    assert robot.passive_parameters() == paper.passive_parameters()


def test_rotation_rpy_round_trip_near_gimbal_lock():
    rng = np.random.default_rng(0)
    worst = 0.0
    for k in range(2000):
        rpy = rng.uniform(-np.pi, np.pi, 3)
        if k % 2:  # at and near pitch = +-pi/2
            rpy[1] = np.pi / 2 * rng.choice([-1, 1]) + rng.choice([0.0, 1e-15, 1e-12, 1e-6])
        R = rpy_matrix(rpy)
        worst = max(worst, float(np.max(np.abs(rpy_matrix(rotation_rpy(R)) - R))))
    assert worst < 2e-15


# -- refusals ---------------------------------------------------------------------------------


def _edit(old: str, new: str) -> str:
    assert old in HAND
    return HAND.replace(old, new)


@pytest.mark.parametrize(
    ("text", "options", "message"),
    [
        (_edit('range="-120 120"', 'armature="0.01"'), {}, "chain joint 'elbow' has armature"),
        (HAND, {"tip": "head"}, "'neck' on the chain from 'world' to 'head' is a MuJoCo ball"),
        (
            _edit('stiffness="3e4"', "").replace('stiffness="2e5"', ""),
            {},
            "no joint of the chain from 'world' to 'tool' has a stiffness",
        ),
        (HAND, {"tip": "nowhere"}, "tip 'nowhere' is not a body or a site of MJCF (bodies: "),
        (HAND, {"tip": ""}, "tip link: the name is empty"),
        (HAND, {"base": "nowhere"}, "base link 'nowhere' is not a link of the file"),
        (
            HAND.replace(
                "</worldbody>",
                "</worldbody><equality><joint joint1='sh_x' joint2='elbow'/></equality>",
            ),
            {},
            "couples chain joint 'sh_x'",
        ),
        (
            HAND.replace("</worldbody>", "</worldbody><equality><weld body1='fore'/></equality>"),
            {},
            "<equality weld> constraint holds body 'fore', which the chain moves",
        ),
        (HAND, {"locked": ["float"]}, "locked joint 'float' is a free joint: the floating base"),
        (HAND.replace("</mujoco>", "<bad/></mujoco>"), {}, "MuJoCo could not compile"),
    ],
)
def test_refused(text, options, message):
    with pytest.raises(ValueError, match=re.escape(message)) as info:
        racjax.load_mjcf(text, **{"tip": "tool", "arm": None, **options})
    assert "\n" not in str(info.value)


def test_ball_joint_locked_on_the_chain(hand):
    model, _ = hand
    robot = racjax.load_mjcf(
        HAND, tip="head", locked=["neck"], passive={"waist_yaw": (3e4, 2.0)}, arm=None
    )
    assert robot.joint_names == ("waist_yaw", "lift")
    errs = against_mujoco(model, robot, configs(robot, 5, seed=3))
    assert all(e < RTOL for e in errs.values()), errs


def test_missing_mujoco_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)  # import mujoco -> ImportError
    with pytest.raises(MujocoMissingError, match=re.escape("pip install 'racjax[mujoco]'")):
        racjax.load_mjcf(HAND, tip="tool")
    assert issubclass(MujocoMissingError, ImportError)


# -- file dispatch by content and the command line --------------------------------------------


def test_format_by_content_not_suffix(tmp_path, hand, paper):
    _, robot = hand
    mjcf_named_urdf = tmp_path / "model.urdf"
    mjcf_named_urdf.write_text(HAND)
    urdf_named_xml = tmp_path / "model.xml"
    urdf_named_xml.write_text(paper.urdf)
    loaded = load_robot_file(mjcf_named_urdf, tip="tool")
    np.testing.assert_array_equal(np.asarray(loaded.origin_xyz), np.asarray(robot.origin_xyz))
    assert loaded.passive_names == robot.passive_names
    urdf = load_robot_file(urdf_named_xml, passive=paper.passive_parameters(), tip=paper.tip_name)
    assert urdf.joint_names == paper.joint_names
    with pytest.raises(ValueError, match=r"root element is <sdf>, expected <robot> \(URDF\)"):
        robot_file_format("<sdf version='1.9'/>", "x")


def test_cli_robot_reads_mjcf_passive_from_the_file(tmp_path, capsys):
    path = tmp_path / "hand.mjcf"
    path.write_text(HAND)
    assert main(["robot", str(path), "--tip", "tool", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    passive = {j["joint"]: j["passive"] for j in report["joints"] if "passive" in j}
    assert passive["lift"] == {"stiffness": 2e5, "damping": 40.0, "equilibrium": 0.02}
    assert list(passive) == ["waist_yaw", "lift"] and report["routes"] is not None
    assert main(["robot", str(path), "--tip", "head"]) != 0
    err = capsys.readouterr().err
    assert "is a MuJoCo ball joint" in err and "Traceback" not in err and err.count("\n") == 1
    assert "--lock neck)" in err and "locked=" not in err  # the CLI's words, not Python's


def test_cli_map_loads_mjcf(tmp_path):
    """``racjax map --robot FILE``'s loader: the passive joints from the file, or --passive."""
    path = tmp_path / "hand.xml"
    path.write_text(HAND)
    robot = load_robot(str(path), [], "tool")
    assert robot.passive_names == ("waist_yaw", "lift")
    robot = load_robot(str(path), ["elbow=1e3,1"], "tool", ["sh_y=0.2"])
    assert robot.passive_names == ("elbow",) and dict(robot.locked_joints)["sh_y"] == 0.2
    with pytest.raises(CliError, match="is a MuJoCo ball joint"):
        load_robot(str(path), [], "head")


# -- example-robot-data robots: URDF -> MJCF by MuJoCo -> the same Robot ----------------------

#: name: (file, tip, passive, locked, base), as tests/test_robots.py
CASES = {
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
    "talos_base": (
        "talos_data/robots/talos_reduced.urdf",
        "gripper_left_base_link",
        {"arm_left_1_joint": (2.0e4, 4.0), "arm_left_2_joint": (2.5e4, 5.0)},
        {"torso_1_joint": 0.3, "torso_2_joint": -0.1},
        "torso_2_link",
    ),
    "tiago": (
        "tiago_description/robots/tiago.urdf",
        "arm_tool_link",
        {"torso_lift_joint": (2.0e5, 40.0, 0.15), "arm_1_joint": (3.0e4, 6.0)},
        {"head_1_joint": 0.3},
        None,
    ),
}


def _xml_precision(digits: int) -> bool:
    """Ask MuJoCo to save XML numbers with ``digits`` significant digits (6 by default, which
    would lose the URDF's numbers); False when this MuJoCo build has no such switch."""
    lib = getattr(mujoco, "__file__", None)
    folder = os.path.dirname(lib or "")
    names = [f for f in os.listdir(folder) if f.startswith("libmujoco.so")] if folder else []
    for name in names:
        library = ctypes.CDLL(os.path.join(folder, name))
        setter = getattr(library, "_mjPRIVATE__set_xml_precision", None)
        if setter is not None:
            setter(digits)
            return True
    return False


def _psd_inertias(text: str) -> str:
    """MuJoCo refuses an inertia with a negative principal moment (TIAGo's base antennas,
    on the fixed side): keep its diagonal only."""

    def fix(match):
        element = match.group(0)
        v = dict(re.findall(r'(i[xyz]{2})="([^"]+)"', element))
        I = np.array(
            [[v["ixx"], v["ixy"], v["ixz"]], [v["ixy"], v["iyy"], v["iyz"]],
             [v["ixz"], v["iyz"], v["izz"]]], dtype=float,
        )  # fmt: skip
        if np.linalg.eigvalsh(I)[0] >= 0.0:
            return element
        return re.sub(r'i(xy|xz|yz)="[^"]+"', lambda m: f'i{m.group(1)}="0"', element)

    return re.sub(r"<inertia\b[^>]*>", fix, text)


def urdf_to_mjcf(text: str, tmp_path, fusestatic: bool = False):
    """(the URDF as MuJoCo reads it, the MJCF file MuJoCo's compiler writes of it), or the
    compiled ``MjModel`` instead of the file where this MuJoCo cannot save at 17 digits."""
    text = re.sub(r"<(visual|collision)\b.*?</\1>", "", text, flags=re.S)
    text = _psd_inertias(text)
    fuse = "true" if fusestatic else "false"
    compiler = f'<mujoco><compiler fusestatic="{fuse}" discardvisual="true"/></mujoco>'
    model = mujoco.MjModel.from_xml_string(text.replace("</robot>", compiler + "</robot>"))
    path = tmp_path / "robot.xml"
    if not _xml_precision(17):  # 6 digits would lose the URDF's numbers: the compiled model
        return text, model
    try:
        mujoco.mj_saveLastXML(str(path), model)
    finally:
        _xml_precision(6)
    return text, path


def compare_with_urdf(
    case: str, n: int, tmp_path, measure: bool = True, fused_tip: str | None = None
) -> dict:
    """Largest relative differences of the MJCF robot against the URDF robot (leaves, r, M, J,
    g and, with ``measure``, the RAC measures w) and against MuJoCo (r, M, J, g) at n random
    configurations. ``fused_tip``: convert with ``fusestatic="true"`` (MuJoCo merges every
    jointless body into its parent, so its inertias are MuJoCo's composites, not racjax's
    lumping) and use that moving body as the tip."""
    file, tip, passive, locked, base = CASES[case]
    original = (ROBOTS / file).read_text()
    urdf, mjcf = urdf_to_mjcf(original, tmp_path, fusestatic=fused_tip is not None)
    tip = fused_tip or tip
    options = {"tip": tip, "passive": passive, "locked": locked, "base": base}
    from_urdf = racjax.parse_urdf(urdf, **options)
    # the inertia fix touches links that are not modelled: the same robot as the original file
    plain = racjax.parse_urdf(original, **options).numpy()
    assert all(np.array_equal(v, from_urdf.numpy()[k]) for k, v in plain.items())
    from_mjcf = racjax.load_mjcf(mjcf, **options)
    assert from_mjcf.joint_names == from_urdf.joint_names
    assert from_mjcf.joint_types == from_urdf.joint_types
    assert from_mjcf.passive_index == from_urdf.passive_index
    assert from_mjcf.arm_joints == from_urdf.arm_joints
    assert dict(from_mjcf.locked_joints) == dict(from_urdf.locked_joints)
    errs = {}
    a, b = from_mjcf.numpy(), from_urdf.numpy()
    for name in b:
        scale = max(float(np.max(np.abs(b[name]), initial=0.0)), 1e-300)
        errs[name] = float(np.max(np.abs(a[name] - b[name]), initial=0.0)) / scale
    qs = jnp.asarray(configs(from_urdf, n, seed=5))
    pairs = zip(kinematics(from_mjcf, qs), kinematics(from_urdf, qs))
    if measure:
        pairs = [*pairs, (measures(from_mjcf, qs), measures(from_urdf, qs))]
    for key, (x, y) in zip(("r", "M", "J", "g", "w"), pairs):
        errs[f"urdf {key}"] = max(rel(x[k], y[k]) for k in range(n))
    model = mjcf if isinstance(mjcf, mujoco.MjModel) else mujoco.MjModel.from_xml_path(str(mjcf))
    if fused_tip is not None:  # MuJoCo did merge bodies
        assert model.nbody < len(re.findall(r"<link\b", urdf))
    for key, e in against_mujoco(model, from_mjcf, qs).items():
        errs[f"mujoco {key}"] = e
    return errs


@needs_data
def test_g1_from_mjcf_is_the_urdf_robot(tmp_path):
    errs = compare_with_urdf("g1", 5, tmp_path, measure=False)  # measures: slow tier
    assert all(e < RTOL for e in errs.values()), errs


@needs_data
@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(CASES))
def test_robots_from_mjcf_are_the_urdf_robots(case, tmp_path):
    errs = compare_with_urdf(case, 20, tmp_path)
    assert all(e < RTOL for e in errs.values()), errs


@needs_data
@pytest.mark.slow
@pytest.mark.parametrize(
    ("case", "tip"), [("g1", "left_wrist_yaw_link"), ("talos", "arm_left_7_link")]
)
def test_mujoco_fused_bodies_are_racjax_lumped_bodies(case, tip, tmp_path):
    """MuJoCo's fusestatic merges (its composite inertias) = racjax's lumping of fixed links."""
    errs = compare_with_urdf(case, 10, tmp_path, measure=False, fused_tip=tip)
    assert all(e < RTOL for e in errs.values()), errs
