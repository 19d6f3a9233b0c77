"""Tests for rtfit.imageio: real files written and read with OpenImageIO."""

from __future__ import annotations

import os
import stat
import subprocess
import sys

import numpy as np
import OpenImageIO as oiio
import pytest

import rtfit
from rtfit.errors import ImageError
from rtfit.imageio import (
    WRITE_EXTENSIONS,
    AlphaIgnoredWarning,
    read_image,
    read_image_info,
    srgb_decode,
    srgb_encode,
)
from rtfit.imageio import write_image as write

STEP = 1 / 255  # one 8-bit code
# Tolerances:
# a float32 image read back as float32 (decoded codes, normalised integers): a few
# float32 roundings of values ≤ 1 (u ≈ 6e-8), with margin
FLOAT32_READ = 1e-6
# one float32 rounding of a value ≤ 1 (u = 6e-8), with margin
ONE_ROUNDING = 1e-7
# the sRGB curve evaluated in float64: exact to ~1e3 ulp
FLOAT64_CURVE = 1e-12
# RGBE (.hdr): 8-bit mantissas sharing the largest channel's exponent, so a value is
# within 1/128 of that channel (half a step of 1/256 of its power of two, times 2)
RGBE_STEP = 1 / 128


def ramp(h: int = 6, w: int = 9) -> np.ndarray:
    """An (h, w, 3) image covering [0, 1] with distinct channels, both ends included."""
    v = np.linspace(0.0, 1.0, h * w * 3, dtype=np.float32).reshape(h, w, 3)
    return np.ascontiguousarray(v[:, :, [0, 2, 1]])


def smooth(h: int = 32, w: int = 48) -> np.ndarray:
    """A smooth image that JPEG compresses with small error."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([0.1 + 0.8 * x / (w - 1), 0.2 + 0.6 * y / (h - 1),
                     np.full_like(x, 0.45)], axis=2)


def oiio_write(path, data: np.ndarray, pixel_type: str, **attributes) -> None:
    """Write pixels with OpenImageIO directly (no rtfit involved)."""
    data = np.ascontiguousarray(data)
    h, w = data.shape[:2]
    c = 1 if data.ndim == 2 else data.shape[2]
    spec = oiio.ImageSpec(w, h, c, pixel_type)
    names = attributes.pop("channelnames", None)
    if names is not None:
        spec.channelnames = names
        spec.alpha_channel = names.index("A") if "A" in names else -1
    for key, value in attributes.items():
        spec.attribute(key.replace("__", ":"), value)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec), out.geterror()
    assert out.write_image(data), out.geterror()
    assert out.close()


def oiio_attrs(path) -> dict:
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    attrs = {a.name: a.value for a in inp.spec().extra_attribs}
    inp.close()
    return attrs


def png_chunks(path) -> dict[bytes, list[bytes]]:
    with open(path, "rb") as f:
        data = f.read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, {}
    while pos < len(data):
        n = int.from_bytes(data[pos:pos + 4], "big")
        chunks.setdefault(data[pos + 4:pos + 8], []).append(data[pos + 8:pos + 8 + n])
        pos += 12 + n
    return chunks


def listing(directory) -> list[str]:
    return sorted(os.listdir(directory))


# --- transfer functions ---------------------------------------------------------------------


def test_srgb_curve_known_values_and_inverse():
    # IEC 61966-2-1: linear segment below 0.0031308, 0.5 linear encodes to ~0.7354
    assert srgb_encode(np.array(0.0)) == 0.0
    assert srgb_encode(np.array(1.0)) == pytest.approx(1.0)
    assert srgb_encode(np.array(0.002)) == pytest.approx(0.02584)
    assert srgb_encode(np.array(0.5)) == pytest.approx(0.735357, abs=1e-6)  # 6 digits given
    x = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(srgb_decode(srgb_encode(x)), x, atol=FLOAT64_CURVE)


# --- float formats --------------------------------------------------------------------------


@pytest.mark.parametrize("ext", [".exr", ".pfm", ".tif", ".tiff"])
def test_float_formats_round_trip_exactly(tmp_path, ext):
    rng = np.random.default_rng(3)
    img = (rng.standard_normal((7, 5, 3)) * 10).astype(np.float32)  # negatives and > 1 kept
    path = tmp_path / f"x{ext}"
    write(path, img)
    back = read_image(path)
    assert back.dtype == np.float32 and back.shape == (7, 5, 3)
    np.testing.assert_array_equal(back, img)
    assert read_image_info(path).transfer == "linear"


def test_exr_is_full_float_and_tagged_linear(tmp_path):
    path = tmp_path / "x.exr"
    img = np.full((2, 3, 3), 1 + 2**-20, np.float32)  # not representable in half
    write(path, img)
    inp = oiio.ImageInput.open(str(path))
    assert str(inp.spec().format) == "float"
    inp.close()
    attrs = oiio_attrs(path)
    assert attrs["oiio:ColorSpace"] == "lin_rec709_scene"
    assert attrs["rtfit:transfer"] == "linear"
    np.testing.assert_array_equal(read_image(path), img)


def test_hdr_round_trip_within_rgbe_precision(tmp_path):
    img = np.random.default_rng(4).uniform(0.01, 50, (6, 4, 3)).astype(np.float32)
    path = tmp_path / "x.hdr"
    write(path, img)
    back = read_image(path)
    np.testing.assert_allclose(back, img, atol=float(img.max()) * RGBE_STEP)
    assert back.shape == img.shape
    write(path, np.array([[[-1.0, 0.5, 0.25]]], np.float32))  # RGBE has no sign
    np.testing.assert_allclose(read_image(path), [[[0.0, 0.5, 0.25]]], atol=STEP)


def test_float_formats_write_non_finite_values(tmp_path):
    img = np.zeros((2, 2, 3), np.float32)
    img[0, 0] = [np.nan, np.inf, -np.inf]
    for ext in (".exr", ".pfm", ".tif"):
        write(tmp_path / f"n{ext}", img)
        back = read_image(tmp_path / f"n{ext}")
        assert np.isnan(back[0, 0, 0]) and back[0, 0, 1] == np.inf and back[0, 0, 2] == -np.inf
        assert (back[1:] == 0).all()


def test_float_formats_reject_a_non_linear_transfer(tmp_path):
    with pytest.raises(ImageError, match="linear values"):
        write(tmp_path / "x.exr", ramp(), transfer="srgb")
    write(tmp_path / "x.exr", ramp(), transfer="linear")
    assert listing(tmp_path) == ["x.exr"]


def test_pfm_keeps_the_top_row_on_top(tmp_path):
    h, w = 5, 4
    img = np.zeros((h, w, 3), np.float32)
    img[:, :, 0] = np.arange(h, dtype=np.float32)[:, None]  # row index: 0 at the top
    img[:, :, 1] = np.arange(w, dtype=np.float32)[None, :]
    path = tmp_path / "g.pfm"
    write(path, img)
    # parse the file by hand: PFM stores scanlines bottom to top
    raw = path.read_bytes()
    magic, dims, scale, payload = raw.split(b"\n", 3)
    assert magic == b"PF" and dims.split() == [b"4", b"5"]
    stored = np.frombuffer(payload, dtype="<f4" if float(scale) < 0 else ">f4").reshape(h, w, 3)
    np.testing.assert_array_equal(stored[::-1], img)
    back = read_image(path)
    assert back[0, 0, 0] == 0 and back[-1, 0, 0] == h - 1
    np.testing.assert_array_equal(back[0, :, 1], np.arange(w))


# --- 8-bit formats --------------------------------------------------------------------------


@pytest.mark.parametrize("transfer", ["linear", "srgb"])
def test_png_round_trip_within_half_a_step_in_the_encoded_domain(tmp_path, transfer):
    img = ramp()
    path = tmp_path / f"{transfer}.png"
    write(path, img, transfer=transfer)
    back = read_image(path)
    assert back.dtype == np.float32 and back.shape == img.shape
    encode = srgb_encode if transfer == "srgb" else np.asarray
    err = np.abs(encode(back.astype(np.float64)) - encode(img.astype(np.float64)))
    assert err.max() <= 0.5 * STEP + FLOAT32_READ  # rounded to the nearest code
    assert back[0, 0, 0] == 0 and back.max() == pytest.approx(1.0, abs=ONE_ROUNDING)
    info = read_image_info(path)
    assert info == (9, 6, 3, "uint8", transfer)


def test_png_default_transfer_is_linear_and_recorded(tmp_path):
    path = tmp_path / "d.png"
    write(path, np.full((3, 4, 3), 0.5, np.float32))
    inp = oiio.ImageInput.open(str(path))
    raw = inp.read_image("uint8")
    inp.close()
    assert (raw == 128).all()  # 0.5 * 255 = 127.5, no curve applied
    chunks = png_chunks(path)
    assert chunks[b"gAMA"] == [(100000).to_bytes(4, "big")]  # gamma 1.0
    assert b"sRGB" not in chunks
    assert b"rtfit:transfer\x00linear" in chunks[b"tEXt"]
    attrs = oiio_attrs(path)
    assert attrs["oiio:ColorSpace"] == "lin_rec709_scene"


def test_png_srgb_is_recorded_in_png_chunks(tmp_path):
    path = tmp_path / "s.png"
    write(path, np.full((3, 4, 3), 0.5, np.float32), transfer="srgb")
    inp = oiio.ImageInput.open(str(path))
    raw = inp.read_image("uint8")
    inp.close()
    assert (raw == round(0.735357 * 255)).all()
    chunks = png_chunks(path)
    assert b"sRGB" in chunks and b"gAMA" in chunks
    assert oiio_attrs(path)["oiio:ColorSpace"] == "srgb_rec709_scene"


@pytest.mark.parametrize("transfer", ["linear", "srgb"])
def test_jpeg_round_trip_and_metadata(tmp_path, transfer):
    img = smooth()
    path = tmp_path / f"{transfer}.jpg"
    write(path, img, transfer=transfer)
    attrs = oiio_attrs(path)
    assert attrs["jpeg:subsampling"] == "4:4:4"
    if transfer == "srgb":
        assert attrs["Exif:ColorSpace"] == 1
        assert "Exif:Gamma" not in attrs
    else:
        assert attrs["Exif:ColorSpace"] == 65535
        assert attrs["Exif:Gamma"] == pytest.approx(1.0)
    back = read_image(path)
    encode = srgb_encode if transfer == "srgb" else np.asarray
    err = np.abs(encode(back.astype(np.float64)) - encode(img.astype(np.float64)))
    assert err.max() <= 4 * STEP  # lossy, but close on a smooth image
    assert read_image_info(path).transfer == transfer


def test_metadata_is_overridden_by_an_explicit_transfer(tmp_path):
    img = ramp()
    for ext in (".png", ".jpg"):
        path = tmp_path / f"lin{ext}"
        write(path, img, transfer="linear")
        as_linear = read_image(path)
        as_srgb = read_image(path, transfer="srgb")
        np.testing.assert_allclose(as_srgb, srgb_decode(as_linear), atol=FLOAT32_READ)
        assert not np.allclose(as_srgb, as_linear, atol=0.01)  # the curves differ by up to 0.2
    path = tmp_path / "s.png"
    write(path, img, transfer="srgb")
    codes = read_image(path, transfer="linear")
    np.testing.assert_allclose(codes * 255, np.rint(srgb_encode(img) * 255),
                               atol=255 * FLOAT32_READ)


def test_8bit_without_colour_space_metadata_is_read_as_srgb(tmp_path):
    codes = np.arange(0, 256, 4, dtype=np.uint8)[: 8 * 8].reshape(8, 8)
    codes = np.stack([codes, codes[::-1], codes.T], axis=2)
    png = tmp_path / "plain.png"
    oiio_write(png, codes, "uint8", oiio__ColorSpace="unknown")  # OIIO then writes no chunk
    chunks = png_chunks(png)
    assert b"sRGB" not in chunks and b"gAMA" not in chunks and b"tEXt" not in chunks
    jpg = tmp_path / "plain.jpg"
    oiio_write(jpg, codes, "uint8")
    assert "Exif:ColorSpace" not in oiio_attrs(jpg)
    for path in (png, jpg):
        assert read_image_info(path).transfer == "srgb"
    np.testing.assert_allclose(read_image(png), srgb_decode(codes / 255.0), atol=FLOAT32_READ)
    np.testing.assert_allclose(read_image(png, transfer="linear"), codes / 255.0,
                               atol=FLOAT32_READ)
    jpeg_back = read_image(jpg, transfer="linear")
    np.testing.assert_allclose(read_image(jpg), srgb_decode(jpeg_back), atol=FLOAT32_READ)


def test_16bit_png_is_normalised_with_the_same_transfer_rules(tmp_path):
    codes = np.linspace(0, 65535, 4 * 5 * 3).round().astype(np.uint16).reshape(4, 5, 3)
    tagged = tmp_path / "lin16.png"
    oiio_write(tagged, codes, "uint16", oiio__ColorSpace="lin_rec709_scene")
    np.testing.assert_allclose(read_image(tagged), codes / 65535.0, atol=FLOAT32_READ)
    assert read_image_info(tagged).pixel_type == "uint16"
    plain = tmp_path / "plain16.png"
    oiio_write(plain, codes, "uint16", oiio__ColorSpace="unknown")
    np.testing.assert_allclose(read_image(plain), srgb_decode(codes / 65535.0),
                               atol=FLOAT32_READ)
    np.testing.assert_allclose(read_image(plain, transfer="linear"), codes / 65535.0,
                               atol=FLOAT32_READ)


def test_gamma_tagged_png_is_decoded_as_a_power_law(tmp_path):
    codes = np.array([[[0, 64, 128], [192, 255, 30]]], np.uint8)
    path = tmp_path / "g22.png"
    oiio_write(path, codes, "uint8", oiio__ColorSpace="g22_rec709_scene")
    assert png_chunks(path)[b"gAMA"] == [(45455).to_bytes(4, "big")]
    assert read_image_info(path).transfer == "gamma 2.2"
    np.testing.assert_allclose(read_image(path), (codes / 255.0) ** 2.2, rtol=1e-4,
                               atol=FLOAT32_READ)  # (rtol: float32 pow)


def test_values_are_clamped_in_8bit_formats(tmp_path):
    img = np.array([[[-0.5, 1.5, 0.25], [7.0, -1e9, 1.0]]], np.float32)
    path = tmp_path / "c.png"
    write(path, img)
    back = read_image(path)
    np.testing.assert_allclose(back, [[[0, 1, 64 / 255], [1, 0, 1]]], atol=ONE_ROUNDING)


def test_grey_images_are_replicated_to_three_channels(tmp_path):
    grey = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    for ext in (".png", ".exr", ".hdr", ".pfm", ".jpg"):
        path = tmp_path / f"g{ext}"
        write(path, grey)
        back = read_image(path)
        assert back.shape == (3, 4, 3)
        np.testing.assert_array_equal(back[..., 0], back[..., 1])
        np.testing.assert_array_equal(back[..., 0], back[..., 2])
        # half a code; JPEG's quantised DCT of a flat grey, a few codes; RGBE's mantissa
        tol = {".png": 0.5 * STEP, ".jpg": 3 * STEP, ".hdr": RGBE_STEP}.get(ext, 0)
        np.testing.assert_allclose(back[..., 0], grey, atol=tol + ONE_ROUNDING)
    write(tmp_path / "g1.exr", grey[:, :, None])
    np.testing.assert_array_equal(read_image(tmp_path / "g1.exr")[..., 1], grey)


def test_alpha_is_dropped_with_a_warning_and_colour_kept_as_stored(tmp_path):
    rgba = np.zeros((2, 3, 4), np.uint8)
    rgba[..., :3] = [200, 100, 50]
    rgba[..., 3] = 128
    path = tmp_path / "a.png"
    oiio_write(path, rgba, "uint8", oiio__ColorSpace="lin_rec709_scene",
               oiio__UnassociatedAlpha=1)
    with pytest.warns(AlphaIgnoredWarning, match=r"a\.png: its alpha channel is ignored "
                                                 r"\(6 of 6 pixels are not opaque\)"):
        back = read_image(path)
    assert back.shape == (2, 3, 3)
    np.testing.assert_allclose(back[0, 0], np.array([200, 100, 50]) / 255, atol=FLOAT32_READ)
    # grey and an opaque alpha (channels Y, A): grey, and nothing to warn about
    ga = np.zeros((2, 2, 2), np.float32)
    ga[..., 0], ga[..., 1] = 0.25, 1.0
    path = tmp_path / "ga.exr"
    oiio_write(path, ga, "float", channelnames=("Y", "A"))
    np.testing.assert_array_equal(read_image(path), np.full((2, 2, 3), 0.25, np.float32))


def test_two_colour_channels_are_refused_not_read_as_grey(tmp_path):
    """Before, R and G without B were read as grey from R, G dropped."""
    path = tmp_path / "rg.exr"
    oiio_write(path, np.full((2, 2, 2), 0.5, np.float32), "float")  # channels R, G
    with pytest.raises(ImageError, match=r"rg\.exr: 2 colour channels \(R, G\) are neither "
                                         r"RGB nor grey"):
        read_image(path)


def test_write_accepts_anything_numpy_accepts_and_top_level_names(tmp_path):
    path = tmp_path / "l.exr"
    rtfit.write_image(str(path), [[[0.0, 0.5, 1.0]]])
    np.testing.assert_array_equal(rtfit.read_image(path), [[[0.0, 0.5, 1.0]]])


def test_written_files_get_ordinary_permissions(tmp_path):
    path = tmp_path / "p.png"
    write(path, ramp())
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~umask


# --- failures and atomicity -----------------------------------------------------------------


def existing(tmp_path, name: str) -> tuple[os.PathLike, bytes]:
    path = tmp_path / name
    path.write_bytes(b"precious")
    return path, b"precious"


def test_non_finite_values_in_8bit_are_an_error_and_leave_the_target(tmp_path):
    path, before = existing(tmp_path, "out.png")
    img = ramp()
    img[2, 3, 1] = np.nan
    with pytest.raises(ImageError, match=r"not finite \(first at x=3, y=2\)"):
        write(path, img)
    assert path.read_bytes() == before
    assert listing(tmp_path) == ["out.png"]


def test_wrong_shape_is_an_error_and_leaves_the_target(tmp_path):
    path, before = existing(tmp_path, "out.exr")
    for bad in (np.zeros((4, 4, 4)), np.zeros(5), np.zeros((0, 3, 3)), [["a", "b"]]):
        with pytest.raises(ImageError):
            write(path, bad)
    with pytest.raises(ImageError, match=r"\(H, W, 3\) or \(H, W\); got \(4, 4, 4\)"):
        write(path, np.zeros((4, 4, 4)))
    assert path.read_bytes() == before
    assert listing(tmp_path) == ["out.exr"]


def test_a_failed_oiio_write_is_an_image_error_and_leaves_nothing(tmp_path):
    """A real refusal: JPEG holds at most 65500 pixels a side. (An interrupted write is
    tested with a real signal in test_interrupts.py.)"""
    path, before = existing(tmp_path, "out.jpg")
    with pytest.raises(ImageError, match=r"^.*out\.jpg: jpeg image resolution may not exceed"):
        write(path, np.zeros((1, 70000, 3), np.float32))
    assert path.read_bytes() == before
    assert listing(tmp_path) == ["out.jpg"]


def test_a_successful_write_replaces_the_target_and_leaves_no_temp(tmp_path):
    path, before = existing(tmp_path, "out.png")
    write(path, ramp())
    assert path.read_bytes() != before
    assert read_image(path).shape == (6, 9, 3)
    assert listing(tmp_path) == ["out.png"]


def test_unknown_extension_lists_the_supported_ones(tmp_path):
    with pytest.raises(ImageError) as info:
        write(tmp_path / "x.bmp", ramp())
    message = str(info.value)
    assert "'.bmp'" in message and all(ext in message for ext in WRITE_EXTENSIONS)
    with pytest.raises(ImageError, match=r"\(none\)"):
        write(tmp_path / "noext", ramp())
    assert listing(tmp_path) == []


def test_missing_directory_and_bad_transfer_are_errors(tmp_path):
    with pytest.raises(ImageError, match="does not exist"):
        write(tmp_path / "nope" / "x.png", ramp())
    with pytest.raises(ImageError, match="unknown transfer 'gamma'"):
        write(tmp_path / "x.png", ramp(), transfer="gamma")
    with pytest.raises(ImageError, match="unknown transfer"):
        read_image(tmp_path / "x.png", transfer="rec709")
    (tmp_path / "d.png").mkdir()
    with pytest.raises(ImageError, match="is a directory"):
        write(tmp_path / "d.png", ramp())
    assert listing(tmp_path) == ["d.png"]


def test_missing_and_corrupt_files_are_one_line_image_errors(tmp_path):
    good = tmp_path / "good.png"
    write(good, np.random.default_rng(0).random((32, 32, 3)))
    exr = tmp_path / "good.exr"
    write(exr, np.random.default_rng(0).random((32, 32, 3)))
    (tmp_path / "text.png").write_text("hello, not a png")
    (tmp_path / "cut.png").write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    (tmp_path / "cut.exr").write_bytes(exr.read_bytes()[: exr.stat().st_size * 3 // 4])
    (tmp_path / "cut.jpg").write_bytes(b"\xff\xd8\xff\xe0" + b"\0" * 40)
    for name in ("missing.png", "text.png", "cut.png", "cut.exr", "cut.jpg"):
        with pytest.raises(ImageError) as info:
            read_image(tmp_path / name)
        message = str(info.value)
        assert "\n" not in message and message.startswith(str(tmp_path / name) + ": ")
        assert len(message) > len(str(tmp_path / name)) + 3
    with pytest.raises(ImageError, match="no such file"):
        read_image_info(tmp_path / "missing.png")
    with pytest.raises(ImageError, match="Not a PNG file"):
        read_image(tmp_path / "text.png")


def test_size_mismatch_names_both_sizes(tmp_path):
    path = tmp_path / "s.png"
    write(path, ramp(6, 9))
    assert read_image(path, size=(9, 6)).shape == (6, 9, 3)
    with pytest.raises(ImageError, match=r"is 9x6, expected 6x9"):
        read_image(path, size=(6, 9))
    with pytest.raises(ImageError, match=r"size must be \(width, height\)"):
        read_image(path, size=(9,))


# --- bad arguments: one ImageError line, nothing written -----------------------------------


def one_line_error(call) -> str:
    with pytest.raises(ImageError) as info:
        call()
    message = str(info.value)
    assert "\n" not in message
    return message


@pytest.mark.parametrize("path, message", [
    (None, "an image path must be a str or os.PathLike, not NoneType"),
    (42, "an image path must be a str or os.PathLike, not int"),
    (b"x.png", "an image path must be a str or os.PathLike, not bytes"),
    ("", "'' is not a file name"),
    ("a\0b.png", "is not a file name"),
])
def test_bad_paths_are_one_line_image_errors(path, message):
    for call in (lambda: write(path, ramp()), lambda: read_image(path),
                 lambda: read_image_info(path)):
        assert message in one_line_error(call)


@pytest.mark.parametrize("image, message", [
    (np.zeros((2, 2, 3), complex), "dtype complex128; give real numbers"),
    (np.array([["a", "b"]]), "dtype <U1"),
    ([[None, None]], "dtype object"),
    (np.zeros((2, 2, 3), "datetime64[s]"), "dtype datetime64[s]"),
    ([[0.5, 0.5], [0.5]], "not numeric"),
    (np.zeros((2, 2, 4)), "got (2, 2, 4)"),
    (np.zeros((2, 2, 3, 1)), "got (2, 2, 3, 1)"),
    (np.zeros((0, 2, 3)), "empty image"),
])
def test_bad_arrays_are_one_line_image_errors(tmp_path, image, message):
    assert message in one_line_error(lambda: write(tmp_path / "x.exr", image))
    assert listing(tmp_path) == []


@pytest.mark.parametrize("size", [(0, 6), (9.0, 6), (9, -6), (True, 6), (9, 6, 1), "9x6", 9])
def test_a_bad_size_is_a_one_line_image_error(tmp_path, size):
    path = tmp_path / "s.png"
    write(path, ramp(6, 9))
    assert "size must be (width, height)" in one_line_error(lambda: read_image(path, size=size))


@pytest.mark.parametrize("transfer", [3, None, "gamma", b"srgb"])
def test_a_bad_read_transfer_is_a_one_line_image_error(tmp_path, transfer):
    path = tmp_path / "s.png"
    write(path, ramp())
    assert "unknown transfer" in one_line_error(lambda: read_image(path, transfer=transfer))


def test_targets_that_are_not_regular_files_are_refused(tmp_path):
    os.mkfifo(tmp_path / "pipe.png")
    assert "exists and is not a regular file" in one_line_error(
        lambda: write(tmp_path / "pipe.png", ramp()))
    (tmp_path / "f").write_text("")
    assert "is not a directory" in one_line_error(lambda: write(tmp_path / "f" / "x.png", ramp()))
    assert stat.S_ISFIFO(os.stat(tmp_path / "pipe.png").st_mode)


def test_unreadable_and_unwritable_files_are_one_line_image_errors(tmp_path):
    from helpers import read_only_directory, unprivileged

    secret = tmp_path / "secret.png"
    write(secret, ramp())
    secret.chmod(0o000)
    ro = read_only_directory(tmp_path / "ro")
    code = ("import numpy as np, rtfit\n"
            f"for call in (lambda: rtfit.read_image({str(secret)!r}), "
            f"lambda: rtfit.write_image({str(ro / 'x.png')!r}, np.zeros((2, 2, 3)))):\n"
            "    try:\n        call()\n"
            "    except rtfit.errors.ImageError as exc:\n        print(exc)\n")
    proc = subprocess.run(unprivileged([sys.executable, "-c", code]), capture_output=True,
                          text=True, timeout=60)
    assert proc.stdout.splitlines() == [f"{secret}: permission denied",
                                        f"{ro}/x.png: directory {ro} is not writable"]
    assert listing(ro) == []
