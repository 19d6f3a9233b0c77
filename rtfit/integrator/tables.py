"""What the kernel knows about a scene: its materials, lights and primitives.

Spheres, meshes (consecutive faces (a,b,c),(a,c,d) on a parallelogram are one quad,
other faces triangles) and disks become primitives the kernel intersects itself while
the scene's cost stays within :data:`~rtfit.integrator.limits.ANALYTIC_BUDGET`;
beyond it Embree's BVH finds hits on the bounded shapes (:mod:`~rtfit.integrator.shapes`).
Disks listed in the ``planes`` property are infinite planes and always analytic. Every
primitive's values are differentiable functions of the shape's parameters
(``to_world``, ``vertex_positions``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import drjit as dr
import mitsuba as mi
import numpy as np

from rtfit import modes, plugins
from rtfit.integrator import limits, shapes
from rtfit.scene import plane_axes


@dataclass(frozen=True)
class Material:
    index: int
    bsdf: Any


@dataclass(frozen=True)
class Sphere:
    centre: Any
    radius: Any
    mid: int


@dataclass(frozen=True)
class Flat:
    """A flat primitive: plane, quad (parallelogram), triangle or disk.

    ``origin`` is the plane's point, quad corner, triangle's first vertex or disk
    centre; ``normal`` the unit front normal and ``h`` = normal·origin; ``A``/``B`` map
    ``p − origin`` to the local coordinates (s, t); ``uv0``/``du``/``dv`` give the
    texture coordinates uv0 + s·du + t·dv, or for planes ``axes`` the two world axes.
    """

    kind: str
    mid: int
    origin: Any
    normal: Any
    h: Any
    A: Any = None
    B: Any = None
    uv0: Any = None
    du: Any = None
    dv: Any = None
    axes: tuple[int, int] = (0, 2)


def opaque(value: Any) -> Any:
    """A copy of a parameter that keeps its derivatives and is opaque to the kernel cache."""
    copy = type(value)(value)
    dr.make_opaque(copy)
    return copy


def concat(parts: list[Any]) -> Any:
    """The lanes of ``parts`` one after another (differentiable, vectors by component).
    Unlike ``dr.concat``, the parts' widths reach the kernels as opaque values, so that
    parts of other widths reuse the compiled kernels."""
    parts = [x for x in parts if dr.width(x)]
    if len(parts) <= 1:
        return parts[0] if parts else None
    if dr.depth_v(parts[0]) > 1:
        return type(parts[0])(*(concat([x[c] for x in parts]) for c in range(len(parts[0]))))
    lane = dr.arange(mi.UInt32, sum(dr.width(x) for x in parts))
    out, start = None, 0
    for x in parts:
        at = lane - dr.opaque(mi.UInt32, start)
        inside = (lane >= dr.opaque(mi.UInt32, start)) & (at < dr.opaque(mi.UInt32, dr.width(x)))
        value = dr.gather(type(x), x, at, inside)
        out = value if out is None else dr.select(inside, value, out)
        start += dr.width(x)
    return out


def columns(matrix: Any) -> list[Any]:
    return [mi.Vector3f(matrix[0, j], matrix[1, j], matrix[2, j]) for j in range(4)]


def _frame_coefficients(e1: Any, e2: Any) -> tuple[Any, Any, Any]:
    """Unit normal and the reciprocal vectors A, B with (p − origin) = s·e1 + t·e2.

    Computed from the unit edges, so that no intermediate overflows float32 (a
    plane's disk spans 1e7 times the camera distance).
    """
    l1, l2 = dr.norm(e1), dr.norm(e2)
    u1, u2 = e1 / l1, e2 / l2
    m = dr.cross(u1, u2)
    mm = dr.squared_norm(m)
    return dr.normalize(m), dr.cross(u2, m) / (mm * l1), dr.cross(m, u1) / (mm * l2)


def _mesh_primitives(shape: Any, mid: int) -> list[Flat]:
    """A mesh's faces: consecutive pairs (a,b,c),(a,c,d) on a parallelogram as one quad."""
    params = mi.traverse(shape)
    positions = params["vertex_positions"]
    faces = np.array(params["faces"], dtype=np.int64).reshape(-1, 3)
    pos = np.array(positions, dtype=np.float64).reshape(-1, 3)
    texcoords = params["vertex_texcoords"] if shape.has_vertex_texcoords() else None
    out: list[Flat] = []

    def vertex(i: int) -> Any:
        return dr.gather(mi.Point3f, positions, mi.UInt32(i))

    def texcoord(i: int) -> Any:
        return dr.gather(mi.Point2f, texcoords, mi.UInt32(i))

    f = 0
    while f < len(faces):
        a, b, c = (int(v) for v in faces[f])
        quad = False
        if f + 1 < len(faces):
            a2, c2, d = (int(v) for v in faces[f + 1])
            if a2 == a and c2 == c:
                size = np.abs(pos[[a, b, c, d]]).max() + 1e-30
                quad = np.abs(pos[a] + pos[c] - pos[b] - pos[d]).max() <= 1e-5 * size
        kind, third = ("quad", d) if quad else ("triangle", c)
        corner = vertex(a)
        normal, A, B = _frame_coefficients(vertex(b) - corner, vertex(third) - corner)
        if texcoords is not None:
            uv0 = texcoord(a)
            du, dv = texcoord(b) - uv0, texcoord(third) - uv0
        else:  # Mitsuba's default uv of a face: its barycentrics
            uv0, du, dv = mi.Point2f(0, 0), mi.Vector2f(1, 0), mi.Vector2f(0, 1)
        out.append(Flat(kind, mid, corner, normal, dr.dot(normal, corner), A, B, uv0, du, dv))
        f += 2 if quad else 1
    return out


def _disk_primitive(shape: Any, mid: int, plane: bool) -> Flat:
    m = opaque(mi.traverse(shape)["to_world"].matrix)
    a1, a2, _, origin = columns(m)
    normal, A, B = _frame_coefficients(a1, a2)
    origin = mi.Point3f(origin)
    if plane:
        n64 = np.array(normal, dtype=np.float64).ravel()  # one read, not one per component
        # h = n·p0 in float64: exact enough for planes far from the origin
        h = mi.Float(dr.dot(mi.Vector3d(normal), mi.Vector3d(origin)))
        return Flat("plane", mid, origin, normal, h, axes=plane_axes(n64))
    return Flat("disk", mid, origin, normal, dr.dot(normal, origin), A, B)


class SceneTables:
    """What the kernel needs to know about a scene: materials, lights, primitives."""

    def __init__(self, scene: mi.Scene, planes: frozenset[str]):
        P = plugins.classes()
        known = shapes.facts(scene, planes, P.bsdf)
        self.materials = [Material(i, bsdf) for i, bsdf in enumerate(known.bsdfs)]
        self.by_code: dict[int, list[Material]] = {}
        for m in self.materials:
            self.by_code.setdefault(m.bsdf.code, []).append(m)
        self.codes = mi.UInt32([m.bsdf.code for m in self.materials])  # by material index
        self.any_checker = any(getattr(m.bsdf, "has_checker", False) for m in self.materials)
        self.has_glass = plugins.GLASS in self.by_code
        self.has_mirror = plugins.MIRROR in self.by_code

        # Analytic when every bounded shape is a sphere, mesh or disk and the scene is small.
        kinds = known.kinds
        self.analytic = all(k in ("sphere", "mesh", "disk", "plane") for k in kinds) and (
            known.cost <= limits.ANALYTIC_BUDGET)
        self.cost = known.cost
        self.spheres: list[Sphere] = []
        self.flats: list[Flat] = []
        self.planes: list[Flat] = []
        self.embree: shapes.EmbreeTables | None = None
        all_shapes = scene.shapes()
        for shape, kind, mid in zip(all_shapes, kinds, known.mids, strict=True):
            if kind == "plane":
                self.planes.append(_disk_primitive(shape, mid, plane=True))
            elif not self.analytic:
                continue
            elif kind == "sphere":
                col0, _, _, centre = columns(opaque(mi.traverse(shape)["to_world"].matrix))
                self.spheres.append(Sphere(mi.Point3f(centre), dr.norm(col0), mid))
            elif kind == "mesh":
                self.flats.extend(_mesh_primitives(shape, mid))
            else:
                self.flats.append(_disk_primitive(shape, mid, plane=False))
        if not self.analytic:
            self.embree = shapes.EmbreeTables(all_shapes, known)
        self._lights(scene, P)

    def widen(self, real: Any) -> None:
        """The analytic primitives' values as ``real``'s types (:class:`~rtfit.integrator.
        kernel.Reals`): float64 for a double-precision render."""
        def vector(v: Any, kind: type) -> Any:
            return None if v is None else kind(v)

        self.spheres = [dataclasses.replace(s, centre=real.Point3(s.centre),
                                            radius=real.Float(s.radius)) for s in self.spheres]
        self.flats, self.planes = ([dataclasses.replace(
            f, origin=real.Point3(f.origin), normal=real.Vector3(f.normal), h=real.Float(f.h),
            A=vector(f.A, real.Vector3), B=vector(f.B, real.Vector3),
            uv0=vector(f.uv0, real.Point2), du=vector(f.du, real.Vector2),
            dv=vector(f.dv, real.Vector2)) for f in flats] for flats in (self.flats, self.planes))

    @property
    def flat_primitives(self) -> list[Flat]:
        """Flats then planes: the order of primitive indices after the spheres."""
        return self.flats + self.planes

    def _lights(self, scene: mi.Scene, P: plugins.Plugins) -> None:
        self.points: list[Any] = []
        self.directionals: list[Any] = []
        self.sets: list[Any] = []  # course_lights tables
        self.ambient = None
        self.background = None
        for e in scene.emitters():
            if isinstance(e, P.lights):
                self.sets.append(e)
            elif isinstance(e, P.point):
                self.points.append(e)
            elif isinstance(e, P.directional):
                self.directionals.append(e)
            elif isinstance(e, P.ambient):
                self.ambient = e
            elif e.class_name() == "ConstantBackgroundEmitter":
                self.background = e
            elif e.class_name() != "AreaLight":
                raise ValueError(
                    f"emitter {e.id()!r} ({e.class_name()}) is not supported by the course "
                    "integrator; use course_point, course_directional, course_ambient, constant")
        self.n_lights = (len(self.points) + len(self.directionals)
                         + sum(e.count for e in self.sets))

    def background_radiance(self) -> Any:
        if self.background is None:
            return mi.Color3f(0.0)
        return self.background.eval(dr.zeros(mi.SurfaceInteraction3f, 1))

    def light_table(self) -> tuple[Any, Any, Any, Any]:
        """All lights as arrays: position or direction, intensity, is-point, inverse-square.

        Values are read as NumPy (cheap for opaque variables); the lights whose
        parameters carry derivatives are scattered in differentiably.
        """
        lights = self.points + self.directionals
        where = [e.position for e in self.points] + [-e.direction for e in self.directionals]
        il = [e.intensity for e in lights]
        table_pos = np.array([np.array(v).ravel() for v in where], dtype=np.float32).reshape(-1, 3)
        table_il = np.array([np.array(v).ravel() for v in il], dtype=np.float32).reshape(-1, 3)
        # from lists: arrays in Dr.Jit's own memory (one made from NumPy reads NumPy's,
        # whose alignment varies from render to render, and with it the kernels)
        pos = [mi.Float(table_pos[:, i].tolist()) for i in range(3)]
        cil = [mi.Float(table_il[:, i].tolist()) for i in range(3)]
        for i, (v, c) in enumerate(zip(where, il, strict=True)):
            for src, dst in ((v, pos), (c, cil)):
                if dr.grad_enabled(src):
                    for k in range(3):
                        dr.scatter(dst[k], src[k], mi.UInt32(i))
        point = [mi.UInt32([1] * len(self.points) + [0] * len(self.directionals))]
        inv2 = [mi.UInt32([int(e.falloff == "inverse_square") for e in self.points]
                          + [0] * len(self.directionals))]
        for e in self.sets:  # tables: directions stored as travelled, negated like above
            sign = dr.select(e.point != 0, 1.0, -1.0)
            idx = dr.arange(mi.UInt32, e.count) * 3
            for k in range(3):
                part = dr.gather(mi.Float, e.position, idx + k) * sign
                pos[k] = dr.concat([pos[k], part]) if dr.width(pos[k]) else part
                c = dr.gather(mi.Float, e.intensity, idx + k)
                cil[k] = dr.concat([cil[k], c]) if dr.width(cil[k]) else c
            point.append(e.point)
            inv2.append(e.inverse_square)
        point = [x for x in point if dr.width(x)]
        inv2 = [x for x in inv2 if dr.width(x)]
        return (mi.Vector3f(*pos), mi.Color3f(*cil), dr.concat(point) if len(point) > 1
                else point[0], dr.concat(inv2) if len(inv2) > 1 else inv2[0])

    def largest_radiance(self) -> float:
        """An upper bound of the radiance any ray can return (for the weight cut-off)."""
        values = [0.0]
        bg = self.background_radiance()
        values.append(float(dr.max(bg, axis=None)[0]) if dr.width(bg) else 0.0)
        for m in self.materials:
            b = m.bsdf
            if b.code == plugins.EMISSIVE:
                values.append(float(np.max(np.array(b.radiance))))
                if b.has_checker:
                    values.append(float(np.max(np.array(b.radiance2))))
            elif b.code == plugins.LOCAL:
                kd = np.max(np.array(b.kd))
                if b.has_checker:
                    kd = max(kd, np.max(np.array(b.kd2)))
                ka = kd if b.ka_follows_kd else np.max(np.array(b.ka))
                ks = np.max(np.array(b.ks)) if b.glossy else 0.0
                ia = np.max(np.array(self.ambient.radiance)) if self.ambient else 0.0
                total = ka * ia
                for e in self.points + self.directionals:
                    il = float(np.max(np.array(e.intensity)))
                    if getattr(e, "falloff", modes.DEFAULT_FALLOFF) == "inverse_square":
                        il = math.inf  # 1/r² has no bound near the light
                    total += il * (kd + ks)
                for e in self.sets:
                    il = np.array(e.intensity).reshape(-1, 3).max(axis=1)
                    il = np.where(np.array(e.inverse_square) != 0, np.inf, il)
                    total += float(il.sum()) * (kd + ks)
                values.append(total)
        return max(values)

    def largest_gain(self) -> float:
        """The largest factor one bounce can multiply a weight by (max kr, at least 1)."""
        gain = 1.0
        for m in self.by_code.get(plugins.MIRROR, []):
            gain = max(gain, float(np.max(np.array(m.bsdf.kr))))
        return gain
