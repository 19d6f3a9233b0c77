"""rtfit's exceptions (one class per failure, each a subclass of RtfitError) and exit codes.

The command line prints ``str(error)`` as one line and exits with
:attr:`ExitCode.BAD_INPUT`; :class:`ExitCode` is the one table of its exit statuses.
"""

from __future__ import annotations

import enum
import signal
from typing import Any


class ExitCode(enum.IntEnum):
    """The exit statuses of every ``rtfit`` command (:data:`EXIT_MEANINGS` in short words).

    ===========  ===  ==============================================================
    OK           0    success
    BAD_INPUT    1    bad input or a file that cannot be read or written; one line on
                      standard error: ``FILE:LINE:COLUMN: message`` for a malformed
                      .cfg, otherwise ``rtfit CMD: error: message`` (argument errors
                      included)
    FAILED       3    the work ran but its result failed: the fit did not converge or
                      left a parameter unconstrained; the comparison found an
                      unexpected difference
    INTERRUPTED  130  interrupted (SIGINT, Ctrl-C): ``rtfit CMD: interrupted``
    BROKEN_PIPE  141  standard output was closed by its reader
                      (``rtfit check … | head -1``); nothing more is printed
                      (``--help``, which argparse prints, stays 0). Files are
                      written before anything is printed about them, so a
                      fit's or a render's outputs are kept
    TERMINATED   143  terminated (SIGTERM): ``rtfit CMD: terminated``
    ===========  ===  ==============================================================
    """

    OK = 0
    BAD_INPUT = 1
    FAILED = 3
    INTERRUPTED = 128 + signal.SIGINT
    BROKEN_PIPE = 128 + signal.SIGPIPE
    TERMINATED = 128 + signal.SIGTERM


#: What each exit status means, in the words of ``rtfit --help``.
EXIT_MEANINGS: dict[ExitCode, str] = {
    ExitCode.OK: "success",
    ExitCode.BAD_INPUT: "bad input or unreadable/unwritable file",
    ExitCode.FAILED: "a fit that did not converge or a comparison that failed",
    ExitCode.INTERRUPTED: "interrupted (Ctrl-C)",
    ExitCode.BROKEN_PIPE: "standard output closed by its reader",
    ExitCode.TERMINATED: "terminated (SIGTERM)",
}


def exit_statuses(meanings: dict[ExitCode, str] | None = None) -> str:
    """``exit status: 0 success, 1 …`` for a help text: ``meanings`` (a command's own words,
    in their order) or else every status of :data:`EXIT_MEANINGS`."""
    table = EXIT_MEANINGS if meanings is None else meanings
    return "exit status: " + ", ".join(f"{int(code)} {text}" for code, text in table.items())


class RtfitError(Exception):
    """Base class of every error rtfit raises on purpose."""


class UsageError(RtfitError, ValueError):
    """Raised when command-line arguments are invalid (printed as one line, exit status 1).

    Attributes:
        prog: the command that was given them (``"rtfit render"``), or None.
    """

    def __init__(self, message: str, prog: str | None = None):
        super().__init__(message)
        self.prog = prog


class ArgumentError(RtfitError, TypeError):
    """Raised when a function is given an argument of the wrong type (a path where a Scene
    is needed, a number where text is)."""


class LLVMNotFoundError(RtfitError, RuntimeError):
    """Raised when no libLLVM >= 17 exists for Dr.Jit's CPU backend."""


class CfgError(RtfitError, ValueError):
    """Raised when a .cfg scene file is malformed.

    Attributes:
        filename: the file name (``"<string>"`` for text without one).
        line: 1-based line number.
        column: 1-based column number.
        reason: the message without the ``FILE:LINE:COLUMN:`` prefix.
    """

    def __init__(self, reason: str, filename: str | None, line: int, column: int):
        self.filename = filename if filename is not None else "<string>"
        self.line = line
        self.column = column
        self.reason = reason
        super().__init__(f"{self.filename}:{line}:{column}: {reason}")


class SceneError(RtfitError, ValueError):
    """Raised when a scene model built in Python breaks a rule of the .cfg format
    (scenes/README.md §1)."""


class ImageError(RtfitError, OSError):
    """Raised when an image cannot be read or written, or does not match what is needed."""


class TranslationError(RtfitError, ValueError):
    """Raised when a scene cannot be expressed in the requested Mitsuba form."""


class RenderError(RtfitError, RuntimeError):
    """Raised when a render is asked for with invalid options (variant, spp, size, modes)."""


class ParameterError(RtfitError, KeyError):
    """Raised when a parameter name does not exist or a value is out of range."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class FitError(RtfitError, RuntimeError):
    """Raised when a fit fails; ``.result`` holds the FitResult reached so far."""

    def __init__(self, message: str, result: Any = None):
        super().__init__(message)
        self.result = result


class ConvergenceError(FitError):
    """Raised when a fit does not converge within its step budget or the solver fails."""


class IdentifiabilityError(FitError):
    """Raised when the target image does not constrain a requested parameter."""


class ReferenceProgramError(RtfitError, RuntimeError):
    """Raised when the C++ reference program cannot be built or fails to run."""


class CompareError(RtfitError, ValueError):
    """Raised when a scene cannot be compared (e.g. no glass, or inexpressible in stock plugins)."""


class MissingExtraError(RtfitError, ImportError):
    """Raised when a feature needs a package of an optional extra that is not installed."""


def require_matplotlib() -> None:
    """Raise :class:`MissingExtraError` (one line) unless matplotlib can be imported."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise MissingExtraError("charts and figures need matplotlib: "
                                "pip install 'rtfit[bench]'") from None
