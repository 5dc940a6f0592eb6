"""Design study: move one design parameter of the paper robot by gradient steps to raise the
mean best RAC measure over a region of the workspace.

Objective: W(p) = mean over a grid of tips of w*(tip; p), the best measure over the arm angle
(m/N, <= 0; higher is more robust). Its gradient comes from racjax.optimal_measure_grad (the
envelope theorem at the re-resolved optima: one reverse pass per tip), and every step
re-resolves the optima at the new design, so the printed W is the true re-optimised value.

Parameters (``--param``):
  forearm_com   centre of mass of the forearm along the forearm (m from the elbow; 0.125)
  forearm_mass  mass of the forearm (kg; 5.0); inertia about the CoM unchanged
  upperarm_com  centre of mass of the upper arm along it (m below the shoulder; 0.15)

Writes before/after maps of w* over the slice z = --slice-z (PNG) to --out.
Run: ``python scripts/design_study.py --param forearm_com --steps 8 --out design_study``
(about 1-2 minutes on a 2-core CPU).
"""

from __future__ import annotations

import argparse
import os
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import racjax
from racjax.design import optimal_measure, optimal_measure_grad

# region of the workspace: 4 x 4 x 4 tips around r_d = [0.2, 0.4, -0.2] (the accuracy box)
REGION = np.array([[0.12, 0.28], [0.28, 0.44], [-0.24, -0.08]])

#: name: (leaf, index, sign, bounds, max step, unit): value = sign * leaf[index]
PARAMS = {
    "forearm_com": ("link_com", (4, 2), 1.0, (0.02, 0.23), 0.01, "m"),
    "forearm_mass": ("link_mass", (4,), 1.0, (1.0, 10.0), 0.5, "kg"),
    "upperarm_com": ("link_com", (3, 2), -1.0, (0.02, 0.28), 0.01, "m"),
}


def with_value(robot, name, value):
    leaf, index, sign, *_ = PARAMS[name]
    return robot.replace(**{leaf: getattr(robot, leaf).at[index].set(sign * value)})


def value_of(robot, name):
    leaf, index, sign, *_ = PARAMS[name]
    return sign * float(np.asarray(getattr(robot, leaf))[index])


def objective_and_grad(robot, name, tips):
    leaf, index, sign, *_ = PARAMS[name]
    out = optimal_measure_grad(robot, tips)
    return float(out.measure), sign * float(np.asarray(getattr(out.grad, leaf))[index])


def slice_map(robot, z, n):
    xs, ys = np.linspace(0.0, 0.45, n), np.linspace(0.05, 0.6, n)
    tips = np.stack(np.meshgrid(xs, ys, [z], indexing="ij"), axis=-1).reshape(-1, 3)
    return xs, ys, optimal_measure(robot, tips).measure.reshape(n, n)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--param", choices=sorted(PARAMS), default="forearm_com")
    parser.add_argument("--steps", type=int, default=8)
    parser.add_argument("--points", type=int, default=4, help="tips per axis of the region")
    parser.add_argument("--slice-z", type=float, default=-0.2, help="z of the maps, m")
    parser.add_argument("--map-points", type=int, default=41, help="map resolution per axis")
    parser.add_argument("--out", default="design_study")
    args = parser.parse_args()
    os.makedirs(args.out, exist_ok=True)
    name = args.param
    _, _, _, (lo, hi), max_step, unit = PARAMS[name]
    axes = [np.linspace(a, b, args.points) for a, b in REGION]
    tips = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    robot0 = racjax.paper_robot()
    robot = robot0
    t0 = time.perf_counter()
    W, g = objective_and_grad(robot, name, tips)
    print(
        f"parameter {name} ({unit}); region {len(tips)} tips, "
        f"x {REGION[0]}, y {REGION[1]}, z {REGION[2]} m"
    )
    print(
        f"{'step':>4} {name + ' (' + unit + ')':>20} {'mean w* (m/N)':>15} "
        f"{'dW/dp (m/N/' + unit + ')':>20} {'predicted dW':>13}"
    )
    print(f"{0:>4} {value_of(robot, name):>20.6f} {W:>15.6e} {g:>20.6e} {'':>13}")
    history = [(value_of(robot, name), W)]
    step_cap = max_step
    for k in range(1, args.steps + 1):
        while True:
            p = value_of(robot, name)
            p_new = float(
                np.clip(
                    p + np.clip(g * step_cap / max(abs(g), 1e-300), -step_cap, step_cap), lo, hi
                )
            )
            trial = with_value(robot, name, p_new)
            W_new, g_new = objective_and_grad(trial, name, tips)
            if W_new > W or step_cap < 1e-4 * max_step:
                break
            step_cap *= 0.5  # overshoot: halve the step and retry
        predicted = g * (p_new - p)
        robot, W, g = trial, W_new, g_new
        history.append((p_new, W))
        print(f"{k:>4} {p_new:>20.6f} {W:>15.6e} {g:>20.6e} {predicted:>13.3e}")
        if p_new in (lo, hi):
            print(f"     reached the bound {p_new} {unit}")
            break
    print(
        f"mean w*: {history[0][1]:.6e} -> {history[-1][1]:.6e} m/N "
        f"({name} {history[0][0]:.4f} -> {history[-1][0]:.4f} {unit}); "
        f"{time.perf_counter() - t0:.1f} s"
    )
    # before / after maps over the slice
    xs, ys, before = slice_map(robot0, args.slice_z, args.map_points)
    _, _, after = slice_map(robot, args.slice_z, args.map_points)
    finite = np.concatenate([before[np.isfinite(before)], after[np.isfinite(after)]])
    vmin = np.percentile(finite, 2)
    fig, axs = plt.subplots(1, 3, figsize=(15, 4.6), constrained_layout=True)
    titles = (
        f"before: {name} = {history[0][0]:.4f} {unit}",
        f"after: {name} = {history[-1][0]:.4f} {unit}",
        "after - before",
    )
    cmap = plt.get_cmap("viridis").with_extremes(bad="0.8")
    for ax, data, title in zip(axs, (before, after, after - before), titles):
        if title.startswith("after -"):
            lim = np.nanmax(np.abs(data))
            im = ax.pcolormesh(
                xs,
                ys,
                data.T,
                cmap=plt.get_cmap("RdBu").with_extremes(bad="0.8"),
                vmin=-lim,
                vmax=lim,
                shading="nearest",
            )
        else:
            im = ax.pcolormesh(xs, ys, data.T, cmap=cmap, vmin=vmin, vmax=0.0, shading="nearest")
        ax.add_patch(
            plt.Rectangle(
                (REGION[0, 0], REGION[1, 0]),
                np.ptp(REGION[0]),
                np.ptp(REGION[1]),
                fill=False,
                ec="r",
                lw=1.2,
            )
        )
        ax.set(title=title, xlabel="x (m)", ylabel="y (m)", aspect="equal")
        fig.colorbar(im, ax=ax, label="best measure w* (m/N)")
    fig.suptitle(
        f"best RAC measure over z = {args.slice_z} m (grey: unreachable; red box: design region)"
    )
    path = os.path.join(args.out, f"design_{name}.png")
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")
    print(
        f"slice z = {args.slice_z}: mean w* over reachable cells "
        f"{np.nanmean(before):.4e} -> {np.nanmean(after):.4e} m/N"
    )


if __name__ == "__main__":
    main()
