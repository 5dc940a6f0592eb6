"""A map job's own files never destroy what is not racjax's, and a full disk stops it cleanly.

The paths a job uses besides the map are ``OUT.lock`` and the journal ``OUT.partial/``
(racjax.maps.store). Whatever a user (or anyone who can create a name in a shared folder) has
put at those names, or at ``OUT`` itself, is left exactly as it was unless it is racjax's own:
a link is never followed nor replaced, a file that is not a racjax lock is never written, a
folder that is not a racjax journal (or a journal holding anything else) is never emptied,
``overwrite`` or not; a regular file at ``OUT.partial`` or ``OUT`` goes only with
``overwrite``. Each case checks the whole tree (links' targets included) before and after.

A full disk (ENOSPC injected at every step through ``Hooks.io``, in HDF5's writes and close,
and, in the slow tier, a real 2 MB tmpfs where ``unshare`` allows one) stops the job with one
``MapDiskFullError`` line, leaves only the resumable journal, and the resume (credited with the
space the journal holds) ends bitwise equal to an uninterrupted run.
"""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

import racjax.maps.runner as runner
from racjax.cli.main import main
from racjax.maps import store
from racjax.maps.job import plan_map
from racjax.maps.mapfile import MapConflictError, MapFileError
from racjax.maps.runner import Hooks, MapDiskFullError, map_workspace
from racjax.maps.spec import Axis, GridSpec
from racjax.maps.store import IOEvent, JobLock
from racjax.util.files import OutputRefusedError

#: the tiny job of tests/test_crash.py (one compilation per session): 6 tiles, --store-all
GRID = GridSpec(Axis(0.0, 0.4, 3), Axis(0.1, 0.5, 3), Axis(-0.3, 0.1, 2), num_angles=6)
CHUNK = 4
ARGV = ["map", "--x", "0:0.4:3", "--y", "0.1:0.5:3", "--z", "-0.3:0.1:2", "--angles", "6"]
ARGV += ["--chunk", "4", "--store-all", "--quiet"]
NAMES = ("best_measure", "best_arm_angle", "worst_measure", "best_joint_angles", "measure")


def _run(robot, out, hooks=None, **kw):
    return map_workspace(
        robot, GRID, out, store_all=True, chunk=CHUNK, progress=False, hooks=hooks, **kw
    )


def _data(path) -> dict:
    with h5py.File(path, "r") as f:
        assert f.attrs["complete"] == 1
        return {k: f[k][...] for k in NAMES}


def _same(a: dict, b: dict) -> None:
    for k in NAMES:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert a[k].tobytes() == b[k].tobytes(), k  # bitwise, NaN payloads included


def _tree(path: Path) -> dict:
    """Every entry under ``path``: a link's target, a file's SHA-256, "folder", "fifo"."""
    out = {}
    for folder, dirs, files in os.walk(path, followlinks=False):
        for name in dirs + files:
            p = os.path.join(folder, name)
            rel = os.path.relpath(p, path)
            if os.path.islink(p):
                out[rel] = "link -> " + os.readlink(p)
            elif os.path.isdir(p):
                out[rel] = "folder"
            elif os.path.isfile(p):
                out[rel] = hashlib.sha256(Path(p).read_bytes()).hexdigest()
            else:
                out[rel] = "other"
    return out


@pytest.fixture(scope="module")
def clean(tmp_path_factory, paper):
    """(data of an uninterrupted run, the ops of its I/O steps in order)."""
    ops: list[str] = []
    out = tmp_path_factory.mktemp("clean") / "m.h5"
    _run(paper, out, Hooks(io=lambda event: ops.append(event.op)))
    return _data(out), ops


def _cli(out, capsys, *extra) -> tuple[int, list[str]]:
    rc = main([*ARGV, *extra, "--out", str(out)])
    return rc, capsys.readouterr().err.strip().splitlines()


def _journal(paper, out) -> Path:
    """A real journal of the job at ``out``: 2 of its 6 tiles, stopped as by Ctrl-C."""
    from conftest import stop_hooks

    with pytest.raises(KeyboardInterrupt):
        _run(paper, out, stop_hooks(2))
    partial = Path(str(out) + ".partial")
    assert sorted(os.listdir(partial / "tiles")) == ["00000000.tile", "00000001.tile"]
    return partial


# -- the lock -----------------------------------------------------------------------------------
def test_a_linked_lock_is_refused_and_its_target_kept(paper, tmp_path, capsys):
    """The issue's repro: ``OUT.lock -> victim.txt`` made racjax write its PID into
    victim.txt. Now: one line, exit 2, victim.txt and the link untouched, nothing else made."""
    victim = tmp_path / "victim.txt"
    victim.write_text("precious data\n")
    out = tmp_path / "m.h5"
    (tmp_path / "m.h5.lock").symlink_to(victim)
    (tmp_path / "d.h5.lock").symlink_to(tmp_path / "nowhere")  # dangling
    before = _tree(tmp_path)
    rc, err = _cli(out, capsys)
    assert rc == 2 and len(err) == 1, err
    assert "m.h5.lock is a symbolic link, not a racjax lock file" in err[0]
    for overwrite in (False, True):
        for name in ("m.h5", "d.h5"):
            with pytest.raises(MapFileError, match="symbolic link, not a racjax lock"):
                _run(paper, tmp_path / name, overwrite=overwrite)
    assert _tree(tmp_path) == before
    assert victim.read_text() == "precious data\n"


@pytest.mark.parametrize("content", [b"precious data\n", b"", b"12 34\n", b"racjax\n"])
def test_a_lock_file_of_someone_else_is_never_written(paper, tmp_path, content):
    out = tmp_path / "m.h5"
    (tmp_path / "m.h5.lock").write_bytes(content)
    before = _tree(tmp_path)
    for overwrite in (False, True):
        with pytest.raises(MapFileError, match=r"m.h5.lock exists and is not a racjax lock file"):
            _run(paper, out, overwrite=overwrite)
    assert _tree(tmp_path) == before


def test_a_fifo_as_lock_is_refused_without_blocking(paper, tmp_path):
    os.mkfifo(tmp_path / "m.h5.lock")
    with pytest.raises(MapFileError, match="is a FIFO, not a racjax lock"):
        _run(paper, tmp_path / "m.h5")
    assert sorted(os.listdir(tmp_path)) == ["m.h5.lock"]


@pytest.mark.parametrize("content", [b"4242\n", store.LOCK_MAGIC + b"pid 4242\n"])
def test_a_stale_racjax_lock_is_taken_over(paper, clean, tmp_path, content):
    """A lock left by a killed job (this version's, or an earlier one's: a PID line) is
    racjax's own: the job takes it, runs and removes it."""
    out = tmp_path / "m.h5"
    (tmp_path / "m.h5.lock").write_bytes(content)
    _run(paper, out)
    _same(_data(out), clean[0])
    assert sorted(os.listdir(tmp_path)) == ["m.h5"]


def test_the_lock_appears_whole_and_held(tmp_path):
    """A new lock holds racjax's content from the moment it has its name (made under a
    temporary name and linked), and a second holder is refused while it is held."""
    out = str(tmp_path / "m.h5")
    with JobLock(out) as lock:
        data = Path(lock.path).read_bytes()
        assert store.is_lock_content(data) and data == store.LOCK_MAGIC + (
            f"pid {os.getpid()}\n".encode()
        )
        assert sorted(os.listdir(tmp_path)) == ["m.h5.lock"]  # no temporary file left
        with pytest.raises(store.MapInUseError), JobLock(out):
            pass
    assert os.listdir(tmp_path) == []


def test_the_lock_without_hard_links_is_created_in_place(tmp_path, monkeypatch):
    """A file system without hard links (EPERM): the lock file is created exclusively under
    its own name instead, same content, no temporary file left; taken by nobody else."""

    def no_links(src, dst, **kw):
        raise OSError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "link", no_links)
    out = str(tmp_path / "m.h5")
    with JobLock(out) as lock:
        assert Path(lock.path).read_bytes() == store.LOCK_MAGIC + f"pid {os.getpid()}\n".encode()
        assert sorted(os.listdir(tmp_path)) == ["m.h5.lock"]
        with pytest.raises(store.MapInUseError), JobLock(out):
            pass
    assert os.listdir(tmp_path) == []


# -- the journal --------------------------------------------------------------------------------
def _hostile_partial(kind: str, tmp_path: Path, paper) -> Path:
    """Put something that is not racjax's at m.h5.partial (outside targets in ``victim``)."""
    partial = tmp_path / "m.h5.partial"
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "a.txt").write_text("keep me")
    if kind == "folder":
        (partial / "tiles").mkdir(parents=True)
        (partial / "thesis.tex").write_text("\\documentclass{article}")
        (partial / "tiles" / "data.csv").write_text("1,2\n")
    elif kind == "empty tiles + thesis":
        (partial / "tiles").mkdir(parents=True)
        (partial / "job.json.tmp").write_text("")
        (partial / "thesis.tex").write_text("x")
    elif kind == "folder with a job.json":
        partial.mkdir()
        (partial / "job.json").write_text('{"experiment": 3}')
    elif kind == "link to a folder":
        partial.symlink_to(victim)
    elif kind == "link to a file":
        partial.symlink_to(victim / "a.txt")
    elif kind == "dangling link":
        partial.symlink_to(tmp_path / "nowhere")
    elif kind == "fifo":
        os.mkfifo(partial)
    elif kind.startswith("journal +"):
        _journal(paper, tmp_path / "m.h5")
        if kind == "journal + a file":
            (partial / "notes.txt").write_text("mine")
        elif kind == "journal + a file in tiles":
            (partial / "tiles" / "00000009.tile.bak").write_text("mine")
        elif kind == "journal + a link as tile":
            os.unlink(partial / "tiles" / "00000001.tile")
            (partial / "tiles" / "00000001.tile").symlink_to(victim / "a.txt")
        elif kind == "journal + a link as assembly":
            (partial / "assembled.h5").symlink_to(victim / "a.txt")
        elif kind == "journal + a folder":
            (partial / "results").mkdir()
    else:
        raise AssertionError(kind)
    return partial


NEVER = [
    "folder",
    "empty tiles + thesis",
    "folder with a job.json",
    "link to a folder",
    "link to a file",
    "dangling link",
    "fifo",
    "journal + a file",
    "journal + a file in tiles",
    "journal + a link as tile",
    "journal + a link as assembly",
    "journal + a folder",
]


@pytest.mark.parametrize("kind", NEVER)
def test_a_partial_that_is_not_a_racjax_journal_is_never_deleted(paper, tmp_path, capsys, kind):
    """The issue's repros: a folder holding thesis.tex and tiles/data.csv was emptied, and
    ``m2.h5.partial -> victimdir`` deleted the files inside victimdir. Now: one line naming
    it, exit 2, with or without --overwrite, and the tree (targets included) unchanged."""
    _hostile_partial(kind, tmp_path, paper)
    before = _tree(tmp_path)
    for extra in ((), ("--overwrite",)):
        rc, err = _cli(tmp_path / "m.h5", capsys, *extra)
        assert rc == 2 and len(err) == 1, err
        assert "m.h5.partial" in err[0] and "racjax never deletes it" in err[0], err
        assert _tree(tmp_path) == before
    for overwrite in (False, True):
        with pytest.raises(MapFileError, match="racjax never deletes it"):
            _run(paper, tmp_path / "m.h5", overwrite=overwrite)
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("kind", ["text", "hdf5"])
def test_a_regular_file_as_partial_goes_only_with_overwrite(paper, clean, tmp_path, capsys, kind):
    """A text file or a plain HDF5 file (earlier racjax versions' partial file format is no
    longer read) at OUT.partial: refused, then replaced with --overwrite."""
    partial = tmp_path / "m.h5.partial"
    if kind == "text":
        partial.write_text("notes\n")
    else:
        with h5py.File(partial, "w") as f:
            f["data"] = np.arange(3.0)
    before = _tree(tmp_path)
    rc, err = _cli(tmp_path / "m.h5", capsys)
    assert rc == 2 and len(err) == 1
    assert "m.h5.partial exists and is a regular file, not a racjax job journal" in err[0]
    assert "use --overwrite" in err[0]
    with pytest.raises(MapConflictError):
        _run(paper, tmp_path / "m.h5")
    assert _tree(tmp_path) == before
    _run(paper, tmp_path / "m.h5", overwrite=True)
    _same(_data(tmp_path / "m.h5"), clean[0])
    assert sorted(os.listdir(tmp_path)) == ["m.h5"]


def test_a_journal_of_another_job_goes_only_with_overwrite(paper, clean, tmp_path):
    out = tmp_path / "m.h5"
    partial = _journal(paper, out)
    meta = store.read_job_file(str(partial))
    assert meta["format"] == store.JOURNAL_FORMAT
    other = GridSpec(GRID.x, GRID.y, Axis(-0.3, 0.2, 2), num_angles=6)  # same shapes: no compile
    before = _tree(tmp_path)
    with pytest.raises(MapConflictError, match="unfinished different job"):
        map_workspace(paper, other, out, store_all=True, chunk=CHUNK, progress=False)
    assert _tree(tmp_path) == before
    map_workspace(paper, other, out, store_all=True, chunk=CHUNK, progress=False, overwrite=True)
    assert sorted(os.listdir(tmp_path)) == ["m.h5"]


def test_an_edited_job_file_makes_a_damaged_journal(paper, clean, tmp_path):
    """job.json is this job's only with its fingerprint equal to its description's: an edited
    description makes a damaged journal (racjax's marker, no identity), refused, then
    discarded only with overwrite."""
    out = tmp_path / "m.h5"
    partial = _journal(paper, out)
    job = partial / "job.json"
    job.write_text(job.read_text().replace('"num_angles": 6', '"num_angles": 7'))
    with pytest.raises(MapFileError, match="fingerprint is not its job description"):
        store.read_job_file(str(partial))
    before = _tree(tmp_path)
    with pytest.raises(MapConflictError, match="damaged racjax job journal"):
        _run(paper, out)
    assert _tree(tmp_path) == before
    report = _run(paper, out, overwrite=True)
    assert report.chunks_computed == 6
    _same(_data(out), clean[0])


@pytest.mark.parametrize("torn", ["job.json torn", "job.json empty", "job.json.tmp"])
def test_debris_of_a_journal_being_created_is_removed(paper, clean, tmp_path, torn):
    """A job killed while it created its journal leaves an empty tiles/ and part of job.json
    (or its temporary file): racjax's own start, discarded; the job runs."""
    out = tmp_path / "m.h5"
    job = _journal(paper, out) / "job.json"
    data = job.read_bytes()
    shutil.rmtree(tmp_path / "m.h5.partial" / "tiles")
    (tmp_path / "m.h5.partial" / "tiles").mkdir()
    if torn == "job.json torn":
        job.write_bytes(data[: len(data) // 2])
    elif torn == "job.json empty":
        job.write_bytes(b"")
    else:
        job.rename(job.with_name("job.json.tmp"))
    assert store.inspect_partial(str(tmp_path / "m.h5.partial")).kind == "debris"
    report = _run(paper, out)
    assert report.chunks_computed == 6
    _same(_data(out), clean[0])
    assert sorted(os.listdir(tmp_path)) == ["m.h5"]


# -- the output ---------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["link to a file", "dangling link", "fifo"])
def test_a_link_or_fifo_at_the_output_is_never_replaced(paper, tmp_path, capsys, kind):
    out = tmp_path / "m.h5"
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    if kind == "link to a file":
        out.symlink_to(victim)
    elif kind == "dangling link":
        out.symlink_to(tmp_path / "nowhere.h5")
    else:
        os.mkfifo(out)
    before = _tree(tmp_path)
    for extra in ((), ("--overwrite",)):
        rc, err = _cli(out, capsys, *extra)
        assert rc == 2 and len(err) == 1 and "which racjax never replaces" in err[0], err
    with pytest.raises(OutputRefusedError):
        _run(paper, out, overwrite=True)
    assert _tree(tmp_path) == before


def test_a_link_made_at_the_output_while_the_job_runs_is_not_replaced(paper, clean, tmp_path):
    """Checked again with lstat just before the rename: a link that appeared meanwhile stays,
    the journal stays, and the job resumes once the link is gone."""
    out = tmp_path / "m.h5"
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")

    def plant(event: IOEvent) -> None:
        if event.op == "publish":
            out.symlink_to(victim)

    with pytest.raises(OutputRefusedError, match="symbolic link"):
        _run(paper, out, Hooks(io=plant))
    assert victim.read_text() == "keep me" and out.is_symlink()
    partial = tmp_path / "m.h5.partial"
    assert sorted(os.listdir(partial)) == ["job.json", "tiles"]  # no assembled.h5 left
    out.unlink()
    report = _run(paper, out)
    assert report.chunks_reused == 6
    _same(_data(out), clean[0])


def test_a_foreign_file_at_the_output_goes_only_with_overwrite(paper, clean, tmp_path):
    out = tmp_path / "m.h5"
    out.write_text("not a map")
    with pytest.raises(MapFileError, match="not a readable racjax map"):
        _run(paper, out)
    assert out.read_text() == "not a map"
    _run(paper, out, overwrite=True)
    _same(_data(out), clean[0])


# -- a full disk --------------------------------------------------------------------------------
def _enospc_at(n: int):
    count = 0

    def hook(event: IOEvent) -> None:
        nonlocal count
        count += 1
        if count == n:
            raise OSError(errno.ENOSPC, "No space left on device", event.path)

    return hook


def _check_stopped(out: Path, message: str) -> None:
    """One line; only the journal (job.json, whole tiles) and nothing else is left."""
    assert "\n" not in message and "no space left on the device" in message, message
    assert "run the same job again" in message
    left = set(os.listdir(out.parent))
    assert left <= {"m.h5", "m.h5.partial"}, left  # no lock, no temporary file
    partial = out.parent / "m.h5.partial"
    if partial.exists():
        assert set(os.listdir(partial)) <= {"job.json", "tiles"}  # no assembled.h5
        assert all(n.endswith(".tile") for n in os.listdir(partial / "tiles"))


def _disk_full_sweep(paper, clean, tmp_path, steps) -> None:
    expected, _ = clean
    for n in steps:
        work = tmp_path / f"enospc{n}"
        work.mkdir()
        out = work / "m.h5"
        with pytest.raises(MapDiskFullError) as info:
            _run(paper, out, Hooks(io=_enospc_at(n)))
        _check_stopped(out, str(info.value))
        _run(paper, out, log=lambda msg: None)
        _same(_data(out), expected)
        assert sorted(os.listdir(work)) == ["m.h5"]
        shutil.rmtree(work)


def test_a_full_disk_at_a_few_steps_stops_cleanly_and_resumes_bitwise(paper, clean, tmp_path):
    """Quick tier: job.json's write, a tile's write, fsync and rename, its assembly, the
    final rename, the journal's removal."""
    _, ops = clean
    _disk_full_sweep(paper, clean, tmp_path, [1, 10, 11, 12, 14, len(ops) - 1, len(ops)])


@pytest.mark.slow
def test_a_full_disk_at_every_step_stops_cleanly_and_resumes_bitwise(paper, clean, tmp_path):
    _, ops = clean
    _disk_full_sweep(paper, clean, tmp_path, range(1, len(ops) + 1))


def test_a_full_disk_in_hdf5_is_recognised_and_not_masked(paper, clean, tmp_path, monkeypatch):
    """HDF5 reports ENOSPC in its message, not as an errno (RuntimeError or OSError from h5py);
    and a close that fails after a failed write ("Disable slist on flush dest failure failed")
    must not hide the full disk. Both at the assembly (the tile writes of the journal go
    through os.write and are covered above)."""
    expected, _ = clean
    hdf5_text = (
        "Can't write data (file write failed: time = now, filename = 'assembled.h5', "
        "file descriptor = 5, errno = 28, error message = 'No space left on device')"
    )
    real_add, real_close, real_flush = store.Assembler.add, h5py.File.close, h5py.File.flush

    def add(self, tile):
        if tile.k == 3:
            raise OSError(hdf5_text)  # as h5py raises it: no errno
        real_add(self, tile)

    def close(self):
        real_close(self)
        raise RuntimeError("Disable slist on flush dest failure failed")

    def flush(self):
        raise RuntimeError(f"Unable to flush file's cached information ({hdf5_text})")

    for patches in ({"add": add}, {"add": add, "close": close}, {"flush": flush}):
        out = tmp_path / "-".join(sorted(patches)) / "m.h5"
        out.parent.mkdir()
        with monkeypatch.context() as m:
            if "add" in patches:
                m.setattr(store.Assembler, "add", patches["add"])
            if "close" in patches:
                m.setattr(h5py.File, "close", patches["close"])
            if "flush" in patches:
                m.setattr(h5py.File, "flush", patches["flush"])
            with pytest.raises(MapDiskFullError) as info:
                _run(paper, out)
        assert real_flush is h5py.File.flush and real_close is h5py.File.close
        _check_stopped(out, str(info.value))
        _run(paper, out)
        _same(_data(out), expected)


def test_a_full_disk_in_the_cli_is_one_line_with_what_is_needed(paper, tmp_path, capsys):
    from conftest import cli_hooks

    with pytest.MonkeyPatch.context() as m:
        cli_hooks(m, Hooks(io=_enospc_at(12)))  # tile 1's rename
        rc, err = _cli(tmp_path / "m.h5", capsys)
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("racjax: error: ") and "no space left on the device" in err[0]
    assert "1 of 6 chunks are kept" in err[0]


def test_the_resume_credits_the_space_the_journal_holds(paper, clean, tmp_path, monkeypatch):
    """The issue: after a full disk was freed, the resume was refused ("the job needs about
    0.00161 GB ..., 0.00152 GB are free"), the tiles already written counted as still needed.
    Here the free space reported is between what the resume needs and what a new job needs."""
    out = tmp_path / "m.h5"
    job = plan_map(paper, GRID, out, store_all=True, chunk=CHUNK)
    _journal(paper, out)
    (out.parent / "m.h5.partial" / "assembled.h5").write_bytes(b"\0" * 1000)  # rebuilt anyway
    held = job.bytes_to_finish(2 / 6)
    assert held < job.estimate.peak_bytes
    free = held - 500  # enough only with the assembly's space credited as well
    monkeypatch.setattr(runner, "free_bytes", lambda path: free)
    other = tmp_path / "new" / "m.h5"
    other.parent.mkdir()
    with pytest.raises(MapFileError, match="needs about"):
        _run(paper, other)  # a new job does not fit ...
    report = _run(paper, out)  # ... the resume does
    assert (report.chunks_reused, report.chunks_computed) == (2, 4)
    _same(_data(out), clean[0])


_TMPFS_DRIVER = textwrap.dedent(
    """
    import functools, os, shutil, subprocess, sys
    work, fill_at, result = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", work], check=True)
    import racjax.cli.map
    from racjax.cli.main import main
    from racjax.maps.runner import Hooks

    def tile(count, k):
        if count == fill_at:  # fill the disk while the job runs
            with open(os.path.join(work, "filler"), "wb") as fh:
                try:
                    while True:
                        fh.write(bytes(4096))
                        fh.flush()
                except OSError:
                    pass

    argv = sys.argv[4:] + ["--out", os.path.join(work, "m.h5")]
    real = racjax.cli.map.map_workspace
    racjax.cli.map.map_workspace = functools.partial(real, hooks=Hooks(tile=tile))
    rc = main(argv)
    partial = os.path.join(work, "m.h5.partial")
    print("LEFT", sorted(os.listdir(work)), sorted(os.listdir(partial)), flush=True)
    os.unlink(os.path.join(work, "filler"))
    racjax.cli.map.map_workspace = real
    rc2 = main(argv)
    shutil.copy(os.path.join(work, "m.h5"), result)
    print("RC", rc, rc2, sorted(os.listdir(work)))
    """
)


@pytest.mark.slow
@pytest.mark.skipif(
    shutil.which("unshare") is None
    or subprocess.run(["unshare", "-rm", "true"], capture_output=True, check=False).returncode,
    reason="needs unshare -rm (a user namespace to mount a tmpfs)",
)
@pytest.mark.parametrize("fill_at", [1, 3, 5])
def test_a_real_full_disk_stops_with_one_line_and_resumes_bitwise(paper, clean, tmp_path, fill_at):
    """A 2 MB tmpfs filled while the job runs (HDF5's own writes and close fail, not just
    racjax's): exit 2, one line, only the journal left, then after the filler is removed the
    same command completes bitwise equal to an uninterrupted run."""
    work = tmp_path / "mnt"
    work.mkdir()
    result = tmp_path / "result.h5"
    proc = subprocess.run(
        ["unshare", "-rm", sys.executable, "-c", _TMPFS_DRIVER, str(work), str(fill_at)]
        + [str(result), *ARGV],
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.startswith("racjax: error")]
    assert len(lines) == 1 and "no space left on the device" in lines[0], proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    left = next(line for line in proc.stdout.splitlines() if line.startswith("LEFT"))
    assert left == "LEFT ['filler', 'm.h5.partial'] ['job.json', 'tiles']", left
    assert proc.stdout.strip().splitlines()[-1] == "RC 2 0 ['m.h5']"
    _same(_data(result), clean[0])


# -- cluster start-up ---------------------------------------------------------------------------
def test_a_cluster_that_fails_to_start_is_retried_once_then_reported(monkeypatch):
    """A worker killed while a local Dask cluster starts fails the whole start (Dask:
    "RuntimeError: Nanny failed to start."): one retry, then ClusterStartError in one line
    (the CLI: exit 2). The real thing is in tests/test_distributed_faults.py (slow tier)."""
    distributed = pytest.importorskip("distributed")
    from racjax.maps import distributed as dist

    starts = []

    class Fake:
        def __init__(self, fail: int):
            self.fail = fail

        def __call__(self, **kw):
            starts.append(kw["n_workers"])
            if len(starts) <= self.fail:
                raise RuntimeError("Nanny failed to start.")
            return "cluster"

    monkeypatch.setattr(distributed, "LocalCluster", Fake(1))
    assert dist._local_cluster(distributed, 2) == "cluster" and starts == [2, 2]
    starts.clear()
    monkeypatch.setattr(distributed, "LocalCluster", Fake(2))
    with pytest.raises(dist.ClusterStartError) as info:
        dist._local_cluster(distributed, 3)
    assert starts == [3, 3]
    message = str(info.value)
    assert "\n" not in message and "3 workers did not start (2 tries" in message
    assert "Nanny failed to start" in message
