"""Edge terms of derivative renders: what a sample's footprint sees move.

A pixel-integrated image changes with a parameter where an edge crosses the pixel
(a checker border, a shadow's boundary), which a point sample's derivative misses: the
colour or visibility jumps, so its derivative is zero almost everywhere. Derivative
renders therefore differentiate, in place of each jump, its box filter over the
sample's footprint, and keep the point sample's value:

    value = f(x),   derivative = d/dθ [f ⊛ box_footprint](x).

Summed over the samples near an edge, that derivative is the jump times the edge's
motion, as for the pixel integral; renders (their values) do not change. The motion goes
to the pixel that holds the edge, whichever sample saw it: a twin's (:class:`Silhouettes`)
and an emitter's checker borders' (:func:`border_shares`); a lit checker's stays in its
sample's pixel.

The footprint is the cell of one sample (a pixel over √spp on each axis) carried
through reflection and refraction as ray differentials: the central difference of the
rays through the cell's sides, meeting the same surfaces by the same rules
(:func:`spread`). On a surface it is a parallelogram; its extent along the texture axes,
over a pixel (:data:`TEXTURE_PIXELS`), gives the checker's box filter (:func:`odd_share`).
For a shadow ray of a point a sample sees (directly, in mirrors or through glass), the
footprint converges to the point light, and each sphere or quad on the ray blocks the
share of it it covers (:func:`visible_share`); a sphere's rim and a quad's edge, seen
directly, in mirrors or through glass, and a plane's horizon count through twin rays
(:func:`silhouettes`).
Inside a glass or mirror sphere's rim the radiance changes too fast to sample (the views
through and in it are squeezed into a sliver): twins at either side of a band along it
take its share.
Near the image's sides a sample's filter shrinks to stay inside the image, and its
derivative counts more (:func:`side_share`): the image contains the edges inside its
sides, in full, and none beyond them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import drjit as dr
import mitsuba as mi

from rtfit import plugins
from rtfit.integrator import limits, tables
from rtfit.integrator.intersect import Found, attach
from rtfit.integrator.kernel import Context


@dataclass
class Spread:
    """How a level's hits and children change over one sample spacing along one image
    axis: the hit point, its texture coordinates and both children's directions."""

    p: Any
    uv: Any
    a: Any
    b: Any


def spread(K: Any, found: Found, o: Any, d: Any, w: Any, k: Any, key: Any, alive: Any,
           code: Any, dO: Any, dD: Any, children: bool) -> Spread:
    """The central difference of the rays (o ± dO/2, d ± dD/2) meeting the same surfaces
    (to first order, :func:`~rtfit.integrator.intersect.attach`) by the same rules."""
    from rtfit.integrator import rules  # (rules reads this module)

    out = []
    for sign in (0.5, -0.5):
        o2, d2 = dr.fma(dO, sign, o), dr.normalize(dr.fma(dD, sign, d))
        hit = attach(K, Context(), found, o2, d2, traced=(o, d))
        a = b = None
        if children:  # (detached: real branches, which lanes without such hits skip)
            a, b = rules.children(K, Context(), hit, d2, w, k, key, alive, code)
        out.append((hit.p, hit.uv, None if a is None else a.d, None if b is None else b.d))
    (p1, uv1, a1, b1), (p2, uv2, a2, b2) = out
    return Spread(p1 - p2, None if uv1 is None else uv1 - uv2,
                  None if a1 is None else a1 - a2, None if b1 is None else b1 - b2)


def at_hit(K: Any, spreads: list[Spread], want_uv: bool, room: Any = None
           ) -> tuple[Any, Any]:
    """The footprint at the hits: its half-width (world units) and the checker's box
    filter: its half-extents along the texture axes (x, y: the box around the
    parallelogram that :data:`TEXTURE_PIXELS` pixels map to, shrunk near the image's
    sides, :func:`side_share`) and its derivative's gain (z). ``spreads`` are over one
    sample's cell; ``room``: the samples' distances from the image's sides (pixels)."""
    x, y = spreads
    width = 0.5 * dr.maximum(dr.norm(x.p), dr.norm(y.p))
    if not want_uv:
        return width, None
    per_pixel = max(1, math.isqrt(K.spp))
    extent = (0.5 * TEXTURE_PIXELS * per_pixel) * (dr.abs(x.uv) + dr.abs(y.uv))
    keep, gain = 1.0, 1.0
    if room is not None:
        # How far the box reaches along the image's axes (pixels): the image of its
        # corners through the inverse of the texture coordinates' change per pixel.
        det = dr.maximum(dr.abs(x.uv.x * y.uv.y - y.uv.x * x.uv.y), limits.TINY) * per_pixel
        keep, gain = side_share(room, (dr.abs(y.uv.y) * extent.x + dr.abs(y.uv.x) * extent.y) / det,
                                (dr.abs(x.uv.y) * extent.x + dr.abs(x.uv.x) * extent.y) / det)
    return width, mi.Vector3f(extent.x * keep, extent.y * keep, gain)


def side_share(room: Any, reach_x: Any, reach_y: Any) -> tuple[Any, Any]:
    """How much of a box filter a sample keeps near the image's sides, and the gain of
    its derivative.

    A sample's filter reaching ``reach_x``, ``reach_y`` pixels along the image's axes sees
    the edges within it. Within that reach of a side (``room``: the sample's distances
    from the nearest side along x and y, in pixels) it would see edges beyond the side,
    which the image does not contain, and fewer samples would see the edges just inside
    it. There the filter shrinks about the sample to the side (by ``keep``: its distance
    over the reach) and its derivative counts ``gain`` = 2·keep times that of the shrunk
    filter: every edge inside the image is seen in full, none beyond it (exactly so where
    the filter's extent towards the side is a box)."""
    keep = dr.minimum(dr.minimum(room.x / dr.maximum(reach_x, limits.TINY),
                                 room.y / dr.maximum(reach_y, limits.TINY)), 1.0)
    return keep, dr.select(keep < 1.0, 2.0 * keep, 1.0)


def edge_side_share(room: Any, half_width: Any, gx: Any, gy: Any, per_pixel: int
                    ) -> tuple[Any, Any]:
    """:func:`side_share` of a band ``half_width`` wide on either side of an edge whose
    distance g changes by (gx, gy) per sample cell along the image's axes: the edge's
    nearest point is g·(gx, gy)/|(gx, gy)|² cells away, so the band reaches
    ``half_width``·|gx|/|(gx, gy)|² cells along x (and likewise along y), ``per_pixel``
    cells to a pixel."""
    across = dr.maximum(dr.fma(gx, gx, gy * gy), limits.TINY) * per_pixel
    return side_share(room, half_width * dr.abs(gx) / across, half_width * dr.abs(gy) / across)


#: the checker's box filter spans this many pixels on each axis (quads' edges keep the
#: sample's cell, shadows :data:`SHADOW_CELLS`; spheres' rims: :data:`RIM_BAND_PIXELS`):
#: a sample sees the borders within half a pixel of it, so that more samples, each with
#: a smaller share, see each border move. A wider filter reaches across the ends of what
#: is seen of the checker (silhouettes before it, the rims of views through glass), where
#: it smooths the values that a translated checker's image sum consists of
TEXTURE_PIXELS = 0.5


def _ramp_integral(x: Any) -> Any:
    """∫₀ˣ of the square wave that is +1 on even cells [2k, 2k+1), −1 on odd ones."""
    m = x - 2.0 * dr.floor(x * 0.5)
    return 1.0 - dr.abs(m - 1.0)


def _filtered_wave(x: Any, h: Any) -> Any:
    """The square wave box-filtered over [x − h, x + h] (h > 0)."""
    return (_ramp_integral(x + h) - _ramp_integral(x - h)) / (2.0 * h)


def _waves(uv: Any, size: Any, box: Any) -> tuple[Any, Any, Any, Any]:
    """The texture coordinates in checker cells (x, y) and the square waves along them,
    box-filtered over the footprint (half-extents ``box.x``, ``box.y``, texture units)."""
    box = dr.detach(box)
    hx, hy = (dr.maximum(e / size, limits.TINY) for e in (box.x, box.y))
    x, y = uv.x / size, uv.y / size
    return x, y, _filtered_wave(x, hx), _filtered_wave(y, hy)


def box_share(uv: Any, size: Any, box: Any) -> Any:
    """The share of the footprint (half-extents ``box.x``, ``box.y``, texture units) on
    the checker's odd cells."""
    _, _, wx, wy = _waves(uv, size, box)
    return 0.5 * (1.0 - wx * wy)


#: a prefiltered render's cell (a parallelogram along the texture axes) is read as this
#: many slices along its longer side, each through its bounding box (:func:`cell_share`)
CELL_SLICES = 4

#: a prefiltered render reads the checker point by point where its cell's extent along
#: a texture axis reaches twice this many checker squares, and box-filtered below this
#: many, in proportion between: a cell so wide (near a rim, seen through glass, or at a
#: grazing angle) maps to no parallelogram, and its box filter would stray from the
#: pixel's integral; the blend keeps the image continuous where a cell's extent crosses
#: the limit
CELL_LIMIT = 1.0


def cell_share(uv: Any, size: Any, ax: Any, ay: Any) -> tuple[Any, Any]:
    """The share of the parallelogram uv + s·ax + t·ay (s, t ∈ [−½, ½], texture units)
    on the checker's odd cells, :data:`CELL_SLICES` slices along its longer side each
    read through its bounding box (:func:`box_share`), and the weight of that share
    against the point's own square (1 up to :data:`CELL_LIMIT`, 0 from twice it)."""
    longer = dr.squared_norm(ax) >= dr.squared_norm(ay)
    a, b = dr.select(longer, ax, ay), dr.select(longer, ay, ax)
    half = 0.5 * (dr.abs(a) * (1.0 / CELL_SLICES) + dr.abs(b))
    share = 0.0
    for i in range(CELL_SLICES):
        share += box_share(dr.fma(a, (i + 0.5) / CELL_SLICES - 0.5, uv), size, half)
    extent = dr.max(dr.abs(a) + dr.abs(b)) / (CELL_LIMIT * size)
    return share * (1.0 / CELL_SLICES), dr.clip(2.0 - extent, 0.0, 1.0)


def odd_share(uv: Any, size: Any, box: Any) -> Any:
    """:func:`box_share`: value 0, derivative that of the box-filtered checker times
    ``box.z`` (:func:`at_hit`)."""
    share = box_share(uv, size, box)
    return (share - dr.detach(share)) * dr.detach(box.z)


def border_shares(uv: Any, size: Any, box: Any, rates: tuple[Any, Any]
                  ) -> list[tuple[Any, Any]]:
    """:func:`odd_share` split by the checker's two families of borders (along u, along
    v): per family its term (value 0; the two derivatives sum to ``odd_share``'s) and
    the image shift, in pixels, from the sample to the family's nearest border, from the
    texture coordinates' change over a pixel along the image's x and y (``rates``)."""
    size = dr.detach(size)
    x, y, wx, wy = _waves(uv, size, box)
    gain = dr.detach(box.z)
    terms = (-0.5 * (wx - dr.detach(wx)) * dr.detach(wy) * gain,
             -0.5 * dr.detach(wx) * (wy - dr.detach(wy)) * gain)
    rx, ry = rates
    out = []
    for term, at, a, b in zip(terms, (x, y), (rx.x, rx.y), (ry.x, ry.y), strict=True):
        at = dr.detach(at)
        to_border = (dr.round(at) - at) * size / dr.maximum(dr.fma(a, a, b * b), limits.TINY)
        out.append((term, mi.Vector2f(a, b) * to_border))
    return out


def _covered(depth: Any, half_width: Any) -> Any:
    """Share of a footprint of ``half_width`` on the inside of an edge it is ``depth``
    inside of (negative: outside): the box filter of a straight edge."""
    return dr.clip(0.5 + depth / (2.0 * dr.maximum(half_width, limits.TINY)), 0.0, 1.0)


def visible_share(K: Any, ctx: Any, o: Any, sd: Any, tmax: Any, width: Any,
                  to_point: bool, cell: Any) -> Any:
    """The share of a shadow ray's footprint no sphere or bounded flat covers: value 0,
    derivative that of the box-filtered visibility.

    ``width`` is the footprint's half-width at ``o``; towards a point light (at ``tmax``)
    the cone converges to the light, towards a directional light it keeps its width.
    A blocker counts where the footprint is narrower than :data:`LARGEST` of its size.
    Its filter spans :data:`SHADOW_CELLS` sample spacings on either side of its edge,
    measured by how far the edge's distance changes over one spacing along the image's
    axes (``cell``: :attr:`~rtfit.integrator.intersect.Hit.cell`), and shrinks near the
    image's sides as a checker's does (:func:`side_share`): a shadow's boundary inside
    the image counts in full, one beyond it not at all. (A triangle's filter keeps the
    footprint's width: its nearest edge is not known.)
    """
    share = dr.full(mi.Float, 1.0, dr.width(o))
    width = dr.detach(width)
    per_pixel = max(1, math.isqrt(K.spp))
    dpx, dpy, room = cell

    def width_at(t: Any) -> Any:
        return width * (1.0 - t / tmax) if to_point else width

    def free(g: Any, half: Any, rate: Any) -> Any:
        """The share of the footprint ``g`` inside a blocker's edge that the blocker
        leaves free; ``rate(δ)``: g's change as ``o`` moves by δ (None: a footprint
        ``half`` wide)."""
        if rate is None:
            return 1.0 - _covered(g, half)
        gx, gy = dr.detach(rate(dpx)), dr.detach(rate(dpy))
        band = SHADOW_CELLS * (dr.abs(gx) + dr.abs(gy))
        keep, gain = edge_side_share(room, band, gx, gy, per_pixel)
        share = 1.0 - _covered(g, band * keep)
        return dr.detach(share) + gain * (share - dr.detach(share))

    def cone(t: Any, delta: Any) -> Any:
        """How the shadow ray at ``t`` moves, across itself, as ``o`` moves by δ."""
        moved = delta - dr.dot(delta, sd) * sd
        return moved * (1.0 - t / tmax) if to_point else moved

    for s in K.t.spheres:
        c, r = ctx.value(s, "centre"), ctx.value(s, "radius")
        tc = dr.dot(c - o, sd)
        at_c = width_at(dr.detach(tc))
        # (a footprint as wide as the blocker does not see a straight edge)
        ahead = (tc > 0) & (tc < tmax) & (at_c < LARGEST * dr.detach(r))
        off = o + tc * sd - c
        miss = dr.norm(off)
        out = dr.detach(off) / dr.maximum(dr.detach(miss), limits.TINY)
        share *= dr.select(ahead, free(r - miss, at_c, lambda delta, out=out, tc=tc:
                                       -dr.dot(out, cone(dr.detach(tc), delta))), 1.0)
    for f in K.t.flat_primitives:
        if f.kind not in ("quad", "triangle"):
            continue
        values = [ctx.value(f, a) for a in ("origin", "A", "B", "normal", "h")]
        g, out, t, cos = _flat_distance(f.kind, *values, o, sd)
        on_plane = width_at(dr.detach(t)) / dr.maximum(dr.abs(dr.detach(cos)), 0.05)
        ahead = (t > 0) & (t < tmax) & (on_plane < LARGEST * _shorter_side(*values[1:3]))
        normal = dr.detach(values[3])
        slant = dr.select(dr.abs(cos) > 0.05, cos, dr.sign(cos) * 0.05)

        def rate(delta: Any, out: Any = out, t: Any = t, normal: Any = normal,
                 slant: Any = slant) -> Any:
            # (the shift slid along the shadow ray onto the plane)
            moved = cone(dr.detach(t), delta)
            shift = moved - (dr.dot(normal, moved) / dr.detach(slant)) * sd
            return dr.dot(dr.detach(out), shift)

        share *= dr.select(ahead, free(-g, on_plane, None if out is None else rate), 1.0)
    return share - dr.detach(share)


#: a shadow's boundary counts for the samples within about this many sample spacings of
#: it: its distance's change over a spacing along the image's x and along its y, summed
#: (:func:`visible_share`; chosen by measurement with ``rtfit bench edges``: half a
#: spacing leaves each boundary to fewer samples, whose sums vary more; two lose part of
#: the boundaries' motion under a camera's translation)
SHADOW_CELLS = 1.0

#: rays within this distance (relative to their origin's magnitude) of a quad start on it
START = 1e-4

#: edges count where the footprint's half-width is below this share of the sphere's
#: radius (the quad's shorter side): a wider footprint does not see a straight edge
LARGEST = 0.25

#: how far inside and outside a silhouette its twins pass, as a share of the footprint's
#: half-width
TWIN_GAP = 0.05

#: a sphere's rim (but a glass sphere's: :data:`GLASS_BAND`; a mirror sphere's seen in a
#: mirror or through glass: :data:`DEEP_MIRROR_BAND_PIXELS`) counts for the samples this
#: many pixels inside and outside it, not a sample's cell: more samples, each with a
#: smaller share, see the rim move, and one render's sum of their shares varies less
#: (chosen by measurement with ``rtfit bench edges``: wider bands spread the rim's motion
#: over more pixels than the image's own derivative covers). A mirror sphere's view turns
#: by twice the angle of incidence's complement, which grows as the square root of the
#: distance from the rim: what lies beside and behind it is squeezed into a thin ring
#: along the rim that moves with the sphere, whose borders no footprint resolves; its
#: band is frozen, and its twins read the checker, lit or emissive, box-filtered over
#: their footprint (:data:`MIRROR_TWIN`), which puts the ring's motion on its borders as
#: the differences do
RIM_BAND_PIXELS = 0.4

#: a glass sphere's rim counts for the rays this share of its radius inside and outside
#: it, at every depth and whatever the image's size. Inside the rim the twin passes this
#: far in, beyond the sliver in which the Fresnel term and the views through the glass
#: change faster than samples resolve (the sliver is a share of the radius, as the
#: mirror's ring is); the band's rays, whose derivative the twins take, stay few. The
#: twin's view there crosses the squeezed image of what lies behind the sphere, so the
#: derivative of a glass ball translated before a lit checker changes fast with this
#: share (before an emitter's checker, which its twins read box-filtered, much less;
#: chosen by measurement with ``rtfit bench edges`` at two image sizes, where both
#: agree)
GLASS_BAND = 0.015

#: a mirror sphere's rim seen in a mirror or through glass counts for the rays this many
#: pixels inside and outside it, and its band is frozen: rays grazing it carry
#: derivatives of the hit that grow as one over the cosine, which single samples make
#: into outliers. The band is thin: there, behind surfaces that bend the footprints, the
#: image sum of a frozen band's derivative drifts from the differences' as the band
#: widens (chosen by measurement with ``rtfit bench edges``)
DEEP_MIRROR_BAND_PIXELS = 0.012


#: :attr:`Silhouettes.kind`: a glass sphere's rim's twin, a mirror sphere's seen directly
GLASS_TWIN, MIRROR_TWIN = 1, 2


@dataclass
class Silhouettes:
    """Rays whose footprint a sphere's silhouette crosses, and their twins.

    For each such ray two twins are added to its level: the same ray turned to pass just
    inside and just outside the silhouette, which see either side at the edge. They
    carry the coverage c of the ray's footprint by the sphere, linear across it:
    c = −g/(2·width), g the ray's distance from the sphere's surface (> 0 outside).
    A lane's weight is multiplied by ``kept + sign·(c − c̄)`` (c̄ detached): 1 for the
    ray and 0 for its twins in value, and together the derivative
    dc·(L_inside − L_outside) of the box-filtered coverage. The twins' derivative goes
    to the pixel of the edge's point nearest the ray's sample (g over its rate of change
    across the image, :attr:`shift`), the pixel whose integral the edge's motion changes.

    A glass sphere's radiance is continuous across its rim (F = 1 at grazing), but
    changes within a sliver of it faster than any sample resolves (the Fresnel term
    goes as the square root of the distance from the rim, and the reflected and
    refracted views are squeezed into it); so does a mirror sphere's seen directly,
    whose view turns as that square root (see :data:`RIM_BAND_PIXELS`). There the inside
    twin passes a whole half-width inside, and the rays that hit the band between it and
    the rim keep their value but leave their derivative in the sphere's place and in the
    ray to the twins (they are frozen: :func:`grazed`): the band's radiance, moving with
    the rim, changes the image by dc·(L(−width) − L_outside), which the twins sample once
    instead of the band's steep derivative, point by point.
    """

    prim: Any  # the sphere, quad or plane per lane (primitive index; limits.NONE: none)
    kept: Any  # 1 for the level's rays, 0 for twins
    sign: Any  # +1 for inside twins, −1 for outside twins, 0 for the level's rays
    #: the half-width in the coverage c: the footprint's at the silhouette, near the
    #: image's sides the band the lane sees over its derivative's gain (:func:`side_share`)
    width: Any
    turn: Any  # twins: what their direction adds (0 elsewhere)
    #: twins: from the sample to the edge's nearest point, in pixels along the image's
    #: axes (0 elsewhere); the twins' derivative goes to that point's pixel
    shift: Any
    #: per lane, whose rim's twin it is: :data:`GLASS_TWIN` (they and their descendants
    #: see an emitter's checker box-filtered over their footprint), :data:`MIRROR_TWIN` (a
    #: mirror sphere's seen directly: a lit checker too), 0 for none
    #: (:attr:`~rtfit.integrator.intersect.Hit.twin`)
    kind: Any

    def weight(self, K: Any, ctx: Any, take: Any, o: Any, d: Any) -> Any:
        """The lanes' weight factor (differentiable in the rays and the spheres)."""
        prim = take(self.prim)
        g = dr.zeros(mi.Float, dr.width(prim))
        for i, s in enumerate(K.t.spheres):
            c, r = ctx.value(s, "centre"), ctx.value(s, "radius")
            co = c - o
            g = dr.select(prim == i, dr.norm(co - dr.dot(co, d) * d) - r, g)
        first_flat = len(K.t.spheres)
        for i, f in enumerate(K.t.flat_primitives):
            if f.kind == "quad":
                values = [ctx.value(f, a) for a in ("origin", "A", "B", "normal", "h")]
                g = dr.select(prim == first_flat + i, _flat_distance("quad", *values, o, d)[0], g)
            elif f.kind == "plane":
                normal, h = ctx.value(f, "normal"), ctx.value(f, "h")
                g = dr.select(prim == first_flat + i, _horizon_distance(normal, h, o, d)[0], g)
        cover = -g / (2.0 * take(self.width))
        return take(self.kept) + take(self.sign) * (cover - dr.detach(cover))


def half_width_at(diffs: list[tuple[Any, Any]]) -> Any:
    """The footprint's half-width at t along the rays, from their ``diffs``."""
    (dOx, dDx), (dOy, dDy) = diffs
    return lambda t: 0.5 * dr.maximum(dr.norm(dr.fma(dDx, t, dOx)), dr.norm(dr.fma(dDy, t, dOy)))


def _steep(K: Any) -> tuple[set, set]:
    """The material indices of glass and of mirrors."""
    return ({m.index for m in K.t.by_code.get(plugins.GLASS, [])},
            {m.index for m in K.t.by_code.get(plugins.MIRROR, [])})


def rims(K: Any, o: Any, d: Any, footprint_at: Any, level: int) -> Any:
    """Per sphere: (index, sphere, g, its rim band's half-width (:data:`RIM_BAND_PIXELS`;
    :data:`GLASS_BAND` for glass; :data:`DEEP_MIRROR_BAND_PIXELS` for mirrors the
    ``level``'s rays do not see directly), the closest point's t, the footprint's
    half-width there, the outward direction there, whether the ray starts outside,
    whether the sphere is glass or a mirror)."""
    glass, mirror = _steep(K)
    cells = 2 * max(1, math.isqrt(K.spp))  # (a pixel in half-widths of a cell)
    for i, s in enumerate(K.t.spheres):
        co = s.centre - o
        tc = dr.dot(co, d)
        perp = co - tc * d
        m = dr.norm(perp)
        outside = dr.squared_norm(co) > dr.square(s.radius * (1.0 + 1e-4))
        width = footprint_at(tc)
        band = GLASS_BAND * s.radius if s.mid in glass else width * (RIM_BAND_PIXELS * cells)
        if s.mid in mirror and level > 0:
            band = width * (DEEP_MIRROR_BAND_PIXELS * cells)
        yield (i, s, m - s.radius, band, tc, width, -perp / dr.maximum(m, limits.TINY),
               outside, s.mid in (glass | mirror))


def _sphere_rims(K: Any, o: Any, d: Any, footprint_at: Any, level: int) -> Any:
    """Per sphere: (index, g, the rim band's half-width (:func:`rims`), the closest
    point's t, the first surface's t, the outward direction there; where the rim is
    ahead; whether it is a glass or mirror sphere's (its band frozen: :func:`grazed`);
    how g changes with the ray (a function of its change in origin and direction))."""
    for i, s, g, band, tc, width, out, outside, steep in rims(K, o, d, footprint_at, level):
        m = g + s.radius
        t0 = tc - dr.sqrt(dr.maximum(dr.square(s.radius) - m * m, 0.0))  # its entry
        # (a footprint as wide as the sphere does not see a straight edge)
        yield (i, g, band, tc, dr.select(g < 0, t0, tc), out,
               outside & (tc > 0) & (width < LARGEST * s.radius), steep,
               lambda dO, dD, out=out, tc=tc: dr.dot(out, dr.fma(dD, tc, dO)))


def grazed(K: Any, o: Any, d: Any, pid: Any, diffs: list[tuple[Any, Any]], level: int) -> Any:
    """Per ray: the glass or mirror sphere it hits (``pid``, its nearest hit) from outside
    within the sphere's rim band, limits.NONE elsewhere (None if the scene has no such
    sphere). Such rays are frozen: their derivative in that sphere and in the ray leaves
    to the band's twins (:class:`Silhouettes`), and where the band has none there
    (another edge nearer in its band's units, a footprint too wide for a straight edge),
    it is dropped: the derivative of a hit that grazes the sphere grows as one over the
    cosine, and a single sample would make its pixel an outlier."""
    glass, mirror = _steep(K)
    if not any(s.mid in (glass | mirror) for s in K.t.spheres):
        return None
    out = dr.full(mi.UInt32, limits.NONE, dr.width(o))
    for i, _, g, band, _, _, _, outside, steep in rims(K, o, d, half_width_at(diffs), level):
        if steep:
            out = dr.select((pid == i) & outside & (g > -band), i, out)
    return out


def _quad_rims(K: Any, o: Any, d: Any, footprint_at: Any) -> Any:
    """Per quad: as :func:`_sphere_rims`, the edge nearest the ray's crossing of its
    plane (g > 0 outside; the outward direction in the plane)."""
    first_flat = len(K.t.spheres)
    for i, f in enumerate(K.t.flat_primitives):
        if f.kind != "quad":
            continue
        g, out, t, cos = _flat_distance("quad", f.origin, f.A, f.B, f.normal, f.h, o, d)
        width = footprint_at(t) / dr.maximum(dr.abs(cos), 0.05)
        small = width < LARGEST * _shorter_side(f.A, f.B)
        # (the ray's shift at the plane, slid along the ray onto it)
        along = dr.dot(out, d) / dr.select(dr.abs(cos) > 0.05, cos, dr.sign(cos) * 0.05)

        def rate(dO: Any, dD: Any, out: Any = out, t: Any = t, along: Any = along,
                 normal: Any = f.normal) -> Any:
            shift = dr.fma(dD, t, dO)
            return dr.dot(out, shift) - along * dr.dot(normal, shift)

        # (not the quad a ray starts on)
        yield (first_flat + i, g, width, t, t, out,
               small & (t > START * (1.0 + dr.max(dr.abs(o)))), False, rate)


def _horizon_distance(normal: Any, h: Any, o: Any, d: Any) -> tuple[Any, Any]:
    """How far a ray's direction is from a plane's horizon (> 0: it leaves the plane's
    side, and misses it), and the direction that increases it."""
    side = dr.sign(dr.detach(dr.dot(normal, o) - h))
    return side * dr.dot(normal, d), side * dr.detach(normal)


def _plane_horizons(K: Any, o: Any, d: Any, footprint_far: Any) -> Any:
    """Per plane: as :func:`_sphere_rims`, its horizon (at infinity: g and the width
    are angles, and a twin turns by g itself)."""
    first_flat = len(K.t.spheres)
    for i, f in enumerate(K.t.flat_primitives):
        if f.kind != "plane":
            continue
        g, out = _horizon_distance(f.normal, f.h, o, d)
        width = footprint_far
        # (what lies between: up to the plane's hit, or to infinity)
        t_hit = (f.h - dr.dot(f.normal, o)) / dr.select(g < 0, dr.dot(f.normal, d), 1.0)
        off = dr.abs(dr.dot(f.normal, o) - f.h) > START * (1.0 + dr.max(dr.abs(o)))
        # (not the plane a ray starts on)
        yield (first_flat + i, g, width, 1.0, dr.select(g < 0, t_hit, dr.inf), out,
               off & (width < LARGEST), False, lambda dO, dD, out=out: dr.dot(out, dD))


def _shorter_side(A: Any, B: Any) -> Any:
    """A quad's (or triangle's) shorter side, from its edge maps A, B (|A| = 1/length)."""
    return dr.detach(dr.minimum(dr.rcp(dr.norm(A)), dr.rcp(dr.norm(B))))


def _flat_distance(kind: str, origin: Any, A: Any, B: Any, normal: Any, h: Any, o: Any,
                   d: Any) -> tuple[Any, Any, Any, Any]:
    """Where the ray crosses a quad's or triangle's plane: the distance from its boundary
    (> 0 outside), the nearest edge's outward normal (quads), t and the cosine with the
    normal."""
    cos = dr.dot(normal, d)
    t = (h - dr.dot(normal, o)) / dr.select(dr.abs(cos) > limits.TINY, cos, limits.TINY)
    q = dr.fma(d, t, o) - origin
    la, lb = dr.rcp(dr.norm(A)), dr.rcp(dr.norm(B))  # the edges' lengths
    a, b = dr.dot(q, A), dr.dot(q, B)
    if kind == "triangle":
        inside = dr.minimum(dr.minimum(a * la, b * lb), (1.0 - a - b) * dr.minimum(la, lb))
        return -inside, None, t, cos
    sides = [(a * la, -A * la), ((1.0 - a) * la, A * la), (b * lb, -B * lb),
             ((1.0 - b) * lb, B * lb)]
    inside, out = sides[0]
    for depth, normal_out in sides[1:]:
        nearer = depth < inside
        inside = dr.select(nearer, depth, inside)
        out = dr.select(nearer, normal_out, out)
    return -inside, out, t, cos


def silhouettes(K: Any, o: Any, d: Any, w: Any, diffs: list[tuple[Any, Any]],
                level: int, room: Any = None) -> tuple[Any, Silhouettes] | None:
    """The lanes with a silhouette in their footprint (detached): the lanes' sources (the
    level's rays, then their twins), and the level's :class:`Silhouettes`; None if none.

    A sphere's rim, a quad's edge or a plane's horizon counts where the ray passes it
    ahead within the footprint's half-width (a sphere's: within :data:`RIM_BAND_PIXELS`,
    :data:`GLASS_BAND` or :data:`DEEP_MIRROR_BAND_PIXELS`; near the image's sides,
    ``room`` (pixels) from them, less: :func:`side_share`), nothing lies between, and the
    ray does not start on or in the sphere (on the quad, the plane). A lane counts the
    edge nearest it in its band's units, of those that no primitive the lane hits before
    them hides.
    Twins (weight 0) and their descendants add no twins.
    """
    from rtfit.integrator.intersect import occluded

    n = dr.width(o)
    (_, dDx), (_, dDy) = diffs
    footprint_at = half_width_at(diffs)

    best = dr.full(mi.UInt32, limits.NONE, n)
    closest = dr.full(mi.Float, 1.0, n)  # |g| / width of the best so far
    g_best = dr.zeros(mi.Float, n)
    width_best = dr.full(mi.Float, 1.0, n)  # the band's half-width
    reach_best = dr.full(mi.Float, 1.0, n)  # how far from the edge the lane sees it
    weight_best = dr.full(mi.Float, 1.0, n)  # Silhouettes.width
    t_turn = dr.zeros(mi.Float, n)
    t_block = dr.zeros(mi.Float, n)
    out_best = dr.zeros(mi.Vector3f, n)
    steep_best = dr.full(mi.Bool, False, n)  # a glass or mirror sphere's rim
    live = dr.max(w) > 0
    far = 0.5 * dr.maximum(dr.norm(dDx), dr.norm(dDy))  # (an angle: at infinity)
    rims = [*_sphere_rims(K, o, d, footprint_at, level), *_quad_rims(K, o, d, footprint_at),
            *_plane_horizons(K, o, d, far)]
    per_pixel = max(1, math.isqrt(K.spp))
    shift_best = dr.zeros(mi.Vector2f, n)
    for index, g, width, tt, tb, out, ahead, steep, rate in rims:
        reach, gain = width, 1.0
        gx, gy = (rate(dO, dD) for dO, dD in diffs)
        if room is not None:
            keep, gain = edge_side_share(room, width, gx, gy, per_pixel)
            reach = width * keep
        q = dr.abs(g) / dr.maximum(reach, limits.TINY)
        # A ray that hits the best so far (g < 0) hides every edge behind it, and one
        # that hits this primitive before the best so far hides that.
        chosen = best != limits.NONE
        hidden = chosen & (g_best < 0) & (tb > t_block)
        hides = chosen & (g < 0) & (tb < t_block)
        ok = live & ahead & (width > 0) & (q < 1.0) & (((q < closest) & ~hidden) | hides)
        best = dr.select(ok, index, best)
        closest = dr.select(ok, q, closest)
        g_best, width_best = dr.select(ok, g, g_best), dr.select(ok, width, width_best)
        reach_best = dr.select(ok, reach, reach_best)
        weight_best = dr.select(ok, reach / gain, weight_best)
        t_turn, t_block = dr.select(ok, tt, t_turn), dr.select(ok, tb, t_block)
        out_best = dr.select(ok, out, out_best)
        steep_best = dr.select(ok, steep, steep_best)
        to_edge = -g / (dr.maximum(dr.fma(gx, gx, gy * gy), limits.TINY) * per_pixel)
        shift_best = dr.select(ok, mi.Vector2f(gx, gy) * to_edge, shift_best)
    found = best != limits.NONE
    found &= ~occluded(K, o, d, t_block * (1.0 - 1e-4), found)  # (horizons: at infinity)
    best = dr.select(found, best, limits.NONE)
    glass, mirror = _steep(K)
    kind = dr.zeros(mi.UInt32, n)
    for i, s in enumerate(K.t.spheres):
        if s.mid in glass:
            kind = dr.select(best == i, GLASS_TWIN, kind)
        elif s.mid in mirror and level == 0:
            kind = dr.select(best == i, MIRROR_TWIN, kind)
    # One kernel evaluates the mask and what the twins read (not one kernel each).
    dr.schedule(best, g_best, width_best, reach_best, weight_best, t_turn, out_best,
                steep_best, kind, shift_best)
    near = dr.compress(found)
    if dr.width(near) == 0:
        return None
    # Two twins pass just inside and just outside the edge: the radiance on either
    # side at the edge itself; inside a glass or mirror rim, at the inner side of the
    # band the lane sees.
    g = dr.gather(mi.Float, g_best, near)
    width = dr.gather(mi.Float, width_best, near)
    weight = dr.gather(mi.Float, weight_best, near)
    t = dr.maximum(dr.gather(mi.Float, t_turn, near), limits.TINY)
    out = dr.gather(mi.Vector3f, out_best, near)
    inside = dr.select(dr.gather(mi.Bool, steep_best, near),
                       dr.gather(mi.Float, reach_best, near), TWIN_GAP * width)
    k = dr.width(near)
    turns = [out * (-(g + gap) / t) for gap in (inside, -TWIN_GAP * width)]
    near2 = tables.concat([near, near])
    sil = Silhouettes(
        prim=tables.concat([best, dr.gather(mi.UInt32, best, near2)]),
        kept=tables.concat([dr.full(mi.Float, 1.0, n), dr.zeros(mi.Float, 2 * k)]),
        sign=tables.concat([dr.zeros(mi.Float, n), dr.full(mi.Float, 1.0, k),
                        dr.full(mi.Float, -1.0, k)]),
        width=tables.concat([weight_best, weight, weight]),
        turn=mi.Vector3f(*(tables.concat([dr.zeros(mi.Float, n), turns[0][c], turns[1][c]])
                           for c in range(3))),
        kind=tables.concat([dr.zeros(mi.UInt32, n), *[dr.gather(mi.UInt32, kind, near)] * 2]),
        shift=mi.Vector2f(*(tables.concat([dr.zeros(mi.Float, n),
                                           *[dr.gather(mi.Float, shift_best[c], near)] * 2])
                            for c in range(2))))
    return near2, sil
