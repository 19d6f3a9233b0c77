"""One pixel's course-rules ray tree, traced in float64 NumPy for a report.

The camera ray through the pixel's centre, and every ray the course rules spawn from
it: a mirror's kr-weighted reflection, glass's F-weighted reflection and
(1 − F)-weighted refraction (total internal reflection: the reflection alone, at the
full weight), each with what it meets — an object and its material, the background,
or the depth limit — and, at a local material, which lights reach it. The optics are
:mod:`rtfit.optics`' (the integrator's rules, in NumPy); the intersections are the
closed forms of the four primitives. It describes the tree; the radiance is the
renderer's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtfit import optics
from rtfit import scene as sc

#: At most this many rays are listed (a glass tree doubles at every level).
MAX_NODES = 40
#: Secondary rays start this far off a hit, times its scale (the integrator's rule).
RAY_EPSILON = 2.0 ** -16
#: Shadow rays stop this much (relative) short of a point light.
SHADOW_EPSILON = 2.0 ** -13


@dataclass
class Node:
    """One ray of the tree."""

    depth: int
    kind: str  # "camera", "reflected", "refracted"
    weight: tuple[float, float, float]
    meets: str  # "sphere0 (glass, specular_refraction)", "the background", …
    lights: list[str] = field(default_factory=list)  # at a local material: each light's fate

    def line(self) -> str:
        w = ", ".join(f"{v:.3g}" for v in self.weight)
        text = f"{'  ' * self.depth}{self.kind} ray (depth {self.depth}, weight {w}): {self.meets}"
        return text + (f"; lights: {', '.join(self.lights)}" if self.lights else "")

    def to_json(self) -> dict[str, Any]:
        return {"depth": self.depth, "kind": self.kind, "weight": list(self.weight),
                "meets": self.meets, "lights": self.lights}


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def camera_ray(scene: sc.Scene, x: int, y: int) -> tuple[np.ndarray, np.ndarray]:
    """The eye and unit direction of the ray through pixel (x, y)'s centre."""
    c = scene.camera
    eye, lookat, up = (np.asarray(v, dtype=np.float64) for v in (c.eye, c.lookat, c.up))
    w, h = scene.image.width, scene.image.height
    f = _unit(lookat - eye)
    r = _unit(np.cross(f, up))
    u = np.cross(r, f)
    t = math.tan(math.radians(c.fovy) / 2)
    d = f + (2 * (x + 0.5) / w - 1) * t * (w / h) * r + (1 - 2 * (y + 0.5) / h) * t * u
    return eye, _unit(d)


def _hit(obj: sc.Object, o: np.ndarray, d: np.ndarray) -> tuple[float, np.ndarray] | None:
    """The nearest t > 0 at which the ray meets ``obj``, and the outward unit normal."""
    if isinstance(obj, sc.Sphere):
        c = np.asarray(obj.center)
        oc = o - c
        b = float(oc @ d)
        disc = b * b - float(oc @ oc) + obj.radius ** 2
        if disc < 0:
            return None
        for t in (-b - math.sqrt(disc), -b + math.sqrt(disc)):
            if t > 0:
                return t, (o + t * d - c) / obj.radius
        return None
    if isinstance(obj, sc.Plane):
        base, n = np.asarray(obj.point), _unit(np.asarray(obj.normal))
        edges = None
    elif isinstance(obj, sc.Quad):
        base, e1, e2 = (np.asarray(v) for v in (obj.corner, obj.edge1, obj.edge2))
        n, edges = _unit(np.cross(e1, e2)), (e1, e2, False)
    else:
        base, v1, v2 = (np.asarray(v) for v in (obj.v0, obj.v1, obj.v2))
        e1, e2 = v1 - base, v2 - base
        n, edges = _unit(np.cross(e1, e2)), (e1, e2, True)
    denom = float(d @ n)
    if denom == 0:
        return None
    t = float((base - o) @ n) / denom
    if t <= 0:
        return None
    if edges is not None:
        e1, e2, triangle = edges
        q = o + t * d - base
        g = np.array([[e1 @ e1, e1 @ e2], [e1 @ e2, e2 @ e2]])
        a, b = np.linalg.solve(g, [q @ e1, q @ e2])
        if a < 0 or b < 0 or (a + b > 1 if triangle else (a > 1 or b > 1)):
            return None
    return t, n


def nearest(scene: sc.Scene, o: np.ndarray, d: np.ndarray, tmax: float = math.inf
             ) -> tuple[float, sc.Object, np.ndarray] | None:
    """The nearest hit within (0, tmax): its t, object and outward unit normal; or None."""
    best = None
    for obj in scene.objects:
        found = _hit(obj, o, d)
        if found is not None and found[0] < tmax and (best is None or found[0] < best[0]):
            best = (found[0], obj, found[1])
    return best


def _spawn(p: np.ndarray, N: np.ndarray, d: np.ndarray, radius: float) -> np.ndarray:
    offset = max(float(np.abs(p).max()), radius) * RAY_EPSILON
    return p + math.copysign(offset, float(N @ d)) * N


def _lights(scene: sc.Scene, p: np.ndarray, N: np.ndarray, d: np.ndarray,
            radius: float) -> list[str]:
    Ns = N if float(d @ N) < 0 else -N
    out = []
    for light in scene.lights:
        if isinstance(light, sc.PointLight):
            to = np.asarray(light.position) - p
            L, tmax = _unit(to), None
        else:
            L, tmax = -_unit(np.asarray(light.direction)), math.inf
        if float(Ns @ L) <= 0:
            out.append(f"{light.name} faces away")
            continue
        o = _spawn(p, N, L, radius)
        if tmax is None:
            to = np.asarray(light.position) - o
            tmax = float(np.linalg.norm(to)) * (1 - SHADOW_EPSILON)
            L = _unit(to)
        blocker = nearest(scene, o, L, tmax)
        out.append(f"{light.name} lit" if blocker is None
                   else f"{light.name} blocked by {blocker[1].name}")
    return out


def ray_tree(scene: sc.Scene, x: int, y: int, fresnel: str) -> list[Node]:
    """The course-rules ray tree of pixel (x, y), depth first, at most :data:`MAX_NODES`."""
    materials = {m.name: m for m in scene.materials}
    nodes: list[Node] = []
    o, d = camera_ray(scene, x, y)
    pending = [(o, d, np.ones(3), 0, "camera")]
    while pending and len(nodes) < MAX_NODES:
        o, d, w, k, kind = pending.pop()
        weight = (float(w[0]), float(w[1]), float(w[2]))
        if k > scene.max_depth:
            nodes.append(Node(k, kind, weight, "the depth limit (the background's colour)"))
            continue
        found = nearest(scene, o, d)
        if found is None:
            nodes.append(Node(k, kind, weight, "the background"))
            continue
        t, obj, N = found
        m = materials[obj.material]
        node = Node(k, kind, weight, f"{obj.name} ({m.name}, {m.type})")
        nodes.append(node)
        p = o + t * d
        radius = obj.radius if isinstance(obj, sc.Sphere) else 0.0
        if isinstance(m, sc.PerfectSpecular):
            R = optics.reflect(d, N)
            pending.append((_spawn(p, N, R, radius), R, w * np.asarray(m.kr), k + 1,
                            "reflected"))
        elif isinstance(m, sc.SpecularRefraction):
            g = optics.glass_interface(d, N, m.eta, fresnel)
            F = float(g.F)
            if not bool(g.tir):
                pending.append((_spawn(p, N, g.T, radius), g.T, w * (1 - F), k + 1,
                                "refracted"))
            pending.append((_spawn(p, N, g.R, radius), g.R, w * F, k + 1, "reflected"))
        elif not isinstance(m, sc.Emissive):
            node.lights = _lights(scene, p, N, d, radius)
    return nodes
