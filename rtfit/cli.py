"""The ``rtfit`` command line: a thin layer over the library.

Each sub-command lives in ``rtfit/commands/NAME.py`` with ``register(subparsers)``
that adds its parser and sets ``func(args) -> int``; heavy imports happen inside
``func``. A command module that cannot be imported is an error, never skipped.

Exit status (every command): :class:`rtfit.errors.ExitCode`, its one table.
Every parser refuses abbreviated options (``--si`` for ``--size``).

Signals: as a program (``main()`` without arguments), rtfit answers SIGINT and
SIGTERM within moments, whatever it is doing: a watcher thread, woken through
``signal.set_wakeup_fd`` even while a Dr.Jit kernel, JAX or an import holds the
main thread, removes every output still being written (``rtfit._atomic.abandon``),
prints the line and ends the process. Finished outputs stay; unfinished ones
never replace anything. Called with ``argv`` (as tests do), ``main`` leaves
signals alone and returns 130 for a KeyboardInterrupt.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType, TracebackType
from typing import Any

from rtfit import __version__, _atomic
from rtfit.errors import CfgError, ExitCode, RtfitError, UsageError, exit_statuses

COMMANDS = ("check", "convert", "render", "fit", "compare", "bench", "demo")
# ExitCode's members under the names callers have used
EXIT_OK, EXIT_BAD_INPUT, EXIT_FAILED = ExitCode.OK, ExitCode.BAD_INPUT, ExitCode.FAILED
EXIT_INTERRUPTED, EXIT_BROKEN_PIPE = ExitCode.INTERRUPTED, ExitCode.BROKEN_PIPE
EXIT_TERMINATED = ExitCode.TERMINATED
_ENDINGS = {signal.SIGINT: (ExitCode.INTERRUPTED, "interrupted"),
            signal.SIGTERM: (ExitCode.TERMINATED, "terminated")}
_STOP = b"\0"  # not a signal number: tells the watcher to return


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


class _SignalExit:
    """While active, SIGINT and SIGTERM end the process at once, outputs cleaned up."""

    def __init__(self, active: bool):
        self.active = active and threading.current_thread() is threading.main_thread()
        self.command = "rtfit"

    def __enter__(self) -> _SignalExit:
        if not self.active:
            return self
        self._read, self._write = os.pipe()
        os.set_blocking(self._write, False)
        self._old_fd = signal.set_wakeup_fd(self._write, warn_on_full_buffer=False)
        # A Python-level handler must exist for the wakeup fd to be written; it does
        # nothing, so no KeyboardInterrupt ever lands inside a library.
        self._old = {s: signal.signal(s, _note) for s in _ENDINGS}
        self._thread = threading.Thread(target=self._watch, name="rtfit-signals", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if not self.active:
            return
        signal.set_wakeup_fd(self._old_fd)
        for s, handler in self._old.items():
            signal.signal(s, handler)
        os.write(self._write, _STOP)
        self._thread.join()
        os.close(self._read)
        os.close(self._write)

    def _watch(self) -> None:
        while True:
            for number in os.read(self._read, 64):
                if number in _ENDINGS:
                    self._end(*_ENDINGS[number])
                elif number == _STOP[0]:
                    return

    def _end(self, status: int, what: str) -> None:
        _atomic.abandon()
        clear = "\r\x1b[K" if _isatty(2) else ""  # over a progress bar
        try:
            os.write(2, f"{clear}{self.command}: {what}\n".encode())
        except OSError:
            pass
        flush = threading.Thread(target=_flush_stdout, daemon=True)
        flush.start()
        flush.join(0.5)  # a reader that stopped reading must not keep us alive
        os._exit(status)


def _note(signum: int, frame: FrameType | None) -> None:
    """The Python-level handler: the watcher thread does the work."""


def _isatty(fd: int) -> bool:
    try:
        return os.isatty(fd)
    except OSError:
        return False


def _flush_stdout() -> None:
    try:
        sys.stdout.flush()
    except (OSError, ValueError):
        pass


def _error(prog: str, message: str) -> int:
    print(f"{prog}: error: {message}", file=sys.stderr)
    return ExitCode.BAD_INPUT


def _os_message(exc: OSError) -> str:
    reason = exc.strerror or str(exc)
    if exc.filename is None:
        return reason
    if exc.filename2 is not None:
        return f"{exc.filename} -> {exc.filename2}: {reason}"
    return f"{exc.filename}: {reason}"


def _run(argv: Sequence[str], signals: _SignalExit) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as done:  # --help or --version printed their text
        return done.code if isinstance(done.code, int) else ExitCode.OK
    except UsageError as exc:  # the top-level parser reports a command's stray arguments
        return _error(signals.command if exc.prog in (None, "rtfit") else exc.prog, str(exc))
    if not getattr(args, "func", None):
        return _error("rtfit", f"choose a command: {', '.join(COMMANDS)} (see rtfit --help)")
    prog = signals.command = f"rtfit {args.command}"
    try:
        status = int(args.func(args) or ExitCode.OK)
    except CfgError as exc:
        print(exc, file=sys.stderr)  # FILE:LINE:COLUMN: message, as compilers print it
        return ExitCode.BAD_INPUT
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
        return ExitCode.INTERRUPTED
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
    try:
        if argv == ["--version"]:  # answered before any command module is imported
            print(f"rtfit {__version__}")
            status = ExitCode.OK
        else:
            signals = _SignalExit(handle_signals)
            named = next((a for a in argv if not a.startswith("-")), None)
            if named in COMMANDS:  # for a signal that comes before the parser has run
                signals.command = f"rtfit {named}"
            with signals:
                status = _run(argv, signals)
        sys.stdout.flush()  # a closed pipe shows here, not at exit
        sys.stderr.flush()
        if handle_signals and "drjit" in sys.modules:
            # Every output is written and synced: skip Dr.Jit's and Mitsuba's teardown
            # at interpreter exit (a large part of a short command's time).
            os._exit(status)
        return status
    except BrokenPipeError:
        # The reader of standard output has gone (| head): say nothing, and keep the
        # interpreter's final flush from printing "Exception ignored".
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
        except (OSError, ValueError):
            pass  # standard output is not a file descriptor (captured by a caller)
        return ExitCode.BROKEN_PIPE


if __name__ == "__main__":
    sys.exit(main())
