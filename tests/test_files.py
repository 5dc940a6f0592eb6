"""util.files: the one rule for every file racjax writes (no link followed, nothing foreign
replaced without overwrite, a final name only ever holds a whole file)."""

from __future__ import annotations

import os

import pytest

from racjax.util.files import (
    OutputRefusedError,
    atomic_output,
    check_replaceable,
    create_exclusive,
    open_no_follow,
    require_regular_file,
)


def _write(tmp, data=b"new"):
    with open(tmp, "wb") as fh:
        fh.write(data)


def test_creates_and_replaces_only_what_it_may(tmp_path):
    out = tmp_path / "fig.pdf"
    with atomic_output(out) as tmp:
        assert tmp.endswith(".pdf") and os.path.dirname(tmp) == str(tmp_path)
        _write(tmp)
    assert out.read_bytes() == b"new"
    with (
        pytest.raises(OutputRefusedError, match="not written by racjax") as info,
        atomic_output(out),
    ):
        raise AssertionError("the body must not run")
    assert info.value.fixable
    with atomic_output(out, ours=lambda p: open(p, "rb").read() == b"new") as tmp:
        _write(tmp, b"ours again")
    with atomic_output(out, overwrite=True) as tmp:
        _write(tmp, b"forced")
    assert out.read_bytes() == b"forced"
    assert sorted(os.listdir(tmp_path)) == ["fig.pdf"]


@pytest.mark.parametrize("kind", ["symlink", "dangling", "folder", "fifo"])
def test_never_replaces_links_folders_fifos_even_with_overwrite(tmp_path, kind):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious data")
    out = tmp_path / "out.h5"
    if kind == "symlink":
        out.symlink_to(victim)
    elif kind == "dangling":
        out.symlink_to(tmp_path / "nowhere")
    elif kind == "folder":
        out.mkdir()
    else:
        os.mkfifo(out)
    for overwrite in (False, True):
        with pytest.raises(OutputRefusedError) as info:
            check_replaceable(str(out), overwrite, ours=lambda p: True)
        assert not info.value.fixable and str(out) in str(info.value)
    assert victim.read_text() == "precious data"
    with pytest.raises((FileExistsError, OutputRefusedError)):
        os.close(create_exclusive(str(out)))
    if kind != "dangling":
        with pytest.raises(OutputRefusedError):
            os.close(open_no_follow(str(out)))
    if kind in ("folder", "fifo"):
        with pytest.raises(ValueError, match="not a file racjax can read"):
            require_regular_file(out)


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_interrupted_write_leaves_the_old_file_and_no_debris(tmp_path, error):
    out = tmp_path / "m.h5"
    out.write_bytes(b"old")
    with pytest.raises(error), atomic_output(out, overwrite=True) as tmp:
        _write(tmp, b"half")
        raise error()
    assert out.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["m.h5"]


def test_a_link_planted_while_writing_is_refused_not_followed(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious data")
    out = tmp_path / "out.pdf"
    with pytest.raises(OutputRefusedError), atomic_output(out, overwrite=True) as tmp:
        _write(tmp)
        out.symlink_to(victim)
    assert victim.read_text() == "precious data" and out.is_symlink()
    assert sorted(os.listdir(tmp_path)) == ["out.pdf", "victim.txt"]
