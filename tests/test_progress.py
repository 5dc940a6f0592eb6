"""racjax.util.progress: the compiling phase, an honest rate (from the first update on, or the
wall time and said so), the spinner.

Clock and compile time are injected (no timing of real work): the rate is checked against the
numbers it must be computed from."""

from __future__ import annotations

import io

import jax
import jax.numpy as jnp
import pytest

from racjax.util import progress as pg


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


@pytest.fixture
def clock(monkeypatch):
    c = Clock()
    monkeypatch.setattr(pg.time, "perf_counter", c)
    return c


def test_the_rate_counts_from_the_first_update(clock):
    """The first update's time holds the compilation (not separable from its evaluation): the
    rate is the later units over the time since it, and the line says compile excluded."""
    out = io.StringIO()
    bar = pg.Progress(400, "job", "tip", stream=out, tty=False)
    assert out.getvalue().splitlines() == ["job: compiling (400 tip to do)"]
    pg._on_event("/jax/core/compile/backend_compile_duration", 5.0)  # 5 s of compilation
    clock.now += 7.0
    bar.update(100)  # the first chunk: compilation and work, 7 s
    first = out.getvalue().splitlines()[-1]
    assert "100/400 tip" in first and "compile 5.0 s" in first
    assert "tip/s" not in first  # no rate from the first chunk alone
    clock.now += 2.0
    bar.update(300)
    bar.close()
    assert bar.rate == pytest.approx(300 / 2.0) and not bar.rate_includes_compilation
    assert bar.compile_time == pytest.approx(5.0) and bar.elapsed == pytest.approx(9.0)
    last = out.getvalue().splitlines()[-1]
    assert "100 % 400/400 tip" in last and "150 tip/s (compile excluded)" in last
    bar.close()  # idempotent: no second final line
    assert out.getvalue().count("400/400") == 1


def test_reported_compile_time_overlapping_the_work_does_not_inflate_the_rate(clock):
    """JAX's compile seconds can overlap evaluation (the host compiles while the device
    works): reported compilation is never subtracted, so 1 s of work called 0.999 s of
    compiling still gives the rate of 1 s."""
    out = io.StringIO()
    bar = pg.Progress(30, "map", "eval", stream=out, tty=False)
    clock.now += 3.0
    bar.update(10)
    pg._on_event("/jax/core/compile/backend_compile_duration", 0.999)
    clock.now += 1.0
    bar.update(20)
    bar.close()
    assert bar.rate == pytest.approx(20 / 1.0)
    assert "20 eval/s (compile excluded)" in out.getvalue().splitlines()[-1]


def test_work_in_one_update_has_the_wall_time_rate_and_says_so(clock):
    out = io.StringIO()
    bar = pg.Progress(50, "map", "eval", stream=out, tty=False)
    pg._on_event("/jax/core/compile/backend_compile_duration", 1.5)
    clock.now += 2.0
    bar.update(50)
    bar.close()
    assert bar.rate == pytest.approx(50 / 2.0) and bar.rate_includes_compilation
    last = out.getvalue().splitlines()[-1]
    assert "50/50 eval" in last and "25 eval/s (rate includes compilation)" in last


def test_resumed_units_count_in_the_bar_not_in_the_rate(clock):
    out = io.StringIO()
    bar = pg.Progress(1000, "map", "eval", stream=out, tty=False, initial=600)
    assert "compiling (400 eval to do)" in out.getvalue()
    clock.now += 4.0
    bar.update(100)
    clock.now += 3.0
    bar.update(300)
    bar.close()
    assert bar.done == 1000 and bar.rate == pytest.approx(100.0)  # 300 new evals in 3 s
    assert "100 % 1000/1000 eval" in out.getvalue().splitlines()[-1]
    one = pg.Progress(1000, "map", "eval", stream=io.StringIO(), tty=False, initial=600)
    clock.now += 4.0
    one.update(400)
    one.close()
    assert one.rate == pytest.approx(100.0) and one.rate_includes_compilation  # 400 in 4 s


def test_large_counts_are_scaled(clock):
    out = io.StringIO()
    bar = pg.Progress(2_500_000_000, "map", "eval", stream=out, tty=False)
    clock.now += 1.0
    bar.update(1_250_000)
    clock.now += 2.0
    bar.update(123_750_000)
    bar.close()
    last = out.getvalue().splitlines()[-1]
    assert "125M/2.5G eval" in last and "61.9 Meval/s" in last, last
    assert pg._count(99_999) == "99999" and pg._count(100_000) == "100k"


def test_events_other_than_compilation_do_not_count(clock):
    bar = pg.Progress(2, stream=io.StringIO(), tty=False)
    pg._on_event("/jax/some/other_duration", 3.0)
    clock.now += 1.0
    bar.update(1)
    clock.now += 1.0
    bar.update(1)
    bar.close()
    assert bar.compile_time == 0.0 and bar.rate == pytest.approx(1.0)


def test_real_compilation_is_measured():
    before = pg.compile_seconds()
    jax.jit(lambda x: jnp.sin(x) * 3.0 + 0.25)(jnp.arange(7.0)).block_until_ready()
    assert pg.compile_seconds() > before


def test_spinner_and_notes_and_disabled(clock):
    out = io.StringIO()
    with pg.Spinner("simulating", stream=out, tty=False) as sp:
        clock.now += 12.5
        sp.note("step one done")
    lines = out.getvalue().splitlines()
    assert lines == ["simulating ...", "step one done", "simulating: done in 12.5 s"]
    quiet = io.StringIO()
    with pg.Progress(3, "x", stream=quiet, enabled=False) as bar:
        bar.update(3)
    assert quiet.getvalue() == "" and bar.done == 3


def test_terminal_mode_redraws_in_place(clock):
    out = io.StringIO()
    bar = pg.Progress(2, "job", "tip", stream=out, tty=True, interval=1e3)  # no redraw tick
    bar.update(2)
    bar.close()
    text = out.getvalue()
    assert text.startswith("\r") and text.endswith("\n") and "2/2 tip" in text
