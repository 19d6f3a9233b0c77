"""A prototype boundary term: the motion of a sphere's silhouette seen directly.

A pixel-integrated image I_p = ∫_pixel L(x) dx (pixel area 1) changes with a parameter θ
through the smooth change of L, which AD differentiates, and through the motion of the
edges where L jumps, which AD does not see. For an edge curve Γ in the image that moves
with normal velocity v_n (pixels per unit θ, positive outwards) the missing part is

    dI_p/dθ ⊃ ∫_{Γ ∩ pixel p} (L_in − L_out) · v_n dl.

For a sphere (centre C, radius R) seen from the eye E the edge is the image of the circle
where the rays from E touch the sphere: centre E + (C − E)(1 − R²/|C − E|²), radius
R·√(1 − R²/|C − E|²), in the plane normal to C − E; its image is a conic. The curve is
sampled at ``samples`` stratified angles; each sample adds its share of the integral to
the pixel it falls in. v_n is the central difference, in float64, of the analytic
projection of the same angle's point (the curve is smooth in θ). L_in is the sphere's
radiance where it is seen, L_out what the grazing ray sees past it; both are evaluated
from the scene description along the ray through the edge point.

This prototype supports what it can evaluate in closed form: an emissive sphere without
a checker, and behind it (or in front of it, as an occluder) the background and
emissive spheres, quads and planes (checkers included, scenes/README.md §2.6). It is not
used by any render or fit.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rtfit import scene as sc

#: the relative change of θ of the central difference of the edge's projection
VELOCITY_STEP = 1e-6


class Unsupported(ValueError):
    """The scene has something this prototype cannot evaluate in closed form."""


class _View:
    """The course camera (scenes/README.md §2.7) as a projection to image positions."""

    def __init__(self, camera: sc.Camera, size: tuple[int, int]):
        self.eye = np.asarray(camera.eye, dtype=np.float64)
        f = np.asarray(camera.lookat, dtype=np.float64) - self.eye
        self.f = f / np.linalg.norm(f)
        r = np.cross(self.f, np.asarray(camera.up, dtype=np.float64))
        self.r = r / np.linalg.norm(r)
        self.u = np.cross(self.r, self.f)
        self.width, self.height = size
        self.tan_y = math.tan(math.radians(camera.fovy) / 2)
        self.tan_x = self.tan_y * self.width / self.height

    def project(self, points: np.ndarray) -> np.ndarray:
        """Image positions (x right, y down, in pixels) of world points (N, 3)."""
        d = points - self.eye
        z = d @ self.f
        a, b = (d @ self.r) / z, (d @ self.u) / z
        return np.stack([(a / self.tan_x + 1) * self.width / 2,
                         (1 - b / self.tan_y) * self.height / 2], axis=-1)


def _circle(eye: np.ndarray, centre: np.ndarray, radius: float,
            phi: np.ndarray) -> np.ndarray:
    """Points of the sphere's silhouette circle seen from ``eye`` at angles ``phi``."""
    d = centre - eye
    dist2 = float(d @ d)
    if dist2 <= radius * radius:
        raise Unsupported("the eye is inside the sphere: it has no silhouette")
    axis = d / math.sqrt(dist2)
    helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    mid = eye + d * (1 - radius * radius / dist2)
    rho = radius * math.sqrt(1 - radius * radius / dist2)
    return mid + rho * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)


def _emitted(scene: sc.Scene, obj: Any, points: np.ndarray) -> np.ndarray:
    """The radiance an emissive object shows at ``points`` (N, 3)."""
    m = scene.material_of(obj)
    if not isinstance(m, sc.Emissive):
        raise Unsupported(f"{obj.kind} with {m.type} material {m.name!r}: the prototype "
                          "evaluates emissive surfaces only")
    base = np.broadcast_to(np.asarray(m.radiance, dtype=np.float64), points.shape)
    if m.check_size is None:
        return base.copy()
    if isinstance(obj, sc.Quad):
        c, e1, e2 = (np.asarray(v, dtype=np.float64) for v in (obj.corner, obj.edge1,
                                                               obj.edge2))
        s, t = _quad_st(points - c, e1, e2)
        uv = np.stack([s * np.linalg.norm(e1), t * np.linalg.norm(e2)], axis=-1)
    elif isinstance(obj, sc.Plane):
        n = np.abs(np.asarray(obj.normal, dtype=np.float64))
        keep = [i for i in range(3) if i != int(np.argmax(n))]
        uv = points[:, keep]
    else:
        raise Unsupported(f"a checker on a {obj.kind}")
    odd = (np.floor(uv[:, 0] / m.check_size) + np.floor(uv[:, 1] / m.check_size)) % 2 == 1
    return np.where(odd[:, None], np.asarray(m.radiance2, dtype=np.float64), base)


def _quad_st(p: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    g = np.array([[e1 @ e1, e1 @ e2], [e1 @ e2, e2 @ e2]])
    st = np.linalg.solve(g, np.stack([p @ e1, p @ e2]))
    return st[0], st[1]


def _hits(obj: Any, origin: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance along unit rays ``d`` (N, 3) from ``origin`` to ``obj`` (inf: none)."""
    inf = np.full(len(d), np.inf)
    if isinstance(obj, sc.Sphere):
        oc = origin - np.asarray(obj.center, dtype=np.float64)
        b = d @ oc
        disc = b * b - (oc @ oc - obj.radius ** 2)
        root = np.sqrt(np.maximum(disc, 0.0))
        near, far = -b - root, -b + root
        t = np.where(near > 0, near, far)
        return np.where((disc >= 0) & (t > 0), t, inf)
    if isinstance(obj, sc.Plane | sc.Quad):
        if isinstance(obj, sc.Plane):
            point, n = (np.asarray(v, dtype=np.float64) for v in (obj.point, obj.normal))
        else:
            point = np.asarray(obj.corner, dtype=np.float64)
            e1, e2 = np.asarray(obj.edge1, dtype=np.float64), np.asarray(obj.edge2,
                                                                         dtype=np.float64)
            n = np.cross(e1, e2)
        den = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((point - origin) @ n) / den
        ok = np.isfinite(t) & (t > 0)
        if isinstance(obj, sc.Quad):
            s, u = _quad_st(origin + np.where(ok, t, 0.0)[:, None] * d - point, e1, e2)
            ok &= (s >= 0) & (s <= 1) & (u >= 0) & (u <= 1)
        return np.where(ok, t, inf)
    raise Unsupported(f"a {obj.kind} in the scene")


def _behind(scene: sc.Scene, sphere: sc.Sphere, eye: np.ndarray, points: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """(visible, L_out) for the grazing rays from the eye through silhouette ``points``."""
    to = points - eye
    reach = np.linalg.norm(to, axis=1)
    d = to / reach[:, None]
    others = [o for o in scene.objects if o is not sphere]
    ts = np.stack([_hits(o, eye, d) for o in others]) if others else np.full((1, len(d)),
                                                                            np.inf)
    nearest = np.argmin(ts, axis=0)
    t = ts[nearest, np.arange(len(d))]
    visible = ~(t < reach)
    out = np.broadcast_to(np.asarray(scene.background, dtype=np.float64),
                          points.shape).copy()
    for i, obj in enumerate(others):
        sel = visible & np.isfinite(t) & (nearest == i)
        if sel.any():
            out[sel] = _emitted(scene, obj, eye + t[sel, None] * d[sel])
    return visible, out


def _sphere(scene: sc.Scene, sphere_name: str) -> sc.Sphere:
    sphere = scene.owner(sphere_name)
    if not isinstance(sphere, sc.Sphere):
        raise Unsupported(f"{sphere_name!r} is not a sphere")
    return sphere


def _pixels(x: np.ndarray, keep: np.ndarray, width: int, height: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    px, py = np.floor(x[:, 0]).astype(np.int64), np.floor(x[:, 1]).astype(np.int64)
    keep = keep & (px >= 0) & (px < width) & (py >= 0) & (py < height)
    return px, py, keep


def silhouette_pixels(scene: sc.Scene, sphere_name: str, size: tuple[int, int] | None = None,
                      samples: int = 1 << 14) -> np.ndarray:
    """(H, W) bool: the pixels the sphere's silhouette curve crosses (occluders ignored)."""
    sphere = _sphere(scene, sphere_name)
    width, height = size or (scene.image.width, scene.image.height)
    view = _View(scene.camera, (width, height))
    points = _circle(view.eye, np.asarray(sphere.center, dtype=np.float64), sphere.radius,
                     (np.arange(samples) + 0.5) * (2 * math.pi / samples))
    px, py, keep = _pixels(view.project(points), (points - view.eye) @ view.f > 0, width,
                           height)
    mask = np.zeros((height, width), dtype=bool)
    mask[py[keep], px[keep]] = True
    return mask


def silhouette_derivative(scene: sc.Scene, sphere_name: str, attribute: str,
                          component: int | None = None, size: tuple[int, int] | None = None,
                          samples: int = 1 << 16) -> np.ndarray:
    """The silhouette's part of d(pixel-integrated image)/dθ, (H, W, 3) float64.

    Args:
        scene: the scene (its values are θ0).
        sphere_name: the sphere whose silhouette moves (``"sphere0"``).
        attribute: ``"center"`` or ``"radius"``: θ is this attribute of the sphere.
        component: for ``"center"``, the axis (0, 1, 2).
        size: ``(width, height)`` of the image (default: the scene's).
        samples: points on the silhouette curve.

    Raises:
        Unsupported: something the prototype cannot evaluate (see the module docstring).
    """
    sphere = _sphere(scene, sphere_name)
    if attribute not in ("center", "radius") or (attribute == "center") != (
            component is not None):
        raise Unsupported(f"θ must be the sphere's radius or one component of its centre, "
                          f"not {attribute!r} {component!r}")
    width, height = size or (scene.image.width, scene.image.height)
    view = _View(scene.camera, (width, height))
    centre = np.asarray(sphere.center, dtype=np.float64)
    inside = _emitted(scene, sphere, np.zeros((1, 3)))[0]  # no checker on a sphere
    value = sphere.radius if attribute == "radius" else centre[component]
    eps = VELOCITY_STEP * max(abs(value), 1.0)

    def curve(delta: float, phi: np.ndarray) -> np.ndarray:
        c, r = centre.copy(), sphere.radius
        if attribute == "radius":
            r += delta
        else:
            c[component] += delta
        return view.project(_circle(view.eye, c, r, phi))

    dphi = 2 * math.pi / samples
    phi = (np.arange(samples) + 0.5) * dphi
    points = _circle(view.eye, centre, sphere.radius, phi)
    x = view.project(points)
    tangent = (curve(0.0, phi + 1e-4) - curve(0.0, phi - 1e-4)) / 2e-4
    speed = np.linalg.norm(tangent, axis=1)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1) / speed[:, None]
    normal *= np.sign(np.sum(normal * (x - view.project(centre[None])), axis=1))[:, None]
    v_n = np.sum((curve(eps, phi) - curve(-eps, phi)) / (2 * eps) * normal, axis=1)
    visible, outside = _behind(scene, sphere, view.eye, points)
    weight = (v_n * speed * dphi)[:, None] * (inside[None] - outside)
    px, py, keep = _pixels(x, visible & ((points - view.eye) @ view.f > 0), width, height)
    image = np.zeros((height, width, 3))
    np.add.at(image, (py[keep], px[keep]), weight[keep])
    return image
