"""``racjax plot``: heat maps of one plane of a map (best measure and best arm angle), or with
``--3d`` a 3-D view of the whole map (stacked planes of the best measure).

The figure is written to a temporary name and renamed when complete
(:func:`racjax.plotting.save_figure`): an earlier figure of racjax's at ``--out`` is replaced,
any other file only with ``--overwrite``, a link, folder or FIFO never."""

from __future__ import annotations

import argparse
import math

from .main import CliError, check_output_file, refusal

#: the best measure's colour scales (racjax.plotting.SCALES; listed here so that the parser
#: does not import Matplotlib)
SCALES = ("auto", "linear", "symlog", "quantile")
#: the measures it draws (racjax.plotting.PLOT_VARIABLES, likewise)
PLOT_VARIABLES = ("best_measure", "best_feasible_measure")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "plot",
        help="draw best measure / best arm angle heat maps of a map slice",
        description="Draw the best RAC measure and the best arm angle on one plane of a map "
        "(the grid plane nearest to the requested value; the figure says which), or with --3d "
        "the best measure of the whole map as stacked planes in 3-D.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("map", metavar="FILE.h5", help="map written by racjax map")
    p.add_argument(
        "--slice",
        default=None,
        metavar="AXIS=VALUE",
        help="plane, e.g. z=-0.2 (m; None: the middle z plane); a value outside the grid is "
        "refused",
    )
    p.add_argument(
        "--scale",
        default="auto",
        choices=SCALES,
        help="colour scale of the best measure: auto (symlog when most cells crowd the top "
        "of a linear scale, else linear), linear, symlog (linear near 0, log beyond) or "
        "quantile (linear from the 2 %% quantile up)",
    )
    p.add_argument(
        "--variable",
        default="best_measure",
        choices=PLOT_VARIABLES,
        help="the measure drawn with its arm angle: best_measure, or best_feasible_measure "
        "(the best inside the joint limits, of a map made with --refine --limits)",
    )
    p.add_argument(
        "--3d",
        dest="three_d",
        action="store_true",
        help="a 3-D view of the whole map: planes of the best measure stacked along --stack",
    )
    p.add_argument(
        "--stack",
        default="z",
        choices=("x", "y", "z"),
        help="with --3d: the axis the planes are stacked along",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --out that racjax did not write (never a link; the old "
        "file stays until the new figure is complete)",
    )
    p.add_argument(
        "--out",
        required=True,
        metavar="FILE.png",
        help="image to write (format from the extension: png, pdf, svg, ...)",
    )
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
    from ..plotting import figure_format, is_racjax_figure, plot_map, plot_map_3d
    from ..util.files import OutputRefusedError

    try:
        figure_format(args.out)
    except ValueError as exc:
        raise CliError(f"--out {exc}") from None
    check_output_file(args.out, "--out", args.overwrite, is_racjax_figure)
    if args.three_d:
        if args.slice is not None:
            raise CliError("--3d draws the whole map: use --stack AXIS instead of --slice")
        if args.variable != "best_measure":
            raise CliError("--3d draws the best measure only: leave out --variable")
        try:
            plot_map_3d(
                args.map, args.stack, out=args.out, scale=args.scale, overwrite=args.overwrite
            )
        except OutputRefusedError as exc:  # a file appeared at --out meanwhile
            raise refusal(exc) from None
        except (ValueError, OSError) as exc:
            raise CliError(str(exc).splitlines()[0]) from None
        print(f"wrote {args.out}: 3-D view, planes stacked along {args.stack}")
        return 0
    axis, value = parse_slice(args.slice)
    try:
        _, data = plot_map(
            args.map,
            axis,
            value,
            out=args.out,
            scale=args.scale,
            overwrite=args.overwrite,
            variable=args.variable,
        )
    except OutputRefusedError as exc:
        raise refusal(exc) from None
    except (ValueError, OSError) as exc:  # MapFileError, unwritable output
        raise CliError(str(exc).splitlines()[0]) from None
    note = (
        ""
        if value is None or abs(data.value - value) < 1e-12
        else f" (nearest grid plane to {value:g})"
    )
    print(f"wrote {args.out}: slice {data.axis} = {data.value:.6g} m{note}")
    return 0
