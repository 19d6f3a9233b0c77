"""Tests for ``rtfit render``: real renders with Mitsuba, real files with OpenImageIO."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from helpers import (
    HANG_S,
    Terminal,
    is_stopped,
    listing,
    read_only_directory,
    rtfit_argv,
    stopping_at_argv,
    unprivileged,
    wait_until,
)

from rtfit.cli import main
from rtfit.imageio import read_image, srgb_encode
from rtfit.rendering import render

BACKGROUND = (0.2, 0.4, 0.6)
LAMP = (0.25, 0.5, 0.75)

# A camera looking at an emissive square (which shows its radiance exactly) with
# background around it, a lit diffuse ball, and a glass ball partly in front of the square.
SCENE = f"""\
image 16 12
camera eye 0 0 5 lookat 0 0 0 up 0 1 0 fovy 40
background {BACKGROUND[0]} {BACKGROUND[1]} {BACKGROUND[2]}
ambient 0.1 0.1 0.1
light point position 3 4 5 intensity 0.8 0.8 0.8
material lamp emissive radiance {LAMP[0]} {LAMP[1]} {LAMP[2]}
material red diffuse kd 0.8 0.2 0.1
material glass specular_refraction eta 1.5
quad corner -0.5 -0.5 0 edge1 1 0 0 edge2 0 1 0 material lamp
sphere center -1.3 0 0 radius 0.4 material red
sphere center 0.6 0 1.5 radius 0.5 material glass
"""

CENTRE = (6, 7)  # (row, column) of a pixel whose centre ray hits the lamp square directly
CORNERS = [(0, 0), (0, -1), (-1, 0), (-1, -1)]  # rays that miss everything
LINE = re.compile(r"^(?P<path>.+): (?P<w>\d+)x(?P<h>\d+), (?P<spp>\d+) spp, "
                  r"(?P<s>\d+\.\d\d) s, (?P<mrays>[0-9.e+-]+) Mrays/s$")


@pytest.fixture
def scene(tmp_path):
    path = tmp_path / "scene.cfg"
    path.write_text(SCENE)
    return path


def render_cli(capsys, *argv) -> tuple[int, str, str]:
    code = main(["render", *map(str, argv)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_error(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# --- real renders ---------------------------------------------------------------------------


def test_render_to_exr_matches_the_library_and_known_pixels(tmp_path, capsys, scene):
    out = tmp_path / "out.exr"
    code, stdout, err = render_cli(capsys, scene, "-o", out)
    assert code == 0, err
    assert err == ""  # no progress bar when standard error is not a terminal
    match = LINE.match(stdout.strip())
    assert match, stdout
    assert match["path"] == str(out) and (match["w"], match["h"], match["spp"]) == ("16", "12", "1")
    assert float(match["mrays"]) > 0
    image = read_image(out, size=(16, 12))
    # an emitter and the background seen directly: their float32 values (one rounding)
    np.testing.assert_allclose(image[CENTRE], LAMP, rtol=1e-6)
    for corner in CORNERS:
        np.testing.assert_allclose(image[corner], BACKGROUND, rtol=1e-6)
    np.testing.assert_array_equal(image, render(scene, spp=1))
    assert sorted(os.listdir(tmp_path)) == ["out.exr", "scene.cfg"]


@pytest.mark.parametrize("transfer", [None, "linear", "srgb"])
def test_render_to_png_quantises_with_the_chosen_transfer(tmp_path, capsys, scene, transfer):
    exr, png = tmp_path / "ref.exr", tmp_path / "out.png"
    assert render_cli(capsys, scene, "-o", exr)[0] == 0
    extra = [] if transfer is None else ["--transfer", transfer]
    code, stdout, err = render_cli(capsys, scene, "-o", png, *extra)
    assert code == 0, err
    assert stdout.startswith(f"{png}: 16x12, 1 spp, ")
    linear = read_image(exr)
    back = read_image(png)  # decoded by the file's own colour-space record
    encode = srgb_encode if transfer == "srgb" else np.asarray
    expected = np.clip(linear.astype(np.float64), 0, 1)
    err_codes = np.abs(encode(back.astype(np.float64)) - encode(expected)) * 255
    assert err_codes.max() <= 0.5 + 1e-4
    codes = np.rint(read_image(png, transfer="linear")[CENTRE] * 255)
    np.testing.assert_array_equal(codes, np.rint(encode(np.array(LAMP)) * 255))


def test_render_options_reach_the_renderer(tmp_path, capsys, scene):
    out = tmp_path / "small.pfm"
    code, stdout, err = render_cli(capsys, scene, "-o", out, "--size", "8x6", "--spp", "4",
                                   "--fresnel", "exact", "--branching", "stochastic",
                                   "--max-depth", "2", "--seed", "7")
    assert code == 0, err
    assert stdout.startswith(f"{out}: 8x6, 4 spp, ")
    image = read_image(out, size=(8, 6))
    expected = render(scene, spp=4, fresnel="exact", branching="stochastic",
                            max_depth=2, seed=7, size=(8, 6))
    np.testing.assert_array_equal(image, expected)
    for corner in CORNERS:
        np.testing.assert_allclose(image[corner], BACKGROUND, rtol=1e-6)  # float32 value


def test_max_depth_zero_shows_background_through_glass(tmp_path, capsys, scene):
    deep, flat = tmp_path / "deep.exr", tmp_path / "flat.exr"
    assert render_cli(capsys, scene, "-o", deep)[0] == 0
    assert render_cli(capsys, scene, "-o", flat, "--max-depth", "0")[0] == 0
    a, b = read_image(deep), read_image(flat)
    # the lamp seen through the glass in the full render; at depth 0 the rays that leave
    # the glass are cut off and return the background (F·bg + (1 − F)·bg)
    changed = np.abs(a - b).max(axis=2) > 0.05
    assert changed.sum() >= 2
    np.testing.assert_allclose(b[changed], np.broadcast_to(BACKGROUND, b[changed].shape),
                               rtol=1e-5)  # F·bg + (1 − F)·bg in float32: a few u
    np.testing.assert_array_equal(a[CENTRE], b[CENTRE])  # direct view of the lamp unchanged


def test_a_terminal_shows_the_renderers_progress_and_then_clears_it(tmp_path, scene):
    """The bar appears once a render has taken PROGRESS_DELAY_S. rtfit is stopped as the
    render begins (its bar already made) and resumed once that delay has passed, so the
    render's reports show the bar on any machine, however fast."""
    from rtfit.commands.render import PROGRESS_DELAY_S

    terminal = Terminal()
    out = tmp_path / "big.exr"
    proc = terminal.spawn(stopping_at_argv("rtfit.rendering:Renderer.render", "render", scene,
                                           "-o", out, "--size", "320x240", "--spp", "16"))
    try:
        wait_until(proc, lambda: is_stopped(proc.pid), "rtfit stopped as the render began")
        time.sleep(2 * PROGRESS_DELAY_S)  # not a guess: the stopped process waits it out
        proc.send_signal(signal.SIGCONT)
        stdout, _ = proc.communicate(timeout=HANG_S)
        shown = terminal.read()
    finally:
        terminal.close()
    assert proc.returncode == 0 and stdout.startswith(f"{out}: 320x240, 16 spp, ")
    fractions = [int(x) for x in re.findall(r"render: +(\d+)%", shown)]
    assert fractions and fractions == sorted(fractions)
    assert "/1.23M " in shown  # samples done of 320 x 240 x 16
    assert shown.rstrip(" ").endswith("\r")  # the bar is erased


# --- bad input: one line, exit 1, nothing written -------------------------------------------

BAD_OPTIONS = [
    (["--spp", "0"], r"argument --spp: must be an integer 1\.\.2147483647, not '0'"),
    (["--spp", "many"], r"argument --spp: must be an integer"),
    (["--spp", "1.5"], r"argument --spp: must be an integer"),
    (["--size", "0x5"], r"argument --size: must be WxH with width and height 1\.\.16384"),
    (["--size", "20000x10"], r"1\.\.16384"),
    (["--size", "640"], r"argument --size: must be WxH"),
    (["--size=-3x4"], r"argument --size: must be WxH"),
    (["--max-depth", "65"], r"argument --max-depth: must be an integer 0\.\.64"),
    (["--max-depth", "-1"], r"argument --max-depth: must be an integer 0\.\.64"),
    (["--max-depth", "2.5"], r"argument --max-depth: must be an integer"),
    (["--fresnel", "fancy"], r"argument --fresnel: invalid choice: 'fancy' \(choose from "
                             r"'schlick', 'exact'\)"),
    (["--branching", "both"], r"argument --branching: invalid choice: 'both'"),
    (["--transfer", "gamma"], r"argument --transfer: invalid choice: 'gamma'"),
    (["--seed=-1"], r"argument --seed: must be an integer 0\.\.4294967295"),
    (["--variant", "bogus"], r"argument --variant: invalid choice: 'bogus'"),
    (["--bogus"], r"unrecognized arguments: --bogus"),
]


@pytest.mark.parametrize(("options", "message"), BAD_OPTIONS)
def test_bad_options_are_one_line_errors_and_touch_nothing(tmp_path, capsys, scene, options,
                                                           message):
    out = tmp_path / "out.png"
    out.write_bytes(b"precious")
    code, stdout, err = render_cli(capsys, scene, "-o", out, *options)
    assert code == 1 and stdout == ""
    line = assert_one_line_error(err)
    assert line.startswith("rtfit render: error: ")
    assert re.search(message, line), line
    assert out.read_bytes() == b"precious"
    assert sorted(os.listdir(tmp_path)) == ["out.png", "scene.cfg"]


@pytest.mark.parametrize(("target", "options", "message"), [
    ("out.exr", ["--transfer", "srgb"], r"--transfer applies only to 8-bit outputs"),
    ("out.bmp", [], r"unknown image extension '\.bmp'; supported: .*\.png"),
    ("out", [], r"unknown image extension '\(none\)'"),
])
def test_output_dependent_options(tmp_path, capsys, scene, target, options, message):
    out = tmp_path / target
    out.write_bytes(b"precious")
    code, _, err = render_cli(capsys, scene, "-o", out, *options)
    assert code == 1
    assert re.search(message, assert_one_line_error(err))
    assert out.read_bytes() == b"precious"


def test_missing_output_and_missing_directory(tmp_path, capsys, scene):
    code, _, err = render_cli(capsys, scene)
    assert code == 1
    assert "the following arguments are required: -o/--output" in assert_one_line_error(err)
    code, _, err = render_cli(capsys, scene, "-o", tmp_path / "no" / "out.png")
    assert code == 1 and "does not exist" in assert_one_line_error(err)
    assert not (tmp_path / "no").exists()
    code, _, err = render_cli(capsys, scene, "-o", tmp_path)
    assert code == 1 and "unknown image extension" in assert_one_line_error(err)
    (tmp_path / "d.png").mkdir()
    code, _, err = render_cli(capsys, scene, "-o", tmp_path / "d.png")
    assert code == 1 and "d.png: is a directory" in assert_one_line_error(err)


def test_a_read_only_directory_is_refused_before_rendering(tmp_path, scene):
    ro = read_only_directory(tmp_path / "ro")
    proc = subprocess.run(unprivileged(rtfit_argv("render", scene, "-o", ro / "out.png")),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and proc.stdout == ""
    assert assert_one_line_error(proc.stderr) == (
        f"rtfit render: error: argument -o/--output: {ro}/out.png: directory {ro} is not "
        "writable")
    assert listing(ro) == []


def test_malformed_cfg_reports_file_line_column_and_touches_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.cfg"
    bad.write_text(SCENE.replace("material red diffuse kd 0.8 0.2 0.1",
                                 "material red difuse kd 0.8 0.2 0.1"))
    out = tmp_path / "out.exr"
    out.write_bytes(b"precious")
    code, stdout, err = render_cli(capsys, bad, "-o", out)
    assert code == 1 and stdout == ""
    line = assert_one_line_error(err)
    assert re.match(rf"^{re.escape(str(bad))}:7:\d+: ", line), line
    assert "difuse" in line
    assert out.read_bytes() == b"precious"
    code, _, err = render_cli(capsys, tmp_path / "none.cfg", "-o", out)
    assert code == 1
    assert assert_one_line_error(err).startswith(f"{tmp_path / 'none.cfg'}:1:1: ")


def test_the_real_command_line_exits_1_without_a_traceback(tmp_path):
    bad = tmp_path / "bad.cfg"
    bad.write_text("image 16 12\ncamera eye 0 0 5 lookat 0 0 0 up 0 1 0 fovy 400\n")
    out = tmp_path / "out.png"
    out.write_bytes(b"precious")
    for argv, pattern in [
        ([str(bad), "-o", str(out)], rf"^{re.escape(str(bad))}:2:\d+: .*fovy"),
        ([str(bad), "-o", str(out), "--spp", "0"], r"^rtfit render: error: argument --spp"),
    ]:
        proc = subprocess.run([sys.executable, "-m", "rtfit.cli", "render", *argv],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 1 and proc.stdout == ""
        assert re.search(pattern, assert_one_line_error(proc.stderr)), proc.stderr
    assert out.read_bytes() == b"precious"
