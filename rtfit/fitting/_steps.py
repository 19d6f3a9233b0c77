"""Finite-difference steps that move the image by about half a pixel.

A Jacobian column of a pixel-integrated render is the change of the image when a
parameter moves edges (silhouettes, checker edges, edges seen through glass) by a
fraction of a pixel to a pixel. Central differences over such a step, with the
same sample positions on both sides (common random numbers), are the derivative of
the anti-aliased image: smaller steps see the sample pattern's staircase, larger
ones the image's curvature (through a glass ball the edges behind it move several
times faster than its silhouette). Each step is derived from the scene's geometry:
the step moves the outline of what the parameter moves (a sphere's silhouette, a
quad's corners; for the camera, every object's) by ``PIXELS`` pixels in the image,
computed by projecting the outline before and after a tiny change; lights and planes
use ``PIXELS`` times the pixel footprint ``2·d·tan(fovy/2)/H`` at their depth d.
Steps are fixed for a fit, so the model is a function of the parameters alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from rtfit import scene as sc
from rtfit.fitting._params import FitParameter, scene_values

# relative steps of coefficients that move no edge (colours, intensities, shininess)
SMOOTH_STEP = 1e-2
_SMOOTH_FLOOR = 0.05  # ... relative to max(|value|, this)
# η: a step of 1/R_px (R_px the projected radius of the glass, in pixels) moves the
# edges seen through it by about a pixel
ETA_STEP_RANGE = (2e-4, 3e-2)
# the step, in pixels of motion of what the parameter moves
PIXELS = 0.5
# at most this fraction of the distance to a finite bound
_ROOM = 0.25


class _View:
    def __init__(self, scene: sc.Scene, size: tuple[int, int]):
        cam = scene.camera
        self.eye = np.array(cam.eye, dtype=np.float64)
        look = np.array(cam.lookat, dtype=np.float64) - self.eye
        self.distance = float(np.linalg.norm(look))
        self.forward = look / self.distance
        self.height = int(size[1])
        self.tan = math.tan(math.radians(cam.fovy) / 2)
        self.fovy = float(cam.fovy)
        right = np.cross(self.forward, np.array(cam.up, dtype=np.float64))
        self.right = right / np.linalg.norm(right)
        self.up = np.cross(self.right, self.forward)

    @property
    def pixel_angle(self) -> float:
        return 2.0 * self.tan / self.height

    def footprint(self, point: Sequence[float]) -> float:
        d = float(np.dot(np.asarray(point, dtype=np.float64) - self.eye, self.forward))
        return max(abs(d), 1e-3 * self.distance) * self.pixel_angle


def _vertices(obj: sc.Object) -> list[np.ndarray]:
    if isinstance(obj, sc.Sphere):
        return [np.array(obj.center)]
    if isinstance(obj, sc.Quad):
        c, e1, e2 = (np.array(v) for v in (obj.corner, obj.edge1, obj.edge2))
        return [c, c + e1, c + e2, c + e1 + e2]
    if isinstance(obj, sc.Triangle):
        return [np.array(obj.v0), np.array(obj.v1), np.array(obj.v2)]
    return [np.array(obj.point)]


def _projected_radius(view: _View, obj: sc.Object) -> float:
    """Half the object's projected size in pixels (0 for planes: unbounded)."""
    if isinstance(obj, sc.Plane):
        return 0.0
    if isinstance(obj, sc.Sphere):
        return obj.radius / view.footprint(obj.center)
    verts = _vertices(obj)
    centre = np.mean(verts, axis=0)
    size = max(float(np.linalg.norm(v - centre)) for v in verts)
    return size / min(view.footprint(v) for v in verts)


def _outline(obj: sc.Object, view: _View) -> list[np.ndarray]:
    """Points whose image motion is the object's outline motion."""
    if isinstance(obj, sc.Sphere):
        c = np.array(obj.center)
        return [c + obj.radius * s * a for a in (view.right, view.up) for s in (1, -1)]
    return _vertices(obj)


def _pixels(view: _View, points: list[np.ndarray]) -> np.ndarray:
    """Image positions (in pixels) of world points."""
    out = []
    for p in points:
        d = p - view.eye
        z = max(float(d @ view.forward), 1e-9 * view.distance)
        scale = view.height / (2.0 * view.tan * z)
        out.append((float(d @ view.right) * scale, float(d @ view.up) * scale))
    return np.array(out)


def _motion(scene: sc.Scene, q: FitParameter, value: float, size: tuple[int, int]) -> float:
    """Pixels the outlines move per unit of ``q`` (the largest over the points it moves)."""
    eps = 1e-6 * max(abs(value), 1.0)
    images = []
    for t in (value - eps, value + eps):
        moved = scene.with_values(scene_values(scene, [q], [t]))
        view = _View(moved, size)
        owner = q.source.partition(".")[0]
        objects = moved.objects if owner == "camera" else [moved.owner(owner)]
        points = [p for o in objects if not isinstance(o, sc.Plane) for p in _outline(o, view)]
        if not points:
            return 0.0
        images.append(_pixels(view, points))
    return float(np.max(np.abs(images[1] - images[0]))) / (2 * eps)


def _geometry_step(view: _View, scene: sc.Scene, q: FitParameter, value: float,
                   size: tuple[int, int]) -> float:
    """A step that moves what ``q`` moves by ``PIXELS`` pixels."""
    owner = q.source.partition(".")[0]
    item = None if owner == "camera" else scene.owner(owner)
    if isinstance(item, sc.PointLight | sc.DirectionalLight | sc.Plane) or (
            owner == "camera" and not any(not isinstance(o, sc.Plane) for o in scene.objects)):
        if q.unit or (owner == "camera" and q.attribute in ("up",)):
            return PIXELS * view.pixel_angle
        if isinstance(item, sc.PointLight):
            return PIXELS * view.footprint(item.position)
        if isinstance(item, sc.Plane):
            n = np.array(item.normal)
            return PIXELS * (abs(float(np.dot(view.eye - np.array(item.point), n)))
                             * view.pixel_angle or view.footprint(item.point))
        return PIXELS * view.pixel_angle * view.distance
    rate = _motion(scene, q, value, size)
    # what is seen through glass moves faster than the outline: never more than a
    # footprint at the nearest depth of what moves
    near = math.inf if q.attribute == "fovy" else view.pixel_angle * view.distance \
        if item is None else min(view.footprint(v) for v in _vertices(item))
    if not rate > 0:
        return PIXELS * (near if math.isfinite(near) else view.fovy / view.height)
    return PIXELS * min(1.0 / rate, near)


def fd_steps(scene: sc.Scene, params: Sequence[FitParameter], theta: np.ndarray,
             size: tuple[int, int]) -> np.ndarray:
    """Central-difference steps (physical units) for ``params`` at ``theta``, rendered at
    ``size`` = (W, H); kept inside the parameters' bounds."""
    view = _View(scene, size)
    out = []
    for q, t in zip(params, np.asarray(theta, dtype=np.float64), strict=True):
        if q.kind in ("rgb",) or q.attribute in ("shininess",):
            h = SMOOTH_STEP * max(abs(t), _SMOOTH_FLOOR)
        elif q.attribute == "eta":
            radius = max((_projected_radius(view, o) for o in scene.objects
                          if o.material == q.source.partition(".")[0]), default=0.0)
            h = min(max(PIXELS / radius, ETA_STEP_RANGE[0]), ETA_STEP_RANGE[1]) \
                if radius > 0 else ETA_STEP_RANGE[1]
        elif q.attribute == "check_size":
            h = SMOOTH_STEP * abs(t)
        else:
            h = _geometry_step(view, scene, q, float(t), size)
        room = min(t - q.lo, q.hi - t)
        if math.isfinite(room):
            h = min(h, _ROOM * room)
        out.append(h)
    return np.asarray(out, dtype=np.float64)
