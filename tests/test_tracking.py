"""Tracking with a scheduled arm angle (racjax.tracking): independent checks.

* paths: the built-in paths against their closed forms, the interpolant exact on a constant
  path, its rate against finite differences, CSV reading and the command-line syntax;
* the null-space term exerts no static tip force (J_v^+T P = 0) and its hand-built
  linearisation equals jax.jacfwd of the nonlinear tracking vector field;
* a constant path without the null-space term reproduces racjax.simulation.simulate exactly;
* on the paper robot (and TALOS, slow tier) the table-scheduled run stays stable on a path
  where the worst arm angle diverges, as the frozen-time linearised eigenvalues predict.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import racjax
from racjax import simulation as sim
from racjax import tracking as tr
from racjax.rbd.kinematics import tip_jacobian

TIP = np.array([0.2, 0.4, -0.2])
PSI_BEST = 1.920
KP, KV = 8.0e4, 2.4e3
#: the path of the stability comparison: 10 cm up and in, 1 s, then 0.5 s at rest
PATH_SPEC = "line:0.2,0.4,-0.2:0.1,0.45,-0.1:1.0"


def test_line_and_circle_paths_against_their_closed_forms():
    line = tr.line_path([0.0, 0.0, 0.0], [1.0, 2.0, 3.0], 2.0, samples=11)
    t = np.asarray(line.t)
    s = t / 2.0
    np.testing.assert_allclose(
        np.asarray(line.r), np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, [1.0, 2.0, 3.0])
    )
    circle = tr.circle_path([0.1, 0.2, 0.3], 0.05, 1.0, normal=(0, 0, 2), samples=9)
    r = np.asarray(circle.r) - [0.1, 0.2, 0.3]
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 0.05, rtol=1e-12)
    np.testing.assert_allclose(r[:, 2], 0.0, atol=1e-15)
    np.testing.assert_allclose(r[0], [0.05, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(r[-1], [0.05, 0.0, 0.0], atol=1e-15)
    # right-handed about the normal: a quarter of the way in time is past 0 towards +y
    assert r[2, 1] > 0


def test_interpolant_is_exact_on_a_constant_path_and_its_rate_is_the_derivative():
    const = tr.constant_path(TIP, 1.0)
    for t in (-1.0, 0.0, 0.37, 1.0, 5.0):
        r, v = tr.path_at(const, t)
        assert np.array_equal(np.asarray(r), TIP) and np.all(np.asarray(v) == 0.0)
    line = tr.line_path([0.0, 0.0, 0.0], [0.3, -0.1, 0.2], 1.0, samples=201)
    f = jax.jit(lambda s: tr.path_at(line, s))
    h = 1e-6
    for t in (0.1, 0.5, 0.77):
        r, v = f(t)
        fd = (np.asarray(f(t + h)[0]) - np.asarray(f(t - h)[0])) / (2 * h)
        np.testing.assert_allclose(np.asarray(v), fd, rtol=1e-5, atol=1e-9)
        # the minimum-jerk line in closed form (the interpolation error of 201 samples)
        s = t
        exact = (10 * s**3 - 15 * s**4 + 6 * s**5) * np.array([0.3, -0.1, 0.2])
        np.testing.assert_allclose(np.asarray(r), exact, atol=1e-7)
    # held still outside the time range
    r, v = f(3.0)
    np.testing.assert_allclose(np.asarray(r), [0.3, -0.1, 0.2], atol=1e-15)
    assert np.all(np.asarray(v) == 0.0)


def test_parse_path_and_csv(tmp_path):
    p = tr.parse_path("line:0,0,0:1,1,1:2")
    assert float(p.t[-1]) == 2.0 and np.allclose(np.asarray(p.r[-1]), 1.0)
    c = tr.parse_path("circle:0,0,0:0.1:1:1,0,0")
    assert np.allclose(np.asarray(c.r)[:, 0], 0.0)
    f = tmp_path / "p.csv"
    f.write_text("t,x,y,z\n0,0.2,0.4,-0.2\n0.5,0.2,0.41,-0.2\n1.0,0.2,0.42,-0.2\n")
    q = tr.parse_path(str(f))
    np.testing.assert_allclose(np.asarray(q.t), [0, 0.5, 1.0])
    np.testing.assert_allclose(np.asarray(tr.parse_path(f"csv:{f}").r), np.asarray(q.r))
    for bad, message in (
        ("spiral:1", "expected line"),
        ("line:0,0:1,1,1:2", "the start"),
        ("line:0,0,0:1,1,1:-2", "duration"),
        ("circle:0,0,0:0:1", "radius"),
        ("circle:0,0,0:0.1", "expected circle"),
    ):
        with pytest.raises(ValueError, match=message):
            tr.parse_path(bad)
    f.write_text("0,0,0,0\n0,1,1,1\n")
    with pytest.raises(ValueError, match="strictly increasing"):
        tr.csv_path(f)
    f.write_text("0,0,0,0\nx,1,1,1\n")
    with pytest.raises(ValueError, match=":2: expected"):
        tr.csv_path(f)


def test_null_space_torque_exerts_no_static_tip_force(paper):
    rng = np.random.default_rng(1)
    q = jnp.asarray(sim.release_state(paper, np.asarray(_q(paper, PSI_BEST)), [0.01, 0, 0]))
    a = np.asarray(paper.active_index)
    J_v = np.asarray(tip_jacobian(paper, sim.controller_view(paper, q)))[:, a]
    for _ in range(3):
        q_ref = q + jnp.asarray(rng.normal(0, 0.3, q.shape))
        qd, qd_ref = (jnp.asarray(rng.normal(0, 1, q.shape)) for _ in range(2))
        Kn = np.diag(rng.uniform(10, 100, a.size))
        tau = np.asarray(_null(paper, q, qd, q_ref, qd_ref, Kn, 0.1 * Kn))
        # the tip force that balances tau statically: J_v^+T tau = 0
        np.testing.assert_allclose(np.linalg.pinv(J_v).T @ tau, 0.0, atol=1e-10)
        assert np.linalg.norm(tau) > 1.0  # not trivially zero


_ik = jax.jit(racjax.arm_angle_ik)
_null = jax.jit(sim.null_space_torque)


def _q(robot, psi, tip=TIP):
    q, ok = _ik(robot, jnp.asarray(tip), jnp.asarray(psi))
    assert bool(ok)
    return np.asarray(q)


@pytest.mark.slow
def test_null_space_linearisation_matches_autodiff_of_the_tracking_field(paper):
    q = jnp.asarray(_q(paper, 4.7))
    n = len(paper.active_index)
    Kn, Dn = np.diag([40.0, 60.0, 50.0, 30.0]), np.diag([4.0, 6.0, 5.0, 3.0])
    path = tr.constant_path(TIP)
    schedule = (jnp.asarray([0.0, 1.0]), jnp.stack([q, q]))
    Kp, Kv = sim.gain_matrix(KP), sim.gain_matrix(KV)
    field = lambda x: tr.tracking_rhs(
        paper, 0.3, x, path, Kp, Kv, schedule, jnp.asarray(Kn), jnp.asarray(Dn)
    )
    A_ad = np.asarray(jax.jit(jax.jacfwd(field))(jnp.concatenate([q, jnp.zeros(5)])))
    M, D_c, K_c = (np.asarray(x) for x in sim.closed_loop_matrices(paper, q, KP, KV, Kn, Dn))
    A = np.block(
        [[np.zeros((5, 5)), np.eye(5)], [-np.linalg.solve(M, K_c), -np.linalg.solve(M, D_c)]]
    )
    np.testing.assert_allclose(A_ad, A, rtol=1e-7, atol=1e-6 * np.abs(A).max())
    # the null-space term opposes the self-motion: nothing is left to project out
    eig = sim.closed_loop_eigenvalues(paper, q, KP, KV, np.diag(Kn), np.diag(Dn))
    assert eig.self_motion_dim == 0 and eig.eigenvalues.size == 10
    assert n == 4


@pytest.mark.slow
def test_constant_path_without_null_space_is_simulate_exactly(paper):
    q_d = _q(paper, PSI_BEST)
    q0 = sim.release_state(paper, q_d, [0.002, 0.001, -0.001])
    kw = {"duration": 0.05, "samples": 101, "rtol": 1e-6, "atol": 1e-8}
    ref = sim.simulate(paper, TIP, q0, Kp=KP, Kv=KV, **kw)
    run = tr.track(paper, tr.constant_path(TIP, 0.05), q0, Kp=KP, Kv=KV, **kw)
    np.testing.assert_array_equal(run.t, ref.t)
    np.testing.assert_array_equal(run.q, ref.q)
    np.testing.assert_array_equal(run.qd, ref.qd)
    np.testing.assert_array_equal(run.tip_error, ref.tip_error)
    for k in ("num_steps", "num_accepted_steps", "num_rejected_steps"):
        assert run.stats[k] == ref.stats[k]


def _paper_table(paper, path, spacing=0.05):
    """A table over the path's box (a margin of one cell), from racjax.best_arm_angle."""
    r = np.asarray(path.r)
    axes = [
        np.arange(lo - spacing, hi + 1.5 * spacing, spacing)
        for lo, hi in zip(r.min(axis=0), r.max(axis=0))
    ]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    res = racjax.best_arm_angle(paper, np.stack([X, Y, Z], -1).reshape(-1, 3))
    shape = X.shape
    return racjax.LookupTable.from_arrays(
        paper,
        *axes,
        res.arm_angle.reshape(shape),
        res.measure.reshape(shape),
        res.valid.reshape(shape),
    )


@pytest.mark.slow
def test_paper_scheduled_run_stays_stable_where_the_worst_diverges(paper):
    path = tr.parse_path(PATH_SPEC)
    table = _paper_table(paper, path)
    runs = tr.compare_schedules(paper, path, table, samples=151)
    sched, fixed, worst = (runs[k][1] for k in ("scheduled", "fixed", "worst"))
    # the oracle: the frozen-time linearisation along the path
    assert sched.linear_max_real < 0 and worst.linear_max_real > 0
    assert sched.stable and not sched.diverged
    assert worst.diverged and not worst.stable
    # the scheduled run tracks to within a millimetre and the base barely moves
    assert sched.max_error < 1e-3 and sched.max_energy < 1e-3
    assert worst.max_energy > 1e3 * sched.max_energy
    # the scheduled arm angle follows the table's best
    run = runs["scheduled"][0]
    np.testing.assert_allclose(run.measure[-1], run.schedule.measure[-1], rtol=0.05)
    assert fixed.stable  # the start's best held fixed stays stable on this short path


@pytest.mark.slow
def test_human_scheduled_run_tracks_and_stays_stable():
    """The example-robot-data human (lumbar passive, analytic route): the table-scheduled run
    tracks a 5 cm line and stays stable. Measured: on this robot the worst arm angle does not
    diverge either (its vibration modes stay stable at every gain, test_simulation's
    test_real_robots_best_and_worst_under_the_linearised_loop), so the comparison shows the
    measure and the base energy, not a divergence."""
    from test_simulation import HUMAN_ARGS, HUMAN_FILE, HUMAN_QA, _robots, _target

    if _robots() is None:
        pytest.skip("example-robot-data is not installed")
    robot = racjax.load_urdf(_robots() / HUMAN_FILE, **HUMAN_ARGS)
    start = _target(robot, HUMAN_QA)
    path = tr.line_path(start, start + [0.03, 0.03, 0.03], 1.0)
    r = np.asarray(path.r)
    axes = [np.linspace(lo - 0.02, hi + 0.02, 3) for lo, hi in zip(r.min(0), r.max(0))]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    res = racjax.best_arm_angle(robot, np.stack([X, Y, Z], -1).reshape(-1, 3))
    s = X.shape
    table = racjax.LookupTable.from_arrays(
        robot, *axes, res.arm_angle.reshape(s), res.measure.reshape(s), res.valid.reshape(s)
    )
    runs = tr.compare_schedules(robot, path, table, samples=151)
    sched, worst = runs["scheduled"][1], runs["worst"][1]
    assert sched.linear_max_real < 0 and sched.stable
    assert sched.max_error < 2e-3
    assert sched.mean_measure > worst.mean_measure


@pytest.mark.slow
def test_cli_simulate_path_with_a_lut(tmp_path, capsys):
    from racjax.cli.main import main
    from racjax.plotting import is_racjax_figure

    lut = tmp_path / "map.h5"
    grid = ["--x", "0.05:0.25:5", "--y", "0.35:0.5:4", "--z", "-0.25:-0.05:5"]
    assert main(["map", "--out", str(lut), "--quiet", *grid]) == 0
    out = tmp_path / "track.h5"
    argv = ["simulate", "--path", PATH_SPEC, "--lut", str(lut), "--samples", "151"]
    assert main([*argv, "--out", str(out), "--plot"]) == 0
    text = capsys.readouterr().out
    assert "scheduled:" in text and "worst:" in text and "DIVERGED" in text
    import h5py

    with h5py.File(out, "r") as f:
        assert f.attrs["racjax_kind"] == "simulation" and f.attrs["mode"] == "tracking"
        for name in ("scheduled", "fixed", "worst"):
            g = f[name]
            assert g["base_energy"].attrs["units"] == "J"
            assert g["r_d"].shape[1] == 3 and g["schedule_q"].shape == (41, 5)
        assert f["scheduled"].attrs["stable"] and not f["worst"].attrs["stable"]
    assert is_racjax_figure(tmp_path / "track.png")
    # the errors: --path without --lut, --lut without --path, a bad path
    for bad, message in (
        (["--path", PATH_SPEC], "--lut"),
        (["--lut", str(lut)], "--path"),
        (["--path", "spiral:1", "--lut", str(lut)], "expected line"),
    ):
        assert main(["simulate", "--out", str(tmp_path / "x.h5"), *bad]) == 2
        assert message in capsys.readouterr().err
