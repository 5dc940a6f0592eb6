"""What ``simulate``, ``reproduce`` and ``plot`` write, and Ctrl-C.

* every figure and HDF5 file goes to a temporary name and is renamed when complete: a Ctrl-C
  inside the writer leaves the final name as it was and no temporary file behind;
* an existing output is replaced only when racjax recognises it as its own (figure metadata,
  ``racjax_kind``), any other regular file only with ``--overwrite``, a link never, and the
  refusal comes before any computation;
* SIGINT: exit code 130 and one line, no traceback, no ``Exception ignored`` (the guard in
  :mod:`racjax.cli.main`, in-process and against the real CLI in a subprocess).

Figures and files here are tiny; the one JAX program compiled in-process is a 3-sample
simulation (the same arguments throughout: one compilation).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest
from matplotlib.figure import Figure

from racjax.cli import simulate as cli_simulate
from racjax.cli.main import INTERRUPT_MESSAGE, InterruptGuard, main
from racjax.paper import figures as paper_figures
from racjax.paper import reproduce as rp
from racjax.plotting import (
    FIGURE_MARK,
    figure_metadata,
    is_racjax_figure,
    save_figure,
)
from racjax.util.files import TMP_MARK, OutputRefusedError

cli_main = sys.modules["racjax.cli.main"]  # (the attribute racjax.cli.main is the function)

#: the smallest simulation the command takes (3 samples of 10 ms, loose tolerances)
SIM = ["simulate", "--arm-angle", "0.5", "--duration", "0.01", "--samples", "3"]
SIM += ["--rtol", "1e-4", "--atol", "1e-6"]
PRECIOUS = b"precious data\n"


def _figure() -> Figure:
    fig = Figure(figsize=(2, 1.5))
    fig.subplots().plot([0, 1, 2], [1, 0, 1])
    return fig


def _debris(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if TMP_MARK in p.name]


def _one_error_line(capsys, *needles) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("racjax: error: "), err
    for needle in needles:
        assert needle in err[0], err[0]
    return err[0]


# -- the figure mark ------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["png", "pdf", "svg", "eps", "ps"])
def test_figures_carry_the_mark_and_plain_ones_do_not(tmp_path, fmt):
    ours, plain = tmp_path / f"ours.{fmt}", tmp_path / f"plain.{fmt}"
    save_figure(_figure(), ours)
    _figure().savefig(plain)  # Matplotlib's own metadata
    assert is_racjax_figure(ours) and not is_racjax_figure(plain)
    assert FIGURE_MARK.encode() in ours.read_bytes()
    # the mark's text alone in another kind of file (or under another format's name) is not it
    fake = tmp_path / f"fake.{fmt}"
    fake.write_bytes(b"notes: " + FIGURE_MARK.encode() + b"\n")
    assert not is_racjax_figure(fake)
    assert not is_racjax_figure(tmp_path / "missing.png")
    # permissions of an ordinary new file (mkstemp alone would make it 0600)
    umask = os.umask(0o022)
    os.umask(umask)
    assert ours.stat().st_mode & 0o777 == 0o666 & ~umask


def test_unmarked_formats_are_refused_on_rerun_without_overwrite(tmp_path):
    jpg = tmp_path / "f.jpg"
    assert figure_metadata("jpg") == {}
    save_figure(_figure(), jpg)
    with pytest.raises(OutputRefusedError, match="not written by racjax"):
        save_figure(_figure(), jpg)
    save_figure(_figure(), jpg, overwrite=True)


def test_save_figure_replaces_its_own_but_no_foreign_file_or_link(tmp_path):
    out = tmp_path / "f.png"
    save_figure(_figure(), out)
    first = out.stat().st_ino
    save_figure(_figure(), out)  # its own earlier figure: replaced without overwrite
    assert out.stat().st_ino != first and is_racjax_figure(out)
    foreign = tmp_path / "thesis.png"
    foreign.write_bytes(PRECIOUS)
    with pytest.raises(OutputRefusedError, match="not written by racjax"):
        save_figure(_figure(), foreign)
    assert foreign.read_bytes() == PRECIOUS
    save_figure(_figure(), foreign, overwrite=True)  # told to
    assert is_racjax_figure(foreign)
    victim = tmp_path / "victim.txt"
    victim.write_bytes(PRECIOUS)
    link = tmp_path / "link.png"
    link.symlink_to(victim)
    (tmp_path / "folder.png").mkdir()
    for path in (link, tmp_path / "folder.png"):
        for overwrite in (False, True):
            with pytest.raises(OutputRefusedError, match="never replaces"):
                save_figure(_figure(), path, overwrite=overwrite)
    assert victim.read_bytes() == PRECIOUS and link.is_symlink()
    assert _debris(tmp_path) == []


def test_an_interrupt_inside_savefig_leaves_no_partial_figure(tmp_path, monkeypatch):
    """Half a figure written, then Ctrl-C: the final name keeps what it had (nothing, or the
    earlier figure) and no temporary file stays."""
    out = tmp_path / "fig10_stability_margin.pdf"

    def half_then_interrupt(self, fh, **kwargs):  # save_figure passes an open file
        fh.write(b"%PDF-1.4\n" + b"0" * 483)  # 492 bytes, no %%EOF
        fh.flush()
        raise KeyboardInterrupt

    original = Figure.savefig
    monkeypatch.setattr(Figure, "savefig", half_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        save_figure(_figure(), out)
    assert not out.exists() and _debris(tmp_path) == []
    monkeypatch.setattr(Figure, "savefig", original)
    save_figure(_figure(), out)
    before = out.read_bytes()
    monkeypatch.setattr(Figure, "savefig", half_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        save_figure(_figure(), out)
    assert out.read_bytes() == before and _debris(tmp_path) == []


# -- simulate's HDF5 ------------------------------------------------------------------------
def _fake_sim(stats) -> SimpleNamespace:
    t = np.linspace(0.0, 0.01, 3)
    return SimpleNamespace(
        t=t, q=np.zeros((3, 5)), qd=np.zeros((3, 5)), tip_error=np.ones((3, 3)), stats=stats
    )


class _Interrupting(dict):
    def items(self):  # after every dataset is written
        raise KeyboardInterrupt


def test_write_h5_marks_its_file_and_an_interrupt_leaves_the_old_one(tmp_path, paper):
    out = tmp_path / "sim.h5"
    cli_simulate.write_h5(str(out), _fake_sim({"num_steps": 13}), paper, {"robot": "x"})
    assert cli_simulate.is_simulation_file(str(out))
    with h5py.File(out, "r") as f:
        assert f.attrs["racjax_kind"] == "simulation" and f.attrs["solver_num_steps"] == 13
    inode = out.stat().st_ino
    cli_simulate.write_h5(str(out), _fake_sim({"num_steps": 14}), paper, {"robot": "x"})
    assert out.stat().st_ino != inode  # its own earlier file: replaced without overwrite
    before = out.read_bytes()
    with pytest.raises(KeyboardInterrupt):
        cli_simulate.write_h5(str(out), _fake_sim(_Interrupting()), paper, {"robot": "y"})
    assert out.read_bytes() == before and _debris(tmp_path) == []
    # another HDF5 file (a map, say) is not a simulation
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["racjax_kind"] = "map"
    assert not cli_simulate.is_simulation_file(str(other))
    (tmp_path / "text.h5").write_bytes(PRECIOUS)
    assert not cli_simulate.is_simulation_file(str(tmp_path / "text.h5"))
    for path in (other, tmp_path / "text.h5"):
        with pytest.raises(OutputRefusedError, match="not written by racjax"):
            cli_simulate.write_h5(str(path), _fake_sim({}), paper, {})
        cli_simulate.write_h5(str(path), _fake_sim({}), paper, {}, overwrite=True)
        assert cli_simulate.is_simulation_file(str(path))


def _timed_main(argv) -> tuple[int, float]:
    start = time.perf_counter()
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    return rc, time.perf_counter() - start


def test_simulate_refuses_before_any_work(tmp_path, capsys):
    """A link (target unchanged, --overwrite or not), a foreign file, an HDF5 file of another
    kind, a folder, a missing folder: one line, exit 2, in well under a compilation's time."""
    victim = tmp_path / "victim.txt"
    victim.write_bytes(PRECIOUS)
    (tmp_path / "link.h5").symlink_to(victim)
    (tmp_path / "notes.h5").write_bytes(PRECIOUS)
    with h5py.File(tmp_path / "kind.h5", "w") as f:
        f.attrs["racjax_kind"] = "map"
    (tmp_path / "dir.h5").mkdir()
    for name, extra, needles in (
        ("link.h5", [], ("symbolic link", "never replaces")),
        ("link.h5", ["--overwrite"], ("symbolic link",)),
        ("notes.h5", [], ("not written by racjax", "--overwrite")),
        ("kind.h5", [], ("not written by racjax", "--overwrite")),
        ("dir.h5", ["--overwrite"], ("folder",)),
        ("no/such.h5", [], ("does not exist",)),
    ):
        rc, seconds = _timed_main([*SIM, *extra, "--out", str(tmp_path / name)])
        assert rc == 2 and seconds < 2.0, (name, seconds)
        _one_error_line(capsys, *needles)
    assert victim.read_bytes() == PRECIOUS
    assert (tmp_path / "notes.h5").read_bytes() == PRECIOUS
    # the PNG of --plot is checked first too
    (tmp_path / "s.png").write_bytes(PRECIOUS)
    rc, seconds = _timed_main([*SIM, "--plot", "--out", str(tmp_path / "s.h5")])
    assert rc == 2 and seconds < 2.0
    _one_error_line(capsys, "s.png", "not written by racjax")
    assert not (tmp_path / "s.h5").exists()
    assert _debris(tmp_path) == []


@pytest.mark.slow
def test_simulate_replaces_its_own_output_and_overwrites_only_when_told(tmp_path, capsys):
    out = tmp_path / "sim.h5"
    assert main([*SIM, "--plot", "--out", str(out)]) == 0
    png = tmp_path / "sim.png"
    assert is_racjax_figure(png) and cli_simulate.is_simulation_file(str(out))
    inodes = out.stat().st_ino, png.stat().st_ino
    assert main([*SIM, "--plot", "--out", str(out)]) == 0  # its own: replaced silently
    assert (out.stat().st_ino, png.stat().st_ino) != inodes
    foreign = tmp_path / "foreign.h5"
    foreign.write_bytes(PRECIOUS)
    assert main([*SIM, "--overwrite", "--out", str(foreign)]) == 0
    assert cli_simulate.is_simulation_file(str(foreign))
    capsys.readouterr()
    assert _debris(tmp_path) == []


# -- reproduce --------------------------------------------------------------------------------
def test_reproduce_refuses_foreign_outputs_before_computing(tmp_path, capsys):
    names = paper_figures.figure_names(("png",), long_run=False)
    assert names[0] == "fig3_measure.png" and len(names) == 8
    (tmp_path / "fig5_elbow_circle.png").write_bytes(PRECIOUS)
    rc, seconds = _timed_main(
        ["reproduce", "--quick", "--quiet", "--format", "png", "--out", str(tmp_path)]
    )
    assert rc == 2 and seconds < 2.0
    _one_error_line(capsys, "fig5_elbow_circle.png", "not written by racjax", "--overwrite")
    (tmp_path / "fig5_elbow_circle.png").unlink()
    victim = tmp_path / "victim.txt"
    victim.write_bytes(PRECIOUS)
    (tmp_path / "summary.md").symlink_to(victim)
    rc, seconds = _timed_main(
        ["reproduce", "--quick", "--quiet", "--overwrite", "--out", str(tmp_path)]
    )
    assert rc == 2 and seconds < 2.0
    _one_error_line(capsys, "summary.md", "symbolic link")
    assert victim.read_bytes() == PRECIOUS
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.md", "victim.txt"]


def test_reproduce_summaries_are_recognised(tmp_path):
    json_path, md_path = tmp_path / "summary.json", tmp_path / "summary.md"
    json_path.write_text(rp.SUMMARY_JSON_HEAD + '  "x": 1\n}\n')
    md_path.write_text(rp.SUMMARY_MD_HEAD + "# summary\n")
    assert rp.is_racjax_summary(json_path) and rp.is_racjax_summary(md_path)
    json_path.write_text('{\n  "x": 1\n}\n')
    md_path.write_text("# my own summary\n")
    assert not rp.is_racjax_summary(json_path) and not rp.is_racjax_summary(md_path)


# -- Ctrl-C, in-process -------------------------------------------------------------------------
def _fake_command(monkeypatch, body):
    """``racjax fake``: a command whose run is ``body(args)``."""

    def build_parser():
        parser = cli_main._Parser(prog="racjax")
        sub = parser.add_subparsers(dest="command", parser_class=cli_main._Parser)
        sub.add_parser("fake").set_defaults(func=body)
        return parser

    monkeypatch.setattr(cli_main, "build_parser", build_parser)


def test_sigint_in_a_command_exits_130_with_one_line(monkeypatch, capsys):
    before = signal.getsignal(signal.SIGINT)
    hook = sys.unraisablehook

    def body(args):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)  # not reached
        return 0

    _fake_command(monkeypatch, body)
    start = time.perf_counter()
    assert main(["fake"]) == 130
    assert time.perf_counter() - start < 2
    assert capsys.readouterr().err == f"racjax: {INTERRUPT_MESSAGE}\n"
    assert signal.getsignal(signal.SIGINT) is before and sys.unraisablehook is hook


def test_an_interrupt_swallowed_by_a_finaliser_is_raised_again(monkeypatch, capsys):
    """KeyboardInterrupt inside __del__ (or a gc callback such as JAX's): Python prints
    'Exception ignored' and carries on; the guard delivers it again where the command runs."""

    class Finaliser:
        def __del__(self):
            raise KeyboardInterrupt

    reached = []

    def body(args):
        Finaliser()  # dropped at once: its __del__ raises
        for _ in range(200):
            time.sleep(0.01)
        reached.append(True)
        return 0

    _fake_command(monkeypatch, body)
    assert main(["fake"]) == 130 and not reached
    assert capsys.readouterr().err == f"racjax: {INTERRUPT_MESSAGE}\n"


def test_an_interrupt_converted_to_an_error_still_reports_the_interrupt(monkeypatch, capsys):
    from racjax.cli.main import CliError

    def body(args):
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
        except KeyboardInterrupt:
            raise CliError("a library's error for the interrupt") from None

    _fake_command(monkeypatch, body)
    assert main(["fake"]) == 130
    assert capsys.readouterr().err == f"racjax: {INTERRUPT_MESSAGE}\n"


def test_the_guard_is_inert_outside_the_main_thread():
    box = []
    thread = threading.Thread(target=lambda: box.append(InterruptGuard()))
    thread.start()
    thread.join()
    assert not box[0].active
    box[0].close()


# -- Ctrl-C against the real command line --------------------------------------------------
def _interrupt_simulate(
    tmp_path: Path, delay: float, tag: str, arm_angle: str = "0.5"
) -> tuple[int, str, Path]:
    """Start ``racjax simulate`` (its first spinner line shows that the command runs: after
    the imports, which the command cannot guard), send SIGINT ``delay`` s after that line;
    (exit code, stderr, output path)."""
    out = tmp_path / f"{tag}.h5"
    argv = [sys.executable, "-m", "racjax", *SIM[:1], "--arm-angle", arm_angle, *SIM[3:]]
    argv += ["--plot", "--out", str(out)]
    # compiling, not loading from the test run's compilation cache: the delays are calibrated to
    # a run that compiles (about 8 s)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path), RACJAX_JAX_CACHE="off")
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    assert proc.stderr is not None
    first = proc.stderr.readline()  # "best arm angle on the elbow circle ..." or "simulating"
    assert first, "the command ended before it started"
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    _, err_text = proc.communicate(timeout=120)
    return proc.returncode, (first + err_text).decode(), out


def _check_interrupted(rc: int, err: str, out: Path) -> None:
    assert "Traceback" not in err and "Exception ignored" not in err, err
    lines = err.strip().splitlines()
    if rc == 0:  # the signal came after the command had finished: complete outputs
        assert cli_simulate.is_simulation_file(str(out)), err
        return
    assert rc == 130, (rc, err)
    assert lines[-1] == f"racjax: {INTERRUPT_MESSAGE}", err
    assert sum(line.startswith("racjax:") for line in lines) == 1, err
    # nothing partial under the final names: absent or complete
    assert not out.exists() or cli_simulate.is_simulation_file(str(out))
    png = out.with_suffix(".png")
    assert not png.exists() or is_racjax_figure(png)
    assert _debris(out.parent) == []


def test_sigint_to_the_simulate_command(tmp_path):
    """One SIGINT half a second into the search for the best arm angle: exit 130 and the one
    line."""
    rc, err, out = _interrupt_simulate(tmp_path, 0.5, "a", "best")
    assert rc == 130, err
    _check_interrupted(rc, err, out)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(4))
def test_sigint_at_random_moments_of_the_simulate_command(tmp_path, seed):
    """4 x 10 SIGINTs at random moments of the command's work (from the spinner's first line
    to about its end, the writing included; about 8 s a run): every one exits 130 with the one
    line, or, when it came after the command had finished, 0 with complete outputs."""
    rng = random.Random(seed)
    codes = []
    for k in range(10):
        rc, err, out = _interrupt_simulate(tmp_path, rng.uniform(0.0, 6.0), f"r{k}")
        _check_interrupted(rc, err, out)
        codes.append(rc)
    assert codes.count(130) >= 7, codes


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.5, 5.0, 15.0])
def test_sigint_to_the_reproduce_command(tmp_path, delay):
    """``racjax reproduce --quick`` interrupted at a few moments of its analysis: 130, the one
    line, and every file under an output name complete (or absent)."""
    # compiling (as _interrupt_simulate): the delays are moments of a run that compiles
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path), RACJAX_JAX_CACHE="off")
    argv = [sys.executable, "-m", "racjax", "reproduce", "--quick", "--out", str(tmp_path)]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    assert proc.stderr is not None
    first = proc.stderr.readline()  # the spinner's "reproduce ...": the command runs
    assert first
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    _, err_bytes = proc.communicate(timeout=300)
    err = (first + err_bytes).decode()
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert proc.returncode in (0, 130), err
    if proc.returncode == 130:
        assert err.strip().splitlines()[-1] == f"racjax: {INTERRUPT_MESSAGE}", err
    for path in tmp_path.iterdir():
        assert TMP_MARK not in path.name
        if path.name.startswith("summary."):
            assert rp.is_racjax_summary(path)
        else:
            assert is_racjax_figure(path), path.name
