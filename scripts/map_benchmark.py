#!/usr/bin/env python
"""End-to-end throughput and peak memory of ``racjax map`` (the whole job, not just the kernel).

Every (tip, arm angle) evaluation includes the arm-angle IK, the RAC measure (float64, paper
robot), the best/worst reduction over the arm angles, the IK of the best configuration and the
HDF5 write (gzip + shuffle). Two measurements:

* CLI: ``python -m racjax map --quiet --overwrite ...`` in a subprocess, wall clock from start
  to exit (Python and JAX start-up included), child CPU time (user + sys) and peak resident
  memory (``ru_maxrss`` of the child). The first run uses an empty JAX persistent compilation
  cache ("cold": the kernel's XLA compilation included); the next ``--repeats`` runs find it
  filled ("warm", the normal case once a kernel shape has been compiled on the machine).
* in-process steady state: :func:`racjax.maps.runner.map_workspace` after a warm-up map with the
  same number of arm angles (same padded tile shape, so no compilation in the timed runs).

Medians over the repeats; machine, versions and the load average (the machine may be shared)
are printed with the table.

    python scripts/map_benchmark.py [--points 100] [--angles 100] [--repeats 3] [--store-all]
        [--gzip 1,4] [--skip-cli] [--skip-inprocess] [--compare SRC_A SRC_B ...]
        [--workers 2]

``--workers N`` times one process against N local Dask workers (``map_workspace(...,
client=...)`` on a LocalCluster of N single-threaded worker processes, started once; its start
time is printed apart) for two jobs: the fused kernel (paper robot, points^3 x angles
evaluations: 1e8 with the defaults) and a projected-gradient map (the arm7 example of
docs/mapping.md, tests/data/arm7_base2.urdf, on a 2 x 2 x 4 grid, 8 starts, 2 tips per chunk:
8 tiles). Each job is first run once both ways (compilation: in this process and on every
worker), then the timed runs alternate one process / N workers, so a change of load hits both;
medians, speed-up = median one-process wall / median N-worker wall, with the load average and
the CPU time of each side (this process; the client and the workers), which says how busy the
client is and how much CPU the distributed route spends per map.

``--compare`` times the in-process steady state of several source trees (e.g. the ``src``
folders of two commits: ``git archive REV src | tar -x -C /tmp/rev``) in one run: each round
runs every tree once, in a fresh subprocess (warm-up map, then one timed map), in turn, so a
change of machine load hits them alike; medians over ``--repeats`` rounds.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

#: the default workspace box of the paper robot (racjax.maps.spec.default_grid), m
BOX = {"x": (-0.35, 0.75), "y": (-0.55, 0.55), "z": (-0.55, 0.55)}


def axis_args(points: int) -> list[str]:
    return [f"--{a}={lo}:{hi}:{points}" for a, (lo, hi) in BOX.items()]


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def load() -> str:
    try:
        return "/".join(f"{v:.1f}" for v in os.getloadavg())
    except OSError:
        return "n/a"


def run_cli(args: list[str], env: dict) -> dict:
    """One ``racjax map`` subprocess: wall s, CPU s, peak RSS bytes."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "racjax", "map", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read().decode()
    proc.stdout.close()
    proc.stderr.close()
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"racjax map failed ({proc.returncode}): {err.strip()}")
    return {"wall": wall, "cpu": usage.ru_utime + usage.ru_stime, "rss": usage.ru_maxrss * 1024}


def cli_benchmark(points: int, angles: int, repeats: int, store_all: bool, tmp: str) -> list:
    out = os.path.join(tmp, "cli.h5")
    cache = os.path.join(tmp, "jax-cache")
    env = dict(
        os.environ, RACJAX_JAX_CACHE=cache, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu")
    )
    args = [
        *axis_args(points),
        "--angles",
        str(angles),
        "--quiet",
        "--overwrite",
        *(["--store-all"] if store_all else []),
        "--out",
        out,
    ]
    rows = []
    for label, n in (("cold cache", 1), ("warm cache", repeats)):
        runs = []
        for _ in range(n):
            if os.path.exists(out):
                os.remove(out)
            before = load()
            runs.append(run_cli(args, env) | {"load": f"{before} -> {load()}"})
        rows.append((label, runs, os.path.getsize(out)))
    return rows


def inprocess_benchmark(
    points: int, angles: int, repeats: int, store_all: bool, gzip_levels: list[int], tmp: str
) -> list:
    import racjax  # noqa: F401  (float64)
    from racjax.maps import mapfile
    from racjax.maps.runner import map_workspace
    from racjax.maps.spec import GridSpec, parse_axis
    from racjax.model.urdf import paper_robot

    robot = paper_robot()

    def grid(n: int) -> GridSpec:
        return GridSpec(
            *(parse_axis(f"{lo}:{hi}:{n}", a) for a, (lo, hi) in BOX.items()), num_angles=angles
        )

    rows = []
    for level in gzip_levels:
        mapfile.GZIP_LEVEL = level
        out = os.path.join(tmp, f"inproc-{level}.h5")
        # warm-up: a grid of at least one full tile has the same padded shape -> compiled once
        map_workspace(
            robot,
            grid(max(2, min(points, 24))),
            os.path.join(tmp, "warm.h5"),
            store_all=store_all,
            overwrite=True,
            progress=False,
        )
        runs = []
        for _ in range(repeats):
            before = load()
            t0, c0 = time.perf_counter(), time.process_time()
            report = map_workspace(
                robot, grid(points), out, store_all=store_all, overwrite=True, progress=False
            )
            runs.append(
                {
                    "wall": time.perf_counter() - t0,
                    "cpu": time.process_time() - c0,
                    "evals": report.evaluations,
                    "load": f"{before} -> {load()}",
                }
            )
        rows.append((level, runs, os.path.getsize(out)))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=100, help="tips per axis (default 100)")
    ap.add_argument("--angles", type=int, default=100, help="arm angles K (default 100)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--store-all", action="store_true", help="also store the full measure")
    ap.add_argument(
        "--gzip",
        default=None,
        help="comma-separated gzip levels for the in-process runs (default: "
        "racjax.maps.mapfile.GZIP_LEVEL)",
    )
    ap.add_argument("--skip-cli", action="store_true")
    ap.add_argument("--skip-inprocess", action="store_true")
    ap.add_argument("--compare", nargs="+", metavar="SRC", help="source trees to compare")
    ap.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="only the speed-up of N local Dask workers over one process (fused kernel and "
        "projected gradient)",
    )
    ap.add_argument("--one-inprocess", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.workers is not None:
        return workers_benchmark(args)
    if args.one_inprocess:  # a --compare child: one warm-up and one timed run, as JSON
        import json

        with tempfile.TemporaryDirectory(prefix="racjax-map-bench-") as tmp:
            ((_, runs, size),) = inprocess_benchmark(
                args.points, args.angles, 1, args.store_all, [1], tmp
            )
        print(json.dumps(runs[0] | {"size": size}))
        return 0
    if args.compare:
        return compare(args)

    import h5py
    import jax

    import racjax
    from racjax.maps import mapfile

    evals = args.points**3 * args.angles
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} CPUs, {platform.system()} "
        f"{platform.release()}; load average (1/5/15 min) at start {load()}"
    )
    print(
        f"versions: Python {platform.python_version()}, jax {jax.__version__}, numpy "
        f"{np.__version__}, h5py {h5py.__version__}, racjax {racjax.__version__}"
    )
    print(
        f"job: paper robot, {args.points}^3 tips x {args.angles} arm angles = {evals:.3g} "
        f"evaluations, float64, {'--store-all' if args.store_all else 'summary fields'}, "
        f"gzip level {mapfile.GZIP_LEVEL}; medians of {args.repeats} repeats\n"
    )
    with tempfile.TemporaryDirectory(prefix="racjax-map-bench-") as tmp:
        if not args.skip_cli:
            print(
                "| racjax map (CLI, subprocess) | wall s | evaluations/s | CPU s | "
                "peak RSS | file | load avg |"
            )
            print("|---|---|---|---|---|---|---|")
            for label, runs, size in cli_benchmark(
                args.points, args.angles, args.repeats, args.store_all, tmp
            ):
                wall = float(np.median([r["wall"] for r in runs]))
                cpu = float(np.median([r["cpu"] for r in runs]))
                rss = max(r["rss"] for r in runs)
                print(
                    f"| {label} | {wall:.2f} | {evals / wall:.3g} | {cpu:.2f} | "
                    f"{rss / 2**30:.2f} GiB | {size / 1e6:.1f} MB | {runs[-1]['load']} |"
                )
            print()
        if not args.skip_inprocess:
            levels = [int(v) for v in args.gzip.split(",")] if args.gzip else [mapfile.GZIP_LEVEL]
            print(
                "| map_workspace (in process, compiled) | wall s | evaluations/s | CPU s | "
                "evaluations/CPU s | file | load avg |"
            )
            print("|---|---|---|---|---|---|---|")
            for level, runs, size in inprocess_benchmark(
                args.points, args.angles, args.repeats, args.store_all, levels, tmp
            ):
                wall = float(np.median([r["wall"] for r in runs]))
                cpu = float(np.median([r["cpu"] for r in runs]))
                n = runs[0]["evals"]
                print(
                    f"| gzip {level} | {wall:.2f} | {n / wall:.3g} | {cpu:.2f} | "
                    f"{n / cpu:.3g} | {size / 1e6:.1f} MB | {runs[-1]['load']} |"
                )
    print(f"\nload average at end {load()}")
    return 0


def compare(args) -> int:
    """The --compare table: medians of the in-process runs of each source tree."""
    import json

    evals = args.points**3 * args.angles
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} CPUs; load average at start {load()}\n"
        f"job: paper robot, {args.points}^3 tips x {args.angles} arm angles = {evals:.3g} "
        f"evaluations, {'--store-all' if args.store_all else 'summary fields'}; in process "
        f"after a warm-up map; medians of {args.repeats} interleaved rounds\n"
    )
    child = [sys.executable, os.path.abspath(__file__), "--one-inprocess"]
    child += ["--points", str(args.points), "--angles", str(args.angles)]
    child += ["--store-all"] if args.store_all else []
    results: dict[str, list] = {src: [] for src in args.compare}
    for _ in range(args.repeats):
        for src in args.compare:
            env = dict(os.environ, PYTHONPATH=os.path.abspath(src), RACJAX_JAX_CACHE="off")
            env.setdefault("JAX_PLATFORMS", "cpu")
            out = subprocess.run(child, env=env, capture_output=True, text=True, check=False)
            if out.returncode != 0:
                raise SystemExit(f"{src}: {out.stderr.strip()[-2000:]}")
            results[src].append(json.loads(out.stdout.strip().splitlines()[-1]))
    print("| source tree | wall s (runs) | evaluations/s | CPU s | file |")
    print("|---|---|---|---|---|")
    for src, runs in results.items():
        wall = float(np.median([r["wall"] for r in runs]))
        cpu = float(np.median([r["cpu"] for r in runs]))
        walls = ", ".join(f"{r['wall']:.2f}" for r in runs)
        print(
            f"| {src} | {wall:.2f} ({walls}) | {runs[0]['evals'] / wall:.3g} | {cpu:.2f} | "
            f"{runs[0]['size'] / 1e6:.1f} MB |"
        )
    print(f"\nload average at end {load()}")
    return 0


#: the projected-gradient job of --workers: the arm7 example of docs/mapping.md on 16 tips
ARM7 = {
    "urdf": os.path.join(os.path.dirname(__file__), "..", "tests", "data", "arm7_base2.urdf"),
    "passive": {"waist": (3.0e4, 2.0), "tilt": (5.0e4, 3.0)},
    "axes": ("0.2:0.4:2", "-0.2:0.0:2", "1.0:1.4:4"),
    "starts": 8,
    "chunk": 2,
}


def workers_benchmark(args) -> int:
    """The --workers table: one process vs N Dask workers, interleaved, medians."""
    import jax

    import racjax
    from racjax.maps import distributed
    from racjax.maps.runner import map_workspace
    from racjax.maps.spec import GridSpec, parse_axis
    from racjax.model.urdf import load_urdf, paper_robot

    n = args.workers
    paper = paper_robot()
    arm7 = load_urdf(ARM7["urdf"], passive=ARM7["passive"], tip="tip")

    def box(points: int) -> GridSpec:
        axes = (parse_axis(f"{lo}:{hi}:{points}", a) for a, (lo, hi) in BOX.items())
        return GridSpec(*axes, num_angles=args.angles)

    arm7_grid = GridSpec(*(parse_axis(t, a) for t, a in zip(ARM7["axes"], "xyz")), num_angles=1)
    projected = {"resolver": "projected-gradient", "starts": ARM7["starts"], "chunk": ARM7["chunk"]}
    jobs = {  # name: (robot, timed grid, warm-up grid, options)
        "fused kernel (paper robot)": (
            paper,
            box(args.points),
            box(max(2, min(args.points, 30))),
            {},
        ),
        "projected gradient (arm7)": (arm7, arm7_grid, arm7_grid, projected),
    }
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} CPUs; load average at start {load()}\n"
        f"versions: Python {platform.python_version()}, jax {jax.__version__}, dask "
        f"{distributed.require_distributed().__version__}, racjax {racjax.__version__}\n"
        f"medians of {args.repeats} interleaved rounds after one warm-up run each way\n"
    )
    with tempfile.TemporaryDirectory(prefix="racjax-map-bench-") as tmp:

        def run(robot, grid, options, client=None) -> tuple[float, int, float, float]:
            """(wall s, evaluations, CPU s of this process, CPU s of the workers)."""
            out = os.path.join(tmp, "dask.h5" if client is not None else "one.h5")
            w0 = _worker_cpu(client)
            t0, c0 = time.perf_counter(), time.process_time()
            report = map_workspace(
                robot, grid, out, overwrite=True, progress=False, client=client, **options
            )
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            return wall, report.evaluations, cpu, _worker_cpu(client) - w0

        t0 = time.perf_counter()
        with distributed.cluster(workers=n) as client:
            start = time.perf_counter() - t0
            print(f"LocalCluster of {n} workers started in {start:.1f} s (not in the walls)\n")
            walls: dict = {name: ([], [], [], []) for name in jobs}
            evals = {}
            for robot, _, warm, options in jobs.values():
                run(robot, warm, options)
                run(robot, warm, options, client)
            for _ in range(args.repeats):
                for name, (robot, grid, _, options) in jobs.items():
                    one, evals[name], one_cpu, _ = run(robot, grid, options)
                    many, _, client_cpu, workers_cpu = run(robot, grid, options, client)
                    for series, value in zip(
                        walls[name], (one, many, one_cpu, (client_cpu, workers_cpu))
                    ):
                        series.append(value)
                    print(
                        f"  {name}: {one:.2f} s (CPU {one_cpu:.2f} s) / {many:.2f} s (CPU: "
                        f"client {client_cpu:.2f} s, workers {workers_cpu:.2f} s; client busy "
                        f"{client_cpu / many:.0%} of the wall) (load {load()})",
                        flush=True,
                    )
    print(
        f"\n| job | evaluations | 1 process: wall s | CPU s | {n} workers: wall s | "
        "CPU s (client + workers) | speed-up |\n|---|---|---|---|---|---|---|"
    )
    for name, (one, many, one_cpu, many_cpu) in walls.items():
        a, b = float(np.median(one)), float(np.median(many))
        ca = float(np.median(one_cpu))
        cc = float(np.median([c for c, _ in many_cpu]))
        cw = float(np.median([w for _, w in many_cpu]))
        print(
            f"| {name} | {evals[name]:.3g} | {a:.2f} | {ca:.2f} | {b:.2f} | "
            f"{cc:.2f} + {cw:.2f} | {a / b:.2f}x |"
        )
    print(f"\nload average at end {load()}")
    return 0


def _worker_cpu(client) -> float:
    """CPU seconds (user + system, all threads) the Dask workers have used so far; 0 without."""
    if client is None:
        return 0.0
    return float(sum(client.run(time.process_time).values()))


if __name__ == "__main__":
    sys.exit(main())
