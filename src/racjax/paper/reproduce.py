"""Reproduction of the numerical example of the paper (section V, Figs. 3-9) and a summary.

:func:`reproduce` computes everything the paper reports for its 4-DOF arm on a 1-DOF flexible
waist, draws Figs. 3-9 (plus fig10, the closed-loop stability margin of :func:`margin_study`,
and fig11, a long closed-loop run at the worst configuration), and
writes ``summary.json`` / ``summary.md`` with the paper's value beside racjax's.

Conventions (:mod:`racjax.ik.arm_angle`): the arm angle psi parametrises the elbow circle of
a tip; the paper plots theta4 on the other shoulder branch, so its axis is
``paper theta4 = canonical theta4 + pi (mod 2 pi)`` (:func:`paper_theta4`). For the example tips
theta4 is a strictly increasing function of psi, so a psi sweep traces the paper's theta4 axis
once. The best (worst) configuration is the maximum (minimum) of w on a dense psi sweep
(:func:`racjax.measure_on_grid`) refined by the arm-angle search of
:mod:`racjax.redundancy.search` (safeguarded Halley steps, as in :func:`racjax.best_arm_angle`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from ..batch.grid import measure_on_grid
from ..batch.route import Kernel, route_of
from ..design import objective_on_pairs
from ..ik.arm_angle import arm_angle_ik, elbow_position, shoulder_frame, wrap_arm_angle
from ..model.robot import Robot
from ..model.urdf import paper_config, paper_robot
from ..plotting import check_figure_output
from ..rac.measure import rac_measure
from ..rbd.kinematics import joint_positions
from ..redundancy.resolver import refine_arm_angles
from ..redundancy.search import local_maxima, neighbours, parabola_vertex
from ..simulation import (
    closed_loop_eigenvalues,
    max_real_over_gains,
    release_state,
    simulate,
    stability_margin,
)
from ..util.files import atomic_output, check_replaceable
from . import figures as paper_figures
from .figures import FIG3_TIP, is_paper_tip

SEGMENT_START = (0.2, 0.1, -0.1)
SEGMENT_STOP = (0.2, 0.3, -0.4)
#: the paper's two robustness-peak ranges of Fig. 9 (paper theta4, rad)
PAPER_PEAK_RANGES = ((0.0, 0.5 * np.pi), (np.pi, 1.5 * np.pi))


@dataclass(frozen=True)
class Settings:
    """Resolution of a reproduction run.

    sweep: arm angles on the elbow circle per tip (Figs. 3, 4, 9). newton: most refinement
    steps of the best / worst angle (:func:`refine_extrema`; 0: the parabola vertex).
    sim_duration: s, Figs. 6-7; sim_samples: output samples; release_offset: initial tip
    offset, m (world frame; joints moved by J_v^+ offset, zero velocity, base at rest).
    long_duration: s, the long run of the worst case (0 skips it).
    margin_points: arm angles of the stability-margin study; margin_cap: largest multiplier.
    """

    sweep: int = 1440
    newton: int = 8
    sim_duration: float = 0.5
    sim_samples: int = 1001
    release_offset: tuple[float, float, float] = (
        0.002 / np.sqrt(3),
        0.002 / np.sqrt(3),
        -0.002 / np.sqrt(3),
    )
    long_duration: float = 2.0
    margin_points: int = 180
    margin_cap: float = 1e3
    rtol: float = 1e-8
    atol: float = 1e-10


#: the reduced setting of ``racjax reproduce --quick`` (tests): coarse sweeps, short runs
QUICK = Settings(
    sweep=240,
    newton=0,
    sim_duration=0.06,
    sim_samples=101,
    long_duration=0.0,
    margin_points=24,
    rtol=1e-6,
    atol=1e-8,
)


# -- the arm-angle sweep and the extremum refinement ----------------------------------------


def paper_theta4(robot: Robot, q) -> np.ndarray:
    """theta4 of the paper's joint branch: canonical shoulder rotation + pi, in [0, 2 pi)."""
    s3 = robot.arm_joints[2]
    return np.mod(np.asarray(q)[..., s3] + np.pi, 2.0 * np.pi)


@partial(jax.jit, static_argnames=())
def _ik_batch(robot: Robot, tips: jax.Array, psis: jax.Array):
    def one(tip, psi):
        q, ok = arm_angle_ik(robot, tip, psi)
        return q, elbow_position(robot, tip, psi)[0], ok

    return jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, None))(tips, psis)


def sweep(robot: Robot, tips, n: int) -> dict:
    """Measure, frequency, joints and elbow for every tip (T, 3) x n arm angles in [-pi, pi).

    Returns a dict of NumPy arrays: psi (n,) rad; measure, omega (T, n) (mode 1, m/N and rad/s);
    q (T, n, N) rad; elbow (T, n, 3) m; theta4 (T, n) paper branch, rad; valid (T, n).
    """
    tips = np.asarray(tips, np.float64).reshape(-1, 3)
    psi = np.linspace(-np.pi, np.pi, n, endpoint=False)
    grid = measure_on_grid(robot, tips, psi)
    q, elbow, _ = (np.asarray(x) for x in _ik_batch(robot, jnp.asarray(tips), jnp.asarray(psi)))
    return {
        "psi": psi,
        "measure": grid.measure[..., 0],
        "omega": grid.omega[..., 0],
        "q": q,
        "elbow": elbow,
        "theta4": paper_theta4(robot, q),
        "valid": grid.valid,
    }


def refine_extrema(
    robot: Robot, tips, samples, psi, maximise, steps: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """The sampled maximum (minimum) of w of P problems, refined by the arm-angle search.

    tips (P, 3) m; samples (P, n) w (mode 1, m/N, NaN where invalid) on the equally spaced
    arm angles psi (n,) rad of a :func:`sweep`; maximise (P,) bool (False: minimise). ``steps``:
    most safeguarded Halley steps of :func:`racjax.redundancy.search.refine_samples` (0: the
    vertex of the parabola through the three samples around the sampled extremum). Never worse
    than the best sample. Returns (psi (P,) in [0, 2 pi) rad, w (P,) m/N).
    """
    tips = np.asarray(tips, np.float64).reshape(-1, 3)
    psi = np.asarray(psi, np.float64)
    sign = np.where(np.asarray(maximise, bool), 1.0, -1.0)[:, None]
    f = sign * np.asarray(samples, np.float64)
    f = np.where(np.isfinite(f), f, -np.inf)
    i = np.argmax(f, axis=1)[:, None]
    fm, f0, fp = (np.asarray(x) for x in neighbours(jnp.asarray(f), jnp.asarray(i)))
    h = float(psi[1] - psi[0])
    if steps == 0:
        x = psi[i] + np.asarray(parabola_vertex(fm, f0, fp, h))
        w = objective_on_pairs(robot, tips, x[:, 0])
        return wrap_arm_angle(x[:, 0]), w
    x, w = refine_arm_angles(
        robot,
        *(jnp.asarray(a) for a in (tips, fm, f0, fp, psi[i], sign)),
        h,
        kernel=route_of(robot).analytic_kernel or Kernel.GENERIC,  # an analytic arm's
        num_iter=int(steps),
    )
    return wrap_arm_angle(np.asarray(x)[:, 0]), np.asarray(w)[:, 0]


@jax.jit
def _configuration_parts(robot: Robot, tip: jax.Array, psi: jax.Array):
    from ..rac.modal import modal_analysis

    q, ok = arm_angle_ik(robot, tip, psi)
    modes = modal_analysis(robot, q)
    return (
        q,
        ok,
        rac_measure(robot, q)[0],
        modes.omega[0],
        elbow_position(robot, tip, psi)[0],
        joint_positions(robot, q),
    )


def configuration(robot: Robot, tip, psi: float) -> dict:
    """Joints (canonical and paper branch), elbow, measure and frequency at (tip, psi).

    Keys: psi (rad, in [0, 2 pi)), q (N,) canonical branch, q_paper (N,) the paper's branch,
    theta4 (paper, rad), measure (m/N), omega (rad/s), elbow (3,) m, sticks (N + 1, 3) joint
    origins + tip, m.
    """
    tip = jnp.asarray(tip, robot.dtype)
    q, ok, w, omega, elbow, sticks = _configuration_parts(robot, tip, jnp.asarray(psi))
    if not bool(ok):
        raise ValueError(f"tip {np.asarray(tip).tolist()} is unreachable")
    s1, s2, s3, _ = robot.arm_joints
    q_np = np.asarray(q)
    q_paper = q_np.copy()
    q_paper[s1] = np.mod(q_np[s1] + np.pi, 2 * np.pi)
    q_paper[s2] = np.pi - q_np[s2]
    q_paper[s3] = np.mod(q_np[s3] + np.pi, 2 * np.pi)
    return {
        "psi": float(wrap_arm_angle(float(psi))),
        "q": q_np,
        "q_paper": q_paper,
        "theta4": float(paper_theta4(robot, q_np)),
        "measure": float(w),
        "omega": float(omega),
        "elbow": np.asarray(elbow),
        "sticks": np.asarray(sticks),
    }


def extrema(robot: Robot, tips, sw: dict, rows, maximise, newton: int) -> list[dict]:
    """:func:`configuration` at the max (min) of w of each requested sweep row, refined.

    tips (P, 3), rows (P,) indices into the sweep, maximise (P,) bool; ``newton``: most
    refinement steps (:func:`refine_extrema`; 0: the parabola vertex of the samples).
    """
    tips = np.asarray(tips, np.float64).reshape(-1, 3)
    samples = sw["measure"][np.asarray(rows)]
    psi, _ = refine_extrema(robot, tips, samples, sw["psi"], maximise, steps=newton)
    return [configuration(robot, t, p) for t, p in zip(tips, psi)]


def extremes(robot: Robot, tip, sw: dict, row: int, newton: int) -> tuple[dict, dict]:
    """(best, worst) :func:`configuration` of one tip from a sweep row."""
    best, worst = extrema(robot, [tip, tip], sw, [row, row], [True, False], newton)
    return best, worst


# -- closed loop at the best and worst configurations ---------------------------------------


def envelope(t: np.ndarray, e: np.ndarray, window: float) -> np.ndarray:
    """Running maximum of |e| over a trailing window (s): the envelope of an oscillation."""
    out = np.empty_like(e)
    j = 0
    for i in range(len(t)):
        while t[i] - t[j] > window:
            j += 1
        out[i] = e[j : i + 1].max()
    return out


def growth_rate(t: np.ndarray, err: np.ndarray, period: float) -> float:
    """Exponential growth rate (1/s) of the error envelope between its minimum and 30 % of its
    maximum (NaN when there is no such growth phase)."""
    env = envelope(t, err, period)
    i0 = int(np.argmin(env))
    top = np.flatnonzero(env[i0:] > 0.3 * env[i0:].max())
    if top.size == 0:
        return float("nan")
    i1 = i0 + int(top[0])
    sel = slice(i0 + (i1 - i0) // 4, i1)  # skip the turn-around near the minimum
    if i1 - i0 < 8:
        return float("nan")
    return float(np.polyfit(t[sel], np.log(env[sel]), 1)[0])


def closed_loop_case(
    robot: Robot, tip, conf: dict, Kp: float, Kv: float, settings: Settings
) -> dict:
    """Linearised eigenvalues, stability margin and a nonlinear release at one configuration.

    final_error is the largest tip error over the last 10 % of the run (the envelope of an
    oscillating error), m; growth_rate the fitted exponential rate of the error envelope, 1/s.
    """
    eig = closed_loop_eigenvalues(robot, conf["q"], Kp, Kv)
    q0 = release_state(robot, conf["q"], settings.release_offset)
    T = settings.sim_duration
    sim = simulate(
        robot,
        tip,
        q0,
        duration=T,
        samples=settings.sim_samples,
        Kp=Kp,
        Kv=Kv,
        rtol=settings.rtol,
        atol=settings.atol,
        stop_error=0.1,
    )
    err = np.linalg.norm(sim.tip_error, axis=1)
    tail = sim.t >= sim.t[-1] - 0.1 * T
    osc = eig.eigenvalues[np.argmax(np.abs(eig.eigenvalues.imag))]
    period = 2 * np.pi / max(abs(osc.imag), 1.0)
    return {
        "eig": eig,
        "sim": sim,
        "error": err,
        "stable": bool(eig.max_real < 0),
        "max_real": eig.max_real,
        "initial_error": float(err[0]),
        "final_error": float(err[tail].max()),
        "min_error": float(err.min()),
        "growth_rate": growth_rate(sim.t, err, period) if eig.max_real > 0 else None,
        "margin": stability_margin(robot, conf["q"], Kp, Kv, cap=settings.margin_cap),
    }


# -- beyond the paper: stability margin against the RAC measure -----------------------------


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation (average ranks for ties) of two (n,) samples."""

    def ranks(v):
        order = np.argsort(v, kind="mergesort")
        r = np.empty(len(v))
        r[order] = np.arange(len(v))
        _, inv, counts = np.unique(v, return_inverse=True, return_counts=True)
        sums = np.bincount(inv, weights=r)
        return (sums / counts)[inv]

    rx, ry = ranks(np.asarray(x)), ranks(np.asarray(y))
    rx, ry = rx - rx.mean(), ry - ry.mean()
    den = np.sqrt((rx @ rx) * (ry @ ry))
    return float(rx @ ry / den) if den > 0 else float("nan")


def margin_study(
    robot: Robot, sw: dict, row: int, n: int, Kp: float, Kv: float, cap: float
) -> dict:
    """Stability margin, max real part at the eq.-24 gains and w around the elbow circle.

    Uses n arm angles of row ``row`` of a :func:`sweep` (equally spaced indices). Returns NumPy
    arrays psi, theta4 (paper), measure, margin, max_real (n,), the Spearman correlations of w
    with the margin and with -max_real, and where stable and unstable configurations lie in w.
    """
    idx = np.unique(np.round(np.linspace(0, sw["psi"].size, n, endpoint=False)).astype(int))
    alphas = np.geomspace(1e-3, cap, 61)
    margin = np.full(idx.size, np.nan)
    max_real = np.full(idx.size, np.nan)
    stability_map = np.full((idx.size, alphas.size), np.nan)
    for j, k in enumerate(idx):
        if not sw["valid"][row, k]:
            continue
        q = sw["q"][row, k]
        margin[j] = stability_margin(robot, q, Kp, Kv, cap=cap)
        max_real[j] = closed_loop_eigenvalues(robot, q, Kp, Kv).max_real
        stability_map[j] = max_real_over_gains(robot, q, Kp, Kv, alphas)
    w = sw["measure"][row, idx]
    ok = np.isfinite(w) & np.isfinite(margin)
    stable = max_real < 0
    below_cap = ok & (margin < cap)
    return {
        "psi": sw["psi"][idx],
        "theta4": sw["theta4"][row, idx],
        "measure": w,
        "margin": margin,
        "max_real": max_real,
        "alphas": alphas,
        "max_real_map": stability_map,
        "spearman_margin": spearman(w[ok], margin[ok]),
        "spearman_max_real": spearman(w[ok], -max_real[ok]),
        "stable_fraction": float(np.mean(stable[ok])),
        "w_max_unstable": float(np.max(w[ok & ~stable])) if np.any(ok & ~stable) else None,
        "w_min_stable": float(np.min(w[ok & stable])) if np.any(ok & stable) else None,
        "capped_fraction": float(np.mean(margin[ok] >= cap)),
        "largest_margin_below_cap": float(margin[below_cap].max()) if below_cap.any() else None,
    }


# -- the whole reproduction -----------------------------------------------------------------


def segment_tips(points: int = 10) -> np.ndarray:
    """(points, 3) r_d1..r_dk equally spaced from SEGMENT_START to SEGMENT_STOP, m."""
    return np.linspace(SEGMENT_START, SEGMENT_STOP, points)


def _log(progress, msg: str) -> None:
    if progress:
        progress(msg)


def analyse(
    robot: Robot | None = None, settings: Settings = Settings(), progress=None, tip=None
) -> dict:
    """Every result of the reproduction as Python objects (no files). See :func:`reproduce`.

    ``tip`` (3,) m: the tip of Figs. 3-7, 10 and 11 (default the paper's :data:`FIG3_TIP`);
    the segment of Figs. 8-9 is always the paper's r_d1..r_d10.
    """
    robot = paper_robot() if robot is None else robot
    cfg = paper_config()
    Kp, Kv = float(cfg["controller"]["Kp"]), float(cfg["controller"]["Kv"])
    tip = np.asarray(FIG3_TIP if tip is None else tip, np.float64).reshape(3)
    if not np.all(np.isfinite(tip)):
        raise ValueError(f"tip {tip.tolist()} is not finite")
    seg = segment_tips(int(cfg["paper_results"].get("segment_points", 10)))
    t0 = time.perf_counter()
    sw = sweep(robot, np.concatenate([tip[None], seg]), settings.sweep)
    if not np.any(sw["valid"][0]):
        raise ValueError(f"tip {tip.tolist()} m: no valid (reachable, non-singular) arm angle")
    _log(
        progress,
        f"sweep of {len(seg) + 1} tips x {settings.sweep} arm angles "
        f"({time.perf_counter() - t0:.1f} s)",
    )
    t0 = time.perf_counter()
    n_seg = len(seg)
    confs = extrema(
        robot,
        np.concatenate([tip[None], tip[None], seg]),
        sw,
        [0, 0] + list(range(1, n_seg + 1)),
        [True, False] + [True] * n_seg,
        settings.newton,
    )
    best, worst, seg_best = confs[0], confs[1], confs[2:]
    _log(
        progress,
        f"best theta4 {best['theta4']:.3f} w {best['measure']:.3g}; worst theta4 "
        f"{worst['theta4']:.3f} w {worst['measure']:.3g} "
        f"({time.perf_counter() - t0:.1f} s)",
    )
    cases = {}
    for name, conf in (("best", best), ("worst", worst)):
        t0 = time.perf_counter()
        cases[name] = closed_loop_case(robot, tip, conf, Kp, Kv, settings)
        st = cases[name]["sim"].stats
        _log(
            progress,
            f"{name}: max Re {cases[name]['max_real']:.3f} 1/s, simulated "
            f"{settings.sim_duration} s in {st['num_steps']} steps "
            f"({time.perf_counter() - t0:.1f} s)",
        )
    long_run = None
    if settings.long_duration > 0:
        t0 = time.perf_counter()
        q0 = release_state(robot, worst["q"], settings.release_offset)
        long_run = simulate(
            robot,
            tip,
            q0,
            duration=settings.long_duration,
            samples=settings.sim_samples,
            Kp=Kp,
            Kv=Kv,
            rtol=settings.rtol,
            atol=settings.atol,
            stop_error=0.1,
        )
        _log(
            progress,
            f"worst, long run of {settings.long_duration} s: "
            f"{long_run.stats['num_steps']} steps ({time.perf_counter() - t0:.1f} s)",
        )
    shoulder_x = float(np.asarray(shoulder_frame(robot)[0])[0])
    elbow_joint = robot.arm_joints[3]
    segment = []
    for k in range(n_seg):
        w = sw["measure"][k + 1]
        segment.append(
            {
                "k": k + 1,
                "tip": seg[k],
                "best": seg_best[k],
                "theta5": float(sw["q"][k + 1, 0, elbow_joint]),
                "elbow_out": bool(seg_best[k]["elbow"][0] > shoulder_x),
                "peaks": [
                    {
                        "theta4": float(sw["theta4"][k + 1, i]),
                        "psi": float(sw["psi"][i]),
                        "measure": float(w[i]),
                        "elbow_out": bool(sw["elbow"][k + 1, i, 0] > shoulder_x),
                    }
                    for i in np.flatnonzero(np.asarray(local_maxima(jnp.asarray(w))))
                ],
            }
        )
    t0 = time.perf_counter()
    margin = margin_study(robot, sw, 0, settings.margin_points, Kp, Kv, settings.margin_cap)
    _log(
        progress,
        f"stability margin at {margin['psi'].size} arm angles ({time.perf_counter() - t0:.1f} s)",
    )
    return {
        "robot": robot,
        "settings": settings,
        "Kp": Kp,
        "Kv": Kv,
        "tip": tip,
        "sweep": sw,
        "best": best,
        "worst": worst,
        "cases": cases,
        "long_run": long_run,
        "segment": segment,
        "margin": margin,
        "paper": cfg["paper_results"],
    }


def _f(x) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def _switch(flags: list[bool]) -> list[int] | None:
    """[k, k+1] (1-based) where a True run is followed by a False run, else None."""
    changes = [i for i in range(len(flags) - 1) if flags[i] != flags[i + 1]]
    if len(changes) == 1 and flags[0] and not flags[-1]:
        return [changes[0] + 1, changes[0] + 2]
    return None


def summary(res: dict) -> dict:
    """The JSON summary: racjax's values at the top level, the paper's under ``"paper"``."""
    best, worst, cases, seg, mg = (res[k] for k in ("best", "worst", "cases", "segment", "margin"))
    theta5 = [s["theta5"] for s in seg]
    elbow_out = [s["elbow_out"] for s in seg]
    in_range = []
    for s in seg:
        hits = [[lo < p["theta4"] < hi for p in s["peaks"]] for lo, hi in PAPER_PEAK_RANGES]
        in_range.append([any(h) for h in hits])
    theta5_cross = _switch([t < np.pi / 2 for t in theta5])
    out = {
        "tip": res["tip"].tolist(),
        "best_theta4": best["theta4"],
        "worst_theta4": worst["theta4"],
        "best_psi": best["psi"],
        "worst_psi": worst["psi"],
        "best_measure": best["measure"],
        "worst_measure": worst["measure"],
        "best_to_worst_measure_ratio": best["measure"] / worst["measure"],
        "best_omega": best["omega"],
        "worst_omega": worst["omega"],
        "omega_relative_difference": abs(worst["omega"] - best["omega"]) / best["omega"],
        "best_q": best["q"].tolist(),
        "worst_q": worst["q"].tolist(),
        "best_q_paper_branch": best["q_paper"].tolist(),
        "worst_q_paper_branch": worst["q_paper"].tolist(),
        "best_stable": cases["best"]["stable"],
        "worst_stable": cases["worst"]["stable"],
        "best_max_real": cases["best"]["max_real"],
        "worst_max_real": cases["worst"]["max_real"],
        "best_margin": cases["best"]["margin"],
        "worst_margin": cases["worst"]["margin"],
        "best_initial_error": cases["best"]["initial_error"],
        "worst_initial_error": cases["worst"]["initial_error"],
        "best_final_error": cases["best"]["final_error"],
        "worst_final_error": cases["worst"]["final_error"],
        "worst_min_error": cases["worst"]["min_error"],
        "worst_growth_rate_simulated": _f(cases["worst"]["growth_rate"]),
        "sim_duration": float(cases["best"]["sim"].t[-1]),
        "sim_steps": {k: cases[k]["sim"].stats["num_steps"] for k in cases},
        "segment": [
            {
                "k": s["k"],
                "tip": s["tip"].tolist(),
                "best_theta4": s["best"]["theta4"],
                "best_psi": s["best"]["psi"],
                "best_measure": s["best"]["measure"],
                "elbow_out": s["elbow_out"],
                "elbow": s["best"]["elbow"].tolist(),
                "theta5": s["theta5"],
                "peaks": s["peaks"],
            }
            for s in seg
        ],
        "elbow_out_switch_between": _switch(elbow_out),
        "theta5_crosses_half_pi_between": theta5_cross,
        "peak_ranges": [list(r) for r in PAPER_PEAK_RANGES],
        "peak_in_range_count": [int(sum(r[j] for r in in_range)) for j in range(2)],
        "margin_study": {
            "tip": res["tip"].tolist(),
            "points": int(mg["psi"].size),
            "spearman_w_margin": mg["spearman_margin"],
            "spearman_w_minus_max_real": mg["spearman_max_real"],
            "stable_fraction": mg["stable_fraction"],
            "capped_fraction": mg["capped_fraction"],
            "w_max_unstable": mg["w_max_unstable"],
            "w_min_stable": mg["w_min_stable"],
            "largest_margin_below_cap": mg["largest_margin_below_cap"],
            "cap": res["settings"].margin_cap,
        },
        "gains": {"Kp": res["Kp"], "Kv": res["Kv"]},
        "settings": {
            k: (list(v) if isinstance(v, tuple) else v)
            for k, v in dataclasses.asdict(res["settings"]).items()
        },
        "units": {
            "theta4": "rad (paper branch)",
            "psi": "rad",
            "measure": "m/N",
            "omega": "rad/s",
            "max_real": "1/s",
            "error": "m",
            "margin": "1",
            "q": "rad (chain order)",
            "tip": "m",
        },
    }
    if res["long_run"] is not None:
        lr = res["long_run"]
        err = np.linalg.norm(lr.tip_error, axis=1)
        out["worst_long_run"] = {
            "duration": float(lr.t[-1]),
            "max_error": float(err.max()),
            "final_error": float(err[-1]),
            "arm_angle_travel": _arm_angle_travel(res["robot"], lr),
        }
    paper = res["paper"]
    out["paper"] = {
        "best_theta4": paper["best_theta4"],
        "worst_theta4": paper["worst_theta4"],
        "best_measure": 0.0,
        "best_omega_equals_worst": "almost the same",
        "best_stable": True,
        "worst_stable": False,
        "best_final_error": "converges",
        "worst_final_error": "diverges",
        "elbow_out_switch_between": [7, 8],
        "theta5_crosses_half_pi_between": [7, 8],
        "peak_ranges": [list(r) for r in PAPER_PEAK_RANGES],
    }
    return out


def _arm_angle_travel(robot: Robot, sim) -> float:
    """Total arm-angle change (rad, unwrapped) along a trajectory (passive joints zeroed)."""
    from ..ik.arm_angle import arm_angle_of

    q = np.array(sim.q)
    q[:, list(robot.passive_index)] = np.asarray(robot.equilibrium)
    psi = np.asarray(jax.jit(jax.vmap(lambda x: arm_angle_of(robot, x)))(jnp.asarray(q)))
    return float(np.unwrap(psi)[-1] - psi[0])


def _fmt(x, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "stable" if x else "unstable"
    if isinstance(x, (list, tuple)):
        return f"r_d{x[0]} / r_d{x[1]}" if len(x) == 2 else str(x)
    return f"{x:.{digits}g}"


def summary_markdown(s: dict) -> str:
    """summary.md: a paper-versus-racjax table, the segment table and the margin study."""
    p = s["paper"]
    rows = [
        (
            "best theta4 (Fig. 3), rad",
            _fmt(p["best_theta4"]),
            _fmt(s["best_theta4"]),
            "paper branch (canonical + pi)",
        ),
        ("worst theta4 (Fig. 3), rad", _fmt(p["worst_theta4"]), _fmt(s["worst_theta4"]), ""),
        (
            "best measure w, m/N",
            '0 ("equals the upper limit zero")',
            _fmt(s["best_measure"]),
            f"{100 * s['best_to_worst_measure_ratio']:.2g} % of the worst",
        ),
        ("worst measure w, m/N", "(Fig. 3)", _fmt(s["worst_measure"]), ""),
        (
            "omega at best / worst, rad/s",
            '"almost the same"',
            f"{s['best_omega']:.1f} / {s['worst_omega']:.1f}",
            f"differ by {100 * s['omega_relative_difference']:.1f} %",
        ),
        (
            "best, eq. 24 closed loop",
            "stable (Fig. 6)",
            _fmt(s["best_stable"]),
            f"max Re lambda = {s['best_max_real']:.2f} 1/s",
        ),
        (
            "worst, eq. 24 closed loop",
            "unstable (Fig. 7)",
            _fmt(s["worst_stable"]),
            f"max Re lambda = {s['worst_max_real']:.2f} 1/s",
        ),
        (
            "best: tip error at the end, m",
            "converges",
            _fmt(s["best_final_error"]),
            f"from {s['best_initial_error']:.2g} m in {s['sim_duration']:.3g} s",
        ),
        (
            "worst: tip error at the end, m",
            "diverges",
            _fmt(s["worst_final_error"]),
            (
                f"minimum {s['worst_min_error']:.2g} m, envelope growth "
                f"{_fmt(s['worst_growth_rate_simulated'])} 1/s vs max Re lambda "
                f"{s['worst_max_real']:.3g} 1/s"
            ),
        ),
        (
            "elbow out -> in switch of the best",
            "between r_d7 and r_d8",
            _fmt(s["elbow_out_switch_between"]),
            "elbow x > shoulder x (0.2 m) = out",
        ),
        (
            "theta5 crosses pi/2",
            "between r_d7 and r_d8 (approximately)",
            _fmt(s["theta5_crosses_half_pi_between"]),
            "",
        ),
        (
            "Fig. 9 peak in (0, pi/2)",
            "yes",
            (f"{s['peak_in_range_count'][0]} of {len(s['segment'])} tips"),
            "a local maximum of w in the range",
        ),
        (
            "Fig. 9 peak in (pi, 3pi/2)",
            "yes",
            (f"{s['peak_in_range_count'][1]} of {len(s['segment'])} tips"),
            "",
        ),
    ]
    lines = [
        "# racjax reproduction of the RAC paper (section V)",
        "",
        (
            f"Tip r_d = {s['tip']} m, gains Kp = {s['gains']['Kp']:.3g} N/m, Kv = "
            f"{s['gains']['Kv']:.3g} N s/m (eq. 24). theta4 on the paper's joint branch."
            + (
                ""
                if is_paper_tip(s["tip"])
                else f" The paper's values are for its tip r_d = {list(FIG3_TIP)} m, not this one."
            )
        ),
        "",
        "| quantity | paper | racjax | note |",
        "|---|---|---|---|",
    ]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    lines += [
        "",
        "## Segment r_d1..r_d10 (Figs. 8 and 9)",
        "",
        (
            "| k | tip (m) | theta5 (rad) | best theta4 (rad) | best w (m/N) | elbow | "
            "peaks: theta4 (w) |"
        ),
        "|---|---|---|---|---|---|---|",
    ]
    for g in s["segment"]:
        peaks = ", ".join(f"{pk['theta4']:.2f} ({pk['measure']:.2g})" for pk in g["peaks"])
        tip = ", ".join(f"{v:.3f}" for v in g["tip"])
        lines.append(
            f"| {g['k']} | {tip} | {g['theta5']:.3f} | {g['best_theta4']:.3f} | "
            f"{g['best_measure']:.3g} | {'out' if g['elbow_out'] else 'in'} | "
            f"{peaks} |"
        )
    lines += [
        "",
        "## Beyond the paper: closed-loop stability margin against w",
        "",
        margin_sentence(s),
    ]
    if "worst_long_run" in s:
        lr = s["worst_long_run"]
        told = (
            f"Released at the worst configuration and simulated for {lr['duration']:.3g} "
            f"s, the tip error peaks at {lr['max_error'] * 1e3:.2g} mm and ends at "
            f"{lr['final_error'] * 1e3:.2g} mm; the elbow travels "
            f"{lr['arm_angle_travel']:.3g} rad along the elbow circle. "
        )
        if s["worst_stable"]:
            told += (
                "The linearised loop is stable at this worst configuration, so the error "
                "decays and the arm stays near its configuration."
            )
        else:
            told += (
                "The eq. 24 controller does not act on the self-motion, so the growing base "
                "vibration drives the arm along its self-motion out of the unstable region: the "
                "nonlinear loop does not diverge without bound but keeps drifting."
            )
        lines += ["", "## The worst case beyond the linear regime", "", told]
    return "\n".join(lines) + "\n"


def margin_sentence(s: dict) -> str:
    """The interpretation of the margin study, computed from the data."""
    mg = s["margin_study"]
    text = (
        f"Around the elbow circle of r_d = {mg['tip']} ({mg['points']} arm angles), the "
        "largest multiplier alpha* of the eq. 24 gains (alpha Kp, alpha Kv) up to which the "
        f"linearised loop stays stable has Spearman rank correlation "
        f"{mg['spearman_w_margin']:.2f} with the RAC measure w (and "
        f"{mg['spearman_w_minus_max_real']:.2f} between w and the decay rate -max Re lambda "
        f"at alpha = 1). {100 * mg['stable_fraction']:.0f} % of the circle is stable at the "
        f"paper's gains and {100 * mg['capped_fraction']:.0f} % stays stable up to alpha = "
        f"{mg['cap']:.3g}"
    )
    if mg["largest_margin_below_cap"] is not None:
        text += (
            f"; the margin is bimodal: every other configuration loses stability already "
            f"below alpha = {mg['largest_margin_below_cap']:.2g} (the unstable set is an "
            "island in the (theta4, alpha) plane, see fig10)"
        )
    text += ". "
    if mg["w_max_unstable"] is not None and mg["w_min_stable"] is not None:
        if mg["w_min_stable"] > mg["w_max_unstable"]:
            text += (
                f"A threshold on w separates them exactly: every configuration with "
                f"w > {mg['w_max_unstable']:.3g} m/N is stable."
            )
        else:
            lead = (
                "So w predicts stability well in rank but not by a sharp threshold"
                if mg["spearman_w_margin"] >= 0.5
                else "Here w predicts stability poorly"
            )
            text += (
                f"{lead}: all "
                f"configurations with w > {mg['w_max_unstable']:.3g} m/N are stable and all "
                f"with w < {mg['w_min_stable']:.3g} m/N unstable, while in between both "
                "occur (the two sides of the circle differ at equal w)."
            )
    return text


def _json_default(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x)}")


#: the first line of summary.json / summary.md: how racjax recognises its own summaries (a
#: rerun replaces them; any other file of those names only with ``overwrite``)
SUMMARY_KIND = "reproduce summary"
SUMMARY_JSON_HEAD = f'{{\n  "racjax_kind": "{SUMMARY_KIND}",\n'
SUMMARY_MD_HEAD = f"<!-- racjax_kind: {SUMMARY_KIND} -->\n"


def _starts_with(path: str, head: str) -> bool:
    """Whether the file ``path`` begins with ``head`` (reads len(head) bytes)."""
    want = head.encode()
    try:
        with open(path, "rb") as fh:
            return fh.read(len(want)) == want
    except OSError:
        return False


def is_racjax_summary(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a summary.json or summary.md written by :func:`reproduce` (its first
    line is :data:`SUMMARY_JSON_HEAD` / :data:`SUMMARY_MD_HEAD`)."""
    path = os.fspath(path)
    head = SUMMARY_JSON_HEAD if path.endswith(".json") else SUMMARY_MD_HEAD
    return _starts_with(path, head)


def reproduce(
    out_dir: str | os.PathLike,
    settings: Settings = Settings(),
    formats: tuple[str, ...] = ("png", "pdf"),
    progress=None,
    tip=None,
    overwrite: bool = False,
) -> dict:
    """Run the whole reproduction and write figures and summaries into ``out_dir``.

    Writes fig3_measure..fig9_segment_measure, fig10_stability_margin and (unless
    ``settings.long_duration`` is 0) fig11_worst_long in each of ``formats``, ``summary.json``
    and ``summary.md``. ``tip``: see :func:`analyse`. Returns the JSON summary (dict).

    Each file is written to a temporary name and renamed when complete
    (:func:`racjax.util.files.atomic_output`); racjax's own earlier outputs are replaced, any
    other existing file of those names only with ``overwrite`` (a link, folder or FIFO never):
    :class:`racjax.util.files.OutputRefusedError`, raised before any computation for every name
    and again at each rename.
    """
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    names = paper_figures.figure_names(formats, settings.long_duration > 0)
    for name in names:
        check_figure_output(os.path.join(out_dir, name), overwrite)
    for name in ("summary.json", "summary.md"):
        check_replaceable(os.path.join(out_dir, name), overwrite, is_racjax_summary)
    res = analyse(settings=settings, progress=progress, tip=tip)
    s = summary(res)
    written = paper_figures.draw_all(res, out_dir, formats, overwrite)
    s["files"] = sorted(written + ["summary.json", "summary.md"])
    for name, text in (
        (
            "summary.json",
            json.dumps({"racjax_kind": SUMMARY_KIND, **s}, indent=2, default=_json_default) + "\n",
        ),
        ("summary.md", SUMMARY_MD_HEAD + summary_markdown(s)),
    ):
        path = os.path.join(out_dir, name)
        with (
            atomic_output(path, overwrite, is_racjax_summary) as tmp,
            open(tmp, "w", encoding="utf-8") as fh,
        ):
            fh.write(text)
    _log(progress, f"wrote {len(s['files'])} files to {out_dir}")
    return s
