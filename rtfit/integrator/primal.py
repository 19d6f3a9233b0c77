"""Primal renders: one symbolic Dr.Jit loop in which each lane owns one pixel.

An iteration traces one ray: its nearest hit, what ends there (background, emission,
local illumination) times the ray's weight, and its children. The lane continues with
one child and pushes the other onto a stack in Dr.Jit local memory (``max_depth``
slots); when nothing is left it starts the pixel's next sample, whose camera ray it
generates itself, so lanes never wait for a pixel's samples. With a long light table a
pixel may run on several lanes, each shading a share of the lights. The loop's values
are of the kernel's :class:`~rtfit.integrator.kernel.Reals` (float32, or float64 with
``precision="double"``); the sums it returns are float32.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import drjit as dr
import mitsuba as mi

from rtfit import plugins
from rtfit.integrator import rules
from rtfit.integrator.camera import pixel_shift
from rtfit.integrator.intersect import intersect, spawn
from rtfit.integrator.kernel import Chunk, Context, Kernel, Reals

_PENDING: dict[tuple[str, type], type] = {}


def _pending_type(real: Reals) -> type:
    """A pending ray on a lane's local-memory stack (one class per Mitsuba variant and
    precision)."""
    key = (mi.variant(), real.Float)
    if key not in _PENDING:
        class Pending:
            DRJIT_STRUCT = {"o": real.Point3, "d": real.Vector3, "w": real.Color3,
                            "k": mi.UInt32}

            def __init__(self, o: Any = None, d: Any = None, w: Any = None, k: Any = None):
                self.o, self.d, self.w, self.k = o, d, w, k

        _PENDING[key] = Pending
    return _PENDING[key]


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
    Pending = _pending_type(R)
    stack = dr.alloc_local(Pending, D) if branching else None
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

    def cond(s: LoopState) -> Any:
        return s.alive

    def body(s: LoopState) -> tuple[LoopState]:
        o, d, w, k, alive = s.o, s.d, s.w, s.k, s.alive
        sub = sub0 if s.sub is None else s.sub
        stack, sp = s.stack, s.sp
        key = (key0 if s.key0 is None else s.key0, key1 if s.key1 is None else s.key1)
        hit = intersect(K, o, d, alive, coherent=not (branching or multi))
        owner = ctx.owner(alive)
        s.rays += dr.select(owner, 1, 0)
        code = K.codes(hit.valid, hit.mid)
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
        more = a.mask | b.mask
        if stack is not None:
            push = a.mask & b.mask

            def write() -> tuple:
                stack.write(Pending(ob, b.d, b.w, kc), sp, push)
                return ()

            rules.when(ctx, push, write, ())
            sp = dr.select(push, sp + 1, sp)
            pop = ~more & (sp > 0) & alive
            sp = dr.select(pop, sp - 1, sp)

            def read() -> tuple:
                e = stack.read(sp, pop)
                return e.o, e.d, e.w, e.k

            e = rules.when(ctx, pop, read, (
                dr.zeros(R.Point3, lanes), dr.zeros(R.Vector3, lanes),
                dr.zeros(R.Color3, lanes), dr.zeros(mi.UInt32, lanes)))
            next_o = dr.select(pop, e[0], next_o)
            next_d = dr.select(pop, e[1], next_d)
            next_w = dr.select(pop, e[2], next_w)
            kc = dr.select(pop, e[3], kc)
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
            if stack is not None:
                sp = dr.select(again, 0, sp)
            if not K.deterministic:
                n0, n1 = rules.sample_key(pixel, sub)
                s.key0 = dr.select(again, n0, s.key0)
                s.key1 = dr.select(again, n1, s.key1)
            done &= ~again
            s.sub = sub
        s.o, s.d, s.w, s.k, s.alive, s.L = next_o, next_d, next_w, kc, alive & ~done, L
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
