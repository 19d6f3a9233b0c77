"""The immutable description of a fit, :class:`FitProblem`, and the warnings a fit gives."""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtfit.cfg import load_cfg
from rtfit.errors import ParameterError
from rtfit.fitting import _steps
from rtfit.fitting._options import FIT_PIXELS, PHOTO_SPP, FitOptions
from rtfit.fitting._params import FitParameter, initial_values, resolve
from rtfit.fitting._result import FitNote
from rtfit.fitting._targets import Target, downsampled, factor, frozen, load_mask, load_target
from rtfit.scene import Scene

_DEFAULT_OPTIONS = FitOptions()


class FitWarning(UserWarning):
    """Base class of the warnings :func:`rtfit.fit` gives."""


class TargetSizeWarning(FitWarning):
    """The target's size or aspect ratio differs from the scene camera's image."""


class IdentifiabilityWarning(FitWarning):
    """The target does not constrain a parameter (or a combination of parameters)."""


class MismatchWarning(FitWarning):
    """The fitted render does not match the target within its noise."""


class PixelIntegratedWarning(FitWarning):
    """A float target was fitted again with a pixel-integrated model: a model of pixel
    centres could not match it, though it shows no noise."""


@dataclass(frozen=True, eq=False)
class FitProblem:
    """Everything a fit works on, checked and immutable (build it with :meth:`build`),
    at the fitted size (after any downsampling): the (H, W) ``mask`` of pixels used, the
    (H, W, 3) values ``excluded`` though their pixel is used (8-bit values at the ceiling:
    clipped), the 8-bit rounding's σ (``quantisation``; None for float targets), the
    starts ``theta0``, the ``options`` with ``spp`` and ``downsample`` resolved, the
    central-difference ``steps`` and the ``warnings`` :meth:`build` gave."""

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
              mask: Any = None, options: FitOptions = _DEFAULT_OPTIONS) -> FitProblem:
        """Check and assemble a fit (see :func:`rtfit.fit` for the arguments).

        Raises:
            ParameterError: unknown or malformed parameters, inits, bounds or options.
            ImageError: an unreadable target or mask, or one of the wrong shape.
        """
        if not isinstance(scene, Scene):
            scene = load_cfg(scene)
        fitted = resolve(scene, params, bounds)
        theta0 = initial_values(scene, fitted, init)
        tgt = load_target(target, options.transfer)
        height, width = tgt.image.shape[:2]
        given = _check_size(scene, width, height)
        pixel_mask = (np.ones((height, width), dtype=bool) if mask is None
                      else load_mask(mask, (height, width)))
        photo = tgt.photo or options.exposure == "free" or options.target_spp is not None
        spp = options.spp if options.spp is not None else (PHOTO_SPP if photo else 1)
        if options.target_spp is not None and (spp == 1 or options.patterns < 2):
            raise ParameterError("target_spp needs a pixel-integrated model of at least 2 "
                                 "sample patterns (spp > 1, patterns >= 2): their spread is "
                                 "the sampling error it scales to the target's spp")
        k = options.downsample
        if k is None:
            k = factor(width, height, FIT_PIXELS) if spp > 1 else 1
        elif width % k or height % k:
            raise ParameterError(f"downsample must divide the target's size {width}x{height}, "
                                 f"not {k}")
        image, pixel_mask, excluded, quant = downsampled(
            tgt.image, pixel_mask, tgt.saturated(), tgt.quantisation_sigma(), k)
        if not pixel_mask.any():
            raise ParameterError(f"the mask selects no whole {k}x{k} block of pixels; "
                                 f"use downsample=1")
        if k > 1:
            tgt = Target(frozen(image.astype(np.float32)), tgt.bits, tgt.transfer)
        steps = _steps.fd_steps(scene, fitted, theta0, (width // k, height // k))
        return cls(scene, tgt, frozen(pixel_mask), frozen(excluded),
                   None if quant is None else frozen(quant), fitted, frozen(theta0),
                   dataclasses.replace(options, spp=spp, downsample=k), frozen(steps),
                   tuple(given))


def _check_size(scene: Scene, width: int, height: int) -> list[str]:
    """The note (and warning) for a target of another size than the scene's image."""
    sw, sh = scene.image.width, scene.image.height
    if (sw, sh) == (width, height):
        return []
    text = (f"the target is {width}x{height} but the scene's image is {sw}x{sh}; "
            f"rendering at {width}x{height}")
    if abs(width * sh - height * sw) > max(sw, sh) // 100 + 1:  # another aspect ratio
        text += (f" (aspect {width / height:.3f} instead of {sw / sh:.3f}: the horizontal "
                 f"field of view changes, so the fit is probably wrong)")
    warnings.warn(text, TargetSizeWarning, stacklevel=4)
    return [FitNote("target_size", text)]
