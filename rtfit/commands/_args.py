"""Options and argument checks shared by the commands: argparse ``type=`` converters,
the options several commands offer (``add_*``), and one error path.

Each converter turns the text of one option into its value or raises
``argparse.ArgumentTypeError`` with a short reason; ``rtfit.cli`` prints it as one
line, ``rtfit CMD: error: argument OPTION: reason``, and exits with status 1
(:attr:`ExitCode.BAD_INPUT`), the same as for every :class:`rtfit.errors.RtfitError`.
Named choices and their defaults come from :mod:`rtfit.modes`; an option that several
commands offer (``--spp``, ``--seed``, ``--fresnel``, ``--branching``, ``--ray-offset``,
``--max-depth``, ``--size``, ``--variant``, ``--transfer``, ``-q``/``--quiet``) is
defined once here, and ``rtfit fit``'s model options come from the metadata of
:class:`rtfit.fitting.FitOptions`' fields (:func:`add_fields`).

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
import dataclasses
import math
import os
import re
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from rtfit import _atomic, modes, seeds
from rtfit import scene as sc
from rtfit.errors import ExitCode, UsageError

EXIT_BAD_INPUT = ExitCode.BAD_INPUT
MAX_SIZE = sc.MAX_IMAGE
MAX_SEED = seeds.SEED_RANGE - 1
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


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, not {text!r}")
    return value


non_negative = _named("number >= 0", _non_negative)
"""A converter to a finite number >= 0."""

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
    """``WxH`` as ``(width, height)``: decimal integers 1..16384 without leading zeros or
    spaces, and a lowercase ``x``."""
    m = re.fullmatch(r"([1-9][0-9]*)x([1-9][0-9]*)", text)
    if not m or not all(int(v) <= MAX_SIZE for v in m.groups()):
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


# --- options several commands offer ------------------------------------------------------

def add_quiet(p: argparse.ArgumentParser, what: str = "no progress output") -> None:
    """``-q``/``--quiet``; ``what`` says what it leaves out."""
    p.add_argument("-q", "--quiet", action="store_true", help=what)


def add_spp(p: argparse.ArgumentParser, *, default: int, help: str, low: int = 1,
            high: int = MAX_INT) -> None:
    """``--spp N``: samples per pixel in ``low..high``."""
    p.add_argument("--spp", default=default, metavar="N", type=integer(low, high), help=help)


def add_seed(p: argparse.ArgumentParser) -> None:
    """``--seed S``: the render's random seed."""
    p.add_argument("--seed", default=0, metavar="S", type=seed,
                   help=f"random seed 0..{MAX_SEED} (default 0)")


def add_fresnel(p: argparse.ArgumentParser, of: str = "dielectrics",
                default: str | None = modes.DEFAULT_FRESNEL, help: str | None = None) -> None:
    """``--fresnel``: the Fresnel term (:data:`rtfit.modes.FRESNELS`)."""
    p.add_argument("--fresnel", default=default, choices=modes.FRESNELS,
                   help=help or f"Fresnel term of {of} (default {modes.DEFAULT_FRESNEL})")


def add_branching(p: argparse.ArgumentParser, default: str | None = modes.DEFAULT_BRANCHING,
                  help: str | None = None) -> None:
    """``--branching``: both dielectric branches or one (:data:`rtfit.modes.BRANCHINGS`)."""
    p.add_argument("--branching", default=default, choices=modes.BRANCHINGS,
                   help=help or "trace both dielectric branches, or one chosen by F (default "
                                f"{modes.DEFAULT_BRANCHING})")


def add_ray_offset(p: argparse.ArgumentParser, help: str | None = None) -> None:
    """``--ray-offset``: where secondary rays start (:data:`rtfit.modes.RAY_OFFSETS`)."""
    p.add_argument("--ray-offset", default=modes.DEFAULT_RAY_OFFSET, choices=modes.RAY_OFFSETS,
                   help=help or f"where secondary rays start (default {modes.DEFAULT_RAY_OFFSET}: "
                                "rtfit's; mitsuba: as stock Mitsuba does)")


def add_precision(p: argparse.ArgumentParser) -> None:
    """``--precision``: the kernel's arithmetic (:data:`rtfit.modes.PRECISIONS`)."""
    p.add_argument("--precision", default=modes.DEFAULT_PRECISION, choices=modes.PRECISIONS,
                   help=f"the kernel's arithmetic (default {modes.DEFAULT_PRECISION}: float32; "
                        "double: float64, slower, for ill-conditioned scenes)")


def add_max_depth(p: argparse.ArgumentParser, what: str = "recursion depth limit",
                  note: str = "") -> None:
    """``--max-depth D``: 0..:data:`rtfit.scene.MAX_DEPTH`, default the scene's."""
    p.add_argument("--max-depth", default=None, metavar="D",
                   type=integer(0, sc.MAX_DEPTH),
                   help=f"{what} 0..{sc.MAX_DEPTH} ({note}default: the scene's max_depth)")


def add_size(p: argparse.ArgumentParser) -> None:
    """``--size WxH``: the image size (:func:`size`)."""
    p.add_argument("--size", default=None, metavar="WxH", type=size,
                   help=f"image size in pixels, each 1..{MAX_SIZE} (default: the scene's "
                        "image statement)")


def add_variant(p: argparse.ArgumentParser) -> None:
    """``--variant``: the Mitsuba variant."""
    from rtfit import _mitsuba

    p.add_argument("--variant", default=None, choices=_mitsuba.SUPPORTED_VARIANTS,
                   help=f"Mitsuba variant (default {_mitsuba.DEFAULT_VARIANT})")


def add_write_transfer(p: argparse.ArgumentParser) -> None:
    """``--transfer``: the encoding of 8-bit outputs (:data:`rtfit.modes.WRITE_TRANSFERS`)."""
    p.add_argument("--transfer", default=None, choices=modes.WRITE_TRANSFERS,
                   help=f"transfer of 8-bit outputs (default {modes.DEFAULT_WRITE_TRANSFER}, "
                        "the course convention)")


def add_fields(p: argparse.ArgumentParser, cls: type) -> tuple[str, ...]:
    """An option for each field of the dataclass ``cls`` whose metadata has a ``help``
    (see :func:`rtfit.fitting._options.option`): its flag, help, default, range or
    choices. Returns the fields' names (the namespace's ``dest`` of each)."""
    names = []
    for f in dataclasses.fields(cls):
        meta = f.metadata
        if meta.get("help") is None:
            continue
        names.append(f.name)
        flag = meta["flag"] or "--" + f.name.replace("_", "-")
        if isinstance(flag, tuple):  # (on, off): True / False, the default otherwise
            on_help, off_help = meta["help"]
            group = p.add_mutually_exclusive_group()
            group.add_argument(flag[0], action="store_const", const=True, dest=f.name,
                               default=f.default, help=on_help)
            group.add_argument(flag[1], action="store_const", const=False, dest=f.name,
                               help=off_help)
            continue
        kwargs: dict[str, Any] = {"dest": f.name, "default": f.default,
                                  "help": meta["help"].replace("{default}", str(f.default))}
        if meta["choices"] is not None:
            kwargs["choices"] = meta["choices"]
        if meta.get("real"):
            kwargs["type"] = non_negative
            kwargs["metavar"] = meta["metavar"]
        if meta["range"] is not None:
            low, high = meta["range"]
            kwargs["type"] = integer(low, MAX_INT if high is None else high)
            kwargs["metavar"] = meta["metavar"]
        p.add_argument(flag, **kwargs)
    return tuple(names)
