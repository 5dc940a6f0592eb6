"""Compile and run time of the design gradient (racjax.optimal_measure_grad) by measure route.

Usage: python scripts/design_gradient_benchmark.py [--tips 64] [--repeats 7]

For each route ("generic": arm-angle IK + modal analysis, the default; "fast": the fused
kernel) prints the first call (tracing + XLA compilation + run) and the median of later calls
for the same tips (paper robot, float64, the default 16-tip chunks), and the largest
difference between the two gradients outside the entries the fused kernel does not model
(tests/test_design_gradients.py checks them at rtol 1e-8).
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from benchmark import timed  # scripts/benchmark.py: median wall time after a warm-up
from resolver_benchmark import machine, random_tips

import racjax


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tips", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    print(machine())
    robot = racjax.paper_robot()
    tips = random_tips(robot, args.tips, seed=1)
    psi = racjax.optimal_measure(robot, tips).arm_angle
    ok = np.isfinite(psi)
    tips, psi = tips[ok], psi[ok]
    grads = {}
    for route in ("generic", "fast"):

        def call(route=route):
            out = racjax.optimal_measure_grad(robot, tips, psi, reduce="none", route=route)
            jax.block_until_ready(out.grad.link_mass)
            return out

        t0 = time.perf_counter()
        grads[route] = call()
        first = time.perf_counter() - t0
        rest = timed(call, args.repeats)
        print(
            f"{route:8s}: first call {first:.1f} s (compile included), then {rest * 1e3:.1f} ms"
            f" for {len(tips)} tips = {len(tips) / rest:.3g} tips/s (median of "
            f"{args.repeats})"
        )
    a, b = (np.asarray(grads[r].grad.link_com) for r in ("fast", "generic"))
    print(
        f"max |fast - generic| of d w*/d link_com: {np.abs(a - b).max():.2e} "
        f"(max |generic| {np.abs(b).max():.2e})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
