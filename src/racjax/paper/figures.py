"""Figures of the reproduction (Figs. 3-9 of the paper, the margin study, the long worst run).

Every function takes the result dict of :func:`racjax.paper.reproduce.analyse` and returns a
matplotlib Figure; :func:`draw_all` saves them. Units on every axis; theta4 on the paper's
joint branch (canonical + pi), plotted over 0..2 pi.
"""

from __future__ import annotations

import os

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

BEST, WORST = "tab:blue", "tab:red"


def _vec(x) -> str:
    return "[" + ", ".join(f"{float(v):g}" for v in np.asarray(x).reshape(-1)) + "]"


def _theta4_axis(ax) -> None:
    ax.set_xlim(0, 2 * np.pi)
    ax.set_xticks(np.arange(0, 2 * np.pi + 0.01, np.pi / 2))
    ax.set_xticklabels(["0", "π/2", "π", "3π/2", "2π"])
    ax.set_xlabel("θ4 (rad, paper branch)")
    ax.grid(alpha=0.3)


def _sorted_row(theta4: np.ndarray, *ys):
    order = np.argsort(theta4)
    return (theta4[order],) + tuple(y[order] for y in ys)


def fig3_measure(res: dict):
    sw, best, worst, paper = res["sweep"], res["best"], res["worst"], res["paper"]
    th, w = _sorted_row(sw["theta4"][0], sw["measure"][0])
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.plot(th, w, "k-", lw=1.5, label="RAC measure w₁ (racjax)")
    ax.plot(
        best["theta4"],
        best["measure"],
        "o",
        color=BEST,
        label=f"best θ4 = {best['theta4']:.3f}, w = {best['measure']:.2g}",
    )
    ax.plot(
        worst["theta4"],
        worst["measure"],
        "s",
        color=WORST,
        label=f"worst θ4 = {worst['theta4']:.3f}, w = {worst['measure']:.3g}",
    )
    ax.axvline(
        paper["best_theta4"],
        color=BEST,
        ls="--",
        lw=1,
        label=f"paper best θ4 = {paper['best_theta4']}",
    )
    ax.axvline(
        paper["worst_theta4"],
        color=WORST,
        ls="--",
        lw=1,
        label=f"paper worst θ4 = {paper['worst_theta4']}",
    )
    ax.axhline(0.0, color="0.5", lw=0.8)
    _theta4_axis(ax)
    ax.set_ylabel("RAC measure w₁ (m/N)")
    ax.set_title(f"Fig. 3: RAC measure vs θ4, r_d = {_vec(res['tip'])} m")
    ax.legend(fontsize=8, loc="lower center")
    fig.tight_layout()
    return fig


def fig4_frequency(res: dict):
    sw, best, worst = res["sweep"], res["best"], res["worst"]
    th, om = _sorted_row(sw["theta4"][0], sw["omega"][0])
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.plot(th, om, "k-", lw=1.5, label="natural frequency ω₁ (base mode)")
    ax.plot(
        best["theta4"],
        best["omega"],
        "o",
        color=BEST,
        label=f"best: ω₁ = {best['omega']:.1f} rad/s",
    )
    ax.plot(
        worst["theta4"],
        worst["omega"],
        "s",
        color=WORST,
        label=f"worst: ω₁ = {worst['omega']:.1f} rad/s",
    )
    _theta4_axis(ax)
    ax.set_ylabel("natural frequency ω₁ (rad/s)")
    ax.set_title("Fig. 4: natural frequency vs θ4")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _equal_3d(ax, pts: np.ndarray) -> None:
    """Equal scales on the three axes around the points (P, 3), labelled axes."""
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2 * 1.05
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
        setter(c - half, c + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (m, lateral)")
    ax.set_ylabel("y (m, forward)")
    ax.set_zlabel("z (m, up)")
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(matplotlib.ticker.MaxNLocator(5))


def _stick(ax, sticks: np.ndarray, color, label, arm_start: int = 1, **kw) -> None:
    """Draw a stick figure: the base links (up to the shoulder) grey, the arm in colour.

    sticks: (N + 1, 3) joint origins and tip (:func:`racjax.joint_positions`); arm_start: index
    of the first shoulder joint.
    """
    ax.plot(*sticks[: arm_start + 1].T, "-o", color="0.45", lw=3, ms=4)
    ax.plot(*sticks[arm_start:].T, "-o", color=color, lw=2.5, ms=4, label=label, **kw)


def fig5_elbow_circle(res: dict):
    sw, best, worst, robot = res["sweep"], res["best"], res["worst"], res["robot"]
    s1 = robot.arm_joints[0]
    elbow = sw["elbow"][0]
    fig = plt.figure(figsize=(11, 5.0))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ring = np.concatenate([elbow, elbow[:1]])
    ax.plot(*ring.T, "k:", lw=1, label="elbow circle (all θ4)")
    _stick(ax, best["sticks"], BEST, f"optimal, θ4 = {best['theta4']:.2f} rad", s1)
    _stick(ax, worst["sticks"], WORST, f"worst, θ4 = {worst['theta4']:.2f} rad", s1)
    ax.plot(*res["tip"], "k*", ms=12, label="desired tip r_d")
    ax.plot([], [], "-", color="0.45", lw=3, label="torso (waist → shoulder)")
    _equal_3d(ax, np.concatenate([ring, best["sticks"], worst["sticks"]]))
    ax.view_init(elev=25, azim=-35)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title("3D view")
    # view along the shoulder -> tip line: the elbow circle is a true circle there
    shoulder = best["sticks"][s1]
    n = (res["tip"] - shoulder) / np.linalg.norm(res["tip"] - shoulder)
    down = np.array([0.0, 0.0, -1.0])
    u = down - (down @ n) * n
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    ax2 = fig.add_subplot(1, 2, 2)
    proj = lambda p: np.stack([(p - shoulder) @ v, -(p - shoulder) @ u], axis=-1)
    ax2.plot(*proj(ring).T, "k:", lw=1, label="elbow circle")
    for conf, color, name in ((best, BEST, "optimal"), (worst, WORST, "worst")):
        arm = proj(conf["sticks"][s1:])
        ax2.plot(
            *arm.T, "-o", color=color, lw=2.5, ms=4, label=f"{name}, θ4 = {conf['theta4']:.2f} rad"
        )
    ax2.plot(*proj(np.array([0.0, 0.0, 0.0])), "o", color="0.45", label="waist (origin)")
    ax2.plot(0, 0, "k*", ms=10, label="shoulder and r_d (on the view axis)")
    ax2.set_aspect("equal")
    ax2.set_xlabel("along −v = −n × u (m; here +x)")
    ax2.set_ylabel("along −u (m; up, normal to shoulder → r_d)")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8, loc="lower left")
    ax2.set_title("view along the shoulder → r_d line")
    fig.suptitle(f"Fig. 5: optimal and worst arm configuration, r_d = {_vec(res['tip'])} m")
    fig.tight_layout()
    return fig


def _error_figure(res: dict, name: str, title: str):
    case = res["cases"][name]
    sim, err = case["sim"], case["error"]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(6.4, 6.0), sharex=True)
    for j, lab in enumerate("xyz"):
        ax1.plot(sim.t, 1e3 * sim.tip_error[:, j], lw=1, label=f"e_{lab}")
    ax1.set_ylabel("tip error r − r_d (mm)")
    ax1.legend(fontsize=8, ncol=3)
    ax1.grid(alpha=0.3)
    ax1.set_title(title)
    ax2.semilogy(sim.t, 1e3 * err, "k-", lw=1, label="|r − r_d| (nonlinear, diffrax)")
    lam = case["max_real"]
    tail = sim.t >= sim.t[-1] - 0.05 * (sim.t[-1] - sim.t[0])
    ref = err[tail].max() * np.exp(lam * (sim.t - sim.t[-1]))  # anchored at the end envelope
    ax2.semilogy(
        sim.t,
        1e3 * ref,
        "--",
        color=WORST if lam > 0 else BEST,
        lw=1,
        label=f"∝ exp({lam:.2f} t): max Re λ of the linearised loop",
    )
    ax2.set_ylim(1e3 * max(err.min() / 3, 1e-12), 1e3 * max(err.max(), ref.max()) * 3)
    ax2.set_xlabel("time t (s)")
    ax2.set_ylabel("|tip error| (mm)")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return fig


def fig6_error_best(res: dict):
    b = res["best"]
    return _error_figure(
        res, "best", f"Fig. 6: positioning error, optimal θ4 = {b['theta4']:.2f} rad"
    )


def fig7_error_worst(res: dict):
    w = res["worst"]
    return _error_figure(
        res, "worst", f"Fig. 7: positioning error, worst θ4 = {w['theta4']:.2f} rad"
    )


def fig8_segment(res: dict):
    seg = res["segment"]
    cmap = plt.get_cmap("viridis")
    fig = plt.figure(figsize=(11, 5.2))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    pts = []
    for i, s in enumerate(seg):
        c = cmap(i / max(len(seg) - 1, 1))
        st = s["best"]["sticks"]
        label = f"r_d{s['k']} ({'out' if s['elbow_out'] else 'in'})"
        ax.plot(*st.T, "-o", color=c, lw=1.8, ms=3, label=label)
        ax2.plot(st[:, 0], st[:, 2], "-o", color=c, lw=1.8, ms=3, label=label)
        pts.append(st)
    tips = np.array([s["tip"] for s in seg])
    ax.plot(*tips.T, "k*", ms=8)
    ax2.plot(tips[:, 0], tips[:, 2], "k*", ms=8, label="r_d1..r_d10")
    ax2.axvline(0.2, color="0.5", ls=":", lw=1, label="shoulder x = 0.2 m")
    _equal_3d(ax, np.concatenate(pts))
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(matplotlib.ticker.MaxNLocator(4))
    ax.view_init(elev=15, azim=-70)
    ax.set_title("optimal configurations (3D)")
    ax2.set_aspect("equal")
    ax2.set_xlabel("x (m, lateral)")
    ax2.set_ylabel("z (m, up)")
    ax2.set_title("front view (x-z)")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.suptitle("Fig. 8: optimal configuration along r_d1 … r_d10 (elbow out: x > 0.2 m)")
    fig.tight_layout()
    return fig


def fig9_segment_measure(res: dict):
    sw, seg = res["sweep"], res["segment"]
    cmap = plt.get_cmap("viridis")
    fig, ax = plt.subplots(figsize=(7.4, 4.6))
    for lo, hi in ((0.0, 0.5 * np.pi), (np.pi, 1.5 * np.pi)):
        ax.axvspan(lo, hi, color="0.9", zorder=0)
    for i, s in enumerate(seg):
        c = cmap(i / max(len(seg) - 1, 1))
        th, w = _sorted_row(sw["theta4"][i + 1], sw["measure"][i + 1])
        ax.plot(th, w, "-", color=c, lw=1.3, label=f"r_d{s['k']}")
        ax.plot(s["best"]["theta4"], s["best"]["measure"], "o", color=c, ms=5)
    ax.plot([], [], "ko", ms=5, label="maximum")
    ax.axhline(0.0, color="0.5", lw=0.8)
    _theta4_axis(ax)
    ax.set_ylabel("RAC measure w₁ (m/N)")
    ax.set_title("Fig. 9: RAC measure vs θ4 for r_d1 … r_d10 (grey: the paper's peak ranges)")
    ax.legend(fontsize=7, ncol=2, loc="lower right")
    fig.tight_layout()
    return fig


def fig10_stability_margin(res: dict):
    mg, best, worst = res["margin"], res["best"], res["worst"]
    cap = res["settings"].margin_cap
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11.5, 4.6))
    order = np.argsort(mg["theta4"])
    th = mg["theta4"][order]
    unstable = (mg["max_real_map"][order] >= 0).T.astype(float)
    ax1.pcolormesh(
        th,
        mg["alphas"],
        np.ma.masked_equal(unstable, 0.0),
        cmap="Reds",
        vmin=0,
        vmax=1.6,
        shading="nearest",
    )
    ax1.plot([], [], "s", color=plt.get_cmap("Reds")(0.6), label="unstable (linearised)")
    ax1.semilogy(th, mg["margin"][order], "k-", lw=1.2, label="margin α* (first loss)")
    ax1.axhline(1.0, color="0.3", ls="--", lw=1, label="paper's gains (α = 1)")
    ax1.set_yscale("log")
    _theta4_axis(ax1)
    ax1.set_ylim(mg["alphas"][0], cap * 1.5)
    ax1.set_ylabel("gain multiplier α of (α Kp, α Kv)")
    axw = ax1.twinx()
    axw.plot(th, mg["measure"][order], "-", color="tab:green", lw=1.2, label="RAC measure w₁")
    axw.set_ylabel("RAC measure w₁ (m/N)", color="tab:green")
    h1, l1 = ax1.get_legend_handles_labels()
    h2, l2 = axw.get_legend_handles_labels()
    ax1.legend(h1 + h2, l1 + l2, fontsize=8, loc="lower center", framealpha=0.9)
    ax1.set_title("stability in the (θ4, α) plane")
    sc = ax2.scatter(
        mg["measure"], mg["margin"], c=mg["theta4"], cmap="hsv", s=14, vmin=0, vmax=2 * np.pi
    )
    ax2.set_yscale("log")
    ax2.axhline(1.0, color="0.3", ls="--", lw=1, label="paper's gains (α = 1)")
    ax2.axhline(cap, color="0.6", ls=":", lw=1, label=f"cap α = {cap:g}")
    ax2.plot(
        best["measure"],
        res["cases"]["best"]["margin"],
        "o",
        mfc="none",
        mec="k",
        ms=11,
        label="best",
    )
    ax2.plot(
        worst["measure"],
        res["cases"]["worst"]["margin"],
        "s",
        mfc="none",
        mec="k",
        ms=11,
        label="worst",
    )
    fig.colorbar(sc, ax=ax2, label="θ4 (rad, paper branch)")
    ax2.set_xlabel("RAC measure w₁ (m/N)")
    ax2.set_ylabel("stability margin α*")
    ax2.set_title(f"α* vs w: Spearman ρ = {mg['spearman_margin']:.2f}")
    ax2.grid(alpha=0.3, which="both")
    ax2.legend(fontsize=8, loc="center left")
    fig.suptitle(
        "Beyond the paper: stability margin of the eq. 24 loop vs the RAC measure, "
        f"r_d = {_vec(res['tip'])} m"
    )
    fig.tight_layout()
    return fig


def fig11_worst_long(res: dict):
    import jax
    import jax.numpy as jnp

    from ..ik.arm_angle import arm_angle_of

    sim, robot = res["long_run"], res["robot"]
    q = np.array(sim.q)
    q[:, list(robot.passive_index)] = np.asarray(robot.equilibrium)
    psi = np.unwrap(np.asarray(jax.jit(jax.vmap(lambda x: arm_angle_of(robot, x)))(jnp.asarray(q))))
    err = np.linalg.norm(sim.tip_error, axis=1)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(6.4, 5.6), sharex=True)
    ax1.semilogy(sim.t, 1e3 * err, "k-", lw=1, label="|r − r_d|")
    ax1.set_ylabel("|tip error| (mm)")
    ax1.grid(alpha=0.3, which="both")
    ax1.legend(fontsize=8)
    ax1.set_title("Worst configuration, long run: the self-motion takes over")
    ax2.plot(sim.t, psi, "-", color=WORST, lw=1.2, label="arm angle ψ (unwrapped)")
    ax2.plot(
        sim.t,
        sim.q[:, robot.passive_index[0]] * 100,
        "-",
        color="0.5",
        lw=0.8,
        label="waist θ1 × 100",
    )
    ax2.set_xlabel("time t (s)")
    ax2.set_ylabel("angle (rad)")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    return fig


FIGURES = (
    ("fig3_measure", fig3_measure),
    ("fig4_frequency", fig4_frequency),
    ("fig5_elbow_circle", fig5_elbow_circle),
    ("fig6_error_best", fig6_error_best),
    ("fig7_error_worst", fig7_error_worst),
    ("fig8_segment", fig8_segment),
    ("fig9_segment_measure", fig9_segment_measure),
    ("fig10_stability_margin", fig10_stability_margin),
    ("fig11_worst_long", fig11_worst_long),
)


def draw_all(res: dict, out_dir: str, formats=("png", "pdf")) -> list[str]:
    """Save every figure as ``out_dir/<name>.<format>``; returns the file names written."""
    written = []
    for name, draw in FIGURES:
        if name == "fig11_worst_long" and res.get("long_run") is None:
            continue
        fig = draw(res)
        for fmt in formats:
            fname = f"{name}.{fmt}"
            fig.savefig(os.path.join(out_dir, fname), dpi=150)
            written.append(fname)
        plt.close(fig)
    return written
