"""Accuracy of racjax.LookupTable against a fresh resolver, as a function of grid spacing.

Region: the box x in [0.12, 0.28], y in [0.28, 0.44], z in [-0.24, -0.08] m around
r_d = [0.2, 0.4, -0.2] (every point within reach of the paper robot). For each spacing h the
nodes of the box get refined optima (dense sweep + Newton on psi); the table is queried at
fixed random off-grid points and compared with the refined optimum there:

* |dpsi|: circular distance between the table's arm angle and the resolver's, rad;
* |dw|: |interpolated w* - resolved w*|, m/N;
* loss: w*(tip) - w(IK(tip, psi_table)), m/N, the robustness a controller gives away by using
  the table's angle instead of the exact optimum (>= 0).

Points flagged as peak switches are compared twice in the same run: with the nodes' second
peaks (the table interpolates along both peaks and takes the better) and without (the nearest
corner's angle).
Also measures the query throughput for a batch of 1e5 tips. Prints Markdown tables.
Run: ``python scripts/lookup_accuracy.py [--points 2000] [--seed 0]`` (about 1-2 min).
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import racjax
from racjax.design import arm_angle_objective
from racjax.maps.lookup import FLAG_PEAK_SWITCH, LookupTable

BOX = np.array([[0.12, 0.28], [0.28, 0.44], [-0.24, -0.08]])  # m
SPACINGS_CM = (8, 4, 2, 1)


def resolve(robot, tips):
    """Refined best arm angle and measure, second-peak angle and measure per tip."""
    out = racjax.best_arm_angle(robot, tips)
    return tuple(
        np.asarray(x)
        for x in (out.arm_angle, out.measure, out.second_arm_angle, out.second_measure)
    )


_objective = jax.jit(jax.vmap(arm_angle_objective, in_axes=(None, 0, 0)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=2000, help="off-grid test points")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    robot = racjax.paper_robot()
    rng = np.random.default_rng(args.seed)
    tests = rng.uniform(BOX[:, 0], BOX[:, 1], (args.points, 3))
    t0 = time.perf_counter()
    psi_ref, w_ref, _, _ = resolve(robot, tests)
    print(f"resolved {args.points} test points in {time.perf_counter() - t0:.1f} s")
    rows, switch_rows = [], []
    table = None
    for h_cm in SPACINGS_CM:
        n = round((BOX[0, 1] - BOX[0, 0]) * 100 / h_cm) + 1
        axes = [np.linspace(lo, hi, n) for lo, hi in BOX]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        t0 = time.perf_counter()
        psi_n, w_n, psi2_n, w2_n = resolve(robot, nodes)
        build = time.perf_counter() - t0
        plain = LookupTable.from_arrays(robot, *axes, psi_n.reshape(n, n, n), w_n.reshape(n, n, n))
        table = LookupTable.from_arrays(
            robot,
            *axes,
            psi_n.reshape(n, n, n),
            w_n.reshape(n, n, n),
            second_arm_angle=psi2_n.reshape(n, n, n),
            second_measure=w2_n.reshape(n, n, n),
        )
        res = table(tests)
        psi_t, w_t = np.asarray(res.arm_angle), np.asarray(res.measure)
        switch = (np.asarray(res.flags) & FLAG_PEAK_SWITCH) != 0
        dpsi = np.abs(np.angle(np.exp(1j * (psi_t - psi_ref))))
        dw = np.abs(w_t - w_ref)
        w_at = np.asarray(_objective(robot, jnp.asarray(tests), jnp.asarray(psi_t)))
        loss = w_ref - w_at
        ok = np.asarray(res.valid) & np.isfinite(psi_ref)
        calm = ok & ~switch
        flagged = ok & switch
        if flagged.any():
            psi_p = np.asarray(plain(tests).arm_angle)
            loss_p = w_ref - np.asarray(_objective(robot, jnp.asarray(tests), jnp.asarray(psi_p)))
            switch_rows.append(
                (
                    h_cm,
                    flagged.sum(),
                    *np.percentile(loss_p[flagged], [50, 95]),
                    loss_p[flagged].max(),
                    *np.percentile(loss[flagged], [50, 95]),
                    loss[flagged].max(),
                )
            )
        rows.append(
            (
                h_cm,
                n,
                build,
                ok.sum(),
                switch[ok].sum(),
                *np.percentile(dpsi[calm], [50, 95]),
                dpsi[ok].max(),
                *np.percentile(dw[calm], [50, 95]),
                *np.percentile(loss[calm], [50, 95]),
                loss[ok].max(),
            )
        )
    # throughput: 1e5 queries in one batch (after compilation)
    big = jnp.asarray(rng.uniform(BOX[:, 0], BOX[:, 1], (100_000, 3)))
    jax.block_until_ready(table(big))
    reps = []
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(table(big))
        reps.append(time.perf_counter() - t0)
    rate = 1e5 / np.median(reps)
    print(
        f"\nmachine: {platform.machine()} {platform.processor() or ''}, jax {jax.__version__}, "
        f"{jax.devices()[0].platform}, float64"
    )
    print(
        f"query throughput (batch of 1e5, median of 5): {rate:.3g} queries/s "
        f"({1e6 / rate:.2f} us per query)\n"
    )
    print(
        "| spacing | nodes/axis | build (s) | test pts | peak-switch flagged | "
        "median dpsi (rad) | p95 dpsi (rad) | max dpsi (rad) | median dw (m/N) | "
        "p95 dw (m/N) | median loss (m/N) | p95 loss (m/N) | max loss (m/N) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for h, n, build, nok, nsw, p50, p95, pmax, w50, w95, l50, l95, lmax in rows:
        print(
            f"| {h} cm | {n} | {build:.1f} | {nok} | {nsw} | {p50:.2e} | {p95:.2e} | "
            f"{pmax:.2e} | {w50:.2e} | {w95:.2e} | {l50:.2e} | {l95:.2e} | {lmax:.2e} |"
        )
    print("\n(median and p95 over points not flagged as peak switches; max over all points)")
    print(
        "\nPoints flagged as peak switches, loss (m/N): nearest corner's angle vs the better "
        "of the two peaks interpolated with the nodes' second peaks"
    )
    print(
        "| spacing | flagged | nearest corner median / p95 / max | second peaks median / p95 / "
        "max |"
    )
    print("|---|---|---|---|")
    for h, nf, a50, a95, amax, b50, b95, bmax in switch_rows:
        print(
            f"| {h} cm | {nf} | {a50:.2e} / {a95:.2e} / {amax:.2e} | {b50:.2e} / {b95:.2e} / "
            f"{bmax:.2e} |"
        )


if __name__ == "__main__":
    main()
