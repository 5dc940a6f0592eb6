"""Throughput and convergence of ``LookupTable`` queries on a general four-joint arm (TALOS's
left arm: 2 passive torso joints, 4 arm joints, wrist locked; float64).

A small map (``racjax map``, ``--points`` nodes per axis over +-``--half`` m around a reachable
tip, ``--angles`` arm angles) is turned into a table; ``--queries`` random tips inside the box
are queried in one batch (median of ``--repeats`` runs, compilation reported separately). Prints
the fraction of valid queries, of those flagged ``FLAG_BRANCH_SWITCH`` (not the continuation of
the nearest node's best branch) and the largest tip error of q by racjax's forward kinematics.

    PYTHONPATH=src python scripts/general_lookup_benchmark.py --points 3 --queries 4096
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import platform
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import racjax  # noqa: E402
from racjax.cli.main import main as cli  # noqa: E402
from racjax.ik import general as gik  # noqa: E402
from racjax.maps import lookup  # noqa: E402

ROBOTS = Path(
    importlib.metadata.distribution("example-robot-data").locate_file(
        "cmeel.prefix/share/example-robot-data/robots"
    )
)
URDF = ROBOTS / "talos_data/robots/talos_reduced.urdf"
TIP = "gripper_left_base_link"
PASSIVE = {"torso_1_joint": (4.0e4, 8.0), "torso_2_joint": (6.0e4, 12.0)}
LOCKED = {"arm_left_5_joint": 0.4, "arm_left_6_joint": -0.3, "arm_left_7_joint": 0.2}
Q_CENTRE = np.array([0.3, 0.5, -0.4, -0.9])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=3, help="map nodes per axis")
    ap.add_argument("--angles", type=int, default=8, help="map arm angles")
    ap.add_argument("--half", type=float, default=0.04, help="half-width of the box, m")
    ap.add_argument("--queries", type=int, default=4096)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    robot = racjax.load_urdf(URDF, tip=TIP, passive=PASSIVE, locked=LOCKED)
    c = np.asarray(racjax.tip_position(robot, gik.with_active(robot, jnp.asarray(Q_CENTRE))))
    out = Path(tempfile.mkdtemp()) / "talos.h5"
    cmd = ["map", "--robot", str(URDF), "--tip", TIP, "--quiet", "--out", str(out)]
    cmd += [f"--passive={n}={k},{d}" for n, (k, d) in PASSIVE.items()]
    cmd += [f"--lock={n}={v}" for n, v in LOCKED.items()]
    cmd += [
        f"--{a}={c[i] - args.half:.6f}:{c[i] + args.half:.6f}:{args.points}"
        for i, a in enumerate("xyz")
    ]
    t0 = time.perf_counter()
    assert cli([*cmd, "--angles", str(args.angles)]) == 0
    t_map = time.perf_counter() - t0
    table = lookup.LookupTable.from_hdf5(out)
    rng = np.random.default_rng(0)
    tips = jnp.asarray(rng.uniform(c - args.half, c + args.half, (args.queries, 3)))
    t0 = time.perf_counter()
    res = jax.block_until_ready(table(tips))
    t_first = time.perf_counter() - t0
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(table(tips))
        times.append(time.perf_counter() - t0)
    t = float(np.median(times))
    valid = np.asarray(res.valid)
    switched = (np.asarray(res.flags) & lookup.FLAG_BRANCH_SWITCH) != 0
    fk = jax.jit(jax.vmap(lambda q: racjax.tip_position(robot, q)))
    q = jnp.where(jnp.asarray(valid)[:, None], res.q, robot.rest_configuration())
    err = np.linalg.norm(np.asarray(fk(q)) - np.asarray(tips), axis=-1)[valid]
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs "
        f"(load average {os.getloadavg()[0]:.1f}), python {platform.python_version()}, "
        f"jax {jax.__version__}, numpy {np.__version__}, racjax {racjax.__version__}, float64"
    )
    print(
        f"map {args.points}^3 tips x {args.angles} angles: {t_map:.1f} s (with compilation); "
        f"reachable nodes {int(np.asarray(table.reachable).sum())}/{args.points**3}"
    )
    print(
        f"{args.queries} queries: first call {t_first:.2f} s (compilation), then median of "
        f"{args.repeats} {t:.3f} s = {args.queries / t:.3g} queries/s"
    )
    print(
        f"valid {valid.mean():.3f}, branch-switch flagged {switched[valid].mean():.3f} of the "
        f"valid, max tip error {err.max() if err.size else float('nan'):.2e} m"
    )


if __name__ == "__main__":
    main()
