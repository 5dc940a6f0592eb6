"""Throughput of the refined best arm angle (racjax.best_arm_angle) vs a dense sweep.

Usage: python scripts/resolver_benchmark.py [--tips 65536] [--repeats 5]

Prints the machine and versions, then medians over repeats (after one warm-up call that
compiles) of:

* refined: best_arm_angle with its defaults (bracket of 24 angles, up to 4 peaks and 4 troughs
  refined by safeguarded Halley steps: best, second peak and worst), tips per second;
* sweep: measure_on_grid (fused kernel) evaluations per second on a K = 1024 sweep, and the
  tips per second a sweep would need for the same |delta psi| <= 1e-8 rad accuracy
  (spacing 2e-8 rad: pi / 1e-8 evaluations per tip), i.e. without any refinement.

* with ``--stages``: microseconds per tip of each stage of one 8192-tip chunk (the private
  stages of racjax.redundancy.resolver: bracket + candidates, the main-pass refinement steps,
  the second pass, selection + IK).

The accuracy of the refined result against a dense sweep refined by golden section is checked
by tests/test_arm_angle_resolver.py, not here.
"""

from __future__ import annotations

import argparse
import os
import platform

import jax
import numpy as np
from benchmark import timed  # scripts/benchmark.py: median wall time after a warm-up

import racjax


def machine() -> str:
    load = os.getloadavg() if hasattr(os, "getloadavg") else ("?",)
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    return (
        f"{platform.platform()}; {cpu}; {os.cpu_count()} logical CPUs; load average "
        f"{', '.join(f'{x:.2f}' for x in load)}\npython {platform.python_version()}, jax "
        f"{jax.__version__}, numpy {np.__version__}, racjax {racjax.__version__}, "
        f"backend {jax.default_backend()}, x64 {jax.config.jax_enable_x64}"
    )


def random_tips(robot, n: int, seed: int = 0) -> np.ndarray:
    """Reachable tips around the shoulder (distance 0.08 .. 0.52 m, any direction)."""
    rng = np.random.default_rng(seed)
    s = np.asarray(racjax.shoulder_frame(robot)[0])
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return s + d * rng.uniform(0.08, 0.52, size=(n, 1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tips", type=int, default=1 << 16)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sweep-angles", type=int, default=1024)
    ap.add_argument("--stages", action="store_true", help="also time the stages of one chunk")
    args = ap.parse_args(argv)
    print(machine())
    robot = racjax.paper_robot()
    tips = random_tips(robot, args.tips)

    state = {}

    def refined():
        state["res"] = racjax.best_arm_angle(robot, tips)

    t_ref = timed(refined, args.repeats)
    res = state["res"]
    print(
        f"refined best arm angle: {args.tips} tips in {t_ref:.3f} s (median of "
        f"{args.repeats}) = {args.tips / t_ref:.3e} tips/s; valid {res.valid.mean():.3f}, "
        f"converged {res.converged[res.valid].mean():.5f}, refinement steps median "
        f"{np.median(res.iterations):.0f} max {res.iterations.max()}"
    )

    K = args.sweep_angles
    n_sweep = max(1, min(args.tips, (1 << 22) // K))
    psi = np.linspace(-np.pi, np.pi, K, endpoint=False)
    t_sw = timed(lambda: racjax.measure_on_grid(robot, tips[:n_sweep], psi), args.repeats)
    evals = n_sweep * K / t_sw
    need = np.pi / 1e-8
    print(
        f"dense sweep: {n_sweep} tips x {K} angles in {t_sw:.3f} s = {evals:.3e} "
        f"evaluations/s; for |dpsi| <= 1e-8 rad a sweep needs {need:.2e} angles per tip = "
        f"{evals / need:.3e} tips/s ({evals / need / (args.tips / t_ref):.1e} x the "
        "refined rate)"
    )
    if args.stages:
        stages(robot, tips[:8192], args.repeats)
    return 0


def stages(robot, tips, repeats: int) -> None:
    """Per-stage cost of best_arm_angle's defaults on one chunk (us per tip)."""
    from racjax.batch.route import Kernel
    from racjax.rac.objectives import as_objective
    from racjax.redundancy import resolver as rs

    tips = jax.numpy.asarray(tips)
    measure = rs.Measure(Kernel.FAST)
    common = {"measure": measure, "objective": as_objective(None), "xtol": 1e-7}
    bracket = {"num_bracket": 24, "num_peaks": 4}

    def stage1(steps):
        return rs._bracket_and_refine(
            robot, tips, num_troughs=4, num_iter=steps, num_slots=rs.SLOTS, **common, **bracket
        )

    block = lambda f: lambda: jax.block_until_ready(f())
    first = stage1(3)
    second = rs._repair(robot, first, num_iter=57, **common)
    times = {
        "bracket + candidates (0 steps)": timed(block(lambda: stage1(0)), repeats),
        "stage 1 with 3 steps": timed(block(lambda: stage1(3)), repeats),
        "second pass": timed(
            block(lambda: rs._repair(robot, first, num_iter=57, **common).search), repeats
        ),
        "selection + IK": timed(
            block(
                lambda: rs._select(
                    robot,
                    tips,
                    second,
                    None,
                    None,
                    measure=measure,
                    objective=common["objective"],
                    tie_tol=1e-12,
                    num_boundaries=4,
                    **bracket,
                )
            ),
            repeats,
        ),
    }
    pending = int(np.sum(np.asarray(first.active & ~first.search.done)))
    print(
        f"stages of one chunk of {tips.shape[0]} tips ({pending} candidates left to the "
        "second pass):"
    )
    for name, t in times.items():
        print(f"  {name}: {t / tips.shape[0] * 1e6:.2f} us per tip")


if __name__ == "__main__":
    raise SystemExit(main())
