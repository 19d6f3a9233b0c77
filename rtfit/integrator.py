"""The ``course`` integrator: the course's ``traceRec`` rules (SPEC section 2) as Dr.Jit kernels.

How a render runs
-----------------
*Primal renders* (``mi.render`` without derivatives, :class:`rtfit.Renderer`) run one
symbolic Dr.Jit loop in which each lane owns one pixel. An iteration traces one ray:
find its nearest hit, add what ends there (background, emission, local illumination)
times the ray's weight, and spawn its children (mirror reflection; Fresnel-weighted
reflection and refraction at glass). The lane continues with one child and pushes the
other onto a stack in Dr.Jit local memory (``dr.alloc_local``: O(1) per push and pop,
``max_depth`` slots); when nothing is left it starts the pixel's next sample, whose
camera ray it generates itself. Lanes therefore never wait for a pixel's samples, and
throughput does not depend on the sample count. Children beyond ``max_depth`` add
``weight · background`` at once.

*Derivative renders* (``render_forward``/``render_backward``, i.e. ``dr.forward`` and
``dr.backward`` through ``mi.render``) cannot use local memory (Dr.Jit does not
differentiate it). They trace the same rules breadth first, level by level over all rays
of a depth level, compressed to the live ones, contributions scattered into the image;
Dr.Jit's AD differentiates this like any array program, forward and reverse, with no
bound on the iteration count. A level's first kernel, detached, computes everything that
has no derivative and every value the next level needs: the nearest hits, the shadow-ray
visibility of unrolled lights (masks the differentiated shading replays) and both
children's rays. The level's rays are then differentiated in three groups of their own
width (misses: background only; emissive and local materials: shading, no children;
mirror and glass: children only), so that no lane evaluates and differentiates the other
materials' rules, and each group gathers only the hit data its rules read (a gathered
value costs about as much as tens of arithmetic operations on this CPU; the
secondary-ray offset is recomputed). The mirror-and-glass group's differentiated
children are literal zeros carrying their derivatives (``dr.replace_grad``), attached
where the next level reads the detached values: no kernel computes the children twice.
The nearest hit is re-attached to first order through the surface equation (exact
derivatives of t, p and N for a few operations) and the differentiated coefficients are
read from one packed array, so the backward pass runs one kernel per level and group;
``render_backward`` forms no image: each level's radiance receives its pixels' adjoint
directly. Measured on refract.cfg 1024×768, five parameters, on a 2-core machine shared
with other work, side by side with the single kernel per level these replace, in four
alternating rounds of ``rtfit bench integrator``'s measurement: gradient 0.191 s against
0.278 s, gradient/primal 3.9–4.5× a round (best 3.94×) against 4.9–5.6× (best 5.41×);
the sum of a gradient's kernels (each one's fastest of 8 runs) 171 ms against 244 ms.
The primal loop has since become about 30 % faster (it carries only the state its body
changes), so the ratio to today's primal is larger: 5.2–6.3× (``rtfit bench integrator``).
(A replayed backward pass, each level's rays traced detached by ``mi.render``'s primal
and made fresh leaves level by level from the deepest, was measured slower: the
breadth-first primal and the leaves' gathers cost more than the search and forward
kernels it saves. A single symbolic loop differentiated by Dr.Jit 1.5's trajectory
replay was measured too: its forward derivatives were wrong on some lanes and
differentiating geometry broke LLVM code generation. Symbolic branches likewise lose
derivatives here, so derivative renders use selects, except for shadow-ray visibility,
which has no derivative.)

Intersection is chosen by the scene. Spheres, meshes (quads are recognised as
parallelograms, other faces are triangles) and disks are intersected analytically in
the kernel (an unrolled nearest-hit test) while the scene's cost stays within
:data:`ANALYTIC_BUDGET` = 64, a sphere costing 1 and a flat face 2.5; beyond it,
Embree's BVH (``scene.ray_intersect``/``ray_test``) finds hits on the bounded shapes.
Measured on refract.cfg plus N extra objects at 320×240 (``rtfit bench integrator``,
``crossover``): the analytic path is faster warm up to about 64–128 extra spheres and
32–64 extra triangles or quads, but each primitive also adds to the kernel's compile
time (about 35 ms per sphere, 90 ms per flat face, against 0.6 s for the whole Embree
kernel), which the budget includes. The disks listed in the ``planes`` property are
infinite planes and are always intersected analytically (SPEC 2.5: no clipping at any
distance); a disk not listed there is a finite disk. Hit distance, point and normal are
differentiable functions of the shapes' parameters (``to_world`` of spheres and disks,
mesh ``vertex_positions``), and camera rays of the sensor's ``to_world`` and ``x_fov``
(evaluated in float64, then rounded to float32, which keeps the horizon rows stable).

Secondary rays start at the hit point moved along the geometric normal, towards the
side the new ray travels, by ``RAY_EPSILON · s`` where ``s`` is the largest
coordinate magnitude of the hit point (or the sphere's radius, if larger): a
relative offset, so that a uniformly scaled scene renders like the original. Shadow
rays to a point light stop ``SHADOW_EPSILON`` of their length short of it. The C++
reference program uses the same rule. ``ray_offset="mitsuba"`` uses Mitsuba's own
rule instead, (1 + max|p|) · 1500 · 2⁻²⁴ (about 2 · 10⁻⁴ for a unit-sized scene): stock
Mitsuba renders are made with it, and it moves refracted rays by about 10⁻⁴ of a
sphere's radius, which biases η fitted to a stock render by about −10⁻⁴ unless the
model uses the same rule.

Lights are unrolled into the kernel up to :data:`UNROLL_LIGHTS` = 8; beyond that a
loop runs over a table of lights (``light_crossover``: unrolled lights render about 10 %
faster warm, but each adds ~70 ms of compile time; at 64 lights the unrolled kernel
compiles in 4.4 s, the loop in 0.7 s). A ``course_lights`` emitter holds many lights as
one table (``rtfit.Renderer`` uses it beyond 4096 lights). Beyond :data:`LIGHTS_PER_LANE`
= 4096 lights a pixel runs on several lanes, each tracing its rays and shading a share of
the table, so that an 80×60 image of a million lights fills both cores and whole SIMD
packets. Only what the scene uses is
traced into the kernel (material branches, light types, checker lookups, the stack),
and each material's code is a symbolic branch that packets of lanes without such a hit
skip. Coefficients are opaque Dr.Jit variables, so a new value re-uses the compiled
kernel.

Deterministic branching doubles the rays at every glass hit: a sample can trace up to
2^(D+1) − 1 rays. When a render's ray tree can exceed :data:`TREE_WARN_RAYS` rays per
sample, a :class:`RayTreeWarning` says so once, with an estimate. The optional weight
cut-off ``cutoff`` = τ > 0 replaces a child whose weight bound w (the largest of its
RGB weights times the largest factor a subtree can gain, ``max(1, kr)^levels``) times
the scene's largest radiance M is below τ by ``w · background``: each cut changes a
pixel by less than τ, so a pixel's error is below τ times the number of cuts made for
it (and below M times the cut weights' sum). It is off by default (τ = 0: exact).

.. list-table:: Plugin parameters
   :header-rows: 1

   * - ``max_depth``
     - int, 0..64 (default 5): rays of depth k > max_depth return the background
   * - ``fresnel``
     - ``"schlick"`` (default) or ``"exact"``
   * - ``branching``
     - ``"deterministic"`` (default; both branches at every glass hit) or
       ``"stochastic"`` (one branch, chosen with probability F, weight 1)
   * - ``planes``
     - string: space-separated ids of the disks that stand for infinite planes
   * - ``cutoff``
     - float ≥ 0 (default 0, off): the weight cut-off τ described above
   * - ``ray_offset``
     - ``"relative"`` (default) or ``"mitsuba"``: the secondary-ray offset rule above
"""

from __future__ import annotations

import math
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import drjit as dr
import mitsuba as mi
import numpy as np

from rtfit import modes, optics, plugins
from rtfit.errors import RenderError

#: Secondary-ray origins move RAY_EPSILON × the hit's scale along the normal (SPEC 2.5).
RAY_EPSILON = 2.0**-16
#: ``ray_offset="mitsuba"``: Mitsuba's own spawn_ray rule, (1 + max|p|) × 1500 × 2⁻²⁴.
MITSUBA_RAY_EPSILON = 1500 * 2.0**-24
#: Shadow rays to a point light end this fraction of their length short of it.
SHADOW_EPSILON = 2.0**-13
#: Analytic intersection up to this cost (a sphere costs 1, a flat face 2.5); Embree beyond.
ANALYTIC_BUDGET = 64.0
COST = {"sphere": 1.0, "quad": 2.5, "disk": 2.5, "triangle": 2.5}
#: Lights unrolled into the kernel up to this count; a table loop beyond.
UNROLL_LIGHTS = 8
#: Beyond this many lights a pixel's lights are split over several lanes (at most
#: MAX_LIGHT_CHUNKS), each shading its share of the light table.
LIGHTS_PER_LANE = 4096
MAX_LIGHT_CHUNKS = 256
#: Warn when a sample's ray tree can exceed this many rays.
TREE_WARN_RAYS = 2**16
#: Pieces: renders of more samples than this are split into bands of rows ...
SINGLE_PIECE_SAMPLES = 2**20
#: ... each aiming at this many seconds; a pixel's samples run in passes of at most:
PIECE_SECONDS = 0.25
PASS_SAMPLES = 4096
#: Derivative renders hold each depth level's rays in memory (about 200 bytes each).
MAX_LEVEL_RAYS = 2**26

_TINY = 1e-30
_NONE = 0xFFFFFFFF
_lock = threading.RLock()


class RayTreeWarning(UserWarning):
    """A sample's deterministic ray tree can grow beyond :data:`TREE_WARN_RAYS` rays."""


@dataclass
class _Material:
    index: int
    bsdf: Any


@dataclass
class Result:
    """One render: the image (H, W, 3) float32 and the rays it traced."""

    image: np.ndarray
    rays: int  # nearest-hit rays: camera, reflected, refracted
    shadow_rays: int  # visibility tests towards lights


def _opaque(value: Any) -> Any:
    """A copy of a parameter that keeps its derivatives and is opaque to the kernel cache."""
    copy = type(value)(value)
    dr.make_opaque(copy)
    return copy


# ---------------------------------------------------------------------------- geometry


@dataclass
class _Sphere:
    centre: Any
    radius: Any
    mid: int


@dataclass
class _Flat:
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


def _plane_axes(normal: np.ndarray) -> tuple[int, int]:
    """SPEC 2.6: all but the largest |normal| component, ties broken x before y before z."""
    drop = max(range(3), key=lambda i: (abs(float(normal[i])), -i))
    a, b = (i for i in range(3) if i != drop)
    return a, b


def _columns(matrix: Any) -> list[Any]:
    return [mi.Vector3f(matrix[0, j], matrix[1, j], matrix[2, j]) for j in range(4)]


def _mesh_primitives(shape: Any, mid: int) -> list[_Flat]:
    """A mesh's faces: consecutive pairs (a,b,c),(a,c,d) on a parallelogram as one quad."""
    params = mi.traverse(shape)
    positions = params["vertex_positions"]
    faces = np.array(params["faces"], dtype=np.int64).reshape(-1, 3)
    pos = np.array(positions, dtype=np.float64).reshape(-1, 3)
    has_uv = shape.has_vertex_texcoords()
    texcoords = params["vertex_texcoords"] if has_uv else None
    out: list[_Flat] = []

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
        if quad:
            corner, e1, e2 = vertex(a), vertex(b) - vertex(a), vertex(d) - vertex(a)
            kind, third = "quad", d
        else:
            corner, e1, e2 = vertex(a), vertex(b) - vertex(a), vertex(c) - vertex(a)
            kind, third = "triangle", c
        normal, A, B = _frame_coefficients(e1, e2)
        prim = _Flat(kind, mid, corner, normal, dr.dot(normal, corner), A, B)
        if texcoords is not None:
            prim.uv0 = texcoord(a)
            prim.du = texcoord(b) - prim.uv0
            prim.dv = texcoord(third) - prim.uv0
        else:  # Mitsuba's default uv of a face: its barycentrics
            prim.uv0, prim.du, prim.dv = mi.Point2f(0, 0), mi.Vector2f(1, 0), mi.Vector2f(0, 1)
        out.append(prim)
        f += 2 if quad else 1
    return out


def _disk_primitive(shape: Any, mid: int, plane: bool) -> _Flat:
    m = _opaque(mi.traverse(shape)["to_world"].matrix)
    a1, a2, _, origin = _columns(m)
    normal, A, B = _frame_coefficients(a1, a2)
    origin = mi.Point3f(origin)
    if plane:
        n64 = np.array(normal, dtype=np.float64).ravel()  # one read, not one per component
        prim = _Flat("plane", mid, origin, normal, 0.0, axes=_plane_axes(n64))
        # h = n·p0 in float64: exact enough for planes far from the origin
        n_d, o_d = mi.Vector3d(normal), mi.Vector3d(origin)
        prim.h = mi.Float(dr.dot(n_d, o_d))
        return prim
    prim = _Flat("disk", mid, origin, normal, dr.dot(normal, origin), A, B)
    return prim


#: A sphere's radius by (shape, bounding box): reading ``to_world`` through ``mi.traverse``
#: took 0.2 s a render for 1000 spheres, the bounding box 3 ms. The box moves with the
#: centre and the radius, so an entry changes whenever the radius can.
_RADII: dict[tuple, float] = {}


def _sphere_radius(shape: Any) -> float:
    b = shape.bbox()
    key = (id(shape), b.min.x, b.min.y, b.min.z, b.max.x, b.max.y, b.max.z)
    r = _RADII.get(key)
    if r is None:
        if len(_RADII) > 1 << 16:
            _RADII.clear()
        m = np.array(mi.traverse(shape)["to_world"].matrix, dtype=np.float64)[..., 0]
        r = _RADII[key] = float(np.linalg.norm(m[:3, 0]))
    return r


class _SceneTables:
    """What the kernel needs to know about a scene: materials, lights, primitives."""

    def __init__(self, scene: mi.Scene, planes: frozenset[str]):
        shapes = scene.shapes()
        self.materials: list[_Material] = []
        by_bsdf: dict[int, int] = {}
        shape_mid: list[int] = []
        for shape in shapes:
            bsdf = shape.bsdf()
            if not isinstance(bsdf, plugins.CourseBSDF):
                raise ValueError(
                    f"shape {shape.id()!r} has BSDF {type(bsdf).__name__}; the course integrator "
                    "needs rtfit's course_* materials (use rtfit.to_mitsuba)")
            if id(bsdf) not in by_bsdf:
                by_bsdf[id(bsdf)] = len(self.materials)
                self.materials.append(_Material(len(self.materials), bsdf))
            shape_mid.append(by_bsdf[id(bsdf)])
        self.by_code: dict[int, list[_Material]] = {}
        for m in self.materials:
            self.by_code.setdefault(m.bsdf.code, []).append(m)
        self.any_checker = any(getattr(m.bsdf, "has_checker", False) for m in self.materials)
        self.has_glass = plugins.GLASS in self.by_code
        self.has_mirror = plugins.MIRROR in self.by_code

        # Analytic when every bounded shape is a sphere, mesh or disk and the scene is small.
        kinds = [self._kind(s, planes) for s in shapes]
        cost = 0.0
        for shape, kind in zip(shapes, kinds, strict=True):
            if kind == "mesh":  # a quad's two faces are intersected as one parallelogram
                cost += COST["triangle"] * (1 if shape.face_count() == 2 else shape.face_count())
            elif kind in COST:
                cost += COST[kind]
        self.analytic = all(k in ("sphere", "mesh", "disk", "plane") for k in kinds) and (
            cost <= ANALYTIC_BUDGET)
        self.cost = cost
        self.spheres: list[_Sphere] = []
        self.flats: list[_Flat] = []
        self.planes: list[_Flat] = []
        for shape, kind, mid in zip(shapes, kinds, shape_mid, strict=True):
            if kind == "plane":
                self.planes.append(_disk_primitive(shape, mid, plane=True))
            elif not self.analytic:
                continue
            elif kind == "sphere":
                m = _opaque(mi.traverse(shape)["to_world"].matrix)
                col0, _, _, centre = _columns(m)
                self.spheres.append(_Sphere(mi.Point3f(centre), dr.norm(col0), mid))
            elif kind == "mesh":
                self.flats.extend(_mesh_primitives(shape, mid))
            else:
                self.flats.append(_disk_primitive(shape, mid, plane=False))
        if not self.analytic:
            self._embree_tables(shapes, kinds, shape_mid)
        self._lights(scene)

    @staticmethod
    def _kind(shape: Any, planes: frozenset[str]) -> str:
        name = shape.class_name()
        if name == "Disk":
            return "plane" if shape.id() in planes else "disk"
        if name == "Sphere":
            return "sphere"
        if shape.is_mesh():
            return "mesh"
        return name

    def _embree_tables(self, shapes: list, kinds: list[str], shape_mid: list[int]) -> None:
        """Per Mitsuba shape id: material, whether it is a plane's disk, a sphere's radius."""
        ids = [int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(s))[0]) for s in shapes]
        size = max(ids, default=0) + 1
        mids = np.zeros(size, dtype=np.uint32)
        is_plane = np.zeros(size, dtype=np.uint32)
        radius = np.zeros(size, dtype=np.float32)
        for sid, shape, kind, mid in zip(ids, shapes, kinds, shape_mid, strict=True):
            mids[sid] = mid
            is_plane[sid] = kind == "plane"
            if kind == "sphere":
                radius[sid] = _sphere_radius(shape)
        self.shape_mid = mi.UInt32(mids)
        self.shape_is_plane = mi.UInt32(is_plane)
        self.shape_radius = mi.Float(radius)

    def _lights(self, scene: mi.Scene) -> None:
        self.points: list[Any] = []
        self.directionals: list[Any] = []
        self.sets: list[Any] = []  # course_lights tables
        self.ambient = None
        self.background = None
        for e in scene.emitters():
            if isinstance(e, plugins.CourseLights):
                self.sets.append(e)
            elif isinstance(e, plugins.CoursePoint):
                self.points.append(e)
            elif isinstance(e, plugins.CourseDirectional):
                self.directionals.append(e)
            elif isinstance(e, plugins.CourseAmbient):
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
        pos = [mi.Float(np.ascontiguousarray(table_pos[:, i])) for i in range(3)]
        cil = [mi.Float(np.ascontiguousarray(table_il[:, i])) for i in range(3)]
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
                    if getattr(e, "falloff", "none") == "inverse_square":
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


# ---------------------------------------------------------------------------- material lookups


def _pick(mid: Any, items: list[_Material], attr: str, default: Any) -> Any:
    """The attribute ``attr`` of the material ``mid`` among ``items`` (a short select chain)."""
    present = [m for m in items if hasattr(m.bsdf, attr)]
    if not present:
        return default
    value = getattr(present[-1].bsdf, attr)
    if len(present) == 1 and len(present) == len(items):
        return value
    if len(present) < len(items):
        value = dr.select(mid == present[-1].index, value, default)
    for m in reversed(present[:-1]):
        value = dr.select(mid == m.index, getattr(m.bsdf, attr), value)
    return value


def _among(mid: Any, items: list[_Material]) -> Any:
    """Mask of lanes whose material is one of ``items``."""
    mask = mi.Bool(False)
    for m in items:
        mask |= mid == m.index
    return mask


def _checker_colour(mid: Any, items: list[_Material], uv: Any, base: str, odd_attr: str) -> Any:
    """``base`` of the material ``mid``, or ``odd_attr`` on the odd cells of its checker."""
    colour = _pick(mid, items, base, mi.Color3f(0.0))
    checkered = [m for m in items if m.bsdf.has_checker]
    if not checkered:
        return colour
    size = _pick(mid, checkered, "check_size", mi.Float(1.0))
    odd = plugins.checker_odd(uv, size) & _among(mid, checkered)
    return dr.select(odd, _pick(mid, checkered, odd_attr, mi.Color3f(0.0)), colour)


# ---------------------------------------------------------------------------- camera


class _Camera:
    """Pinhole camera from a Mitsuba perspective sensor (SPEC 2), evaluated in float64.

    ``eye``, ``right``, ``up``, ``forward`` and ``tan_x`` are differentiable views of the
    sensor's ``to_world`` and ``x_fov``; :meth:`directions` maps image positions to unit
    directions, computed in float64 and rounded to float32.
    """

    def __init__(self, sensor: mi.Sensor):
        if sensor.class_name() != "PerspectiveCamera":
            raise ValueError(f"the course integrator needs a perspective sensor, "
                             f"not {sensor.class_name()}")
        params = mi.traverse(sensor)
        col0, col1, col2, eye = _columns(_opaque(params["to_world"].matrix))
        self.eye = mi.Point3f(eye)
        self.right = -dr.normalize(mi.Vector3d(col0))
        self.up = dr.normalize(mi.Vector3d(col1))
        self.forward = dr.normalize(mi.Vector3d(col2))
        self.tan_x = dr.tan(mi.Float64(_opaque(params["x_fov"])) * (math.pi / 360.0))
        self.width, self.height = (int(v) for v in sensor.film().crop_size())

    def directions(self, x: Any, y: Any, width: int | None = None,
                   height: int | None = None) -> Any:
        """Unit directions through image positions (x, y) ∈ [0, W] × [0, H] (Float64)."""
        width = width or self.width
        height = height or self.height
        tx = self.tan_x
        ty = tx * (height / width)
        # (2x/W − 1)·tan and (1 − 2y/H)·tan, multiplied rather than divided (measured 5 %
        # of a 16-spp render): float64 keeps them exact to far below float32's ulp.
        a = dr.fma(mi.Float64(x), 2.0 / width, -1.0) * tx
        b = dr.fma(mi.Float64(y), -2.0 / height, 1.0) * ty
        d = self.forward + a * self.right + b * self.up
        return mi.Vector3f(dr.normalize(d))


def _coprime_step(n: int) -> int:
    for p in (3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47):
        if math.gcd(p, n) == 1:
            return p % n or 1
    return 1


def _unit_float(bits: Any) -> Any:
    """A float in [0, 1) from the top 24 bits of a UInt32."""
    return mi.Float(bits >> 8) * (1.0 / 16777216.0)


def pixel_shift(pixel: Any, spp: int, seed: Any) -> Any:
    """The per-pixel part of :func:`sample_offset`'s pattern (computed once per pixel)."""
    if spp == 1:
        return None
    k = math.isqrt(spp)
    if k * k == spp:
        return mi.sample_tea_32(pixel, seed ^ 0x51ED270B)
    return mi.sample_tea_32(pixel, seed)[0] % spp


def sample_offset(pixel: Any, sub: Any, spp: int, seed: Any,
                  shift: Any = None) -> tuple[Any, Any]:
    """Position (x, y) ∈ [0, 1)² of sample ``sub`` within pixel ``pixel`` (SPEC 2).

    One sample: the pixel centre. A square count k²: one sample in each cell of the
    k×k grid, multi-jittered (the x and y positions also fall into k² distinct
    strata each). Otherwise Latin-hypercube strata (x stratum s, y stratum a
    permutation of s), jittered.
    The jitter is a hash of (pixel, sample, seed), so any split of a render into
    pieces gives the same positions. ``shift`` is :func:`pixel_shift` of the pixel, if
    the caller has it already.
    """
    if spp == 1:
        return mi.Float64(0.5), mi.Float64(0.5)
    if shift is None:
        shift = pixel_shift(pixel, spp, seed)
    jx, jy = mi.sample_tea_32(pixel, sub ^ (seed * 0x9E3779B9))
    fx, fy = mi.Float64(_unit_float(jx)), mi.Float64(_unit_float(jy))
    k = math.isqrt(spp)
    if k * k == spp:
        # One sample in each cell of the k×k grid, and the k² x (and y) positions in
        # distinct 1/k² strata (correlated multi-jittered, Kensler 2013): cell column sx
        # holds x strata sx·k + (sy + a) mod k, a a per-pixel shift (likewise for y).
        # Measured on crosscheck.cfg 128², exact Fresnel, against 1024 spp: RMSE 0.0116
        # at 16 spp and 0.0042 at 64 spp, against 0.0163 and 0.0060 for jittered cells.
        sx, sy = sub % k, sub // k
        cell = 1.0 / k
        x = (mi.Float64(sx) + (mi.Float64((sy + shift[1]) % k) + fx) * cell) * cell
        y = (mi.Float64(sy) + (mi.Float64((sx + shift[0]) % k) + fy) * cell) * cell
        return x, y
    step = _coprime_step(spp)
    sy = mi.UInt32((mi.UInt64(sub) * step + mi.UInt64(shift)) % spp)
    return (mi.Float64(sub) + fx) * (1.0 / spp), (mi.Float64(sy) + fy) * (1.0 / spp)


# ---------------------------------------------------------------------------- the rules


_branching = threading.local()


def _when(mask: Any, fn: Callable[[], tuple], zeros: tuple) -> tuple:
    """``fn()`` where ``mask`` holds, ``zeros`` elsewhere.

    In primal renders a symbolic branch, which packets of lanes without such a lane
    skip entirely; in derivative renders a select (Dr.Jit does not differentiate
    the inputs a symbolic branch reads from its enclosing scope).
    """
    if getattr(_branching, "select", False):
        return tuple(dr.select(mask, v, z) for v, z in zip(fn(), zeros, strict=True))
    return dr.if_stmt((), mask, fn, lambda: tuple(type(z)(z) for z in zeros), mode="symbolic")


@dataclass
class _Hit:
    valid: Any
    t: Any
    mid: Any
    N: Any  # geometric front normal
    p: Any
    uv: Any
    offset: Any  # how far secondary rays start off the surface (SPEC 2.5)


@dataclass
class _Child:
    d: Any
    w: Any
    mask: Any


def _spawn(hit: _Hit, d: Any) -> Any:
    """Origin of a secondary ray along ``d``: the hit moved to ``d``'s side (SPEC 2.5)."""
    mag = dr.mulsign(dr.detach(hit.offset), dr.dot(dr.detach(hit.N), d))
    return dr.fma(mag, dr.detach(hit.N), hit.p)


def mirror_rule(d: Any, hit: _Hit, w: Any, kr: Any) -> _Child:
    """Perfect mirror: I = kr ⊙ trace(R), R = d − 2(d·N)N."""
    return _Child(optics.reflect(d, hit.N), w * kr, mi.Bool(True))


def glass_rule(d: Any, hit: _Hit, eta: Any, fresnel: str) -> tuple[Any, Any, Any, Any]:
    """Dielectric: I = F·trace(R) + (1 − F)·trace(T); total internal reflection: trace(R).

    Returns (R, T, F, tir).
    """
    n, N = optics.orient_for_refraction(d, hit.N, eta)
    c, g2 = optics.refraction_terms(d, N, n)
    tir = optics.total_internal_reflection(g2)
    F = optics.fresnel(fresnel, n, c, g2)
    T = dr.normalize(optics.refract(d, N, n, c, dr.safe_sqrt(g2)))
    return optics.reflect(d, N), T, F, tir


class _ShadowLog:
    """The shadow-ray visibility masks of one depth level, in the order shading tests them."""

    def __init__(self) -> None:
        self.masks: list[Any] = []
        self.replay = False
        self.at = 0


class _Kernel:
    """The per-render pieces of the course rules, traced into whichever loop calls them."""

    def __init__(self, integrator: CourseIntegrator, scene: mi.Scene, tables: _SceneTables,
                 camera: _Camera, seed: Any, spp: int):
        self.scene = scene
        self.t = tables
        self.camera = camera
        self.seed = seed
        self.spp = spp
        self.fresnel = integrator.fresnel
        self.deterministic = integrator.branching == "deterministic"
        self.D = integrator.max_depth
        self.cutoff = float(integrator.cutoff)
        self.mitsuba_offset = integrator.ray_offset == "mitsuba"
        self.background = tables.background_radiance()
        self.flags = mi.RayFlags.Minimal | mi.RayFlags.DetachShape
        if tables.any_checker:
            self.flags |= mi.RayFlags.UV
        if self.cutoff > 0:
            self.radiance_bound = tables.largest_radiance()
            self.gain = tables.largest_gain()
        self.light_table = (tables.light_table() if tables.n_lights > UNROLL_LIGHTS or tables.sets
                            else None)
        if self.light_table is not None:  # which light types the table loop must trace
            kinds = np.array(self.light_table[2], dtype=np.uint32)
            inverse_square = bool(np.array(self.light_table[3], dtype=np.uint32).any())
            self.table_kinds = (bool(kinds.any()), not bool(kinds.all()), inverse_square)
        #: Set by a loop whose lanes each shade a share of the lights: per lane, the
        #: first and end index into the light table, and whether it owns everything else
        #: (background, emission, ambient, ray counts).
        self.chunk: tuple[Any, Any, Any] | None = None
        self.geometry_grad = any(
            dr.grad_enabled(s.centre, s.radius) for s in tables.spheres) or any(
            dr.grad_enabled(f.normal, f.h) for f in tables.flats + tables.planes)
        #: Derivative renders: the shadow tests of one depth level, recorded by its
        #: detached pass and replayed by its differentiated one (:class:`_ShadowLog`).
        self.shadow_log: _ShadowLog | None = None

    # -- camera -------------------------------------------------------------------------
    def camera_ray(self, pixel: Any, sub: Any, shift: Any = None) -> tuple[Any, Any]:
        """Ray of sample ``sub`` of ``pixel`` (``shift``: :func:`pixel_shift`, if known)."""
        w = self.camera.width
        fx, fy = sample_offset(pixel, sub, self.spp, self.seed, shift)
        x = mi.Float64(pixel % w) + fx
        y = mi.Float64(pixel // w) + fy
        d = self.camera.directions(x, y)
        return dr.zeros(mi.Point3f, dr.width(d)) + self.camera.eye, d

    # -- intersection -----------------------------------------------------------------
    def intersect(self, o: Any, d: Any, active: Any, coherent: bool = False) -> _Hit:
        """The nearest hit along the ray (o, d) (SPEC 2.2).

        With derivatives, the search runs detached and the hit is re-attached to first
        order through the surface's equation (:meth:`_attach`): the same values, and
        derivatives of t, p and N that are exact, at the cost of a few operations
        instead of differentiating every primitive's test.
        """
        if not (self.geometry_grad or dr.grad_enabled(o, d)):
            return self._search(o, d, active, coherent)[0]
        with dr.suspend_grad():
            hit, pid, centre, radius, h = self._search(dr.detach(o), dr.detach(d), active,
                                                       coherent)
        return self._attach(hit, pid, o, d, centre, radius, h)

    def _search(self, o: Any, d: Any, active: Any, coherent: bool) -> tuple[_Hit, ...]:
        """The nearest hit; and its primitive, sphere centre and radius (0 if flat), n·p0."""
        n = dr.width(active)
        inf = dr.full(mi.Float, dr.inf, n)
        hit = _Hit(valid=dr.full(mi.Bool, False, n), t=inf, mid=dr.zeros(mi.UInt32, n),
                   N=dr.zeros(mi.Vector3f, n), p=dr.zeros(mi.Point3f, n),
                   uv=dr.zeros(mi.Point2f, n) if self.t.any_checker else None,
                   offset=dr.zeros(mi.Float, n))
        pid = dr.full(mi.UInt32, _NONE, n)
        centre = dr.zeros(mi.Point3f, n)
        radius = dr.zeros(mi.Float, n)  # a sphere's radius, or 0 on a flat hit
        h = dr.zeros(mi.Float, n)
        embree = mi.Bool(False)
        if not self.t.analytic:
            si = self.scene.ray_intersect(mi.Ray3f(o, d), ray_flags=self.flags,
                                          coherent=coherent, active=active)
            sid = dr.reinterpret_array(mi.UInt32, si.shape)
            plane = dr.gather(mi.UInt32, self.t.shape_is_plane, sid, si.is_valid()) != 0
            embree = si.is_valid() & ~plane  # planes are found analytically below
            hit.valid = embree
            hit.t = dr.select(embree, si.t, inf)
            hit.mid = dr.gather(mi.UInt32, self.t.shape_mid, sid, embree)
            hit.N = mi.Vector3f(si.n)
            hit.p = mi.Point3f(si.p)
            radius = dr.gather(mi.Float, self.t.shape_radius, sid, embree)
            if hit.uv is not None:
                hit.uv = si.uv
        for i, s in enumerate(self.t.spheres):
            t, ok = self._sphere_t(o, d, s.centre, s.radius)
            ok &= t < hit.t
            hit.valid |= ok
            hit.t = dr.select(ok, t, hit.t)
            hit.mid = dr.select(ok, s.mid, hit.mid)
            pid = dr.select(ok, i, pid)
            centre = dr.select(ok, s.centre, centre)
            radius = dr.select(ok, s.radius, radius)
        offset = len(self.t.spheres)
        for i, f in enumerate(self.t.flats + self.t.planes):
            t, ok, uv = self._flat_t(o, d, f, hit.uv is not None)
            ok &= t < hit.t
            hit.valid |= ok
            hit.t = dr.select(ok, t, hit.t)
            hit.mid = dr.select(ok, f.mid, hit.mid)
            pid = dr.select(ok, offset + i, pid)
            hit.N = dr.select(ok, f.normal, hit.N)
            h = dr.select(ok, f.h, h)
            radius = dr.select(ok, 0.0, radius)
            embree &= ~ok
            if uv is not None:
                hit.uv = dr.select(ok, uv, hit.uv)
        if offset or self.t.flats or self.t.planes:
            # Refine onto the surface: the error along N no longer grows with |o| + t.
            mine = hit.valid & ~embree
            p = dr.fma(d, hit.t, o)
            if self.t.spheres:
                on_sphere = mine & (radius > 0)
                N = dr.normalize(p - centre)
                hit.N = dr.select(on_sphere, N, hit.N)
                p = dr.select(on_sphere, dr.fma(N, radius, centre), p)
            flat = mine & (pid >= offset)
            p = dr.select(flat, p - (dr.dot(hit.N, p) - h) * hit.N, p)
            hit.p = dr.select(mine, p, hit.p)
        hit.offset = self.ray_offset(hit.p, radius)
        return hit, pid, centre, radius, h

    def ray_offset(self, p: Any, radius: Any) -> Any:
        """How far secondary rays start off a hit at ``p`` (a sphere's ``radius``, 0 if flat)."""
        extent = dr.max(dr.abs(dr.detach(p)))
        if self.mitsuba_offset:
            return (1.0 + extent) * MITSUBA_RAY_EPSILON
        return dr.maximum(extent, radius) * RAY_EPSILON

    def _attach(self, hit: _Hit, pid: Any, o: Any, d: Any, centre: Any, radius: Any,
                h: Any) -> _Hit:
        """``hit`` (found detached) with first-order derivatives in the ray and the shape.

        A surface f(p) = 0 moves the hit by dt = −f_lin / (N·d), with f_lin the
        linearised f at the hit for the perturbed ray o + δo, d + δd and shape: sphere
        f = N·(p − c) − r, flat f = n·p − h. Every added term is zero in value.
        """
        o0, d0 = dr.detach(o), dr.detach(d)
        p0, N0, t0 = hit.p, hit.N, hit.t
        delta = (o - o0) + t0 * (d - d0)
        f = dr.dot(N0, delta)
        on_sphere = radius > 0
        n = dr.width(radius)
        dc = dr.zeros(mi.Vector3f, n)
        dN = dr.zeros(mi.Vector3f, n)
        if self.geometry_grad:
            dr_ = dr.zeros(mi.Float, n)
            dh = dr.zeros(mi.Float, n)
            for i, s in enumerate(self.t.spheres):
                mine = pid == i
                dc = dr.select(mine, s.centre - dr.detach(s.centre), dc)
                dr_ = dr.select(mine, s.radius - dr.detach(s.radius), dr_)
            offset = len(self.t.spheres)
            for i, fl in enumerate(self.t.flats + self.t.planes):
                mine = pid == offset + i
                dN = dr.select(mine, fl.normal - dr.detach(fl.normal), dN)
                dh = dr.select(mine, fl.h - dr.detach(fl.h), dh)
            f = f + dr.select(on_sphere, -dr.dot(N0, dc) - dr_, dr.dot(dN, p0) - dh)
            dN = dr.select(on_sphere, -N0 * (dr_ / dr.maximum(radius, _TINY)), dN)
        cos = dr.dot(N0, d0)
        cos = dr.select(dr.abs(cos) > _TINY, cos, _TINY)
        dt = -f / cos
        p = p0 + delta + dt * d0
        # A sphere's normal turns with the point: N = (p − c)/r.
        N = N0 + dN + dr.select(on_sphere, ((p - p0) - dc) / dr.maximum(radius, _TINY), 0.0)
        attached = _Hit(hit.valid, t0 + dt, hit.mid, dr.select(hit.valid, N, N0),
                        dr.select(hit.valid, p, p0), hit.uv, hit.offset)
        return attached

    @staticmethod
    def _sphere_roots(o: Any, d: Any, c: Any, r: Any) -> tuple[Any, Any, Any]:
        """Both roots t0 ≤ t1 of |o + t·d − c| = r, and whether they exist."""
        oc = o - c
        b = dr.dot(oc, d)
        disc = dr.fma(b, b, r * r - dr.squared_norm(oc))
        sq = dr.sqrt(dr.maximum(disc, 0.0))
        return -b - sq, sq - b, disc >= 0

    @classmethod
    def _sphere_t(cls, o: Any, d: Any, c: Any, r: Any) -> tuple[Any, Any]:
        """Nearest t > 0 on a sphere (the hit point is then refined onto the surface)."""
        t0, t1, real = cls._sphere_roots(o, d, c, r)
        t = dr.select(t0 > 0, t0, t1)
        return t, real & (t > 0)

    @staticmethod
    def _flat_t(o: Any, d: Any, f: _Flat, want_uv: bool) -> tuple[Any, Any, Any]:
        t = (f.h - dr.dot(f.normal, o)) / dr.dot(f.normal, d)
        ok = t > 0
        uv = None
        if f.kind == "plane":
            if want_uv:
                p = dr.fma(d, t, o)
                uv = mi.Point2f(p[f.axes[0]], p[f.axes[1]])
            return t, ok, uv
        w = dr.fma(d, t, o) - f.origin
        s, v = dr.dot(w, f.A), dr.dot(w, f.B)
        if f.kind == "quad":
            ok &= (s >= 0) & (s <= 1) & (v >= 0) & (v <= 1)
        elif f.kind == "triangle":
            ok &= (s >= 0) & (v >= 0) & (s + v <= 1)
        else:
            ok &= s * s + v * v <= 1
        if want_uv:
            if f.kind == "disk":  # Mitsuba's disk: (radius, angle / 2π)
                phi = dr.atan2(v, s) * (0.5 / math.pi)
                uv = mi.Point2f(dr.sqrt(s * s + v * v), dr.select(phi < 0, phi + 1, phi))
            else:
                uv = f.uv0 + s * f.du + v * f.dv
        return t, ok, uv

    def occluded(self, o: Any, d: Any, tmax: Any, active: Any) -> Any:
        """True where any surface lies on the ray within (0, tmax) (shadow rays, SPEC 2.4)."""
        blocked = mi.Bool(False)
        if not self.t.analytic:
            ray = mi.Ray3f(o, d, tmax, 0.0, mi.Color0f())
            blocked = self.scene.ray_test(ray, active)
        for s in self.t.spheres:
            t0, t1, real = self._sphere_roots(o, d, s.centre, s.radius)
            blocked |= real & (((t0 > 0) & (t0 < tmax)) | ((t1 > 0) & (t1 < tmax)))
        for f in self.t.flats + self.t.planes:
            t, ok, _ = self._flat_t(o, d, f, False)
            blocked |= ok & (t < tmax)
        return blocked & active

    # -- what ends at a hit ---------------------------------------------------------------
    def codes(self, hit: _Hit) -> Any:
        """The material type code of each hit (None when the scene has one type)."""
        t = self.t
        if len(t.by_code) <= 1:
            return None
        return dr.gather(mi.UInt32, mi.UInt32([m.bsdf.code for m in t.materials]), hit.mid,
                         hit.valid)

    def radiance(self, hit: _Hit, d: Any, w: Any, active: Any,
                 code: Any) -> tuple[Any, Any]:
        """w × (background on a miss, emission, local illumination); and the shadow rays."""
        t = self.t
        n = dr.width(active)
        owner = self.owner(active)
        L = dr.select(owner & ~hit.valid, w * self.background, 0.0)
        nshadow = dr.zeros(mi.UInt32, n)
        here = active & hit.valid

        def is_code(c: int) -> Any:
            return here if code is None else here & (code == c)

        emissive = t.by_code.get(plugins.EMISSIVE, [])
        if emissive:
            (Le,) = _when(is_code(plugins.EMISSIVE) & owner, lambda: (w * _checker_colour(
                hit.mid, emissive, hit.uv, "radiance", "radiance2"),), (dr.zeros(mi.Color3f, n),))
            L += Le
        local = t.by_code.get(plugins.LOCAL, [])
        if local:
            is_l = is_code(plugins.LOCAL)

            def shade() -> tuple[Any, Any]:
                I, ns = self.local_illumination(hit, d, local, is_l)
                return w * I, ns

            Ll, nshadow = _when(is_l, shade, (dr.zeros(mi.Color3f, n), dr.zeros(mi.UInt32, n)))
            L += Ll
        return L, nshadow

    def local_illumination(self, hit: _Hit, d: Any, items: list[_Material],
                           active: Any) -> tuple[Any, Any]:
        """Ambient plus shadow-tested point and directional lights; no recursion (SPEC 2.4)."""
        t = self.t
        n = dr.width(active)
        kd = _checker_colour(hit.mid, items, hit.uv, "kd", "kd2")
        N = hit.N
        Ns = dr.select(dr.dot(d, N) < 0, N, -N)
        V = -d
        I = dr.zeros(mi.Color3f, n)
        if t.ambient is not None:
            explicit = [m for m in items if not m.bsdf.ka_follows_kd]
            ka = kd
            if explicit:
                ka = dr.select(_among(hit.mid, explicit),
                               _pick(hit.mid, explicit, "ka", mi.Color3f(0.0)), kd)
            I += dr.select(self.owner(active), ka * t.ambient.radiance, 0.0)
        glossy = any(m.bsdf.glossy for m in items)
        ks = _pick(hit.mid, items, "ks", mi.Color3f(0.0)) if glossy else None
        shininess = _pick(hit.mid, items, "shininess", mi.Float(1.0)) if glossy else None

        def term(Ldir: Any, Il: Any, o: Any, sd: Any, tmax: Any, mask: Any) -> tuple[Any, Any]:
            """One light's contribution, shadow ray (o, sd, tmax) tested; and its lit mask."""
            NL = dr.dot(Ns, Ldir)
            lit = mask & (NL > 0)

            def visible() -> tuple[Any]:
                log = self.shadow_log
                if log is not None and log.replay:  # tested by an earlier (detached) pass
                    blocked = log.masks[log.at]
                    log.at += 1
                else:
                    # Visibility has no derivative: tested detached, in a real branch always.
                    with dr.suspend_grad():
                        (blocked,) = dr.if_stmt(
                            (), lit, lambda: (self.occluded(dr.detach(o), dr.detach(sd),
                                                            dr.detach(tmax), lit),),
                            lambda: (dr.full(mi.Bool, False, n),), mode="symbolic")
                    if log is not None:
                        log.masks.append(blocked)
                value = kd * NL
                if ks is not None:
                    H = dr.normalize(Ldir + V)
                    NH = dr.dot(Ns, H)
                    value += ks * dr.select(NH > 0, dr.power(dr.maximum(NH, _TINY), shininess),
                                            0.0)
                return (dr.select(~blocked, Il * value, 0.0),)

            (value,) = _when(lit, visible, (dr.zeros(mi.Color3f, n),))
            return value, lit

        def point(pos: Any, Il: Any, inverse_square: Any, mask: Any) -> tuple[Any, Any]:
            to_light = pos - hit.p
            dist2 = dr.squared_norm(to_light)
            Ldir = to_light * dr.rsqrt(dr.maximum(dist2, _TINY))
            Il = dr.select(inverse_square, Il / dr.maximum(dist2, _TINY), Il)
            o = _spawn(hit, Ldir)
            to = pos - o
            dist = dr.norm(to)
            return term(Ldir, Il, o, to / dist, dist * (1.0 - SHADOW_EPSILON), mask)

        def directional(Ldir: Any, Il: Any, mask: Any) -> tuple[Any, Any]:
            o = _spawn(hit, Ldir)
            return term(Ldir, Il, o, Ldir, dr.full(mi.Float, dr.inf, n), mask)

        nshadow = dr.zeros(mi.UInt32, n)
        if self.light_table is None:
            for light in t.points:
                v, lit = point(light.position, light.intensity,
                               mi.Bool(light.falloff == "inverse_square"), active)
                I += v
                nshadow += dr.select(lit, 1, 0)
            for light in t.directionals:
                v, lit = directional(-light.direction, light.intensity, active)
                I += v
                nshadow += dr.select(lit, 1, 0)
            return I, nshadow

        pos, il, is_point, inv2 = self.light_table
        any_point, any_directional, any_inverse_square = self.table_kinds
        if self.chunk is None:
            first, stop = dr.zeros(mi.UInt32, n), mi.UInt32(t.n_lights)
        else:
            first, stop, _ = self.chunk

        def cond(i: Any, I: Any, ns: Any) -> Any:
            return active & (i < stop)

        def body(i: Any, I: Any, ns: Any) -> tuple[Any, Any, Any]:
            v = dr.gather(mi.Vector3f, pos, i)
            c = dr.gather(mi.Color3f, il, i)
            if any_point and any_directional:
                pt = dr.gather(mi.UInt32, is_point, i) != 0
                sq = dr.gather(mi.UInt32, inv2, i) != 0
                vp, litp = point(v, c, sq, active & pt)
                vd, litd = directional(v, c, active & ~pt)
                I = I + dr.select(pt, vp, vd)
                lit = dr.select(pt, litp, litd)
            elif any_point:  # (a literal False drops the 1/r² division from the kernel)
                sq = (dr.gather(mi.UInt32, inv2, i) != 0 if any_inverse_square
                      else mi.Bool(False))
                vp, lit = point(v, c, sq, active)
                I = I + vp
            else:
                vd, lit = directional(v, c, active)
                I = I + vd
            return i + 1, I, ns + dr.select(lit, 1, 0)

        _, I2, nshadow = dr.while_loop((mi.UInt32(first), I, nshadow),
                                       cond, body, label="course lights", max_iterations=-1)
        return I2, nshadow

    # -- what a hit spawns ----------------------------------------------------------------
    def children(self, hit: _Hit, d: Any, w: Any, k: Any, key: Any, active: Any,
                 code: Any) -> tuple[_Child, _Child]:
        """The rays a mirror or glass hit spawns (a: reflected, b: refracted)."""
        t = self.t
        n = dr.width(active)
        none = dr.full(mi.Bool, False, n)
        a = _Child(d, dr.zeros(mi.Color3f, n), none)
        b = _Child(d, dr.zeros(mi.Color3f, n), none)
        here = active & hit.valid

        def is_code(c: int) -> Any:
            return here if code is None else here & (code == c)

        is_m = is_code(plugins.MIRROR) if t.has_mirror else none
        is_g = is_code(plugins.GLASS) if t.has_glass else none

        def specular() -> tuple[Any, ...]:
            ra = rb = _Child(d, dr.zeros(mi.Color3f, n), none)
            if t.has_mirror:
                kr = _pick(hit.mid, t.by_code[plugins.MIRROR], "kr", mi.Color3f(0.0))
                ra = mirror_rule(d, hit, w, kr)
                ra.mask = is_m
            if t.has_glass:
                eta = _pick(hit.mid, t.by_code[plugins.GLASS], "eta", mi.Float(1.5))
                R, T, F, tir = glass_rule(d, hit, eta, self.fresnel)
                if self.deterministic:
                    wa, ma, wb, mb = w * F, is_g, w * (1.0 - F), is_g & ~tir
                else:  # weight 1; dF/dη rides on the choice (F/F, (1−F)/(1−F))
                    take_r = tir | (self.uniform(key, k) < F)
                    wa, ma, wb, mb = w, is_g & take_r, w, is_g & ~take_r
                    if dr.grad_enabled(F):
                        Fd = dr.detach(F)
                        wa = w * dr.replace_grad(mi.Float(1.0), F / dr.maximum(Fd, _TINY))
                        wb = w * dr.replace_grad(mi.Float(1.0),
                                                 (1.0 - F) / dr.maximum(1.0 - Fd, _TINY))
                ra = _Child(dr.select(is_g, R, ra.d), dr.select(is_g, wa, ra.w), ra.mask | ma)
                rb = _Child(T, wb, mb)
            return ra.d, ra.w, ra.mask, rb.d, rb.w, rb.mask

        if t.has_mirror or t.has_glass:
            zeros = (dr.zeros(mi.Vector3f, n), dr.zeros(mi.Color3f, n), none)
            out = _when(is_m | is_g, specular, zeros + zeros)
            a, b = _Child(*out[:3]), _Child(*out[3:])
        return a, b

    def owner(self, active: Any) -> Any:
        """Lanes that add the terms other than lights (all of them unless lights are split)."""
        return active if self.chunk is None else active & self.chunk[2]

    def light_chunks(self) -> int:
        """Lanes per sample that share its lights (1 unless the light table is long)."""
        if self.light_table is None:
            return 1
        return max(1, min(MAX_LIGHT_CHUNKS, -(-self.t.n_lights // LIGHTS_PER_LANE)))

    def uniform(self, key: Any, k: Any) -> Any:
        """A uniform number for the glass choice at depth k of the sample ``key``."""
        bits, _ = mi.sample_tea_32(key[0] ^ (k * 0x9E3779B9), key[1] ^ self.seed)
        return _unit_float(bits)

    def sample_key(self, pixel: Any, sub: Any) -> tuple[Any, Any]:
        return mi.sample_tea_32(pixel, sub)

    def cut(self, child: _Child, k_child: Any) -> Any:
        """Children whose weight bound × the largest radiance is below the cut-off."""
        if self.cutoff <= 0:
            return dr.full(mi.Bool, False, dr.width(child.mask))
        levels = mi.Float(self.D) - mi.Float(k_child)
        bound = dr.max(dr.detach(child.w)) * self.radiance_bound
        if self.gain > 1:
            bound = bound * dr.power(self.gain, levels)
        return child.mask & (bound < self.cutoff)



# ---------------------------------------------------------------------------- primal: one loop

_PENDING: dict[str, type] = {}


def _pending_type() -> type:
    """A pending ray on a lane's local-memory stack (one class per Mitsuba variant)."""
    variant = mi.variant()
    if variant not in _PENDING:
        class Pending:
            DRJIT_STRUCT = {"o": mi.Point3f, "d": mi.Vector3f, "w": mi.Color3f, "k": mi.UInt32}

            def __init__(self, o: Any = None, d: Any = None, w: Any = None, k: Any = None):
                self.o, self.d, self.w, self.k = o, d, w, k

        _PENDING[variant] = Pending
    return _PENDING[variant]


def _fields(e: Any) -> tuple[Any, Any, Any, Any]:
    return e.o, e.d, e.w, e.k


def _primal(K: _Kernel, lanes: int, pixel0: int, s0: int, s1: int,
            ray_cap: int = 0, rows: Any = None, unit: int = 1,
            chunks: int = 1) -> tuple[Any, Any, Any]:
    """Radiance summed over samples s0..s1-1 of pixels pixel0.., and ray counts, per pixel.

    With ``rows`` (a UInt32 array of the first pixels of blocks of ``unit`` pixels), the
    pixels are those blocks' pixels. With ``chunks`` > 1 each pixel runs on that many
    lanes, each tracing the pixel's rays but shading only its share of the light table
    (so a pixel's million lights run in parallel); their sums are added up at the end.

    Each iteration traces one ray; the lane continues with one child and keeps the other
    on its local-memory stack, then moves on to its pixel's next sample. ``ray_cap`` > 0
    stops a lane after that many rays (the ray-tree probe).
    """
    D = K.D
    multi = s1 - s0 > 1
    branching = K.t.has_glass and K.deterministic and D > 0
    stack = dr.alloc_local(_pending_type(), D) if branching else None
    Pending = _pending_type()
    bg = K.background
    pixels = lanes
    lane = dr.arange(mi.UInt32, lanes)
    if chunks > 1:
        lanes = pixels * chunks
        share = -(-K.t.n_lights // chunks)
        slot = dr.arange(mi.UInt32, lanes)
        # Pixel-major: a SIMD packet's lanes trace the same few pixels (measured 1.7x
        # faster than share-major, where they read the same lights).
        lane, part = slot // chunks, slot % chunks
        first = part * share
        K.chunk = (first, dr.minimum(first + share, K.t.n_lights), part == 0)
    if rows is None:
        pixel = lane + dr.opaque(mi.UInt32, pixel0)
    else:
        pixel = dr.gather(mi.UInt32, rows, lane // unit) + lane % unit
    sub0 = sub = dr.zeros(mi.UInt32, lanes) + dr.opaque(mi.UInt32, s0)
    last = dr.opaque(mi.UInt32, s1)
    # The pixel's share of the sample pattern, once before the loop (a hash per sample
    # less: measured 15 % of a 16-spp render).
    shift = pixel_shift(pixel, K.spp, K.seed) if multi else None
    o, d = K.camera_ray(pixel, sub, shift)
    key0, key1 = K.sample_key(pixel, sub) if not K.deterministic else (mi.UInt32(0),) * 2
    # Only what the body changes is loop state: an unchanged state variable makes
    # Dr.Jit trace the body twice, and the first trace's local-memory writes stay in
    # the kernel (seen in its IR: intersection, children and push done twice an
    # iteration). The stack is loop state too: then a second trace drops those writes.
    start = {"o": o, "d": d, "w": dr.full(mi.Color3f, 1.0, lanes),
             "k": dr.zeros(mi.UInt32, lanes), "alive": dr.full(mi.Bool, True, lanes),
             "L": dr.zeros(mi.Color3f, lanes), "rays": dr.zeros(mi.UInt64, lanes)}
    if stack is not None:
        start |= {"sp": dr.zeros(mi.UInt32, lanes), "stack": stack}
    if K.t.by_code.get(plugins.LOCAL):
        start["shadows"] = dr.zeros(mi.UInt64, lanes)
    if multi:
        start["sub"] = sub
    if not K.deterministic:
        start |= {"key0": key0, "key1": key1}
    names = tuple(start)
    state = tuple(start.values())

    def cond(*values):  # noqa: ANN002, ANN202
        return values[names.index("alive")]

    def body(*values):  # noqa: ANN002, ANN202
        s = dict(zip(names, values, strict=True))
        o, d, w, k, alive = s["o"], s["d"], s["w"], s["k"], s["alive"]
        sub, stack, sp = s.get("sub", sub0), s.get("stack"), s.get("sp")
        key = (s.get("key0", key0), s.get("key1", key1))
        hit = K.intersect(o, d, alive, coherent=not (branching or multi))
        owner = K.owner(alive)
        s["rays"] += dr.select(owner, 1, 0)
        code = K.codes(hit)
        Lh, ns = K.radiance(hit, d, w, alive, code)
        L = s["L"] + Lh
        if "shadows" in s:
            s["shadows"] += mi.UInt64(ns)
        a, b = K.children(hit, d, w, k, key, alive, code)
        kc = k + 1
        for child in (a, b):
            end = child.mask & ((kc > D) | K.cut(child, kc))
            L += dr.select(end & owner, child.w * bg, 0.0)
            child.mask &= ~end
        oa = _spawn(hit, a.d)
        ob = _spawn(hit, b.d)
        # Continue with a; keep b for later when both exist.
        next_o = dr.select(a.mask, oa, ob)
        next_d = dr.select(a.mask, a.d, b.d)
        next_w = dr.select(a.mask, a.w, b.w)
        more = a.mask | b.mask
        if stack is not None:
            push = a.mask & b.mask

            def write() -> tuple:
                stack.write(Pending(ob, b.d, b.w, kc), sp, push)
                return ()

            _when(push, write, ())
            sp = dr.select(push, sp + 1, sp)
            pop = ~more & (sp > 0) & alive
            sp = dr.select(pop, sp - 1, sp)
            e = _when(pop, lambda: _fields(stack.read(sp, pop)), (
                dr.zeros(mi.Point3f, lanes), dr.zeros(mi.Vector3f, lanes),
                dr.zeros(mi.Color3f, lanes), dr.zeros(mi.UInt32, lanes)))
            next_o = dr.select(pop, e[0], next_o)
            next_d = dr.select(pop, e[1], next_d)
            next_w = dr.select(pop, e[2], next_w)
            kc = dr.select(pop, e[3], kc)
            more |= pop
        done = alive & ~more
        if ray_cap:
            done |= alive & (s["rays"] >= ray_cap)
        if multi:  # the pixel's next sample
            sub = dr.select(done, sub + 1, sub)
            again = done & (sub < last)
            co, cd = _when(again, lambda: K.camera_ray(pixel, sub, shift),
                           (dr.zeros(mi.Point3f, lanes), dr.zeros(mi.Vector3f, lanes)))
            next_o = dr.select(again, co, next_o)
            next_d = dr.select(again, cd, next_d)
            next_w = dr.select(again, 1.0, next_w)
            kc = dr.select(again, 0, kc)
            if stack is not None:
                sp = dr.select(again, 0, sp)
            if not K.deterministic:
                n0, n1 = K.sample_key(pixel, sub)
                s["key0"] = dr.select(again, n0, s["key0"])
                s["key1"] = dr.select(again, n1, s["key1"])
            done &= ~again
        s |= {"o": next_o, "d": next_d, "w": next_w, "k": kc, "alive": alive & ~done, "L": L}
        if stack is not None:
            s["sp"] = sp
        if multi:
            s["sub"] = sub
        return tuple(s[name] for name in names)

    try:
        out = dr.while_loop(state, cond, body, label="course")
    finally:
        K.chunk = None
    result = dict(zip(names, out, strict=True))
    sums = (result["L"], result["rays"], result.get("shadows", dr.zeros(mi.UInt64, lanes)))
    if chunks == 1:
        return sums
    dr.eval(sums)  # one kernel for the three (block_sum evaluates its input alone)
    return tuple(dr.block_sum(x, chunks) for x in sums)


# ---------------------------------------------------------------------------- derivatives: by depth


def _join(x: Any, y: Any) -> Any:
    """The lanes of ``x`` followed by those of ``y`` (differentiable)."""
    if dr.width(x) == 0 or dr.width(y) == 0:
        return y if dr.width(x) == 0 else x
    if dr.depth_v(x) > 1:
        return type(x)(*(dr.concat([x[i], y[i]]) for i in range(len(x))))
    return dr.concat([x, y])


def _breadth_first(K: _Kernel, grad_in: Any = None) -> Any:
    """The image traced level by level (differentiable forward and reverse); (H, W, 3).

    With ``grad_in`` (the image's adjoint), no image is formed: each level's radiance
    receives its pixels' adjoint and the backward pass runs (``render_backward``).
    """
    _branching.select = True
    try:
        return _breadth_first_levels(K, grad_in)
    finally:
        _branching.select = False


class _Packed:
    """The differentiated width-1 coefficients of a render, gathered from one array.

    Used by width-n code, a width-1 variable's adjoint is a per-lane array reduced on its
    own; Dr.Jit materialises (and recomputes up to) each separately. Read instead from one
    packed array by a width-n gather per level, they share one scatter target, so a level's
    backward pass evaluates one gradient array for all of them.
    """

    def __init__(self, K: _Kernel):
        t = K.t
        owners: list[Any] = [m.bsdf for m in t.materials] + t.points + t.directionals
        if t.ambient is not None:
            owners.append(t.ambient)
        slots = [(o, a) for o in owners for a in getattr(o, "_fields", ())]
        slots += [(s, a) for s in t.spheres for a in ("centre", "radius")]
        slots += [(f, a) for f in t.flats + t.planes for a in ("normal", "h")]
        slots.append((K, "background"))
        self.slots = [(o, a, getattr(o, a)) for o, a in slots if dr.grad_enabled(getattr(o, a))]
        parts, self.offsets = [], []
        for _, _, value in self.slots:
            self.offsets.append(sum(dr.width(x) for x in parts))
            parts += [mi.Float(c) for c in value] if dr.depth_v(value) > 1 else [mi.Float(value)]
        self.array = dr.concat(parts) if parts else None

    def bind(self, width: int) -> None:
        """Point every coefficient at its width-``width`` gather from the packed array."""
        for (owner, attr, value), offset in zip(self.slots, self.offsets, strict=True):
            n = len(value) if dr.depth_v(value) > 1 else 1
            comps = [dr.gather(mi.Float, self.array, dr.full(mi.UInt32, offset + c, width))
                     for c in range(n)]
            setattr(owner, attr, type(value)(*comps) if n > 1 or dr.depth_v(value) > 1
                    else comps[0])

    def restore(self) -> None:
        for owner, attr, value in self.slots:
            setattr(owner, attr, value)


def _breadth_first_levels(K: _Kernel, grad_in: Any) -> Any:
    W, H, spp = K.camera.width, K.camera.height, K.spp
    n = W * H * spp
    idx = dr.arange(mi.UInt32, n)
    pixel = idx // spp if spp > 1 else idx
    sub = idx % spp if spp > 1 else dr.zeros(mi.UInt32, n)
    key = K.sample_key(pixel, sub) if not K.deterministic else (mi.UInt32(0), mi.UInt32(0))
    image = dr.zeros(mi.Color3f, W * H)
    packed = _Packed(K)
    try:
        return _levels(K, packed, pixel, sub, key, image, grad_in)
    finally:
        packed.restore()


def _level_search(K: _Kernel, o: Any, d: Any, w: Any, key: Any,
                  level: int) -> tuple[tuple, Any, _ShadowLog | None, tuple | None, list]:
    """A level's nearest hits (``_search``'s tuple), material codes, shadow tests,
    children and group masks (:func:`_group_masks`).

    Everything that has no derivative, and the values the next level needs, runs first,
    detached, as one evaluated kernel: the nearest-hit search, the shadow rays of lights
    unrolled into the kernel (their visibility masks are recorded, then replayed by the
    differentiated shading) and the children's rays as 18 arrays (origin, direction,
    weight; a then b) with their masks. The differentiated kernels and their backward
    pass read these results instead of re-tracing the level's rays (the backward pass
    would otherwise recompute them); the children's derivatives are attached to these
    values where the next level reads them (:func:`_levels`).
    """
    with dr.suspend_grad():
        n = dr.width(o)
        alive = dr.full(mi.Bool, True, n)
        found = K._search(o, d, alive, level == 0)
        hit0 = found[0]
        code = K.codes(hit0)
        log = None
        local = K.t.by_code.get(plugins.LOCAL, [])
        if local and K.light_table is None:
            log = K.shadow_log = _ShadowLog()
            try:
                K.radiance(hit0, d, w, alive, code)
            finally:
                K.shadow_log = None
        children = None
        if level < K.D and (K.t.has_mirror or K.t.has_glass):
            k = dr.full(mi.UInt32, level, n)
            _branching.select = False  # no shadow log inside: real branches
            try:
                a, b = K.children(hit0, d, w, k, key, alive, code)
            finally:
                _branching.select = True
            for child in (a, b):
                child.mask &= ~K.cut(child, k + 1)
            children = (_record(hit0, a, b), a.mask, b.mask)
        fields = [hit0.valid, hit0.t, hit0.mid, hit0.N, hit0.p, hit0.offset, *found[1:],
                  *(() if hit0.uv is None else (hit0.uv,)), *(() if code is None else (code,))]
        groups = _group_masks(K, hit0, code)
        dr.eval(*fields, *(() if log is None else log.masks), *(m for _, m in groups),
                *(() if children is None else (*children[0], *children[1:])))
    return found, code, log, children, groups


def _record(hit: _Hit, a: _Child, b: _Child) -> list[Any]:
    """Both children's rays as 18 floats (origin, direction, weight; a then b)."""
    return [*_spawn(hit, a.d), *a.d, *a.w, *_spawn(hit, b.d), *b.d, *b.w]


_SPECULAR = (plugins.MIRROR, plugins.GLASS)


def _group_masks(K: _Kernel, hit: _Hit, code: Any) -> list[tuple[str, Any]]:
    """A level's lanes by what their derivative needs, as masks: ``(kind, mask)``.

    ``"miss"``: the background times the weight; ``"local"`` (emissive and local
    materials): shading, no children; ``"specular"`` (mirror, glass): children only.
    Each group is differentiated at its own width, so that no lane evaluates (and
    differentiates) the selects of the other materials' rules.
    """
    codes = set(K.t.by_code)
    if code is None:
        spec = hit.valid if codes & set(_SPECULAR) else dr.full(mi.Bool, False,
                                                                 dr.width(hit.valid))
    else:
        spec = hit.valid & ((code == plugins.MIRROR) | (code == plugins.GLASS))
    masks = [("miss", ~hit.valid), ("local", hit.valid & ~spec), ("specular", spec)]
    if not codes - set(_SPECULAR):
        masks.pop(1)
    if not codes & set(_SPECULAR):
        masks.pop()
    return masks


def _groups(masks: list[tuple[str, Any]]) -> list[tuple[str, Any]]:
    """The groups' lanes (evaluated masks compressed): ``(kind, lanes)``, None for all."""
    out = []
    for kind, mask in masks:
        lanes = dr.compress(mask)
        if dr.width(lanes) == dr.width(mask):
            return [(kind, None)]
        if dr.width(lanes):
            out.append((kind, lanes))
    return out


def _levels(K: _Kernel, packed: _Packed, pixel: Any, sub: Any, key: Any, image: Any,
            grad_in: Any = None) -> Any:
    W, H, spp = K.camera.width, K.camera.height, K.spp
    if grad_in is not None:  # each level's radiance gets its pixels' adjoint instead
        adjoint = dr.ravel(dr.detach(grad_in)) * (1.0 / spp if spp > 1 else 1.0)
        dr.eval(adjoint)
        enqueued = []  # each level's radiance, held until the backward traversal
    # Level 0: camera rays. Then the parent level's children: their values read from its
    # 18 children arrays at the parent's lane ``src`` (child a for the first ``na`` rays,
    # b after), their derivatives from the parent's differentiated children ``parents``
    # (literal zeros carrying the 18 values' derivatives) at its lane in its group, ``par``.
    records = src = parents = par = None
    na = 0

    def rays(lanes: Any, ad: bool = True) -> tuple[Any, Any, Any]:
        """Origin, direction and weight of the level's rays ``lanes`` (all if None)."""
        if records is None:
            p = pixel if lanes is None else dr.gather(mi.UInt32, pixel, lanes)
            s = sub if lanes is None else dr.gather(mi.UInt32, sub, lanes)
            o, d = K.camera_ray(p, s)
            return o, d, dr.full(mi.Color3f, 1.0, dr.width(p))
        j = dr.arange(mi.UInt32, dr.width(src)) if lanes is None else lanes
        is_a = j < na
        at = src if lanes is None else dr.gather(mi.UInt32, src, lanes)
        c = [dr.select(is_a, dr.gather(mi.Float, records[i], at, is_a),
                       dr.gather(mi.Float, records[9 + i], at, ~is_a)) for i in range(9)]
        if ad and parents is not None:
            pj = dr.gather(mi.UInt32, par, j)
            for i in range(9):
                da, db = parents[i], parents[9 + i]
                if da is None and db is None:
                    continue
                zero = dr.zeros(mi.Float, dr.width(j))
                ga = zero if da is None else dr.gather(mi.Float, da, pj, is_a,
                                                       mode=dr.ReduceMode.Permute)
                gb = zero if db is None else dr.gather(mi.Float, db, pj, ~is_a,
                                                       mode=dr.ReduceMode.Permute)
                c[i] = dr.replace_grad(c[i], dr.select(is_a, ga, gb))
        return mi.Point3f(*c[0:3]), mi.Vector3f(*c[3:6]), mi.Color3f(*c[6:9])

    for level in range(K.D + 1):
        packed.restore()  # the search runs at the level's width, detached
        with dr.suspend_grad():
            o0, d0, w0 = rays(None, ad=False)
        found, code, log, children, masks = _level_search(K, o0, d0, w0, key, level)
        spec = None  # the specular group: its lanes, width and differentiated children
        for kind, lanes in _groups(masks):
            m = dr.width(pixel) if lanes is None else dr.width(lanes)

            def take(x: Any, lanes: Any = lanes) -> Any:
                return x if lanes is None or x is None else dr.gather(type(x), x, lanes)

            if packed.slots:
                packed.bind(m)
            bg = K.background
            o, d, w = rays(lanes)
            pix = take(pixel)
            if kind == "miss":
                L = w * bg
            else:
                # Only what the group's rules read is gathered (each gathered value costs
                # about as much as tens of arithmetic operations here).
                h0, radius = found[0], take(found[3])
                p = take(h0.p)
                hit = _Hit(dr.full(mi.Bool, True, m), take(h0.t), take(h0.mid), take(h0.N), p,
                           take(h0.uv) if kind == "local" else None, K.ray_offset(p, radius))
                pid, centre, h = ((take(x) for x in (found[1], found[2], found[4]))
                                  if K.geometry_grad else (None,) * 3)
                if K.geometry_grad or dr.grad_enabled(o, d):
                    hit = K._attach(hit, pid, o, d, centre, radius, h)
                # The material code, unless the group's lanes all have the same one.
                present = set(K.t.by_code) & set(_SPECULAR if kind == "specular" else
                                                  (plugins.EMISSIVE, plugins.LOCAL))
                cg = take(code) if len(present) > 1 else None
                alive = dr.full(mi.Bool, True, m)
                if kind == "local":
                    if log is not None:
                        K.shadow_log = _ShadowLog()
                        K.shadow_log.masks = [take(x) for x in log.masks]
                        K.shadow_log.replay = True
                    try:
                        L, _ = K.radiance(hit, d, w, alive, cg)
                    finally:
                        K.shadow_log = None
                else:
                    k = dr.full(mi.UInt32, level, m)
                    kg = key if K.deterministic else tuple(take(x) for x in key)
                    a, b = K.children(hit, d, w, k, kg, alive, cg)
                    L = dr.zeros(mi.Color3f, m)
                    for child in (a, b):
                        end = child.mask & (mi.Bool(level + 1 > K.D) | K.cut(child, k + 1))
                        L += dr.select(end, child.w * bg, 0.0)
                    if children is not None:
                        # Literal zeros with the children's derivatives: no kernel computes
                        # their values again (the search kernel wrote them).
                        ad = [dr.replace_grad(dr.zeros(mi.Float, m), v) if dr.grad_enabled(v)
                              else None for v in _record(hit, a, b)]
                        if any(x is not None for x in ad):
                            spec = (lanes, m, ad)
            if grad_in is None:
                dr.scatter_reduce(dr.ReduceOp.Add, image, L, pix)
            elif dr.grad_enabled(L):
                # The image's adjoint at each ray's pixel: what the scatter's backward pass
                # would gather, without forming the image (only its derivative is wanted).
                dr.set_grad(L, dr.gather(mi.Color3f, adjoint, pix))
                dr.enqueue(dr.ADMode.Backward, L)
                enqueued.append(L)
        if grad_in is None:
            dr.eval(image)
        if children is None:
            break
        records, ma, mb = children
        ia, ib = dr.compress(ma), dr.compress(mb)
        na, live = dr.width(ia), dr.width(ia) + dr.width(ib)
        if live == 0:
            break
        if live > MAX_LEVEL_RAYS:
            raise RenderError(
                f"course: a derivative render needs {live} rays at depth {level + 1} (at most "
                f"{MAX_LEVEL_RAYS} fit); lower max_depth, spp or the image size, or set cutoff")
        parent = src = _join(ia, ib)
        parents = par = None
        if spec is not None:
            lanes, m, parents = spec
            if lanes is None:
                par = parent
            else:  # each parent's lane within the specular group
                at = dr.zeros(mi.UInt32, dr.width(pixel))
                dr.scatter(at, dr.arange(mi.UInt32, m), lanes)
                par = dr.gather(mi.UInt32, at, parent)
        pixel = dr.gather(mi.UInt32, pixel, parent)
        if not K.deterministic:
            key = tuple(dr.gather(mi.UInt32, x, parent) for x in key)
        dr.eval(pixel, *(() if par is None else (par,)), *(() if K.deterministic else key))
    if grad_in is not None:
        dr.traverse(dr.ADMode.Backward)
        return None
    if spp > 1:
        image = image / spp
    return mi.TensorXf(dr.ravel(image), shape=(H, W, 3))


# ---------------------------------------------------------------------------- the plugin


class CourseIntegrator(mi.SamplingIntegrator):
    """Mitsuba plugin ``course``: the course's recursive ray tracer (see module docstring)."""

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        self.max_depth = int(props.get("max_depth", 5))
        self.fresnel = str(props.get("fresnel", "schlick"))
        self.branching = str(props.get("branching", "deterministic"))
        self.cutoff = float(props.get("cutoff", 0.0))
        self.ray_offset = str(props.get("ray_offset", "relative"))
        if not 0 <= self.max_depth <= 64:
            raise ValueError(f"course: max_depth must be 0..64, not {self.max_depth}")
        for name, value, choices in (("fresnel", self.fresnel, modes.FRESNELS),
                                     ("branching", self.branching, modes.BRANCHINGS),
                                     ("ray_offset", self.ray_offset, modes.RAY_OFFSETS)):
            modes.check(f"course: {name}", value, choices)
        if not (math.isfinite(self.cutoff) and self.cutoff >= 0):
            raise ValueError(f"course: cutoff must be a finite number >= 0, not {self.cutoff}")
        self.planes = frozenset(str(props.get("planes", "")).split())
        self._warned: set[tuple[int, int]] = set()
        self._rates: dict[tuple, float] = {}  # seconds per sample of recent renders

    # -- Mitsuba's integrator interface -------------------------------------------------
    def render(self, scene: mi.Scene, sensor: Any = 0, seed: Any = 0, spp: int = 0,
               develop: bool = True, evaluate: bool = True) -> mi.TensorXf:
        with _lock, dr.suspend_grad():
            image = self._render(scene, sensor, seed, spp, None)[0]
            # Evaluate now, whatever ``evaluate`` says: the kernel may call into the scene's
            # ray-tracing structures, which must still exist when it runs.
            dr.eval(image)
        return image

    def render_forward(self, scene: mi.Scene, params: Any, sensor: Any = 0, seed: Any = 0,
                       spp: int = 0) -> mi.TensorXf:
        with _lock, dr.resume_grad():
            image = _breadth_first(self._kernel(scene, sensor, seed, spp))
            # An image may not depend on the parameters (a checker seen through glass moves
            # piecewise): its derivative is then zero, not an error.
            dr.forward_to(image, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
            return dr.grad(image)

    def render_backward(self, scene: mi.Scene, params: Any, grad_in: mi.TensorXf,
                        sensor: Any = 0, seed: Any = 0, spp: int = 0) -> None:
        with _lock, dr.resume_grad():
            _breadth_first(self._kernel(scene, sensor, seed, spp), grad_in)

    def aov_names(self) -> list[str]:
        return []

    def to_string(self) -> str:
        return (f"CourseIntegrator[max_depth={self.max_depth}, fresnel={self.fresnel}, "
                f"branching={self.branching}, cutoff={self.cutoff}, "
                f"ray_offset={self.ray_offset}]")

    # -- rtfit's interface ----------------------------------------------------------------
    def render_image(self, scene: mi.Scene, sensor: Any = 0, seed: int = 0, spp: int = 0,
                     progress: Callable[[int, int], None] | None = None) -> Result:
        """Render in pieces where the render is large; returns the image and ray counts.

        ``progress(done, total)`` is called after each piece with the samples done so
        far; a ``KeyboardInterrupt`` raised between pieces stops the render.
        """
        with _lock, dr.suspend_grad():
            image, rays, shadows = self._render(scene, sensor, seed, spp, progress)
            return Result(np.array(image, dtype=np.float32), rays, shadows)

    # -- the kernels ----------------------------------------------------------------------
    def _kernel(self, scene: mi.Scene, sensor: Any, seed: Any, spp: int) -> _Kernel:
        if isinstance(sensor, int):
            sensor = scene.sensors()[sensor]
        if spp == 0:
            spp = sensor.sampler().sample_count()
        seed = int(seed[0] if hasattr(seed, "__len__") else seed)
        tables = _SceneTables(scene, self.planes)
        K = _Kernel(self, scene, tables, _Camera(sensor), dr.opaque(mi.UInt32, seed), int(spp))
        self._check_tree(K, scene)
        return K

    def _render(self, scene: mi.Scene, sensor: Any, seed: Any, spp: int,
                progress: Callable[[int, int], None] | None) -> tuple[Any, int, int]:
        K = self._kernel(scene, sensor, seed, spp)
        W, H, spp = K.camera.width, K.camera.height, K.spp
        total = W * H * spp
        passes = [(s, min(s + PASS_SAMPLES, spp)) for s in range(0, spp, PASS_SAMPLES)]
        # A sample's cost grows with the lights its shading tests (a few are cheap).
        weight = max(1.0, K.t.n_lights / 4)
        chunks = K.light_chunks()
        # Seconds per sample of this scene's last render at this size: a render known to
        # take at most two pieces' time runs as one (each piece re-traces the kernel).
        key = (id(scene), W, H, spp, chunks, K.D)
        known = self._rates.get(key)
        started = time.perf_counter()
        if len(passes) == 1 and (total * weight <= SINGLE_PIECE_SAMPLES or (
                known is not None and known * total <= 2 * PIECE_SECONDS)):
            L, rays, shadows = _primal(K, W * H, 0, 0, spp, chunks=chunks)
            if spp > 1:
                L = L / spp
            image = mi.TensorXf(dr.ravel(L), shape=(H, W, 3))
            dr.schedule(image, rays, shadows)
            n_rays, n_shadows = int(dr.sum(rays)[0]), int(dr.sum(shadows)[0])
            self._rates[key] = (time.perf_counter() - started) / total
            if progress is not None:
                progress(total, total)
            return image, n_rays, n_shadows

        acc = np.zeros((H, W, 3), dtype=np.float64 if len(passes) > 1 else np.float32)
        n_rays = n_shadows = done = 0
        # Units of U pixels (whole rows unless one row is already a big piece), in
        # interleaved order (every 16th row first): each piece samples the whole image,
        # so the cost of the pieces so far predicts the next one's.
        budget = SINGLE_PIECE_SAMPLES / 4
        U = W
        while U > 1 and U * min(spp, PASS_SAMPLES) * weight > budget:
            U = max(d for d in range(1, U) if W % d == 0)
        per_row_units = W // U
        firsts = np.array([r * W + b * U for phase in range(16) for r in range(phase, H, 16)
                           for b in range(per_row_units)], dtype=np.uint32)
        flat = acc.reshape(H * W, 3)
        rate = known  # seconds per sample, measured on the pieces so far
        count = 0
        for s0, s1 in passes:
            at = 0
            while at < len(firsts):
                per_unit = U * (s1 - s0)
                if rate is None:
                    count = max(1, int(budget / (per_unit * weight)))
                else:
                    fit = int(PIECE_SECONDS / (rate * per_unit))
                    count = max(1, min(2 * count, fit) if count else fit)
                count = min(count, len(firsts) - at)
                chosen = firsts[at:at + count]
                t0 = time.perf_counter()
                L, rays, shadows = _primal(K, count * U, 0, s0, s1, rows=mi.UInt32(chosen),
                                           unit=U, chunks=chunks)
                if len(passes) == 1 and spp > 1:
                    L = L / spp
                dr.eval(L, rays, shadows)
                where = (chosen[:, None] + np.arange(U, dtype=np.uint32)).ravel()
                flat[where] += np.array(dr.ravel(L)).reshape(count * U, 3)
                n_rays += int(dr.sum(rays)[0])
                n_shadows += int(dr.sum(shadows)[0])
                rate = (time.perf_counter() - t0) / (count * per_unit)
                at += count
                done += count * per_unit
                if progress is not None:
                    progress(done, total)
        self._rates[key] = (time.perf_counter() - started) / total
        if len(passes) > 1:
            acc = (acc / spp).astype(np.float32)
        return mi.TensorXf(acc), n_rays, n_shadows

    def _check_tree(self, K: _Kernel, scene: mi.Scene) -> None:
        """Warn once when a deterministic ray tree can exceed TREE_WARN_RAYS rays."""
        D = K.D
        if not (K.deterministic and K.t.has_glass) or 2 ** (D + 1) - 1 <= TREE_WARN_RAYS:
            return
        key = (id(scene), D)
        if key in self._warned:
            return
        self._warned.add(key)
        estimate = self.estimate_tree(K)
        if estimate > TREE_WARN_RAYS:
            warnings.warn(
                f"course: at max_depth {D} a sample's ray tree can grow to about {estimate:.2g} "
                f"rays (deterministic branching doubles the rays at every glass hit); lower "
                "max_depth, use branching='stochastic', or set the weight cut-off",
                RayTreeWarning, stacklevel=4)

    @staticmethod
    def estimate_tree(K: _Kernel, depths: tuple[int, int] = (8, 10)) -> float:
        """Largest rays per sample at max_depth D, extrapolated from probes at two depths."""
        W, H = K.camera.width, K.camera.height
        gx, gy = min(W, 32), min(H, 24)
        counts = []
        saved = K.D, K.spp
        try:
            K.spp = 1
            for depth in depths:
                K.D = depth
                _, rays, _ = _primal(K, W * H, 0, 0, 1, ray_cap=2 ** (depth + 1))
                rays = np.array(rays).reshape(H, W)
                ys = np.linspace(0, H - 1, gy).astype(int)
                xs = np.linspace(0, W - 1, gx).astype(int)
                counts.append(float(rays[np.ix_(ys, xs)].max()))
        finally:
            K.D, K.spp = saved
        lo, hi = max(counts[0], 1.0), max(counts[1], 1.0)
        growth = (hi / lo) ** (1.0 / (depths[1] - depths[0]))
        return hi * growth ** (K.D - depths[1])


def register() -> None:
    """Register the ``course`` integrator for the current Mitsuba variant."""
    mi.register_integrator("course", lambda props: CourseIntegrator(props))
