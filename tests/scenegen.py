"""Seeded random scenes for tests (import as ``scenegen``; pytest puts tests/ on sys.path).

``random_scene(seed)`` builds a small :class:`rtfit.scene.Scene` with every kind
of object (spheres, quads, triangles and a floor plane), every material type
(checkers on planes and quads, emissive surfaces, glass with η in [1.05, 2.5],
mirrors, diffuse and Blinn-Phong), point lights with both falloffs and
directional lights, and a max_depth in 0..8. The same seed gives the same scene.

Example:
    >>> from scenegen import random_scene
    >>> scene = random_scene(3)
    >>> (scene.image.width, scene.image.height)
    (64, 48)
"""

from __future__ import annotations

import math
import random

from rtfit.scene import (
    BlinnPhong,
    Camera,
    Diffuse,
    DirectionalLight,
    Emissive,
    Image,
    Material,
    Object,
    PerfectSpecular,
    Plane,
    PointLight,
    Quad,
    Scene,
    SpecularRefraction,
    Sphere,
    Triangle,
)

__all__ = ["random_scene", "ETA_RANGE"]

ETA_RANGE = (1.05, 2.5)


def _rgb(rng: random.Random, low: float = 0.0, high: float = 1.0) -> tuple[float, float, float]:
    return (rng.uniform(low, high), rng.uniform(low, high), rng.uniform(low, high))


def _unit(v: tuple[float, float, float]) -> tuple[float, float, float]:
    n = math.sqrt(sum(c * c for c in v))
    return (v[0] / n, v[1] / n, v[2] / n)


def _vec(rng: random.Random, lo: tuple[float, ...], hi: tuple[float, ...]) -> tuple[float, ...]:
    return tuple(rng.uniform(a, b) for a, b in zip(lo, hi, strict=True))


def _flat_material(rng: random.Random, name: str, checker: bool) -> Material:
    """A diffuse, Blinn-Phong or emissive material, optionally checkered."""
    kind = rng.choices(("diffuse", "blinn_phong", "emissive"),
                       weights=(3, 2, 1 if checker else 0))[0]
    chk = (_rgb(rng, 0.05, 0.9), rng.uniform(0.3, 1.2)) if checker else (None, None)
    if kind == "emissive":
        return Emissive(name, _rgb(rng, 0.2, 1.5), *chk)
    ka = _rgb(rng, 0.0, 0.6) if rng.random() < 0.4 else None
    if kind == "diffuse":
        return Diffuse(name, _rgb(rng, 0.1, 0.9), ka, *chk)
    return BlinnPhong(name, _rgb(rng, 0.1, 0.8), _rgb(rng, 0.1, 0.7), rng.uniform(2.0, 120.0),
                      ka, *chk)


def _any_material(rng: random.Random, name: str) -> Material:
    """Any material type without a checker (spheres and triangles cannot have one)."""
    kind = rng.choices(
        ("diffuse", "blinn_phong", "perfect_specular", "specular_refraction", "emissive"),
        weights=(3, 2, 2, 3, 1),
    )[0]
    if kind == "perfect_specular":
        return PerfectSpecular(name, _rgb(rng, 0.3, 1.0))
    if kind == "specular_refraction":
        return SpecularRefraction(name, rng.uniform(*ETA_RANGE))
    if kind == "emissive":
        return Emissive(name, _rgb(rng, 0.2, 1.5))
    return _flat_material(rng, name, checker=False)


def random_scene(seed: int, *, width: int = 64, height: int = 48,
                 max_depth: int | None = None) -> Scene:
    """A seeded random scene (see the module docstring).

    Args:
        seed: the random seed; equal seeds give equal scenes.
        width: image width in pixels.
        height: image height in pixels.
        max_depth: recursion limit; None draws one from 0..8.

    Returns:
        The scene.
    """
    rng = random.Random(seed)
    materials: list[Material] = []
    objects: list[Object] = []

    def material(m: Material) -> str:
        materials.append(m)
        return m.name

    # A floor (a checker on most scenes), sometimes slightly tilted.
    floor_normal = _unit((rng.uniform(-0.15, 0.15), 1.0, rng.uniform(-0.15, 0.15)))
    if rng.random() < 0.2:
        floor_mat = PerfectSpecular("floor", _rgb(rng, 0.3, 0.9))
    else:
        floor_mat = _flat_material(rng, "floor", checker=rng.random() < 0.8)
    objects.append(Plane((0.0, rng.uniform(-0.3, 0.0), 0.0), floor_normal, material(floor_mat)))

    # Spheres of any material.
    for i in range(rng.randint(2, 4)):
        r = rng.uniform(0.35, 1.0)
        c = _vec(rng, (-2.5, r, -2.5), (2.5, r + 1.2, 1.5))
        objects.append(Sphere(c, r, material(_any_material(rng, f"s{i}"))))

    # Quads (checkers allowed) and triangles (no checkers).
    for i in range(rng.randint(1, 2)):
        corner = _vec(rng, (-3.0, 0.0, -3.5), (1.5, 1.5, -1.0))
        e1 = _vec(rng, (0.8, -0.3, -0.5), (2.5, 0.3, 0.5))
        e2 = _vec(rng, (-0.4, 0.8, -0.6), (0.4, 2.2, 0.6))
        if rng.random() < 0.5:
            m = _flat_material(rng, f"q{i}", checker=True)
        else:
            m = _any_material(rng, f"q{i}")
        objects.append(Quad(corner, e1, e2, material(m)))
    for i in range(rng.randint(1, 2)):
        v0 = _vec(rng, (-3.0, 0.0, -2.5), (2.0, 1.5, 1.5))
        v1 = tuple(a + b for a, b in zip(v0, _vec(rng, (0.5, -0.5, -0.8), (1.8, 0.5, 0.8)),
                                         strict=True))
        v2 = tuple(a + b for a, b in zip(v0, _vec(rng, (-0.5, 0.7, -0.8), (0.8, 1.8, 0.8)),
                                         strict=True))
        objects.append(Triangle(v0, v1, v2, material(_any_material(rng, f"t{i}"))))

    # Lights: at least one; point lights with both falloffs, directional lights.
    lights: list[PointLight | DirectionalLight] = []
    for _ in range(rng.randint(1, 3)):
        if rng.random() < 0.65:
            pos = _vec(rng, (-5.0, 3.0, -2.0), (5.0, 8.0, 6.0))
            if rng.random() < 0.5:
                lights.append(PointLight(pos, _rgb(rng, 0.2, 0.8)))
            else:
                d2 = sum(c * c for c in pos)
                lights.append(PointLight(pos, _rgb(rng, 0.2 * d2, 0.8 * d2), "inverse_square"))
        else:
            d = _unit(_vec(rng, (-1.0, -1.0, -1.0), (1.0, -0.3, 1.0)))
            lights.append(DirectionalLight(d, _rgb(rng, 0.1, 0.6)))

    eye = (rng.uniform(-1.5, 1.5), rng.uniform(1.2, 3.0), rng.uniform(6.0, 8.0))
    lookat = (rng.uniform(-0.5, 0.5), rng.uniform(0.4, 1.2), rng.uniform(-1.0, 0.0))
    return Scene(
        image=Image(width, height),
        camera=Camera(eye, lookat, (0.0, 1.0, 0.0), rng.uniform(35.0, 60.0)),
        background=_rgb(rng, 0.0, 0.6),
        ambient=_rgb(rng, 0.0, 0.2),
        max_depth=rng.randint(0, 8) if max_depth is None else max_depth,
        lights=tuple(lights),
        materials=tuple(materials),
        objects=tuple(objects),
    )
