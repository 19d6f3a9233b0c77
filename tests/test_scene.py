"""The scene model (rtfit.scene): validation on construction, names, fittable parameters."""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import rtfit
from rtfit import scene as sc
from rtfit.errors import CfgError, SceneError

HEAD = "image 64 48\ncamera eye 0 1 5 lookat 0 1 0 up 0 1 0 fovy 45\n"
CAMERA = sc.Camera((0, 0, 5), (0, 0, 0), (0, 1, 0), 40)
MATTE = (sc.Diffuse("m", (1, 1, 1)),)


def scene_of(*objects, materials=MATTE, lights=()) -> sc.Scene:
    return sc.Scene(sc.Image(8, 6), CAMERA, materials=materials, objects=objects, lights=lights)


@pytest.mark.parametrize(("make", "words"), [
    (lambda: sc.SpecularRefraction("g", math.nan), "finite"),
    (lambda: sc.SpecularRefraction("g", 0.0), "must be > 0"),
    (lambda: sc.SpecularRefraction("g", -1.5), "must be > 0"),
    (lambda: sc.Sphere((0, 0, 0), -1.0, "m"), "must be > 0"),
    (lambda: sc.Sphere((0, 0, 0), 1e30, "m"), "representable range"),
    (lambda: sc.Sphere((0, 0, math.inf), 1.0, "m"), "finite"),
    (lambda: sc.Camera((0, 0, 1), (0, 0, 1), (0, 1, 0), 40), "equals 'eye'"),
    (lambda: sc.Camera((0, 0, 1), (0, 0, 0), (0, 0, 2), 40), "parallel"),
    (lambda: sc.Camera((0, 0, 1), (0, 0, 0), (0, 1, 0), 180), "0 < DEG < 180"),
    (lambda: sc.Camera((0, 0, 1e39), (0, 0, 0), (0, 1, 0), 40), "representable range"),
    (lambda: sc.Diffuse("d", (1, -1, 1)), "must be >= 0"),
    (lambda: sc.Diffuse("d", (1, 1)), "needs 3 numbers"),
    (lambda: sc.Diffuse("d", (1, 1, "x")), "needs numbers"),
    (lambda: sc.Diffuse("d", (1, 1, 1), kd2=(0, 0, 0)), "needs 'check_size'"),
    (lambda: sc.Diffuse("2d", (1, 1, 1)), "not a valid material name"),
    (lambda: sc.Plane((0, 0, 0), (0, 0, 0), "m"), "zero vector"),
    (lambda: sc.Quad((0, 0, 0), (1, 0, 0), (2, 0, 0), "m"), "parallel"),
    (lambda: sc.Triangle((0, 0, 0), (1, 0, 0), (2, 0, 0), "m"), "zero area"),
    (lambda: sc.PointLight((0, 0, 0), (1, 1, 1), "linear"), "falloff"),
    (lambda: sc.DirectionalLight((0, 0, 0), (1, 1, 1)), "zero vector"),
    (lambda: sc.Image(0, 5), "1..16384"),
    (lambda: sc.Image(2.5, 5), "integer"),
    (lambda: sc.Scene(sc.Image(4, 4), CAMERA, max_depth=65), "max_depth"),
    (lambda: scene_of(sc.Sphere((0, 0, 0), 1, "nope")), "undefined material"),
    (lambda: scene_of(sc.Sphere((0, 0, 0), 1, "c"),
                      materials=(sc.Diffuse("c", (1, 1, 1), None, (0, 0, 0), 1.0),)),
     "checker"),
    (lambda: scene_of(sc.Sphere((0, 0, 0), 1, "m", name="m")), "duplicate name 'm'"),
    (lambda: scene_of(sc.Sphere((0, 0, 0), 1, "m", name="camera")), "reserved"),
])
def test_hand_built_models_are_validated_with_the_parsers_rules(make, words):
    with pytest.raises(SceneError, match=words) as info:
        make()
    assert "\n" not in str(info.value)


def test_models_normalise_their_values():
    s = sc.Sphere([0, 1, 2], 1, "m")
    assert s.center == (0.0, 1.0, 2.0) and type(s.radius) is float
    assert sc.Plane((0, 0, 0), (0, 0, -7), "m").normal == (0.0, 0.0, -1.0)
    assert sc.Diffuse("d", (1, 1, 1), kd2=(0, 0, 0), check_size=2).checker == \
        sc.Checker((0.0, 0.0, 0.0), 2.0)


def test_default_names_count_per_kind_in_order():
    scene = scene_of(sc.Sphere((0, 0, 0), 1, "m"), sc.Plane((0, 0, 0), (0, 1, 0), "m"),
                     sc.Sphere((2, 0, 0), 1, "m", name="ball"), sc.Sphere((4, 0, 0), 1, "m"),
                     lights=(sc.PointLight((0, 1, 0), (1, 1, 1)),
                             sc.DirectionalLight((0, -1, 0), (1, 1, 1))))
    assert [o.name for o in scene.objects] == ["sphere0", "plane0", "ball", "sphere2"]
    assert [x.name for x in scene.lights] == ["light0", "light1"]
    assert scene.owner("ball").center == (2.0, 0.0, 0.0)


def test_names_share_one_namespace_in_the_parser_at_the_later_statement():
    err = _error(HEAD + "material sphere0 diffuse kd 1 1 1\n"
                        "sphere center 0 0 0 radius 1 material sphere0\n")
    assert (err.line, err.column) == (4, 1) and "duplicate name 'sphere0'" in err.reason
    err = _error(HEAD + "material m diffuse kd 1 1 1\n"
                        "light point position 0 1 0 intensity 1 1 1 name m\n")
    assert (err.line, err.column) == (4, 49) and "the material at line 3" in err.reason
    err = _error(HEAD + "light point position 0 1 0 intensity 1 1 1 name camera\n")
    assert "reserved" in err.reason
    err = _error(HEAD + "light point position 0 1 0 intensity 1 1 1 name 9lives\n")
    assert "not a valid name" in err.reason


def test_names_round_trip_through_dump():
    text = HEAD + ("material m diffuse kd 1 1 1\n"
                   "sphere center 0 0 0 radius 1 material m name ball\n"
                   "sphere center 1 0 0 radius 1 material m\n"
                   "light directional direction 0 -1 0 intensity 1 1 1 name sun\n")
    scene = rtfit.parse_cfg(text)
    dumped = rtfit.cfg.dump_cfg(scene)
    assert "name ball" in dumped and "name sun" in dumped and "name sphere1" not in dumped
    assert rtfit.parse_cfg(dumped) == scene


def test_parameters_list_every_fittable_attribute_by_its_spec_name():
    scene = rtfit.load_cfg("scenes/refract.cfg")
    params = scene.parameters()
    for name in ("glass.eta", "floor.kd", "floor.kd2", "floor.check_size", "mirror.kr",
                 "light0.position", "light1.intensity", "sphere0.center", "sphere0.radius",
                 "plane0.point", "plane0.normal", "camera.eye", "camera.lookat", "camera.fovy",
                 "background", "ambient"):
        assert name in params, name
    assert "red.ka" not in params  # a ka that follows kd is not a coefficient of its own
    assert params["glass.eta"].bounds == sc.Bounds(1.0)
    assert params["camera.fovy"].bounds == sc.Bounds(0.0, 180.0)
    assert params["sphere0.center"].kind.selectors == ("x", "y", "z")
    moved = scene.with_values({"sphere0.radius": 1.3, "glass.eta": 1.6, "ambient": (0, 0, 0)})
    assert moved.owner("sphere0").radius == 1.3 and moved.material("glass").eta == 1.6
    assert moved.ambient == (0.0, 0.0, 0.0) and moved.owner("sphere1") == scene.owner("sphere1")
    with pytest.raises(SceneError, match="must be > 0"):
        scene.with_values({"sphere0.radius": -1})
    with pytest.raises(KeyError):
        scene.with_values({"nothing.radius": 1})


def _error(text: str) -> CfgError:
    with pytest.raises(CfgError) as info:
        rtfit.parse_cfg(text, "t.cfg")
    return info.value


# ------------------------------------------------------------------- fuzzing the constructors

anything = st.one_of(st.floats(), st.integers(-10**12, 10**12), st.booleans(), st.none(),
                     st.text(max_size=3), st.tuples(st.floats(), st.floats()),
                     st.tuples(st.floats(), st.floats(), st.floats()))
CLASSES = [sc.Sphere, sc.Plane, sc.Quad, sc.Triangle, sc.PointLight, sc.DirectionalLight,
           sc.Camera]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(CLASSES), st.lists(anything, min_size=4, max_size=4))
def test_constructors_accept_valid_values_or_raise_scene_error(cls, values):
    fields = list(sc.schema(cls))
    kwargs = dict(zip(fields, values, strict=False))
    if "material" in kwargs:
        kwargs["material"] = "m"
    try:
        item = cls(**kwargs)
    except SceneError as exc:
        assert "\n" not in str(exc)
        return
    except TypeError:  # a missing required argument: Python's own error
        return
    for key, spec in sc.schema(cls).items():
        value = getattr(item, key)
        if spec.kind.numeric and value is not None:
            numbers = (value,) if spec.kind.arity == 1 else value
            assert all(type(x) is float and math.isfinite(x) for x in numbers)
