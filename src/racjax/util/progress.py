"""Progress on stderr that tells compilation from evaluation: the one progress display of racjax
(``racjax map``, ``best_arm_angle(progress=True)``, ``racjax simulate``, ``racjax reproduce``).

JAX compiles a jitted program on its first call, which often takes longer than the work itself.
:class:`Progress` shows ``compiling`` with the elapsed time until the first update (the first
block of work reported done), then a bar whose rate is honest:

* the rate counts the units done after the first update over the time since it: the first
  block's time is mostly compilation, and it cannot be told apart from that block's
  evaluation (with asynchronous dispatch JAX compiles the next programs on the host while the
  device evaluates, so subtracting the compile seconds JAX reports from the wall time can
  leave almost nothing and give a rate many times too high); the line says "compile
  excluded". Compilation after the first update (a program of another shape) stays in it, so
  the rate is never higher than the true one;
* work done in a single update (one block) ends with its units over the whole wall time,
  compilation included, and the line says so;
* the seconds JAX spends tracing, lowering and compiling (or loading from the persistent
  cache) while the bar is open, measured through :mod:`jax.monitoring`, are shown beside it.

:class:`Spinner` is the same display for work without a count (elapsed time only).

Use::

    with Progress(total=T, desc="best_arm_angle", unit="tip") as bar:
        for block in blocks:
            run(block)
            bar.update(len(block))

    with Spinner("simulating"):
        sim = simulate(...)

On a terminal the line is redrawn in place (every ``interval`` s, from a daemon thread); on
anything else (a log file, a pipe, pytest's capture) it writes one line when compilation ends
(the first update) and one when the work ends, so logs stay short. ``enabled=False`` writes
nothing. Both print to ``sys.stderr`` by default (``stream=``). Not for use inside ``jit``.
"""

from __future__ import annotations

import math
import sys
import threading
import time

_COMPILE_EVENTS = ("/jax/core/compile/", "/jax/compilation_cache/cache_retrieval")
_compile_lock = threading.Lock()
_compile_total = [0.0]
_listening = [False]


def _on_event(name: str, seconds: float, **_kw) -> None:
    if name.startswith(_COMPILE_EVENTS):
        with _compile_lock:
            _compile_total[0] += float(seconds)


def compile_seconds() -> float:
    """Seconds JAX has spent tracing, lowering and compiling (or loading compiled programs from
    the persistent cache) in this process since the first :class:`Progress` was opened."""
    if not _listening[0]:
        import jax.monitoring

        jax.monitoring.register_event_duration_secs_listener(_on_event)  # type: ignore[arg-type]
        _listening[0] = True
    with _compile_lock:
        return _compile_total[0]


def _duration(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:.1f} s"
    m, s = divmod(round(seconds), 60)
    return f"{m} min {s:02d} s" if m < 60 else f"{m // 60} h {m % 60:02d} min"


def _rate(value: float, unit: str) -> str:
    for scale, prefix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if value >= scale:
            return f"{value / scale:.3g} {prefix}{unit}/s"
    return f"{value:.3g} {unit}/s"


def _count(value: int) -> str:
    """A count as written in the bar: exact below 100 000, else 3 digits and k / M / G."""
    if value < 100_000:
        return str(value)
    for scale, prefix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if value >= scale:
            return f"{value / scale:.3g}{prefix}"
    return str(value)


class Progress:
    """A progress bar for ``total`` units (module docstring); a context manager.

    Args:
        total: units of work (e.g. tips); None: unknown (no percentage or ETA).
        desc: what is being done, the start of the line.
        unit: the unit's name, for counts and rates.
        stream: where to write (default ``sys.stderr``).
        enabled: False: write nothing (the object still counts).
        interval: s between redraws on a terminal.
        tty: force (True) or forbid (False) in-place redrawing; None: ``stream.isatty()``.
        initial: units already done before this run (e.g. resumed from disk): counted in the
            bar and the percentage, not in the rate.

    Attributes after :meth:`close`: ``elapsed`` (s, all), ``compile_time`` (s of JAX
    compilation while open), ``rate`` (units per second: after the first update, compile
    excluded; over the whole wall time when everything came in one update, then
    ``rate_includes_compilation`` is True; NaN without an update).
    """

    _SPIN = "|/-\\"

    def __init__(
        self,
        total: int | None = None,
        desc: str = "",
        unit: str = "it",
        *,
        stream=None,
        enabled: bool = True,
        interval: float = 0.25,
        tty: bool | None = None,
        initial: int = 0,
    ):
        self.total, self.desc, self.unit = total, desc, unit
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        self.interval = interval
        if tty is None:
            isatty = getattr(self.stream, "isatty", None)
            tty = bool(isatty and isatty())
        self.tty = tty
        self.done = self.initial = int(initial)
        self._compile0 = compile_seconds()
        self._t0 = time.perf_counter()
        self._first: float | None = None  # time of the first update
        self._after_first = 0  # units done at the first update (the rate counts from there)
        self._updates = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = None
        self._closed = False
        self._width = 0
        self.elapsed = 0.0
        self.compile_time = 0.0
        self.rate = float("nan")
        self.rate_includes_compilation = False
        if self.enabled and self.tty:
            self._thread = threading.Thread(target=self._loop, daemon=True)
            self._thread.start()
        elif self.enabled and total is not None:
            todo = _count(max(total - self.initial, 0))
            self._write(f"{desc + ': ' if desc else ''}compiling ({todo} {unit} to do)")

    # -- counting ---------------------------------------------------------------------------
    def update(self, n: int = 1) -> None:
        """``n`` more units are done (the first call ends the compiling phase)."""
        with self._lock:
            first = self._first is None
            self.done += int(n)
            self._updates += 1
            if first:
                self._first = time.perf_counter()
                self._after_first = self.done
        if first and self.enabled and not self.tty:
            self._write(self._line(), final=True)

    def _stats(self, now: float, final: bool = False):
        """(elapsed s, compile s, rate units/s or NaN, rate includes compilation)."""
        compile_time = compile_seconds() - self._compile0
        elapsed = now - self._t0
        if self._first is None:
            return elapsed, compile_time, float("nan"), False
        if self._updates > 1:  # the units after the first update over the time since it
            since = max(now - self._first, 1e-9)
            return elapsed, compile_time, (self.done - self._after_first) / since, False
        if final:  # everything in one update: over the wall time, compilation included
            return elapsed, compile_time, (self.done - self.initial) / max(elapsed, 1e-9), True
        return elapsed, compile_time, float("nan"), False

    def _line(self, now: float | None = None, final: bool = False) -> str:
        now = time.perf_counter() if now is None else now
        elapsed, compile_time, rate, with_compile = self._stats(now, final)
        head = f"{self.desc}: " if self.desc else ""
        if self._first is None and not final:
            spin = self._SPIN[int(elapsed / self.interval) % 4] if self.tty else ""
            return f"{head}compiling {spin} {_duration(elapsed)}".replace("  ", " ")
        parts = []
        done = _count(self.done)
        if self.total:
            frac = min(self.done / self.total, 1.0)
            bar = "#" * int(20 * frac)
            total = _count(self.total)
            parts.append(f"[{bar:<20}] {100 * frac:3.0f} % {done}/{total} {self.unit}")
        else:
            parts.append(f"{done} {self.unit}")
        if math.isfinite(rate):
            basis = "rate includes compilation" if with_compile else "compile excluded"
            parts.append(f"{_rate(rate, self.unit)} ({basis})")
        if compile_time > 0.05:
            parts.append(f"compile {_duration(compile_time)}")
        parts.append(f"{_duration(elapsed)}")
        if self.total and not final and math.isfinite(rate) and rate > 0 and self.done < self.total:
            parts.append(f"ETA {_duration((self.total - self.done) / rate)}")
        return head + ", ".join(parts)

    # -- drawing ----------------------------------------------------------------------------
    def _write(self, line: str, final: bool = False) -> None:
        try:
            if self.tty:
                pad = max(self._width - len(line), 0)
                self.stream.write("\r" + line + " " * pad + ("\n" if final else ""))
                self._width = 0 if final else len(line)
            else:
                self.stream.write(line + "\n")
            self.stream.flush()
        except (OSError, ValueError):  # a closed stream: progress is not worth an error
            pass

    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            with self._lock:
                line = self._line()
            self._write(line)

    def note(self, message: str) -> None:
        """Write ``message`` on a line of its own (above the redrawn line on a terminal)."""
        if not self.enabled:
            return
        with self._lock:
            if self.tty and self._width:
                self.stream.write("\r" + " " * self._width + "\r")
                self._width = 0
            self._write(message, final=True) if self.tty else self._write(message)

    def close(self) -> None:
        """Stop redrawing and write the final line (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        now = time.perf_counter()
        stats = self._stats(now, final=True)
        self.elapsed, self.compile_time, self.rate, self.rate_includes_compilation = stats
        if self.enabled:
            self._write(self._line(now, final=True), final=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Spinner(Progress):
    """Elapsed time (and JAX compile time) for work without a count; a context manager.

    ``Spinner("simulating")`` shows ``simulating ... 12.3 s (compile 4.1 s)`` and ends with
    ``simulating: done in 25.0 s (compile 4.1 s)``. Arguments as for :class:`Progress`
    (no ``total``).
    """

    def __init__(self, desc: str = "", **kwargs):
        super().__init__(None, desc, **kwargs)
        if self.enabled and not self.tty:
            self._write(f"{desc} ...")

    def update(self, n: int = 1) -> None:  # nothing to count
        pass

    def _line(self, now: float | None = None, final: bool = False) -> str:
        now = time.perf_counter() if now is None else now
        elapsed, compile_time, _, _ = self._stats(now)
        extra = f" (compile {_duration(compile_time)})" if compile_time > 0.05 else ""
        if final:
            return f"{self.desc}: done in {_duration(elapsed)}{extra}"
        spin = self._SPIN[int(elapsed / self.interval) % 4]
        return f"{self.desc} {spin} {_duration(elapsed)}{extra}"
