"""Targets of a fit: reading, photo-like targets, masks and box downsampling."""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from rtfit import modes
from rtfit.errors import ImageError


@dataclass(frozen=True, eq=False)
class Target:
    """A target image as the fit sees it: linear float32 (H, W, 3), read-only; ``bits``
    8 for 8-bit files or ``uint8`` arrays (a photo), None for floats; ``transfer``: how
    8-bit codes were decoded (``srgb``, ``linear``, ``gamma G``), or None."""

    image: np.ndarray
    bits: int | None = None
    transfer: str | None = None

    @property
    def photo(self) -> bool:
        return self.bits is not None

    def quantisation_sigma(self) -> np.ndarray | None:
        """Per-value standard deviation of the 8-bit rounding, in linear units (None for
        float targets): the size of one code step at that level over √12."""
        if self.bits is None:
            return None
        from rtfit.imageio import srgb_decode, srgb_encode

        step = 1.0 / (2**self.bits - 1)
        x = np.clip(self.image.astype(np.float64), 0.0, 1.0)
        if self.transfer == "linear":
            return np.full(x.shape, step / np.sqrt(12.0))
        if self.transfer and self.transfer.startswith("gamma"):
            g = float(self.transfer.split()[1])
            encode, decode = (lambda v: np.power(v, 1.0 / g)), (lambda e: np.power(e, g))
        else:
            encode, decode = srgb_encode, srgb_decode
        e = encode(x)
        lo, hi = (decode(np.clip(e + d, 0, 1)) for d in (-step / 2, step / 2))
        return (hi - lo) / np.sqrt(12.0)

    def saturated(self) -> np.ndarray:
        """(H, W, 3) values at the 8-bit ceiling (clipped: their true value is unknown)."""
        return (self.image >= 1.0 - 1e-6) if self.photo else np.zeros(self.image.shape, bool)


def make_photo_target(image: Any, *, exposure: float = 0.8, noise: float = 0.01,
                      seed: int = 0) -> np.ndarray:
    """Make a render look like a photo: times ``exposure``, plus Gaussian noise of σ
    ``noise`` (linear units), clamped to [0, 1] and quantised to 8-bit sRGB codes; returns
    the *linear* float32 image that reading such a file gives back
    (``rtfit.write_image(path, it, transfer="srgb")`` writes those codes exactly).

    Raises:
        ImageError: ``exposure`` not finite and > 0, ``noise`` not finite and >= 0,
            ``seed`` not an integer >= 0, or an image that is not real numbers (H, W[, C]).
    """
    from rtfit.imageio import srgb_decode, srgb_encode
    from rtfit.scene import is_integer

    for name, value, low in (("exposure", exposure, "> 0"), ("noise", noise, ">= 0")):
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (
                math.isfinite(value) and (value > 0 if low == "> 0" else value >= 0)):
            raise ImageError(f"{name} must be a finite number {low}, not {value!r}")
    if not is_integer(seed) or seed < 0:
        raise ImageError(f"seed must be an integer >= 0, not {seed!r}")
    try:
        x = np.asarray(image, dtype=np.float64)
    except (TypeError, ValueError):
        raise ImageError(f"a photo target is made from an image of real numbers, not "
                         f"{type(image).__name__}") from None
    if x.ndim not in (2, 3) or x.size == 0:
        raise ImageError(f"a photo target is made from an (H, W, 3) or (H, W) image, not "
                         f"shape {x.shape}")
    x = x * float(exposure)
    if noise > 0:
        x = x + float(noise) * np.random.default_rng(seed).standard_normal(x.shape)
    codes = np.rint(srgb_encode(np.clip(x, 0.0, 1.0)) * 255.0)
    return srgb_decode(codes / 255.0).astype(np.float32)


def load_target(target: Any, transfer: str = modes.DEFAULT_READ_TRANSFER) -> Target:
    """A target as the fit sees it, from a path (its colour-space metadata honoured;
    8-bit without it is sRGB), a :class:`Target` or an array (float: linear; ``uint8``:
    8-bit codes, sRGB unless ``transfer="linear"``); ``transfer`` overrides the metadata.

    Raises:
        ImageError: an unreadable file, a bad transfer or an array of the wrong shape.
    """
    from rtfit import imageio

    modes.check("transfer", transfer, modes.READ_TRANSFERS, ImageError)
    if isinstance(target, Target):
        return target
    if isinstance(target, str | os.PathLike):
        info = imageio.read_image_info(target)
        image = imageio.read_image(target, transfer=transfer)[:, :, :3]
        eight = info.pixel_type in ("uint8", "int8")
        used = info.transfer if transfer == "auto" else transfer
        return Target(frozen(image), 8 if eight else None, used if eight else None)
    if target is None or isinstance(target, str | bytes | bool | int | float):
        raise ImageError(f"a target must be an image file's path or an (H, W, 3) array, not "
                         f"{type(target).__name__}")
    arr = np.asarray(target)
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ImageError(f"a target image must have shape (H, W, 3); got {tuple(arr.shape)}")
    arr = arr[:, :, :3]
    if arr.dtype == np.uint8:
        used = "linear" if transfer == "linear" else "srgb"
        codes = arr.astype(np.float64) / 255.0
        decoded = codes if used == "linear" else imageio.srgb_decode(codes)
        return Target(frozen(decoded.astype(np.float32)), 8, used)
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise ImageError(f"a target image must be real numbers, not {arr.dtype}")
    image = arr.astype(np.float32)
    if transfer == "srgb":
        image = imageio.srgb_decode(np.clip(image, 0, 1)).astype(np.float32)
    return Target(frozen(image))


def load_mask(mask: Any, shape: tuple[int, int]) -> np.ndarray:
    """A boolean (H, W) mask: pixels whose value (mean over channels) is ≥ 0.5."""
    from rtfit import imageio

    arr = imageio.read_image(mask, transfer="linear") if isinstance(mask, str | os.PathLike) \
        else np.asarray(mask)
    if arr.ndim == 3:
        arr = arr.astype(np.float32).mean(axis=2)
    if arr.ndim != 2 or arr.shape != shape:
        raise ImageError(f"the mask must be {shape[1]}x{shape[0]} like the target; got shape "
                         f"{tuple(np.shape(arr))}")
    out = np.asarray(arr, dtype=np.float32) >= 0.5
    if not out.any():
        raise ImageError("the mask selects no pixels (pixels >= 0.5 are used)")
    return frozen(out)


def factor(width: int, height: int, pixels: int) -> int:
    """The smallest k dividing both sides with (W/k)·(H/k) ≤ pixels (1 if none does)."""
    return next((k for k in range(1, min(width, height) + 1) if width % k == 0
                 and height % k == 0 and (width // k) * (height // k) <= pixels), 1)


def downsampled(image: np.ndarray, mask: np.ndarray, excluded: np.ndarray,
                quantisation: np.ndarray | None, k: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """A target's image (float64), mask, left-out values and 8-bit rounding σ, k× box-
    downsampled (a pixel-integrated image stays pixel-integrated): a coarse value is used
    when all of its k×k fine ones are, left out when any is, and the rounding of k² values
    averages down."""
    image, mask, kept = np.asarray(image, dtype=np.float64), np.asarray(mask), ~np.asarray(excluded)
    if k > 1:
        def tiles(a: np.ndarray) -> np.ndarray:  # (H/k, k, W/k, k, …): the k×k tiles
            return a.reshape(a.shape[0] // k, k, a.shape[1] // k, k, *a.shape[2:])

        image = tiles(image).mean(axis=(1, 3), dtype=np.float64)
        mask, kept = tiles(mask).all(axis=(1, 3)), tiles(kept).all(axis=(1, 3))
        if quantisation is not None:
            quantisation = np.sqrt(tiles(quantisation * quantisation).mean(
                axis=(1, 3), dtype=np.float64)) / k
    return image, mask, ~kept, quantisation


def frozen(a: np.ndarray) -> np.ndarray:
    """A read-only copy of ``a``."""
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a
