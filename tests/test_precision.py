"""Double-precision primal renders: the ``course`` plugin's ``precision`` property.

A mistake that makes the tracer ill-conditioned (``normal-not-flipped``: Schlick's
weights grow up to 32× per level inside glass, with opposite signs) renders to rounding
noise in float32 at refract.cfg's full depth; in float64 it agrees with the C++
program's mistakes build (which works in double) by the agreement rule.
"""

from __future__ import annotations

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from helpers import MIN_AGREEING, MISTAKE_SIZE, SCENES, TOLERANCE, ball_scene  # noqa: E402

import rtfit  # noqa: E402
from rtfit import reference  # noqa: E402

#: The share of pixels the agreement lets differ.
ALLOWANCE = 1 - MIN_AGREEING


@pytest.fixture(scope="module")
def mistakes_binary() -> pathlib.Path:
    return reference.build(mistakes=True)


def _renderer(scene, precision: str, made: tuple[str, ...] = ()) -> rtfit.Renderer:
    return rtfit.Renderer(scene, precision=precision, mistakes=made)


def _differing(ours: np.ndarray, theirs: np.ndarray) -> float:
    """The share of pixels that differ by more than TOLERANCE (a NaN differs)."""
    with np.errstate(invalid="ignore"):
        return float((~(np.abs(ours - theirs) <= TOLERANCE)).any(axis=-1).mean())


def test_double_resolves_the_ill_conditioned_mistake_where_float32_does_not(mistakes_binary):
    scene = ball_scene("refract.cfg", MISTAKE_SIZE)
    assert scene.max_depth == 5
    made = ("normal-not-flipped",)
    theirs = reference.run(scene, mistakes=made)
    single = _renderer(scene, "single", made).render()
    double = _renderer(scene, "double", made).render()
    assert double.dtype == np.float32 and np.isfinite(double).all()
    # float32 is rounding noise at the glass pixels (about a quarter of the image) …
    assert _differing(single, theirs) > 10 * ALLOWANCE
    # … float64 agrees with the C++ program's float64 by the agreement rule (its
    # rounding, grown by 32× per level over 5 levels, stays near 1e-16 · 32⁵ ≈ 3e-9).
    assert _differing(double, theirs) <= ALLOWANCE


@pytest.mark.parametrize("name", ["reflect.cfg", "refract.cfg"])
def test_double_and_single_agree_on_the_course_rules(name):
    # Well-conditioned: both round far below the tolerance but at a few edge pixels.
    scene = ball_scene(name, MISTAKE_SIZE)
    single = _renderer(scene, "single").render()
    double = _renderer(scene, "double").render()
    assert _differing(single, double) <= ALLOWANCE


def test_the_precision_property_is_validated():
    import mitsuba as mi

    assert mi.load_dict({"type": "course", "precision": "double"}).settings.precision == "double"
    assert mi.load_dict({"type": "course"}).settings.precision == "single"
    with pytest.raises(RuntimeError) as info:
        mi.load_dict({"type": "course", "precision": "quad"})
    assert "course: precision must be one of single, double, not 'quad'" in str(info.value)
    with pytest.raises(rtfit.RtfitError,
                       match="^precision must be one of single, double, not 'quad'$"):
        rtfit.Renderer(ball_scene("refract.cfg", (8, 6)), precision="quad")


def test_double_is_refused_for_derivative_renders():
    r = _renderer(ball_scene("refract.cfg", (8, 6)), "double")
    for call in (lambda: r.integrator.render_forward(r.mi_scene, r.params),
                 lambda: r.integrator.render_backward(r.mi_scene, r.params, None)):
        with pytest.raises(RuntimeError, match=r"^course: derivative renders are single "
                                                r"precision \(precision=double\)"):
            call()


def _many_spheres() -> str:
    spheres = "\n".join(f"sphere center {i % 10 - 4.5} {i // 10 * 0.5} -3 radius 0.2 material m"
                        for i in range(70))
    return (f"image 8 6\ncamera eye 0 1 6 lookat 0 1 0 up 0 1 0 fovy 40\n"
            f"light point position 0 5 5 intensity 1 1 1\n"
            f"material m diffuse kd 0.5 0.5 0.5\n{spheres}\n")


def test_double_is_refused_where_embree_finds_the_hits():
    # Beyond the analytic budget the bounded shapes are Embree's, in float32.
    scene = rtfit.parse_cfg(_many_spheres())
    assert isinstance(_renderer(scene, "single").render(), np.ndarray)
    with pytest.raises(rtfit.RtfitError) as info:  # refused before any render
        _renderer(scene, "double")
    message = str(info.value)
    assert message.startswith("course: precision=double needs a scene of spheres, planes")
    assert "\n" not in message


def test_rtfit_render_takes_the_precision(tmp_path, capsys):
    from rtfit.cli import main
    from rtfit.imageio import read_image

    out = tmp_path / "double.exr"
    cfg = str(SCENES / "refract.cfg")
    assert main(["render", cfg, "-o", str(out), "--size", "16x12", "--precision", "double",
                 "-q"]) == 0
    expected = rtfit.render(cfg, size=(16, 12), precision="double")
    np.testing.assert_array_equal(read_image(out), expected)  # EXR float32: lossless
    many = tmp_path / "many.cfg"
    many.write_text(_many_spheres())
    assert main(["render", str(many), "-o", str(tmp_path / "no.exr"), "--precision",
                 "double"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("rtfit render: error: course: precision=double needs") and \
        err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["double.exr", "many.cfg"]
