"""best_arm_angle against an independent dense sweep refined by SciPy's bounded Brent search.

The reference evaluates the measure through the generic route (arm_angle_ik + modal_analysis +
rac_measure, vmapped or one configuration at a time), never through the resolver's fused kernel
or its Newton iteration.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize_scalar

import racjax
from racjax.batch.route import Kernel
from racjax.model.limits import human_like_limits, within_limits
from racjax.redundancy import resolver, search

N_RANDOM = 115
PAPER_TIP = [0.2, 0.4, -0.2]
SEGMENT = np.linspace([0.2, 0.1, -0.1], [0.2, 0.3, -0.4], 10)
UNREACHABLE = [[0.2, 0.0, 0.0], [2.0, 0.0, 0.0]]
DENSE = 1024
TIE = 1e-12


def _measure(robot, tip, psi):
    q, ok = racjax.arm_angle_ik(robot, tip, psi)
    w = racjax.rac_measure(robot, jnp.where(ok, q, robot.rest_configuration()))[0]
    return jnp.where(ok, w, jnp.nan)


@pytest.fixture(scope="module")
def ref_fns(paper):
    dense = jax.jit(jax.vmap(jax.vmap(lambda t, p: _measure(paper, t, p), (None, 0)), (0, None)))
    single = jax.jit(lambda t, p: _measure(paper, t, p))
    slope = jax.jit(jax.grad(lambda t, p: _measure(paper, t, p), argnums=1))
    return dense, single, slope


def random_tips(robot, n, seed):
    """Reachable tips: shoulder distance in (|l2 - l3| + 0.03, l2 + l3 - 0.03), any direction."""
    rng = np.random.default_rng(seed)
    s = np.asarray(racjax.shoulder_frame(robot)[0])
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return s + d * rng.uniform(0.08, 0.52, size=(n, 1))


def _wrap(x):
    return np.pi - np.mod(np.pi - x, 2 * np.pi)


def polish(slope, tip, psi, sign, width=1e-7):
    """Secant iteration on dw/dpsi (generic route, jax.grad) from psi -+ width: function
    values alone cannot locate a smooth extremum better than ~sqrt(eps) relative."""
    x0, x1 = psi - width, psi + width
    g0, g1 = float(slope(tip, x0)), float(slope(tip, x1))
    for _ in range(6):
        if g1 == g0:
            break
        x0, x1 = x1, x1 - g1 * (x1 - x0) / (g1 - g0)
        g0, g1 = g1, float(slope(tip, x1))
    return x1


def reference(fns, dense_vals, tip, sign):
    """All local optima of sign * w from the dense sweep, refined by bounded Brent on an
    offset variable (so SciPy's relative tolerance acts on a small number), then polished by
    bisection on the slope."""
    _, single, slope = fns
    K = dense_vals.size
    h = 2 * np.pi / K
    grid = -np.pi + h * np.arange(K)
    f = sign * dense_vals
    peaks = [i for i in range(K) if f[i] >= f[i - 1] and f[i] > f[(i + 1) % K]]
    out = []
    for i in peaks:
        c = grid[i]
        res = minimize_scalar(
            lambda u, c=c: -sign * float(single(tip, c + u)),
            bounds=(-h, h),
            method="bounded",
            options={"xatol": 1e-10, "maxiter": 500},
        )
        p = polish(slope, tip, c + res.x, sign)
        assert abs(p - (c + res.x)) < 1e-6
        out.append((sign * float(single(tip, p)), _wrap(p)))
    return sorted(out, reverse=True)


@pytest.fixture(scope="module")
def accuracy_case(paper, ref_fns):
    """One batch of 128 tips (one compilation): random, the paper's, its segment, unreachable."""
    dense = ref_fns[0]
    tips = np.concatenate([random_tips(paper, N_RANDOM, seed=4), [PAPER_TIP], SEGMENT, UNREACHABLE])
    all_res = racjax.best_arm_angle(paper, tips)
    n = N_RANDOM + 1 + len(SEGMENT)
    tips = tips[:n]
    res = type(all_res)(*(x[:n] for x in all_res))
    psi = -np.pi + 2 * np.pi / DENSE * np.arange(DENSE)
    vals = np.asarray(dense(jnp.asarray(tips), jnp.asarray(psi)))
    keep = np.all(np.isfinite(vals), axis=1)  # drop tips whose circle meets a gimbal lock
    tips, vals = tips[keep], vals[keep]
    res = type(res)(*(x[keep] for x in res))
    refs = []
    for t, v in zip(tips, vals):
        tj = jnp.asarray(t)
        refs.append((reference(ref_fns, v, tj, 1.0), reference(ref_fns, v, tj, -1.0)))
    return tips, res, refs, type(all_res)(*(x[-2:] for x in all_res))


@pytest.fixture(scope="module")
def paper_case(paper):
    """The quick tier's batch: the paper's tip, its segment and two unreachable tips, without
    the reference sweep of :func:`accuracy_case` (whose tests are all marked slow)."""
    tips = np.concatenate([[PAPER_TIP], SEGMENT, UNREACHABLE])
    res = racjax.best_arm_angle(paper, tips)
    n = len(tips) - len(UNREACHABLE)
    split = lambda sl: type(res)(*(x[sl] for x in res))
    return tips[:n], split(slice(0, n)), split(slice(n, None))


@pytest.mark.slow
def test_reported_arm_angles_are_in_zero_two_pi(paper_case, paper, segment):
    """Every arm-angle field in [0, 2 pi) (the one convention), NaN only where documented:
    second_* where there is no second peak, all fields of an invalid (unreachable) tip."""
    _, res, unreachable = paper_case
    limited = racjax.best_arm_angle(paper, segment, limits="human")
    for r in (res, limited):
        for name in ("arm_angle", "second_arm_angle", "worst_arm_angle", "best_feasible_arm_angle"):
            a = getattr(r, name)
            ok = np.isfinite(a)
            assert np.all((a[ok] >= 0) & (a[ok] < 2 * np.pi)), name
        np.testing.assert_array_equal(np.isfinite(r.second_arm_angle), r.second_valid)
        np.testing.assert_array_equal(np.isfinite(r.arm_angle), r.valid)
    assert np.all(np.isnan(unreachable.arm_angle)) and not unreachable.valid.any()


@pytest.mark.slow
def test_best_matches_dense_golden_reference(accuracy_case):
    tips, res, refs, _ = accuracy_case
    assert len(tips) >= 100
    assert res.valid.all() and res.converged.all()
    n_checked = 0
    for i, (peaks, _) in enumerate(refs):
        (w1, p1) = peaks[0]
        tie = len(peaks) > 1 and abs(peaks[0][0] - peaks[1][0]) <= TIE
        if tie:
            assert res.ambiguous[i]
            ok = [abs(_wrap(res.arm_angle[i] - p)) <= 1e-8 for _, p in peaks[:2]]
            assert any(ok)
            continue
        assert abs(_wrap(res.arm_angle[i] - p1)) <= 1e-8, (i, res.arm_angle[i], p1)
        assert abs(res.measure[i] - w1) <= 1e-12, (i, res.measure[i], w1)
        n_checked += 1
    assert n_checked >= 100


@pytest.mark.slow
def test_batching_of_the_refinement_does_not_change_results(paper, accuracy_case, monkeypatch):
    """One refinement slot and one main-pass step send most candidates through the flattened
    second pass: the same iteration, so the same results (to rounding)."""
    tips, res, _, _ = accuracy_case
    monkeypatch.setattr(resolver, "SLOTS", 1)
    other = racjax.best_arm_angle(paper, tips, fast_iter=1)
    for name in ("arm_angle", "second_arm_angle", "worst_arm_angle"):
        np.testing.assert_allclose(
            getattr(other, name), getattr(res, name), rtol=0, atol=1e-11, err_msg=name
        )
    for name in ("measure", "second_measure", "worst_measure"):
        np.testing.assert_allclose(
            getattr(other, name), getattr(res, name), rtol=0, atol=1e-15, err_msg=name
        )
    np.testing.assert_array_equal(other.valid, res.valid)
    np.testing.assert_array_equal(other.converged, res.converged)
    assert np.mean(other.iterations == res.iterations) >= 0.99


def prominence(vals, p1, p2):
    """Height of the lower of two peaks (angles p1, p2) above the higher of the two saddles
    between them, from a dense sweep vals (K,) on -pi + 2 pi k / K."""
    K = vals.size
    i1, i2 = (int(np.round((_wrap(p) + np.pi) / (2 * np.pi) * K)) % K for p in (p1, p2))
    a, b = sorted((i1, i2))
    arc1 = vals[a : b + 1].min()
    arc2 = np.concatenate([vals[b:], vals[: a + 1]]).min()
    return min(vals[i1], vals[i2]) - max(arc1, arc2)


@pytest.mark.slow
def test_second_peak_and_worst_match_reference(accuracy_case, ref_fns):
    tips, res, refs, _ = accuracy_case
    psi = -np.pi + 2 * np.pi / DENSE * np.arange(DENSE)
    vals = np.asarray(ref_fns[0](jnp.asarray(tips), jnp.asarray(psi)))
    n_second = 0
    for i, (peaks, troughs) in enumerate(refs):
        w_min, p_min = troughs[0]
        assert abs(res.worst_measure[i] - (-w_min)) <= 1e-12
        if len(troughs) == 1 or abs(troughs[0][0] - troughs[1][0]) > 1e-9:
            assert abs(_wrap(res.worst_arm_angle[i] - p_min)) <= 1e-8
        if len(peaks) < 2:
            assert not res.second_valid[i] and np.isnan(res.second_arm_angle[i])
            continue
        # The bracket resolves peaks that stand out by more than a few per cent of the range
        # (a shallow shoulder between two bracket points is not seen: documented limitation).
        span = vals[i].max() - vals[i].min()
        clear = prominence(vals[i], peaks[0][1], peaks[1][1]) > 0.05 * span
        unique = len(peaks) == 2 or abs(peaks[1][0] - peaks[2][0]) > TIE
        if clear and unique and not res.ambiguous[i]:
            assert res.second_valid[i]
            assert abs(_wrap(res.second_arm_angle[i] - peaks[1][1])) <= 1e-8
            assert abs(res.second_measure[i] - peaks[1][0]) <= 1e-12
            assert res.second_measure[i] < res.measure[i]
            n_second += 1
    assert n_second >= 30  # most tips have the paper's two robustness peaks


@pytest.mark.slow
def test_configuration_and_gradient_at_best(paper, accuracy_case, ref_fns):
    tips, res, _, _ = accuracy_case
    fk = jax.jit(jax.vmap(lambda q: racjax.tip_position(paper, q)))
    np.testing.assert_allclose(np.asarray(fk(jnp.asarray(res.q))), tips, atol=1e-12)
    psi_of = jax.jit(jax.vmap(lambda q: racjax.arm_angle_of(paper, q)))
    np.testing.assert_allclose(
        _wrap(np.asarray(psi_of(jnp.asarray(res.q))) - res.arm_angle), 0.0, atol=1e-9
    )
    # Stationary with finite derivatives (generic route, jax.grad), also where the peak is
    # nearly a RAC (w -> 0).
    _, _, slope = ref_fns
    for t, p in zip(tips, res.arm_angle):
        tj = jnp.asarray(t)
        g = float(slope(tj, p))
        curv = (float(slope(tj, p + 1e-5)) - float(slope(tj, p - 1e-5))) / 2e-5
        assert np.isfinite(g) and np.isfinite(curv) and curv <= 0
        assert abs(g) <= 1e-9 * max(1.0, abs(curv))
    assert np.min(np.abs(res.measure)) < 1e-5  # the sample does contain near-RAC peaks


@pytest.mark.slow
def test_derivatives_match_jax_grad_hessian_and_fd(paper, ref_fns):
    """Nested jvp == jax.grad / jax.hessian; and finite differences of the generic route."""
    _, single, slope = ref_fns
    tips = random_tips(paper, 3, seed=11)
    psi = np.array([[-2.0, 0.3, 1.1]] * 3)
    m = resolver.measure_function(paper, jnp.asarray(tips), Kernel.FAST)
    F = lambda p: m(p)[0][..., 0]
    f, g, h, t = (
        np.asarray(x) for x in jax.jit(lambda p: search.derivatives(F, p, 3))(jnp.asarray(psi))
    )
    # F is elementwise, so the gradient of its sum is the vector of per-entry derivatives
    # and its Hessian is diagonal.
    total = lambda p: jnp.sum(F(p))
    g_ad = np.asarray(jax.jit(jax.grad(total))(jnp.asarray(psi)))
    h_ad = np.asarray(jax.jit(jax.hessian(total))(jnp.asarray(psi))).reshape(9, 9)
    np.testing.assert_allclose(g_ad, g, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.diag(h_ad).reshape(3, 3), h, rtol=1e-12, atol=1e-15)
    assert np.all(h_ad - np.diag(np.diag(h_ad)) == 0)
    for i in range(3):
        for j in range(3):
            tj, p, e = jnp.asarray(tips[i]), psi[i, j], 1e-4
            fp, f0, fm = (float(single(tj, p + d)) for d in (e, 0.0, -e))
            assert np.isclose(f0, f[i, j], rtol=1e-11)
            assert np.isclose(float(slope(tj, p)), g[i, j], rtol=1e-9, atol=1e-14)
            assert np.isclose((fp - 2 * f0 + fm) / e**2, h[i, j], rtol=1e-3, atol=1e-7)
            gp, gm = float(slope(tj, p + e)), float(slope(tj, p - e))
            assert np.isclose((gp - 2 * g[i, j] + gm) / e**2, t[i, j], rtol=1e-3, atol=1e-6)


def test_paper_tip_fig3(paper_case):
    tips, res, _ = paper_case
    i = int(np.flatnonzero(np.all(tips == PAPER_TIP, axis=1))[0])
    theta4 = np.mod(res.q[i, 3] + np.pi, 2 * np.pi)  # paper branch: canonical + pi
    assert abs(theta4 - 3.547) < 2e-3
    assert abs(res.measure[i] + 2.6e-4) < 1e-5
    assert abs(res.natural_frequency[i, 0] - 297.5) < 0.5
    assert abs(res.worst_measure[i] + 0.1477) < 1e-4


def test_unreachable_tips_and_errors(paper, arm7, paper_case):
    res = paper_case[2]
    assert not res.valid.any() and np.isnan(res.arm_angle).all() and np.isnan(res.q).all()
    assert not res.best_feasible_valid.any()
    with pytest.raises(ValueError, match="arm-angle IK"):
        racjax.best_arm_angle(arm7, np.zeros((1, 3)))
    with pytest.raises(ValueError, match="tips"):
        racjax.best_arm_angle(paper, np.zeros(4))
    with pytest.raises(ValueError, match="limits"):
        racjax.best_arm_angle(paper, np.zeros((1, 3)), limits="elbow")


@pytest.fixture(scope="module")
def segment():
    return SEGMENT


@pytest.mark.slow
def test_human_limits_best_feasible(paper, segment, ref_fns):
    dense = ref_fns[0]
    lim = human_like_limits(paper)
    res = racjax.best_arm_angle(paper, segment, limits="human")
    assert res.valid.all() and res.best_feasible_valid.all()
    # The paper: the "elbow in" optimum of r_d8..r_d10 is out of a human's reach.
    assert not res.best_within_limits[7] and not res.best_within_limits[8]
    assert res.best_within_limits[:4].all()
    q_f = jnp.asarray(res.best_feasible_q)
    assert np.all(np.asarray(within_limits(lim, q_f, tol=1e-12)))
    tip_f = np.asarray(jax.vmap(lambda q: racjax.tip_position(paper, q))(q_f))
    np.testing.assert_allclose(tip_f, segment, atol=1e-12)
    assert np.all(res.best_feasible_measure <= res.measure + 1e-15)
    same = res.best_within_limits
    np.testing.assert_array_equal(res.best_feasible_arm_angle[same], res.arm_angle[same])
    # Independent check: dense sweep, feasibility of either joint branch.
    psi = -np.pi + 2 * np.pi / DENSE * np.arange(DENSE)
    vals = np.asarray(dense(jnp.asarray(segment), jnp.asarray(psi)))
    ik = jax.jit(
        jax.vmap(jax.vmap(lambda t, p: racjax.arm_angle_ik(paper, t, p)[0], (None, 0)), (0, None))
    )
    q = ik(jnp.asarray(segment), jnp.asarray(psi))
    q2 = jax.vmap(jax.vmap(lambda x: racjax.other_branch(paper, x)))(q)
    feas = np.asarray(within_limits(lim, q) | within_limits(lim, q2))
    best_dense = np.max(np.where(feas, vals, -np.inf), axis=1)
    assert np.all(res.best_feasible_measure >= best_dense - 1e-12)
    assert np.all(res.best_feasible_measure <= best_dense + 1e-4)  # only boundary refinement
    # Where the best is infeasible, the best feasible is the other peak or an arc boundary.
    for i in np.flatnonzero(~same):
        assert res.best_feasible_measure[i] < res.measure[i]


@pytest.mark.slow
def test_generic_measure_route_agrees(paper, segment):
    psi = jnp.asarray(np.array([[-2.5, 0.1, 2.0]] * 4))
    fast = resolver.measure_function(paper, jnp.asarray(segment[:4]), Kernel.FAST)(psi)
    gen = jax.jit(
        lambda p: resolver.measure_function(paper, jnp.asarray(segment[:4]), Kernel.GENERIC)(p)
    )(psi)
    np.testing.assert_allclose(np.asarray(gen[0]), np.asarray(fast[0]), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(gen[1]), np.asarray(fast[1]), rtol=1e-10)


@pytest.mark.slow
def test_map_refine_writes_refined_fields(paper, tmp_path):
    import h5py

    from racjax.maps.runner import map_workspace
    from racjax.maps.spec import Axis, GridSpec

    grid = GridSpec(Axis(0.15, 0.3, 4), Axis(0.1, 0.4, 2), Axis(-0.3, -0.1, 2), 12)
    out = tmp_path / "refined.h5"
    map_workspace(paper, grid, out, progress=False, refine=True, limits="human")
    with h5py.File(out) as f:
        tips = np.stack(np.meshgrid(f["x"][:], f["y"][:], f["z"][:], indexing="ij"), -1).reshape(
            -1, 3
        )
        got = {
            k: f[k][:].reshape(len(tips), -1).squeeze(-1)
            for k in (
                "best_arm_angle",
                "best_measure",
                "second_measure",
                "worst_measure",
                "best_feasible_measure",
                "best_within_limits",
            )
        }
        assert f["best_feasible_arm_angle"].attrs["units"] == "rad"
    ref = racjax.best_arm_angle(paper, tips, limits="human")
    np.testing.assert_array_equal(got["best_measure"], ref.measure)
    np.testing.assert_array_equal(got["best_arm_angle"], np.mod(ref.arm_angle, 2 * np.pi))
    np.testing.assert_array_equal(got["second_measure"], ref.second_measure)
    np.testing.assert_array_equal(got["worst_measure"], ref.worst_measure)
    np.testing.assert_array_equal(got["best_feasible_measure"], ref.best_feasible_measure)
    np.testing.assert_array_equal(got["best_within_limits"] == 1, ref.best_within_limits)
    # Refined: at least as good as the best of the map's 12 arm angles.
    coarse = racjax.measure_on_grid(paper, tips, 2 * np.pi * np.arange(12) / 12).measure[..., 0]
    assert np.all(got["best_measure"] >= np.nanmax(coarse, axis=1) - 1e-15)
    # racjax info summarises the variables --limits adds; racjax plot draws them
    from racjax.cli.info import format_summary
    from racjax.maps.readers import map_summary
    from racjax.plotting import plot_map

    summary = map_summary(out)
    feasible = ref.best_feasible_measure[np.isfinite(ref.best_feasible_measure)]
    lo, hi, units = summary["stats"]["best_feasible_measure"]
    assert (lo, hi, units) == (feasible.min(), feasible.max(), "m/N")
    within = int(np.count_nonzero(ref.valid & ref.best_within_limits))
    assert summary["tips_best_within_limits"] == within
    text = format_summary(summary)
    assert "best inside the joint limits" in text and f"limits at {within} of" in text
    fig, data = plot_map(out, "z", -0.1, variable="best_feasible_measure")
    assert "inside the joint limits" in fig.axes[0].get_title()
    np.testing.assert_array_equal(
        data.fields["best_feasible_measure"],
        got["best_feasible_measure"].reshape(4, 2, 2)[:, :, 1],
    )


@pytest.mark.slow
def test_map_refine_with_an_objective(base2, tmp_path, capsys):
    """``racjax map --refine --objective min`` on an m = 2 robot: the map holds
    best_arm_angle's values for that objective, says so, and is another job than the
    default; without --refine the option is refused."""
    import h5py

    from racjax.cli.main import main
    from racjax.maps.runner import map_workspace
    from racjax.maps.spec import Axis, GridSpec

    s = np.asarray(racjax.shoulder_frame(base2)[0])
    grid = GridSpec(
        Axis(s[0], s[0] + 0.1, 2),
        Axis(s[1] + 0.3, s[1] + 0.3, 1),
        Axis(s[2] - 0.15, s[2] + 0.05, 2),
        12,
    )
    out = tmp_path / "min.h5"
    map_workspace(base2, grid, out, progress=False, refine=True, objective="min")
    with h5py.File(out) as f:
        tips = np.stack(np.meshgrid(f["x"][:], f["y"][:], f["z"][:], indexing="ij"), -1).reshape(
            -1, 3
        )
        best = f["best_measure"][:].reshape(-1)
        assert "objective 'min'" in f.attrs["objective"]
    ref = racjax.best_arm_angle(base2, tips, objective="min")
    np.testing.assert_array_equal(best, ref.measure)
    np.testing.assert_array_equal(ref.measure, np.min(ref.mode_measure, axis=1))
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "objective  min over the modes" in text and "best objective (min)" in text
    with pytest.raises(ValueError, match="differs in"):
        map_workspace(base2, grid, out, progress=False, refine=True)
    with pytest.raises(ValueError, match="needs refine"):
        map_workspace(base2, grid, tmp_path / "x.h5", progress=False, objective="weighted")
    assert main(["map", "--objective", "min", "--out", str(tmp_path / "y.h5")]) == 2
    assert "--objective min needs --refine" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["lexicographic", "weighted", "min"])
def test_two_passive_joints_against_a_dense_generic_sweep(base2, kind):
    """m = 2 (the paper's arm on a waist + tilt base; fused kernel with the closed-form 2 x 2
    eigen-solve): the best of each objective against a dense sweep of the generic route
    (arm_angle_ik + modal_analysis with LAPACK eigh) refined by bounded Brent."""
    from racjax.rac.objectives import as_objective

    objective = as_objective(kind)
    s = np.asarray(racjax.shoulder_frame(base2)[0])
    tips = s + np.array(
        [[0.05, 0.3, -0.15], [0.2, 0.1, -0.25], [-0.1, 0.25, 0.05], [0.15, 0.2, 0.2]]
    )
    res = racjax.best_arm_angle(base2, tips, objective=objective)
    assert res.valid.all() and res.mode_measure.shape == (4, 2)
    psi = -np.pi + 2 * np.pi / DENSE * np.arange(DENSE)
    dense = racjax.measure_on_grid(base2, tips, psi, method="generic").measure  # (T, K, 2)
    f = np.asarray(objective.primary(jnp.asarray(dense)))
    single = jax.jit(
        lambda t, p: objective.primary(
            racjax.rac_measure(base2, racjax.arm_angle_ik(base2, t, p)[0])
        )
    )
    h = 2 * np.pi / DENSE
    for i, tip in enumerate(jnp.asarray(tips)):
        k = int(np.nanargmax(f[i]))
        ref = minimize_scalar(
            lambda u, t=tip, c=psi[k]: -float(single(t, c + u)),
            bounds=(-h, h),
            method="bounded",
            options={"xatol": 1e-10, "maxiter": 500},
        )
        w_ref = -ref.fun
        assert res.measure[i] >= w_ref - 1e-12, (kind, i, res.measure[i], w_ref)
        assert res.measure[i] <= w_ref + 1e-9, (kind, i, res.measure[i], w_ref)
        if kind != "min":  # smooth objective: the angle too (min has kinks at mode crossings)
            assert abs(_wrap(res.arm_angle[i] - (psi[k] + ref.x))) <= 1e-5
        np.testing.assert_allclose(
            objective.primary(jnp.asarray(res.mode_measure[i])), res.measure[i], rtol=1e-14
        )


@pytest.mark.slow
def test_float32_converges_at_its_own_resolution(paper, accuracy_case):
    """float32: the step tolerance follows the precision (sqrt(eps)), so the refinement ends
    in a few steps instead of running to max_iter on rounding noise; results close to float64."""
    tips, res64, _, _ = accuracy_case
    res32 = racjax.best_arm_angle(paper.astype(jnp.float32), tips.astype(np.float32))
    assert res32.arm_angle.dtype == np.float32 and res32.valid.all()
    assert res32.iterations.max() < 20 and res32.converged.mean() >= 0.97
    dpsi = np.abs(_wrap(res32.arm_angle.astype(np.float64) - res64.arm_angle))
    assert np.median(dpsi) < 1e-5 and dpsi.max() < 1e-2
    assert np.max(np.abs(res32.measure - res64.measure)) < 1e-5
