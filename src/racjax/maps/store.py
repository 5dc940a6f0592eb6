"""Crash-consistent storage of a map job: a lock, a journal of checksummed tile files, the final
HDF5 file assembled from it, read back in full, then published by an atomic rename.

HDF5 has no journal: a process killed in the middle of an HDF5 write can leave a file that
does not open, or one that opens with wrong or unreadable chunks. So the running job never
relies on an HDF5 file. While it runs, its results live in the journal ``OUT.partial/``:

* ``job.json``: the job's fingerprint, description, file layout (:func:`build_layout`) and
  tile shape, written once (temporary file, fsync, rename, fsync of the directory);
* ``tiles/NNNNNNNN.tile``: one file per finished tile holding every variable of the tile, with
  a SHA-256 of each variable and of the header (:func:`encode_tile`), written the same way,
  so a tile file either exists whole and checksummed or not at all (a torn write only ever
  hits a ``.tmp`` file, which a resume deletes).

Alongside, :class:`Assembler` writes ``OUT.partial/assembled.h5`` (``complete = 1``) tile by
tile from the committed tiles (a resumed job starts a new one from the journal); at the end it
closes it, reopens it and reads every variable of every tile back, comparing its SHA-256 with
the journal's, fsyncs it; and only then :func:`publish` renames it to ``OUT`` (atomic on
POSIX) and the journal is removed. A file named
``OUT`` therefore always reads back entirely and correctly; whatever the job left behind when
killed is either the journal (resumable) or debris inside it (rebuilt).

A job holds ``OUT.lock`` (``fcntl.flock``, released by the kernel when the process dies) from
before it touches anything until it is done, so a second job on the same output is refused
before it can truncate or delete anything. docs/maps.md has the whole design and its
guarantees.

Every write, fsync, rename and directory fsync of the journal, each tile of the assembly and
the publication call an optional ``hook(IOEvent)`` first (tests inject faults there: a kill at
the N-th step, a torn write, ENOSPC); it is None in normal use.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import struct
from collections.abc import Callable
from typing import NamedTuple

import h5py
import numpy as np

from .mapfile import (
    _READ_ERRORS,
    MapFileError,
    MapInUseError,
    check_structure,
    variable_shape,
    write_layout,
)
from .spec import tiles

JOURNAL_VERSION = 1
LOCK_SUFFIX = ".lock"
JOB_FILE = "job.json"
TILES_DIR = "tiles"
ASSEMBLY = "assembled.h5"
TILE_MAGIC = b"RACJAXT1"
_TMP = ".tmp"


class IOEvent(NamedTuple):
    """One step of the journal: ``op`` is "write" (``fd`` open, ``data`` about to be written),
    "fsync", "rename" (``path``: the target), "fsync-dir", "assemble" (one tile written into
    the assembled file), "publish" (the rename to the final name) or "remove-journal"."""

    op: str
    path: str
    fd: int | None = None
    data: bytes | None = None


IOHook = Callable[[IOEvent], None]


class TileError(ValueError):
    """A tile file that is incomplete, corrupted or of another job."""


# -- the lock -----------------------------------------------------------------------------------
class JobLock:
    """``OUT.lock``, held with ``flock`` for the whole job (``with JobLock(out): ...``).

    Opening the lock file creates it if needed but never truncates anything; a held lock
    raises :class:`MapInUseError` at once. The file is removed on release (after checking, on
    acquire, that the locked file is still the one at that path).
    """

    def __init__(self, out: str):
        self.path = out + LOCK_SUFFIX
        self.fd: int | None = None

    def __enter__(self) -> JobLock:
        for _ in range(10):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise MapInUseError(
                    f"{self.path[: -len(LOCK_SUFFIX)]} is being written by another racjax map "
                    f"job (it holds {self.path}); wait for it or stop it"
                ) from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self.fd = fd
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode())
                return self
            os.close(fd)  # removed by its previous holder meanwhile: lock the new one
        raise MapInUseError(f"{self.path}: could not take the lock")

    def __exit__(self, *exc) -> None:
        if self.fd is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
            os.close(self.fd)
            self.fd = None


# -- atomic files -------------------------------------------------------------------------------
def _fsync_dir(path: str) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str, data: bytes, hook: IOHook | None = None) -> None:
    """Write ``data`` to ``path`` all or nothing: ``path.tmp``, fsync, rename, fsync the folder.
    A failure (ENOSPC included) removes the temporary file and re-raises."""
    tmp = path + _TMP
    hook = hook or (lambda event: None)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)
    try:
        try:
            hook(IOEvent("write", tmp, fd, data))
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            hook(IOEvent("fsync", tmp, fd))
            os.fsync(fd)
        finally:
            os.close(fd)
        hook(IOEvent("rename", path))
        os.rename(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    hook(IOEvent("fsync-dir", os.path.dirname(path)))
    _fsync_dir(os.path.dirname(path))


# -- tile files ---------------------------------------------------------------------------------
def encode_tile(k: int, fingerprint: str, arrays: dict[str, np.ndarray]) -> bytes:
    """The bytes of tile file k: ``TILE_MAGIC``, header length (uint64 LE), a JSON header (tile,
    job fingerprint, and name, dtype, shape, byte count and SHA-256 of every array), the arrays'
    bytes (C order), and the SHA-256 of everything before the arrays (so the header, and
    through it every array, is checksummed)."""
    entries, blobs = [], []
    for name, a in arrays.items():
        blob = np.ascontiguousarray(a).data.cast("B")  # no copy
        entries.append(
            {
                "name": name,
                "dtype": a.dtype.str,
                "shape": list(a.shape),
                "nbytes": blob.nbytes,
                "sha256": hashlib.sha256(blob).hexdigest(),
            }
        )
        blobs.append(blob)
    header = json.dumps({"tile": k, "fingerprint": fingerprint, "arrays": entries}).encode()
    head = TILE_MAGIC + struct.pack("<Q", len(header)) + header
    return b"".join([head, hashlib.sha256(head).digest(), *blobs])


def decode_tile(
    data: bytes, k: int, fingerprint: str, check: bool = True
) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, {name: sha256 hex}) of tile file bytes; TileError unless every checksum, the
    tile index and the job fingerprint match. ``check=False`` skips the arrays' checksums (not
    the header's): for a caller that compares them itself later (:func:`verify`)."""
    if len(data) < 16 + 32 or data[:8] != TILE_MAGIC:
        raise TileError("not a tile file (bad magic or truncated)")
    (n,) = struct.unpack("<Q", data[8:16])
    if 16 + n + 32 > len(data):
        raise TileError("truncated header")
    head, digest = data[: 16 + n], data[16 + n : 16 + n + 32]
    if hashlib.sha256(head).digest() != digest:
        raise TileError("header checksum mismatch")
    header = json.loads(head[16:])
    if header.get("tile") != k or header.get("fingerprint") != fingerprint:
        raise TileError("tile file of another tile or job")
    arrays, sums, pos = {}, {}, 16 + n + 32
    for e in header["arrays"]:
        blob = data[pos : pos + e["nbytes"]]
        pos += e["nbytes"]
        if len(blob) != e["nbytes"] or (check and hashlib.sha256(blob).hexdigest() != e["sha256"]):
            raise TileError(f"variable {e['name']}: checksum mismatch")
        arrays[e["name"]] = np.frombuffer(blob, np.dtype(e["dtype"])).reshape(e["shape"])
        sums[e["name"]] = e["sha256"]
    if pos != len(data):
        raise TileError("trailing bytes")
    return arrays, sums


# -- the journal --------------------------------------------------------------------------------
class Journal:
    """An unfinished job's directory ``OUT.partial/`` (see the module docstring).

    ``meta`` (job.json): journal_version, fingerprint, description, layout, tile, command.
    """

    def __init__(self, path: str, meta: dict, hook: IOHook | None = None):
        self.path, self.meta, self.hook = path, meta, hook
        nx, ny, nz = (len(meta["layout"]["coords"][a]) for a in "xyz")
        cx, cy, cz = (int(c) for c in meta["tile"])
        self.slices = tiles((nx, ny, nz), (cx, cy, cz))

    @classmethod
    def create(cls, path: str, meta: dict, hook: IOHook | None = None) -> Journal:
        """A new journal (``path`` must not exist: exclusive creation)."""
        os.mkdir(path)
        os.mkdir(os.path.join(path, TILES_DIR))
        _fsync_dir(os.path.dirname(os.path.abspath(path)))
        meta = dict(meta, journal_version=JOURNAL_VERSION)
        atomic_write(os.path.join(path, JOB_FILE), json.dumps(meta).encode(), hook)
        return cls(path, meta, hook)

    @classmethod
    def open(cls, path: str, hook: IOHook | None = None) -> Journal:
        """The journal at ``path``; MapFileError if it has no readable job.json."""
        try:
            with open(os.path.join(path, JOB_FILE), "rb") as fh:
                meta = json.loads(fh.read())
            if meta.get("journal_version") != JOURNAL_VERSION:
                raise ValueError(f"journal version {meta.get('journal_version')!r}")
            for key in ("fingerprint", "description", "layout", "tile"):
                meta[key]
            journal = cls(path, meta, hook)
        except _READ_ERRORS as exc:
            raise MapFileError(
                f"{path} is not a readable racjax job journal ({exc.__class__.__name__}: {exc})"
            ) from None
        return journal

    @property
    def fingerprint(self) -> str:
        return self.meta["fingerprint"]

    def tile_path(self, k: int) -> str:
        return os.path.join(self.path, TILES_DIR, f"{k:08d}.tile")

    def expected_shapes(self, k: int) -> dict[str, tuple[int, ...]]:
        """{variable: shape} of tile k's arrays."""
        layout, sl = self.meta["layout"], self.slices[k]
        head = tuple(s.stop - s.start for s in sl)
        return {n: head + variable_shape(layout, n)[3:] for n in layout["variables"]}

    def read_tile(self, k: int, check: bool = True) -> tuple[dict[str, np.ndarray], dict]:
        """(arrays, checksums) of tile k; TileError if missing, damaged or not as expected
        (``check=False``: the arrays' checksums are left to the caller)."""
        try:
            with open(self.tile_path(k), "rb") as fh:
                data = fh.read()
        except OSError as exc:
            raise TileError(f"unreadable ({exc.strerror})") from None
        try:
            arrays, sums = decode_tile(data, k, self.fingerprint, check)
        except (ValueError, KeyError, TypeError) as exc:
            raise TileError(str(exc)) from None
        want = self.expected_shapes(k)
        if {n: a.shape for n, a in arrays.items()} != want:
            raise TileError("variables or shapes differ from the job's layout")
        layout = self.meta["layout"]["variables"]
        if any(a.dtype != np.dtype(layout[n]["dtype"]) for n, a in arrays.items()):
            raise TileError("dtypes differ from the job's layout")
        return arrays, sums

    def write_tile(
        self, k: int, arrays: dict[str, np.ndarray]
    ) -> tuple[dict[str, np.ndarray], dict[str, str]]:
        """Commit tile k (arrays cast to the layout's dtypes) atomically; returns the arrays
        as committed and their SHA-256s."""
        layout = self.meta["layout"]["variables"]
        arrays = {n: np.ascontiguousarray(arrays[n], layout[n]["dtype"]) for n in layout}
        data = encode_tile(k, self.fingerprint, arrays)
        atomic_write(self.tile_path(k), data, self.hook)
        (n,) = struct.unpack("<Q", data[8:16])
        sums = {e["name"]: e["sha256"] for e in json.loads(data[16 : 16 + n])["arrays"]}
        return arrays, sums

    def scan(self, repair: bool = True) -> tuple[np.ndarray, list[str]]:
        """(done mask over the tiles, notes): every tile file is read and verified; with
        ``repair`` damaged tiles and temporary files are deleted (their tiles are recomputed)."""
        done = np.zeros(len(self.slices), bool)
        notes = []
        folder = os.path.join(self.path, TILES_DIR)
        for entry in sorted(os.listdir(folder)):
            path = os.path.join(folder, entry)
            stem = entry[: -len(".tile")]
            if entry.endswith(".tile") and stem.isdigit() and int(stem) < len(done):
                try:
                    self.read_tile(int(stem))
                    done[int(stem)] = True
                    continue
                except TileError as exc:
                    notes.append(f"tile {int(stem)} of {self.path} is damaged ({exc})")
            if repair:
                os.unlink(path)
        return done, notes

    def disk_bytes(self) -> int:
        folder = os.path.join(self.path, TILES_DIR)
        try:
            return sum(e.stat().st_size for e in os.scandir(folder))
        except OSError:
            return 0


def remove_journal(path: str) -> None:
    """Delete a journal directory: tiles first, job.json last (a half-removed journal is still
    recognised as debris)."""
    if not os.path.isdir(path):
        os.remove(path)  # an HDF5 partial file of racjax before the journal
        return
    folder = os.path.join(path, TILES_DIR)
    if os.path.isdir(folder):
        for entry in os.listdir(folder):
            os.unlink(os.path.join(folder, entry))
        os.rmdir(folder)
    for entry in sorted(os.listdir(path), key=lambda n: n == JOB_FILE):
        full = os.path.join(path, entry)
        if os.path.isdir(full):
            raise MapFileError(f"{path} holds an unexpected folder {entry}; not removing it")
        os.unlink(full)
    os.rmdir(path)


# -- the final file -----------------------------------------------------------------------------
class Assembler:
    """Builds the final file ``journal.path/assembled.h5`` tile by tile while the job runs (so
    its compression overlaps the kernel), then :meth:`finish` reads it back in full against the
    journal's checksums. The file is never trusted before that: a resumed job starts a new one
    from the journal (:meth:`catch_up`).

    ``with Assembler(journal) as asm: asm.catch_up(done); ...; asm.add(k, arrays, sums);
    path = asm.finish()``; leaving the ``with`` by an exception deletes the file.
    """

    def __init__(self, journal: Journal):
        self.journal = journal
        self.path = os.path.join(journal.path, ASSEMBLY)
        self.hook = journal.hook or (lambda event: None)
        self.sums: list[dict | None] = [None] * len(journal.slices)
        if os.path.exists(self.path):
            os.remove(self.path)
        layout, tile = journal.meta["layout"], tuple(journal.meta["tile"])
        self.f: h5py.File | None = h5py.File(self.path, "w", locking=False)
        write_layout(self.f, layout, tile, np.ones(len(journal.slices), np.uint8), complete=True)

    def __enter__(self) -> Assembler:
        return self

    def __exit__(self, kind, exc, tb) -> None:
        if kind is not None:
            if self.f is not None:
                self.f.close()
                self.f = None
            if os.path.exists(self.path):
                os.remove(self.path)

    def add(self, k: int, arrays: dict[str, np.ndarray], sums: dict[str, str]) -> None:
        """Write tile k's arrays (with their checksums from its tile file)."""
        sl = self.journal.slices[k]
        assert self.f is not None, "add() after finish()"
        for name, a in arrays.items():
            self.f[name][sl] = a
        self.sums[k] = sums
        self.hook(IOEvent("assemble", self.path))

    def catch_up(self, done: np.ndarray) -> None:
        """Add the tiles already in the journal (read back; their arrays' checksums are compared
        by :meth:`finish`). MapFileError if one is damaged (it is deleted: the next run
        recomputes it)."""
        for k in (int(i) for i in np.flatnonzero(done)):
            try:
                arrays, sums = self.journal.read_tile(k, check=False)
            except TileError as exc:
                if os.path.exists(self.journal.tile_path(k)):
                    os.unlink(self.journal.tile_path(k))
                raise MapFileError(
                    f"tile {k} of {self.journal.path} is damaged ({exc}); it was removed: run "
                    "the same job again to recompute it"
                ) from None
            self.add(k, arrays, sums)

    def finish(self) -> str:
        """Close, read back everything (:func:`verify`), fsync; the path of the verified file."""
        missing = [k for k, v in enumerate(self.sums) if v is None]
        if missing:
            raise MapFileError(f"{self.path}: tiles {missing[:5]} were never written")
        assert self.f is not None, "finish() twice"
        self.f.close()
        self.f = None
        verify(self.path, self.journal, [s for s in self.sums if s is not None])
        fd = os.open(self.path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        return self.path


def verify(path: str, journal: Journal, sums: list[dict]) -> None:
    """Read every variable of every tile of the HDF5 file ``path`` back and compare its SHA-256
    with the journal's; MapFileError (naming tile and variable) on any difference."""
    layout = journal.meta["layout"]
    try:
        with h5py.File(path, "r", locking=False) as f:
            check_structure(f, path)
            if not f.attrs["complete"] == 1 or f.attrs["job_fingerprint"] != journal.fingerprint:
                raise MapFileError(f"{path}: wrong attributes after writing")
            extra = {k for k in f if isinstance(f[k], h5py.Dataset)} - set(layout["variables"])
            if extra != set(layout["coords"]):
                raise MapFileError(f"{path}: unexpected datasets {sorted(extra)}")
            for k, sl in enumerate(journal.slices):
                for name, digest in sums[k].items():
                    got = np.ascontiguousarray(f[name][sl])
                    if hashlib.sha256(got.data).hexdigest() != digest:
                        raise MapFileError(
                            f"{path}: variable {name} of tile {k} reads back differently "
                            "from its checksum in the journal; the journal is kept: run the "
                            "same job again (it verifies every tile and recomputes damaged ones)"
                        )
    except _READ_ERRORS as exc:
        if isinstance(exc, MapFileError):
            raise
        raise MapFileError(f"{path} does not read back ({exc})") from None


def publish(assembled: str, out: str, hook: IOHook | None = None) -> None:
    """Rename the verified file to ``out`` (atomic, replacing an old map) and fsync the folder."""
    if hook:
        hook(IOEvent("publish", out))
    os.replace(assembled, out)
    _fsync_dir(os.path.dirname(os.path.abspath(out)))


def is_disk_full(exc: BaseException) -> bool:
    """True for OSError(ENOSPC) and OSError(EDQUOT)."""
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


# -- readers' view of an unfinished job ---------------------------------------------------------
def journal_view(path: str) -> h5py.File:
    """An in-memory HDF5 file (``complete = 0``) holding the finished, intact tiles of the
    journal ``path``; the journal is only read (a running job may be writing it)."""
    journal = Journal.open(path)
    done, _ = journal.scan(repair=False)
    f = h5py.File(
        f"{path} (view {id(journal):x})", "w", driver="core", backing_store=False, locking=False
    )
    try:
        write_layout(f, journal.meta["layout"], tuple(journal.meta["tile"]), done, complete=False)
        for k in np.flatnonzero(done):
            try:
                arrays, _ = journal.read_tile(int(k))
            except TileError:  # removed or damaged since the scan
                f["progress/done"][k] = 0
                continue
            for name, a in arrays.items():
                f[name][journal.slices[k]] = a
    except BaseException:
        f.close()
        raise
    return f
