"""`racjax reproduce` end to end (reduced setting) and the paper's qualitative claims.

Expected values come from an independent closed-form computation of the paper robot's
reference model (docs/theory.md), evaluated outside racjax: best
theta4 3.547 / worst 6.273 on the paper's branch, w_best -2.6e-4, w_worst -0.148, omega ~297 /
~313 rad/s, best stable / worst unstable under eq. 24, the elbow-out -> elbow-in switch of the
best configuration between r_d7 and r_d8 where theta5 crosses pi/2.
"""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

import racjax
from racjax.cli.main import main
from racjax.paper import reproduce as rp
from racjax.redundancy.search import local_maxima

#: the whole module is in the slow tier (tests/test_fig3.py keeps the paper's Fig. 3 quick)
pytestmark = pytest.mark.slow

FIGURES = (
    "fig3_measure",
    "fig4_frequency",
    "fig5_elbow_circle",
    "fig6_error_best",
    "fig7_error_worst",
    "fig8_segment",
    "fig9_segment_measure",
    "fig10_stability_margin",
)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    start = time.perf_counter()
    rc = main(["reproduce", "--quick", "--quiet", "--out", str(out)])
    elapsed = time.perf_counter() - start
    assert rc == 0
    with open(out / "summary.json", encoding="utf-8") as fh:
        summary = json.load(fh)
    return out, summary, elapsed


def test_reproduce_writes_every_figure_and_summary(quick):
    out, s, _ = quick
    for name in FIGURES:
        for ext in ("png", "pdf"):
            assert (out / f"{name}.{ext}").stat().st_size > 5_000, name
    for key in (
        "best_theta4",
        "worst_theta4",
        "best_measure",
        "worst_measure",
        "best_omega",
        "worst_omega",
        "best_stable",
        "worst_stable",
        "best_final_error",
        "worst_final_error",
        "segment",
    ):
        assert key in s, key
    assert len(s["segment"]) == 10
    for g in s["segment"]:
        assert set(g) >= {"tip", "best_theta4", "best_measure", "elbow_out"}
    md = (out / "summary.md").read_text()
    assert "| best theta4 (Fig. 3), rad | 3.58 |" in md and "Spearman" in md
    assert s["paper"]["best_theta4"] == 3.58 and s["paper"]["worst_theta4"] == 6.22


def test_a_rerun_replaces_its_own_outputs_and_nothing_else(quick, tmp_path):
    """Every file of the run carries racjax's mark (so the same command replaces it without
    --overwrite: check_replaceable is reproduce's own check before it computes); a foreign
    file of one of those names is refused before any computation."""
    from racjax.plotting import check_figure_output, is_racjax_figure
    from racjax.util.files import OutputRefusedError, check_replaceable

    out, s, _ = quick
    assert s["files"] and sorted(p.name for p in out.iterdir()) == s["files"]
    for name in s["files"]:
        path = out / name
        if name.startswith("summary."):
            assert rp.is_racjax_summary(path), name
            check_replaceable(str(path), False, rp.is_racjax_summary)
        else:
            assert is_racjax_figure(path), name
            check_figure_output(path)
    assert json.loads((out / "summary.json").read_text())["racjax_kind"] == "reproduce summary"
    (tmp_path / "fig10_stability_margin.pdf").write_bytes(b"%PDF-1.4 a user's paper")
    with pytest.raises(OutputRefusedError, match=r"fig10_stability_margin\.pdf"):
        rp.reproduce(tmp_path, settings=rp.QUICK)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig10_stability_margin.pdf"]


def test_fig3_extremes_and_frequencies(quick):
    s = quick[1]
    assert s["best_theta4"] == pytest.approx(3.547, abs=0.01)
    assert s["worst_theta4"] == pytest.approx(6.273, abs=0.01)
    assert s["best_measure"] == pytest.approx(-2.6e-4, rel=0.05)
    assert s["worst_measure"] == pytest.approx(-0.1477, rel=0.01)
    assert s["best_measure"] / s["worst_measure"] < 0.01  # "equals the upper limit zero"
    assert s["best_omega"] == pytest.approx(297.5, abs=1.0)
    assert s["worst_omega"] == pytest.approx(313.1, abs=1.0)
    assert s["omega_relative_difference"] < 0.1  # "almost the same"


def test_best_stable_worst_unstable(quick):
    s = quick[1]
    assert s["best_stable"] and not s["worst_stable"]
    assert s["best_max_real"] < 0 < s["worst_max_real"]
    assert s["worst_margin"] < 1.0 < s["best_margin"]
    assert s["best_final_error"] < 0.5 * s["best_initial_error"]  # converging (short run)


def test_segment_switch_between_rd7_and_rd8(quick):
    s = quick[1]
    assert [g["elbow_out"] for g in s["segment"]] == [True] * 7 + [False] * 3
    assert s["elbow_out_switch_between"] == [7, 8]
    assert s["theta5_crosses_half_pi_between"] == [7, 8]
    theta5 = [g["theta5"] for g in s["segment"]]
    assert theta5[6] < np.pi / 2 < theta5[7]
    np.testing.assert_allclose(s["segment"][0]["tip"], [0.2, 0.1, -0.1])
    np.testing.assert_allclose(s["segment"][-1]["tip"], [0.2, 0.3, -0.4])
    # the elbow-out peak of Fig. 9 lies in (0, pi/2) wherever it is the best
    for g in s["segment"][1:7]:
        assert 0 < g["best_theta4"] < np.pi / 2
    for g in s["segment"][7:]:
        assert np.pi < g["best_theta4"] < 1.5 * np.pi
    assert s["peak_in_range_count"][0] >= 8 and s["peak_in_range_count"][1] >= 5


def test_margin_study_is_consistent(quick):
    mg = quick[1]["margin_study"]
    assert mg["spearman_w_margin"] > 0.5  # w ranks the margin
    assert 0 < mg["stable_fraction"] < 1


def test_quick_reproduce_is_quick(quick):
    assert quick[2] < 120  # < 40 s on an idle 2-core machine; generous for shared CI


def test_newton_refinement_reaches_the_dense_grid_optimum(paper):
    tip = np.array(rp.FIG3_TIP)
    sw = rp.sweep(paper, [tip], 90)
    i = int(np.nanargmax(sw["measure"][0]))
    j = int(np.nanargmin(sw["measure"][0]))
    psi, w = rp.refine_extrema(paper, [tip, tip], sw["measure"][[0, 0]], sw["psi"], [True, False])
    # dense local grids around each refined angle (independent of the Newton steps)
    for k, sign in ((0, 1.0), (1, -1.0)):
        local = psi[k] + np.linspace(-0.02, 0.02, 401)
        dense = racjax.measure_on_grid(paper, tip[None], local).measure[0, :, 0]
        assert sign * w[k] >= np.nanmax(sign * dense) - 1e-12
        assert abs(local[np.argmax(sign * dense)] - psi[k]) <= 0.02 / 200 + 1e-9
    assert w[0] > sw["measure"][0, i] and w[1] < sw["measure"][0, j]


def test_paper_theta4_is_the_other_branch(paper):
    tips = jnp.asarray(rp.FIG3_TIP)
    for psi in (-2.0, 0.3, 1.9):
        q, _ = racjax.arm_angle_ik(paper, tips, psi)
        other = np.asarray(racjax.other_branch(paper, q))
        assert np.isclose(np.mod(other[3], 2 * np.pi), rp.paper_theta4(paper, q))
        # both branches are the same physical configuration
        np.testing.assert_allclose(
            racjax.tip_position(paper, jnp.asarray(other)),
            racjax.tip_position(paper, q),
            atol=1e-12,
        )


def test_spearman_matches_scipy_with_ties():
    rng = np.random.default_rng(1)
    x = rng.normal(size=50)
    y = np.round(x + rng.normal(size=50), 0)  # many ties
    y[:10] = 1e3  # a capped block, as in the margin study
    assert rp.spearman(x, y) == pytest.approx(scipy.stats.spearmanr(x, y).statistic, abs=1e-12)


def test_local_maxima_and_growth_rate():
    v = np.array([0.0, 1.0, 0.0, -1.0, 2.0, 2.0, 1.0, 3.0])
    # plateau: last index; periodic wrap; NaN never a maximum
    assert list(np.flatnonzero(local_maxima(jnp.asarray(v)))) == [1, 5, 7]
    v[5] = np.nan
    assert list(np.flatnonzero(local_maxima(jnp.asarray(v)))) == [1, 4, 7]
    t = np.linspace(0, 1, 2001)
    err = 1e-6 * np.exp(8.0 * t) * (1.5 + np.sin(300 * t)) + 1e-3 * np.exp(-40 * t)
    assert rp.growth_rate(t, err, 2 * np.pi / 300) == pytest.approx(8.0, rel=0.05)


def test_simulate_best_keyword_uses_the_refined_optimum(paper):
    from racjax.cli.simulate import resolve_arm_angle

    psi = resolve_arm_angle(paper, np.array(rp.FIG3_TIP), "best", sweep_points=90)
    q, _ = jax.jit(racjax.arm_angle_ik)(paper, jnp.asarray(rp.FIG3_TIP), psi)
    assert rp.paper_theta4(paper, np.asarray(q)) == pytest.approx(3.547, abs=2e-3)


@pytest.mark.parametrize(
    "n", [(0.0, 0.89, -0.45), (0.3, -0.2, 0.1), (-0.5, 0.1, 0.7), (0.0, 0.0, 1.0), (0.0, 0.0, -1.0)]
)
def test_fig5_view_basis_puts_world_x_right_and_names_the_side(n):
    """The screen of the view along the shoulder -> r_d line: both axes normal to the line, up
    towards world +z, world +x never to the left, and (right, up, towards the viewer)
    right-handed with the viewer on the side the figure names."""
    from racjax.paper.figures import view_basis

    n = np.asarray(n) / np.linalg.norm(n)
    right, up, along_n = view_basis(n)
    assert abs(right @ n) < 1e-12 and abs(up @ n) < 1e-12 and abs(right @ up) < 1e-12
    assert right[0] >= -1e-12
    assert up[2] > 0 or abs(n[2]) > 1 - 1e-9
    towards_viewer = np.cross(right, up)
    np.testing.assert_allclose(towards_viewer, -n if along_n else n, atol=1e-12)
    # facing forward (+y) with +z up, +x is on the right hand: looking along +n
    right, up, along_n = view_basis(np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(right, [1.0, 0.0, 0.0], atol=1e-15)
    assert along_n


def test_reproduce_help_and_an_unreachable_tip(quick, capsys, tmp_path):
    with pytest.raises(SystemExit):
        main(["reproduce", "--help"])
    text = capsys.readouterr().out
    assert "fig10" in text and "fig11" in text and "(default:" in text
    assert (
        main(["reproduce", "--quick", "--quiet", "--tip", "3", "0", "0", "--out", str(tmp_path)])
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--tip" in err[0] and "no valid" in err[0]
    assert rp.is_paper_tip(rp.FIG3_TIP) and not rp.is_paper_tip((0.2, 0.4, -0.25))
