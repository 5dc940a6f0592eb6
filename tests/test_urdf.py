"""URDF loader: every refusal raises a ValueError that names the offending element.

The tree reading and reduction (locks, lumping, base, mimic, prismatic) against Pinocchio:
tests/test_robots.py; file hardening: tests/test_robot_files.py.
"""

import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import racjax

INERTIAL = """<inertial><origin xyz="0 0 0.1" rpy="0 0 0"/><mass value="{m}"/>
      <inertia ixx="{i}" ixy="0" ixz="0" iyy="{i}" iyz="0" izz="{i}"/></inertial>"""

BASE = """<?xml version="1.0"?>
<robot name="mini">
  <link name="world"/>
  <joint name="base" type="continuous">
    <parent link="world"/><child link="l1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
  </joint>
  <link name="l1">L1_INERTIAL</link>
  <joint name="shoulder" type="revolute">
    <parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  <link name="l2">L2_INERTIAL</link>
  <joint name="tip_joint" type="fixed">
    <parent link="l2"/><child link="tip"/><origin xyz="0 0 0.4"/>
  </joint>
  <link name="tip"/>
</robot>
"""
PASSIVE = {"base": (1.0e4, 1.0)}


def urdf(**replace):
    text = BASE.replace("L1_INERTIAL", INERTIAL.format(m=5.0, i=0.1))
    text = text.replace("L2_INERTIAL", INERTIAL.format(m=2.0, i=0.02))
    for old, new in replace.items():
        old = old.replace("__", " ")
        assert old in text, old
        text = text.replace(old, new)
    return text


def parse(text, **kw):
    kw.setdefault("passive", PASSIVE)
    kw.setdefault("arm", None)
    return racjax.parse_urdf(text, **kw)


def refused(text, match, **kw):
    with pytest.raises(ValueError, match=match):
        parse(text, **kw)


def test_minimal_chain_loads():
    robot = parse(urdf())
    assert robot.joint_names == ("base", "shoulder")
    assert robot.passive_index == (0,) and robot.active_index == (1,)
    np.testing.assert_allclose(robot.tip_xyz, [0, 0, 0.4])
    np.testing.assert_allclose(robot.lower, [-np.inf, -1.0])
    np.testing.assert_allclose(robot.upper, [np.inf, 1.0])
    assert robot.link_mass.dtype == jnp.float64


def test_passive_as_mapping_with_equilibrium():
    robot = parse(urdf(), passive={"base": {"stiffness": 2e4, "damping": 3.0, "equilibrium": 0.1}})
    np.testing.assert_allclose(robot.stiffness, [2e4])
    np.testing.assert_allclose(robot.damping, [3.0])
    np.testing.assert_allclose(robot.rest_configuration(), [0.1, 0.0])


def test_fixed_link_mass_folded_into_moving_link():
    text = urdf(
        **{'<link name="tip"/>': f'<link name="tip">{INERTIAL.format(m=1.0, i=0.01)}</link>'}
    )
    robot = parse(text)
    np.testing.assert_allclose(robot.link_mass, [5.0, 3.0])
    np.testing.assert_allclose(robot.link_com[1], [0, 0, (2.0 * 0.1 + 1.0 * 0.5) / 3.0])


def test_malformed_xml():
    refused(urdf()[:-20], r"mini_file: malformed XML", source="mini_file")


def test_root_not_robot():
    refused("<model/>", r"root element is <model>")


def test_unknown_joint_type():
    refused(
        urdf(**{'"shoulder"__type="revolute"': '"shoulder" type="ball"'}),
        r"joint 'shoulder' has type 'ball'",
    )


@pytest.mark.parametrize("jtype", ["floating", "planar"])
def test_floating_or_planar_on_chain(jtype):
    refused(
        urdf(**{'"shoulder"__type="revolute"': f'"shoulder" type="{jtype}"'}),
        rf"joint 'shoulder' on the chain from 'world' to 'tip' is {jtype}",
    )


def test_prismatic_on_chain_loads():
    robot = parse(urdf(**{'"shoulder"__type="revolute"': '"shoulder" type="prismatic"'}))
    assert robot.joint_types == ("continuous", "prismatic")
    assert robot.prismatic == (False, True)


def test_branch_lumped_into_the_body_it_hangs_from():
    side = INERTIAL.format(m=1.5, i=0.01)
    extra = f"""<joint name="branch" type="revolute"><parent link="l1"/><child link="side"/>
  <origin xyz="0.1 0 0"/><axis xyz="0 0 1"/></joint>
  <link name="side">{side}</link>
</robot>"""
    robot = parse(urdf(**{"</robot>": extra}))
    assert robot.joint_names == ("base", "shoulder")
    assert robot.locked_joints == (("branch", 0.0),)
    np.testing.assert_allclose(robot.link_mass, [6.5, 2.0])
    np.testing.assert_allclose(robot.link_com[0], [1.5 * 0.1 / 6.5, 0, 0.1])


def test_two_roots():
    refused(urdf(**{"</robot>": '<link name="orphan"/></robot>'}), r"one root link.*orphan")


def test_cycle():
    extra = """<joint name="loop" type="fixed"><parent link="tip"/><child link="world"/></joint>
</robot>"""
    refused(urdf(**{"</robot>": extra}), r"no root link \(the joints form a cycle\)")


def test_two_parents():
    extra = """<link name="w2"/><joint name="again" type="fixed">
  <parent link="w2"/><child link="l2"/></joint></robot>"""
    refused(urdf(**{"</robot>": extra}), r"link 'l2' has two parent joints \('shoulder', 'again'\)")


def test_duplicate_link():
    refused(
        urdf(**{'<link name="tip"/>': '<link name="tip"/><link name="tip"/>'}),
        r"link 'tip' is defined twice",
    )


def test_duplicate_joint():
    extra = """<joint name="shoulder" type="fixed"><parent link="tip"/><child link="t2"/></joint>
  <link name="t2"/></robot>"""
    refused(urdf(**{"</robot>": extra}), r"joint 'shoulder' is defined twice")


def test_mimic_joint_on_chain():
    refused(
        urdf(**{'<axis xyz="0 1 0"/>': '<axis xyz="0 1 0"/><mimic joint="base"/>'}),
        r"joint 'shoulder' on the chain mimics joint 'base'",
    )


def test_joint_names_unknown_link():
    refused(
        urdf(**{'<child link="l2"/>': '<child link="nowhere"/>'}),
        r"joint 'shoulder' names unknown child link 'nowhere'",
    )


def test_joint_without_child():
    refused(urdf(**{'<child link="l2"/>': ""}), r"joint 'shoulder' lacks <parent> or <child>")


def test_moving_link_without_inertial_is_massless():
    # the tip link (lumped into the shoulder's body) keeps the mass matrix regular
    tip = '<link name="tip"><inertial><mass value="0.5"/></inertial></link>'
    robot = parse(urdf(**{INERTIAL.format(m=2.0, i=0.02): "", '<link name="tip"/>': tip}))
    np.testing.assert_allclose(robot.link_mass, [5.0, 0.5])
    np.testing.assert_allclose(robot.link_com[1], [0, 0, 0.4])
    np.testing.assert_allclose(robot.link_inertia[1], np.zeros((3, 3)))


def test_inertial_without_inertia_is_a_point_mass():
    # Pinocchio's reading: the mass at the <inertial> origin, no rotational inertia
    point = '<inertial><origin xyz="0 0 0.2"/><mass value="2.0"/></inertial>'
    robot = parse(urdf(**{INERTIAL.format(m=2.0, i=0.02): point}))
    np.testing.assert_allclose(robot.link_mass, [5.0, 2.0])
    np.testing.assert_allclose(robot.link_com[1], [0, 0, 0.2])
    np.testing.assert_allclose(robot.link_inertia[1], np.zeros((3, 3)))


def test_negative_mass():
    refused(
        urdf(**{'<mass value="2.0"/>': '<mass value="-2.0"/>'}),
        r"link 'l2' <inertial> has negative mass",
    )


def test_zero_mass_with_inertia_read_as_written():
    robot = parse(urdf(**{'<mass value="2.0"/>': '<mass value="0"/>'}))
    np.testing.assert_allclose(robot.link_mass, [5.0, 0.0])
    np.testing.assert_allclose(robot.link_inertia[1], 0.02 * np.eye(3))


def test_zero_mass_zero_inertia_link_accepted_when_another_carries_the_body():
    tip = f'<link name="tip">{INERTIAL.format(m=1.0, i=0.01)}</link>'
    text = urdf(**{INERTIAL.format(m=2.0, i=0.02): INERTIAL.format(m=0, i=0)})
    np.testing.assert_allclose(parse(text.replace('<link name="tip"/>', tip)).link_mass, [5, 1])


def test_inertia_violates_triangle_inequality_warns():
    bad = '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.05"/>'
    text = urdf(**{'<inertia ixx="0.02" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/>': bad})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parse(text)
    # one warning, naming the link (the body made of it alone says nothing more)
    assert [str(w.message).split(" has ")[0] for w in caught] == ["link 'l2'"]
    assert "violate the triangle inequality" in str(caught[0].message)


def test_inertia_not_positive_semidefinite():
    bad = '<inertia ixx="0.02" ixy="0.05" ixz="0" iyy="0.02" iyz="0" izz="0.02"/>'
    refused(
        urdf(**{'<inertia ixx="0.02" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/>': bad}),
        r"link 'l2' has a non-physical inertia: principal moments \[-0.03",
    )


def test_physical_file_loads_without_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parse(urdf())


def test_inertia_missing_component():
    refused(urdf(**{'iyz="0" izz="0.02"': 'iyz="0"'}), r"link 'l2' <inertial> <inertia> lacks izz")


def test_inertial_without_mass():
    refused(urdf(**{'<mass value="2.0"/>': ""}), r"link 'l2' <inertial> has no <mass")


def test_unparsable_number():
    refused(
        urdf(**{'<origin xyz="0 0 0.3"': '<origin xyz="0 zero 0.3"'}),
        r"joint 'shoulder' <origin xyz>: 'zero' in '0 zero 0.3' is not a number",
    )
    refused(
        urdf(**{'<origin xyz="0 0 0.3"': '<origin xyz="0 0.3"'}),
        r"joint 'shoulder' <origin xyz>: expected 3 numbers, got 2 in '0 0.3'",
    )


def test_zero_axis():
    refused(
        urdf(**{'<axis xyz="0 1 0"/>': '<axis xyz="0 0 0"/>'}), r"joint 'shoulder' has a zero axis"
    )


def test_limit_lower_above_upper():
    refused(
        urdf(**{'lower="-1" upper="1"': 'lower="1" upper="-1"'}),
        r"joint 'shoulder' has limit lower 1.0 > upper -1.0",
    )


def test_unknown_tip():
    refused(urdf(), r"tip link 'hand' is not a link of the file", tip="hand")


def test_joints_beyond_tip_are_locked_and_lumped():
    robot = parse(urdf(), tip="l1")
    assert robot.joint_names == ("base",) and robot.locked_joints == (("shoulder", 0.0),)
    np.testing.assert_allclose(robot.link_mass, [7.0])


def test_tip_not_below_base():
    refused(urdf(), r"tip link 'l1' is not below the base link 'l2'", tip="l1", base="l2")


def test_no_moving_joint():
    text = urdf(
        **{
            '"base"__type="continuous"': '"base" type="fixed"',
            '"shoulder"__type="revolute"': '"shoulder" type="fixed"',
        }
    )
    refused(text, r"no moving \(revolute, continuous, prismatic\) joint between 'world' and 'tip'")


@pytest.mark.parametrize(
    "passive, match",
    [
        (None, r"passive: at least one passive"),
        ({}, r"passive: at least one passive"),
        ({"elbow": (1e4, 1.0)}, r"passive joint 'elbow' is not a joint of the file"),
        ({"base": (1e4,)}, r"passive joint 'base': expected \(stiffness, damping"),
        ({"base": (0.0, 1.0)}, r"passive joint 'base': stiffness must be > 0"),
        ({"base": (-5.0, 1.0)}, r"passive joint 'base': stiffness must be > 0"),
        ({"base": (1e4, -1.0)}, r"passive joint 'base': damping must be >= 0"),
        ({"base": (1e4, 1.0, float("nan"))}, r"passive joint 'base': equilibrium must be finite"),
        ({"base": {"damping": 1.0}}, r"passive joint 'base': stiffness is required"),
        ({"base": {"stiffnes": 1e4}}, r"passive joint 'base': unknown key\(s\) \['stiffnes'\]"),
        ({"base": 3e4}, r"passive joint 'base': expected \(stiffness, damping"),
        (
            {"base": ("stiff", 1.0)},
            r"passive joint 'base': stiffness, damping and equilibrium must",
        ),
    ],
)
def test_bad_passive(passive, match):
    refused(urdf(), match, passive=passive)


def test_unreadable_file(tmp_path):
    with pytest.raises(ValueError, match=r"cannot read robot file '.*missing.urdf'"):
        racjax.load_urdf(tmp_path / "missing.urdf", passive=PASSIVE)
    binary = tmp_path / "binary.urdf"
    binary.write_bytes(b"\xff\xfe\x00<robot>")
    with pytest.raises(ValueError, match=r"robot file '.*binary.urdf' is not UTF-8"):
        racjax.load_urdf(binary, passive=PASSIVE)


def test_load_urdf_file(tmp_path):
    path = tmp_path / "mini.urdf"
    path.write_text(urdf())
    robot = racjax.load_urdf(path, passive=PASSIVE, arm=None)
    assert robot.joint_names == ("base", "shoulder") and robot.urdf == urdf()


def test_arm_detected_on_paper_robot(paper):
    assert paper.arm_joints == (1, 2, 3, 4)


def test_declared_arm(paper):
    names = ("shoulder_x", "shoulder_y", "shoulder_rot", "elbow")
    robot = racjax.parse_urdf(paper.urdf, passive={"waist": (3e4, 2.0)}, arm=names)
    assert robot.arm_joints == (1, 2, 3, 4)


@pytest.mark.parametrize(
    "arm, match",
    [
        ("everything", r"arm must be 'auto', None or four joint names, got 'everything'"),
        (("shoulder_x", "shoulder_y", "elbow"), r"arm must name four joints"),
        (("shoulder_x", "shoulder_y", "shoulder_rot", "wrist"), r"unknown: \['wrist'\]"),
        (
            ("shoulder_y", "shoulder_x", "shoulder_rot", "elbow"),
            r"declared arm joints .* differ from the chain's shoulder-elbow joints",
        ),
    ],
)
def test_declared_arm_invalid(paper, arm, match):
    with pytest.raises(ValueError, match=match):
        racjax.parse_urdf(paper.urdf, passive={"waist": (3e4, 2.0)}, arm=arm)


def test_declared_arm_on_chain_without_shoulder(arm7):
    with pytest.raises(
        ValueError,
        match=r"declared arm joints .* do not form a spherical "
        r"shoulder and an elbow: the chain has 7 active",
    ):
        racjax.parse_urdf(
            arm7.urdf,
            passive={"waist": (3e4, 2.0), "tilt": (5e4, 3.0)},
            arm=("j1", "j2", "j3", "j4"),
        )
    assert arm7.arm_joints == ()


def test_passive_joint_off_the_chain():
    extra = """<joint name="branch" type="revolute"><parent link="l1"/><child link="side"/>
  <axis xyz="0 0 1"/></joint><link name="side"/></robot>"""
    refused(
        urdf(**{"</robot>": extra}),
        r"passive joint 'branch' is not on the chain from 'world' to 'tip'",
        passive={"branch": (1e4, 1.0)},
    )
    refused(
        urdf(),
        r"passive joint 'shoulder' is locked on the chain",
        locked=["shoulder"],
        passive={"shoulder": (1e4, 1.0)},
    )


def test_floating_and_mimic_joints_off_the_chain_are_locked():
    # a floating branch (identity) and a mimic branch at multiplier * master + offset, with
    # its master locked at 0.5 rad: the side mass sits at Rz(2 * 0.5 + 0.1) (0.2, 0, 0)
    side = INERTIAL.format(m=1.0, i=0.0).replace('xyz="0 0 0.1"', 'xyz="0.2 0 0"')
    extra = f"""<joint name="free" type="floating"><parent link="l1"/><child link="f"/>
  <origin xyz="0 0.1 0"/></joint><link name="f">{INERTIAL.format(m=1.0, i=0.0)}</link>
  <joint name="master" type="revolute"><parent link="l1"/><child link="m"/>
  <axis xyz="0 0 1"/></joint><link name="m"/>
  <joint name="slave" type="revolute"><parent link="l1"/><child link="s"/>
  <axis xyz="0 0 1"/><mimic joint="master" multiplier="2" offset="0.1"/></joint>
  <link name="s">{side}</link></robot>"""
    robot = parse(urdf(**{"</robot>": extra}), locked={"master": 0.5})
    assert robot.joint_names == ("base", "shoulder")
    assert dict(robot.locked_joints) == {"free": 0.0, "master": 0.5, "slave": 1.1}
    a = 1.1
    com = (
        5.0 * np.array([0, 0, 0.1])
        + np.array([0, 0.1, 0.1])
        + 0.2 * np.array([np.cos(a), np.sin(a), 0])
    ) / 7.0
    np.testing.assert_allclose(robot.link_mass, [7.0, 2.0])
    np.testing.assert_allclose(robot.link_com[0], com, rtol=1e-14, atol=1e-15)


# -- numbers, masses and inertias (issue 21) ---------------------------------------------------
L2_INERTIAL = INERTIAL.format(m=2.0, i=0.02)


@pytest.mark.parametrize(
    "old, new, match",
    [  # Python's float() reads the first three as 10, 3 and 1
        ('<mass value="2.0"/>', '<mass value="1_0"/>', r"<inertial> <mass value>: '1_0' in '1_0'"),
        ('<mass value="2.0"/>', '<mass value="٣"/>', r"<inertial> <mass value>: '٣'"),
        ('lower="-1" upper="1"', 'lower="-1" upper="１"', r"joint 'shoulder' <limit upper>: '１'"),
        ('ixx="0.02" ixy="0"', 'ixx="0.02" ixy="0x0"', r"l2' <inertial> <inertia ixy>: '0x0'"),
        ('0.3" rpy="0 0 0"', '0.3" rpy="0 0 inf"', r"joint 'shoulder' <origin rpy>: 'inf'"),
        ('<axis xyz="0 1 0"/>', '<axis xyz="0 1e 0"/>', r"joint 'shoulder' <axis xyz>: '1e'"),
        (
            '<axis xyz="0 1 0"/>',
            '<axis xyz="0 1 0"/><mimic joint="base" multiplier="2,0"/>',
            r"joint 'shoulder' <mimic multiplier>: '2,0'",
        ),
        (
            L2_INERTIAL,
            L2_INERTIAL.replace('xyz="0 0 0.1"', 'xyz="0 0 .1.1"'),
            r"link 'l2' <inertial> <origin xyz>: '.1.1' in '0 0 .1.1'",
        ),
    ],
)
def test_malformed_numbers_name_the_element_and_attribute(old, new, match):
    with pytest.raises(ValueError, match=match + r".* is not a number \(URDF numbers are XML"):
        parse(urdf(**{old: new}))


def pin_mass_matrices(text, count=4, seed=0):
    """Pinocchio's joint-space mass matrices of the URDF text at random configurations."""
    pin = pytest.importorskip("pinocchio")
    model = pin.buildModelFromXML(text)
    data = model.createData()
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        q = pin.integrate(model, pin.neutral(model), rng.uniform(-1.0, 1.0, model.nv))
        M = pin.crba(model, data, q)
        out.append(np.triu(M) + np.triu(M, 1).T)
    return out


MASSLESS = INERTIAL.format(m=0, i=0)
NO_INERTIA = '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>'  # as urdfdom wants
POINT_ON_AXIS = f'<inertial><origin xyz="0 0.3 0"/><mass value="2"/>{NO_INERTIA}</inertial>'
POINT_OFF_AXIS = POINT_ON_AXIS.replace('xyz="0 0.3 0"', 'xyz="0 0.3 0.1"')


@pytest.mark.parametrize(
    "replace, match",
    [
        (  # every body massless: the file, every measure NaN
            {INERTIAL.format(m=5.0, i=0.1): MASSLESS, L2_INERTIAL: MASSLESS},
            r"chain joint 'base' moves no mass and no inertia \(links l1, l2\)",
        ),
        ({L2_INERTIAL: ""}, r"chain joint 'shoulder' moves no mass and no inertia \(links l2\)"),
        (
            {
                '"shoulder"__type="revolute"': '"shoulder" type="prismatic"',
                '<mass value="2.0"/>': '<mass value="0"/>',
            },
            r"chain joint 'shoulder' is prismatic and moves no mass",
        ),
        ({L2_INERTIAL: POINT_ON_AXIS}, r"chain joint 'shoulder' moves no inertia about its axis"),
        ({L2_INERTIAL: POINT_OFF_AXIS}, None),
        ({'<mass value="2.0"/>': '<mass value="0"/>'}, None),  # inertia alone suffices
    ],
)
def test_chain_with_a_singular_mass_matrix_refused(replace, match):
    text = urdf(**replace)
    # oracle: Pinocchio's mass matrix of the same file is singular at every configuration
    # exactly for the refused files (only 'base' and 'shoulder' move: M is 2 x 2)
    smallest = min(
        np.linalg.eigvalsh(M)[0] / max(1.0, np.abs(M).max()) for M in pin_mass_matrices(text)
    )
    if match is None:
        assert smallest > 1e-6
        parse(text)
    else:
        assert smallest < 1e-14
        refused(text, match + r".*: the mass matrix is singular at every configuration")


HAND = """<joint name="wrist" type="fixed"><parent link="l2"/><child link="hand"/>
  <origin xyz="0 0 0.3"/></joint>
  <link name="hand"><inertial><origin xyz="0 0 0.05"/><mass value="1"/>
    <inertia ixx="0.02" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="IZZ"/></inertial></link></robot>"""


def test_negative_inertia_of_a_lumped_link_refused():
    # lumped into the shoulder's body, whose composite inertia is positive definite (it was
    # accepted, at most with a triangle-inequality warning): the link itself is not physical
    text = urdf(**{"</robot>": HAND.replace("IZZ", "-0.001")})
    refused(text, r"^link 'hand' has a non-physical inertia: principal moments \[-0.001")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parse(urdf(**{"</robot>": HAND.replace("IZZ", "0.001")}))


def test_links_on_the_fixed_side_are_not_checked():
    # the root never moves, so its inertial is not part of the model (it is dropped, not lumped):
    # a bad one there does not stop the chain from loading (real files have such links, e.g.
    # TIAGo's base antennas)
    bad = INERTIAL.format(m=1.0, i=0.02).replace('ixy="0"', 'ixy="0.05"')
    robot = parse(urdf(**{'<link name="world"/>': f'<link name="world">{bad}</link>'}))
    np.testing.assert_allclose(robot.link_mass, [5.0, 2.0])


def test_empty_tip_refused():
    refused(urdf(), r"^tip link: the name is empty", tip="")
    refused(urdf(), r"^base link: the name is empty", base="")
