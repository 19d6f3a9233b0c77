"""Where the equations, the numerics or the machine get into trouble: tested behaviour.

Each case of ``reference/stability.md`` has a test here: the total-internal-reflection
boundary (Schlick's jump against exact Fresnel's continuity), grazing, normal and
tangent incidence, η = 1, η near 1, η < 1, large η, kr 0 and 1, facing mirrors,
the camera inside glass, overlapping, touching and coplanar objects, very large and
very small scenes, stratified sampling, and finiteness of images and derivatives in
both Fresnel modes and both branchings.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from helpers import load_mitsuba, scene_rays, schlick

import rtfit
from rtfit import optics
from rtfit import scene as sc
from rtfit.rendering import Renderer

MODES = ("schlick", "exact")
BRANCHINGS = ("deterministic", "stochastic")

# Tolerances, from float32 rendering (unit roundoff u = 2⁻²⁴ ≈ 6e-8), with margin for
# other CPUs (FMA, AVX2 and AVX-512 round differently):
# float64 arithmetic of a closed form (optics in NumPy): ~1e4 ulp of 1e-16
FLOAT64_RTOL = 1e-12
# a value ≤ 1 formed by a few float32 products: ~16 u
FEW_ROUNDINGS = 1e-6
# radiance ≤ 3 weighted by a float32 Fresnel term of a float32 direction: 1e-6 relative
# in F and in c, 2e-6 absolute where the weights nearly cancel; ×10 margin
FRESNEL = {"rtol": 1e-5, "atol": 2e-6}
# the same near total internal reflection, where exact F's slope (→ ∞ at g = 0)
# multiplies the refracted ray's offset and rounding
STEEP_FRESNEL = {"rtol": 1e-5, "atol": 2e-5}
# a Fresnel weight at normal incidence through (1 − c)⁵ and the normalised ray: ~300 u
NORMAL_INCIDENCE_RTOL = 2e-5
# 65 float32 products of reflectances: ≤ 65 roundings of u each
LONG_PRODUCT_RTOL = 1e-5
# rtfit against the C++ reference program (float32 against float64): the agreement
# criterion of the reference tests
AGREEMENT = 2e-3


def cfg(body: str, *, size=(33, 25), eye="0 0 5", lookat="0 0 0", up="0 1 0", fovy=40,
        background="0 0 0", ambient="0 0 0", depth=5) -> sc.Scene:
    text = (f"image {size[0]} {size[1]}\ncamera eye {eye} lookat {lookat} up {up} fovy {fovy}\n"
            f"background {background}\nambient {ambient}\nmax_depth {depth}\n{body}\n")
    return rtfit.parse_cfg(text, "numerics.cfg")


# ------------------------------------------------------------------ the Fresnel rules themselves


@pytest.mark.parametrize("eta", [1.33, 1.5, 2.42])
def test_schlick_jumps_at_the_critical_angle_and_exact_fresnel_does_not(eta):
    # Leaving glass (n = 1/η), the incident-side cosine at the critical angle is
    # c* = √(1 − n²). Just above it (refraction) Schlick gives r0 + (1 − r0)(1 − c*)^5,
    # far below 1; just below it TIR gives 1. Exact Fresnel tends to 1 as g → 0.
    n = 1 / eta
    c_star = math.sqrt(1 - n * n)
    above, below = c_star * (1 + 1e-9), c_star * (1 - 1e-9)
    f_refr = optics.fresnel("schlick", n, above, optics.g_squared(n, above))
    assert optics.fresnel("schlick", n, below, optics.g_squared(n, below)) == 1.0
    assert f_refr == pytest.approx(schlick(n, above), rel=FLOAT64_RTOL)
    assert 1 - f_refr > 0.8  # the jump: 0.975 (η 1.33), 0.959 (η 1.5), 0.828 (η 2.42)
    exact = [optics.fresnel("exact", n, c_star + e, optics.g_squared(n, c_star + e))
             for e in (1e-2, 1e-4, 1e-6, 1e-8)]
    assert exact[0] < exact[1] < exact[2] < exact[3] < 1  # monotone towards 1: continuous ...
    # ... with the square-root slope of g = √(2c*ε): as ε → 0, 1 − F shrinks 10× per 100×.
    ratio = (1 - exact[2]) / (1 - exact[3])
    assert 9 < ratio < 11, ratio


def test_the_schlick_jump_stays_in_the_image_while_exact_fresnel_converges():
    # The camera below a glass pane (normal +y) looks up through it: its rays leave the
    # glass; beyond the critical angle they are totally reflected to the background.
    # The step between neighbouring pixels across that boundary stays ΔF·(lamp − bg) with
    # Schlick at any resolution; with exact Fresnel it shrinks with the pixel size.
    body = ("material g specular_refraction eta 1.5\nmaterial e emissive radiance 1 1 1\n"
            "quad corner -100 0 -100 edge1 0 0 200 edge2 200 0 0 material g\n"
            "quad corner -400 5 -400 edge1 800 0 0 edge2 0 0 800 material e")
    elevation = math.asin(math.sqrt(1 - 1 / 1.5**2))  # where c = d·(0,1,0) is critical
    look = f"0 {-1 + math.sin(elevation):.9f} {-math.cos(elevation):.9f}"
    steps = {}
    for mode in MODES:
        for height in (64, 512):
            s = cfg(body, size=(3, height), eye="0 -1 0", lookat=look, fovy=20,
                    background="0.25 0.25 0.25", depth=1)
            column = rtfit.render(s, fresnel=mode)[:, 1, 0].astype(np.float64)
            _, d = scene_rays(s)
            tir = optics.total_internal_reflection(optics.g_squared(1 / 1.5, d[:, 1, 1]))
            edge = np.flatnonzero(np.diff(tir.astype(int)))
            assert len(edge) == 1  # exactly one boundary in the column
            steps[mode, height] = abs(column[edge[0] + 1] - column[edge[0]])
    n = 1 / 1.5
    c_star = math.sqrt(1 - n * n)
    jump = (1 - schlick(n, c_star)) * (1 - 0.25)  # 0.719
    for height in (64, 512):
        # (the step is read across one pixel, whose 2 % of the ray's angle moves F)
        assert steps["schlick", height] == pytest.approx(jump, abs=0.02)
    assert steps["exact", 512] < 0.5 * steps["exact", 64]


def test_exact_fresnel_at_oblique_angles_and_exact_total_internal_reflection():
    # A single glass surface between two emitters: I = F·C + (1 − F)·A with exact F of the
    # incident cosine (entering, n = η), handout eq. 11, at every pixel.
    s = cfg("material g specular_refraction eta 1.7\nmaterial a emissive radiance 0.2 0.5 1\n"
            "material c emissive radiance 3 2 1\n"
            "quad corner -50 -50 0 edge1 100 0 0 edge2 0 100 0 material g\n"
            "quad corner -50 -50 -3 edge1 100 0 0 edge2 0 100 0 material a\n"
            "quad corner -50 -50 8 edge1 0 100 0 edge2 100 0 0 material c",
            size=(41, 31), fovy=100, depth=2)
    img = rtfit.render(s, fresnel="exact").astype(np.float64)
    _, d = scene_rays(s)
    c = -d[..., 2]
    g = np.sqrt(1.7**2 + c * c - 1)
    F = 0.5 * (((c - g) / (c + g)) ** 2 + ((1.7**2 * c - g) / (1.7**2 * c + g)) ** 2)
    assert c.min() < 0.55  # oblique: incidence beyond 56°
    expected = F[..., None] * [3, 2, 1] + (1 - F[..., None]) * [0.2, 0.5, 1.0]
    np.testing.assert_allclose(img, expected, **FRESNEL)
    # Leaving glass beyond the critical angle (exact mode): the background, exactly.
    inside = cfg("material g specular_refraction eta 1.5\nmaterial e emissive radiance 1 1 1\n"
                 "quad corner -100 0 -100 edge1 0 0 200 edge2 200 0 0 material g\n"
                 "quad corner -400 5 -400 edge1 800 0 0 edge2 0 0 800 material e",
                 size=(41, 41), eye="0 -1 0", lookat="0 0 -1", fovy=80,
                 background="0.25 0.25 0.25", depth=3)
    img = rtfit.render(inside, fresnel="exact")[..., 0].astype(np.float64)
    _, d = scene_rays(inside)
    up = d[..., 1] > 1e-3
    c = d[..., 1]
    g2 = optics.g_squared(1 / 1.5, c)
    tir = up & (g2 <= -1e-3)
    refr = up & (g2 > 1e-3)
    assert tir.sum() > 50 and refr.sum() > 50
    np.testing.assert_allclose(img[tir], 0.25, atol=FEW_ROUNDINGS)
    F = optics.fresnel("exact", 1 / 1.5, c[refr], g2[refr])
    np.testing.assert_allclose(img[refr], F * 0.25 + (1 - F) * 1.0,
                               atol=STEEP_FRESNEL["atol"])


# ------------------------------------------------------------------ incidence and indices

def _pane(eta: float) -> sc.Scene:
    return cfg(f"material g specular_refraction eta {eta}\nmaterial a emissive radiance 0.2 0.5 1\n"
               "material c emissive radiance 3 2 1\n"
               "quad corner -50 -50 0 edge1 100 0 0 edge2 0 100 0 material g\n"
               "quad corner -50 -50 -3 edge1 100 0 0 edge2 0 100 0 material a\n"
               "quad corner -50 -50 8 edge1 0 100 0 edge2 100 0 0 material c",
               size=(41, 31), fovy=120, depth=2)


def test_eta_one_is_invisible_with_exact_fresnel_but_reflects_at_grazing_with_schlick():
    # η = 1: no refraction (T = d), exact F = 0 everywhere; the handout's Schlick has r0 = 0
    # but F = (1 − c)^5 > 0 away from normal incidence.
    s = _pane(1.0)
    _, d = scene_rays(s)
    c = -d[..., 2]
    exact = rtfit.render(s, fresnel="exact").astype(np.float64)
    np.testing.assert_allclose(exact, np.broadcast_to([0.2, 0.5, 1.0], exact.shape),
                               atol=FEW_ROUNDINGS)
    reflecting = rtfit.render(s, fresnel="schlick").astype(np.float64)
    F = schlick(1.0, c)  # r0 = 0
    expected = F[..., None] * [3, 2, 1] + (1 - F[..., None]) * [0.2, 0.5, 1.0]
    np.testing.assert_allclose(reflecting, expected, **FRESNEL)
    assert F.max() > 0.1  # at 120° field of view the corner pixels reflect an eighth


@pytest.mark.parametrize("mode", MODES)
def test_eta_just_above_one_is_continuous_with_eta_one(mode):
    a = rtfit.render(_pane(1.0), fresnel=mode).astype(np.float64)
    b = rtfit.render(_pane(1.0 + 1e-6), fresnel=mode).astype(np.float64)
    # dI/dη is O(1) per unit η (F and T vary smoothly near η = 1): 1e-6 in η moves values
    # by ~1e-6; float32 rounding of values ≤ 3 adds ~4e-7 (×10 margin).
    np.testing.assert_allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("eta", [0.75, 3.0, 10.0])
def test_eta_below_one_and_large_eta_follow_the_formulas(mode, eta):
    # η < 1 (a bubble: the inside is less dense) totally reflects *entering* rays beyond
    # the critical angle; large η reflects r0 = ((η−1)/(η+1))² at normal incidence.
    s = _pane(eta)
    img = rtfit.render(s, fresnel=mode).astype(np.float64)
    _, d = scene_rays(s)
    c = -d[..., 2]
    g2 = optics.g_squared(eta, c)
    F = optics.fresnel(mode, eta, c, g2)
    expected = F[..., None] * [3, 2, 1] + (1 - F[..., None]) * [0.2, 0.5, 1.0]
    away = np.abs(g2) > 1e-4  # the TIR boundary itself is decided by rounding
    np.testing.assert_allclose(img[away], expected[away], **FRESNEL)
    tir = optics.total_internal_reflection(g2)
    assert tir.any() == (eta < 1)
    r0 = optics.schlick_r0(eta)
    centre = img[15, 20]
    np.testing.assert_allclose(centre, r0 * np.array([3, 2, 1]) + (1 - r0) * np.array(
        [0.2, 0.5, 1.0]), rtol=NORMAL_INCIDENCE_RTOL)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("branching", BRANCHINGS)
def test_grazing_and_tangent_rays_on_a_sphere_are_finite(mode, branching):
    # The sphere's silhouette: rays with |d·N| → 0, and the outermost ones tangent (the
    # discriminant is 0 to rounding). Every pixel and derivative stays finite.
    mi = load_mitsuba()
    import drjit as dr

    body = ("material g specular_refraction eta 1.5\nmaterial m perfect_specular kr 0.9 0.9 0.9\n"
            "material e emissive radiance 1 0.5 0.2 radiance2 0.1 0.2 0.9 check_size 0.3\n"
            "sphere center -0.6 0 0 radius 0.5 material g\nsphere center 0.6 0 0 radius 0.5 "
            "material m\nquad corner -4 -3 -2 edge1 8 0 0 edge2 0 6 0 material e")
    s = cfg(body, size=(200, 150), fovy=20)
    eye, d = scene_rays(s)
    for centre in ((-0.6, 0, 0), (0.6, 0, 0)):
        oc = eye - np.array(centre)
        b = d @ oc
        disc = b * b - (oc @ oc - 0.25)
        assert ((disc > 0) & (disc < 1e-3)).sum() > 20  # grazing pixels exist (|d·N| < 0.07)
    r = Renderer(s, fresnel=mode, branching=branching)
    assert np.isfinite(r.render()).all()
    p = r.params
    dr.enable_grad(p["g.eta"])
    p.update()
    img = mi.render(r.mi_scene, p, spp=1)
    dr.forward(p["g.eta"])
    assert np.isfinite(np.array(img)).all() and np.isfinite(np.array(dr.grad(img))).all()
    dr.disable_grad(p["g.eta"])
    p.update()


# a float32 ray's distance from a point 6 units away, to rounding: a few ulp of 6
# (2⁻²⁴·6 ≈ 3.6e-7); rays three times that beside a sphere's rim are on their side of it
RIM_RESOLUTION = 1e-6


@pytest.mark.parametrize("side", [1.0, -1.0])
@pytest.mark.parametrize("path", ["analytic", "embree"])
def test_rays_passing_just_outside_a_distant_rim_miss_it(side, path):
    # b² − (|oc|² − r²) rounds relative to |oc|² (37 here, not r² = 1): rays that pass
    # just outside hit, at a cosine −d·N of ~1e-3, not ~0, whose derivatives are the
    # derivatives of that false hit. Each ray here misses (side +1) or hits (−1) the sphere
    # by 1 to 10 times RIM_RESOLUTION, measured in float64 from its float32 origin and
    # direction; the sphere test agrees with every one: rtfit's own (analytic scenes) and
    # Mitsuba's preliminary intersection, which finds the hits of scenes beyond the
    # analytic budget (it solves from the ray's point nearest the centre).
    mi = load_mitsuba()
    from rtfit.integrator.intersect import _sphere_roots

    rng = np.random.default_rng(3)
    n = 20000
    eye, centre, radius = np.array([0.0, 0.3, 6.0]), np.array([-1.1, 0.0, 0.0]), 1.0
    axis = centre - eye
    dist = np.linalg.norm(axis)
    axis /= dist
    u = rng.normal(size=(n, 3))
    u -= (u @ axis)[:, None] * axis
    u /= np.linalg.norm(u, axis=1)[:, None]
    sin = (radius + side * rng.uniform(RIM_RESOLUTION, 10 * RIM_RESOLUTION, n)) / dist
    d = (np.sqrt(1 - sin**2)[:, None] * axis + sin[:, None] * u).astype(np.float32)
    o = np.broadcast_to(eye, d.shape).astype(np.float32)
    oc, d64 = o.astype(np.float64) - centre, d.astype(np.float64)
    along = np.sum(oc * d64, axis=1) / np.sum(d64 * d64, axis=1)
    gap = np.linalg.norm(oc - along[:, None] * d64, axis=1) - radius
    assert (side * gap > RIM_RESOLUTION / 2).all()  # each ray on its side, rounded to float32
    if path == "analytic":
        _, _, real = _sphere_roots(mi.Point3f(o.T), mi.Vector3f(d.T),
                                   mi.Point3f(*map(float, centre)), mi.Float(radius))
    else:
        scene = mi.load_dict({"type": "scene", "ball": {
            "type": "sphere", "center": [float(x) for x in centre], "radius": radius}})
        real = scene.ray_intersect_preliminary(mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T)))
        real = real.is_valid()
    assert (np.array(real) == (side < 0)).all()


# ------------------------------------------------------------------ mirrors

@pytest.mark.parametrize("kr", ["0 0 0", "1 1 1"])
def test_mirror_kr_zero_is_black_and_kr_one_is_lossless(kr):
    s = cfg(f"material m perfect_specular kr {kr}\n"
            "quad corner -10 -10 0 edge1 20 0 0 edge2 0 20 0 material m",
            background="0.5 0.6 1")
    img = rtfit.render(s)
    expected = [0, 0, 0] if kr.startswith("0") else [0.5, 0.6, 1.0]
    np.testing.assert_array_equal(img, np.broadcast_to(np.float32(expected), img.shape))


@pytest.mark.parametrize("depth", [0, 64])
def test_facing_mirrors_at_depth_zero_and_64(depth):
    s = cfg("material a perfect_specular kr 0.99 0.98 0.97\n"
            "material b perfect_specular kr 0.995 0.99 0.985\n"
            "quad corner -1e4 -1e4 0 edge1 2e4 0 0 edge2 0 2e4 0 material a\n"
            "quad corner -1e4 -1e4 10 edge1 0 2e4 0 edge2 2e4 0 0 material b",
            background="0.2 0.4 0.8", depth=depth)  # wide: 65 oblique bounces drift ≤ 240
    r = Renderer(s)
    img = r.render()
    hits = depth + 1  # the primary hit and D reflections, then the background
    a, b = np.array([0.99, 0.98, 0.97]), np.array([0.995, 0.99, 0.985])
    expected = a ** ((hits + 1) // 2) * b ** (hits // 2) * np.array([0.2, 0.4, 0.8])
    np.testing.assert_allclose(img, np.broadcast_to(expected, img.shape), rtol=LONG_PRODUCT_RTOL)
    assert r.stats.rays == hits * 33 * 25


# ------------------------------------------------------------------ the camera inside glass

@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize(("ex", "eta", "depth"), [(0.0, 1.5, 3), (0.75, 1.5, 4), (0.8, 2.2, 6)])
def test_camera_inside_a_glass_sphere(mode, ex, eta, depth):
    # Every chord inside a sphere meets the surface at the same angle: each pixel is
    # F^D·background + (1 − F^D)·sky, or the background beyond the critical angle.
    s = cfg(f"material g specular_refraction eta {eta}\nmaterial sky emissive radiance 1 0.8 0.6\n"
            "sphere center 0 0 0 radius 1 material g\nsphere center 0 0 0 radius 20 material sky",
            size=(41, 31), eye=f"{ex} 0 0", lookat=f"{ex} 0 -1", fovy=100,
            background="0.1 0.2 0.3", depth=depth)
    img = rtfit.render(s, fresnel=mode).astype(np.float64)
    eye, d = scene_rays(s)
    b = d @ eye
    t = -b + np.sqrt(b * b - (eye @ eye - 1))
    normal = eye + t[..., None] * d
    c = np.sum(d * normal, axis=-1)
    n = 1 / eta
    g2 = optics.g_squared(n, c)
    tir = g2 <= 0
    F = np.where(tir, 1.0, optics.fresnel(mode, n, c, g2))
    Fk = F**depth
    expected = Fk[..., None] * [0.1, 0.2, 0.3] + (1 - Fk[..., None]) * [1.0, 0.8, 0.6]
    # Away from the critical angle, where exact F's infinite slope magnifies the secondary
    # rays' offset (2^-16 of the scale) into visible differences.
    away = np.abs(g2) > 0.05
    np.testing.assert_allclose(img[away], expected[away], **STEEP_FRESNEL)
    assert away.mean() > 0.75
    assert tir.any() == (ex > 0.5)


# ------------------------------------------------------------------ overlapping, touching, coplanar

def _agreement(scene: sc.Scene, mode: str = "schlick") -> float:
    """Fraction of pixels where rtfit and the C++ reference program agree within 2e-3."""
    from rtfit import reference

    ours = rtfit.render(scene, fresnel=mode)
    theirs = reference.run(scene, fresnel=mode)
    assert np.isfinite(ours).all()
    return float((np.abs(ours - theirs) <= AGREEMENT).all(-1).mean())


def test_overlapping_and_touching_objects_render_as_their_union():
    # Two overlapping spheres (glass and diffuse), a sphere resting on the floor (touching
    # at one point) and a quad cutting through a sphere: the nearest surface wins, no acne
    # at the contact, and the C++ program agrees.
    body = ("material g specular_refraction eta 1.5\nmaterial r diffuse kd 0.8 0.2 0.1\n"
            "material f diffuse kd 0.9 0.9 0.9 kd2 0.2 0.2 0.3 check_size 0.5\n"
            "material q blinn_phong kd 0.2 0.6 0.3 ks 0.5 0.5 0.5 shininess 20\n"
            "plane point 0 0 0 normal 0 1 0 material f\n"
            "sphere center -0.5 1 0 radius 0.8 material g\n"
            "sphere center 0.3 1 0 radius 0.7 material r\n"
            "sphere center 1.8 0.5 0.5 radius 0.5 material r\n"
            "quad corner 1.2 0 0.5 edge1 1.2 0 0 edge2 0 1.2 0 material q\n"
            "light point position 3 6 4 intensity 0.8 0.8 0.8\n")
    s = cfg(body, size=(160, 120), eye="0 1.5 6", lookat="0.3 0.6 0", ambient="0.1 0.1 0.1")
    for mode in MODES:
        assert _agreement(s, mode) > 0.99


def test_coplanar_quads_show_the_first_in_file_order():
    # Two quads in the same plane with the same corner give the same t to the last bit:
    # the first in file order wins (strictly nearer hits only replace it), as in the C++
    # program. With different corners t differs by rounding and either may show: still
    # one of the two colours, never a blend or NaN.
    same = ("material a emissive radiance 1 0 0\nmaterial b emissive radiance 0 0 1\n"
            "quad corner -2 -2 0 edge1 4 0 0 edge2 0 4 0 material a\n"
            "quad corner -2 -2 0 edge1 4 0 0 edge2 0 4 0 material b")
    img = rtfit.render(cfg(same, fovy=30))
    np.testing.assert_array_equal(img, np.broadcast_to(np.float32([1, 0, 0]), img.shape))
    shifted = same.replace("quad corner -2 -2 0 edge1 4 0 0 edge2 0 4 0 material b",
                           "quad corner -3 -2.5 0 edge1 6 0 0 edge2 0 5 0 material b")
    img = rtfit.render(cfg(shifted, fovy=30)).reshape(-1, 3)
    is_a = (img == [1, 0, 0]).all(-1)
    is_b = (img == [0, 0, 1]).all(-1)
    assert (is_a | is_b).all()


# ------------------------------------------------------------------ scale

def scaled(scene: sc.Scene, k: float) -> sc.Scene:
    """``scene`` with every length multiplied by ``k`` (lights' 1/r² falloff: none here)."""
    def v(x: tuple) -> tuple:
        return tuple(c * k for c in x)

    cam = dataclasses.replace(scene.camera, eye=v(scene.camera.eye),
                              lookat=v(scene.camera.lookat))
    objects = []
    for o in scene.objects:
        if isinstance(o, sc.Sphere):
            objects.append(dataclasses.replace(o, center=v(o.center), radius=o.radius * k))
        elif isinstance(o, sc.Plane):
            objects.append(dataclasses.replace(o, point=v(o.point)))
        elif isinstance(o, sc.Quad):
            objects.append(dataclasses.replace(o, corner=v(o.corner), edge1=v(o.edge1),
                                               edge2=v(o.edge2)))
        else:
            objects.append(dataclasses.replace(o, v0=v(o.v0), v1=v(o.v1), v2=v(o.v2)))
    lights = [dataclasses.replace(x, position=v(x.position)) if hasattr(x, "position") else x
              for x in scene.lights]
    materials = [dataclasses.replace(m, check_size=m.check_size * k)
                 if getattr(m, "check_size", None) else m for m in scene.materials]
    return dataclasses.replace(scene, camera=cam, objects=tuple(objects), lights=tuple(lights),
                               materials=tuple(materials))


@pytest.mark.parametrize("k", [1e-8, 1e-6, 1e6, 1e8])
def test_uniformly_scaled_scenes_render_like_the_original(k):
    # refract.cfg × k stays inside the representable range (radius 0.6·1e-8 ≥ 1e-9,
    # coordinates 9·1e8 ≤ 1e9). The ray offset is relative, so nothing changes but
    # rounding: at most the pixels an edge passes through (0.3 % here) may differ.
    base = rtfit.load_cfg("scenes/refract.cfg")
    original = rtfit.render(base, size=(160, 120))
    img = rtfit.render(scaled(base, k), size=(160, 120))
    assert np.isfinite(img).all()
    differ = (np.abs(img - original) > AGREEMENT).any(-1)
    assert differ.mean() < 0.003, differ.mean()


def test_a_scaled_scene_agrees_with_the_reference_program():
    # The same relative offset rule in both programs: agreement at 1e6 as at 1.
    scene = scaled(dataclasses.replace(rtfit.load_cfg("scenes/refract.cfg"),
                                       image=sc.Image(160, 120)), 1e6)
    assert _agreement(scene) > 0.99


# ------------------------------------------------------------------ stratified sampling

def _offsets(spp: int, pixel: int = 7, seed: int = 3) -> np.ndarray:
    mi = load_mitsuba()
    from rtfit.integrator import sample_offset

    sub = mi.UInt32(np.arange(spp, dtype=np.uint32))
    x, y = sample_offset(mi.UInt32(pixel) + 0 * sub, sub, spp, mi.UInt32(seed))
    return np.stack([np.array(x), np.array(y)], axis=-1)


@pytest.mark.parametrize("spp", [4, 16, 64])
def test_square_sample_counts_put_one_sample_in_each_stratum(spp):
    k = math.isqrt(spp)
    xy = _offsets(spp)
    assert ((xy >= 0) & (xy < 1)).all()
    cells = np.floor(xy * k).astype(int)
    assert len({(a, b) for a, b in cells}) == spp  # every k×k cell exactly once
    assert not np.allclose(xy * k % 1, 0.5)  # jittered, not cell centres
    for axis in (0, 1):  # multi-jittered: each axis also in k² distinct strata
        strata = np.sort(np.floor(xy[:, axis] * spp).astype(int))
        np.testing.assert_array_equal(strata, np.arange(spp))


@pytest.mark.parametrize("spp", [2, 7, 10, 33])
def test_other_sample_counts_are_latin_hypercube_strata(spp):
    xy = _offsets(spp)
    for axis in (0, 1):
        strata = np.sort(np.floor(xy[:, axis] * spp).astype(int))
        np.testing.assert_array_equal(strata, np.arange(spp))


def test_one_sample_is_the_pixel_centre():
    np.testing.assert_array_equal(_offsets(1), [[0.5, 0.5]])


def test_an_edge_pixel_converges_to_its_covered_fraction():
    # An emissive half-plane whose edge crosses the centre pixel at a known position: the
    # pixel's value is the covered fraction f. With k×k strata a straight edge leaves at
    # most 2k of the k² cells partly covered, so |value − f| ≤ 2/k; Latin hypercube
    # strata of a vertical edge: ≤ 1/spp.
    W = H = 5
    fovy = 10.0
    t = math.tan(math.radians(fovy) / 2)
    # the image column through x = 2.3 pixels (of 5) at the quad's depth z = 0, eye at 5:
    x_img = 2.3
    x_world = (2 * x_img / W - 1) * t * 5.0
    s = cfg(f"material e emissive radiance 1 1 1\n"
            f"quad corner -50 -50 0 edge1 {50 + x_world} 0 0 edge2 0 100 0 material e",
            size=(W, H), fovy=fovy)
    covered = x_img - 2  # of the centre pixel [2, 3]
    errors = {}
    for spp in (4, 16, 64, 256, 10, 50):
        value = float(np.mean(rtfit.render(s, spp=spp, seed=5)[2, 2]))
        errors[spp] = abs(value - covered)
        k = math.isqrt(spp)
        bound = 2.0 / k if k * k == spp else 1.0 / spp
        assert errors[spp] <= bound + FEW_ROUNDINGS, (spp, value, covered)
    # a vertical edge splits one column of the 16×16 strata: its 16 jittered samples err by
    # a fraction of 1/16 (the bound above, 2/16, is for any edge)
    assert errors[256] < 0.02


# ------------------------------------------------------------------ finiteness everywhere

TROUBLE = {
    "grazing pane": ("material g specular_refraction eta 1.5\nmaterial e emissive radiance 1 1 1\n"
                     "quad corner -50 0 -50 edge1 0 0 100 edge2 100 0 0 material g\n"
                     "quad corner -50 5 -50 edge1 100 0 0 edge2 0 0 100 material e",
                     {"eye": "0 0.001 5", "lookat": "0 0 0", "fovy": 60}),
    "inside glass": ("material g specular_refraction eta 2.0\nmaterial e emissive radiance 1 1 1\n"
                     "sphere center 0 0 0 radius 1 material g\n"
                     "sphere center 0 0 0 radius 20 material e",
                     {"eye": "0.7 0 0", "lookat": "0.7 0 -1", "fovy": 100}),
    "eta 1": ("material g specular_refraction eta 1\nmaterial e emissive radiance 1 1 1\n"
              "sphere center 0 0 0 radius 1 material g\n"
              "quad corner -4 -3 -2 edge1 8 0 0 edge2 0 6 0 material e", {}),
    "eta 10": ("material g specular_refraction eta 10\nmaterial e emissive radiance 1 1 1\n"
               "sphere center 0 0 0 radius 1 material g\n"
               "quad corner -4 -3 -2 edge1 8 0 0 edge2 0 6 0 material e", {}),
    "bubble": ("material g specular_refraction eta 0.7\nmaterial e emissive radiance 1 1 1\n"
               "sphere center 0 0 0 radius 1 material g\n"
               "quad corner -4 -3 -2 edge1 8 0 0 edge2 0 6 0 material e", {}),
    "touching": ("material g specular_refraction eta 1.5\nmaterial f diffuse kd 0.8 0.8 0.8\n"
                 "plane point 0 -1 0 normal 0 1 0 material f\n"
                 "sphere center 0 0 0 radius 1 material g\n"
                 "light point position 1 4 3 intensity 1 1 1", {}),
}


@pytest.mark.parametrize("case", sorted(TROUBLE))
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("branching", BRANCHINGS)
def test_no_nan_or_inf_in_images_or_derivatives(case, mode, branching):
    mi = load_mitsuba()
    import drjit as dr

    body, camera = TROUBLE[case]
    # depth 5 reaches every trouble spot (TIR inside the glass, grazing and touching hits)
    # several bounces deep; each level more multiplies the AD kernel's compile time
    r = Renderer(cfg(body, size=(48, 36), depth=5, **camera), fresnel=mode, branching=branching,
                 spp=2)
    assert np.isfinite(r.render()).all()
    p = r.params
    dr.enable_grad(p["g.eta"])
    p.update()
    img = mi.render(r.mi_scene, p, spp=2)
    dr.forward(p["g.eta"])
    assert np.isfinite(np.array(img)).all() and np.isfinite(np.array(dr.grad(img))).all()
    dr.disable_grad(p["g.eta"])
    p.update()
