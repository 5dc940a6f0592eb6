"""``racjax reproduce``: Figs. 3-9 of the paper, fig10 (stability margin), fig11 (a long run
at the worst configuration) and a summary, in one go.

Every output name is checked before the computation starts; each file is written to a temporary
name and renamed when complete: racjax's own earlier outputs are replaced, any other file of
those names only with ``--overwrite``, a link, folder or FIFO never."""

from __future__ import annotations

import argparse
import os
import time

from ..util.progress import Spinner
from .main import CliError, refusal


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "reproduce",
        help="reproduce the paper's numerical example (figures + summary)",
        description="Compute and draw Figs. 3-9 of the paper (RAC measure and natural frequency "
        "vs theta4, elbow circle, closed-loop positioning error at the best and worst "
        "configurations, the segment r_d1..r_d10), fig10 (the stability margin of the eq. 24 "
        "gains against the measure) and fig11 (a 2 s run at the worst configuration; not with "
        "--quick), and write summary.json / summary.md (paper vs racjax).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--quick",
        action="store_true",
        help="coarse sweeps and short simulations, no fig11 (a smoke test)",
    )
    p.add_argument(
        "--tip",
        nargs=3,
        type=float,
        default=None,
        metavar=("X", "Y", "Z"),
        help="tip r_d of Figs. 3-7, 10, 11, m (None: the paper's 0.2 0.4 -0.2; the paper's "
        "values only apply there; Figs. 8-9 always use the paper's segment)",
    )
    p.add_argument(
        "--format",
        action="append",
        choices=("png", "pdf", "svg"),
        default=None,
        help="figure format (repeatable; None: png and pdf)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace existing files of the output names in --out that racjax did not "
        "write (never a link; each old file stays until its new one is complete)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..paper.reproduce import QUICK, Settings, is_paper_tip, reproduce
    from ..util.files import OutputRefusedError

    out = os.fspath(args.out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise CliError(f"--out {out!r} exists and is not a directory")
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as exc:
        raise CliError(f"cannot create {out!r}: {exc.strerror or exc}") from None
    start = time.perf_counter()
    settings = QUICK if args.quick else Settings()
    formats = tuple(args.format) if args.format else ("png", "pdf")
    tip = None if args.tip is None else [float(v) for v in args.tip]
    # a spinner with the elapsed time while a step runs (compilation first), one line per step
    with Spinner("reproduce", enabled=not args.quiet) as spinner:

        def progress(msg: str) -> None:
            spinner.note(f"[{time.perf_counter() - start:6.1f} s] {msg}")

        try:
            s = reproduce(
                out,
                settings=settings,
                formats=formats,
                progress=progress,
                tip=tip,
                overwrite=args.overwrite,
            )
        except OutputRefusedError as exc:
            raise refusal(exc) from None
        except ValueError as exc:  # an unreachable or non-finite --tip
            raise CliError(f"--tip: {str(exc).splitlines()[0]}") from None
    paper = is_paper_tip(s["tip"])
    print(
        f"best theta4 {s['best_theta4']:.3f}{' (paper 3.58)' if paper else ''}, worst "
        f"{s['worst_theta4']:.3f}{' (paper 6.22)' if paper else ''} (rad, paper branch); best "
        f"{'stable' if s['best_stable'] else 'UNSTABLE'}, worst "
        f"{'stable' if s['worst_stable'] else 'unstable'}; {len(s['files'])} files in {out} "
        f"({time.perf_counter() - start:.0f} s)"
    )
    return 0
