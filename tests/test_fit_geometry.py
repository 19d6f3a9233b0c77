"""Fitting geometry and the camera: Jacobian columns that see moving edges, AD against
finite differences, and joint fits of η with a sphere's pose and size.

The scene is a glass ball before an emissive checker: everything the ball shows is an
edge that moves — its silhouette and the checker edges seen through it.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
from helpers import SCENES, ball_scene

import rtfit
from rtfit.fitting import FitStatus, MismatchWarning, RenderModel, make_photo_target, resolve
from rtfit.fitting._params import initial_values
from rtfit.fitting._steps import fd_steps


def ball(width: int = 64, height: int = 48, **values: object) -> rtfit.scene.Scene:
    return ball_scene("ball.cfg", (width, height), values=values)


def test_fd_columns_follow_the_converged_antialiased_image():
    """Each column is compared on its own scale: the image change for one FD step of the
    parameter, projected on the same change of a converged (1024-spp) render with the
    same steps. That component sets the parameter's step and error bar; 16 spp × 4
    patterns put it within 5 % (measured ≤ 1 %; the ball's depth, whose image barely
    changes, within 1 %). The rest of each column is sampling noise orthogonal to it,
    which the fit's error bars count as the model's share."""
    scene = ball(48, 36)
    params = resolve(scene, ["glass.eta", "sphere0.center:x", "sphere0.center:z",
                             "sphere0.radius", "camera.fovy", "quad0.corner:x"])
    theta = initial_values(scene, params)
    steps = fd_steps(scene, params, theta, (48, 36))
    reference = RenderModel(scene, params, size=(48, 36), spp=1024, steps=steps)
    model = RenderModel(scene, params, size=(48, 36), spp=16, patterns=4, steps=steps)
    ref = reference.jacobian_at(theta)
    jac = model.jacobian_at(theta)
    along = np.sum((jac - ref) * ref, axis=0) / np.sum(ref * ref, axis=0)
    assert np.all(np.abs(along) <= 0.05), dict(zip([q.name for q in params], along, strict=False))
    # every column sees its edges: none is the near-zero that AD of a checker gives (the
    # rest of a column, 4 patterns of 16 samples' noise, leaves the cosine well above 0.6)
    cosine = np.sum(jac * ref, axis=0) / np.linalg.norm(jac, axis=0) / np.linalg.norm(ref,
                                                                                     axis=0)
    assert np.all(cosine > 0.6), dict(zip([q.name for q in params], cosine, strict=False))


def test_a_joint_fit_of_eta_and_the_ball_position_from_a_noise_free_target():
    """A target rendered with the model's own samples (16 spp, seed 0, patterns=1): the
    fit refines its FD steps until the render matches to the sample staircase. Starts
    1 % of the radius to the side and below. (With the radius free as well, η and the
    radius form a shallow valley — both set how large the checker looks through the
    ball — along which the solver stops early: reference/bench/calibration.json records
    how far, and the error bars that then hold.)"""
    truth = {"glass.eta": 1.5, "sphere0.center": (-0.3, 0.0, 0.0)}
    target = rtfit.render(ball(96, 72, **truth), spp=16)
    start = ball(96, 72, **{"sphere0.center": (-0.289, -0.011, 0.0)})
    result = rtfit.fit(start, target, ["glass.eta", "sphere0.center:x", "sphere0.center:y"],
                       spp=16, patterns=1)
    assert result.converged, result.message
    # an exact model's residual is zero at the truth; the staircase of 16 samples a pixel
    # leaves a few sample flips, which the refined FD steps resolve to well under a
    # hundredth of a pixel's footprint (0.06 here) and η to the noise-free bound
    assert abs(result["glass.eta"] - 1.5) < 2e-5  # refined to its staircase
    assert abs(result["sphere0.center:x"] + 0.3) < 1e-3
    assert abs(result["sphere0.center:y"]) < 1e-3


def test_the_report_says_which_parameters_trade_off_and_how_strongly():
    """η and the radius both change how large the checker looks through the ball."""
    clean = rtfit.render(ball(), spp=64, seed=9)
    target = make_photo_target(clean, exposure=0.9, noise=0.01, seed=3)
    result = rtfit.fit(ball(), target, ["glass.eta", "sphere0.radius"], exposure="free",
                       throw=False)
    assert result.converged, result.message
    names = list(result.matrix_names)
    rho = result.correlation[names.index("glass.eta"), names.index("sphere0.radius")]
    assert 0.5 < abs(rho) < 0.999  # correlated, yet separately constrained
    assert f"glass.eta and sphere0.radius ρ = {rho:+.3f}" in result.summary()
    assert result.identifiable
    # each parameter's error bar, in pixels of motion of what it moves
    assert 0 < result.steps_px["sphere0.radius"] < 0.1


def test_an_ad_jacobian_at_new_values_reuses_the_compiled_kernels():
    """Scene values and their tangents enter the kernels as opaque variables, and so do the
    sizes of the ray levels: a Jacobian at other values (which move edges, so other rays
    meet twins) launches only kernels the first one launched (by their hashes, which do
    not depend on the kernel caches' state)."""
    import drjit as dr

    scene = ball(32, 24)
    params = resolve(scene, ["glass.eta", "sphere0.center:x", "sphere0.radius"])
    theta = np.array(initial_values(scene, params), dtype=np.float64)
    model = RenderModel(scene, params, size=(32, 24), spp=4,
                        steps=fd_steps(scene, params, theta, (32, 24)), jacobian="ad")

    def kernels(at: np.ndarray) -> set[str]:
        dr.kernel_history()  # clears it
        model.jacobian_at(at)
        return {e["hash"] for e in dr.kernel_history() if e["type"] == dr.KernelType.JIT}

    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        first = kernels(theta)
        second = kernels(theta * (1 + 1e-3))
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert first and second <= first, len(second - first)


def test_copies_of_a_model_add_their_renders_to_one_tally():
    """A fit counts the renders of every model copy it makes (other steps, patterns, a
    Jacobian mode) without being told of each: they share the original's tally."""
    scene = ball(16, 12)
    params = resolve(scene, ["glass.eta"])
    theta = np.array(initial_values(scene, params), dtype=np.float64)
    model = RenderModel(scene, params, size=(16, 12), spp=1,
                        steps=fd_steps(scene, params, theta, (16, 12)))
    model.image(theta)
    other = model.with_steps(model.steps / 2).with_patterns(2)
    other.jacobian_at(theta)  # 2 patterns x 2 sides
    assert (model.renders, other.renders, model.tally.renders) == (1, 4, 5)
    assert model.tally is other.tally


def test_an_ad_fit_from_a_rough_file_ends_at_a_minimum_with_central_differences_bars(
        tmp_path):
    """Notebook 03's joint fit at 64×48: a stock-Mitsuba photo of the calibration ball
    (η 1.5046, exposure 0.8, σ = 0.01, 8-bit JPEG) and a scene file with the ball a few
    hundredths off, its radius 4 % small and fovy half a degree wide. Where the AD fit
    stops, central differences put their model's minimum about 3 standard errors away,
    on the sampling staircase: the step they predict does not lower the loss rendered,
    so the fit ends converged (it stalled when that distance alone was the test). Its
    error bars come from those central differences, whose secant sees the staircase's
    edges as the FD fit's do, not from the AD Jacobian, whose larger columns give
    smaller bars: their geometric mean is the FD fit's to within the staircase's sway
    (two FD linearisations a few standard errors apart, their columns alike to within
    their sampling error; the staircase's step widens or narrows each bar)."""
    from rtfit.benchmarks.calibration import photo_scene, stock_render, write_photo

    truth = {"glass.eta": 1.5046, "sphere0.center:x": -0.2, "sphere0.center:y": -0.1,
             "sphere0.radius": 1.3, "camera.fovy": 40.0}
    photo = write_photo(tmp_path / "photo.jpg", stock_render(photo_scene(1.5046, (64, 48)),
                                                             256, 5), 0.8, 0.01, 2)
    rough = photo_scene(1.45, (64, 48)).with_values(
        {"sphere0.center": (-0.15, -0.07, 0.0), "sphere0.radius": 1.25, "camera.fovy": 40.5})
    kw = dict(exposure="free", fresnel="exact", throw=False)
    ad = rtfit.fit(rough, photo, list(truth), jacobian="ad", **kw)
    assert ad.converged, ad.message
    for name, value in truth.items():  # calibrated error bars: 3 SE, as the notebook's
        assert abs(ad[name] - value) < 3 * ad.stderr[name], (name, ad[name], ad.stderr[name])
    fd = rtfit.fit(rough, photo, list(truth), **kw)
    assert fd.converged, fd.message
    ratio = {n: ad.stderr[n] / fd.stderr[n] for n in truth}
    # Measured: each bar from central differences where the AD fit ends is 0.70 to 1.29
    # of the FD fit's (two versions of the edge terms, which end the AD fit at different
    # points): the staircase moves single bars by up to 30 % between points a standard
    # error apart. Their geometric mean over the five moves less: 0.97 and 1.07 of the
    # FD fit's; the AD Jacobian's own bars, where that fit ends without the check, give
    # 0.77. The bound lies between, 12 % below the lower of the measured ones.
    mean = math.exp(np.mean(np.log(list(ratio.values()))))
    assert mean > 0.85, ratio


def test_eta_is_scanned_beside_the_file_values_where_the_search_bent_the_ball(tmp_path):
    """A physically based photo (the calibration bench's floor layout, η 1.33, 96×72) and
    a scene file with the ball 1 % of its radius off and η 1.5: the joint search bends
    the ball's centre and radius to fit an η far from the photo's and stops with the residual far
    above the noise. A scan of η beside that bent ball finds nothing better; the scan
    beside the file's own values finds the photo's η, and the search from there
    converges on it."""
    from rtfit.benchmarks import _photos

    truth = _photos.scene("floor", 1.33, (96, 72))
    photo = _photos.write(tmp_path / "photo.jpg", _photos.camera_image(
        _photos.render(truth, 16, seed=300), 2.0, 0.01, seed=0))
    rough = _photos.rough(truth, 0)  # η 1.5, centre and radius 1 % of the radius off
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = rtfit.fit(rough, photo, ["glass.eta", "sphere0.center", "sphere0.radius"],
                           exposure="free", fresnel="exact", ray_offset="mitsuba",
                           throw=False)
    assert result.converged, result.message
    eta, se = result["glass.eta"], result.stderr["glass.eta"]
    assert abs(eta - 1.33) < 3 * se, (eta, se)  # calibrated error bars: 3 SE, as the bench's
    # the kept scan is the one that found the basin: its lowest point is the grid point
    # beside 1.33 (the grid, uniform in 1/η, is 0.05 apart in η there)
    value, _ = min(result.scan["glass.eta"], key=lambda point: point[1])
    assert abs(value - 1.33) < 0.05, value
    # the photo's global illumination and area light, which the model lacks, leave the
    # residual above the noise at the end too: the fit says so
    assert any(issubclass(w.category, MismatchWarning) for w in caught), caught


def test_a_stall_above_the_noise_that_a_many_pattern_loss_confirms_is_converged(tmp_path):
    """The calibration bench's physically based floor photo of η 1.45 (320×240), fitted
    from its rough file: the polish stalls a few standard errors from its model's minimum,
    the residual far above the noise (the photo's global illumination, area light and
    lens, which the model lacks). A 16-pattern loss does not find that predicted minimum
    lower, so the stall is a minimum: converged, its predicted step in the error bars."""
    from rtfit.benchmarks import _photos, calibration

    i = 2  # the bench's third photo: layout, exposure and seeds as it makes them
    eta = calibration.PHOTO_ETAS[i]
    truth = _photos.scene("floor", eta, (320, 240))
    photo = _photos.write(tmp_path / "photo.jpg", _photos.camera_image(
        _photos.render(truth, calibration.PHOTO_SPP, seed=300 + i),
        calibration.PHOTO_EXPOSURES[(i // 2) % 2], calibration.NOISE, seed=i))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = rtfit.fit(_photos.rough(truth, i), photo, calibration.SPHERE,
                           exposure="free", fresnel="exact", ray_offset="mitsuba", seed=i,
                           throw=False)
    assert result.converged, result.message
    # the bench's targets for such photos: within 2e-3 and 3 reported SE
    error, se = abs(result["glass.eta"] - eta), result.stderr["glass.eta"]
    assert error < 2e-3 and error < 3 * se, (result["glass.eta"], se)
    # and the residual the model leaves is said
    assert any(issubclass(w.category, MismatchWarning) for w in caught), caught


def test_a_search_bent_into_another_basin_with_the_residual_at_the_noise_does_not_end_there():
    """rtfit's own 64-spp render of scenes/photo.cfg at 64×48 with η 1.33, made a photo
    (exposure 0.8, σ = 0.01), fitted jointly from the file's η 1.5: the search moves the
    ball back and enlarges it to fit η near 1.41, the residual at the noise as at the
    truth, where the fit's own two-pattern loss does not tell the two apart. The scan
    beside the file's ball finds the photo's η, the search from there ends at it, and a
    16-pattern loss prefers that end by many times the spread the noise gives the
    difference: the estimate is the truth within 3 SE (calibrated error bars), not the
    other basin's η 40 SE away that the fit once called converged."""
    scene = rtfit.load_cfg(SCENES / "photo.cfg")
    scene = dataclasses.replace(scene, image=dataclasses.replace(scene.image, width=64,
                                                                 height=48))
    target = make_photo_target(rtfit.render(scene.with_values({"glass.eta": 1.33}), spp=64),
                               exposure=0.8, noise=0.01)
    result = rtfit.fit(scene, target, ["glass.eta", "sphere0.center", "sphere0.radius"],
                       exposure="free", throw=False)
    eta, se = result["glass.eta"], result.stderr["glass.eta"]
    assert abs(eta - 1.33) < 3 * se, (eta, se, result.status, result.message)
    assert result.status is not FitStatus.AMBIGUOUS, result.message
