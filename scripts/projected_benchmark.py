"""Projected-gradient resolver on arm7 (redundancy 4, m = 2): converged (tip, start) solves/s.

Side by side in one run, the same tips and starts (``random_starts``, seed 0, the map's), float64:

* ``gradient``: the batched work-queue engine with Barzilai-Borwein gradient steps;
* ``newton``: the batched engine with projected Newton steps (the default).

Each route is compiled first (the time is printed), then timed ``--repeats`` times; medians.
A "converged solve" is a (tip, start) pair whose result has |d| <= gtol and a tip residual
<= residual_tol. The machine, versions and the load average are printed (the rates fall with
the load on a shared CPU).

    PYTHONPATH=src python scripts/projected_benchmark.py [--tips 64] [--starts 8] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tips", type=int, default=64)
    parser.add_argument("--starts", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--routes", default="gradient,newton")
    args = parser.parse_args()

    import jax
    import jax.numpy as jnp

    import racjax
    from racjax.redundancy.projected import random_starts, resolve_redundancy

    root = Path(__file__).resolve().parents[1]
    arm7 = racjax.load_urdf(
        root / "tests/data/arm7_base2.urdf",
        passive={"waist": (3.0e4, 2.0), "tilt": (5.0e4, 3.0)},
        tip="tip",
    )
    q = random_starts(arm7, args.tips, 1, seed=11)[:, 0]
    tips = np.asarray(jax.vmap(lambda x: racjax.tip_position(arm7, x))(jnp.asarray(q)))
    starts = random_starts(arm7, 1, args.starts, seed=0)[0]
    K = args.tips * args.starts
    print(
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {platform.processor() or '?'} "
        f"{os.cpu_count()} cores; python {sys.version.split()[0]}, jax {jax.__version__}, "
        f"numpy {np.__version__}; arm7, {args.tips} reachable tips x {args.starts} starts, "
        "float64"
    )
    results = {}
    for route in args.routes.split(","):
        t0 = time.perf_counter()
        res = resolve_redundancy(arm7, tips, starts, step=route)
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = resolve_redundancy(arm7, tips, starts, step=route)
            times.append(time.perf_counter() - t0)
        wall = float(np.median(times))
        conv = int(res.all_converged.sum())
        results[route] = res
        print(
            f"{route:14s} first call {compile_s:6.1f} s; median {wall:6.2f} s; "
            f"converged {conv}/{K}; {conv / wall:7.1f} converged solves/s "
            f"({K / wall:7.1f} solves/s); iterations mean {res.all_iterations.mean():.1f} "
            f"max {res.all_iterations.max()}; load average {os.getloadavg()[0]:.1f}"
        )
    names = list(results)
    ref = results[names[0]]
    for name in names[1:]:
        r = results[name]
        both = r.converged & ref.converged
        higher, lower = (
            (r.measure > ref.measure + 1e-12).sum(),
            (r.measure < ref.measure - 1e-12).sum(),
        )
        print(
            f"{name} vs {names[0]}: tips converged {r.converged.sum()} vs "
            f"{ref.converged.sum()}; best measure higher on {higher}"
            f", lower on {lower} tips; max |diff| where both "
            f"converged {np.max(np.abs(r.measure - ref.measure)[both], initial=0.0):.2e} m/N"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
