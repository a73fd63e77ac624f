"""The user-error types of flashsr, and the exit codes the command line gives them (``flashsr.cli.main``).

A command reports a mistake by raising one of these with a one-line message naming the argument or file and what
to do; ``flashsr.cli.main`` prints it as ``error: <message>`` on stderr, without a traceback (``--debug`` or
``FLASHSR_DEBUG=1`` shows it), and exits with the type's code:

- :class:`UsageError`, exit 2: refused before any work started; nothing was written.
- :class:`WorkError`, exit 1: the work itself failed (some inputs, a write); finished outputs are kept.
- ``KeyboardInterrupt`` (Ctrl-C), exit 130: finished outputs are kept, no partial file is left (every output is
  written to a temporary file and renamed when complete).
- :class:`Stopped` (a ``KeyboardInterrupt``), exit 128 + the signal's number (143 SIGTERM, 129 SIGHUP): a stop
  signal turned into an interrupt by :func:`stop_signals` (``flashsr stream``), so that it ends the work as Ctrl-C
  does instead of killing the process mid-write. 128 + N is what a shell reports for a process killed by signal N,
  and Ctrl-C's 130 is the case N = 2.

Library exceptions that are user errors derive from these (``ConfigError``, ``CheckpointError`` from
:class:`UsageError`; ``TrainingError`` from :class:`WorkError`), so the entry point needs no list of them.
"""
from __future__ import annotations

import contextlib
import signal
from typing import Iterator


class UsageError(Exception):
    """A refused command (exit 2); nothing was written. The message is the one line to print."""


class WorkError(Exception):
    """Work that failed (exit 1); outputs finished before the failure are kept. The message is the one line."""


class Stopped(KeyboardInterrupt):
    """A stop signal (SIGTERM from ``kill`` or ``systemctl stop``, SIGHUP when the terminal closes) raised in the main
    thread by :func:`stop_signals`; a ``KeyboardInterrupt``, so it ends the work where Ctrl-C would."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum

    @property
    def name(self) -> str:
        """The signal's name, e.g. ``"SIGTERM"``."""
        return signal.Signals(self.signum).name


EXIT_USAGE, EXIT_WORK, EXIT_INTERRUPTED = 2, 1, 130
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


def interrupted_exit_code(error: KeyboardInterrupt | None = None) -> int:
    """128 + the signal that raised ``error``: 143 for :class:`Stopped` by SIGTERM, 130 for Ctrl-C (or None)."""
    return 128 + error.signum if isinstance(error, Stopped) else EXIT_INTERRUPTED


def exit_code(error: BaseException) -> int:
    """The exit code for ``error``: 2 usage, 130 Ctrl-C (128 + N for a stop signal N), 1 anything else."""
    if isinstance(error, UsageError):
        return EXIT_USAGE
    if isinstance(error, KeyboardInterrupt):
        return interrupted_exit_code(error)
    return EXIT_WORK


class stop_signals(contextlib.AbstractContextManager):
    """``with stop_signals() as stop:`` SIGTERM and SIGHUP raise :class:`Stopped` in the main thread, as SIGINT
    raises ``KeyboardInterrupt``; the previous handlers come back at the end. Inside, ``with stop.held():`` (finishing
    outputs) defers SIGINT, SIGTERM and SIGHUP until its end, then raises the first one that came. Outside the main
    thread (where Python cannot handle signals) it changes nothing."""

    def __init__(self, signals: tuple[int, ...] = STOP_SIGNALS) -> None:
        self.signals = signals
        self._previous: dict[int, object] = {}
        self._holding = False
        self._pending: int | None = None

    def _raise(self, signum: int) -> None:
        raise KeyboardInterrupt if signum == signal.SIGINT else Stopped(signum)

    def _handle(self, signum: int, frame: object) -> None:
        if self._holding:
            self._pending = self._pending or signum
        else:
            self._raise(signum)

    def __enter__(self) -> "stop_signals":
        try:
            for signum in self.signals:
                self._previous[signum] = signal.signal(signum, self._handle)
        except ValueError:  # not the main thread
            self.__exit__(None, None, None)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """Defer SIGINT and the stop signals until the end of the block (see the class docstring)."""
        if not self._previous:  # not installed (another thread): nothing to hold
            yield
            return
        sigint = signal.signal(signal.SIGINT, self._handle)
        self._holding = True
        try:
            yield
        finally:
            self._holding = False
            signal.signal(signal.SIGINT, sigint)
            pending, self._pending = self._pending, None
        if pending is not None:
            self._raise(pending)


def one_line(message: object) -> str:
    """``message`` with its whitespace (newlines included) collapsed: what ``error: ...`` prints."""
    return " ".join(str(message).split())


def error_line(error: BaseException) -> str:
    """The one line ``flashsr`` prints for ``error`` (after ``error: ``)."""
    text = one_line(error.args[0] if isinstance(error, KeyError) and error.args else error)
    if isinstance(error, (UsageError, WorkError)):
        return text
    if isinstance(error, KeyboardInterrupt):
        how = f"stopped by {error.name}" if isinstance(error, Stopped) else "interrupted (Ctrl-C)"
        return f"{how}; finished outputs are kept, unfinished ones were not written"
    if isinstance(error, OSError) and error.strerror:
        where = f"{error.filename}: " if error.filename else ""
        return f"{where}{error.strerror}"
    return (f"{type(error).__name__}: {text or 'no message'} (unexpected; run with --debug for the traceback and "
            "report it)")


def first_line(e: BaseException, *, sentence: bool = False) -> str:
    """The first line of an exception's message (``KeyError`` without its quotes), else its type name: the one
    helper every layer uses to quote a cause. A line ending in ``:`` heads the details below it (``ERROR: Critical
    Metadata Issues Exist:`` then one issue a line), so it is joined with the next one: the line says what, not
    just that. An exception of several arguments without a message of its own reads as them joined by spaces, not
    as a tuple. ``sentence``: only up to its first ``". "`` (torch's load errors run to a paragraph on one line)."""
    if isinstance(e, KeyError) and e.args:
        text = str(e.args[0])
    elif len(e.args) > 1 and type(e).__str__ is BaseException.__str__:
        text = " ".join(str(a) for a in e.args)
    else:
        text = str(e)
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if not lines:
        return type(e).__name__
    shown = 1
    while lines[shown - 1].endswith(":") and shown < len(lines):
        shown += 1
    line = " ".join(lines[:shown])
    return line.split(". ", 1)[0] if sentence else line
