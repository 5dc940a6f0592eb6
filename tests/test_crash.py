"""Crash consistency of ``map_workspace``, tested the way it broke: faults at every step.

Every write, fsync, rename and directory fsync of the job's journal, every tile of the final
file's assembly, the final rename and the journal's removal pass through ``Hooks.io``
(racjax.maps.store.IOEvent). A fault at the N-th step:

* in process ("snapshot"): the hook copies the job's directory as it is at that instant (what
  a kill -9 then leaves on disk: the page cache holds every completed write; fsync only
  matters for power loss) and aborts the job; torn variants first write half of the pending
  data (a torn write), or put half a tile under its final name (a disk that lied about fsync),
  or cut the half-assembled HDF5 file in two. The copy is then resumed with the same job;
* in a subprocess (slow tier): the hook calls ``os._exit(137)`` (after half the data for torn
  writes), and the same job resumes in this process.

Each resumed map must equal an uninterrupted run bitwise, within at most two runs; and any
``FILE.h5`` present in a crashed state must be complete and read back equal.

Also: two processes on one output (the second is refused, the first untouched), a full disk
(ENOSPC) mid-job, and the refusals before a job starts (too large, absurd, bad output).
"""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest

from racjax.maps.mapfile import MapFileError, MapInUseError
from racjax.maps.runner import Hooks, MapDiskFullError, map_workspace
from racjax.maps.spec import Axis, GridSpec
from racjax.maps.store import IOEvent

#: the tiny job of tests/test_mapping.py (one compilation per session): 6 tiles, --store-all
GRID = GridSpec(Axis(0.0, 0.4, 3), Axis(0.1, 0.5, 3), Axis(-0.3, 0.1, 2), num_angles=6)
CHUNK = 4
NAMES = (
    "best_arm_angle",
    "best_measure",
    "worst_arm_angle",
    "worst_measure",
    "best_joint_angles",
    "best_natural_frequency",
    "reachable",
    "measure",
)


class Crash(BaseException):
    """Ends the job at the injected fault (not an Exception: nothing may swallow it)."""


def _run(robot, out, hooks=None, **kw):
    return map_workspace(
        robot, GRID, out, store_all=True, chunk=CHUNK, progress=False, hooks=hooks, **kw
    )


def _read(path) -> dict:
    with h5py.File(path, "r") as f:
        assert f.attrs["complete"] == 1
        assert sorted(k for k in f if isinstance(f[k], h5py.Dataset)) == sorted(
            [*NAMES, "x", "y", "z", "arm_angle", "mode", "joint"]
        )
        return {k: f[k][...] for k in NAMES}


def _same(a: dict, b: dict) -> None:
    for k in NAMES:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert a[k].tobytes() == b[k].tobytes(), k  # bitwise, NaN payloads included


@pytest.fixture(scope="module")
def clean(tmp_path_factory, paper):
    """(data of an uninterrupted run, the ops of its I/O steps in order)."""
    ops: list[str] = []
    out = tmp_path_factory.mktemp("clean") / "m.h5"
    _run(paper, out, Hooks(io=lambda event: ops.append(event.op)))
    return _read(out), ops


def _snapshot_hook(n: int, mode: str, work: Path, snap: Path):
    count = 0

    def hook(event: IOEvent) -> None:
        nonlocal count
        count += 1
        if count != n:
            return
        if mode == "torn" and event.op == "write":
            os.write(event.fd, event.data[: len(event.data) // 2])
        shutil.copytree(work, snap)
        rel = Path(event.path).relative_to(work) if event.path.startswith(str(work)) else None
        if mode == "torn" and event.op == "rename" and rel is not None:
            # the disk kept the rename but only half of the data (fsync lied)
            tmp = snap / (str(rel) + ".tmp")
            data = tmp.read_bytes()
            (snap / rel).write_bytes(data[: len(data) // 2])
            tmp.unlink()
        if mode == "torn" and event.op == "assemble":
            h5 = snap / "m.h5.partial" / "assembled.h5"
            with open(h5, "r+b") as fh:
                fh.truncate(h5.stat().st_size // 2)
        raise Crash

    return hook


def _resume_and_compare(robot, snap: Path, expected: dict) -> int:
    """Checks of a crashed state, then the same job (at most twice); returns the runs."""
    out = snap / "m.h5"
    if out.exists():  # a published map is always complete and reads back entirely
        _same(_read(out), expected)
    for runs in (1, 2):
        try:
            _run(robot, out, log=lambda msg: None)
            break
        except MapFileError:
            assert runs == 1
    _same(_read(out), expected)
    assert sorted(os.listdir(snap)) == ["m.h5"]  # journal and lock gone
    return runs


def _cases(ops: list[str]) -> list[tuple[int, str]]:
    """(step, mode): a kill at every step; torn writes, torn renames, torn assembly."""
    cases = [(n, "kill") for n in range(1, len(ops) + 1)]
    cases += [(n, "torn") for n, op in enumerate(ops, 1) if op in ("write", "rename", "assemble")]
    return cases


def _sweep(paper, clean, tmp_path, cases) -> None:
    expected, _ = clean
    for n, mode in cases:
        work, snap = tmp_path / f"w{n}{mode}", tmp_path / f"s{n}{mode}"
        work.mkdir()
        with pytest.raises(Crash):
            _run(paper, work / "m.h5", Hooks(io=_snapshot_hook(n, mode, work, snap)))
        _resume_and_compare(paper, snap, expected)
        shutil.rmtree(work)
        shutil.rmtree(snap)


def test_the_fault_points_cover_every_step(clean):
    _, ops = clean
    tiles = 6
    assert ops == (
        ["write", "fsync", "rename", "fsync-dir"]
        + ["write", "fsync", "rename", "fsync-dir", "assemble"] * tiles
        + ["publish", "remove-journal"]
    )


def test_faults_at_a_few_steps_resume_bitwise(paper, clean, tmp_path):
    """Quick tier: one fault of each kind (job.json, tile write torn, tile rename torn, the
    assembly torn, the final rename, the journal's removal)."""
    _, ops = clean
    # 1-4: job.json; tile k: 5 + 5k write, 6 + 5k fsync, 7 + 5k rename, 8 + 5k fsync-dir,
    # 9 + 5k added to the final file
    picks = [(2, "kill"), (10, "torn"), (12, "torn"), (18, "kill"), (24, "torn")]
    picks += [(len(ops) - 1, "kill"), (len(ops), "kill")]
    _sweep(paper, clean, tmp_path, picks)


@pytest.mark.slow
def test_faults_at_every_step_resume_bitwise(paper, clean, tmp_path):
    _, ops = clean
    cases = _cases(ops)
    assert len(cases) == 36 + 20
    _sweep(paper, clean, tmp_path, cases)


_DRIVER = """
import os, sys
sys.path.insert(0, sys.argv[4])
import jax
jax.config.update("jax_compilation_cache_dir", sys.argv[5])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
import racjax
from racjax.maps.runner import Hooks, map_workspace
from test_crash import GRID, CHUNK
n, mode = int(sys.argv[2]), sys.argv[3]
count = 0
def hook(event):
    global count
    count += 1
    if count == n:
        if mode == "torn" and event.op == "write":
            os.write(event.fd, event.data[: len(event.data) // 2])
        os._exit(137)
map_workspace(racjax.paper_robot(), GRID, sys.argv[1], store_all=True, chunk=CHUNK,
              progress=False, hooks=Hooks(io=hook))
"""


@pytest.mark.slow
def test_real_kills_in_a_subprocess_resume_bitwise(paper, clean, tmp_path):
    """os._exit(137) at every second step and a torn write of every tile file."""
    expected, ops = clean
    cache = tmp_path / "jax-cache"
    cases = [(n, "kill") for n in range(1, len(ops) + 1, 2)]
    cases += [(n, "torn") for n, op in enumerate(ops, 1) if op == "write"][1::2]
    for n, mode in cases:
        work = tmp_path / f"p{n}{mode}"
        work.mkdir()
        proc = subprocess.run(
            [sys.executable, "-c", _DRIVER, str(work / "m.h5"), str(n), mode]
            + [os.path.dirname(__file__), str(cache)],
            env=dict(os.environ, JAX_PLATFORMS="cpu"),
            capture_output=True,
            text=True,
            timeout=300,
            check=False,
        )
        assert proc.returncode == 137, proc.stderr
        _resume_and_compare(paper, work, expected)


# -- two jobs on one output ---------------------------------------------------------------------
_HOLDER = """
import os, sys, time
sys.path.insert(0, sys.argv[2])
import racjax
from racjax.maps.runner import Hooks, map_workspace
from test_crash import GRID, CHUNK
ready, go = sys.argv[1] + ".ready", sys.argv[1] + ".go"
def tile(count, k):
    if count == 2:  # tile 1 may still be in the writer thread: wait until it is committed
        tile1 = os.path.join(sys.argv[1] + ".partial", "tiles", "00000001.tile")
        while not os.path.exists(tile1):
            time.sleep(0.01)
        time.sleep(0.5)  # its directory fsync
        open(ready, "w").close()
        for _ in range(1200):
            if os.path.exists(go):
                return
            time.sleep(0.05)
        raise SystemExit("never released")
map_workspace(racjax.paper_robot(), GRID, sys.argv[1], store_all=True, chunk=CHUNK,
              progress=False, hooks=Hooks(tile=tile))
"""


def _tree_digest(path: Path) -> dict:
    return {
        str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(path.rglob("*"))
        if p.is_file()
    }


@pytest.mark.slow
def test_a_second_job_on_the_same_output_is_refused(paper, clean, tmp_path, capsys):
    expected, _ = clean
    out = tmp_path / "m.h5"
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLDER, str(out), os.path.dirname(__file__)],
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        for _ in range(2400):
            if Path(str(out) + ".ready").exists() or holder.poll() is not None:
                break
            time.sleep(0.05)
        assert holder.poll() is None, holder.stderr.read()
        before = _tree_digest(tmp_path)
        for overwrite in (False, True):
            with pytest.raises(MapInUseError, match="another racjax map job"):
                _run(paper, out, overwrite=overwrite)
        from racjax.cli.main import main

        argv = ["map", "--x", "0:0.4:3", "--y", "0.1:0.5:3", "--z", "-0.3:0.1:2"]
        argv += ["--angles", "6", "--chunk", "4", "--store-all", "--quiet", "--out", str(out)]
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "another racjax map job" in err[0]
        assert _tree_digest(tmp_path) == before  # the first job's files are untouched
        Path(str(out) + ".go").touch()
        assert holder.wait(timeout=300) == 0, holder.stderr.read()
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait()
    _same(_read(out), expected)
    assert not Path(str(out) + ".partial").exists() and not Path(str(out) + ".lock").exists()


def test_a_held_lock_refuses_a_job_before_it_touches_anything(paper, tmp_path):
    """Quick tier (the two-process test above is in the slow tier): the lock held through
    another open file description, as by another process."""
    from racjax.maps.store import JobLock

    out = tmp_path / "m.h5"
    (tmp_path / "m.h5.partial").mkdir()
    (tmp_path / "m.h5.partial" / "job.json").write_text("{}")  # a journal to keep
    before = _tree_digest(tmp_path)
    with JobLock(str(out)):
        for overwrite in (False, True):
            with pytest.raises(MapInUseError, match="another racjax map job"):
                _run(paper, out, overwrite=overwrite)
        assert {k: v for k, v in _tree_digest(tmp_path).items() if k != "m.h5.lock"} == {
            k: v for k, v in before.items() if k != "m.h5.lock"
        }
    assert not (tmp_path / "m.h5.lock").exists()


# -- a full disk --------------------------------------------------------------------------------
def test_a_full_disk_stops_cleanly_and_keeps_the_finished_tiles(paper, clean, tmp_path):
    expected, _ = clean
    out = tmp_path / "m.h5"
    writes = 0

    def enospc(event: IOEvent) -> None:
        nonlocal writes
        if event.op == "write":
            writes += 1
            if writes == 4:  # job.json, tiles 0, 1, then tile 2's write fails
                raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(MapDiskFullError) as info:
        _run(paper, out, Hooks(io=enospc))
    message = str(info.value)
    assert "\n" not in message and "no space left" in message and "2 of 6 chunks" in message
    tiles = sorted(os.listdir(tmp_path / "m.h5.partial" / "tiles"))
    assert tiles == ["00000000.tile", "00000001.tile"]  # no temporary file left
    report = _run(paper, out)
    assert (report.chunks_computed, report.chunks_reused) == (4, 2)
    _same(_read(out), expected)


def test_a_full_disk_in_the_cli_is_one_line(paper, tmp_path, capsys, monkeypatch):
    from conftest import cli_hooks

    from racjax.cli.main import main

    def enospc(event: IOEvent) -> None:
        if event.op == "write" and "tiles" in event.path:
            raise OSError(errno.ENOSPC, "No space left on device")

    cli_hooks(monkeypatch, Hooks(io=enospc))
    out = tmp_path / "m.h5"
    argv = ["map", "--x", "0:0.4:3", "--y", "0.1:0.5:3", "--z", "-0.3:0.1:2", "--angles", "6"]
    assert main([*argv, "--chunk", "4", "--store-all", "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no space left" in err[0] and "run the same job again" in err[0]


# -- refusals before anything is written ---------------------------------------------------------
def test_jobs_that_cannot_fit_are_refused_before_any_file(paper, tmp_path):
    big = GridSpec(Axis(-0.35, 0.75, 1000), Axis(-0.55, 0.55, 1000), Axis(-0.55, 0.55, 1000), 10000)
    notes: list[str] = []
    t0 = time.perf_counter()
    with pytest.raises(MapFileError, match=r"needs about .* GB on disk"):
        map_workspace(paper, big, tmp_path / "big.h5", store_all=True, log=notes.append)
    assert time.perf_counter() - t0 < 20  # no pass over the 1e9 tips one by one
    assert "estimated run time" in notes[0] and "free" in notes[0] and "output <=" in notes[0]
    huge = GridSpec(Axis(0, 1, 10000), Axis(0, 1, 10000), Axis(0, 1, 10000), 36)
    with pytest.raises(ValueError, match="at most 1e"):
        map_workspace(paper, huge, tmp_path / "huge.h5")
    with pytest.raises(ValueError, match="num_angles"):
        GridSpec(big.x, big.y, big.z, 10**12)
    for bad in ("", tmp_path, tmp_path / "missing" / "m.h5", tmp_path / "m.h5.partial"):
        with pytest.raises(ValueError, match="output path"):
            map_workspace(paper, GRID, bad)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--angles", "1000000000000"], "--angles 1000000000000: at most"),
        (["--angles", "1e12"], "--angles '1e12'"),
        (["--x", "0:1:10000", "--y", "0:1:10000", "--z", "0:1:10000"], "at most 1e+09"),
        (["--x", "0:1:99999999999"], "--x '0:1:99999999999'"),
        (["--store-all", "--angles", "100000", "--x", "-0.35:0.75:500"], "needs about"),
    ],
)
def test_cli_refuses_absurd_jobs_without_files(tmp_path, capsys, extra, needle):
    from racjax.cli.main import main

    out = tmp_path / "m.h5"
    assert main(["map", *extra, "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("out", ["", " ", "{tmp}", "{tmp}/", "{tmp}/nowhere/m.h5"])
def test_cli_refuses_bad_output_paths_up_front(tmp_path, capsys, out):
    from racjax.cli.main import main

    argv = ["map", "--robot", "/nonexistent.urdf", "--out", out.format(tmp=tmp_path)]
    assert main(argv) == 2  # refused before the robot is even read
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("racjax: error: --out"), err
    assert list(tmp_path.iterdir()) == []
