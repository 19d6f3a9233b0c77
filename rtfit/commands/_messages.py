"""What the command line prints for the library's words: one line, in option spellings.

The library's messages name its keyword arguments (``jacobian='fd'``,
``allow_no_glass=True``); :func:`cli_text` rewrites each one that is an option of
the running command to its spelling there (``--jacobian fd``,
``--allow-no-glass``). Warnings become ``rtfit CMD: warning: message`` lines on
standard error (:func:`warnings_as_lines`), not Python's ``FILE:LINE: Category``
form. :class:`NamedStreams` makes a failed write to standard output an OSError
that names it (``standard output: No space left on device``).

Example:
    >>> use_options({"--jacobian"})
    >>> cli_text("geometry needs jacobian='fd'")
    'geometry needs --jacobian fd'
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import sys
import warnings
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TextIO

_options: frozenset[str] = frozenset()
# name='value' or name=True, perhaps followed by the option already spelled out: " (--name)"
_KEYWORD = re.compile(r"\b([a-z][a-z0-9_]*)=(?:'([^']*)'|(True))(?: \((--[a-z0-9-]+)\))?")
_TREE_ADVICE = re.compile(r"; lower max_depth.*$")


def use_options(options: Iterable[str]) -> None:
    """The option strings of the running command (what :func:`cli_text` may name)."""
    global _options
    _options = frozenset(options)


def option_words(text: str) -> str:
    """``text`` with its keyword arguments spelled as the command's options (its layout
    kept: for tables)."""

    def spelled(m: re.Match[str]) -> str:
        option = "--" + m.group(1).replace("_", "-")
        if option not in _options:
            return m.group(0)
        return option if m.group(3) else f"{option} {m.group(2)}"

    return _KEYWORD.sub(spelled, str(text))


def cli_text(text: str) -> str:
    """``text`` on one line, its keyword arguments spelled as the command's options."""
    return " ".join(option_words(text).split())


def _tree_advice() -> str:
    """What the running command offers against a ray tree that grows too large."""
    ways = [way for option, way in (("--max-depth", "lower --max-depth"),
                                    ("--branching", "use --branching stochastic"),
                                    ("--cutoff", "set --cutoff"))
            if option in _options]
    if not ways:
        return "; lower the scene's max_depth"
    return "; " + (ways[0] if len(ways) == 1 else ", ".join(ways[:-1]) + " or " + ways[-1])


def warning_text(category: type[Warning], message: Any) -> str:
    """One line for a warning, its advice in the running command's options."""
    text = " ".join(str(message).split())
    if category.__name__ == "RayTreeWarning" and _TREE_ADVICE.search(text):
        text = _TREE_ADVICE.sub("", text) + _tree_advice()  # the library's advice: its kwargs
    return cli_text(text)


@contextlib.contextmanager
def warnings_as_lines(prog: Callable[[], str]) -> Iterator[None]:
    """While active, each warning shown is one line ``PROG: warning: message`` on stderr."""

    def show(message: Any, category: type[Warning], filename: str, lineno: int,
             file: TextIO | None = None, line: str | None = None) -> None:
        print(f"{prog()}: warning: {warning_text(category, message)}", file=sys.stderr)

    saved = warnings.showwarning
    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = saved


class _Named:
    """A standard stream whose first OSError names it; later writes are dropped, and so is
    what could not be written (the descriptor then points at /dev/null, so that the
    interpreter's last flush stays quiet). A missing stream (``>&-``) reads as closed."""

    def __init__(self, stream: TextIO | None, name: str, swallow: bool):
        self._stream = stream
        self._name = name
        self._swallow = swallow  # standard error: there is nowhere left to report to
        self._failed = False
        self.error: OSError | None = None  # the first failure, as raised (named)

    def _call(self, method: str, *args: Any) -> Any:
        if self._failed:
            return None
        try:
            if self._stream is None:
                if method == "flush":
                    return None
                raise OSError(errno.EBADF, os.strerror(errno.EBADF))
            return getattr(self._stream, method)(*args)
        except OSError as exc:
            self._failed = True
            self._to_null()
            if self._swallow:
                return None
            if not isinstance(exc, BrokenPipeError):
                exc = OSError(exc.errno, exc.strerror or str(exc), self._name)
            self.error = exc
            raise exc from None

    def _to_null(self) -> None:
        try:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, self._stream.fileno())  # type: ignore[union-attr]
            os.close(null)
        except (OSError, ValueError, AttributeError):
            pass  # not a file descriptor (a caller captures it)

    def write(self, text: str) -> Any:
        return self._call("write", text)

    def flush(self) -> None:
        self._call("flush")

    def isatty(self) -> bool:
        return self._stream is not None and not self._failed and self._stream.isatty()

    def __getattr__(self, name: str) -> Any:
        if self._stream is None:
            raise AttributeError(name)
        return getattr(self._stream, name)


class NamedStreams:
    """While active, ``sys.stdout`` and ``sys.stderr`` are :class:`_Named` wrappers."""

    def __enter__(self) -> NamedStreams:
        self._saved = (sys.stdout, sys.stderr)
        self.stdout = _Named(sys.stdout, "standard output", swallow=False)
        sys.stdout = self.stdout  # type: ignore[assignment]
        sys.stderr = _Named(sys.stderr, "standard error", swallow=True)  # type: ignore
        return self

    def unreported(self) -> OSError | None:
        """A failed write to standard output that its writer swallowed (argparse does for
        ``--help``), other than a closed pipe; None if there was none."""
        error = self.stdout.error
        return None if error is None or isinstance(error, BrokenPipeError) else error

    def __exit__(self, *exc: object) -> None:
        sys.stdout, sys.stderr = self._saved
