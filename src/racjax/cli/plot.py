"""``racjax plot``: heat maps of one plane of a map (best measure and best arm angle)."""

from __future__ import annotations

import argparse
import math

from .main import CliError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "plot",
        help="draw best measure / best arm angle heat maps of a map slice",
        description="Draw the best RAC measure and the best arm angle on one plane of a map "
        "(the grid plane nearest to the requested value; the figure says which).",
    )
    p.add_argument("map", metavar="FILE.h5", help="map written by racjax map")
    p.add_argument(
        "--slice",
        default=None,
        metavar="AXIS=VALUE",
        help="plane, e.g. z=-0.2 (m; default: the middle z plane)",
    )
    p.add_argument("--out", required=True, metavar="FILE.png", help="image to write")
    p.set_defaults(func=run)


def parse_slice(text: str | None) -> tuple[str, float | None]:
    """``"z=-0.2"`` -> ("z", -0.2); None -> ("z", None); CliError on bad syntax."""
    if text is None:
        return "z", None
    axis, sep, value = text.partition("=")
    axis = axis.strip()
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    if not sep or axis not in ("x", "y", "z") or not math.isfinite(number):
        raise CliError(
            f"--slice {text!r}: expected AXIS=VALUE with AXIS x, y or z and a "
            "finite VALUE in m, e.g. z=-0.2"
        )
    return axis, number


def run(args: argparse.Namespace) -> int:
    from ..plotting import plot_map

    axis, value = parse_slice(args.slice)
    try:
        _, data = plot_map(args.map, axis, value, out=args.out)
    except (ValueError, OSError) as exc:  # MapFileError, unwritable output
        raise CliError(str(exc).splitlines()[0]) from None
    note = (
        ""
        if value is None or abs(data.value - value) < 1e-12
        else f" (nearest grid plane to {value:g})"
    )
    print(f"wrote {args.out}: slice {data.axis} = {data.value:.6g} m{note}")
    return 0
