"""rtfit.fit: parameter names, options, targets, recovery, the result, and failures as data.

Every fit runs real renders and real optimistix solvers at small sizes. Targets are
rendered by rtfit itself (pixel-integrated ones with the model's own spp and seed
and ``patterns=1``, so that the model can match them exactly), or by Mitsuba's stock
``path`` integrator.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import warnings

import numpy as np
import pytest
from helpers import ball_scene
from hypothesis import given, settings
from hypothesis import strategies as st

import rtfit
from rtfit.errors import ConvergenceError, IdentifiabilityError, ImageError, ParameterError
from rtfit.fitting import (
    FitOptions,
    FitResult,
    TargetSizeWarning,
    load_target,
    make_photo_target,
    resolve,
)
from rtfit.fitting import _params as fp
from rtfit.fitting._residual import loss_value, psi

SCENES = pathlib.Path(__file__).resolve().parents[1] / "scenes"
# float32 renders: a linear coefficient fitted to a noise-free render of itself comes
# back to the rounding of the image, ~1e-7 relative; 1e-5 leaves a factor 100
LINEAR_EXACT = 1e-5
# Noise-free targets from any start: a target rendered with the model's own samples is
# *refined* (rtfit.fitting._run) until no step lowers the loss. Where that stops depends on
# which samples flip near it, and float32 rounding at rims (another CPU's, or the sphere
# test's own) changes those, moving the end by a share of the staircase's step: the fit's
# noise-free error bar (its whole residual through the FD Jacobian) states that precision,
# so the estimate is held to 2 of its own standard errors (plus LINEAR_EXACT where the
# residual vanishes and the bar is 0), and that bar to a share of η that still pins it to
# its third decimal (:func:`within_its_own_bar`)
NOISE_FREE_BAR = 3e-3
# A 1-spp fit from afar stops on the staircase of pixel centres that the edges seen
# through the glass cross: at 80×60, 1e-3 of η moves them by ~1/40 pixel (the η FD
# step, 0.03, moves them half a pixel)
PIXEL_CENTRE_ETA = 1e-3
# ... and the error bar a solver's stop on that staircase leaves (its whole residual
# through the FD Jacobian): below a hundredth of η, at 80×60, whichever solver stopped it
PIXEL_CENTRE_BAR = 2e-2
# the truth within 3 reported standard errors (2 SE is the 95 % interval; the margin keeps
# another CPU's rounding of the same numbers from failing the test)
COVERAGE = 3.0
# float64 maps (sigmoid, softplus) and their inverses: ~1e7 ulp of cancellation, with margin
FLOAT64_MAP = 1e-9
# central difference over h = 1e-6 in float64: rounding 1e-16/h = 1e-10 relative, O(h²)
# truncation 1e-12; margin where the map is steep
FD_FLOAT64 = {"rel": 1e-4, "abs": 1e-8}
# the same over h = 1e-7 for the loss's ψ (δ = 0.05): rounding 1e-9, truncation h²·ψ‴ ≪ 1e-6
FD_PSI = {"rtol": 1e-5, "atol": 1e-6}
# one float32 rounding of a value ≤ 1 (u = 6e-8), with margin
ONE_ROUNDING = 1e-7


def scene_at(path: pathlib.Path, width: int, height: int, **values: object) -> rtfit.scene.Scene:
    """A scene file at another image size, with fittable values replaced."""
    scene = rtfit.load_cfg(path).with_values(values)
    return dataclasses.replace(scene, image=dataclasses.replace(scene.image, width=width,
                                                                height=height))


def refract(width: int = 80, height: int = 60, eta: float = 1.5) -> rtfit.scene.Scene:
    return scene_at(SCENES / "refract.cfg", width, height, **{"glass.eta": eta})


def reflect(width: int = 80, height: int = 60, kr: float = 0.9) -> rtfit.scene.Scene:
    return scene_at(SCENES / "reflect.cfg", width, height, **{"mirror.kr": (kr,) * 3})


# -- parameter names ------------------------------------------------------------------------


def test_every_spec_name_resolves_with_its_selectors():
    scene = rtfit.load_cfg(SCENES / "refract.cfg")
    names = [q.name for q in resolve(scene, [
        "glass.eta", "mirror.kr", "floor.kd:grey", "green.ks:g", "light1.intensity:grey",
        "sphere0.center", "sphere1.center:z", "sphere0.radius", "camera.fovy",
        "camera.eye:y", "light0.position:x", "background:grey", "ambient:r"])]
    assert names == ["glass.eta", "mirror.kr:r", "mirror.kr:g", "mirror.kr:b",
                     "floor.kd:grey", "green.ks:g", "light1.intensity:grey",
                     "sphere0.center:x", "sphere0.center:y", "sphere0.center:z",
                     "sphere1.center:z", "sphere0.radius", "camera.fovy", "camera.eye:y",
                     "light0.position:x", "background:grey", "ambient:r"]
    # a fitted name is itself a request
    assert [q.name for q in resolve(scene, ["mirror.kr:g"])] == ["mirror.kr:g"]


def test_constraints_come_from_the_schema():
    scene = rtfit.load_cfg(SCENES / "refract.cfg")
    by = {q.name: (q.lo, q.hi) for q in resolve(scene, [
        "glass.eta", "mirror.kr:grey", "sphere0.radius", "camera.fovy", "sphere0.center:x",
        "floor.kd:r"])}
    assert by == {"glass.eta": (1.0, math.inf), "mirror.kr:grey": (0.0, 1.0),
                  "sphere0.radius": (0.0, math.inf), "camera.fovy": (0.0, 180.0),
                  "sphere0.center:x": (-math.inf, math.inf), "floor.kd:r": (0.0, math.inf)}


def test_a_direction_fits_its_two_free_components():
    scene = rtfit.load_cfg(SCENES / "refract.cfg")  # plane0.normal is 0 1 0
    assert [q.name for q in resolve(scene, ["plane0.normal"])] == ["plane0.normal:x",
                                                                    "plane0.normal:z"]


def test_unknown_names_list_the_valid_ones_and_suggest_the_nearest():
    scene = rtfit.load_cfg(SCENES / "refract.cfg")
    with pytest.raises(ParameterError) as info:
        resolve(scene, ["glas.eta"])
    message = str(info.value)
    assert "unknown parameter 'glas.eta'; did you mean 'glass.eta'?" in message
    for valid in ("glass.eta", "mirror.kr", "sphere0.center", "camera.fovy", "background"):
        assert valid in message
    assert "floor.ka" not in message  # ka follows kd in this scene: not a value of its own
    with pytest.raises(ParameterError, match="did you mean 'sphere0.radius'"):
        resolve(scene, ["sphere0.radios"])


@pytest.mark.parametrize("request_, fragment", [
    ("glass.eta:grey", "single number"),
    ("mirror.kr:x", "unknown selector 'x'"),
    ("sphere0.center:grey", "unknown selector 'grey'"),
    ("mirror", "unknown parameter"),
])
def test_malformed_requests(request_, fragment):
    with pytest.raises(ParameterError, match=fragment):
        resolve(rtfit.load_cfg(SCENES / "refract.cfg"), [request_])


def test_overlaps_unused_materials_and_bad_bounds_are_rejected():
    scene = rtfit.load_cfg(SCENES / "refract.cfg")
    with pytest.raises(ParameterError, match="overlaps"):
        resolve(scene, ["mirror.kr", "mirror.kr:g"])
    with pytest.raises(ParameterError, match="overlaps"):
        resolve(scene, ["sphere0.center", "sphere0.center:z"])
    with pytest.raises(ParameterError, match="lo < hi"):
        resolve(scene, ["glass.eta"], bounds={"glass.eta": (2.0, 1.5)})
    with pytest.raises(ParameterError, match="not fitted"):
        resolve(scene, ["glass.eta"], bounds={"water.eta": (1.0, 2.0)})
    (eta,) = resolve(scene, ["glass.eta"], bounds={"glass.eta": (1.2, None)})
    assert (eta.lo, eta.hi) == (1.2, math.inf)
    unused = rtfit.parse_cfg("image 4 3\ncamera eye 0 0 5 lookat 0 0 0 up 0 1 0 fovy 40\n"
                             "material glass specular_refraction eta 1.5\n")
    with pytest.raises(ParameterError, match="no object uses material 'glass'"):
        resolve(unused, ["glass.eta"])


def test_initial_values_come_from_init_or_the_scene():
    scene = rtfit.load_cfg(SCENES / "refract.cfg")
    params = resolve(scene, ["glass.eta", "mirror.kr", "sphere0.center:y"])
    start = fp.initial_values(scene, params)
    assert list(start[:4]) == [1.5, 0.9, 0.9, 0.9]
    assert start[4] == scene.parameters()["sphere0.center"].value[1]
    values = fp.initial_values(scene, params, {"mirror.kr": (0.2, 0.3, 0.4), "glass.eta": 1.7,
                                               "sphere0.center:y": 0.25})
    np.testing.assert_allclose(values, [1.7, 0.2, 0.3, 0.4, 0.25])
    with pytest.raises(ParameterError, match="outside its bounds"):
        fp.initial_values(scene, params, {"glass.eta": 0.8})
    with pytest.raises(ParameterError, match="needs 3"):
        fp.initial_values(scene, params, {"mirror.kr": (0.1, 0.2)})
    with pytest.raises(ParameterError, match="not fitted"):
        fp.initial_values(scene, params, {"water.eta": 1.2})


@settings(max_examples=60, deadline=None)
@given(lo=st.floats(-5, 5), width=st.floats(0.01, 10), t=st.floats(0.001, 0.999),
       kind=st.sampled_from(["both", "lower", "upper", "none"]))
def test_reparameterisation_round_trips_and_respects_bounds(lo, width, t, kind):
    hi = lo + width
    bounds = {"both": (lo, hi), "lower": (lo, math.inf), "upper": (-math.inf, hi),
              "none": (-math.inf, math.inf)}[kind]
    q = fp.FitParameter("x", "m.x", (), *bounds, "x", "pos")
    x = lo + t * width
    u = fp.to_unconstrained(np.array([x]), [q])
    assert fp.to_physical(u, [q])[0] == pytest.approx(x, rel=FLOAT64_MAP, abs=FLOAT64_MAP)
    for far in (-50.0, 50.0):  # far in u, still within the bounds
        assert q.lo <= fp.to_physical(np.array([far]), [q])[0] <= q.hi
    eps = 1e-6
    numeric = (fp.to_physical(u + eps, [q]) - fp.to_physical(u - eps, [q]))[0] / (2 * eps)
    assert fp.derivative(u, [q])[0] == pytest.approx(numeric, **FD_FLOAT64)


@pytest.mark.parametrize("loss", ["l2", "huber", "cauchy"])
def test_robust_residuals_reproduce_their_loss_and_slope(loss):
    r = np.linspace(-0.5, 0.5, 101)
    value, slope = psi(r, loss, 0.05)
    assert 0.5 * float(value @ value) == pytest.approx(loss_value(r, loss, 0.05),
                                                  rel=1e-12)  # float64 sums
    assert np.all(np.sign(value) == np.sign(r))
    eps = 1e-7
    numeric = (psi(r + eps, loss, 0.05)[0] - psi(r - eps, loss, 0.05)[0]) / (2 * eps)
    np.testing.assert_allclose(slope, numeric, **FD_PSI)
    if loss != "l2":  # outliers count less than under l2
        assert abs(value[-1]) < abs(r[-1])


@pytest.mark.parametrize("option, value, fragment", [
    ("solver", "newton", "solver must be one of"), ("loss", "l1", "loss must be one of"),
    ("spp", 1.5, "spp must be a positive integer"), ("spp", True, "spp must be"),
    ("patterns", 0, "patterns must be"), ("scan", "sometimes", "scan must be"),
    ("loss_scale", -1.0, "loss_scale must be"), ("exposure", "auto", "exposure must be"),
    ("ray_offset", "none", "ray_offset must be one of relative, mitsuba"),
])
def test_options_are_checked_on_construction(option, value, fragment):
    with pytest.raises(ParameterError, match=fragment):
        FitOptions(**{option: value})


def test_fit_rejects_unknown_keywords_before_rendering():
    with pytest.raises(ParameterError, match="unknown option.*fd_step"):
        rtfit.fit(refract(), np.zeros((60, 80, 3)), ["glass.eta"], fd_step=1e-3)


# -- targets -------------------------------------------------------------------------------


def test_make_photo_target_is_an_8bit_srgb_image_back_in_linear():
    from rtfit.imageio import srgb_encode

    image = np.full((20, 30, 3), 0.5, dtype=np.float32)
    a = make_photo_target(image, exposure=0.8, noise=0.01, seed=3)
    b = make_photo_target(image, exposure=0.8, noise=0.01, seed=3)
    c = make_photo_target(image, exposure=0.8, noise=0.01, seed=4)
    codes = srgb_encode(a.astype(np.float64)) * 255
    assert a.dtype == np.float32 and a.shape == image.shape
    np.testing.assert_allclose(codes, np.rint(codes), atol=1e-3)  # float32 of codes ≤ 255
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert float(a.mean()) == pytest.approx(0.4, abs=0.005)  # 1800 draws of σ 0.01, 8 bits
    assert float(make_photo_target(image, exposure=2.5, noise=0.0).max()) == 1.0  # clipped


def test_load_target_honours_metadata_and_raw_codes(tmp_path):
    from rtfit.imageio import srgb_decode, write_image

    image = np.tile(np.linspace(0.05, 0.95, 16, dtype=np.float32)[None, :, None], (4, 1, 3))
    write_image(tmp_path / "srgb.png", image, transfer="srgb")
    write_image(tmp_path / "linear.png", image, transfer="linear")
    write_image(tmp_path / "float.exr", image)
    srgb = load_target(tmp_path / "srgb.png")
    linear = load_target(tmp_path / "linear.png")
    flt = load_target(tmp_path / "float.exr")
    assert srgb.photo and srgb.transfer == "srgb" and not flt.photo
    # half an 8-bit code (linear: 0.002; through sRGB at ≤ 0.95: below 0.01); EXR: float32
    np.testing.assert_allclose(srgb.image, image, atol=0.01)
    np.testing.assert_allclose(linear.image, image, atol=0.005)
    np.testing.assert_allclose(flt.image, image, atol=ONE_ROUNDING)
    forced = load_target(tmp_path / "linear.png", transfer="srgb")
    assert float(forced.image.mean()) < float(linear.image.mean()) - 0.05
    raw = load_target(np.full((2, 2, 3), 128, dtype=np.uint8))  # untagged 8-bit: sRGB
    assert raw.photo
    np.testing.assert_allclose(raw.image, srgb_decode(128 / 255), rtol=16 * ONE_ROUNDING)
    # the rounding of an 8-bit sRGB value: one code step at its level over √12
    sigma = raw.quantisation_sigma()
    step = srgb_decode(128.5 / 255) - srgb_decode(127.5 / 255)
    np.testing.assert_allclose(sigma, step / math.sqrt(12), rtol=16 * ONE_ROUNDING)  # float32
    with pytest.raises(ImageError, match="shape"):
        load_target(np.zeros((4, 4, 2)))


# -- recovery -------------------------------------------------------------------------------


def within_its_own_bar(result, bar: float) -> None:
    """η of a fit to refract.cfg (η 1.5) within 2 of its own standard errors (plus
    LINEAR_EXACT), and that error bar at most ``bar``."""
    se = result.stderr["glass.eta"]
    assert abs(result["glass.eta"] - 1.5) <= 2 * se + LINEAR_EXACT and se <= bar, se


@pytest.mark.parametrize("start", [1.1, 1.8, 2.5])
def test_eta_from_a_noise_free_pixel_integrated_target(start):
    target = rtfit.render(refract(), spp=16)  # seed 0: the model's own first pattern
    result = rtfit.fit(refract(eta=start), target, ["glass.eta"], spp=16, patterns=1)
    assert result.converged and result.status == "converged", result.message
    within_its_own_bar(result, NOISE_FREE_BAR)
    assert result.initial["glass.eta"] == pytest.approx(start)


def test_kr_per_channel_from_a_noise_free_target():
    truth = (0.62, 0.75, 0.88)
    target = rtfit.render(reflect().with_values({"mirror.kr": truth}))
    result = rtfit.fit(reflect(), target, ["mirror.kr"], init={"mirror.kr": 0.5})
    assert result.names == ("mirror.kr:r", "mirror.kr:g", "mirror.kr:b")
    np.testing.assert_allclose([result[n] for n in result.names], truth, atol=LINEAR_EXACT)
    assert result.converged and result.identifiable


def test_ad_and_fd_agree_on_a_smooth_parameter():
    target = rtfit.render(reflect(kr=0.7))
    fd = rtfit.fit(reflect(), target, ["mirror.kr:grey"], init={"mirror.kr:grey": 0.4})
    ad = rtfit.fit(reflect(), target, ["mirror.kr:grey"], init={"mirror.kr:grey": 0.4},
                   jacobian="ad")
    assert abs(fd["mirror.kr:grey"] - 0.7) < LINEAR_EXACT
    assert abs(ad["mirror.kr:grey"] - 0.7) < LINEAR_EXACT
    assert (ad.settings["jacobian"], fd.settings["jacobian"]) == ("ad", "fd")


def test_eta_and_kr_from_an_8bit_noisy_target_with_a_free_exposure():
    from rtfit.imageio import srgb_encode

    clean = rtfit.render(refract(), spp=64, seed=11)
    linear = make_photo_target(clean, exposure=0.8, noise=0.01, seed=2)
    # as 8-bit codes: the fit leaves out the highlights clipped at 255
    target = np.rint(srgb_encode(linear.astype(np.float64)) * 255).astype(np.uint8)
    result = rtfit.fit(refract(), target, ["glass.eta", "mirror.kr:grey"],
                       init={"glass.eta": 1.45, "mirror.kr:grey": 0.6}, exposure="free")
    assert result.settings["spp"] == 16  # photo-like targets get a pixel-integrated model
    assert result.converged and result.exposure_stderr > 0
    for name, truth in (("glass.eta", 1.5), ("mirror.kr:grey", 0.9)):
        assert abs(result[name] - truth) < COVERAGE * result.stderr[name], name
    assert abs(result.exposure - 0.8) < COVERAGE * result.exposure_stderr


# the glass and the mirror ball before the checker lamp, small and at depth 6
BACKDROP = ball_scene("crosscheck.cfg", (80, 60), max_depth=6)


def test_eta_from_a_stock_path_tracer_target_with_exact_fresnel():
    """Emissive surfaces, glass and a mirror: what the course and Mitsuba's stock path
    tracer render alike (no lights, whose stock form differs)."""
    from rtfit import _mitsuba

    mi = _mitsuba.mitsuba()
    scene = BACKDROP
    stock = mi.load_dict(rtfit.to_mitsuba_stock(scene, spp=256))
    target = np.asarray(mi.render(stock, spp=256, seed=3), dtype=np.float32)
    result = rtfit.fit(scene, target, ["glass.eta"], init={"glass.eta": 1.45},
                       fresnel="exact", spp=16)
    assert result.converged and result.settings["fresnel"] == "exact"
    # stock Mitsuba's own Monte Carlo noise is the target's noise here: the error bar
    # must hold it
    assert abs(result["glass.eta"] - 1.5) < COVERAGE * result.stderr["glass.eta"]


# -- the result ----------------------------------------------------------------------------


def test_the_result_is_frozen_and_reports_its_history_timing_and_scene():
    target = rtfit.render(refract())
    r = rtfit.fit(refract(), target, ["glass.eta"], init={"glass.eta": 1.45})
    assert isinstance(r, FitResult)
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.steps = 0  # type: ignore[misc]
    with pytest.raises(TypeError):
        r.estimates["glass.eta"] = 2.0  # type: ignore[index]
    with pytest.raises(ValueError):
        r.render[0, 0, 0] = 1.0
    assert r.render.shape == (60, 80, 3) and r.residual.shape == (60, 80, 3)
    assert r.cost[0] > r.final_cost and r.renders >= r.steps and r.accepted >= 1
    assert set(r.timing) >= {"imports", "compile", "renders", "solver", "total"}
    assert r.timing["renders"] > 0 and r.timing["total"] >= r.timing["renders"]
    assert r.scene.parameters()["glass.eta"].value == (pytest.approx(r["glass.eta"]),)
    data = r.to_json()
    assert data["params"]["glass.eta"]["initial"] == pytest.approx(1.45)
    assert data["converged"] is True and data["status"] == "converged"
    assert "glass.eta" in r.summary() and "±" in r.summary()


def test_the_summary_says_when_the_target_is_taken_as_noise_free():
    exact = rtfit.fit(refract(), rtfit.render(refract()), ["glass.eta"], init={"glass.eta": 1.45})
    assert exact.diagnostics.noise_source == "none", exact.diagnostics
    assert "no noise expected: the target shows none" in exact.summary(), exact.summary()
    sampled = rtfit.fit(refract(), rtfit.render(refract(), spp=16), ["glass.eta"], spp=4,
                        noise=0.0, init={"glass.eta": 1.45}, throw=False)
    d = sampled.diagnostics
    assert d.noise == 0 and d.model_noise > 0 and d.expected == d.model_noise, d
    line = sampled.summary().splitlines()[-1]
    assert "(the model's sampling alone, the target taken as noise-free)" in line, line
    assert "target 0" not in sampled.summary() + exact.summary()


def test_fits_are_deterministic():
    target = make_photo_target(rtfit.render(refract(), spp=32, seed=5), noise=0.01, seed=1)
    kw = dict(exposure="free", solver="gauss-newton", diagnose=False)  # (the fits alone)
    a = rtfit.fit(refract(), target, ["glass.eta"], **kw)
    b = rtfit.fit(refract(), target, ["glass.eta"], **kw)
    assert a["glass.eta"] == b["glass.eta"] and a.steps == b.steps


@pytest.mark.parametrize("solver", ["lm", "gauss-newton", "dogleg", "bfgs"])
def test_every_solver_recovers_eta(solver):
    target = rtfit.render(refract())
    # the solvers alone: no diagnostics afterwards, and 16 steps a stage (Gauss–Newton
    # accepts every step, so each round of its noise-free refinement used all 64)
    r = rtfit.fit(refract(), target, ["glass.eta"], init={"glass.eta": 1.42}, solver=solver,
                  scan=False, diagnose=False, max_steps=16)
    assert r.converged, r.message
    within_its_own_bar(r, PIXEL_CENTRE_BAR)  # each solver's stop on the staircase
    assert r.settings["solver"] == solver


def test_a_mask_excludes_pixels():
    target = rtfit.render(refract()).copy()
    mask = np.ones(target.shape[:2], dtype=bool)
    mask[:, :20] = False
    target[:, :20] = 5.0  # garbage where the mask is off
    r = rtfit.fit(refract(), target, ["glass.eta"], init={"glass.eta": 1.45}, mask=mask)
    assert abs(r["glass.eta"] - 1.5) < PIXEL_CENTRE_ETA
    assert np.all(r.residual[:, :20] == 0) and not r.mask[:, :20].any()
    with pytest.raises(ImageError, match="selects no pixels"):
        rtfit.fit(refract(), target, ["glass.eta"], mask=np.zeros((60, 80)))


def test_robust_losses_resist_outliers():
    target = rtfit.render(reflect(kr=0.7)).copy()
    other = rtfit.render(reflect(kr=0.3))
    mirror = np.abs(target - other).sum(axis=2) > 1e-3  # kr 0.7 vs 0.3: ≫ float32 rounding
    rows = np.flatnonzero(mirror.any(axis=1))
    blown = mirror & (np.arange(60)[:, None] < rows[0] + (rows[-1] - rows[0]) // 4)
    target[blown] = 1.0  # a blown-out highlight the scene does not have
    assert 10 < blown.sum() < mirror.sum() // 2
    kw = dict(init={"mirror.kr:grey": 0.5}, throw=False, diagnose=False)
    l2 = rtfit.fit(reflect(), target, ["mirror.kr:grey"], **kw)
    assert abs(l2["mirror.kr:grey"] - 0.7) > 0.01  # l2 is pulled up by the outliers
    for loss in ("huber", "cauchy"):
        r = rtfit.fit(reflect(), target, ["mirror.kr:grey"], loss=loss, **kw)
        assert abs(r["mirror.kr:grey"] - 0.7) < 0.5 * abs(l2["mirror.kr:grey"] - 0.7)


def test_a_target_of_another_size_warns():
    target = rtfit.render(refract())
    with pytest.warns(TargetSizeWarning, match="80x60") as record:
        r = rtfit.fit(refract(120, 90), target, ["glass.eta"], init={"glass.eta": 1.45})
    assert "aspect" not in str(record[0].message)
    assert r.render.shape == (60, 80, 3) and abs(r["glass.eta"] - 1.5) < PIXEL_CENTRE_ETA
    wide = rtfit.render(refract(), size=(100, 60))
    with pytest.warns(TargetSizeWarning, match="aspect"):
        rtfit.fit(refract(), wide, ["glass.eta"], throw=False, max_steps=2, diagnose=False)


def test_eta_is_scanned_only_where_the_search_leaves_the_residual_far_above_the_noise():
    """A search stopped by its step budget at the truth of a noisy photo explains the image:
    no scan for another basin. From η's bound the residual is far above the noise: the
    scan finds the basin."""
    scene = refract(48, 36)
    photo = make_photo_target(rtfit.render(scene, spp=16), exposure=0.8, noise=0.01, seed=1)
    kw = dict(exposure="free", throw=False, diagnose=False)
    stopped = rtfit.fit(scene, photo, ["glass.eta"], max_steps=1, **kw)
    assert not stopped.scan
    bound = rtfit.fit(scene, photo, ["glass.eta"], init={"glass.eta": 1.0}, **kw)
    assert "glass.eta" in bound.scan and bound["glass.eta"] == pytest.approx(1.5, abs=0.01)


# -- failures: as data and as exceptions ------------------------------------------------------


def test_a_step_budget_that_runs_out():
    target = rtfit.render(refract())
    kw = dict(init={"glass.eta": 1.3}, scan=False, max_steps=1, diagnose=False)
    r = rtfit.fit(refract(), target, ["glass.eta"], throw=False, **kw)
    assert not r.converged and r.status == "max_steps" and "step budget" in r.message
    assert not r.message.startswith(r.status), r.message  # printed after the status
    with pytest.raises(ConvergenceError, match="did not converge: max_steps: ") as info:
        rtfit.fit(refract(), target, ["glass.eta"], **kw)
    assert isinstance(info.value.result, FitResult) and not info.value.result.converged
    assert str(info.value).count("max_steps") == 1, info.value


def test_nan_residuals_and_masked_nan():
    target = rtfit.render(refract()).copy()
    target[10, 10] = np.nan
    r = rtfit.fit(refract(), target, ["glass.eta"], throw=False)
    assert not r.converged and r.status == "nonfinite"
    assert "non-finite" in r.message and r.steps == 0
    with pytest.raises(ConvergenceError, match="non-finite"):
        rtfit.fit(refract(), target, ["glass.eta"])
    mask = np.ones((60, 80), dtype=bool)
    mask[10, 10] = False  # masked out: fine
    assert rtfit.fit(refract(), target, ["glass.eta"], mask=mask,
                     init={"glass.eta": 1.45}).converged


def test_an_unknown_parameter_or_option_in_fit():
    target = rtfit.render(refract())
    with pytest.raises(ParameterError, match="valid parameters of this scene: .*glass.eta"):
        rtfit.fit(refract(), target, ["glass.ior"])
    with pytest.raises(ParameterError, match="solver"):
        rtfit.fit(refract(), target, ["glass.eta"], solver="newton-raphson")


def test_warnings_are_given_without_throw():
    scene = rtfit.parse_cfg("image 40 30\ncamera eye 0 0 5 lookat 0 0 0 up 0 1 0 fovy 40\n"
                            "background 0.5 0.5 0.5\nmaterial glass specular_refraction eta 1.5\n"
                            "sphere center 0 0 0 radius 1 material glass\n")
    target = rtfit.render(scene)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = rtfit.fit(scene, target, ["glass.eta"], throw=False)
    assert not r.identifiable
    assert any("does not constrain glass.eta" in str(w.message) for w in caught)
    with pytest.raises(IdentifiabilityError, match="glass.eta"):
        rtfit.fit(scene, target, ["glass.eta"])


def test_mitsubas_ray_offset_removes_the_bias_it_puts_into_stock_targets():
    """Stock Mitsuba starts secondary rays (1 + max|p|)·1500·2⁻²⁴ off the surface, ~10×
    rtfit's offset: refracted rays shift by ~1e-4 of the ball's radius, which a model
    with rtfit's offset reads as a lower η. ``ray_offset="mitsuba"`` renders as stock
    Mitsuba does, so the two fits of one stock target differ by that shift."""
    from rtfit import _mitsuba

    mi = _mitsuba.mitsuba()
    scene = BACKDROP
    stock = mi.load_dict(rtfit.to_mitsuba_stock(scene, spp=256))
    target = np.asarray(mi.render(stock, spp=256, seed=3), dtype=np.float32)
    fits = {offset: rtfit.fit(scene, target, ["glass.eta"], fresnel="exact", spp=16,
                              ray_offset=offset)
            for offset in ("relative", "mitsuba")}
    assert fits["mitsuba"].settings["ray_offset"] == "mitsuba"
    # the offsets differ by ~2e-4 here (ball radius 1, |p| up to ~2): refracted rays move
    # by that order, and η by 1e-4 to 3e-4 (1.6e-4 measured). Both fits see one target
    # and one sample pattern, so their noise cancels in the difference; the bounds leave
    # a factor 3 either way.
    shift = fits["mitsuba"]["glass.eta"] - fits["relative"]["glass.eta"]
    assert 5e-5 < shift < 5e-4
    assert abs(fits["mitsuba"]["glass.eta"] - 1.5) < COVERAGE * fits["mitsuba"].stderr[
        "glass.eta"]


def test_a_fit_runs_numpys_openblas_on_one_thread_and_restores_its_count():
    from rtfit import _runtime

    blas = _runtime._openblas()
    assert blas is not None  # numpy's wheel bundles OpenBLAS
    get, put = blas
    before = get()
    put(2)
    seen = []
    try:
        target = rtfit.render(refract(40, 30))
        rtfit.fit(refract(40, 30), target, ["glass.eta"], init={"glass.eta": 1.45},
                  diagnose=False, progress=lambda step: seen.append(get()))
        assert seen and set(seen) == {1}
        assert get() == 2
    finally:
        put(before)
