#!/usr/bin/env python
"""(tip, arm angle) evaluations per second of the RAC measure, racjax and its peers side by side.

Every evaluation includes the arm-angle IK, the dynamics (M, J) and the measure of eq. 22 with
the natural frequency, in float64, for the paper's robot (any shoulder-elbow URDF with
``--urdf``/``--passive``). Routes:

* racjax fast: ``measure_on_grid(method="fast")``, the fused kernel of racjax.batch.fast_kernel;
* racjax generic: ``measure_on_grid(method="generic")``, jit(vmap(arm_angle_ik + modal_analysis));
* Pinocchio: per configuration, scalar IK + ``pin.crba`` + ``pin.computeJointJacobians`` /
  ``pin.getFrameJacobian`` + the closed form of the reduced route (docs/theory.md);
* SciPy state space: per configuration, scalar IK + Pinocchio M, J + the literal eqs. 8-17
  (``scipy.linalg.eig`` with left eigenvectors, residues by eq. 17, eigvalsh of R + R^T);
* NumPy batch: vectorised IK, forward kinematics, M (B, N, N) and J (B, 3, N), batched
  ``np.linalg.solve`` and the closed form.

Each peer's measure is compared with racjax fast on the same pairs (column "max rel. diff").
Timings are medians of repeats after a warm-up (which includes jit compilation). The peak
resident memory of a large ``measure_on_grid`` run and of a streamed 1e8-evaluation map
(``measure_chunks`` with a per-tip reduction, as a mapper does) is measured in subprocesses.

    python scripts/benchmark.py [--quick] [--repeats R]
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import subprocess
import sys
import time

import numpy as np

import racjax

# ------------------------------------------------------------------------------------------
# workload


def reachable_tips(robot, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) tips uniformly in a shell around the shoulder, well inside the reach."""
    rng = np.random.default_rng(seed)
    s = np.asarray(racjax.shoulder_frame(robot)[0])
    l2 = np.linalg.norm(np.asarray(robot.origin_xyz[robot.arm_joints[3]]))
    l3 = np.linalg.norm(np.asarray(robot.tip_xyz))
    lo, hi = abs(l2 - l3) + 0.1 * min(l2, l3), 0.95 * (l2 + l3)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = np.cbrt(rng.uniform(lo**3, hi**3, size=n))
    return s + r[:, None] * d


def arm_angles(K: int) -> np.ndarray:
    return np.linspace(-np.pi, np.pi, K, endpoint=False)


def timed(fn, repeats: int) -> float:
    """Median wall time of fn() over ``repeats`` runs after one warm-up run, s."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


# ------------------------------------------------------------------------------------------
# shared NumPy pieces of the peers: IK (scalar and batched) and the closed form


class ArmConstants:
    """Tip-independent quantities of the arm-angle IK (as racjax.arm_angle_ik), NumPy."""

    def __init__(self, robot):
        lv = robot.numpy()
        s1, s2, s3, el = robot.arm_joints
        s, W_R_base = (np.asarray(x) for x in racjax.shoulder_frame(robot))
        self.s, self.W_R_base = s, W_R_base
        self.u0, self.R_e, self.a_e, self.f0 = (
            lv["origin_xyz"][el],
            lv["origin_rot"][el],
            lv["axis"][el],
            lv["tip_xyz"],
        )
        self.l2, self.l3 = np.linalg.norm(self.u0), np.linalg.norm(self.f0)
        u_e = self.R_e.T @ self.u0
        self.along = (self.a_e @ u_e) * (self.a_e @ self.f0)
        self.A = u_e @ self.f0 - self.along
        self.B = u_e @ np.cross(self.a_e, self.f0)
        a1, a2, a3 = lv["axis"][[s1, s2, s3]]
        a12 = np.cross(a1, a2)
        self.sigma = np.sign(a3 @ a12)
        self.E = np.stack([a1, a2, a12], axis=1)
        self.arm = (s1, s2, s3, el)
        self.rest = np.asarray(robot.rest_configuration())
        self.passive = np.asarray(robot.passive_index)
        self.active = np.asarray(robot.active_index)
        self.kp, self.kv = lv["stiffness"], lv["damping"]
        # Plain-float copies for the scalar IK.
        WE = W_R_base @ self.E
        self.WE_cols = tuple(tuple(float(x) for x in WE[:, i]) for i in range(3))
        self.E_cols = tuple(tuple(float(x) for x in self.E[:, i]) for i in range(3))
        self.R_e_rows = tuple(tuple(float(x) for x in row) for row in self.R_e)
        self.s_t, self.u0_t, self.f0_t, self.a_e_t = (
            tuple(float(x) for x in v) for v in (s, self.u0, self.f0, self.a_e)
        )
        self.q5_offset = math.atan2(self.B, self.A)
        self.rho = math.hypot(self.A, self.B)


def _rodrigues(a, c, s):
    """(..., 3, 3) rotation about unit axis a (3,) with cos c, sin s (...)."""
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    c = np.asarray(c)[..., None, None]
    s = np.asarray(s)[..., None, None]
    return c * np.eye(3) + s * K + (1.0 - c) * np.outer(a, a)


def _normalise(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _triad(x, y):
    t1 = _normalise(x)
    t2 = _normalise(y - np.sum(y * t1, -1, keepdims=True) * t1)
    return np.stack([t1, t2, np.cross(t1, t2)], axis=-1)


def ik_batch(k: ArmConstants, tips: np.ndarray, psi: np.ndarray):
    """Vectorised arm-angle IK: tips (B, 3), psi (B,) -> q (B, N), reachable (B,)."""
    d = tips - k.s
    dist = np.linalg.norm(d, axis=-1)
    ok = (dist > abs(k.l2 - k.l3)) & (dist < k.l2 + k.l3)
    n = d / dist[:, None]
    g = np.where(
        (np.linalg.norm(np.cross(n, [0.0, 0.0, -1.0]), axis=-1) < 1e-6)[:, None],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, -1.0],
    )
    u = _normalise(g - np.sum(g * n, -1, keepdims=True) * n)
    v = np.cross(n, u)
    a = (k.l2**2 - k.l3**2 + dist**2) / (2.0 * dist)
    h = np.sqrt(np.maximum(k.l2**2 - a**2, 0.0))
    e = k.s + a[:, None] * n + h[:, None] * (np.cos(psi)[:, None] * u + np.sin(psi)[:, None] * v)
    rhs = 0.5 * (dist**2 - k.l2**2 - k.l3**2) - k.along
    rho = math.hypot(k.A, k.B)
    q5 = math.atan2(k.B, k.A) - np.arccos(np.clip(rhs / rho, -1.0, 1.0))
    q5 = np.arctan2(np.sin(q5), np.cos(q5))
    body_tip = k.u0 + np.einsum(
        "ij,bjk,k->bi", k.R_e, _rodrigues(k.a_e, np.cos(q5), np.sin(q5)), k.f0
    )
    R_sh = np.einsum(
        "ji,bjk,blk->bil",
        k.W_R_base,
        _triad(e - k.s, d),
        _triad(np.broadcast_to(k.u0, body_tip.shape), body_tip),
    )
    Q = np.einsum("ji,bjk,kl->bil", k.E, R_sh, k.E)
    t2 = np.arctan2(Q[:, 0, 2], np.hypot(Q[:, 0, 0], Q[:, 0, 1]))
    t1 = np.arctan2(-Q[:, 1, 2], Q[:, 2, 2])
    t3 = k.sigma * np.arctan2(-Q[:, 0, 1], Q[:, 0, 0])
    q = np.repeat(k.rest[None], len(tips), axis=0)
    q[:, list(k.arm)] = np.stack([t1, t2, t3, q5], axis=-1)
    return q, ok


def _vdot(x, y):
    return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]


def _vcross(x, y):
    return (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])


def _vnorm(x):
    n = math.sqrt(_vdot(x, x))
    return (x[0] / n, x[1] / n, x[2] / n)


def _vtriad(x, y):
    """Columns (t1, t2, t3) of racjax.ik.arm_angle._triad, as three tuples."""
    t1 = _vnorm(x)
    yt = _vdot(y, t1)
    t2 = _vnorm((y[0] - yt * t1[0], y[1] - yt * t1[1], y[2] - yt * t1[2]))
    return t1, t2, _vcross(t1, t2)


def ik_scalar(k: ArmConstants, tip, psi: float):
    """The same IK for one configuration in plain Python floats (fair to per-call peers)."""
    s = k.s_t
    tip = (float(tip[0]), float(tip[1]), float(tip[2]))
    d = (tip[0] - s[0], tip[1] - s[1], tip[2] - s[2])
    dist = math.sqrt(_vdot(d, d))
    if not (abs(k.l2 - k.l3) < dist < k.l2 + k.l3):
        return None, False
    n = (d[0] / dist, d[1] / dist, d[2] / dist)
    nxg = _vcross(n, (0.0, 0.0, -1.0))
    g = (0.0, 1.0, 0.0) if math.sqrt(_vdot(nxg, nxg)) < 1e-6 else (0.0, 0.0, -1.0)
    gn = _vdot(g, n)
    u = _vnorm((g[0] - gn * n[0], g[1] - gn * n[1], g[2] - gn * n[2]))
    v = _vcross(n, u)
    a = (k.l2**2 - k.l3**2 + dist**2) / (2.0 * dist)
    h = math.sqrt(max(k.l2**2 - a * a, 0.0))
    cp, sp = math.cos(psi), math.sin(psi)
    es = tuple(a * n[i] + h * (cp * u[i] + sp * v[i]) for i in range(3))  # elbow - shoulder
    rhs = 0.5 * (dist**2 - k.l2**2 - k.l3**2) - k.along
    q5 = k.q5_offset - math.acos(min(1.0, max(-1.0, rhs / k.rho)))
    q5 = math.atan2(math.sin(q5), math.cos(q5))
    c5, s5 = math.cos(q5), math.sin(q5)
    ae, f0, u0, Re = k.a_e_t, k.f0_t, k.u0_t, k.R_e_rows
    af = _vdot(ae, f0)
    axf = _vcross(ae, f0)
    rot_f0 = tuple(c5 * f0[i] + s5 * axf[i] + (1.0 - c5) * af * ae[i] for i in range(3))
    body_tip = tuple(u0[i] + _vdot(Re[i], rot_f0) for i in range(3))
    Tw = _vtriad(es, d)
    Tb = _vtriad(u0, body_tip)
    # R_sh = W_R_base^T (sum_c Tw_c Tb_c^T); Q = E^T R_sh E = (W_R_base E)^T (sum ...) E.
    TwE = [[_vdot(k.WE_cols[i], Tw[c]) for c in range(3)] for i in range(3)]
    TbE = [[_vdot(k.E_cols[j], Tb[c]) for c in range(3)] for j in range(3)]
    Q = [[sum(TwE[i][c] * TbE[j][c] for c in range(3)) for j in range(3)] for i in range(3)]
    t2 = math.atan2(Q[0][2], math.hypot(Q[0][0], Q[0][1]))
    t1 = math.atan2(-Q[1][2], Q[2][2])
    t3 = k.sigma * math.atan2(-Q[0][1], Q[0][0])
    q = k.rest.copy()
    q[list(k.arm)] = (t1, t2, t3, q5)
    return q, True


def closed_form_single(k: ArmConstants, M, J):
    """Closed form for one configuration (one LAPACK solve, scalar math for m = 1)."""
    p, a = k.passive, k.active
    M_ap = M[np.ix_(a, p)]
    J_v = J[:, a]
    X = np.linalg.solve(M[np.ix_(a, a)], M_ap)
    G = J_v @ X
    S = M[np.ix_(p, p)] - M_ap.T @ X
    if len(p) > 1:
        return closed_form(k, M, J)
    S = float(S[0, 0])
    c = (J[:, p] - G)[:, 0] / math.sqrt(S)
    b = G[:, 0] / math.sqrt(S)
    cb = _vdot(c, b)
    norms = math.sqrt(_vdot(c, c) * _vdot(b, b))
    if cb < 0:
        cx = _vcross(c, b)
        w = -_vdot(cx, cx) / (norms - cb)
    else:
        w = -cb - norms
    return np.array([w]), np.array([math.sqrt(k.kp[0] / S)])


def rank_one(c, b):
    """lambda_min(R + R^T) for R = -c b^T, cancellation-free, (..., 3) -> (...)."""
    cb = np.sum(c * b, -1)
    norms = np.linalg.norm(c, axis=-1) * np.linalg.norm(b, axis=-1)
    cross2 = np.sum(np.cross(c, b) ** 2, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(cb < 0, -cross2 / (norms - cb), -cb - norms)


def closed_form(k: ArmConstants, M, J):
    """Closed-form measure and omega from M (..., N, N), J (..., 3, N): (..., m) each."""
    p, a = k.passive, k.active
    M_aa = M[..., a[:, None], a[None, :]]
    M_ap = M[..., a[:, None], p[None, :]]
    M_pp = M[..., p[:, None], p[None, :]]
    J_v, J_p = J[..., :, a], J[..., :, p]
    X = np.linalg.solve(M_aa, M_ap)  # (..., n, m)
    G = J_v @ X
    S = M_pp - np.swapaxes(M_ap, -1, -2) @ X
    kis = 1.0 / np.sqrt(k.kp)
    mu, V = np.linalg.eigh(kis[:, None] * S * kis[None, :])
    mu, V = mu[..., ::-1], V[..., ::-1]
    phi = kis[:, None] * V / np.sqrt(mu)[..., None, :]
    c = np.swapaxes((J_p - G) @ phi, -1, -2)
    b = np.swapaxes(G @ phi, -1, -2)
    return rank_one(c, b), 1.0 / np.sqrt(mu)


# ------------------------------------------------------------------------------------------
# peers


class PinocchioPeer:
    """Per-configuration M and J from Pinocchio (nq = 2 for continuous joints)."""

    def __init__(self, robot):
        import pinocchio as pin

        self.pin = pin
        self.model = pin.buildModelFromXML(robot.urdf)
        self.data = self.model.createData()
        self.fid = self.model.getFrameId(robot.tip_name)
        joints = [self.model.joints[self.model.getJointId(n)] for n in robot.joint_names]
        self.iq = [(j.idx_q, j.nq) for j in joints]
        self.perm = np.array([j.idx_v for j in joints])

    def M_J(self, q):
        pin = self.pin
        qp = np.zeros(self.model.nq)
        for (iq, nq), x in zip(self.iq, q):
            if nq == 2:
                qp[iq], qp[iq + 1] = math.cos(x), math.sin(x)
            else:
                qp[iq] = x
        M = pin.crba(self.model, self.data, qp)
        M = np.triu(M) + np.triu(M, 1).T
        pin.computeJointJacobians(self.model, self.data, qp)
        pin.updateFramePlacements(self.model, self.data)
        J = pin.getFrameJacobian(
            self.model, self.data, self.fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )[:3]
        return M[np.ix_(self.perm, self.perm)], J[:, self.perm]


def pinocchio_closed_form(k, peer, tips, psis):
    w = np.full((len(tips), len(k.passive)), np.nan)
    om = np.full_like(w, np.nan)
    for i, (tip, psi) in enumerate(zip(tips, psis)):
        q, ok = ik_scalar(k, tip, psi)
        if ok:
            M, J = peer.M_J(q)
            w[i], om[i] = closed_form_single(k, M, J)
    return w, om


def scipy_state_space(k, peer, tips, psis):
    """Literal eqs. 8-17 with scipy.linalg.eig per configuration."""
    import scipy.linalg as sl

    N, m = len(k.rest), len(k.passive)
    D = np.zeros((N, N))
    K = np.zeros((N, N))
    D[k.passive, k.passive] = k.kv
    K[k.passive, k.passive] = k.kp
    w = np.full((len(tips), m), np.nan)
    om = np.full_like(w, np.nan)
    for i, (tip, psi) in enumerate(zip(tips, psis)):
        q, ok = ik_scalar(k, tip, psi)
        if not ok:
            continue
        M, J = peer.M_J(q)
        Minv = np.linalg.inv(M)
        A = np.block([[-Minv @ D, -Minv @ K], [np.eye(N), np.zeros((N, N))]])  # eq. 8
        E_a = np.zeros((N, len(k.active)))
        E_a[k.active, np.arange(len(k.active))] = 1.0
        B = np.vstack([Minv @ E_a @ J[:, k.active].T, np.zeros((N, 3))])  # eq. 9
        C = np.hstack([np.zeros((3, N)), J])  # eq. 10
        lam, vl, vr = sl.eig(A, left=True, right=True)
        order = np.argsort(-np.abs(lam))[: 2 * m]
        upper = order[np.argsort(-lam[order].imag)][:m]
        Rs = []
        for j in upper:  # eq. 17 with v* u = 1
            u, v = vr[:, j], vl[:, j]
            r = np.outer(C @ u, v.conj() @ B) / (v.conj() @ u)
            Rs.append(-2.0 * np.real(np.conj(lam[j]) * r))
        omega = np.abs(lam[upper])
        srt = np.argsort(omega)
        om[i] = omega[srt]
        w[i] = [np.linalg.eigvalsh(Rs[j] + Rs[j].T)[0] for j in srt]  # eq. 22
    return w, om


def numpy_batch(robot, k, tips, psis):
    """Vectorised IK + FK + M (B, N, N) + J (B, 3, N) + closed form."""
    lv = robot.numpy()
    q, ok = ik_batch(k, tips, psis)
    B, N = q.shape
    W_R = np.broadcast_to(np.eye(3), (B, 3, 3))
    W_p = np.zeros((B, 3))
    Rs, ps = [], []
    for i in range(N):
        W_p = W_p + W_R @ lv["origin_xyz"][i]
        W_R = (
            W_R @ lv["origin_rot"][i] @ _rodrigues(lv["axis"][i], np.cos(q[:, i]), np.sin(q[:, i]))
        )
        Rs.append(W_R)
        ps.append(W_p)
    W_R = np.stack(Rs, 1)  # (B, N, 3, 3)
    W_p = np.stack(ps, 1)  # (B, N, 3)
    W_axis = np.einsum("bnij,nj->bni", W_R, lv["axis"])
    W_com = W_p + np.einsum("bnij,nj->bni", W_R, lv["link_com"])
    W_tip = W_p[:, -1] + np.einsum("bij,j->bi", W_R[:, -1], lv["tip_xyz"])
    M = np.zeros((B, N, N))
    for i in range(N):
        Jc = np.cross(W_axis[:, : i + 1], W_com[:, i, None] - W_p[:, : i + 1])  # (B, i+1, 3)
        Jw = W_axis[:, : i + 1]
        W_I = W_R[:, i] @ lv["link_inertia"][i] @ np.swapaxes(W_R[:, i], -1, -2)
        M[:, : i + 1, : i + 1] += lv["link_mass"][i] * Jc @ np.swapaxes(
            Jc, -1, -2
        ) + Jw @ W_I @ np.swapaxes(Jw, -1, -2)
    J = np.swapaxes(np.cross(W_axis, W_tip[:, None] - W_p), -1, -2)  # (B, 3, N)
    M = np.where(ok[:, None, None], M, np.eye(N))
    w, om = closed_form(k, M, J)
    return np.where(ok[:, None], w, np.nan), np.where(ok[:, None], om, np.nan)


# ------------------------------------------------------------------------------------------
# peak memory (subprocess, so that the figure is that run's alone)

MEMORY_CHILD = r"""
import json, resource, sys, numpy as np, racjax
from racjax.batch.grid import measure_chunks


def peak_mib():
    # VmHWM: this process's own high-water RSS. ru_maxrss is the fallback; on Linux it can
    # carry the forking parent's high-water mark across exec, so it is only an upper bound.
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


mode, T, K = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
robot = racjax.paper_robot()
rng = np.random.default_rng(0)
tips = np.array([0.2, 0.0, 0.0]) + rng.uniform(-0.5, 0.5, size=(T, 3))
psi = np.linspace(-np.pi, np.pi, K, endpoint=False)
racjax.measure_on_grid(robot, tips[:8], psi)  # compile first: count the runtime in "before"
base = peak_mib()
if mode == "full":  # the whole (T, K, m) result in memory
    res = racjax.measure_on_grid(robot, tips, psi)
    n_valid = int(res.valid.sum())
else:  # streamed: best measure per tip, as a mapper reduces each chunk
    best = np.full(T, np.nan)
    n_valid = 0
    for a, b, res in measure_chunks(robot, tips, psi):
        best[a:b] = np.nanmax(np.where(res.valid, res.measure[..., 0], -np.inf), axis=1)
        n_valid += int(res.valid.sum())
print(json.dumps({"evaluations": T * K, "valid": n_valid, "peak_mib": peak_mib(),
                  "before_mib": base,
                  "ru_maxrss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def peak_memory(mode: str, T: int, K: int) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", MEMORY_CHILD, mode, str(T), str(K)],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------------------


def machine() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import jax
    import scipy

    try:
        import pinocchio

        pin_version = pinocchio.__version__
    except ImportError:
        pin_version = "not installed"
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "cpu": cpu,
        "cores": cores,
        "jax_device": str(jax.devices()[0]),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "pinocchio": pin_version,
        "racjax": racjax.__version__,
        "load": " ".join(f"{x:.2f}" for x in os.getloadavg()),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="short run (smaller workloads)")
    parser.add_argument("--repeats", type=int, default=None, help="timed repeats (median)")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-RSS runs")
    args = parser.parse_args(argv)
    quick = args.quick
    repeats = args.repeats or (3 if quick else 5)
    robot = racjax.paper_robot()
    k = ArmConstants(robot)

    info = machine()
    print(f"# racjax benchmark, {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC")
    print("machine: {cpu}, {cores} cores, load {load}; jax device {jax_device}".format(**info))
    print(
        "versions: python {python}, jax {jax}, numpy {numpy}, scipy {scipy}, pinocchio "
        "{pinocchio}, racjax {racjax}".format(**info)
    )
    print(
        f"robot: {robot.name} (N = {robot.num_joints}, m = {robot.num_passive}), float64, "
        f"median of {repeats} after warm-up\n",
        flush=True,
    )

    # Peak memory first, while this process is still small (children inherit ru_maxrss).
    if not args.no_memory:
        print("peak resident memory of a fresh process (VmHWM; includes the JAX runtime):")
        K = 64
        for mode, T in (
            ("full", (1 << 15) if quick else (1 << 17)),
            ("streamed", (1 << 17) if quick else 1562500),
        ):
            r = peak_memory(mode, T, K)
            what = (
                "measure_on_grid, whole result kept"
                if mode == "full"
                else "measure_chunks, best per tip kept (mapper-style)"
            )
            print(
                f"  {what}: {r['evaluations']:.3g} evaluations -> peak RSS "
                f"{r['peak_mib']:.0f} MiB (after imports and compilation "
                f"{r['before_mib']:.0f} MiB; ru_maxrss {r['ru_maxrss_mib']:.0f} MiB)",
                flush=True,
            )
        print()
    # Accuracy column: every route against the generic per-configuration racjax path
    # (arm_angle_ik + modal_analysis) on a common sample of (tip, arm angle) pairs.
    n_check = 64 if quick else 128
    tips_c = reachable_tips(robot, n_check, seed=1)
    psi_c = np.random.default_rng(2).uniform(-np.pi, np.pi, n_check)

    def per_pair(method):
        return np.array(
            [
                racjax.measure_on_grid(robot, t[None], [p], method=method).measure[0, 0, 0]
                for t, p in zip(tips_c, psi_c)
            ]
        )

    ref = per_pair("generic")

    def rel_diff(w):
        return float(np.max(np.abs(w - ref) / np.abs(ref)))

    rows = []

    def report(name, evals, seconds, diff, note=""):
        rate = evals / seconds
        rows.append((name, evals, seconds, rate, diff, note))
        print(f"  {name}: {rate:.3g} evaluations/s ({evals} in {seconds * 1e3:.1f} ms)", flush=True)

    # racjax fast
    T, K = (8192, 64) if quick else (32768, 64)
    tips = reachable_tips(robot, T, seed=0)
    psi = arm_angles(K)
    sec = timed(lambda: racjax.measure_on_grid(robot, tips, psi, method="fast"), repeats)
    report(
        "racjax fast kernel (measure_on_grid)",
        T * K,
        sec,
        rel_diff(per_pair("fast")),
        f"{T} tips x {K} angles",
    )
    # racjax generic
    Tg, Kg = (256, 16) if quick else (1024, 16)
    sec = timed(
        lambda: racjax.measure_on_grid(robot, tips[:Tg], psi[::4][:Kg], method="generic"), repeats
    )
    report(
        "racjax generic jit(vmap) (method='generic')",
        Tg * Kg,
        sec,
        0.0,
        "5x5 matrix code per pair; the accuracy reference",
    )
    # Pinocchio
    try:
        peer = PinocchioPeer(robot)
    except ImportError:
        peer = None
    if peer is not None:
        n = 200 if quick else 1000
        tp, pp = reachable_tips(robot, n, seed=3), np.random.default_rng(4).uniform(-3, 3, n)
        sec = timed(lambda: pinocchio_closed_form(k, peer, tp, pp), repeats)
        w, _ = pinocchio_closed_form(k, peer, tips_c, psi_c)
        report(
            "Pinocchio CRBA + Jacobian + closed form",
            n,
            sec,
            rel_diff(w[:, 0]),
            "one configuration per call",
        )
        n = 100 if quick else 400
        sec = timed(lambda: scipy_state_space(k, peer, tp[:n], pp[:n]), repeats)
        w, _ = scipy_state_space(k, peer, tips_c, psi_c)
        report(
            "SciPy state space, eqs. 8-17 (scipy.linalg.eig)",
            n,
            sec,
            rel_diff(w[:, 0]),
            "one configuration per call; M, J from Pinocchio",
        )
    # NumPy batch
    nb = 16384 if quick else 65536
    tb, pb = reachable_tips(robot, nb, seed=5), np.random.default_rng(6).uniform(-3, 3, nb)
    sec = timed(lambda: numpy_batch(robot, k, tb, pb), repeats)
    w, _ = numpy_batch(robot, k, tips_c, psi_c)
    report(
        "NumPy batch (np.linalg over (B, 4, 4))",
        nb,
        sec,
        rel_diff(w[:, 0]),
        "vectorised over pairs",
    )

    print(
        "\n| route | evaluations / s | relative to racjax fast | max rel. diff of w vs "
        "generic | workload |"
    )
    print("|---|---:|---:|---:|---|")
    fast_rate = rows[0][3]
    for name, evals, _seconds, rate, diff, note in rows:
        print(
            f"| {name} | {rate:.3g} | {rate / fast_rate:.2g} | {diff:.1e} | {evals} evaluations"
            f"{', ' + note if note else ''} |"
        )

    return 0


if __name__ == "__main__":
    raise SystemExit(main())
