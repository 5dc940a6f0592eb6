"""``racjax simulate``: release the tip near r_d and integrate the eq.-24 closed loop to HDF5.

The configuration is the arm-angle IK solution of ``--tip`` at ``--arm-angle`` (``best`` /
``worst``: the maximum / minimum of the RAC measure on the elbow circle, or a value in rad).
The arm starts at rest with its tip displaced by ``--offset`` (active joints moved by
``J_v^+ offset``, passive joints at equilibrium) and the full nonlinear dynamics are integrated
with diffrax (:func:`racjax.simulation.simulate`). Arm angles are reported in [0, 2 pi) rad.
A spinner on stderr shows the elapsed (and compile) time of each stage.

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

from ..ik.arm_angle import wrap_arm_angle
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
    p.add_argument("--robot", default="paper", help="'paper' or a URDF file")
    p.add_argument(
        "--passive",
        action="append",
        default=[],
        metavar="NAME=KP,KV[,REST]",
        help="passive joint parameters (repeatable; as for 'racjax map')",
    )
    from .map import add_reduction_arguments

    add_reduction_arguments(p)
    p.add_argument(
        "--tip",
        nargs=3,
        type=float,
        default=[0.2, 0.4, -0.2],
        metavar=("X", "Y", "Z"),
        help="desired tip r_d, m (world frame: x lateral, y forward, z up)",
    )
    p.add_argument(
        "--arm-angle",
        default="best",
        metavar="best|worst|PSI",
        help="arm angle: best / worst by the RAC measure on the elbow circle, or psi in rad "
        "(any real; reported in [0, 2 pi))",
    )
    p.add_argument("--duration", type=float, default=0.5, metavar="T", help="simulated time, s")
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


def resolve_arm_angle(robot, tip: np.ndarray, spec: str, sweep_points: int = 720) -> float:
    """psi (rad, in [0, 2 pi)) for ``best``, ``worst`` or a number; CliError otherwise."""
    from ..paper.reproduce import extremes, sweep

    if spec in ("best", "worst"):
        sw = sweep(robot, [tip], sweep_points)
        if not np.any(sw["valid"]):
            raise CliError(f"--tip {tip.tolist()}: no valid (reachable, non-singular) arm angle")
        best, worst = extremes(robot, tip, sw, 0, newton=8)
        return (best if spec == "best" else worst)["psi"]
    try:
        psi = float(spec)
    except ValueError:
        raise CliError(f"--arm-angle {spec!r}: expected best, worst or a number (rad)") from None
    if not math.isfinite(psi):
        raise CliError(f"--arm-angle {spec!r} is not finite")
    return float(wrap_arm_angle(psi))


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


def run(args: argparse.Namespace) -> int:
    import jax.numpy as jnp

    from ..ik.arm_angle import arm_angle_ik
    from ..model.urdf import paper_config
    from ..paper.reproduce import paper_theta4
    from ..simulation import closed_loop_eigenvalues, release_state, simulate
    from .map import load_robot

    if not (math.isfinite(args.duration) and args.duration > 0):
        raise CliError(f"--duration must be > 0 s, got {args.duration}")
    if args.samples < 2:
        raise CliError(f"--samples must be >= 2, got {args.samples}")
    for name in ("rtol", "atol"):
        if not getattr(args, name) > 0:
            raise CliError(f"--{name} must be > 0, got {getattr(args, name)}")
    from ..plotting import is_racjax_figure

    out = os.fspath(args.out)
    png = os.path.splitext(out)[0] + ".png"
    check_output_file(out, "--out", args.overwrite, is_simulation_file)
    if args.plot:
        if os.path.abspath(png) == os.path.abspath(out):
            raise CliError(f"--out {out!r}: --plot writes {png!r}; give --out an .h5 name")
        check_output_file(png, "--plot", args.overwrite, is_racjax_figure)
    robot = load_robot(args.robot, args.passive, None, args.lock, args.base)
    if len(robot.arm_joints) != 4:
        raise CliError(
            f"--robot {args.robot}: no shoulder-elbow arm structure, so --arm-angle "
            "cannot place the elbow"
        )
    cfg = paper_config()["controller"]
    Kp = cfg["Kp"] if args.kp is None else args.kp
    Kv = cfg["Kv"] if args.kv is None else args.kv
    if not (Kp >= 0 and Kv >= 0 and math.isfinite(Kp) and math.isfinite(Kv)):
        raise CliError(f"--kp/--kv must be finite and >= 0, got {Kp}, {Kv}")
    tip = np.asarray(args.tip, np.float64)
    if not np.all(np.isfinite(tip)):
        raise CliError(f"--tip {args.tip}: not finite")
    searching = args.arm_angle in ("best", "worst")
    with Spinner(f"{args.arm_angle} arm angle on the elbow circle", enabled=searching):
        psi = resolve_arm_angle(robot, tip, args.arm_angle)
    q_d, ok = arm_angle_ik(robot, jnp.asarray(tip), jnp.asarray(psi))
    if not bool(ok):
        raise CliError(f"--tip {tip.tolist()} is out of reach of {robot.name!r}")
    offset = (
        np.array([1.0, 1.0, -1.0]) * 0.002 / np.sqrt(3)
        if args.offset is None
        else np.asarray(args.offset, np.float64)
    )
    q0 = release_state(robot, q_d, offset)
    try:
        with Spinner(f"simulating {args.duration:g} s of the closed loop"):
            sim = simulate(
                robot,
                tip,
                q0,
                duration=args.duration,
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
        "theta4_paper": float(paper_theta4(robot, np.asarray(q_d))),
        "q_d": np.asarray(q_d),
        "q0": np.asarray(q0),
        "offset": offset,
        "Kp": Kp,
        "Kv": Kv,
        "linear_max_real": eig.max_real,
        "linear_stable": bool(eig.max_real < 0),
        "units_note": "SI: m, rad, s; Kp N/m, Kv N s/m; linear_max_real 1/s",
        "controller": "eq. 24: tau_a = -J_v^T (Kp y + Kv J qd) + g_a, J_v and g_a at "
        "q_p = equilibrium, y = r(q) - r_d",
    }
    try:
        write_h5(out, sim, robot, meta, args.overwrite)
    except OutputRefusedError as exc:  # a file appeared at --out while we ran
        raise refusal(exc, "--out") from None
    except OSError as exc:
        raise CliError(f"cannot write {out!r}: {exc}") from None
    err = np.linalg.norm(sim.tip_error, axis=1)
    msg = (
        f"wrote {out}: arm angle psi = {psi:.3f} rad ({args.arm_angle}; in [0, 2 pi)), paper "
        f"theta4 = {meta['theta4_paper']:.3f} rad; {sim.t.size} samples over {sim.t[-1]:.3g} s, "
        f"{sim.stats['num_steps']} solver steps; tip error {err[0]:.3g} m -> {err[-1]:.3g} m; "
        f"linearised max Re {eig.max_real:.3g} 1/s "
        f"({'stable' if eig.max_real < 0 else 'unstable'})"
    )
    if args.plot:
        try:
            plot(
                png,
                sim,
                f"{robot.name}: r_d = {_vec(tip)} m, psi = {psi:.3f} rad ({args.arm_angle})\n"
                f"Kp = {Kp:.3g} N/m, Kv = {Kv:.3g} N s/m, linearised max Re λ = "
                f"{eig.max_real:.3g} 1/s",
                args.overwrite,
            )
        except OutputRefusedError as exc:
            raise refusal(exc, "--plot") from None
        except OSError as exc:
            raise CliError(f"wrote {out}, but cannot write {png!r}: {exc}") from None
        msg += f"; plot {png}"
    print(msg)
    return 0
