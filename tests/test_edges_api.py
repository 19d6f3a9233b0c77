"""The library at its edges: what a user could plausibly pass to each public function
gives rtfit's own error in one line (or a documented result), never Dr.Jit's,
numpy's or Python's raw error; outputs through symbolic links and onto a full disk.
"""

from __future__ import annotations

import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

import rtfit
from rtfit import cfg
from rtfit.errors import (
    ArgumentError,
    CfgError,
    ImageError,
    ParameterError,
    RenderError,
    RtfitError,
    SceneError,
    TranslationError,
)
from rtfit.scene import Image

ROOT = pathlib.Path(__file__).resolve().parents[1]
REFRACT = ROOT / "scenes" / "refract.cfg"


@pytest.fixture(scope="module")
def scene() -> rtfit.scene.Scene:
    return rtfit.parse_cfg(REFRACT.read_text().replace("image 640 480", "image 8 6"),
                           "small.cfg")


def one_line(exc: BaseException) -> str:
    text = str(exc)
    assert isinstance(exc, RtfitError) and "\n" not in text and text, repr(exc)
    return text


# --- render ------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [-1, 2**32, 1.5, True, "0", None])
def test_a_seed_outside_0_to_2_32_is_a_render_error(scene, seed):
    """Before: Dr.Jit's "drjit.opaque(...) could not construct output" for -1 and 2**32,
    and 1.5 silently truncated."""
    with pytest.raises(RenderError) as info:
        rtfit.render(scene, seed=seed)
    assert one_line(info.value) == f"seed must be an integer 0..4294967295, not {seed!r}"


def test_numpy_integers_are_seeds_and_the_largest_seed_renders(scene):
    a = rtfit.render(scene, seed=np.uint32(2**32 - 1), spp=2)
    np.testing.assert_array_equal(a, rtfit.render(scene, seed=2**32 - 1, spp=2))


@pytest.mark.parametrize("what, message", [
    (None, "a scene must be a Scene or the path of a .cfg file, not NoneType"),
    (123, "a scene must be a Scene or the path of a .cfg file, not int"),
])
def test_a_scene_that_is_neither_a_scene_nor_a_path(what, message):
    with pytest.raises(RenderError) as info:
        rtfit.render(what)
    assert one_line(info.value) == message


@pytest.mark.parametrize("size, message", [
    ((10,), "size must be (width, height), not (10,)"),
    (10, "size must be (width, height), not 10"),
    ((10.0, 8), "size must be (width, height) of integers, not (10.0, 8)"),
    ((0, 8), "image size must be 1..16384 in each axis, not 0x8"),
])
def test_a_bad_size_is_a_render_error(scene, size, message):
    with pytest.raises(RenderError) as info:
        rtfit.render(scene, size=size)
    assert one_line(info.value) == message


def test_numpy_integer_sizes_render(scene):
    assert rtfit.render(scene, size=(np.int64(4), np.int32(3))).shape == (3, 4, 3)


def test_a_parameter_set_to_nan_is_refused_when_set(scene):
    """Before, the render was NaN pixels."""
    r = rtfit.Renderer(scene)
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ParameterError) as info:
            r.params["glass.eta"] = bad
        assert one_line(info.value) == f"glass.eta must be finite, not {bad!r}"
    r.params["glass.eta"] = 1.6  # a finite value still goes through
    r.params.update()
    assert np.isfinite(r.render()).all()


# --- the scene model, .cfg text and translation -----------------------------------------------


def test_image_and_max_depth_accept_numpy_integers_and_refuse_floats_and_bools():
    """Before, np.int64 was refused for Image while spp took it, and 10.0 was accepted."""
    assert Image(np.int64(10), np.int32(8)) == Image(10, 8)
    assert type(Image(np.int64(10), 8).width) is int
    for bad in (10.0, True, "10"):
        with pytest.raises(SceneError, match="image width must be an integer"):
            Image(bad, 8)


def test_dump_and_parse_refuse_what_is_not_theirs():
    with pytest.raises(ArgumentError) as info:
        rtfit.dump_cfg(str(REFRACT))
    assert one_line(info.value) == ("dump_cfg needs a Scene, not str (parse_cfg turns .cfg "
                                    "text into one)")
    with pytest.raises(ArgumentError, match="parse_cfg needs str or bytes, not int"):
        rtfit.parse_cfg(42)
    with pytest.raises(ArgumentError, match="load_cfg needs the path of a .cfg file, not "
                                            "NoneType"):
        rtfit.load_cfg(None)
    assert issubclass(ArgumentError, TypeError)  # what Python code may already catch


@pytest.mark.parametrize("function", ["to_mitsuba", "to_mitsuba_stock"])
def test_translation_needs_a_scene_not_a_path(function):
    with pytest.raises(TranslationError) as info:
        getattr(rtfit, function)(str(REFRACT))
    assert one_line(info.value) == (f"{function} needs a Scene, not str (read the file with "
                                    "rtfit.load_cfg first)")


def test_a_huge_line_is_refused_quickly_at_its_line_and_column():
    """A 10 MB line took 6.8 s and 650 MB to refuse; now it is refused before it is split."""
    text = "image 4 3\nsphere " + "1 " * 5_000_000 + "\n"
    with pytest.raises(CfgError) as info:
        rtfit.parse_cfg(text, "long.cfg")
    assert str(info.value) == (f"long.cfg:2:{cfg.MAX_LINE_LENGTH + 1}: line is longer than "
                               f"{cfg.MAX_LINE_LENGTH} characters")
    words = "image 4 3\ncamera eye " + " ".join(["0"] * 300)
    with pytest.raises(CfgError) as info:
        rtfit.parse_cfg(words, "words.cfg")
    column = len("camera eye ") + 2 * (cfg.MAX_TOKENS - 2) + 1  # the first word beyond
    assert str(info.value) == (f"words.cfg:2:{column}: more than {cfg.MAX_TOKENS} words on "
                               "one line (no statement has that many)")
    # a long comment within the limit is fine
    rtfit.parse_cfg(REFRACT.read_text() + "# " + "x" * 60000 + "\n")


# --- fitting helpers --------------------------------------------------------------------------


@pytest.mark.parametrize("options, message", [
    ({"exposure": -1}, "exposure must be a finite number > 0, not -1"),
    ({"exposure": float("nan")}, "exposure must be a finite number > 0, not nan"),
    ({"exposure": 0}, "exposure must be a finite number > 0, not 0"),
    ({"noise": -1}, "noise must be a finite number >= 0, not -1"),
    ({"noise": float("inf")}, "noise must be a finite number >= 0, not inf"),
    ({"seed": 1.5}, "seed must be an integer >= 0, not 1.5"),
])
def test_make_photo_target_refuses_what_no_camera_does(options, message):
    with pytest.raises(ImageError) as info:
        rtfit.make_photo_target(np.full((2, 2, 3), 0.5), **options)
    assert one_line(info.value) == message


def test_make_photo_target_accepts_noise_zero_and_numpy_numbers():
    out = rtfit.make_photo_target(np.full((2, 2, 3), 0.5), exposure=np.float32(1.0), noise=0,
                                  seed=np.int64(3))
    assert out.dtype == np.float32 and out.shape == (2, 2, 3)


def test_a_fit_result_is_indexed_by_what_was_fitted(scene, tmp_path):
    target = tmp_path / "t.exr"
    small = rtfit.parse_cfg(REFRACT.read_text().replace("image 640 480", "image 40 30"))
    rtfit.write_image(target, rtfit.render(small))
    # one grey value cannot match the blue background: diagnosing would say so
    result = rtfit.fit(small, target, ["background:grey"], init={"background": (0.3,) * 3},
                       diagnose=False)
    value = result.estimates["background:grey"]
    assert result["background"] == result["background:grey"] == value  # its one component
    with pytest.raises(ParameterError) as info:
        result["glass.eta"]
    assert one_line(info.value) == ("'glass.eta' was not fitted; the fitted parameters are "
                                    "background:grey")


# --- outputs ------------------------------------------------------------------------------------


def test_an_output_that_is_a_symbolic_link_is_written_through_it(tmp_path):
    """Before, the link was replaced by a regular file; now its target is replaced
    (atomically) and the link stays, as the shell's > does."""
    real = tmp_path / "data" / "render.exr"
    real.parent.mkdir()
    real.write_bytes(b"old")
    link = tmp_path / "out.exr"
    link.symlink_to(real)
    rtfit.write_image(link, np.full((2, 2, 3), 0.25, np.float32))
    assert link.is_symlink() and os.readlink(link) == str(real)
    np.testing.assert_array_equal(rtfit.read_image(real), np.full((2, 2, 3), 0.25))
    dangling = tmp_path / "new.exr"
    dangling.symlink_to(tmp_path / "data" / "made.exr")
    rtfit.write_image(dangling, np.zeros((1, 1, 3)))
    assert dangling.is_symlink() and (tmp_path / "data" / "made.exr").is_file()
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == ["made.exr", "render.exr"]
    (tmp_path / "a.exr").symlink_to(tmp_path / "b.exr")
    (tmp_path / "b.exr").symlink_to(tmp_path / "a.exr")
    with pytest.raises(ImageError, match=r"a\.exr: is a loop of symbolic links"):
        rtfit.write_image(tmp_path / "a.exr", np.zeros((1, 1, 3)))
    assert (tmp_path / "a.exr").is_symlink()


FULL_DISK = """
import sys, numpy as np, rtfit
from rtfit import _atomic
out = sys.argv[1]
for write in (lambda: _atomic.write_text(out + "/a.txt", "x" * 100_000),
              lambda: rtfit.write_image(out + "/b.exr", np.random.rand(200, 200, 3))):
    try:
        write()
    except OSError as exc:
        print(exc)
"""


def test_a_full_disk_names_the_users_file_not_the_hidden_one(tmp_path):
    """A 64 KiB tmpfs in a private mount namespace (root and unshare needed)."""
    unshare = shutil.which("unshare")
    if os.geteuid() != 0 or unshare is None:
        pytest.skip("needs root and unshare to mount a small file system")
    full = tmp_path / "full"
    full.mkdir()
    code = (f"mount -t tmpfs -o size=64k tmpfs {full} && "
            f"{sys.executable} -c '{FULL_DISK}' {full} && ls -A {full}")
    proc = subprocess.run([unshare, "-m", "sh", "-c", code], capture_output=True, text=True,
                          timeout=120)
    if "mount" in proc.stderr and proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip()}")
    lines = proc.stdout.splitlines()
    assert lines[0] == f"[Errno 28] No space left on device: '{full}/a.txt'", proc.stdout
    assert lines[1].startswith(f"{full}/b.exr: ") and f"{full}/." not in lines[1], lines[1]
    assert lines[2:] == [], "nothing was left behind"


def test_renderer_parameters_refuse_unknown_keys_and_text(scene):
    r = rtfit.Renderer(scene)
    with pytest.raises(ParameterError) as info:
        r.params["glass.etta"] = 1.6
    assert one_line(info.value) == "'glass.etta' is not a parameter of this scene (did you " \
                                   "mean 'glass.eta'?)"
    with pytest.raises(ParameterError, match="is not a parameter of this scene"):
        r.params["nothing.like.it"]
    with pytest.raises(ParameterError) as info:
        r.params["glass.eta"] = "1.6"
    assert one_line(info.value) == "glass.eta must be numbers, not '1.6'"


def test_fit_refuses_an_options_mapping_and_a_missing_target(scene):
    with pytest.raises(ParameterError, match=r"options must be a FitOptions .*not dict"):
        rtfit.fit(scene, np.zeros((6, 8, 3)), ["glass.eta"], options={"spp": 2})
    with pytest.raises(ImageError) as info:
        rtfit.fit(scene, None, ["glass.eta"])
    assert one_line(info.value) == ("a target must be an image file's path or an (H, W, 3) "
                                    "array, not NoneType")


def test_fit_options_take_numpy_integers_as_ints():
    options = rtfit.FitOptions(max_steps=np.int64(3), seed=np.uint32(2), spp=np.int16(4))
    assert (options.max_steps, options.seed, options.spp) == (3, 2, 4)
    assert type(options.max_steps) is int
    with pytest.raises(ParameterError, match="max_steps must be a positive integer"):
        rtfit.FitOptions(max_steps=3.0)


def test_load_cfg_stops_reading_an_endless_or_huge_line(tmp_path):
    """``/dev/zero`` was read until memory ran out; now reading stops where the parser
    would (a line surely too long), also when a character straddles the last piece read."""
    with pytest.raises(CfgError) as info:
        rtfit.load_cfg("/dev/zero")
    assert str(info.value) == (f"/dev/zero:1:{cfg.MAX_LINE_LENGTH + 1}: line is longer than "
                               f"{cfg.MAX_LINE_LENGTH} characters")
    euros = tmp_path / "euros.cfg"
    euros.write_text("€" * 400_000, encoding="utf-8")  # 3 bytes each: pieces cut one in two
    assert (1 << 20) % 3 != 0
    with pytest.raises(CfgError, match=rf"euros.cfg:1:{cfg.MAX_LINE_LENGTH + 1}: line is "):
        rtfit.load_cfg(euros)


def test_a_polish_that_runs_out_of_steps_names_its_own_budget(monkeypatch):
    """Before: "the step budget (16) ran out" under max_steps=64 — the polish's fixed
    budget, not the one the user set. Its budget is made 1 step here so that it runs out;
    the user's is 8 (a short adam search: its answer leaves the polish work)."""
    from rtfit.fitting import _run

    monkeypatch.setattr(_run, "POLISH_STEPS", 1)
    small = rtfit.parse_cfg(REFRACT.read_text().replace("image 640 480", "image 40 30"))
    target = rtfit.make_photo_target(rtfit.render(small, spp=16), exposure=0.8, noise=0.01)
    result = rtfit.fit(small, target, ["glass.eta"], init={"glass.eta": 1.4}, exposure="free",
                       solver="adam", max_steps=8, throw=False)
    assert result.status == "max_steps", result.message
    assert result.message.endswith("the polish ran out of its 1 steps (Levenberg-Marquardt; "
                                   "the search's step budget is 8)"), result.message


def test_fit_init_and_bounds_must_be_mappings(scene):
    with pytest.raises(ParameterError) as info:
        rtfit.fit(scene, np.zeros((6, 8, 3)), ["glass.eta"], init="glass.eta=1.4")
    assert one_line(info.value) == ("init must map parameter names to values "
                                    "({'glass.eta': 1.4}), not str")
    with pytest.raises(ParameterError, match=r"bounds must map parameter names to \(lo, hi\)"):
        rtfit.fit(scene, np.zeros((6, 8, 3)), ["glass.eta"], bounds=[(1.2, 2.0)])
