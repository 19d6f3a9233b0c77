"""Derivatives of course renders with respect to geometry and camera: AD against finite differences.

On the integrator's analytic path, hit distance, point and normal are differentiable
functions of the shapes' parameters (sphere ``to_world``, a plane's disk ``to_world``,
mesh ``vertex_positions``) and camera rays of the sensor's ``to_world`` and ``x_fov``.
Each parameter θ here is set through a differentiable Dr.Jit construction; forward-mode
AD (``dr.forward`` through ``mi.render``) is compared with central finite differences of
primal renders on *smooth* pixels, where no silhouette, shadow or texture edge crosses
the pixel centre for θ in [θ0 ± h] (plain AD has no boundary terms there).
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import load_mitsuba
from scipy.ndimage import minimum_filter

import rtfit
from rtfit.rendering import Renderer

SCENE = """image 72 54
camera eye 0 2 8 lookat 0 0.8 0 up 0 1 0 fovy 45
background 0.2 0.3 0.45
ambient 0.1 0.1 0.1
max_depth 4
light point position 4 8 6 intensity 0.7 0.7 0.7
light point position -5 5 4 intensity 30 30 30 falloff inverse_square
material floor diffuse kd 0.8 0.7 0.6
material red blinn_phong kd 0.7 0.2 0.1 ks 0.4 0.4 0.4 shininess 30
material glass specular_refraction eta 1.5
material wall diffuse kd 0.3 0.5 0.8
plane point 0 0 0 normal 0 1 0 material floor
sphere center -1.2 1 0 radius 1 material red
sphere center 1.3 0.9 1 radius 0.9 material glass
quad corner -3 0 -2 edge1 6 0 0 edge2 0 3 0.5 material wall
"""
# Central differences at three steps classify pixels. Geometry moves hit points, whose
# float32 rounding (≈1e-6 at distance 8) divided by 2h is the differences' noise: steps
# below ~1e-3 see it at the percent level, so these stay at 1e-3 and above.
STEPS = (4e-3, 2e-3, 1e-3)


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    load_mitsuba()
    # The point samples' own derivative: what their central differences converge to on
    # smooth pixels (edge terms spread an edge's motion over the pixels near it).
    return Renderer(rtfit.parse_cfg(SCENE, "geometry.cfg"), edges=False)


def _sphere(mi, centre, radius):
    return mi.Transform4f().translate(mi.Point3f(*centre)) @ mi.Transform4f().scale(radius)


def _plane(mi, dr, point_y, tilt, reach):
    """The disk of plane ``point (0, y, 0) normal (0, 1, tilt)``, as translate builds it."""
    n = dr.normalize(mi.Vector3f(0.0, 1.0, tilt))
    t1 = dr.normalize(dr.cross(mi.Vector3f(1.0, 0.0, 0.0), n))  # helper: the smallest |n_i|
    t2 = dr.cross(n, t1)
    cols = (t1 * reach, t2 * reach, n, mi.Vector3f(0.0, point_y, 0.0))
    rows = [[c[i] for c in cols] for i in range(3)] + [[0.0, 0.0, 0.0, 1.0]]
    return mi.Transform4f(mi.Matrix4f(rows))


def _setters(renderer: Renderer) -> dict:
    mi = load_mitsuba()
    import drjit as dr

    p = renderer.params
    quad0 = np.array(p["quad0.vertex_positions"], dtype=np.float64)
    reach = float(np.linalg.norm(np.array(p["plane0.to_world"].matrix)[:3, 0, 0]))

    def quad(theta, axis):
        # move every vertex along ``axis``: the quad's corner (scenes/README.md §4.2:
        # quad0.corner:z)
        step = np.zeros(12)
        step[axis::3] = 1.0
        return mi.Float(quad0.astype(np.float32)) + theta * mi.Float(step.astype(np.float32))

    return {
        "sphere0.center:x": (-1.2, lambda t: p.__setitem__("sphere0.to_world",
                                                           _sphere(mi, (t, 1.0, 0.0), 1.0))),
        "sphere0.radius": (1.0, lambda t: p.__setitem__("sphere0.to_world",
                                                        _sphere(mi, (-1.2, 1.0, 0.0), t))),
        "sphere1.center:y (glass)": (0.9, lambda t: p.__setitem__(
            "sphere1.to_world", _sphere(mi, (1.3, t, 1.0), 0.9))),
        "plane0.point:y": (0.0, lambda t: p.__setitem__("plane0.to_world",
                                                        _plane(mi, dr, t, 0.0, reach))),
        "plane0.normal:z": (0.0, lambda t: p.__setitem__("plane0.to_world",
                                                         _plane(mi, dr, 0.0, t, reach))),
        "quad0.corner:z": (0.0, lambda t: p.__setitem__("quad0.vertex_positions", quad(t, 2))),
        "camera.eye:x": (0.0, lambda t: p.__setitem__("camera.to_world", mi.Transform4f().look_at(
            origin=mi.Point3f(t, 2.0, 8.0), target=[0.0, 0.8, 0.0], up=[0.0, 1.0, 0.0]))),
        "camera.fov (x_fov)": (float(p["camera.x_fov"][0]),
                               lambda t: p.__setitem__("camera.x_fov", t)),
    }


def _fd(renderer: Renderer, value: float, put) -> list[np.ndarray]:
    """Central differences of primal renders at each of ``STEPS``."""
    mi = load_mitsuba()
    p = renderer.params
    fds = []
    for h in STEPS:
        out = []
        for v in (value + h, value - h):
            put(mi.Float(v))
            p.update()
            out.append(renderer.render().astype(np.float64))
        fds.append((out[0] - out[1]) / (2 * h))
    put(mi.Float(value))
    p.update()
    return fds


@pytest.fixture(scope="module")
def forward(renderer) -> dict[str, np.ndarray]:
    """Forward-mode AD of every parameter of ``_setters``, from one compiled kernel: each
    is its own leaf, all enabled and written into the scene together, and each image
    seeds one leaf's tangent (opaque values: a literal tangent compiles a kernel each)."""
    mi = load_mitsuba()
    import drjit as dr

    p = renderer.params
    setters = _setters(renderer)
    leaves = {name: mi.Float(value) for name, (value, _) in setters.items()}
    for leaf in leaves.values():
        dr.enable_grad(leaf)
    out = {}
    for name in setters:
        _put_all(renderer, leaves)  # anew: a forward pass clears the edges it traversed
        image = mi.render(renderer.mi_scene, p, spp=1)
        for other, leaf in leaves.items():
            dr.set_grad(leaf, dr.opaque(mi.Float, float(other == name)))
        dr.forward_to(image)
        out[name] = np.array(dr.grad(image), dtype=np.float64)
    for value, put in setters.values():
        put(mi.Float(value))
    p.update()
    return out


def _put_all(renderer: Renderer, leaves: dict) -> None:
    """Every parameter of ``_setters`` at once (the sphere's centre and radius share its
    ``to_world``, the plane's point and normal its disk)."""
    mi = load_mitsuba()
    import drjit as dr

    p = renderer.params
    setters = _setters(renderer)
    reach = float(np.linalg.norm(np.array(p["plane0.to_world"].matrix)[:3, 0, 0]))
    p["sphere0.to_world"] = _sphere(mi, (leaves["sphere0.center:x"], 1.0, 0.0),
                                    leaves["sphere0.radius"])
    p["plane0.to_world"] = _plane(mi, dr, leaves["plane0.point:y"], leaves["plane0.normal:z"],
                                  reach)
    for name in ("sphere1.center:y (glass)", "quad0.corner:z", "camera.eye:x",
                 "camera.fov (x_fov)"):
        setters[name][1](leaves[name])
    p.update()


def test_the_plane_construction_is_the_translations(renderer):
    mi = load_mitsuba()
    import drjit as dr

    reach = float(np.linalg.norm(np.array(renderer.params["plane0.to_world"].matrix)[:3, 0, 0]))
    ours = np.array(_plane(mi, dr, 0.0, 0.0, reach).matrix)[..., 0]
    np.testing.assert_allclose(ours, np.array(renderer.params["plane0.to_world"].matrix)[..., 0],
                               rtol=1e-6, atol=1e-6)  # float32 matrices: ~16 u


@pytest.mark.parametrize("name", ["sphere0.center:x", "sphere0.radius",
                                  "sphere1.center:y (glass)", "plane0.point:y",
                                  "plane0.normal:z", "quad0.corner:z", "camera.eye:x",
                                  "camera.fov (x_fov)"])
def test_forward_ad_matches_finite_differences_on_smooth_pixels(renderer, forward, name):
    value, put = _setters(renderer)[name]
    ad, fds = forward[name], _fd(renderer, value, put)
    assert np.isfinite(ad).all()
    # Smooth pixels: the three central differences agree (an edge crossing the pixel makes
    # them scale like 1/h), and so do those of the 8 neighbours.
    scale = np.maximum(1.0, np.abs(fds[1]))
    # (2e-3: float32 radiance, ≈1e-7 relative, over the smallest step, with margin)
    agree = (np.abs(fds[0] - fds[1]) < 2e-3 * scale) & (np.abs(fds[2] - fds[1]) < 2e-3 * scale)
    smooth = minimum_filter(agree.all(-1), size=3)
    assert smooth.mean() > 0.5, smooth.mean()
    # The parameter moves the image on smooth pixels: the comparison is not vacuous.
    moving = smooth & (np.abs(fds[1]).max(-1) > 1e-2)
    assert moving.sum() >= 20, moving.sum()
    # Tolerance: the rounding of hit points (≈1e-6) over 2h = 4e-3 is ≈3e-4 of noise per
    # unit of |dI/dp|, plus O(h²) ≈ 4e-6 of curvature; 1e-2 absolute + 2 % relative (as
    # for η in test_integrator) leaves a margin for both.
    err = np.abs(ad - fds[1])
    ok = err <= 1e-2 + 0.02 * np.abs(fds[1])
    assert ok[smooth].all(), (name, err[smooth].max(), np.argwhere(~ok & smooth[..., None])[:3])


def test_reverse_mode_is_the_weighted_forward_derivative(renderer, forward):
    mi = load_mitsuba()
    import drjit as dr

    p = renderer.params
    setters = _setters(renderer)
    names = ["sphere0.center:x", "plane0.point:y", "camera.eye:x"]
    weights = np.random.default_rng(1).random((54, 72, 3))
    thetas = []
    for name in names:
        value, put = setters[name]
        theta = mi.Float(value)
        dr.enable_grad(theta)
        put(theta)
        thetas.append(theta)
    p.update()
    image = mi.render(renderer.mi_scene, p, spp=1)
    dr.backward(dr.sum(image * mi.TensorXf(weights.astype(np.float32)), axis=None))
    reverse = [float(dr.grad(t)[0]) for t in thetas]
    for name in names:
        setters[name][1](mi.Float(setters[name][0]))
    p.update()
    for name, rev in zip(names, reverse, strict=True):
        ad = forward[name]
        # Σ w·(forward derivative) in float64 against float32 accumulation: 1e-4 relative.
        # (float32 sums of the image's weighted terms, in another order: √N·u ≪ 1e-4)
        assert rev == pytest.approx(float((weights * ad).sum()), rel=1e-4), name
