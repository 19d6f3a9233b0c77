"""How to fit: :class:`FitOptions`, whose fields' ``metadata`` (:func:`option`) is the one home of
what each accepts: ``FitOptions`` checks its values against it, and ``rtfit fit`` builds its options
from it (flag, help, default, range, choices). This module imports nothing heavy, so the command
line can read it while it builds its parser."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from rtfit import modes, seeds
from rtfit.errors import ParameterError
from rtfit.scene import is_integer

#: The model's samples per pixel for photos (8-bit targets) and free exposures.
PHOTO_SPP = 16
#: Pixel-integrated fits run on a box-downsampled copy of at most this many pixels.
FIT_PIXELS = 320 * 240
MAX_SPP = 4096
MAX_PATTERNS = 64
MAX_VALLEY_PATTERNS = 64


def option(default: Any, help: str | tuple[str, str] | None = None, *,
           flag: str | tuple[str, str] | None = None,
           metavar: str | None = None, range: tuple[int, int | None] | None = None,
           choices: tuple[str, ...] | None = None, optional: bool = False,
           real: bool = False) -> Any:
    """A :class:`FitOptions` field: ``default`` with what it accepts and how ``rtfit fit``
    offers it: ``help`` (``{default}`` replaced; None: no command-line option), ``flag``
    (default ``--field-name``; a pair ``(on, off)`` of exclusive flags for a
    True/False/"auto" field, ``help`` then a pair too), ``metavar``, an integer's
    ``range`` ``(low, high)`` (high None: no limit), a string's ``choices``, ``optional``
    (None allowed too) and ``real`` (None or a finite number >= 0)."""
    meta = {"help": help, "flag": flag, "metavar": metavar, "range": range,
            "choices": choices, "optional": optional, "real": real}
    return dataclasses.field(default=default, metadata=meta)


@dataclass(frozen=True)
class FitOptions:
    """How to fit (immutable; every field is also a keyword of :func:`rtfit.fit`, and the
    ``help`` of each field says what it does). Beyond that help:

    Attributes:
        solver: also an optimistix solver object (``"adam"``: a first-order baseline).
        jacobian: :mod:`rtfit.fitting._model`.
        loss_scale: δ of the robust losses (linear units); default 2 % of the target's
            99th percentile.
        downsample: fit a k×k box-downsampled copy (k divides the size); None: for
            pixel-integrated models the smallest k leaving at most :data:`FIT_PIXELS`
            pixels, else 1.
        patterns: for the final renders and Jacobians of pixel-integrated models.
        coarse: ``"auto"``: solve a 2×-downsampled, 4×-fewer-sample copy first when the
            full problem is expensive; True/False force it.
        diagnose: estimate noise and look for model mismatch after the fit.
        noise: None: :func:`rtfit.fitting._diagnose.target_noise`.
        ray_offset: :mod:`rtfit.integrator`; valley_patterns: :mod:`rtfit.fitting._valley`.
    """

    solver: Any = option(modes.DEFAULT_SOLVER, "solver of the search (default {default}: "
                         "Levenberg-Marquardt)", flag="--method", choices=modes.SOLVERS)
    jacobian: str = option(modes.DEFAULT_JACOBIAN, "finite differences (default) or Dr.Jit "
                           "AD (edges included)", choices=modes.JACOBIANS)
    fresnel: str = option(modes.DEFAULT_FRESNEL, "Fresnel term of dielectrics (default "
                          "{default})", choices=modes.FRESNELS)
    spp: int | None = option(None, "samples per pixel of the model (default 1 for float "
                             "targets with a fixed exposure, again at "
                             f"{PHOTO_SPP} if it cannot match them; else {PHOTO_SPP})",
                             metavar="N", range=(1, MAX_SPP), optional=True)
    transfer: str = option(modes.DEFAULT_READ_TRANSFER, "decoding of the target (default "
                           "{default}: its metadata; 8-bit without metadata is sRGB)",
                           choices=modes.READ_TRANSFERS)
    exposure: str = option(modes.DEFAULT_EXPOSURE, "fit an unknown gain on the render "
                           "(free) or not (default {default})", choices=modes.EXPOSURES)
    loss: str = option(modes.DEFAULT_LOSS, "per-value loss (default {default}; huber/cauchy "
                       "resist outliers)", choices=modes.LOSSES)
    loss_scale: float | None = option(None)
    scan: bool | str = option("auto", flag=("--scan", "--no-scan"), help=(
        "scan each fitted eta over [1.02, 3] before solving (default: only when the first "
        "solve leaves the residual far above noise)", "never scan eta"))
    downsample: int | None = option(None, range=(1, None), optional=True)
    max_steps: int = option(64, "step budget of each solver stage (default {default})",
                            metavar="N", range=(1, 100_000))
    seed: int = option(0, "seed of the model's sample patterns (default {default}; fits "
                       "with seeds less than 2**20 apart share none)",
                       metavar="S", range=(0, seeds.SEED_RANGE - 1))
    patterns: int = option(2, "sample patterns the final renders average (default "
                           "{default}; their spread is the model's own error)", metavar="N",
                           range=(1, MAX_PATTERNS))
    coarse: bool | str = option("auto")
    diagnose: bool = option(True)
    ray_offset: str = option(modes.DEFAULT_RAY_OFFSET, "where the model's secondary rays "
                             "start (default {default}: rtfit's; mitsuba: stock Mitsuba's, "
                             "for targets that stock Mitsuba rendered)",
                             choices=modes.RAY_OFFSETS)
    prefilter: bool = option(False, flag=("--prefilter", "--no-prefilter"), help=(
        "pixel-integrated models read checkers box-filtered over each sample's cell and "
        "share spheres' rims with twin rays: less noise, and no staircase where checker "
        "borders or rims move, at a higher cost per render",
        "read checkers point by point (the default)"))
    valley_patterns: int = option(16, "sample patterns of the valley search "
                                  "that ends a fit whose parameters correlate beyond 0.95 "
                                  "(default {default}; 0: no search)", metavar="N",
                                  range=(0, MAX_VALLEY_PATTERNS))

    noise: float | None = option(None, "the target's noise, sigma per value in linear units "
                                 "(default: estimated from the target)", metavar="SIGMA",
                                 real=True)
    target_spp: int | None = option(None, "the target is a render with N samples per pixel: "
                                    "its noise is the model's sampling error at N (the model "
                                    f"then renders {PHOTO_SPP} spp unless --spp says)",
                                    metavar="N", range=(1, MAX_SPP), optional=True)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value, meta = getattr(self, f.name), f.metadata
            if meta["choices"] is not None and not (f.name == "solver"
                                                    and not isinstance(value, str)):
                modes.check(f.name, value, meta["choices"], ParameterError)
            if meta["range"] is not None and not (value is None and meta["optional"]):
                low, high = meta["range"]
                if not (is_integer(value) and low <= value and (high is None or value <= high)):
                    kind = {0: "a non-negative", 1: "a positive"}.get(low, "an")
                    limits = f" {low}..{high}" if high is not None else (
                        f" >= {low}" if low > 1 else "")
                    raise ParameterError(f"{f.name} must be {kind} integer{limits}, not {value!r}")
                object.__setattr__(self, f.name, int(value))  # a numpy integer kept as int
        if self.noise is not None and (isinstance(self.noise, bool) or not isinstance(
                self.noise, int | float) or not math.isfinite(self.noise) or self.noise < 0):
            raise ParameterError(f"noise must be a finite number >= 0, not {self.noise!r}")
        if self.loss_scale is not None and not (isinstance(self.loss_scale, int | float)
                                                and math.isfinite(self.loss_scale)
                                                and self.loss_scale > 0):
            raise ParameterError(f"loss_scale must be a positive number, not {self.loss_scale!r}")
        for name in ("scan", "coarse"):
            if getattr(self, name) not in (True, False, "auto"):
                raise ParameterError(f"{name} must be True, False or 'auto', not "
                                     f"{getattr(self, name)!r}")
        for name in ("diagnose", "prefilter"):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(f"{name} must be True or False, not "
                                     f"{getattr(self, name)!r}")

    @classmethod
    def fields(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))


# Every seed a fit's options can ask for lies in its seed plan's blocks.
assert MAX_PATTERNS <= seeds.PLAN["pattern"].size
assert MAX_VALLEY_PATTERNS <= seeds.PLAN["valley"].size
