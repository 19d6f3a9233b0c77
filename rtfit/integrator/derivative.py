"""Derivative renders (``render_forward``/``render_backward``): the rules level by level.

Dr.Jit does not differentiate local memory, so derivative renders trace the same rules
breadth first: all rays of a depth level at once, compressed to the live ones, their
contributions scattered into the image. Dr.Jit's AD differentiates this like any array
program, forward and reverse. A level's first kernel, detached, computes everything
that has no derivative and every value the next level needs: the nearest hits, the
shadow-ray visibility of unrolled lights (masks the differentiated shading replays) and
both children's rays. The level's rays are then differentiated in three groups of their
own width (misses: background; emissive and local materials: shading; mirror and glass:
children), each gathering only the hit data its rules read. The mirror-and-glass group's
differentiated children are literal zeros carrying their derivatives
(``dr.replace_grad``), attached where the next level reads the detached values, and the
nearest hit is re-attached to first order through the surface equation
(:func:`~rtfit.integrator.intersect.attach`). Derivative renders use selects instead of
symbolic branches, except for shadow-ray visibility, which has no derivative.
Forward derivatives (``render_forward``, and the columns of an AD Jacobian, all from one
render) are pushed through one level at a time: the next level reads the children's
tangents as the gradients of fresh leaves (:class:`_Tangents`). ``render_backward``
forms no image: each level's radiance receives its pixels' adjoint.
"""

from __future__ import annotations

import math
import types
from collections.abc import Sequence
from typing import Any

import drjit as dr
import mitsuba as mi

from rtfit import plugins
from rtfit.errors import RenderError
from rtfit.integrator import footprint, limits, rules, tables
from rtfit.integrator.camera import sample_offset
from rtfit.integrator.intersect import Found, Hit, attach, ray_offset, search, spawn
from rtfit.integrator.kernel import Context, Kernel, ShadowRecord, ShadowReplay


def backward(K: Kernel, grad_in: Any) -> None:
    """The reverse-mode pass of the image's adjoint ``grad_in`` (``render_backward``).

    No image is formed: each level's radiance receives its pixels' adjoint, and one
    backward traversal follows the last level.
    """
    adjoint = dr.ravel(dr.detach(grad_in)) * (1.0 / K.spp if K.spp > 1 else 1.0)
    dr.eval(adjoint)
    _levels(K, *_samples(K), adjoint=adjoint)
    dr.traverse(dr.ADMode.Backward)


def forward_columns(K: Kernel, sources: Sequence[Any] | None = None) -> list[Any]:
    """The image's forward-mode derivative along each of ``sources`` (grad-enabled
    variables at 0 that the scene's values depend on), or with None the one derivative
    of the gradients already set (``render_forward``); (H, W, 3) each.

    One render serves every column: each level's graph is built once and traversed once
    per column (:class:`_Tangents`).
    """
    W, H, spp = K.camera.width, K.camera.height, K.spp
    tangents = _Tangents(sources, W * H)
    _levels(K, *_samples(K), tangents=tangents)
    scale = 1.0 / spp if spp > 1 else 1.0
    return [mi.TensorXf(dr.ravel(image * scale), shape=(H, W, 3)) for image in tangents.images]


def _samples(K: Kernel) -> tuple[Any, Any, Any]:
    """Every sample's pixel, sub-pixel index and branching key."""
    n = K.camera.width * K.camera.height * K.spp
    idx = dr.arange(mi.UInt32, n)
    pixel = idx // K.spp if K.spp > 1 else idx
    sub = idx % K.spp if K.spp > 1 else dr.zeros(mi.UInt32, n)
    key = rules.sample_key(pixel, sub) if not K.deterministic else (mi.UInt32(0), mi.UInt32(0))
    return pixel, sub, key


class _Tangents:
    """Forward-mode derivative images along several sources, pushed level by level.

    Column j's derivative starts at ``sources[j]`` (gradient 1). A level's graph is
    built once and traversed once per column (``dr.forward_to``, its edges kept), from
    the column's source and from the level's leaves: fresh variables standing for the
    parent level's differentiated children, whose gradients are the column's tangents of
    them. No traversal reaches past one level, and a level's primal work serves every
    column: the search runs once, and the tangents of all columns are evaluated together
    (kernels share the primal values their derivatives' weights read), not one array at
    a time where the next level gathers them.

    Without sources, the one column starts at the gradients already set upstream
    (``render_forward``): each traversal then deletes the edges it crossed and keeps the
    gradients it formed, so that a later level reads the gradients of the values it
    shares with earlier ones (the scene's, the coefficients') instead of crossing their
    edges again.
    """

    def __init__(self, sources: Sequence[Any] | None, pixels: int):
        self.sources = [None] if sources is None else list(sources)
        self.flags = dr.ADFlag.AllowNoGrad | (
            dr.ADFlag.ClearEdges if sources is None
            else dr.ADFlag.ClearInterior | dr.ADFlag.ClearInput)
        self.images = [dr.zeros(mi.Color3f, pixels) for _ in self.sources]
        self.tangents: list[list | None] = [None] * len(self.sources)
        self.leaves: list | None = None

    def level(self, outputs: list[tuple[Any, Any]], children: list | None) -> list | None:
        """Push each column through a level: its radiance ``outputs`` ((L, pixels) per
        group) into the images, its differentiated ``children`` (None where a value has
        no derivative) into the next level's leaves, which are returned."""
        targets = [L for L, _ in outputs if dr.grad_enabled(L)]
        targets += [x for x in children or () if x is not None]
        radiance = []
        for j, source in enumerate(self.sources):
            if source is not None:
                dr.set_grad(source, 1.0)
            for leaf, tangent in zip(self.leaves or (), self.tangents[j] or (), strict=True):
                if leaf is not None:
                    dr.set_grad(leaf, tangent)
            if targets:
                dr.forward_to(*targets, flags=self.flags)
            # (unevaluated: all columns' tangents are evaluated below, in the same kernels)
            radiance.append([dr.grad(L) if dr.grad_enabled(L) else None for L, _ in outputs])
            self.tangents[j] = (None if children is None else
                                [None if x is None else dr.grad(x) for x in children])
            if source is not None:
                dr.clear_grad(source)
            for x in targets:
                dr.clear_grad(x)
        for image, grads in zip(self.images, radiance, strict=True):
            for (_, pix), g in zip(outputs, grads, strict=True):
                if g is not None:
                    dr.scatter_reduce(dr.ReduceOp.Add, image, g, pix)
        dr.eval(self.images, [t for ts in self.tangents for t in ts or () if t is not None])
        self.leaves = None
        if children is not None:
            self.leaves = [None if x is None else dr.zeros(mi.Float, dr.width(x))
                           for x in children]
            for leaf in self.leaves:
                if leaf is not None:
                    dr.enable_grad(leaf)
        return self.leaves


class _Packed:
    """The differentiated width-1 coefficients of a render, gathered from one array.

    Used by width-n code, a width-1 variable's adjoint is a per-lane array reduced on its
    own; Dr.Jit materialises (and recomputes up to) each separately. Read instead from one
    packed array by a width-n gather per group, they share one scatter target, so a
    level's backward pass evaluates one gradient array for all of them.
    """

    def __init__(self, K: Kernel):
        t = K.t
        owners: list[Any] = [m.bsdf for m in t.materials] + t.points + t.directionals
        if t.ambient is not None:
            owners.append(t.ambient)
        slots = [(o, a) for o in owners for a in getattr(o, "_fields", ())]
        slots += [(s, a) for s in t.spheres for a in ("centre", "radius")]
        slots += [(f, a) for f in t.flat_primitives for a in ("normal", "h", "origin", "A", "B")]
        slots.append((K, "background"))
        self.slots = [(o, a, getattr(o, a)) for o, a in slots if dr.grad_enabled(getattr(o, a))]
        parts, self.offsets = [], []
        for _, _, value in self.slots:
            self.offsets.append(sum(dr.width(x) for x in parts))
            parts += [mi.Float(c) for c in value] if dr.depth_v(value) > 1 else [mi.Float(value)]
        self.array = dr.concat(parts) if parts else None

    def values(self, width: int) -> Any:
        """Every coefficient as its width-``width`` gather from the packed array, by
        (id(owner), attr) (:attr:`Context.values`)."""
        out = {}
        for (owner, attr, value), offset in zip(self.slots, self.offsets, strict=True):
            n = len(value) if dr.depth_v(value) > 1 else 1
            comps = [dr.gather(mi.Float, self.array, dr.full(mi.UInt32, offset + c, width))
                     for c in range(n)]
            out[(id(owner), attr)] = (type(value)(*comps) if n > 1 or dr.depth_v(value) > 1
                                      else comps[0])
        return types.MappingProxyType(out)


def _level_search(K: Kernel, o: Any, d: Any, w: Any, diffs: list[tuple[Any, Any]] | None,
                  key: Any, level: int, kept: Any = None, room: Any = None
                  ) -> tuple[Found, Any, ShadowRecord | None, tuple | None, list,
                             tuple[Any, Any, Any], Any]:
    """A level's nearest hits, material codes, shadow tests, children, group masks
    (:func:`_group_masks`), the samples' footprints at the hits (half-width,
    half-extents in texture units, and :attr:`~rtfit.integrator.intersect.Hit.cell`;
    :mod:`~rtfit.integrator.footprint`) and the rays that graze a glass or mirror
    sphere (:func:`footprint.grazed`; None without footprints).

    Everything that has no derivative, and the values the next level needs, runs first,
    detached, as one evaluated kernel: the nearest-hit search, the shadow rays of lights
    unrolled into the kernel (their visibility masks are recorded, then replayed by the
    differentiated shading) and the children's rays as 18 arrays (origin, direction,
    weight; a then b) with their masks. The differentiated kernels and their backward
    pass read these results instead of re-tracing the level's rays; the children's
    derivatives are attached to these values where the next level reads them. ``kept``
    (silhouette twins: 0, the level's rays: 1) scales the children's recorded weights:
    a twin's descendants carry no value, only its weight's derivative. ``room``: the
    samples' distances from the image's sides (:func:`footprint.side_share`).
    """
    with dr.suspend_grad():
        n = dr.width(o)
        alive = dr.full(mi.Bool, True, n)
        found = search(K, o, d, alive, level == 0)
        hit0 = found.hit
        code = K.codes(hit0.valid, hit0.mid)
        log = None
        local = K.t.by_code.get(plugins.LOCAL, [])
        if local and K.light_table is None:
            log = ShadowRecord()
            rules.radiance(K, Context(select=True, shadows=log), hit0, d, w, alive, code)
        k = dr.full(mi.UInt32, level, n)
        specular = level < K.D and (K.t.has_mirror or K.t.has_glass)
        foot, spread, grazing = (None, None, None, None), None, None
        if diffs is not None:
            grazing = footprint.grazed(K, o, d, found.pid, diffs, level)
            spread = [footprint.spread(K, found, o, d, w, k, key, alive, code, dO, dD,
                                       specular) for dO, dD in diffs]
            foot = (*footprint.at_hit(K, spread, hit0.uv is not None, room),
                    None if room is None else (spread[0].p, spread[1].p, room),
                    None if hit0.uv is None else (spread[0].uv, spread[1].uv))
        children = None
        if specular:
            # No shadow log inside: real branches.
            a, b = rules.children(K, Context(), hit0, d, w, k, key, alive, code)
            for child in (a, b):
                child.mask &= ~rules.cut(K, child, k + 1)
                if kept is not None:
                    child.w = child.w * kept
            # The children's differentials: the hit's, and each direction's.
            ray_diffs = [] if spread is None else [*spread[0].p, *spread[1].p, *spread[0].a,
                                                   *spread[1].a, *spread[0].b, *spread[1].b]
            children = (_record(hit0, a, b) + ray_diffs, a.mask, b.mask)
        fields = [hit0.valid, hit0.t, hit0.mid, hit0.N, hit0.p, hit0.offset, found.pid,
                  found.centre, found.radius, found.h,
                  *(() if hit0.uv is None else (hit0.uv,)), *(() if code is None else (code,))]
        groups = _group_masks(K, hit0, code)
        dr.eval(*fields, *(() if log is None else log.masks), *(m for _, m in groups),
                *(() if grazing is None else (grazing,)),
                *(() if children is None else (*children[0], *children[1:])),
                *(x for x in foot[:2] if x is not None), *(() if foot[2] is None else foot[2][:2]),
                *(foot[3] or ()))
    return found, code, log, children, groups, foot, grazing


def _record(hit: Hit, a: rules.Child, b: rules.Child) -> list[Any]:
    """Both children's rays as 18 floats (origin, direction, weight; a then b)."""
    return [*spawn(hit, a.d), *a.d, *a.w, *spawn(hit, b.d), *b.d, *b.w]


def _group_masks(K: Kernel, hit: Hit, code: Any) -> list[tuple[str, Any]]:
    """A level's lanes by what their derivative needs, as masks: ``(kind, mask)``.

    ``"miss"``: the background times the weight; ``"local"`` (emissive and local
    materials): shading, no children; ``"specular"`` (mirror, glass): children only.
    Each group is differentiated at its own width, so that no lane evaluates (and
    differentiates) the selects of the other materials' rules.
    """
    codes = set(K.t.by_code)
    specular = set(rules.SPECULAR)
    if code is None:
        spec = hit.valid if codes & specular else dr.full(mi.Bool, False, dr.width(hit.valid))
    else:
        spec = hit.valid & ((code == plugins.MIRROR) | (code == plugins.GLASS))
    masks = [("miss", ~hit.valid), ("local", hit.valid & ~spec), ("specular", spec)]
    if not codes - specular:
        masks.pop(1)
    if not codes & specular:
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


def _join(x: Any, y: Any) -> Any:
    """The lanes of ``x`` followed by those of ``y`` (differentiable)."""
    if dr.width(x) == 0 or dr.width(y) == 0:
        return y if dr.width(x) == 0 else x
    return tables.concat([x, y])


def _pixel_at(K: Kernel, at: Any) -> Any:
    """The index of the pixel holding the image position ``at`` (pixels), clamped to the
    image."""
    W, H = K.camera.width, K.camera.height
    x = dr.clip(mi.Int32(dr.floor(at.x)), 0, W - 1)
    y = dr.clip(mi.Int32(dr.floor(at.y)), 0, H - 1)
    return mi.UInt32(y * W + x)


class _Rays:
    """A level's rays: camera rays at level 0, then the parent level's children.

    Their values are read from the parent's 18 children arrays at the parent's lane
    ``src`` (child a for the first ``na`` rays, b after), their derivatives from the
    parent's differentiated children ``parents`` (literal zeros carrying the 18 values'
    derivatives; forward passes: leaves holding their tangents) at its lane in its
    group, ``par``.
    """

    def __init__(self, K: Kernel, pixel: Any, sub: Any):
        self.K, self.pixel, self.sub = K, pixel, sub
        #: per lane, the pixel its radiance goes to: its sample's (a twin's: its edge's)
        self.target = pixel
        self.records = self.src = self.parents = self.par = self.is_a = None
        self.silhouettes: footprint.Silhouettes | None = None
        #: per lane, its sample's distances from the image's nearest sides along x and
        #: y (pixels; edges only)
        self.room: Any = None
        #: per lane, its sample's position in the image (pixels; edges only)
        self.position: Any = None
        if K.settings.edges:
            W, H = K.camera.width, K.camera.height
            fx, fy = sample_offset(pixel, sub, K.spp, K.seed)
            x, y = mi.Float64(pixel % W) + fx, mi.Float64(pixel // W) + fy
            self.room = mi.Vector2f(mi.Float(dr.minimum(x, W - x)),
                                    mi.Float(dr.minimum(y, H - y)))
            self.position = mi.Vector2f(mi.Float(x), mi.Float(y))
        #: per lane, the glass or mirror sphere whose rim band the lane or an ancestor hit
        #: (:func:`~rtfit.integrator.footprint.grazed`); None if none
        self.frozen: Any = None
        #: per lane, the sphere whose rim band the lane itself enters (the level's share
        #: of :attr:`frozen`); None if none
        self.now: Any = None
        #: per lane, whose rim's twin it is or descends from
        #: (:attr:`~rtfit.integrator.footprint.Silhouettes.kind`); None if none
        self.twin: Any = None

    def next_level(self, records: list, src: Any, na: int, parents: Any, par: Any,
                   pixel: Any, parent: Any) -> None:
        """The children ``src`` of the level just traced become the rays (a before b)."""
        self.records, self.src, self.parents, self.par = records, src, parents, par
        self.is_a = dr.arange(mi.UInt32, dr.width(src)) < dr.opaque(mi.UInt32, na)
        self.pixel = self.target = pixel
        self.silhouettes, self.now = None, None
        if self.frozen is not None:
            self.frozen = dr.gather(mi.UInt32, self.frozen, parent)
        if self.twin is not None:
            self.twin = dr.gather(mi.UInt32, self.twin, parent)
        if self.room is not None:
            self.room = dr.gather(mi.Vector2f, self.room, parent)
            self.position = dr.gather(mi.Vector2f, self.position, parent)

    def add_twins(self, near: Any, silhouettes: footprint.Silhouettes) -> Any:
        """Append the twins of the rays ``near``, each in the pixel of its edge's point
        nearest its sample; the lanes' sources (for other per-lane arrays to follow)."""
        n = dr.width(self.pixel)
        at = tables.concat([dr.arange(mi.UInt32, n), near])
        self.pixel = dr.gather(mi.UInt32, self.pixel, at)
        self.target = dr.gather(mi.UInt32, self.target, at)
        if self.position is not None:
            self.position = dr.gather(mi.Vector2f, self.position, at)
            edge = _pixel_at(self.K, self.position + silhouettes.shift)
            self.target = dr.select(silhouettes.kept > 0, self.target, edge)
        if self.records is None:
            self.sub = dr.gather(mi.UInt32, self.sub, at)
        else:
            self.src = dr.gather(mi.UInt32, self.src, at)
            self.is_a = dr.gather(mi.Bool, self.is_a, at)
            if self.par is not None:
                self.par = dr.gather(mi.UInt32, self.par, at)
        self.silhouettes = silhouettes
        if self.room is not None:
            self.room = dr.gather(mi.Vector2f, self.room, at)
        if self.frozen is not None:
            self.frozen = dr.gather(mi.UInt32, self.frozen, at)
        twin = silhouettes.kind
        self.twin = (twin if self.twin is None
                     else dr.maximum(twin, dr.gather(mi.UInt32, self.twin, at)))
        return at

    def freeze(self, grazing: Any) -> None:
        """Freeze the lanes that graze a glass or mirror sphere (:func:`footprint.grazed`)."""
        self.now = grazing
        self.frozen = (grazing if self.frozen is None
                       else dr.select(grazing != limits.NONE, grazing, self.frozen))

    def differentials(self) -> list[tuple[Any, Any]]:
        """The level's rays' differentials (origin, direction) over one sample spacing
        along x and along y (detached)."""
        K = self.K
        if self.records is None:
            spacing = 1.0 / max(1, math.isqrt(K.spp))
            dx, dy = K.camera.differentials(self.pixel, self.sub, K.spp, K.seed, spacing)
            zero = dr.zeros(mi.Vector3f, dr.width(self.pixel))
            return [(zero, dx), (zero, dy)]

        def read(first: int, second: int | None = None) -> Any:
            return mi.Vector3f(*_read(self.records, first, first if second is None else second,
                                      3, self.src, self.is_a))

        base = 18  # after the children's rays: dP x, dP y, a's dD x, y, b's dD x, y
        return [(read(base), read(base + 6, base + 12)),
                (read(base + 3), read(base + 9, base + 15))]

    def __call__(self, lanes: Any, ad: bool = True) -> tuple[Any, Any, Any]:
        """Origin, direction and weight of the level's rays ``lanes`` (all if None)."""
        pixel, sub = self.pixel, self.sub
        if self.records is None:
            p = pixel if lanes is None else dr.gather(mi.UInt32, pixel, lanes)
            s = sub if lanes is None else dr.gather(mi.UInt32, sub, lanes)
            o, d = self.K.camera_ray(p, s)
            return o, self._turned(d, lanes), dr.full(mi.Color3f, 1.0, dr.width(p))
        records, src = self.records, self.src
        j = dr.arange(mi.UInt32, dr.width(src)) if lanes is None else lanes
        is_a = self.is_a if lanes is None else dr.gather(mi.Bool, self.is_a, lanes)
        at = src if lanes is None else dr.gather(mi.UInt32, src, lanes)
        # A lane's parent is read once, unless twins read it again.
        mode = dr.ReduceMode.Permute if self.silhouettes is None else dr.ReduceMode.Auto
        c = _read(records, 0, 9, 9, at, is_a)
        if ad and self.parents is not None:
            pj = dr.gather(mi.UInt32, self.par, j)
            for i in range(9):
                da, db = self.parents[i], self.parents[9 + i]
                if da is None and db is None:
                    continue
                zero = dr.zeros(mi.Float, dr.width(j))
                ga = zero if da is None else dr.gather(mi.Float, da, pj, is_a, mode=mode)
                gb = zero if db is None else dr.gather(mi.Float, db, pj, ~is_a, mode=mode)
                c[i] = dr.replace_grad(c[i], dr.select(is_a, ga, gb))
        return (mi.Point3f(*c[0:3]), self._turned(mi.Vector3f(*c[3:6]), lanes),
                mi.Color3f(*c[6:9]))

    def _turned(self, d: Any, lanes: Any) -> Any:
        """Twins' directions turned across their silhouettes."""
        sil = self.silhouettes
        if sil is None:
            return d
        turn = sil.turn if lanes is None else dr.gather(mi.Vector3f, sil.turn, lanes)
        kept = sil.kept if lanes is None else dr.gather(mi.Float, sil.kept, lanes)
        return dr.select(kept > 0, d, dr.normalize(d + turn))


def _read(records: list, a: int, b: int, count: int, at: Any, is_a: Any) -> list[Any]:
    """``count`` consecutive record arrays at the parents' lanes ``at``: from index ``a``
    for the lanes of child a, from ``b`` for those of child b."""
    return [dr.select(is_a, dr.gather(mi.Float, records[a + i], at, is_a),
                      dr.gather(mi.Float, records[b + i], at, ~is_a)) for i in range(count)]


def _levels(K: Kernel, pixel: Any, sub: Any, key: Any, adjoint: Any = None,
            tangents: _Tangents | None = None) -> None:
    """The levels traced one after another: each level's radiance gets its pixels'
    ``adjoint`` and is enqueued for the backward traversal, or ``tangents`` pushes each
    column's forward pass through the level."""
    packed = _Packed(K)
    enqueued = []  # each level's radiance, held until the backward traversal
    rays = _Rays(K, pixel, sub)
    for level in range(K.D + 1):
        with dr.suspend_grad():  # the search runs at the level's width, detached
            o0, d0, w0 = rays(None, ad=False)
            diffs = rays.differentials() if K.settings.edges else None
            twins = (None if diffs is None
                     else footprint.silhouettes(K, o0, d0, w0, diffs, level, rays.room))
            if twins is not None:
                at = rays.add_twins(*twins)
                pixel = rays.target
                if not K.deterministic:
                    key = tuple(dr.gather(mi.UInt32, x, at) for x in key)
                o0, d0, w0 = rays(None, ad=False)
                diffs = rays.differentials()
        found, code, log, children, masks, foot, grazing = _level_search(
            K, o0, d0, w0, diffs, key, level,
            None if rays.silhouettes is None else rays.silhouettes.kept, rays.room)
        if grazing is not None:
            rays.freeze(grazing)
        spec = None  # the specular group: its lanes, width and differentiated children
        outputs = []  # the groups' radiance and pixels (forward columns)
        for kind, lanes in _groups(masks):
            m = dr.width(pixel) if lanes is None else dr.width(lanes)

            def take(x: Any, lanes: Any = lanes) -> Any:
                return x if lanes is None or x is None else dr.gather(type(x), x, lanes)

            ctx = (Context(select=True, values=packed.values(m)) if packed.slots
                   else Context(select=True))
            bg = ctx.value(K, "background")
            o, d, w = rays(lanes)
            if rays.silhouettes is not None:
                w = w * rays.silhouettes.weight(K, ctx, take, o, d)
            if rays.frozen is not None:
                ctx, o, d = _frozen(K, ctx, take(rays.frozen), take(rays.now), o, d)
            pix = take(pixel)
            parts = []  # what goes to other pixels: (radiance, pixels)
            if kind == "miss":
                L = rules.terminate(w, bg)
            else:
                L, spec, parts = _shade_group(K, ctx, kind, level, found, code, log, children,
                                              key, take, m, lanes, o, d, w, bg, spec, foot,
                                              take(rays.twin), take(rays.position))
            for radiance, to in ((L, pix), *parts):
                if tangents is not None:
                    outputs.append((radiance, to))
                elif dr.grad_enabled(radiance):
                    # The image's adjoint at each ray's pixel: what the scatter's backward
                    # pass would gather, without forming the image (only its derivative is
                    # wanted).
                    dr.set_grad(radiance, dr.gather(mi.Color3f, adjoint, to))
                    dr.enqueue(dr.ADMode.Backward, radiance)
                    enqueued.append(radiance)
        if tangents is not None:
            leaves = tangents.level(outputs, None if spec is None else spec[2])
            if spec is not None and leaves is not None:
                spec = (spec[0], spec[1], leaves)
            del outputs
        if children is None:
            break
        records, ma, mb = children
        ia, ib = dr.compress(ma), dr.compress(mb)
        na, live = dr.width(ia), dr.width(ia) + dr.width(ib)
        if live == 0:
            break
        if live > limits.MAX_LEVEL_RAYS:
            raise RenderError(
                f"course: a derivative render needs {live} rays at depth {level + 1} (at most "
                f"{limits.MAX_LEVEL_RAYS} fit); lower max_depth, spp or the image size, or set "
                "cutoff")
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
        rays.next_level(records, src, na, parents, par, pixel, parent)
        if not K.deterministic:
            key = tuple(dr.gather(mi.UInt32, x, parent) for x in key)
        dr.eval(pixel, *(() if par is None else (par,)), *(() if K.deterministic else key))


def _frozen(K: Kernel, ctx: Context, frozen: Any, now: Any, o: Any, d: Any
            ) -> tuple[Context, Any, Any]:
    """Lanes in (or descended from) a glass or mirror sphere's rim band: that sphere's
    values detached, and the ray detached where it enters the band (``now``)."""
    if now is not None:
        band = now != limits.NONE
        o = dr.select(band, dr.detach(o), o)
        d = dr.select(band, dr.detach(d), d)
    values = dict(ctx.values)
    for i, s in enumerate(K.t.spheres):
        mine = frozen == i
        for attr in ("centre", "radius"):
            v = ctx.value(s, attr)
            if dr.grad_enabled(v):
                values[(id(s), attr)] = dr.select(mine, dr.detach(v), v)
    return ctx.replace(values=types.MappingProxyType(values)), o, d


def _shade_group(K: Kernel, ctx: Context, kind: str, level: int, found: Found, code: Any,
                 log: ShadowRecord | None, children: tuple | None, key: Any, take: Any,
                 m: int, lanes: Any, o: Any, d: Any, w: Any, bg: Any,
                 spec: tuple | None, foot: tuple[Any, Any, Any, Any], twin: Any,
                 position: Any) -> tuple[Any, tuple | None, list]:
    """A hit group's differentiated radiance: shading (``"local"``) or the background
    of children that end here (``"specular"``); the specular group's children; and what
    goes to other pixels than the lanes' own: an emitter's checker borders' motion, as
    (radiance, the borders' pixels) (:func:`footprint.border_shares`; ``position``: the
    lanes' samples' image positions, None without edges). ``twin``: per lane, whose rim's
    twin it is or descends from (None if none)."""
    # Only what the group's rules read is gathered.
    h0, radius = found.hit, take(found.radius)
    p = take(h0.p)
    hit = Hit(dr.full(mi.Bool, True, m), take(h0.t), take(h0.mid), take(h0.N), p,
              take(h0.uv) if kind == "local" else None, ray_offset(K, p, radius))
    if K.geometry_grad:
        pid, centre, h = take(found.pid), take(found.centre), take(found.h)
    else:  # the primitive still places a checker's texture coordinates
        pid = take(found.pid) if hit.uv is not None else None
        centre = h = None
    if K.geometry_grad or dr.grad_enabled(o, d):
        hit = attach(K, ctx, Found(hit, pid, centre, radius, h), o, d)
    # The material code, unless the group's lanes all have the same one.
    present = set(K.t.by_code) & set(rules.SPECULAR if kind == "specular" else
                                     (plugins.EMISSIVE, plugins.LOCAL))
    cg = take(code) if len(present) > 1 else None
    alive = dr.full(mi.Bool, True, m)
    if kind == "local":
        if K.settings.edges:
            # Shadows' boundaries count at every depth: seen directly, in mirrors and
            # through glass.
            hit.width = take(foot[0])
            hit.uv_width = take(foot[1])
            hit.cell = None if foot[2] is None else tuple(take(x) for x in foot[2])
            hit.twin = twin
            if foot[3] is not None and position is not None:
                per_pixel = max(1, math.isqrt(K.spp))
                hit.uv_rate = tuple(take(x) * per_pixel for x in foot[3])
        if log is not None:
            ctx = ctx.replace(shadows=ShadowReplay([take(x) for x in log.masks]))
        borders: list | None = None if hit.uv_rate is None else []
        L, _ = rules.radiance(K, ctx, hit, d, w, alive, cg, borders)
        return L, spec, [(term, _pixel_at(K, position + shift)) for term, shift in borders or ()]
    k = dr.full(mi.UInt32, level, m)
    kg = key if K.deterministic else tuple(take(x) for x in key)
    a, b = rules.children(K, ctx, hit, d, w, k, kg, alive, cg)
    L = dr.zeros(mi.Color3f, m)
    for child in (a, b):
        L += rules.terminate(child.w, bg, rules.ends(K, child, k + 1))
    if children is not None:
        # Literal zeros with the children's derivatives: no kernel computes their values
        # again (the search kernel wrote them).
        ad = [dr.replace_grad(dr.zeros(mi.Float, m), v) if dr.grad_enabled(v) else None
              for v in _record(hit, a, b)]
        if any(x is not None for x in ad):
            spec = (lanes, m, ad)
    return L, spec, []
