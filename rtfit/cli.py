"""The ``rtfit`` command line: a thin layer over the library.

Each sub-command lives in ``rtfit/commands/NAME.py`` with ``register(subparsers)``
that adds its parser and sets ``func(args) -> int``; heavy imports happen inside
``func``. A command module that cannot be imported is an error, never skipped.

Exit status (every command): :class:`rtfit.errors.ExitCode`, its one table.
Every parser refuses abbreviated options (``--si`` for ``--size``).

Standard output that cannot be written (started without it, ``>&-``; a full
disk, ``> /dev/full``) is status 1 with ``rtfit CMD: error: standard output:
REASON``. Warnings are one line each, ``rtfit CMD: warning: message``, and
messages name the command's options (``--jacobian fd``), not the library's
keyword arguments.

Signals: as a program (``main()`` without arguments), rtfit answers SIGINT and
SIGTERM within moments, whatever it is doing: a watcher thread, woken through
``signal.set_wakeup_fd`` even while a Dr.Jit kernel, JAX or an import holds the
main thread, removes every output still being written (``rtfit._atomic.abandon``),
prints the line and ends the process (:mod:`rtfit._signals`). The ``rtfit``
program starts this handling in the first line of ``import rtfit``, before any
heavy import. Finished outputs stay; unfinished ones never replace anything.
Called with ``argv`` (as tests do), ``main`` leaves signals alone and returns
130 for a KeyboardInterrupt.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence
from typing import Any

from rtfit import __version__, _signals
from rtfit._signals import SignalExit
from rtfit.commands import _messages
from rtfit.errors import CfgError, ExitCode, RtfitError, UsageError, exit_statuses

COMMANDS = ("check", "convert", "render", "fit", "compare", "diagnose", "bench", "demo")
# ExitCode's members under the names callers have used
EXIT_OK, EXIT_BAD_INPUT, EXIT_FAILED = ExitCode.OK, ExitCode.BAD_INPUT, ExitCode.FAILED
EXIT_INTERRUPTED, EXIT_BROKEN_PIPE = ExitCode.INTERRUPTED, ExitCode.BROKEN_PIPE
EXIT_TERMINATED = ExitCode.TERMINATED
__all__ = ["EXIT_BAD_INPUT", "EXIT_BROKEN_PIPE", "EXIT_FAILED", "EXIT_INTERRUPTED", "EXIT_OK",
           "EXIT_TERMINATED", "build_parser", "main"]


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one error path: an invalid argument raises UsageError (one line);
    abbreviated long options are refused (every sub-command's parser is one of these)."""

    def __init__(self, *args: Any, **kwargs: Any):
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(message, self.prog)


def build_parser() -> ArgumentParser:
    """The parser of every command (imports each command module; none is skipped)."""
    parser = ArgumentParser(
        prog="rtfit",
        description="Render, check, compare and invert course-style .cfg ray-tracing scenes.",
        epilog=f"{exit_statuses()}. 'rtfit COMMAND --help' describes each command.",
    )
    parser.add_argument("--version", action="version", version=f"rtfit {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    for name in COMMANDS:
        importlib.import_module(f"rtfit.commands.{name}").register(sub)
    return parser


def _option_strings(parser: argparse.ArgumentParser, command: str) -> set[str]:
    """Every option string of ``command``'s parser (``--max-depth``, ``-o``, …)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            sub = action.choices[command]
            return {o for a in sub._actions for o in a.option_strings}
    return set()


def _error(prog: str, message: str) -> int:
    if sys.stderr is not None:  # started without standard error (2>&-): nowhere to say it
        print(f"{prog}: error: {_messages.cli_text(message)}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _os_message(exc: OSError) -> str:
    reason = exc.strerror or str(exc)
    if exc.filename is None:
        return reason
    if exc.filename2 is not None:
        return f"{exc.filename} -> {exc.filename2}: {reason}"
    return f"{exc.filename}: {reason}"


def _run(argv: Sequence[str], signals: SignalExit) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as done:  # --help or --version printed their text
        return done.code if isinstance(done.code, int) else EXIT_OK
    except UsageError as exc:  # the top-level parser reports a command's stray arguments
        return _error(signals.command if exc.prog in (None, "rtfit") else exc.prog, str(exc))
    if not getattr(args, "func", None):
        return _error("rtfit", f"choose a command: {', '.join(COMMANDS)} (see rtfit --help)")
    prog = signals.command = f"rtfit {args.command}"
    _messages.use_options(_option_strings(parser, args.command))
    try:
        status = int(args.func(args) or 0)
    except CfgError as exc:
        print(exc, file=sys.stderr)  # FILE:LINE:COLUMN: message, as compilers print it
        return EXIT_BAD_INPUT
    except UsageError as exc:
        return _error(exc.prog or prog, str(exc))
    except RtfitError as exc:
        return _error(prog, str(exc))
    except BrokenPipeError:
        raise
    except OSError as exc:
        return _error(prog, _os_message(exc))
    except MemoryError:
        return _error(prog, "out of memory")
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    return status


def main(argv: Sequence[str] | None = None, *, handle_signals: bool | None = None) -> int:
    """Run the command line; returns the exit status.

    Args:
        argv: the arguments (default ``sys.argv[1:]``).
        handle_signals: answer SIGINT/SIGTERM by ending the process (see the module
            docstring); default: only when ``argv`` is None, i.e. as a program.
    """
    if handle_signals is None:
        handle_signals = argv is None
    argv = sys.argv[1:] if argv is None else list(argv)
    if handle_signals:
        _signals.occupy_closed_descriptors()
    streams = _messages.NamedStreams()
    prog = _signals.command_name(argv, COMMANDS)
    try:
        with streams, _messages.warnings_as_lines(lambda: prog):
            if argv == ["--version"]:  # answered before any command module is imported
                print(f"rtfit {__version__}")
                status = EXIT_OK
            else:
                signals = _signals.early() if handle_signals else None
                signals = signals or SignalExit(handle_signals)
                signals.command = prog  # for a signal that comes before the parser has run
                with signals:
                    status = _run(argv, signals)
                    prog = signals.command
            sys.stdout.flush()  # a closed pipe or a full disk shows here, not at exit
            sys.stderr.flush()
    except BrokenPipeError:  # the reader of standard output has gone (| head): say nothing
        return EXIT_BROKEN_PIPE
    except OSError as exc:  # standard output cannot be written (>&-, /dev/full)
        return _error(prog, _os_message(exc))
    swallowed = streams.unreported()
    if status == EXIT_OK and swallowed is not None:  # --help > /dev/full
        status = _error(prog, _os_message(swallowed))
    if handle_signals and ("drjit" in sys.modules or "jax" in sys.modules):
        # Every output is written and synced: skip Dr.Jit's, Mitsuba's and JAX's teardown
        # at interpreter exit (a large part of a short command's time), and any import of
        # JAX still running in the background.
        os._exit(status)
    return status


if __name__ == "__main__":
    sys.exit(main())
