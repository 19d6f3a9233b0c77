"""Parser and writer of the ``.cfg`` scene format, version 1 (SPEC section 1).

The parser turns text into the immutable model of :mod:`rtfit.scene`; it never
imports Mitsuba or JAX and runs in time linear in the size of its input.
Every error is a :class:`~rtfit.errors.CfgError` whose message reads
``FILE:LINE:COLUMN: reason`` and quotes the offending token; columns are
1-based and count characters (a tab counts as one).

Where the format leaves a choice, this parser decides as follows:

* A checker material (``kd2``/``radiance2`` with ``check_size``) used by a
  sphere or a triangle is reported at the material name after that object's
  ``material`` keyword.
* A missing required attribute is reported at the statement keyword (for a
  material, at its TYPE; for a light, at its type); too few values at the
  token that follows them, or just past the last token when the line ends;
  too many values at the first extra value.
* Geometry is degenerate when a vector is exactly zero, when two directions
  are parallel (the sine of their angle is below ``1e-7``, about single
  precision), or when ``eye`` equals ``lookat``.
* ``Plane.normal`` and ``DirectionalLight.direction`` are stored with unit
  length; a vector whose length is 1 within rounding (4 ulp) is kept as
  written, so that loading a dumped scene gives back the same numbers.
* Materials are resolved once the whole file is read, so a material may be
  defined after the objects using it. Errors found then (undefined material,
  checker on a sphere/triangle) come after every error found line by line;
  a missing ``image`` or ``camera`` statement is reported last.
* A UTF-8 byte-order mark at the start of the text is ignored; a carriage
  return before a line feed ends the line as well.
"""

from __future__ import annotations

import difflib
import math
import os
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from rtfit.errors import CfgError
from rtfit.scene import (
    MATERIAL_TYPES,
    BlinnPhong,
    Camera,
    Checker,
    Diffuse,
    DirectionalLight,
    Emissive,
    Image,
    Material,
    Object,
    PerfectSpecular,
    Plane,
    PointLight,
    Quad,
    Scene,
    SpecularRefraction,
    Sphere,
    Triangle,
)

__all__ = ["parse_cfg", "load_cfg", "dump_cfg", "STATEMENTS"]

#: Every statement keyword, in the order ``dump_cfg`` writes them.
STATEMENTS = (
    "image", "camera", "background", "ambient", "max_depth",
    "light", "material", "sphere", "plane", "quad", "triangle",
)
_HEADERS = ("image", "camera", "background", "ambient", "max_depth")
_REQUIRED = ("image", "camera")
_LIGHT_TYPES = ("point", "directional")
_FALLOFFS = ("none", "inverse_square")
_MAX_IMAGE = 16384
_MAX_DEPTH = 64
_PARALLEL_SINE = 1e-7  # below this sine, two directions count as parallel
_UNIT_TOLERANCE = 4 * 2.220446049250313e-16

_NUMBER_RE = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_INTEGER_RE = re.compile(r"[+-]?[0-9]+")
_NONFINITE_RE = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
_NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*")
_TOKEN_RE = re.compile(r"[^ \t]+")


# --------------------------------------------------------------------------- tokens


@dataclass(frozen=True)
class _Token:
    text: str
    line: int
    column: int


@dataclass(frozen=True)
class _Line:
    number: int
    tokens: list[_Token]
    end_column: int  # the column just past the last token


def _quote(text: str, limit: int = 40) -> str:
    """``text`` in single quotes, shortened and with unprintable characters escaped."""
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    if not text.isprintable():
        text = "".join(c if c.isprintable() else c.encode("unicode_escape").decode() for c in text)
    return f"'{text}'"


def _suggest(word: str, choices: Sequence[str]) -> str:
    """`` (did you mean 'X'?)`` for a near miss among ``choices``, else ``""``."""
    lowered = word.lower()
    if lowered != word and lowered in choices:
        return f" (did you mean '{lowered}'? keywords are lower case)"
    if len(word) > 64:
        return ""
    prefixed = [c for c in choices if len(lowered) >= 2 and c.startswith(lowered)]
    if len(prefixed) == 1:
        return f" (did you mean '{prefixed[0]}'?)"
    match = difflib.get_close_matches(lowered, choices, n=1, cutoff=0.6)
    return f" (did you mean '{match[0]}'?)" if match else ""


def _unknown(what: str, word: str, choices: Sequence[str]) -> str:
    """``unknown WHAT 'word' (did you mean …?)``, or the list of choices if none is close."""
    hint = _suggest(word, choices)
    return f"unknown {what} {_quote(word)}" + (hint or f"; expected {_one_of(choices)}")


def _one_of(choices: Sequence[str]) -> str:
    quoted = [f"'{c}'" for c in choices]
    if len(quoted) <= 2:
        return " or ".join(quoted)
    return ", ".join(quoted[:-1]) + " or " + quoted[-1]


def _decode(data: bytes, filename: str) -> str:
    """UTF-8 text of ``data``; CfgError at the first byte that is not UTF-8."""
    bom = data.startswith(b"\xef\xbb\xbf")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        start = exc.start + (3 if bom else 0)
        line_start = data.rfind(b"\n", 0, start) + 1
        line = data.count(b"\n", 0, start) + 1
        prefix_start = 3 if bom and line_start == 0 else line_start
        column = len(data[prefix_start:start].decode("utf-8")) + 1
        raise CfgError(f"invalid UTF-8: byte 0x{data[start]:02x} ({exc.reason})",
                       filename, line, column) from None


def _line_count(text: str) -> int:
    """The number of lines in ``text`` (a final newline ends the last line, not a new one)."""
    return text.count("\n") + (0 if text.endswith("\n") or not text else 1)


def _lines(text: str) -> Iterator[_Line]:
    """The lines of ``text`` that hold tokens, one at a time."""
    for number, content in enumerate(text.split("\n"), start=1):
        if content.endswith("\r"):
            content = content[:-1]
        hash_at = content.find("#")
        if hash_at >= 0:
            content = content[:hash_at]
        tokens = [_Token(m.group(), number, m.start() + 1) for m in _TOKEN_RE.finditer(content)]
        if tokens:
            last = tokens[-1]
            yield _Line(number, tokens, last.column + len(last.text))


# --------------------------------------------------------------------------- values


@dataclass(frozen=True)
class _Kind:
    """How to read one attribute's values: how many, and how each is converted."""

    arity: int
    noun: str  # "3 numbers", "a number", ...
    convert: Callable[[_Parser, _Token, str], Any]
    numeric: bool = True


def _number(p: _Parser, tok: _Token, what: str) -> float:
    text = tok.text
    if _NONFINITE_RE.fullmatch(text):
        raise p.error(f"{_quote(text)} is not a finite number (for {what})", tok)
    if not _NUMBER_RE.fullmatch(text):
        raise p.error(f"{_quote(text)} is not a number (for {what})", tok)
    value = float(text)
    if not math.isfinite(value):
        raise p.error(f"{_quote(text)} is not a finite number: it overflows (for {what})", tok)
    return value


def _real(p: _Parser, tok: _Token, what: str) -> float:
    return _number(p, tok, what)


def _nonneg(p: _Parser, tok: _Token, what: str) -> float:
    value = _number(p, tok, what)
    if value < 0:
        raise p.error(f"{_quote(tok.text)} is out of range: {what} must be >= 0", tok)
    return value


def _positive(p: _Parser, tok: _Token, what: str) -> float:
    value = _number(p, tok, what)
    if not value > 0:
        raise p.error(f"{_quote(tok.text)} is out of range: {what} must be > 0", tok)
    return value


def _degrees(p: _Parser, tok: _Token, what: str) -> float:
    value = _number(p, tok, what)
    if not 0 < value < 180:
        raise p.error(f"{_quote(tok.text)} is out of range: {what} must lie in 0 < DEG < 180", tok)
    return value


def _integer(low: int, high: int) -> Callable[[_Parser, _Token, str], int]:
    def convert(p: _Parser, tok: _Token, what: str) -> int:
        text = tok.text
        if not _INTEGER_RE.fullmatch(text):
            _number(p, tok, what)  # not a number / not finite come first
            raise p.error(f"{_quote(text)} is not an integer ({what} must be {low}..{high})", tok)
        digits = text.lstrip("+-").lstrip("0")
        value = int(text) if len(digits) <= 18 else (-1 if text.startswith("-") else 1) * 10**18
        if not low <= value <= high:
            raise p.error(f"{_quote(text)} is out of range: {what} must be {low}..{high}", tok)
        return value

    return convert


def _word(choices: Sequence[str]) -> Callable[[_Parser, _Token, str], str]:
    def convert(p: _Parser, tok: _Token, what: str) -> str:
        if tok.text not in choices:
            hint = _suggest(tok.text, choices) or f"; expected {_one_of(choices)}"
            raise p.error(f"{_quote(tok.text)} is not a valid {what}" + hint, tok)
        return tok.text

    return convert


def _name(p: _Parser, tok: _Token, what: str) -> str:
    if not _NAME_RE.fullmatch(tok.text):
        raise p.error(
            f"{_quote(tok.text)} is not a valid material name: a NAME is a letter or '_' "
            "followed by letters, digits, '_' or '-'", tok,
        )
    return tok.text


VEC3 = _Kind(3, "3 numbers", _real)
RGB = _Kind(3, "3 numbers >= 0", _nonneg)
POS = _Kind(1, "a number > 0", _positive)
DEG = _Kind(1, "an angle in degrees", _degrees)
FALLOFF = _Kind(1, "'none' or 'inverse_square'", _word(_FALLOFFS), numeric=False)
NAME = _Kind(1, "a material name", _name, numeric=False)

# Attribute tables: name -> (kind, required).
_CAMERA = {"eye": (VEC3, True), "lookat": (VEC3, True), "up": (VEC3, True), "fovy": (DEG, True)}
_LIGHTS = {
    "point": {"position": (VEC3, True), "intensity": (RGB, True), "falloff": (FALLOFF, False)},
    "directional": {"direction": (VEC3, True), "intensity": (RGB, True)},
}
_MATERIALS = {
    "diffuse": {
        "kd": (RGB, True), "ka": (RGB, False), "kd2": (RGB, False), "check_size": (POS, False),
    },
    "blinn_phong": {
        "kd": (RGB, True), "ks": (RGB, True), "shininess": (POS, True), "ka": (RGB, False),
        "kd2": (RGB, False), "check_size": (POS, False),
    },
    "perfect_specular": {"kr": (RGB, True)},
    "specular_refraction": {"eta": (POS, True)},
    "emissive": {"radiance": (RGB, True), "radiance2": (RGB, False), "check_size": (POS, False)},
}
assert tuple(_MATERIALS) == MATERIAL_TYPES
_OBJECTS = {
    "sphere": {"center": (VEC3, True), "radius": (POS, True), "material": (NAME, True)},
    "plane": {"point": (VEC3, True), "normal": (VEC3, True), "material": (NAME, True)},
    "quad": {
        "corner": (VEC3, True), "edge1": (VEC3, True), "edge2": (VEC3, True),
        "material": (NAME, True),
    },
    "triangle": {
        "v0": (VEC3, True), "v1": (VEC3, True), "v2": (VEC3, True), "material": (NAME, True),
    },
}
_CHECKER_OBJECTS = ("plane", "quad")


def _looks_numeric(text: str) -> bool:
    return text[0] in "0123456789+-." or bool(_NONFINITE_RE.fullmatch(text))


# --------------------------------------------------------------------------- vectors


def _unit(v: tuple[float, float, float]) -> tuple[float, float, float] | None:
    """``v`` scaled to unit length (overflow-safe), or None for the zero vector."""
    m = max(abs(c) for c in v)
    if m == 0:
        return None
    s = tuple(c / m for c in v)
    h = math.hypot(*s)
    return (s[0] / h, s[1] / h, s[2] / h)


def _normalised(v: tuple[float, float, float]) -> tuple[float, float, float] | None:
    """``v`` with unit length; kept as written when it already has unit length."""
    m = max(abs(c) for c in v)
    if m == 0:
        return None
    if m <= 1 and abs(math.hypot(*v) - 1) <= _UNIT_TOLERANCE:
        return v
    return _unit(v)


def _sine(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    """The sine of the angle between the non-zero vectors ``a`` and ``b``."""
    ua, ub = _unit(a), _unit(b)
    assert ua is not None and ub is not None
    return math.hypot(
        ua[1] * ub[2] - ua[2] * ub[1], ua[2] * ub[0] - ua[0] * ub[2], ua[0] * ub[1] - ua[1] * ub[0]
    )


def _sub(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, ...]:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


# --------------------------------------------------------------------------- parser


@dataclass
class _Attr:
    value: Any
    key: _Token


class _Parser:
    def __init__(self, filename: str):
        self.filename = filename
        self.headers: dict[str, tuple[Any, _Line]] = {}
        self.lights: list[Any] = []
        self.materials: dict[str, tuple[Material, _Token, bool]] = {}  # name -> (m, tok, checker)
        self.objects: list[tuple[Object, _Token]] = []  # with the token of its material name

    def error(self, reason: str, tok: _Token) -> CfgError:
        return CfgError(reason, self.filename, tok.line, tok.column)

    def error_at(self, reason: str, line: int, column: int) -> CfgError:
        return CfgError(reason, self.filename, line, column)

    # ----------------------------------------------------------------- values

    def values(self, line: _Line, i: int, owner: _Token, kind: _Kind, what: str,
               keys: Sequence[str] = ()) -> tuple[list[Any], int]:
        """Read ``kind.arity`` values from ``line.tokens[i:]``; return them and the next index."""
        out = []
        toks = line.tokens
        for _ in range(kind.arity):
            if i >= len(toks):
                raise self.error_at(self.too_few(owner, kind, len(out)) + " before the end of "
                                    "the line", line.number, line.end_column)
            tok = toks[i]
            if kind.numeric and tok.text in keys:
                raise self.error(
                    self.too_few(owner, kind, len(out)) + f" before {_quote(tok.text)}", tok)
            out.append(kind.convert(self, tok, what))
            i += 1
        return out, i

    @staticmethod
    def too_few(owner: _Token, kind: _Kind, got: int) -> str:
        counted = f", got {got}" if kind.arity > 1 else ""
        return f"{_quote(owner.text)} needs {kind.noun}{counted}"

    def positional(self, line: _Line, kind: _Kind, count: int, what: str) -> list[Any]:
        """The ``count`` values of a statement written ``keyword v1 v2 …``."""
        keyword = line.tokens[0]
        many = _Kind(count, kind.noun, kind.convert)
        out, i = self.values(line, 1, keyword, many, what)
        if i < len(line.tokens):
            raise self.error(
                f"too many values for {_quote(keyword.text)} (it takes {kind.noun}): "
                f"{_quote(line.tokens[i].text)}", line.tokens[i],
            )
        return out

    def attributes(self, line: _Line, start: int, table: dict[str, tuple[_Kind, bool]],
                   owner: _Token, what: str) -> dict[str, _Attr]:
        """Parse ``key value…`` pairs from ``line.tokens[start:]`` against ``table``."""
        toks = line.tokens
        found: dict[str, _Attr] = {}
        i = start
        last_key: _Token | None = None
        while i < len(toks):
            tok = toks[i]
            if tok.text not in table:
                if last_key is None and _looks_numeric(tok.text):
                    raise self.error(f"expected an attribute of {what} ({_one_of(list(table))}), "
                                     f"got {_quote(tok.text)}", tok)
                if last_key is not None and _looks_numeric(tok.text):
                    kind = table[last_key.text][0]
                    raise self.error(
                        f"too many values for {_quote(last_key.text)} (it takes {kind.noun}): "
                        f"{_quote(tok.text)}", tok,
                    )
                raise self.error(self.unknown_attribute(tok.text, table, what), tok)
            if tok.text in found:
                first = found[tok.text].key
                raise self.error(
                    f"repeated attribute {_quote(tok.text)} (first given at column {first.column})",
                    tok,
                )
            kind = table[tok.text][0]
            vals, i = self.values(line, i + 1, tok, kind, f"'{tok.text}'", table)
            found[tok.text] = _Attr(tuple(vals) if kind.arity > 1 else vals[0], tok)
            last_key = tok
        for key, (_, required) in table.items():
            if required and key not in found:
                raise self.error(f"{what} is missing required attribute '{key}'", owner)
        return found

    def unknown_attribute(self, text: str, table: dict[str, Any], what: str) -> str:
        hint = _suggest(text, list(table))
        owners = [t for t, attrs in _MATERIALS.items() if text in attrs]
        if not hint and " material '" in what and owners:
            hint = f"; {_quote(text)} belongs to {_one_of(owners)}"
        return f"unknown attribute {_quote(text)} for {what}" + (
            hint or f"; expected {_one_of(list(table))}")

    # ----------------------------------------------------------------- statements

    def statement(self, line: _Line) -> None:
        keyword = line.tokens[0]
        name = keyword.text
        if name not in STATEMENTS:
            raise self.error(_unknown("statement", name, STATEMENTS), keyword)
        if name in _HEADERS:
            if name in self.headers:
                first = self.headers[name][1].number
                raise self.error(f"repeated statement {_quote(name)} (first given at line {first})",
                                 keyword)
            self.headers[name] = (getattr(self, "s_" + name)(line), line)
        else:
            getattr(self, "s_" + name)(line)

    def s_image(self, line: _Line) -> Image:
        kind = _Kind(2, "2 integers, width and height", _integer(1, _MAX_IMAGE))
        w, h = self.positional(line, kind, 2, "the image size")
        return Image(w, h)

    def s_camera(self, line: _Line) -> Camera:
        kw = line.tokens[0]
        a = self.attributes(line, 1, _CAMERA, kw, "'camera'")
        eye, lookat, up = a["eye"].value, a["lookat"].value, a["up"].value
        forward = _sub(lookat, eye)
        if forward == (0.0, 0.0, 0.0):
            raise self.error("camera 'lookat' equals 'eye': the view direction is undefined",
                             a["lookat"].key)
        if not all(math.isfinite(c) for c in forward):
            raise self.error("camera 'lookat' - 'eye' overflows", a["lookat"].key)
        if up == (0.0, 0.0, 0.0):
            raise self.error("camera 'up' is the zero vector", a["up"].key)
        if _sine(forward, up) < _PARALLEL_SINE:
            raise self.error("camera 'up' is parallel to the view direction 'lookat' - 'eye'",
                             a["up"].key)
        return Camera(eye, lookat, up, a["fovy"].value)

    def s_background(self, line: _Line) -> tuple[float, ...]:
        return tuple(self.positional(line, RGB, 3, "'background'"))

    def s_ambient(self, line: _Line) -> tuple[float, ...]:
        return tuple(self.positional(line, RGB, 3, "'ambient'"))

    def s_max_depth(self, line: _Line) -> int:
        kind = _Kind(1, "an integer", _integer(0, _MAX_DEPTH))
        return self.positional(line, kind, 1, "'max_depth'")[0]

    def s_light(self, line: _Line) -> None:
        if len(line.tokens) < 2:
            raise self.error_at(f"'light' needs a type ({_one_of(_LIGHT_TYPES)})",
                                line.number, line.end_column)
        type_tok = line.tokens[1]
        kind = type_tok.text
        if kind not in _LIGHTS:
            raise self.error(_unknown("light type", kind, _LIGHT_TYPES), type_tok)
        a = self.attributes(line, 2, _LIGHTS[kind], type_tok, f"'light {kind}'")
        if kind == "point":
            falloff = a["falloff"].value if "falloff" in a else "none"
            self.lights.append(PointLight(a["position"].value, a["intensity"].value, falloff))
        else:
            direction = _normalised(a["direction"].value)
            if direction is None:
                raise self.error("light 'direction' is the zero vector", a["direction"].key)
            self.lights.append(DirectionalLight(direction, a["intensity"].value))

    def s_material(self, line: _Line) -> None:
        toks = line.tokens
        if len(toks) < 3:
            missing = "a NAME and a TYPE" if len(toks) == 1 else "a TYPE"
            raise self.error_at(f"'material' needs {missing} ({_one_of(MATERIAL_TYPES)})",
                                line.number, line.end_column)
        name_tok, type_tok = toks[1], toks[2]
        if name_tok.text in MATERIAL_TYPES and type_tok.text not in MATERIAL_TYPES:
            raise self.error(f"'material' needs a NAME before its type {_quote(name_tok.text)}",
                             name_tok)
        name = _name(self, name_tok, "material name")
        mtype = type_tok.text
        if mtype not in _MATERIALS:
            raise self.error(_unknown("material type", mtype, MATERIAL_TYPES), type_tok)
        if name in self.materials:
            first = self.materials[name][1].line
            raise self.error(f"duplicate material name {_quote(name)} "
                             f"(first defined at line {first})", name_tok)
        a = self.attributes(line, 3, _MATERIALS[mtype], type_tok, f"{mtype} material '{name}'")
        checker = self.checker(a, "radiance2" if mtype == "emissive" else "kd2")
        v = {k: attr.value for k, attr in a.items()}
        material: Material
        if mtype == "diffuse":
            material = Diffuse(name, v["kd"], v.get("ka"), checker)
        elif mtype == "blinn_phong":
            material = BlinnPhong(name, v["kd"], v["ks"], v["shininess"], v.get("ka"), checker)
        elif mtype == "perfect_specular":
            material = PerfectSpecular(name, v["kr"])
        elif mtype == "specular_refraction":
            material = SpecularRefraction(name, v["eta"])
        else:
            material = Emissive(name, v["radiance"], checker)
        self.materials[name] = (material, name_tok, checker is not None)

    def checker(self, a: dict[str, _Attr], color_key: str) -> Checker | None:
        has_color, has_size = color_key in a, "check_size" in a
        if has_color and not has_size:
            raise self.error(f"{_quote(color_key)} needs 'check_size' (a checker takes both)",
                             a[color_key].key)
        if has_size and not has_color:
            raise self.error(f"'check_size' needs {_quote(color_key)} (a checker takes both)",
                             a["check_size"].key)
        return Checker(a[color_key].value, a["check_size"].value) if has_color else None

    def _object(self, line: _Line) -> dict[str, _Attr]:
        kw = line.tokens[0]
        return self.attributes(line, 1, _OBJECTS[kw.text], kw, _quote(kw.text))

    def s_sphere(self, line: _Line) -> None:
        a = self._object(line)
        self.objects.append((Sphere(a["center"].value, a["radius"].value, a["material"].value),
                             self.material_token(line, a)))

    def s_plane(self, line: _Line) -> None:
        a = self._object(line)
        normal = _normalised(a["normal"].value)
        if normal is None:
            raise self.error("plane 'normal' is the zero vector", a["normal"].key)
        self.objects.append((Plane(a["point"].value, normal, a["material"].value),
                             self.material_token(line, a)))

    def s_quad(self, line: _Line) -> None:
        a = self._object(line)
        e1, e2 = a["edge1"].value, a["edge2"].value
        for key, edge in (("edge1", e1), ("edge2", e2)):
            if edge == (0.0, 0.0, 0.0):
                raise self.error(f"quad {_quote(key)} is the zero vector", a[key].key)
        if _sine(e1, e2) < _PARALLEL_SINE:
            raise self.error("quad 'edge2' is parallel to 'edge1': the quad has no area",
                             a["edge2"].key)
        self.objects.append((Quad(a["corner"].value, e1, e2, a["material"].value),
                             self.material_token(line, a)))

    def s_triangle(self, line: _Line) -> None:
        a = self._object(line)
        v0, v1, v2 = a["v0"].value, a["v1"].value, a["v2"].value
        e1, e2 = _sub(v1, v0), _sub(v2, v0)
        if not all(math.isfinite(c) for c in e1 + e2):
            raise self.error("triangle edges overflow: coordinates too large", line.tokens[0])
        zero = (0.0, 0.0, 0.0)
        if e1 == zero or e2 == zero or _sub(v2, v1) == zero or _sine(e1, e2) < _PARALLEL_SINE:
            raise self.error("'triangle' has zero area: v0, v1 and v2 are collinear or repeated",
                             line.tokens[0])
        self.objects.append((Triangle(v0, v1, v2, a["material"].value),
                             self.material_token(line, a)))

    @staticmethod
    def material_token(line: _Line, a: dict[str, _Attr]) -> _Token:
        key = a["material"].key
        return line.tokens[line.tokens.index(key) + 1]

    # ----------------------------------------------------------------- whole file

    def resolve(self) -> None:
        names = list(self.materials)
        for obj, tok in self.objects:
            if obj.material not in self.materials:
                raise self.error(f"undefined material {_quote(obj.material)}"
                                 + _suggest(obj.material, names), tok)
            _, _, has_checker = self.materials[obj.material]
            if has_checker and obj.kind not in _CHECKER_OBJECTS:
                raise self.error(
                    f"material {_quote(obj.material)} has a checker, which is allowed on planes "
                    f"and quads only, not on a {obj.kind}", tok,
                )

    def scene(self, line_count: int) -> Scene:
        for name in _REQUIRED:
            if name not in self.headers:
                raise self.error_at(f"missing required statement {_quote(name)}",
                                    line_count + 1, 1)
        h = {k: v for k, (v, _) in self.headers.items()}
        return Scene(
            image=h["image"],
            camera=h["camera"],
            background=h.get("background", (0.0, 0.0, 0.0)),
            ambient=h.get("ambient", (0.0, 0.0, 0.0)),
            max_depth=h.get("max_depth", 5),
            lights=tuple(self.lights),
            materials=tuple(m for m, _, _ in self.materials.values()),
            objects=tuple(o for o, _ in self.objects),
            filename=None if self.filename == "<string>" else self.filename,
        )


# --------------------------------------------------------------------------- public API


def parse_cfg(text: str | bytes, filename: str | None = None) -> Scene:
    """Parse ``.cfg`` scene text into an immutable :class:`~rtfit.scene.Scene`.

    Args:
        text: the file's contents, as ``str`` or as UTF-8 ``bytes``.
        filename: the name errors are reported against (``"<string>"`` if None);
            it is also stored as ``Scene.filename``.

    Returns:
        The scene. Vectors are tuples of floats; ``image`` and ``max_depth`` are ints.

    Raises:
        CfgError: the text is not a valid scene; the message reads
            ``FILE:LINE:COLUMN: reason`` and quotes the offending token.

    Examples:
        >>> scene = parse_cfg('''
        ... image 64 48
        ... camera eye 0 1 5 lookat 0 1 0 up 0 1 0 fovy 45
        ... sphere center 0 1 0 radius 1 material glass
        ... material glass specular_refraction eta 1.5
        ... ''')
        >>> scene.image.width, scene.max_depth, scene.material("glass").eta
        (64, 5, 1.5)
        >>> parse_cfg("image 64 48\\nsphree center 0 0 0", "a.cfg")
        Traceback (most recent call last):
        ...
        rtfit.errors.CfgError: a.cfg:2:1: unknown statement 'sphree' (did you mean 'sphere'?)
    """
    name = filename if filename is not None else "<string>"
    if isinstance(text, (bytes, bytearray, memoryview)):
        text = _decode(bytes(text), name)
    elif not isinstance(text, str):
        raise TypeError(f"parse_cfg() needs str or bytes, not {type(text).__name__}")
    if text.startswith("\ufeff"):
        text = text[1:]
    parser = _Parser(name)
    for line in _lines(text):
        parser.statement(line)
    parser.resolve()
    return parser.scene(_line_count(text))


def load_cfg(path: str | os.PathLike[str]) -> Scene:
    """Read and parse the ``.cfg`` file at ``path``.

    Args:
        path: the file to read (its bytes are decoded as UTF-8).

    Returns:
        The scene, with ``Scene.filename`` set to ``str(path)``.

    Raises:
        CfgError: the file cannot be read (reported at 1:1) or is not a valid scene.

    Examples:
        >>> load_cfg("no/such/file.cfg")
        Traceback (most recent call last):
        ...
        rtfit.errors.CfgError: no/such/file.cfg:1:1: cannot read the file: No such file or directory
    """
    name = os.fspath(path)
    try:
        with open(name, "rb") as f:
            data = f.read()
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise CfgError(f"cannot read the file: {reason}", name, 1, 1) from None
    return parse_cfg(data, name)


def _num(x: float) -> str:
    return repr(float(x))


def _vec(v: Sequence[float]) -> str:
    return " ".join(_num(c) for c in v)


def _material_line(m: Material) -> str:
    head = f"material {m.name} {m.type}"
    if isinstance(m, (Diffuse, BlinnPhong)):
        parts = [f"kd {_vec(m.kd)}"]
        if isinstance(m, BlinnPhong):
            parts += [f"ks {_vec(m.ks)}", f"shininess {_num(m.shininess)}"]
        if m.ka is not None:
            parts.append(f"ka {_vec(m.ka)}")
        if m.checker is not None:
            parts.append(f"kd2 {_vec(m.checker.color2)} check_size {_num(m.checker.size)}")
    elif isinstance(m, PerfectSpecular):
        parts = [f"kr {_vec(m.kr)}"]
    elif isinstance(m, SpecularRefraction):
        parts = [f"eta {_num(m.eta)}"]
    elif isinstance(m, Emissive):
        parts = [f"radiance {_vec(m.radiance)}"]
        if m.checker is not None:
            parts.append(f"radiance2 {_vec(m.checker.color2)} check_size {_num(m.checker.size)}")
    else:
        raise TypeError(f"not a material: {m!r}")
    return " ".join([head, *parts])


def _object_line(o: Object) -> str:
    if isinstance(o, Sphere):
        body = f"center {_vec(o.center)} radius {_num(o.radius)}"
    elif isinstance(o, Plane):
        body = f"point {_vec(o.point)} normal {_vec(o.normal)}"
    elif isinstance(o, Quad):
        body = f"corner {_vec(o.corner)} edge1 {_vec(o.edge1)} edge2 {_vec(o.edge2)}"
    elif isinstance(o, Triangle):
        body = f"v0 {_vec(o.v0)} v1 {_vec(o.v1)} v2 {_vec(o.v2)}"
    else:
        raise TypeError(f"not an object: {o!r}")
    return f"{o.kind} {body} material {o.material}"


def dump_cfg(scene: Scene) -> str:
    """Write ``scene`` as canonical ``.cfg`` text.

    Every statement is written out (defaults included), numbers in Python's
    shortest round-trip form, so ``parse_cfg(dump_cfg(s)) == s`` for any scene
    that ``parse_cfg`` returns.

    Args:
        scene: the scene to write.

    Returns:
        The text, one statement per line, ending with a newline.

    Examples:
        >>> s = parse_cfg("image 4 3\\ncamera eye 0 0 1 lookat 0 0 0 up 0 1 0 fovy 30")
        >>> print(dump_cfg(s), end="")
        image 4 3
        camera eye 0.0 0.0 1.0 lookat 0.0 0.0 0.0 up 0.0 1.0 0.0 fovy 30.0
        background 0.0 0.0 0.0
        ambient 0.0 0.0 0.0
        max_depth 5
        >>> parse_cfg(dump_cfg(s)) == s
        True
    """
    c = scene.camera
    lines = [
        f"image {int(scene.image.width)} {int(scene.image.height)}",
        f"camera eye {_vec(c.eye)} lookat {_vec(c.lookat)} up {_vec(c.up)} fovy {_num(c.fovy)}",
        f"background {_vec(scene.background)}",
        f"ambient {_vec(scene.ambient)}",
        f"max_depth {int(scene.max_depth)}",
    ]
    if scene.lights:
        lines.append("")
    for light in scene.lights:
        if isinstance(light, PointLight):
            text = f"light point position {_vec(light.position)} intensity {_vec(light.intensity)}"
            if light.falloff != "none":
                text += f" falloff {light.falloff}"
        elif isinstance(light, DirectionalLight):
            text = (f"light directional direction {_vec(light.direction)} "
                    f"intensity {_vec(light.intensity)}")
        else:
            raise TypeError(f"not a light: {light!r}")
        lines.append(text)
    if scene.materials:
        lines.append("")
    lines += [_material_line(m) for m in scene.materials]
    if scene.objects:
        lines.append("")
    lines += [_object_line(o) for o in scene.objects]
    return "\n".join(lines) + "\n"
