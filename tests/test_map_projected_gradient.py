"""``racjax map --resolver projected-gradient``: best-configuration maps of arm7 (no arm-angle IK).

One tiny map (2 x 1 x 2 tips, 4 starts, chunks of 2 tips; z = 6.5 m is out of reach) written
through the CLI, checked against independent recomputations: the tip constraint by forward
kinematics, the measure by :func:`racjax.rac_measure`, the natural frequencies by the
Pinocchio/SciPy oracle; then the same job interrupted after one chunk and resumed.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import racjax
from racjax.cli.main import main
from racjax.rac.objectives import Objective

#: the whole module is in the slow tier: CLI map jobs checked by the Pinocchio/SciPy oracle
pytestmark = pytest.mark.slow

xr = pytest.importorskip("xarray")

GRID = ["--x", "0.2:0.4:2", "--y", "-0.2", "--z", "1.2:6.5:2"]


def _args(out, *extra):
    from conftest import ARM7_URDF

    return [
        "map",
        "--robot",
        str(ARM7_URDF),
        "--passive",
        "waist=3e4,2",
        "--passive",
        "tilt=5e4,3",
        "--resolver",
        "projected-gradient",
        "--starts",
        "4",
        *GRID,
        "--chunk",
        "2",
        "--quiet",
        *extra,
        "--out",
        str(out),
    ]


@pytest.fixture(scope="module")
def pg_map(tmp_path_factory):
    out = tmp_path_factory.mktemp("pgmap") / "arm7.h5"
    assert main(_args(out)) == 0
    return out


def _load(path):
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        return ds.load()


def test_map_is_a_labelled_dataset_without_arm_angle(pg_map, arm7):
    ds = _load(pg_map)
    assert "arm_angle" not in ds.dims and "best_arm_angle" not in ds
    assert ds.best_joint_angles.dims == ("x", "y", "z", "joint")
    assert ds.best_natural_frequency.dims == ("x", "y", "z", "mode")
    assert list(ds.joint.values) == list(arm7.joint_names) and ds.sizes["mode"] == 2
    for name in (
        "best_measure",
        "best_joint_angles",
        "best_natural_frequency",
        "reachable",
        "converged",
        "tip_residual",
        "projected_gradient_norm",
    ):
        assert ds[name].attrs["units"] and ds[name].attrs["long_name"], name
    assert ds.reachable.dtype == np.uint8 and ds.converged.dtype == np.uint8
    job = json.loads(ds.attrs["job"])
    assert job["resolver"]["name"] == "projected-gradient" and job["resolver"]["starts"] == 4
    assert ds.attrs["complete"] == 1


def test_fields_agree_with_independent_recomputation(pg_map, arm7, oracle):
    ds = _load(pg_map)
    reach = ds.reachable.values.astype(bool)
    # z = 1.2 m is within reach of arm7, z = 6.5 m is not
    np.testing.assert_array_equal(reach[:, 0, :], [[True, False], [True, False]])
    assert np.all(ds.converged.values[reach] == 1)
    # unreachable: NaN best fields, diagnostics kept
    for name in ("best_measure", "best_joint_angles", "best_natural_frequency"):
        assert np.all(np.isnan(ds[name].values[~reach])), name
    assert np.all(ds.tip_residual.values[~reach] > 1.0)
    tips = np.stack(np.meshgrid(ds.x.values, ds.y.values, ds.z.values, indexing="ij"), -1)
    q = ds.best_joint_angles.values[reach]
    r = np.asarray(jax.vmap(lambda x: racjax.tip_position(arm7, x))(jnp.asarray(q)))
    assert np.max(np.abs(r - tips[reach])) <= 1e-8
    np.testing.assert_allclose(q[:, list(arm7.passive_index)], 0.0, atol=0)  # at equilibrium
    w = np.asarray(jax.vmap(lambda x: racjax.rac_measure(arm7, x))(jnp.asarray(q)))
    objective = np.asarray(Objective().primary(jnp.asarray(w)))  # lowest frequency first
    # arm7 reaches the RAC (w = 0 to rounding, |w| ~ 1e-26 m/N here): there w's last bits depend on
    # how XLA fused the batch, so the absolute tolerance is the rounding of w's terms (~1e-2 m/N)
    np.testing.assert_allclose(ds.best_measure.values[reach], objective, rtol=1e-9, atol=1e-18)
    np.testing.assert_allclose(objective, w[:, 0], rtol=0, atol=0)
    # converged: stationary, or the objective at its bound 0 (a RAC) to RAC_RTOL of the start's
    # |w| (~1e-2 m/N on arm7), where the engine stops: |d| is then ~1e-9 at a smooth RAC (here)
    # and ~1e-2 at a kink of w
    stationary = ds.projected_gradient_norm.values[reach] <= 1e-10
    assert np.all(stationary | (ds.best_measure.values[reach] >= -1e-13))
    assert np.all(ds.tip_residual.values[reach] <= 1e-8)
    # rtol 3e-8: arm7's damping is not proportional, so the reduced route's natural
    # frequencies differ from the literal state space's by ~1e-8 at any configuration
    # (median 1.1e-8, max 1.5e-8 over 40 random arm7 configurations)
    for qk, omega in zip(q, ds.best_natural_frequency.values[reach]):
        omega_ref, _, R, _ = oracle.robot_modes(arm7, qk)
        np.testing.assert_allclose(omega, omega_ref, rtol=3e-8)
        assert np.linalg.eigvalsh(R[0] + R[0].T)[0] >= -1e-9  # m/N: a RAC to the oracle too


def test_interrupted_then_resumed_equals_uninterrupted(pg_map, tmp_path, monkeypatch, capsys):
    out = tmp_path / "resumed.h5"
    from conftest import cli_hooks, stop_hooks

    cli_hooks(monkeypatch, stop_hooks(1))
    assert main(_args(out)) == 130
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "UNFINISHED" in text and "1/2 chunks" in text and "projected-gradient" in text
    # the hook stays set: a resume that recomputed the done chunk would be stopped again
    assert main(_args(out)) == 0
    a, b = _load(pg_map), _load(out)
    assert b.attrs["complete"] == 1 and a.attrs["job_fingerprint"] == b.attrs["job_fingerprint"]
    for name in a.data_vars:
        np.testing.assert_array_equal(a[name].values, b[name].values, err_msg=name)


def test_other_starts_is_another_job_and_info_works(pg_map, capsys, tmp_path):
    out = tmp_path / "copy.h5"
    out.write_bytes(pg_map.read_bytes())
    assert main(_args(out, "--starts", "3")) == 2
    assert "differs in: resolver" in capsys.readouterr().err
    assert main(["info", str(pg_map)]) == 0
    text = capsys.readouterr().out
    assert "4 seeded starts per tip" in text and "reachable  2 of 4" in text
    assert "arm angle" not in text
    # racjax plot: best measure and the lowest natural frequency (no arm angle in this map)
    png = tmp_path / "p.png"
    assert main(["plot", str(pg_map), "--slice", "z=1.2", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from racjax.plotting import plot_map

    fig, data = plot_map(pg_map, "z", 1.2)
    assert set(data.fields) == {"best_measure", "best_natural_frequency", "reachable"}
    labels = [ax.get_ylabel() for ax in fig.axes[2:]]
    assert any("(m/N)" in s for s in labels) and any("(rad/s)" in s for s in labels)
    assert "cells converged" in fig.get_suptitle()
    # arm7's optima are RACs to rounding (w ~ -1e-19): the panel says so instead of a scale
    # of noise
    ok = data.fields["reachable"] == 1
    assert ok.any() and np.all(np.abs(data.fields["best_measure"][ok]) <= 1e-12)
    assert "every cell a RAC" in fig.axes[0].get_title()


def test_cli_refusals(capsys, tmp_path):
    from conftest import ARM7_URDF

    out = str(tmp_path / "m.h5")
    base = ["map", "--robot", str(ARM7_URDF), "--passive", "waist=3e4,2", "--passive", "tilt=5e4,3"]
    assert main([*base, "--out", out]) == 2
    assert "--resolver projected-gradient" in capsys.readouterr().err
    assert main([*base, "--resolver", "projected-gradient", "--out", out]) == 2
    assert "needs explicit tip ranges" in capsys.readouterr().err
    assert main(_args(out, "--starts", "0")) == 2
    assert "--starts" in capsys.readouterr().err
