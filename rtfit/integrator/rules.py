"""The course's rules at a hit, traced into whichever loop calls them.

* :func:`terminate`: a ray that hits nothing, or a child beyond ``max_depth`` (or cut
  off by the weight cut-off), returns its weight times the background.
* :func:`radiance`: what ends at a hit: an emitter's radiance (or its checker), or
  local illumination: ambient plus, per light, the Lambert and Blinn-Phong terms of
  a light that a shadow ray reaches; no recursion.
* :func:`children`: the rays a hit spawns: a mirror's kr-weighted reflection, glass's
  Fresnel-weighted reflection and refraction (total internal reflection: reflection
  only). Stochastic branching follows one of glass's two rays, reflection with
  probability F, at weight 1.

Only what the scene uses is traced (material branches, light types, checker lookups),
and each material's code is a symbolic branch that packets of lanes without such a hit
skip. Lights are unrolled into the kernel up to ``UNROLL_LIGHTS``; beyond, a loop runs
over a table of lights (``course_lights`` holds many lights as one such table).
Coefficients are opaque Dr.Jit variables, so a new value re-uses the compiled kernel;
the rules read them through the call's :class:`~rtfit.integrator.kernel.Context`.

The settings' ``mistakes`` (:mod:`~rtfit.integrator.mistakes`) make the rules they
name trace a mistaken variant, each a Python-level branch beside the correct rule (and
:func:`camera_rule`, :func:`depth_limit` give the camera and the depth limit that the
kernel's rays follow); without mistakes the rules trace as they always do.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import drjit as dr
import mitsuba as mi

from rtfit import modes, optics, plugins
from rtfit.integrator import footprint, limits
from rtfit.integrator import mistakes as catalogue
from rtfit.integrator.camera import Camera, unit_float
from rtfit.integrator.intersect import Hit, intersect, occluded, spawn
from rtfit.integrator.kernel import Context, Kernel, Settings
from rtfit.integrator.tables import Material

SPECULAR = (plugins.MIRROR, plugins.GLASS)


@dataclass
class Child:
    d: Any
    w: Any
    mask: Any
    #: children that see the background whatever their depth (a NaN direction: ``no-tir``)
    lost: Any = None


def when(ctx: Context, mask: Any, fn: Callable[[], tuple], zeros: tuple) -> tuple:
    """``fn()`` where ``mask`` holds, ``zeros`` elsewhere (of the types of ``zeros``).

    A symbolic branch, which packets of lanes without such a lane skip entirely; with
    ``ctx.select``, a select.
    """
    if ctx.select:
        return tuple(dr.select(mask, v, z) for v, z in zip(fn(), zeros, strict=True))
    return dr.if_stmt((), mask, lambda: tuple(type(z)(v) for v, z in zip(fn(), zeros,
                                                                            strict=True)),
                      lambda: tuple(type(z)(z) for z in zeros), mode="symbolic")


# ---------------------------------------------------------------------------- material lookups


def pick(ctx: Context, mid: Any, items: list[Material], attr: str, default: Any) -> Any:
    """The attribute ``attr`` of the material ``mid`` among ``items`` (a short select chain)."""
    present = [m for m in items if hasattr(m.bsdf, attr)]
    if not present:
        return default
    value = ctx.value(present[-1].bsdf, attr)
    if len(present) == 1 and len(present) == len(items):
        return value
    if len(present) < len(items):
        value = dr.select(mid == present[-1].index, value, default)
    for m in reversed(present[:-1]):
        value = dr.select(mid == m.index, ctx.value(m.bsdf, attr), value)
    return value


def among(mid: Any, items: list[Material]) -> Any:
    """Mask of lanes whose material is one of ``items``."""
    mask = mi.Bool(False)
    for m in items:
        mask |= mid == m.index
    return mask


def _checker_colour(ctx: Context, hit: Hit, items: list[Material], base: str,
                    second: str, filter_twins: bool = False, borders: list | None = None
                    ) -> Any:
    """``base`` of the hit's material, or ``second`` on the odd cells of its checker.

    With the hit's footprint (derivative renders), the colour's derivative includes
    the motion of the checker's borders across it (:func:`footprint.odd_share`). With
    ``filter_twins`` (emitters), the twins of a glass sphere's rim and of a mirror
    sphere's seen directly (:attr:`Hit.twin`) see the checker box-filtered over it; without
    it (a lit checker), a mirror's twins only. The rim's band ends where the views
    through the glass or in the mirror are squeezed, their borders closer than a
    footprint: the inside twin's value multiplies the rim's motion, and the rays beside it
    count the motion of the borders through that filter, which the twin's value then
    meets. (A glass rim's twins read a lit checker point by point: filtered, the image sum
    of a glass ball translated over a lit floor drifted from the differences'.)
    With ``borders`` (a list) and the hit's :attr:`Hit.uv_rate`, the borders' motion is
    not in the colour returned: it is appended to ``borders``, per family of borders its
    colour term and the shift to the pixel it goes to
    (:func:`footprint.border_shares`).
    """
    mid = hit.mid
    colour = pick(ctx, mid, items, base, mi.Color3f(0.0))
    checkered = [m for m in items if m.bsdf.has_checker]
    if not checkered:
        return colour
    size = pick(ctx, mid, checkered, "check_size", mi.Float(1.0))
    other = pick(ctx, mid, checkered, second, mi.Color3f(0.0))
    odd_ok = among(mid, checkered)
    picked = plugins.checker_pick(hit.uv, size, colour, other, odd_ok)
    if hit.uv_box is not None:
        centre, ax, ay = hit.uv_box
        share, weight = footprint.cell_share(hit.uv + centre, size, ax, ay)
        filtered = dr.fma(share, other - colour, colour)
        picked = dr.select(odd_ok, dr.fma(weight, filtered - picked, picked), picked)
    if hit.uv_width is None:
        return picked
    if hit.twin is not None:
        filtered = hit.twin > 0 if filter_twins else hit.twin == footprint.MIRROR_TWIN
        share = dr.detach(footprint.box_share(hit.uv, size, hit.uv_width))
        picked = dr.select(filtered & odd_ok, dr.fma(share, other - colour, colour), picked)
    if borders is not None and hit.uv_rate is not None:
        for term, shift in footprint.border_shares(hit.uv, size, hit.uv_width, hit.uv_rate):
            borders.append((dr.select(odd_ok, term * dr.detach(other - colour), 0.0), shift))
        return picked
    moved = footprint.odd_share(hit.uv, dr.detach(size), hit.uv_width)
    return picked + dr.select(odd_ok, moved * dr.detach(other - colour), 0.0)


# ---------------------------------------------------------------------------- ends of rays


def terminate(w: Any, background: Any, ends: Any = None) -> Any:
    """What a ray that ends without a hit or beyond max_depth returns: w × background
    (where ``ends``, if given; 0 elsewhere)."""
    if ends is None:
        return w * background
    return dr.select(ends, w * background, 0.0)


def ends(K: Kernel, child: Child, k_child: Any) -> Any:
    """Children that end at once: beyond max_depth, or cut off by the weight cut-off
    (or lost)."""
    end = (k_child > K.D) | cut(K, child, k_child)
    if child.lost is not None:
        end |= child.lost
    return child.mask & end


def depth_limit(settings: Settings) -> int:
    """The depth D beyond which children see the background: max_depth.

    ``depth-off-by-one``: max_depth + 1.
    """
    if "depth-off-by-one" in settings.mistakes:
        return settings.max_depth + 1
    return settings.max_depth


def offset_rule(offset: Any, settings: Settings) -> Any:
    """How far a hit's secondary rays start off it: ``offset``, by the course rule.

    ``ray-offset-missing``: 0, they start on the surface and may meet it again (acne).
    """
    if "ray-offset-missing" in settings.mistakes:
        return offset * 0.0
    return offset


def cut(K: Kernel, child: Child, k_child: Any) -> Any:
    """Children whose weight bound × the largest radiance is below the cut-off."""
    if K.cutoff <= 0:
        return dr.full(mi.Bool, False, dr.width(child.mask))
    levels = mi.Float(K.D) - mi.Float(k_child)
    bound = dr.max(dr.detach(child.w)) * K.radiance_bound
    if K.gain > 1:
        bound = bound * dr.power(K.gain, levels)
    return child.mask & (bound < K.cutoff)


# ---------------------------------------------------------------------------- what ends at a hit


def radiance(K: Kernel, ctx: Context, hit: Hit, d: Any, w: Any, active: Any,
             code: Any, borders: list | None = None) -> tuple[Any, Any]:
    """w × (background on a miss, emission, local illumination); and the shadow rays.
    With ``borders`` (a list), an emitter's checker borders' motion is appended to it as
    (w × its colour term, the shift to its pixel) and left out of the radiance
    (:func:`_checker_colour`)."""
    t = K.t
    n = dr.width(active)
    owner = ctx.owner(active)
    L = terminate(w, ctx.value(K, "background"), owner & ~hit.valid)
    nshadow = dr.zeros(mi.UInt32, n)
    here = active & hit.valid

    def is_code(c: int) -> Any:
        return here if code is None else here & (code == c)

    emissive = t.by_code.get(plugins.EMISSIVE, [])
    if emissive:
        lit = is_code(plugins.EMISSIVE) & owner
        moved: list | None = None if borders is None else []
        (Le,) = when(ctx, lit, lambda: (w * _checker_colour(
            ctx, hit, emissive, "radiance", "radiance2", filter_twins=True, borders=moved),),
            (dr.zeros(K.real.Color3, n),))
        L += Le
        for term, shift in moved or ():
            borders.append((dr.select(lit, w * term, 0.0), shift))
    local = t.by_code.get(plugins.LOCAL, [])
    if local:
        is_l = is_code(plugins.LOCAL)

        def shade() -> tuple[Any, Any]:
            I, ns = local_illumination(K, ctx, hit, d, local, is_l)
            return w * I, ns

        Ll, nshadow = when(ctx, is_l, shade, (dr.zeros(K.real.Color3, n), dr.zeros(mi.UInt32, n)))
        L += Ll
    return L, nshadow


def _visibility(K: Kernel, ctx: Context, o: Any, sd: Any, tmax: Any, lit: Any) -> Any:
    """Shadow-ray test: blocked lanes (recorded, or replayed, by the call's shadow log)."""
    log = ctx.shadows
    if log is not None and log.replay:  # tested by an earlier (detached) pass
        return log.next()
    # Visibility has no derivative: tested detached, in a real branch always.
    n = dr.width(lit)
    test = occluded
    if "glass-no-shadow" in K.settings.mistakes and K.t.has_glass:
        def test(K: Kernel, o: Any, d: Any, tmax: Any, active: Any) -> Any:
            return dr.all(_transmittance(K, ctx, o, d, tmax, active, mirrors=False) == 0.0)
    if not K.settings.shadows:  # every light seen
        blocked = dr.full(mi.Bool, False, n)
    else:
        with dr.suspend_grad():
            (blocked,) = dr.if_stmt(
                (), lit, lambda: (test(K, dr.detach(o), dr.detach(sd), dr.detach(tmax), lit),),
                lambda: (dr.full(mi.Bool, False, n),), mode="symbolic")
    if log is not None:
        log.add(blocked)
    return blocked


def _step_past(hit: Hit, d: Any) -> Any:
    """Where a shadow ray's search goes on past a surface it passes: the hit moved to
    ``d``'s side by its secondary rays' offset, and at least by the course rule's for a
    flat surface (``ray-offset-missing`` makes theirs 0, and the search must move on)."""
    step = dr.maximum(hit.offset, dr.max(dr.abs(hit.p)) * limits.RAY_EPSILON)
    return dr.fma(dr.mulsign(step, dr.dot(hit.N, d)), hit.N, hit.p)


def _transmittance(K: Kernel, ctx: Context, o: Any, d: Any, tmax: Any, active: Any,
                   mirrors: bool = True) -> Any:
    """What of a light reaches the end of the shadow ray (o, d, tmax) through the glass
    (and, with ``mirrors``, the mirrors) on it: at each glass surface it crosses 1 − F,
    Schlick's F at the ray's cosine |d·N| (the same r0 from either side; with
    ``glass-no-shadow``, 1), at each mirror its kr; 0 past any other surface. The search
    steps past each such surface it meets. ``shadow-transmits`` shades by it, and
    ``glass-no-shadow`` alone blocks where it is 0 (``mirrors=False``)."""
    t = K.t
    n = dr.width(active)
    glass = t.by_code.get(plugins.GLASS, [])
    mirror = t.by_code.get(plugins.MIRROR, []) if mirrors else []
    keep_glass = "glass-no-shadow" in K.settings.mistakes
    if not K.settings.shadows:
        return dr.full(K.real.Color3, 1.0, n)

    def cond(o: Any, tmax: Any, seen: Any, going: Any) -> Any:
        return going

    def body(o: Any, tmax: Any, seen: Any, going: Any) -> tuple[Any, Any, Any, Any]:
        hit = intersect(K, o, d, going)
        near = going & hit.valid & (hit.t < tmax)
        factor = dr.zeros(K.real.Color3, n)
        through = mi.Bool(False)
        if glass:
            is_g = among(hit.mid, glass)
            F = 0.0 if keep_glass else optics.fresnel_schlick(
                pick(ctx, hit.mid, glass, "eta", mi.Float(1.5)), dr.abs(dr.dot(d, hit.N)))
            factor = dr.select(is_g, K.real.Color3(1.0 - F), factor)
            through |= is_g
        if mirror:
            is_m = among(hit.mid, mirror)
            factor = dr.select(is_m, pick(ctx, hit.mid, mirror, "kr", mi.Color3f(0.0)), factor)
            through |= is_m
        seen = dr.select(near, seen * factor, seen)
        through &= near
        past = _step_past(hit, d)
        tmax = dr.select(through, tmax - dr.norm(past - o), tmax)
        return dr.select(through, past, o), tmax, seen, through

    with dr.suspend_grad():
        out = dr.while_loop((K.real.Point3(dr.detach(o)), K.real.Float(dr.detach(tmax)),
                             dr.full(K.real.Color3, 1.0, n), mi.Bool(active)), cond, body,
                            label="shadow through specular surfaces")
    return out[2]


def local_illumination(K: Kernel, ctx: Context, hit: Hit, d: Any, items: list[Material],
                       active: Any) -> tuple[Any, Any]:
    """Ambient plus shadow-tested point and directional lights; no recursion."""
    t = K.t
    n = dr.width(active)
    kd = _checker_colour(ctx, hit, items, "kd", "kd2")
    N = hit.N
    Ns = dr.select(dr.dot(d, N) < 0, N, -N)
    V = -d
    I = dr.zeros(K.real.Color3, n)
    if t.ambient is not None:
        explicit = [m for m in items if not m.bsdf.ka_follows_kd]
        ka = kd
        if explicit:
            ka = dr.select(among(hit.mid, explicit),
                           pick(ctx, hit.mid, explicit, "ka", mi.Color3f(0.0)), kd)
        ambient = ka * ctx.value(t.ambient, "radiance")
        if "ambient-per-light" in K.settings.mistakes:  # once in each light's term
            ambient = ambient * t.n_lights
        I += dr.select(ctx.owner(active), ambient, 0.0)
    glossy = any(m.bsdf.glossy for m in items)
    ks = pick(ctx, hit.mid, items, "ks", mi.Color3f(0.0)) if glossy else None
    shininess = pick(ctx, hit.mid, items, "shininess", mi.Float(1.0)) if glossy else None

    def term(Ldir: Any, Il: Any, o: Any, sd: Any, tmax: Any, mask: Any,
             to_point: bool) -> tuple[Any, Any]:
        """One light's contribution, shadow ray (o, sd, tmax) tested; and its lit mask."""
        NL = dr.dot(Ns, Ldir)
        lit = mask & (NL > 0)

        def shading() -> Any:
            value = kd * NL
            if ks is not None:
                H = dr.normalize(Ldir + V)
                NH = dr.dot(Ns, H)
                value += ks * dr.select(NH > 0, dr.power(dr.maximum(NH, limits.TINY), shininess),
                                        0.0)
            return value

        def visible() -> tuple[Any]:
            blocked = _visibility(K, ctx, o, sd, tmax, lit)
            value = shading()
            if hit.width is None:
                return (dr.select(~blocked, Il * value, 0.0),)
            # The shadow's borders moving across the footprint (value 0).
            across = hit.width * dr.sqrt(dr.abs(dr.dot(Ns, sd)) / dr.maximum(
                dr.abs(dr.dot(Ns, d)), 0.05))
            moved = footprint.visible_share(K, ctx, o, sd, tmax, across, to_point,
                                            hit.cell)
            return (Il * value * (dr.select(~blocked, 1.0, 0.0) + moved),)

        def transmitted() -> tuple[Any]:  # shadow-transmits (primal renders only)
            return (Il * shading() * _transmittance(K, ctx, o, sd, tmax, lit),)

        shaded = transmitted if "shadow-transmits" in K.settings.mistakes else visible
        (value,) = when(ctx, lit, shaded, (dr.zeros(K.real.Color3, n),))
        return value, lit

    def point(pos: Any, Il: Any, inverse_square: Any, mask: Any) -> tuple[Any, Any]:
        to_light = pos - hit.p
        dist2 = dr.squared_norm(to_light)
        Ldir = to_light * dr.rsqrt(dr.maximum(dist2, limits.TINY))
        falloff = dr.maximum(dist2, limits.TINY)
        if "falloff-distance" in K.settings.mistakes:  # 1/r for 1/r²
            falloff = dr.sqrt(falloff)
        Il = dr.select(inverse_square, Il / falloff, Il)
        o = spawn(hit, Ldir)
        to = pos - o
        dist = dr.norm(to)
        return term(Ldir, Il, o, to / dist, dist * (1.0 - limits.SHADOW_EPSILON), mask, True)

    def directional(Ldir: Any, Il: Any, mask: Any) -> tuple[Any, Any]:
        o = spawn(hit, Ldir)
        return term(Ldir, Il, o, Ldir, dr.full(K.real.Float, dr.inf, n), mask, False)

    nshadow = dr.zeros(mi.UInt32, n)
    if K.light_table is None:
        for light in t.points:
            v, lit = point(ctx.value(light, "position"), ctx.value(light, "intensity"),
                           mi.Bool(light.falloff == "inverse_square"), active)
            I += v
            nshadow += dr.select(lit, 1, 0)
        for light in t.directionals:
            v, lit = directional(-ctx.value(light, "direction"), ctx.value(light, "intensity"),
                                 active)
            I += v
            nshadow += dr.select(lit, 1, 0)
        return I, nshadow

    pos, il, is_point, inv2 = K.light_table
    any_point, any_directional, any_inverse_square = K.table_kinds
    if ctx.chunk is None:
        first, stop = dr.zeros(mi.UInt32, n), mi.UInt32(t.n_lights)
    else:
        first, stop = ctx.chunk.first, ctx.chunk.stop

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


# ---------------------------------------------------------------------------- the camera's mistakes


def camera_rule(camera: Camera, settings: Settings) -> Camera:
    """The camera the rays start from: the course camera (:mod:`~rtfit.integrator.camera`).

    ``camera-handedness``: the right vector up × f instead of f × up (the image mirrored
    left to right); ``fov-axis``: fovy spans the width instead of the height.
    """
    made = settings.mistakes & {"camera-handedness", "fov-axis"}
    if not made:
        return camera
    camera = copy.copy(camera)
    if "camera-handedness" in made:
        camera.right = -camera.right
    if "fov-axis" in made:
        camera.tan_x = camera.tan_x * (camera.height / camera.width)
    return camera


# ---------------------------------------------------------------------------- what a hit spawns


def mirror_rule(d: Any, hit: Hit, w: Any, kr: Any, mistakes: frozenset[str] = frozenset()
                ) -> Child:
    """Perfect mirror: I = kr ⊙ trace(R), R = d − 2(d·N)N.

    ``mirror-sign``: R = normalize(d + 2(d·N)N).
    """
    if "mirror-sign" in mistakes:
        return Child(dr.normalize(d + 2.0 * dr.dot(d, hit.N) * hit.N), w * kr, mi.Bool(True))
    return Child(optics.reflect(d, hit.N), w * kr, mi.Bool(True))


def glass_rule(d: Any, hit: Hit, eta: Any, fresnel: str = modes.DEFAULT_FRESNEL,
               mistakes: frozenset[str] = frozenset()) -> optics.Interface:
    """Dielectric: I = F·trace(R) + (1 − F)·trace(T); total internal reflection: trace(R).

    With ``mistakes`` (:data:`~rtfit.integrator.mistakes.GLASS`), the same steps with
    their mistaken variants: see :func:`_mistaken_glass`.
    """
    if mistakes & catalogue.GLASS:
        return _mistaken_glass(d, hit.N, eta, fresnel, mistakes)
    return optics.glass_interface(d, hit.N, eta, fresnel)


def _mistaken_glass(d: Any, N: Any, eta: Any, fresnel: str, mistakes: frozenset[str]
                    ) -> optics.Interface:
    """:func:`rtfit.optics.glass_interface` with the glass rule's mistakes.

    ``eta-not-inverted``: n = η leaving the glass too. ``normal-not-flipped``: N stays
    outward inside the glass (c = −d·N < 0 there). ``no-tir``: F is not 1 where g² ≤ 0
    (``tir`` stays the mask of those lanes; :func:`children` traces their refracted ray
    as lost). ``schlick-wrong-cosine``: Schlick with g/n, the transmitted cosine.
    ``schlick-wrong-r0``: r0 = (n − 1)/(n + 1).
    """
    out = optics.leaving(-dr.dot(d, N))
    n = eta if "eta-not-inverted" in mistakes else optics.relative_index(eta, out)
    if "normal-not-flipped" not in mistakes:
        N = dr.select(out, -N, N)
    c, g2 = optics.refraction_terms(d, N, n)
    tir = optics.total_internal_reflection(g2)
    g = dr.safe_sqrt(g2)
    if fresnel == "schlick":
        F = optics.fresnel_schlick(n, c)
        if mistakes & catalogue.SCHLICK:
            r0 = ((n - 1.0) / (n + 1.0) if "schlick-wrong-r0" in mistakes
                  else optics.schlick_r0(n))
            m = 1.0 - (g / n if "schlick-wrong-cosine" in mistakes else c)
            F = r0 + (1.0 - r0) * (dr.square(dr.square(m)) * m)
    else:
        F = optics.fresnel(fresnel, n, c, g2)
    if "no-tir" not in mistakes:
        F = dr.select(tir, 1.0, F)
    elif fresnel == "exact" or "schlick-wrong-cosine" in mistakes:
        F = dr.select(tir, dr.nan, F)  # F of g = √(g² < 0), NaN
    T = dr.normalize(optics.refract(d, N, n, c, g))
    return optics.Interface(n, N, c, g2, tir, F, optics.reflect(d, N), T)


def uniform(K: Kernel, key: Any, k: Any) -> Any:
    """A uniform number for the glass choice at depth k of the sample ``key``."""
    bits, _ = mi.sample_tea_32(key[0] ^ (k * 0x9E3779B9), key[1] ^ K.seed)
    return unit_float(bits)


def sample_key(pixel: Any, sub: Any) -> tuple[Any, Any]:
    """The two words that seed a sample's stochastic choices."""
    return mi.sample_tea_32(pixel, sub)


def children(K: Kernel, ctx: Context, hit: Hit, d: Any, w: Any, k: Any, key: Any, active: Any,
             code: Any) -> tuple[Child, Child]:
    """The rays a mirror or glass hit spawns (a: reflected, b: refracted)."""
    t = K.t
    mistakes = K.settings.mistakes
    lose = "no-tir" in mistakes and t.has_glass  # b.lost comes out of the branch too
    n = dr.width(active)
    none = dr.full(mi.Bool, False, n)
    a = Child(d, dr.zeros(K.real.Color3, n), none)
    b = Child(d, dr.zeros(K.real.Color3, n), none)
    here = active & hit.valid

    def is_code(c: int) -> Any:
        return here if code is None else here & (code == c)

    is_m = is_code(plugins.MIRROR) if t.has_mirror else none
    is_g = is_code(plugins.GLASS) if t.has_glass else none

    def specular() -> tuple[Any, ...]:
        ra = rb = Child(d, dr.zeros(K.real.Color3, n), none)
        if t.has_mirror:
            kr = pick(ctx, hit.mid, t.by_code[plugins.MIRROR], "kr", mi.Color3f(0.0))
            ra = mirror_rule(d, hit, w, kr, mistakes)
            ra.mask = is_m
        if t.has_glass:
            eta = pick(ctx, hit.mid, t.by_code[plugins.GLASS], "eta", mi.Float(1.5))
            glass = glass_rule(d, hit, eta, K.fresnel, mistakes)
            F, tir = glass.F, glass.tir
            if mistakes:
                wa, ma, wb, mb = _mistaken_weights(w, F, tir, is_g, mistakes)
            elif K.deterministic:
                wa, ma, wb, mb = w * F, is_g, w * (1.0 - F), is_g & ~tir
            else:  # weight 1; dF/dη rides on the choice
                take_r = tir | (uniform(K, key, k) < F)
                wa, ma, wb, mb = w, is_g & take_r, w, is_g & ~take_r
                if dr.grad_enabled(F):
                    fr, ft = optics.choice_weights(F)
                    wa, wb = w * fr, w * ft
            ra = Child(dr.select(is_g, glass.R, ra.d), dr.select(is_g, wa, ra.w), ra.mask | ma)
            rb = Child(glass.T, wb, mb)
            if "no-tir" in mistakes:  # T of a negative g² is NaN: it meets nothing
                rb.lost = mb & tir
        lost = () if not lose else (none if rb.lost is None else rb.lost,)
        return ra.d, ra.w, ra.mask, rb.d, rb.w, rb.mask, *lost

    if t.has_mirror or t.has_glass:
        zeros = (dr.zeros(K.real.Vector3, n), dr.zeros(K.real.Color3, n), none)
        out = when(ctx, is_m | is_g, specular, zeros + zeros + ((none,) if lose else ()))
        a, b = Child(*out[:3]), Child(*out[3:6])
        if lose:
            b.lost = out[6]
    return a, b


def _mistaken_weights(w: Any, F: Any, tir: Any, is_g: Any, mistakes: frozenset[str]
                      ) -> tuple[Any, Any, Any, Any]:
    """Deterministic branching's weights and masks of glass's two rays, with mistakes.

    ``fresnel-swapped``: (1 − F) for R and F for T (R alone, weight 1, under total
    internal reflection); ``no-one-minus-f``: 1 for T; ``no-tir``: T traced under total
    internal reflection too.
    """
    wa, wb = w * F, w * (1.0 - F)
    if "fresnel-swapped" in mistakes:
        wa, wb = w * (1.0 - F), w * F
        if "no-tir" not in mistakes:
            wa = dr.select(tir, w, wa)
    if "no-one-minus-f" in mistakes:
        wb = w
    mb = is_g if "no-tir" in mistakes else is_g & ~tir
    return wa, is_g, wb, mb
