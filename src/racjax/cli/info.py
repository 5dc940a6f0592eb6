"""``racjax info``: summary of a map file (robot, grid, progress, value ranges), printed only
after the whole file has been verified (:func:`racjax.maps.readers.map_summary`)."""

from __future__ import annotations

import argparse

from ..maps.mapfile import job_objective
from .main import CliError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "info",
        help="summarise a map file",
        description="Print the robot, grid, progress and value ranges of a map written by "
        "racjax map (also of an unfinished job: FILE.h5.partial), after reading and checking "
        "all of it: a damaged or foreign file gets one line saying what is wrong (exit 2).",
    )
    p.add_argument("map", metavar="FILE.h5", help="map written by racjax map")
    p.set_defaults(func=run)


def _axis(g: dict, name: str) -> str:
    a = g[name]
    if a["num"] == 1:
        return f"{name} = {a['start']:g} m"
    step = (a["stop"] - a["start"]) / (a["num"] - 1)
    return f"{name} {a['start']:g}..{a['stop']:g} m ({a['num']} pts, step {step:.4g})"


def _reduction_lines(reduction: dict) -> list[str]:
    """The base link and locked joints of a robot reduced from a URDF tree (none for a chain)."""
    if not reduction:
        return []
    locked = reduction.get("locked") or {}
    at_value = [f"{n}={v:g}" for n, v in locked.items() if v != 0]
    at_zero = [n for n, v in locked.items() if v == 0]
    parts = [f"{len(locked)} joints locked"]
    if at_value:
        parts.append("at a value: " + ", ".join(at_value))
    if at_zero:
        shown = ", ".join(at_zero[:6]) + (", ..." if len(at_zero) > 6 else "")
        parts.append(f"at 0: {shown}")
    base = reduction.get("base")
    start = f"from base link {base!r}" if base else "from the URDF root link"
    return [f"reduced    {start}; " + "; ".join(parts)]


def _passive_text(name: str, p: dict, prismatic: bool) -> str:
    """``name (kp .., kv .., rest ..)`` in the joint's units (those of ``racjax robot``)."""
    units = ("N/m", "N s/m", "m") if prismatic else ("N m/rad", "N m s/rad", "rad")
    return (
        f"{name} (kp {p['stiffness']:g} {units[0]}, kv {p['damping']:g} {units[1]}, "
        f"rest {p['equilibrium']:g} {units[2]})"
    )


def format_summary(s: dict) -> str:
    """The text ``racjax info`` prints for a :func:`racjax.maps.readers.map_summary` dict."""
    a, g = s["attrs"], s["grid"]
    passive = ", ".join(
        _passive_text(n, p, n in s.get("prismatic_joints", ())) for n, p in s["passive"].items()
    )
    tips = g["x"]["num"] * g["y"]["num"] * g["z"]["num"]
    K = g["num_angles"]
    status = (
        "complete"
        if s["complete"]
        else "UNFINISHED: run the same racjax map command again to resume"
    )
    pct = 100.0 * s["chunks_done"] / max(1, s["chunks_total"])
    lines = [
        f"map        {s['path']}  [{status}]",
        f"created    {a.get('created', '?')} by racjax {a.get('racjax_version', '?')}"
        + (f", completed {a['completed']}" if "completed" in a else ""),
        f"command    {a.get('command', '?')}",
        (
            f"robot      {a.get('robot_name', '?')}: joints {', '.join(s['joints'])}; "
            f"tip frame {a.get('tip_frame', '?')!r}"
        ),
        f"passive    {passive}",
        *_reduction_lines(s["job"].get("robot_reduction") or {}),
        f"grid       {_axis(g, 'x')}; {_axis(g, 'y')}; {_axis(g, 'z')}",
        (
            f"resolver   projected-gradient, {a.get('starts', '?')} seeded starts per tip "
            f"(racjax.resolve_redundancy), {tips} tips"
            if a.get("resolver") == "projected-gradient"
            else f"angles     {K} arm angles 2 pi k / {K} rad  ->  {tips} tips x {K} = {tips * K} "
            "evaluations"
        ),
        (
            f"progress   {s['chunks_done']}/{s['chunks_total']} chunks ({pct:.1f} %), "
            f"{s['tips_computed']} of {tips} tips computed"
        ),
    ]
    if s["tips_computed"]:
        frac = s["tips_reachable"] / s["tips_computed"]
        lines.append(
            f"reachable  {s['tips_reachable']} of {s['tips_computed']} computed tips "
            f"({100 * frac:.1f} %)"
        )
    within = s.get("tips_best_within_limits")
    if within is not None:
        lines.append(
            f"limits     best configuration inside the joint limits at {within} of "
            f"{s['tips_reachable']} reachable tips; best_feasible_*: the best inside them"
        )
    kind = job_objective(s["job"])
    if kind != "lexicographic":
        lines.append(
            f"objective  {kind} over the modes (racjax.rac.objectives): best and worst "
            "measure are its values"
        )
    best = "best measure (mode 0)" if kind == "lexicographic" else f"best objective ({kind})"
    worst = "worst measure" if kind == "lexicographic" else f"worst objective ({kind})"
    labels = {
        "best_measure": best,
        "worst_measure": worst,
        "best_arm_angle": "best arm angle",
        "best_natural_frequency": "best-config frequency (mode 0)",
        "tip_residual": "tip residual",
        "projected_gradient_norm": "projected gradient",
        "best_feasible_measure": "best inside the joint limits",
        "best_feasible_arm_angle": "its arm angle",
    }
    for name, label in labels.items():
        if name not in s["stats"]:  # not a field of this map's resolver
            continue
        st = s["stats"].get(name)
        text = (
            "no reachable tip"
            if st is None
            # + 0.0 prints -0.0 as 0
            else f"{st[0] + 0.0:.6g} .. {st[1] + 0.0:.6g} {st[2]}"
        )
        lines.append(f"  {label:<32} {text}")
    lines.append(f"variables  {', '.join(s['variables'])}")
    lines.append(
        f"precision  {a.get('precision', '?')}; file {s['size_bytes'] / 1e6:.3g} MB; "
        f"fingerprint {a.get('job_fingerprint', '?')[:16]}"
    )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from ..maps.readers import map_summary

    try:
        summary = map_summary(args.map)
        text = format_summary(summary)
    except ValueError as exc:  # MapFileError: missing, foreign, damaged
        raise CliError(str(exc).splitlines()[0]) from None
    except (KeyError, TypeError, AttributeError, IndexError) as exc:  # malformed attributes
        raise CliError(
            f"{args.map}: a racjax map with malformed attributes "
            f"({exc.__class__.__name__}: {exc})".splitlines()[0]
        ) from None
    print(text)
    return 0
