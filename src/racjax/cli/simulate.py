"""``racjax simulate``: release the tip near r_d and integrate the eq.-24 closed loop to HDF5.

Any robot with an arm-angle IK: the robot options are those of ``racjax map``
(:mod:`racjax.cli.robot_options`: ``--robot``, ``--tip LINK``, ``--passive``, ``--lock``,
``--base``, ``--elbow``). The configuration is the rest state at ``--target`` (the desired tip;
formerly ``--tip X Y Z``) for ``--arm-angle`` (``best`` / ``worst``: the maximum / minimum of the
RAC measure over the elbow circle by :func:`racjax.best_arm_angle`, or a value in rad; general
four-joint arms: the best IK branch), :func:`racjax.simulation.operating_point`. The arm starts
at rest with its tip displaced by ``--offset`` (active joints moved by ``J_v^+ offset``, passive
joints at equilibrium) and the full nonlinear dynamics are integrated with diffrax
(:func:`racjax.simulation.simulate`). Arm angles are reported in [0, 2 pi) rad. A spinner on
stderr shows the elapsed (and compile) time of each stage.

``--path SPEC --lut MAP.h5``: track a moving target three times (the arm angle scheduled from
the table, fixed, worst; :func:`racjax.tracking.compare_schedules`), one HDF5 group per run.

``--out`` (and the ``--plot`` PNG beside it) is checked before any work and written to a
temporary name that is renamed when complete: an earlier simulation result of racjax's (root
attribute ``racjax_kind = "simulation"``) or figure is replaced, any other file (a map
included) only with ``--overwrite``, a link, folder or FIFO never.
"""

from __future__ import annotations

import argparse
import math
import os

import numpy as np

from ..util.files import OutputRefusedError, atomic_output
from ..util.progress import Spinner
from .main import CliError, check_output_file, refusal

#: root attribute ``racjax_kind`` of a simulation result (how a rerun recognises its own file)
SIMULATION_KIND = "simulation"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="closed-loop simulation of the eq. 24 controller (HDF5)",
        description="Integrate M(q) q'' + h + g = tau with the passive torque of eq. 2 and the "
        "Jacobian-transpose PD controller of eq. 24 (gravity compensated) from a release near "
        "the desired tip; write t, q, qd and the tip error to HDF5. Arm angles in [0, 2 pi) rad.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    from .robot_options import add_robot_arguments

    add_robot_arguments(p)
    p.add_argument(
        "--target",
        nargs=3,
        type=float,
        default=None,
        metavar=("X", "Y", "Z"),
        help="desired tip r_d, m (world frame; the paper robot's default 0.2 0.4 -0.2; "
        "formerly --tip, which now names the tip link as for 'racjax map')",
    )
    p.add_argument(
        "--arm-angle",
        default="best",
        metavar="best|worst|PSI",
        help="arm angle: best / worst by the RAC measure on the elbow circle "
        "(racjax.best_arm_angle; general arms: the best IK branch), or psi in rad (any real; "
        "reported in [0, 2 pi)). With --path: the fixed run's arm angle (best: the table's "
        "best at the path's start)",
    )
    p.add_argument(
        "--path",
        default=None,
        metavar="SPEC",
        help="track a moving target instead: line:X0,Y0,Z0:X1,Y1,Z1:T, "
        "circle:CX,CY,CZ:R:T[:NX,NY,NZ] (m, s; minimum-jerk time law) or a CSV file of "
        "t,x,y,z rows (csv:FILE or FILE.csv); needs --lut. Three runs: the arm angle "
        "scheduled from the table, held fixed (--arm-angle), and the worst",
    )
    p.add_argument(
        "--lut",
        default=None,
        metavar="MAP.h5",
        help="with --path: the lookup table (a complete 'racjax map' file of this robot)",
    )
    p.add_argument(
        "--kn",
        type=float,
        default=50.0,
        help="with --path: null-space stiffness on each active joint, N m/rad",
    )
    p.add_argument(
        "--dn",
        type=float,
        default=5.0,
        help="with --path: null-space damping on each active joint, N m s/rad",
    )
    p.add_argument(
        "--schedule-samples",
        type=int,
        default=41,
        metavar="K",
        help="with --path: schedule points along the path (table queries, IK)",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="T",
        help="simulated time, s (None: 0.5, with --path the path's end + 0.5)",
    )
    p.add_argument("--samples", type=int, default=1001, help="output samples")
    p.add_argument(
        "--offset",
        nargs=3,
        type=float,
        default=None,
        metavar=("DX", "DY", "DZ"),
        help="initial tip offset, m (None: 2 mm along (1, 1, -1))",
    )
    p.add_argument(
        "--kp", type=float, default=None, help="task stiffness Kp, N/m (None: the paper's 8e4)"
    )
    p.add_argument(
        "--kv", type=float, default=None, help="task damping Kv, N s/m (None: the paper's 2.4e3)"
    )
    p.add_argument(
        "--solver",
        default="tsit5",
        choices=("tsit5", "dopri5", "dopri8", "kvaerno5"),
        help="diffrax solver",
    )
    p.add_argument("--rtol", type=float, default=1e-8, help="relative tolerance")
    p.add_argument("--atol", type=float, default=1e-10, help="absolute tolerance")
    p.add_argument("--plot", action="store_true", help="also draw the error (PNG beside --out)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --out (or its PNG) that racjax's simulate did not write, "
        "e.g. a map (never a link; the old file stays until the new one is complete)",
    )
    p.add_argument("--out", required=True, metavar="FILE.h5", help="output trajectory")
    p.set_defaults(func=run)


def resolve_arm_angle(robot, tip: np.ndarray, spec: str, sweep_points: int | None = None) -> float:
    """psi (rad, in [0, 2 pi)) for ``best``, ``worst`` or a number, by
    :func:`racjax.simulation.operating_point` (refined extremes; ``sweep_points`` is accepted
    for compatibility and unused); CliError otherwise."""
    from ..simulation import operating_point

    try:
        return operating_point(robot, tip, spec).arm_angle
    except ValueError as exc:
        raise CliError(f"--target {np.asarray(tip).tolist()}: {exc}".splitlines()[0]) from None


def _vec(x) -> str:
    return "[" + ", ".join(f"{float(v):g}" for v in np.asarray(x).reshape(-1)) + "]"


def is_simulation_file(path: str) -> bool:
    """Whether ``path`` is an HDF5 file written by :func:`write_h5` (root attribute
    ``racjax_kind`` equal to :data:`SIMULATION_KIND`; False for anything unreadable)."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            kind = f.attrs.get("racjax_kind")
    except Exception:  # not HDF5, damaged, locked: not recognisably ours
        return False
    if isinstance(kind, bytes):
        kind = kind.decode(errors="replace")
    return kind == SIMULATION_KIND


def write_h5(path: str, sim, robot, meta: dict, overwrite: bool = False) -> None:
    """Trajectory datasets with a ``units`` attribute each, run metadata as root attributes,
    written all or nothing (:func:`racjax.util.files.atomic_output`; an earlier simulation
    result is replaced, another file only with ``overwrite``)."""
    import h5py

    with atomic_output(path, overwrite, is_simulation_file) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["racjax_kind"] = SIMULATION_KIND
        for name, data, unit, doc in (
            ("t", sim.t, "s", "time"),
            ("q", sim.q, "rad", "joint angles, chain order (see attribute joint_names)"),
            ("qd", sim.qd, "rad/s", "joint velocities"),
            (
                "tip_error",
                sim.tip_error,
                "m",
                ("r(q) - r_d, world frame (x lateral, y forward, z up)"),
            ),
            ("tip_error_norm", np.linalg.norm(sim.tip_error, axis=1), "m", "|r(q) - r_d|"),
        ):
            d = f.create_dataset(name, data=np.asarray(data, np.float64))
            d.attrs["units"] = unit
            d.attrs["description"] = doc
        f.attrs["joint_names"] = np.array(robot.joint_names, dtype=h5py.string_dtype())
        f.attrs["passive_index"] = np.asarray(robot.passive_index, np.int64)
        for k, v in meta.items():
            f.attrs[k] = v
        for k, v in sim.stats.items():
            f.attrs[f"solver_{k}"] = v


def plot(path_png: str, sim, title: str, overwrite: bool = False) -> None:
    from matplotlib.figure import Figure  # a bare Figure: no pyplot, no GUI backend

    from ..plotting import save_figure

    err = np.linalg.norm(sim.tip_error, axis=1)
    fig = Figure(figsize=(6.4, 5.6))
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for j, lab in enumerate("xyz"):
        ax1.plot(sim.t, 1e3 * sim.tip_error[:, j], lw=1, label=f"e_{lab}")
    ax1.set_ylabel("tip error r − r_d (mm)")
    ax1.grid(alpha=0.3)
    ax1.legend(fontsize=8, ncol=3)
    ax1.set_title(title, fontsize=9)
    ax2.semilogy(sim.t, 1e3 * np.maximum(err, 1e-15), "k-", lw=1, label="|r − r_d|")
    ax2.set_xlabel("time t (s)")
    ax2.set_ylabel("|tip error| (mm)")
    ax2.grid(alpha=0.3, which="both")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path_png, overwrite, dpi=150)


#: the paper robot's default desired tip, m
PAPER_TARGET = (0.2, 0.4, -0.2)


def _check_common(args: argparse.Namespace) -> None:
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise CliError(f"--duration must be > 0 s, got {args.duration}")
    if args.samples < 2:
        raise CliError(f"--samples must be >= 2, got {args.samples}")
    for name in ("rtol", "atol"):
        if not getattr(args, name) > 0:
            raise CliError(f"--{name} must be > 0, got {getattr(args, name)}")


def _gains(args: argparse.Namespace) -> tuple[float, float]:
    from ..model.urdf import paper_config

    cfg = paper_config()["controller"]
    Kp = cfg["Kp"] if args.kp is None else args.kp
    Kv = cfg["Kv"] if args.kv is None else args.kv
    if not (Kp >= 0 and Kv >= 0 and math.isfinite(Kp) and math.isfinite(Kv)):
        raise CliError(f"--kp/--kv must be finite and >= 0, got {Kp}, {Kv}")
    return Kp, Kv


def _robot(args: argparse.Namespace):
    from ..simulation import arm_angle_route
    from .map import load_robot

    robot = load_robot(args.robot, args.passive, args.tip, args.lock, args.base, args.elbow)
    try:
        route = arm_angle_route(robot)
    except ValueError as exc:
        raise CliError(
            f"--robot {args.robot}: {exc}; --arm-angle cannot place the elbow".splitlines()[0]
        ) from None
    return robot, route.kind


def run(args: argparse.Namespace) -> int:
    from ..paper.reproduce import paper_theta4
    from ..plotting import is_racjax_figure
    from ..simulation import closed_loop_eigenvalues, operating_point, release_state, simulate

    _check_common(args)
    if args.path is None and args.lut is not None:
        raise CliError("--lut needs --path (the table schedules the arm angle along a path)")
    out = os.fspath(args.out)
    png = os.path.splitext(out)[0] + ".png"
    check_output_file(out, "--out", args.overwrite, is_simulation_file)
    if args.plot:
        if os.path.abspath(png) == os.path.abspath(out):
            raise CliError(f"--out {out!r}: --plot writes {png!r}; give --out an .h5 name")
        check_output_file(png, "--plot", args.overwrite, is_racjax_figure)
    Kp, Kv = _gains(args)
    if args.path is not None:
        return run_tracking(args, out, png, Kp, Kv)
    robot, kind = _robot(args)
    if args.target is None and args.robot != "paper":
        raise CliError(f"--robot {args.robot}: give the desired tip with --target X Y Z (m)")
    tip = np.asarray(PAPER_TARGET if args.target is None else args.target, np.float64)
    if not np.all(np.isfinite(tip)):
        raise CliError(f"--target {args.target}: not finite")
    if args.arm_angle not in ("best", "worst"):
        try:
            psi_given = float(args.arm_angle)
        except ValueError:
            raise CliError(
                f"--arm-angle {args.arm_angle!r}: expected best, worst or a number (rad)"
            ) from None
        if not math.isfinite(psi_given):
            raise CliError(f"--arm-angle {args.arm_angle!r} is not finite")
    searching = args.arm_angle in ("best", "worst") or kind.general
    with Spinner(
        f"{args.arm_angle} arm angle on the elbow circle ({kind.family} route)", enabled=searching
    ):
        try:
            op = operating_point(robot, tip, args.arm_angle)
        except ValueError as exc:
            raise CliError(f"--target {tip.tolist()}: {exc}".splitlines()[0]) from None
    q_d, psi = op.q, op.arm_angle
    offset = (
        np.array([1.0, 1.0, -1.0]) * 0.002 / np.sqrt(3)
        if args.offset is None
        else np.asarray(args.offset, np.float64)
    )
    q0 = release_state(robot, q_d, offset)
    duration = 0.5 if args.duration is None else args.duration
    try:
        with Spinner(f"simulating {duration:g} s of the closed loop"):
            sim = simulate(
                robot,
                tip,
                q0,
                duration=duration,
                samples=args.samples,
                Kp=Kp,
                Kv=Kv,
                solver=args.solver,
                rtol=args.rtol,
                atol=args.atol,
            )
    except RuntimeError as exc:
        raise CliError(str(exc)) from None
    eig = closed_loop_eigenvalues(robot, q_d, Kp, Kv)
    meta = {
        "robot": robot.name,
        "r_d": tip,
        "arm_angle": psi,
        "arm_angle_choice": args.arm_angle,
        "route": kind.family,
        "branch": op.branch,
        "measure": op.measure,
        "q_d": np.asarray(q_d),
        "q0": np.asarray(q0),
        "offset": offset,
        "Kp": Kp,
        "Kv": Kv,
        "linear_max_real": eig.max_real,
        "linear_stable": bool(eig.max_real < 0),
        "units_note": "SI: m, rad, s; Kp N/m, Kv N s/m; linear_max_real 1/s; measure m/N",
        "controller": "eq. 24: tau_a = -J_v^T (Kp y + Kv J qd) + g_a, J_v and g_a at "
        "q_p = equilibrium, y = r(q) - r_d",
    }
    paper_angle = ""
    if kind.analytic and robot.name == "paper_robot":
        meta["theta4_paper"] = float(paper_theta4(robot, np.asarray(q_d)))
        paper_angle = f", paper theta4 = {meta['theta4_paper']:.3f} rad"
    _write(write_h5, out, sim, robot, meta, args.overwrite)
    err = np.linalg.norm(sim.tip_error, axis=1)
    msg = (
        f"wrote {out}: arm angle psi = {psi:.3f} rad ({args.arm_angle}; in [0, 2 pi))"
        f"{paper_angle}; "
        f"{kind.family} route, branch {op.branch}; {sim.t.size} samples over {sim.t[-1]:.3g} s, "
        f"{sim.stats['num_steps']} solver steps; tip error {err[0]:.3g} m -> {err[-1]:.3g} m; "
        f"linearised max Re {eig.max_real:.3g} 1/s "
        f"({'stable' if eig.max_real < 0 else 'unstable'})"
    )
    if args.plot:
        title = (
            f"{robot.name}: r_d = {_vec(tip)} m, psi = {psi:.3f} rad ({args.arm_angle}, "
            f"branch {op.branch})\nKp = {Kp:.3g} N/m, Kv = {Kv:.3g} N s/m, linearised max "
            f"Re λ = {eig.max_real:.3g} 1/s"
        )
        _plot(plot, png, out, sim, title, args.overwrite)
        msg += f"; plot {png}"
    print(msg)
    return 0


def _write(writer, out: str, *payload) -> None:
    try:
        writer(out, *payload)
    except OutputRefusedError as exc:  # a file appeared at --out while we ran
        raise refusal(exc, "--out") from None
    except OSError as exc:
        raise CliError(f"cannot write {out!r}: {exc}") from None


def _plot(drawer, png: str, out: str, *payload) -> None:
    try:
        drawer(png, *payload)
    except OutputRefusedError as exc:
        raise refusal(exc, "--plot") from None
    except OSError as exc:
        raise CliError(f"wrote {out}, but cannot write {png!r}: {exc}") from None


#: the three runs of ``--path``, in the order of the HDF5 groups and the figure's columns
RUNS = ("scheduled", "fixed", "worst")


def run_tracking(args: argparse.Namespace, out: str, png: str, Kp: float, Kv: float) -> int:
    """``--path``: the three tracking runs of :func:`racjax.tracking.compare_schedules`."""
    from .. import tracking as tr
    from ..maps.lookup import LookupTable

    if args.lut is None:
        raise CliError("--path needs --lut MAP.h5 (the table whose best arm angle is scheduled)")
    if args.target is not None or args.offset is not None:
        raise CliError("--target and --offset do not apply with --path (the path sets r_d)")
    for name in ("kn", "dn"):
        if not (math.isfinite(getattr(args, name)) and getattr(args, name) >= 0):
            raise CliError(f"--{name} must be finite and >= 0, got {getattr(args, name)}")
    if args.schedule_samples < 2:
        raise CliError(f"--schedule-samples must be >= 2, got {args.schedule_samples}")
    try:
        path = tr.parse_path(args.path)
    except (ValueError, OSError) as exc:
        raise CliError(f"--path: {exc}".splitlines()[0]) from None
    robot, kind = _robot(args)
    try:
        table = LookupTable.from_hdf5(args.lut, robot=robot)
    except ValueError as exc:
        raise CliError(f"--lut: {exc}".splitlines()[0]) from None
    fixed = None
    if args.arm_angle == "worst":
        raise CliError(
            "--arm-angle worst does not apply with --path (the worst run is always made)"
        )
    if args.arm_angle != "best":
        try:
            fixed = float(args.arm_angle)
        except ValueError:
            raise CliError(
                f"--arm-angle {args.arm_angle!r}: expected best or a number (rad)"
            ) from None
        if not math.isfinite(fixed):
            raise CliError(f"--arm-angle {args.arm_angle!r} is not finite")
    try:
        with Spinner("three tracking runs (scheduled, fixed, worst)"):
            runs = tr.compare_schedules(
                robot,
                path,
                table,
                fixed_arm_angle=fixed,
                schedule_samples=args.schedule_samples,
                Kp=Kp,
                Kv=Kv,
                Kn=args.kn,
                Dn=args.dn,
                duration=args.duration,
                samples=args.samples,
                solver=args.solver,
                rtol=args.rtol,
                atol=args.atol,
            )
    except ValueError as exc:
        raise CliError(f"--path {args.path}: {exc}".splitlines()[0]) from None
    except RuntimeError as exc:
        raise CliError(str(exc)) from None
    meta = {
        "robot": robot.name,
        "mode": "tracking",
        "path": args.path,
        "lut": os.fspath(args.lut),
        "route": kind.family,
        "Kp": Kp,
        "Kv": Kv,
        "Kn": args.kn,
        "Dn": args.dn,
        "units_note": "SI: m, rad, s, J; measure m/N; linear_max_real 1/s; Kn N m/rad and "
        "Dn N m s/rad on each active joint",
        "controller": "tau_a = -J_v^T (Kp y + Kv (J qd - r_d_dot)) + g_a + "
        "P (Kn (q_ref - q)_a + Dn (qd_ref - qd)_a), P = I - J_v^+ J_v",
    }
    _write(write_tracking_h5, out, runs, robot, meta, args.overwrite)
    parts = []
    for name in RUNS:
        s = runs[name][1]
        parts.append(
            f"{name}: rms error {s.rms_error:.3g} m, max base energy {s.max_energy:.3g} J, "
            f"mean measure {s.mean_measure:.3g} m/N, linearised max Re {s.linear_max_real:.3g} "
            f"1/s, {'stable' if s.stable else 'DIVERGED' if s.diverged else 'unstable'}"
        )
    msg = f"wrote {out}: " + "; ".join(parts)
    if args.plot:
        _plot(plot_tracking, png, out, runs, f"{robot.name}: {args.path}", args.overwrite)
        msg += f"; plot {png}"
    print(msg)
    return 0


def write_tracking_h5(path: str, runs: dict, robot, meta: dict, overwrite: bool = False) -> None:
    """One group per run (``scheduled``, ``fixed``, ``worst``) with t, q, qd, r_d, tip_error,
    base_energy, measure, arm_angle and the schedule (schedule_t, schedule_q,
    schedule_arm_angle, schedule_measure, schedule_branch), the run's summary as group
    attributes; written all or nothing like :func:`write_h5`."""
    import h5py

    with atomic_output(path, overwrite, is_simulation_file) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["racjax_kind"] = SIMULATION_KIND
        f.attrs["joint_names"] = np.array(robot.joint_names, dtype=h5py.string_dtype())
        f.attrs["passive_index"] = np.asarray(robot.passive_index, np.int64)
        for k, v in meta.items():
            f.attrs[k] = v
        for name in RUNS:
            run, summary = runs[name]
            g = f.create_group(name)
            sched = run.schedule
            for key, data, unit in (
                ("t", run.t, "s"),
                ("q", run.q, "rad"),
                ("qd", run.qd, "rad/s"),
                ("r_d", run.r_d, "m"),
                ("tip_error", run.tip_error, "m"),
                ("tip_error_norm", np.linalg.norm(run.tip_error, axis=1), "m"),
                ("base_energy", run.base_energy, "J"),
                ("measure", run.measure, "m/N"),
                ("arm_angle", run.arm_angle, "rad"),
                ("schedule_t", sched.t, "s"),
                ("schedule_q", sched.q, "rad"),
                ("schedule_arm_angle", sched.arm_angle, "rad"),
                ("schedule_measure", sched.measure, "m/N"),
            ):
                d = g.create_dataset(key, data=np.asarray(data, np.float64))
                d.attrs["units"] = unit
            g.create_dataset("schedule_branch", data=np.asarray(sched.branch, np.int64))
            g.attrs["schedule"] = sched.name
            for key, value in summary._asdict().items():
                g.attrs[key] = value
            for key, value in run.stats.items():
                g.attrs[f"solver_{key}"] = value


def plot_tracking(path_png: str, runs: dict, title: str, overwrite: bool = False) -> None:
    """The three runs side by side (columns): tracking error, base vibration energy, RAC
    measure and arm angle against time (rows, shared axes per row)."""
    from matplotlib.figure import Figure

    from ..plotting import save_figure

    fig = Figure(figsize=(12.0, 9.0))
    axes = fig.subplots(4, 3, sharex=True, sharey="row")
    for col, name in enumerate(RUNS):
        run, s = runs[name]
        err = np.linalg.norm(run.tip_error, axis=1)
        axes[0, col].semilogy(run.t, 1e3 * np.maximum(err, 1e-15), "k-", lw=1)
        axes[1, col].semilogy(run.t, np.maximum(run.base_energy, 1e-18), "C3-", lw=1)
        axes[2, col].plot(run.t, run.measure, "C0-", lw=1, label="along the run")
        axes[2, col].plot(run.schedule.t, run.schedule.measure, "C1--", lw=1, label="schedule")
        axes[3, col].plot(run.t, run.arm_angle, "C2-", lw=1, label="along the run")
        axes[3, col].plot(run.schedule.t, run.schedule.arm_angle, "C1--", lw=1, label="schedule")
        state = "stable" if s.stable else "diverged" if s.diverged else "unstable (linearised)"
        axes[0, col].set_title(
            f"{name} ({run.schedule.name}): {state}\nrms |e| = {1e3 * s.rms_error:.3g} mm, "
            f"max Re λ = {s.linear_max_real:.3g} 1/s",
            fontsize=8,
        )
        axes[3, col].set_xlabel("time t (s)")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3, which="both")
    axes[0, 0].set_ylabel("|r − r_d| (mm)")
    axes[1, 0].set_ylabel("base energy E_b (J)")
    axes[2, 0].set_ylabel("RAC measure (m/N)")
    axes[3, 0].set_ylabel("arm angle ψ (rad)")
    axes[2, 0].legend(fontsize=7)
    axes[3, 0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, path_png, overwrite, dpi=120)
