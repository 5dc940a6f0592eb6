"""MuJoCo as the nonlinear judge of the eq.-24 closed loop on the paper robot (docs/mujoco.md).

The paper robot in MJCF (its flexible waist a stiff joint), released as ``racjax simulate``
does (tip 2 mm off r_d along (1, 1, -1), at rest) at the best and the worst arm angle, and
integrated by racjax (diffrax Tsit5, rtol 1e-8) and by MuJoCo (RK4 at ``--timestep`` and at
half of it, :mod:`racjax.mujoco_judge`). Prints the verdicts and the largest differences and
writes a figure of the tip error of both.

    python scripts/mujoco_judge.py --out docs/img/mujoco_judge.png
"""

from __future__ import annotations

import argparse

import numpy as np

import racjax
from racjax.mujoco_judge import PAPER_ARM_MJCF, judge_release
from racjax.plotting import save_figure

#: the paper robot's desired tip, m (``racjax simulate``'s default)
TARGET = (0.2, 0.4, -0.2)


def compare(duration: float, samples: int, timestep: float) -> dict:
    """{"best": ..., "worst": ...}: :func:`racjax.mujoco_judge.judge_release` of the paper arm."""
    robot = racjax.load_mjcf(PAPER_ARM_MJCF, tip="tip")
    return {
        choice: judge_release(
            robot, PAPER_ARM_MJCF, TARGET, choice, None, duration, samples, timestep=timestep
        )
        for choice in ("best", "worst")
    }


def figure(results: dict):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), layout="constrained")
    for ax, (choice, res) in zip(axes, results.items()):
        for key, style, label in (
            ("racjax", "k-", "racjax (Tsit5)"),
            ("mujoco", "r--", "MuJoCo (RK4)"),
        ):
            sim = res[key]
            ax.semilogy(
                sim.t, 1e3 * np.linalg.norm(sim.tip_error, axis=1), style, lw=1, label=label
            )
        ax.set_title(
            f"{choice} arm angle {res['arm_angle']:.3f} rad: linear {res['linear']}, "
            f"MuJoCo {res['verdicts'][1]}",
            fontsize=9,
        )
        ax.set_xlabel("t (s)")
        ax.set_ylabel("|r − r_d| (mm)")
        ax.legend(fontsize=8)
    return fig


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="mujoco_judge.png", help="figure path (.png, .pdf, .svg)")
    p.add_argument("--duration", type=float, default=2.0, help="simulated time, s")
    p.add_argument("--samples", type=int, default=401, help="output samples")
    p.add_argument("--timestep", type=float, default=1e-4, help="MuJoCo's RK4 step, s")
    p.add_argument("--overwrite", action="store_true", help="replace a file not racjax's")
    args = p.parse_args(argv)
    results = compare(args.duration, args.samples, args.timestep)
    for choice, r in results.items():
        print(
            f"{choice}: psi {r['arm_angle']:.4f} rad, measure {r['measure']:.4g} m/N, linear "
            f"max Re {r['linear_max_real']:+.3f} 1/s ({r['linear']}); racjax {r['verdicts'][0]},"
            f" MuJoCo {r['verdicts'][1]} (error growth {r['growth'][0]:.3g}, "
            f"{r['growth'][1]:.3g} 1/s); max tip error {r['max_tip_error']:.3g} m; racjax vs "
            f"MuJoCo: q {r['q_difference']:.2g} rad, tip {r['tip_difference']:.2g} m; halving "
            f"MuJoCo's step: q {r['q_halving']:.2g} rad, tip {r['tip_halving']:.2g} m "
            f"({r['samples_compared']} samples)"
        )
    print("wrote", save_figure(figure(results), args.out, overwrite=args.overwrite, dpi=110))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
