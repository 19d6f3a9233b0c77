"""Physically based "photos" of a glass ball, made with stock Mitsuba alone.

Each layout is a scene file in rtfit's format (what the photographer would write: a point
light, a pinhole camera) and a photo of that scene made with Mitsuba's stock plugins as a
camera would see it:

* the ``path`` integrator with global illumination (``max_depth`` = the file's depth + 1,
  at least 8): light bounces between the surfaces, through the glass and back;
* the point light replaced by a small emissive sphere of the same power (radius
  :data:`LIGHT_RADIUS`, radiance I / (π a²), so its intensity in every direction is the
  point light's I): soft shadow edges, caustics, its reflection in the ball;
* a ``thinlens`` camera (aperture radius :data:`APERTURE`) focused at the ball's centre;
* stock ``dielectric`` glass, ``diffuse`` checkered surfaces;
* a camera pipeline: gain, Gaussian sensor noise (linear), the tone curve
  :func:`tone_curve`, 8-bit sRGB coding, a JPEG file.

rtfit's model of such a photo is the course's (local illumination, a full shadow behind
glass, a pinhole): the fit sees every difference above as model error.
"""

from __future__ import annotations

import math
import pathlib
from typing import Any

import numpy as np

#: The layouts: a ball floating over a checker floor; a smaller ball on a checkered table
#: before a wall, a dark floor below (the wall and the table light each other).
LAYOUTS = {
    "floor": """
image 320 240
camera eye 0 2.2 7 lookat 0 1 0 up 0 1 0 fovy 36
background 0 0 0
max_depth 12
light point position 6 7 1 intensity 110 110 110 falloff inverse_square
material floor diffuse kd 0.8 0.78 0.72 kd2 0.1 0.12 0.3 check_size 0.5
material glass specular_refraction eta 1.5
plane point 0 0 0 normal 0 1 0 material floor
sphere center 0 1.25 0 radius 1 material glass
""",
    "table": """
image 320 240
camera eye 0 1.3 3 lookat 0.25 0.45 0.05 up 0 1 0 fovy 30
background 0 0 0
max_depth 12
light point position -4 6 3 intensity 70 70 70 falloff inverse_square
material top diffuse kd 0.75 0.7 0.6 kd2 0.35 0.08 0.06 check_size 0.25
material wall diffuse kd 0.6 0.62 0.65
material ground diffuse kd 0.2 0.2 0.2
material glass specular_refraction eta 1.5
quad corner -3 0 2.5 edge1 6 0 0 edge2 0 0 -5 material top
plane point 0 0 -2.5 normal 0 0 1 material wall
plane point 0 -0.8 0 normal 0 1 0 material ground
sphere center 0.3 0.5 0.1 radius 0.5 material glass
""",
}
LIGHT_RADIUS = 0.15
APERTURE = 0.02
#: The tone curve's shoulder: y = (1 + 1/K) x / (1 + x/K), y(0) = 0, y(1) = 1.
SHOULDER = 4.0


def scene(layout: str, eta: float, size: tuple[int, int] | None = None) -> Any:
    """The layout's scene file (rtfit's description) with the glass's η."""
    import rtfit
    from rtfit.benchmarks import _measure

    s = rtfit.parse_cfg(LAYOUTS[layout]).with_values({"glass.eta": eta})
    return s if size is None else _measure.resized(s, *size)


def description(scene: Any, spp: int) -> dict:
    """The stock-Mitsuba description of the photo (area light, thin lens, GI)."""
    from rtfit import translate

    d = translate.stock_description(scene, spp=spp,
                                    mitsuba_max_depth=max(8, scene.max_depth + 1))
    sensor = d[translate.SENSOR_ID]
    ball = np.array(scene.owner("sphere0").center)
    sensor["type"] = "thinlens"
    sensor["aperture_radius"] = APERTURE
    sensor["focus_distance"] = float(np.linalg.norm(ball - np.array(scene.camera.eye)))
    for light in scene.lights:
        del d[light.name]
        power = np.array(translate.stock_point_intensity(scene, light))
        d[light.name] = {"type": "sphere", "center": list(light.position),
                         "radius": LIGHT_RADIUS, "emitter": {
                             "type": "area", "radiance": {
                                 "type": "rgb",
                                 "value": list(power / (math.pi * LIGHT_RADIUS ** 2))}}}
    return d


def render(scene: Any, spp: int, seed: int) -> np.ndarray:
    """The photo's linear radiance, rendered by stock Mitsuba (float32, H × W × 3)."""
    from rtfit import _mitsuba, translate

    mi = _mitsuba.mitsuba()
    loaded = mi.load_dict(translate.instantiate(description(scene, spp)))
    return np.asarray(mi.render(loaded, spp=spp, seed=seed), dtype=np.float32)


def tone_curve(x: np.ndarray) -> np.ndarray:
    """A smooth camera shoulder, y = (1 + 1/K)·x / (1 + x/K) for x ≥ 0 (K = SHOULDER):
    y(1) = 1, its slope (1 + 1/K) at black falling to K/(K + 1) at white."""
    x = np.maximum(np.asarray(x, dtype=np.float64), 0.0)
    return (1 + 1 / SHOULDER) * x / (1 + x / SHOULDER)


def camera_image(linear: np.ndarray, exposure: float, noise: float, seed: int) -> np.ndarray:
    """What the camera writes, as linear values of its 8-bit sRGB codes: gain, noise, the
    tone curve, then 8-bit sRGB quantisation."""
    from rtfit.fitting import make_photo_target

    rng = np.random.default_rng(seed)
    sensor = exposure * np.asarray(linear, dtype=np.float64)
    sensor = sensor + rng.normal(0.0, noise, sensor.shape)
    return make_photo_target(tone_curve(sensor), exposure=1.0, noise=0.0, seed=0)


def rough(scene: Any, index: int) -> Any:
    """The scene file measured to ~1 % of the ball's radius: its centre moved by 1 % of
    the radius (a direction that changes with ``index``), its radius 1 % off."""
    s = scene.owner("sphere0")
    signs = np.array([1 if index & 1 else -1, 1 if index & 2 else -1, 1 if index & 4 else -1])
    move = 0.01 * s.radius * signs / math.sqrt(3)
    return scene.with_values({"sphere0.center": tuple(np.array(s.center) + move),
                              "sphere0.radius": s.radius * (1.01 if index % 2 else 0.99),
                              "glass.eta": 1.5})


def write(path: pathlib.Path, image: np.ndarray) -> pathlib.Path:
    """``image`` (linear values) as an 8-bit sRGB JPEG, on disk at once.

    ``rtfit bench`` runs a benchmark inside one output group (:func:`rtfit._atomic.outputs`),
    which holds every file back until the benchmark ends; a scratch photo has to exist
    now, so it is written from another thread (groups belong to their thread).
    """
    import concurrent.futures

    import rtfit

    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        pool.submit(rtfit.write_image, path, image, transfer="srgb").result()
    return path
