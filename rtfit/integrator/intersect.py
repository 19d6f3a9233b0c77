"""The course's intersection rule: the nearest hit with t > 0 along a ray, and shadow tests.

Analytic primitives (:mod:`rtfit.integrator.tables`) are tested one after the other
in the kernel; on Embree scenes ``scene.ray_intersect`` finds hits on the bounded
shapes and the planes are still tested analytically. A hit point is refined onto its
surface, so that its error along the normal does not grow with the ray's length.

Secondary rays start at the hit point moved along the geometric normal, towards the
side the new ray travels, by ``RAY_EPSILON · s``, ``s`` the largest coordinate
magnitude of the hit point or the sphere's radius, if larger: a relative offset, so
that a uniformly scaled scene renders like the original (the C++ reference program
uses the same rule). ``ray_offset="mitsuba"`` uses Mitsuba's own rule,
(1 + max|p|) · 1500 · 2⁻²⁴, with which stock Mitsuba renders are made.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import drjit as dr
import mitsuba as mi

from rtfit.integrator import limits, shapes
from rtfit.integrator.kernel import Context, Kernel
from rtfit.integrator.tables import Flat


@dataclass
class Hit:
    valid: Any
    t: Any
    mid: Any
    N: Any  # geometric front normal
    p: Any
    uv: Any
    offset: Any  # how far secondary rays start off the surface
    #: derivative renders: the sample's footprint at the hit (half-width, world units),
    #: and its half-extents along the texture axes (:mod:`~rtfit.integrator.footprint`)
    width: Any = None
    uv_width: Any = None
    #: derivative renders: the hit's change over one sample spacing along the image's x
    #: and y (world units), and the sample's distances from the image's sides (pixels;
    #: :func:`~rtfit.integrator.footprint.side_share`); None without them
    cell: Any = None
    #: derivative renders: per lane, whose rim's twin it is or descends from
    #: (:attr:`~rtfit.integrator.footprint.Silhouettes.kind`), which decides whether it
    #: reads a checker box-filtered over the footprint (None if none)
    twin: Any = None
    #: derivative renders: the texture coordinates' change over one pixel along the
    #: image's x and y; with it an emitter's checker borders' motion goes to the borders'
    #: pixels (:func:`~rtfit.integrator.footprint.border_shares`); None without it
    uv_rate: Any = None
    #: prefiltered primal renders: the sample's cell on the texture, a parallelogram (its
    #: centre's offset from ``uv``, and its two sides), over which the checker is read
    #: (:func:`~rtfit.integrator.footprint.cell_share`); None without
    uv_box: Any = None


@dataclass
class Found:
    """A detached search's hit, and what re-attaching its derivatives needs."""

    hit: Hit
    pid: Any  # primitive index: spheres first, then flats and planes
    centre: Any  # the sphere's centre
    radius: Any  # the sphere's radius, 0 on a flat hit
    h: Any  # a flat's n·p0


def spawn(hit: Hit, d: Any) -> Any:
    """Origin of a secondary ray along ``d``: the hit moved to ``d``'s side."""
    mag = dr.mulsign(dr.detach(hit.offset), dr.dot(dr.detach(hit.N), d))
    return dr.fma(mag, dr.detach(hit.N), hit.p)


def ray_offset(K: Kernel, p: Any, radius: Any) -> Any:
    """How far secondary rays start off a hit at ``p`` (a sphere's ``radius``, 0 if flat)."""
    from rtfit.integrator.rules import offset_rule  # (rules imports this module)

    extent = dr.max(dr.abs(dr.detach(p)))
    if K.settings.ray_offset == "mitsuba":
        return offset_rule((1.0 + extent) * limits.MITSUBA_RAY_EPSILON, K.settings)
    return offset_rule(dr.maximum(extent, radius) * limits.RAY_EPSILON, K.settings)


def intersect(K: Kernel, o: Any, d: Any, active: Any, coherent: bool = False) -> Hit:
    """The nearest hit along the ray (o, d).

    With derivatives, the search runs detached and the hit is re-attached to first
    order through the surface's equation (:func:`attach`): the same values, and
    derivatives of t, p and N that are exact, at the cost of a few operations
    instead of differentiating every primitive's test.
    """
    if not (K.geometry_grad or dr.grad_enabled(o, d)):
        return search(K, o, d, active, coherent).hit
    with dr.suspend_grad():
        found = search(K, dr.detach(o), dr.detach(d), active, coherent)
    return attach(K, Context(), found, o, d)


def search(K: Kernel, o: Any, d: Any, active: Any, coherent: bool) -> Found:
    """The nearest hit and its primitive."""
    t_, R = K.t, K.real
    n = dr.width(active)
    inf = dr.full(R.Float, dr.inf, n)
    hit = Hit(valid=dr.full(mi.Bool, False, n), t=inf, mid=dr.zeros(mi.UInt32, n),
              N=dr.zeros(R.Vector3, n), p=dr.zeros(R.Point3, n),
              uv=dr.zeros(R.Point2, n) if t_.any_checker else None,
              offset=dr.zeros(R.Float, n))
    pid = dr.full(mi.UInt32, limits.NONE, n)
    centre = dr.zeros(R.Point3, n)
    radius = dr.zeros(R.Float, n)  # a sphere's radius, or 0 on a flat hit
    h = dr.zeros(R.Float, n)
    embree = mi.Bool(False)
    if t_.embree is not None:
        embree, radius = _embree_hit(K, hit, o, d, active, coherent)
    for i, s in enumerate(t_.spheres):
        t, ok = _sphere_t(o, d, s.centre, s.radius)
        ok &= t < hit.t
        hit.valid |= ok
        hit.t = dr.select(ok, t, hit.t)
        hit.mid = dr.select(ok, s.mid, hit.mid)
        pid = dr.select(ok, i, pid)
        centre = dr.select(ok, s.centre, centre)
        radius = dr.select(ok, s.radius, radius)
    first_flat = len(t_.spheres)
    for i, f in enumerate(t_.flat_primitives):
        t, ok, uv = _flat_t(o, d, f, None if hit.uv is None else type(hit.uv))
        ok &= t < hit.t
        hit.valid |= ok
        hit.t = dr.select(ok, t, hit.t)
        hit.mid = dr.select(ok, f.mid, hit.mid)
        pid = dr.select(ok, first_flat + i, pid)
        hit.N = dr.select(ok, f.normal, hit.N)
        h = dr.select(ok, f.h, h)
        radius = dr.select(ok, 0.0, radius)
        embree &= ~ok
        if uv is not None:
            hit.uv = dr.select(ok, uv, hit.uv)
    if first_flat or t_.flats or t_.planes:
        # Refine onto the surface: the error along N no longer grows with |o| + t.
        mine = hit.valid & ~embree
        p = dr.fma(d, hit.t, o)
        if t_.spheres:
            on_sphere = mine & (radius > 0)
            N = dr.normalize(p - centre)
            hit.N = dr.select(on_sphere, N, hit.N)
            p = dr.select(on_sphere, dr.fma(N, radius, centre), p)
        flat = mine & (pid >= first_flat)
        p = dr.select(flat, p - (dr.dot(hit.N, p) - h) * hit.N, p)
        hit.p = dr.select(mine, p, hit.p)
    hit.offset = ray_offset(K, hit.p, radius)
    return Found(hit, pid, centre, radius, h)


def _embree_hit(K: Kernel, hit: Hit, o: Any, d: Any, active: Any,
                coherent: bool) -> tuple[Any, Any]:
    """Embree's nearest hit on the bounded shapes into ``hit``; which lanes it found, and
    the sphere radius of each (0 elsewhere)."""
    e = K.t.embree
    ray = mi.Ray3f(o, d)
    if not e.complete:  # shapes the tables do not describe: Mitsuba's surface interaction
        si = K.scene.ray_intersect(ray, ray_flags=K.flags, coherent=coherent, active=active)
        sid = dr.reinterpret_array(mi.UInt32, si.shape)
        kind = dr.gather(mi.UInt32, e.shape_kind, sid, si.is_valid())
        embree = si.is_valid() & (kind != shapes.PLANE)  # planes are found analytically
        hit.N, hit.p, t = mi.Vector3f(si.n), mi.Point3f(si.p), si.t
        if hit.uv is not None:
            hit.uv = si.uv
    else:
        pi = K.scene.ray_intersect_preliminary(ray, coherent=coherent, active=active)
        sid = dr.reinterpret_array(mi.UInt32, pi.shape)
        kind = dr.gather(mi.UInt32, e.shape_kind, sid, pi.is_valid())
        embree = pi.is_valid() & (kind != shapes.PLANE)  # planes are found analytically
        on_sphere = embree & (kind == shapes.SPHERE)
        on_mesh = embree & (kind == shapes.MESH)
        p = dr.fma(d, pi.t, o)
        # Onto the surface, as for analytic hits: a sphere's point from its normal, a
        # face's point moved along its normal onto its plane.
        c = dr.gather(mi.Point3f, e.shape_centre, sid, on_sphere)
        Ns = dr.normalize(p - c)
        face = dr.gather(mi.UInt32, e.shape_face, sid, on_mesh) + pi.prim_index
        Nf = dr.gather(mi.Vector3f, e.face_normal, face, on_mesh) if e.faces else Ns
        hf = dr.gather(mi.Float, e.face_h, face, on_mesh) if e.faces else 0.0
        r = dr.gather(mi.Float, e.shape_radius, sid, on_sphere)
        hit.N = mi.Vector3f(dr.select(on_sphere, Ns, Nf))
        hit.p = mi.Point3f(dr.select(on_sphere, dr.fma(Ns, r, c), p - (dr.dot(Nf, p) - hf) * Nf))
        if hit.uv is not None and e.faces:
            b = pi.prim_uv
            uv = (dr.gather(mi.Point2f, e.face_uv0, face, on_mesh)
                  + b.x * dr.gather(mi.Vector2f, e.face_du, face, on_mesh)
                  + b.y * dr.gather(mi.Vector2f, e.face_dv, face, on_mesh))
            hit.uv = dr.select(on_mesh, uv, hit.uv)
        t = pi.t
    hit.valid = mi.Bool(embree)  # a copy: ``embree`` changes in place below
    hit.t = dr.select(embree, t, dr.inf)
    hit.mid = dr.gather(mi.UInt32, e.shape_mid, sid, embree)
    return embree, dr.gather(mi.Float, e.shape_radius, sid, embree)


def attach(K: Kernel, ctx: Context, found: Found, o: Any, d: Any,
           traced: tuple[Any, Any] | None = None) -> Hit:
    """The hit ``found`` detached, with first-order derivatives in the ray and the shape.

    A surface f(p) = 0 moves the hit by dt = −f_lin / (N·d), with f_lin the
    linearised f at the hit for the perturbed ray o + δo, d + δd and shape: sphere
    f = N·(p − c) − r, flat f = n·p − h. Every added term is zero in value, unless
    ``traced`` gives the ray the hit was found for: then (o, d) is a nearby ray, and
    the hit moves to first order in value.
    """
    hit, pid, radius = found.hit, found.pid, found.radius
    o0, d0 = (dr.detach(o), dr.detach(d)) if traced is None else traced
    p0, N0, t0 = hit.p, hit.N, hit.t
    delta = (o - o0) + t0 * (d - d0)
    f = dr.dot(N0, delta)
    on_sphere = radius > 0
    n = dr.width(radius)
    dc = dr.zeros(mi.Vector3f, n)
    dN = dr.zeros(mi.Vector3f, n)
    if K.geometry_grad:
        dr_ = dr.zeros(mi.Float, n)
        dh = dr.zeros(mi.Float, n)
        for i, s in enumerate(K.t.spheres):
            mine = pid == i
            c, r = ctx.value(s, "centre"), ctx.value(s, "radius")
            dc = dr.select(mine, c - dr.detach(c), dc)
            dr_ = dr.select(mine, r - dr.detach(r), dr_)
        first_flat = len(K.t.spheres)
        for i, fl in enumerate(K.t.flat_primitives):
            mine = pid == first_flat + i
            normal, h = ctx.value(fl, "normal"), ctx.value(fl, "h")
            dN = dr.select(mine, normal - dr.detach(normal), dN)
            dh = dr.select(mine, h - dr.detach(h), dh)
        f = f + dr.select(on_sphere, -dr.dot(N0, dc) - dr_, dr.dot(dN, p0) - dh)
        dN = dr.select(on_sphere, -N0 * (dr_ / dr.maximum(radius, limits.TINY)), dN)
    cos = dr.dot(N0, d0)
    cos = dr.select(dr.abs(cos) > limits.TINY, cos, limits.TINY)
    dt = -f / cos
    p = p0 + delta + dt * d0
    # A sphere's normal turns with the point: N = (p − c)/r.
    N = N0 + dN + dr.select(on_sphere, ((p - p0) - dc) / dr.maximum(radius, limits.TINY), 0.0)
    uv = hit.uv
    if uv is not None:  # texture coordinates move with the point (in value for ``traced``)
        mapped = _uv_map(K, ctx, pid, p)
        uv = uv + (mapped - (dr.detach(mapped) if traced is None else _uv_map(K, ctx, pid, p0)))
    return Hit(hit.valid, t0 + dt, hit.mid, dr.select(hit.valid, N, N0),
               dr.select(hit.valid, p, p0), uv, hit.offset)


def _uv_map(K: Kernel, ctx: Context, pid: Any, p: Any, change: bool = False) -> Any:
    """The texture mapping of the flat ``pid`` at ``p`` (0 elsewhere), differentiable in
    the point and the flat; with ``change``, how it changes with its point moving by
    ``p`` along it (0 on disks too, whose mapping is not linear)."""
    first_flat = len(K.t.spheres)
    out = dr.zeros(mi.Vector2f, dr.width(pid))
    for i, f in enumerate(K.t.flat_primitives):
        if f.kind == "plane":
            mapped = mi.Vector2f(p[f.axes[0]], p[f.axes[1]])
        elif f.du is not None and f.kind != "disk":
            q = p if change else p - ctx.value(f, "origin")
            mapped = dr.dot(q, ctx.value(f, "A")) * f.du + dr.dot(q, ctx.value(f, "B")) * f.dv
        else:
            continue
        out = dr.select(pid == first_flat + i, mapped, out)
    return out


def uv_change(K: Kernel, pid: Any, dp: Any) -> Any:
    """How a flat's texture coordinates change with its point moving by ``dp`` along it
    (0 on spheres and disks)."""
    return _uv_map(K, Context(), pid, dp, change=True)


def _sphere_roots(o: Any, d: Any, c: Any, r: Any) -> tuple[Any, Any, Any]:
    """Both roots t0 ≤ t1 of |o + t·d − c| = r (d a unit vector), and whether they exist.

    The discriminant is r² − |oc − (oc·d)·d|², the squared half-chord: b² − (|oc|² − r²)
    rounds relative to |oc|², not r², so that a distant sphere's rim would take rays that
    pass just outside it, at false cosines −d·N whose derivatives are a false hit's.
    The ray's distance from the centre is the one the rims' silhouette tests read. A ray
    tangent to rounding (discriminant 0) misses: its hit would have a cosine of rounding
    noise and Fresnel derivatives (∝ 1/cosine) to match, where its radiance is
    the miss's (F = 1, R = d).
    """
    oc = o - c
    b = dr.dot(oc, d)
    disc = r * r - dr.squared_norm(oc - b * d)
    sq = dr.sqrt(dr.maximum(disc, 0.0))
    return -b - sq, sq - b, disc > 0


def _sphere_t(o: Any, d: Any, c: Any, r: Any) -> tuple[Any, Any]:
    """Nearest t > 0 on a sphere (the hit point is then refined onto the surface)."""
    t0, t1, real = _sphere_roots(o, d, c, r)
    t = dr.select(t0 > 0, t0, t1)
    return t, real & (t > 0)


def _flat_t(o: Any, d: Any, f: Flat, uv_type: type | None) -> tuple[Any, Any, Any]:
    """t along the ray to the flat ``f``, whether it hits, and (of ``uv_type``) its uv."""
    t = (f.h - dr.dot(f.normal, o)) / dr.dot(f.normal, d)
    ok = t > 0
    uv = None
    if f.kind == "plane":
        if uv_type is not None:
            p = dr.fma(d, t, o)
            uv = uv_type(p[f.axes[0]], p[f.axes[1]])
        return t, ok, uv
    w = dr.fma(d, t, o) - f.origin
    s, v = dr.dot(w, f.A), dr.dot(w, f.B)
    if f.kind == "quad":
        ok &= (s >= 0) & (s <= 1) & (v >= 0) & (v <= 1)
    elif f.kind == "triangle":
        ok &= (s >= 0) & (v >= 0) & (s + v <= 1)
    else:
        ok &= s * s + v * v <= 1
    if uv_type is not None:
        if f.kind == "disk":  # Mitsuba's disk: (radius, angle / 2π)
            phi = dr.atan2(v, s) * (0.5 / math.pi)
            uv = uv_type(dr.sqrt(s * s + v * v), dr.select(phi < 0, phi + 1, phi))
        else:
            uv = f.uv0 + s * f.du + v * f.dv
    return t, ok, uv


def occluded(K: Kernel, o: Any, d: Any, tmax: Any, active: Any) -> Any:
    """True where any surface lies on the ray within (0, tmax) (shadow rays)."""
    blocked = mi.Bool(False)
    if not K.t.analytic:
        ray = mi.Ray3f(o, d, tmax, 0.0, mi.Color0f())
        blocked = K.scene.ray_test(ray, active)
    for s in K.t.spheres:
        t0, t1, real = _sphere_roots(o, d, s.centre, s.radius)
        blocked |= real & (((t0 > 0) & (t0 < tmax)) | ((t1 > 0) & (t1 < tmax)))
    for f in K.t.flat_primitives:
        t, ok, _ = _flat_t(o, d, f, None)
        blocked |= ok & (t < tmax)
    return blocked & active
