"""Primal renders: one symbolic Dr.Jit loop in which each lane owns one pixel.

An iteration traces one ray: its nearest hit, what ends there (background, emission,
local illumination) times the ray's weight, and its children. The lane continues with
one child and pushes the other onto a stack in Dr.Jit local memory (``max_depth``
slots); when nothing is left it starts the pixel's next sample, whose camera ray it
generates itself, so lanes never wait for a pixel's samples. With a long light table a
pixel may run on several lanes, each shading a share of the lights. The loop's values
are of the kernel's :class:`~rtfit.integrator.kernel.Reals` (float32, or float64 with
``precision="double"``); the sums it returns are float32.

With ``prefilter`` (analytic scenes with a checker, float32), each ray also carries its
differentials over the sample's cell, from the camera through every mirror and glass
hit to first order, and a checker reads the share of the cell's parallelogram on its
odd squares (:func:`~rtfit.integrator.footprint.cell_share`) instead of the one point;
a ray whose cell a sphere's rim crosses shares its weight with a twin on the rim's
other side (:func:`_rim_twin`). The image is then continuous in what moves the
checker's borders and the spheres' rims, seen directly and through mirrors and glass
(where cells are small enough to map onto the checker), and its samples' mean keeps
the pixel's integral where the cells map affinely onto the checker.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import drjit as dr
import mitsuba as mi

from rtfit import optics, plugins
from rtfit.integrator import footprint, intersect, limits, rules
from rtfit.integrator.camera import pixel_shift, sample_offset
from rtfit.integrator.intersect import search, spawn
from rtfit.integrator.kernel import Chunk, Context, Kernel, Reals

_PENDING: dict[tuple[str, type], type] = {}


def _pending_type(real: Reals, differentials: bool) -> type:
    """A pending ray on a lane's local-memory stack, with its differentials if asked (one
    class per Mitsuba variant, precision and layout)."""
    key = (mi.variant(), real.Float, differentials)
    if key not in _PENDING:
        fields = {"o": real.Point3, "d": real.Vector3, "w": real.Color3, "k": mi.UInt32}
        if differentials:  # (the twin flag a UInt32: a Bool in local memory fails to compile)
            fields |= dict.fromkeys(_DIFFERENTIALS, real.Vector3) | {"twin": mi.UInt32}

        class Pending:
            DRJIT_STRUCT = fields

            def __init__(self, **values: Any):
                for name in fields:
                    setattr(self, name, values.get(name))

        _PENDING[key] = Pending
    return _PENDING[key]


#: a ray's differentials over one sample cell: origin and direction, along x and along y
_DIFFERENTIALS = ("dox", "ddx", "doy", "ddy")


def _cell(K: Kernel) -> float:
    """A sample's cell along each image axis, in pixels (its area: 1/spp of a pixel)."""
    return 1.0 / math.sqrt(K.spp)


def _camera_differentials(K: Kernel, d: Any) -> tuple[Any, ...]:
    """(dox, ddx, doy, ddy) of a camera ray along ``d``: its direction's change over one
    cell (d = v/|v|, v = forward + a·right + b·up, |v| = 1/(d·forward))."""
    cam, cell = K.camera, _cell(K)
    tx = mi.Float(cam.tan_x)
    ty = tx * (cam.height / cam.width)
    d = mi.Vector3f(d)
    scale = dr.dot(d, mi.Vector3f(cam.forward)) * cell
    right, up = mi.Vector3f(cam.right), mi.Vector3f(cam.up)
    ddx = (scale * (2.0 * tx / cam.width)) * (right - d * dr.dot(d, right))
    ddy = (scale * (-2.0 * ty / cam.height)) * (up - d * dr.dot(d, up))
    zero = dr.zeros(mi.Vector3f, dr.width(d))
    return zero, ddx, zero, ddy


def _to_cell_centre(K: Kernel, pixel: Any, sub: Any, shift: Any) -> Any:
    """From a sample to its cell's centre, in cells along x and y: its cell of the k×k
    grid (a square count k² of samples: the cells tile the pixel, so that their box
    filters sum to its integral), else 0 (the cell centred on the sample)."""
    k = math.isqrt(K.spp)
    if k * k != K.spp:
        return dr.zeros(mi.Vector2f, dr.width(pixel))
    x, y = sample_offset(pixel, sub, K.spp, K.seed, shift)
    x, y = x * k, y * k
    return mi.Vector2f(dr.floor(x) + 0.5 - x, dr.floor(y) + 0.5 - y)


def _prefiltered(K: Kernel, found: Any, d: Any, diffs: tuple[Any, ...]
                 ) -> tuple[Any, Any, Any]:
    """The cell's parallelogram at the hit along the texture axes (its two sides), and
    both children's differentials (dox, ddx, doy, ddy) each: the rays' differentials
    carried to the hit's tangent plane and through the mirror's or the glass's rule to
    first order (Igehy 1999)."""
    hit = found.hit
    N = hit.N  # outward (spheres), the flat's normal
    cos = dr.dot(d, N)
    cos = dr.select(dr.abs(cos) > limits.TINY, cos, limits.TINY)
    sphere = found.radius > 0
    inv_r = dr.select(sphere, dr.rcp(dr.maximum(found.radius, limits.TINY)), 0.0)
    eta = rules.pick(Context(), hit.mid, K.t.by_code.get(plugins.GLASS, []), "eta",
                     mi.Float(1.5))
    n, Nf = optics.orient_for_refraction(d, N, eta)
    c = -dr.dot(d, Nf)
    g = dr.safe_sqrt(n * n + c * c - 1.0)
    sides, a, b = [], [], []
    for dO, dD in (diffs[:2], diffs[2:]):
        dP = dr.fma(dD, hit.t, dO)
        dP = dr.fma(d, -dr.dot(dP, N) / cos, dP)  # onto the tangent plane
        dN = dP * inv_r  # (0 on flats)
        dNf = dr.select(dr.dot(Nf, N) < 0, -dN, dN)
        dcos = dr.dot(dD, N) + dr.dot(d, dN)
        a += [dP, dD - 2.0 * (dcos * N + dr.dot(d, N) * dN)]
        dc = -(dr.dot(dD, Nf) + dr.dot(d, dNf))
        dg = c * dc / dr.maximum(g, limits.TINY)
        b += [dP, (dD + (dc - dg) * Nf + (c - g) * dNf) / n]
        if hit.uv is not None:
            sides.append(intersect.uv_change(K, found.pid, dP))
    return (tuple(sides) if sides else None), tuple(a), tuple(b)


def _rim_twin(K: Kernel, o: Any, d: Any, diffs: tuple[Any, ...]) -> tuple[Any, ...]:
    """The sphere whose rim lies within the ray's cell (the nearest in units of the
    cell's half-extent h across the rim; limits.NONE if none), the share of the ray's
    weight the ray keeps, the twin's direction (the ray turned to the rim's other side,
    as far from it), and the ray's distance along itself to the rim and from the sphere.

    The ray and its twin see either side of the rim, each weighted by the share of the
    cell on its side, c = clip(½ − g/(2h)) for the sphere's side (g: the ray's distance
    from the sphere, > 0 outside): as c(−g) = 1 − c(g), a ray at g and one at −g together
    weigh each side's radiance as the samples on that side do, so the band's integral is
    kept, and the image changes continuously as the rim moves across the samples."""
    n = dr.width(o)
    best = dr.full(mi.UInt32, limits.NONE, n)
    closest = dr.full(mi.Float, 1.0, n)
    g_best, h_best = dr.zeros(mi.Float, n), dr.ones(mi.Float, n)
    t_best = dr.zeros(mi.Float, n)
    out_best = dr.zeros(mi.Vector3f, n)
    dox, ddx, doy, ddy = diffs
    width_at = footprint.half_width_at([(dox, ddx), (doy, ddy)])
    for i, sph, g, _, tc, _, out, outside, _ in footprint.rims(K, o, d, width_at, 0):
        h = 0.5 * (dr.abs(dr.dot(out, dr.fma(ddx, tc, dox)))
                   + dr.abs(dr.dot(out, dr.fma(ddy, tc, doy))))
        q = dr.abs(g) / dr.maximum(h, limits.TINY)
        ok = outside & (tc > 0) & (h > 0) & (h < footprint.LARGEST * sph.radius) & (q < closest)
        best = dr.select(ok, i, best)
        closest = dr.select(ok, q, closest)
        g_best, h_best = dr.select(ok, g, g_best), dr.select(ok, h, h_best)
        t_best, out_best = dr.select(ok, tc, t_best), dr.select(ok, out, out_best)
    c = dr.clip(0.5 - g_best / (2.0 * h_best), 0.0, 1.0)
    keep = dr.select(g_best < 0, c, 1.0 - c)
    twin = dr.normalize(dr.fma(out_best, -2.0 * g_best / dr.maximum(t_best, limits.TINY), d))
    return best, keep, twin, t_best, g_best


@dataclass
class LoopState:
    """What a lane carries from one iteration to the next.

    Only what the body changes is loop state (None fields are not): an unchanged state
    variable makes Dr.Jit trace the body twice, and the first trace's local-memory
    writes would stay in the kernel. The stack is loop state for the same reason.
    """

    o: Any  # the ray traced next
    d: Any
    w: Any  # its weight
    k: Any  # its depth
    alive: Any
    L: Any  # radiance summed over the pixel's samples
    rays: Any  # nearest-hit rays traced
    sp: Any = None  # stack pointer (deterministic branching at glass)
    stack: Any = None
    shadows: Any = None  # shadow rays traced (scenes with local materials)
    sub: Any = None  # the sample (several samples per lane)
    key0: Any = None  # the sample's key (stochastic branching)
    key1: Any = None
    dox: Any = None  # the ray's differentials (prefiltered renders: _DIFFERENTIALS)
    ddx: Any = None
    doy: Any = None
    ddy: Any = None
    centre: Any = None  # from the sample to its cell's centre (several samples per lane)
    twin: Any = None  # the ray is a rim's twin, which adds no twin (prefiltered renders)


def primal(K: Kernel, lanes: int, pixel0: int, s0: int, s1: int,
           ray_cap: int = 0, rows: Any = None, unit: int = 1,
           chunks: int = 1) -> tuple[Any, Any, Any]:
    """Radiance summed over samples s0..s1-1 of pixels pixel0.., and ray counts, per pixel.

    With ``rows`` (a UInt32 array of the first pixels of blocks of ``unit`` pixels), the
    pixels are those blocks' pixels. With ``chunks`` > 1 each pixel runs on that many
    lanes, each tracing the pixel's rays but shading only its share of the light table;
    their sums are added up at the end. ``ray_cap`` > 0 stops a lane after that many
    rays (the ray-tree probe).
    """
    D = K.D
    multi = s1 - s0 > 1
    branching = K.t.has_glass and K.deterministic and D > 0
    R = K.real
    filtered = K.settings.prefilter and K.t.any_checker and K.t.analytic
    twins = filtered and bool(K.t.spheres)
    Pending = _pending_type(R, filtered)
    slots = (D if branching else 0) + (D + 1 if twins else 0)
    stack = dr.alloc_local(Pending, slots) if slots else None
    bg = K.background
    pixels = lanes
    lane = dr.arange(mi.UInt32, lanes)
    ctx = Context()
    if chunks > 1:
        lanes = pixels * chunks
        share = -(-K.t.n_lights // chunks)
        slot = dr.arange(mi.UInt32, lanes)
        # Pixel-major: a SIMD packet's lanes trace the same few pixels.
        lane, part = slot // chunks, slot % chunks
        first = part * share
        ctx = Context(chunk=Chunk(first, dr.minimum(first + share, K.t.n_lights), part == 0))
    if rows is None:
        pixel = lane + dr.opaque(mi.UInt32, pixel0)
    else:
        pixel = dr.gather(mi.UInt32, rows, lane // unit) + lane % unit
    sub0 = sub = dr.zeros(mi.UInt32, lanes) + dr.opaque(mi.UInt32, s0)
    last = dr.opaque(mi.UInt32, s1)
    # The pixel's share of the sample pattern, once before the loop.
    shift = pixel_shift(pixel, K.spp, K.seed) if multi else None
    o, d = K.camera_ray(pixel, sub, shift)
    key0, key1 = rules.sample_key(pixel, sub) if not K.deterministic else (mi.UInt32(0),) * 2
    start = LoopState(o, d, dr.full(R.Color3, 1.0, lanes), dr.zeros(mi.UInt32, lanes),
                      dr.full(mi.Bool, True, lanes), dr.zeros(R.Color3, lanes),
                      dr.zeros(mi.UInt64, lanes))
    if stack is not None:
        start.sp, start.stack = dr.zeros(mi.UInt32, lanes), stack
    if K.t.by_code.get(plugins.LOCAL):
        start.shadows = dr.zeros(mi.UInt64, lanes)
    if multi:
        start.sub = sub
    if not K.deterministic:
        start.key0, start.key1 = key0, key1
    if filtered:
        start.dox, start.ddx, start.doy, start.ddy = _camera_differentials(K, d)
        if multi:
            start.centre = _to_cell_centre(K, pixel, sub, shift)
        if twins:
            start.twin = dr.full(mi.Bool, False, lanes)

    def cond(s: LoopState) -> Any:
        return s.alive

    def body(s: LoopState) -> tuple[LoopState]:
        o, d, w, k, alive = s.o, s.d, s.w, s.k, s.alive
        sub = sub0 if s.sub is None else s.sub
        stack, sp = s.stack, s.sp
        key = (key0 if s.key0 is None else s.key0, key1 if s.key1 is None else s.key1)
        coherent = not (branching or multi)
        if filtered:
            diffs = tuple(getattr(s, name) for name in _DIFFERENTIALS)
            found = search(K, o, d, alive, coherent)
            hit = found.hit
            code = K.codes(hit.valid, hit.mid)
            sides, diff_a, diff_b = _prefiltered(K, found, d, diffs)
            if sides is not None:
                ax, ay = sides
                centre = 0.0 if s.centre is None else s.centre.x * ax + s.centre.y * ay
                hit.uv_box = (centre, ax, ay)
        else:
            hit = intersect.intersect(K, o, d, alive, coherent)
            code = K.codes(hit.valid, hit.mid)
        if twins:
            rim, keep, twin_d, t_rim, g = _rim_twin(K, o, d, diffs)
            # (the rim is seen: the ray hits its sphere first, or passes it unblocked)
            seen = dr.select(g < 0, found.pid == rim, ~(hit.valid & (hit.t < t_rim)))
            twinned = alive & ~s.twin & (rim != limits.NONE) & seen
            twin_w = w * (1.0 - keep)
            w = dr.select(twinned, w * keep, w)
        owner = ctx.owner(alive)
        s.rays += dr.select(owner, 1, 0)
        Lh, ns = rules.radiance(K, ctx, hit, d, w, alive, code)
        L = s.L + Lh
        if s.shadows is not None:
            s.shadows += mi.UInt64(ns)
        a, b = rules.children(K, ctx, hit, d, w, k, key, alive, code)
        kc = k + 1
        for child in (a, b):
            end = rules.ends(K, child, kc)
            L += rules.terminate(child.w, bg, end & owner)
            child.mask &= ~end
        oa = spawn(hit, a.d)
        ob = spawn(hit, b.d)
        # Continue with a; keep b for later when both exist.
        next_o = dr.select(a.mask, oa, ob)
        next_d = dr.select(a.mask, a.d, b.d)
        next_w = dr.select(a.mask, a.w, b.w)
        if filtered:
            next_diffs = [dr.select(a.mask, x, y) for x, y in zip(diff_a, diff_b, strict=True)]
        more = a.mask | b.mask
        next_twin = None
        if stack is not None:
            def pending(o: Any, d: Any, w: Any, k: Any, diffs: Any, twin: int) -> Any:
                if not filtered:
                    return Pending(o=o, d=d, w=w, k=k)
                return Pending(o=o, d=d, w=w, k=k, twin=dr.full(mi.UInt32, twin, lanes),
                               **dict(zip(_DIFFERENTIALS, diffs, strict=True)))

            pushes = [(a.mask & b.mask, pending(ob, b.d, b.w, kc, filtered and diff_b, 0))]
            if twins:
                pushes.append((twinned, pending(o, twin_d, twin_w, k, diffs, 1)))
            for push, ray in pushes:

                def write(push: Any = push, ray: Any = ray, at: Any = sp) -> tuple:
                    stack.write(ray, at, push)
                    return ()

                rules.when(ctx, push, write, ())
                sp = dr.select(push, sp + 1, sp)
            pop = ~more & (sp > 0) & alive
            sp = dr.select(pop, sp - 1, sp)

            def read() -> tuple:
                e = stack.read(sp, pop)
                return (e.o, e.d, e.w, e.k,
                        *((e.twin, *(getattr(e, name) for name in _DIFFERENTIALS))
                          if filtered else ()))

            e = rules.when(ctx, pop, read, (
                dr.zeros(R.Point3, lanes), dr.zeros(R.Vector3, lanes),
                dr.zeros(R.Color3, lanes), dr.zeros(mi.UInt32, lanes),
                *((dr.zeros(mi.UInt32, lanes),
                   *(dr.zeros(R.Vector3, lanes) for _ in _DIFFERENTIALS)) if filtered else ())))
            next_o = dr.select(pop, e[0], next_o)
            next_d = dr.select(pop, e[1], next_d)
            next_w = dr.select(pop, e[2], next_w)
            kc = dr.select(pop, e[3], kc)
            if filtered:
                next_twin = pop & (e[4] > 0)
                next_diffs = [dr.select(pop, x, y) for x, y in zip(e[5:], next_diffs,
                                                                   strict=True)]
            more |= pop
        done = alive & ~more
        if ray_cap:
            done |= alive & (s.rays >= ray_cap)
        if multi:  # the pixel's next sample
            sub = dr.select(done, sub + 1, sub)
            again = done & (sub < last)
            co, cd = rules.when(ctx, again, lambda: K.camera_ray(pixel, sub, shift),
                                (dr.zeros(R.Point3, lanes), dr.zeros(R.Vector3, lanes)))
            next_o = dr.select(again, co, next_o)
            next_d = dr.select(again, cd, next_d)
            next_w = dr.select(again, 1.0, next_w)
            kc = dr.select(again, 0, kc)
            if filtered:
                cam = _camera_differentials(K, cd)
                next_diffs = [dr.select(again, x, y) for x, y in zip(cam, next_diffs,
                                                                     strict=True)]
                s.centre = dr.select(again, _to_cell_centre(K, pixel, sub, shift), s.centre)
            if stack is not None:
                sp = dr.select(again, 0, sp)
            if not K.deterministic:
                n0, n1 = rules.sample_key(pixel, sub)
                s.key0 = dr.select(again, n0, s.key0)
                s.key1 = dr.select(again, n1, s.key1)
            done &= ~again
            s.sub = sub
        s.o, s.d, s.w, s.k, s.alive, s.L = next_o, next_d, next_w, kc, alive & ~done, L
        if filtered:
            s.dox, s.ddx, s.doy, s.ddy = next_diffs
        if twins:
            s.twin = next_twin
        if stack is not None:
            s.sp = sp
        return (s,)

    (end,) = dr.while_loop((start,), cond, body, label="course")
    L = mi.Color3f(end.L) if R.double else end.L  # the image in float32
    sums = (L, end.rays, end.shadows if end.shadows is not None
            else dr.zeros(mi.UInt64, lanes))
    if chunks == 1:
        return sums
    dr.eval(sums)  # one kernel for the three (block_sum evaluates its input alone)
    return tuple(dr.block_sum(x, chunks) for x in sums)
