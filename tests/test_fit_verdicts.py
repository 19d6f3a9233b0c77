"""A fit is right or says so: targets the scene cannot explain, parameters the image
does not show, estimates at a bound, starts anywhere inside the bounds, float targets
with a noise model, noise-free targets whose error bars include the staircase, the
status as an enum and warnings with codes.

The scene is scenes/refract.cfg at 64×48 or 96×72 (true η 1.5), and once the
calibration benchmark's photo scene (a glass ball, stock-Mitsuba photo, 200×150).
"""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np
import pytest

import rtfit
from rtfit.cli import main
from rtfit.errors import ParameterError
from rtfit.fitting import (
    FitOptions,
    FitStatus,
    IdentifiabilityWarning,
    MismatchWarning,
    PixelIntegratedWarning,
    _diagnose,
    make_photo_target,
)

SCENES = pathlib.Path(__file__).resolve().parents[1] / "scenes"
TEXT = (SCENES / "refract.cfg").read_text()
GLASS = "sphere center 0.7 1.1 2.2 radius 1.1 material glass\n"
SMALL_GLASS = "sphere center -1.3 0.6 3.8 radius 0.6 material glass\n"
# how far from the truth an estimate may be: 3 of its standard errors (a normal error
# beyond 3 σ happens in 0.3 % of fits)
WITHIN = 3.0


def refract(width: int, height: int, text: str = TEXT) -> rtfit.Scene:
    return rtfit.parse_cfg(text.replace("image 640 480", f"image {width} {height}"))


@pytest.fixture(scope="module")
def photo() -> np.ndarray:
    """A photo-like 8-bit target at 96×72: η 1.5, exposure 0.8, noise 0.01."""
    return make_photo_target(rtfit.render(refract(96, 72), spp=16), exposure=0.8,
                             noise=0.01, seed=1)


def photo_fit(photo: np.ndarray, start: float) -> rtfit.FitResult:
    return rtfit.fit(refract(96, 72), photo, ["glass.eta"], init={"glass.eta": start},
                     exposure="free", throw=False)


def off_by(result: rtfit.FitResult, truth: float = 1.5) -> float:
    """The estimate's distance from the truth in its standard errors."""
    return abs(result["glass.eta"] - truth) / result.stderr["glass.eta"]


@pytest.mark.slow
def test_a_start_at_the_lower_bound_reaches_the_truth(photo):
    """η = 1 is the bound itself; the FD steps chosen there fit no other η."""
    assert off_by(photo_fit(photo, 1.0)) < WITHIN


def test_a_colour_or_a_mirrors_kr_started_on_a_bound_reaches_the_truth():
    """rtfit's own 16-spp render (the red ball's kd grey 0.5, the mirror's kr 0.9, the
    ambient light 0.1), each fitted from a file with it on a bound. Near a bound the value
    is exponential in the solver's unconstrained one: from 1e-4 inside it the first step's
    linear model overshot and every smaller one changed the image too little to try (kd,
    kr from 1: stalled at the start), or a step landed in the far bound's flat tail (kr
    from 0: at_bound at 1). Each now converges, and the three starts of kr end together."""
    scene = refract(64, 48).with_values({"red.kd": (0.5,) * 3})
    target = rtfit.render(scene, spp=16, seed=3)
    ends = []
    for name, source, start, truth in (("red.kd:grey", "red.kd", 0.0, 0.5),
                                        ("ambient:grey", "ambient", 0.0, 0.1),
                                        ("mirror.kr:grey", "mirror.kr", 0.0, 0.9),
                                        ("mirror.kr:grey", "mirror.kr", 1.0, 0.9),
                                        ("mirror.kr:grey", "mirror.kr", 0.5, 0.9)):
        r = rtfit.fit(scene.with_values({source: (start,) * 3}), target, [name],
                      target_spp=16, throw=False)
        assert r.converged, (name, start, r.message)
        assert abs(r[name] - truth) < WITHIN * r.stderr[name], (name, start, r[name])
        if source == "mirror.kr":
            ends.append((r[name], r.stderr[name]))
    # one target, one model seed: the ends differ by the staircase only (measured: within
    # 0.08 of a standard error), far less than the bars, whatever another CPU's rounding
    (a, sa), *others = ends
    assert all(abs(b - a) < math.hypot(sa, sb) for b, sb in others), ends


@pytest.mark.slow
def test_a_start_at_the_truth_converges(photo):
    """No step lowers the loss at the truth, though the solver's linear model puts its
    minimum a few standard errors away (the model's sampling staircase); a many-pattern
    loss judges that minimum lower and the polish goes on from it, so the fit ends where a
    start beyond the truth does, with as narrow an error bar."""
    at, beyond = photo_fit(photo, 1.5), photo_fit(photo, 2.5)
    assert at.status == FitStatus.CONVERGED
    se = math.hypot(at.stderr["glass.eta"], beyond.stderr["glass.eta"])
    assert abs(at["glass.eta"] - beyond["glass.eta"]) < 2 * se
    # a stall's bar that takes in the predicted step: 2.4 times the other's here; the
    # judged fit's 1.1 (bars of fits from different starts vary by a few ten per cent)
    assert at.stderr["glass.eta"] < 1.5 * beyond.stderr["glass.eta"]


@pytest.mark.slow
def test_a_start_beyond_the_truth_reaches_it(photo):
    assert off_by(photo_fit(photo, 2.5)) < WITHIN


@pytest.mark.slow
def test_a_camera_fitted_with_eta_from_its_true_value_or_beside_it_reaches_one_answer(
        tmp_path):
    """η and the fov of a stock-Mitsuba photo of a glass ball (200×150, their correlation
    about −0.2): started at the true fov or 0.3° from it, the two fits of one photo and
    one model seed end apart by the staircase alone, well within one standard error
    (rounding on another CPU moves an end by a few tenths of one), with alike error bars.
    FD directions rotated along the search's axes where nothing correlates stalled the
    start at the truth standard errors away, its error bar inflated."""
    from rtfit.benchmarks import calibration

    size = (200, 150)
    linear = calibration.stock_render(calibration.photo_scene(calibration.TABLE_ETA, size),
                                      256, seed=500)
    path = calibration.write_photo(tmp_path / "photo.jpg", linear, 0.8, 0.01, 50)
    exact = calibration.photo_scene(1.5, size)
    fits = [rtfit.fit(scene, path, ["glass.eta", "camera.fovy"], exposure="free",
                      fresnel="exact", ray_offset="mitsuba", throw=False)
            for scene in (exact, exact.with_values({"camera.fovy": 40.3}))]
    assert all(r.status == FitStatus.CONVERGED for r in fits)
    (a, b), (sa, sb) = [r["glass.eta"] for r in fits], [r.stderr["glass.eta"] for r in fits]
    assert abs(a - b) < min(sa, sb) and max(sa, sb) < 1.5 * min(sa, sb)


def test_a_pixel_integrated_float_target_fitted_at_pixel_centres_is_a_mismatch(tmp_path):
    """rtfit's own 16-spp EXR fitted by a 1-spp model: the target shows no noise, so a
    residual on every edge is no staircase, and no error bar covers it."""
    path = tmp_path / "target.exr"
    rtfit.write_image(path, rtfit.render(refract(64, 48), spp=16))
    r = rtfit.fit(refract(64, 48), path, ["glass.eta"], init={"glass.eta": 1.45}, spp=1,
                  throw=False)
    assert (r.status, "target_spp" in r.message) == (FitStatus.MISMATCH, True)


def test_a_pixel_integrated_float_target_is_fitted_pixel_integrated_by_default(tmp_path):
    """The default model of a float target (pixel centres) cannot match rtfit's own
    16-spp render: the fit is made again with a pixel-integrated model, and says so."""
    path = tmp_path / "target.exr"
    rtfit.write_image(path, rtfit.render(refract(64, 48), spp=16))
    with pytest.warns(PixelIntegratedWarning, match="fitted again with 16 samples"):
        r = rtfit.fit(refract(64, 48), path, ["glass.eta"], init={"glass.eta": 1.45},
                      throw=False)
    assert (r.settings["spp"], [w.code for w in r.warnings][:1]) == (16, ["pixel_integrated"])
    assert r.ok and off_by(r) < WITHIN


def test_a_noisy_pixel_integrated_float_target_is_fitted_pixel_integrated_by_default():
    """A photo passed as a float array (what make_photo_target returns: a 64-spp render,
    noise, 8-bit steps) with a fixed exposure: the default model of pixel centres leaves a
    residual several times the noise on every edge, which pulled its estimates of η and
    of the ambient light several standard errors low, converged. The fit is made again
    pixel-integrated, counting both fits' renders, and says why."""
    clean = rtfit.render(refract(64, 48), spp=64, seed=3)
    target = make_photo_target(clean, exposure=1.0, noise=0.01, seed=1)
    for name, start, truth in (("glass.eta", {"glass.eta": 1.45}, 1.5),
                               ("ambient:grey", {"ambient": (0.05,) * 3}, 0.1)):
        with pytest.warns(PixelIntegratedWarning, match="times the target's noise"):
            r = rtfit.fit(refract(64, 48).with_values(start), target, [name], throw=False)
        assert r.converged and r.settings["spp"] == 16, r.message
        # WITHIN: 3 standard errors (measured here: 1.5 for η, 0.7 for the ambient light)
        assert abs(r[name] - truth) < WITHIN * r.stderr[name], (name, r[name], r.stderr[name])
        with pytest.warns(MismatchWarning, match="x the noise expected"):
            pixel_centres = rtfit.fit(refract(64, 48).with_values(start), target, [name],
                                      spp=1, throw=False)
        assert r.renders > pixel_centres.renders  # the first fit's renders count


def test_a_render_of_stated_spp_is_fitted_within_its_error_bars(tmp_path):
    """With target_spp the model's own sampling error at that spp is the noise."""
    path = tmp_path / "target.exr"
    rtfit.write_image(path, rtfit.render(refract(64, 48), spp=16))
    r = rtfit.fit(refract(64, 48), path, ["glass.eta"], init={"glass.eta": 1.45},
                  target_spp=16, throw=False)
    assert off_by(r) < WITHIN


def test_the_noise_of_a_target_can_be_given():
    target = rtfit.render(refract(64, 48))
    r = rtfit.fit(refract(64, 48), target, ["glass.eta"], init={"glass.eta": 1.45},
                  noise=0.02, throw=False)
    assert (r.diagnostics.noise_source, r.diagnostics.noise) == ("given", 0.02)


def test_a_negative_noise_is_refused():
    with pytest.raises(ParameterError, match="noise must be a finite number >= 0"):
        FitOptions(noise=-0.1)


def test_an_unrelated_smooth_image_is_not_explained(tmp_path):
    path = tmp_path / "gradient.exr"
    ramp = np.linspace(0.0, 1.0, 64, dtype=np.float32)
    rtfit.write_image(path, np.tile(ramp[None, :, None], (48, 1, 3)))
    r = rtfit.fit(refract(64, 48), path, ["glass.eta"], throw=False)
    assert r.status == FitStatus.MISMATCH


def test_pure_noise_is_not_explained(tmp_path):
    """A noise image's own noise explains its residual: the render explains none of it."""
    path = tmp_path / "noise.png"
    rtfit.write_image(path, np.random.default_rng(0).uniform(0, 1, (48, 64, 3)),
                      transfer="srgb")
    r = rtfit.fit(refract(64, 48), path, ["glass.eta"], throw=False)
    assert r.status == FitStatus.MISMATCH


def test_a_glass_the_camera_does_not_see_is_unconstrained():
    """The glass hangs above the camera: only its faint shadow shows, whose η moves no
    edge by a pixel within a quarter of the image."""
    text = TEXT.replace(GLASS, "sphere center 0 8 9 radius 0.5 material glass\n") \
        .replace(SMALL_GLASS, "")
    scene = refract(64, 48, text)
    target = make_photo_target(rtfit.render(scene, spp=16), exposure=0.8, noise=0.01, seed=1)
    with pytest.warns(IdentifiabilityWarning, match="does not constrain glass.eta"):
        rtfit.fit(scene, target, ["glass.eta"], init={"glass.eta": 1.4}, exposure="free",
                  throw=False)


def test_an_estimate_pinned_at_its_bound_is_not_converged():
    """η bounded below 1.6 on a target of η 1.5: the loss falls towards the bound."""
    target = rtfit.render(refract(64, 48))
    r = rtfit.fit(refract(64, 48), target, ["glass.eta"], init={"glass.eta": 1.8},
                  bounds={"glass.eta": (1.6, None)}, throw=False)
    assert r.status == FitStatus.AT_BOUND


def test_a_pixel_integrated_estimate_pinned_at_its_bound_is_at_bound():
    """The same with 16 spp: the FD steps chosen again at the bound have no room there,
    so the ones chosen at the start stay (no singular FD directions)."""
    target = rtfit.render(refract(64, 48))
    r = rtfit.fit(refract(64, 48), target, ["glass.eta"], init={"glass.eta": 1.8},
                  bounds={"glass.eta": (1.6, None)}, spp=16, throw=False)
    assert r.status == FitStatus.AT_BOUND


def test_a_noise_free_fit_stuck_on_the_staircase_has_error_bars_that_reach_the_truth():
    """From 1.3 the refinement ends a few 10⁻⁵ from η 1.5 (pixels flipped by the
    pixel-centre staircase): its error bar must cover that."""
    target = rtfit.render(refract(64, 48))
    r = rtfit.fit(refract(64, 48), target, ["glass.eta"], init={"glass.eta": 1.3},
                  throw=False)
    assert off_by(r) < WITHIN


@pytest.mark.parametrize("solver", ["gauss-newton", "dogleg"])
@pytest.mark.parametrize("start", [1.44, 1.83])
def test_a_noise_free_fit_that_ends_on_a_flip_has_error_bars_that_reach_the_truth(solver,
                                                                                 start):
    """These solvers' refinements can end with a sample exactly on an edge: no central
    difference across the flip sees the smooth residual left, and the bar from the flips
    alone falls short of the distance to the truth. The point samples' own derivative sees
    that residual; its step joins the bars. (3 SE: the module's bound.)"""
    target = rtfit.render(refract(80, 60))
    r = rtfit.fit(refract(80, 60), target, ["glass.eta"], init={"glass.eta": start},
                  solver=solver, throw=False)
    assert r.status == FitStatus.CONVERGED and off_by(r) < WITHIN, (r["glass.eta"], r.stderr)


def test_a_fit_that_matches_its_target_exactly_knows_its_value_to_the_renderers_float32():
    """Started at the truth of a noise-free render, the model reproduces the target bit for
    bit: the error bar is the spread of one float32 ulp of η (the renderer's resolution of
    the value), not zero."""
    target = rtfit.render(refract(64, 48))
    r = rtfit.fit(refract(64, 48), target, ["glass.eta"], throw=False)
    assert r.rms == 0.0 and r["glass.eta"] == 1.5
    # the same renderer on the same machine: exact on every CPU; the bar's only term
    resolution = float(np.spacing(np.float32(1.5))) / math.sqrt(12)
    assert r.stderr["glass.eta"] == pytest.approx(resolution, rel=1e-6)


def test_a_converged_noise_free_fit_does_not_say_it_stalled():
    target = rtfit.render(refract(64, 48))
    r = rtfit.fit(refract(64, 48), target, ["glass.eta"], init={"glass.eta": 1.6},
                  throw=False)
    assert (r.status, "stall" in r.message) == ("converged", False)


def test_the_status_is_an_enum_whose_json_is_its_text():
    target = rtfit.render(refract(64, 48))
    r = rtfit.fit(refract(64, 48), target, ["glass.eta"], throw=False)
    assert (type(r.status), json.dumps(r.to_json()["status"])) == (FitStatus, '"converged"')


def test_warnings_carry_a_code_in_json_too(tmp_path):
    path = tmp_path / "gradient.exr"
    ramp = np.linspace(0.0, 1.0, 64, dtype=np.float32)
    rtfit.write_image(path, np.tile(ramp[None, :, None], (48, 1, 3)))
    r = rtfit.fit(refract(64, 48), path, ["glass.eta"], throw=False)
    assert "unexplained" in [w["code"] for w in r.to_json()["warnings"]]


@pytest.mark.slow
def test_the_command_line_exits_3_for_an_image_the_scene_does_not_explain(tmp_path, capsys):
    scene = tmp_path / "small.cfg"
    scene.write_text(TEXT.replace("image 640 480", "image 64 48"))
    target = tmp_path / "gradient.exr"
    ramp = np.linspace(0.0, 1.0, 64, dtype=np.float32)
    rtfit.write_image(target, np.tile(ramp[None, :, None], (48, 1, 3)))
    code = main(["fit", str(scene), "--target", str(target), "--param", "glass.eta",
                 "--noise", "0.01", "--quiet"])
    capsys.readouterr()
    assert code == 3


def test_the_command_line_refuses_a_negative_noise(tmp_path, capsys):
    scene = tmp_path / "small.cfg"
    scene.write_text(TEXT.replace("image 640 480", "image 64 48"))
    code = main(["fit", str(scene), "--target", str(scene), "--param", "glass.eta",
                 "--noise", "-1"])
    assert (code, "--noise: must be a finite number >= 0" in capsys.readouterr().err) == \
        (1, True)


def test_target_spp_needs_a_pixel_integrated_model():
    with pytest.raises(ParameterError, match="target_spp needs a pixel-integrated model"):
        rtfit.fit(refract(64, 48), np.zeros((48, 64, 3), np.float32), ["glass.eta"],
                  target_spp=16, spp=1)


def glow(width: int, height: int, amplitude: float, x: float, y: float,
         radius: float) -> np.ndarray:
    """A smooth additive glow (H × W × 1): a Gaussian of ``radius`` (share of the width)
    at (x, y) (shares of the image): light the course's model has no term for, as an
    interreflection puts it beside a glass ball."""
    yy, xx = np.mgrid[0:height, 0:width]
    d2 = (xx - x * width) ** 2 + (yy - y * height) ** 2
    return (amplitude * np.exp(-d2 / (2 * (radius * width) ** 2)))[:, :, None]


def test_the_smooth_share_of_noise_is_one_block_and_of_a_glow_most_of_it():
    """Noise's means over 16×16 pixels hold 1/256 of it (σ of that share from 36
    block-channel means: √(2·36)/9216 ≈ 9e-4; the bound leaves 3.3 of them); a glow
    spread over 16 pixels holds far more than SMOOTH."""
    mask = np.ones((48, 64), dtype=bool)
    noise = np.random.default_rng(0).normal(0.0, 0.01, (48, 64, 3))
    render = np.zeros((48, 64, 3))
    smooth = _diagnose.structure(noise, render, mask)[2]
    assert abs(smooth - 1 / 256) < 3e-3
    bump = glow(64, 48, 0.1, 0.6, 0.5, 0.25) - 0.02  # about zero mean, as a fit leaves it
    assert _diagnose.structure(noise + bump, render, mask)[2] > 2 * _diagnose.SMOOTH


@pytest.mark.slow
def test_a_glow_the_model_lacks_is_a_mismatch_not_a_confident_fit():
    """A glow beside the big glass ball (as interreflection puts it, 0.1 bright, 10 % of
    the width wide) shifts η by 5 of its standard errors, and the fit converged there
    until its smooth residual was read as a mismatch: now it says so."""
    linear = rtfit.render(refract(96, 72), spp=16) + glow(96, 72, 0.1, 0.62, 0.55, 0.1)
    target = make_photo_target(linear.astype(np.float32), exposure=0.8, noise=0.01, seed=1)
    r = rtfit.fit(refract(96, 72), target, ["glass.eta"], init={"glass.eta": 1.45},
                  exposure="free", throw=False)
    assert (r.status, "smooth" in r.message) == (FitStatus.MISMATCH, True), r.message
    assert r.diagnostics.smooth_share > _diagnose.SMOOTH


@pytest.mark.slow
def test_a_noisy_photo_of_the_exact_scene_has_a_residual_that_is_not_smooth(photo):
    """The photo of the scene itself: its residual is noise, its smooth share far below
    the mismatch's (noise: 1/256)."""
    r = photo_fit(photo, 1.5)
    assert r.converged and r.diagnostics.smooth_share < 0.1 * _diagnose.SMOOTH


@pytest.mark.slow
def test_the_command_line_exits_3_for_a_glow_the_model_lacks(tmp_path, capsys):
    """The glow's photo as an 8-bit sRGB PNG, fitted by ``rtfit fit``: exit status 3 (no
    converged answer), the mismatch and its reason in the JSON."""
    scene = tmp_path / "scene.cfg"
    scene.write_text(TEXT.replace("image 640 480", "image 96 72"))
    linear = rtfit.render(refract(96, 72), spp=16) + glow(96, 72, 0.1, 0.62, 0.55, 0.1)
    target = tmp_path / "glow.png"
    rtfit.write_image(target, make_photo_target(linear.astype(np.float32), exposure=0.8,
                                                noise=0.01, seed=1), transfer="srgb")
    out = tmp_path / "fit.json"
    code = main(["fit", str(scene), "--target", str(target), "--param", "glass.eta",
                 "--init", "glass.eta=1.45", "--exposure", "free", "--json", str(out), "-q"])
    capsys.readouterr()
    data = json.loads(out.read_text())
    assert (code, data["status"], data["diagnostics"]["smooth_share"] > _diagnose.SMOOTH) == \
        (3, "mismatch", True)
    assert "mismatch" in [w["code"] for w in data["warnings"]]
