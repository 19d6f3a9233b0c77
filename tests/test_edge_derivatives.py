"""Derivative renders see edges move: a sphere's rim (a glass sphere's too), a checker's
borders through glass, a shadow's boundary (in a mirror too), a plane's horizon; ``edges=False``
differentiates the point samples alone."""

from __future__ import annotations

import math

import numpy as np
import pytest

import rtfit
from rtfit.benchmarks import edges as bench

SIZE = (48, 36)
AD_SPP = 16
FD_SPP = 256
FD_SEEDS = (11, 12)

#: a diffuse ball on a checkered floor, lit by one point light: its rim, its shadow's
#: boundary and the floor's borders seen past it move with its centre
FLOOR_CFG = """image 48 36
camera eye 0 2 7 lookat 0 0.7 0 up 0 1 0 fovy 40
background 0.2 0.3 0.45
ambient 0.1 0.1 0.1
max_depth 2
light point position 3 6 4 intensity 0.8 0.8 0.8
material floor diffuse kd 0.9 0.9 0.85 kd2 0.15 0.15 0.2 check_size 1
material red diffuse kd 0.8 0.15 0.1
plane point 0 0 0 normal 0 1 0 material floor
sphere center 0.2 1 0 radius 1 material red
"""


def _compare(scene, name: str, edges: bool = True) -> dict:
    probe = bench.Probe(scene, name, SIZE, AD_SPP, edges=edges)
    forward, reverse = probe.ad(bench.AD_SEED)
    fds = [probe.fd(FD_SPP, seed) for seed in FD_SEEDS]
    fd_sum = float(np.mean([f.sum() for f in fds]))
    return {"forward": forward, "reverse": reverse, "sum": float(forward.sum()),
            "fd_sum": fd_sum, "fd_spread": abs(float(fds[0].sum() - fds[1].sum())),
            "corr": bench.correlation(forward, fds[0]),
            "self_corr": bench.correlation(fds[0], fds[1])}


def _assert_meets(seen: dict, corr_share: float = 0.9) -> None:
    """The edge-derivative target (the image sum within 5 % of the differences', plus
    their own seed-to-seed spread; the correlation at least ``corr_share`` of theirs),
    and forward equal to reverse: the same float32 derivatives summed in another order."""
    assert abs(seen["sum"] - seen["fd_sum"]) <= 0.05 * abs(seen["fd_sum"]) + seen["fd_spread"]
    assert seen["corr"] >= corr_share * seen["self_corr"], (seen["corr"], seen["self_corr"])
    assert seen["reverse"] == pytest.approx(seen["sum"], rel=1e-4)


@pytest.fixture(scope="module")
def lamp():
    return rtfit.parse_cfg(bench.LAMP_CFG.format(w=SIZE[0], h=SIZE[1]), "lamp.cfg")


def test_a_uniform_emitters_radius_moves_only_its_rim(lamp):
    points = _compare(lamp, "sphere0.radius", edges=False)
    assert points["sum"] == 0 and abs(points["fd_sum"]) > 10  # nothing but the rim moves
    seen = _compare(lamp, "sphere0.radius")
    # The rim's term is a box filter over each of 16 samples' footprints: its image sum
    # is the rim's motion up to the samples' noise along it (≈2 % at this size). 5 % is the
    # edge-derivative target; the differences' own seed-to-seed spread is added to it.
    _assert_meets(seen, corr_share=0.85)


#: an emissive ball before black: a pixel shows both only where its rim crosses it
BLACK_LAMP_CFG = """image 48 36
camera eye 0 0 6 lookat 0 0 0 up 0 1 0 fovy 40
background 0 0 0
max_depth 1
material lamp emissive radiance 1 1 1
sphere center 0.13 0.07 0 radius 1.1 material lamp
"""


@pytest.mark.parametrize("name", ["sphere0.radius", "sphere0.center:x"])
def test_a_rims_motion_lands_in_the_pixels_it_crosses(name):
    """Samples within the rim's band on either side see it move; their derivative goes to
    the pixel of the rim's nearest point, not to the sample's own, which may lie beside
    the rim's pixels. What may land outside the rim's pixels: where
    the nearest point on the rim's tangent line falls past a pixel's corner that the rim
    misses by less than the curve's sag over the band (< 0.01 pixel at this radius), and
    pixels the rim crosses within 1/32 pixel of a corner, which the 32×32-sample coverage
    does not show mixed; 2 % bounds both."""
    scene = rtfit.parse_cfg(BLACK_LAMP_CFG, "lamp.cfg")
    probe = bench.Probe(scene, name, SIZE, AD_SPP)
    ad = np.abs(probe.forward(bench.AD_SEED)).sum(axis=-1)
    r = probe.renderer
    coverage = r.integrator.render_image(r.mi_scene, seed=3, spp=1024).image[..., 0]
    crossed = (coverage > 0) & (coverage < 1)
    assert ad.sum() > 10
    # Measured: 0.3 % (radius) and 0.4 % (centre) outside; 10 % and 12 % with each
    # twin's derivative in its sample's pixel.
    assert ad[~crossed].sum() < 0.02 * ad.sum(), ad[~crossed].sum() / ad.sum()


#: an emissive checker filling a tilted camera's view: its borders are the only edges
CHECKER_CFG = """image 48 36
camera eye 0.13 0.07 5 lookat 0.13 0.07 0 up 0.15 1 0 fovy 40
background 0 0 0
max_depth 1
material backdrop emissive radiance 0.9 0.9 0.9 radiance2 0.1 0.1 0.1 check_size 0.5
quad corner -10 -10 0 edge1 20 0 0 edge2 0 20 0 material backdrop
"""


@pytest.mark.parametrize("name", ["camera.eye:x", "camera.fovy"])
def test_an_emitters_checker_borders_motion_lands_in_the_pixels_they_cross(name):
    """Each sample sees the borders within its box filter (half a pixel wide) move; their
    motion goes to the pixel of each family's nearest border, not to the sample's own,
    which may lie beside the border's pixels. What may land elsewhere: borders within
    1/32 pixel of a pixel's corner or side, which the 32×32-sample render does not show
    mixed; 2 % bounds it."""
    scene = rtfit.parse_cfg(CHECKER_CFG, "checker.cfg")
    probe = bench.Probe(scene, name, SIZE, AD_SPP)
    forward, reverse = probe.ad(bench.AD_SEED)
    ad = np.abs(forward).sum(axis=-1)
    r = probe.renderer
    value = r.integrator.render_image(r.mi_scene, seed=3, spp=1024).image[..., 0]
    crossed = (value > 0.1 + 1e-4) & (value < 0.9 - 1e-4)  # (the two radiances, 0.1, 0.9)
    assert ad.sum() > 10
    # Measured: 0.1 % outside for both; 7.5 % and 7.7 % with the borders' motion in the
    # samples' pixels.
    assert ad[~crossed].sum() < 0.02 * ad.sum(), ad[~crossed].sum() / ad.sum()
    assert reverse == pytest.approx(float(forward.sum()), rel=1e-4)


def test_a_balls_motion_moves_its_rim_its_shadow_and_the_floor_past_it():
    scene = rtfit.parse_cfg(FLOOR_CFG, "floor.cfg")
    points = _compare(scene, "sphere0.center:x", edges=False)
    seen = _compare(scene, "sphere0.center:x")
    # The point samples see the shading change on the ball only; the edges' motion is
    # most of the derivative, pixel by pixel.
    assert seen["corr"] >= 0.85 * seen["self_corr"], (seen["corr"], seen["self_corr"])
    assert points["corr"] < 0.5 * seen["corr"], (points["corr"], seen["corr"])
    assert seen["reverse"] == pytest.approx(seen["sum"], rel=1e-4)


def test_checker_borders_seen_through_glass_move_with_eta():
    text = rtfit.scene_file("crosscheck.cfg").read_text(encoding="utf-8")
    # (depth 3: light through the ball and back; deeper trees cost time, not coverage)
    scene = rtfit.parse_cfg(text.replace("max_depth 8", "max_depth 3"), "crosscheck.cfg")
    points = _compare(scene, "glass.eta", edges=False)
    seen = _compare(scene, "glass.eta")
    # η moves the checker seen through the ball: the point samples see only the Fresnel
    # weights change.
    assert seen["corr"] >= 0.8 * seen["self_corr"], (seen["corr"], seen["self_corr"])
    assert points["corr"] < 0.3, points["corr"]
    assert seen["reverse"] == pytest.approx(seen["sum"], rel=1e-4)


#: FLOOR_CFG's ball before a mirror tilted to show the floor and the ball's shadow
MIRROR_CFG = """image 48 36
camera eye 0 2.5 7 lookat 0 0.8 0 up 0 1 0 fovy 40
background 0.2 0.3 0.45
ambient 0.1 0.1 0.1
max_depth 2
light point position 2 6 6 intensity 0.8 0.8 0.8
material floor diffuse kd 0.9 0.9 0.85
material red diffuse kd 0.8 0.15 0.1
material mirror perfect_specular kr 0.9 0.9 0.9
plane point 0 0 0 normal 0 1 0 material floor
sphere center 0 0.7 1 radius 0.7 material red
quad corner -4 0 -2 edge1 8 0 0 edge2 0 4 1.2 material mirror
"""


def test_a_shadows_boundary_seen_in_a_mirror_moves_with_the_ball():
    scene = rtfit.parse_cfg(MIRROR_CFG, "mirror.cfg")
    seen = _compare(scene, "sphere0.center:x")
    # Measured: 0.98 of the differences' own correlation with the boundary's motion in
    # the mirror counted, 0.88 without it.
    assert seen["corr"] >= 0.93 * seen["self_corr"], (seen["corr"], seen["self_corr"])
    assert seen["reverse"] == pytest.approx(seen["sum"], rel=1e-4)


#: a uniform floor under a directional light: raising the eye moves only its horizon
HORIZON_CFG = """image 48 36
camera eye 0 1.5 6 lookat 0 0.6 0 up 0 1 0 fovy 40
background 0.2 0.3 0.45
ambient 0.1 0.1 0.1
max_depth 1
light directional direction -0.3 -1 -0.5 intensity 0.8 0.8 0.8
material floor diffuse kd 0.9 0.9 0.85
plane point 0 0 0 normal 0 1 0 material floor
"""


def test_a_planes_horizon_moves_with_the_eye():
    scene = rtfit.parse_cfg(HORIZON_CFG, "horizon.cfg")
    seen = _compare(scene, "camera.eye:y")
    # The horizon's term is a box filter over each sample's footprint, like a rim's: the
    # image sum is its motion up to the samples' noise along it (measured 1.3 %); 5 % is
    # the edge-derivative target.
    _assert_meets(seen)


#: HORIZON_CFG's floor seen through a glass ball: its η moves the horizon seen through the
#: ball (into the glass and out again), the ball's shadow seen through it, and the
#: Fresnel weights
GLASS_HORIZON_CFG = HORIZON_CFG.replace("max_depth 1", "max_depth 3") + """\
material glass specular_refraction eta 1.5
sphere center 0 1.1 0 radius 1 material glass
"""


def test_a_planes_horizon_seen_through_a_glass_ball_moves_with_eta():
    scene = rtfit.parse_cfg(GLASS_HORIZON_CFG, "glass_horizon.cfg")
    seen = _compare(scene, "glass.eta")
    # Measured: the image sum within 2 % of the differences' and 0.94 of their own
    # correlation; without the horizon seen out of the ball, half the sum and 0.74. The
    # 5 % target (plus the differences' spread) and 0.9 of the correlation leave room for
    # other CPUs' rounding.
    _assert_meets(seen)


def test_a_planes_horizon_seen_through_more_than_two_glass_surfaces_moves_with_fovy():
    """In refract.cfg at 100×75, the rows below the small glass ball's centre see the
    floor's horizon through more than two glass surfaces (the small glass ball and the
    water ball beside it): a zoom moves it there too."""
    probe = bench.Probe(rtfit.load_cfg(rtfit.scene_file("refract.cfg")), "camera.fovy",
                        bench.SIZE, bench.AD_SPP)
    rows, cols = slice(60, 68), slice(12, 36)
    ad = [probe.forward(seed).sum(axis=-1)[rows, cols].sum() for seed in (20, 21, 22, 23)]
    fd = np.mean([probe.fd(512, seed).sum(axis=-1)[rows, cols].sum() for seed in (11, 12)])
    # Measured: the mean of four renders' sums -8.2 (the renders' standard deviation 0.9,
    # so the mean's 0.45), the differences' -8.85 (their two seeds within 0.2); with the
    # horizon counted only through up to two surfaces, -4.4. 20 % of the differences is
    # 4 of the mean's standard errors.
    assert abs(np.mean(ad) - fd) <= 0.2 * abs(fd), (ad, fd)


def test_a_glass_balls_radius_moves_the_band_along_its_rim():
    """Across a glass ball's rim the radiance is continuous (F = 1 at grazing) but changes
    within a sliver of it faster than samples resolve; the point samples' derivative there
    (a square-root singularity, the views through the glass squeezed into the sliver) put
    the rim's share of the derivative in the wrong pixels, and its image sum could take the
    wrong sign."""
    text = rtfit.scene_file("ball.cfg").read_text(encoding="utf-8")
    scene = rtfit.parse_cfg(text.replace("max_depth 6", "max_depth 3"), "ball.cfg")
    seen = _compare(scene, "sphere0.radius")
    # Measured: 0.89 of the differences' own correlation with the rim's band, 0.69 with
    # the point samples' derivative inside it; 0.8 leaves room for other CPUs' rounding.
    assert seen["corr"] >= 0.8 * seen["self_corr"], (seen["corr"], seen["self_corr"])
    assert seen["reverse"] == pytest.approx(seen["sum"], rel=1e-4)


def test_a_glass_balls_translation_does_not_depend_on_its_rim_bands_width(monkeypatch):
    """A glass ball's rim band ends where the views through the glass are squeezed, their
    checker's borders closer than a footprint. The rays inside the band's end count the
    borders' motion through the footprint's box filter; its inside twin, reading the
    checker point by point, saw whichever border the band's width put it on, and the
    image sum of a translated ball swung with that width. Reading the box-filtered
    checker, the twin meets those rays."""
    from rtfit.integrator import footprint

    probe = bench.Probe(bench._scene("photo", bench.SIZE), "sphere0.center:x", bench.SIZE,
                        bench.AD_SPP)
    sums = []
    for band in (0.0125, 0.03):
        monkeypatch.setattr(footprint, "GLASS_BAND", band)
        sums.append(np.mean([probe.forward(seed).sum() for seed in (5, 6)]))
    # Measured: the two sums 2 % apart (-655, -641; the differences at an eighth of a
    # fit's step -615), 49 % with the twin reading the checker point by point (-779,
    # -475). Both bands see the same samples, so their sums' noise is mostly shared; a
    # tenth leaves room for other CPUs' rounding and is a fifth of the swing.
    assert sums[0] == pytest.approx(sums[1], rel=0.1), sums


#: a mirror ball before an emissive checker: moving it moves its rim and the ring along
#: the rim that what lies beside and behind it is squeezed into
MIRROR_BALL_CFG = """image 64 48
camera eye 0 0.3 6 lookat 0 0 0 up 0 1 0 fovy 40
background 0.6 0.4 0.2
max_depth 2
material backdrop emissive radiance 0.9 0.9 0.9 radiance2 0.1 0.15 0.5 check_size 0.5
material mirror perfect_specular kr 0.8 0.8 0.8
quad corner -5 -3.5 -3 edge1 10 0 0 edge2 0 7 0 material backdrop
sphere center 0.3 0 0 radius 0.9 material mirror
"""


def test_a_mirror_balls_motion_moves_the_ring_along_its_rim():
    """The view in a mirror ball turns as the square root of the distance from its rim:
    the checker beside and behind it is squeezed into a ring too thin for footprints to
    see its borders move. The rim's band is frozen and its twins, which read the checker
    box-filtered over their footprint, put the ring's motion on its borders, pixel by
    pixel as the differences do (a band of a tenth of the radius, read point by point,
    spread it evenly over the band's width)."""
    size = (64, 48)
    scene = rtfit.parse_cfg(MIRROR_BALL_CFG, "mirror_ball.cfg")
    probe = bench.Probe(scene, "sphere0.center:x", size, AD_SPP)
    ads = [probe.forward(seed) for seed in (5, 6, 7, 8)]
    fds = [probe.fd(1024, seed) for seed in (11, 12, 13, 14)]
    ad, fd = [float(x.sum()) for x in ads], [float(x.sum()) for x in fds]
    # Measured: AD −102.3 ± 7.4 (seeds 5–10), the differences −105.4 ± 0.3 (−104.9 ± 0.7
    # at half the step). The 5 % target plus twice the two means' combined standard error
    # (the AD renders' noise and the differences').
    error = np.hypot(bench.standard_error(ad), bench.standard_error(fd))
    assert abs(np.mean(ad) - np.mean(fd)) <= 0.05 * abs(np.mean(fd)) + 2 * error, (ad, fd)
    # Measured: the four renders' mean correlates with the differences per pixel at
    # 0.94 (0.83 with the wide band read point by point), their own seed to seed
    # correlation 1.0; the benchmark's target share of it.
    corr = bench.correlation(np.mean(ads, axis=0), fds[0])
    assert corr >= bench.CORRELATION_SHARE * bench.correlation(fds[0], fds[1]), corr


def test_a_mirror_balls_rim_seen_through_glass_gives_no_outliers():
    """Seen in or through glass, rays that graze a mirror ball's rim carry derivatives of
    the hit that grow as one over the cosine; where a sample lands close enough to the
    rim, one pixel's derivative is many times any pixel's in the differences. The rim's
    thin frozen band (:data:`~rtfit.integrator.footprint.DEEP_MIRROR_BAND_PIXELS`) leaves
    them to its twins."""
    scene = bench._scene("refract.cfg", bench.SIZE)
    probe = bench.Probe(scene, "glass.eta", bench.SIZE, bench.AD_SPP)
    peak = np.abs(probe.fd(bench.FD_SPP, bench.FD_SEEDS[0]).sum(axis=2)).max()
    # Measured over seeds 5-16: the largest pixel at most 1.28 times the differences'
    # largest, and 16.5 times it at seed 6 without the band. Twice leaves room for other
    # CPUs' rounding and for the differences' own noise at this sample count.
    for seed in (5, 6):
        ad = np.abs(probe.forward(seed).sum(axis=2)).max()
        assert ad <= 2 * peak, (seed, ad, peak)


def test_a_rim_behind_a_glass_balls_rim_band_does_not_unfreeze_it():
    """A lane sees the rim nearest it in its band's units. Inside a glass ball's rim band,
    an opaque ball's rim behind the glass, nearer in those units but hidden by it,
    used to take the lane's place, and the occlusion test then dropped both: the lane
    was neither frozen nor twinned, and its grazing hit's derivative (one over the
    cosine) made one pixel an outlier. A primitive the lane hits hides the rims behind it
    from the choice."""
    scene = bench._scene("refract.cfg", bench.SIZE)
    probe = bench.Probe(scene, "sphere0.center:x", bench.SIZE, bench.AD_SPP)
    probe.step /= 8  # (the row's reference step: the view through the glass moves fast)
    peak = np.abs(probe.fd(bench.FD_SPP, bench.FD_SEEDS[0]).sum(axis=2)).max()
    # Measured at seed 9: the largest pixel 1.03 times the differences' largest (304.5
    # against 60.3, at pixel (34, 45) on the ball's left rim, 5.0 times, with the hidden
    # rim taking the lane). Twice leaves room for other CPUs' rounding and for the
    # differences' own noise at this sample count.
    ad = np.abs(probe.forward(9).sum(axis=2)).max()
    assert ad <= 2 * peak, (ad, peak)


def test_a_ray_grazing_a_glass_ball_without_twins_gives_no_outliers():
    """Behind glass and a mirror a footprint can be wider than a glass ball it meets,
    too wide for twins, or another edge nearer in its band's units can take a lane's
    twins; a ray that grazed that ball's rim there carried its hit's derivative (one over
    the cosine) on, and one sample made its pixel an outlier. A ray that hits a glass or
    mirror ball within its rim band is frozen whether or not the band has twins there."""
    scene = bench._scene("refract.cfg", bench.SIZE)
    probe = bench.Probe(scene, "sphere0.center:x", bench.SIZE, bench.AD_SPP)
    probe.step /= 8  # (the row's reference step: the view through the glass moves fast)
    peak = np.abs(probe.fd(bench.FD_SPP, bench.FD_SEEDS[0]).sum(axis=2)).max()
    # Measured: the largest pixel 1.01 times the differences' largest at seed 21 and
    # 1.06 at seed 28; without the frozen band 8.4 times (seed 21, pixel (38, 44): the
    # footprint too wide) and 3.4 times (seed 28, pixel (47, 73): a diffuse ball's rim
    # nearer), one sample each grazing the small glass ball seen through the large one
    # and in the mirror. Twice leaves room for other CPUs' rounding and for the
    # differences' own noise at this sample count.
    for seed in (21, 28):
        ad = np.abs(probe.forward(seed).sum(axis=2)).max()
        assert ad <= 2 * peak, (seed, ad, peak)


def test_the_plugin_reports_and_keeps_its_edges_setting(lamp):
    from rtfit.rendering import Renderer

    assert "edges=False" in str(Renderer(lamp, edges=False).integrator)
    assert "edges=True" in str(Renderer(lamp).integrator)


def test_a_models_point_derivatives_leave_the_plugins_edges_on(lamp):
    """A fit's model asks one render for the point samples' own derivative (the plugin's
    ``edges`` replaced for that render alone): a uniform emitter's radius changes none of
    them, while the plugin's own derivative, before and after, sees its rim move."""
    from rtfit.fitting._model import RenderModel
    from rtfit.fitting._params import initial_values, resolve
    from rtfit.fitting._steps import fd_steps

    params = resolve(lamp, ["sphere0.radius"])
    theta = initial_values(lamp, params)
    model = RenderModel(lamp, params, size=SIZE, spp=AD_SPP, jacobian="ad",
                        steps=fd_steps(lamp, params, theta, SIZE))
    before = model.jacobian_at(theta)
    points = model.with_point_derivatives().jacobian_at(theta)
    after = model.with_seed(1).jacobian_at(theta)
    assert not np.any(points)
    assert abs(before.sum()) > 10 and abs(after.sum()) > 10, (before.sum(), after.sum())


def test_silhouette_twins_and_their_descendants_carry_no_value():
    """The image is linear in the backdrop's radiance, so central differences over two
    renders with the same samples are its exact derivative. The AD derivative's box
    filters only move each border's share within a footprint, so the image sums agree to
    a fraction of the share of border pixels (0.5 %); twins (and, through the mirror and
    the glass, their children) traced as real samples would add their own shading."""
    import drjit as dr
    import mitsuba as mi

    from rtfit.rendering import Renderer

    text = rtfit.scene_file("crosscheck.cfg").read_text(encoding="utf-8")
    scene = rtfit.parse_cfg(text.replace("max_depth 8", "max_depth 3"), "crosscheck.cfg")
    r = Renderer(scene, size=SIZE, spp=AD_SPP)
    key, h = "backdrop.radiance", 1e-2
    value = float(np.mean(scene.parameters()[key].value))

    def render(v):
        r.params[key] = v
        r.params.update()
        return mi.render(r.mi_scene, r.params, spp=AD_SPP, seed=5)

    fd = (render(mi.Color3f(value + h)).numpy().astype(np.float64)
          - render(mi.Color3f(value - h)).numpy().astype(np.float64)) / (2 * h)
    x = mi.Color3f(value)
    dr.enable_grad(x)
    image = render(x)
    dr.forward(x)
    ad = dr.grad(image).numpy().astype(np.float64)
    assert abs(ad.sum() / fd.sum() - 1) < 0.005, (ad.sum(), fd.sum())



def test_an_edge_along_the_images_side_counts_in_full():
    """An emitter's edge runs down the image a twentieth of a pixel inside its left side.
    Its motion changes the pixel-integrated image by the contrast times its length in
    pixels; a sample's band reaching past the side would count the edge beyond it, and
    fewer samples would see it inside (a third of it lost here)."""
    W, H = 96, 72
    tan_x = math.tan(math.radians(20)) * W / H
    pixel = 2 * tan_x * 9 / W  # (world units at the emitter, 9 from the eye)
    edge = -9 * tan_x + 0.05 * pixel
    cfg = f"""image {W} {H}
camera eye 0 0 6 lookat 0 0 0 up 0 1 0 fovy 40
background 0.5 0.5 0.5
max_depth 1
material lamp emissive radiance 2 2 2
quad corner {edge!r} -10 -3 edge1 20 0 0 edge2 0 20 0 material lamp
"""
    scene = rtfit.parse_cfg(cfg, "side.cfg")
    forward, reverse = bench.Probe(scene, "quad0.corner:x", (W, H), AD_SPP).ad(bench.AD_SEED)
    exact = -3 * (2 - 0.5) * H / pixel  # (three channels; the edge uncovers the background)
    # The few samples per row that see the edge within half a cell of it make the sum's
    # noise a few per cent; 12 % leaves about four times that.
    assert forward.sum() == pytest.approx(exact, rel=0.12)
    assert reverse == pytest.approx(forward.sum(), rel=1e-4)


def test_a_shadows_boundary_along_the_images_side_counts_in_full():
    """A quad out of view shades a lit checkered wall up to a twentieth of a pixel inside
    the image's left side; the checker's borders cross the shadow's boundary. Moving the
    quad moves the boundary: the image changes by the lit wall's mean contrast times the
    boundary's length in pixels. A shadow's band reaching past the side would count the
    boundary beyond it, and fewer samples would see it inside (a third of it lost here)."""
    W, H = 96, 72
    tan_y = math.tan(math.radians(20))
    pixel = 2 * tan_y * W / H * 9 / W  # (world units on the wall, 9 from the eye)
    # The light comes in at 45°: the quad's edge, 2 nearer the camera, shades the wall 2
    # further right; two periods of the checker span the image's height.
    edge = -9 * tan_y * W / H + 0.05 * pixel - 2
    cfg = f"""image {W} {H}
camera eye 0 0 6 lookat 0 0 0 up 0 1 0 fovy 40
background 0.5 0.5 0.5
max_depth 1
light directional direction 1 0 -1 intensity 1 1 1
material wall diffuse kd 0.9 0.9 0.9 kd2 0.2 0.2 0.2 check_size {2 * tan_y * 9 / 4!r}
material shade diffuse kd 0.5 0.5 0.5
quad corner -30 -10 -1 edge1 {edge + 30!r} 0 0 edge2 0 20 0 material shade
quad corner -10 -10 -3 edge1 20 0 0 edge2 0 20 0 material wall
"""
    scene = rtfit.parse_cfg(cfg, "shadow-side.cfg")
    forward, reverse = bench.Probe(scene, "quad0.corner:x", (W, H), AD_SPP).ad(bench.AD_SEED)
    # (three channels, cos 45°, the checker's two colours down the boundary in equal parts)
    exact = -3 * math.sqrt(0.5) * (0.9 + 0.2) / 2 * H / pixel
    # The few samples per row that see the boundary within a spacing of it make the sum
    # noisy: over seeds 5 to 16 it lies within 3.5 % of the exact change, with a standard
    # deviation of 2 %; 8 % is four of those (without the side's share: a third short).
    assert forward.sum() == pytest.approx(exact, rel=0.08)
    assert reverse == pytest.approx(forward.sum(), rel=1e-4)
