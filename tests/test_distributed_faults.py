"""Failures of a map on Dask workers (slow tier): a worker killed mid-job, a client killed
mid-job. Each ends with the map bitwise equal to a one-process run of the same job."""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip("distributed")

import cloudpickle
from test_distributed import CHUNK, GRID, assert_same_map, read_map

from racjax.batch.grid import measure_on_grid
from racjax.maps import distributed as dist
from racjax.maps.runner import Hooks, map_workspace

pytestmark = pytest.mark.slow
#: the stub kernel below travels by value (the workers cannot import this test module)
cloudpickle.register_pickle_by_value(sys.modules[__name__])


def slow_kernel(robot, tips, angles, chunk=None):
    """measure_on_grid, 0.3 s slower: tiles are still running when the test kills a worker."""
    time.sleep(0.3)
    return measure_on_grid(robot, tips, angles, chunk=chunk)


@pytest.fixture(scope="module")
def client():
    with dist.cluster(workers=2) as c:
        yield c


@pytest.fixture(scope="module")
def reference(paper, tmp_path_factory):
    """One-process maps of the job: the fused kernel, and the stub kernel on 1-column tiles."""
    folder = tmp_path_factory.mktemp("ref")
    map_workspace(paper, GRID, folder / "fused.h5", store_all=True, chunk=CHUNK, progress=False)
    hooks = Hooks(kernel=slow_kernel)
    map_workspace(
        paper, GRID, folder / "stub.h5", store_all=True, chunk=2, progress=False, hooks=hooks
    )
    return folder


def test_a_killed_worker_costs_only_its_tiles(paper, client, reference, tmp_path):
    """kill -9 of one worker process while tiles run (9 tiles of 0.3 s on 2 workers): the
    scheduler reruns its tiles on the survivor and the restarted worker; the map is complete
    and bitwise equal."""
    before = client.run(os.getpid)
    victim = next(iter(before.values()))

    def kill(count, k):
        if count == 4:  # 4 went out at once; one result is in, both workers are busy
            os.kill(victim, signal.SIGKILL)

    out = tmp_path / "m.h5"
    report = map_workspace(
        paper,
        GRID,
        out,
        store_all=True,
        chunk=2,
        progress=False,
        client=client,
        hooks=Hooks(kernel=slow_kernel, tile=kill),
    )
    assert report.chunks_computed == report.chunks_total == 9
    assert_same_map(reference / "stub.h5", out)
    client.wait_for_workers(2, timeout=120)
    after = client.run(os.getpid)
    assert victim not in after.values() and len(after) == 2  # the nanny started a new one


_CLIENT = """
import multiprocessing, os, signal, sys
sys.path.insert(0, sys.argv[2])
import racjax
from racjax.maps.runner import Hooks, map_workspace
from test_distributed import CHUNK, GRID

def tile(count, k):
    if count == 5:  # two results are in
        pids = [p.pid for p in multiprocessing.active_children()]
        with open(sys.argv[1] + ".workers", "w") as fh:
            fh.write(" ".join(map(str, pids)))
        os.kill(os.getpid(), signal.SIGKILL)

if __name__ == "__main__":
    map_workspace(racjax.paper_robot(), GRID, sys.argv[1], store_all=True, chunk=CHUNK,
                  progress=False, workers=2, hooks=Hooks(tile=tile))
"""


def test_a_killed_client_resumes_and_its_workers_go(paper, client, reference, tmp_path):
    """kill -9 of the client (the process writing the file) of a ``workers=2`` job: its
    worker processes exit (they watch their parent), the journal keeps the committed tiles, and
    the same job resumed (here on another cluster) gives the one-process map bitwise."""
    out = tmp_path / "m.h5"
    script = tmp_path / "client.py"
    script.write_text(_CLIENT)
    proc = subprocess.run(
        [sys.executable, str(script), str(out), os.path.dirname(__file__)],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    pids = [int(p) for p in (tmp_path / "m.h5.workers").read_text().split()]
    assert len(pids) == 2
    deadline = time.monotonic() + 60
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not any(_alive(p) for p in pids), "the killed client's workers are still running"
    assert (tmp_path / "m.h5.partial" / "job.json").exists() and not out.exists()
    report = map_workspace(
        paper, GRID, out, store_all=True, chunk=CHUNK, progress=False, client=client
    )
    assert report.chunks_reused + report.chunks_computed == 6
    assert_same_map(reference / "fused.h5", out)
    assert multiprocessing.active_children()  # (this module's cluster, closed by its fixture)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as fh:
            return not any(line.startswith("State:") and "Z" in line for line in fh)
    except FileNotFoundError:
        return False


# -- cluster start-up ---------------------------------------------------------------------------
_DIE_ON_START = """
import os

def dask_setup(worker):  # a worker preload: runs in each worker process as it starts
    if {always!r} or not os.path.exists({marker!r}):
        open({marker!r}, "a").close()
        os._exit(1)  # as a worker killed while the cluster starts
"""


def _map_with_dying_workers(tmp_path, always: bool) -> subprocess.CompletedProcess:
    preload = tmp_path / "die_on_start.py"
    preload.write_text(_DIE_ON_START.format(always=always, marker=str(tmp_path / "died")))
    argv = ["map", "--x", "0:0.4:3", "--y", "0.1:0.5:3", "--z", "-0.3:0.1:2", "--angles", "6"]
    argv += ["--chunk", str(CHUNK), "--store-all", "--quiet", "--workers", "2"]
    return subprocess.run(
        [sys.executable, "-m", "racjax", *argv, "--out", str(tmp_path / "m.h5")],
        env=dict(os.environ, DASK_DISTRIBUTED__WORKER__PRELOAD=f'["{preload}"]'),
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )


def test_a_worker_killed_while_the_cluster_starts_is_retried(tmp_path, reference):
    """The issue: a worker dying while ``racjax map --workers 2`` starts its cluster gave
    ``RuntimeError: Nanny failed to start.`` with Dask's traceback, exit 1. The start is
    retried once: the map completes, bitwise equal to a one-process map."""
    proc = _map_with_dying_workers(tmp_path, always=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "died").exists()  # a worker did die
    assert "Traceback" not in proc.stderr
    ours, one_process = read_map(tmp_path / "m.h5"), read_map(reference / "fused.h5")
    datasets = [key for key in one_process if not key.endswith("@")]  # (the command differs)
    assert len(datasets) > 10 and sorted(ours) == sorted(one_process)
    for key in datasets:
        assert ours[key][:2] == one_process[key][:2], key
        if ours[key][0] != "|O":
            assert ours[key][2] == one_process[key][2], key  # bitwise


def test_a_cluster_that_never_starts_is_one_line(tmp_path):
    """Every start fails: one line (what failed, how many tries), exit 2, no traceback."""
    proc = _map_with_dying_workers(tmp_path, always=True)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr[-3000:]
    assert lines[0].startswith("racjax: error: the local Dask cluster of 2 workers did not start")
    assert "2 tries" in lines[0] and "Nanny failed to start" in lines[0]
    assert not (tmp_path / "m.h5").exists()
