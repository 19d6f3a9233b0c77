"""When a student's image agrees with a render: per pixel, within what the file can hold.

The student's program computes in double precision; rtfit renders in float32. Their
values agree to :data:`TOLERANCE` except at a few pixels where rounding moves an edge
across a pixel centre, so an image agrees with a render when at least
:data:`MIN_AGREEING` of its pixels agree in every channel.

* A float image (EXR, PFM, TIFF, HDR) agrees at a pixel where ``|image − render|`` is at
  most :data:`TOLERANCE` plus the rounding of the file's float type, relative to the
  pixel's largest channel (half floats 2⁻¹¹, RGBE 2⁻⁷); NaN agrees with NaN only.
* An integer image (8- or 16-bit PNG, PPM, JPEG, …) holds ``round(T(clip(v, 0, 1)) · N)``
  for its transfer T (the course's ``linear`` unless told otherwise, or sRGB, or what
  its metadata says) and N = 2^bits − 1. A pixel agrees where its code lies within half
  a code of the interval ``T(clip(render ± TOLERANCE))`` · N, plus float rounding of
  the division.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from rtfit.errors import ImageError

#: rtfit (float32) against a double-precision course program, per value: float32 rounding
#: over a ray tree (a few 1e-5 of values ≤ 3), with margin for grazing hits whose
#: offset ray moves; it is the agreement tests/test_reference.py requires of the C++ program.
TOLERANCE = 2e-3
#: The share of pixels that must agree: the rest are edges that rounding moves across
#: a pixel centre (a few per mille at the course scenes' sizes).
MIN_AGREEING = 0.99
#: A code's division by N and OpenImageIO's float conversion: far below half a code.
CODE_ROUNDING = 1e-6
#: Relative rounding of the float types an image file may hold.
FLOAT_EPS = {"half": 2.0 ** -11, "float": 2.0 ** -24, "double": 2.0 ** -53}
#: Radiance HDR (RGBE) files give a pixel's three channels one exponent and 8-bit
#: mantissas: each value is within 2⁻⁷ of the pixel's largest channel.
RGBE_EPS = 2.0 ** -7
#: Values a correlation is computed from (evenly spaced over the image).
CORRELATION_VALUES = 1 << 16
#: Codes per unit of the integer pixel types.
LEVELS = {"uint8": 255, "uint16": 65535, "int8": 127, "int16": 32767}


def _encoder(transfer: str) -> Callable[[np.ndarray], np.ndarray]:
    """The encoding of ``transfer`` (``linear``, ``srgb`` or ``gamma G``) on [0, 1]."""
    from rtfit.imageio import srgb_encode

    if transfer == "linear":
        return lambda x: x
    if transfer == "srgb":
        return srgb_encode
    gamma = float(transfer.split()[1])
    return lambda x: np.power(x, 1.0 / gamma)


def _dot(x: np.ndarray, y: np.ndarray) -> float:
    """``x · y`` by numpy's own summation, not BLAS (whose threads wait on Dr.Jit's)."""
    return float(np.multiply(x, y).sum())


def _every_channel(mask: np.ndarray) -> np.ndarray:
    """(H, W): where all three channels of ``mask`` hold (faster than ``all(axis=-1)``)."""
    return mask[..., 0] & mask[..., 1] & mask[..., 2]


@dataclass(frozen=True)
class Observed:
    """A student's image as compared: ``values`` (H, W, 3) float32 — linear values of a
    float image, or code/N of an integer one — and how the file stores them."""

    values: np.ndarray
    levels: int | None  # N of an integer image; None for float
    transfer: str  # what an integer image's codes encode ("linear" for float)
    eps: float  # relative rounding of a float image's type
    source: str  # the file name, or "<array>"

    @property
    def size(self) -> tuple[int, int]:
        return int(self.values.shape[1]), int(self.values.shape[0])

    @property
    def kind(self) -> str:
        """``"8-bit"``, ``"16-bit"`` or ``"float"``, for the report."""
        if self.levels is None:
            return "float"
        return f"{int(np.log2(self.levels + 1))}-bit"

    @functools.cached_property
    def _finite(self) -> np.ndarray | None:
        """Where the values are finite; None when they all are."""
        finite = np.isfinite(self.values)
        return None if finite.all() else finite

    def sampled(self, step: int, least: int = 10_000) -> Observed | None:
        """Every ``step``-th pixel of every ``step``-th row, compared the same way; None
        when that leaves fewer than ``least`` pixels."""
        values = self.values[::step, ::step]
        if values.shape[0] * values.shape[1] < least:
            return None
        return Observed(values, self.levels, self.transfer, self.eps, self.source)

    def encode(self, render: np.ndarray) -> np.ndarray:
        """``render`` as this image would store it (before rounding to codes), float32."""
        r = np.asarray(render, dtype=np.float32)
        if self.levels is None:
            return r
        return _encoder(self.transfer)(np.clip(r, 0.0, 1.0)).astype(np.float32, copy=False)

    @functools.cached_property
    def _bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Per value, the interval of render values that agree with it, where it does not
        depend on the render: a finite float image of float32 rounding or finer, or a
        course-coded integer image (None otherwise)."""
        v = self.values
        if self._finite is not None:
            return None
        if self.levels is None:
            if self.eps > FLOAT_EPS["float"]:
                return None
            return v - np.float32(TOLERANCE), v + np.float32(TOLERANCE)
        if self.transfer != "linear":
            return None
        # v within half a code of clip(r ± TOLERANCE): r ≥ v − slack − TOLERANCE (none
        # when v − slack ≤ 0) and r ≤ v + slack + TOLERANCE (none when v + slack ≥ 1).
        slack = np.float32(0.5 / self.levels + CODE_ROUNDING)
        tol = np.float32(TOLERANCE)
        lo = np.where(v - slack <= 0, -np.inf, v - slack - tol).astype(np.float32)
        hi = np.where(v + slack >= 1, np.inf, v + slack + tol).astype(np.float32)
        return lo, hi

    def agrees(self, render: np.ndarray, widen: np.ndarray | None = None) -> np.ndarray:
        """(H, W) mask of the pixels where ``render`` explains this image (every channel);
        ``widen`` (like ``render``) is added to :data:`TOLERANCE` value by value (a
        render's own rounding spread)."""
        r = np.asarray(render, dtype=np.float32)
        v = self.values
        extra: Any = 0.0 if widen is None else np.asarray(widen, dtype=np.float32)
        if self._bounds is not None and r.shape == v.shape:
            lo, hi = self._bounds  # NaN in the render agrees with nothing here
            if widen is None:
                return _every_channel((r >= lo) & (r <= hi))
            return _every_channel((r >= lo - extra) & (r <= hi + extra))
        with np.errstate(invalid="ignore"):
            if self.levels is None:
                tol: Any = TOLERANCE + extra
                if self.eps > FLOAT_EPS["float"]:  # relative to the pixel's largest channel
                    tol = tol + self.eps * np.abs(np.nan_to_num(r)).max(
                        axis=-1, keepdims=True)
                close = np.abs(v - r) <= tol
                if self._finite is not None or not np.isfinite(r).all():
                    close |= np.isnan(v) & np.isnan(r)
                return _every_channel(close)
            slack = 0.5 / self.levels + CODE_ROUNDING
            tol = TOLERANCE + extra
            if self.transfer == "linear":
                lo = np.clip(r - tol, 0.0, 1.0) - slack
                hi = np.clip(r + tol, 0.0, 1.0) + slack
            else:
                encode = _encoder(self.transfer)
                lo = encode(np.clip(r - tol, 0.0, 1.0)) - slack
                hi = encode(np.clip(r + tol, 0.0, 1.0)) + slack
            return _every_channel((v >= lo) & (v <= hi))

    def _pairs(self, render: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The image's values and ``render``'s, encoded, flat, where both are finite."""
        a, b = self.values.ravel(), self.encode(render).ravel()
        if self._finite is None and np.isfinite(b).all():
            return a, b
        ok = np.isfinite(a) & np.isfinite(b)
        return a[ok], b[ok]

    def rms(self, render: np.ndarray) -> float:
        """Root mean square of the difference, where both are finite (in the file's units;
        the squares summed in float64)."""
        a, b = self._pairs(render)
        d = a - b
        return float(np.sqrt(np.square(d).sum(dtype=np.float64) / d.size)) if d.size else 0.0

    @functools.cached_property
    def _sample(self) -> tuple[int, np.ndarray, float]:
        """For an all-finite image: the step of its correlation sample, the sample (float64,
        mean removed) and its norm²."""
        step = max(1, self.values.size // CORRELATION_VALUES)
        a = self.values.reshape(-1)[::step].astype(np.float64)
        a = a - a.mean()
        return step, a, _dot(a, a)

    def correlation(self, render: np.ndarray) -> float:
        """Pearson correlation of the pixels' values with ``render``'s (0 for a flat one),
        from at most :data:`CORRELATION_VALUES` of them, evenly spaced (its standard
        error, below 0.01, is far below what the unrelated verdict's bound needs)."""
        r = np.asarray(render, dtype=np.float32)
        if self._finite is None and r.size == self.values.size and np.isfinite(r).all():
            step, a, aa = self._sample  # the same values as below, without encoding them all
            b = self.encode(r.reshape(-1)[::step]).astype(np.float64)
        else:
            a, b = self._pairs(r)
            step = max(1, a.size // CORRELATION_VALUES)
            a = a[::step].astype(np.float64)
            a = a - a.mean() if a.size else a
            aa = _dot(a, a)
            b = b[::step].astype(np.float64)
        if a.size < 2:
            return 0.0
        b = b - b.mean()
        norm = math.sqrt(aa * _dot(b, b))
        return _dot(a, b) / norm if norm > 0 else 0.0


def observe(image: str | os.PathLike[str] | np.ndarray, transfer: str = "linear") -> Observed:
    """The image to diagnose: a file (read with :mod:`rtfit.imageio`) or a linear
    float array (H, W, 3). An integer image's codes encode ``transfer``: ``"linear"``
    (the course's: code = round(255 v)), ``"srgb"``, or ``"auto"`` (its metadata)."""
    if isinstance(image, np.ndarray):
        values = np.asarray(image, dtype=np.float32)
        if values.ndim != 3 or values.shape[2] != 3 or 0 in values.shape:
            raise ImageError(f"an image must have shape (H, W, 3), not {values.shape}")
        return Observed(values, None, "linear", FLOAT_EPS["float"], "<array>")
    from rtfit.imageio import read_image, read_image_info

    path = os.fspath(image)
    info = read_image_info(path)
    if info.pixel_type in LEVELS:
        # The stored codes, as code/N: compared with the render encoded the same way.
        values = read_image(path, transfer="linear")
        encoded = info.transfer if transfer == "auto" else transfer
        return Observed(values, LEVELS[info.pixel_type], encoded, 0.0, path)
    if info.pixel_type not in FLOAT_EPS:
        raise ImageError(f"{path}: pixels of type {info.pixel_type} cannot be diagnosed; "
                         "give a float or an 8- or 16-bit image")
    values = read_image(path)
    eps = RGBE_EPS if path.lower().endswith(".hdr") else FLOAT_EPS[info.pixel_type]
    return Observed(values, None, "linear", eps, path)
