#!/usr/bin/env python
"""Does ``jax.vmap(jax.grad(racjax.rac_measure))`` complete, run after run?

jaxlib's CPU backend runs batched LAPACK custom calls through its ParallelBatchMap, which was
seen to deadlock (0 % CPU forever) in 6 of 8 runs of ``vmap(grad(rac_measure))`` over 4096
configurations of the paper robot, when the generic route still called LAPACK on its small
matrices. A hang depends on thread timing, so one run proves little: this script starts
``--runs`` fresh Python processes one after the other, each computing the gradient of w_1 with
respect to q for ``--configs`` random reachable configurations (one jitted ``vmap(grad)``
call per ``--chunk`` configurations), kills any that exceeds ``--timeout`` seconds, and reports
how many completed, the time per run (start-up and compilation included, and the gradient
call alone), the machine and the versions.

    python scripts/vmap_grad_check.py [--runs 20] [--configs 100000] [--timeout 300]
        [--src PATH]   # the racjax source tree to test (default: this checkout's src/)

The child prints one JSON line; ``--child`` runs one child in-process (used by the tests).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child(configs: int, chunk: int, seed: int) -> dict:
    """One run: random reachable configurations, then vmap(grad(w_1)) over them."""
    t0 = time.perf_counter()
    import jax
    import jax.numpy as jnp
    import numpy as np

    import racjax

    robot = racjax.paper_robot()
    rng = np.random.default_rng(seed)
    s = np.asarray(racjax.shoulder_frame(robot)[0])
    # tips at 0.12..0.5 m from the shoulder (the arm reaches 0.06..0.54 m), any direction
    d = rng.normal(size=(configs, 3))
    d *= (rng.uniform(0.12, 0.5, configs) / np.linalg.norm(d, axis=1))[:, None]
    psi = rng.uniform(-np.pi, np.pi, configs)
    ik = jax.jit(jax.vmap(racjax.arm_angle_ik, in_axes=(None, 0, 0)))
    q, ok = ik(robot, jnp.asarray(s + d), jnp.asarray(psi))
    q = np.asarray(q)[np.asarray(ok)]
    grad = jax.jit(jax.vmap(jax.grad(lambda q: racjax.rac_measure(robot, q)[0])))
    chunk = min(chunk or len(q), len(q))
    pad = -len(q) % chunk
    qp = np.concatenate([q, np.repeat(q[-1:], pad, axis=0)]) if pad else q
    t1 = time.perf_counter()
    grad(jnp.asarray(qp[:chunk])).block_until_ready()  # compile + first chunk
    t2 = time.perf_counter()
    out = [np.asarray(grad(jnp.asarray(qp[i : i + chunk]))) for i in range(0, len(qp), chunk)]
    t3 = time.perf_counter()
    g = np.concatenate(out)[: len(q)]
    return {
        "configs": len(q),
        "finite": int(np.isfinite(g).all(axis=1).sum()),
        "setup_s": t1 - t0,
        "compile_s": t2 - t1,
        "grad_s": t3 - t2,
        "total_s": t3 - t0,
    }


def versions(src: str) -> dict:
    """Versions of the interpreter and libraries the children use (asked from a child)."""
    code = (
        "import json, jax, jaxlib, numpy, racjax; print(json.dumps({'python': "
        "__import__('sys').version.split()[0], 'jax': jax.__version__, 'jaxlib': "
        "jaxlib.__version__, 'numpy': numpy.__version__, 'racjax': racjax.__version__, "
        "'racjax_path': racjax.__file__, 'backend': jax.default_backend(), "
        "'XLA_FLAGS': __import__('os').environ.get('XLA_FLAGS', '')}))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=_env(src), capture_output=True, check=False
    )
    return json.loads(out.stdout.decode().strip().splitlines()[-1])


def _env(src: str) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--configs", type=int, default=100_000)
    ap.add_argument("--chunk", type=int, default=0, help="configurations per call (0: all)")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per run")
    ap.add_argument("--src", default=str(ROOT / "src"), help="racjax source tree to test")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.configs, args.chunk, args.seed)), flush=True)
        return 0

    print(
        f"machine: {platform.node()} {platform.platform()} {platform.processor()}, "
        f"{os.cpu_count()} CPUs; load average {os.getloadavg()}"
    )
    print("versions:", json.dumps(versions(args.src)))
    print(
        f"{args.runs} runs x {args.configs} configurations (chunk {args.chunk or 'all'}), "
        f"timeout {args.timeout:g} s each"
    )
    done, results = 0, []
    for run in range(args.runs):
        cmd = [
            sys.executable,
            __file__,
            "--child",
            "--configs",
            str(args.configs),
            "--chunk",
            str(args.chunk),
            "--seed",
            str(args.seed + run),
        ]
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(
                cmd, env=_env(args.src), capture_output=True, timeout=args.timeout, check=False
            )
        except subprocess.TimeoutExpired:
            print(f"run {run + 1:2d}: TIMEOUT after {args.timeout:g} s (killed)", flush=True)
            continue
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            tail = proc.stderr.decode(errors="replace").strip().splitlines()[-1:]
            print(f"run {run + 1:2d}: FAILED (exit {proc.returncode}) {tail}", flush=True)
            continue
        res = json.loads(proc.stdout.decode().strip().splitlines()[-1])
        res["wall_s"] = wall
        results.append(res)
        done += 1
        print(
            f"run {run + 1:2d}: ok, {res['finite']}/{res['configs']} finite gradients, "
            f"wall {wall:.1f} s (compile {res['compile_s']:.1f} s, "
            f"vmap(grad) {res['grad_s']:.2f} s)",
            flush=True,
        )
    print(f"completed {done} of {args.runs} runs", end="")
    if results:
        med = lambda k: statistics.median(r[k] for r in results)
        rate = statistics.median(r["configs"] / r["grad_s"] for r in results)
        print(
            f"; median wall {med('wall_s'):.1f} s per run, compile {med('compile_s'):.1f} s, "
            f"vmap(grad) {med('grad_s'):.2f} s ({rate:.3g} gradients/s)"
        )
    else:
        print()
    return 0 if done == args.runs else 1


if __name__ == "__main__":
    sys.exit(main())
