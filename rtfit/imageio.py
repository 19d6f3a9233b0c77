"""Reading and writing images with OpenImageIO, with explicit colour transfer
(scenes/README.md §3).

rtfit works in linear RGB float32 throughout. Files are either *float* (linear
values as stored) or *8-bit* (clamped to [0, 1], encoded with a transfer
function and quantised):

========================  =========  ============================================
extension                 pixels     what is written
========================  =========  ============================================
``.exr``                  float32    full float (not half: renders and fitting
                                     targets keep float32 precision), ZIP
``.pfm``                  float32    bottom-to-top rows, as the format defines
``.hdr``                  RGBE       shared exponent (~1/256 relative); negative
                                     channels are written as 0, a pixel with a
                                     non-finite channel as black
``.tif``, ``.tiff``       float32    ZIP
``.png``                  8-bit      transfer ``linear`` (default) or ``srgb``
``.jpg``, ``.jpeg``       8-bit      as PNG; quality 95, 4:4:4 chroma
========================  =========  ============================================

How the transfer is recorded, per format (what OpenImageIO 3.2 writes and reads back):

* PNG: ``linear`` → a ``gAMA`` chunk of 1.0; ``srgb`` → ``sRGB`` + ``gAMA`` +
  ``cHRM`` chunks. OpenImageIO reports either as ``oiio:ColorSpace``
  (``lin_rec709_scene`` / ``srgb_rec709_scene``). A ``tEXt`` chunk
  ``rtfit:transfer`` holds rtfit's own record.
* JPEG keeps no arbitrary metadata, and OpenImageIO reports every JPEG as sRGB.
  ``srgb`` → EXIF ``ColorSpace`` = 1 (sRGB); ``linear`` → EXIF ``ColorSpace`` =
  65535 (uncalibrated) with EXIF ``Gamma`` = 1.0.
* Float formats are linear by definition; EXR also records ``oiio:ColorSpace``
  (its ``colorInteropID``) and ``rtfit:transfer``.

Reading an integer-valued image (8- or 16-bit, any format OpenImageIO reads)
with ``transfer="auto"`` decodes it by, in order: rtfit's ``rtfit:transfer``
attribute; EXIF ``Gamma``; ``oiio:ColorSpace`` (``lin*`` is linear, ``srgb*``
is sRGB, ``g22``/``g18``/gamma spaces are pure power laws); otherwise it is
taken as sRGB (the usual camera encoding; this includes colour spaces rtfit does
not know, such as PPM's nominal ``Rec709``). OpenImageIO itself reports a PNG
without ``sRGB``/``gAMA`` chunks, and any JPEG, as ``srgb_rec709_scene``, which
gives the same result. Primaries are never converted.
Float-valued images are returned as stored. An explicit ``transfer="linear"``
or ``"srgb"`` overrides all of that for any file.

Writes go through rtfit's one atomic writer (:mod:`rtfit._atomic`): the image
is written beside the target under a hidden temporary name, synced to disk and
moved over the target; on any failure (KeyboardInterrupt included) nothing is
left behind and an existing target is left as it was. New files get the mode
the umask gives (``0o666 & ~umask``).

Bad arguments (a path that is not a str or ``os.PathLike``, an array that is not
real numbers or not (H, W[, 1 or 3]), an unknown transfer, a ``size`` that is
not two positive integers) raise :class:`~rtfit.errors.ImageError` with one line.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from rtfit import _atomic
from rtfit.errors import ImageError

FLOAT_EXTENSIONS = (".exr", ".pfm", ".hdr", ".tif", ".tiff")
EIGHT_BIT_EXTENSIONS = (".png", ".jpg", ".jpeg")
WRITE_EXTENSIONS = FLOAT_EXTENSIONS + EIGHT_BIT_EXTENSIONS
TRANSFERS = ("linear", "srgb")
JPEG_QUALITY = 95

_EXIF_SRGB = 1
_EXIF_UNCALIBRATED = 65535


class ImageInfo(NamedTuple):
    """What :func:`read_image_info` finds in an image file's header.

    Attributes:
        width: width in pixels.
        height: height in pixels.
        channels: number of channels stored (alpha included).
        pixel_type: OpenImageIO's name of the stored pixel type (``"uint8"``, ``"half"``, …).
        transfer: ``"linear"``, ``"srgb"`` or ``"gamma G"``: how ``read_image`` with
            ``transfer="auto"`` decodes the file.
    """

    width: int
    height: int
    channels: int
    pixel_type: str
    transfer: str


# --- transfer functions -------------------------------------------------------------------


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """The exact sRGB OETF (IEC 61966-2-1) for values in [0, 1]."""
    x = np.asarray(linear, dtype=np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308),
                                                                1 / 2.4) - 0.055)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """The inverse of :func:`srgb_encode`: sRGB-encoded values in [0, 1] to linear."""
    e = np.asarray(encoded, dtype=np.float64)
    return np.where(e <= 0.04045, e / 12.92,
                    np.power((np.maximum(e, 0.04045) + 0.055) / 1.055, 2.4))


def _decoder(transfer: str) -> Callable[[np.ndarray], np.ndarray]:
    if transfer == "linear":
        return lambda e: np.asarray(e, dtype=np.float64)
    if transfer == "srgb":
        return srgb_decode
    gamma = float(transfer.split()[1])  # "gamma G"
    return lambda e: np.power(np.maximum(np.asarray(e, dtype=np.float64), 0.0), gamma)


# --- helpers ----------------------------------------------------------------------------------


def _oiio() -> Any:
    import OpenImageIO

    return OpenImageIO


def _first_line(message: str, fallback: str) -> str:
    for line in (message or "").splitlines():
        if line.strip():
            return line.strip()
    return fallback


def _extension(path: str) -> str:
    return os.path.splitext(path)[1].lower()


def _path(path: Any) -> str:
    """``path`` as a str, or an ImageError naming what was given instead."""
    try:
        text = os.fspath(path)
    except TypeError:
        raise ImageError(f"an image path must be a str or os.PathLike, not "
                         f"{type(path).__name__}") from None
    if not isinstance(text, str):
        raise ImageError(f"an image path must be a str or os.PathLike, not "
                         f"{type(text).__name__}")
    if not text or "\0" in text:
        raise ImageError(f"{text!r} is not a file name")
    return text


def _check_transfer_name(transfer: str, allowed: tuple[str, ...]) -> str:
    if not isinstance(transfer, str) or transfer.lower() not in allowed:
        raise ImageError(f"unknown transfer {transfer!r}; choose from {', '.join(allowed)}")
    return transfer.lower()


def _as_pixels(image: Any, path: str) -> np.ndarray:
    """The image as float32 (H, W, C) with C = 1 or 3, or an ImageError."""
    try:
        array = np.asarray(image)
    except (TypeError, ValueError) as exc:
        raise ImageError(f"{path}: cannot write an image that is not numeric: {exc}") from None
    if array.dtype.kind not in "biuf":  # complex, object, strings, dates
        raise ImageError(f"{path}: cannot write an image of dtype {array.dtype}; "
                         "give real numbers")
    pixels = array.astype(np.float32)
    if pixels.ndim == 3 and pixels.shape[2] == 1:
        pass
    elif pixels.ndim == 2:
        pixels = pixels[:, :, None]
    elif not (pixels.ndim == 3 and pixels.shape[2] == 3):
        raise ImageError(f"{path}: an image must have shape (H, W, 3) or (H, W); "
                         f"got {tuple(pixels.shape)}")
    if pixels.shape[0] < 1 or pixels.shape[1] < 1:
        raise ImageError(f"{path}: cannot write an empty image of shape {tuple(pixels.shape)}")
    return np.ascontiguousarray(pixels)


def _encode_8bit(pixels: np.ndarray, transfer: str, path: str) -> np.ndarray:
    bad = ~np.isfinite(pixels)
    if bad.any():
        y, x = np.argwhere(bad)[0][:2]
        count = int(bad.any(axis=2).sum())
        raise ImageError(f"{path}: {count} pixel(s) are not finite (first at x={x}, y={y}); "
                         "an 8-bit image cannot hold them")
    values = np.clip(pixels.astype(np.float64), 0.0, 1.0)
    if transfer == "srgb":
        values = srgb_encode(values)
    return np.rint(values * 255.0).astype(np.uint8)


def _colorspace_transfer(name: str, gamma: float | None) -> str | None:
    """Map an OpenImageIO colour-space name to a transfer, or None if not recognised."""
    low = name.strip().lower()
    if low.startswith("lin") or low in ("scene_linear", "acescg", "aces2065-1"):
        return "linear"
    if low.startswith("srgb"):
        return "srgb"
    match = re.fullmatch(r"g(\d)(\d)_.*|gamma\s*(\d+(?:\.\d+)?)", low)
    if match:
        value = gamma if gamma and gamma > 0 else (
            float(match.group(3)) if match.group(3) else int(match.group(1) + match.group(2)) / 10)
        return "linear" if abs(value - 1.0) < 1e-6 else f"gamma {value:g}"
    return None


def _auto_transfer(spec: Any) -> str:
    """How an integer-valued image should be decoded (``transfer="auto"``)."""
    own = spec.getattribute("rtfit:transfer")
    if isinstance(own, str) and own.lower() in TRANSFERS:
        return own.lower()
    exif_gamma = spec.getattribute("Exif:Gamma")
    if isinstance(exif_gamma, int | float) and exif_gamma > 0:
        return "linear" if abs(exif_gamma - 1.0) < 1e-6 else f"gamma {exif_gamma:g}"
    name = spec.getattribute("oiio:ColorSpace")
    if isinstance(name, str) and name:
        gamma = spec.getattribute("oiio:Gamma")
        found = _colorspace_transfer(name, gamma if isinstance(gamma, int | float) else None)
        if found is not None:
            return found
    return "srgb"


def _is_float_type(oiio: Any, typedesc: Any) -> bool:
    return typedesc.basetype in (oiio.HALF, oiio.FLOAT, oiio.DOUBLE)


def _open(path: str, config: Any = None) -> Any:
    oiio = _oiio()
    if not os.path.exists(path):
        raise ImageError(f"{path}: no such file")
    if os.path.isdir(path):
        raise ImageError(f"{path}: is a directory, not an image")
    if not os.access(path, os.R_OK, effective_ids=os.access in os.supports_effective_ids):
        raise ImageError(f"{path}: permission denied")
    inp = oiio.ImageInput.open(path, config) if config is not None else oiio.ImageInput.open(path)
    if inp is None:
        message = _first_line(oiio.geterror(), "cannot be read as an image")
        raise ImageError(f"{path}: {message}")
    return inp


# --- public API -------------------------------------------------------------------------------


def write_image(path: str | os.PathLike[str], image: Any, *, transfer: str | None = None) -> None:
    """Write a linear RGB (or grey) image, choosing the format by the file extension.

    Args:
        path: target file; its extension picks the format (see the module docstring).
        image: (H, W, 3) or (H, W) linear values (a numpy array or anything
            ``np.asarray`` accepts); (H, W, 1) counts as grey.
        transfer: for 8-bit formats, ``"linear"`` (default: the course convention for
            renders) or ``"srgb"``; float formats accept only None or ``"linear"``.

    Raises:
        ImageError: unknown extension, wrong shape, a transfer the format cannot hold,
            non-finite values in an 8-bit image, a missing directory, or a failed write.
            The target is left untouched.

    Example:
        >>> write_image("out.png", np.full((2, 2, 3), 0.5), transfer="srgb")  # doctest: +SKIP
    """
    path = _path(path)
    ext = _extension(path)
    if ext not in WRITE_EXTENSIONS:
        raise ImageError(f"{path}: unknown image extension {ext or '(none)'!r}; "
                         f"supported: {', '.join(WRITE_EXTENSIONS)}")
    eight_bit = ext in EIGHT_BIT_EXTENSIONS
    if transfer is None:
        transfer = "linear"
    transfer = _check_transfer_name(transfer, TRANSFERS)
    if not eight_bit and transfer != "linear":
        raise ImageError(f"{path}: {ext} holds linear values; transfer {transfer!r} applies "
                         f"only to {', '.join(EIGHT_BIT_EXTENSIONS)}")
    pixels = _as_pixels(image, path)
    problem = _atomic.target_problem(path)
    if problem is not None:
        raise ImageError(f"{path}: {problem}")

    if eight_bit:
        data = _encode_8bit(pixels, transfer, path)
        pixel_type = "uint8"
    else:
        data = pixels
        if ext == ".hdr" and pixels.shape[2] == 1:
            data = np.ascontiguousarray(np.repeat(pixels, 3, axis=2))  # RGBE is RGB only
        pixel_type = "float"
    _write_file(path, ext, data, pixel_type, transfer)


def _spec_for(ext: str, data: np.ndarray, pixel_type: str, transfer: str) -> Any:
    from rtfit import __version__

    oiio = _oiio()
    height, width, channels = data.shape
    spec = oiio.ImageSpec(width, height, channels, pixel_type)
    spec.attribute("Software", f"rtfit {__version__}")
    spec.attribute("oiio:ColorSpace", "srgb_rec709_scene" if transfer == "srgb"
                   else "lin_rec709_scene")
    spec.attribute("rtfit:transfer", transfer)
    if ext in (".jpg", ".jpeg"):
        spec.attribute("Compression", f"jpeg:{JPEG_QUALITY}")
        spec.attribute("jpeg:subsampling", "4:4:4")
        if transfer == "srgb":
            spec.attribute("Exif:ColorSpace", _EXIF_SRGB)
        else:
            spec.attribute("Exif:ColorSpace", _EXIF_UNCALIBRATED)
            spec.attribute("Exif:Gamma", 1.0)
    elif ext in (".exr", ".tif", ".tiff"):
        spec.attribute("compression", "zip")
    return spec


def _write_file(path: str, ext: str, data: np.ndarray, pixel_type: str, transfer: str) -> None:
    """Write ``data`` with OpenImageIO through rtfit's one atomic writer (:mod:`rtfit._atomic`)."""
    oiio = _oiio()
    try:
        with _atomic.replacing(path) as tmp:
            out = oiio.ImageOutput.create(str(tmp))
            if out is None:
                raise ImageError(f"{path}: {_first_line(oiio.geterror(), 'no writer for ' + ext)}")
            try:
                ok = out.open(str(tmp), _spec_for(ext, data, pixel_type, transfer))
                ok = ok and out.write_image(data)
            finally:
                closed = out.close()
            if not (ok and closed):
                message = _first_line(out.geterror() or oiio.geterror(), "write failed")
                raise ImageError(f"{path}: {message}")
    except ImageError:
        raise
    except OSError as exc:
        raise ImageError(f"{path}: {exc.strerror or exc}") from None


def read_image_info(path: str | os.PathLike[str]) -> ImageInfo:
    """Read an image file's header: size, channels, pixel type and transfer.

    Raises:
        ImageError: the file is missing or not a readable image.
    """
    oiio = _oiio()
    path = _path(path)
    inp = _open(path)
    try:
        spec = inp.spec()
        transfer = "linear" if _is_float_type(oiio, spec.format) else _auto_transfer(spec)
        return ImageInfo(spec.width, spec.height, spec.nchannels, str(spec.format), transfer)
    finally:
        inp.close()


def _size(size: Any) -> tuple[int, int]:
    """``size`` as (width, height) of positive integers, or an ImageError."""
    try:
        width, height = size
    except (TypeError, ValueError):
        raise ImageError(f"size must be (width, height), not {size!r}") from None
    if not all(isinstance(v, int | np.integer) and not isinstance(v, bool) and v > 0
               for v in (width, height)):
        raise ImageError(f"size must be (width, height) of positive integers, not {size!r}")
    return int(width), int(height)


def _alpha_channel(spec: Any) -> int | None:
    """The index of the alpha channel (OpenImageIO's, or one named A or alpha), or None."""
    if spec.alpha_channel >= 0:
        return int(spec.alpha_channel)
    names = [n.upper() for n in spec.channelnames]
    return next((i for i, n in enumerate(names) if n in ("A", "ALPHA")), None)


def _colour_channels(spec: Any, path: str) -> list[int]:
    """Indices of the channels that give R, G, B (one index three times for grey).

    Two colour channels (R and G without B, say) are neither RGB nor grey: an ImageError.
    """
    names = [n.upper() for n in spec.channelnames]
    n = spec.nchannels
    if all(c in names for c in "RGB"):
        return [names.index(c) for c in "RGB"]
    alpha = _alpha_channel(spec)
    colour = [i for i in range(n) if i != alpha]
    if len(colour) >= 3:
        return colour[:3]
    if len(colour) == 2:
        raise ImageError(f"{path}: 2 colour channels ({', '.join(spec.channelnames)}) are "
                         "neither RGB nor grey; give an image with 3 colour channels, or 1 "
                         "(grey, with or without alpha)")
    if colour:
        return [colour[0]] * 3
    raise ImageError(f"{path}: cannot find colour channels among {', '.join(spec.channelnames)}")


class AlphaIgnoredWarning(UserWarning):
    """An image read as a target or input has an alpha channel that is not opaque
    everywhere; :func:`read_image` returns the colour channels as stored."""


def _warn_if_transparent(pixels: np.ndarray, spec: Any, path: str) -> None:
    alpha = _alpha_channel(spec)
    if alpha is None:
        return
    clear = int(np.count_nonzero(pixels[:, :, alpha] < 1.0))
    if clear:
        import warnings

        warnings.warn(f"{path}: its alpha channel is ignored ({clear} of "
                      f"{spec.width * spec.height} pixels are not opaque): the colour channels "
                      "are used as stored; give a mask to leave pixels out", AlphaIgnoredWarning,
                      stacklevel=3)


def read_image(path: str | os.PathLike[str], *, transfer: str = "auto",
               size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an image as linear RGB float32 of shape (H, W, 3).

    Float-valued files are returned as stored. Integer-valued files (8- or 16-bit)
    are normalised to [0, 1] and decoded by their colour-space metadata (see the module
    docstring), or as sRGB when they have none. Grey images are replicated to three
    channels; an alpha channel is dropped (the colour channels are returned as stored,
    not multiplied by alpha), with an :class:`AlphaIgnoredWarning` when some pixel is
    not opaque. An image with exactly two colour channels is refused.

    Args:
        path: the image file (any format OpenImageIO reads).
        transfer: ``"auto"`` (default), or ``"linear"`` / ``"srgb"`` to override the
            file's metadata.
        size: ``(width, height)`` the image must have, or None.

    Raises:
        ImageError: missing, unreadable or corrupt file (with OpenImageIO's message),
            an unknown transfer name, a size other than ``size``, or two colour channels.
    """
    oiio = _oiio()
    path = _path(path)
    transfer = _check_transfer_name(transfer, ("auto", *TRANSFERS))
    if size is not None:
        want_w, want_h = _size(size)
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # keep stored colour when alpha exists
    inp = _open(path, config)
    try:
        spec = inp.spec()
        if size is not None:
            if (spec.width, spec.height) != (want_w, want_h):
                raise ImageError(f"{path}: image is {spec.width}x{spec.height}, "
                                 f"expected {want_w}x{want_h}")
        is_float = _is_float_type(oiio, spec.format)
        if transfer == "auto":
            transfer = "linear" if is_float else _auto_transfer(spec)
        pixels = inp.read_image(0, 0, 0, spec.nchannels, "float")
        error = inp.geterror()
        if pixels is None or error:
            raise ImageError(f"{path}: {_first_line(error or oiio.geterror(), 'read failed')}")
    finally:
        inp.close()
    pixels = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    rgb = pixels[:, :, _colour_channels(spec, path)]
    _warn_if_transparent(pixels, spec, path)
    if transfer != "linear":
        rgb = _decoder(transfer)(rgb)
    return np.ascontiguousarray(rgb, dtype=np.float32)
