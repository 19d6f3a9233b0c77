"""Property tests of the .cfg parser: it returns a Scene or raises CfgError, and
``dump_cfg`` output parses back to an equal scene."""

from __future__ import annotations

import math
import re

from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from rtfit.cfg import STATEMENTS, dump_cfg, parse_cfg
from rtfit.errors import CfgError
from rtfit.scene import MATERIAL_TYPES, RESERVED_NAMES, Scene

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

HEAD = "image 64 48\ncamera eye 0 1 5 lookat 0 1 0 up 0 1 0 fovy 45\n"

WORDS = [
    *STATEMENTS, *MATERIAL_TYPES, "point", "directional", "none", "inverse_square",
    "eye", "lookat", "up", "fovy", "position", "direction", "intensity", "falloff",
    "kd", "ka", "ks", "shininess", "kd2", "check_size", "kr", "eta", "radiance", "radiance2",
    "center", "radius", "material", "normal", "corner", "edge1", "edge2", "v0", "v1", "v2",
    "m", "glass", "floor", "Sphere", "kdd", "#", "# comment",
]
NUMBERS = ["0", "1", "-1", "0.5", "2.5e-3", "640", "480", "640.5", "1e400", "-1e400", "nan",
           "inf", "-inf", "180", "16385", "65", "1e-320", "+3", ".5", "5.", "1,2", "1e", "--1"]


def check(text: str | bytes) -> None:
    """Parsing ``text`` gives a Scene or a well-formed CfgError, nothing else."""
    try:
        scene = parse_cfg(text, "fuzz.cfg")
    except CfgError as err:
        assert err.line >= 1 and err.column >= 1
        assert str(err).startswith(f"fuzz.cfg:{err.line}:{err.column}: ")
        assert "\n" not in str(err)
        return
    assert isinstance(scene, Scene)
    assert parse_cfg(dump_cfg(scene)) == scene


@FUZZ
@given(st.text())
def test_arbitrary_text(text: str):
    check(text)
    check(HEAD + text)


@FUZZ
@given(st.binary())
def test_arbitrary_bytes(data: bytes):
    check(data)
    check(HEAD.encode() + data)


token = st.one_of(st.sampled_from(WORDS), st.sampled_from(NUMBERS),
                  st.floats(allow_nan=True, allow_infinity=True).map(repr),
                  st.text(alphabet="az09_-.#\t \x00é", max_size=4))
soup_line = st.lists(token, max_size=14).flatmap(
    lambda toks: st.sampled_from([" ", "\t", "  "]).map(lambda sep: sep.join(toks)))


@FUZZ
@given(st.lists(soup_line, max_size=12), st.booleans(), st.sampled_from(["\n", "\r\n"]))
def test_token_soup(lines: list[str], with_head: bool, newline: str):
    text = newline.join(lines)
    check(HEAD + text if with_head else text)


# --------------------------------------------------------------------------- valid scenes

# every value inside rtfit's representable range (rtfit.scene: |x| <= 1e9, positive >= 1e-9)
finite = st.floats(min_value=-1e9, max_value=1e9, allow_nan=False, width=64)
moderate = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
coord = st.one_of(moderate, finite)
nonneg = st.floats(min_value=0, max_value=1e9, allow_nan=False)
positive = st.floats(min_value=1e-9, max_value=1e9, allow_nan=False)
# material names that cannot collide with the default names of lights and objects
name = st.from_regex(r"[A-Za-z_][A-Za-z0-9_-]{0,8}", fullmatch=True).filter(
    lambda n: n not in RESERVED_NAMES
    and not re.fullmatch(r"(light|sphere|plane|quad|triangle)[0-9]+", n))


def fmt(x: float) -> str:
    return repr(float(x))


def vec(strategy=coord):
    return st.tuples(strategy, strategy, strategy).map(lambda v: " ".join(fmt(c) for c in v))


@st.composite
def statement_lines(draw, names: list[str]) -> str:
    m = draw(st.sampled_from(names))
    kind = draw(st.sampled_from(["point", "directional", "sphere", "plane", "quad", "triangle"]))
    if kind == "point":
        falloff = draw(st.sampled_from(["", " falloff none", " falloff inverse_square"]))
        return f"light point position {draw(vec())} intensity {draw(vec(nonneg))}{falloff}"
    if kind == "directional":
        return f"light directional direction {draw(vec())} intensity {draw(vec(nonneg))}"
    if kind == "sphere":
        return f"sphere center {draw(vec())} radius {fmt(draw(positive))} material {m}"
    if kind == "plane":
        return f"plane point {draw(vec())} normal {draw(vec())} material {m}"
    if kind == "quad":
        return f"quad corner {draw(vec())} edge1 {draw(vec())} edge2 {draw(vec())} material {m}"
    return f"triangle v0 {draw(vec())} v1 {draw(vec())} v2 {draw(vec())} material {m}"


@st.composite
def material_line(draw, m: str, checker: bool) -> str:
    mtype = draw(st.sampled_from(MATERIAL_TYPES))
    rgb = vec(nonneg)
    ka = draw(st.sampled_from(["", f" ka {draw(rgb)}"]))
    if mtype == "diffuse":
        extra = f" kd2 {draw(rgb)} check_size {fmt(draw(positive))}" if checker else ""
        return f"material {m} diffuse kd {draw(rgb)}{ka}{extra}"
    if mtype == "blinn_phong":
        extra = f" kd2 {draw(rgb)} check_size {fmt(draw(positive))}" if checker else ""
        return (f"material {m} blinn_phong kd {draw(rgb)} ks {draw(rgb)} "
                f"shininess {fmt(draw(positive))}{ka}{extra}")
    if mtype == "perfect_specular":
        return f"material {m} perfect_specular kr {draw(rgb)}"
    if mtype == "specular_refraction":
        return f"material {m} specular_refraction eta {fmt(draw(positive))}"
    extra = f" radiance2 {draw(rgb)} check_size {fmt(draw(positive))}" if checker else ""
    return f"material {m} emissive radiance {draw(rgb)}{extra}"


@st.composite
def scene_text(draw) -> str:
    lines = [
        f"image {draw(st.integers(1, 16384))} {draw(st.integers(1, 16384))}",
        f"camera eye {draw(vec())} lookat {draw(vec())} up {draw(vec())} "
        f"fovy {fmt(draw(st.floats(1e-6, 180 - 1e-6)))}",
    ]
    if draw(st.booleans()):
        lines.append(f"background {draw(vec(nonneg))}")
    if draw(st.booleans()):
        lines.append(f"ambient {draw(vec(nonneg))}")
    if draw(st.booleans()):
        lines.append(f"max_depth {draw(st.integers(0, 64))}")
    names = draw(st.lists(name, min_size=1, max_size=4, unique=True))
    lines += [draw(material_line(m, checker=False)) for m in names]
    lines += draw(st.lists(statement_lines(names), max_size=6))
    if draw(st.booleans()):  # a checker material, used by planes and quads only
        lines.append(draw(material_line("checker_0", checker=True)))
        lines.append(f"plane point {draw(vec())} normal {draw(vec())} material checker_0")
        lines.append(f"quad corner {draw(vec())} edge1 {draw(vec())} edge2 {draw(vec())} "
                     "material checker_0")
    draw(st.randoms()).shuffle(lines)
    return "\n".join(lines)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scene_text())
def test_dump_of_a_random_valid_scene_parses_back_equal(text: str):
    try:
        scene = parse_cfg(text)
    except CfgError as err:
        # only degenerate geometry may reject a generated scene
        degenerate = ("zero", "parallel", "overflow", "equals")
        assert any(w in err.reason for w in degenerate), f"rejected: {err}\n{text}"
        assume(False)
        return
    dumped = dump_cfg(scene)
    again = parse_cfg(dumped)
    assert again == scene
    assert dump_cfg(again) == dumped
    for obj in scene.objects:
        if obj.kind == "plane":
            # normalised in float64: a few ulp (2.2e-16 each)
            assert math.isclose(math.hypot(*obj.normal), 1.0, rel_tol=1e-15)
