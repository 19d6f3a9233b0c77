"""How the ``rtfit`` program ends on SIGINT and SIGTERM: at once, with one line.

:class:`SignalExit` installs a do-nothing Python handler and a wake-up pipe
(``signal.set_wakeup_fd``); a watcher thread reads the pipe, so it is woken
even while a Dr.Jit kernel, JAX or an import holds the main thread. It removes
every output still being written (``rtfit._atomic.abandon``), prints
``rtfit CMD: interrupted`` (or ``terminated``) and ends the process with status
130 (143).

This module imports nothing heavy. ``import rtfit`` calls :func:`install_early`
as its first step, which does nothing unless the running program is the
``rtfit`` script: then the handling starts before any other module of rtfit (or
numpy, Mitsuba, JAX) is imported, and a Ctrl-C during those imports ends the
process the same way. Only the interpreter's own start-up, before rtfit's first
line runs, is left to Python.

``RTFIT_REPORT_START_FD=N`` in the environment makes :func:`install_early` write
one byte to file descriptor N (and close it) once the handling is installed:
an event a test can wait for before it sends a signal.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from types import FrameType, TracebackType

from rtfit.errors import ExitCode

EXIT_INTERRUPTED = ExitCode.INTERRUPTED
EXIT_TERMINATED = ExitCode.TERMINATED
ENDINGS = {signal.SIGINT: (EXIT_INTERRUPTED, "interrupted"),
           signal.SIGTERM: (EXIT_TERMINATED, "terminated")}
PROGRAM = "rtfit"
REPORT_START_FD = "RTFIT_REPORT_START_FD"
_STOP = b"\0"  # not a signal number: tells the watcher to return
_early: SignalExit | None = None


class SignalExit:
    """While active, SIGINT and SIGTERM end the process at once, outputs cleaned up.

    ``command`` is the name printed before ``: interrupted`` (``rtfit render``).
    """

    def __init__(self, active: bool, command: str = PROGRAM):
        self.active = active and threading.current_thread() is threading.main_thread()
        self.command = command
        self._entered = False

    def __enter__(self) -> SignalExit:
        if not self.active or self._entered:  # the early one is entered once, at import
            return self
        self._entered = True
        self._read, self._write = os.pipe()
        os.set_blocking(self._write, False)
        self._old_fd = signal.set_wakeup_fd(self._write, warn_on_full_buffer=False)
        # A Python-level handler must exist for the wakeup fd to be written; it does
        # nothing, so no KeyboardInterrupt ever lands inside a library.
        self._old = {s: signal.signal(s, _note) for s in ENDINGS}
        self._thread = threading.Thread(target=self._watch, name="rtfit-signals", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if not self.active or not self._entered or self is _early:  # _early: the process
            return
        self._entered = False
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
                if number in ENDINGS:
                    self._end(*ENDINGS[number])
                elif number == _STOP[0]:
                    return

    def _end(self, status: int, what: str) -> None:
        atomic = sys.modules.get("rtfit._atomic")  # not imported yet: nothing is being written
        if atomic is not None:
            atomic.abandon()
        clear = "\r\x1b[K" if _isatty(2) else ""  # over a progress bar
        # the line is the last on stderr: what other threads write until the process ends
        # (a fit's progress, while stdout is flushed) goes to the null device
        try:
            stderr = os.dup(2)
            os.dup2(os.open(os.devnull, os.O_WRONLY), 2)
        except OSError:
            stderr = 2
        try:
            os.write(stderr, f"{clear}{self.command}: {what}\n".encode())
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
        if sys.stdout is not None:
            sys.stdout.flush()
    except (OSError, ValueError):
        pass


def command_name(argv: list[str], commands: tuple[str, ...] | None = None) -> str:
    """``rtfit CMD`` for the first argument that is not an option (and is one of
    ``commands`` when given), else ``rtfit``."""
    named = next((a for a in argv if not a.startswith("-")), None)
    if named is None or (commands is not None and named not in commands):
        return PROGRAM
    return f"{PROGRAM} {named}"


def occupy_closed_descriptors() -> None:
    """Open /dev/null on standard input, output or error where the process was started
    without them, so that no file opened later takes their number (and a library's
    ``printf`` cannot write into it). ``sys.stdout`` stays None where Python left it so."""
    for fd in (0, 1, 2):
        try:
            os.fstat(fd)
        except OSError:
            try:
                null = os.open(os.devnull, os.O_RDWR)
            except OSError:
                return
            if null != fd:
                os.dup2(null, fd)
                os.close(null)


def _started_as_program() -> bool:
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    return isinstance(path, str) and os.path.basename(path) == PROGRAM


def install_early() -> None:
    """Start the signal handling now if this process is the ``rtfit`` program."""
    global _early
    if _early is not None or not _started_as_program():
        return
    if threading.current_thread() is not threading.main_thread():
        return
    occupy_closed_descriptors()
    _early = SignalExit(True, command_name(sys.argv[1:]))
    _early.__enter__()
    fd = os.environ.get(REPORT_START_FD)
    if fd is not None and fd.isdigit():
        try:
            os.write(int(fd), b"s")
            os.close(int(fd))
        except OSError:
            pass


def early() -> SignalExit | None:
    """The handling :func:`install_early` started, or None."""
    return _early
