"""Verdicts of ``rtfit fit`` as a new user meets them: targets made with ``rtfit render``,
fits run through the command line, the exit status and the JSON it writes.

The scene is scenes/refract.cfg at 64×48 or 96×72 (true η 1.5).
"""

from __future__ import annotations

import json
import pathlib
import re

import pytest

from rtfit.cli import main

SCENES = pathlib.Path(__file__).resolve().parents[1] / "scenes"
TEXT = (SCENES / "refract.cfg").read_text()
GLASS = "sphere center 0.7 1.1 2.2 radius 1.1 material glass\n"
SMALL_GLASS = "sphere center -1.3 0.6 3.8 radius 0.6 material glass\n"
# how far from the truth an estimate may be: 3 of its standard errors (a normal error
# beyond 3 σ happens in 0.3 % of fits)
WITHIN = 3.0


def scene_file(directory: pathlib.Path, width: int, height: int, text: str = TEXT,
               name: str = "scene.cfg") -> pathlib.Path:
    path = directory / name
    path.write_text(text.replace("image 640 480", f"image {width} {height}"))
    return path


def render(scene: pathlib.Path, out: pathlib.Path, *args: str) -> pathlib.Path:
    assert main(["render", str(scene), "-o", str(out), "-q", *args]) == 0
    return out


def fit(scene: pathlib.Path, target: pathlib.Path, *args: str) -> tuple[int, dict]:
    """``rtfit fit`` of glass.eta: (exit status, its JSON)."""
    out = target.parent / "fit.json"
    code = main(["fit", str(scene), "--target", str(target), "--param", "glass.eta",
                 "--json", str(out), "-q", *args])
    return code, json.loads(out.read_text())


def off_by(data: dict, truth: float = 1.5) -> float:
    eta = data["params"]["glass.eta"]
    return abs(eta["value"] - truth) / eta["stderr"]


def test_a_16spp_exr_with_default_options_is_fitted_pixel_integrated(tmp_path, capsys):
    """rtfit's own 16-spp render: the 1-spp model of pixel centres cannot match it, so the
    fit is made again with 16 spp, and lands within its error bars."""
    scene = scene_file(tmp_path, 64, 48)
    target = render(scene, tmp_path / "target.exr", "--spp", "16")
    code, data = fit(scene, target, "--init", "glass.eta=1.45")
    err = capsys.readouterr().err
    assert (code, data["settings"]["spp"]) == (0, 16)
    assert "pixel_integrated" in [w["code"] for w in data["warnings"]]
    assert "--target-spp" in err
    assert off_by(data) < WITHIN


def test_a_16spp_exr_fitted_at_pixel_centres_exits_3_naming_target_spp(tmp_path, capsys):
    scene = scene_file(tmp_path, 64, 48)
    target = render(scene, tmp_path / "target.exr", "--spp", "16")
    code, data = fit(scene, target, "--init", "glass.eta=1.45", "--spp", "1")
    err = capsys.readouterr().err
    assert (code, data["status"]) == (3, "mismatch")
    assert "has no answer to use" in err and "--target-spp N" in err


def test_a_photo_started_at_the_truth_converges(tmp_path, capsys):
    """An 8-bit sRGB render of 64 spp: at the truth no step lowers the loss; its residual
    is 1.17x the noise estimated from flat regions (which misses the target's own
    sampling on edges), within the staircase's bar."""
    scene = scene_file(tmp_path, 96, 72)
    target = render(scene, tmp_path / "photo.png", "--spp", "64", "--transfer", "srgb")
    code, data = fit(scene, target, "--init", "glass.eta=1.5", "--exposure", "free")
    capsys.readouterr()
    assert (code, data["status"]) == (0, "converged")
    assert off_by(data) < WITHIN


def hidden(directory: pathlib.Path, where: str) -> tuple[pathlib.Path, pathlib.Path]:
    """The scene with one glass ball at ``where`` (the other removed), and a 16-spp
    8-bit photo of it."""
    text = TEXT.replace(GLASS, f"sphere center {where} material glass\n").replace(
        SMALL_GLASS, "")
    scene = scene_file(directory, 96, 72, text)
    return scene, render(scene, directory / "photo.png", "--spp", "16", "--transfer", "srgb")


def test_a_glass_seen_as_a_speck_is_unconstrained(tmp_path, capsys):
    """Above the camera the glass shows in the mirror ball as a speck of a few samples:
    its loss is a staircase with a minimum at each flip (from 1.8 the fit stopped at
    2.006 ± 0.008, 63 standard errors from the truth)."""
    scene, target = hidden(tmp_path, "0 8 9 radius 0.5")
    code, data = fit(scene, target, "--init", "glass.eta=1.8", "--exposure", "free")
    err = capsys.readouterr().err
    assert (code, data["status"], data["identifiable"]) == (3, "unidentifiable", False)
    assert "does not constrain glass.eta" in err and "pixels of the render" in err


def test_a_parameter_the_image_hardly_shows_is_named_whatever_the_solver_did(tmp_path,
                                                                            capsys):
    """Far to the side the glass changes a few samples only: however the solver ends (a
    stall, or a stop on one of the staircase's flips), the verdict says that the image
    does not constrain η, and why."""
    scene, target = hidden(tmp_path, "20 1 0 radius 1")
    code, data = fit(scene, target, "--init", "glass.eta=1.4", "--exposure", "free")
    err = capsys.readouterr().err
    assert (code, data["status"], data["identifiable"]) == (3, "unidentifiable", False)
    assert "does not constrain glass.eta" in err and "pixels of the render" in err


@pytest.mark.parametrize("start", [1.0, 3.0])
def test_any_start_reaches_the_truth_of_a_noise_free_render(tmp_path, capsys, start):
    """Starts at η's lower bound, below and above the truth."""
    scene = scene_file(tmp_path, 64, 48)
    target = render(scene, tmp_path / "target.exr")
    code, data = fit(scene, target, "--init", f"glass.eta={start}")
    capsys.readouterr()
    assert (code, data["status"]) == (0, "converged")
    assert off_by(data) < WITHIN


def test_a_robust_loss_stopped_off_a_noise_free_answer_is_no_converged_fit(tmp_path, capsys):
    """Huber on a pixel-centre render from η 1.49 stops at a local minimum of the
    staircase, 1.4992 ± 4e-5 (18 standard errors from the truth): a noise-free target
    left a residual on a quarter of its values, so there is no answer to use."""
    scene = scene_file(tmp_path, 80, 60)
    target = render(scene, tmp_path / "target.exr")
    code, data = fit(scene, target, "--init", "glass.eta=1.49", "--exposure", "free",
                     "--spp", "1", "--loss", "huber")
    err = capsys.readouterr().err
    assert (code, data["status"]) == (3, "mismatch")
    assert "local minimum" in err


def test_two_basins_of_eta_the_noise_does_not_tell_apart_exit_3_naming_both(tmp_path, capsys):
    """rtfit's own 64-spp render of scenes/photo.cfg at 64×48 with η 1.33, made a photo
    with noise σ = 0.1, fitted jointly from the file's η 1.5: the search bends the ball
    (back and larger) to fit an η near 1.4, and the search from the scan beside the
    file's ball ends near 1.33. At this noise their 16-pattern losses differ by less
    than 3 times the spread the noise gives the difference: the fit is ambiguous, not
    converged, and says both values of η and their losses on one line."""
    import rtfit
    from rtfit.fitting import make_photo_target

    text = (SCENES / "photo.cfg").read_text().replace("image 200 150", "image 64 48")
    scene = tmp_path / "photo.cfg"
    scene.write_text(text)
    truth = rtfit.parse_cfg(text).with_values({"glass.eta": 1.33})
    target = tmp_path / "photo.png"
    rtfit.write_image(target, make_photo_target(rtfit.render(truth, spp=64), exposure=0.8,
                                                noise=0.1), transfer="srgb")
    out = tmp_path / "fit.json"
    code = main(["fit", str(scene), "--target", str(target), "--param", "glass.eta",
                 "--param", "sphere0.center", "--param", "sphere0.radius", "--exposure",
                 "free", "--json", str(out), "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    data = json.loads(out.read_text())
    assert (code, data["status"], data["converged"]) == (3, "ambiguous", False), err
    line = err[-1]
    assert line.startswith("rtfit fit: the fit has no answer to use: ambiguous: two answers "
                           "explain the image equally well"), line
    values = [float(v) for v in re.findall(r"glass\.eta = ([0-9.]+) \(loss [0-9.]+\)", line)]
    assert len(values) == 2 and min(values) < 1.36 < max(values), line
    assert [w["code"] for w in data["warnings"]].count("ambiguous") == 1, data["warnings"]
