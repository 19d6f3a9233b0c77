"""Total internal reflection in ``scenes/tir.cfg``: its glass prism, traced independently.

The prism and camera of the course scene are kept; the rest is replaced by one emissive
wall to the prism's left on a black background, so that a pixel's value is a sum over its
ray tree that a short NumPy tracer (float64, the rendering rules of scenes/README.md,
deterministic branching, Schlick's Fresnel term) computes exactly. For pixels on the
front face the tracer shows g² ≤ 0 where the refracted ray meets the diagonal face, and
the render's pixel equals the traced value, total internal reflection included; rays
through the front face near its right edge meet that face below the critical angle.
"""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
from helpers import schlick

import rtfit
from rtfit import scene as sc

ROOT = pathlib.Path(__file__).resolve().parents[1]
TIR = ROOT / "scenes" / "tir.cfg"
W, H = 64, 48
WALL = (0.2, 0.5, 0.9)
# float32 rendering: each bounce's direction and Fresnel weight carry ~1e-7 relative
# rounding (4e-7 measured over the face), the hit points a scale-aware offset of ~1e-6
# of the scene; over six bounces that stays well below 1e-5 relative on any CPU
RTOL = 1e-5


def wall_scene() -> sc.Scene:
    """tir.cfg's camera, depth and glass prism; a black background and an emissive wall
    to the left that catches the rays leaving the prism's left face (z within ±1.5),
    not those leaving its diagonal face."""
    keep = [ln for ln in TIR.read_text().splitlines()
            if ln.startswith(("camera", "max_depth", "material glass")) or
            (ln.startswith(("quad", "triangle")) and "material glass" in ln)]
    text = "\n".join([f"image {W} {H}", *keep,
                      f"material wall emissive radiance {' '.join(map(str, WALL))}",
                      "quad corner -3 -5 -1.5 edge1 0 10 0 edge2 0 0 3 material wall"])
    return rtfit.parse_cfg(text, "tir-wall.cfg")


def polygons(scene: sc.Scene) -> list[dict]:
    """Each quad or triangle: origin, edges, unit front normal, shape, material."""
    out = []
    for o in scene.objects:
        if isinstance(o, sc.Quad):
            p, e1, e2, shape = o.corner, o.edge1, o.edge2, "quad"
        else:
            p, e1, e2, shape = o.v0, np.subtract(o.v1, o.v0), np.subtract(o.v2, o.v0), "tri"
        p, e1, e2 = (np.array(v, dtype=np.float64) for v in (p, e1, e2))
        n = np.cross(e1, e2)
        out.append({"p": p, "e1": e1, "e2": e2, "n": n / np.linalg.norm(n), "shape": shape,
                    "name": o.name, "material": scene.material(o.material)})
    return out


def hit(polys: list[dict], o: np.ndarray, d: np.ndarray, skip: int | None
        ) -> tuple[int, np.ndarray] | None:
    """The nearest polygon along the ray (not ``skip``, the one it leaves) and the point."""
    best = None
    for i, g in enumerate(polys):
        denom = d @ g["n"]
        if i == skip or denom == 0:
            continue
        t = (g["p"] - o) @ g["n"] / denom
        if t <= 0 or (best is not None and t >= best[0]):
            continue
        q = o + t * d - g["p"]
        area = np.cross(g["e1"], g["e2"]) @ g["n"]
        s = np.cross(q, g["e2"]) @ g["n"] / area
        u = np.cross(g["e1"], q) @ g["n"] / area
        inside = (0 <= s <= 1 and 0 <= u <= 1) if g["shape"] == "quad" else \
            (s >= 0 and u >= 0 and s + u <= 1)
        if inside:
            best = (t, i)
    return None if best is None else (best[1], o + best[0] * d)


def trace(polys: list[dict], o: np.ndarray, d: np.ndarray, k: int, depth: int,
          skip: int | None = None, log: list | None = None) -> np.ndarray:
    """The colour along a ray by the rendering rules (background black); ``log`` gets
    ``(k, polygon name, g²)`` at each glass hit."""
    if k > depth:
        return np.zeros(3)
    found = hit(polys, o, d, skip)
    if found is None:
        return np.zeros(3)
    i, x = found
    m = polys[i]["material"]
    if isinstance(m, sc.Emissive):
        return np.array(m.radiance)
    n = polys[i]["n"]
    eta = m.eta
    if d @ n > 0:
        ratio, n = 1 / eta, -n
    else:
        ratio = eta
    c = -(d @ n)
    g2 = ratio * ratio + c * c - 1
    if log is not None:
        log.append((k, polys[i]["name"], g2))
    r = d + 2 * c * n
    if g2 <= 0:
        return trace(polys, x, r, k + 1, depth, i, log)
    g = np.sqrt(g2)
    t = (d + (c - g) * n) / ratio
    f = float(schlick(ratio, c))
    return f * trace(polys, x, r, k + 1, depth, i, log) + \
        (1 - f) * trace(polys, x, t / np.linalg.norm(t), k + 1, depth, i, log)


def camera_ray(scene: sc.Scene, px: int, py: int) -> tuple[np.ndarray, np.ndarray]:
    """The ray through the centre of pixel (px, py), by the camera rule of scenes/README.md."""
    c = scene.camera
    eye, look, up = (np.array(v, dtype=np.float64) for v in (c.eye, c.lookat, c.up))
    f = (look - eye) / np.linalg.norm(look - eye)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    t = np.tan(np.radians(c.fovy) / 2)
    x, y = px + 0.5, py + 0.5
    d = f + (2 * x / W - 1) * t * (W / H) * r + (1 - 2 * y / H) * t * u
    return eye, d / np.linalg.norm(d)


@pytest.fixture(scope="module")
def setup() -> tuple[sc.Scene, list[dict], np.ndarray]:
    scene = wall_scene()
    return scene, polygons(scene), rtfit.render(scene)


def front_pixels(scene: sc.Scene, polys: list[dict]) -> list[tuple[int, int]]:
    """Pixels whose ray enters the front face at least 0.1 from its edges."""
    front = next(i for i, g in enumerate(polys) if g["name"] == "front")
    out = []
    for py in range(H):
        for px in range(W):
            o, d = camera_ray(scene, px, py)
            found = hit(polys, o, d, None)
            if found and found[0] == front:
                x, y = found[1][0], found[1][1]
                if -0.9 < x < 0.9 and 0.11 < y < 1.71:
                    out.append((px, py))
    return out


def inside(polys: list[dict], o: np.ndarray, d: np.ndarray) -> tuple[str, float]:
    """Where the camera ray, refracted into the front face, meets the glass again: that
    face's name and g² there (g² ≤ 0: total internal reflection)."""
    log: list = []
    front, x = hit(polys, o, d, None)
    n = polys[front]["n"]
    c = -(d @ n)
    t = (d + (c - np.sqrt(1.5**2 + c * c - 1)) * n) / 1.5
    trace(polys, x, t / np.linalg.norm(t), 1, 1, front, log)
    (_, name, g2), = log
    return name, g2


def test_the_front_face_shows_the_wall_by_total_internal_reflection(setup):
    scene, polys, image = setup
    pixels = front_pixels(scene, polys)
    assert len(pixels) > 100 and scene.material("glass").eta == 1.5
    totally = 0
    for px, py in pixels:
        o, d = camera_ray(scene, px, py)
        expected = trace(polys, o, d, 0, scene.max_depth)
        np.testing.assert_allclose(image[py, px], expected, rtol=RTOL, atol=1e-7,
                                   err_msg=f"pixel ({px}, {py})")
        name, g2 = inside(polys, o, d)
        if name == "diagonal" and g2 <= 0:
            totally += 1
            # all but the Fresnel losses at the front and left faces reach the wall
            assert image[py, px, 2] > 0.85 * WALL[2], (px, py, image[py, px])
    assert totally > 0.5 * len(pixels), (totally, len(pixels))


def test_below_the_critical_angle_the_diagonal_face_lets_light_out(setup):
    """The rightmost pixels of the front face meet the diagonal face with g² > 0: part of
    their light leaves through it, so less reaches the wall."""
    scene, polys, image = setup
    partial = []
    for px, py in front_pixels(scene, polys):
        name, g2 = inside(polys, *camera_ray(scene, px, py))
        if name == "diagonal" and g2 > 0:
            partial.append(image[py, px, 2])
    assert partial and max(partial) < 0.85 * WALL[2], partial
