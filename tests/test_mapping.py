"""Workspace maps: HDF5 layout (xarray/h5netcdf), best/worst fields against a per-configuration
oracle, resume after Ctrl-C / kill -9 / damage, bounded memory.

All maps here share one tiny grid shape (3 x 3 x 2 tips, 6 arm angles, 4-tip chunks) so the
jitted kernel compiles once per session (tests/test_cli.py uses the same shape).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tracemalloc
from pathlib import Path

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import stop_hooks

import racjax
from racjax.batch.grid import MAP_FAST_CHUNK_EVALUATIONS
from racjax.maps import runner as mapping
from racjax.maps import spec, summaries
from racjax.maps.mapfile import MapFileError
from racjax.maps.readers import map_summary
from racjax.maps.runner import map_workspace
from racjax.maps.spec import Axis, GridSpec

GRID = GridSpec(Axis(0.0, 0.4, 3), Axis(0.1, 0.5, 3), Axis(-0.3, 0.1, 2), num_angles=6)
CHUNK = 4  # tips per chunk -> tiles (1, 2, 2): 6 chunks
VARIABLES = (
    "best_arm_angle",
    "best_measure",
    "worst_arm_angle",
    "worst_measure",
    "best_joint_angles",
    "best_natural_frequency",
    "reachable",
    "measure",
)
CLI_GRID = [
    "--x",
    "0:0.4:3",
    "--y",
    "0.1:0.5:3",
    "--z",
    "-0.3:0.1:2",
    "--angles",
    "6",
    "--chunk",
    "4",
    "--store-all",
    "--quiet",
]


def _read_all(path) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as f:
        return {k: f[k][...] for k in VARIABLES if k in f}


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k, value in a.items():
        np.testing.assert_array_equal(value, b[k], err_msg=k)  # NaN == NaN here


@pytest.fixture(scope="session")
def tiny_map(tmp_path_factory, paper):
    """An uninterrupted tiny map with --store-all (path, report)."""
    out = tmp_path_factory.mktemp("map") / "tiny.h5"
    report = map_workspace(
        paper, GRID, out, store_all=True, chunk=CHUNK, progress=False, command="test"
    )
    return out, report


@pytest.fixture(scope="session")
def tiny_data(tiny_map):
    return _read_all(tiny_map[0])


# -- layout -------------------------------------------------------------------------------------
def test_file_opens_with_xarray_as_labelled_dataset(tiny_map, paper):
    xr = pytest.importorskip("xarray")
    path, report = tiny_map
    assert report.chunks_total == 6 and report.chunks_computed == 6
    assert not os.path.exists(str(path) + ".partial")
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        np.testing.assert_allclose(ds.x, [0.0, 0.2, 0.4], atol=1e-15)
        np.testing.assert_allclose(ds.y, [0.1, 0.3, 0.5], atol=1e-15)
        np.testing.assert_allclose(ds.z, [-0.3, 0.1], atol=1e-15)
        np.testing.assert_allclose(ds.arm_angle, np.arange(6) * np.pi / 3, atol=1e-15)
        assert list(ds.joint.values) == list(paper.joint_names)
        assert list(ds["mode"].values) == [0]
        assert ds.measure.dims == ("x", "y", "z", "arm_angle", "mode")
        for name in (
            "best_arm_angle",
            "best_measure",
            "worst_arm_angle",
            "worst_measure",
            "reachable",
        ):
            assert ds[name].dims == ("x", "y", "z"), name
        assert ds.best_joint_angles.dims == ("x", "y", "z", "joint")
        assert ds.best_natural_frequency.dims == ("x", "y", "z", "mode")
        units = {
            "x": "m",
            "y": "m",
            "z": "m",
            "arm_angle": "rad",
            "measure": "m/N",
            "best_measure": "m/N",
            "worst_measure": "m/N",
            "best_arm_angle": "rad",
            "worst_arm_angle": "rad",
            "best_joint_angles": "rad",
            "best_natural_frequency": "rad/s",
            "reachable": "1",
        }
        for name, unit in units.items():
            assert ds[name].attrs["units"] == unit, name
        for name in list(ds.variables):
            assert ds[name].attrs.get("long_name"), name
        assert ds.reachable.dtype == np.uint8
        # labelled selection works like on any netCDF map
        assert ds.best_measure.sel(x=0.2, y=0.3, z=0.1).shape == ()
        a = ds.attrs
        assert a["racjax_version"] == racjax.__version__ and a["command"] == "test"
        assert a["robot_urdf"] == paper.urdf and a["precision"] == "float64"
        assert a["complete"] == 1 and a["created"].startswith("20")
        assert '"stiffness": 30000.0' in a["passive_joints"] and a["job_fingerprint"]


def test_chunked_gzip_shuffle_aligned_to_chunks(tiny_map):
    with h5py.File(tiny_map[0], "r") as f:
        for name in VARIABLES:
            ds = f[name]
            assert ds.compression == "gzip" and ds.shuffle, name
            assert ds.chunks[:3] == (1, 2, 2) and ds.chunks[3:] == ds.shape[3:], name
        assert f["progress/done"][...].tolist() == [1] * 6


# -- values against an independent per-configuration oracle -------------------------------------
@jax.jit
def _oracle_one(robot, tip, psi):
    q, ok = racjax.arm_angle_ik(robot, tip, psi)
    q = jnp.where(ok, q, robot.rest_configuration())
    return q, ok, racjax.rac_measure(robot, q), racjax.modal_analysis(robot, q).omega


def test_best_and_worst_equal_a_loop_over_rac_measure(tiny_data, paper):
    """Every cell: argmax / argmin over a Python loop of rac_measure(arm_angle_ik(...))."""
    d = tiny_data
    angles = GRID.arm_angles()
    checked = 0
    for i, x in enumerate(GRID.x.values()):
        for j, y in enumerate(GRID.y.values()):
            for k, z in enumerate(GRID.z.values()):
                tip = jnp.array([x, y, z])
                rows = [_oracle_one(paper, tip, psi) for psi in angles]
                w = np.array([float(r[2][0]) if bool(r[1]) else np.nan for r in rows])
                omega = [np.asarray(r[3]) for r in rows]
                np.testing.assert_allclose(
                    d["measure"][i, j, k, :, 0], w, rtol=1e-9, atol=1e-15, equal_nan=True
                )
                if np.all(np.isnan(w)):
                    assert d["reachable"][i, j, k] == 0
                    assert np.isnan(d["best_measure"][i, j, k])
                    continue
                checked += 1
                assert d["reachable"][i, j, k] == 1
                ib, iw = np.nanargmax(w), np.nanargmin(w)
                np.testing.assert_allclose(d["best_measure"][i, j, k], w[ib], rtol=1e-9, atol=1e-15)
                np.testing.assert_allclose(
                    d["worst_measure"][i, j, k], w[iw], rtol=1e-9, atol=1e-15
                )
                # the stored angles must attain those values (robust to exact ties)
                kb = int(np.argmin(np.abs(angles - d["best_arm_angle"][i, j, k])))
                kw = int(np.argmin(np.abs(angles - d["worst_arm_angle"][i, j, k])))
                assert angles[kb] == d["best_arm_angle"][i, j, k]
                np.testing.assert_allclose(w[kb], w[ib], rtol=1e-9, atol=1e-15)
                np.testing.assert_allclose(w[kw], w[iw], rtol=1e-9, atol=1e-15)
                np.testing.assert_allclose(d["best_joint_angles"][i, j, k], rows[kb][0], atol=1e-12)
                np.testing.assert_allclose(
                    d["best_natural_frequency"][i, j, k], omega[kb], rtol=1e-9
                )
                q = d["best_joint_angles"][i, j, k]
                np.testing.assert_allclose(
                    racjax.tip_position(paper, jnp.asarray(q)), tip, atol=1e-12
                )
    assert checked >= 10  # the grid is mostly reachable


def test_summarise_chunk_on_constructed_results(paper):
    """Hand-built measures: NaN / invalid entries are skipped, ties take the first angle."""
    tips = np.array([[0.2, 0.4, -0.2], [0.2, 0.3, -0.1], [0.1, 0.4, -0.2], [5.0, 5.0, 5.0]])
    angles = np.array([0.0, 1.0, 2.0, 3.0])
    w = np.array(
        [
            [-3.0, -1.0, -2.0, -4.0],  # best 1.0, worst 3.0
            [-1.0, np.nan, -1.0, -5.0],  # tie at 0.0 and 2.0 -> 0.0; NaN skipped
            [-0.5, -2.0, -9.0, -0.1],  # angle 3 invalid -> best 0.0, worst 1.0
            [np.nan] * 4,
        ]
    )  # nothing valid
    valid = np.array([[1, 1, 1, 1], [1, 0, 1, 1], [1, 1, 0, 0], [0, 0, 0, 0]], bool)
    w[2, 2] = -9.0  # invalid entries carry numbers here on purpose: valid must win
    omega = 100.0 + 10.0 * np.arange(16.0).reshape(4, 4, 1)
    result = racjax.GridResult(w[..., None], omega, valid)
    s = summaries.summarise_chunk(paper, tips, angles, result)
    nan = np.nan
    np.testing.assert_array_equal(s.best_arm_angle, [1.0, 0.0, 0.0, nan])
    np.testing.assert_array_equal(s.best_measure, [-1.0, -1.0, -0.5, nan])
    np.testing.assert_array_equal(s.worst_arm_angle, [3.0, 3.0, 1.0, nan])
    np.testing.assert_array_equal(s.worst_measure, [-4.0, -5.0, -2.0, nan])
    np.testing.assert_array_equal(s.reachable, [1, 1, 1, 0])
    np.testing.assert_array_equal(s.best_natural_frequency[:, 0], [110.0, 140.0, 180.0, nan])
    q0, _ = racjax.arm_angle_ik(paper, jnp.asarray(tips[0]), 1.0)
    np.testing.assert_allclose(s.best_joint_angles[0], q0, atol=1e-14)
    assert np.all(np.isnan(s.best_joint_angles[3]))


# -- resume ---------------------------------------------------------------------------------------
def test_interrupted_then_resumed_equals_uninterrupted(tmp_path, paper, tiny_data):
    out = tmp_path / "m.h5"
    with pytest.raises(KeyboardInterrupt):
        map_workspace(
            paper, GRID, out, store_all=True, chunk=CHUNK, progress=False, hooks=stop_hooks(2)
        )
    assert not out.exists()  # never mistakable for a complete map
    partial = str(out) + ".partial"
    assert sorted(os.listdir(os.path.join(partial, "tiles"))) == [
        "00000000.tile",
        "00000001.tile",
    ]
    assert not os.path.exists(str(out) + ".lock")  # released
    summary = map_summary(out)  # readers find the unfinished job and say so
    assert not summary["complete"] and summary["chunks_done"] == 2
    report = map_workspace(paper, GRID, out, store_all=True, chunk=CHUNK, progress=False)
    assert (report.chunks_computed, report.chunks_reused) == (4, 2)
    assert not os.path.exists(partial)
    _assert_same(_read_all(out), tiny_data)
    again = map_workspace(paper, GRID, out, store_all=True, chunk=CHUNK, progress=False)
    assert again.chunks_computed == 0 and "nothing to do" in again.message


def _tile_file(partial: str, k: int) -> str:
    return os.path.join(partial, "tiles", f"{k:08d}.tile")


#: journals of unfinished jobs (3 of GRID's 6 tiles, chunk 4) written by racjax 0.1.0 before a
#: map job's parts became typed (RefineJob, ProjectedJob, Layout): a plain sweep, --refine with
#: the human-like limits, the projected-gradient resolver with 2 starts. Their job.json holds
#: the identity that racjax built then; a job planned now must have it, or its resume would
#: refuse them as another job.
JOURNALS = Path(__file__).parent / "data" / "journals"
JOURNAL_JOBS = {
    "sweep": {},
    "refine": {"refine": True, "limits": "human"},
    "projected": {"resolver": "projected-gradient", "starts": 2},
}


@pytest.mark.parametrize("kind", sorted(JOURNAL_JOBS))
def test_jobs_keep_the_identity_of_earlier_journals(paper, tmp_path, kind):
    from racjax.maps.job import plan_map

    meta = json.loads((JOURNALS / f"{kind}.h5.partial" / "job.json").read_text())
    job = plan_map(paper, GRID, tmp_path / f"{kind}.h5", chunk=4, **JOURNAL_JOBS[kind])
    assert job.description == meta["description"]
    assert job.fingerprint == meta["fingerprint"]
    assert list(job.layout.variables) == list(meta["layout"]["variables"])
    assert list(job.tile) == meta["tile"]


def _resume_earlier_journal(paper, tmp_path, kind: str) -> None:
    """Resume a journal of :data:`JOURNALS`: its 3 tiles reused bitwise, 3 computed, and the
    computed ones equal to a map computed now from the start."""
    from racjax.maps.store import decode_tile

    out = tmp_path / f"{kind}.h5"
    shutil.copytree(JOURNALS / f"{kind}.h5.partial", str(out) + ".partial")
    meta = json.loads((JOURNALS / f"{kind}.h5.partial" / "job.json").read_text())
    report = map_workspace(paper, GRID, out, chunk=4, progress=False, **JOURNAL_JOBS[kind])
    assert (report.chunks_reused, report.chunks_computed) == (3, 3)
    fresh = tmp_path / "fresh.h5"
    map_workspace(paper, GRID, fresh, chunk=4, progress=False, **JOURNAL_JOBS[kind])
    slices = spec.tiles(GRID.shape, tuple(meta["tile"]))
    with h5py.File(out, "r") as f, h5py.File(fresh, "r") as g:
        assert f.attrs["job_fingerprint"] == meta["fingerprint"] and f.attrs["complete"] == 1
        names = list(meta["layout"]["variables"])
        for k in range(3):
            path = JOURNALS / f"{kind}.h5.partial" / "tiles" / f"{k:08d}.tile"
            arrays = decode_tile(path.read_bytes(), k, meta["fingerprint"]).arrays()
            for name in names:
                np.testing.assert_array_equal(f[name][slices[k]], arrays[name], err_msg=name)
        for k in range(3, 6):
            for name in names:
                np.testing.assert_array_equal(f[name][slices[k]], g[name][slices[k]])


def test_a_journal_of_the_earlier_job_format_resumes(paper, tmp_path):
    _resume_earlier_journal(paper, tmp_path, "sweep")


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["refine", "projected"])
def test_refined_and_projected_journals_of_the_earlier_job_format_resume(paper, tmp_path, kind):
    _resume_earlier_journal(paper, tmp_path, kind)


def test_limits_need_refine(paper, tmp_path, capsys):
    """Joint limits without --refine are refused (the plain sweep would ignore them), in the
    library and, in its own words, in the CLI; "none" is no limits."""
    from racjax.cli.main import main
    from racjax.maps.job import plan_map

    for limits in ("urdf", "human", (-np.ones(paper.num_joints), np.ones(paper.num_joints))):
        with pytest.raises(ValueError, match="needs refine=True"):
            plan_map(paper, GRID, tmp_path / "m.h5", limits=limits)
    plain = plan_map(paper, GRID, tmp_path / "m.h5")
    assert plan_map(paper, GRID, tmp_path / "m.h5", limits="none").fingerprint == plain.fingerprint
    argv = ["map", "--x=0:0.4:3", "--y=0.1:0.5:3", "--z=-0.3:0.1:2", "--angles", "6"]
    assert main([*argv, "--limits", "human", "--out", str(tmp_path / "m.h5")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "racjax: error: --limits needs --refine"
    ]
    assert list(tmp_path.iterdir()) == []


def test_the_distribution_options_are_checked_once(paper, tmp_path, monkeypatch):
    calls = []
    check = mapping._check_distribution
    monkeypatch.setattr(mapping, "_check_distribution", lambda *a: calls.append(a) or check(*a))
    map_workspace(paper, GRID, tmp_path / "m.h5", chunk=CHUNK, store_all=True, progress=False)
    assert calls == [(None, None, None)]
    from racjax.maps.job import plan_map

    job = plan_map(paper, GRID, tmp_path / "n.h5", chunk=CHUNK, store_all=True)
    mapping.run_job(job, progress=False)
    assert len(calls) == 2


@pytest.mark.slow
def test_kill9_between_tiles_then_resume_via_cli(tmp_path, tiny_data):
    """A process killed (os._exit, as kill -9) after two tiles; the CLI resumes the job."""
    out = tmp_path / "k.h5"
    code = (
        "import sys; sys.path.insert(0, sys.argv[2]); import racjax; from conftest import "
        "stop_hooks; from racjax.maps.runner import map_workspace; "
        "from racjax.maps.spec import Axis, GridSpec; "
        "g = GridSpec(Axis(0.0, 0.4, 3), Axis(0.1, 0.5, 3), Axis(-0.3, 0.1, 2), 6); "
        "map_workspace(racjax.paper_robot(), g, sys.argv[1], store_all=True, chunk=4, "
        "progress=False, hooks=stop_hooks(2, 'exit'))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(out), os.path.dirname(__file__)],
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 137, proc.stderr
    assert not out.exists()
    partial = str(out) + ".partial"
    # tile 1 may still have been in the writer thread (as with a real kill -9)
    assert sorted(os.listdir(os.path.join(partial, "tiles")))[:1] == ["00000000.tile"]
    from racjax.cli.main import main

    assert main(["map", *CLI_GRID, "--out", str(out)]) == 0
    _assert_same(_read_all(out), tiny_data)


def test_damaged_journal_is_repaired_with_a_message(tmp_path, paper, tiny_data):
    """A corrupted tile, a tile missing a variable (valid checksums) and a deleted tile are
    recomputed; a journal whose job.json is unreadable is discarded; each with a message."""
    from racjax.maps.store import decode_tile, encode_tile

    out = tmp_path / "d.h5"
    partial = str(out) + ".partial"
    with pytest.raises(KeyboardInterrupt):
        map_workspace(
            paper, GRID, out, store_all=True, chunk=CHUNK, progress=False, hooks=stop_hooks(4)
        )
    shutil.copytree(partial, tmp_path / "good.partial")
    tile1 = Path(_tile_file(partial, 1))
    data = bytearray(tile1.read_bytes())
    data[-5] ^= 0x01  # one flipped bit in the measure
    tile1.write_bytes(bytes(data))
    fp = json.loads(Path(partial, "job.json").read_text())["fingerprint"]
    arrays = decode_tile(Path(_tile_file(partial, 2)).read_bytes(), 2, fp).arrays()
    del arrays["best_measure"]  # a deleted variable
    Path(_tile_file(partial, 2)).write_bytes(encode_tile(2, fp, arrays))
    os.remove(_tile_file(partial, 3))
    notes: list[str] = []
    report = map_workspace(
        paper, GRID, out, store_all=True, chunk=CHUNK, progress=False, log=notes.append
    )
    assert report.chunks_computed == 5 and len(notes) == 2, notes
    assert "tile 1" in notes[0] and "checksum" in notes[0] and "recomputing" in notes[0]
    assert "tile 2" in notes[1] and "variables" in notes[1]
    _assert_same(_read_all(out), tiny_data)
    # an unreadable job description: a damaged journal, discarded only with overwrite
    out.unlink()
    shutil.copytree(tmp_path / "good.partial", partial)
    with open(os.path.join(partial, "job.json"), "r+b") as fh:
        fh.truncate(40)
    with pytest.raises(MapFileError, match="damaged racjax job journal"):
        map_workspace(paper, GRID, out, store_all=True, chunk=CHUNK, progress=False)
    assert os.path.getsize(os.path.join(partial, "job.json")) == 40
    report = map_workspace(
        paper, GRID, out, store_all=True, chunk=CHUNK, progress=False, overwrite=True
    )
    assert report.chunks_computed == 6
    _assert_same(_read_all(out), tiny_data)


def _raw_tile_file(k: int, fingerprint: str, arrays: dict) -> bytes:
    """A tile file as an earlier version of racjax's journal wrote it (``RACJAXT1``: raw arrays;
    the format written out here, independently of racjax.maps.store)."""
    import hashlib
    import struct

    entries, blobs = [], []
    for name, a in arrays.items():
        blob = np.ascontiguousarray(a).tobytes()
        entries.append(
            {
                "name": name,
                "dtype": a.dtype.str,
                "shape": list(a.shape),
                "nbytes": len(blob),
                "sha256": hashlib.sha256(blob).hexdigest(),
            }
        )
        blobs.append(blob)
    header = json.dumps({"tile": k, "fingerprint": fingerprint, "arrays": entries}).encode()
    head = b"RACJAXT1" + struct.pack("<Q", len(header)) + header
    return b"".join([head, hashlib.sha256(head).digest(), *blobs])


def test_tiles_of_another_racjax_version_are_recomputed(tmp_path, paper, tiny_data):
    """Tile files of another version of racjax's journal (raw arrays, RACJAXT1) are not read:
    each is named as such in a note and recomputed, and the map is the same."""
    from racjax.maps.store import decode_tile

    out = tmp_path / "r.h5"
    partial = str(out) + ".partial"
    with pytest.raises(KeyboardInterrupt):
        map_workspace(
            paper, GRID, out, store_all=True, chunk=CHUNK, progress=False, hooks=stop_hooks(3)
        )
    fp = json.loads(Path(partial, "job.json").read_text())["fingerprint"]
    for k in range(3):
        arrays = decode_tile(Path(_tile_file(partial, k)).read_bytes(), k, fp).arrays()
        Path(_tile_file(partial, k)).write_bytes(_raw_tile_file(k, fp, arrays))
    notes: list[str] = []
    report = map_workspace(
        paper, GRID, out, store_all=True, chunk=CHUNK, progress=False, log=notes.append
    )
    assert (report.chunks_reused, report.chunks_computed) == (0, 6)
    assert len(notes) == 3, notes
    for k, note in enumerate(notes):
        assert f"tile {k}" in note and "made by another version of racjax" in note, note
        assert "RACJAXT1" in note and "recomputing" in note, note
    _assert_same(_read_all(out), tiny_data)


def test_a_chunk_that_differs_in_the_final_file_is_caught(tmp_path, paper):
    """The final check reads every chunk back raw against the journal: a chunk replaced by
    another valid one (right shape, decodes fine) is refused and nothing is published."""
    from racjax.maps.mapfile import MapFileError
    from racjax.maps.store import Assembler, Journal, encode_chunk

    out = tmp_path / "v.h5"

    def stop_at_publish(event):
        if event.op == "publish":
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        map_workspace(
            paper,
            GRID,
            out,
            store_all=True,
            chunk=CHUNK,
            progress=False,
            hooks=mapping.Hooks(io=stop_at_publish),
        )
    journal = Journal.open(str(out) + ".partial")
    done, _ = journal.scan()
    assert done.all()
    with Assembler(journal) as asm:
        asm.catch_up(done)
        ds = asm.f["best_measure"]
        ds.id.write_direct_chunk((0, 0, 0), encode_chunk(np.zeros(ds.chunks), ds.chunks, 1), 0)
        with pytest.raises(MapFileError, match="best_measure of tile 0 reads back differently"):
            asm.finish()
    assert not out.exists()


def test_an_hdf5_partial_of_an_older_racjax_is_replaced_only_with_overwrite(
    tmp_path, paper, tiny_data
):
    out = tmp_path / "old.h5"
    partial = str(out) + ".partial"
    Path(partial).write_bytes(b"\x89HDF\r\n\x1a\n torn")
    with pytest.raises(MapFileError, match="regular file, not a racjax job journal"):
        map_workspace(paper, GRID, out, store_all=True, chunk=CHUNK, progress=False)
    assert Path(partial).read_bytes() == b"\x89HDF\r\n\x1a\n torn"
    report = map_workspace(
        paper, GRID, out, store_all=True, chunk=CHUNK, progress=False, overwrite=True
    )
    assert report.chunks_computed == 6
    _assert_same(_read_all(out), tiny_data)


def test_resume_keeps_the_files_chunking(tmp_path, paper, tiny_data):
    out = tmp_path / "c.h5"
    with pytest.raises(KeyboardInterrupt):
        map_workspace(
            paper, GRID, out, store_all=True, chunk=CHUNK, progress=False, hooks=stop_hooks(1)
        )
    notes: list[str] = []
    report = map_workspace(
        paper, GRID, out, store_all=True, chunk=2, progress=False, log=notes.append
    )
    assert report.chunks_computed == 5 and "chunk shape (1, 2, 2)" in notes[0]
    _assert_same(_read_all(out), tiny_data)


# -- memory -------------------------------------------------------------------------------------
def test_memory_stays_bounded_by_one_chunk(tmp_path, paper):
    """Stub kernel, 24^3 tips x 200 angles (2.8 M evaluations, 44 MB of measure and omega if held
    whole): traced peak memory stays a few MB and no call sees more than one chunk."""
    calls = []

    def stub(robot, tips, arm_angles, chunk=4096):
        calls.append(len(tips))
        w = -np.abs(np.sin(tips[:, :1] + arm_angles[None, :]))[..., None]
        return racjax.GridResult(w, 300.0 + w, np.ones(w.shape[:2], bool))

    grid = GridSpec(Axis(0.0, 0.4, 24), Axis(0.0, 0.4, 24), Axis(-0.4, 0.0, 24), 200)
    tracemalloc.start()
    report = map_workspace(
        paper, grid, tmp_path / "big.h5", progress=False, hooks=mapping.Hooks(kernel=stub)
    )
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    per_chunk = MAP_FAST_CHUNK_EVALUATIONS // 200
    assert report.evaluations == 2_764_800 and max(calls) <= per_chunk
    assert peak < 12e6, peak
    with h5py.File(tmp_path / "big.h5", "r") as f:
        expected = (-np.abs(np.sin(f["x"][7] + f["arm_angle"][...]))).max()
        np.testing.assert_allclose(f["best_measure"][7, 3, 5], expected, rtol=1e-15)


# -- grid spec ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text",
    [
        "1:2",
        "a:1:3",
        "0:1:x",
        "0:1:0",
        "nan:1:3",
        "0:inf:3",
        "1:0:3",
        "0:0:3",
        "0:1:1",
        "",
        "1:2:3:4",
    ],
)
def test_parse_axis_refuses(text):
    with pytest.raises(ValueError, match="--x"):
        spec.parse_axis(text, "--x")


def test_parse_axis_accepts():
    assert spec.parse_axis("-0.35:0.75:23", "x") == Axis(-0.35, 0.75, 23)
    assert spec.parse_axis("-0.2", "z") == Axis(-0.2, -0.2, 1)
    assert spec.parse_axis("0.1:0.1:1", "z").values().tolist() == [0.1]


def test_default_grid_and_tiles(paper):
    g = spec.default_grid(paper)
    assert (g.x, g.y, g.z) == (Axis(-0.35, 0.75, 23), Axis(-0.55, 0.55, 23), Axis(-0.55, 0.55, 23))
    assert g.num_angles == 36 and g.num_evaluations == 438_012
    np.testing.assert_allclose(g.y.values()[19], 0.4, atol=1e-12)  # the paper's r_d is on it
    shape = (5, 4, 3)
    for n in (1, 2, 5, 12, 13, 60, 1000):
        tile = spec.tile_shape(shape, n)
        assert np.prod(tile) <= max(n, 1)
        covered = np.zeros(shape, int)
        for sl in spec.tiles(shape, tile):
            covered[sl] += 1
        assert (covered == 1).all()


def test_geometric_reach_count(paper):
    g = GridSpec(Axis(0.2, 0.2, 1), Axis(0.0, 0.0, 1), Axis(-0.6, 0.6, 13), 1)
    # |z| from the shoulder (0.2, 0, 0): reachable strictly between 0.05 and 0.55 m
    assert spec.count_geometrically_reachable(paper, g) == 10


def test_geometric_reach_count_equals_a_loop_over_every_tip(paper):
    """The searchsorted count (longest axis searched) against a plain loop over the tips."""
    rng = np.random.default_rng(3)
    s = np.array([0.2, 0.0, 0.0])
    for nx, ny, nz in ((7, 11, 5), (13, 3, 9), (4, 4, 17)):
        lo, hi = np.sort(rng.uniform(-0.8, 0.9, (3, 2)), axis=1).T
        g = GridSpec(*(Axis(a, b, n) for a, b, n in zip(lo, hi, (nx, ny, nz))), 1)
        tips = spec.tile_tips(g, tuple(slice(0, n) for n in g.shape))
        dist = np.linalg.norm(tips - s, axis=1)
        expected = int(np.count_nonzero((dist > 0.05) & (dist < 0.55)))
        assert spec.count_geometrically_reachable(paper, g) == expected


# -- progress -----------------------------------------------------------------------------------
def test_progress_bar_says_compiling_then_reports_the_rate_without_it(
    tmp_path, paper, capsys, monkeypatch
):
    """A kernel whose first call takes 2 s more (as compilation does): the bar says
    "compiling" until the first tile is in, and its final rate, over the later tiles, leaves
    the 2 s out and says so."""
    import re
    import time

    calls = []

    def kernel(robot, tips, arm_angles, chunk=4096):
        calls.append(1)
        if len(calls) == 1:
            time.sleep(2.0)
        return racjax.measure_on_grid(robot, tips, arm_angles, chunk=chunk)

    map_workspace(
        paper,
        GRID,
        tmp_path / "p.h5",
        chunk=CHUNK,
        store_all=True,
        hooks=mapping.Hooks(kernel=kernel),
    )
    err = capsys.readouterr().err
    assert "racjax map: compiling" in err and "estimated run time" in err
    assert "eval/s (compile excluded)" in err
    # the estimate leaves compilation out and says so
    assert "estimated run time after compiling, ~" in err and "not in it" in err
    value, prefix = re.findall(r"([\d.]+)\s*([kM]?)eval/s", err)[-1]
    rate = float(value) * {"": 1, "k": 1e3, "M": 1e6}[prefix]
    assert rate > 108 / 2.0 * 2, err  # with the 2 s included it would be below 54 eval/s


def test_a_one_tile_map_ends_with_an_honest_rate(tmp_path, paper, capsys, monkeypatch):
    """One tile (the embedded default's case): the bar ends with a rate, and one no higher
    than evaluations over the wall time, compilation included and said so, even where JAX's
    compile seconds overlap the evaluation (async dispatch: the host compiles while the device
    computes; here 1 s of kernel time that JAX would call 0.999 s of compiling, which a rate
    with them subtracted would turn into 1000 times the true one)."""
    import re
    import time

    from racjax.util import progress as pg

    compile_seconds = pg.compile_seconds

    fake = [0.0]

    def kernel(robot, tips, arm_angles, chunk=4096):
        time.sleep(1.0)
        fake[0] = 0.999
        return racjax.measure_on_grid(robot, tips, arm_angles, chunk=chunk)

    monkeypatch.setattr(pg, "compile_seconds", lambda: compile_seconds() + fake[0])
    report = map_workspace(paper, GRID, tmp_path / "one.h5", hooks=mapping.Hooks(kernel=kernel))
    assert report.chunks_computed == 1
    err = capsys.readouterr().err
    last = err.replace("\r", "\n").strip().splitlines()
    bars = [line for line in last if "eval/s" in line]
    assert bars and "100 %" in bars[-1], err
    assert "rate includes compilation" in bars[-1], err
    value, prefix = re.findall(r"([\d.]+)\s*([kM]?)eval/s", bars[-1])[-1]
    rate = float(value) * {"": 1, "k": 1e3, "M": 1e6}[prefix]
    assert 0 < rate <= report.evaluations / 1.0, err
