"""Maps computed on Dask workers (racjax.maps.distributed): the same file as one process.

One LocalCluster of 2 single-threaded worker processes serves the module (a start costs
seconds); the reference is the same job computed in this process. Worker kills and client kills
are in tests/test_distributed_faults.py (slow tier).
"""

from __future__ import annotations

import multiprocessing
import os
import sys

import h5py
import numpy as np
import pytest

pytest.importorskip("distributed")

from racjax.cli.main import main
from racjax.maps import distributed as dist
from racjax.maps.runner import Hooks, map_workspace
from racjax.maps.spec import Axis, GridSpec

#: 6 tiles of 4 tips (the last one short), 6 arm angles, --store-all
GRID = GridSpec(Axis(0.0, 0.4, 3), Axis(0.1, 0.5, 3), Axis(-0.3, 0.1, 2), num_angles=6)
CHUNK = 4
#: attributes that say when, not what (layout_sha256 covers "created"), and the dimension-scale
#: links (HDF5 object references, which name addresses inside each file)
WHEN = ("created", "completed", "layout_sha256", "DIMENSION_LIST", "REFERENCE_LIST")


def read_map(path) -> dict:
    """Every dataset (dtype, shape, bytes) and every attribute but the timestamps."""
    out: dict = {}
    with h5py.File(path, "r") as f:

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                a = obj[()]
                out[name] = (a.dtype.str, a.shape, a.tobytes() if a.dtype.kind != "O" else a)
            out[name + "@"] = {k: v for k, v in obj.attrs.items() if k not in WHEN}

        f.visititems(visit)
        out["@"] = {k: v for k, v in f.attrs.items() if k not in WHEN}
    return out


def assert_same_map(a, b) -> None:
    ra, rb = read_map(a), read_map(b)
    assert sorted(ra) == sorted(rb)
    for key in ra:
        if key.endswith("@"):
            assert ra[key].keys() == rb[key].keys(), key
            for name in ra[key]:
                assert np.array_equal(ra[key][name], rb[key][name]), (key, name)
        else:
            assert ra[key][:2] == rb[key][:2], key
            assert (
                np.array_equal(ra[key][2], rb[key][2])
                if ra[key][0] == "|O"
                else (ra[key][2] == rb[key][2])
            ), key  # bitwise, NaN payloads included


@pytest.fixture(scope="module")
def client():
    with dist.cluster(workers=2) as c:
        yield c
    assert multiprocessing.active_children() == []  # the cluster's worker processes are gone


@pytest.fixture(scope="module")
def reference(paper, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "one-process.h5"
    map_workspace(paper, GRID, out, store_all=True, chunk=CHUNK, progress=False)
    return out


@pytest.mark.slow
def test_a_map_on_two_workers_is_bitwise_the_one_process_map(paper, client, reference, tmp_path):
    out = tmp_path / "dask.h5"
    report = map_workspace(
        paper, GRID, out, store_all=True, chunk=CHUNK, progress=False, client=client
    )
    assert report.chunks_computed == report.chunks_total == 6
    assert "Dask" in report.message
    assert_same_map(reference, out)
    assert not (tmp_path / "dask.h5.partial").exists()
    assert not (tmp_path / "dask.h5.lock").exists()
    # both workers computed tiles (the job was spread, not run on one)
    assert sorted(client.run(lambda: len(dist._EVALUATORS)).values()) == [1, 1]


def test_tiles_grouped_into_tasks_give_the_same_map(
    paper, client, reference, tmp_path, monkeypatch
):
    """Several tiles per task (as for large jobs of fast tiles): 6 tiles in tasks of 3."""
    monkeypatch.setattr(dist, "MIN_TASKS_PER_THREAD", 1)
    assert dist.tiles_per_task(6, 2) == 3
    out = tmp_path / "grouped.h5"
    from distributed import get_task_stream

    with get_task_stream(client) as stream:
        map_workspace(paper, GRID, out, store_all=True, chunk=CHUNK, progress=False, client=client)
    assert len([t for t in stream.data if t["key"].startswith("racjax-tile-")]) == 2
    assert_same_map(reference, out)


def test_local_workers_keep_glibc_malloc_defaults(client):
    """Dask's nanny would set MALLOC_TRIM_THRESHOLD_=65536 in the workers (twice the CPU per
    fused tile, docs/distributed.md); the local cluster of racjax leaves malloc as it is here."""
    here = os.environ.get("MALLOC_TRIM_THRESHOLD_")
    seen = client.run(lambda: __import__("os").environ.get("MALLOC_TRIM_THRESHOLD_"))
    assert set(seen.values()) == {here}


def test_local_workers_compile_with_the_clients_xla_options(client, monkeypatch):
    """The workers' XLA_FLAGS are the client's plus the Eigen option (the quick tier's
    optimisation level reaches them, so their tiles have the client's bits)."""
    seen = client.run(lambda: __import__("os").environ.get("XLA_FLAGS"))
    assert set(seen.values()) == {dist.worker_env()["XLA_FLAGS"]}
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=1")
    flags = dist.worker_env()["XLA_FLAGS"].split()
    assert flags == ["--xla_backend_optimization_level=1", dist.WORKER_XLA_FLAG]
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true")
    assert dist.worker_env()["XLA_FLAGS"] == "--xla_cpu_multi_thread_eigen=true"
    monkeypatch.delenv("XLA_FLAGS")
    assert dist.worker_env()["XLA_FLAGS"] == dist.WORKER_XLA_FLAG
    assert dist.worker_env()["OMP_NUM_THREADS"] == "1"


def test_tiles_per_task():
    assert [dist.tiles_per_task(n, 2) for n in (1, 6, 15, 16, 47, 48, 200, 10**6)] == [
        1,
        1,
        1,
        1,
        2,
        3,
        4,
        4,
    ]
    assert dist.tiles_per_task(200, 100) == 1  # many workers: one tile per task


def test_an_interrupted_dask_job_resumes_bitwise_in_one_process(paper, client, reference, tmp_path):
    """Ctrl-C (KeyboardInterrupt on the client) at the 6th submission (4 go out at once, one
    more after each result, so 2 results are in): the tasks in flight are cancelled, the
    committed tiles stay in the journal, and a one-process run finishes the same map."""
    out = tmp_path / "m.h5"

    def stop(count, k):
        if count == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        map_workspace(
            paper,
            GRID,
            out,
            store_all=True,
            chunk=CHUNK,
            progress=False,
            client=client,
            hooks=Hooks(tile=stop),
        )
    tiles = list((tmp_path / "m.h5.partial" / "tiles").glob("*.tile"))
    assert 0 < len(tiles) <= 2 and not out.exists()
    report = map_workspace(paper, GRID, out, store_all=True, chunk=CHUNK, progress=False)
    assert report.chunks_reused == len(tiles) and report.chunks_computed == 6 - len(tiles)
    assert_same_map(reference, out)
    # the client is still usable: a resumed job on the workers
    again = tmp_path / "again.h5"
    with pytest.raises(KeyboardInterrupt):
        map_workspace(
            paper,
            GRID,
            again,
            store_all=True,
            chunk=CHUNK,
            progress=False,
            client=client,
            hooks=Hooks(tile=stop),
        )
    map_workspace(paper, GRID, again, store_all=True, chunk=CHUNK, progress=False, client=client)
    assert_same_map(reference, again)


@pytest.mark.slow
def test_ctrl_c_with_workers_closes_the_local_cluster(paper, tmp_path):
    """``workers=N`` owns its cluster: an interrupt stops its worker processes."""
    out = tmp_path / "m.h5"
    before = _children()  # e.g. the module's cluster
    started: set = set()

    def stop(count, k):
        if count == 2:
            started.update(_children() - before)
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        map_workspace(
            paper,
            GRID,
            out,
            store_all=True,
            chunk=CHUNK,
            progress=False,
            workers=2,
            hooks=Hooks(tile=stop),
        )
    assert len(started) == 2  # its two worker processes ran
    assert not started & _children()  # and are gone
    assert (tmp_path / "m.h5.partial" / "job.json").exists()


def _children() -> set[int]:
    return {p.pid for p in multiprocessing.active_children()}


def test_bad_distribution_options_are_refused_up_front(paper, client, tmp_path):
    out = tmp_path / "m.h5"
    for kw, needle in (
        ({"workers": 0}, "workers = 0"),
        ({"workers": 2, "client": client}, "workers and client"),
        ({"workers": 2, "scheduler": "tcp://127.0.0.1:8786"}, "workers and scheduler"),
    ):
        with pytest.raises(ValueError, match=needle):
            map_workspace(paper, GRID, out, chunk=CHUNK, progress=False, **kw)
    assert list(tmp_path.iterdir()) == []


def test_an_unreachable_scheduler_is_one_error(paper, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(dist, "CONNECT_TIMEOUT", 1)
    out = tmp_path / "m.h5"
    args = ["map", "--x=0:0.4:3", "--y=0.1:0.5:3", "--z=-0.3:0.1:2", "--angles", "6"]
    assert main([*args, "--scheduler", "tcp://127.0.0.1:9", "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot connect" in err[0] and "127.0.0.1:9" in err[0], err


@pytest.mark.parametrize(
    ("flags", "needle"),
    [
        (["--workers", "0"], "--workers '0': expected an integer N >= 1"),
        (["--workers", "two"], "--workers 'two'"),
        (["--scheduler", "localhost"], "expected an address like tcp://HOST:PORT"),
    ],
)
def test_cli_refuses_bad_worker_options(tmp_path, capsys, flags, needle):
    out = tmp_path / "m.h5"
    assert main(["map", *flags, "--out", str(out)]) == 2
    assert needle in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_cli_without_dask_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    out = tmp_path / "m.h5"
    assert main(["map", "--workers", "2", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"racjax: error: {dist.MISSING}"]
    assert "racjax[distributed]" in err[0]
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(dist.DistributedUnavailable, match="racjax\\[distributed\\]"):
        map_workspace(None, GRID, out, workers=2)


def test_cli_workers_and_scheduler_exclude_each_other(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["map", "--workers", "2", "--scheduler", "tcp://h:1", "--out", str(tmp_path / "m")])
    assert exc.value.code == 2
    assert "not allowed with" in capsys.readouterr().err
