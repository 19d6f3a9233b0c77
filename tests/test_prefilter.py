"""Prefiltered primal renders: checkers read box-filtered over each sample's cell,
spheres' rims shared with twin rays.

The cell's parallelogram is carried from the camera through mirrors and glass as ray
differentials; its samples' mean keeps the pixel's integral where the cells map
affinely onto the checker, with less noise than point samples, and the image no longer
jumps where a checker border or a sphere's rim crosses a sample.
"""

from __future__ import annotations

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from helpers import SCENES  # noqa: E402

import rtfit  # noqa: E402
from rtfit.benchmarks import calibration  # noqa: E402

SIZE = (64, 48)
SPP = 16
SEEDS = range(8)
REFERENCE_SPP = 4096


def _scene(name: str):
    if name == "photo":
        return calibration.photo_scene(calibration.TABLE_ETA, SIZE)
    return rtfit.load_cfg(SCENES / name)


def _errors(scene, prefilter: bool, reference: np.ndarray) -> tuple[float, float]:
    """Per render, the RMS error against ``reference``; and the RMS of the renders'
    mean error less what their noise accounts for (the bias)."""
    r = rtfit.Renderer(scene, size=SIZE, spp=SPP, prefilter=prefilter)
    images = np.array([r.render(seed=s) for s in SEEDS], dtype=np.float64)
    per_render = float(np.sqrt(np.mean((images - reference) ** 2)))
    mean_error = float(np.mean((images.mean(axis=0) - reference) ** 2))
    noise = float(images.var(axis=0, ddof=1).mean()) / len(images)
    return per_render, float(np.sqrt(max(mean_error - noise, 0.0)))


@pytest.mark.parametrize("name", ["photo", "refract.cfg", "reflect.cfg"])
def test_a_prefiltered_render_keeps_the_pixel_integral_with_less_noise(name):
    # An emitter's checker seen directly and through a glass ball (photo), a lit floor
    # seen directly, in a mirror and through glass (the course scenes).
    scene = _scene(name)
    reference = rtfit.Renderer(scene, size=SIZE, spp=REFERENCE_SPP).render(seed=99)
    point, _ = _errors(scene, False, reference.astype(np.float64))
    filtered, bias = _errors(scene, True, reference.astype(np.float64))
    # Measured: the filtered render's error 0.36-0.66 of a point render's, its bias
    # 0.13-0.14 of it (where cells seen through the glass are not affine), with the
    # reference's own noise (1/16 of a point render's) in it. The bounds: no noisier
    # than point samples, and a bias under 2.5 times the largest measured.
    assert filtered < point
    assert bias < 0.35 * point


def test_the_image_is_continuous_where_checker_borders_move():
    # η moves the checker's borders seen through the ball, not the ball's rim: point
    # samples jump by a sample's share of the checker's contrast where a border crosses
    # one (0.8/16 = 0.05), the filtered image changes by its derivative times the step.
    eta, step = 1.5, 1e-4
    changes = {}
    for prefilter in (False, True):
        a, b = (rtfit.Renderer(calibration.photo_scene(e, SIZE), spp=SPP, prefilter=prefilter)
                .render(seed=3).astype(np.float64) for e in (eta, eta + step))
        changes[prefilter] = float(np.abs(b - a).max())
    assert changes[False] > 0.03  # the jump this test exists to rule out
    # measured 0.0023: |dI/dη| (≲ 30 at a border through the glass) times the step
    assert changes[True] < 0.01


def test_the_image_is_continuous_where_a_spheres_rim_moves():
    # An emissive ball before an emissive checker: its radius moves its rim alone. Point
    # samples jump by a sample's share of the contrast between them (about 1.9/16) where
    # the rim crosses one; with the twin rays on the rim's other side the image changes
    # by the contrast times the rim's motion (0.005 pixels here).
    from rtfit.benchmarks import edges

    scene = rtfit.parse_cfg(edges.LAMP_CFG.format(w=SIZE[0], h=SIZE[1]), "lamp.cfg")
    radius = scene.owner("sphere0").radius
    changes = {}
    for prefilter in (False, True):
        a, b = (rtfit.Renderer(scene.with_values({"sphere0.radius": r}), spp=SPP,
                               prefilter=prefilter).render(seed=3).astype(np.float64)
                for r in (radius, radius * (1 + 5e-4)))
        changes[prefilter] = float(np.abs(b - a).max())
    assert changes[False] > 0.1  # the jump this test exists to rule out
    assert changes[True] < 0.05  # measured 0.013


def _many_spheres() -> str:
    spheres = "\n".join(f"sphere center {i % 10 - 4.5} {i // 10 * 0.5} -3 radius 0.2 material m"
                        for i in range(70))
    return (f"image 8 6\ncamera eye 0 1 6 lookat 0 1 0 up 0 1 0 fovy 40\n"
            f"light point position 0 5 5 intensity 1 1 1\n"
            f"material m diffuse kd 0.5 0.5 0.5\n"
            f"material floor diffuse kd 0.5 0.5 0.5 kd2 0.1 0.1 0.1 check_size 0.3\n"
            f"{spheres}\nplane point 0 0 0 normal 0 1 0 material floor\n")


@pytest.mark.parametrize("kwargs, message", [
    ({"precision": "double"}, "prefilter needs precision=single"),
    ({"prefilter": 1}, "prefilter must be True or False, not 1"),
])
def test_bad_prefilter_options_are_refused(kwargs, message):
    with pytest.raises(rtfit.RtfitError, match=message):
        rtfit.Renderer(SCENES / "refract.cfg", **{"prefilter": True, **kwargs})


def test_prefilter_is_refused_where_embree_finds_the_hits():
    # Beyond the analytic budget the bounded shapes are Embree's, which carry no
    # differentials.
    scene = rtfit.parse_cfg(_many_spheres())
    with pytest.raises(rtfit.RtfitError) as info:
        rtfit.Renderer(scene, prefilter=True)
    message = str(info.value)
    assert message.startswith("course: prefilter needs a scene of spheres, planes")
    assert "\n" not in message


def test_rtfit_render_takes_prefilter(tmp_path):
    from rtfit.cli import main
    from rtfit.imageio import read_image

    out = tmp_path / "refract.exr"
    assert main(["render", str(SCENES / "refract.cfg"), "-o", str(out), "--size", "32x24",
                 "--spp", "4", "--prefilter", "-q"]) == 0
    expected = rtfit.Renderer(SCENES / "refract.cfg", size=(32, 24), spp=4,
                              prefilter=True).render()
    point = rtfit.Renderer(SCENES / "refract.cfg", size=(32, 24), spp=4).render()
    written = read_image(out)
    assert np.array_equal(written, expected)
    assert not np.array_equal(written, point)


#: how far from the truth an estimate may be: 3 of its standard errors (a normal error
#: beyond 3 σ happens in 0.3 % of fits)
WITHIN = 3.0


def test_a_prefiltered_fit_recovers_eta_and_says_it_prefiltered():
    # A photo-like target (a 256-spp render, gain, noise, 8 bits) of the lit floor seen
    # through the glass: the model renders 16 spp, prefiltered.
    scene = rtfit.parse_cfg((SCENES / "refract.cfg").read_text()
                            .replace("image 640 480", "image 64 48"))
    target = rtfit.make_photo_target(rtfit.render(scene, spp=256, seed=5), exposure=0.8,
                                     noise=0.01, seed=1)
    result = rtfit.fit(scene, target, ["glass.eta"], init={"glass.eta": 1.4},
                       exposure="free", prefilter=True, throw=False)
    assert result.converged, result.message
    assert result.settings["prefilter"] is True
    assert abs(result["glass.eta"] - 1.5) < WITHIN * result.stderr["glass.eta"]
    assert abs(result.exposure - 0.8) < WITHIN * result.exposure_stderr


def test_the_prefilter_benchmark_runs_quickly(tmp_path):
    import json

    from rtfit.benchmarks import load

    bench = load("prefilter")
    data = bench.run(tmp_path, quick=True)
    assert json.loads((tmp_path / "prefilter.json").read_text())["quick"] is True
    assert (tmp_path / "prefilter.png").stat().st_size > 1000
    assert [r["scene"] for r in data["renders"]] == list(bench.SCENE_NAMES)
    for r in data["renders"]:
        assert r["prefiltered"]["seconds"] > 0 and r["point"]["seconds"] > 0
    # quick: one row, one seed, both models, both photos
    assert [(f["target"], f["prefilter"]) for f in data["fits"]] == [
        ("stock 200", False), ("stock 200", True), ("rtfit", False), ("rtfit", True)]
    assert [s["fits"] for s in data["fit_summary"]] == [1, 1, 1, 1]
    assert bench.summary(data).startswith("## 13. Prefiltered renders")


def test_a_prefiltered_render_of_new_values_is_a_fresh_renders_image():
    # Primal kernels are recorded once per layout and replayed for new values: a render
    # after new camera, sphere and glass values equals a fresh renderer's of them.
    from rtfit.translate import mitsuba_values

    scene = rtfit.load_cfg(SCENES / "refract.cfg")
    names = ["camera.fovy", "sphere0.radius", "glass.eta"]
    r = rtfit.Renderer(scene, size=(32, 24), spp=4, prefilter=True)
    first = r.render()
    moved = scene.with_values({"camera.fovy": 41.0, "sphere0.radius": 1.15, "glass.eta": 1.6})
    for key, value in mitsuba_values(moved, names, (32, 24)).items():
        r.params[key] = value
    r.params.update()
    again = r.render()
    fresh = rtfit.Renderer(moved, size=(32, 24), spp=4, prefilter=True).render()
    assert np.array_equal(again, fresh)
    assert not np.array_equal(again, first)


def test_a_model_of_pixel_centres_is_not_prefiltered():
    # A noise-free 1-spp float target is a render of pixel centres: its model renders
    # them too, point by point, whatever prefilter asks, and the result says so.
    scene = rtfit.parse_cfg((SCENES / "refract.cfg").read_text()
                            .replace("image 640 480", "image 32 24"))
    result = rtfit.fit(scene, rtfit.render(scene), ["glass.eta"], init={"glass.eta": 1.45},
                       prefilter=True, throw=False)
    assert result.settings["spp"] == 1
    assert result.settings["prefilter"] is False
