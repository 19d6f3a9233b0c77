"""Tests of ``course_schlick_dielectric``, the Schlick dielectric for stock Mitsuba integrators."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import exact_fresnel, r0, schlick_by_side

from rtfit import _mitsuba, schlick_bsdf

ETAS = (1.33, 1.5, 2.42)
# Tolerances of float32 BSDF evaluation (u = 6e-8), with margin for other CPUs:
# a Fresnel weight or a pdf: (1 − c)⁵ and a square root of float32 inputs, ~30 u
FLOAT32_FRESNEL = 2e-6
# a float32 value or direction formed in a few operations: ~16 u
FEW_ROUNDINGS = 1e-6
# the length of a refracted float32 direction (a square root of 1 − sin²/n²)
UNIT_LENGTH = 1e-5
# a float32 property read back (η = 1.33 stored as float32: one rounding)
STORED = 1e-7


@pytest.fixture(scope="module")
def mi():
    mi = _mitsuba.mitsuba()
    schlick_bsdf.register()
    return mi


def _interactions(mi, wi: np.ndarray):
    import drjit as dr

    si = dr.zeros(mi.SurfaceInteraction3f, len(wi))
    si.wi = mi.Vector3f(*(mi.Float(wi[:, k].astype(np.float32)) for k in range(3)))
    return si


def _directions(n: int = 257) -> np.ndarray:
    """Unit directions from straight outside (θ=0) through grazing to straight inside (θ=π)."""
    theta = np.linspace(0.0, np.pi, n)
    theta = theta[np.abs(np.cos(theta)) > 1e-3]  # grazing lanes are ill-conditioned in float32
    return np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], axis=1)


@pytest.mark.parametrize("eta", ETAS)
def test_fresnel_term_is_the_handout_schlick(mi, eta):
    wi = _directions()
    f, cos_t, eta_it, eta_ti = schlick_bsdf.schlick_fresnel(mi.Float(wi[:, 2]), mi.Float(eta))
    np.testing.assert_allclose(np.array(f), schlick_by_side(wi[:, 2], eta), atol=FLOAT32_FRESNEL)
    n = np.where(wi[:, 2] >= 0, eta, 1 / eta)
    np.testing.assert_allclose(np.array(eta_it), n, rtol=FEW_ROUNDINGS)
    np.testing.assert_allclose(np.array(eta_ti) * n, 1.0, rtol=FEW_ROUNDINGS)
    # Snell: sin θt = sin θi / n, and the refracted cosine has the opposite sign.
    refr = np.array(f) < 1
    cos_t_snell = np.sqrt(np.maximum(0, 1 - (wi[:, 0] / n) ** 2))
    np.testing.assert_allclose(np.abs(np.array(cos_t))[refr], cos_t_snell[refr],
                               atol=FLOAT32_FRESNEL)
    assert np.all(np.sign(np.array(cos_t)[refr]) == -np.sign(wi[refr, 2]))


@pytest.mark.parametrize("eta", ETAS)
def test_sample_picks_reflection_below_F_and_transmission_above(mi, eta):
    wi = _directions()
    bsdf = mi.load_dict({"type": schlick_bsdf.PLUGIN_NAME, "eta": eta})
    ctx = mi.BSDFContext()
    si = _interactions(mi, wi)
    f = schlick_by_side(wi[:, 2], eta)
    n = np.where(wi[:, 2] >= 0, eta, 1 / eta)

    below = mi.Float((f * (1 - 1e-4)).astype(np.float32))
    bs, w = bsdf.sample(ctx, si, below, mi.Point2f(0.5, 0.5), True)
    wo = np.array(bs.wo).T
    np.testing.assert_allclose(wo, wi * [-1, -1, 1], atol=FEW_ROUNDINGS)  # mirror direction
    np.testing.assert_allclose(np.array(bs.pdf), f, atol=FLOAT32_FRESNEL)
    np.testing.assert_allclose(np.array(bs.eta), 1.0)
    assert np.all(np.array(bs.sampled_type) == int(mi.BSDFFlags.DeltaReflection))
    np.testing.assert_allclose(np.broadcast_to(np.array(w), (3, len(wi))), 1.0)

    refr = f < 1 - 1e-4
    above = mi.Float(np.minimum(f + (1 - f) * 1e-3, 1.0).astype(np.float32))
    bs, w = bsdf.sample(ctx, si, above, mi.Point2f(0.5, 0.5), True)
    wo = np.array(bs.wo).T[refr]
    assert np.all(np.array(bs.sampled_type)[refr] == int(mi.BSDFFlags.DeltaTransmission))
    np.testing.assert_allclose(np.array(bs.pdf)[refr], 1 - f[refr], atol=FLOAT32_FRESNEL)
    np.testing.assert_allclose(np.array(bs.eta)[refr], n[refr], rtol=FEW_ROUNDINGS)
    np.testing.assert_allclose(np.linalg.norm(wo, axis=1), 1.0, atol=UNIT_LENGTH)
    assert np.all(np.sign(wo[:, 2]) == -np.sign(wi[refr, 2]))  # crosses the surface
    np.testing.assert_allclose(wo[:, 0] * -n[refr], wi[refr, 0],
                               atol=FLOAT32_FRESNEL)  # Snell, in plane
    # The course rule: no η² factor on transmitted radiance.
    np.testing.assert_allclose(np.broadcast_to(np.array(w), (3, len(wi)))[:, refr], 1.0)
    # Beyond the critical angle (leaving a dense medium) every sample reflects.
    tir = ~refr
    assert tir.any() and np.all(np.array(bs.sampled_type)[tir] == int(mi.BSDFFlags.DeltaReflection))


def test_delta_lobes_have_no_eval_or_pdf(mi):
    bsdf = mi.load_dict({"type": schlick_bsdf.PLUGIN_NAME, "eta": 1.5})
    si = _interactions(mi, np.array([[0.0, 0.6, 0.8]]))
    wo = mi.Vector3f(0.0, -0.6, 0.8)
    ctx = mi.BSDFContext()
    assert np.all(np.array(bsdf.eval(ctx, si, wo, True)) == 0)
    assert np.all(np.array(bsdf.pdf(ctx, si, wo, True)) == 0)
    flags = bsdf.flags()
    assert flags & int(mi.BSDFFlags.DeltaReflection) and flags & int(mi.BSDFFlags.DeltaTransmission)
    assert bsdf.component_count() == 2


def test_ior_interface_matches_stock_dielectric(mi):
    def eta_of(d):
        return float(mi.traverse(mi.load_dict(d))["eta"][0])

    name = schlick_bsdf.PLUGIN_NAME
    assert eta_of({"type": name, "eta": 1.33}) == pytest.approx(1.33, rel=STORED)
    assert eta_of({"type": name, "eta": 2}) == 2.0
    for d in ({"int_ior": 1.7, "ext_ior": 1.2}, {"int_ior": "diamond", "ext_ior": "water"},
              {"int_ior": "BK7"}, {}):
        stock = mi.traverse(mi.load_dict({"type": "dielectric", **d}))["eta"]
        assert eta_of({"type": name, **d}) == pytest.approx(float(stock), rel=FEW_ROUNDINGS), d


@pytest.mark.parametrize("props, message", [
    ({"eta": 1.5, "int_ior": 1.5}, "either eta or int_ior"),
    ({"int_ior": "unobtainium"}, "unknown int_ior"),
    ({"int_ior": -1.5}, "must be positive"),
    ({"eta": 0.0}, "positive finite"),
])
def test_bad_properties_are_reported(mi, props, message):
    with pytest.raises(RuntimeError, match=message):
        mi.load_dict({"type": schlick_bsdf.PLUGIN_NAME, **props})


def _scene(mi, bsdf: dict, *, max_depth: int, sensor: dict) -> object:
    return mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": max_depth, "rr_depth": max_depth + 1},
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
        "ball": {"type": "sphere", "radius": 1.0, "bsdf": bsdf},
        "sensor": sensor,
    })


def test_path_tracer_sees_schlick_reflectance_of_a_ball(mi):
    """Orthographic view of a unit glass ball in a white sky, max_depth 2 (one bounce).

    A camera ray that hits the ball reflects into the sky (value 1) with
    probability F(c) and is absorbed otherwise, so each pixel's expectation is
    F integrated over its footprint: Schlick's, not the exact Fresnel term.
    """
    w, spp = 64, 256
    sensor = {"type": "orthographic",
              "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, -5], target=[0, 0, 0],
                                                         up=[0, 1, 0]),
              "film": {"type": "hdrfilm", "width": w, "height": w, "rfilter": {"type": "box"}},
              "sampler": {"type": "independent", "sample_count": spp}}
    scene = _scene(mi, {"type": schlick_bsdf.PLUGIN_NAME, "eta": 1.5}, max_depth=2, sensor=sensor)
    img = np.array(mi.render(scene, seed=3))[..., 0].astype(np.float64)

    sub = 8  # analytic pixel integral on a sub x sub grid
    u = (np.arange(w * sub) + 0.5) / (w * sub) * 2 - 1
    x, y = np.meshgrid(u, u)
    r2 = x * x + y * y
    c = np.sqrt(np.clip(1 - r2, 0, 1))

    def expected(fresnel):
        v = np.where(r2 < 1, fresnel(c), 1.0)
        return v.reshape(w, sub, w, sub).mean(axis=(1, 3))

    m = expected(lambda c: schlick_by_side(c, 1.5))
    se = np.sqrt(np.maximum(m * (1 - m), 1e-12) / spp)
    z = (img - m) / se
    ball = m < 0.999
    assert np.mean(np.abs(z[ball]) > 4) < 0.002
    assert abs(np.mean(img[ball] - m[ball])) < 4 * np.sqrt(np.sum(se[ball] ** 2)) / ball.sum()
    # The exact Fresnel term predicts a measurably different ball.
    m_exact = expected(lambda c: exact_fresnel(1.5, c))
    bias = np.mean(img[ball] - m_exact[ball]) / (np.sqrt(np.sum(se[ball] ** 2)) / ball.sum())
    assert abs(bias) > 8


@pytest.mark.parametrize("eta", (1.5, 2.42))
def test_no_eta_squared_scaling_unlike_stock_dielectric(mi, eta):
    """Camera at the centre of a glass ball in a white sky: every ray meets the glass head-on.

    There Schlick's F equals the exact r0, so the stock dielectric and this
    plugin differ only by the η² radiance factor on the one net exit. With
    max_depth 3 a path escapes after 0 or 1 inner reflection: the plugin's
    expectation is 1 - r0², the stock one η² (1 - r0²).
    """
    sensor = {"type": "perspective", "fov": 60,
              "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 0], target=[0, 0, 1],
                                                         up=[0, 1, 0]),
              "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}},
              "sampler": {"type": "independent", "sample_count": 256}}
    ours = np.array(mi.render(_scene(mi, {"type": schlick_bsdf.PLUGIN_NAME, "eta": eta},
                                     max_depth=3, sensor=sensor), seed=1), dtype=np.float64)
    stock = np.array(mi.render(_scene(mi, {"type": "dielectric", "int_ior": eta, "ext_ior": 1.0},
                                      max_depth=3, sensor=sensor), seed=2), dtype=np.float64)
    p = 1 - r0(eta) ** 2
    se = np.sqrt(p * (1 - p) / ours[..., 0].size / 256)
    assert abs(ours.mean() - p) < 4 * se
    assert abs(stock.mean() - eta**2 * p) < 4 * eta**2 * se
    assert stock.mean() / ours.mean() == pytest.approx(eta**2, rel=8 * se / p)  # 4 SE of each
