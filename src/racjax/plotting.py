"""Figures of workspace maps: heat maps of one plane of an HDF5 map (:mod:`racjax.maps.runner`)
and a 3-D view of a whole map (:func:`plot_map_3d`).

The best RAC measure (m/N, <= 0; 0 is the robust arm configuration) uses a sequential colormap
on a scale chosen for the data (:func:`measure_norm`): most of a workspace has w close to 0 with
a long tail of poor cells, so a linear scale paints most of a plane in the top colour. ``auto``
takes a symmetric-log scale (linear within a threshold of 0, logarithmic beyond: every decade
of |w| gets its share of the colours) when most values crowd the top of a linear scale, else a
linear one; ``quantile`` clips the scale at the 2 % quantile (the poorest 2 % drawn in the bottom
colour, marked by the colour bar's arrow). The best arm angle uses the cyclic ``twilight``
colormap over [0, 2 pi), so psi = 0 and psi = 2 pi get the same colour. Maps of ``--resolver
projected-gradient`` have no arm angle: their second panel is the lowest natural frequency at the
best configuration. Unreachable (or
not yet computed; for projected-gradient maps: not converged) cells are drawn grey and named in
a legend.

Every figure racjax writes (:func:`save_figure`: these maps, ``racjax simulate --plot``, the
figures of ``racjax reproduce``) carries :data:`FIGURE_MARK` in its metadata (PNG ``Software``,
PDF, SVG and PostScript ``Creator``) and is written to a temporary name and renamed when
complete (:func:`racjax.util.files.atomic_output`): rerunning a command replaces its own earlier
figure, never a file racjax did not write (unless ``overwrite``) and never a symbolic link.
"""

from __future__ import annotations

import os

import matplotlib
import matplotlib.cm
import matplotlib.colors
import numpy as np
from matplotlib.backend_bases import FigureCanvasBase
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from ._version import __version__
from .maps.mapfile import read_checked
from .maps.readers import MapSlice, open_map, read_slice
from .util.files import atomic_output, check_replaceable

#: colour scales of the best measure (:func:`measure_norm`)
SCALES = ("auto", "linear", "symlog", "quantile")
#: ``auto`` takes symlog when max |w| exceeds this many times the median |w| (a uniform spread
#: has 2: linear)
AUTO_SYMLOG_RATIO = 4.0

UNREACHABLE_COLOUR = "0.78"
#: the measures :func:`plot_map` draws (with their arm angles)
PLOT_VARIABLES = ("best_measure", "best_feasible_measure")
#: axis labels of map plots, world frame, metres (z points up)
AXIS_NAMES = {"x": "world x (m)", "y": "world y (m)", "z": "world z, up (m)"}
#: a best measure this close to 0 (m/N) is drawn as a RAC: |w| at rounding level
RAC_TOL = 1e-12
#: the two panels per map kind: (variable, label, colormap, vmin, vmax); vmax 0 for the measure:
#: the top of the scale is always the robust arm configuration itself
PANELS = {
    "arm-angle": (
        ("best_measure", "best RAC measure $w_1$ (mode 0)", "viridis", None, 0.0),
        ("best_arm_angle", r"best arm angle $\psi$", "twilight", 0.0, 2 * np.pi),
    ),
    "feasible": (
        (
            "best_feasible_measure",
            "best RAC measure $w_1$ inside the joint limits",
            "viridis",
            None,
            0.0,
        ),
        (
            "best_feasible_arm_angle",
            r"its arm angle $\psi$ (inside the limits)",
            "twilight",
            0.0,
            2 * np.pi,
        ),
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


#: the start of the metadata entry that marks a figure as written by racjax
FIGURE_MARK = "racjax figure"
#: formats whose metadata carries the mark, and where: (metadata key, the bytes before the
#: value in the file, whether the entry is near the file's start (else near its end))
MARKED_FORMATS = {
    "png": ("Software", b"tEXtSoftware\x00", True),
    "pdf": ("Creator", b"/Creator (", False),
    "svg": ("Creator", b"<dc:title>", True),
    "eps": ("Creator", b"%%Creator: ", True),
    "ps": ("Creator", b"%%Creator: ", True),
}
#: bytes read from each end of a file to find the mark (the entry sits within the first few
#: hundred bytes of PNG, SVG and PostScript files and before the cross-reference table at the
#: end of a PDF)
MARK_WINDOW = 1 << 18
_MAGIC = {"png": b"\x89PNG\r\n\x1a\n", "pdf": b"%PDF-", "eps": b"%!PS", "ps": b"%!PS"}


def figure_format(path: str | os.PathLike) -> str:
    """The Matplotlib format of a figure file name (its extension, lower case; ``png`` when it
    has none); ValueError for a format Matplotlib cannot write."""
    ext = os.path.splitext(os.fspath(path))[1][1:].lower() or "png"
    supported = FigureCanvasBase.get_supported_filetypes()
    if ext not in supported:
        raise ValueError(
            f"{os.fspath(path)}: cannot draw a figure in format {ext!r} "
            f"(known: {', '.join(sorted(supported))})"
        )
    return ext


def figure_metadata(fmt: str) -> dict[str, str]:
    """Matplotlib ``savefig`` metadata that marks a figure of format ``fmt`` as racjax's
    (empty for formats without such an entry, e.g. JPEG: :data:`MARKED_FORMATS`)."""
    if fmt not in MARKED_FORMATS:
        return {}
    return {MARKED_FORMATS[fmt][0]: f"{FIGURE_MARK} (racjax {__version__})"}


def is_racjax_figure(path: str | os.PathLike) -> bool:
    """Whether the regular file ``path`` is a figure that racjax wrote (its format's metadata
    entry starts with :data:`FIGURE_MARK`; at most 2 :data:`MARK_WINDOW` bytes are read). The
    format is the extension's (:func:`figure_format`); False for unmarked formats, unreadable
    files and anything else."""
    path = os.fspath(path)
    try:
        fmt = figure_format(path)
    except ValueError:
        return False
    if fmt not in MARKED_FORMATS:
        return False
    _, before, at_start = MARKED_FORMATS[fmt]
    needle = before + FIGURE_MARK.encode()
    try:
        with open(path, "rb") as fh:
            head = fh.read(MARK_WINDOW)
            size = os.fstat(fh.fileno()).st_size
            if at_start or size <= MARK_WINDOW:
                text = head
            else:
                fh.seek(size - MARK_WINDOW)
                text = fh.read(MARK_WINDOW)
    except OSError:
        return False
    if not head.startswith(_MAGIC.get(fmt, b"")):
        return False
    if fmt == "svg" and b"<svg" not in head:
        return False
    return needle in text


def check_figure_output(path: str | os.PathLike, overwrite: bool = False) -> str:
    """Check before any drawing that a figure may be written at ``path`` (its format, and
    :func:`racjax.util.files.check_replaceable` with :func:`is_racjax_figure`); returns the
    format. ValueError for an unknown format, OutputRefusedError for a path racjax keeps."""
    fmt = figure_format(path)
    check_replaceable(os.fspath(path), overwrite, is_racjax_figure)
    return fmt


def save_figure(fig: Figure, path: str | os.PathLike, overwrite: bool = False, **kwargs) -> str:
    """Save ``fig`` at ``path`` all or nothing, marked as racjax's (module docstring).

    The format is the extension's (:func:`figure_format`); ``kwargs`` go to ``savefig`` (e.g.
    ``dpi``). An existing figure of racjax's is replaced; any other existing file only with
    ``overwrite`` (a link, folder or FIFO never): :class:`racjax.util.files.OutputRefusedError`
    otherwise, before anything is drawn. An exception (Ctrl-C included) leaves ``path`` as it
    was. Returns ``path`` as a string.
    """
    path = os.fspath(path)
    fmt = figure_format(path)
    with atomic_output(path, overwrite, is_racjax_figure) as tmp:
        metadata = figure_metadata(fmt)
        if metadata:  # (JPEG & co. refuse even an empty dict)
            kwargs["metadata"] = metadata
        with open(tmp, "wb") as fh:  # a file object: no temporary name inside (PostScript)
            fig.savefig(fh, format=fmt, **kwargs)
    return path


def _edges(values: np.ndarray) -> np.ndarray:
    """Cell edges (n + 1,) around grid values (n,), m; a single value gets a 0.02 m cell."""
    if len(values) == 1:
        return np.array([values[0] - 0.01, values[0] + 0.01])
    mid = 0.5 * (values[1:] + values[:-1])
    return np.concatenate([[2 * values[0] - mid[0]], mid, [2 * values[-1] - mid[-1]]])


def measure_norm(values, scale: str = "auto", vmax: float = 0.0):
    """A colour normalisation for best measures (m/N, <= 0; NaN ignored) and its description.

    ``scale``: ``"linear"`` (min .. vmax), ``"symlog"`` (linear within ``linthresh`` of 0, the
    5 % quantile of the nonzero |w|, log beyond), ``"quantile"`` (linear from the 2 % quantile
    to vmax; lower values clipped) or ``"auto"`` (symlog when max |w| / median |w| >
    :data:`AUTO_SYMLOG_RATIO`: most cells crowd the top of a linear scale; else linear).
    Returns (norm, extend, words): ``extend`` for the colour bar ("min" when values are
    clipped, else "neither"), ``words`` the scale in a few words for the label.
    """
    if scale not in SCALES:
        raise ValueError(f"scale must be one of {', '.join(SCALES)}, got {scale!r}")
    w = np.asarray(values, float)
    w = w[np.isfinite(w)]
    if w.size == 0:
        return matplotlib.colors.Normalize(-1.0, vmax), "neither", "linear"
    lo = float(w.min())
    mag = np.abs(w[w < vmax])
    if lo >= vmax or mag.size == 0:  # nothing below the top: a tiny linear range
        return matplotlib.colors.Normalize(vmax - RAC_TOL, vmax), "neither", "linear"
    if scale == "auto":
        scale = "symlog" if mag.max() > AUTO_SYMLOG_RATIO * np.median(mag) else "linear"
    if scale == "linear":
        return matplotlib.colors.Normalize(lo, vmax), "neither", "linear"
    if scale == "quantile":
        q = float(np.quantile(w, 0.02))
        q = q if q < vmax else lo
        return (
            matplotlib.colors.Normalize(q, vmax),
            "min" if q > lo else "neither",
            "linear from the 2 % quantile",
        )
    linthresh = float(np.quantile(mag, 0.05))
    linthresh = max(linthresh, mag.max() * 1e-6, np.finfo(float).tiny)
    return (
        matplotlib.colors.SymLogNorm(linthresh, linscale=0.5, vmin=lo, vmax=vmax, base=10),
        "neither",
        f"symlog, linear within {linthresh:.2g}",
    )


def slice_outside(coords, value: float) -> bool:
    """Whether ``value`` (m) lies outside the grid ``coords`` (n,) by more than half a spacing
    (0.01 m for a single plane): no grid plane is near it."""
    c = np.sort(np.asarray(coords, float))
    half = 0.5 * float(np.min(np.diff(c))) if c.size > 1 else 0.01
    return bool(value < c[0] - half - 1e-12 or value > c[-1] + half + 1e-12)


def plot_slice(data: MapSlice, title: str | None = None, scale: str = "auto") -> Figure:
    """Two heat maps of a :class:`~racjax.maps.readers.MapSlice` (:data:`PANELS`: best measure and
    best arm angle, or for a projected-gradient map the lowest natural frequency at the best,
    or where the slice holds ``best_feasible_measure`` the best inside the joint limits and its
    arm angle); ``scale``: the measure's colour scale (:func:`measure_norm`)."""
    reach = data.fields["reachable"] == 1
    complete = bool(data.attrs.get("complete", 0))
    kind = (
        "feasible"
        if "best_feasible_measure" in data.fields
        else "projected-gradient"
        if "best_arm_angle" not in data.fields
        else "arm-angle"
    )
    lost = {
        "projected-gradient": "not converged",
        "feasible": "unreachable or none inside the limits",
    }.get(kind, "unreachable")
    grey = lost if complete else f"{lost} or not yet computed"
    he, ve = _edges(data.h_values), _edges(data.v_values)
    # a bare Figure (no pyplot): no GUI backend is touched and nothing global is left open
    fig = Figure(figsize=(12.5, 6.0), layout="constrained")
    axes = fig.subplots(1, 2)
    panels = PANELS[kind]
    for ax, (name, label, cmap_name, vmin, vmax) in zip(axes, panels):
        cmap = matplotlib.colormaps[cmap_name].with_extremes(bad=UNREACHABLE_COLOUR)
        field = data.fields[name]
        if field.ndim == 3:  # (H, V, mode): the lowest mode
            field = field[..., 0]
        values = np.ma.masked_where(~reach | ~np.isfinite(field), field)
        panel_title = label
        extend, norm = "neither", None
        measure = name in ("best_measure", "best_feasible_measure")
        if measure and values.count() and np.ma.min(values) >= -RAC_TOL:
            # every cell a RAC (e.g. redundancy > 1): a scale of rounding noise would mislead
            vmin = -RAC_TOL
            panel_title = f"{label}\nevery cell a RAC: |w| <= {RAC_TOL:g} m/N"
        elif measure:
            norm, extend, words = measure_norm(
                values.compressed(), scale, 0.0 if vmax is None else vmax
            )
            panel_title = f"{label}\ncolour scale: {words}"
        if norm is None:
            mesh = ax.pcolormesh(he, ve, values.T, cmap=cmap, vmin=vmin, vmax=vmax, shading="flat")
        else:
            mesh = ax.pcolormesh(he, ve, values.T, cmap=cmap, norm=norm, shading="flat")
        bar = fig.colorbar(mesh, ax=ax, shrink=0.9, extend=extend)
        bar.set_label(f"{label} ({data.units[name]})")
        if name in ("best_arm_angle", "best_feasible_arm_angle"):
            bar.set_ticks(list(np.linspace(0, 2 * np.pi, 5)))
            bar.set_ticklabels(["0", r"$\pi/2$", r"$\pi$", r"$3\pi/2$", r"$2\pi$"])
        ax.set_xlabel(AXIS_NAMES[data.h])
        ax.set_ylabel(AXIS_NAMES[data.v])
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


def _map_kind(f) -> str:
    kind = f.attrs.get("resolver", "arm-angle")
    return kind.decode() if isinstance(kind, bytes) else str(kind)


def plot_map(
    path: str | os.PathLike,
    axis: str = "z",
    value: float | None = None,
    out: str | os.PathLike | None = None,
    dpi: int = 120,
    scale: str = "auto",
    overwrite: bool = False,
    variable: str = "best_measure",
) -> tuple[Figure, MapSlice]:
    """Read the plane ``axis = value`` (nearest grid plane) of a map and draw it.

    Args:
        path: HDF5 map written by :func:`racjax.maps.runner.map_workspace`.
        axis, value: the plane, m (value None: the middle plane).
        out: PNG (or any Matplotlib format) to write (:func:`save_figure`); None: only
            return the figure.
        scale: colour scale of the best measure (:func:`measure_norm`).
        overwrite: replace an existing ``out`` that racjax did not write (never a link).
        variable: the measure drawn, with its arm angle: one of :data:`PLOT_VARIABLES`
            (``best_measure``; ``best_feasible_measure``: the best inside the joint limits, of
            a map refined with limits).

    Returns:
        (figure, the :class:`~racjax.maps.readers.MapSlice` drawn, whose ``value`` is the plane
        taken)

    Raises:
        ValueError: ``value`` outside the grid (more than half a spacing beyond its last plane),
            a bad ``scale`` or ``variable``, a ``variable`` the map does not hold, a file that
            is not a map, or an unknown format of ``out``.
        racjax.util.files.OutputRefusedError: ``out`` exists and may not be replaced (checked
            before the map is read, and again when the figure is complete).
    """
    if scale not in SCALES:
        raise ValueError(f"scale must be one of {', '.join(SCALES)}, got {scale!r}")
    if variable not in PLOT_VARIABLES:
        raise ValueError(f"variable must be one of {', '.join(PLOT_VARIABLES)}, got {variable!r}")
    if out is not None:
        check_figure_output(out, overwrite)
    with open_map(path) as f:
        kind = _map_kind(f) if variable == "best_measure" else "feasible"
        if variable not in f:
            raise ValueError(
                f"{path} holds no {variable} (only a map refined with joint limits does)"
            )
        if value is not None and axis in ("x", "y", "z"):
            coords = f[axis][...]
            if slice_outside(coords, value):
                raise ValueError(
                    f"slice {axis} = {value:g} m is outside the map's grid ({axis} from "
                    f"{float(np.min(coords)):g} to {float(np.max(coords)):g} m)"
                )
    names = tuple(p[0] for p in PANELS.get(kind, PANELS["arm-angle"])) + ("reachable",)
    data = read_slice(path, axis, value, names)
    fig = plot_slice(data, scale=scale)
    if out is not None:
        save_figure(fig, out, overwrite, dpi=dpi)
    return fig, data


#: most planes stacked in the 3-D view (evenly chosen along the axis)
MAX_LAYERS = 5


def plot_map_3d(
    path: str | os.PathLike,
    axis: str = "z",
    out: str | os.PathLike | None = None,
    dpi: int = 120,
    scale: str = "auto",
    layers: int = MAX_LAYERS,
    overwrite: bool = False,
) -> Figure:
    """A 3-D view of a whole map: planes of the best measure stacked along ``axis``.

    Up to ``layers`` grid planes (evenly spread over the planes that hold reachable cells,
    both ends included) are drawn as coloured,
    semi-transparent sheets at their height, with a common colour scale (:func:`measure_norm`
    over the whole map); unreachable cells are left out. Beside it: the fraction of reachable
    cells and the mean best measure per plane, so that the best heights read off directly.

    Args:
        path: HDF5 map; axis: "x", "y" or "z", the stacking axis; out: image to write
        (:func:`save_figure`; checked before the map is read); scale: colour scale; layers:
        most planes drawn (>= 1); overwrite: as for :func:`plot_map`.

    Returns:
        the figure (a bare Matplotlib Figure).
    """
    if axis not in ("x", "y", "z"):
        raise ValueError(f"axis must be x, y or z, got {axis!r}")
    if scale not in SCALES:
        raise ValueError(f"scale must be one of {', '.join(SCALES)}, got {scale!r}")
    if layers < 1:
        raise ValueError(f"layers must be >= 1, got {layers}")
    if out is not None:
        check_figure_output(out, overwrite)
    with open_map(path) as f:
        coords = {a: np.asarray(f[a][...], float) for a in "xyz"}
        read = read_checked(f, os.fspath(path), ("best_measure", "reachable"))  # MapFileError
        w = np.asarray(read["best_measure"], float)
        if w.ndim == 4:
            w = w[..., 0]
        reach = np.asarray(read["reachable"]) == 1
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    w = np.where(reach & np.isfinite(w), w, np.nan)
    k_axis = "xyz".index(axis)
    h, v = [a for a in "xyz" if a != axis]
    n = coords[axis].size
    other = tuple(i for i in range(3) if i != k_axis)
    filled = np.flatnonzero(np.any(np.isfinite(w), axis=other))  # planes with reachable cells
    filled = filled if filled.size else np.arange(n)
    pick = np.round(np.linspace(0, filled.size - 1, min(layers, filled.size))).astype(int)
    picks = filled[np.unique(pick)]
    finite = w[np.isfinite(w)]
    if finite.size and finite.min() >= -RAC_TOL:
        norm, extend, words = matplotlib.colors.Normalize(-RAC_TOL, 0.0), "neither", "linear"
    else:
        norm, extend, words = measure_norm(finite, scale, 0.0)
    cmap = matplotlib.colormaps["viridis"]
    fig = Figure(figsize=(13, 6.2), layout="constrained")
    grid = fig.add_gridspec(2, 2, width_ratios=(2.2, 1))
    ax = fig.add_subplot(grid[:, 0], projection="3d")
    he, ve = _edges(coords[h]), _edges(coords[v])
    H, V = np.meshgrid(he, ve, indexing="ij")
    for k in picks:
        plane = np.take(w, k, axis=k_axis)  # (H, V)
        colours = cmap(norm(np.nan_to_num(plane, nan=0.0)))
        colours[..., 3] = np.where(np.isfinite(plane), 0.75, 0.0)
        level = np.full(H.shape, coords[axis][k])
        xyz = {h: H, v: V, axis: level}
        ax.plot_surface(
            xyz["x"],
            xyz["y"],
            xyz["z"],
            facecolors=colours,
            shade=False,
            rstride=1,
            cstride=1,
            linewidth=0,
            antialiased=False,
        )
    ax.set_xlabel(AXIS_NAMES["x"])
    ax.set_ylabel(AXIS_NAMES["y"])
    ax.set_zlabel(AXIS_NAMES["z"])
    for a, setter in zip("xyz", (ax.set_xlim, ax.set_ylim, ax.set_zlim)):
        e = _edges(coords[a])
        setter(e[0], e[-1])
    ax.set_box_aspect(tuple(max(np.ptp(_edges(coords[a])), 1e-3) for a in "xyz"))
    ax.view_init(elev=22, azim=-60)
    mappable = matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap)
    bar = fig.colorbar(mappable, ax=ax, shrink=0.7, extend=extend, pad=0.08)
    bar.set_label(f"best RAC measure $w_1$ (m/N; {words})")
    ax.set_title(f"{len(picks)} of {n} {axis} planes (unreachable cells left out)", fontsize=10)
    # per-plane statistics along the stacking axis
    frac = np.mean(np.isfinite(w), axis=other)
    count = np.sum(np.isfinite(w), axis=other)
    total = np.sum(np.where(np.isfinite(w), w, 0.0), axis=other)
    mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    ax1 = fig.add_subplot(grid[0, 1])
    ax1.plot(coords[axis], 100 * frac, "k.-")
    ax1.set_ylabel("reachable cells (%)")
    ax1.set_xlabel(AXIS_NAMES[axis])
    ax1.grid(alpha=0.3)
    ax2 = fig.add_subplot(grid[1, 1])
    ax2.plot(coords[axis], mean, ".-", color="tab:green")
    ax2.set_ylabel("mean best $w_1$ of the plane (m/N)")
    ax2.set_xlabel(AXIS_NAMES[axis])
    ax2.grid(alpha=0.3)
    complete = bool(attrs.get("complete", 0))
    robot = attrs.get("robot_name", "robot")
    fig.suptitle(
        f"RAC map of {robot}{'' if complete else ' (UNFINISHED)'}: best measure in 3-D, "
        f"{int(np.isfinite(w).sum())}/{w.size} cells reachable"
    )
    if out is not None:
        save_figure(fig, out, overwrite, dpi=dpi)
    return fig
