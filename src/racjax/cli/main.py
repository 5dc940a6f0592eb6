"""The ``racjax`` command line: one sub-command per module of :mod:`racjax.cli`.

Each command module defines ``register(subparsers)`` that adds its parser and sets
``func=run``; ``run(args) -> int`` returns the exit code. Bad input raises :class:`CliError`,
printed as one line ``racjax: error: ...`` with exit code 2; so is an output that racjax will
not replace (:class:`racjax.util.files.OutputRefusedError`, see :func:`refusal`). Warnings
(e.g. a URDF inertia that violates the triangle inequality) print as one line
``racjax: warning: ...``, without Python's source line.

Ctrl-C (SIGINT) while a command runs exits with :data:`INTERRUPTED` (130) and one line,
:data:`INTERRUPT_MESSAGES` (``map`` resumes; the other commands write every file whole or not
at all). :class:`InterruptGuard` makes that hold at any moment: an interrupt that lands in a
finaliser (where Python would print ``Exception ignored ... KeyboardInterrupt`` and carry on)
is raised again where the command runs, and once the outcome is decided SIGINT is ignored, so
that interpreter shutdown (atexit handlers, threads, finalisers) can neither print a traceback,
turn the exit code into 0, nor be killed by the signal; an interrupted process then leaves
without interpreter shutdown (:func:`_leave_now`).
"""

from __future__ import annotations

import _thread
import argparse
import contextlib
import importlib
import os
import signal
import sys
import threading
import warnings

from ..util.files import OutputRefusedError, check_replaceable

#: command modules, in the order ``racjax --help`` lists them
COMMANDS = ("map", "info", "plot", "simulate", "reproduce", "robot")


#: exit code of an interrupted command (as a shell reports SIGINT: 128 + 2)
INTERRUPTED = 130
#: the line an interrupted command prints, per command (default: :data:`INTERRUPT_MESSAGE`)
INTERRUPT_MESSAGES = {
    "map": "interrupted; completed work is saved, run the same command again to resume",
}
INTERRUPT_MESSAGE = "interrupted; no partial file was left under an output name"


class CliError(Exception):
    """A user error: printed as one line, exit code 2, nothing lost."""


def cli_wording(exc: BaseException) -> str:
    """The one-line message of a CliError, in command-line terms: where it was raised while
    handling a :class:`racjax.model.errors.OptionError` (``raise CliError(str(err)) from
    None`` keeps ``err`` as ``__context__``), that error's library wording (``passive={...}``)
    is replaced by its CLI wording (``--passive NAME=KP,KV``)."""
    from ..model.errors import OptionError

    message = str(exc)
    cause = exc.__cause__ or exc.__context__
    while cause is not None:
        if isinstance(cause, OptionError):
            library = str(cause).splitlines()[0]
            return message.replace(library, cause.cli) if library else message
        cause = cause.__cause__ or cause.__context__
    return message


def link_name(text: str) -> str:
    """argparse type of a URDF link name option (``--tip``): refuses an empty name."""
    if not text:
        raise argparse.ArgumentTypeError("an empty link name (name a link of the robot file)")
    return text


def one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """``warnings.showwarning`` of the command line: ``racjax: warning: MESSAGE``, one line."""
    text = " ".join(str(message).splitlines())
    (sys.stderr if file is None else file).write(f"racjax: warning: {text}\n")


def refusal(exc: OutputRefusedError, option: str = "--out") -> CliError:
    """The one-line CLI error for an output racjax will not replace (the advice names
    ``--overwrite`` where it would help, as ``racjax map`` does)."""
    advice = "use --overwrite to replace it, or " if exc.fixable else ""
    return CliError(f"{exc.subject}; {advice}choose another {option}")


def check_output_file(path: str, option: str, overwrite: bool = False, ours=None) -> str:
    """Check an output file before any work (CliError naming ``option``): not empty, its
    folder exists and is writable, and :func:`racjax.util.files.check_replaceable` allows it
    (``ours(path)``: a file of racjax's that may be replaced). Returns ``path``."""
    if not path or not path.strip():
        raise CliError(f"{option} is empty")
    if path.endswith(os.sep):
        raise CliError(f"{option} {path!r} is a directory; give a file name")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise CliError(f"{option} {path!r}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise CliError(f"{option} {path!r}: directory {parent} is not writable")
    try:
        check_replaceable(path, overwrite, ours)
    except OutputRefusedError as exc:
        raise refusal(exc, option) from None
    return path


#: s before an interrupt that a finaliser swallowed is delivered again (:class:`InterruptGuard`)
REDELIVERY_DELAY = 0.005


class InterruptGuard:
    """SIGINT while a command runs (module docstring), in the main thread only (elsewhere it
    does nothing: signal handlers belong to the main thread).

    Installed on creation: SIGINT raises KeyboardInterrupt (and sets ``seen``) until
    :meth:`close`; a KeyboardInterrupt that reaches ``sys.unraisablehook`` (it was raised
    inside a ``__del__``, a weakref or garbage-collector callback such as JAX's
    ``_xla_gc_callback``, and Python would print it and carry on) is delivered again to the
    main thread :data:`REDELIVERY_DELAY` s later instead of printed. The caller sets
    ``closing`` (the handler becomes a no-op; a plain attribute store, which no signal
    interrupts half-way) and calls ``close(exiting)``: the previous handler and hook come back,
    or with ``exiting`` SIGINT stays ignored for the rest of the process (SIG_IGN survives
    interpreter shutdown, unlike Python handlers).
    """

    def __init__(self):
        self.seen = False
        self.closing = False
        self.active = threading.current_thread() is threading.main_thread()
        if self.active:
            self._previous = signal.signal(signal.SIGINT, self._on_sigint)
            self._previous_hook = sys.unraisablehook
            sys.unraisablehook = self._unraisable

    def _on_sigint(self, signum, frame) -> None:
        if self.closing:  # the outcome is decided: too late to interrupt it
            return
        self.seen = True
        raise KeyboardInterrupt

    def _unraisable(self, info) -> None:
        if info.exc_type is not None and issubclass(info.exc_type, KeyboardInterrupt):
            # deliver it again a moment later, from another thread: delivered from here it
            # would be raised inside this hook (and swallowed once more)
            timer = threading.Timer(REDELIVERY_DELAY, self._redeliver)
            timer.daemon = True
            timer.start()
            return
        self._previous_hook(info)

    def _redeliver(self) -> None:
        if not self.closing:
            _thread.interrupt_main()  # the handler runs at the command's next line

    def close(self, exiting: bool = False) -> None:
        """Stop interrupting (set ``closing = True`` before calling, see the class docstring);
        restore the previous handler, or with ``exiting`` ignore SIGINT from now on."""
        self.closing = True
        if not self.active:
            return
        signal.signal(signal.SIGINT, signal.SIG_IGN if exiting else self._previous)
        if not exiting:
            sys.unraisablehook = self._previous_hook


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage too; keep it short)
        sys.stderr.write(f"racjax: error: {message}\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="racjax",
        description="Robust arm configuration (RAC) maps, "
        "redundancy resolution and paper reproduction.",
    )
    from .._version import __version__

    parser.add_argument("--version", action="version", version=f"racjax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        importlib.import_module(f"racjax.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None, exiting: bool | None = None) -> int:
    """Run one command; returns its exit code (0, 2: bad input, 130: interrupted, 141: closed
    pipe). ``exiting``: the process ends after this call, so SIGINT stays ignored from the
    moment the exit code is decided (:class:`InterruptGuard`); default: ``argv is None`` (the
    console entry point); in-process callers (tests) get their handler back."""
    if exiting is None:
        exiting = argv is None
    guard = InterruptGuard()
    code, command, interrupted = INTERRUPTED, None, False
    try:
        with warnings.catch_warnings():  # restores Python's warning display on return
            warnings.showwarning = one_line_warning
            parser = build_parser()
            args = parser.parse_args(argv)
            command = getattr(args, "command", None)
            code = _run(parser, args, guard)
    except KeyboardInterrupt:
        interrupted = True
    except BaseException:
        if not guard.seen:  # a real error (or argparse's SystemExit): as it is
            raise
        # else an interrupt that surfaced as another exception inside a library: interrupted
    finally:
        guard.closing = True  # before the call: a signal may be handled when close() starts
        guard.close(exiting)
    if interrupted or guard.seen:  # guard.seen: also one swallowed on the way
        code = INTERRUPTED
        sys.stderr.write(f"racjax: {INTERRUPT_MESSAGES.get(command or '', INTERRUPT_MESSAGE)}\n")
        if exiting:
            _leave_now(code)
    return code


def _leave_now(code: int) -> None:
    """End an interrupted process at once, without interpreter shutdown: XLA's runtime,
    interrupted in the middle of a call, can crash there (measured: a segmentation fault after
    the interrupt line in 5 of 14 SIGINTs during compilation or simulation). Every output is
    already closed (whole or not written); stdout and stderr are flushed first. Where child
    processes remain (e.g. Dask workers), the normal shutdown runs instead: it stops them."""
    import multiprocessing

    if multiprocessing.active_children():
        return
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError, AttributeError):
            stream.flush()
    os._exit(code)


def _run(parser: argparse.ArgumentParser, args: argparse.Namespace, guard: InterruptGuard) -> int:
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (CliError, OutputRefusedError) as exc:
        if guard.seen:  # an interrupt reported as an error on its way out: main says so
            raise KeyboardInterrupt from None
        message = str(refusal(exc)) if isinstance(exc, OutputRefusedError) else cli_wording(exc)
        sys.stderr.write(f"racjax: error: {message}\n")
        return 2
    except BrokenPipeError:  # e.g. ``racjax info map.h5 | head``: the reader left early
        # no second error when Python flushes stdout at exit
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # as a shell reports SIGPIPE (128 + 13)


if __name__ == "__main__":
    raise SystemExit(main())
