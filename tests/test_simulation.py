"""Closed-loop simulation (eqs. 1, 2, 24) and its linearisation: independent cross-checks.

* the forward-mode Coriolis term against racjax.coriolis_centrifugal (reverse mode);
* the hand-built linearised state matrix against jax.jacfwd of the nonlinear vector field;
* the self-motion-free eigenvalues against a literal SciPy eigen-decomposition of eqs. 4, 24;
* nonlinear trajectories against the matrix exponential of the linearisation (second order);
* energy conservation of the free undamped arm, dissipation with damping;
* the stability margin bracket.
"""

from __future__ import annotations

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import racjax
from racjax import simulation as sim
from racjax.cli.main import main

TIP = np.array([0.2, 0.4, -0.2])
PSI_BEST, PSI_WORST = 1.920, -1.580  # near the Fig. 3 extremes (checked in test_reproduce)
KP, KV = 8.0e4, 2.4e3
SAMPLES = 101  # one output shape for every simulation here: one compilation


_ik = jax.jit(racjax.arm_angle_ik)


def _q(paper, psi):
    q, ok = _ik(paper, jnp.asarray(TIP), jnp.asarray(psi))
    assert bool(ok)
    return np.asarray(q)


@pytest.fixture(scope="module")
def q_best(paper):
    return _q(paper, PSI_BEST)


@pytest.fixture(scope="module")
def q_worst(paper):
    return _q(paper, PSI_WORST)


def test_forward_mode_coriolis_matches_dynamics(paper):
    rng = np.random.default_rng(0)
    q, qd = jnp.asarray(rng.uniform(-2, 2, (4, 5))), jnp.asarray(rng.uniform(-3, 3, (4, 5)))
    ours = jax.jit(jax.vmap(lambda a, b: sim.coriolis(paper, a, b)))(q, qd)
    ref = jax.jit(jax.vmap(lambda a, b: racjax.coriolis_centrifugal(paper, a, b)))(q, qd)
    np.testing.assert_allclose(ours, ref, rtol=1e-10, atol=1e-12)


def test_rest_state_is_an_equilibrium(paper, q_best):
    x = jnp.concatenate([jnp.asarray(q_best), jnp.zeros(5)])
    xdot = jax.jit(sim.closed_loop_rhs)(
        paper, x, jnp.asarray(TIP), sim.gain_matrix(KP), sim.gain_matrix(KV)
    )
    np.testing.assert_allclose(xdot, 0.0, atol=1e-9)


@pytest.mark.slow
def test_linearisation_matches_autodiff_of_the_vector_field(paper, q_best, q_worst):
    Kp, Kv, tip = sim.gain_matrix(KP), sim.gain_matrix(KV), jnp.asarray(TIP)
    jac = jax.jit(jax.jacfwd(lambda z: sim.closed_loop_rhs(paper, z, tip, Kp, Kv)))
    by_hand = jax.jit(lambda q: sim.closed_loop_state_matrix(paper, q, Kp, Kv))
    for q in (q_best, q_worst):
        A_ad = jac(jnp.concatenate([jnp.asarray(q), jnp.zeros(5)]))
        A = by_hand(jnp.asarray(q))
        np.testing.assert_allclose(A, A_ad, rtol=1e-9, atol=1e-6 * np.abs(A_ad).max())


_mass = jax.jit(racjax.mass_matrix)
_jac = jax.jit(racjax.tip_jacobian)


def _literal_eigenvalues(paper, q):
    """Eq. 4 with eq. 24 substituted, built from M and J only, SciPy eig, no projection."""
    M = np.asarray(_mass(paper, jnp.asarray(q)))
    J = np.asarray(_jac(paper, jnp.asarray(q)))
    N = 5
    K = np.zeros((N, N))
    D = np.zeros((N, N))
    K[0, 0], D[0, 0] = 3.0e4, 2.0
    B = np.zeros((N, 3))
    B[1:] = J[:, 1:].T  # J_v^T: q_p at equilibrium, so J_v is the active block of J
    Kc, Dc = K + KP * B @ J, D + KV * B @ J
    A = np.block(
        [[np.zeros((N, N)), np.eye(N)], [-np.linalg.solve(M, Kc), -np.linalg.solve(M, Dc)]]
    )
    return scipy.linalg.eigvals(A)


def test_eigenvalues_against_literal_scipy(paper, q_best, q_worst):
    for q, sign in ((q_best, -1), (q_worst, 1)):
        eig = sim.closed_loop_eigenvalues(paper, q, KP, KV)
        lit = _literal_eigenvalues(paper, q)
        # the literal spectrum has the self-motion pair near 0 (split to +-sqrt(eps) scale)
        near_zero = np.argsort(np.abs(lit))[:2]
        assert np.abs(lit[near_zero]).max() < 1e-3
        rest = np.delete(lit, near_zero)
        assert eig.self_motion_dim == 1 and eig.eigenvalues.size == 8
        for lam in eig.eigenvalues:
            assert np.min(np.abs(rest - lam)) < 1e-7 * max(1.0, abs(lam))
        assert np.sign(eig.max_real) == sign  # best stable, worst unstable (Figs. 6, 7)
        assert abs(eig.max_real - rest.real.max()) < 1e-7


def test_self_motion_basis_is_the_tip_preserving_active_motion(paper, q_best):
    _, D_c, K_c = (
        np.asarray(x)
        for x in sim._loop_parts(
            paper, jnp.asarray(q_best), sim.gain_matrix(KP), sim.gain_matrix(KV)
        )
    )
    Nn, W = sim.self_motion_basis(K_c, D_c)
    assert Nn.shape == (5, 1) and W.shape == (5, 4)
    J = np.asarray(_jac(paper, jnp.asarray(q_best)))
    np.testing.assert_allclose(J @ Nn, 0.0, atol=1e-12)
    assert abs(Nn[0, 0]) < 1e-12  # the passive joint does not move
    np.testing.assert_allclose(W.T @ Nn, 0.0, atol=1e-12)


def test_stability_margin_brackets_the_loss_of_stability(paper, q_best, q_worst):
    a_worst = sim.stability_margin(paper, q_worst, KP, KV)
    assert 1e-3 < a_worst < 1.0  # the paper's gains (alpha = 1) destabilise the worst case
    below, above = sim.max_real_over_gains(
        paper, q_worst, KP, KV, [a_worst * 0.999, a_worst * 1.001]
    )
    assert below < 0 < above
    lower = sim.max_real_over_gains(paper, q_worst, KP, KV, np.geomspace(1e-3, a_worst, 20)[:-1])
    assert np.all(lower < 0)
    assert sim.stability_margin(paper, q_best, KP, KV, cap=100.0) == 100.0


def test_gain_and_input_errors(paper, q_best):
    with pytest.raises(ValueError, match="Kp"):
        sim.gain_matrix(np.ones((2, 2)), "Kp")
    q = q_best.copy()
    q[0] = 0.01
    with pytest.raises(ValueError, match="equilibrium"):
        sim.closed_loop_eigenvalues(paper, q, KP, KV)
    with pytest.raises(ValueError, match="solver"):
        sim.simulate(paper, TIP, q_best, solver="euler")


def _linear_response(paper, q, dq, ts):
    A = np.asarray(sim.closed_loop_state_matrix(paper, jnp.asarray(q), KP, KV))
    x0 = np.concatenate([dq, np.zeros(5)])
    return np.stack([scipy.linalg.expm(A * t) @ x0 for t in ts])


@pytest.mark.slow
def test_nonlinear_release_agrees_with_linearisation_to_second_order(paper, q_best):
    """|x_nonlinear - x_linear| = O(a^2): doubling the release amplitude quadruples it."""
    deviations = []
    for a in (1e-3, 2e-3):
        q0 = np.asarray(sim.release_state(paper, q_best, a * np.array([1.0, 1.0, -1.0])))
        dq = q0 - q_best
        run = sim.simulate(paper, TIP, q0, duration=0.1, samples=SAMPLES, rtol=1e-11, atol=1e-13)
        lin = _linear_response(paper, q_best, dq, run.t)
        x_nl = np.concatenate([run.q - q_best, run.qd], axis=1)
        scale = np.abs(lin).max()
        deviations.append(np.abs(x_nl - lin).max() / scale)
    assert deviations[0] < 1e-2  # the linearisation describes a small release
    ratio = deviations[1] / deviations[0]
    assert 1.6 < ratio < 2.4, ratio  # relative deviation O(a): absolute O(a^2)


_energy = jax.jit(jax.vmap(sim.total_energy, in_axes=(None, 0, 0)))
_kinetic = jax.jit(jax.vmap(racjax.kinetic_energy, in_axes=(None, 0, 0)))


@pytest.mark.slow
def test_energy_of_the_free_undamped_arm_is_conserved(paper, q_best):
    robot = paper.replace(damping=jnp.zeros(1))
    q0 = q_best + np.array([0.02, 0.1, -0.1, 0.2, 0.1])
    qd0 = np.array([1.0, 0.5, -0.5, 1.0, -1.0])
    run = sim.simulate(
        robot,
        TIP,
        q0,
        qd0,
        duration=0.1,
        samples=SAMPLES,
        controlled=False,
        rtol=1e-11,
        atol=1e-13,
        stop_error=10.0,
    )
    energy = np.asarray(_energy(robot, jnp.asarray(run.q), jnp.asarray(run.qd)))
    kinetic = np.asarray(_kinetic(robot, jnp.asarray(run.q), jnp.asarray(run.qd)))
    assert kinetic.max() - kinetic.min() > 0.1 * kinetic.max()  # energy really is exchanged
    assert np.abs(energy - energy[0]).max() < 1e-8 * kinetic.max()
    # with the waist damping the energy only decreases
    run_d = sim.simulate(
        paper,
        TIP,
        q0,
        qd0,
        duration=0.1,
        samples=SAMPLES,
        controlled=False,
        rtol=1e-11,
        atol=1e-13,
        stop_error=10.0,
    )
    e_d = np.asarray(_energy(paper, jnp.asarray(run_d.q), jnp.asarray(run_d.qd)))
    assert np.all(np.diff(e_d) < 1e-9 * kinetic.max()) and e_d[-1] < e_d[0]


def test_run_stops_at_the_error_bound(paper, q_best):
    """The free arm falls under gravity: the run ends once |r - r_d| exceeds stop_error."""
    run = sim.simulate(
        paper,
        TIP,
        q_best,
        duration=0.1,
        samples=SAMPLES,
        controlled=False,
        stop_error=0.01,
        rtol=1e-6,
        atol=1e-8,
    )
    assert run.stats["terminated"] and run.stats["result"] == "event_occurred"
    err = np.linalg.norm(run.tip_error, axis=1)
    assert 10 < run.t.size < SAMPLES and np.all(np.isfinite(run.q))
    assert 0.005 < err[-1] < 0.0105  # the last samples (diffrax stops at a step end)
    # free fall from rest: |r - r_d| ~ g t^2 / 2 at the start (upper bound, joints resist)
    assert err[-1] < 0.5 * 9.81 * run.t[-1] ** 2 * 1.5


def test_cli_simulate_writes_hdf5_and_plot(tmp_path, capsys):
    out = tmp_path / "sim.h5"
    rc = main(
        [
            "simulate",
            "--robot",
            "paper",
            "--target",
            "0.2",
            "0.4",
            "-0.2",
            "--arm-angle",
            str(PSI_BEST),
            "--duration",
            "0.05",
            "--samples",
            str(SAMPLES),
            "--rtol",
            "1e-6",
            "--atol",
            "1e-8",
            "--out",
            str(out),
            "--plot",
        ]
    )
    assert rc == 0
    assert "stable" in capsys.readouterr().out
    with h5py.File(out, "r") as f:
        assert f.attrs["arm_angle"] == pytest.approx(PSI_BEST)  # already in [0, 2 pi)
        for name, unit, shape in (
            ("t", "s", (SAMPLES,)),
            ("q", "rad", (SAMPLES, 5)),
            ("qd", "rad/s", (SAMPLES, 5)),
            ("tip_error", "m", (SAMPLES, 3)),
        ):
            assert f[name].shape == shape and f[name].attrs["units"] == unit
        assert f["t"][-1] == pytest.approx(0.05)
        np.testing.assert_allclose(f.attrs["r_d"], TIP)
        assert f.attrs["linear_stable"]
        err = f["tip_error_norm"][...]
        assert err[-1] < 0.2 * err[0]
        assert f.attrs["racjax_kind"] == "simulation"  # a rerun recognises its own file
    assert (tmp_path / "sim.png").stat().st_size > 10_000
    from racjax.plotting import is_racjax_figure

    assert is_racjax_figure(tmp_path / "sim.png")


def test_cli_simulate_reports_arm_angles_in_zero_two_pi(tmp_path, capsys):
    """A negative --arm-angle is the same circle point, reported (and stored) in [0, 2 pi);
    --help shows the defaults."""
    out = tmp_path / "w.h5"
    argv = ["simulate", "--arm-angle", str(PSI_WORST), "--duration", "0.05"]
    argv += ["--samples", str(SAMPLES), "--rtol", "1e-6", "--atol", "1e-8", "--out", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    psi = PSI_WORST + 2 * np.pi
    assert f"psi = {psi:.3f} rad" in text and "-1.580" not in text
    with h5py.File(out, "r") as f:
        assert f.attrs["arm_angle"] == pytest.approx(psi, abs=1e-12)
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    helptext = capsys.readouterr().out
    assert "(default: 1e-08)" in helptext and "--target X Y Z" in helptext
    assert "--tip TIP" in helptext and "--lock NAME[=VALUE]" in helptext  # as for map


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--arm-angle", "sideways"], "--arm-angle"),
        (["--target", "0.2", "2.0", "-0.2"], "reach"),
        (["--duration", "-1"], "--duration"),
    ],
)
def test_cli_simulate_errors(tmp_path, capsys, argv, message):
    rc = main(["simulate", "--out", str(tmp_path / "x.h5"), "--arm-angle", "0.5", *argv])
    assert rc == 2
    assert message in capsys.readouterr().err


# -- any robot: operating points through the route that applies ---------------------------

TALOS_FILE = "talos_data/robots/talos_reduced.urdf"
TALOS_ARGS = {
    "tip": "gripper_left_base_link",
    "passive": {"torso_1_joint": (4.0e4, 8.0), "torso_2_joint": (6.0e4, 12.0)},
    "locked": {"arm_left_5_joint": 0.4, "arm_left_6_joint": -0.3, "arm_left_7_joint": 0.2},
}
#: TALOS's desired tip: the tip at active joints (0.3, 0.5, -0.4, -0.9) (tests/test_general_arm)
TALOS_QA = np.array([0.3, 0.5, -0.4, -0.9])
HUMAN_FILE = "human_description/robots/human.urdf"
HUMAN_ARGS = {
    "tip": "left_hand",
    "passive": {"middle_lumbar_Z": (2.0e4, 10.0), "middle_lumbar_X": (2.0e4, 10.0)},
    "locked": dict.fromkeys(
        (
            "middle_thoracic_Z",
            "middle_thoracic_X",
            "middle_thoracic_Y",
            "left_clavicle_joint_X",
            "left_elbow_Y",
            "left_wrist_Z",
            "left_wrist_X",
        ),
        0.0,
    ),
}
HUMAN_QA = np.array([0.3, 0.5, -0.4, -1.2])
GAINS = (0.01, 0.1, 1.0, 10.0)  # multiples of the paper's (Kp, Kv)
KN, DN = 50.0, 5.0  # racjax.tracking's default null-space gains


def _robots():
    from oracles import example_robot_data

    return example_robot_data()


def talos():
    return racjax.load_urdf(_robots() / TALOS_FILE, **TALOS_ARGS)


def _target(robot, qa):
    from racjax.rbd.kinematics import tip_position

    q = robot.rest_configuration().at[jnp.asarray(robot.active_index)].set(jnp.asarray(qa))
    return np.asarray(tip_position(robot, q))


@pytest.mark.slow
def test_operating_point_on_the_paper_robot_is_the_fig3_pair_and_its_claim(paper):
    best = sim.operating_point(paper, TIP, "best")
    worst = sim.operating_point(paper, TIP, "worst")
    given = sim.operating_point(paper, TIP, PSI_WORST)
    assert best.route == "analytic" and best.branch == 0
    assert best.arm_angle == pytest.approx(PSI_BEST, abs=2e-3)
    assert worst.arm_angle == pytest.approx(PSI_WORST + 2 * np.pi, abs=2e-3)
    assert given.choice == "given" and given.arm_angle == pytest.approx(PSI_WORST + 2 * np.pi)
    for op in (best, worst):  # a rest state on the desired tip
        np.testing.assert_allclose(_target(paper, op.q[1:]), TIP, atol=1e-10)
    assert best.measure > worst.measure
    # the paper's claim at its gains: stable at the best, unstable at the worst
    assert sim.closed_loop_eigenvalues(paper, best.q, KP, KV).max_real < 0
    assert sim.closed_loop_eigenvalues(paper, worst.q, KP, KV).max_real > 0
    with pytest.raises(ValueError, match="arm_angle"):
        sim.operating_point(paper, TIP, "sideways")
    with pytest.raises(ValueError, match="reach"):
        sim.operating_point(paper, [0.2, 2.0, -0.2], 0.5)


def _real_robot_claim(robot, qa, route):
    """best/worst operating points and the linearised loop over GAINS: (best, worst, table)
    with table[c][g] = (max Re without, max Re with the null-space term, the +-pair)."""
    tip = _target(robot, qa)
    ops = {c: sim.operating_point(robot, tip, c) for c in ("best", "worst")}
    for op in ops.values():
        assert op.route == route and op.branch >= 0
        np.testing.assert_allclose(
            _target(robot, op.q[np.asarray(robot.active_index)]), tip, atol=1e-8
        )
    assert ops["best"].measure > ops["worst"].measure
    table = {}
    for c, op in ops.items():
        rows = []
        for g in GAINS:
            plain = sim.closed_loop_eigenvalues(robot, op.q, g * KP, g * KV)
            null = sim.closed_loop_eigenvalues(robot, op.q, g * KP, g * KV, KN, DN)
            rows.append((plain, null))
        table[c] = rows
    return ops, table


@pytest.mark.slow
@pytest.mark.parametrize("name", ["talos", "human"])
def test_real_robots_best_and_worst_under_the_linearised_loop(name):
    """TALOS (general route) and the example-robot-data human (spherical shoulder: analytic
    route), torso passive. Measured, not the paper's picture: the worst arm angle is NOT
    destabilised by high gain on these robots; their RAC measures are an order of magnitude
    smaller than the paper arm's (-0.0076 and -0.0096 m/N at the worst against -0.148), and
    every vibration mode stays in the left half-plane from 0.01 to 10 times the paper's gains.
    What is unstable is slower and of another kind: gravity acts on the arm's self-motion
    (J^T control does not oppose it and the arm's weight loads the pitching torso), a real
    pair +-lambda (TALOS +-0.082 1/s at the best, +-0.068 at the worst) independent of the gain;
    the null-space term of racjax.tracking removes it."""
    if _robots() is None:
        pytest.skip("example-robot-data is not installed")
    if name == "talos":
        robot, qa, route = talos(), TALOS_QA, "general"
    else:
        robot, qa, route = (
            racjax.load_urdf(_robots() / HUMAN_FILE, **HUMAN_ARGS),
            HUMAN_QA,
            "analytic",
        )
    _ops, table = _real_robot_claim(robot, qa, route)
    for c in ("best", "worst"):
        low = [plain.eigenvalues.real for plain, _ in table[c][:3]]
        saddle = low[0][0]
        assert saddle > 0  # the gravity-driven self-motion pair
        for lam in low:  # independent of the task gain; nearly symmetric (+-lambda, the
            # damping coupling splits them by ~1e-5 relative)
            assert lam[0] == pytest.approx(saddle, rel=1e-4)
            assert lam[1] == pytest.approx(-saddle, rel=1e-3)
        for _, null in table[c]:  # with the null-space term: stable at every gain
            assert null.max_real < 0 and null.self_motion_dim == 0
