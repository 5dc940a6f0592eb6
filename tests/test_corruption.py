"""Damaged maps: every reader returns the map's true data or raises one MapFileError.

A small complete map is damaged many ways: random single-bit flips anywhere in the file, flips
inside the stored chunks, and the attribute and dataset edits of issue 21 (each also on a copy
without ``layout_sha256``, as maps of earlier racjax are, so the semantic checks are tested on
their own). Each damaged copy is read by every reader (``map_summary``, the ``racjax info``
text, ``read_slice``, ``LookupTable.from_hdf5``, a resume of the same job); a reader that
returns data different from the intact map's without an error is a *silent acceptance*, and
their count must be 0. Any other exception than MapFileError fails the test too.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest

from racjax.cli.info import format_summary
from racjax.cli.main import main
from racjax.maps.lookup import LookupTable
from racjax.maps.mapfile import LAYOUT_SHA256, MapConflictError, MapFileError
from racjax.maps.readers import map_summary, read_slice
from racjax.maps.runner import map_workspace
from racjax.maps.spec import Axis, GridSpec

GRID = GridSpec(Axis(0.0, 0.4, 3), Axis(0.1, 0.5, 3), Axis(-0.3, 0.1, 2), num_angles=6)
#: the reads compared (every variable of the middle z plane, and of the first x plane)
SLICES = (("z", None), ("x", 0.0))
VARIABLES = (
    "best_arm_angle",
    "best_measure",
    "worst_arm_angle",
    "worst_measure",
    "reachable",
    "best_natural_frequency",
    "best_joint_angles",
)


@pytest.fixture(scope="module")
def intact(tmp_path_factory, paper):
    """(path, what every reader returns for it) of a small complete map with 6 tiles."""
    path = tmp_path_factory.mktemp("corruption") / "good.h5"
    map_workspace(paper, GRID, path, store_all=True, chunk=4, progress=False)
    return path, read_everything(path, lookup=True)


def read_everything(path: Path, lookup: bool) -> dict:
    """What the readers return for ``path`` (comparable with ==, NaN-safe)."""
    summary = map_summary(path)
    summary = {k: v for k, v in summary.items() if k not in ("path", "size_bytes")}
    summary["attrs"].pop(LAYOUT_SHA256, None)  # absent in maps of earlier racjax
    out: dict = {"summary": _plain(summary), "info": format_summary(map_summary(path))}
    out["info"] = "\n".join(out["info"].splitlines()[1:])  # the path and size line differ
    out["info"] = out["info"].rsplit("\nprecision", 1)[0]
    for axis, value in SLICES:
        s = read_slice(path, axis, value, VARIABLES)
        s.attrs.pop(LAYOUT_SHA256, None)
        out[f"slice {axis}"] = _plain(s._asdict())
    if lookup:
        table = LookupTable.from_hdf5(path)
        out["lookup"] = _plain(
            {
                n: np.asarray(getattr(table, n))
                for n in ("x", "y", "z", "best_arm_angle", "best_measure", "reachable")
            }
            | {"robot": table.robot.urdf, "tip": table.robot.tip_name}
        )
    return out


def _plain(value):
    """A comparable form: arrays as (dtype, shape, bytes) (so NaN == NaN and -0.0 != 0.0)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return (str(value.dtype), value.shape, np.ascontiguousarray(value).tobytes())
    if isinstance(value, np.generic):
        return _plain(np.asarray(value))
    if isinstance(value, float):
        return ("float", repr(value))
    return value


def verdict(path: Path, reference: dict, lookup: bool) -> str:
    """ "detected" (MapFileError), "intact" (the same data as the reference) or "SILENT"."""
    try:
        got = read_everything(path, lookup)
    except MapFileError as exc:
        assert "\n" not in str(exc) and path.name in str(exc), str(exc)
        return "detected"
    if got == {k: v for k, v in reference.items() if lookup or k != "lookup"}:
        return "intact"
    return "SILENT"


# -- damage -------------------------------------------------------------------------------------
def flip_bit(path: Path, bit: int) -> None:
    """Flip bit ``bit`` (counted from the start of the file) in place."""
    with open(path, "r+b") as fh:
        fh.seek(bit // 8)
        byte = fh.read(1)[0]
        fh.seek(bit // 8)
        fh.write(bytes([byte ^ (1 << (bit % 8))]))


def chunk_extents(path: Path) -> list[tuple[int, int]]:
    """(byte offset, size) of every stored chunk of every variable."""
    out = []
    with h5py.File(path, "r") as f:
        for name in VARIABLES + ("measure",):
            ds = f[name]
            for i in range(ds.id.get_num_chunks()):
                info = ds.id.get_chunk_info(i)
                out.append((info.byte_offset, info.size))
    return out


def random_flips(path: Path, count: int, seed: int) -> list[int]:
    """``count`` bit positions: half anywhere in the file, half inside stored chunks."""
    rng = np.random.default_rng(seed)
    nbits = path.stat().st_size * 8
    extents = chunk_extents(path)
    bits = []
    for k in range(count):
        if k % 2:
            offset, size = extents[rng.integers(len(extents))]
            bits.append(offset * 8 + int(rng.integers(size * 8)))
        else:
            bits.append(int(rng.integers(nbits)))
    return bits


def _set_attr(name, value):
    def edit(f):
        if value is None:
            del f.attrs[name]
        else:
            f.attrs[name] = value

    return edit


def _replace(name, make):
    """Replace dataset ``name`` by ``make(old values)`` with the same chunks and filters."""

    def edit(f):
        old = f[name]
        data = make(old[...])
        chunks = tuple(min(c, n) for c, n in zip(old.chunks, data.shape))
        del f[name]
        f.create_dataset(name, data=data, chunks=chunks, compression="gzip", shuffle=True)

    return edit


def _write(name, make):
    def edit(f):
        f[name][...] = make(f[name][...])

    return edit


def _job_edit(change):
    """Change the job description and recompute job_fingerprint (a consistent forgery of the
    job alone: the other attributes no longer match it)."""

    def edit(f):
        from racjax.maps.mapfile import job_fingerprint

        job = json.loads(f.attrs["job"])
        change(job)
        f.attrs["job"] = json.dumps(job, sort_keys=True)
        f.attrs["job_fingerprint"] = job_fingerprint(job)

    return edit


def _deep_json(f):
    f.attrs["job"] = "[" * 100000 + "]" * 100000


#: the attribute and dataset edits of issue 21 (items 6 and 7) and their relatives
EDITS = {
    "layout_version=99": _set_attr("layout_version", np.int64(99)),
    "layout_version='1'": _set_attr("layout_version", "1"),
    "complete='yes'": _set_attr("complete", "yes"),
    "complete=2": _set_attr("complete", np.int8(2)),
    "gravity=[NaN, 0]": _set_attr("gravity", "[NaN, 0]"),
    "gravity=[0, 0, inf]": _set_attr("gravity", "[0, 0, Infinity]"),
    "gravity not JSON": _set_attr("gravity", "[0, 0,"),
    "robot_urdf garbage": _set_attr("robot_urdf", "<robot name='x'><link name='tip'/>"),
    "robot_urdf binary": _set_attr("robot_urdf", np.frombuffer(b"\xff\xfe<robot", np.uint8)),
    "tip_frame unknown": _set_attr("tip_frame", "no_such_link"),
    "tip_frame a number": _set_attr("tip_frame", np.int64(3)),
    "job_fingerprint changed": _set_attr("job_fingerprint", "0" * 64),
    "job not JSON": _set_attr("job", "{"),
    "job deeply nested": _deep_json,
    "job a list": _set_attr("job", "[1, 2]"),
    "job forged (grid)": _job_edit(lambda job: job["grid"]["x"].update(num=4)),
    "job forged (gravity)": _job_edit(lambda job: job.update(gravity=[0.0, 0.0, -1.0])),
    "passive_joints changed": _set_attr(
        "passive_joints",
        json.dumps({"waist": {"stiffness": 1.0, "damping": 2.0, "equilibrium": 0.0}}),
    ),
    "grid changed": _set_attr("grid", json.dumps({a: {"num": 7} for a in "xyz"})),
    "precision changed": _set_attr("precision", "float32"),
    "command changed": _set_attr("command", "racjax map --something-else"),
    "created changed": _set_attr("created", "1999-01-01T00:00:00+00:00"),
    "unknown attribute": _set_attr("extra", "x"),
    "no tip_frame": _set_attr("tip_frame", None),
    "no complete": _set_attr("complete", None),
    "progress/done all 0": _write("progress/done", np.zeros_like),
    "progress/done = 3": _write("progress/done", lambda a: a + 2),
    "x all NaN": _write("x", lambda a: np.full_like(a, np.nan)),
    "x descending": _write("x", lambda a: a[::-1].copy()),
    "x shifted by 1e-6 m": _write("x", lambda a: a + 1e-6),
    "arm_angle changed": _write("arm_angle", lambda a: a + 0.1),
    "mode changed": _write("mode", lambda a: a + 1),
    "best_measure int32": _replace("best_measure", lambda a: np.zeros(a.shape, np.int32)),
    "best_measure +inf": _write("best_measure", lambda a: np.full_like(a, np.inf)),
    "best_measure positive": _write("best_measure", np.abs),
    "best_measure NaN where reachable": _write("best_measure", lambda a: np.full_like(a, np.nan)),
    "worst_arm_angle 10 rad": _write("worst_arm_angle", lambda a: a + 10.0),
    "measure -inf": _write("measure", lambda a: np.full_like(a, -np.inf)),
    "reachable=7": _write("reachable", lambda a: np.full_like(a, 7)),
    "reachable all 1": _write("reachable", np.ones_like),
    "best_arm_angle strings": _replace(
        "best_arm_angle", lambda a: np.full(a.shape, "x", dtype=h5py.string_dtype())
    ),
    "best_joint_angles one joint short": _replace("best_joint_angles", lambda a: a[..., :4]),
    "reachable removed": lambda f: f.__delitem__("reachable"),
    "extra dataset": lambda f: f.create_dataset("second_arm_angle", data=np.zeros((3, 3, 2))),
}


def edited_copy(good: Path, tmp: Path, label: str, edit, keep_digest: bool) -> Path:
    path = tmp / f"{label.replace(' ', '_').replace('/', '_')}{'' if keep_digest else '-old'}.h5"
    shutil.copy(good, path)
    with h5py.File(path, "r+") as f:
        if not keep_digest:  # as written by a racjax without layout_sha256
            del f.attrs[LAYOUT_SHA256]
        edit(f)
    return path


# -- tests --------------------------------------------------------------------------------------
@pytest.mark.parametrize("keep_digest", [True, False], ids=["with-digest", "old-map"])
def test_every_edit_of_issue_21_is_detected(intact, tmp_path, keep_digest):
    good, reference = intact
    if not keep_digest:  # the intact map without its digest reads as before
        path = edited_copy(good, tmp_path, "intact", lambda f: None, keep_digest)
        assert verdict(path, reference, lookup=True) == "intact"
    missed = {}
    for label, edit in EDITS.items():
        path = edited_copy(good, tmp_path, label, edit, keep_digest)
        result = verdict(path, reference, lookup=label.startswith("job"))
        if result != "detected":
            missed[label] = result
    # without the digest, free text (command, created) cannot be checked: documented
    allowed = {} if keep_digest else {"command changed": "SILENT", "created changed": "SILENT"}
    assert missed == allowed


def _count_flips(good: Path, reference: dict, tmp: Path, bits: list[int]) -> dict:
    counts = {"detected": 0, "intact": 0, "SILENT": 0}
    silent = []
    for bit in bits:
        path = tmp / "flipped.h5"
        shutil.copy(good, path)
        flip_bit(path, bit)
        result = verdict(path, reference, lookup=False)
        counts[result] += 1
        if result == "SILENT":
            silent.append(bit)
    counts["silent_bits"] = silent  # type: ignore[assignment]
    return counts


def test_random_bit_flips_are_never_accepted_silently(intact, tmp_path):
    """Quick tier: 50 flips (25 anywhere, 25 inside chunks)."""
    good, reference = intact
    counts = _count_flips(good, reference, tmp_path, random_flips(good, 50, seed=1))
    assert counts["SILENT"] == 0, counts
    assert counts["detected"] >= 20, counts  # the flips did damage: the test can fail


@pytest.mark.slow
def test_many_random_bit_flips_are_never_accepted_silently(intact, tmp_path):
    """Slow tier: 400 flips, the lookup table read too on every 10th."""
    good, reference = intact
    bits = random_flips(good, 400, seed=2)
    counts = _count_flips(good, reference, tmp_path, bits)
    assert counts["SILENT"] == 0, counts
    for bit in bits[::10]:
        path = tmp_path / "flipped.h5"
        shutil.copy(good, path)
        flip_bit(path, bit)
        assert verdict(path, reference, lookup=True) != "SILENT", bit


def test_every_chunk_flip_is_detected_by_info(intact, tmp_path, capsys):
    """A flip in the middle of any stored chunk (it decodes no more, or to other values that
    its zlib Adler-32 rejects): ``racjax info`` prints one line naming the file, exit 2."""
    good, _ = intact
    for k, (offset, size) in enumerate(chunk_extents(good)[::5]):
        path = tmp_path / f"chunk{k}.h5"
        shutil.copy(good, path)
        flip_bit(path, (offset + size // 2) * 8 + 3)
        assert main(["info", str(path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and path.name in err[0] and "damaged" in err[0], err


def test_resume_onto_a_damaged_complete_map_refuses_and_overwrite_repairs(intact, paper, tmp_path):
    good, reference = intact
    path = tmp_path / "m.h5"
    shutil.copy(good, path)
    offset, size = chunk_extents(good)[3]
    flip_bit(path, (offset + size // 2) * 8)
    with pytest.raises(MapConflictError, match="damaged"):
        map_workspace(paper, GRID, path, store_all=True, chunk=4, progress=False)
    assert path.read_bytes() != good.read_bytes()  # left as it was
    report = map_workspace(
        paper, GRID, path, store_all=True, chunk=4, progress=False, overwrite=True
    )
    assert "nothing to do" not in report.message
    again, before = read_everything(path, lookup=False), reference
    for key in ("slice z", "slice x"):  # the same data (its 'created' attribute is new)
        assert again[key]["fields"] == before[key]["fields"]
    assert again["summary"]["stats"] == before["summary"]["stats"]
    again = map_workspace(paper, GRID, path, store_all=True, chunk=4, progress=False)
    assert "nothing to do" in again.message


@pytest.mark.parametrize("damage", ["reachable=7", "job_fingerprint changed", "chunk"])
def test_resume_via_cli_says_damaged_and_offers_overwrite(intact, tmp_path, capsys, damage):
    good, _ = intact
    path = tmp_path / "m.h5"
    shutil.copy(good, path)
    if damage == "chunk":
        offset, size = chunk_extents(good)[8]
        flip_bit(path, (offset + size // 2) * 8 + 5)
    else:
        with h5py.File(path, "r+") as f:
            EDITS[damage](f)
    argv = ["map", "--x", "0:0.4:3", "--y", "0.1:0.5:3", "--z", "-0.3:0.1:2", "--angles", "6"]
    argv += ["--store-all", "--chunk", "4", "--quiet", "--out", str(path)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--overwrite" in err[0], err
    # a changed fingerprint reads as another job's map ("different map"), the rest as damage
    assert ("different map" if damage == "job_fingerprint changed" else "damaged") in err[0]


def test_plot_refuses_a_map_with_strings_in_best_arm_angle(intact, tmp_path, capsys):
    good, _ = intact
    path = edited_copy(good, tmp_path, "strings", EDITS["best_arm_angle strings"], True)
    assert main(["plot", str(path), "--out", str(tmp_path / "p.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "best_arm_angle" in err[0], err
    assert not (tmp_path / "p.png").exists()


@pytest.mark.parametrize("view", [[], ["--3d"]], ids=["slice", "3d"])
def test_plot_refuses_damaged_chunks_and_values(intact, tmp_path, capsys, view):
    good, _ = intact
    flipped = tmp_path / "flipped.h5"
    shutil.copy(good, flipped)
    with h5py.File(good, "r") as f:
        info = f["best_measure"].id.get_chunk_info(2)  # tile 2 holds the middle z plane too
    flip_bit(flipped, (info.byte_offset + info.size // 2) * 8 + 1)
    infinite = edited_copy(good, tmp_path, "inf", EDITS["best_measure +inf"], True)
    for path in (flipped, infinite):
        assert main(["plot", str(path), *view, "--out", str(tmp_path / "p.png")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and path.name in err[0] and "best_measure" in err[0], err
    assert not (tmp_path / "p.png").exists()


# -- non-regular files and malformed tables -----------------------------------------------------
_READ_FIFO = """
import sys
from racjax.maps.lookup import LookupTable
from racjax.maps.mapfile import MapFileError
from racjax.maps.readers import map_summary, read_slice
for read in (LookupTable.from_hdf5, LookupTable.from_npz, map_summary, read_slice):
    try:
        read(sys.argv[1])
    except MapFileError as exc:
        assert "FIFO" in str(exc), exc
    else:
        raise SystemExit(f"{read.__name__} read a FIFO")
print("refused")
"""


def test_readers_refuse_a_fifo_without_hanging(tmp_path):
    fifo = tmp_path / "pipe.h5"
    os.mkfifo(fifo)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    done = subprocess.run(
        [sys.executable, "-c", _READ_FIFO, str(fifo)],
        capture_output=True,
        text=True,
        timeout=120,  # a reader blocked on the FIFO would hang here
        env=env,
    )
    assert done.returncode == 0 and "refused" in done.stdout, done.stderr[-2000:]


def test_readers_refuse_a_device_a_folder_a_missing_or_empty_file(tmp_path):
    for read in (LookupTable.from_hdf5, LookupTable.from_npz, map_summary):
        with pytest.raises(MapFileError, match="character device"):
            read("/dev/zero")
    (tmp_path / "folder.h5").mkdir()
    (tmp_path / "empty.h5").write_bytes(b"")
    for name in ("folder.h5", "missing.h5", "empty.h5"):
        for read in (LookupTable.from_hdf5, LookupTable.from_npz, map_summary, read_slice):
            with pytest.raises(MapFileError, match=name):
                read(tmp_path / name)


@pytest.fixture(scope="module")
def table_npz(intact, tmp_path_factory):
    path = tmp_path_factory.mktemp("npz") / "table.npz"
    LookupTable.from_hdf5(intact[0]).to_npz(path)
    return path


def _npz_with(src: Path, dst: Path, **changes) -> Path:
    with np.load(src, allow_pickle=False) as npz:
        data = {k: npz[k] for k in npz.files}
    for k, v in changes.items():
        if v is None:
            del data[k]
        else:
            data[k] = v
    np.savez(dst, **data)
    return dst


NPZ_CASES = {
    "no best_measure": {"best_measure": None},
    "no version": {"version": None},
    "version a string": {"version": np.array("1")},
    "deeply nested passive_joints": {"passive_joints": np.array("[" * 100000 + "]" * 100000)},
    "surrogate in robot_urdf": {"robot_urdf": np.array("<robot name='\udcff'/>")},
    "reachable=7": {"reachable": None, "_reachable": 7},
    "best_measure int32": {"best_measure": np.zeros((3, 3, 2), np.int32)},
    "best_measure +inf": {"best_measure": np.full((3, 3, 2), np.inf)},
    "x NaN": {"x": np.array([0.0, np.nan, 0.4])},
    "x descending": {"x": np.array([0.4, 0.2, 0.0])},
    "gravity NaN": {"gravity": np.array([0.0, np.nan, -9.81])},
    "tip unknown": {"tip_frame": np.array("no_such_link")},
    "switch_threshold missing": {"switch_threshold": None},
}


@pytest.mark.parametrize("case", NPZ_CASES)
def test_npz_tables_malformed_raise_map_file_error(table_npz, tmp_path, case):
    changes = dict(NPZ_CASES[case])
    if "_reachable" in changes:
        with np.load(table_npz) as npz:
            changes = {"reachable": np.full_like(npz["reachable"], changes["_reachable"])}
    path = _npz_with(table_npz, tmp_path / "bad.npz", **changes)
    with pytest.raises(MapFileError) as info:
        LookupTable.from_npz(path)
    assert path.name in str(info.value) and "\n" not in str(info.value)


def test_npz_truncated_or_not_a_zip_raise_map_file_error(table_npz, tmp_path):
    data = table_npz.read_bytes()
    cases = {
        "truncated.npz": data[: len(data) // 2],
        "zip-header-only.npz": data[:30],
        "empty.npz": b"",
        "text.npz": b"not an archive",
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(MapFileError, match=name):
            LookupTable.from_npz(tmp_path / name)
    with zipfile.ZipFile(tmp_path / "foreign.npz", "w") as z:
        z.writestr("other.npy", b"\x93NUMPY")
    with pytest.raises(MapFileError, match=r"foreign\.npz"):
        LookupTable.from_npz(tmp_path / "foreign.npz")


def test_npz_intact_round_trip_still_reads(table_npz, intact):
    table = LookupTable.from_npz(table_npz)
    np.testing.assert_array_equal(
        np.asarray(table.best_measure), np.asarray(LookupTable.from_hdf5(intact[0]).best_measure)
    )
