"""Throughput of the refined best arm angle (racjax.best_arm_angle) vs a dense sweep.

Usage: python scripts/resolver_benchmark.py [--tips 65536] [--repeats 5]

Prints the machine and versions, then medians over repeats (after one warm-up call that
compiles) of:

* refined: best_arm_angle with its defaults (bracket of 24 angles, up to 4 peaks and 4 troughs
  refined by safeguarded Halley steps: best, second peak and worst), tips per second;
* sweep: measure_on_grid (fused kernel) evaluations per second on a K = 1024 sweep, and the
  tips per second a sweep would need for the same |delta psi| <= 1e-8 rad accuracy
  (spacing 2e-8 rad: pi / 1e-8 evaluations per tip), i.e. without any refinement.

The accuracy of the refined result against a dense sweep refined by golden section is checked
by tests/test_resolver.py, not here.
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
    return (f"{platform.platform()}; {cpu}; {os.cpu_count()} logical CPUs; load average "
            f"{', '.join(f'{x:.2f}' for x in load)}\npython {platform.python_version()}, jax "
            f"{jax.__version__}, numpy {np.__version__}, racjax {racjax.__version__}, "
            f"backend {jax.default_backend()}, x64 {jax.config.jax_enable_x64}")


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
    args = ap.parse_args(argv)
    print(machine())
    robot = racjax.paper_robot()
    tips = random_tips(robot, args.tips)

    state = {}

    def refined():
        state["res"] = racjax.best_arm_angle(robot, tips)

    t_ref = timed(refined, args.repeats)
    res = state["res"]
    print(f"refined best arm angle: {args.tips} tips in {t_ref:.3f} s (median of "
          f"{args.repeats}) = {args.tips / t_ref:.3e} tips/s; valid {res.valid.mean():.3f}, "
          f"converged {res.converged[res.valid].mean():.5f}, refinement steps median "
          f"{np.median(res.iterations):.0f} max {res.iterations.max()}")

    K = args.sweep_angles
    n_sweep = max(1, min(args.tips, (1 << 22) // K))
    psi = np.linspace(-np.pi, np.pi, K, endpoint=False)
    t_sw = timed(lambda: racjax.measure_on_grid(robot, tips[:n_sweep], psi), args.repeats)
    evals = n_sweep * K / t_sw
    need = np.pi / 1e-8
    print(f"dense sweep: {n_sweep} tips x {K} angles in {t_sw:.3f} s = {evals:.3e} "
          f"evaluations/s; for |dpsi| <= 1e-8 rad a sweep needs {need:.2e} angles per tip = "
          f"{evals / need:.3e} tips/s ({evals / need / (args.tips / t_ref):.1e} x the "
          "refined rate)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
