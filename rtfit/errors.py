"""rtfit's exceptions: one class per failure, each a subclass of RtfitError.

The command line prints ``str(error)`` as one line and exits with status 1.
"""

from __future__ import annotations

from typing import Any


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
    """Raised when a scene model built in Python breaks a rule of the .cfg format (SPEC 1)."""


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
