"""The ``racjax map / info / plot`` commands: every bad-input path exits 2 with one line and
loses nothing (an existing output that is not racjax's included); info and plot produce their
output. Maps use the tiny grid shape of
tests/test_mapping.py (one compilation per session)."""

from __future__ import annotations

import hashlib

import h5py
import numpy as np
import pytest

from racjax.cli.main import build_parser, main

GRID = [
    "--x",
    "0:0.4:3",
    "--y",
    "0.1:0.5:3",
    "--z",
    "-0.3:0.1:2",
    "--angles",
    "6",
    "--chunk",
    "4",
    "--quiet",
]
PAPER = "src/racjax/data/paper_robot.urdf"


def _digest(path) -> str:
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


@pytest.fixture(scope="session")
def cli_map(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "map.h5"
    assert main(["map", *GRID, "--out", str(out)]) == 0
    return out


def _fails(capsys, argv, *needles) -> str:
    """Run argv: exit code 2 and a single stderr line containing every needle."""
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse errors
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("racjax: error: "), err
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


# -- map: bad input -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("option", "value", "needle"),
    [
        ("--x", "0:1", "START:STOP:NUM"),
        ("--y", "a:1:3", "numbers"),
        ("--z", "0:1:0", ">= 1"),
        ("--x", "nan:1:3", "finite"),
        ("--x", "1:0:3", "ascending"),
        ("--z", "0:0:3", "repeats"),
        ("--z", "0:1:2.5", "integer"),
        ("--angles", "0", "at least 1"),
        ("--angles", "many", "integer"),
        ("--chunk", "0", "--chunk"),
    ],
)
def test_map_refuses_bad_ranges(capsys, tmp_path, option, value, needle):
    out = tmp_path / "m.h5"
    args = ["map", *GRID, f"{option}={value}", "--out", str(out)]
    _fails(capsys, args, needle)
    assert not out.exists() and not (tmp_path / "m.h5.partial").exists()


@pytest.mark.parametrize(
    ("extra", "line"),
    [
        (
            ["--resolver", "projected-gradient", "--refine"],
            "--refine, --limits and --store-all apply to --resolver arm-angle only",
        ),
        (
            ["--resolver", "projected-gradient", "--store-all"],
            "--refine, --limits and --store-all apply to --resolver arm-angle only",
        ),
        (["--limits", "urdf"], "--limits needs --refine"),
        (
            ["--objective", "weighted"],
            "--objective weighted needs --refine or --resolver projected-gradient (the plain "
            "sweep keeps the mode-0 best)",
        ),
        (["--starts", "20000"], "--starts 20000: at most 10000 starts per tip"),
        (
            ["--x", "0:1:2000", "--y", "0:1:1000", "--z", "0:1:1000"],
            "--x/--y/--z: 2000 x 1000 x 1000 = 2e+09 tips; at most 1e+09 per map (split the "
            "workspace)",
        ),
    ],
)
def test_map_reports_the_plans_refusals_in_cli_terms(capsys, tmp_path, extra, line):
    """The job is validated once, by plan_map; the CLI reports its refusals as one line in
    its own words (OptionError), before anything is written."""
    out = tmp_path / "m.h5"
    argv = ["map", *GRID, *extra, "--out", str(out)]
    assert main(argv) == 2
    assert capsys.readouterr().err.strip().splitlines() == [f"racjax: error: {line}"]
    assert list(tmp_path.iterdir()) == []


def test_map_refuses_a_grid_out_of_reach(capsys, tmp_path):
    out = tmp_path / "far.h5"
    _fails(
        capsys,
        ["map", "--x", "2:3:4", "--y", "2:3:4", "--z", "0", "--out", str(out)],
        "no tip of the grid is within reach",
        "0.55",
    )
    assert not out.exists()


@pytest.mark.parametrize(
    ("passive", "needle"),
    [
        ("waist", "NAME=KP,KV"),
        ("waist=1", "NAME=KP,KV"),
        ("waist=a,b", "NAME=KP,KV"),
        ("waist=1,nan", "finite"),
        ("elbw=1,2", "elbw"),
        ("waist=-5,2", "stiffness"),
    ],
)
def test_map_refuses_bad_passive(capsys, tmp_path, passive, needle):
    _fails(capsys, ["map", *GRID, "--passive", passive, "--out", str(tmp_path / "m.h5")], needle)


def test_map_refuses_duplicate_passive(capsys, tmp_path):
    _fails(
        capsys,
        [
            "map",
            *GRID,
            "--passive",
            "waist=1e4,2",
            "--passive",
            "waist=2e4,2",
            "--out",
            str(tmp_path / "m.h5"),
        ],
        "twice",
    )


def test_map_refuses_bad_robot_files(capsys, tmp_path):
    out = str(tmp_path / "m.h5")
    _fails(
        capsys,
        ["map", "--robot", str(tmp_path / "none.urdf"), "--passive", "waist=1,2", "--out", out],
        "cannot read robot file",
    )
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='r'><link name='a'>")
    _fails(
        capsys,
        ["map", "--robot", str(bad), "--passive", "waist=1,2", "--out", out],
        "malformed XML",
    )
    _fails(capsys, ["map", "--robot", PAPER, "--out", out], "passive")  # URDF needs --passive
    _fails(capsys, ["map", *GRID, "--tip", "hand", "--out", out], "tip link 'hand'")


def test_map_refuses_a_robot_without_arm_angle_ik(capsys, tmp_path):
    from conftest import ARM7_URDF

    _fails(
        capsys,
        [
            "map",
            "--robot",
            str(ARM7_URDF),
            "--passive",
            "waist=3e4,2",
            "--passive",
            "tilt=5e4,3",
            "--out",
            str(tmp_path / "m.h5"),
        ],
        "no arm-angle IK",
        "--resolver projected-gradient",
    )


def test_map_refuses_a_missing_output_directory(capsys, tmp_path):
    _fails(capsys, ["map", *GRID, "--out", str(tmp_path / "no" / "m.h5")], "does not exist")


def test_map_requires_out(capsys):
    _fails(capsys, ["map", *GRID], "--out")


# -- map: existing files ------------------------------------------------------------------------
def test_existing_files_are_refused_and_kept(capsys, tmp_path, cli_map):
    digest = _digest(cli_map)
    # the same job: nothing to do, file untouched
    assert main(["map", *GRID, "--out", str(cli_map)]) == 0
    assert _digest(cli_map) == digest
    # a different job into the same file
    _fails(
        capsys,
        ["map", *GRID, "--z=-0.4:0.0:2", "--out", str(cli_map)],
        "different map",
        "grid",
        "--overwrite",
    )
    assert _digest(cli_map) == digest
    # a file that is not a map
    other = tmp_path / "notes.h5"
    other.write_text("my notes")
    _fails(capsys, ["map", *GRID, "--out", str(other)], "not a readable racjax map")
    assert other.read_text() == "my notes"
    # an HDF5 file at the journal's name (an earlier racjax's partial file: no longer read)
    partial = tmp_path / "p.h5.partial"
    with h5py.File(cli_map, "r") as src, h5py.File(partial, "w") as dst:
        dst.attrs.update(dict(src.attrs))
        dst.attrs["job"] = src.attrs["job"].replace('"num_angles": 6', '"num_angles": 7')
        dst.attrs["job_fingerprint"] = "0" * 64
    _fails(
        capsys,
        ["map", *GRID, "--out", str(tmp_path / "p.h5")],
        "regular file, not a racjax job journal",
        "--overwrite",
    )
    assert partial.exists()


def test_overwrite_replaces_a_different_map(capsys, tmp_path, cli_map):
    out = tmp_path / "o.h5"
    out.write_bytes(cli_map.read_bytes())
    assert main(["map", *GRID, "--z=-0.4:0.0:2", "--overwrite", "--out", str(out)]) == 0
    with h5py.File(out, "r") as f:
        np.testing.assert_allclose(f["z"][...], [-0.4, 0.0])
        assert f.attrs["complete"] == 1 and "--overwrite" in f.attrs["command"]


def test_negative_ranges_parse_without_equals_sign():
    args = build_parser().parse_args(
        ["map", "--x", "-0.35:0.75:23", "--z", "-0.2", "--out", "m.h5"]
    )
    assert (args.x, args.z) == ("-0.35:0.75:23", "-0.2")


def test_map_defaults_are_the_documented_workspace():
    from racjax.cli.map import grid_from_args, load_robot

    args = build_parser().parse_args(["map", "--out", "m.h5"])
    robot = load_robot(args.robot, args.passive, args.tip)
    grid = grid_from_args(robot, args)
    assert [(a.start, a.stop, a.num) for a in (grid.x, grid.y, grid.z)] == [
        (-0.35, 0.75, 23),
        (-0.55, 0.55, 23),
        (-0.55, 0.55, 23),
    ]
    assert grid.num_angles == 36 and args.robot == "paper"


def test_passive_override_changes_the_robot():
    from racjax.cli.map import load_robot

    robot = load_robot("paper", ["waist=1e4,5,0.1"], None)
    assert robot.passive_parameters() == {
        "waist": {"stiffness": 1e4, "damping": 5.0, "equilibrium": 0.1}
    }


# -- info ---------------------------------------------------------------------------------------
def test_info_summarises_a_map(capsys, cli_map):
    assert main(["info", str(cli_map)]) == 0
    text = capsys.readouterr().out
    with h5py.File(cli_map, "r") as f:
        reach = f["reachable"][...]
        best = f["best_measure"][...]
    n = int(reach.sum())
    assert "[complete]" in text and "rac_paper_arm" in text and "waist (kp 30000" in text
    assert f"reachable  {n} of 18 computed tips ({100 * n / 18:.1f} %)" in text
    assert f"{np.nanmin(best):.6g} .. {np.nanmax(best):.6g} m/N" in text
    assert "6/6 chunks (100.0 %)" in text and "18 tips x 6 = 108 evaluations" in text


def test_info_into_a_closed_pipe_exits_quietly(cli_map, monkeypatch):
    """``racjax info map.h5 | head``: the reader leaves early; exit 141, no traceback."""
    import io
    import sys

    class ClosedPipe(io.StringIO):
        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(sys, "stdout", ClosedPipe())
    assert main(["info", str(cli_map)]) == 141


def test_info_reports_an_unfinished_job(capsys, tmp_path, monkeypatch):
    from conftest import cli_hooks, stop_hooks

    out = tmp_path / "u.h5"
    cli_hooks(monkeypatch, stop_hooks(2))
    assert main(["map", *GRID, "--out", str(out)]) == 130
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "UNFINISHED" in text and "2/6 chunks" in text and "6 of 18 tips computed" in text


def test_info_refuses_missing_or_foreign_files(capsys, tmp_path):
    _fails(capsys, ["info", str(tmp_path / "none.h5")], "no such map file")
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"\x89HDF\r\n\x1a\n garbage")
    _fails(capsys, ["info", str(junk)], "junk.h5")
    with h5py.File(tmp_path / "plain.h5", "w") as f:
        f["a"] = 1
    _fails(capsys, ["info", str(tmp_path / "plain.h5")], "not a racjax map")


# -- plot ---------------------------------------------------------------------------------------
def test_plot_writes_a_png_of_the_nearest_slice(capsys, tmp_path, cli_map):
    png = tmp_path / "map.png"
    assert main(["plot", str(cli_map), "--slice", "z=-0.2", "--out", str(png)]) == 0
    out = capsys.readouterr().out
    assert "z = -0.3 m (nearest grid plane to -0.2)" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    from racjax.plotting import plot_map

    fig, data = plot_map(cli_map, "y", 0.3)
    assert data.value == 0.3 and data.fields["best_measure"].shape == (3, 2)
    assert [ax.get_xlabel() for ax in fig.axes[:2]] == ["world x (m)"] * 2  # one unit, once
    assert [ax.get_ylabel() for ax in fig.axes[:2]] == ["world z, up (m)"] * 2
    labels = [ax.get_ylabel() for ax in fig.axes[2:]]
    assert any("(m/N)" in s for s in labels) and any("(rad)" in s for s in labels)


def test_plot_draws_the_best_inside_the_limits(capsys, tmp_path, cli_map):
    """--variable best_feasible_measure: the panels of the best inside the joint limits (a
    slice that holds them), and a clear refusal for a map refined without limits."""
    from racjax.cli import plot as cli_plot
    from racjax.maps.readers import MapSlice
    from racjax.plotting import PLOT_VARIABLES, plot_slice

    assert cli_plot.PLOT_VARIABLES == PLOT_VARIABLES
    _fails(
        capsys,
        [
            "plot",
            str(cli_map),
            "--variable",
            "best_feasible_measure",
            "--out",
            str(tmp_path / "f.png"),
        ],
        "holds no best_feasible_measure",
        "joint limits",
    )
    assert not (tmp_path / "f.png").exists()
    w = np.array([[-0.02, np.nan], [-0.01, -0.03]])  # m/N; NaN: none inside the limits
    psi = np.array([[1.0, np.nan], [2.0, 3.0]])
    data = MapSlice(
        "z",
        0.0,
        0.0,
        "x",
        "y",
        np.array([0.0, 0.1]),
        np.array([0.0, 0.1]),
        {
            "best_feasible_measure": w,
            "best_feasible_arm_angle": psi,
            "reachable": np.ones((2, 2), np.uint8),
        },
        {"best_feasible_measure": "m/N", "best_feasible_arm_angle": "rad", "reachable": "1"},
        {"complete": 1, "robot_name": "paper"},
    )
    fig = plot_slice(data)
    titles = [ax.get_title() for ax in fig.axes[:2]]
    assert "inside the joint limits" in titles[0] and "inside the limits" in titles[1]
    drawn = fig.axes[0].collections[0].get_array()
    assert int(np.ma.count_masked(drawn)) == 1  # the NaN cell greyed, the others drawn


@pytest.mark.parametrize("spec", ["w=0.1", "z", "z=abc", "z=nan"])
def test_plot_refuses_bad_slices(capsys, tmp_path, cli_map, spec):
    _fails(
        capsys, ["plot", str(cli_map), "--slice", spec, "--out", str(tmp_path / "p.png")], "--slice"
    )


def test_plot_refuses_a_missing_map(capsys, tmp_path):
    _fails(
        capsys,
        ["plot", str(tmp_path / "none.h5"), "--out", str(tmp_path / "p.png")],
        "no such map file",
    )


@pytest.mark.parametrize("spec", ["z=5", "z=0.35", "x=-0.25"])
def test_plot_refuses_a_slice_outside_the_grid(capsys, tmp_path, cli_map, spec):
    """z runs -0.3..0.1 (spacing 0.4), x 0..0.4 (0.2): more than half a spacing beyond the last
    plane is refused with one line naming the grid's range; no image is written."""
    png = tmp_path / "p.png"
    line = _fails(capsys, ["plot", str(cli_map), "--slice", spec, "--out", str(png)], "outside")
    assert spec.split("=")[0] + " from" in line and not png.exists()


def test_plot_scales_and_3d_view(capsys, tmp_path, cli_map):
    for scale in ("symlog", "quantile", "linear"):
        png = tmp_path / f"{scale}.png"
        argv = ["plot", str(cli_map), "--scale", scale, "--out", str(png)]
        assert main(argv) == 0 and png.stat().st_size > 20_000
    png = tmp_path / "3d.png"
    assert main(["plot", str(cli_map), "--3d", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert "3-D view" in capsys.readouterr().out
    _fails(
        capsys,
        ["plot", str(cli_map), "--3d", "--slice", "z=0.1", "--out", str(png)],
        "--3d",
        "--stack",
    )
    _fails(capsys, ["plot", str(cli_map), "--scale", "log", "--out", str(png)], "--scale")


def test_plot_replaces_its_own_figure_and_nothing_else(capsys, tmp_path, cli_map):
    """Rerunning replaces racjax's own figure; a foreign file only with --overwrite; a link
    (its target unchanged) or a folder never; the refusal comes before the map is read; a
    format Matplotlib cannot write is refused before anything is drawn."""
    from racjax.plotting import is_racjax_figure

    png = tmp_path / "p.png"
    assert main(["plot", str(cli_map), "--out", str(png)]) == 0
    inode = png.stat().st_ino
    assert main(["plot", str(cli_map), "--3d", "--out", str(png)]) == 0  # its own: replaced
    assert is_racjax_figure(png) and png.stat().st_ino != inode
    capsys.readouterr()
    foreign = tmp_path / "figure.png"
    foreign.write_bytes(b"a user's picture")
    for extra in ([], ["--3d"]):
        _fails(
            capsys,
            ["plot", str(cli_map), *extra, "--out", str(foreign)],
            "figure.png exists and was not written by racjax",
            "--overwrite",
        )
    assert foreign.read_bytes() == b"a user's picture"
    # checked before the map is read: a missing map is not even looked at
    _fails(capsys, ["plot", str(tmp_path / "none.h5"), "--out", str(foreign)], "not written")
    assert main(["plot", str(cli_map), "--overwrite", "--out", str(foreign)]) == 0
    assert is_racjax_figure(foreign)
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    link = tmp_path / "link.png"
    link.symlink_to(victim)
    (tmp_path / "dir.png").mkdir()
    for out in (link, tmp_path / "dir.png"):
        for extra in ([], ["--overwrite"]):
            _fails(capsys, ["plot", str(cli_map), *extra, "--out", str(out)], "never replaces")
    assert victim.read_text() == "precious" and link.is_symlink()
    _fails(capsys, ["plot", str(cli_map), "--out", str(tmp_path / "p.xyz")], "format 'xyz'")
    assert not [p.name for p in tmp_path.iterdir() if "racjax-tmp" in p.name]


def test_simulate_refuses_to_replace_a_complete_map(capsys, tmp_path, cli_map):
    """A map is not a simulation result: simulate --out MAP is refused before any work (the
    map kept bitwise) unless --overwrite."""
    out = tmp_path / "m.h5"
    out.write_bytes(cli_map.read_bytes())
    digest = _digest(out)
    _fails(
        capsys,
        ["simulate", "--arm-angle", "0.5", "--duration", "0.01", "--out", str(out)],
        "m.h5 exists and was not written by racjax",
        "--overwrite",
    )
    assert _digest(out) == digest


def test_measure_norm_chooses_a_scale_for_the_data():
    import matplotlib.colors

    from racjax.cli import plot as cli_plot
    from racjax.plotting import SCALES, measure_norm

    assert cli_plot.SCALES == SCALES
    rng = np.random.default_rng(0)
    skewed = -np.concatenate([1e-4 * rng.uniform(size=900), 0.1 * rng.uniform(size=100)])
    norm, extend, words = measure_norm(skewed, "auto")
    assert isinstance(norm, matplotlib.colors.SymLogNorm) and words.startswith("symlog")
    assert norm.vmax == 0.0 and norm.vmin == skewed.min() and extend == "neither"
    # symlog gives the many small |w| a visible share of the colours, linear does not
    small = skewed[:900]
    lin = matplotlib.colors.Normalize(skewed.min(), 0.0)
    assert np.ptp(norm(small)) > 0.3 and np.ptp(lin(small)) < 0.01
    flat = -rng.uniform(0.01, 0.02, size=200)
    norm, _, words = measure_norm(flat, "auto")
    assert type(norm) is matplotlib.colors.Normalize and words == "linear"
    norm, extend, _ = measure_norm(skewed, "quantile")
    assert norm.vmin == pytest.approx(np.quantile(skewed, 0.02)) and extend == "min"
    with pytest.raises(ValueError, match="scale"):
        measure_norm(skewed, "log")


def test_an_hdf5_file_being_written_at_the_journal_name_is_left_alone(capsys, tmp_path):
    """An HDF5 file held open for writing at ``OUT.partial`` (racjax before the journal kept an
    unfinished job that way): ``map`` refuses it as a regular file that is not a journal and
    ``info`` as made by another version of racjax; neither touches it."""
    import subprocess
    import sys

    partial = tmp_path / "busy.h5.partial"
    code = (
        "import h5py, sys, time; f = h5py.File(sys.argv[1], 'w'); "
        "print('ready', flush=True); time.sleep(60)"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", code, str(partial)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "ready"
        out = str(tmp_path / "busy.h5")
        before = partial.stat()
        _fails(capsys, ["map", *GRID, "--out", out], "regular file, not a racjax job journal")
        _fails(capsys, ["info", out], "made by another version of racjax")
        after = partial.stat()
        assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
    finally:
        holder.kill()
        holder.wait()
