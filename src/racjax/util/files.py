"""Writing files safely: never through a symbolic link, never over a file racjax did not make.

Every file racjax writes for a user (maps, figures, simulation results) follows one rule:

* nothing at the path: it is created;
* a regular file that racjax made (``ours(path)`` is true, e.g. a figure carrying racjax's
  marker, a map of the same job): it may be replaced;
* a regular file of anyone else: replaced only when the caller says ``overwrite=True`` (the
  CLI's ``--overwrite``);
* anything else (a symbolic link, a folder, a FIFO, a device): refused, ``overwrite`` or not. A
  link is never followed and never replaced: racjax does not decide what its target means.

The content goes to a temporary file in the same folder (created exclusively, so an existing
name is never opened), is fsynced, and is renamed onto the final name only when complete; an
exception or Ctrl-C on the way removes the temporary file, so a final name only ever holds a
whole file (:func:`atomic_output`). Files that racjax keeps for itself (a job's lock and
journal) use :func:`create_exclusive` and :func:`open_no_follow` for the same guarantees.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Callable, Iterator

#: the suffix of atomic_output's temporary files (``.NAME.XXXXXXXX.racjax-tmp.EXT``)
TMP_MARK = ".racjax-tmp"


class OutputRefusedError(FileExistsError):
    """An existing path that racjax will not replace (the message names it and says why).

    ``subject`` is the reason without advice; ``fixable`` is False where ``overwrite`` would
    not help either (a link, a folder, a FIFO or device)."""

    def __init__(self, subject: str, fixable: bool):
        advice = "pass overwrite=True to replace it, or " if fixable else ""
        super().__init__(f"{subject}; {advice}choose another output")
        self.subject, self.fixable = subject, fixable


def kind_of(mode: int) -> str:
    """'a regular file', 'a symbolic link', 'a folder', 'a FIFO', ... for an ``st_mode``."""
    for test, name in (
        (stat.S_ISREG, "a regular file"),
        (stat.S_ISLNK, "a symbolic link"),
        (stat.S_ISDIR, "a folder"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def check_replaceable(
    path: str, overwrite: bool = False, ours: Callable[[str], bool] | None = None
) -> None:
    """Raise :class:`OutputRefusedError` unless racjax may write a new file at ``path`` (the
    module docstring's rule). Nothing is opened but a regular file that ``ours`` reads."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if not stat.S_ISREG(st.st_mode):
        raise OutputRefusedError(
            f"{path} exists and is {kind_of(st.st_mode)}, which racjax never replaces", False
        )
    if overwrite or (ours is not None and ours(path)):
        return
    raise OutputRefusedError(f"{path} exists and was not written by racjax", True)


def current_umask() -> int:
    """The process's file-mode creation mask (read from /proc on Linux; elsewhere set and
    restored at once)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def fsync_dir(path: str) -> None:
    """fsync a folder (makes a rename or a new entry in it durable)."""
    fd = os.open(path or ".", os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_output(
    path: str | os.PathLike,
    overwrite: bool = False,
    ours: Callable[[str], bool] | None = None,
) -> Iterator[str]:
    """``with atomic_output("fig.pdf") as tmp: savefig(tmp)``: write a file all or nothing.

    Checks ``path`` first (:func:`check_replaceable`: refused before any work is written),
    yields the name of a new, empty temporary file in the same folder with the same extension
    (so writers that infer the format from the name still do), and on a normal exit fsyncs it,
    checks ``path`` again and renames the temporary file onto it (atomic on POSIX; a link at
    ``path`` is never followed). Any exception, KeyboardInterrupt included, removes the
    temporary file and leaves ``path`` as it was.
    """
    path = os.fspath(path)
    check_replaceable(path, overwrite, ours)
    folder, name = os.path.split(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(
        prefix=f".{name}.", suffix=TMP_MARK + os.path.splitext(name)[1], dir=folder
    )
    try:  # mkstemp makes the file private (0600); an output gets the usual 0666 & ~umask
        os.fchmod(fd, 0o666 & ~current_umask())
    finally:
        os.close(fd)
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY | os.O_NOFOLLOW)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        check_replaceable(path, overwrite, ours)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    fsync_dir(folder)


def create_exclusive(path: str, flags: int = os.O_WRONLY, mode: int = 0o644) -> int:
    """Create ``path`` and open it (a file descriptor); FileExistsError if any entry, a
    dangling link included, has that name (``O_CREAT | O_EXCL``: nothing existing is opened)."""
    return os.open(path, flags | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, mode)


def open_no_follow(path: str, flags: int = os.O_RDONLY) -> int:
    """Open an existing regular file without following a link (a file descriptor);
    :class:`OutputRefusedError` if ``path`` is a link or not a regular file (a FIFO is refused
    before it could block the open)."""
    st = os.lstat(path)
    if not stat.S_ISREG(st.st_mode):
        raise OutputRefusedError(
            f"{path} is {kind_of(st.st_mode)}, which racjax does not open", False
        )
    fd = os.open(path, flags | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK)
    if not stat.S_ISREG(os.fstat(fd).st_mode):  # swapped since the lstat
        os.close(fd)
        raise OutputRefusedError(f"{path} is not a regular file; racjax does not open it", False)
    return fd


def require_regular_file(path: str | os.PathLike) -> str:
    """``path`` (as str) if it names a regular file, following links (reading through a link
    is harmless); FileNotFoundError if nothing is there, ValueError naming what it is
    otherwise (a FIFO or device is refused before an open could block or read forever)."""
    path = os.fspath(path)
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{path} is {kind_of(st.st_mode)}, not a file racjax can read")
    return path
