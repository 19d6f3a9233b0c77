"""Every named choice rtfit offers, defined once: a ``Literal`` type, its values, its default.

The integrator, the translator, the fit, the CLI's ``choices=`` and ``default=`` and
the docs read these tuples and ``DEFAULT_*`` values; :func:`check` is the one
validation of a choice.
"""

from __future__ import annotations

from typing import Literal, get_args

Fresnel = Literal["schlick", "exact"]
Branching = Literal["deterministic", "stochastic"]
Falloff = Literal["none", "inverse_square"]
Solver = Literal["lm", "gauss-newton", "dogleg", "bfgs", "adam"]
Jacobian = Literal["fd", "ad"]
Loss = Literal["l2", "huber", "cauchy"]
Exposure = Literal["fixed", "free"]
ReadTransfer = Literal["auto", "srgb", "linear"]  # decoding a target image
WriteTransfer = Literal["linear", "srgb"]  # encoding an 8-bit output
RayOffset = Literal["relative", "mitsuba"]  # secondary-ray origins (integrator docs)
Precision = Literal["single", "double"]  # the primal kernel's floating-point values

FRESNELS: tuple[str, ...] = get_args(Fresnel)
BRANCHINGS: tuple[str, ...] = get_args(Branching)
FALLOFFS: tuple[str, ...] = get_args(Falloff)
SOLVERS: tuple[str, ...] = get_args(Solver)
JACOBIANS: tuple[str, ...] = get_args(Jacobian)
LOSSES: tuple[str, ...] = get_args(Loss)
EXPOSURES: tuple[str, ...] = get_args(Exposure)
READ_TRANSFERS: tuple[str, ...] = get_args(ReadTransfer)
WRITE_TRANSFERS: tuple[str, ...] = get_args(WriteTransfer)
RAY_OFFSETS: tuple[str, ...] = get_args(RayOffset)
PRECISIONS: tuple[str, ...] = get_args(Precision)

# The defaults of the fit's choices (the scene's and renderer's are at the end).
DEFAULT_SOLVER = "lm"
DEFAULT_JACOBIAN = "fd"
DEFAULT_LOSS = "l2"
DEFAULT_EXPOSURE = "fixed"
DEFAULT_READ_TRANSFER = "auto"
DEFAULT_WRITE_TRANSFER = "linear"

def check(name: str, value: object, choices: tuple[str, ...],
          error: type[Exception] = ValueError) -> str:
    """``value`` when it is one of ``choices``; otherwise ``error`` with one clear line.

    Examples:
        >>> check("fresnel", "exact", FRESNELS)
        'exact'
        >>> check("fresnel", "fresh", FRESNELS)
        Traceback (most recent call last):
        ...
        ValueError: fresnel must be one of schlick, exact, not 'fresh'
    """
    if not isinstance(value, str) or value not in choices:
        raise error(f"{name} must be one of {', '.join(choices)}, not {value!r}")
    return value


DEFAULT_FRESNEL = "schlick"
DEFAULT_BRANCHING = "deterministic"
DEFAULT_RAY_OFFSET = "relative"
DEFAULT_PRECISION = "single"
DEFAULT_FALLOFF = "none"
