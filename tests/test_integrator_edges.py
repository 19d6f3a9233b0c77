"""The prototype silhouette term (rtfit.integrator.edges) against central differences of
converged course renders, on an emissive ball before an emissive checker and the
background: plain AD sees none of that derivative, the silhouette term all of it."""

from __future__ import annotations

import numpy as np
import pytest

import rtfit
from rtfit.benchmarks import edges as bench
from rtfit.integrator import edges

SIZE = (60, 45)
FD_SPP = 512
SEEDS = (11, 12)


@pytest.fixture(scope="module")
def lamp():
    return bench._scene("lamp", SIZE)


def _fd(scene, name, size=SIZE, seeds=SEEDS, step_scale=1.0):
    probe = bench.Probe(scene, name, size, 16)
    probe.step *= step_scale
    return probe, [probe.fd(FD_SPP, s) for s in seeds]


def test_radius_silhouette_term_matches_differences_where_ad_sees_nothing(lamp):
    probe, fds = _fd(lamp, "sphere0.radius")
    forward, reverse = probe.ad(5)
    assert not forward.any() and reverse == 0  # uniform radiance on both sides: AD sees 0
    term = edges.silhouette_derivative(lamp, "sphere0", "radius", size=SIZE)
    fd_sum = np.mean([f.sum() for f in fds])
    # The differences of 512-spp renders with a half-pixel step: the two seeds' sums agree
    # to ~1 % here (measured 1.1 %); the target is 5 %.
    assert abs(fds[0].sum() - fds[1].sum()) < 0.03 * abs(fd_sum)
    assert term.sum() == pytest.approx(fd_sum, rel=0.05)
    assert abs(fd_sum) > 100  # the silhouette's motion is the image's whole change
    # Pixel by pixel: as close to one seed's differences as the other seed's are, up to the
    # 0.9 the target allows (both sides cross the same pixels; noise is in the differences).
    assert bench.correlation(term, fds[0]) >= 0.9 * bench.correlation(fds[0], fds[1])


def test_translation_silhouette_term_integrates_to_the_differences():
    # A translation's image sum is the small difference of what the ball gains on one side
    # and loses on the other: at a half-pixel step one seed's sum is uncertain by ~20 % of
    # it. Over a step of two pixels (4× the fit's) at 100×75 by ~3 % (measured), ~1.2 % for
    # the mean of 6 seeds; that central difference is the mean of the derivative over
    # [θ − H, θ + H], so the silhouette term integrated over θ (trapezoids, 65 points; it
    # jumps where the silhouette passes the checker's corners, < 1 % of quadrature error
    # against 257 points) must give it to 5 %.
    size = (100, 75)
    lamp = bench._scene("lamp", size)
    probe, fds = _fd(lamp, "sphere0.center:x", size, range(30, 36), step_scale=4.0)
    fd_sum = np.mean([f.sum() for f in fds])
    x0, h = probe.theta, probe.step
    thetas = x0 + h * np.linspace(-1, 1, 65)
    centre = tuple(lamp.owner("sphere0").center)
    sums = [edges.silhouette_derivative(lamp.with_values({"sphere0.center": (t, *centre[1:])}),
                                        "sphere0", "center", 0, size).sum() for t in thetas]
    assert np.trapezoid(sums, x=thetas) / (2 * h) == pytest.approx(fd_sum, rel=0.05)
    assert abs(fd_sum) > 50


def test_translation_silhouette_term_correlates_pixel_by_pixel(lamp):
    probe, fds = _fd(lamp, "sphere0.center:x")
    forward, _ = probe.ad(5)
    assert not forward.any()
    term = edges.silhouette_derivative(lamp, "sphere0", "center", 0, SIZE)
    assert bench.correlation(term, fds[0]) >= 0.9 * bench.correlation(fds[0], fds[1])


def test_what_the_prototype_cannot_evaluate_is_refused():
    glass = rtfit.parse_cfg(bench.LAMP_CFG.format(w=40, h=30).replace(
        "material lamp emissive radiance 2 1.6 1.2", "material lamp specular_refraction eta 1.5"))
    with pytest.raises(edges.Unsupported, match="emissive surfaces only"):
        edges.silhouette_derivative(glass, "sphere0", "radius")
    lamp = rtfit.parse_cfg(bench.LAMP_CFG.format(w=40, h=30))
    with pytest.raises(edges.Unsupported, match="radius or one component"):
        edges.silhouette_derivative(lamp, "sphere0", "center")
    with pytest.raises(edges.Unsupported, match="not a sphere"):
        edges.silhouette_derivative(lamp, "quad0", "radius")
    # The silhouette crosses a ring of pixels around the ball's image, about 2πR_px of them.
    mask = edges.silhouette_pixels(lamp, "sphere0")
    assert 20 < mask.sum() < 80
