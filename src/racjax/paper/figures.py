"""Figures of the reproduction (Figs. 3-9 of the paper, fig10: the margin study, fig11: the
long worst run).

Every function takes the result dict of :func:`racjax.paper.reproduce.analyse` and returns a
bare matplotlib :class:`~matplotlib.figure.Figure` (no pyplot: no GUI backend is chosen and
nothing global stays open); :func:`draw_all` saves them. Units on every axis; theta4 on the
paper's joint branch (canonical + pi), plotted over 0..2 pi. The paper's reference lines are
drawn only at the paper's tip.
"""

from __future__ import annotations

import os

import matplotlib
import matplotlib.ticker
import numpy as np
from matplotlib.figure import Figure
from matplotlib.layout_engine import ConstrainedLayoutEngine

from ..plotting import save_figure

#: the tip of the paper's Fig. 3 (m): the tip of Figs. 3-7, 10 and 11 unless another is given;
#: the paper's reference values apply only there (:func:`is_paper_tip`)
FIG3_TIP = (0.2, 0.4, -0.2)


def is_paper_tip(tip) -> bool:
    """Whether ``tip`` (3,) m is the paper's Fig. 3 tip :data:`FIG3_TIP` (its values apply)."""
    return bool(np.allclose(np.asarray(tip, np.float64), FIG3_TIP, rtol=0, atol=1e-12))


BEST, WORST = "tab:blue", "tab:red"
TORSO = "0.35"
#: one distinct colour per segment tip r_d1..r_d10 (Figs. 8 and 9; no grey: the torso is grey)
SEGMENT_COLOURS = (
    "tab:blue",
    "tab:orange",
    "tab:green",
    "tab:red",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:olive",
    "tab:cyan",
    "navy",
)


def _segment_colour(i: int):
    return SEGMENT_COLOURS[i % len(SEGMENT_COLOURS)]


def _vec(x) -> str:
    return "[" + ", ".join(f"{float(v):g}" for v in np.asarray(x).reshape(-1)) + "]"


def _theta4_axis(ax) -> None:
    ax.set_xlim(0, 2 * np.pi)
    ax.set_xticks(np.arange(0, 2 * np.pi + 0.01, np.pi / 2))
    ax.set_xticklabels(["0", "π/2", "π", "3π/2", "2π"])
    ax.set_xlabel("θ4 (rad, paper branch)")
    ax.grid(alpha=0.3)


def _sorted_row(theta4: np.ndarray, *ys):
    """Samples ordered by theta4 (NaN where a sample is invalid), with NaN breaks where theta4
    jumps by more than pi / 4 between neighbours (a curve never joins across a gap of invalid
    arm angles)."""
    order = np.argsort(theta4)
    th = theta4[order]
    rows = [np.asarray(y, float)[order] for y in ys]
    jump = np.flatnonzero(np.diff(th) > np.pi / 4)
    if jump.size:
        th = np.insert(th, jump + 1, np.nan)
        rows = [np.insert(y, jump + 1, np.nan) for y in rows]
    return (th, *rows)


def _extremum_markers(ax, best: dict, worst: dict, key: str, fmt) -> None:
    """The best (circle) and worst (square) points, drawn over the axes' edge (clip_on=False):
    an extremum at theta4 = 0 or 2 pi is not cut in half."""
    for conf, marker, colour, name in ((best, "o", BEST, "best"), (worst, "s", WORST, "worst")):
        ax.plot(
            conf["theta4"],
            conf[key],
            marker,
            color=colour,
            ms=7,
            clip_on=False,
            zorder=5,
            label=f"{name}: θ4 = {conf['theta4']:.3f} rad, {fmt(conf[key])}",
        )


def _tip_text(res: dict) -> str:
    return f"r_d = {_vec(res['tip'])} m"


def fig3_measure(res: dict):
    sw, best, worst, paper = res["sweep"], res["best"], res["worst"], res["paper"]
    th, w = _sorted_row(sw["theta4"][0], sw["measure"][0])
    fig = Figure(figsize=(6.8, 4.6), layout="constrained")
    ax = fig.subplots()
    ax.plot(th, w, "k-", lw=1.5, label="RAC measure w₁ (racjax)")
    _extremum_markers(ax, best, worst, "measure", lambda v: f"w = {v:.3g} m/N")
    if is_paper_tip(res["tip"]):
        for key, colour in (("best_theta4", BEST), ("worst_theta4", WORST)):
            ax.axvline(
                paper[key], color=colour, ls="--", lw=1, label=f"paper {key[:-7]} θ4 = {paper[key]}"
            )
    ax.axhline(0.0, color="0.5", lw=0.8)
    _theta4_axis(ax)
    ax.set_ylabel("RAC measure w₁ (m/N)")
    ax.set_title(f"Fig. 3: RAC measure vs θ4, {_tip_text(res)}")
    ax.legend(fontsize=8, loc="best", framealpha=0.9)
    return fig


def fig4_frequency(res: dict):
    sw, best, worst = res["sweep"], res["best"], res["worst"]
    th, om = _sorted_row(sw["theta4"][0], sw["omega"][0])
    fig = Figure(figsize=(6.8, 4.6), layout="constrained")
    ax = fig.subplots()
    ax.plot(th, om, "k-", lw=1.5, label="natural frequency ω₁ (base mode)")
    _extremum_markers(ax, best, worst, "omega", lambda v: f"ω₁ = {v:.1f} rad/s")
    _theta4_axis(ax)
    ax.set_ylabel("natural frequency ω₁ (rad/s)")
    ax.set_title(f"Fig. 4: natural frequency vs θ4, {_tip_text(res)}")
    ax.legend(fontsize=8, framealpha=0.9)
    return fig


def _wider_gap(fig: Figure, wspace: float) -> None:
    """More room between the panels of a constrained-layout figure (a 3-D panel's z label)."""
    engine = fig.get_layout_engine()
    if isinstance(engine, ConstrainedLayoutEngine):
        engine.set(wspace=wspace)


def _equal_3d(ax, pts: np.ndarray) -> None:
    """Equal scales on the three axes around the points (P, 3), labelled axes."""
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2 * 1.05
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
        setter(c - half, c + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (m, lateral)", labelpad=8)
    ax.set_ylabel("y (m, forward)", labelpad=8)
    ax.set_zlabel("z (m, up)", labelpad=12)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(matplotlib.ticker.MaxNLocator(5))


def _stick(ax, sticks: np.ndarray, color, label, arm_start: int = 1, torso: bool = True, **kw):
    """Draw a stick figure: the base links (up to the shoulder) grey, the arm in colour.

    sticks: (N + 1, 3) joint origins and tip (:func:`racjax.joint_positions`); arm_start: index
    of the first shoulder joint; torso False: the arm only (the torso drawn once elsewhere).
    """
    if torso:
        ax.plot(*sticks[: arm_start + 1].T, "-o", color=TORSO, lw=3, ms=4)
    ax.plot(*sticks[arm_start:].T, "-o", color=color, lw=2.5, ms=4, label=label, **kw)


def view_basis(n: np.ndarray, prefer=(1.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray, bool]:
    """Screen axes (right, up) (3,) each for a view along the line of the unit vector n (3,),
    and whether the viewer looks along +n.

    up: world +z made normal to n (world +y if n is vertical). A viewer looking along +n has
    ``right = n x up`` (facing +y with +z up, +x is on the right). If that points against
    ``prefer`` (world +x by default), the view is taken from the other side (looking along
    -n, right = up x n) instead, so that world +x points right on the screen whenever it can.
    """
    n = np.asarray(n, float) / np.linalg.norm(n)
    up = np.array([0.0, 0.0, 1.0])
    if np.linalg.norm(np.cross(n, up)) < 1e-6:
        up = np.array([0.0, 1.0, 0.0])
    up = up - (up @ n) * n
    up /= np.linalg.norm(up)
    right = np.cross(n, up)
    along_n = bool(right @ np.asarray(prefer, float) >= 0)
    return (right if along_n else -right), up, along_n


def fig5_elbow_circle(res: dict):
    sw, best, worst, robot = res["sweep"], res["best"], res["worst"], res["robot"]
    s1 = robot.arm_joints[0]
    elbow = sw["elbow"][0][sw["valid"][0]]
    fig = Figure(figsize=(12.5, 6.8), layout="constrained")
    _wider_gap(fig, 0.12)
    grid = fig.add_gridspec(2, 2, height_ratios=(1.0, 0.09))
    ax = fig.add_subplot(grid[:, 0], projection="3d")
    ring = np.concatenate([elbow, elbow[:1]])
    ax.plot(*ring.T, "k:", lw=1, label="elbow circle (all θ4)")
    _stick(ax, best["sticks"], BEST, f"optimal, θ4 = {best['theta4']:.2f} rad", s1)
    _stick(ax, worst["sticks"], WORST, f"worst, θ4 = {worst['theta4']:.2f} rad", s1)
    ax.plot(*res["tip"], "k*", ms=12, label="desired tip r_d")
    ax.plot([], [], "-", color=TORSO, lw=3, label="torso (waist → shoulder)")
    _equal_3d(ax, np.concatenate([ring, best["sticks"], worst["sticks"]]))
    ax.view_init(elev=25, azim=-35)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title("3D view")
    # view along the shoulder -> tip line: the elbow circle is a true circle there
    shoulder = best["sticks"][s1]
    d = res["tip"] - shoulder
    n = d / np.linalg.norm(d)
    right, up, from_behind = view_basis(n)
    proj = lambda p: np.stack([(p - shoulder) @ right, (p - shoulder) @ up], axis=-1)
    ax2 = fig.add_subplot(grid[0, 1])
    ax2.plot(*proj(ring).T, "k:", lw=1, label="elbow circle")
    waist = best["sticks"][0]
    torso = proj(best["sticks"][: s1 + 1])
    ax2.plot(*torso.T, "-", color=TORSO, lw=3, label="torso (waist → shoulder)")
    for conf, color, name in ((best, BEST, "optimal"), (worst, WORST, "worst")):
        arm = proj(conf["sticks"][s1:])
        ax2.plot(
            *arm.T, "-o", color=color, lw=2.5, ms=4, label=f"{name}, θ4 = {conf['theta4']:.2f} rad"
        )
    ax2.plot(*proj(waist), "o", color=TORSO, ms=7, label=f"waist {_vec(waist)} m")
    ax2.plot(0, 0, "k*", ms=10, label="shoulder and r_d (on the view axis)")
    ax2.set_aspect("equal")
    ax2.set_xlabel(f"along {_axis_words(right)} (m, from the shoulder)")
    ax2.set_ylabel(f"along {_axis_words(up)} (m, from the shoulder)")
    ax2.grid(alpha=0.3)
    handles, labels = ax2.get_legend_handles_labels()
    key = fig.add_subplot(grid[1, 1])  # the legend's own row: nothing overlaps it
    key.axis("off")
    key.legend(handles, labels, fontsize=8, loc="center", ncol=3, frameon=False)
    where = "from behind the shoulder" if from_behind else "from beyond r_d, back to the shoulder"
    ax2.set_title(f"view along the shoulder → r_d line, {where}", fontsize=10)
    fig.suptitle(f"Fig. 5: optimal and worst arm configuration, {_tip_text(res)}")
    return fig


def _axis_words(e: np.ndarray) -> str:
    """A screen axis (3,) in world terms: its components and its dominant world axis."""
    names = ("x (lateral)", "y (forward)", "z (up)")
    k = int(np.argmax(np.abs(e)))
    sign = "+" if e[k] > 0 else "−"
    comps = ", ".join(f"{v + 0.0:.2f}".replace("-0.00", "0.00") for v in e)
    return f"({comps}) ≈ world {sign}{names[k]}"


#: line style and marker of the tip error components e_x, e_y, e_z (Figs. 6, 7): told apart
#: where two curves lie on each other
COMPONENT_STYLES = (("-", "o"), ("--", "s"), (":", "^"))
#: two error components closer than this fraction of the largest |e| everywhere are said to
#: coincide (a few line widths on the plot: at the paper's tip e_x and e_y differ by 2 %)
COINCIDE_FRACTION = 3e-2


def coinciding_components(e: np.ndarray) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, of the columns of ``e`` (T, 3) that lie on each other: max over
    time of |e_i - e_j| below :data:`COINCIDE_FRACTION` of max |e| (and e_i not all zero)."""
    scale = float(np.max(np.abs(e))) if e.size else 0.0
    if not scale > 0:
        return []
    return [
        (i, j)
        for i in range(e.shape[1])
        for j in range(i + 1, e.shape[1])
        if np.max(np.abs(e[:, i] - e[:, j])) <= COINCIDE_FRACTION * scale
        and np.max(np.abs(e[:, i])) > COINCIDE_FRACTION * scale
    ]


def _error_figure(res: dict, name: str, title: str):
    case = res["cases"][name]
    sim, err = case["sim"], case["error"]
    fig = Figure(figsize=(6.8, 6.2), layout="constrained")
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    e = 1e3 * np.asarray(sim.tip_error)
    same = coinciding_components(e)
    every = max(1, len(sim.t) // 12)
    for j, lab in enumerate("xyz"):
        ls, marker = COMPONENT_STYLES[j]
        twins = [f"e_{'xyz'[b if a == j else a]}" for a, b in same if j in (a, b)]
        label = f"e_{lab}" + (f" (≈ {', '.join(twins)})" if twins else "")
        ax1.plot(
            sim.t,
            e[:, j],
            ls=ls,
            marker=marker,
            markevery=(j * every // 3, every),
            ms=4,
            mfc="none",
            lw=1.2,
            label=label,
        )
    if same:
        words = "; ".join(
            f"e_{'xyz'[a]} and e_{'xyz'[b]} lie within "
            f"{np.max(np.abs(e[:, a] - e[:, b])):.2g} mm of each other"
            for a, b in same
        )
        ax1.text(
            0.99,
            0.8,
            f"{words}\n(the curves overlap)",
            transform=ax1.transAxes,
            fontsize=8,
            ha="right",
            va="top",
        )
    ax1.set_ylabel("tip error r − r_d (mm)")
    ax1.legend(fontsize=8, ncol=3)
    ax1.grid(alpha=0.3)
    ax1.set_title(title, fontsize=10)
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
    return fig


def fig6_error_best(res: dict):
    b = res["best"]
    return _error_figure(
        res,
        "best",
        f"Fig. 6: positioning error, optimal θ4 = {b['theta4']:.2f} rad\n{_tip_text(res)}",
    )


def fig7_error_worst(res: dict):
    w = res["worst"]
    return _error_figure(
        res,
        "worst",
        f"Fig. 7: positioning error, worst θ4 = {w['theta4']:.2f} rad\n{_tip_text(res)}",
    )


def fig8_segment(res: dict):
    seg, robot = res["segment"], res["robot"]
    s1 = robot.arm_joints[0]
    fig = Figure(figsize=(12.5, 5.6), layout="constrained")
    _wider_gap(fig, 0.1)
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    pts = []
    torso = seg[0]["best"]["sticks"][: s1 + 1]  # the same for every tip (passive at rest)
    ax.plot(*torso.T, "-o", color=TORSO, lw=3, ms=4)
    ax2.plot(torso[:, 0], torso[:, 2], "-o", color=TORSO, lw=3, ms=4, label="torso")
    for i, s in enumerate(seg):
        c = _segment_colour(i)
        st = s["best"]["sticks"]
        label = f"r_d{s['k']} ({'out' if s['elbow_out'] else 'in'})"
        ax.plot(*st[s1:].T, "-o", color=c, lw=1.8, ms=3, label=label)
        ax2.plot(st[s1:, 0], st[s1:, 2], "-o", color=c, lw=1.8, ms=3, label=label)
        pts.append(st)
    tips = np.array([s["tip"] for s in seg])
    ax.plot(*tips.T, "k*", ms=8)
    ax2.plot(tips[:, 0], tips[:, 2], "k*", ms=8, label="r_d1..r_d10")
    shoulder_x = float(torso[-1][0])
    ax2.axvline(shoulder_x, color="0.5", ls=":", lw=1, label=f"shoulder x = {shoulder_x:g} m")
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
    fig.suptitle(
        f"Fig. 8: optimal configuration along r_d1 … r_d10 (elbow out: x > {shoulder_x:g} m)"
    )
    return fig


def fig9_segment_measure(res: dict):
    sw, seg = res["sweep"], res["segment"]
    fig = Figure(figsize=(8.6, 4.8), layout="constrained")
    ax = fig.subplots()
    for lo, hi in ((0.0, 0.5 * np.pi), (np.pi, 1.5 * np.pi)):
        ax.axvspan(lo, hi, color="0.92", zorder=0)
    for i, s in enumerate(seg):
        c = _segment_colour(i)
        th, w = _sorted_row(sw["theta4"][i + 1], sw["measure"][i + 1])
        ax.plot(th, w, "-", color=c, lw=1.3, label=f"r_d{s['k']}")
        ax.plot(
            s["best"]["theta4"], s["best"]["measure"], "o", color=c, ms=5, clip_on=False, zorder=5
        )
    ax.plot([], [], "ko", ms=5, label="maximum")
    ax.axhline(0.0, color="0.5", lw=0.8)
    _theta4_axis(ax)
    ax.set_ylabel("RAC measure w₁ (m/N)")
    ax.set_title("Fig. 9: RAC measure vs θ4 for r_d1 … r_d10 (grey: the paper's peak ranges)")
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    return fig


def fig10_stability_margin(res: dict):
    mg, best, worst = res["margin"], res["best"], res["worst"]
    cap = res["settings"].margin_cap
    fig = Figure(figsize=(12.5, 5.0), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    reds = matplotlib.colormaps["Reds"]
    order = np.argsort(mg["theta4"])
    th = mg["theta4"][order]
    unstable = (mg["max_real_map"][order] >= 0).T.astype(float)
    ax1.pcolormesh(
        th,
        mg["alphas"],
        np.ma.masked_equal(unstable, 0.0),
        cmap=reds,
        vmin=0,
        vmax=1.6,
        shading="nearest",
    )
    ax1.plot([], [], "s", color=reds(0.6), label="unstable (linearised)")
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
    # below the panel: inside it, any corner hides the measure's curve at some tip
    ax1.legend(
        h1 + h2,
        l1 + l2,
        fontsize=8,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.13),
        ncol=2,
        frameon=False,
    )
    ax1.set_title("stability in the (θ4, α) plane")
    sc = ax2.scatter(
        mg["measure"], mg["margin"], c=mg["theta4"], cmap="twilight", s=14, vmin=0, vmax=2 * np.pi
    )
    ax2.set_yscale("log")
    ax2.axhline(1.0, color="0.3", ls="--", lw=1, label="paper's gains (α = 1)")
    ax2.axhline(cap, color="0.6", ls=":", lw=1, label=f"cap α = {cap:g}")
    for conf, case, marker in ((best, "best", "o"), (worst, "worst", "s")):
        ax2.plot(
            conf["measure"],
            res["cases"][case]["margin"],
            marker,
            mfc="none",
            mec="k",
            ms=11,
            clip_on=False,
            label=case,
        )
    bar = fig.colorbar(sc, ax=ax2, label="θ4 (rad, paper branch)")
    bar.set_ticks(list(np.linspace(0, 2 * np.pi, 5)))
    bar.set_ticklabels(["0", "π/2", "π", "3π/2", "2π"])
    ax2.set_xlabel("RAC measure w₁ (m/N)")
    ax2.set_ylabel("stability margin α*")
    ax2.set_title(f"α* vs w: Spearman ρ = {mg['spearman_margin']:.2f}")
    ax2.grid(alpha=0.3, which="both")
    ax2.legend(fontsize=8, loc="center left")
    fig.suptitle(
        "Fig. 10 (beyond the paper): stability margin of the eq. 24 loop vs the RAC measure, "
        f"{_tip_text(res)}"
    )
    return fig


def fig11_worst_long(res: dict):
    import jax
    import jax.numpy as jnp

    from ..ik.arm_angle import arm_angle_of

    sim, robot, worst = res["long_run"], res["robot"], res["worst"]
    q = np.array(sim.q)
    q[:, list(robot.passive_index)] = np.asarray(robot.equilibrium)
    psi = np.unwrap(np.asarray(jax.jit(jax.vmap(lambda x: arm_angle_of(robot, x)))(jnp.asarray(q))))
    err = np.linalg.norm(sim.tip_error, axis=1)
    fig = Figure(figsize=(6.8, 7.4), layout="constrained")
    ax1, ax2, ax3 = fig.subplots(3, 1, sharex=True)
    ax1.semilogy(sim.t, 1e3 * err, "k-", lw=1, label="|r − r_d|")
    ax1.set_ylabel("|tip error| (mm)")
    ax1.grid(alpha=0.3, which="both")
    ax1.legend(fontsize=8)
    ax2.plot(sim.t, psi, "-", color=WORST, lw=1.2, label="arm angle ψ (unwrapped)")
    ax2.axhline(
        psi[0], color="0.5", ls=":", lw=1, label=f"start ψ = {psi[0]:.3f} rad (arm angle, not θ4)"
    )
    ax2.set_ylabel("arm angle ψ (rad)")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    waist = robot.passive_index[0]
    ax3.plot(sim.t, 1e3 * np.asarray(sim.q)[:, waist], "-", color="0.3", lw=0.8)
    ax3.set_ylabel(f"passive {robot.joint_names[waist]} (mrad)")
    ax3.set_xlabel("time t (s)")
    ax3.grid(alpha=0.3)
    case = res["cases"]["worst"]
    story = (
        "the self-motion takes over"
        if not case["stable"]
        else f"the linearised loop is stable here (max Re λ = {case['max_real']:.3g} 1/s)"
    )
    fig.suptitle(
        f"Fig. 11 (beyond the paper): worst configuration, long run, {_tip_text(res)}\n"
        f"θ4 = {worst['theta4']:.3f} rad (the paper's joint angle θ4, its branch)\n"
        f"= arm angle ψ = {worst['psi']:.3f} rad (racjax's elbow-circle angle, "
        f"ψ = 0: elbow lowest)\n{story}",
        fontsize=11,
    )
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


def figure_names(formats=("png", "pdf"), long_run: bool = True) -> list[str]:
    """The file names :func:`draw_all` writes (``<name>.<format>``; fig11 only with
    ``long_run``), in the order it writes them."""
    return [
        f"{name}.{fmt}"
        for name, _ in FIGURES
        if long_run or name != "fig11_worst_long"
        for fmt in formats
    ]


def draw_all(res: dict, out_dir: str, formats=("png", "pdf"), overwrite: bool = False) -> list[str]:
    """Save every figure as ``out_dir/<name>.<format>`` (:func:`racjax.plotting.save_figure`:
    each complete or not at all, replacing racjax's own earlier figures, anything else only
    with ``overwrite``); returns the file names written."""
    written = []
    for name, draw in FIGURES:
        if name == "fig11_worst_long" and res.get("long_run") is None:
            continue
        fig = draw(res)
        for fmt in formats:
            fname = f"{name}.{fmt}"
            save_figure(fig, os.path.join(out_dir, fname), overwrite, dpi=150)
            written.append(fname)
    return written
