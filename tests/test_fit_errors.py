"""Error bars, honest convergence, unidentifiable fits and mismatch diagnostics.

The covariance is checked against a closed form (a coefficient the render is linear
in); convergence against fits that cannot converge; identifiability against images
that do not constrain a parameter (degenerate fits); the diagnostics
against targets with a known noise level and a scene with a known error.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import SCENES, ball_scene
from scipy.stats import chi2

import rtfit
from rtfit.errors import IdentifiabilityError
from rtfit.fitting import IdentifiabilityWarning, MismatchWarning, make_photo_target

FLOOR = """image 40 30
camera eye 0 2 5 lookat 0 0 0 up 0 1 0 fovy 50
light point position 1 4 2 intensity 0.8 0.8 0.8
material floor diffuse kd 0.5 0.5 0.5
plane point 0 0 0 normal 0 1 0 material floor
"""
BALL = (SCENES / "ball.cfg").read_text()  # a glass ball before a checker lamp, 64×48
MIRROR = "material mirror perfect_specular kr 0.8 0.8 0.8\n"


def test_the_covariance_of_a_linear_coefficient_is_the_closed_form():
    """The floor's render is kd times a fixed image B (one light, no ambient), so with
    iid noise of known σ the least-squares kd is ⟨B, T⟩/⟨B, B⟩ and its standard error
    σ/‖B‖. The fit must give the same estimate (to float32 rounding of B) and an error
    bar within the sampling error of the noise estimates: σ̂² from n values is within
    3·√(2/n) of σ², the block sandwich from B blocks within 3·√(2/B)."""
    scene = rtfit.parse_cfg(FLOOR)
    basis = rtfit.render(scene.with_values({"floor.kd": (1.0, 1.0, 1.0)})).astype(np.float64)
    sigma = 0.02
    target = 0.5 * basis + np.random.default_rng(4).normal(0.0, sigma, basis.shape)
    result = rtfit.fit(scene, target.astype(np.float32), ["floor.kd:grey"],
                       init={"floor.kd:grey": 0.3})
    b, t = basis.ravel(), target.astype(np.float32).astype(np.float64).ravel()
    kd = float(b @ t) / float(b @ b)
    assert result["floor.kd:grey"] == pytest.approx(kd, rel=1e-5)  # B in float32: 1e-7, ×100
    closed = sigma / math.sqrt(float(b @ b))
    n = b.size
    blocks = (40 // 8) * (30 // 8 + 1)
    se = result.stderr["floor.kd:grey"]
    assert closed * (1 - 3 * math.sqrt(2 / n)) < se < closed * (1 + 3 * math.sqrt(2 / blocks))
    assert result.stderr_model["floor.kd:grey"] == 0.0  # 1 spp: a deterministic model
    assert result.covariance[0, 0] == pytest.approx(se**2)


def test_an_ad_jacobian_fit_of_a_render_of_stated_spp_is_right_within_its_error_bars():
    """The AD Jacobian includes the edges' motion (the derivative of the pixel integral),
    so a pixel-integrated fit of a 64-spp render, its noise known from ``target_spp``,
    converges with the truth within 2 of its standard errors (calibrated error bars put
    it there 95 % of the time; this seed's target is fixed, so the outcome is too)."""
    scene = rtfit.parse_cfg(BALL)
    target = rtfit.render(scene, spp=64, seed=123)
    result = rtfit.fit(scene, target, ["glass.eta"], init={"glass.eta": 1.53},
                       jacobian="ad", target_spp=64)
    assert result.converged
    assert abs(result["glass.eta"] - 1.5) < 2 * result.stderr["glass.eta"], (
        result["glass.eta"], result.stderr["glass.eta"])


def test_the_models_share_of_the_error_bar_is_the_scatter_of_its_sample_patterns():
    """Fitted with eight model seeds to one 256-spp target, η scatters by the model's own
    sampling alone (16 spp, 2 patterns): the reported share must be that scatter. Eight
    estimates give its variance with 7 degrees of freedom, s²/σ² ~ χ²₇/7, so the mean
    share (whose own spread over the seeds is a few %) must lie within the 0.1 % and
    99.9 % points of that ratio; every error bar holds its model's share."""
    scene = rtfit.parse_cfg(BALL)
    target = rtfit.render(scene, spp=256, seed=123)
    fits = [rtfit.fit(scene, target, ["glass.eta"], init={"glass.eta": 1.5}, spp=16, seed=s,
                      target_spp=256, valley_patterns=0) for s in range(8)]
    assert all(f.converged for f in fits)
    scatter = np.var([f["glass.eta"] for f in fits], ddof=1)
    share = np.mean([f.stderr_model["glass.eta"] for f in fits])
    low, high = (chi2.ppf(q, 7) / 7 for q in (0.001, 0.999))
    assert low < scatter / share**2 < high, (math.sqrt(scatter), share)
    # (to the rounding of the lift that puts a total below the share at it)
    assert all(f.stderr["glass.eta"] >= f.stderr_model["glass.eta"] * (1 - 1e-9) for f in fits)


def test_a_converged_fits_error_bars_reach_the_minimum_its_solver_predicts():
    """Where no smaller step lowers the sampled loss, a polish up to 3 standard errors from
    the minimum its linear model predicts is converged: its error bar on η must reach that
    minimum, as a stall's does. (Which seeds stop where depends on the CPU's rounding; the
    bound holds for every converged one, and some stop beyond their bar without the step.)"""
    import warnings

    from rtfit.fitting import FitOptions, FitProblem, _run, _verdict

    scene = ball_scene("photo.cfg", (100, 76), values={"glass.eta": 1.5046})
    target = make_photo_target(rtfit.render(scene, spp=64, fresnel="exact", seed=9),
                               exposure=0.8, noise=0.01, seed=0)
    end = _run.STAGES.index(_run._staircase)
    checked = 0
    for seed in range(4):
        problem = FitProblem.build(scene.with_values({"glass.eta": 1.5}), target,
                                   ["glass.eta"], options=FitOptions(
                                       exposure="free", fresnel="exact", seed=seed))
        fit, state = _run._start(problem, None)
        for stage in _run.STAGES[:end]:
            state = stage(fit, state)
        out = state.outcome
        if out.status != "converged":
            continue
        step = np.linalg.lstsq(out.at.jacobian, -out.at.residual, rcond=None)[0]
        predicted = state.res.split(out.y + step)[0][0] - state.theta[0]
        for stage in _run.STAGES[end:]:
            state = stage(fit, state)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = _verdict.finish(fit, state)
        # (the bar's square is J's variance plus the step's: at least the step)
        assert result.stderr["glass.eta"] >= abs(predicted) * (1 - 1e-9), (seed, predicted)
        checked += 1
    assert checked  # (seeds whose polish stalls are the staircase verdict's)


def test_a_fits_models_render_the_patterns_of_its_seeds_base():
    from rtfit import seeds
    from rtfit.fitting import FitOptions, FitProblem
    from rtfit.fitting._levels import Clock, make_level

    scene = rtfit.parse_cfg(BALL)
    problem = FitProblem.build(scene, np.full((48, 64, 3), 0.5, np.float32), ["glass.eta"],
                               options=FitOptions(seed=3))
    level = make_level(problem, "final", 1, 4, Clock(), 0.1, patterns=2)
    assert level.model._seeds() == [seeds.seed("pattern", k, seeds.run_base(3))
                                    for k in range(2)]


def test_an_all_black_target_is_unidentifiable():
    scene = rtfit.parse_cfg(BALL)
    with pytest.warns(IdentifiabilityWarning, match="constant"):
        result = rtfit.fit(scene, np.zeros((48, 64, 3), np.float32), ["glass.eta"],
                           throw=False)
    assert result.status == "unidentifiable" and not result.converged
    assert not result.identifiable and math.isnan(result.stderr["glass.eta"])
    assert "constant" in result.message and result.steps == 0
    with pytest.raises(IdentifiabilityError, match="constant"):
        rtfit.fit(scene, np.zeros((48, 64, 3), np.float32), ["glass.eta"])


def test_a_hidden_mirror_is_unconstrained_while_eta_is_fitted():
    hidden = "sphere center 0 0 -9 radius 1 material mirror\n"  # behind the backdrop
    scene = rtfit.parse_cfg(BALL + MIRROR + hidden)
    target = rtfit.render(scene.with_values({"glass.eta": 1.48}), spp=16)
    kw = dict(spp=16, patterns=1)  # the target's own samples: an exact model
    with pytest.warns(IdentifiabilityWarning, match="does not constrain mirror.kr:grey"):
        r = rtfit.fit(scene, target, ["glass.eta", "mirror.kr:grey"], throw=False, **kw)
    assert r.unconstrained == ("mirror.kr:grey",) and not r.identifiable
    assert abs(r["glass.eta"] - 1.48) < 2e-5  # as for any noise-free target (test_fit.py)
    with pytest.raises(IdentifiabilityError, match="mirror.kr:grey"):
        rtfit.fit(scene, target, ["glass.eta", "mirror.kr:grey"], **kw)


def test_eta_and_the_exposure_on_an_image_that_cannot_separate_them():
    """A glass pane seen head-on before a uniform emitter: every pixel is (1 − F(η))
    times the emitter, so the image is one value and only gain · (1 − F) shows."""
    scene = rtfit.parse_cfg(
        "image 32 24\ncamera eye 0 0 10 lookat 0 0 0 up 0 1 0 fovy 2\n"
        "material lamp emissive radiance 0.7 0.7 0.7\n"
        "material glass specular_refraction eta 1.5\n"
        "quad corner -2 -2 0 edge1 4 0 0 edge2 0 4 0 material glass\n"
        "quad corner -5 -5 -3 edge1 10 0 0 edge2 0 10 0 material lamp\n")
    target = rtfit.render(scene) * 0.9
    kw = dict(exposure="free", init={"glass.eta": 1.6})
    with pytest.warns(IdentifiabilityWarning, match="constrains none"):
        r = rtfit.fit(scene, target, ["glass.eta"], throw=False, **kw)
    assert not r.identifiable and not r.converged and r.status == "unidentifiable"
    with pytest.raises(IdentifiabilityError):
        rtfit.fit(scene, target, ["glass.eta"], **kw)


def test_a_coefficient_and_a_light_that_only_show_as_a_product():
    """kd · intensity is all a diffuse floor under one light shows."""
    scene = rtfit.parse_cfg(FLOOR)
    target = rtfit.render(scene)
    with pytest.warns(IdentifiabilityWarning, match="not separately constrained"):
        r = rtfit.fit(scene, target, ["floor.kd:grey", "light0.intensity:grey"],
                      init={"floor.kd:grey": 0.3}, throw=False)
    assert r.degenerate and r.degenerate[0][:2] == ("floor.kd:grey", "light0.intensity:grey")
    assert r.correlation[0, 1] < -0.999 and r.condition_number > 1e8
    # the product the image fixes, to the fit's float32 precision along the valley
    assert r["floor.kd:grey"] * r["light0.intensity:grey"] == pytest.approx(0.4, rel=1e-4)
    with pytest.raises(IdentifiabilityError, match="not separately constrained"):
        rtfit.fit(scene, target, ["floor.kd:grey", "light0.intensity:grey"],
                  init={"floor.kd:grey": 0.3})


def test_the_noise_of_a_target_is_estimated_from_flat_regions():
    """Gaussian noise of σ = 0.02 on a render: the flat regions' MAD estimate has ~2 %
    sampling error on this many pixels; 10 % is allowed. The residual then sits at the
    noise (ratio ≈ 1) and no mismatch is reported."""
    scene = rtfit.parse_cfg(BALL)
    clean = rtfit.render(scene)
    target = clean + np.random.default_rng(7).normal(0.0, 0.02, clean.shape)
    r = rtfit.fit(scene, target.astype(np.float32), ["glass.eta"], init={"glass.eta": 1.48})
    d = r.diagnostics
    assert d.noise == pytest.approx(0.02, rel=0.10) and d.quantisation == 0.0
    assert 0.8 < d.ratio < 1.25 and not d.mismatch
    assert abs(d.neighbour_correlation) < 0.1


def test_the_quantisation_floor_of_an_8bit_target():
    """A noise-free 8-bit target: its noise is one code step over √12 at each level."""
    scene = rtfit.parse_cfg(BALL)
    target = make_photo_target(rtfit.render(scene, spp=16), exposure=1.0, noise=0.0)
    codes = np.rint(rtfit.imageio.srgb_encode(target.astype(np.float64)) * 255).astype(np.uint8)
    r = rtfit.fit(scene, codes, ["glass.eta"], patterns=1, throw=False)
    d = r.diagnostics
    assert 0 < d.quantisation <= d.noise
    assert d.quantisation < 0.003  # sRGB steps in these values: ~0.002 linear / √12


def test_a_wrong_radius_is_reported_with_the_parameter_to_free():
    """The scene says the (glowing) ball is 3 % larger than it is: fitting its radiance
    alone leaves a residual far above the noise on its silhouette, and freeing the radius
    would remove most of it."""
    # the ball glows instead; large checker cells: few edges, so the model's own sampling
    # noise stays small
    text = BALL.replace("check_size 0.5", "check_size 2.5").replace(
        "radius 1.1 material glass", "radius 1.1 material lamp")
    truth = rtfit.parse_cfg(text + "material lamp emissive radiance 0.3 0.3 0.3\n")
    wrong = truth.with_values({"sphere0.radius": 1.1 * 1.03})
    clean = rtfit.render(truth, spp=64, seed=4)
    target = make_photo_target(clean, exposure=1.0, noise=0.005, seed=1)
    with pytest.warns(MismatchWarning, match="freeing sphere0.radius") as record:
        r = rtfit.fit(wrong, target, ["lamp.radiance:grey"], spp=16, throw=False)
    d = r.diagnostics
    assert r.converged and d.mismatch and d.ratio > 2.0
    assert d.suggestions[0].name == "sphere0.radius" and d.suggestions[0].share > 0.5
    assert d.suggestions[0].rms_after < 0.7 * d.rms  # (moving the ball nearer does much the same)
    assert "residual RMS" in str(record[0].message)


def test_a_wrong_ambient_light_is_named_as_the_value_to_free():
    """The scene file's ambient light is 0.1 where the photo's is 0.16: fitting η alone
    leaves a residual on every diffuse surface, which freeing the ambient would remove."""
    truth = ball_scene("refract.cfg", (64, 48)).with_values({"ambient": (0.16,) * 3})
    wrong = truth.with_values({"ambient": (0.1,) * 3})
    target = make_photo_target(rtfit.render(truth, spp=64, seed=4), exposure=1.0,
                               noise=0.005, seed=1)
    r = rtfit.fit(wrong, target, ["glass.eta"], spp=16, throw=False)
    d = r.diagnostics
    assert r.status == "mismatch" and "freeing ambient:grey" in r.message
    assert d.mismatch and d.suggestions[0].name == "ambient:grey"
    # Measured: 0.75 of the residual, the next candidate (a light's intensity) 0.54. Shares
    # are ratios of projections of a residual far above the noise, which other CPUs'
    # rounding moves by far less than the gap to 0.5 or to the runner-up.
    assert d.suggestions[0].share > 0.5 and d.suggestions[0].share > d.suggestions[1].share


def test_a_valley_of_correlated_parameters_is_named_in_the_warnings():
    """Constructed covariances with known correlations: beyond VALLEY a pair is named
    (not the exposure, not a pair already reported as not separately constrained)."""
    from rtfit.fitting import _stats, _verdict

    def warned(rho_ab: float, rho_gain: float = 0.0, degenerate: bool = False,
               searched: str = "off") -> list[str]:
        corr = np.array([[1.0, rho_ab, rho_gain], [rho_ab, 1.0, 0.0], [rho_gain, 0.0, 1.0]])
        se = np.array([3e-4, 2e-4, 1e-2])
        names = ("glass.eta", "sphere0.radius", "exposure")
        pairs = (("glass.eta", "sphere0.radius", rho_ab),) if degenerate else ()
        unc = _stats.Uncertainty(names, corr * np.outer(se, se), np.zeros((3, 3)),
                                 degenerate=pairs)
        return _verdict.valley_warnings(unc, searched)

    (text,) = warned(0.995)
    assert "glass.eta and sphere0.radius are correlated +0.9950" in text
    assert "--valley-patterns 16" in text and text.endswith("or fix one of them")
    (text,) = warned(0.995, searched="settled")
    assert "valley search settled it" in text and "fix one of them" not in text
    (text,) = warned(0.995, searched="failed")
    assert "found no minimum" in text and text.endswith("fix one of them")
    assert "valley-patterns" not in text
    assert warned(-0.995)[0].startswith("glass.eta and sphere0.radius are correlated -0.9950")
    assert warned(0.98) == []
    assert warned(0.5, rho_gain=0.999) == []  # the exposure's own correlations are not a valley
    assert warned(0.9995, degenerate=True) == []  # said already, more strongly


def test_an_exactly_fitted_value_is_constrained_whatever_steps_refined_it():
    """A noise-free target fitted to float32 precision: the refinement ends with FD steps
    below the float32 resolution of the value (1e-6 of the standard ones), over which the
    render does not change at all. The value moves the render far above its rounding, so
    it is constrained and its error bar is finite (before, its zero column read as
    "not constrained by the image")."""
    from rtfit.fitting import FitProblem, _levels, _run, _solve, _verdict

    scene = rtfit.parse_cfg(FLOOR)
    target = rtfit.render(scene)  # kd 0.5: the exact answer
    problem = FitProblem.build(scene, target, ["floor.kd:grey"], init={"floor.kd:grey": 0.5})
    clock = _levels.Clock()
    delta = _run._default_delta(problem)
    level = _levels.make_level(problem, "final", 1, 1, clock, delta)
    refined = level.model.with_steps(problem.steps * 1e-6)
    assert np.all(refined.jacobian_at(problem.theta0) == 0.0)  # the premise: rounding only
    res = level.residual.with_model(refined)
    final = _levels.Level("final", refined, res, level.mask, level.image, level.quantisation)
    y = res.y_of(np.asarray(problem.theta0))
    outcome = _solve.Outcome(y=y, status="converged", reason="constructed", steps=0,
                             accepted=0, history=[0.0], at=res.linearize(y))
    fit = _run.Fit(problem.options, clock, None, None, None, "lm", delta)
    result = _verdict.finish(fit, _run.State(problem, final, final, np.asarray(problem.theta0),
                                             0.0, outcome, res, history=(0.0,)))
    assert result.unconstrained == () and result.identifiable
    assert result.rms == 0.0 and math.isfinite(result.stderr["floor.kd:grey"])
