"""The general arm-angle route on TALOS's left arm (2 passive torso joints, 4 arm joints, wrist
locked; float64) against a Pinocchio-per-call peer doing the same IK + measure.

racjax: ``measure_on_grid`` (tips x arm angles, every IK branch, best one) and
``best_arm_angle`` (tips/s). Peer: per (tip, psi), the same Levenberg-Marquardt iteration on
Pinocchio's forward kinematics and frame Jacobians (NumPy; Jacobian of the arm-angle residual
by central differences), from the same number of starts, then M by ``pinocchio.crba`` and the
measure by the reduced modal formula in NumPy. Medians of ``--repeats`` runs, compile time
excluded (reported separately).

    PYTHONPATH=src python scripts/general_benchmark.py --tips 64 --angles 36

``--free-joint`` instead times the free-joint route (the default for TALOS) against the
multi-start route, first calls and warm rates, in one run.
The per-stage lines (branch tables alone, the per-psi
evaluation from given tables alone) say where the time goes.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import racjax  # noqa: E402
from racjax.batch import general as bg  # noqa: E402
from racjax.ik import general as gik  # noqa: E402

ROBOTS = Path(
    importlib.metadata.distribution("example-robot-data").locate_file(
        "cmeel.prefix/share/example-robot-data/robots"
    )
)
TIP = "gripper_left_base_link"
PASSIVE = {"torso_1_joint": (4.0e4, 8.0), "torso_2_joint": (6.0e4, 12.0)}
LOCKED = {"arm_left_5_joint": 0.4, "arm_left_6_joint": -0.3, "arm_left_7_joint": 0.2}


def talos():
    return racjax.load_urdf(
        ROBOTS / "talos_data/robots/talos_reduced.urdf", tip=TIP, passive=PASSIVE, locked=LOCKED
    )


def sample_tips(robot, n, seed=0):
    rng = np.random.default_rng(seed)
    qa = rng.uniform(-1.0, 1.0, (n, 4))
    fk = jax.jit(jax.vmap(lambda x: racjax.tip_position(robot, gik.with_active(robot, x))))
    return np.asarray(fk(jnp.asarray(qa)))


class PinPeer:
    """Pinocchio per call: the same LM IK and the reduced modal measure, one (tip, psi)."""

    def __init__(self, robot):
        import pinocchio as pin

        self.pin = pin
        self.robot = robot
        self.model = pin.buildModelFromXML(robot.urdf)
        locked = [
            j for j in range(1, self.model.njoints) if self.model.names[j] not in robot.joint_names
        ]
        q_ref = pin.neutral(self.model)
        for name, v in LOCKED.items():
            jm = self.model.joints[self.model.getJointId(name)]
            q_ref[jm.idx_q] = v
        self.model = pin.buildReducedModel(self.model, locked, q_ref)
        self.data = self.model.createData()
        self.fid = self.model.getFrameId(TIP)
        self.ids = [self.model.getJointId(n) for n in robot.joint_names]
        self.active = list(robot.active_index)
        self.passive = list(robot.passive_index)
        self.rest = np.asarray(robot.rest_configuration())
        self.elbow = self.ids[gik._structure(robot)[1]]
        pin.forwardKinematics(self.model, self.data, self._pq(self.rest))
        self.s = self.data.oMi[self.ids[self.active[0]]].translation.copy()

    def _pq(self, q):
        out = np.zeros(self.model.nq)
        for k, j in enumerate(self.ids):
            out[self.model.joints[j].idx_q] = q[k]
        return out

    def _residual(self, qa, tip, psi):
        pin = self.pin
        q = self.rest.copy()
        q[self.active] = qa
        pin.forwardKinematics(self.model, self.data, self._pq(q))
        pin.updateFramePlacements(self.model, self.data)
        r = self.data.oMf[self.fid].translation - tip
        n = (tip - self.s) / np.linalg.norm(tip - self.s)
        g = np.array([0.0, 0.0, -1.0])
        u = g - (g @ n) * n
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        x = self.data.oMi[self.elbow].translation - self.s
        x = x - (x @ n) * n
        a = np.arctan2(x @ v, x @ u) - psi
        a = a - 2 * np.pi * np.round(a / (2 * np.pi))
        return np.append(r, np.linalg.norm(x) * a), q

    def solve(self, tip, psi, qa, steps):
        for _ in range(steps):
            r, _ = self._residual(qa, tip, psi)
            J = np.empty((4, 4))
            for k in range(4):
                d = np.zeros(4)
                d[k] = 1e-7
                J[:, k] = (
                    self._residual(qa + d, tip, psi)[0] - self._residual(qa - d, tip, psi)[0]
                ) / 2e-7
            dq = -np.linalg.solve(J.T @ J + (r @ r) * np.eye(4), J.T @ r)
            dq *= min(1.0, 0.5 / max(np.abs(dq).max(), 1e-300))
            qa = qa + dq
        return qa, self._residual(qa, tip, psi)

    def measure(self, q):
        pin = self.pin
        pq = self._pq(q)
        M = pin.crba(self.model, self.data, pq)
        M = np.triu(M) + np.triu(M, 1).T
        perm = [self.model.joints[j].idx_v for j in self.ids]
        M = M[np.ix_(perm, perm)]
        J = pin.computeFrameJacobian(self.model, self.data, pq, self.fid, pin.LOCAL_WORLD_ALIGNED)
        J = J[:3][:, perm]
        a, p = self.active, self.passive
        Maa, Map, Mpp = M[np.ix_(a, a)], M[np.ix_(a, p)], M[np.ix_(p, p)]
        Jv, Jp = J[:, a], J[:, p]
        X = np.linalg.solve(Maa, np.hstack([Map, Jv.T]))
        G = Jv @ X[:, : len(p)]
        S = Mpp - Map.T @ X[:, : len(p)]
        kp = np.asarray(self.robot.stiffness)
        ki = 1 / np.sqrt(kp)
        mu, V = np.linalg.eigh(ki[:, None] * S * ki[None, :])
        phi = ki[:, None] * V[:, ::-1] / np.sqrt(mu[::-1])[None, :]
        c, b = ((Jp - G) @ phi).T, (G @ phi).T
        return np.array(
            [np.linalg.eigvalsh(-np.outer(ci, bi) - np.outer(bi, ci))[0] for ci, bi in zip(c, b)]
        )

    def evaluate(self, tip, psi, starts):
        """Best measure over the branches from the starts (LM as in racjax's refine stage)."""
        best = -np.inf
        for q0 in starts:
            _, (r, q) = self.solve(tip, psi, q0, bg.REFINE_STEPS)
            if np.abs(r).max() <= gik.TIP_TOL:
                best = max(best, self.measure(q)[0])
        return best


def median_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def stages(robot, tips, psi, repeats):
    """(table tips/s, per-psi evaluations/s from given tables) of the general route."""
    tj, pj = jnp.asarray(tips), jnp.asarray(psi)
    ev = jax.jit(
        lambda tb: jax.vmap(lambda t: jax.vmap(lambda p: bg.evaluate(robot, t, p))(pj))(tb)
    )
    tb = jax.block_until_ready(bg.tables(robot, tj))
    jax.block_until_ready(ev(tb))
    t_tab = median_time(lambda: jax.block_until_ready(bg.tables(robot, tj)), repeats)
    t_ev = median_time(lambda: jax.block_until_ready(ev(tb)), repeats)
    return tips.shape[0] / t_tab, tips.shape[0] * psi.size / t_ev


def unit_costs(robot, lanes, repeats):
    """(LM steps/s, measures/s) over ``lanes`` independent lanes: one Levenberg-Marquardt step of
    the general IK (12 steps timed) and one modal analysis + measure, the two units every
    (tip, psi, branch) of the route pays; the route's rate is bounded by them."""
    from racjax.rac.measure import measure_from_factors
    from racjax.rac.modal import modal_analysis

    rng = np.random.default_rng(1)
    tips = jnp.asarray(sample_tips(robot, lanes, seed=3))
    psi = jnp.asarray(rng.uniform(0, 2 * np.pi, lanes))
    qa = jnp.asarray(rng.uniform(-1, 1, (lanes, 4)))
    lm = jax.jit(jax.vmap(lambda t, p, q: gik.solve(robot, t, p, q, 12)[0]))
    meas = jax.jit(
        jax.vmap(lambda a: measure_from_factors(modal_analysis(robot, gik.with_active(robot, a))))
    )
    jax.block_until_ready(lm(tips, psi, qa))
    jax.block_until_ready(meas(qa))
    t_lm = median_time(lambda: jax.block_until_ready(lm(tips, psi, qa)), repeats)
    t_me = median_time(lambda: jax.block_until_ready(meas(qa)), repeats)
    return 12 * lanes / t_lm, lanes / t_me


def run_racjax(robot, tips, psi, args, label):
    t0 = time.perf_counter()
    res = racjax.measure_on_grid(robot, tips, psi)
    print(f"[{label}] measure_on_grid compile + first run: {time.perf_counter() - t0:.1f} s")
    t = median_time(lambda: racjax.measure_on_grid(robot, tips, psi), args.repeats)
    n = tips.shape[0] * psi.size
    print(
        f"[{label}] racjax general route: {n / t:.3g} (tip, psi) evaluations/s (median of "
        f"{args.repeats}; {res.valid.mean():.0%} valid)"
    )
    tab, ev = stages(robot, tips, psi, args.repeats)
    print(
        f"[{label}]   stages: branch tables {tab:.3g} tips/s "
        f"({bg.SEGMENTS} multi-starts x {len(gik.SEEDS)} seeds x {bg.SEED_STEPS} steps + "
        f"continuation per tip); per-psi evaluation from the tables {ev:.3g} evaluations/s"
    )
    if args.resolver:
        t0 = time.perf_counter()
        racjax.best_arm_angle(robot, tips)
        print(f"[{label}] best_arm_angle compile + first run: {time.perf_counter() - t0:.1f} s")
        t = median_time(lambda: racjax.best_arm_angle(robot, tips), args.repeats)
        print(
            f"[{label}] best_arm_angle: {tips.shape[0] / t:.3g} tips/s (median of {args.repeats})"
        )
    return res


def compare_free_joint(robot, tips, psi, args):
    """The free-joint route (the default where the arm decomposes) against the multi-start LM
    route in the same run: measure_on_grid ((tip, psi)/s) and best_arm_angle (tips/s), first
    call (compile + run) and warm medians; the multi-start grid is ``batch.general.grid_chunk``,
    its resolver ``best_arm_angle(..., method="general-multistart")``."""
    tj, pj = jnp.asarray(tips), jnp.asarray(psi)
    n = tips.shape[0] * psi.size
    load = lambda: f"load average {os.getloadavg()[0]:.1f}"
    rates = {}
    for name, fn, count in (
        (
            "free-joint measure_on_grid",
            lambda: racjax.measure_on_grid(robot, tips, psi, method="free-joint"),
            n,
        ),
        (
            "multi-start measure_on_grid",
            lambda: jax.block_until_ready(bg.grid_chunk(robot, tj, pj)),
            n,
        ),
        ("free-joint best_arm_angle", lambda: racjax.best_arm_angle(robot, tips), len(tips)),
        (
            "multi-start best_arm_angle",
            lambda: racjax.best_arm_angle(robot, tips, method="general-multistart"),
            len(tips),
        ),
    ):
        t0 = time.perf_counter()
        fn()
        first = time.perf_counter() - t0
        t = median_time(fn, args.repeats)
        rates[name] = count / t
        unit = "(tip, psi)/s" if "grid" in name else "tips/s"
        print(
            f"{name}: first call {first:.1f} s, warm {count / t:.3g} {unit} (median of "
            f"{args.repeats}; {load()})"
        )
    for what in ("measure_on_grid", "best_arm_angle"):
        ratio = rates[f"free-joint {what}"] / rates[f"multi-start {what}"]
        print(f"{what}: free-joint / multi-start = {ratio:.3g}x")
    from racjax.batch import soa

    q = jnp.asarray(np.random.default_rng(1).uniform(-np.pi, np.pi, (4096, 4)))
    keep = jnp.ones(4096, bool)
    kernel = lambda: jax.block_until_ready(soa.measure_batch(robot, q, keep))
    kernel()
    print(
        f"measure kernel (structure of arrays, 4096 lanes): "
        f"{4096 / median_time(kernel, args.repeats):.3g} configurations/s ({load()})"
    )
    print(
        f"peer: Pinocchio crba + joint Jacobians + tip frame Jacobian, one configuration per "
        f"Python call: {pinocchio_loop(PinPeer(robot), 20_000, args.repeats):.3g} calls/s "
        f"({load()})"
    )


def pinocchio_loop(peer, n, repeats):
    """Calls/s of Pinocchio's C++ ``crba`` + ``computeJointJacobians`` + the tip frame's
    Jacobian on the same reduced model, one random configuration per Python call."""
    pin = peer.pin
    rng = np.random.default_rng(2)
    qs = []
    for _ in range(n):
        q = peer.rest.copy()
        q[peer.active] = rng.uniform(-np.pi, np.pi, 4)
        qs.append(peer._pq(q))

    def loop():
        for pq in qs:
            pin.crba(peer.model, peer.data, pq)
            pin.computeJointJacobians(peer.model, peer.data, pq)
            pin.updateFramePlacements(peer.model, peer.data)
            pin.getFrameJacobian(peer.model, peer.data, peer.fid, pin.LOCAL_WORLD_ALIGNED)

    return n / median_time(loop, repeats)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tips", type=int, default=64)
    ap.add_argument("--angles", type=int, default=36)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--peer-evals", type=int, default=40)
    ap.add_argument("--resolver", action="store_true", help="also time best_arm_angle")
    ap.add_argument(
        "--free-joint",
        action="store_true",
        help="only compare the free-joint route with the multi-start route (same run)",
    )
    args = ap.parse_args()
    robot = talos()
    tips = sample_tips(robot, args.tips)
    psi = np.linspace(0, 2 * np.pi, args.angles, endpoint=False)
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs "
        f"(load average {os.getloadavg()[0]:.1f}), python {platform.python_version()}, "
        f"jax {jax.__version__}, numpy {np.__version__}, racjax {racjax.__version__}, float64; "
        f"{args.tips} tips x {args.angles} arm angles"
    )
    if args.free_joint:
        compare_free_joint(robot, tips, psi, args)
        return
    lm, me = unit_costs(robot, 100_000, args.repeats)
    print(
        f"unit costs over 1e5 lanes: one LM step {lm:.3g} lanes/s, one modal analysis + measure "
        f"{me:.3g} configurations/s"
    )
    run_racjax(robot, tips, psi, args, "current")
    peer = PinPeer(robot)
    tables = bg.tables(robot, jnp.asarray(tips[:1]))
    k = 0
    t0 = time.perf_counter()
    for i in range(args.peer_evals):
        p = psi[i % psi.size]
        starts = np.asarray(tables.q[0, :, round(p / (2 * np.pi / bg.TABLE_SIZE)) % bg.TABLE_SIZE])
        starts = starts[np.isfinite(starts[:, 0])]
        peer.evaluate(tips[0], p, starts)
        k += 1
    tp = (time.perf_counter() - t0) / k
    print(
        f"Pinocchio-per-call peer (warm-started from racjax's branch table, IK + measure only): "
        f"{1 / tp:.3g} (tip, psi) evaluations/s"
    )


if __name__ == "__main__":
    main()
