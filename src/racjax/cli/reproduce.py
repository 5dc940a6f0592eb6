"""``racjax reproduce``: Figs. 3-9 of the paper, the closed-loop runs and a summary, in one go."""

from __future__ import annotations

import argparse
import os
import sys
import time

from .main import CliError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "reproduce",
        help="reproduce the paper's numerical example (figures + summary)",
        description="Compute and draw Figs. 3-9 of the paper (RAC measure and natural frequency "
        "vs theta4, elbow circle, closed-loop positioning error at the best and worst "
        "configurations, the segment r_d1..r_d10), the stability margin of the eq. 24 gains "
        "against the measure, and write summary.json / summary.md (paper vs racjax).",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument(
        "--quick",
        action="store_true",
        help="coarse sweeps and short simulations (a smoke test, seconds)",
    )
    p.add_argument(
        "--format",
        action="append",
        choices=("png", "pdf", "svg"),
        default=None,
        help="figure format (repeatable; default png and pdf)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..paper.reproduce import QUICK, Settings, reproduce

    out = os.fspath(args.out)
    if os.path.exists(out) and not os.path.isdir(out):
        raise CliError(f"--out {out!r} exists and is not a directory")
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as exc:
        raise CliError(f"cannot create {out!r}: {exc.strerror or exc}") from None
    start = time.perf_counter()

    def progress(msg: str) -> None:
        sys.stderr.write(f"[{time.perf_counter() - start:6.1f} s] {msg}\n")

    settings = QUICK if args.quick else Settings()
    formats = tuple(args.format) if args.format else ("png", "pdf")
    s = reproduce(
        out, settings=settings, formats=formats, progress=None if args.quiet else progress
    )
    print(
        f"best theta4 {s['best_theta4']:.3f} (paper 3.58), worst {s['worst_theta4']:.3f} "
        f"(paper 6.22); best {'stable' if s['best_stable'] else 'UNSTABLE'}, worst "
        f"{'stable' if s['worst_stable'] else 'unstable'}; {len(s['files'])} files in {out} "
        f"({time.perf_counter() - start:.0f} s)"
    )
    return 0
