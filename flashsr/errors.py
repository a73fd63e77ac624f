"""The user-error types of flashsr, and the exit codes the command line gives them (``flashsr.cli.main``).

A command reports a mistake by raising one of these with a one-line message naming the argument or file and what
to do; ``flashsr.cli.main`` prints it as ``error: <message>`` on stderr, without a traceback (``--debug`` or
``FLASHSR_DEBUG=1`` shows it), and exits with the type's code:

- :class:`UsageError`, exit 2: refused before any work started; nothing was written.
- :class:`WorkError`, exit 1: the work itself failed (some inputs, a write); finished outputs are kept.
- ``KeyboardInterrupt`` (Ctrl-C), exit 130: finished outputs are kept, no partial file is left (every output is
  written to a temporary file and renamed when complete).

Library exceptions that are user errors derive from these (``ConfigError``, ``CheckpointError`` from
:class:`UsageError`; ``TrainingError`` from :class:`WorkError`), so the entry point needs no list of them.
"""
from __future__ import annotations


class UsageError(Exception):
    """A refused command (exit 2); nothing was written. The message is the one line to print."""


class WorkError(Exception):
    """Work that failed (exit 1); outputs finished before the failure are kept. The message is the one line."""


EXIT_USAGE, EXIT_WORK, EXIT_INTERRUPTED = 2, 1, 130


def exit_code(error: BaseException) -> int:
    """The exit code for ``error``: 2 usage, 130 Ctrl-C, 1 anything else."""
    if isinstance(error, UsageError):
        return EXIT_USAGE
    if isinstance(error, KeyboardInterrupt):
        return EXIT_INTERRUPTED
    return EXIT_WORK


def error_line(error: BaseException) -> str:
    """The one line ``flashsr`` prints for ``error`` (after ``error: ``)."""
    text = " ".join(str(error.args[0] if isinstance(error, KeyError) and error.args else error).split())
    if isinstance(error, (UsageError, WorkError)):
        return text
    if isinstance(error, KeyboardInterrupt):
        return "interrupted (Ctrl-C); finished outputs are kept, unfinished ones were not written"
    if isinstance(error, OSError) and error.strerror:
        where = f"{error.filename}: " if error.filename else ""
        return f"{where}{error.strerror}"
    return (f"{type(error).__name__}: {text or 'no message'} (unexpected; run with --debug for the traceback and "
            "report it)")
