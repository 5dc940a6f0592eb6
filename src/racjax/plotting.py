"""Figures of workspace maps: heat maps of one plane of an HDF5 map (:mod:`racjax.maps.runner`).

The best RAC measure (m/N, <= 0; 0 is the robust arm configuration) uses a sequential colormap;
the best arm angle uses the cyclic ``twilight`` colormap over [0, 2 pi), so psi = 0 and
psi = 2 pi get the same colour. Maps of ``--resolver projected-gradient`` have no arm angle:
their second panel is the lowest natural frequency at the best configuration. Unreachable (or
not yet computed; for projected-gradient maps: not converged) cells are drawn grey and named in
a legend.
"""

from __future__ import annotations

import os

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from .maps.runner import MapSlice, open_map, read_slice

UNREACHABLE_COLOUR = "0.78"
AXIS_NAMES = {"x": "x (lateral)", "y": "y (forward)", "z": "z (up)"}
#: a best measure this close to 0 (m/N) is drawn as a RAC: |w| at rounding level
RAC_TOL = 1e-12
#: the two panels per map kind: (variable, label, colormap, vmin, vmax); vmax 0 for the measure:
#: the top of the scale is always the robust arm configuration itself
PANELS = {
    "arm-angle": (
        ("best_measure", "best RAC measure $w_1$ (mode 0)", "viridis", None, 0.0),
        ("best_arm_angle", r"best arm angle $\psi$", "twilight", 0.0, 2 * np.pi),
    ),
    "projected-gradient": (
        ("best_measure", "best RAC measure $w_1$ (mode 0)", "viridis", None, 0.0),
        (
            "best_natural_frequency",
            r"lowest natural frequency $\omega_1$ at the best",
            "magma",
            None,
            None,
        ),
    ),
}


def _edges(values: np.ndarray) -> np.ndarray:
    """Cell edges (n + 1,) around grid values (n,), m; a single value gets a 0.02 m cell."""
    if len(values) == 1:
        return np.array([values[0] - 0.01, values[0] + 0.01])
    mid = 0.5 * (values[1:] + values[:-1])
    return np.concatenate([[2 * values[0] - mid[0]], mid, [2 * values[-1] - mid[-1]]])


def plot_slice(data: MapSlice, title: str | None = None) -> Figure:
    """Two heat maps of a :class:`~racjax.maps.runner.MapSlice` (:data:`PANELS`: best measure and
    best arm angle, or for a projected-gradient map the lowest natural frequency at the best)."""
    reach = data.fields["reachable"] == 1
    complete = bool(data.attrs.get("complete", 0))
    kind = "projected-gradient" if "best_arm_angle" not in data.fields else "arm-angle"
    lost = "not converged" if kind == "projected-gradient" else "unreachable"
    grey = lost if complete else f"{lost} or not yet computed"
    he, ve = _edges(data.h_values), _edges(data.v_values)
    # a bare Figure (no pyplot): no GUI backend is touched and nothing global is left open
    fig = Figure(figsize=(12.5, 5.4), layout="constrained")
    axes = fig.subplots(1, 2)
    panels = PANELS[kind]
    for ax, (name, label, cmap_name, vmin, vmax) in zip(axes, panels):
        cmap = matplotlib.colormaps[cmap_name].with_extremes(bad=UNREACHABLE_COLOUR)
        field = data.fields[name]
        if field.ndim == 3:  # (H, V, mode): the lowest mode
            field = field[..., 0]
        values = np.ma.masked_where(~reach | ~np.isfinite(field), field)
        panel_title = label
        if name == "best_measure" and values.count() and np.ma.min(values) >= -RAC_TOL:
            # every cell a RAC (e.g. redundancy > 1): a scale of rounding noise would mislead
            vmin = -RAC_TOL
            panel_title = f"{label}\nevery cell a RAC: |w| <= {RAC_TOL:g} m/N"
        mesh = ax.pcolormesh(he, ve, values.T, cmap=cmap, vmin=vmin, vmax=vmax, shading="flat")
        bar = fig.colorbar(mesh, ax=ax, shrink=0.9)
        bar.set_label(f"{label} ({data.units[name]})")
        if name == "best_arm_angle":
            bar.set_ticks(np.linspace(0, 2 * np.pi, 5))
            bar.set_ticklabels(["0", r"$\pi/2$", r"$\pi$", r"$3\pi/2$", r"$2\pi$"])
        ax.set_xlabel(f"{AXIS_NAMES[data.h]} (m)")
        ax.set_ylabel(f"{AXIS_NAMES[data.v]} (m)")
        ax.set_aspect("equal")
        ax.set_title(panel_title)
        ax.legend(
            handles=[Patch(facecolor=UNREACHABLE_COLOUR, edgecolor="0.4", label=grey)],
            loc="upper right",
            fontsize=8,
            framealpha=0.9,
        )
    taken = f"{data.axis} = {data.value:.4g} m"
    what = "cells converged" if kind == "projected-gradient" else "cells reachable"
    if not np.isclose(data.value, data.requested, rtol=0, atol=1e-12):
        taken += f" (nearest grid plane to {data.requested:.4g} m)"
    robot = data.attrs.get("robot_name", "robot")
    fig.suptitle(
        title
        or f"RAC map of {robot}{'' if complete else ' (UNFINISHED)'}, slice "
        f"{taken}; {int(reach.sum())}/{reach.size} {what}"
    )
    return fig


def plot_map(
    path: str | os.PathLike,
    axis: str = "z",
    value: float | None = None,
    out: str | os.PathLike | None = None,
    dpi: int = 120,
) -> tuple[Figure, MapSlice]:
    """Read the plane ``axis = value`` (nearest grid plane) of a map and draw it.

    Args:
        path: HDF5 map written by :func:`racjax.maps.runner.map_workspace`.
        axis, value: the plane, m (value None: the middle plane).
        out: PNG (or any Matplotlib format) to write; None: only return the figure.

    Returns:
        (figure, the :class:`~racjax.maps.runner.MapSlice` drawn, whose ``value`` is the plane taken)
    """
    with open_map(path) as f:
        kind = f.attrs.get("resolver", "arm-angle")
        kind = kind.decode() if isinstance(kind, bytes) else str(kind)
    names = tuple(p[0] for p in PANELS.get(kind, PANELS["arm-angle"])) + ("reachable",)
    data = read_slice(path, axis, value, names)
    fig = plot_slice(data)
    if out is not None:
        fig.savefig(os.fspath(out), dpi=dpi)
    return fig, data
