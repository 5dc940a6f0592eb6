"""``racjax robot FILE.urdf --tip LINK``: what the loader makes of a URDF file.

Prints the chain (joint, type, axis, limits, passive parameters), each chain body's mass and
the links lumped into it, the total mass on the chain and on the fixed side, the locked
joints with their values, whether a shoulder-elbow (arm-angle) structure was found and if not
why, and which evaluation routes apply: the fused fast kernel, the generic arm-angle route,
the general (numerical IK) arm-angle route, the projected-gradient resolver; and, where an
arm-angle route applies, the shoulder point, the reach (inner and outer radius about it),
``racjax map``'s default box, the fraction of its tips likely reachable and the estimated map
time (:func:`reach_report`). ``--json`` prints the same as one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import warnings

import numpy as np

from .main import CliError, link_name


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "robot",
        help="inspect how a URDF file is read: chain, lumped bodies, locks, routes, reach",
        description="Load a URDF tree as racjax does (the chain of moving joints from --base "
        "to --tip, every other joint locked and its subtree lumped into the chain body it "
        "hangs from) and print what was made of it; where an arm-angle route applies, also "
        "the shoulder point, the reach (m), racjax map's default box, the fraction of its "
        "tips likely reachable and the estimated map time (with the first run's compilation).",
    )
    p.add_argument(
        "file", metavar="FILE", help="URDF or MJCF file, by content ('paper': the paper robot)"
    )
    p.add_argument("--tip", default=None, type=link_name, help="tip link (default 'tip')")
    p.add_argument(
        "--passive",
        action="append",
        default=[],
        metavar="NAME=KP,KV[,REST]",
        help="passive joint: stiffness, damping, rest value (N m/rad, N m s/rad, rad; N/m, "
        "N s/m, m for a prismatic joint); repeatable. Without one the chain is shown "
        "with no passive joint and no routes",
    )
    from .robot_options import add_reduction_arguments

    add_reduction_arguments(p)
    p.add_argument("--json", action="store_true", help="one JSON object instead of text")
    p.set_defaults(func=run)


def _bound(x) -> float | None:
    """A limit for JSON: None when unlimited."""
    return None if math.isinf(float(x)) else float(x)


def _limits(lo: float, hi: float, unit: str) -> str:
    if math.isinf(lo) and math.isinf(hi):
        return "unlimited"
    return f"[{lo:g}, {hi:g}] {unit}"


def describe(args: argparse.Namespace) -> dict:
    """The report as a JSON-able dict (CliError on bad input)."""
    from importlib import resources

    from ..model.load import reduce_robot_file
    from ..model.urdf import paper_config, reduce_urdf
    from .map import load_robot, parse_lock, parse_passive

    tip = args.tip or "tip"
    locked = parse_lock(args.lock)
    passive = parse_passive(args.passive)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            if args.file == "paper":
                cfg = paper_config()
                text = (resources.files("racjax") / "data" / cfg["urdf"]).read_text()
                tip = args.tip or cfg["tip"]
                chain = reduce_urdf(
                    text, tip=tip, locked=locked or None, base=args.base, source=args.file
                )
                declared: dict = {}
            else:  # URDF or MJCF (by content); an MJCF file declares stiff joints passive
                chain, declared = reduce_robot_file(args.file, tip, locked or None, args.base)
        except ValueError as exc:
            raise CliError(str(exc).splitlines()[0]) from None
        robot = None  # loading reads the file again: its warnings are the same, reported once
        if passive or declared:
            robot = load_robot(args.file, args.passive, tip, args.lock, args.base)
    params = robot.passive_parameters() if robot is not None else {}
    joints = []
    for k, name in enumerate(chain.joint_names):
        kind = chain.joint_types[k]
        unit = "m" if kind == "prismatic" else "rad"
        entry = {
            "joint": name,
            "type": kind,
            "axis": [float(a) for a in chain.axis[k]],
            "lower": _bound(chain.lower[k]),
            "upper": _bound(chain.upper[k]),
            "limits": _limits(float(chain.lower[k]), float(chain.upper[k]), unit),
            "body_mass": float(chain.link_mass[k]),
            "lumped": [{"link": ln, "mass": float(m)} for ln, m in chain.lumped[k]],
        }
        if name in params:
            entry["passive"] = params[name]
        joints.append(entry)
    report = {
        "file": args.file,
        "base": chain.base,
        "tip": tip,
        "joints": joints,
        "chain_mass": float(np.sum(chain.link_mass)),
        "dropped_mass": float(chain.dropped_mass),
        "locked": chain.locked,
        "warnings": list(dict.fromkeys(str(w.message) for w in caught)),
    }
    if robot is None:
        report["arm_structure"] = None
        report["kind"] = None
        report["auto_routes"] = None
        report["routes"] = None
        return report
    from ..batch.route import route_of

    route = route_of(robot)  # the route every command takes, and why the others do not apply
    if route.arm_joints is None:
        report["arm_structure"] = {"found": False, "reason": route.analytic_reason}
    else:
        report["arm_structure"] = {
            "found": True,
            "joints": [robot.joint_names[i] for i in route.arm_joints],
        }
    report["kind"] = route.kind.value
    report["auto_routes"] = (
        None
        if route.problem
        else {"map": route.kernel().value, "best_arm_angle": route.kernel(search=True).value}
    )
    n_active = len(robot.active_index)
    analytic, general = route.arm_joints is not None, route.general_arm is not None
    routes = {
        "fast": {"applies": not route.fast_reason, "reason": route.fast_reason or None},
        "generic": {
            "applies": analytic,
            "reason": None if analytic else "no arm-angle IK: " + route.analytic_reason,
        },
        "general": {
            "applies": general,
            "reason": None if general else route.general_reason,
            "ik": route.free_joint_ik() if general else None,
        },
        "projected_gradient": {
            "applies": n_active >= 4,
            "reason": None
            if n_active >= 4
            else f"{n_active} active joints; a redundant 3-D task needs at least 4",
        },
    }
    report["routes"] = routes
    report["reach"] = reach_report(robot)
    return report


def reach_report(robot) -> dict | None:
    """Where the robot's arm reaches and what ``racjax map``'s default box costs (JSON-able;
    None without an arm-angle route). Lengths in m (world frame), times in s.

    Keys: route ("analytic": the closed-form IK's shell; "general": sampled forward
    kinematics, :func:`racjax.maps.spec.sampled_reach`); shoulder_m (3,); inner_radius_m,
    outer_radius_m: the shell of reachable tips about the shoulder; method: how they were
    found; default_box: ``racjax map``'s default grid (x, y, z ranges in m, num_angles, tips,
    evaluations); reachable: the fraction of the box's tips likely reachable (analytic: the
    tips inside the shell, exact without joint limits; general: a NumPy IK test of sampled
    tips, :func:`racjax.maps.spec.sampled_reachable_fraction`, with shell_fraction the tips
    inside the sampled shell, an upper bound); estimate: the map's run time
    (:func:`racjax.maps.job.run_time_estimate`).
    """
    from ..batch.route import route_of
    from ..maps import spec
    from ..maps.job import run_time_estimate

    if spec.arm_angle_ik_problem(robot) is not None:
        return None
    general = route_of(robot).kind.general
    s, r_in, r_out = spec.reach_shell(robot)
    grid = spec.default_grid(robot)
    inside = spec.count_geometrically_reachable(robot, grid)
    if general:
        sampled = spec.sampled_reach(robot)
        method = (
            f"sampled forward kinematics: {sampled.samples} random configurations of the "
            f"active joints over full turns, seed {spec.REACH_SEED}, extremes refined, margin "
            f"{sampled.margin:.3g} m"
        )
        reached, tested = spec.sampled_reachable_fraction(robot, grid)
        reachable = {
            "fraction": reached / tested,
            "method": "sampled tips of the box reached by a position-only IK test, no joint limits",
            "reached": reached,
            "tested": tested,
            "shell_fraction": inside / grid.num_tips,
        }
    else:
        method = "|l2 - l3| .. l2 + l3 of the spherical shoulder and elbow"
        reachable = {
            "fraction": inside / grid.num_tips,
            "method": "tips of the box inside the reach shell, the closed-form IK's reach "
            "without joint limits",
            "reached": inside,
            "tested": grid.num_tips,
            "shell_fraction": inside / grid.num_tips,
        }
    box = grid.as_dict() | {"tips": grid.num_tips, "evaluations": grid.num_evaluations}
    return {
        "general_arm": general,
        "shoulder_m": [float(v) for v in s],
        "inner_radius_m": float(r_in),
        "outer_radius_m": float(r_out),
        "method": method,
        "default_box": box,
        "reachable": reachable,
        "estimate": run_time_estimate(robot, grid),
    }


def _reach_text(reach: dict) -> list[str]:
    s = ", ".join(f"{v:.4g}" for v in reach["shoulder_m"])
    box = reach["default_box"]
    ranges = ", ".join(f"{a} {box[a]['start']:.4g}..{box[a]['stop']:.4g}" for a in "xyz")
    points = " x ".join(str(box[a]["num"]) for a in "xyz")
    ok = reach["reachable"]
    lines = [
        f"shoulder point: ({s}) m",
        f"reach: {reach['inner_radius_m']:.4g} to {reach['outer_radius_m']:.4g} m from the "
        f"shoulder point ({reach['method']})",
        f"default map box: {ranges} m; {points} = {box['tips']} tips x "
        f"{box['num_angles']} arm angles = {box['evaluations']} evaluations",
        f"  likely reachable: {100 * ok['fraction']:.1f} % of its tips ({ok['reached']} of "
        f"{ok['tested']} {ok['method']}",
    ]
    if reach["general_arm"]:
        lines[-1] += f"; {100 * ok['shell_fraction']:.1f} % lie inside the reach shell"
    lines[-1] += ")"
    lines.append(f"  estimated map time: {reach['estimate']['text']}")
    return lines


def _text(report: dict) -> str:
    lines = []
    n = len(report["joints"])
    passive = [j["joint"] for j in report["joints"] if "passive" in j]
    lines.append(
        f"{report['file']}: chain from {report['base']!r} to {report['tip']!r}: {n} joints, "
        f"{len(passive)} passive"
    )
    width = max(len(j["joint"]) for j in report["joints"])
    for j in report["joints"]:
        axis = " ".join(f"{a:+.3f}" for a in j["axis"])
        line = f"  {j['joint']:<{width}}  {j['type']:<10}  axis ({axis})  {j['limits']}"
        if "passive" in j:
            p = j["passive"]
            lin = j["type"] == "prismatic"
            units = ("N/m", "N s/m", "m") if lin else ("N m/rad", "N m s/rad", "rad")
            line += (
                f"  passive: k_p {p['stiffness']:g} {units[0]}, k_v {p['damping']:g} "
                f"{units[1]}, rest {p['equilibrium']:g} {units[2]}"
            )
        lines.append(line)
    lines.append("bodies (mass moved by each joint, kg, with the links lumped into it):")
    for j in report["joints"]:
        lumped = [f"{x['link']} {x['mass']:.4g}" for x in j["lumped"] if x["mass"] > 0]
        massless = [x["link"] for x in j["lumped"] if x["mass"] == 0]
        extra = ("; lumped: " + ", ".join(lumped)) if lumped else ""
        if massless:
            extra += f"; massless: {', '.join(massless)}"
        lines.append(f"  {j['joint']:<{width}}  {j['body_mass']:9.4f}{extra}")
    lines.append(
        f"total: {report['chain_mass']:.4f} kg moved by the chain; "
        f"{report['dropped_mass']:.4f} kg on the fixed side (not modelled)"
    )
    locked = report["locked"]
    if locked:
        set_ = [f"{k}={v:g}" for k, v in locked.items() if v != 0.0]
        zero = [k for k, v in locked.items() if v == 0.0]
        lines.append(f"locked: {len(locked)} joints")
        if set_:
            lines.append(f"  at a value: {', '.join(set_)}")
        if zero:
            lines.append(f"  at 0: {', '.join(zero)}")
    else:
        lines.append("locked: none")
    for w in report["warnings"]:
        lines.append(f"warning: {w}")
    arm = report["arm_structure"]
    if arm is None:
        lines.append("no --passive joint given: arm structure and routes need one")
        return "\n".join(lines)
    if arm["found"]:
        lines.append(
            f"arm-angle structure: shoulder {', '.join(arm['joints'][:3])}, "
            f"elbow {arm['joints'][3]}"
        )
    else:
        lines.append(f"arm-angle structure: none ({arm['reason']})")
    lines.append(f"arm kind: {report['kind']}")
    if report["auto_routes"]:
        from ..batch.route import Kernel

        grid, search = (Kernel(report["auto_routes"][k]) for k in ("map", "best_arm_angle"))
        lines.append(
            f"  maps take the {grid.description} route, best_arm_angle (and --refine) the "
            f"{search.description} route"
        )
    names = {
        "fast": "fast kernel",
        "generic": "generic arm-angle",
        "general": "general arm-angle (numerical IK)",
        "projected_gradient": "projected-gradient",
    }
    for key, route in report["routes"].items():
        state = "yes" if route["applies"] else f"no ({route['reason']})"
        lines.append(f"route {names[key]}: {state}")
        if route.get("ik"):
            lines.append(f"  IK: {route['ik']}")
    if report.get("reach"):
        lines.extend(_reach_text(report["reach"]))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    report = describe(args)
    if args.json:
        print(json.dumps(report, indent=1, allow_nan=False))
    else:
        print(_text(report))
    return 0
