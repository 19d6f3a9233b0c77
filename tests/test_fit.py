"""rtfit.fit: parameters, constraints, losses, targets, recovery, error bars, failures.

Targets are rendered with the course integrator (and, once, with Mitsuba's stock
``path`` + ``dielectric``) at small sizes; every fit runs the real bridge, Dr.Jit
renders and optimistix solvers.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import rtfit
from rtfit import _fit_params as fp
from rtfit import _fit_solve as fs
from rtfit.errors import ConvergenceError, IdentifiabilityError, ImageError, ParameterError
from rtfit.fit import (
    FitResult,
    IdentifiabilityWarning,
    TargetSizeWarning,
    load_target,
    make_photo_target,
)
from rtfit.fit import fit as rt_fit

SCENES = pathlib.Path(__file__).resolve().parents[1] / "scenes"
# emissive checker backdrop, a glass ball and a mirror ball: no lights needed
BACKDROP = """image 120 90
camera eye 0 0.3 6 lookat 0 0 0 up 0 1 0 fovy 40
background 0.6 0.4 0.2
max_depth 6
material backdrop emissive radiance 0.9 0.9 0.9 radiance2 0.1 0.15 0.5 check_size 0.5
material glass specular_refraction eta 1.5
material mirror perfect_specular kr 0.8 0.8 0.8
"""
QUAD = "quad corner -5 -3.5 -3 edge1 10 0 0 edge2 0 7 0 material backdrop\n"
GLASS = "sphere center -1.1 0 0 radius 1 material glass\n"
MIRROR = "sphere center 1.2 0 0 radius 0.9 material mirror\n"


def scene_at(path_or_text: str | pathlib.Path, width: int, height: int,
             **values: dict[str, object]) -> rtfit.scene.Scene:
    """A scene at another image size, with material attributes replaced."""
    if isinstance(path_or_text, pathlib.Path):
        scene = rtfit.load_cfg(path_or_text)
    else:
        scene = rtfit.parse_cfg(path_or_text)
    materials = tuple(dataclasses.replace(m, **values[m.name]) if m.name in values else m
                      for m in scene.materials)
    return dataclasses.replace(scene, image=dataclasses.replace(scene.image, width=width,
                                                                height=height),
                               materials=materials)


def refract(width: int = 120, height: int = 90, eta: float = 1.5) -> rtfit.scene.Scene:
    return scene_at(SCENES / "refract.cfg", width, height, glass={"eta": eta})


# -- parameter names ----------------------------------------------------------------------


def test_parameter_names_expand_rgb_attributes():
    scene = rtfit.load_cfg(SCENES / "refract.cfg")
    names = [p.name for p in fp.resolve(scene, ["glass.eta", "mirror.kr", "floor.kd:grey",
                                                "green.ks:g", "light1.intensity:grey"])]
    assert names == ["glass.eta", "mirror.kr[r]", "mirror.kr[g]", "mirror.kr[b]",
                     "floor.kd:grey", "green.ks[g]", "light1.intensity:grey"]
    eta, kr = fp.resolve(scene, ["glass.eta", "mirror.kr:grey"])
    assert (eta.lo, eta.hi) == (1.0, math.inf) and eta.is_eta
    assert (kr.lo, kr.hi) == (0.0, 1.0) and kr.channels == (0, 1, 2)


def test_unknown_parameter_lists_the_valid_ones():
    scene = rtfit.load_cfg(SCENES / "refract.cfg")
    with pytest.raises(ParameterError) as info:
        fp.resolve(scene, ["glas.eta"])
    message = str(info.value)
    assert "unknown parameter 'glas.eta'" in message
    for valid in ("glass.eta", "water.eta", "mirror.kr", "floor.kd", "floor.kd2",
                  "green.shininess", "light0.intensity"):
        assert valid in message
    assert "floor.ka" not in message  # ka follows kd in this scene: not a coefficient


@pytest.mark.parametrize("request_, fragment", [
    ("glass.eta:grey", "scalar"),
    ("mirror.kr:x", "channel selector"),
    ("mirror", "unknown parameter"),
])
def test_malformed_parameter_requests(request_, fragment):
    with pytest.raises(ParameterError, match=fragment):
        fp.resolve(rtfit.load_cfg(SCENES / "refract.cfg"), [request_])


def test_overlapping_parameters_and_bad_bounds_are_rejected():
    scene = rtfit.load_cfg(SCENES / "refract.cfg")
    with pytest.raises(ParameterError, match="overlaps"):
        fp.resolve(scene, ["mirror.kr", "mirror.kr:g"])
    with pytest.raises(ParameterError, match="lo < hi"):
        fp.resolve(scene, ["glass.eta"], bounds={"glass.eta": (2.0, 1.5)})
    with pytest.raises(ParameterError, match="not fitted"):
        fp.resolve(scene, ["glass.eta"], bounds={"water.eta": (1.0, 2.0)})
    (eta,) = fp.resolve(scene, ["glass.eta"], bounds={"glass.eta": (1.2, None)})
    assert (eta.lo, eta.hi) == (1.2, math.inf)


def test_initial_values_come_from_init_or_the_scene():
    scene = rtfit.load_cfg(SCENES / "refract.cfg")
    params = fp.resolve(scene, ["glass.eta", "mirror.kr"])
    assert list(fp.initial_values(scene, params, None)) == [1.5, 0.9, 0.9, 0.9]
    values = fp.initial_values(scene, params, {"mirror.kr": (0.2, 0.3, 0.4),
                                               "glass.eta": 1.7})
    np.testing.assert_allclose(values, [1.7, 0.2, 0.3, 0.4])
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
    p = fp.Param("x", "m.x", (), *bounds)
    x = lo + t * width
    u = fp.to_unconstrained(np.array([x]), [p])
    back = fp.to_physical(u, [p])
    assert back[0] == pytest.approx(x, rel=1e-9, abs=1e-9)
    for big in (-50.0, 50.0):  # far in u, still within the bounds
        v = fp.to_physical(np.array([big]), [p])[0]
        assert p.lo <= v <= p.hi
    eps = 1e-6
    numeric = (fp.to_physical(u + eps, [p]) - fp.to_physical(u - eps, [p]))[0] / (2 * eps)
    assert fp.derivative(u, [p])[0] == pytest.approx(numeric, rel=1e-4, abs=1e-8)


@pytest.mark.parametrize("loss", ["l2", "huber", "cauchy"])
def test_robust_residuals_reproduce_their_loss(loss):
    import jax.numpy as jnp

    r = np.linspace(-0.5, 0.5, 101)
    psi = np.asarray(fs.psi(jnp.asarray(r), loss, 0.05))
    assert 0.5 * np.sum(psi**2) == pytest.approx(fs.loss_value(r, loss, 0.05), rel=1e-9)
    assert np.all(np.sign(psi) == np.sign(r))
    if loss != "l2":  # outliers count less than under l2
        assert abs(psi[-1]) < abs(r[-1])


# -- targets --------------------------------------------------------------------------------


def test_make_photo_target_is_an_8bit_srgb_image_back_in_linear():
    from rtfit.imageio import srgb_encode

    image = np.full((20, 30, 3), 0.5, dtype=np.float32)
    a = make_photo_target(image, exposure=0.8, noise=0.01, seed=3)
    b = make_photo_target(image, exposure=0.8, noise=0.01, seed=3)
    c = make_photo_target(image, exposure=0.8, noise=0.01, seed=4)
    codes = srgb_encode(a.astype(np.float64)) * 255
    assert a.dtype == np.float32 and a.shape == image.shape
    np.testing.assert_allclose(codes, np.rint(codes), atol=1e-3)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert float(a.mean()) == pytest.approx(0.4, abs=0.005)
    assert 0.005 < float(a.std()) < 0.02
    clean = make_photo_target(image, exposure=2.5, noise=0.0)
    assert float(clean.max()) == 1.0  # clamped like a camera


def test_load_target_honours_metadata_and_raw_codes(tmp_path):
    from rtfit.imageio import srgb_decode, write_image

    image = np.tile(np.linspace(0.05, 0.95, 16, dtype=np.float32)[None, :, None], (4, 1, 3))
    write_image(tmp_path / "srgb.png", image, transfer="srgb")
    write_image(tmp_path / "linear.png", image, transfer="linear")
    write_image(tmp_path / "float.exr", image)
    srgb, photo = load_target(tmp_path / "srgb.png")
    linear, _ = load_target(tmp_path / "linear.png")
    flt, photo_f = load_target(tmp_path / "float.exr")
    assert photo and not photo_f
    np.testing.assert_allclose(srgb, image, atol=0.01)
    np.testing.assert_allclose(linear, image, atol=0.005)
    np.testing.assert_allclose(flt, image, atol=1e-7)
    forced, _ = load_target(tmp_path / "linear.png", transfer="srgb")
    assert float(forced.mean()) < float(linear.mean()) - 0.05
    codes = np.full((2, 2, 3), 128, dtype=np.uint8)  # untagged 8-bit: sRGB
    decoded, photo_u = load_target(codes)
    assert photo_u
    np.testing.assert_allclose(decoded, srgb_decode(128 / 255), rtol=1e-6)
    with pytest.raises(ImageError, match="shape"):
        load_target(np.zeros((4, 4, 2)))


# -- recovery -------------------------------------------------------------------------------


@pytest.mark.parametrize("eta", [1.33, 1.5, 2.42])
def test_eta_from_a_noise_free_course_target(eta):
    scene = refract(eta=eta)
    target = rtfit.render(scene)
    start = refract(eta=1.2)  # the fit starts from the scene's value
    result = rt_fit(start, target, ["glass.eta"])
    assert result.converged and result.result == "successful"
    assert abs(result["glass.eta"] - eta) < 1e-4
    assert result.steps <= 12
    assert result.initial["glass.eta"] == pytest.approx(1.2)
    assert result.scan["glass.eta"][0][0] == pytest.approx(1.02)


def test_eta_from_any_start_in_the_allowed_range():
    target = rtfit.render(refract())
    for start in (1.1, 1.8, 2.5):
        result = rt_fit(refract(), target, ["glass.eta"], init={"glass.eta": start})
        assert abs(result["glass.eta"] - 1.5) < 1e-4, start


def test_kr_per_channel_from_a_noise_free_target():
    truth = (0.62, 0.75, 0.88)
    scene = scene_at(SCENES / "reflect.cfg", 120, 90, mirror={"kr": truth})
    target = rtfit.render(scene)
    result = rt_fit(scene_at(SCENES / "reflect.cfg", 120, 90), target, ["mirror.kr"],
                    init={"mirror.kr": 0.5})
    assert result.names == ("mirror.kr[r]", "mirror.kr[g]", "mirror.kr[b]")
    got = [result[n] for n in result.names]
    np.testing.assert_allclose(got, truth, atol=1e-4)
    assert result.converged and not result.unconstrained


def test_ad_and_fd_agree_on_a_smooth_parameter():
    scene = scene_at(SCENES / "reflect.cfg", 80, 60, mirror={"kr": (0.7, 0.7, 0.7)})
    target = rtfit.render(scene)
    fd = rt_fit(scene, target, ["mirror.kr:grey"], init={"mirror.kr:grey": 0.4})
    ad = rt_fit(scene, target, ["mirror.kr:grey"], init={"mirror.kr:grey": 0.4},
                jacobian="ad")
    assert fd["mirror.kr:grey"] == pytest.approx(0.7, abs=1e-4)
    assert ad["mirror.kr:grey"] == pytest.approx(0.7, abs=1e-4)
    assert ad.jacobian == "ad" and fd.jacobian == "fd"


def test_eta_and_kr_from_8bit_srgb_noisy_targets():
    truth = rtfit.render(refract(80, 60), spp=64)
    target = make_photo_target(truth, exposure=0.8, noise=0.01, seed=2)
    result = rt_fit(refract(80, 60), target, ["glass.eta", "mirror.kr:grey"],
                    init={"glass.eta": 1.3, "mirror.kr:grey": 0.6}, exposure="free")
    assert result.spp == 16  # photo-like targets get a pixel-integrated model
    assert abs(result["glass.eta"] - 1.5) < 1e-3
    assert abs(result["mirror.kr:grey"] - 0.9) < 1e-2  # the mirror covers few pixels here
    assert result.exposure == pytest.approx(0.8, abs=5e-3)
    assert result.exposure_stderr is not None and result.exposure_stderr > 0


def test_kr_rgb_from_an_8bit_srgb_noisy_target(tmp_path):
    truth_kr = (0.6, 0.7, 0.8)
    scene = scene_at(SCENES / "reflect.cfg", 80, 60, mirror={"kr": truth_kr})
    clean = rtfit.render(scene, spp=16)
    rtfit.write_image(tmp_path / "photo.png",
                      make_photo_target(clean, exposure=1.0, noise=0.01, seed=5),
                      transfer="srgb")
    result = rt_fit(scene_at(SCENES / "reflect.cfg", 80, 60), tmp_path / "photo.png",
                    ["mirror.kr"])
    np.testing.assert_allclose([result[n] for n in result.names], truth_kr, atol=1e-3)


def test_eta_from_a_stock_path_tracer_target_with_exact_fresnel():
    from rtfit import _mitsuba

    mi = _mitsuba.mitsuba()
    scene = scene_at(BACKDROP + QUAD + GLASS + MIRROR, 120, 90)
    stock = mi.load_dict(rtfit.to_mitsuba_stock(scene, spp=256))
    target = np.asarray(mi.render(stock, spp=256, seed=3), dtype=np.float32)
    result = rt_fit(scene, target, ["glass.eta"], init={"glass.eta": 1.3}, fresnel="exact",
                    spp=16)
    assert abs(result["glass.eta"] - 1.5) < 3e-3
    assert result.fresnel == "exact" and result.converged


# -- error bars -----------------------------------------------------------------------------


@pytest.mark.slow
def test_error_bars_are_calibrated_on_photo_like_targets():
    clean = rtfit.render(refract(80, 60), spp=64)
    inside = 0
    seeds = range(10)
    for seed in seeds:
        target = make_photo_target(clean, exposure=0.8, noise=0.02, seed=seed)
        r = rt_fit(refract(80, 60), target, ["glass.eta"], exposure="free")
        assert r.converged and r.stderr["glass.eta"] > 0
        inside += abs(r["glass.eta"] - 1.5) < 2 * r.stderr["glass.eta"]
    assert inside >= 8


def test_error_bars_are_calibrated_for_kr_under_gaussian_noise():
    scene = scene_at(SCENES / "reflect.cfg", 80, 60, mirror={"kr": (0.7, 0.7, 0.7)})
    clean = rtfit.render(scene)
    inside = 0
    errors = []
    for seed in range(10):
        noise = np.random.default_rng(seed).normal(0, 0.02, clean.shape)
        r = rt_fit(scene, (clean + noise).astype(np.float32), ["mirror.kr:grey"],
                   init={"mirror.kr:grey": 0.5})
        errors.append(r["mirror.kr:grey"] - 0.7)
        inside += abs(errors[-1]) < 2 * r.stderr["mirror.kr:grey"]
    assert inside >= 8
    assert np.std(errors) > 0  # the noise really moved the estimates


def test_covariance_correlation_and_conditioning():
    target = rtfit.render(refract(80, 60))
    noise = np.random.default_rng(0).normal(0, 0.01, target.shape)
    r = rt_fit(refract(80, 60), (target + noise).astype(np.float32),
               ["glass.eta", "mirror.kr:grey"], exposure="free", spp=1)
    assert r.matrix_names == ("glass.eta", "mirror.kr:grey", "exposure")
    assert r.covariance.shape == (3, 3) and r.correlation.shape == (3, 3)
    np.testing.assert_allclose(np.diag(r.correlation), 1.0)
    np.testing.assert_allclose(r.correlation, r.correlation.T)
    assert np.sqrt(r.covariance[0, 0]) == pytest.approx(r.stderr["glass.eta"])
    assert 1.0 <= r.condition_number < 1e6


# -- the rest of the interface ----------------------------------------------------------------


def test_the_result_is_frozen_and_reports_its_history():
    target = rtfit.render(refract(80, 60))
    r = rt_fit(refract(80, 60), target, ["glass.eta"], init={"glass.eta": 1.4})
    assert isinstance(r, FitResult)
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.steps = 0  # type: ignore[misc]
    with pytest.raises(TypeError):
        r.estimates["glass.eta"] = 2.0  # type: ignore[index]
    with pytest.raises(ValueError):
        r.render[0, 0, 0] = 1.0
    assert r.render.shape == (60, 80, 3) and r.residual.shape == (60, 80, 3)
    assert r.cost[0] > r.final_cost and len(r.cost) >= r.steps
    assert r.renders >= r.steps and r.seconds > 0
    data = r.to_json()
    assert data["params"]["glass.eta"]["initial"] == pytest.approx(1.4)
    assert data["converged"] is True and data["result"] == "successful"
    assert "glass.eta" in r.summary() and "±" in r.summary()


def test_fits_are_deterministic():
    target = rtfit.render(refract(80, 60))
    a = rt_fit(refract(80, 60), target, ["glass.eta"], init={"glass.eta": 1.2},
               solver="gauss-newton")
    b = rt_fit(refract(80, 60), target, ["glass.eta"], init={"glass.eta": 1.2},
               solver="gauss-newton")
    assert a["glass.eta"] == b["glass.eta"] and a.steps == b.steps


@pytest.mark.parametrize("solver", ["lm", "gauss-newton", "dogleg", "bfgs"])
def test_every_solver_recovers_eta(solver):
    target = rtfit.render(refract(80, 60))
    r = rt_fit(refract(80, 60), target, ["glass.eta"], init={"glass.eta": 1.3}, solver=solver)
    assert r.converged, r.message
    assert abs(r["glass.eta"] - 1.5) < 1e-3
    assert r.solver != ""


def test_adam_is_a_slower_baseline():
    target = rtfit.render(refract(80, 60))
    lm = rt_fit(refract(80, 60), target, ["glass.eta"], init={"glass.eta": 1.45},
                scan=False)
    adam = rt_fit(refract(80, 60), target, ["glass.eta"], init={"glass.eta": 1.45},
                  scan=False, solver="adam", max_steps=60, throw=False)
    assert adam.solver == "adam"
    assert adam.final_cost < adam.cost[0]  # it does descend
    assert abs(adam["glass.eta"] - 1.5) > abs(lm["glass.eta"] - 1.5)


def test_a_mask_excludes_pixels():
    target = rtfit.render(refract(80, 60)).copy()
    mask = np.ones(target.shape[:2], dtype=bool)
    mask[:, :20] = False
    target[:, :20] = 5.0  # garbage where the mask is off
    r = rt_fit(refract(80, 60), target, ["glass.eta"], init={"glass.eta": 1.3}, mask=mask)
    assert abs(r["glass.eta"] - 1.5) < 1e-3
    assert np.all(r.residual[:, :20] == 0) and not r.mask[:, :20].any()
    with pytest.raises(ImageError, match="selects no pixels"):
        rt_fit(refract(80, 60), target, ["glass.eta"], mask=np.zeros((60, 80)))


def test_robust_losses_resist_outliers():
    scene = scene_at(SCENES / "reflect.cfg", 80, 60, mirror={"kr": (0.7, 0.7, 0.7)})
    target = rtfit.render(scene).copy()
    other = rtfit.render(scene_at(SCENES / "reflect.cfg", 80, 60, mirror={"kr": (0.3,) * 3}))
    mirror = np.abs(target - other).sum(axis=2) > 1e-3
    rows = np.flatnonzero(mirror.any(axis=1))
    blown = mirror & (np.arange(60)[:, None] < rows[0] + (rows[-1] - rows[0]) // 4)
    target[blown] = 1.0  # a blown-out highlight the scene does not have
    assert 10 < blown.sum() < mirror.sum() // 2
    kw = dict(init={"mirror.kr:grey": 0.5})
    l2 = rt_fit(scene, target, ["mirror.kr:grey"], **kw)
    assert abs(l2["mirror.kr:grey"] - 0.7) > 0.01  # l2 is pulled up by the outliers
    for loss in ("huber", "cauchy"):
        r = rt_fit(scene, target, ["mirror.kr:grey"], loss=loss, **kw)
        assert r.loss == loss
        assert abs(r["mirror.kr:grey"] - 0.7) < 0.5 * abs(l2["mirror.kr:grey"] - 0.7)


def test_a_target_of_another_size_warns():
    target = rtfit.render(refract(80, 60))
    with pytest.warns(TargetSizeWarning, match="80x60") as record:
        r = rt_fit(refract(120, 90), target, ["glass.eta"])
    assert "aspect" not in str(record[0].message)
    assert r.render.shape == (60, 80, 3) and abs(r["glass.eta"] - 1.5) < 1e-3
    wide = rtfit.render(refract(80, 60), size=(100, 60))
    with pytest.warns(TargetSizeWarning, match="aspect"):
        rt_fit(refract(80, 60), wide, ["glass.eta"], throw=False)


# -- failure paths: as data and as exceptions --------------------------------------------------


def test_non_convergence():
    target = rtfit.render(refract(80, 60))
    kw = dict(init={"glass.eta": 1.3}, scan=False, max_steps=1)
    r = rt_fit(refract(80, 60), target, ["glass.eta"], throw=False, **kw)
    assert not r.converged and r.result == "nonlinear_max_steps_reached"
    assert "maximum number of steps" in r.message
    with pytest.raises(ConvergenceError, match="did not converge") as info:
        rt_fit(refract(80, 60), target, ["glass.eta"], **kw)
    assert isinstance(info.value.result, FitResult) and info.value.result.steps == 1


def test_nan_residuals():
    target = rtfit.render(refract(80, 60)).copy()
    target[10, 10] = np.nan
    r = rt_fit(refract(80, 60), target, ["glass.eta"], throw=False)
    assert not r.converged and r.result == "nonfinite"
    assert "non-finite" in r.message and r.steps == 0
    with pytest.raises(ConvergenceError, match="non-finite") as info:
        rt_fit(refract(80, 60), target, ["glass.eta"])
    assert info.value.result.result == "nonfinite"
    mask = np.ones((60, 80), dtype=bool)
    mask[10, 10] = False  # masked out: fine
    assert rt_fit(refract(80, 60), target, ["glass.eta"], mask=mask).converged


def test_unknown_parameter_in_fit():
    target = rtfit.render(refract(80, 60))
    with pytest.raises(ParameterError, match="valid parameters of this scene: .*glass.eta"):
        rt_fit(refract(80, 60), target, ["glass.ior"])
    with pytest.raises(ParameterError, match="solver"):
        rt_fit(refract(80, 60), target, ["glass.eta"], solver="newton-raphson")
    with pytest.raises(ParameterError, match="loss"):
        rt_fit(refract(80, 60), target, ["glass.eta"], loss="l1")


def test_eta_before_a_uniform_backdrop_is_unconstrained():
    scene = scene_at(BACKDROP + GLASS, 80, 60)  # nothing but the background to refract
    target = rtfit.render(scene)
    with pytest.warns(IdentifiabilityWarning, match="does not constrain glass.eta"):
        r = rt_fit(scene, target, ["glass.eta"], throw=False)
    assert r.unconstrained == ("glass.eta",) and not r.identifiable
    assert math.isnan(r.stderr["glass.eta"])
    with pytest.raises(IdentifiabilityError, match="glass.eta") as info:
        rt_fit(scene, target, ["glass.eta"])
    assert info.value.result.unconstrained == ("glass.eta",)


def test_a_hidden_mirror_is_unconstrained_but_eta_is_fitted():
    hidden = "sphere center 0 0 -9 radius 1 material mirror\n"  # behind the backdrop
    scene = scene_at(BACKDROP + QUAD + GLASS + hidden, 80, 60)
    target = rtfit.render(scene)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = rt_fit(scene, target, ["glass.eta", "mirror.kr:grey"], throw=False)
    assert r.unconstrained == ("mirror.kr:grey",)
    assert any(issubclass(w.category, IdentifiabilityWarning) for w in caught)
    assert abs(r["glass.eta"] - 1.5) < 1e-3 and r.stderr["glass.eta"] >= 0
    with pytest.raises(IdentifiabilityError, match="mirror.kr:grey"):
        rt_fit(scene, target, ["glass.eta", "mirror.kr:grey"])


def test_parameters_that_trade_off_are_reported_as_correlated():
    scene = rtfit.parse_cfg("image 40 30\ncamera eye 0 2 5 lookat 0 0 0 up 0 1 0 fovy 50\n"
                            "light point position 1 4 2 intensity 0.8 0.8 0.8\n"
                            "material floor diffuse kd 0.5 0.5 0.5\n"
                            "plane point 0 0 0 normal 0 1 0 material floor\n")
    target = rtfit.render(scene)  # kd · intensity is all the image shows
    with pytest.warns(IdentifiabilityWarning, match="not separately constrained"):
        r = rt_fit(scene, target, ["floor.kd:grey", "light0.intensity:grey"],
                   init={"floor.kd:grey": 0.3})
    assert r.correlation[0, 1] < -0.999 and r.condition_number > 1e8
    assert r["floor.kd:grey"] * r["light0.intensity:grey"] == pytest.approx(0.4, rel=1e-4)
    assert any("not separately constrained" in w for w in r.warnings)


def test_a_downsampled_fit_with_a_coarse_scan():
    clean = rtfit.render(refract(160, 120), spp=16)
    target = make_photo_target(clean, exposure=0.8, noise=0.01, seed=1)
    r = rt_fit(refract(160, 120), target, ["glass.eta"], init={"glass.eta": 1.25},
               exposure="free", downsample=2, spp=20)  # 80x60x20 samples: scan coarse
    assert r.render.shape == (60, 80, 3) and r.mask.shape == (60, 80) and r.spp == 20
    assert len(r.scan["glass.eta"]) == 24
    assert abs(r["glass.eta"] - 1.5) < 1e-3
    with pytest.raises(ParameterError, match="downsample"):
        rt_fit(refract(160, 120), target, ["glass.eta"], downsample=7)
