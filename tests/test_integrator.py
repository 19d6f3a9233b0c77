"""The course integrator against analytic answers (scenes/README.md §2), with real Mitsuba
renders."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from helpers import forward_derivatives, r0, scene_rays, schlick

import rtfit
from rtfit.rendering import Renderer

W, H = 33, 25  # odd sizes: the centre pixel's ray is the view direction

# Tolerances, from float32 rendering (unit roundoff u = 2⁻²⁴ ≈ 6e-8), with margin for
# other CPUs (FMA, AVX2 and AVX-512 round differently):
# a value ≤ 1 formed by a few float32 products (kr·background, kd·ka·I): ~16 u
FEW_ROUNDINGS = 1e-6
# a Fresnel weight of a float32 direction: (1 − c)⁵ and the ray's normalisation, ~300 u
FRESNEL_ROUNDING = 2e-5
# shading at a float32 hit point: its rounding (|p|·u) enters through cos and 1/d², and a
# light near grazing amplifies it; the absolute part is for pixels near black
HIT_POINT = {"rtol": 2e-4, "atol": 2e-6}
# Blinn–Phong: cos^20 of the half vector multiplies its float32 error by 20
HIGHLIGHT_RTOL = 1e-4
# 65 products of reflectances < 1 (facing mirrors): 65 roundings of ~u each
LONG_PRODUCT_RTOL = 1e-5
# reverse against forward mode: two float32 sums of 4800 weighted terms each
ACCUMULATION_RTOL = 1e-4


def cfg(body: str, *, size: tuple[int, int] = (W, H), eye="0 0 5", lookat="0 0 0",
        up="0 1 0", fovy=40, background="0 0 0", ambient="0 0 0", depth=5) -> rtfit.scene.Scene:
    text = (f"image {size[0]} {size[1]}\ncamera eye {eye} lookat {lookat} up {up} fovy {fovy}\n"
            f"background {background}\nambient {ambient}\nmax_depth {depth}\n{body}\n")
    return rtfit.parse_cfg(text, "test.cfg")


def test_mirror_before_constant_background_gives_kr_times_background():
    s = cfg("material m perfect_specular kr 0.8 0.5 0.25\n"
            "quad corner -10 -10 0 edge1 20 0 0 edge2 0 20 0 material m",
            background="0.5 0.6 1")
    img = rtfit.render(s)
    np.testing.assert_allclose(img, np.broadcast_to([0.4, 0.3, 0.25], img.shape),
                               atol=FEW_ROUNDINGS)


def test_max_depth_zero_mirror_shows_kr_times_background():
    body = ("material m perfect_specular kr 0.5 0.5 0.5\nmaterial e emissive radiance 1 1 1\n"
            "quad corner -10 -10 0 edge1 20 0 0 edge2 0 20 0 material m\n"
            "quad corner -50 -50 20 edge1 100 0 0 edge2 0 100 0 material e\n")
    deep = rtfit.render(cfg(body, background="0.2 0.2 0.2", depth=1))
    cut = rtfit.render(cfg(body, background="0.2 0.2 0.2", depth=0))
    np.testing.assert_allclose(deep, 0.5, atol=FEW_ROUNDINGS)  # reflection sees the emitter behind
    np.testing.assert_allclose(cut, 0.1, atol=FEW_ROUNDINGS)  # k = 1 > D: background


@pytest.mark.parametrize("fresnel", ["schlick", "exact"])
@pytest.mark.parametrize("eta", [1.33, 1.5, 2.42])
def test_glass_at_normal_incidence_reflects_r0(fresnel, eta):
    # Glass quad facing the camera; an emitter behind the camera sees only reflection.
    s = cfg(f"material g specular_refraction eta {eta}\nmaterial e emissive radiance 1 1 1\n"
            "quad corner -10 -10 0 edge1 20 0 0 edge2 0 20 0 material g\n"
            "quad corner -50 -50 20 edge1 100 0 0 edge2 0 100 0 material e\n")
    img = rtfit.render(s, fresnel=fresnel)
    np.testing.assert_allclose(img[H // 2, W // 2], r0(eta), rtol=FRESNEL_ROUNDING)


def test_inside_glass_beyond_critical_angle_reflects_totally_and_schlick_elsewhere():
    # The camera is below a glass quad (normal +y): its rays leave the glass (d·N > 0, n = 1/η).
    eta, bg, emit = 1.5, 0.25, 1.0
    s = cfg(f"material g specular_refraction eta {eta}\nmaterial e emissive radiance 1 1 1\n"
            "quad corner -100 0 -100 edge1 0 0 200 edge2 200 0 0 material g\n"
            "quad corner -400 5 -400 edge1 800 0 0 edge2 0 0 800 material e\n",
            size=(41, 41), eye="0 -1 0", lookat="0 0 -1", fovy=80, background=f"{bg} {bg} {bg}")
    img = rtfit.render(s)[..., 0].astype(np.float64)
    eye, d = scene_rays(s)
    up = d[..., 1] > 1e-3
    c = d[..., 1]  # cosine with the flipped normal (0, -1, 0) seen from inside: -d·(-N)
    n = 1 / eta
    g2 = n * n + c * c - 1
    tir = up & (g2 <= 0)
    refr = up & (g2 > 1e-3)
    assert tir.sum() > 50 and refr.sum() > 50
    np.testing.assert_allclose(img[tir], bg, atol=FEW_ROUNDINGS)
    F = schlick(n, c[refr])
    # Transmitted rays reach the emitter above; reflected rays go down to the background.
    np.testing.assert_allclose(img[refr], F * bg + (1 - F) * emit, atol=FRESNEL_ROUNDING)


@pytest.mark.parametrize("falloff", ["none", "inverse_square"])
def test_diffuse_plane_under_point_light_follows_kd_il_cos(falloff):
    s = cfg("material f diffuse kd 0.5 0.4 0.3\nplane point 0 0 0 normal 0 1 0 material f\n"
            f"light point position 0.5 3 -1 intensity 1 0.5 2 falloff {falloff}",
            eye="0 4 6", lookat="0 0 0", fovy=60, size=(48, 36))
    img = rtfit.render(s).astype(np.float64)
    eye, d = scene_rays(s)
    t = -eye[1] / d[..., 1]
    hit = (d[..., 1] < -0.05)
    p = eye + t[..., None] * d
    to_l = np.array([0.5, 3, -1]) - p
    dist2 = (to_l ** 2).sum(-1)
    cos = to_l[..., 1] / np.sqrt(dist2)
    il = np.array([1, 0.5, 2]) / (dist2[..., None] if falloff == "inverse_square" else 1)
    expected = np.array([0.5, 0.4, 0.3]) * il * np.maximum(cos, 0)[..., None]
    np.testing.assert_allclose(img[hit], expected[hit], **HIT_POINT)


def test_blinn_phong_highlight_and_ambient():
    s = cfg("material b blinn_phong kd 0.2 0.2 0.2 ks 0.5 0.5 0.5 shininess 20 ka 0.1 0.2 0.3\n"
            "quad corner -10 -10 0 edge1 20 0 0 edge2 0 20 0 material b\n"
            "light directional direction 0 0 -1 intensity 1 1 1", ambient="0.5 0.5 0.5")
    img = rtfit.render(s).astype(np.float64)
    eye, d = scene_rays(s)
    V = -d
    Hv = V + np.array([0, 0, 1.0])
    Hv /= np.linalg.norm(Hv, axis=-1, keepdims=True)
    expected = (np.array([0.05, 0.1, 0.15]) + 0.2 + 0.5 * (Hv[..., 2] ** 20)[..., None])
    np.testing.assert_allclose(img, expected, rtol=HIGHLIGHT_RTOL)


@pytest.mark.parametrize("blocker", ["specular_refraction eta 1.5", "perfect_specular kr 1 1 1"])
def test_glass_and_mirrors_cast_shadows(blocker):
    s = cfg(f"material f diffuse kd 0.5 0.5 0.5 ka 0.2 0.2 0.2\nmaterial b {blocker}\n"
            "plane point 0 0 0 normal 0 1 0 material f\nsphere center 0 1 0 radius 0.5 material b\n"
            "light point position 0 2 0 intensity 1 1 1", ambient="1 1 1",
            eye="0 8 0.01", lookat="0 0 0", up="0 0 -1", fovy=30, size=(41, 41))
    img = rtfit.render(s)
    # Seen from above, the sphere hides the floor below it; look just beside it, in its shadow.
    eye, d = scene_rays(s)
    p = eye + (-eye[1] / d[..., 1])[..., None] * d
    r = np.hypot(p[..., 0], p[..., 2])
    # The camera sees the floor beyond r ≈ 0.57; the ball's shadow reaches r = 2·tan(30°).
    in_shadow = (r > 0.62) & (r < 1.1)
    lit = r > 1.25
    assert in_shadow.sum() > 5
    np.testing.assert_allclose(img[in_shadow], 0.2, atol=FEW_ROUNDINGS)
    assert (img[lit][:, 0] > 0.2 + 0.5 * 0.5).all()  # ka·Ia + kd·cosθ with cosθ > 0.5


def _checker_expected(u: np.ndarray, v: np.ndarray, size: float) -> np.ndarray:
    return (np.floor(u / size) + np.floor(v / size)) % 2 == 1


@pytest.mark.parametrize("normal,axes", [("0 1 0", (0, 2)), ("1 1 0", (1, 2)),
                                         ("0 0.3 -1", (0, 1))])
def test_plane_checker_cells_land_where_spec_says(normal, axes):
    s = cfg(f"material f diffuse kd 1 1 1 kd2 0 0 0 check_size 0.7 ka 0 0 0\n"
            f"plane point 0.1 0.2 0.3 normal {normal} material f\n"
            "light directional direction 0 -1 0 intensity 1 1 1\n"
            "light directional direction 0 1 0 intensity 1 1 1\n"
            "light directional direction 0 0 1 intensity 1 1 1\n"
            "light directional direction 0 0 -1 intensity 1 1 1\n"
            "light directional direction -1 0 0 intensity 1 1 1",
            eye="2 3 4", lookat="0.1 0.2 0.3", fovy=70, size=(64, 48))
    img = rtfit.render(s)
    eye, d = scene_rays(s)
    n = np.array([float(x) for x in normal.split()])
    n /= np.linalg.norm(n)
    t = np.dot(np.array([0.1, 0.2, 0.3]) - eye, n) / (d @ n)
    p = eye + t[..., None] * d
    u, v = p[..., axes[0]], p[..., axes[1]]
    dist_edge = np.minimum(np.abs(u / 0.7 - np.round(u / 0.7)), np.abs(v / 0.7 - np.round(v / 0.7)))
    ok = (t > 0) & (dist_edge > 0.02) & (t < 30)
    odd = _checker_expected(u, v, 0.7)
    dark = img[..., 0] < FEW_ROUNDINGS  # kd2 = 0: black to rounding
    assert ok.sum() > 500
    assert (dark[ok] == odd[ok]).mean() == 1.0


def test_quad_and_emissive_checker_use_edge_lengths():
    s = cfg("material e emissive radiance 1 1 1 radiance2 0 0 0 check_size 0.5\n"
            "quad corner -2 -1.5 0 edge1 4 0 0 edge2 0 3 0 material e", fovy=50, size=(64, 48))
    img = rtfit.render(s)
    eye, d = scene_rays(s)
    t = -eye[2] / d[..., 2]
    p = eye + t[..., None] * d
    sx, ty = (p[..., 0] + 2) / 4, (p[..., 1] + 1.5) / 3
    inside = (sx > 0) & (sx < 1) & (ty > 0) & (ty < 1)
    u, v = sx * 4, ty * 3
    near = np.minimum(np.abs(u / 0.5 - np.round(u / 0.5)), np.abs(v / 0.5 - np.round(v / 0.5)))
    ok = inside & (near > 0.02)
    odd = _checker_expected(u, v, 0.5)
    assert ok.sum() > 500
    assert ((img[..., 0] < 0.5)[ok] == odd[ok]).all()


def test_emissive_surfaces_show_radiance_from_both_sides():
    front = cfg("material e emissive radiance 0.3 0.6 0.9\n"
                "quad corner -10 -10 0 edge1 20 0 0 edge2 0 20 0 material e")
    back = cfg("material e emissive radiance 0.3 0.6 0.9\n"
               "quad corner -10 -10 0 edge1 0 20 0 edge2 20 0 0 material e")
    np.testing.assert_array_equal(rtfit.render(front), rtfit.render(back))
    np.testing.assert_allclose(rtfit.render(front)[0, 0], [0.3, 0.6, 0.9], atol=FEW_ROUNDINGS)


def test_spp_one_is_pixel_centres_and_seeds_reproduce():
    s = rtfit.load_cfg("scenes/refract.cfg")
    a = rtfit.render(s, spp=4, seed=3, size=(64, 48))
    b = rtfit.render(s, spp=4, seed=3, size=(64, 48))
    c = rtfit.render(s, spp=4, seed=4, size=(64, 48))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0
    one = rtfit.render(s, spp=1, seed=0, size=(64, 48))
    np.testing.assert_array_equal(one, rtfit.render(s, spp=1, seed=9, size=(64, 48)))


def test_stochastic_branching_has_the_deterministic_expectation():
    s = cfg("material g specular_refraction eta 1.5\nmaterial e emissive radiance 1 0.5 0.2\n"
            "material e2 emissive radiance 0.1 0.8 0.3\n"
            "sphere center 0 0 0 radius 1.2 material g\n"
            "quad corner -50 -50 20 edge1 100 0 0 edge2 0 100 0 material e2\n"
            "quad corner -50 -50 -10 edge1 0 100 0 edge2 100 0 0 material e",
            size=(24, 18), background="0.3 0.3 0.3")
    # Both sides integrate over the pixel: the deterministic one finely, the stochastic one
    # over 32 independent renders whose spread gives the standard error.
    det = rtfit.render(s, spp=1024, seed=0).astype(np.float64)
    runs = np.stack([rtfit.render(s, spp=64, branching="stochastic", seed=i + 1)
                     for i in range(32)]).astype(np.float64)
    mean = runs.mean(0)
    se = runs.std(0, ddof=1) / np.sqrt(len(runs))
    z = (mean - det) / np.sqrt(se ** 2 + 1e-4 ** 2)  # floor: the deterministic side's own error
    assert (np.abs(z) < 4).mean() > 0.99, np.abs(z).max()
    image_means = runs.mean(axis=(1, 2, 3))
    assert abs(image_means.mean() - det.mean()) < 3 * image_means.std(ddof=1) / np.sqrt(32) + 1e-4


def _grazing_primary_hits(scene: rtfit.scene.Scene, cos_below: float) -> int:
    """Pixels whose camera ray first meets a sphere with |d·N| < cos_below (float64)."""
    eye, d = scene_rays(scene)
    best = np.full(d.shape[:2], np.inf)
    cos = np.ones(d.shape[:2])
    for o in scene.objects:
        if isinstance(o, rtfit.scene.Sphere):
            oc = eye - np.array(o.center)
            b = d @ oc
            disc = b * b - (oc @ oc - o.radius**2)
            t = np.where(disc >= 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
            near = (t > 0) & (t < best)
            n = (eye + t[..., None] * d - np.array(o.center)) / o.radius
            cos = np.where(near, np.abs(np.sum(n * d, axis=-1)), cos)
            best = np.where(near, t, best)
    return int((cos < cos_below).sum())


@pytest.mark.parametrize("fresnel", ["schlick", "exact"])
def test_no_nan_or_inf_in_images_or_derivatives_at_tir_and_grazing(fresnel):

    # refract.cfg: its spheres' silhouettes are grazing hits (|d·N| < 0.1).
    refract = dataclasses.replace(rtfit.load_cfg("scenes/refract.cfg"),
                                  image=rtfit.scene.Image(96, 72))
    assert _grazing_primary_hits(refract, 0.1) >= 5
    # The camera inside a glass sphere, off centre: rays beyond the critical angle are
    # totally reflected at every bounce (g² ≤ 0 computed here for the first one).
    inside = cfg("material glass specular_refraction eta 1.5\n"
                 "material sky emissive radiance 1 1 1\n"
                 "sphere center 0 0 0 radius 1 material glass\n"
                 "sphere center 0 0 0 radius 20 material sky",
                 size=(41, 31), eye="0.75 0 0", lookat="0.75 0 -1", fovy=100, depth=6)
    eye, d = scene_rays(inside)
    b = d @ eye
    t = -b + np.sqrt(b * b - (eye @ eye - 1))
    c = np.sum(d * (eye + t[..., None] * d), axis=-1)
    assert (1 / 1.5**2 + c * c - 1 <= 0).sum() > 100  # TIR pixels
    for scene, keys in ((refract, ("glass.eta", "water.eta", "mirror.kr", "floor.kd",
                                   "green.shininess")), (inside, ("glass.eta",))):
        r = Renderer(scene, fresnel=fresnel)
        assert np.isfinite(r.render()).all()
        for key, g in zip(keys, forward_derivatives(r, [{key: 1.0} for key in keys]),
                          strict=True):
            assert np.isfinite(g).all(), key
            assert np.abs(g).max() > 0, key  # a derivative that is there


def _fd(r: Renderer, key: str, value: float, h: float) -> np.ndarray:
    import mitsuba as mi

    out = []
    for v in (value + h, value - h):
        r.params[key] = mi.Float(v)
        r.params.update()
        out.append(r.render().astype(np.float64))
    r.params[key] = mi.Float(value)
    r.params.update()
    return (out[0] - out[1]) / (2 * h)


def test_forward_reverse_and_finite_differences_agree_for_eta():
    import drjit as dr
    import mitsuba as mi

    # The point samples' own derivative (edges=False): what central differences converge
    # to on smooth pixels (tests/test_edge_derivatives.py tests the edges' motion).
    r = Renderer("scenes/refract.cfg", size=(48, 36), edges=False)
    p = r.params
    keys = ["glass.eta", "floor.kd", "mirror.kr"]
    (fwd,) = forward_derivatives(r, [{"glass.eta": 1.0, "floor.kd": 0.0, "mirror.kr": 0.0}])

    weights = np.random.default_rng(0).random(fwd.shape)
    for k in keys:
        dr.enable_grad(p[k])
    p.update()
    img = mi.render(r.mi_scene, p, spp=1)
    dr.backward(dr.sum(img * mi.TensorXf(weights.astype(np.float32)), axis=None))
    rev = float(dr.grad(p["glass.eta"])[0])
    for k in keys:
        dr.disable_grad(p[k])
    p.update()
    # Reverse = Σ w·(forward image derivative), to float32 accumulation accuracy.
    assert rev == pytest.approx(float((weights * fwd).sum()), rel=ACCUMULATION_RTOL)

    # Smooth pixels: no texture edge or silhouette crosses them for η in [1.5 ± 1e-3]; there
    # central differences with three steps agree (a crossing makes them scale like 1/h).
    fds = [_fd(r, "glass.eta", 1.5, h) for h in (1e-3, 2.5e-4, 6.25e-5)]
    from scipy.ndimage import minimum_filter
    scale = np.maximum(1.0, np.abs(fds[1]))
    # (2e-3: float32 radiance, ≈1e-7 relative, over the smallest 2h = 1.25e-4, with margin)
    agree = (np.abs(fds[0] - fds[1]) < 2e-3 * scale) & (np.abs(fds[2] - fds[1]) < 2e-3 * scale)
    smooth = minimum_filter(agree.all(-1), size=3)
    assert smooth.mean() > 0.8
    # Tolerance: float32 radiance (≈1e-7 relative) over 2h = 5e-4 gives ≈1e-3 noise at most,
    # plus O(h²) curvature; 1e-2 absolute + 2 % relative leaves a margin for both.
    fd1 = fds[1]
    err = np.abs(fwd - fd1)
    assert (err <= 1e-2 + 0.02 * np.abs(fd1))[smooth].all(), err[smooth].max()
    # Where they differ, an edge moves with η: the point samples' AD sees none of it.
    assert abs(fd1.sum() - fwd.sum()) > 0.1 * abs(fd1.sum())


def test_changing_a_parameter_compiles_no_new_kernel():
    import drjit as dr
    import mitsuba as mi

    r = Renderer("scenes/refract.cfg", size=(64, 48))
    r.render_tensor()
    r.params["glass.eta"] = mi.Float(1.6)
    r.params["mirror.kr"] = mi.Color3f(0.5, 0.6, 0.7)
    r.params.update()
    r.render_tensor()  # first render with the new values: may launch, must not compile
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    r.params["glass.eta"] = mi.Float(1.7)
    r.params.update()
    r.render_tensor(seed=5)
    hist = dr.kernel_history()
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    compiled = [k for k in hist if k.get("type") == dr.KernelType.JIT and not k.get("cache_hit")]
    assert hist and not compiled, compiled


@pytest.mark.parametrize("lights", [1, 9])  # unrolled, or a light table
def test_renders_of_new_values_replay_one_recording_and_a_new_layout_records_again(lights):
    """``render`` records a layout's kernels at its second render and replays them: with
    new values and seeds its images are, bit for bit, those of ``render_image`` (traced
    every time); a quad's corner moved off its parallelogram (two triangles to the
    kernel) is a new layout, recorded and rendered as such."""
    import mitsuba as mi

    from rtfit.integrator import UNROLL_LIGHTS

    assert lights == 1 or lights > UNROLL_LIGHTS
    body = ("material floor diffuse kd 0.8 0.8 0.8 kd2 0.2 0.2 0.2 check_size 0.5\n"
            "material glass specular_refraction eta 1.5\n"
            "quad corner -2 -2 0 edge1 4 0 0 edge2 0 4 0 material floor\n"
            "sphere center 0 0 1 radius 0.8 material glass\n"
            + "".join(f"light point position {i} 3 5 intensity 0.5 0.5 0.5\n"
                      for i in range(lights)))
    r = Renderer(cfg(body, ambient="0.1 0.1 0.1"), spp=4)
    frozen = r.integrator.frozen
    images = []
    for eta, seed in ((1.5, 0), (1.6, 3), (1.33, 1)):
        r.params["glass.eta"] = eta
        r.params.update()
        images.append(np.array(r.render_tensor(seed=seed)))
        assert np.array_equal(images[-1], r.render(seed=seed))
    assert frozen.recordings == 1
    assert not np.array_equal(images[0], images[1])
    corners = np.array(r.params["quad0.vertex_positions"]).reshape(-1, 3)
    corners[2, 2] += 1.0  # the corner opposite the first one, towards the camera
    r.params["quad0.vertex_positions"] = mi.Float(corners.ravel())
    r.params.update()
    for seed in (1, 2):
        moved = np.array(r.render_tensor(seed=seed))
        assert np.array_equal(moved, r.render(seed=seed))
    assert frozen.recordings == 2
    assert not np.array_equal(np.array(r.render_tensor(seed=1)), images[2])


def test_unsupported_variant_is_one_clear_error():
    from rtfit.errors import RenderError

    with pytest.raises(RenderError, match="variant"):
        rtfit.render("scenes/reflect.cfg", variant="scalar_rgb")


@pytest.mark.parametrize("below", [1e-5, 1e-8])
def test_a_ray_just_below_the_horizon_still_sees_the_floor(below):
    # The centre pixel (odd size) looks along the view direction, `below` rad under the
    # horizon: the floor is 2.4/below away (2.4e8 for 1e-8, beyond any finite stand-in).
    # scenes/README.md §2.5: planes are unbounded, nothing clips the horizon. Just above
    # it: the sky.
    for angle, expected in ((below, 1.0), (-below, 0.25)):
        s = cfg("material e emissive radiance 1 1 1\nplane point 0 0 0 normal 0 1 0 material e",
                eye="0 2.4 9", lookat=f"0 {2.4 - math.tan(angle) * 1e3} {9 - 1e3}",
                fovy=1, background="0.25 0.25 0.25")
        img = rtfit.render(s)
        assert img[H // 2, W // 2, 0] == expected, (angle, img[H // 2, W // 2])


PANES = ("material g specular_refraction eta 1.5\nmaterial lamp emissive radiance 1 1 1\n"
         "quad corner -50 -50 0 edge1 100 0 0 edge2 0 100 0 material g\n"
         "quad corner -50 -50 -1 edge1 100 0 0 edge2 0 100 0 material g\n"
         "quad corner -50 -50 -2 edge1 100 0 0 edge2 0 100 0 material g\n"
         "quad corner -50 -50 -6 edge1 100 0 0 edge2 0 100 0 material lamp")


def test_max_depth_64_renders_a_glass_sphere_and_facing_mirrors():
    # One convex glass object: its ray tree grows linearly with depth, no warning.
    ball = cfg("material g specular_refraction eta 1.5\nmaterial e emissive radiance 1 0.5 0.2 "
               "radiance2 0.1 0.2 0.9 check_size 0.5\nsphere center 0 0 0 radius 1 material g\n"
               "quad corner -4 -3 -2 edge1 8 0 0 edge2 0 6 0 material e", depth=64)
    img = rtfit.render(ball, fresnel="exact")
    assert np.isfinite(img).all()
    # Inside a sphere a chord keeps its angle: a ray past the critical angle stays totally
    # reflected (weight 1) until the depth cut returns the background, 0 here; any other
    # keeps F^k < 0.2^k inside. Levels beyond 40 add far below float32 resolution.
    np.testing.assert_allclose(img, rtfit.render(ball, fresnel="exact", max_depth=40),
                               atol=FEW_ROUNDINGS)
    # Facing mirrors: the primary hit and 64 reflections, then the background
    # (scenes/README.md §2.1).
    hall = cfg("material a perfect_specular kr 0.99 0.98 0.97\n"
               "material b perfect_specular kr 0.995 0.99 0.985\n"
               "quad corner -50 -50 0 edge1 100 0 0 edge2 0 100 0 material a\n"
               "quad corner -50 -50 10 edge1 0 100 0 edge2 100 0 0 material b",
               background="0.2 0.4 0.8", depth=64)
    a, b = np.array([0.99, 0.98, 0.97]), np.array([0.995, 0.99, 0.985])
    expected = a ** 33 * b ** 32 * np.array([0.2, 0.4, 0.8])
    np.testing.assert_allclose(rtfit.render(hall)[H // 2, W // 2], expected,
                               rtol=LONG_PRODUCT_RTOL)


def test_an_exploding_ray_tree_warns_once_with_an_estimate():
    from rtfit.integrator import TREE_WARN_RAYS, RayTreeWarning

    # Three glass panes: every hit reflects and refracts, rays bounce between the panes,
    # and the tree grows by ≈ √2 per level (253 rays per sample at depth 12).
    r = Renderer(cfg(PANES, size=(4, 3), depth=32))
    with pytest.warns(RayTreeWarning, match=r"max_depth 32 .* about [0-9.e+]+ rays") as caught:
        r.render()
    estimate = float(str(caught[0].message).split("about ")[1].split()[0])
    assert estimate > TREE_WARN_RAYS
    assert r.stats.rays / 12 > TREE_WARN_RAYS  # the estimate was right: it did explode
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r.render()  # once per renderer: the second render is silent


def test_weight_cutoff_is_off_by_default_and_bounded_when_on():
    exact_r = Renderer(cfg(PANES, size=(16, 12), depth=16))
    exact = exact_r.render().astype(np.float64)
    np.testing.assert_array_equal(exact, rtfit.render(cfg(PANES, size=(16, 12), depth=16),
                                                      cutoff=0.0))
    tau = 1e-3
    cut_r = Renderer(cfg(PANES, size=(16, 12), depth=16), cutoff=tau)
    cut = cut_r.render().astype(np.float64)
    saved = exact_r.stats.rays - cut_r.stats.rays
    assert saved > 0.9 * exact_r.stats.rays  # most of this tree weighs almost nothing
    # Each cut replaces a subtree worth at most τ by its weight × background (< τ), and each
    # saves at least one ray: the image's total error is below τ × the rays saved.
    assert np.abs(exact - cut).sum() <= tau * saved
    assert np.abs(exact - cut).max() < 0.01
    # At max_depth 64 the exact tree (≈ 1e10 rays per sample) cannot be traced; cut, it can.
    deep = Renderer(cfg(PANES, size=(16, 12), depth=64), cutoff=tau)
    img = deep.render()
    assert np.isfinite(img).all() and deep.stats.rays < 100 * 16 * 12
    np.testing.assert_allclose(img, cut, atol=0.01)  # the cut's bound above, per pixel


STOCHASTIC_SPP = 768
# a normal deviate beyond 4 σ: once in 16 000 runs
NORMAL_BOUND = 4.0


def test_stochastic_derivatives_have_the_deterministic_expectation():
    import drjit as dr
    import mitsuba as mi

    # With one branch chosen by F, dF/dη rides on the choice (F/F and (1 − F)/(1 − F) with
    # derivatives): averaged over seeds, the derivative is the deterministic one.
    s = cfg("material g specular_refraction eta 1.5\nmaterial e emissive radiance 1 0.5 0.2\n"
            "material e2 emissive radiance 0.1 0.8 0.3\n"
            "sphere center 0 0 0 radius 1.2 material g\n"
            "quad corner -50 -50 20 edge1 100 0 0 edge2 0 100 0 material e2\n"
            "quad corner -50 -50 -10 edge1 0 100 0 edge2 100 0 0 material e",
            size=(12, 9), background="0.3 0.3 0.3")

    def derivative(branching: str, seed: int) -> np.ndarray:
        r = Renderer(s, spp=STOCHASTIC_SPP, branching=branching)
        dr.enable_grad(r.params["g.eta"])
        r.params.update()
        img = mi.render(r.mi_scene, r.params, spp=STOCHASTIC_SPP, seed=seed)
        dr.forward(r.params["g.eta"])
        return np.array(dr.grad(img), dtype=np.float64)

    # Two seeds (each compiles its own kernel): every pixel's samples are its own, so the
    # variance of the image's summed derivative is the sum of the pixels' variances,
    # each estimated from the two seeds' difference.
    exact = derivative("deterministic", 0)
    one, two = derivative("stochastic", 1), derivative("stochastic", 2)
    error = float(np.sum((one + two) / 2 - exact))
    se = math.sqrt(float(np.sum((one - two) ** 2)) / 4)
    # (plus float32 summation over the pixels' samples: 1e-3 of the sum)
    assert abs(error) < NORMAL_BOUND * se + 1e-3 * abs(float(np.sum(exact))), (error, se)


def test_mitsubas_ray_offset_is_an_option_that_moves_only_refracted_detail():
    """``ray_offset="mitsuba"`` starts secondary rays where stock Mitsuba does (~10×
    further off the surface): a few pixels at refracted edges change, nothing else."""
    from rtfit.errors import TranslationError

    scene = rtfit.load_cfg("scenes/refract.cfg")
    ours = rtfit.render(scene, size=(160, 120))
    theirs = rtfit.render(scene, size=(160, 120), ray_offset="mitsuba")
    changed = np.abs(ours - theirs).max(axis=-1) > 1e-3
    assert np.isfinite(theirs).all() and 0 < changed.mean() < 0.05
    with pytest.raises(TranslationError, match="ray_offset must be one of relative, mitsuba"):
        rtfit.render(scene, size=(8, 6), ray_offset="none")
