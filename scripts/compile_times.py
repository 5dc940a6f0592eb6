#!/usr/bin/env python
"""First-run JIT compilation of ``racjax map``'s tile kernel, per route (the figures of
``racjax.maps.job.COMPILE_SECONDS`` that ``racjax robot`` and ``racjax map`` quote).

Each route runs in a fresh subprocess with the persistent compilation cache off
(``RACJAX_JAX_CACHE=off``): :func:`racjax.maps.runner.map_workspace` on one tip x 36 arm angles
(compilation + 36 evaluations), then on another tip in the same process (compiled: the same
padded tile shape); compilation = first minus second, in wall-clock and in CPU seconds of the
process (``time.process_time``: all threads). The load average is printed with each line: on
a shared machine the wall time grows with it, the CPU time much less.

Routes: ``fast`` (the paper robot), ``generic`` (the paper robot with mass on its shoulder
gimbal link, so the fused kernel does not apply), ``general`` (TALOS's left arm from
example-robot-data, two passive torso joints, the wrist locked: the numerical-IK route;
``--general-robot pr2`` or ``alex`` for the other arms of docs/robots.md).

    PYTHONPATH=src python scripts/compile_times.py [--routes fast,generic,general]
        [--general-robot talos]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

GENERAL = {
    "talos": (
        "talos_data/robots/talos_reduced.urdf",
        "gripper_left_base_link",
        {"torso_1_joint": (4.0e4, 8.0), "torso_2_joint": (6.0e4, 12.0)},
        {"arm_left_5_joint": 0.4, "arm_left_6_joint": -0.3, "arm_left_7_joint": 0.2},
    ),
    "pr2": (
        "pr2_description/urdf/pr2.urdf",
        "r_gripper_palm_link",
        {"torso_lift_joint": (2.0e5, 40.0, 0.15)},
        {"r_forearm_roll_joint": 0.0, "r_wrist_flex_joint": -0.3, "r_wrist_roll_joint": 0.0},
    ),
    "alex": (
        "alex_description/urdf/alex_nub_hands.urdf",
        "LeftGripperYawLink",
        {"SpineYaw": (3.0e4, 6.0), "SpinePitch": (4.0e4, 8.0)},
        {"SpineRoll": 0.0, "LeftWristYaw": 0.0, "LeftWristRoll": 0.0, "LeftGripperYaw": 0.0},
    ),
}


def child(route: str, general_robot: str) -> dict:
    """One route in this (fresh) process: the two timed maps."""
    import importlib.metadata
    from pathlib import Path

    import racjax
    from racjax.maps.runner import map_workspace
    from racjax.maps.spec import Axis, GridSpec, sampled_reach

    if route == "general":
        robots = Path(
            importlib.metadata.distribution("example-robot-data").locate_file(
                "cmeel.prefix/share/example-robot-data/robots"
            )
        )
        file, tip, passive, locked = GENERAL[general_robot]
        robot = racjax.load_urdf(robots / file, tip=tip, passive=passive, locked=locked)
        tips = [tuple(float(v) for v in t) for t in sampled_reach(robot).tips[:2]]
    else:
        robot = racjax.paper_robot()
        if route == "generic":
            robot = robot.replace(link_mass=robot.link_mass.at[1].set(0.5))
        tips = [(0.2, 0.4, -0.2), (0.25, 0.4, -0.2)]
    out = tempfile.mkdtemp()
    times = []
    for k, tip in enumerate(tips):
        grid = GridSpec(*(Axis(v, v, 1) for v in tip), num_angles=36)
        w, c = time.perf_counter(), time.process_time()
        map_workspace(robot, grid, os.path.join(out, f"m{k}.h5"), progress=False)
        times.append((time.perf_counter() - w, time.process_time() - c))
    return {
        "route": route,
        "robot": general_robot if route == "general" else "paper",
        "compile_wall_s": times[0][0] - times[1][0],
        "compile_cpu_s": times[0][1] - times[1][1],
        "compiled_call_wall_s": times[1][0],
        "load_average": os.getloadavg(),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--routes", default="fast,generic,general")
    p.add_argument("--general-robot", default="talos", choices=sorted(GENERAL))
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.general_robot)))
        return
    env = dict(os.environ, RACJAX_JAX_CACHE="off")
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs")
    for route in args.routes.split(","):
        before = os.getloadavg()[0]
        run = subprocess.run(
            [sys.executable, __file__, "--child", route, "--general-robot", args.general_robot],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        r = json.loads(run.stdout.strip().splitlines()[-1])
        print(
            f"{r['route']:8s} ({r['robot']}): compile {r['compile_cpu_s']:5.1f} s CPU, "
            f"{r['compile_wall_s']:5.1f} s wall; load average {before:.2f} before, "
            f"{r['load_average'][0]:.2f} after"
        )


if __name__ == "__main__":
    main()
