"""Every map reader (``racjax info``, ``racjax plot``, map_summary, read_slice, open_map) on
damaged and foreign files: one line naming the file, exit 2 in the CLI, never a traceback."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from racjax.cli.main import main
from racjax.maps.mapfile import MapFileError
from racjax.maps.readers import map_summary, open_map, read_slice
from racjax.maps.runner import map_workspace
from racjax.maps.spec import Axis, GridSpec

GRID = GridSpec(Axis(0.0, 0.4, 3), Axis(0.1, 0.5, 3), Axis(-0.3, 0.1, 2), num_angles=6)


@pytest.fixture(scope="module")
def good(tmp_path_factory, paper):
    out = tmp_path_factory.mktemp("readers") / "good.h5"
    map_workspace(paper, GRID, out, store_all=True, chunk=4, progress=False)
    return out


def _flip_chunk(path: Path, name: str) -> None:
    with h5py.File(path, "r") as f:
        info = f[name].id.get_chunk_info(1)
    with open(path, "r+b") as fh:
        fh.seek(info.byte_offset + info.size // 2)
        byte = fh.read(1)
        fh.seek(-1, os.SEEK_CUR)
        fh.write(bytes([byte[0] ^ 0xFF]))


def _set_attr(path: Path, name: str, value) -> None:
    with h5py.File(path, "r+") as f:
        if value is None:
            del f.attrs[name]
        else:
            f.attrs[name] = value


def _damaged(kind: str, good: Path, tmp: Path) -> Path:
    path = tmp / f"{kind}.h5"
    if kind == "random":
        path.write_bytes(np.random.default_rng(0).bytes(5000))
    elif kind == "hdf5-header-only":
        path.write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(100))
    elif kind == "foreign":
        with h5py.File(path, "w") as f:
            f["best_measure"] = np.zeros(3)
            f.attrs["job_fingerprint"] = "x"
    elif kind == "empty":
        path.write_bytes(b"")
    else:
        shutil.copy(good, path)
        if kind == "truncated":
            with open(path, "r+b") as fh:
                fh.truncate(path.stat().st_size // 2)
        elif kind == "corrupted-chunk":
            _flip_chunk(path, "best_measure")
        elif kind == "corrupted-measure":
            _flip_chunk(path, "measure")
        elif kind == "bad-grid":
            _set_attr(path, "grid", "{not json")
        elif kind == "grid-mismatch":
            _set_attr(path, "grid", json.dumps({a: {"num": 7} for a in "xyz"}))
        elif kind == "bad-passive":
            _set_attr(path, "passive_joints", json.dumps({"waist": 3}))
        elif kind == "no-grid":
            _set_attr(path, "grid", None)
        elif kind == "no-variable":
            with h5py.File(path, "r+") as f:
                del f["reachable"]
        elif kind == "bad-tile-shape":
            with h5py.File(path, "r+") as f:
                f["progress/done"].attrs["tile_shape"] = np.array([0, 1], np.int64)
    return path


KINDS = [
    "random",
    "hdf5-header-only",
    "foreign",
    "empty",
    "truncated",
    "corrupted-chunk",
    "corrupted-measure",
    "bad-grid",
    "grid-mismatch",
    "bad-passive",
    "no-grid",
    "no-variable",
    "bad-tile-shape",
]


@pytest.mark.parametrize("kind", KINDS)
def test_info_is_one_line_on_damaged_and_foreign_files(good, tmp_path, capsys, kind):
    path = _damaged(kind, good, tmp_path)
    assert main(["info", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("racjax: error: ") and path.name in err[0], err


@pytest.mark.parametrize("kind", ["random", "truncated", "corrupted-chunk", "bad-grid"])
def test_library_readers_raise_one_map_file_error(good, tmp_path, kind):
    path = _damaged(kind, good, tmp_path)
    for read in (map_summary, lambda p: read_slice(p, "z", None, ("best_measure",))):
        with pytest.raises(MapFileError) as info:
            read(path)
        assert "\n" not in str(info.value) and path.name in str(info.value)
    if kind != "corrupted-chunk":  # open_map reads only the small datasets
        with pytest.raises(MapFileError):
            open_map(path).close()
    assert main(["plot", str(path), "--out", str(tmp_path / "p.png")]) == 2


def test_non_regular_files_are_refused_without_blocking(tmp_path, capsys):
    fifo = tmp_path / "pipe.h5"
    os.mkfifo(fifo)
    assert main(["info", str(fifo)]) == 2
    assert "not a regular file" in capsys.readouterr().err
    assert main(["info", "/dev/zero"]) == 2
    assert "not a regular file" in capsys.readouterr().err


def test_damaged_journals_are_read_or_refused(good, paper, tmp_path, capsys):
    """An unfinished job (journal): a damaged tile is left out of the view, an unreadable
    job.json is one line, and the job itself still resumes."""
    from conftest import stop_hooks

    out = tmp_path / "u.h5"
    with pytest.raises(KeyboardInterrupt):
        map_workspace(
            paper, GRID, out, store_all=True, chunk=4, progress=False, hooks=stop_hooks(3)
        )
    partial = Path(str(out) + ".partial")
    tile = partial / "tiles" / "00000001.tile"
    tile.write_bytes(tile.read_bytes()[:-10])
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "UNFINISHED" in text and "2/6 chunks" in text
    s = read_slice(out, "z", -0.3, ("best_measure", "reachable"))
    assert s.fields["best_measure"].shape == (3, 3)
    (partial / "job.json").write_text("{")
    assert main(["info", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "job journal" in err[0]


def test_a_map_file_at_the_journal_name_is_another_versions(good, tmp_path, capsys):
    """A complete, intact map copied to ``OUT.partial`` (as racjax before the journal kept an
    unfinished job: one HDF5 file) is not read: every reader says it was made by another
    version of racjax, named or found as the unfinished job of ``OUT``."""
    out = tmp_path / "old.h5"
    partial = tmp_path / "old.h5.partial"
    shutil.copyfile(good, partial)
    for path in (out, partial):
        for read in (open_map, map_summary, lambda p: read_slice(p, "z")):
            with pytest.raises(MapFileError, match="made by another version of racjax"):
                read(path)
        assert main(["info", str(path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "made by another version of racjax" in err[0], err
    assert partial.read_bytes() == good.read_bytes()


def test_maps_and_journals_of_another_layout_are_named_so(good, paper, tmp_path, capsys):
    """A map of another layout version, a journal of another journal version: every reader
    says they were made by another version of racjax (one line, nothing changed)."""
    from conftest import stop_hooks

    other = tmp_path / "v2.h5"
    shutil.copyfile(good, other)
    _set_attr(other, "layout_version", np.int64(2))
    with pytest.raises(MapFileError, match=r"made by another version of racjax .*layout version 2"):
        open_map(other)
    out = tmp_path / "j.h5"
    with pytest.raises(KeyboardInterrupt):
        map_workspace(
            paper, GRID, out, store_all=True, chunk=4, progress=False, hooks=stop_hooks(2)
        )
    job = Path(str(out) + ".partial") / "job.json"
    meta = json.loads(job.read_text())
    job.write_text(json.dumps({**meta, "journal_version": 7}))
    for path in (other, out):
        assert main(["info", str(path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "made by another version of racjax" in err[0], err
    assert json.loads(job.read_text())["journal_version"] == 7


def test_each_job_gets_the_variables_docs_maps_md_lists(paper, tmp_path):
    """The (x, y, z) variables of each kind of job, in file order, as plan_map lays them out
    from mapfile's one declaration (ChunkSummary's fields): the seven of every arm-angle map,
    --refine's three, --limits' three, a general arm's best_branch; EXTRA_VARIABLES (what a
    reader accepts beyond the base layout) are exactly the optional ones."""
    from racjax.maps.job import plan_map
    from racjax.maps.mapfile import EXTRA_VARIABLES, job_variables

    base = [
        "best_arm_angle",
        "best_measure",
        "worst_arm_angle",
        "worst_measure",
        "best_joint_angles",
        "best_natural_frequency",
        "reachable",
    ]
    refined = ["second_arm_angle", "second_measure", "ambiguous"]
    feasible = ["best_within_limits", "best_feasible_arm_angle", "best_feasible_measure"]
    out = tmp_path / "m.h5"

    def variables(**kw):
        return list(plan_map(paper, GRID, out, **kw).layout.variables)

    assert variables() == base
    assert variables(store_all=True) == ["measure", *base]
    assert variables(refine=True) == [*base, *refined]
    assert variables(refine=True, limits="human") == [*base, *refined, *feasible]
    job = plan_map(paper, GRID, out, refine=True, limits="human").description
    general = dict(job, general_arm={"route": "general"})
    assert list(job_variables(general, False)) == [*base, *refined, *feasible, "best_branch"]
    assert list(EXTRA_VARIABLES) == [*refined, *feasible, "best_branch"]
    layout = plan_map(paper, GRID, out, refine=True, limits="human").layout.variables
    flags = sorted(n for n, v in layout.items() if v["dtype"] == "uint8")
    assert flags == ["reachable"] and all(v["dims"][:3] == list("xyz") for v in layout.values())
    projected = plan_map(paper, GRID, out, resolver="projected-gradient").layout.variables
    assert list(projected) == [
        "best_measure",
        "best_joint_angles",
        "best_natural_frequency",
        "reachable",
        "converged",
        "tip_residual",
        "projected_gradient_norm",
    ]
    assert sorted(n for n, v in projected.items() if v["dtype"] == "uint8") == [
        "converged",
        "reachable",
    ]
