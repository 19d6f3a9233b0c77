"""The valley search that ends a fit of strongly correlated parameters.

Its parts are checked on constructed inputs with exact answers; the whole search on a
small photo-like target of a glass ball before a checker, where η, the ball's distance
and its radius form a valley (the calibration's wrong-scene table), fitted from two
scene files that put the ball at different distances.
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
from helpers import ball_scene

import rtfit
from rtfit.cli import main
from rtfit.errors import ParameterError
from rtfit.fitting import _valley, make_photo_target

ETA = 1.5046
PARAMS = ["glass.eta", "sphere0.center", "sphere0.radius"]


def test_the_parabola_through_the_profile_gives_its_vertex_and_the_vertex_scatter():
    t = np.arange(-8.0, 9.0, 4.0)
    vertex, var, curvature = _valley._parabola(t, 0.15 * (t - 1.5) ** 2 + 7.0)
    # an exact parabola fitted in float64 (a 3×3 least-squares solve): ~1e6 ulp at worst
    assert vertex == pytest.approx(1.5, abs=1e-9)
    assert curvature == pytest.approx(0.3, rel=1e-9)
    assert var == pytest.approx(0.0, abs=1e-12)
    # scatter about the parabola widens the vertex's error bar (delta method on the
    # least-squares coefficients): points ±1 about it give a variance of the order
    # 1 / (curvature · spread)²
    noisy = 0.15 * (t - 1.5) ** 2 + np.array([1.0, -1.0, 1.0, -1.0, 1.0])
    _, var, _ = _valley._parabola(t, noisy)
    assert 0.05 < math.sqrt(var) < 5.0
    assert _valley._parabola(t, -(t ** 2)) is None  # no minimum
    assert _valley._parabola(t[:3], t[:3] ** 2) is None  # too few points to judge scatter


def test_a_point_is_read_off_the_profile_points_near_it():
    a, b, unit = np.array([1.0, -2.0, 0.5]), np.array([0.25, 0.1, -0.05]), np.ones(3)
    seen = {t: (a + b * t, 0.5 + 0.1 * t) for t in (-8.0, -4.0, 0.0, 4.0, 8.0)}
    seen[40.0] = (np.full(3, 1e6), 1e6)  # beyond the window: left out
    y, strong = _valley._on_lines(seen, 2.5, 12.0, unit)
    # straight lines through points on a straight line, float64: exact to ~1e3 ulp
    np.testing.assert_allclose(y, a + 2.5 * b, rtol=1e-12, atol=1e-12)
    assert strong == pytest.approx(0.75, abs=1e-12)
    # a correction's size is never negative where its line crosses zero
    seen = {t: (a, max(1.0 - t, 0.0)) for t in (-2.0, -1.0, 0.0, 1.0)}
    assert _valley._on_lines(seen, 3.0, 12.0, unit)[1] == 0.0
    # from one point: that point moved along the direction, its correction's size kept
    y, strong = _valley._on_lines({0.0: (a, 0.5)}, -4.0, 12.0, unit)
    np.testing.assert_allclose(y, a - 4.0, rtol=1e-15)
    assert strong == pytest.approx(0.5, abs=1e-15)


def test_a_valley_is_a_pair_of_fitted_parameters_correlated_beyond_the_limit():
    rng = np.random.default_rng(1)
    a = rng.normal(size=200)
    b = rng.normal(size=200)
    gain = rng.normal(size=200)
    # columns a and a + εb: their estimates correlate ≈ −1/√(1 + ε²)… beyond 0.95 for ε < 0.3
    assert _valley.correlated(np.stack([a, a + 0.1 * b, gain], axis=1), 2)
    assert not _valley.correlated(np.stack([a, b, gain], axis=1), 2)
    # the exposure's own correlations (columns beyond p) are not a valley
    assert not _valley.correlated(np.stack([a, b, a + 0.1 * gain], axis=1), 2)
    assert not _valley.correlated(a[:, None], 1)


def test_the_profile_widens_the_error_bars_and_never_narrows_them():
    direction = np.array([2.0, 0.0, 1.0])
    scale = np.array([1.0, 1.0, 0.5])

    def valley(curvature: float, sigma_t: float) -> _valley.Valley:
        return _valley.Valley(np.zeros(3), 0.0, sigma_t, curvature, (), direction, 0, 0.0)

    d = direction / scale
    np.testing.assert_allclose(valley(0.25, 0.0).extra_covariance(scale), 3.0 * np.outer(d, d))
    np.testing.assert_allclose(valley(4.0, 0.0).extra_covariance(scale), 0.0)
    np.testing.assert_allclose(valley(4.0, 0.5).extra_covariance(scale), 0.25 * np.outer(d, d))


def _ball(eta: float, z: float = 0.0, radius: float = 1.3) -> rtfit.Scene:
    # the calibration photo's scene at 100×76 (a faster test)
    return ball_scene("photo.cfg", (100, 76), values={
        "glass.eta": eta, "sphere0.center": (-0.2, -0.1, z), "sphere0.radius": radius})


@pytest.fixture(scope="module")
def photo() -> np.ndarray:
    clean = rtfit.render(_ball(ETA), spp=256, fresnel="exact", seed=9)
    return make_photo_target(clean, exposure=0.8, noise=0.01, seed=4)


def _fit(scene: rtfit.Scene, target: np.ndarray, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return rtfit.fit(scene, target, PARAMS, exposure="free", fresnel="exact",
                         throw=False, **kw)


@pytest.mark.slow
def test_the_search_settles_the_valley_whichever_distance_the_scene_file_gives(photo):
    """From the exact file and from one with the ball 2 % of its radius nearer. Without
    the search, where the polish stops along the valley depends on the start and on the
    model's patterns by several of its error bars (the wrong-scene table); with it,
    both fits agree within their error bars and contain the truth."""
    steps: list = []
    exact = _fit(_ball(1.5), photo)
    nearer = _fit(_ball(1.5, z=0.026), photo, progress=steps.append)
    # the valley's point is linearised with the polish end's differences (the search moved
    # along the valley, a small part of a step): after its last profile point, the fit
    # renders that point's two patterns and no Jacobian (20 more renders without)
    last = [s for s in steps if s.stage == "valley"][-1]
    assert nearer.renders - last.renders == 2
    for r in (exact, nearer):
        # a polish that ran out of steps keeps that status after the search (the
        # calibration benchmark: 1 of 32 such fits)
        assert r.converged or r.status == "max_steps", r.message
        v = r.valley
        assert v is not None and len(v["profile"]) >= 5 and v["renders"] >= 5 * 16
        # a profile of sampled losses: its vertex scatters, by a finite amount
        assert v["curvature"] > 0 and 0 < v["sigma_t"] < math.inf
        assert "a valley search" in r.message
        assert any("a valley search settled it" in w for w in r.warnings)
        # the error bars hold. Bound: 4 standard errors. The calibration benchmark puts
        # 12 of 12 such fits within 2 (200 × 150); on this one small target fits with
        # seeds 0–3 end 0–2.5 standard errors low (its noise pulls them all by about
        # one), and another machine's float rounding moves the staircase the search reads
        assert abs(r["glass.eta"] - ETA) < 4 * r.stderr["glass.eta"]
        assert abs(r["sphere0.radius"] - 1.3) < 4 * r.stderr["sphere0.radius"]
        # …and are not wide open: a few 1e-4 in η (the Jacobian alone gives ~1e-4 here)
        assert r.stderr["glass.eta"] < 2e-3
    # the two starts end within their error bars of each other (the target's noise is
    # common to both; this is the model's and the search's own error)
    se = math.hypot(exact.stderr["glass.eta"], nearer.stderr["glass.eta"])
    assert abs(exact["glass.eta"] - nearer["glass.eta"]) < 2 * se
    # what the search moved is what the estimates say it moved: along the valley, η with
    # the radius (both make the checker seen through the ball larger)
    m = nearer.valley["moved"]
    assert np.sign(m["glass.eta"]) == np.sign(m["sphere0.radius"]) != 0


def test_an_ad_fit_settles_the_valley_too(photo):
    """An AD fit from the file with the ball 2 % of its radius nearer. The AD Jacobian's
    edge terms are a few percent off, and along the valley (η, distance, radius: the
    image barely changes) such an error moves where the solver stops by many standard
    errors: without the search this fit ended far outside its error bars in η and the
    radius, converged."""
    r = _fit(_ball(1.5, z=0.026), photo, jacobian="ad")
    assert r.converged, r.message
    assert r.valley is not None and len(r.valley["profile"]) >= 5
    # Bound: 3 standard errors, as the calibrated bars' elsewhere in the suite; the
    # search's vertex scatters with the judge's staircase, which another machine's float
    # rounding moves (seeds 0 and 1 of this fit end 0.8 and 2.5 low)
    assert abs(r["glass.eta"] - ETA) < 3 * r.stderr["glass.eta"]
    assert abs(r["sphere0.radius"] - 1.3) < 3 * r.stderr["sphere0.radius"]


def test_the_search_renders_only_what_its_points_change(photo, monkeypatch):
    """After its first point the search renders the pixels the polish's differences
    changed (and their neighbours): the fit is the one whole renders give, bit for bit."""
    from rtfit.fitting._model import RenderModel

    regions = []
    with_region = RenderModel.with_region

    def spy(model, region):
        regions.append(region.pixels.size / (model.size[0] * model.size[1]))
        return with_region(model, region)

    monkeypatch.setattr(RenderModel, "with_region", spy)
    part = _fit(_ball(1.5), photo, valley_patterns=4)
    monkeypatch.setattr(RenderModel, "with_region", lambda model, region: model)
    whole = _fit(_ball(1.5), photo, valley_patterns=4)
    assert part.valley is not None and len(regions) == 2 and max(regions) < 0.5
    assert (part.estimates, part.stderr, part.renders) == (whole.estimates, whole.stderr,
                                                          whole.renders)


def test_valley_patterns_must_be_a_small_non_negative_integer(photo):
    for value in (-1, 65, True, 2.0):
        with pytest.raises(ParameterError, match="valley_patterns must be"):
            _fit(_ball(1.5), photo, valley_patterns=value)


def test_no_search_without_a_valley_or_when_switched_off(photo, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        eta_only = rtfit.fit(_ball(1.5), photo, ["glass.eta"], exposure="free",
                             fresnel="exact", throw=False)
    assert eta_only.valley is None and "valley search" not in eta_only.message
    target = tmp_path / "photo.exr"
    rtfit.write_image(target, photo)
    cfg = tmp_path / "ball.cfg"
    cfg.write_text(rtfit.dump_cfg(_ball(1.5)))
    out = tmp_path / "fit.json"
    code = main(["fit", str(cfg), "--target", str(target), "--param", "glass.eta",
                 "--param", "sphere0.center", "--param", "sphere0.radius", "--exposure",
                 "free", "--fresnel", "exact", "--valley-patterns", "0", "--quiet",
                 "--json", str(out)])
    data = json.loads(out.read_text())
    assert code == 0 and data["valley"] is None
    assert data["settings"]["valley_patterns"] == 0
