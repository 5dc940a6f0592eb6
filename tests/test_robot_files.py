"""Robot files from untrusted sources: regular files only, bounded size, safe XML, robust axes,
absurd masses and inertias refused; and the ``racjax robot`` command."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import numpy as np
import pytest

import racjax
from racjax.cli.main import main
from racjax.maps.job import job_description
from racjax.maps.spec import Axis, GridSpec
from racjax.model.tree import MAX_FILE_BYTES, parse_tree

MINI = """<?xml version="1.0"?>
<robot name="mini">
  <link name="world"/>
  <joint name="base" type="continuous">
    <parent link="world"/><child link="l1"/><axis xyz="AXIS"/>
  </joint>
  <link name="l1"><inertial><origin xyz="0.1 0 0"/><mass value="MASS"/>
    <inertia ixx="IXX" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/></inertial></link>
  <joint name="arm" type="revolute">
    <parent link="l1"/><child link="tip"/><origin xyz="0 0 0.3"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  <link name="tip"><inertial><mass value="1"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
</robot>
"""


def mini(axis="0 0 1", mass="5", ixx="0.1"):
    return MINI.replace("AXIS", axis).replace("MASS", mass).replace("IXX", ixx)


def load(path):
    return racjax.load_urdf(path, passive={"base": (1e4, 1.0)}, arm=None)


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="no /dev/zero")
def test_device_refused_without_reading():
    with pytest.raises(ValueError, match=r"robot file '/dev/zero' is not a regular file"):
        load("/dev/zero")


def test_fifo_refused_without_hanging(tmp_path):
    fifo = tmp_path / "robot.urdf"
    os.mkfifo(fifo)
    result = {}

    def attempt():
        try:
            load(fifo)
        except ValueError as exc:
            result["error"] = str(exc)

    thread = threading.Thread(target=attempt, daemon=True)
    thread.start()
    thread.join(10.0)
    assert not thread.is_alive(), "reading a FIFO blocked"
    assert "is not a regular file" in result["error"]


def test_directory_refused(tmp_path):
    with pytest.raises(ValueError, match=r"is a directory"):
        load(tmp_path)


def test_oversized_file_refused(tmp_path):
    big = tmp_path / "big.urdf"
    with open(big, "wb") as fh:  # sparse: no 64 MB written
        fh.truncate(MAX_FILE_BYTES + 1)
    with pytest.raises(ValueError, match=r"more than the 64 MB"):
        load(big)


BILLION_LAUGHS = """<?xml version="1.0"?>
<!DOCTYPE robot [
  <!ENTITY a "aaaaaaaaaa">
  <!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">
  <!ENTITY c "&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;">
]>
<robot name="&c;"><link name="world"/></robot>
"""
XXE = """<?xml version="1.0"?>
<!DOCTYPE robot [<!ENTITY secret SYSTEM "file:///etc/passwd">]>
<robot name="&secret;"><link name="world"/></robot>
"""


@pytest.mark.parametrize("text", [BILLION_LAUGHS, XXE], ids=["billion-laughs", "xxe"])
def test_entities_refused(text):
    with pytest.raises(ValueError, match=r"evil.urdf: refused XML construct .*Entit"):
        parse_tree(text, source="evil.urdf")


@pytest.mark.parametrize(
    "axis, unit",
    [
        ("0 1e308 1e308", [0.0, np.sqrt(0.5), np.sqrt(0.5)]),
        ("1e-320 0 0", [1.0, 0.0, 0.0]),
        ("0 0 -3", [0.0, 0.0, -1.0]),
    ],
)
def test_axis_normalised_without_overflow(axis, unit):
    robot = racjax.parse_urdf(mini(axis=axis), passive={"base": (1e4, 1.0)}, arm=None)
    np.testing.assert_allclose(robot.axis[0], unit, rtol=1e-15)


def test_zero_axis_refused():
    with pytest.raises(ValueError, match=r"joint 'base' has a zero axis"):
        racjax.parse_urdf(mini(axis="0 0 0"), passive={"base": (1e4, 1.0)})


@pytest.mark.parametrize(
    "mass, ixx, match",
    [
        ("1e300", "0.1", r"link 'l1' <inertial> has an absurd mass 1e\+300 kg"),
        ("inf", "0.1", r"link 'l1' <inertial> <mass value>: 'inf' in 'inf' is not a number"),
        ("INF", "0.1", r"link 'l1' <inertial> <mass value>: expected 1 finite numbers"),
        ("NaN", "0.1", r"link 'l1' <inertial> <mass value>: expected 1 finite numbers"),
        ("1e400", "0.1", r"link 'l1' <inertial> <mass value>: expected 1 finite numbers"),
        ("5", "1e300", r"link 'l1' <inertial> has an absurd inertia"),
        ("5", "-INF", r"link 'l1' <inertial> <inertia ixx>: expected 1 finite numbers"),
    ],
)
def test_absurd_or_non_finite_inertials_refused(mass, ixx, match):
    with pytest.raises(ValueError, match=match):
        racjax.parse_urdf(mini(mass=mass, ixx=ixx), passive={"base": (1e4, 1.0)})


# -- racjax robot ------------------------------------------------------------------------------
def test_robot_command_paper(capsys):
    assert main(["robot", "paper", "--passive", "waist=3e4,2"]) == 0
    out = capsys.readouterr().out
    assert "chain from 'world' to 'tip': 5 joints, 1 passive" in out
    assert "arm-angle structure: shoulder shoulder_x, shoulder_y, shoulder_rot, elbow elbow" in out
    assert "route fast kernel: yes" in out and "locked: none" in out
    assert "route general arm-angle (numerical IK): yes" in out


def test_robot_command_json_tree(tmp_path, capsys):
    path = tmp_path / "mini.urdf"
    side = """<joint name="side" type="prismatic"><parent link="l1"/><child link="s"/>
      <axis xyz="1 0 0"/></joint><link name="s"><inertial><mass value="2"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link></robot>"""
    path.write_text(mini().replace("</robot>", side))
    argv = ["robot", str(path), "--passive", "base=1e4,1", "--lock", "side=0.25", "--json"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert [j["joint"] for j in report["joints"]] == ["base", "arm"]
    assert report["locked"] == {"side": 0.25}
    assert report["joints"][0]["lumped"] == [{"link": "s", "mass": 2.0}]
    assert report["joints"][0]["body_mass"] == 7.0 and report["chain_mass"] == 8.0
    assert report["joints"][0]["lower"] is None  # continuous: unlimited
    assert report["routes"]["fast"]["applies"] is False
    general = report["routes"]["general"]
    assert general["applies"] is False and "1 active joints" in general["reason"]


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--tip", "hand"], "tip link 'hand' is not a link of the file"),
        (["--passive", "elbow=1e4,1"], "passive joint 'elbow' is not a joint of the file"),
        (["--lock", "knee"], "locked joint 'knee' is not a joint of the file"),
        (["--lock", "arm=x"], "--lock 'arm=x': expected NAME or NAME=VALUE"),
        (["--base", "tip", "--tip", "l1"], "tip link 'l1' is not below the base link 'tip'"),
        (["--passive", "arm=1e4,1", "--lock", "arm"], "passive joint 'arm' is locked"),
    ],
)
def test_robot_command_bad_input(tmp_path, capsys, extra, match):
    path = tmp_path / "mini.urdf"
    path.write_text(mini())
    assert main(["robot", str(path), "--passive", "base=1e4,1", *extra]) == 2
    err = capsys.readouterr().err
    assert match in err and err.count("\n") == 1 and "Traceback" not in err


def test_robot_command_refuses_device(capsys):
    assert main(["robot", "/dev/zero"]) == 2
    err = capsys.readouterr().err
    assert "is not a regular file" in err and err.count("\n") == 1


def test_lock_and_base_in_the_job_description(tmp_path):
    from racjax.cli.map import load_robot

    path = tmp_path / "mini.urdf"
    path.write_text(mini())
    grid = GridSpec(Axis(0.0, 0.1, 2), Axis(0.0, 0.0, 1), Axis(0.0, 0.0, 1), num_angles=2)
    plain = load_robot(str(path), ["base=1e4,1"], "tip")
    assert "robot_reduction" not in job_description(plain, grid, False)
    locked = load_robot(str(path), ["base=1e4,1"], "l1", ["arm=0.5"])
    assert job_description(locked, grid, False)["robot_reduction"] == {
        "base": "",
        "locked": {"arm": 0.5},
    }
    based = load_robot(str(path), ["arm=1e4,1"], "tip", ["base=0.2"], "l1")
    assert job_description(based, grid, False)["robot_reduction"] == {
        "base": "l1",
        "locked": {"base": 0.2},
    }
    # the paper robot's description (and so its maps' fingerprints) is unchanged
    assert "robot_reduction" not in job_description(racjax.paper_robot(), grid, False)


@pytest.mark.parametrize("command", ["map", "simulate"])
def test_map_and_simulate_take_lock_and_base(command):
    from racjax.cli.main import build_parser

    args = build_parser().parse_args(
        [command, "--lock", "neck=0.3", "--lock", "wrist", "--base", "torso", "--out", "o.h5"]
    )
    assert args.lock == ["neck=0.3", "wrist"] and args.base == "torso"


def test_info_names_the_base_and_the_locks():
    from racjax.cli.info import _reduction_lines

    assert _reduction_lines({}) == []  # a plain chain: no line
    (line,) = _reduction_lines({"base": "torso", "locked": {"neck": 0.3, "wrist": 0.0}})
    assert (
        line
        == "reduced    from base link 'torso'; 2 joints locked; at a value: neck=0.3; at 0: wrist"
    )
    # no --base: the chain starts at the URDF root, not at a link named ''
    (line,) = _reduction_lines({"base": "", "locked": {"neck": 0.0}})
    assert line == "reduced    from the URDF root link; 1 joints locked; at 0: neck"


def test_errors_on_the_cli_path_use_option_syntax(tmp_path, capsys):
    """A robot file without a passive joint: the CLI names --passive NAME=KP,KV, the library
    (parse_urdf) the passive= argument."""
    from racjax.cli.main import main
    from racjax.model.urdf import load_urdf

    urdf = Path(__file__).parent / "data" / "arm7_base2.urdf"
    with pytest.raises(ValueError, match=r"passive=\{'waist'"):
        load_urdf(urdf, passive=None)
    assert main(["map", "--robot", str(urdf), "--out", str(tmp_path / "m.h5")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("racjax: error: ") and err.count("\n") == 1
    assert "--passive NAME=KP,KV" in err and "passive={" not in err, err


def test_info_prints_a_prismatic_joint_in_linear_units():
    from racjax.cli.info import _passive_text

    p = {"stiffness": 2e5, "damping": 40.0, "equilibrium": 0.15}
    assert _passive_text("torso_lift_joint", p, True) == (
        "torso_lift_joint (kp 200000 N/m, kv 40 N s/m, rest 0.15 m)"
    )
    assert _passive_text("waist", p, False) == (
        "waist (kp 200000 N m/rad, kv 40 N m s/rad, rest 0.15 rad)"
    )


@pytest.mark.parametrize(
    "argv",
    [
        ["robot", "paper", "--tip", ""],
        ["map", "--tip", "", "--out", "never.h5"],
    ],
)
def test_empty_tip_option_refused(capsys, argv):
    # '' was read as the default 'tip' before
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert (
        err == "racjax: error: argument --tip: an empty link name (name a link of the robot file)\n"
    )


def test_robot_command_reports_a_warning_once_without_source_lines(tmp_path, capsys):
    path = tmp_path / "mini.urdf"
    path.write_text(mini(ixx="0.5"))  # principal moments 0.1, 0.1, 0.5: a + b < c
    assert main(["robot", str(path), "--passive", "base=1e4,1"]) == 0
    out, err = capsys.readouterr()
    assert out.count("warning: link 'l1' has principal moments") == 1
    assert err == ""


def test_cli_warnings_print_as_one_line(monkeypatch, capsys):
    import warnings

    import racjax.cli.robot
    from racjax.cli.main import CliError

    def warn_and_fail(args):
        warnings.warn("first line\nsecond line", UserWarning, stacklevel=1)
        raise CliError("stop")

    before = warnings.showwarning
    monkeypatch.setattr(racjax.cli.robot, "describe", warn_and_fail)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        assert main(["robot", "paper"]) == 2
    err = capsys.readouterr().err
    assert err == "racjax: warning: first line second line\nracjax: error: stop\n"
    assert warnings.showwarning is before  # restored: only the command line prints this way
