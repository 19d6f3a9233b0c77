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

import os
from collections.abc import Callable
from dataclasses import dataclass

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


@dataclass(frozen=True)
class Observed:
    """A student's image as compared: ``values`` (H, W, 3) float64 — linear values of a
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

    def encode(self, render: np.ndarray) -> np.ndarray:
        """``render`` as this image would store it (before rounding to codes)."""
        if self.levels is None:
            return render.astype(np.float64)
        return _encoder(self.transfer)(np.clip(render.astype(np.float64), 0.0, 1.0))

    def agrees(self, render: np.ndarray) -> np.ndarray:
        """(H, W) mask of the pixels where ``render`` explains this image (every channel)."""
        r = render.astype(np.float64)
        v = self.values
        if self.levels is None:
            # a float type's rounding, relative to the pixel's largest channel (RGBE's)
            tol = TOLERANCE + self.eps * np.abs(np.nan_to_num(r)).max(axis=-1, keepdims=True)
            close = np.abs(v - r) <= tol
            close |= np.isnan(v) & np.isnan(r)
            return close.all(axis=-1)
        encode = _encoder(self.transfer)
        slack = 0.5 / self.levels + CODE_ROUNDING
        with np.errstate(invalid="ignore"):
            lo = encode(np.clip(r - TOLERANCE, 0.0, 1.0)) - slack
            hi = encode(np.clip(r + TOLERANCE, 0.0, 1.0)) + slack
            return ((v >= lo) & (v <= hi)).all(axis=-1)

    def rms(self, render: np.ndarray) -> float:
        """Root mean square of the difference, where both are finite (in the file's units)."""
        d = self.values - self.encode(render)
        d = d[np.isfinite(d)]
        return float(np.sqrt(np.mean(d * d))) if d.size else 0.0

    def correlation(self, render: np.ndarray) -> float:
        """Pearson correlation of the pixels' values with ``render``'s (0 for a flat one)."""
        a, b = self.values.ravel(), self.encode(render).ravel()
        ok = np.isfinite(a) & np.isfinite(b)
        a, b = a[ok], b[ok]
        if a.size < 2 or a.std() == 0 or b.std() == 0:
            return 0.0
        return float(np.corrcoef(a, b)[0, 1])


def observe(image: str | os.PathLike[str] | np.ndarray, transfer: str = "linear") -> Observed:
    """The image to diagnose: a file (read with :mod:`rtfit.imageio`) or a linear
    float array (H, W, 3). An integer image's codes encode ``transfer``: ``"linear"``
    (the course's: code = round(255 v)), ``"srgb"``, or ``"auto"`` (its metadata)."""
    if isinstance(image, np.ndarray):
        values = np.asarray(image, dtype=np.float64)
        if values.ndim != 3 or values.shape[2] != 3 or 0 in values.shape:
            raise ImageError(f"an image must have shape (H, W, 3), not {values.shape}")
        return Observed(values, None, "linear", FLOAT_EPS["float"], "<array>")
    from rtfit.imageio import read_image, read_image_info

    path = os.fspath(image)
    info = read_image_info(path)
    if info.pixel_type in LEVELS:
        # The stored codes, as code/N: compared with the render encoded the same way.
        values = read_image(path, transfer="linear").astype(np.float64)
        encoded = info.transfer if transfer == "auto" else transfer
        return Observed(values, LEVELS[info.pixel_type], encoded, 0.0, path)
    if info.pixel_type not in FLOAT_EPS:
        raise ImageError(f"{path}: pixels of type {info.pixel_type} cannot be diagnosed; "
                         "give a float or an 8- or 16-bit image")
    values = read_image(path).astype(np.float64)
    eps = RGBE_EPS if path.lower().endswith(".hdr") else FLOAT_EPS[info.pixel_type]
    return Observed(values, None, "linear", eps, path)
