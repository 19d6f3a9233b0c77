"""Scenes beyond the analytic budget: Embree finds the hits, the kernel completes them
from per-shape and per-face tables that follow the shapes' parameters; and scenes that
float32 cannot resolve are reported."""

from __future__ import annotations

import pathlib
import warnings

import numpy as np
import pytest
from helpers import forward_derivatives

import rtfit
from rtfit.rendering import Renderer

SIZE = (96, 72)
TEXT = (pathlib.Path(__file__).resolve().parents[1] / "scenes" / "refract.cfg").read_text(
    encoding="utf-8")
# 70 small balls behind the scene and a row of checkered quads: cost well beyond the budget.
EXTRA = "".join(f"sphere center {(i % 14) - 7} 0.2 {-(i // 14) - 3} radius 0.2 material red\n"
                for i in range(70)) + "".join(
    f"quad corner {2 * i - 6} 0 -9 edge1 1.5 0 0 edge2 0 2 0.3 material floor\n"
    for i in range(6))


@pytest.fixture(scope="module")
def limits():
    from rtfit import _mitsuba

    _mitsuba.mitsuba()
    from rtfit.integrator import limits

    return limits


def _scene(text: str = TEXT + EXTRA) -> rtfit.scene.Scene:
    return rtfit.parse_cfg(text, "embree.cfg")


@pytest.mark.parametrize("spp", [1, 4])
def test_embree_hits_render_what_analytic_hits_render(monkeypatch, limits, spp):
    scene = _scene()
    embree = Renderer(scene, size=SIZE, spp=spp)
    assert not embree.integrator._kernel(embree.mi_scene, 0, 0, spp).t.analytic
    got = embree.render()
    monkeypatch.setattr(limits, "ANALYTIC_BUDGET", 1e18)
    expect = Renderer(scene, size=SIZE, spp=spp).render()
    diff = np.abs(got - expect).max(axis=-1)
    # Embree's sphere and triangle tests round differently from the analytic ones: a ray
    # that grazes a silhouette or a shadow edge may go the other way (a few pixels);
    # elsewhere the hits agree to float32 rounding, ~1e-6 in radiance.
    assert (diff > 1e-3).mean() < 0.005
    assert np.quantile(diff, 0.99) < 1e-4
    # The floor plane (a huge disk in Embree's BVH too) is found analytically.
    floor = got[-SIZE[1] // 8:, :, :]
    assert floor.std() > 0.05  # its checker, not the uniform background


def test_a_shape_changed_through_params_renders_as_a_fresh_load(limits):
    import mitsuba as mi

    scene = _scene()
    r = Renderer(scene, size=SIZE)
    r.render()
    changes = {"sphere0.center": (0.2, 1.3, 2.0), "sphere20.radius": 0.5,
               "quad2.edge1": (1.0, 0.5, 0.0)}
    changed = scene.with_values(changes)
    for key, value in rtfit.translate.mitsuba_values(changed, changes, size=SIZE).items():
        r.params[key] = value
    r.params.update()
    moved = r.render()
    fresh = Renderer(changed, size=SIZE).render()
    assert not np.array_equal(moved, Renderer(scene, size=SIZE).render())
    np.testing.assert_array_equal(moved, fresh)
    assert mi.variant() == "llvm_ad_rgb"


def test_a_scene_float32_cannot_resolve_warns(limits):
    from rtfit.integrator import PrecisionWarning

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Renderer(_scene(), size=(16, 12)).render()  # the course scenes do not warn
    huge = TEXT.replace("plane point 0 0 0 normal 0 1 0 material floor",
                        "sphere center 0 -1e7 0 radius 1e7 material red")
    with pytest.warns(PrecisionWarning, match="float32"):
        Renderer(_scene(huge), size=(16, 12)).render()


def test_a_new_scene_on_reused_ids_renders_its_own_materials(limits):
    # Mitsuba reuses a freed scene's shape ids (and Python may reuse its address): what
    # the integrator knows about a scene's shapes must not carry over to the next one.
    text = ("image 8 6\ncamera eye 0 0 5 lookat 0 0 0 up 0 1 0 fovy 40\nbackground 0 0 0\n"
            "material m emissive radiance {c} {c} {c}\n"
            "sphere center 0 0 0 radius 3 material m\n")
    for c in (0.25, 0.5, 0.75):
        image = Renderer(rtfit.parse_cfg(text.format(c=c), "ids.cfg")).render()
        np.testing.assert_array_equal(image[3, 4], np.float32([c, c, c]))


def test_a_derivative_render_beyond_the_analytic_budget_warns_once_of_missing_edge_terms(
        monkeypatch, limits):
    from rtfit.integrator import EdgeTermsWarning

    scene = _scene()
    small = (32, 24)
    with pytest.warns(EdgeTermsWarning, match="no edge terms") as caught:
        forward_derivatives(Renderer(scene, size=small), [{"glass.eta": 1.0}] * 2)
    assert sum(w.category is EdgeTermsWarning for w in caught) == 1  # once per scene
    monkeypatch.setattr(limits, "ANALYTIC_BUDGET", 1e18)
    with warnings.catch_warnings():
        warnings.simplefilter("error", EdgeTermsWarning)
        forward_derivatives(Renderer(scene, size=small), [{"glass.eta": 1.0}])
