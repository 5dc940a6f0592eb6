"""The structure-of-arrays measure kernel (racjax.batch.soa) against the vmapped reference and
Pinocchio, side by side in one run: modal analysis + RAC measure of TALOS's left arm
(2 passive torso joints, 4 arm joints, wrist locked) at random configurations.

Routes (configurations/s, medians of ``--repeats``, compile time excluded and printed):

* ``soa``: :func:`racjax.batch.soa.measure_batch` called with the concrete robot (its leaves
  folded in as constants), float64 and float32;
* ``soa, robot traced``: the same kernel with the robot an argument of the jitted program (as
  inside ``measure_on_grid``: no folding);
* ``reference``: ``jit(vmap(measure_from_factors(modal_analysis(...))))``;
* ``pinocchio per call``: a Python loop of Pinocchio's C++ ``crba`` + ``computeFrameJacobian``
  on the same reduced model (M and J only, no modal analysis: a lower bound on a per-call
  Pinocchio route), and the same plus the reduced modal formula in NumPy (the full measure).

Rates are per process: wall-clock and CPU time (``time.process_time``; XLA runs these
kernels on one thread, so the CPU-time rate is the per-core rate, less sensitive to other
jobs on a shared machine). The load average is printed before and after: compare ratios
within one run, not absolute rates across runs.

    PYTHONPATH=src python scripts/soa_benchmark.py            # ~2 min
    PYTHONPATH=src python scripts/soa_benchmark.py --quick    # ~40 s
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import racjax  # noqa: E402
from racjax.batch import soa  # noqa: E402
from racjax.ik import general as gik  # noqa: E402

ROBOTS = importlib.metadata.distribution("example-robot-data").locate_file(
    "cmeel.prefix/share/example-robot-data/robots"
)
TIP = "gripper_left_base_link"
PASSIVE = {"torso_1_joint": (4.0e4, 8.0), "torso_2_joint": (6.0e4, 12.0)}
LOCKED = {"arm_left_5_joint": 0.4, "arm_left_6_joint": -0.3, "arm_left_7_joint": 0.2}


def talos():
    return racjax.load_urdf(
        ROBOTS / "talos_data/robots/talos_reduced.urdf", tip=TIP, passive=PASSIVE, locked=LOCKED
    )


def _version(dist):
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def timed(fn, repeats):
    """(median wall s, median CPU s) of ``repeats`` calls after one warm-up call."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


def compiled(fn, *args):
    """(compiled program, compile time s) of ``jax.jit(fn)`` at ``args``."""
    lowered = jax.jit(fn).lower(*args)
    t0 = time.perf_counter()
    program = lowered.compile()
    return program, time.perf_counter() - t0


class PinocchioPeer:
    """Pinocchio's C++ algorithms on the reduced model of the same chain, one configuration
    per call (``crba`` + ``computeFrameJacobian``; optionally the reduced modal measure)."""

    def __init__(self, robot):
        import pinocchio as pin

        self.pin = pin
        model = pin.buildModelFromXML(robot.urdf)
        keep = set(robot.joint_names)
        locked = [j for j in range(1, model.njoints) if model.names[j] not in keep]
        q_ref = pin.neutral(model)
        for name, v in LOCKED.items():
            q_ref[model.joints[model.getJointId(name)].idx_q] = v
        self.model = pin.buildReducedModel(model, locked, q_ref)
        self.data = self.model.createData()
        self.fid = self.model.getFrameId(TIP)
        ids = [self.model.getJointId(n) for n in robot.joint_names]
        self.idx_q = [self.model.joints[j].idx_q for j in ids]
        self.perm = [self.model.joints[j].idx_v for j in ids]
        self.rest = np.asarray(robot.rest_configuration())
        self.active, self.passive = list(robot.active_index), list(robot.passive_index)
        self.kp = np.asarray(robot.stiffness)

    def q(self, qa):
        q = self.rest.copy()
        q[self.active] = qa
        out = np.zeros(self.model.nq)
        out[self.idx_q] = q
        return out

    def m_and_j(self, pq):
        pin = self.pin
        M = pin.crba(self.model, self.data, pq)
        J = pin.computeFrameJacobian(self.model, self.data, pq, self.fid, pin.LOCAL_WORLD_ALIGNED)
        return M, J

    def measure(self, pq):
        M, J = self.m_and_j(pq)
        M = np.triu(M) + np.triu(M, 1).T
        M, J = M[np.ix_(self.perm, self.perm)], J[:3][:, self.perm]
        a, p = self.active, self.passive
        X = np.linalg.solve(M[np.ix_(a, a)], np.hstack([M[np.ix_(a, p)], J[:, a].T]))
        G = J[:, a] @ X[:, : len(p)]
        S = M[np.ix_(p, p)] - M[np.ix_(a, p)].T @ X[:, : len(p)]
        ki = 1 / np.sqrt(self.kp)
        mu, V = np.linalg.eigh(ki[:, None] * S * ki[None, :])
        phi = ki[:, None] * V[:, ::-1] / np.sqrt(mu[::-1])[None, :]
        c, b = ((J[:, p] - G) @ phi).T, (G @ phi).T
        cb = np.sum(c * b, axis=1)
        return -cb - np.linalg.norm(c, axis=1) * np.linalg.norm(b, axis=1)


def route(robot, args):
    """The general route's grid program on tips x 36 arm angles, side by side: the SoA measure
    stage (:func:`racjax.batch.general.grid_chunk`) against the same IK with the reference
    measure per branch (:func:`racjax.batch.general.evaluate` vmapped, the former program)."""
    from racjax.batch import general as bg

    fk = jax.vmap(lambda a: racjax.tip_position(robot, gik.with_active(robot, a)))
    tips = fk(jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (args.tips, 4))))
    psi = jnp.linspace(0.0, 2 * np.pi, 36, endpoint=False)

    def former(r, t, p):
        def per_tip(tip):
            table = bg.tip_table(r, tip)
            return jax.vmap(lambda x: bg.evaluate(r, table, x))(p)

        return jax.vmap(per_tip)(t)

    n = args.tips * psi.size
    print(f"\ngeneral route grid program, {args.tips} tips x 36 arm angles (TALOS):")
    print("| measure stage | (tip, psi)/s (wall) | per core (CPU time) | compile s |")
    print("|---|---:|---:|---:|")
    out = {}
    for label, fn in (
        ("reference per branch (former)", former),
        ("SoA batch (now)", bg.grid_chunk),
    ):
        program, comp = compiled(fn, robot, tips, psi)
        wall, cpu = timed(lambda p=program: jax.block_until_ready(p(robot, tips, psi)), 3)
        out[label] = program(robot, tips, psi)
        print(f"| {label} | {n / wall:.3g} | {n / cpu:.3g} | {comp:.1f} |")
    a, b = out.values()
    same = np.array_equal(np.asarray(a.valid), np.asarray(b.valid))
    d = np.nanmax(np.abs(np.asarray(a.measure) - np.asarray(b.measure)))
    print(f"valid masks identical {same}, max |dw| {d:.2g} m/N")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lanes", type=int, default=98_304, help="configurations per call")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--pin-calls", type=int, default=20_000, help="Pinocchio loop length")
    ap.add_argument("--quick", action="store_true", help="32768 lanes, 3 repeats, 5000 calls")
    ap.add_argument(
        "--route",
        action="store_true",
        help="also time the general route's grid program (measure_on_grid's) with the SoA "
        "measure stage against the same program measuring each branch by the reference",
    )
    ap.add_argument("--tips", type=int, default=16, help="tips of --route (x 36 arm angles)")
    args = ap.parse_args()
    if args.quick:
        args.lanes, args.repeats, args.pin_calls = 32_768, 3, 5_000
    load0 = os.getloadavg()
    versions = {k: _version(k) for k in ("jax", "jaxlib", "numpy", "pin")}
    versions["racjax"] = racjax.__version__
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}; python "
        f"{platform.python_version()}, "
        + ", ".join(f"{k} {v}" for k, v in versions.items())
        + f"; TALOS left arm (m = 2), {args.lanes} random configurations, medians of "
        f"{args.repeats}"
    )
    robot = talos()
    rng = np.random.default_rng(0)
    qa = jnp.asarray(rng.uniform(-1.0, 1.0, (args.lanes, 4)))
    keep = jnp.ones(args.lanes, bool)
    rows = []

    def row(label, program, compile_s, call_args, n):
        wall, cpu = timed(lambda: jax.block_until_ready(program(*call_args)), args.repeats)
        rows.append((label, n / wall, n / cpu, compile_s))
        return program(*call_args)

    fold, c_fold = compiled(lambda q, k: soa.measure_batch(robot, q, k), qa, keep)
    got = row("soa (robot folded), float64", fold, c_fold, (qa, keep), args.lanes)
    traced, c_tr = compiled(lambda r, q, k: soa.measure_batch(r, q, k), robot, qa, keep)
    row("soa (robot traced), float64", traced, c_tr, (robot, qa, keep), args.lanes)
    r32, q32 = robot.astype(jnp.float32), qa.astype(jnp.float32)
    f32, c32 = compiled(lambda q, k: soa.measure_batch(r32, q, k), q32, keep)
    got32 = row("soa (robot folded), float32", f32, c32, (q32, keep), args.lanes)
    ref_p, c_ref = compiled(soa.reference_batch, robot, qa, keep)
    ref = row(
        "reference jit(vmap(modal_analysis + measure))", ref_p, c_ref, (robot, qa, keep), args.lanes
    )

    peer = PinocchioPeer(robot)
    pqs = [peer.q(x) for x in np.asarray(qa[: args.pin_calls])]
    for label, fn in (
        ("pinocchio per call: crba + frame Jacobian", peer.m_and_j),
        ("pinocchio per call: + reduced modal measure (NumPy)", peer.measure),
    ):
        n = len(pqs) if fn == peer.m_and_j else len(pqs) // 5
        wall, cpu = timed(lambda fn=fn, n=n: [fn(x) for x in pqs[:n]], max(1, args.repeats // 2))
        rows.append((label, n / wall, n / cpu, 0.0))
    w_pin = np.array([peer.measure(x) for x in pqs[:200]])

    base = rows[3][2]
    print("\n| route | configurations/s (wall) | per core (CPU time) | vs reference | compile s |")
    print("|---|---:|---:|---:|---:|")
    for label, wall_rate, cpu_rate, comp in rows:
        print(
            f"| {label} | {wall_rate:.3g} | {cpu_rate:.3g} | {cpu_rate / base:.3g} | {comp:.1f} |"
        )
    w, w_ref, w32 = np.asarray(got.w), np.asarray(ref.w), np.asarray(got32.w)
    both = np.asarray(ref.valid) & np.asarray(got.valid)
    scale = np.max(np.abs(w_ref[both]))
    print(
        f"\nsoa float64 vs reference: valid masks identical "
        f"{bool(np.array_equal(got.valid, ref.valid))}"
        f" ({int(np.sum(~np.asarray(ref.valid)))} singular), NaN masks identical "
        f"{bool(np.array_equal(np.isnan(w), np.isnan(w_ref)))}, max |dw| / max|w| "
        f"{np.max(np.abs(w - w_ref)[both]) / scale:.2g}"
    )
    b32 = both & np.asarray(got32.valid)
    print(
        f"soa float32 vs float64 reference: max |dw| / max|w| "
        f"{np.max(np.abs(w32 - w_ref)[b32]) / scale:.2g} ({int(np.sum(b32))} valid in both)"
    )
    ok = np.asarray(ref.valid)[:200]
    print(
        f"pinocchio measure vs reference (200 configurations): max |dw| / max|w| "
        f"{np.max(np.abs(w_pin - w_ref[:200])[ok]) / scale:.2g}"
    )
    if args.route:
        route(robot, args)
    load1 = os.getloadavg()
    print(f"load average at the end: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")


if __name__ == "__main__":
    main()
