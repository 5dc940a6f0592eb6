"""Crash-consistent storage of a map job: a lock, a journal of checksummed tile files, the final
HDF5 file assembled from it, read back in full, then published by an atomic rename.

HDF5 has no journal: a process killed in the middle of an HDF5 write can leave a file that
does not open, or one that opens with wrong or unreadable chunks. So the running job never
relies on an HDF5 file. While it runs, its results live in the journal ``OUT.partial/``:

* ``job.json``: the job's fingerprint, description, file layout (:func:`build_layout`) and
  tile shape, written once (temporary file, fsync, rename, fsync of the directory);
* ``tiles/NNNNNNNN.tile``: one file per finished tile holding every variable of the tile as
  the HDF5 chunk it becomes in the final file (byte shuffle + deflate, the filters of the map's
  datasets), with a SHA-256 of each stored chunk, of each variable's decoded data and of the
  header (:func:`encode_tile`), written the same way, so a tile file either exists whole and
  checksummed or not at all (a torn write only ever hits a ``.tmp`` file, which a resume
  deletes). The encoder decodes every chunk it made and compares the decoded data's SHA-256
  with the data's before the tile leaves it; it runs where the tile was computed (a Dask
  worker, or the writer thread of a one-process job).

Alongside, :class:`Assembler` writes ``OUT.partial/assembled.h5`` (``complete = 1``) tile by
tile from the committed tiles, copying each stored chunk into its dataset as it is (HDF5's
direct chunk write: no second compression; a resumed job starts a new file from the journal);
at the end it closes it, reopens it, checks its structure and attributes and reads every chunk
of every variable back raw, comparing its SHA-256 with the journal's (so the file holds,
where its chunk index points, exactly the bytes that were checked to decode to the tile's
data), fsyncs it; and only then :func:`publish` renames it to ``OUT`` (atomic on POSIX) and
the journal is removed. A file named ``OUT`` therefore always reads back entirely and
correctly; whatever the job left behind when killed is either the journal (resumable) or
debris inside it (rebuilt).

A job holds ``OUT.lock`` (``fcntl.flock``, released by the kernel when the process dies) from
before it touches anything until it is done, so a second job on the same output is refused
before it can truncate or delete anything.

Nothing racjax did not create is written or deleted: the lock is never opened through a link
nor written unless it holds a racjax lock (:class:`JobLock`); ``OUT.partial`` is removed only
if it is a racjax journal (:func:`read_job_file`: racjax's ``format`` and a fingerprint equal
to its description's; :func:`foreign_entries`: nothing else inside) or its debris, a regular
file only with overwrite, a link or a foreign folder never (:func:`inspect_partial`); the
journal's temporary files and ``assembled.h5`` are created exclusively; :func:`publish`
checks ``OUT`` with lstat just before the rename. docs/maps.md has the whole design and its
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
import re
import secrets
import stat
import struct
import zlib
from collections.abc import Callable
from typing import NamedTuple

import h5py
import numpy as np

from ..util.files import (
    OutputRefusedError,
    check_replaceable,
    create_exclusive,
    fsync_dir,
    kind_of,
    open_no_follow,
)
from . import mapfile
from .mapfile import (
    READ_ERRORS,
    Layout,
    MapFileError,
    MapInUseError,
    check_structure,
    job_fingerprint,
    write_layout,
)
from .spec import tiles

JOURNAL_VERSION = 1
LOCK_SUFFIX = ".lock"
JOB_FILE = "job.json"
TILES_DIR = "tiles"
ASSEMBLY = "assembled.h5"
#: tile files: arrays stored as compressed HDF5 chunks; a file beginning with another
#: ``RACJAXT`` magic was made by another version of racjax (not read: its tile is recomputed)
TILE_MAGIC = b"RACJAXT2"
#: the filter pipeline of a stored chunk, as the map's datasets declare it (mapfile.write_layout)
FILTERS = "shuffle+deflate"
_TMP = ".tmp"
#: the ``format`` of a journal's job.json (with a fingerprint equal to its description's: what
#: marks a journal as racjax's)
JOURNAL_FORMAT = "racjax map job journal"
#: names of a journal's tile files (group 1: the tile) and their temporary files (group 2)
TILE_NAME = re.compile(r"(\d{8,})\.tile(\.tmp)?")
#: what else a journal folder holds
_JOURNAL_FILES = frozenset({JOB_FILE, JOB_FILE + _TMP, ASSEMBLY})
#: job.json is read up to this size (a job description is a few kB to a few MB of URDF)
MAX_JOB_FILE = 64 * 2**20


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
#: the first line of a lock file (what :class:`JobLock` recognises as racjax's own)
LOCK_MAGIC = b"racjax map job lock\n"


def is_lock_content(data: bytes) -> bool:
    """True for what a racjax lock file holds: :data:`LOCK_MAGIC` and a PID line, or (earlier
    versions) a PID line alone."""
    return data.startswith(LOCK_MAGIC) or re.fullmatch(rb"\d+\n?", data) is not None


class JobLock:
    """``OUT.lock``, held with ``flock`` for the whole job (``with JobLock(out): ...``).

    A new lock file is made under a temporary name with its content (:data:`LOCK_MAGIC`, the
    PID) and the lock already held, then hard-linked to ``OUT.lock`` (which fails if any entry,
    a link included, has that name), so the lock appears whole and held. An existing entry is
    opened only if it is a regular file (never through a link) and written only if it holds a
    racjax lock: a held lock raises :class:`MapInUseError` at once; a link, a folder, a FIFO or
    a file with other content raises :class:`MapFileError` naming it, and nothing is written.
    The file is removed on release, if it is still the one this job locked.
    """

    def __init__(self, out: str):
        self.path = out + LOCK_SUFFIX
        self.fd: int | None = None

    def __enter__(self) -> JobLock:
        for _ in range(10):
            fd = self._create()
            if fd is None:
                fd = self._take_existing()
            if fd is None:
                continue  # removed by its previous holder meanwhile: lock a new one
            st, now = os.fstat(fd), _lstat(self.path)
            if now is not None and (now.st_dev, now.st_ino) == (st.st_dev, st.st_ino):
                self.fd = fd
                return self
            os.close(fd)  # removed or replaced since it was opened: try again
        raise MapInUseError(f"{self.path}: could not take the lock")

    def _content(self) -> bytes:
        return LOCK_MAGIC + f"pid {os.getpid()}\n".encode()

    def _create(self) -> int | None:
        """A new lock file, locked, at ``self.path``; None if the name exists."""
        folder, name = os.path.split(os.path.abspath(self.path))
        tmp = os.path.join(folder, f".{name}.{secrets.token_hex(6)}{_TMP}")
        fd = create_exclusive(tmp, os.O_RDWR)
        linked = in_place = False
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # a new file: nobody else holds it
            _write_all(fd, self._content())
            try:
                os.link(tmp, self.path)
                linked = True
            except FileExistsError:
                pass
            except OSError as exc:  # no hard links on this file system: create it in place
                if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EXDEV):
                    raise
                in_place = True
        finally:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            if not linked:
                os.close(fd)
        if linked:
            return fd
        return self._create_in_place() if in_place else None

    def _create_in_place(self) -> int | None:
        try:
            fd = create_exclusive(self.path, os.O_RDWR)
        except FileExistsError:
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            _write_all(fd, self._content())
        except BaseException:  # (a full disk): the file just made goes again
            with contextlib.suppress(OSError):
                os.unlink(self.path)
            os.close(fd)
            raise
        return fd

    def _take_existing(self) -> int | None:
        """The existing lock file, locked (a stale one: its holder is gone); None if it
        vanished; MapInUseError if held, MapFileError if it is not a racjax lock."""
        refusal = "racjax never writes into or replaces it: remove it, or choose another output"
        try:
            fd = open_no_follow(self.path, os.O_RDWR)
        except FileNotFoundError:
            return None
        except OutputRefusedError:
            st = _lstat(self.path)
            if st is None:
                return None
            raise MapFileError(
                f"{self.path} is {kind_of(st.st_mode)}, not a racjax lock file; {refusal}"
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise MapInUseError(
                f"{self.path[: -len(LOCK_SUFFIX)]} is being written by another racjax map "
                f"job (it holds {self.path}); wait for it or stop it"
            ) from None
        data = os.pread(fd, 4096, 0)
        if not is_lock_content(data):
            os.close(fd)
            raise MapFileError(
                f"{self.path} exists and is not a racjax lock file (it holds other data); {refusal}"
            )
        os.ftruncate(fd, 0)  # racjax's own lock, left by a job that was killed
        os.pwrite(fd, self._content(), 0)
        return fd

    def __exit__(self, *exc) -> None:
        if self.fd is not None:
            st, now = os.fstat(self.fd), _lstat(self.path)
            if now is not None and (now.st_dev, now.st_ino) == (st.st_dev, st.st_ino):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.path)
            os.close(self.fd)
            self.fd = None


def _lstat(path: str) -> os.stat_result | None:
    try:
        return os.lstat(path)
    except FileNotFoundError:
        return None


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


# -- atomic files -------------------------------------------------------------------------------
def create_own(path: str, flags: int = os.O_WRONLY) -> int:
    """Create ``path`` exclusively (:func:`racjax.util.files.create_exclusive`, never through a
    link) for one of the job's own files inside its journal; a regular file of that name (its
    temporary file left by a kill) is removed first, anything else refused
    (:class:`racjax.util.files.OutputRefusedError`)."""
    try:
        return create_exclusive(path, flags)
    except FileExistsError:
        st = _lstat(path)
        if st is not None and not stat.S_ISREG(st.st_mode):
            raise OutputRefusedError(
                f"{path} is {kind_of(st.st_mode)}, which racjax never writes through", False
            ) from None
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        return create_exclusive(path, flags)


def atomic_write(path: str, data: bytes, hook: IOHook | None = None) -> None:
    """Write ``data`` to ``path`` all or nothing: ``path.tmp`` (created exclusively,
    :func:`create_own`), fsync, rename, fsync the folder. A failure (ENOSPC included) removes
    the temporary file and re-raises."""
    tmp = path + _TMP
    hook = hook or (lambda event: None)
    fd = create_own(tmp)
    try:
        try:
            hook(IOEvent("write", tmp, fd, data))
            _write_all(fd, data)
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
    fsync_dir(os.path.dirname(path))


# -- tile files ---------------------------------------------------------------------------------
def fill_value(dtype) -> float | int:
    """The fill value of a map variable of this dtype (:func:`racjax.maps.mapfile.write_layout`:
    255 for the uint8 flags, NaN otherwise); it pads the edge tiles' chunks."""
    return 255 if np.dtype(dtype) == np.uint8 else np.nan


def shuffle(a: np.ndarray) -> bytes:
    """HDF5's byte shuffle of ``a`` (C order): byte j of every element, j = 0 .. itemsize - 1."""
    a = np.ascontiguousarray(a)
    if a.dtype.itemsize == 1:
        return a.tobytes()
    return a.reshape(-1).view(np.uint8).reshape(-1, a.dtype.itemsize).T.tobytes()


def unshuffle(buf: bytes, dtype, shape: tuple[int, ...]) -> np.ndarray:
    """The inverse of :func:`shuffle`: an array of ``dtype`` and ``shape`` (a new array)."""
    dtype = np.dtype(dtype)
    b = np.frombuffer(buf, np.uint8)
    if dtype.itemsize > 1:
        b = b.reshape(dtype.itemsize, -1).T
    return np.ascontiguousarray(b).view(dtype).reshape(shape)


def encode_chunk(a: np.ndarray, chunk: tuple[int, ...], level: int) -> bytes:
    """The stored HDF5 chunk of ``a`` (shape at most ``chunk``): padded to ``chunk`` with the fill
    value (what HDF5 puts in an edge chunk), byte shuffle, then deflate (zlib, ``level``)."""
    if a.shape != tuple(chunk):
        full = np.full(chunk, fill_value(a.dtype), a.dtype)
        full[tuple(slice(0, n) for n in a.shape)] = a
        a = full
    return zlib.compress(shuffle(a), level)


def decode_chunk(blob: bytes, dtype, chunk: tuple[int, ...], shape: tuple[int, ...]) -> np.ndarray:
    """The array (``shape``, C order) of a stored chunk (:func:`encode_chunk`)."""
    full = unshuffle(zlib.decompress(blob), dtype, tuple(chunk))
    if tuple(shape) == tuple(chunk):
        return full
    return np.ascontiguousarray(full[tuple(slice(0, n) for n in shape)])


def _sha(data) -> str:
    return hashlib.sha256(data).hexdigest()


class Tile(NamedTuple):
    """A decoded tile file: ``entries`` (per variable: name, dtype, shape, chunk, nbytes, sha256
    of the stored chunk, data_sha256 of the decoded array), ``chunks`` {name: stored chunk
    bytes} and ``data`` (the file's bytes, as written)."""

    k: int
    entries: list[dict]
    chunks: dict[str, bytes]
    data: bytes

    @property
    def sums(self) -> dict[str, str]:
        """{name: SHA-256 of the stored chunk}."""
        return {e["name"]: e["sha256"] for e in self.entries}

    def arrays(self) -> dict[str, np.ndarray]:
        """{name: the decoded array}; TileError if one does not decode to its checksum."""
        out = {}
        for e in self.entries:
            try:
                a = decode_chunk(self.chunks[e["name"]], e["dtype"], e["chunk"], e["shape"])
            except (zlib.error, ValueError) as exc:
                raise TileError(f"variable {e['name']}: does not decode ({exc})") from None
            if _sha(a.data) != e["data_sha256"]:
                raise TileError(f"variable {e['name']}: decoded data checksum mismatch")
            out[e["name"]] = a
        return out


def encode_tile(
    k: int,
    fingerprint: str,
    arrays: dict[str, np.ndarray],
    tile: tuple[int, int, int] | None = None,
    level: int | None = None,
) -> bytes:
    """The bytes of tile file k: ``TILE_MAGIC``, header length (uint64 LE), a JSON header (tile,
    job fingerprint, filters, and per array: name, dtype, shape, chunk shape, byte count and
    SHA-256 of the stored chunk, SHA-256 of the array's bytes in C order), the SHA-256 of
    everything before it (so the header, and through it every chunk, is checksummed), then the
    stored chunks (:func:`encode_chunk`).

    ``tile``: the job's tile shape (a chunk is ``tile`` + the array's trailing dimensions; default
    the arrays' own leading shape); ``level``: the deflate level (default
    :data:`racjax.maps.mapfile.GZIP_LEVEL`). Every chunk is decoded again and checked against the
    data's SHA-256 (RuntimeError if it does not match: never expected)."""
    level = mapfile.GZIP_LEVEL if level is None else int(level)
    entries, blobs = [], []
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        lead = tuple(tile) if tile is not None else a.shape[:3]
        chunk = lead + a.shape[3:]
        blob = encode_chunk(a, chunk, level)
        digest = _sha(a.data)
        if _sha(decode_chunk(blob, a.dtype, chunk, a.shape).data) != digest:
            raise RuntimeError(f"tile {k}, variable {name}: the stored chunk does not decode back")
        entries.append(
            {
                "name": name,
                "dtype": a.dtype.str,
                "shape": list(a.shape),
                "chunk": list(chunk),
                "nbytes": len(blob),
                "sha256": _sha(blob),
                "data_sha256": digest,
            }
        )
        blobs.append(blob)
    header = json.dumps(
        {"tile": k, "fingerprint": fingerprint, "filters": FILTERS, "arrays": entries}
    ).encode()
    head = TILE_MAGIC + struct.pack("<Q", len(header)) + header
    return b"".join([head, hashlib.sha256(head).digest(), *blobs])


def _split(data: bytes, k: int, fingerprint: str, magic: bytes) -> tuple[dict, int]:
    if len(data) < 16 + 32 or data[:8] != magic:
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
    return header, 16 + n + 32


def decode_tile(data: bytes, k: int, fingerprint: str, check: bool = True) -> Tile:
    """The :class:`Tile` of tile file bytes (:func:`encode_tile`); TileError unless every
    checksum, the tile index and the job fingerprint match. ``check=False`` skips the stored
    chunks' checksums (not the header's): for a caller that compares them itself later
    (:func:`verify`). A tile file of another racjax version (another magic) is a TileError
    that says so."""
    if data[:7] == TILE_MAGIC[:7] and data[:8] != TILE_MAGIC:
        raise TileError(
            f"a tile file made by another version of racjax ({data[:8].decode(errors='replace')}"
            f", this version reads {TILE_MAGIC.decode()})"
        )
    header, pos = _split(data, k, fingerprint, TILE_MAGIC)
    if header.get("filters") != FILTERS:
        raise TileError(f"unknown filters {header.get('filters')!r}")
    chunks = {}
    for e in header["arrays"]:
        blob = data[pos : pos + e["nbytes"]]
        pos += e["nbytes"]
        if len(blob) != e["nbytes"] or (check and _sha(blob) != e["sha256"]):
            raise TileError(f"variable {e['name']}: checksum mismatch")
        chunks[e["name"]] = blob
    if pos != len(data):
        raise TileError("trailing bytes")
    return Tile(k, header["arrays"], chunks, data)


def tile_file(
    k: int,
    fingerprint: str,
    layout: Layout,
    tile: tuple[int, int, int],
    arrays: dict[str, np.ndarray],
    level: int | None = None,
) -> bytes:
    """Tile file k of a job (``layout``: its :class:`racjax.maps.mapfile.Layout`; ``tile``: its
    tile shape) from the tile's arrays, cast to the layout's dtypes (:func:`encode_tile`): what a
    worker returns and the writer commits."""
    variables = layout.variables
    cast = {n: np.ascontiguousarray(arrays[n], variables[n]["dtype"]) for n in variables}
    return encode_tile(k, fingerprint, cast, tile, level)


# -- the journal --------------------------------------------------------------------------------
class Journal:
    """An unfinished job's directory ``OUT.partial/`` (see the module docstring).

    ``meta`` (job.json): journal_version, fingerprint, description, layout, tile, command.
    """

    def __init__(self, path: str, meta: dict, hook: IOHook | None = None):
        self.path, self.meta, self.hook = path, meta, hook
        self.layout = Layout.from_dict(meta["layout"])
        nx, ny, nz = (len(self.layout.coords[a]) for a in "xyz")
        cx, cy, cz = (int(c) for c in meta["tile"])
        self.tile = (cx, cy, cz)
        self.slices = tiles((nx, ny, nz), self.tile)

    @classmethod
    def create(cls, path: str, meta: dict, hook: IOHook | None = None) -> Journal:
        """A new journal (``path`` must not exist: exclusive creation). If writing job.json
        fails (a full disk), the folders just made are removed again."""
        os.mkdir(path)
        try:
            os.mkdir(os.path.join(path, TILES_DIR))
            fsync_dir(os.path.dirname(os.path.abspath(path)))
            # the marker first: even a torn job.json shows it (_is_torn_job_file)
            meta = {"format": JOURNAL_FORMAT, **meta, "journal_version": JOURNAL_VERSION}
            atomic_write(os.path.join(path, JOB_FILE), json.dumps(meta).encode(), hook)
        except BaseException:
            if not os.path.lexists(os.path.join(path, JOB_FILE)):
                with contextlib.suppress(OSError):
                    os.rmdir(os.path.join(path, TILES_DIR))
                    os.rmdir(path)
            raise
        return cls(path, meta, hook)

    @classmethod
    def open(cls, path: str, hook: IOHook | None = None) -> Journal:
        """The journal at ``path``; MapFileError if it has no job.json that racjax wrote
        (:func:`read_job_file`) or one of another journal version."""
        meta = read_job_file(path)
        if meta.get("journal_version") != JOURNAL_VERSION:
            raise MapFileError(
                f"{path} is a job journal made by another version of racjax (journal version "
                f"{meta.get('journal_version')!r}; this version reads {JOURNAL_VERSION})"
            )
        try:
            return cls(path, meta, hook)
        except READ_ERRORS as exc:
            raise MapFileError(
                f"{path} is not a readable racjax job journal ({exc.__class__.__name__}: {exc})"
            ) from None

    @property
    def fingerprint(self) -> str:
        return self.meta["fingerprint"]

    def tile_path(self, k: int) -> str:
        return os.path.join(self.path, TILES_DIR, f"{k:08d}.tile")

    def expected_shapes(self, k: int) -> dict[str, tuple[int, ...]]:
        """{variable: shape} of tile k's arrays."""
        head = tuple(s.stop - s.start for s in self.slices[k])
        return {n: head + self.layout.shape(n)[3:] for n in self.layout.variables}

    def read_tile(self, k: int, check: bool = True) -> Tile:
        """Tile k (:class:`Tile`); TileError if missing, damaged or not as expected
        (``check=False``: the stored chunks' checksums are left to the caller)."""
        try:
            with os.fdopen(open_no_follow(self.tile_path(k)), "rb") as fh:
                data = fh.read()
        except OSError as exc:
            raise TileError(f"unreadable ({exc.strerror or exc})") from None
        return self._checked(k, data, check)

    def _checked(self, k: int, data: bytes, check: bool) -> Tile:
        try:
            tile = decode_tile(data, k, self.fingerprint, check)
        except (ValueError, KeyError, TypeError) as exc:
            raise TileError(str(exc)) from None
        self._check_arrays(
            k, {e["name"]: (tuple(e["shape"]), np.dtype(e["dtype"])) for e in tile.entries}
        )
        if any(tuple(e["chunk"]) != self.tile + tuple(e["shape"][3:]) for e in tile.entries):
            raise TileError("chunk shapes differ from the job's tile shape")
        return tile

    def _check_arrays(self, k: int, got: dict[str, tuple[tuple[int, ...], np.dtype]]) -> None:
        if {n: shape for n, (shape, _) in got.items()} != self.expected_shapes(k):
            raise TileError("variables or shapes differ from the job's layout")
        variables = self.layout.variables
        if any(dtype != np.dtype(variables[n]["dtype"]) for n, (_, dtype) in got.items()):
            raise TileError("dtypes differ from the job's layout")

    def commit(self, k: int, data: bytes) -> Tile:
        """Commit tile k from its tile file bytes (:func:`tile_file`, e.g. made by a worker):
        every checksum and shape checked, then written atomically; returns its :class:`Tile`."""
        tile = self._checked(k, data, True)
        atomic_write(self.tile_path(k), tile.data, self.hook)
        return tile

    def scan(self, repair: bool = True) -> tuple[np.ndarray, list[str]]:
        """(done mask over the tiles, notes): every tile file is read and verified; with
        ``repair`` damaged tiles, tiles beyond the job's and temporary files (names the journal
        gives its own files only, :data:`TILE_NAME`) are deleted (their tiles are recomputed)."""
        done = np.zeros(len(self.slices), bool)
        notes = []
        folder = os.path.join(self.path, TILES_DIR)
        for entry in sorted(os.listdir(folder)):
            path = os.path.join(folder, entry)
            match = TILE_NAME.fullmatch(entry)
            if match is None:
                continue  # not the journal's: never touched (inspect_partial refuses it)
            k = int(match.group(1))
            if match.group(2) is None and k < len(done):
                try:
                    self.read_tile(k)
                    done[k] = True
                    continue
                except TileError as exc:
                    notes.append(f"tile {k} of {self.path} is damaged ({exc})")
            if repair:
                st = _lstat(path)
                if st is not None and stat.S_ISREG(st.st_mode):
                    os.unlink(path)
        return done, notes


def read_job_file(path: str) -> dict:
    """The job.json of the journal ``path`` if racjax wrote it: a JSON object with a journal
    version, tile shape, layout, description and the fingerprint of that description (the job's
    identity; a journal of this version also carries :data:`JOURNAL_FORMAT`). Read without
    following a link. MapFileError (naming it and what is wrong) otherwise."""
    name = os.path.join(path, JOB_FILE)
    try:
        with os.fdopen(open_no_follow(name), "rb") as fh:
            if os.fstat(fh.fileno()).st_size > MAX_JOB_FILE:
                raise ValueError(f"larger than {MAX_JOB_FILE} bytes")
            data = fh.read()
        meta = json.loads(data)
        if not isinstance(meta, dict):
            raise ValueError("not a JSON object")
        missing = [
            k
            for k in ("journal_version", "fingerprint", "description", "layout", "tile")
            if k not in meta
        ]
        if missing:
            raise ValueError(f"no {', '.join(missing)}")
        if meta.get("format", JOURNAL_FORMAT) != JOURNAL_FORMAT:
            raise ValueError(f"format {meta.get('format')!r}")
        if (
            not isinstance(meta["description"], dict)
            or job_fingerprint(meta["description"]) != meta["fingerprint"]
        ):
            raise ValueError("its fingerprint is not its job description's")
    except FileNotFoundError:
        raise MapFileError(f"{path} is not a racjax job journal (it has no {JOB_FILE})") from None
    except (*READ_ERRORS, RecursionError) as exc:
        raise MapFileError(
            f"{path} is not a readable racjax job journal ({name}: "
            f"{exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
        ) from None
    return meta


def foreign_entries(path: str) -> list[str]:
    """What the folder ``path`` holds that a racjax journal does not ([] for a journal): any
    entry but job.json (and its temporary file), assembled.h5 and tiles/ holding tile files
    (and their temporary files), and any of those that is not a regular file or folder (a
    link, a FIFO). Nothing is followed or opened."""
    foreign = []
    with os.scandir(path) as entries:
        for entry in entries:
            if entry.name == TILES_DIR and entry.is_dir(follow_symlinks=False):
                with os.scandir(entry.path) as tiles_:
                    foreign += [
                        f"{TILES_DIR}/{t.name}"
                        for t in tiles_
                        if not (TILE_NAME.fullmatch(t.name) and t.is_file(follow_symlinks=False))
                    ]
            elif not (entry.name in _JOURNAL_FILES and entry.is_file(follow_symlinks=False)):
                foreign.append(entry.name + ("/" if entry.is_dir(follow_symlinks=False) else ""))
    return sorted(foreign)


class PartialState(NamedTuple):
    """What :func:`inspect_partial` found at a job's ``OUT.partial``: ``kind`` is "absent",
    "debris" (a journal whose creation was interrupted: nothing but an empty tiles/ and part of
    job.json or its temporary file), "damaged" (a journal whose job.json racjax began but which
    does not read, with tiles; ``reason`` says why), "file" (a regular file: not racjax's),
    "other-version" (a journal of another journal version; ``meta`` its job.json) or "journal"
    (``journal``)."""

    kind: str
    journal: Journal | None = None
    meta: dict | None = None
    reason: str = ""


def inspect_partial(path: str, hook: IOHook | None = None) -> PartialState:
    """Classify ``path`` (a job's ``OUT.partial``) without changing anything.

    Raises MapFileError (one line naming it) for what racjax never deletes, with or without
    overwrite: a link (to anything), a FIFO, socket or device, a folder that holds anything a
    journal does not hold (:func:`foreign_entries`), or one whose job.json racjax did not write
    (:func:`read_job_file`)."""
    st = _lstat(path)
    if st is None:
        return PartialState("absent")
    never = "racjax never deletes it: move it away, or choose another output"
    if stat.S_ISREG(st.st_mode):
        return PartialState("file")
    if not stat.S_ISDIR(st.st_mode):
        raise MapFileError(f"{path} is {kind_of(st.st_mode)}, not a racjax job journal; {never}")
    foreign = foreign_entries(path)
    if foreign:
        more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
        raise MapFileError(
            f"{path} is a folder that is not a racjax job journal (it holds "
            f"{', '.join(foreign[:3])}{more}); {never}"
        )
    names = set(os.listdir(path))
    tiles_dir = os.path.join(path, TILES_DIR)
    if (
        names <= {TILES_DIR, JOB_FILE, JOB_FILE + _TMP}
        and (TILES_DIR not in names or not os.listdir(tiles_dir))
        and (JOB_FILE not in names or _is_torn_job_file(os.path.join(path, JOB_FILE)))
    ):
        return PartialState("debris")
    if JOB_FILE not in names:
        raise MapFileError(f"{path} is not a racjax job journal (it has no {JOB_FILE}); {never}")
    try:
        meta = read_job_file(path)
    except MapFileError as exc:
        if _is_torn_job_file(os.path.join(path, JOB_FILE)):
            return PartialState("damaged", reason=f"its {JOB_FILE} does not read")
        raise MapFileError(f"{exc}; {never}") from None
    if meta.get("journal_version") != JOURNAL_VERSION:
        return PartialState("other-version", meta=meta)
    return PartialState("journal", Journal.open(path, hook), meta)


#: how racjax's job.json begins (this version's; earlier versions')
_JOB_FILE_STARTS = (b'{"format": "' + JOURNAL_FORMAT.encode() + b'"', b'{"fingerprint": "')


def _is_torn_job_file(path: str) -> bool:
    """True if ``path`` is a job.json that racjax began and did not finish (a kill or a disk
    that lost writes while the journal was created): empty, or the start of racjax's JSON
    without being a readable job description."""
    try:
        with os.fdopen(open_no_follow(path), "rb") as fh:
            head = fh.read(64)
        if head and not any(head.startswith(s[: len(head)]) for s in _JOB_FILE_STARTS):
            return False
        read_job_file(os.path.dirname(path))
    except MapFileError:
        return True
    except OSError:
        return False
    return False


def remove_partial(path: str) -> None:
    """Delete a job's ``OUT.partial`` that racjax may delete: a journal (tiles first, job.json
    last, so a half-removed journal is still recognised) or its debris, or a regular file
    (only when the caller was told to, ``overwrite``); :func:`inspect_partial`'s MapFileError,
    and nothing deleted, for anything else. No link is followed."""
    state = inspect_partial(path)
    if state.kind == "absent":
        return
    if state.kind == "file":
        os.unlink(path)
        return
    folder = os.path.join(path, TILES_DIR)
    if os.path.lexists(folder):
        for entry in os.listdir(folder):
            os.unlink(os.path.join(folder, entry))
        os.rmdir(folder)
    for entry in sorted(os.listdir(path), key=lambda n: n == JOB_FILE):
        os.unlink(os.path.join(path, entry))
    os.rmdir(path)


def remove_journal(path: str) -> None:
    """Delete the journal (or its debris) at ``path``: :func:`remove_partial`, but never a
    regular file (MapFileError)."""
    if inspect_partial(path).kind == "file":
        raise MapFileError(f"{path} is a regular file, not a racjax job journal; not removing it")
    remove_partial(path)


# -- the final file -----------------------------------------------------------------------------
class Assembler:
    """Builds the final file ``journal.path/assembled.h5`` tile by tile while the job runs (the
    tiles' stored chunks copied in, already compressed), then :meth:`finish` reads every chunk
    back against the journal's checksums. The file is never trusted before that: a resumed job
    starts a new one from the journal (:meth:`catch_up`).

    ``with Assembler(journal) as asm: asm.catch_up(done); ...; asm.add(tile);
    path = asm.finish()``; leaving the ``with`` by an exception deletes the file.
    """

    def __init__(self, journal: Journal):
        self.journal = journal
        self.path = os.path.join(journal.path, ASSEMBLY)
        self.hook = journal.hook or (lambda event: None)
        self.sums: list[dict | None] = [None] * len(journal.slices)
        st = _lstat(self.path)
        if st is not None:  # a file of an earlier run of this job (the journal was inspected)
            if not stat.S_ISREG(st.st_mode):
                raise MapFileError(f"{self.path} is {kind_of(st.st_mode)}; not replacing it")
            os.unlink(self.path)
        layout, tile = journal.layout, tuple(journal.meta["tile"])
        # "w-": created exclusively (O_EXCL: never an existing file, never through a link)
        self.f: h5py.File | None = h5py.File(self.path, "w-", locking=False)
        try:
            write_layout(
                self.f, layout, tile, np.ones(len(journal.slices), np.uint8), complete=True
            )
        except BaseException:
            self._discard()
            raise

    def __enter__(self) -> Assembler:
        return self

    def __exit__(self, kind, exc, tb) -> None:
        if kind is not None:
            self._discard()

    def _discard(self) -> None:
        """Close the file (an error closing it, e.g. HDF5 failing to flush to a full disk, is
        dropped: the error that got here is the one to report) and delete it."""
        if self.f is not None:
            with contextlib.suppress(Exception):
                self.f.close()
            self.f = None
        st = _lstat(self.path)
        if st is not None and stat.S_ISREG(st.st_mode):
            os.unlink(self.path)

    def add(self, tile: Tile) -> None:
        """Write tile k's stored chunks into the file as they are (HDF5 direct chunk write: the
        bytes of its tile file, no recompression) and keep their checksums."""
        assert self.f is not None, "add() after finish()"
        origin = tuple(s.start for s in self.journal.slices[tile.k])
        for e in tile.entries:
            offset = origin + (0,) * (len(e["shape"]) - 3)
            self.f[e["name"]].id.write_direct_chunk(offset, tile.chunks[e["name"]], 0)
        self.sums[tile.k] = tile.sums
        self.hook(IOEvent("assemble", self.path))

    def catch_up(self, done: np.ndarray) -> None:
        """Add the tiles already in the journal (read back; their chunks' checksums are compared
        by :meth:`finish`). MapFileError if one is damaged (it is deleted: the next run
        recomputes it)."""
        for k in (int(i) for i in np.flatnonzero(done)):
            try:
                tile = self.journal.read_tile(k, check=False)
            except TileError as exc:
                if os.path.exists(self.journal.tile_path(k)):
                    os.unlink(self.journal.tile_path(k))
                raise MapFileError(
                    f"tile {k} of {self.journal.path} is damaged ({exc}); it was removed: run "
                    "the same job again to recompute it"
                ) from None
            self.add(tile)

    def finish(self) -> str:
        """Close, read back everything (:func:`verify`), fsync; the path of the verified file."""
        missing = [k for k, v in enumerate(self.sums) if v is None]
        if missing:
            raise MapFileError(f"{self.path}: tiles {missing[:5]} were never written")
        assert self.f is not None, "finish() twice"
        self.f.flush()  # a full disk fails here, and the with statement's exit drops the file
        self.f.close()
        self.f = None
        verify(self.path, self.journal, [s for s in self.sums if s is not None])
        fd = open_no_follow(self.path)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        return self.path


def verify(path: str, journal: Journal, sums: list[dict]) -> None:
    """Check the HDF5 file ``path``: structure, attributes and datasets as the layout says, and
    every stored chunk of every variable of every tile, read back raw (where the file's chunk
    index points, with no filter skipped), equal to its SHA-256 in the journal (whose chunks were
    checked to decode to the tile's data when they were made, :func:`encode_tile`);
    MapFileError (naming tile and variable) on any difference."""
    layout = journal.layout
    try:
        with h5py.File(path, "r", locking=False) as f:
            check_structure(f, path)
            if not f.attrs["complete"] == 1 or f.attrs["job_fingerprint"] != journal.fingerprint:
                raise MapFileError(f"{path}: wrong attributes after writing")
            extra = {k for k in f if isinstance(f[k], h5py.Dataset)} - set(layout.variables)
            if extra != set(layout.coords):
                raise MapFileError(f"{path}: unexpected datasets {sorted(extra)}")
            datasets = {name: f[name] for name in layout.variables}
            for name, ds in datasets.items():
                want = layout.shape(name)
                if ds.shape != want or ds.chunks != journal.tile + want[3:]:
                    raise MapFileError(f"{path}: variable {name} has another shape or chunking")
            for k, sl in enumerate(journal.slices):
                origin = tuple(s.start for s in sl)
                for name, digest in sums[k].items():
                    ds = datasets[name]
                    mask, chunk = ds.id.read_direct_chunk(origin + (0,) * (ds.ndim - 3))
                    if mask != 0 or _sha(chunk) != digest:
                        raise MapFileError(
                            f"{path}: variable {name} of tile {k} reads back differently "
                            "from its checksum in the journal; the journal is kept: run the "
                            "same job again (it verifies every tile and recomputes damaged ones)"
                        )
    except READ_ERRORS as exc:
        if isinstance(exc, MapFileError):
            raise
        raise MapFileError(f"{path} does not read back ({exc})") from None


def publish(
    assembled: str,
    out: str,
    hook: IOHook | None = None,
    overwrite: bool = False,
    ours: Callable[[str], bool] | None = None,
) -> None:
    """Rename the verified file to ``out`` (atomic) and fsync the folder. ``out`` is checked
    first, with lstat (:func:`racjax.util.files.check_replaceable`): nothing there, a regular
    file for which ``ours`` is true (a map of this job), or with ``overwrite`` any regular file;
    a link, a folder or a FIFO never (OutputRefusedError, and nothing changed)."""
    if hook:
        hook(IOEvent("publish", out))
    check_replaceable(out, overwrite, ours)
    os.replace(assembled, out)
    fsync_dir(os.path.dirname(os.path.abspath(out)))


#: what HDF5 writes into its error messages for a full disk or quota (h5py raises them as
#: OSError or RuntimeError without an errno)
_DISK_FULL_TEXT = ("No space left on device", "errno = 28", "Disk quota exceeded", "errno = 122")


def is_disk_full(exc: BaseException | None) -> bool:
    """True for OSError(ENOSPC) and OSError(EDQUOT), for an HDF5 error caused by either (its
    message names the errno), and for an error raised while handling one of those (an HDF5
    close failing after a failed write, for instance)."""
    seen = 0
    while exc is not None and seen < 20:
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if isinstance(exc, Exception) and any(t in str(exc) for t in _DISK_FULL_TEXT):
            return True
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False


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
        write_layout(f, journal.layout, tuple(journal.meta["tile"]), done, complete=False)
        for k in np.flatnonzero(done):
            try:
                tile = journal.read_tile(int(k))
                tile.arrays()  # decodes to its checksums
            except TileError:  # removed or damaged since the scan
                f["progress/done"][k] = 0
                continue
            origin = tuple(s.start for s in journal.slices[k])
            for e in tile.entries:
                offset = origin + (0,) * (len(e["shape"]) - 3)
                f[e["name"]].id.write_direct_chunk(offset, tile.chunks[e["name"]], 0)
    except BaseException:
        f.close()
        raise
    return f
