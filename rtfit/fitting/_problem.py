"""The immutable description of a fit: :class:`FitOptions` and :class:`FitProblem`."""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtfit import modes
from rtfit.errors import ParameterError
from rtfit.fitting import _steps
from rtfit.fitting._params import FitParameter, initial_values, resolve
from rtfit.fitting._targets import Target, box, box_all, factor, load_mask, load_target
from rtfit.scene import Scene, is_integer

#: The model's samples per pixel for photos (8-bit targets) and free exposures.
PHOTO_SPP = 16
#: Pixel-integrated fits run on a box-downsampled copy of at most this many pixels.
FIT_PIXELS = 320 * 240
MAX_REFITS = 64
VALLEY_PATTERNS = 16
MAX_VALLEY_PATTERNS = 64


class FitWarning(UserWarning):
    """Base class of the warnings :func:`rtfit.fit` gives."""


class TargetSizeWarning(FitWarning):
    """The target's size or aspect ratio differs from the scene camera's image."""


class IdentifiabilityWarning(FitWarning):
    """The target does not constrain a parameter (or a combination of parameters)."""


class MismatchWarning(FitWarning):
    """The fitted render does not match the target within its noise."""


def _positive_int(name: str, value: Any, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if not is_integer(value) or value < 1:
        raise ParameterError(f"{name} must be a positive integer, not {value!r}")


@dataclass(frozen=True)
class FitOptions:
    """How to fit (immutable; every field is also a keyword of :func:`rtfit.fit`).

    Attributes:
        solver: ``"lm"`` (Levenberg–Marquardt, default), ``"gauss-newton"``,
            ``"dogleg"``, ``"bfgs"``, ``"adam"`` (a first-order baseline), or an
            optimistix solver object.
        jacobian: ``"fd"`` (default: central differences over a step that moves edges
            by about a pixel, with common random numbers) or ``"ad"`` (Dr.Jit forward
            AD: the smooth part of the image only; not for geometry).
        fresnel: ``"schlick"`` (the course) or ``"exact"`` (handout eq. 11).
        spp: samples per pixel of the model; None: 1 for a float target with a fixed
            exposure (as ``rtfit.render`` makes them), else :data:`PHOTO_SPP`.
        transfer: decoding of an image file: ``"auto"`` (its metadata; 8-bit without
            metadata is sRGB), ``"srgb"`` or ``"linear"``.
        exposure: ``"fixed"`` or ``"free"`` (an unknown gain on the render, fitted).
        loss: ``"l2"``, ``"huber"`` or ``"cauchy"`` (robust to outliers).
        loss_scale: δ of the robust losses (linear units); default 2 % of the target's
            99th percentile.
        scan: ``"auto"``: scan each fitted η over [1.02, 3] only when the first solve
            leaves the residual far above noise (the basin was not known); True: scan
            first; False: never.
        downsample: fit a k×k box-downsampled copy of the target (k divides its size);
            None: for pixel-integrated models the smallest k that leaves at most
            :data:`FIT_PIXELS` pixels, else 1.
        max_steps: the solver's step budget per stage.
        seed: the model's sample pattern.
        patterns: sample patterns (seeds ``seed``, ``seed + 1`` …) that the final
            renders and Jacobians average, ``patterns × spp`` samples per pixel; their
            spread measures the model's own sampling error (pixel-integrated models only;
            use 1 for a target rendered by rtfit with the model's spp and seed).
        coarse: ``"auto"``: solve a 2×-downsampled, 4×-fewer-sample copy first when
            the full problem is expensive; True/False force it.
        diagnose: estimate noise and look for model mismatch after the fit.
        ray_offset: the model's secondary-ray offset rule, ``"relative"`` (rtfit's,
            about 1.5·10⁻⁵ of the scene's size) or ``"mitsuba"`` (stock Mitsuba's, about
            10⁻⁴: use it for targets rendered by stock Mitsuba, whose offset otherwise
            biases η by about −10⁻⁴; see :mod:`rtfit.integrator`).
        refits: run the whole fit this many more times with other sample patterns and
            return their mean, their spread joining the error bars (pixel-integrated
            models only; see :mod:`rtfit.fitting._refits`): for fits along a valley of
            correlated parameters, whose estimate one sample pattern decides by more
            than one fit's error bars say (a valley warning names such pairs).
        valley_patterns: sample patterns of the valley search's loss (0: no search). When
            two fitted parameters correlate beyond 0.95, the fit ends with a search of
            their valley judged by that many patterns of its own, whose profile's width
            joins the error bars (pixel-integrated models of more than one pattern with FD
            Jacobians only; see :mod:`rtfit.fitting._valley`).
    """

    solver: Any = "lm"
    jacobian: str = "fd"
    fresnel: str = "schlick"
    spp: int | None = None
    transfer: str = "auto"
    exposure: str = "fixed"
    loss: str = "l2"
    loss_scale: float | None = None
    scan: bool | str = "auto"
    downsample: int | None = None
    max_steps: int = 64
    seed: int = 0
    patterns: int = 2
    coarse: bool | str = "auto"
    diagnose: bool = True
    ray_offset: str = "relative"
    refits: int = 0
    valley_patterns: int = VALLEY_PATTERNS

    def __post_init__(self) -> None:
        for name, choices in (("jacobian", modes.JACOBIANS), ("fresnel", modes.FRESNELS),
                              ("transfer", modes.READ_TRANSFERS),
                              ("exposure", modes.EXPOSURES), ("loss", modes.LOSSES),
                              ("ray_offset", modes.RAY_OFFSETS)):
            modes.check(name, getattr(self, name), choices, ParameterError)
        if isinstance(self.solver, str):
            modes.check("solver", self.solver, modes.SOLVERS, ParameterError)
        _positive_int("spp", self.spp, allow_none=True)
        _positive_int("downsample", self.downsample, allow_none=True)
        _positive_int("max_steps", self.max_steps)
        _positive_int("patterns", self.patterns)
        if not is_integer(self.refits) or not 0 <= self.refits <= MAX_REFITS:
            raise ParameterError(f"refits must be an integer in [0, {MAX_REFITS}], not "
                                 f"{self.refits!r}")
        if not is_integer(self.valley_patterns) or \
                not 0 <= self.valley_patterns <= MAX_VALLEY_PATTERNS:
            raise ParameterError(f"valley_patterns must be an integer in "
                                 f"[0, {MAX_VALLEY_PATTERNS}], not {self.valley_patterns!r}")
        if not is_integer(self.seed) or self.seed < 0:
            raise ParameterError(f"seed must be a non-negative integer, not {self.seed!r}")
        for name in ("spp", "downsample", "max_steps", "patterns", "refits", "valley_patterns",
                     "seed"):  # numpy integers are accepted and kept as int
            if getattr(self, name) is not None:
                object.__setattr__(self, name, int(getattr(self, name)))
        if self.loss_scale is not None and not (isinstance(self.loss_scale, int | float)
                                                and math.isfinite(self.loss_scale)
                                                and self.loss_scale > 0):
            raise ParameterError(f"loss_scale must be a positive number, not "
                                 f"{self.loss_scale!r}")
        for name in ("scan", "coarse"):
            if getattr(self, name) not in (True, False, "auto"):
                raise ParameterError(f"{name} must be True, False or 'auto', not "
                                     f"{getattr(self, name)!r}")
        if not isinstance(self.diagnose, bool):
            raise ParameterError(f"diagnose must be True or False, not {self.diagnose!r}")

    @classmethod
    def fields(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))


@dataclass(frozen=True, eq=False)
class FitProblem:
    """Everything a fit works on, checked and immutable (build it with :meth:`build`).

    Attributes:
        scene: the scene (the start, and the values of everything not fitted).
        target: the target at the fitted size (after any downsampling).
        mask: (H, W) pixels used.
        excluded: (H, W, 3) values left out although their pixel is used: 8-bit values
            at the ceiling, whose true value is unknown (clipped highlights).
        quantisation: (H, W, 3) standard deviation of the 8-bit rounding at the fitted
            size, or None for float targets.
        params: the fitted scalars.
        theta0: their starting values (read-only).
        options: the options, with ``spp`` and ``downsample`` resolved.
        steps: central-difference steps at the fitted size (physical units).
        warnings: what :meth:`build` warned about.
    """

    scene: Scene
    target: Target
    mask: np.ndarray
    excluded: np.ndarray
    quantisation: np.ndarray | None
    params: tuple[FitParameter, ...]
    theta0: np.ndarray
    options: FitOptions
    steps: np.ndarray
    warnings: tuple[str, ...] = field(default=())

    @property
    def size(self) -> tuple[int, int]:
        return self.target.image.shape[1], self.target.image.shape[0]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(q.name for q in self.params)

    @property
    def free_gain(self) -> bool:
        return self.options.exposure == "free"

    @classmethod
    def build(cls, scene: Scene | str | os.PathLike[str], target: Any,
              params: Sequence[str] | str, *, init: Mapping[str, Any] | None = None,
              bounds: Mapping[str, tuple[float | None, float | None]] | None = None,
              mask: Any = None, options: FitOptions = FitOptions()) -> FitProblem:
        """Check and assemble a fit (see :func:`rtfit.fit` for the arguments).

        Raises:
            ParameterError: unknown or malformed parameters, inits, bounds or options.
            ImageError: an unreadable target or mask, or one of the wrong shape.
        """
        if not isinstance(scene, Scene):
            from rtfit.cfg import load_cfg

            scene = load_cfg(scene)
        fitted = resolve(scene, params, bounds)
        if options.jacobian == "ad":
            edges = [q.name for q in fitted if _steps.is_geometry(q)]
            if edges:
                raise ParameterError(
                    f"jacobian='ad' differentiates the smooth part of the image only; "
                    f"{', '.join(edges)} move silhouettes, which needs jacobian='fd'")
        theta0 = initial_values(scene, fitted, init)
        tgt = load_target(target, options.transfer)
        height, width = tgt.image.shape[:2]
        given: list[str] = []
        _check_size(scene, width, height, given)
        pixel_mask = (np.ones((height, width), dtype=bool) if mask is None
                      else load_mask(mask, (height, width)))
        spp = options.spp
        if spp is None:
            spp = PHOTO_SPP if (tgt.photo or options.exposure == "free") else 1
        if options.refits and spp == 1:
            raise ParameterError("refits need a pixel-integrated model (spp > 1): at pixel "
                                 "centres every sample pattern renders the same image")
        k = options.downsample
        if k is None:
            k = factor(width, height, FIT_PIXELS) if spp > 1 else 1
        elif width % k or height % k:
            raise ParameterError(f"downsample must divide the target's size {width}x{height}, "
                                 f"not {k}")
        excluded = tgt.saturated()
        quant = tgt.quantisation_sigma()
        if k > 1:
            image = box(np.asarray(tgt.image, dtype=np.float64), k).astype(np.float32)
            pixel_mask = box_all(pixel_mask, k)
            if not pixel_mask.any():
                raise ParameterError(f"the mask selects no whole {k}x{k} block of pixels; "
                                     f"use downsample=1")
            excluded = ~box_all(~excluded, k)  # any clipped value spoils the average
            if quant is not None:  # the rounding of k² values averages down
                quant = np.sqrt(box(quant * quant, k)) / k
            tgt = Target(_frozen(image), tgt.bits, tgt.transfer)
        opts = dataclasses.replace(options, spp=spp, downsample=k)
        size = (width // k, height // k)
        steps = _steps.fd_steps(scene, fitted, theta0, size)
        return cls(scene, tgt, _frozen(pixel_mask), _frozen(excluded),
                   None if quant is None else _frozen(quant), fitted, _frozen(theta0), opts,
                   _frozen(steps), tuple(given))


def _check_size(scene: Scene, width: int, height: int, given: list[str]) -> None:
    sw, sh = scene.image.width, scene.image.height
    if (sw, sh) == (width, height):
        return
    same_aspect = abs(width * sh - height * sw) <= max(sw, sh) // 100 + 1
    text = (f"the target is {width}x{height} but the scene's image is {sw}x{sh}; "
            f"rendering at {width}x{height}")
    if not same_aspect:
        text += (f" (aspect {width / height:.3f} instead of {sw / sh:.3f}: the horizontal "
                 f"field of view changes, so the fit is probably wrong)")
    given.append(text)
    warnings.warn(text, TargetSizeWarning, stacklevel=4)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a
