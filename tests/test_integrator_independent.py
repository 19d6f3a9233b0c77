"""The ``course`` integrator's renders against an independent float64 NumPy evaluation of
the course rules (camera, nearest hit, mirror, glass with Schlick or exact Fresnel, total
internal reflection, miss and depth limit → background), written here from the rules
alone.

Pixels whose ray tree passes within a small margin of a discontinuity (a silhouette, a
quad's edge, the onset of total internal reflection) are left out: there float32 and
float64 rays may legitimately take different branches. The test asserts that such
pixels are few, so it cannot pass by leaving everything out.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import exact_fresnel, schlick

import rtfit
from rtfit.rendering import Renderer

SCENE = """image 64 48
camera eye 0 0.5 6 lookat 0 0 0 up 0 1 0 fovy 40
background 0.6 0.4 0.2
max_depth {depth}
material backdrop emissive radiance 0.9 0.8 0.7
material glass specular_refraction eta 1.5
material mirror perfect_specular kr 0.8 0.7 0.6
quad corner -5 -3.5 -3 edge1 10 0 0 edge2 0 7 0 material backdrop
sphere center -1.1 0 0 radius 1 material glass
sphere center 1.2 0 0 radius 0.9 material mirror
"""
W, H = 64, 48
EYE, LOOKAT, UP, FOVY = np.array([0, 0.5, 6.0]), np.zeros(3), np.array([0, 1.0, 0]), 40.0
BACKGROUND = np.array([0.6, 0.4, 0.2])
RADIANCE = np.array([0.9, 0.8, 0.7])
KR = np.array([0.8, 0.7, 0.6])
ETA = 1.5
SPHERES = ((np.array([-1.1, 0, 0]), 1.0, "glass"), (np.array([1.2, 0, 0]), 0.9, "mirror"))
CORNER, EDGE1, EDGE2 = np.array([-5, -3.5, -3.0]), np.array([10.0, 0, 0]), np.array([0, 7.0, 0])
OFFSET = 2.0**-16  # secondary rays start this fraction of the hit's scale off the surface
#: A ray closer than this to a discontinuity (relative) marks its pixel as an edge pixel.
MARGIN = 1e-3


def _dot(a, b):
    return np.sum(a * b, axis=-1)


def _normalize(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _camera_rays():
    forward = _normalize(LOOKAT - EYE)
    right = _normalize(np.cross(forward, UP))
    up = np.cross(right, forward)
    ty = np.tan(np.radians(FOVY) / 2)
    tx = ty * W / H
    x, y = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    a = (2 * x / W - 1) * tx
    b = (1 - 2 * y / H) * ty
    d = _normalize(forward + a[..., None] * right + b[..., None] * up).reshape(-1, 3)
    return np.broadcast_to(EYE, d.shape).copy(), d


def _nearest(o, d):
    """t, object index (-1: none, 0/1 spheres, 2 the quad), normal, and each ray's margin."""
    n = len(o)
    t = np.full(n, np.inf)
    obj = np.full(n, -1)
    margin = np.full(n, np.inf)
    for i, (c, r, _) in enumerate(SPHERES):
        oc = o - c
        b = _dot(oc, d)
        disc = b * b - (_dot(oc, oc) - r * r)
        margin = np.minimum(margin, np.abs(disc) / r**2)
        sq = np.sqrt(np.maximum(disc, 0))
        t0, t1 = -b - sq, -b + sq
        ti = np.where(t0 > 0, t0, t1)
        ok = (disc >= 0) & (ti > 0) & (ti < t)
        t, obj = np.where(ok, ti, t), np.where(ok, i, obj)
    normal = np.cross(EDGE1, EDGE2)
    normal /= np.linalg.norm(normal)
    tq = _dot(CORNER - o, normal) / _dot(d, normal)
    p = o + tq[:, None] * d - CORNER
    s, v = _dot(p, EDGE1) / _dot(EDGE1, EDGE1), _dot(p, EDGE2) / _dot(EDGE2, EDGE2)
    inside = (tq > 0) & (s >= 0) & (s <= 1) & (v >= 0) & (v <= 1)
    margin = np.where(tq > 0, np.minimum(margin, np.abs(np.stack([s, 1 - s, v, 1 - v])).min(0)),
                      margin)
    ok = inside & (tq < t)
    t, obj = np.where(ok, tq, t), np.where(ok, 2, obj)
    N = np.zeros_like(o)
    N[obj == 2] = normal
    for i, (c, _r, _) in enumerate(SPHERES):
        mine = obj == i
        N[mine] = _normalize(o[mine] + t[mine, None] * d[mine] - c)
    return t, obj, N, margin


def _fresnel(mode, n, c, g2):
    if mode == "schlick":
        return schlick(n, c)
    # (where g² ≤ 0 the caller takes total internal reflection, F = 1)
    return exact_fresnel(n, np.where(g2 > 0, c, 1.0))


def evaluate(max_depth: int, mode: str) -> tuple[np.ndarray, np.ndarray]:
    """The image by the course rules in float64, and each pixel's smallest margin."""
    o, d = _camera_rays()
    pixel = np.arange(W * H)
    w = np.ones((W * H, 3))
    image = np.zeros((W * H, 3))
    margin = np.full(W * H, np.inf)
    for depth in range(max_depth + 2):
        if depth > max_depth:  # beyond max_depth: the background
            np.add.at(image, pixel, w * BACKGROUND)
            break
        t, obj, N, m = _nearest(o, d)
        np.minimum.at(margin, pixel, m)
        miss = obj < 0
        np.add.at(image, pixel[miss], w[miss] * BACKGROUND)
        lit = obj == 2
        np.add.at(image, pixel[lit], w[lit] * RADIANCE)
        p = o + t[:, None] * d
        kids = []
        for i, (_c, r, kind) in enumerate(SPHERES):
            mine = obj == i
            pm, dm, Nm, wm, pix = p[mine], d[mine], N[mine], w[mine], pixel[mine]
            scale = np.maximum(np.abs(pm).max(axis=1), r) * OFFSET

            def spawn(direction, pm=pm, Nm=Nm, scale=scale):
                side = np.sign(_dot(direction, Nm))[:, None]
                return pm + side * scale[:, None] * Nm

            if kind == "mirror":
                R = dm - 2 * _dot(dm, Nm)[:, None] * Nm
                kids.append((spawn(R), R, wm * KR, pix))
                continue
            leaving = _dot(dm, Nm) > 0
            n = np.where(leaving, 1 / ETA, ETA)
            Nf = np.where(leaving[:, None], -Nm, Nm)
            cos = -_dot(dm, Nf)
            g2 = n * n + cos * cos - 1
            np.minimum.at(margin, pix, np.abs(g2))
            tir = g2 <= 0
            F = np.where(tir, 1.0, _fresnel(mode, n, cos, g2))
            R = dm - 2 * _dot(dm, Nf)[:, None] * Nf
            kids.append((spawn(R), R, wm * F[:, None], pix))
            ok = ~tir
            g = np.sqrt(g2[ok])
            T = _normalize((dm[ok] + (cos[ok] - g)[:, None] * Nf[ok]) / n[ok, None])
            kids.append((spawn(T, pm[ok], Nm[ok], scale[ok]), T, wm[ok] * (1 - F[ok, None]),
                         pix[ok]))
        if not kids:
            break
        o, d, w, pixel = (np.concatenate(parts) for parts in zip(*kids, strict=True))
    return image.reshape(H, W, 3), margin.reshape(H, W)


@pytest.mark.parametrize(("max_depth", "mode"), [(4, "schlick"), (4, "exact"), (1, "schlick")])
def test_renders_follow_an_independent_float64_evaluation(max_depth, mode):
    expect, margin = evaluate(max_depth, mode)
    smooth = margin > MARGIN
    assert smooth.mean() > 0.85  # silhouettes and edges are a small part of this image
    scene = rtfit.parse_cfg(SCENE.format(depth=max_depth), "independent.cfg")
    got = Renderer(scene, fresnel=mode).render()
    # float32 rays: about 1e-6 relative error in a hit, grown by at most a few bounces
    # through curved glass; F and the weights are smooth there, so the radiance differs
    # by ~1e-5. 2e-4 leaves a factor ten and more.
    np.testing.assert_allclose(got[smooth], expect[smooth], rtol=0, atol=2e-4)
