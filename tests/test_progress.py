"""racjax.util.progress: the compiling phase, a rate without compile time, the spinner.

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


def test_rate_leaves_out_compile_time(clock):
    out = io.StringIO()
    bar = pg.Progress(400, "job", "tip", stream=out, tty=False)
    assert "job: compiling" in out.getvalue()
    pg._on_event("/jax/core/compile/backend_compile_duration", 5.0)  # 5 s of compilation
    clock.now += 7.0
    bar.update(100)  # the first chunk: 5 s compile + 2 s work
    first = out.getvalue().splitlines()[-1]
    assert "100/400 tip" in first and "compile 5.0 s (not in the rate)" in first
    assert "50 tip/s" in first  # 100 tips / (7 s - 5 s)
    clock.now += 2.0
    bar.update(300)
    bar.close()
    assert bar.rate == pytest.approx(400 / 4.0)  # 400 tips in 9 s, 5 of them compiling
    assert bar.compile_time == pytest.approx(5.0) and bar.elapsed == pytest.approx(9.0)
    last = out.getvalue().splitlines()[-1]
    assert "100 % 400/400 tip" in last and "100 tip/s" in last
    bar.close()  # idempotent: no second final line
    assert out.getvalue().count("400/400") == 1


def test_resumed_units_count_in_the_bar_not_in_the_rate(clock):
    out = io.StringIO()
    bar = pg.Progress(1000, "map", "eval", stream=out, tty=False, initial=600)
    clock.now += 4.0
    bar.update(400)
    bar.close()
    assert bar.done == 1000 and bar.rate == pytest.approx(100.0)  # 400 new evals in 4 s
    assert "100 % 1000/1000 eval" in out.getvalue().splitlines()[-1]


def test_events_other_than_compilation_do_not_count(clock):
    bar = pg.Progress(1, stream=io.StringIO(), tty=False)
    pg._on_event("/jax/some/other_duration", 3.0)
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
