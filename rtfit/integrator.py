"""The ``course`` integrator: the course's ``traceRec`` rules (SPEC section 2) as one Dr.Jit kernel.

Each lane (one sample of one pixel) runs a symbolic loop over a small explicit
stack of pending rays ``(origin, direction, weight, depth)``: pop a ray, find its
nearest hit, add the radiance of what ends there (background, emission, local
illumination) times the ray's weight, and push the rays it spawns (mirror
reflection; Fresnel-weighted reflection and refraction at glass). Children
beyond ``max_depth`` add ``weight · background`` at once instead of being pushed,
so the stack needs ``max_depth + 1`` slots and a lane pops at most
``2^(max_depth+1) − 1`` rays.

Only what the scene uses is traced into the kernel: material branches, light
types, checker lookups and the stack itself (a scene without glass needs one
slot). Coefficients are opaque Dr.Jit variables read from rtfit's plugins, so a
new value re-uses the compiled kernel, and derivatives flow to exactly the
parameters on which gradients are enabled.

.. list-table:: Plugin parameters
   :header-rows: 1

   * - ``max_depth``
     - int, 0..64 (default 5): rays of depth k > max_depth return the background
   * - ``fresnel``
     - ``"schlick"`` (default) or ``"exact"``
   * - ``branching``
     - ``"deterministic"`` (default; both branches at every glass hit) or
       ``"stochastic"`` (one branch, chosen with probability F, weight 1)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import drjit as dr
import mitsuba as mi
import numpy as np

from rtfit import optics, plugins

FRESNEL_MODES = ("schlick", "exact")
BRANCHING_MODES = ("deterministic", "stochastic")
_TINY = 1e-30


@dataclass
class _Material:
    index: int
    bsdf: Any


class _SceneTables:
    """What the kernel needs to know about a scene, gathered by shape id."""

    def __init__(self, scene: mi.Scene, planes: frozenset[str] = frozenset()):
        shapes = scene.shapes()
        ids = [int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(s))[0]) for s in shapes]
        size = max(ids, default=0) + 1
        self.materials: list[_Material] = []
        material_of: dict[int, int] = {}
        shape_material = np.zeros(size, dtype=np.uint32)
        centre = np.zeros((3, size), dtype=np.float64)
        inv_radius = np.zeros(size, dtype=np.float64)
        # planes: the two world axes that are their checker coordinates (SPEC 2.6)
        plane_u = np.zeros(size, dtype=np.uint32)
        plane_v = np.zeros(size, dtype=np.uint32)
        is_plane = np.zeros(size, dtype=bool)
        for sid, shape in zip(ids, shapes, strict=True):
            bsdf = shape.bsdf()
            if not isinstance(bsdf, (plugins.CourseLocal, plugins.CourseMirror,
                                     plugins.CourseGlass, plugins.CourseEmissive)):
                raise ValueError(
                    f"shape {shape.id()!r} has BSDF {type(bsdf).__name__}; the course integrator "
                    "needs rtfit's course_* materials (use rtfit.to_mitsuba)")
            key = id(bsdf)
            if key not in material_of:
                material_of[key] = len(self.materials)
                self.materials.append(_Material(len(self.materials), bsdf))
            shape_material[sid] = material_of[key]
            if shape.class_name() == "Sphere":
                m = np.array(mi.traverse(shape)["to_world"].matrix, dtype=np.float64)[..., 0]
                centre[:, sid] = m[:3, 3]
                inv_radius[sid] = 1.0 / np.linalg.norm(m[:3, 0])
            if shape.id() in planes:
                m = np.array(mi.traverse(shape)["to_world"].matrix, dtype=np.float64)[..., 0]
                normal = m[:3, 2] / np.linalg.norm(m[:3, 2])
                drop = max(range(3), key=lambda i: (abs(normal[i]), -i))
                plane_u[sid], plane_v[sid] = (i for i in range(3) if i != drop)
                is_plane[sid] = True
        self.shape_material = mi.UInt32(shape_material)
        self.any_plane = bool(is_plane.any())
        self.is_plane = mi.Bool(is_plane)
        self.plane_u = mi.UInt32(plane_u)
        self.plane_v = mi.UInt32(plane_v)
        self.any_sphere = bool(inv_radius.any())
        self.sphere_centre = mi.Point3f(*centre)
        self.sphere_inv_radius = mi.Float(inv_radius)
        self.by_code: dict[int, list[_Material]] = {}
        for m in self.materials:
            self.by_code.setdefault(m.bsdf.code, []).append(m)
        self.codes = mi.UInt32([m.bsdf.code for m in self.materials])
        self.any_checker = any(getattr(m.bsdf, "has_checker", False) for m in self.materials)

        self.points: list[Any] = []
        self.directionals: list[Any] = []
        self.ambient = None
        self.background = None
        for e in scene.emitters():
            if isinstance(e, plugins.CoursePoint):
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


class _Camera:
    """Pinhole camera from a Mitsuba perspective sensor, evaluated in float64 (SPEC 2)."""

    def __init__(self, sensor: mi.Sensor):
        if sensor.class_name() != "PerspectiveCamera":
            raise ValueError(f"the course integrator needs a perspective sensor, "
                             f"not {sensor.class_name()}")
        params = mi.traverse(sensor)
        m = np.array(params["to_world"].matrix, dtype=np.float64)[..., 0]
        self.eye = m[:3, 3]
        self.right = -m[:3, 0] / np.linalg.norm(m[:3, 0])
        self.up = m[:3, 1] / np.linalg.norm(m[:3, 1])
        self.forward = m[:3, 2] / np.linalg.norm(m[:3, 2])
        self.tan_x = math.tan(math.radians(float(params["x_fov"][0])) / 2)

    def directions(self, x: Any, y: Any, width: int, height: int) -> Any:
        tx = self.tan_x
        ty = tx * height / width
        a = (2.0 * x / width - 1.0) * tx
        b = (1.0 - 2.0 * y / height) * ty
        f, r, u = (tuple(float(c) for c in v) for v in (self.forward, self.right, self.up))
        d = [f[i] + a * r[i] + b * u[i] for i in range(3)]
        inv = 1.0 / dr.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        return mi.Vector3f(mi.Float(d[0] * inv), mi.Float(d[1] * inv), mi.Float(d[2] * inv))


def _coprime_step(n: int) -> int:
    for p in (3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47):
        if math.gcd(p, n) == 1:
            return p % n or 1
    return 1


def pixel_samples(width: int, height: int, spp: int, seed: int) -> tuple[Any, Any]:
    """Image positions (x, y) ∈ [0, W] × [0, H] of every sample, pixel-major, in float64.

    One sample: the pixel centre. A square count: jittered k×k strata. Otherwise
    Latin-hypercube strata (x stratum s, y stratum a permutation of s), jittered.
    """
    n = width * height * spp
    idx = dr.arange(mi.UInt32, n)
    pixel = idx // spp if spp > 1 else idx
    px = mi.Float64(pixel % width)
    py = mi.Float64(pixel // width)
    if spp == 1:
        return px + 0.5, py + 0.5
    sub = idx % spp
    rng = mi.PCG32(size=n, initstate=mi.sample_tea_64(idx, dr.opaque(mi.UInt32, seed)),
                   initseq=mi.UInt64(0xDA3E39CB94B95BDB))
    jx = mi.Float64(rng.next_float32())
    jy = mi.Float64(rng.next_float32())
    k = math.isqrt(spp)
    if k * k == spp:
        sx, sy, strata = sub % k, sub // k, k
    else:
        shift = mi.sample_tea_32(pixel, dr.opaque(mi.UInt32, seed))[0] % spp
        sx, sy, strata = sub, (sub * _coprime_step(spp) + shift) % spp, spp
    return px + (mi.Float64(sx) + jx) / strata, py + (mi.Float64(sy) + jy) / strata


class CourseIntegrator(mi.SamplingIntegrator):
    """Mitsuba plugin ``course``: the course's recursive ray tracer (see module docstring)."""

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        self.max_depth = int(props.get("max_depth", 5))
        self.fresnel = str(props.get("fresnel", "schlick"))
        self.branching = str(props.get("branching", "deterministic"))
        if not 0 <= self.max_depth <= 64:
            raise ValueError(f"course: max_depth must be 0..64, not {self.max_depth}")
        if self.fresnel not in FRESNEL_MODES:
            raise ValueError(f"course: fresnel must be schlick or exact, not {self.fresnel!r}")
        if self.branching not in BRANCHING_MODES:
            raise ValueError(f"course: branching must be deterministic or stochastic, "
                             f"not {self.branching!r}")
        self.planes = frozenset(str(props.get("planes", "")).split())
        self.count_rays = False
        self.ray_counts: tuple[Any, Any] | None = None

    # -- Mitsuba's integrator interface -------------------------------------------------
    def render(self, scene: mi.Scene, sensor: Any = 0, seed: Any = 0, spp: int = 0,
               develop: bool = True, evaluate: bool = True) -> mi.TensorXf:
        with dr.suspend_grad():
            image = self.trace(scene, sensor, seed, spp)
            # Evaluate now, whatever ``evaluate`` says: the kernel calls into the scene's
            # ray-tracing structures, which must still exist when it runs.
            dr.eval(image)
        return image

    def render_forward(self, scene: mi.Scene, params: Any, sensor: Any = 0, seed: Any = 0,
                       spp: int = 0) -> mi.TensorXf:
        with dr.resume_grad():
            image = self.trace(scene, sensor, seed, spp)
            dr.forward_to(image)
            return dr.grad(image)

    def render_backward(self, scene: mi.Scene, params: Any, grad_in: mi.TensorXf,
                        sensor: Any = 0, seed: Any = 0, spp: int = 0) -> None:
        with dr.resume_grad():
            image = self.trace(scene, sensor, seed, spp)
            dr.set_grad(image, grad_in)
            dr.enqueue(dr.ADMode.Backward, image)
            dr.traverse(dr.ADMode.Backward)

    def aov_names(self) -> list[str]:
        return []

    def to_string(self) -> str:
        return (f"CourseIntegrator[max_depth={self.max_depth}, fresnel={self.fresnel}, "
                f"branching={self.branching}]")

    # -- the kernel -----------------------------------------------------------------------
    def trace(self, scene: mi.Scene, sensor: Any = 0, seed: Any = 0, spp: int = 0) -> mi.TensorXf:
        """Trace the whole image; returns an (H, W, 3) tensor (not yet evaluated)."""
        if isinstance(sensor, int):
            sensor = scene.sensors()[sensor]
        if spp == 0:
            spp = sensor.sampler().sample_count()
        seed = int(seed[0] if hasattr(seed, "__len__") else seed)
        width, height = (int(v) for v in sensor.film().crop_size())
        tables = _SceneTables(scene, self.planes)
        camera = _Camera(sensor)

        x, y = pixel_samples(width, height, spp, seed)
        direction = camera.directions(x, y, width, height)
        n = width * height * spp
        origin = dr.zeros(mi.Point3f, n) + mi.Point3f(*(float(v) for v in camera.eye))

        L, rays, shadow_rays = self._loop(scene, tables, origin, direction, n, seed)
        if spp > 1:
            L = dr.block_sum(L, spp) / spp
        image = mi.TensorXf(dr.ravel(L), shape=(height, width, 3))
        if self.count_rays:
            self.ray_counts = (rays, shadow_rays)
            dr.schedule(image, rays, shadow_rays)
        return image

    def _loop(self, scene: mi.Scene, t: _SceneTables, origin: Any, direction: Any, n: int,
              seed: int) -> tuple[Any, Any, Any]:
        D = self.max_depth
        has_glass = plugins.GLASS in t.by_code
        has_mirror = plugins.MIRROR in t.by_code
        deterministic = self.branching == "deterministic"
        slots = D + 1 if (has_glass and deterministic) else 1
        max_pops = (2 ** (D + 1) - 1) if slots > 1 else D + 1
        background = (t.background.eval(dr.zeros(mi.SurfaceInteraction3f, 1))
                      if t.background is not None else mi.Color3f(0.0))
        stochastic_glass = has_glass and not deterministic
        flags = mi.RayFlags.Minimal | mi.RayFlags.DetachShape
        if t.any_checker:
            flags |= mi.RayFlags.UV

        zero_w = dr.zeros(mi.Color3f, n)
        stack = [(origin, direction, zero_w + 1.0, dr.zeros(mi.UInt32, n))]
        for _ in range(slots - 1):
            stack.append((dr.zeros(mi.Point3f, n), dr.zeros(mi.Vector3f, n), zero_w,
                          dr.zeros(mi.UInt32, n)))
        sp = dr.zeros(mi.UInt32, n) + 1
        L = dr.zeros(mi.Color3f, n)
        rays = dr.zeros(mi.UInt32, n)
        shadows = dr.zeros(mi.UInt32, n)
        rng = (mi.PCG32(size=n, initstate=mi.sample_tea_64(dr.arange(mi.UInt32, n),
                                                           dr.opaque(mi.UInt32, seed + 1)))
               if stochastic_glass else mi.UInt32(0))

        def pop(sp: Any, stack: list) -> tuple[Any, ...]:
            if slots == 1:
                return stack[0]
            o, d, w, k = stack[0]
            for i in range(1, slots):
                hit = sp == i
                oi, di, wi, ki = stack[i]
                o = dr.select(hit, oi, o)
                d = dr.select(hit, di, d)
                w = dr.select(hit, wi, w)
                k = dr.select(hit, ki, k)
            return o, d, w, k

        def push(sp: Any, stack: list, mask: Any, entry: tuple) -> Any:
            for i in range(slots):
                put = mask & (sp == i) if slots > 1 else mask
                stack[i] = tuple(dr.select(put, new, old)
                                 for new, old in zip(entry, stack[i], strict=True))
            return dr.select(mask, sp + 1, sp)

        def cond(sp, L, rays, shadows, rng, *flat):  # noqa: ANN001, ANN202
            return sp > 0

        def body(sp, L, rays, shadows, rng, *flat):  # noqa: ANN001, ANN202
            stack = [tuple(flat[4 * i:4 * i + 4]) for i in range(slots)]
            sp = sp - 1
            o, d, w, k = pop(sp, stack)
            ray = mi.Ray3f(o, d)
            si = scene.ray_intersect(ray, ray_flags=flags, coherent=False)
            rays += 1
            L += dr.select(si.is_valid(), 0.0, w * background)

            hit = si.is_valid()
            sid = dr.reinterpret_array(mi.UInt32, si.shape)
            mid = dr.gather(mi.UInt32, t.shape_material, sid, hit)
            code = dr.gather(mi.UInt32, t.codes, mid, hit)
            if dr.grad_enabled(o, d):
                self._follow_ray(si, o, d, sid, hit, t)
            N = si.n

            uv = si.uv  # checker coordinates (rtfit's translation puts them in the uv)
            if t.any_plane:  # planes: two world coordinates of the hit point
                on_plane = dr.gather(mi.Bool, t.is_plane, sid, hit)
                iu = dr.gather(mi.UInt32, t.plane_u, sid, hit)
                iv = dr.gather(mi.UInt32, t.plane_v, sid, hit)
                p = si.p
                pu = dr.select(iu == 0, p.x, dr.select(iu == 1, p.y, p.z))
                pv = dr.select(iv == 0, p.x, dr.select(iv == 1, p.y, p.z))
                uv = dr.select(on_plane, mi.Point2f(pu, pv), uv)

            emissive = t.by_code.get(plugins.EMISSIVE, [])
            if emissive:
                is_e = hit & (code == plugins.EMISSIVE)
                radiance = _checker_colour(mid, emissive, uv, "radiance", "radiance2")
                L += dr.select(is_e, w * radiance, 0.0)

            local = t.by_code.get(plugins.LOCAL, [])
            if local:
                is_l = hit & (code == plugins.LOCAL)
                I, nshadow = self._local(scene, t, si, d, mid, local, uv, is_l)
                L += dr.select(is_l, w * I, 0.0)
                shadows += nshadow

            if has_mirror or has_glass:
                child_k = k + 1
                beyond = child_k > D
                R = optics.reflect(d, N)
                wa = dr.zeros(mi.Color3f, dr.width(w))
                is_m = mi.Bool(False)
                if has_mirror:
                    is_m = hit & (code == plugins.MIRROR)
                    kr = _pick(mid, t.by_code[plugins.MIRROR], "kr", mi.Color3f(0.0))
                    wa = dr.select(is_m, w * kr, wa)
                a_mask = is_m
                b_mask = mi.Bool(False)
                wb = dr.zeros(mi.Color3f, dr.width(w))
                Tdir = R
                if has_glass:
                    is_g = hit & (code == plugins.GLASS)
                    eta = _pick(mid, t.by_code[plugins.GLASS], "eta", mi.Float(1.5))
                    eta = dr.select(is_g, eta, 1.5)
                    nrel, Nf = optics.orient_for_refraction(d, N, eta)
                    c, g2 = optics.refraction_terms(d, Nf, nrel)
                    tir = g2 <= 0
                    g = dr.safe_sqrt(g2)
                    if self.fresnel == "schlick":
                        F = optics.fresnel_schlick(nrel, c)
                    else:
                        F = optics.fresnel_exact(nrel, c, dr.maximum(g, _TINY))
                    F = dr.select(tir, 1.0, F)
                    Tdir = dr.normalize(optics.refract(d, Nf, nrel, c, g))
                    if deterministic:
                        wa = dr.select(is_g, w * F, wa)
                        wb = dr.select(is_g, w * (1.0 - F), wb)
                        a_mask |= is_g
                        b_mask = is_g & ~tir
                    else:
                        take_r = tir | (rng.next_float32() < F)
                        a_mask |= is_g & take_r
                        b_mask = is_g & ~take_r
                        wa = dr.select(is_g, w, wa)
                        wb = dr.select(is_g, w, wb)
                # Children beyond the depth limit see the background.
                L += dr.select(beyond & a_mask, wa * background, 0.0)
                L += dr.select(beyond & b_mask, wb * background, 0.0)
                ray_a = si.spawn_ray(R)
                sp = push(sp, stack, a_mask & ~beyond, (ray_a.o, ray_a.d, wa, child_k))
                if has_glass:
                    ray_b = si.spawn_ray(Tdir)
                    sp = push(sp, stack, b_mask & ~beyond, (ray_b.o, ray_b.d, wb, child_k))
            flat = [v for entry in stack for v in entry]
            return (sp, L, rays, shadows, rng, *flat)

        flat0 = [v for entry in stack for v in entry]
        state = dr.while_loop((sp, L, rays, shadows, rng, *flat0), cond, body,
                              label="course", max_iterations=max_pops)
        return state[1], state[2], state[3]

    @staticmethod
    def _follow_ray(si: Any, o: Any, d: Any, sid: Any, hit: Any, t: _SceneTables) -> None:
        """Make the hit point (and a sphere's normal) differentiable in the ray.

        The intersection itself is not differentiated; the tangent plane at the hit
        moves the point exactly to first order: t = (p − o)·N / (d·N).
        """
        p0, n0 = dr.detach(si.p), dr.detach(si.n)
        dist = dr.dot(p0 - o, n0) / dr.select(hit, dr.dot(d, n0), 1.0)
        si.p = dr.select(hit, dr.fma(d, dist, o), p0)
        if t.any_sphere:
            inv_r = dr.gather(mi.Float, t.sphere_inv_radius, sid, hit)
            c = dr.gather(mi.Point3f, t.sphere_centre, sid, hit)
            si.n = dr.select(hit & (inv_r > 0), (si.p - c) * inv_r, n0)

    def _local(self, scene: mi.Scene, t: _SceneTables, si: Any, d: Any, mid: Any,
               items: list[_Material], uv: Any, active: Any) -> tuple[Any, Any]:
        """Ambient plus shadow-tested point and directional lights; no recursion."""
        kd = _checker_colour(mid, items, uv, "kd", "kd2")
        N = si.n
        Ns = dr.select(dr.dot(d, N) < 0, N, -N)
        V = -d
        I = dr.zeros(mi.Color3f, dr.width(kd))
        if t.ambient is not None:
            explicit = [m for m in items if not m.bsdf.ka_follows_kd]
            ka = kd
            if explicit:
                ka = dr.select(_among(mid, explicit),
                               _pick(mid, explicit, "ka", mi.Color3f(0.0)), kd)
            I += ka * t.ambient.radiance
        glossy = any(m.bsdf.glossy for m in items)
        # Picked among all local materials: ks = 0 on the diffuse ones.
        ks = _pick(mid, items, "ks", mi.Color3f(0.0)) if glossy else None
        shininess = _pick(mid, items, "shininess", mi.Float(1.0)) if glossy else None
        nshadow = mi.UInt32(0)

        def add(Ldir: Any, Il: Any, shadow_ray: Any) -> None:
            nonlocal I, nshadow
            NL = dr.dot(Ns, Ldir)
            lit = active & (NL > 0)
            blocked = scene.ray_test(shadow_ray, lit)
            nshadow = nshadow + dr.select(lit, mi.UInt32(1), mi.UInt32(0))
            term = kd * NL
            if ks is not None:
                H = dr.normalize(Ldir + V)
                NH = dr.dot(Ns, H)
                term += ks * dr.select(NH > 0, dr.power(dr.maximum(NH, _TINY), shininess), 0.0)
            I += dr.select(lit & ~blocked, Il * term, 0.0)

        for light in t.points:
            to_light = light.position - si.p
            dist2 = dr.squared_norm(to_light)
            Ldir = to_light * dr.rsqrt(dr.maximum(dist2, _TINY))
            Il = light.intensity
            if light.falloff == "inverse_square":
                Il = Il / dr.maximum(dist2, _TINY)
            add(Ldir, Il, si.spawn_ray_to(light.position))
        for light in t.directionals:
            Ldir = -light.direction
            add(Ldir, light.intensity, si.spawn_ray(Ldir))
        return I, nshadow


def register() -> None:
    """Register the ``course`` integrator for the current Mitsuba variant."""
    mi.register_integrator("course", lambda props: CourseIntegrator(props))
