"""Argument checks shared by the commands: argparse ``type=`` converters and one error path.

Each converter turns the text of one option into its value or raises
``argparse.ArgumentTypeError`` with a short reason; ``rtfit.cli`` prints it as one
line, ``rtfit CMD: error: argument OPTION: reason``, and exits with status 1
(:data:`EXIT_BAD_INPUT`), the same as for every :class:`rtfit.errors.RtfitError`.
Named choices come from :mod:`rtfit.modes` (``choices=modes.FRESNELS``).

Output converters check, before any work, what can be known about a destination:
its extension, that its directory exists and is writable, that it is not a
directory; :func:`distinct` then refuses an output that is one of the inputs.

Example:
    >>> size("320x240")
    (320, 240)
    >>> integer(1, 64)("0")
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: must be an integer 1..64, not '0'
"""

from __future__ import annotations

import argparse
import os
import re
from collections.abc import Callable, Iterable, Mapping

from rtfit import _atomic
from rtfit.errors import UsageError

EXIT_BAD_INPUT = 1
MAX_SIZE = 16384  # image width and height 1..16384 (scenes/README.md §1.2)
MAX_SEED = 2**32 - 1
MAX_INT = 2**31 - 1


def _named(name: str, convert: Callable[[str], object]) -> Callable[[str], object]:
    convert.__name__ = name  # argparse names the type in some messages
    return convert


def integer(low: int, high: int = MAX_INT) -> Callable[[str], int]:
    """A converter to an integer in ``low..high`` (decimal digits with an optional sign)."""

    def convert(text: str) -> int:
        if not re.fullmatch(r"\s*[+-]?\d+\s*", text) or not low <= int(text) <= high:
            raise argparse.ArgumentTypeError(f"must be an integer {low}..{high}, not {text!r}")
        return int(text)

    return _named(f"integer {low}..{high}", convert)  # type: ignore[return-value]


seed = integer(0, MAX_SEED)
"""A random seed, 0..2³²−1."""


def one_of(values: Iterable[str]) -> Callable[[str], str]:
    """A converter to one of ``values``: ``choices=`` for ``nargs="*"``, which argparse 3.11
    checks against its empty default."""
    allowed = tuple(values)

    def convert(text: str) -> str:
        if text not in allowed:
            raise argparse.ArgumentTypeError(
                f"invalid choice: {text!r} (choose from {', '.join(allowed)})")
        return text

    return _named("choice", convert)  # type: ignore[return-value]


def size(text: str) -> tuple[int, int]:
    """``WxH`` (each 1..16384) as ``(width, height)``."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m or not all(1 <= int(v) <= MAX_SIZE for v in m.groups()):
        raise argparse.ArgumentTypeError(
            f"must be WxH with width and height 1..{MAX_SIZE} (e.g. 320x240), not {text!r}")
    return int(m.group(1)), int(m.group(2))


def output_file(extensions: Iterable[str] | None = None, what: str = "file"
                ) -> Callable[[str], str]:
    """A converter for a file to write: the extension is one of ``extensions`` (any when
    None), its directory exists and is writable, and it is not a directory."""
    allowed = None if extensions is None else tuple(e.lower() for e in extensions)

    def convert(text: str) -> str:
        if not text:
            raise argparse.ArgumentTypeError(f"an empty {what} name")
        ext = os.path.splitext(text)[1].lower()
        if allowed is not None and ext not in allowed:
            raise argparse.ArgumentTypeError(
                f"{text}: unknown {what} extension {ext or '(none)'!r}; "
                f"supported: {', '.join(allowed)}")
        problem = _atomic.target_problem(text)
        if problem is not None:
            raise argparse.ArgumentTypeError(f"{text}: {problem}")
        return text

    return _named(what, convert)  # type: ignore[return-value]


def output_directory(text: str) -> str:
    """A directory to write into: it exists or can be created, and is writable."""
    if not text:
        raise argparse.ArgumentTypeError("an empty directory name")
    problem = _atomic.directory_problem(text)
    if problem is not None:
        raise argparse.ArgumentTypeError(f"{text}: {problem}")
    return text


def convert(option: str, converter: Callable[[str], object], text: str) -> object:
    """``converter(text)`` for a value that did not come through argparse (a derived
    default), with its error as a UsageError in argparse's words."""
    try:
        return converter(text)
    except argparse.ArgumentTypeError as exc:
        raise UsageError(f"argument {option}: {exc}") from None


def _same(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:  # one does not exist (yet): compare where they would be
        return os.path.realpath(a) == os.path.realpath(b)


def distinct(inputs: Mapping[str, str | os.PathLike[str] | None],
             outputs: Mapping[str, str | os.PathLike[str] | None]) -> None:
    """Refuse an output that is one of the inputs, or the same file as another output.

    The mappings go from what the user typed (``"--json"``, ``"SCENE.cfg"``) to a path;
    None entries (options not given) are skipped.

    Raises:
        UsageError: two of them name the same file.
    """
    given_in = {k: os.fspath(v) for k, v in inputs.items() if v is not None}
    given_out = {k: os.fspath(v) for k, v in outputs.items() if v is not None}
    for out_name, out in given_out.items():
        for in_name, src in given_in.items():
            if _same(out, src):
                raise UsageError(f"{out_name} {out} is the {in_name} input; "
                                 "refusing to overwrite it")
    names = list(given_out.items())
    for i, (a_name, a) in enumerate(names):
        for b_name, b in names[i + 1:]:
            if _same(a, b):
                raise UsageError(f"{a_name} and {b_name} name the same file {a}")
