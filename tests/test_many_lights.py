"""Many lights: the ``course_lights`` table, lights split over lanes, and the scale it reaches."""

from __future__ import annotations

import dataclasses
import pathlib
import random

import numpy as np
import pytest

import rtfit
from rtfit import scene as sc
from rtfit.rendering import Renderer

SIZE = (24, 18)


@pytest.fixture(scope="module")
def integrator():
    from rtfit import _mitsuba

    _mitsuba.mitsuba()
    from rtfit.integrator import limits

    return limits


def _refract_with(lights: list[sc.Light]) -> sc.Scene:
    scene = rtfit.load_cfg(pathlib.Path("scenes/refract.cfg"))
    return dataclasses.replace(scene, lights=tuple(lights))


def _random_lights(n: int, copies: int = 1, seed: int = 0) -> list[sc.Light]:
    """``n`` point lights (one directional among them), each repeated ``copies`` times
    with 1/copies of its intensity."""
    rng = random.Random(seed)
    out: list[sc.Light] = []
    for i in range(n):
        il = (0.3 * rng.random() / copies, 0.3 * rng.random() / copies, 0.2 / copies)
        if i == 0:
            light: sc.Light = sc.DirectionalLight(name="d", direction=(0.4, -0.8, -0.45),
                                                  intensity=il)
        else:
            light = sc.PointLight(name="p", position=(rng.uniform(-9, 9), rng.uniform(3, 9),
                                                      rng.uniform(-9, 9)), intensity=il,
                                  falloff="inverse_square" if i % 3 == 0 else "none")
        out += [dataclasses.replace(light, name=f"l{i}_{c}") for c in range(copies)]
    return out


@pytest.mark.parametrize("kinds", ["mixed", "points", "points 1/r2"])
def test_lights_split_over_lanes_render_as_one_lane_renders(monkeypatch, integrator, kinds):
    from rtfit import rendering

    lights = _random_lights(41)
    if kinds != "mixed":  # the table loop traces only the light types a table holds
        lights = [dataclasses.replace(x, falloff="inverse_square" if "1/r2" in kinds
                                      else "none") for x in lights[1:]]
    scene = _refract_with(lights)
    one_lane = Renderer(scene, size=SIZE, spp=4).render()
    monkeypatch.setattr(rendering, "LIGHT_TABLE_MIN", 8)
    monkeypatch.setattr(integrator, "LIGHTS_PER_LANE", 5)  # 41 lights on 9 lanes per sample
    renderer = Renderer(scene, size=SIZE, spp=4)
    split = renderer.render()
    # The same terms summed in another order.
    np.testing.assert_allclose(split, one_lane, rtol=1e-5, atol=1e-6)
    stats = renderer.stats
    assert stats.rays < 40 * SIZE[0] * SIZE[1] * 4  # rays are counted once, not per lane


def test_a_hundred_thousand_lights_render_as_the_few_they_repeat(integrator):
    """100 000 lights (25 lights, each split into 4 000 of a 4 000th of its intensity) on
    the light-table path, split over 25 lanes per pixel, against the 25 lights."""
    few = Renderer(_refract_with(_random_lights(25)), size=SIZE).render()
    many = Renderer(_refract_with(_random_lights(25, copies=4000)), size=SIZE)
    assert many.integrator._kernel(many.mi_scene, 0, 0, 1).light_chunks() == 25
    assert {"lights.position", "lights.intensity"} <= set(many.params.keys())
    image = many.render()
    # 4 000 float32 terms per light in each sum: about 1e-4 relative rounding.
    np.testing.assert_allclose(image, few, rtol=1e-3, atol=1e-5)
    assert many.stats.shadow_rays > 4000 * SIZE[0] * SIZE[1]
