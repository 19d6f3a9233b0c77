"""Tests of the .cfg parser and writer (rtfit.cfg; the format of scenes/README.md §1)."""

from __future__ import annotations

import dataclasses
import doctest
import pathlib
import subprocess
import sys

import pytest
from helpers import expectation

import rtfit
import rtfit.cfg
from rtfit.cfg import dump_cfg, load_cfg, parse_cfg
from rtfit.errors import CfgError, RtfitError
from rtfit.scene import (
    BlinnPhong,
    Camera,
    Checker,
    Diffuse,
    DirectionalLight,
    Emissive,
    Image,
    PerfectSpecular,
    Plane,
    PointLight,
    Quad,
    Scene,
    SpecularRefraction,
    Sphere,
    Triangle,
)

ROOT = pathlib.Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"
SCENES = sorted((ROOT / "scenes").glob("*.cfg"))
BAD = sorted(DATA.glob("bad_*.cfg"))
GOOD = [DATA / "minimal.cfg", DATA / "every_statement.cfg", *SCENES]

HEAD = "image 64 48\ncamera eye 0 1 5 lookat 0 1 0 up 0 1 0 fovy 45\n"


def error_of(text: str | bytes, filename: str | None = "t.cfg") -> CfgError:
    with pytest.raises(CfgError) as info:
        parse_cfg(text, filename)
    return info.value


# --------------------------------------------------------------------------- valid input


def test_minimal_scene_takes_every_default():
    scene = load_cfg(DATA / "minimal.cfg")
    assert scene == Scene(
        image=Image(8, 6),
        camera=Camera(eye=(0.0, 0.0, 4.0), lookat=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fovy=60.0),
        background=(0.0, 0.0, 0.0),
        ambient=(0.0, 0.0, 0.0),
        max_depth=5,
        lights=(),
        materials=(),
        objects=(),
    )
    assert scene.filename == str(DATA / "minimal.cfg")


def test_every_statement_and_attribute():
    scene = load_cfg(DATA / "every_statement.cfg")
    expected = Scene(
        image=Image(32, 24),
        camera=Camera(eye=(1.0, 2.0, 8.0), lookat=(0.5, 1.0, -1.0), up=(0.0, 2.0, 0.0),
                      fovy=35.5),
        background=(0.25, 0.5, 0.75),
        ambient=(0.05, 0.06, 0.07),
        max_depth=7,
        lights=(
            PointLight((1.0, 9.0, 2.0), (0.5, 0.6, 0.7), "none"),
            PointLight((-3.0, 4.0, 5.0), (2.0, 2.0, 2.0), "inverse_square"),
            PointLight((0.0, 1.0, 0.0), (1.0, 1.0, 1.0), "none"),
            DirectionalLight((0.0, -0.6, 0.8), (0.3, 0.3, 0.3)),  # 0 -3 4 normalised
        ),
        materials=(
            Diffuse("floor", kd=(0.8, 0.8, 0.8), ka=None, kd2=(0.1, 0.1, 0.1), check_size=0.5),
            Diffuse("matte", kd=(0.6, 0.3, 0.1), ka=(0.2, 0.2, 0.2)),
            BlinnPhong("shiny", kd=(0.1, 0.2, 0.9), ks=(0.5, 0.5, 0.5), shininess=32.0),
            BlinnPhong("tiles", kd=(1.0, 1.0, 1.0), ks=(0.2, 0.2, 0.2), shininess=8.0,
                       ka=(0.0, 0.0, 0.0), kd2=(0.0, 0.0, 0.0), check_size=2.0),
            PerfectSpecular("chrome", kr=(0.9, 0.8, 0.7)),
            SpecularRefraction("glass", eta=1.5),
            Emissive("lamp", radiance=(4.0, 4.0, 4.0)),
            Emissive("sign", radiance=(1.0, 1.0, 0.0), radiance2=(0.0, 0.0, 1.0),
                     check_size=0.25),
            Diffuse("unused-material_2", kd=(0.0, 0.0, 0.0)),
        ),
        objects=(
            Sphere((0.0, 1.0, 0.0), 1.0, "chrome"),
            Plane((0.0, 0.0, 0.0), (0.0, 1.0, 0.0), "floor"),  # 0 2 0 normalised
            Plane((0.0, 0.0, -5.0), (0.6, 0.0, 0.8), "tiles"),  # 3 0 4 normalised
            Quad((-1.0, 0.0, -2.0), (2.0, 0.0, 0.0), (0.0, 1.5, 0.0), "sign"),
            Quad((2.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0), "lamp"),
            Triangle((-2.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (-1.5, 1.0, 0.0), "matte"),
            Sphere((2.0, 0.5, 1.0), 0.5, "glass"),
            Sphere((-2.0, 0.25, 2.0), 0.25, "shiny"),
        ),
    )
    assert scene == expected
    # camera 'up' is kept as written (only plane normals and light directions are normalised)
    assert scene.camera.up == (0.0, 2.0, 0.0)
    assert scene.material("floor").ka is None
    assert scene.material_types == {"perfect_specular", "diffuse", "blinn_phong",
                                    "emissive", "specular_refraction"}


def test_value_types_are_int_and_float_tuples():
    scene = load_cfg(DATA / "every_statement.cfg")
    assert type(scene.image.width) is int and type(scene.max_depth) is int
    vectors = [scene.camera.eye, scene.background, scene.lights[0].position,
               scene.materials[0].kd, scene.objects[1].normal]
    for v in vectors:
        assert type(v) is tuple and len(v) == 3 and all(type(c) is float for c in v)
    assert type(scene.camera.fovy) is float and type(scene.objects[0].radius) is float


def test_numbers_in_every_decimal_form():
    scene = parse_cfg(HEAD + "background 1 +0.5 .25\nambient 2.5e-3 1E+1 0.\n")
    assert scene.background == (1.0, 0.5, 0.25)
    assert scene.ambient == (0.0025, 10.0, 0.0)


def test_unit_vectors_are_kept_as_written_and_others_normalised():
    text = HEAD + ("material m diffuse kd 1 1 1\n"
                   "plane point 0 0 0 normal 0.6 0.8 0 material m\n"
                   "plane point 0 0 0 normal 0 0 -7 material m\n"
                   "plane point 0 0 0 normal 1e-300 0 0 material m\n"
                   "light directional direction 1e300 1e300 0 intensity 1 1 1\n")
    scene = parse_cfg(text)
    assert [o.normal for o in scene.objects] == [(0.6, 0.8, 0.0), (0.0, 0.0, -1.0),
                                                 (1.0, 0.0, 0.0)]
    d = scene.lights[0].direction
    assert d[0] == pytest.approx(2**-0.5) and d[1] == pytest.approx(2**-0.5) and d[2] == 0


def test_comments_blank_lines_tabs_crlf_and_bom():
    plain = HEAD + "material m diffuse kd 1 1 1\nsphere center 0 1 0 radius 1 material m\n"
    noisy = ("\ufeff# header comment\r\n\r\n\t image\t64 48 # size\r\n"
             "camera eye 0 1 5 lookat 0 1 0 up 0 1 0 fovy 45#no space before the comment\r\n"
             "   \t  \r\n"
             "material m diffuse kd 1 1 1\n"
             "sphere center 0 1 0 radius 1 material m#x")
    assert parse_cfg(noisy) == parse_cfg(plain)
    assert parse_cfg(noisy.encode("utf-8")) == parse_cfg(plain)


def test_bytes_and_str_give_the_same_scene():
    text = (DATA / "every_statement.cfg").read_text(encoding="utf-8")
    assert parse_cfg(text) == parse_cfg(text.encode()) == load_cfg(DATA / "every_statement.cfg")


def test_materials_may_follow_the_objects_and_keep_file_order():
    scene = parse_cfg(HEAD + "sphere center 0 0 0 radius 1 material z\n"
                             "material z perfect_specular kr 1 1 1\n"
                             "material a specular_refraction eta 1.33\n")
    assert [m.name for m in scene.materials] == ["z", "a"]
    assert scene.material_of(scene.objects[0]) == PerfectSpecular("z", (1.0, 1.0, 1.0))


def test_filename_is_stored_but_not_compared():
    a = parse_cfg(HEAD, "a.cfg")
    b = parse_cfg(HEAD)
    assert a.filename == "a.cfg" and b.filename is None and a == b


def test_edge_of_every_range_is_accepted():
    scene = parse_cfg("image 1 16384\ncamera eye 0 0 1 lookat 0 0 0 up 0 1 0 fovy 179.9\n"
                      "max_depth 64\nbackground 0 0 0\n"
                      "material g specular_refraction eta 1e-9\n")
    assert (scene.image.width, scene.image.height, scene.max_depth) == (1, 16384, 64)
    assert parse_cfg(HEAD + "max_depth 0").max_depth == 0
    assert parse_cfg("image 4 4\ncamera eye 0 0 1 lookat 0 0 0 up 0 1 0 fovy 0.001").camera.fovy \
        == 0.001


def test_checker_on_plane_and_quad_is_accepted():
    scene = parse_cfg(HEAD + "material c diffuse kd 1 1 1 kd2 0 0 0 check_size 1\n"
                             "plane point 0 0 0 normal 0 1 0 material c\n"
                             "quad corner 0 0 0 edge1 1 0 0 edge2 0 1 0 material c\n")
    assert len(scene.objects) == 2


def test_top_level_names_are_the_parser():
    assert rtfit.parse_cfg is parse_cfg and rtfit.load_cfg is load_cfg
    assert rtfit.dump_cfg is dump_cfg


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize("path", BAD, ids=lambda p: p.stem)
def test_malformed_file(path: pathlib.Path):
    line, column, substring = expectation(path)
    with pytest.raises(CfgError) as info:
        load_cfg(path)
    err = info.value
    assert (err.line, err.column) == (line, column), str(err)
    assert substring in err.reason
    assert str(err) == f"{path}:{line}:{column}: {err.reason}"
    assert "\n" not in str(err)
    # the same text as a string, with another file name
    if path.name.startswith("bad_utf8"):
        return
    err2 = error_of(path.read_text(encoding="utf-8"), None)
    assert (err2.filename, err2.line, err2.column, err2.reason) == ("<string>", line, column,
                                                                    err.reason)


def test_malformed_files_cover_every_error_class():
    names = {p.stem.removeprefix("bad_") for p in BAD}
    classes = {
        "unknown_statement", "unknown_type", "unknown_light_type", "unknown_attribute",
        "missing_attribute", "repeated_attribute", "repeated_header", "too_few_eol",
        "too_few_token", "too_many", "not_a_number", "nan", "inf", "overflow", "negative_rgb",
        "fovy_range", "image_float", "image_range", "depth_range", "undefined_material",
        "duplicate_material", "zero_normal", "zero_edge", "parallel_edges", "zero_area",
        "zero_direction", "up_parallel", "eye_lookat", "checker_sphere", "checker_triangle",
        "utf8", "missing_image", "missing_camera",
    }
    assert classes <= names


def test_error_is_a_value_error_with_position_fields():
    err = error_of(HEAD + "spehre", "x.cfg")
    assert isinstance(err, RtfitError) and isinstance(err, ValueError)
    assert (err.filename, err.line, err.column) == ("x.cfg", 3, 1)
    assert err.reason == "unknown statement 'spehre' (did you mean 'sphere'?)"


def test_unknown_statement_without_a_near_miss_lists_the_statements():
    err = error_of(HEAD + "teapot 1 2 3")
    assert "unknown statement 'teapot'" in err.reason and "'triangle'" in err.reason


@pytest.mark.parametrize(("line", "column", "hint"), [
    ("material m diffuse kd 1 1 1 kdd 0 0 0", 29, "did you mean 'kd'?"),
    ("material m blinn_phong kd 1 1 1 ks 1 1 1 shinyness 5", 42, "did you mean 'shininess'?"),
    ("material m emissive radiance 1 1 1 radiance_2 0 0 0", 36, "did you mean 'radiance2'?"),
    ("material m perfect_specular Kr 1 1 1", 29, "did you mean 'kr'?"),
    ("material m specular_refraction ior 1.5", 32, "expected 'eta'"),
    ("light point position 0 1 0 intensity 1 1 1 fallof none", 44, "did you mean 'falloff'?"),
    ("light directional dir 0 -1 0 intensity 1 1 1", 19, "did you mean 'direction'?"),
    ("quad corner 0 0 0 edge_1 1 0 0", 19, "did you mean 'edge1'?"),
    ("triangle v0 0 0 0 v3 1 0 0", 19, "expected 'v0', 'v1', 'v2', 'material' or 'name'"),
    ("light point pos 0 1 0 intensity 1 1 1", 13, "did you mean 'position'?"),
    ("plane point 0 0 0 norm 0 1 0", 19, "did you mean 'normal'?"),
])
def test_misspelt_attribute_suggestion(line: str, column: int, hint: str):
    err = error_of(HEAD + line)
    assert (err.line, err.column) == (3, column)
    assert f"'{line[column - 1:].split()[0]}'" in err.reason
    assert hint in err.reason


@pytest.mark.parametrize(("word", "hint"), [
    ("materail", "material"), ("ligth", "light"), ("max-depth", "max_depth"),
    ("backgroud", "background"), ("IMAGE", "image"), ("trinagle", "triangle"),
])
def test_misspelt_statement_suggestion(word: str, hint: str):
    err = error_of(HEAD + word + " 1")
    assert (err.line, err.column) == (3, 1)
    assert f"'{word}'" in err.reason and f"did you mean '{hint}'?" in err.reason


def test_misspelt_material_and_light_type_suggestion():
    assert "did you mean 'blinn_phong'?" in error_of(HEAD + "material m blinn-phong").reason
    assert "did you mean 'specular_refraction'?" in error_of(
        HEAD + "material m specular_refractoin eta 1").reason
    err = error_of(HEAD + "light directionnal direction 0 -1 0 intensity 1 1 1")
    assert (err.column, "did you mean 'directional'?" in err.reason) == (7, True)


def test_undefined_material_without_a_near_miss():
    err = error_of(HEAD + "material glass specular_refraction eta 1.5\n"
                          "sphere center 0 0 0 radius 1 material wood\n")
    assert (err.line, err.column) == (4, 39)
    assert err.reason == "undefined material 'wood'"


def test_too_few_values_reported_at_the_next_attribute():
    err = error_of(HEAD + "sphere center 0 1 radius 1 material m")
    assert (err.line, err.column) == (3, 19)
    assert err.reason == "'center' needs 3 numbers, got 2 before 'radius'"


def test_too_few_values_reported_at_end_of_line_before_a_comment():
    err = error_of(HEAD + "ambient 0.1 0.2   # two only")
    assert (err.line, err.column) == (3, 16)
    assert "'ambient' needs 3 numbers >= 0, got 2 before the end of the line" == err.reason


def test_missing_statement_reported_after_the_last_line():
    assert (error_of("").line, error_of("").column) == (1, 1)
    err = error_of("image 4 4")  # no final newline: still one line
    assert (err.line, err.column, err.reason) == (2, 1, "missing required statement 'camera'")
    err = error_of("image 4 4\n\n\n")
    assert (err.line, err.column) == (4, 1)
    err = error_of("# only a comment\n")
    assert (err.line, err.column, err.reason) == (2, 1, "missing required statement 'image'")


def test_invalid_utf8_position_counts_characters_not_bytes():
    data = "image 64 48\n# ünïcödé ".encode() + b"\xc3\x28"
    err = error_of(data)
    assert (err.line, err.column) == (2, 11)
    assert "invalid UTF-8" in err.reason and "0xc3" in err.reason
    # with a byte-order mark, column 1 is the first character after it
    err = error_of(b"\xef\xbb\xbfab\xff")
    assert (err.line, err.column) == (1, 3)


def test_quoted_token_is_shortened_and_escaped():
    err = error_of(HEAD + "x" * 500)
    assert "'" + "x" * 37 + "...'" in err.reason and len(str(err)) < 250
    err = error_of(HEAD + "sphere\x0b center")
    assert "'sphere\\x0b'" in err.reason and "\x0b" not in str(err)


def test_checker_error_names_the_objects_material_token():
    err = error_of(HEAD + "sphere center 0 0 0 radius 1 material tiles\n"
                          "plane point 0 0 0 normal 0 1 0 material tiles\n"
                          "material tiles blinn_phong kd 1 1 1 ks 0 0 0 shininess 1 "
                          "kd2 0 0 0 check_size 2\n")
    assert (err.line, err.column) == (3, 39)
    assert "'tiles' has a checker" in err.reason and "not on a sphere" in err.reason


def test_checker_attributes_must_come_in_pairs():
    assert "'kd2' needs 'check_size'" in error_of(
        HEAD + "material m blinn_phong kd 1 1 1 ks 1 1 1 shininess 2 kd2 0 0 0").reason
    err = error_of(HEAD + "material m diffuse kd 1 1 1 check_size 1")
    assert (err.column, err.reason) == (29, "'check_size' needs 'kd2' (a checker takes both)")


def test_checker_attributes_on_a_type_without_checkers():
    err = error_of(HEAD + "material m perfect_specular kr 1 1 1 check_size 1")
    assert err.column == 38 and "unknown attribute 'check_size'" in err.reason


def test_nearly_parallel_is_degenerate_but_slightly_tilted_is_fine():
    tilted = "camera eye 0 5 0 lookat 0 0 0 up 0 1 1e-3 fovy 45"
    assert parse_cfg("image 4 4\n" + tilted).camera.up == (0.0, 1.0, 1e-3)
    err = error_of("image 4 4\ncamera eye 0 5 0 lookat 0 0 0 up 0 1 1e-12 fovy 45")
    assert "parallel" in err.reason and err.column == 31
    err = error_of("image 4 4\ncamera eye 0 5 0 lookat 0 0 0 up 0 0 0 fovy 45")
    assert "'up' is the zero vector" in err.reason


@pytest.mark.parametrize(("text", "column"), [
    ("camera eye -1e308 0 0 lookat 1e308 0 0 up 0 1 0 fovy 45", 12),
    ("camera eye 0 0 1e39 lookat 0 0 0 up 0 1 0 fovy 45", 16),
    ("sphere center 0 0 0 radius 1e-30 material m", 28),
    ("sphere center 0 0 0 radius 1e30 material m", 28),
    ("sphere center 0 0 0 radius 1e20 material m", 28),
    ("triangle v0 -1e308 0 0 v1 1e308 0 0 v2 0 1 0 material m", 13),
    ("material g specular_refraction eta 1e10", 36),
    ("camera eye 0 0 1 lookat 0 0 0 up 0 1 0 fovy 1e-7", 45),
])
def test_values_outside_the_representable_range_are_errors_at_their_token(text, column):
    head = "image 4 4\n" if text.startswith("camera") else HEAD + "material m diffuse kd 1 1 1\n"
    err = error_of(head + text)
    assert "representable range" in err.reason
    assert (err.line, err.column) == (head.count("\n") + 1, column)


def test_huge_integer_is_out_of_range_not_a_crash():
    err = error_of("image " + "9" * 5000 + " 4")
    assert (err.column, "out of range" in err.reason) == (7, True)


def test_first_error_in_file_order_wins():
    err = error_of(HEAD + "sphere center 0 0 0 radius -1 material m\nspehre\n")
    assert err.line == 3


@pytest.mark.timeout(20)
def test_large_and_pathological_inputs_finish():
    many = HEAD + "material m diffuse kd 1 1 1\n" + \
        "sphere center 0 0 0 radius 1 material m\n" * 20000
    assert len(parse_cfg(many).objects) == 20000
    assert error_of(HEAD + "a" * 2_000_000).line == 3
    assert error_of(HEAD + "sphere " + "center " * 100_000).line == 3
    assert error_of(b"image 4 4\n" + b"\x80" * 1_000_000).column == 1


def test_load_cfg_reports_an_unreadable_file_in_one_line(tmp_path: pathlib.Path):
    with pytest.raises(CfgError) as info:
        load_cfg(tmp_path / "missing.cfg")
    assert (info.value.line, info.value.column) == (1, 1)
    assert str(info.value).startswith(f"{tmp_path / 'missing.cfg'}:1:1: cannot read the file")
    with pytest.raises(CfgError, match="cannot read the file"):
        load_cfg(tmp_path)  # a directory


def test_not_text_is_a_type_error():
    with pytest.raises(TypeError):
        parse_cfg(42)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- dump / round trip


@pytest.mark.parametrize("path", GOOD, ids=lambda p: p.name)
def test_dump_parses_back_equal(path: pathlib.Path):
    scene = load_cfg(path)
    text = dump_cfg(scene)
    again = parse_cfg(text)
    assert again == scene
    assert dump_cfg(again) == text  # canonical: a fixed point


def test_dump_writes_floats_exactly():
    scene = parse_cfg(HEAD + "material m specular_refraction eta 1.0000000000000002\n"
                             "ambient 0.30000000000000004 1e-300 123456789.125\n")
    text = dump_cfg(scene)
    assert "eta 1.0000000000000002" in text and "ambient 0.30000000000000004 1e-300" in text
    assert parse_cfg(text).material("m").eta == 1.0000000000000002


def test_dump_keeps_optional_attributes_absent():
    scene = parse_cfg(HEAD + "material a diffuse kd 1 1 1\n"
                             "material b diffuse kd 1 1 1 ka 0 0 0\n"
                             "light point position 0 1 0 intensity 1 1 1\n")
    text = dump_cfg(scene)
    assert "material a diffuse kd 1.0 1.0 1.0\n" in text
    assert "material b diffuse kd 1.0 1.0 1.0 ka 0.0 0.0 0.0\n" in text
    assert parse_cfg(text).material("a").ka is None


def test_dump_of_a_hand_built_scene():
    scene = Scene(
        image=Image(10, 20),
        camera=Camera((0, 0, 1), (0, 0, 0), (0, 1, 0), 50),
        max_depth=3,
        lights=(PointLight((1, 2, 3), (1, 1, 1), "inverse_square"),),
        materials=(Emissive("e", (1, 2, 3), (0, 0, 0), 0.5),),
        objects=(Quad((0, 0, 0), (1, 0, 0), (0, 1, 0), "e"),),
    )
    back = parse_cfg(dump_cfg(scene))
    assert back == scene  # ints written as floats compare equal
    assert back.lights[0].falloff == "inverse_square"


# --------------------------------------------------------------------------- model


def test_scene_model_is_immutable():
    scene = load_cfg(DATA / "every_statement.cfg")
    with pytest.raises(dataclasses.FrozenInstanceError):
        scene.max_depth = 2  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        scene.camera.fovy = 10  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        scene.materials[0].kd = (0, 0, 0)  # type: ignore[misc]
    with pytest.raises(TypeError):
        scene.objects[0].center[0] = 5  # type: ignore[index]
    assert isinstance(scene.lights, tuple) and isinstance(scene.objects, tuple)
    assert hash(scene.objects) == hash(load_cfg(DATA / "every_statement.cfg").objects)


def test_docstring_examples():
    result = doctest.testmod(rtfit.cfg, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 5 and result.failed == 0


def test_parser_imports_neither_mitsuba_nor_jax():
    code = ("import sys, rtfit.cfg, rtfit.commands.check\n"
            "rtfit.cfg.load_cfg(sys.argv[1])\n"
            "heavy = [m for m in sys.modules if m.split('.')[0] in "
            "('mitsuba', 'drjit', 'jax', 'jaxlib', 'numpy')]\n"
            "assert not heavy, heavy\n")
    subprocess.run([sys.executable, "-c", code, str(SCENES[0])], check=True)


def test_user_guide_example_parses():
    guide = (ROOT / "scenes" / "README.md").read_text(encoding="utf-8")
    example = guide.split("### 1.6 A complete example", 1)[1].split("```", 2)[1]
    scene = parse_cfg(example, "example.cfg")
    assert (scene.image.width, scene.image.height, scene.max_depth) == (320, 240, 5)
    assert [o.kind for o in scene.objects] == ["plane", "sphere"]
    assert scene.material("floor").checker == Checker((0.1, 0.1, 0.1), 1.0)


def test_user_guide_has_a_parsing_example_for_every_statement():
    guide = (ROOT / "scenes" / "README.md").read_text(encoding="utf-8")
    blocks = guide.split("```")[1::2]
    kinds = ("light", "material", "sphere", "plane", "quad", "triangle")
    examples = [b.strip() for b in blocks
                if b.strip() and all(line.split()[0] in kinds
                                     for line in b.strip().splitlines())]
    scene = parse_cfg(HEAD + "\n".join(examples) + "\n", "guide.cfg")
    assert {s.split()[0] for e in examples for s in e.splitlines()} == set(kinds)
    assert [x.name for x in scene.lights] == ["light0", "bulb", "sun"]
    assert [o.name for o in scene.objects] == ["sphere0", "ball", "plane0", "quad0", "triangle0"]
    assert {m.type for m in scene.materials} == set(rtfit.scene.MATERIAL_TYPES)
    for name in ("sun.direction", "ball.radius", "floor.check_size", "camera.fovy"):
        assert name in scene.parameters()
