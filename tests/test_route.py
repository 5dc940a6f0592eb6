"""The evaluation route decided once per robot (racjax.batch.route).

Checks: the arm kind of the paper arm, a heavy-gimbal variant, a 7-joint chain, TALOS with and
without its intersecting shoulder pair and the paper arm with another elbow declared agree
with the structure checks they are made of (each tested on its own elsewhere); the ``method=``
options map to the kernels and say why where they do not apply; the Route is immutable and
cached per robot object only; no module outside the route module dispatches on route names.
"""

import ast
import dataclasses
import gc
from pathlib import Path

import pytest
from test_decomposed_ik import ROBOTS, TALOS, load, needs_data

import racjax
from racjax.batch.fast_kernel import fast_path_reason
from racjax.batch.route import METHODS, ArmKind, Kernel, decide_route, route_of
from racjax.ik.free_joint import find_decomposition
from racjax.model.structure import find_arm_structure, find_general_arm


def test_paper_arm_takes_the_fused_kernel_and_has_every_general_route(paper):
    r = route_of(paper)
    assert r.kind is ArmKind.ANALYTIC_FAST and r.kind.analytic and not r.kind.general
    assert r.arm_joints == find_arm_structure(paper).value == paper.arm_joints
    assert r.general_arm == find_general_arm(paper).value
    assert r.decomposition == find_decomposition(paper).value is not None
    assert (r.analytic_reason, r.fast_reason, r.general_reason, r.free_joint_reason) == ("",) * 4
    assert r.problem is None and r.kind.family == "analytic"
    assert r.kernel() is r.analytic_kernel is Kernel.FAST
    assert r.kernel("generic") is Kernel.GENERIC
    # the general route on an analytic arm: multi-start for grids, free-joint for searches
    assert r.kernel("general") is Kernel.MULTISTART
    assert r.kernel("general", search=True) is Kernel.FREE_JOINT
    assert r.kernel("free-joint") is r.kernel("free-joint", search=True) is Kernel.FREE_JOINT
    assert r.kernel("general-multistart", search=True) is Kernel.MULTISTART
    assert r.free_joint_ik().startswith("closed-form free-joint IK: 'shoulder_x' free")
    with pytest.raises(ValueError, match="method must be one of"):
        r.kernel("quick")
    assert set(METHODS) == {
        "auto",
        "fast",
        "generic",
        "general",
        "free-joint",
        "general-multistart",
    }


def test_a_massive_gimbal_link_leaves_the_generic_kernel(paper):
    heavy = paper.replace(link_mass=paper.link_mass.at[paper.arm_joints[0]].set(0.5))
    r = route_of(heavy)
    assert r.kind is ArmKind.ANALYTIC and r.fast_reason == fast_path_reason(heavy)
    assert "gimbal" in r.fast_reason
    assert r.kernel() is r.analytic_kernel is Kernel.GENERIC
    with pytest.raises(ValueError, match=r"method='fast' does not apply to robot .*gimbal"):
        r.kernel("fast")
    assert route_of(paper).kind is ArmKind.ANALYTIC_FAST  # the original keeps its own route


def test_a_chain_without_arm_angle_ik_says_why(arm7):
    r = route_of(arm7)
    assert r.kind is ArmKind.NONE and r.kind.family == "none"
    assert r.arm_joints is r.general_arm is r.decomposition is r.analytic_kernel is None
    assert r.analytic_reason == find_arm_structure(arm7).reason
    assert r.general_reason == find_general_arm(arm7).reason
    assert "7 active joints" in r.problem and "no general four-joint arm either" in r.problem
    for method in ("auto", "general", "free-joint", "general-multistart"):
        with pytest.raises(ValueError, match="arm-angle IK"):
            r.kernel(method, search=True)
    for method in ("fast", "generic"):
        with pytest.raises(ValueError, match=f"method='{method}' needs them"):
            r.kernel(method)


@needs_data
def test_general_arms_with_and_without_the_free_joint_decomposition():
    talos = load("talos")
    r = route_of(talos)
    assert r.kind is ArmKind.FREE_JOINT and r.kind.general and r.kind.family == "general"
    assert r.arm_joints is None and r.analytic_reason == find_arm_structure(talos).reason
    names = [talos.joint_names[i] for i in r.general_arm.active]
    assert names == [f"arm_left_{k}_joint" for k in (1, 2, 3, 4)]
    assert talos.joint_names[r.general_arm.elbow] == "arm_left_4_joint"
    assert talos.joint_names[r.decomposition.free] == "arm_left_1_joint"
    assert r.kernel() is Kernel.MULTISTART  # maps: the multi-start route unless asked
    assert r.kernel(search=True) is Kernel.FREE_JOINT  # best_arm_angle: the free-joint route
    with pytest.raises(ValueError, match=r"method='fast'.*needs them; use 'auto' or 'general'"):
        r.kernel("fast")
    # no intersecting pair: TALOS with arm_left_3 locked and the wrist's first joint active
    file, tip, passive, _ = TALOS
    offset = racjax.load_urdf(
        ROBOTS / file,
        tip=tip,
        passive=passive,
        locked={"arm_left_3_joint": 0.2, "arm_left_6_joint": -0.3, "arm_left_7_joint": 0.2},
    )
    r = route_of(offset)
    assert r.kind is ArmKind.MULTISTART and r.decomposition is None
    assert r.free_joint_reason == find_decomposition(offset).reason
    assert "do not intersect" in r.free_joint_reason
    assert r.kernel(search=True) is r.kernel("general", search=True) is Kernel.MULTISTART
    with pytest.raises(ValueError, match=r"method='free-joint' does not apply.*do not intersect"):
        r.kernel("free-joint")
    assert r.free_joint_ik().startswith("multi-start numerical IK")


def test_a_declared_elbow_other_than_the_analytic_one_leaves_the_analytic_route(paper):
    """Its arm angle is the general arm's; on the paper arm that elbow point (a shoulder
    joint's origin) is the shoulder point itself, so no arm-angle IK is left for ``auto``."""
    other = paper.replace(elbow_joint="shoulder_rot")
    r = route_of(other)
    assert r.arm_joints == paper.arm_joints and "'shoulder_rot'" in r.analytic_reason
    assert r.general_reason == find_general_arm(other).reason
    assert "zero upper arm" in r.general_reason and r.kind is ArmKind.NONE
    with pytest.raises(ValueError, match=r"no general four-joint arm either: .*zero upper arm"):
        r.kernel()
    assert r.kernel("generic") is Kernel.GENERIC  # still there when asked for
    same = paper.replace(elbow_joint="elbow")  # the analytic arm's own elbow: nothing changes
    assert route_of(same).kind is ArmKind.ANALYTIC_FAST


def test_the_route_is_immutable_and_cached_per_robot_object(paper):
    r = route_of(paper)
    assert route_of(paper) is r and hash(r) == hash(decide_route(paper))
    assert decide_route(paper) == r and decide_route(paper) is not r
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.kind = ArmKind.NONE  # type: ignore[misc]
    from racjax.batch import route as module

    copy = paper.replace()
    assert route_of(copy) == r
    key = id(copy)
    assert key in module._ROUTES
    del copy
    gc.collect()
    assert key not in module._ROUTES  # forgotten with its robot


#: the names of the routes (Kernel values and user-facing method names)
ROUTE_NAMES = {
    "fast",
    "generic",
    "general",
    "free-joint",
    "general-multistart",
    "general-in-limits",
}


def route_comparisons(source: str) -> list[int]:
    """Lines comparing something with a route name (``x == "fast"``, ``x in ("general", ...)``)."""
    lines = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Compare):
            for c in [node.left, *node.comparators]:
                values = c.elts if isinstance(c, (ast.Tuple, ast.List, ast.Set)) else [c]
                if any(isinstance(v, ast.Constant) and v.value in ROUTE_NAMES for v in values):
                    lines.append(node.lineno)
    return lines


#: user-facing options parsed outside Route.kernel, per module: optimal_measure_grad's
#: ``route=`` ("fast" refused on general arms, whose own IK is differentiated)
OPTION_PARSING = {"design.py": 1}


def test_no_module_but_the_route_module_dispatches_on_route_names():
    package = Path(racjax.__file__).parent
    assert route_comparisons('if route == "general":\n    pass\n') == [1]
    assert route_comparisons('if m in ("a", "fast"):\n    pass\n') == [1]
    hits = {
        rel: lines
        for path in sorted(package.rglob("*.py"))
        if (rel := path.relative_to(package).as_posix()) != "batch/route.py"
        if (lines := route_comparisons(path.read_text()))
    }
    too_many = {rel: n for rel, n in hits.items() if len(n) > OPTION_PARSING.get(rel, 0)}
    assert not too_many, too_many


def test_structure_checks_return_what_they_found_or_why_not(paper, arm7):
    found, none = find_general_arm(paper), find_general_arm(arm7)
    assert found and found.reason == "" and found.get("unused") == found.value
    active, elbow = found.value
    assert active == paper.active_index and elbow == paper.arm_joints[3]
    assert not none and none.value is None
    with pytest.raises(ValueError, match=r"^arm7: the chain has 7 active joints"):
        none.get("arm7")
    with pytest.raises(TypeError):
        _a, _b = none  # not a tuple: a reason cannot be unpacked as joints by mistake
