"""Parser and writer of the ``.cfg`` scene format, version 1 (scenes/README.md §1).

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
* A line may hold at most 65536 characters (its comment included) and 256
  words: a longer one is an error at the first character or word beyond, found
  before the line is read further; ``load_cfg`` reads at most 1 GiB and stops
  reading at the first such line or byte that is not UTF-8.
* A UTF-8 byte-order mark at the start of the text is ignored; a carriage
  return before a line feed ends the line as well.
"""

from __future__ import annotations

import codecs
import dataclasses
import difflib
import math
import os
import re
import types
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from rtfit import scene as sc
from rtfit.errors import ArgumentError, CfgError, SceneError
from rtfit.scene import (
    MATERIAL_TYPES,
    Camera,
    Image,
    Material,
    Object,
    Scene,
)

__all__ = ["parse_cfg", "load_cfg", "dump_cfg", "STATEMENTS"]

#: Every statement keyword, in the order ``dump_cfg`` writes them.
STATEMENTS = (
    "image", "camera", "background", "ambient", "max_depth",
    "light", "material", "sphere", "plane", "quad", "triangle",
)
_HEADERS = ("image", "camera", "background", "ambient", "max_depth")
_REQUIRED = ("image", "camera")
_LIGHT_CLASSES = {cls.type: cls for cls in sc.LIGHT_CLASSES}
_MATERIAL_CLASSES = {cls.type: cls for cls in sc.MATERIAL_CLASSES}
_OBJECT_CLASSES = {cls.kind: cls for cls in sc.OBJECT_CLASSES}
_LIGHT_TYPES = tuple(_LIGHT_CLASSES)

_NUMBER_RE = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_INTEGER_RE = re.compile(r"[+-]?[0-9]+")
_NONFINITE_RE = re.compile(r"[+-]?(?:nan|inf|infinity)", re.IGNORECASE)
_NAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_-]*")
_TOKEN_RE = re.compile(r"[^ \t]+")
MAX_LINE_LENGTH = 65536  # characters of one line, comment included
MAX_TOKENS = 256  # words of one line; the longest statement has about 30
MAX_FILE_BYTES = 1 << 30  # what load_cfg reads
_READ_CHUNK = 1 << 20


# --------------------------------------------------------------------------- tokens


class _Token(NamedTuple):
    text: str
    line: int
    column: int


class _Line(NamedTuple):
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


def _lines(text: str, name: str) -> Iterator[_Line]:
    """The lines of ``text`` that hold tokens, one at a time; a CfgError for a line longer
    than :data:`MAX_LINE_LENGTH` or with more than :data:`MAX_TOKENS` tokens."""
    for number, content in enumerate(text.split("\n"), start=1):
        if content.endswith("\r"):
            content = content[:-1]
        if len(content) > MAX_LINE_LENGTH:
            raise CfgError(f"line is longer than {MAX_LINE_LENGTH} characters", name, number,
                           MAX_LINE_LENGTH + 1)
        hash_at = content.find("#")
        if hash_at >= 0:
            content = content[:hash_at]
        tokens = []
        for m in _TOKEN_RE.finditer(content):
            if len(tokens) == MAX_TOKENS:
                raise CfgError(f"more than {MAX_TOKENS} words on one line (no statement has "
                               "that many)", name, number, m.start() + 1)
            tokens.append(_Token(m.group(), number, m.start() + 1))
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
    if not _NUMBER_RE.fullmatch(text):
        if _NONFINITE_RE.fullmatch(text):
            raise p.error(f"{_quote(text)} is not a finite number (for {what})", tok)
        raise p.error(f"{_quote(text)} is not a number (for {what})", tok)
    value = float(text)
    if not math.isfinite(value):
        raise p.error(f"{_quote(text)} is not a finite number: it overflows (for {what})", tok)
    return value


def _ruled(rule: Callable[[float], str | None]) -> Callable[[_Parser, _Token, str], float]:
    """A number converter that applies one of the model's range rules (rtfit.scene)."""

    def convert(p: _Parser, tok: _Token, what: str) -> float:
        value = _number(p, tok, what)
        reason = rule(value)
        if reason:
            raise p.error(f"{_quote(tok.text)} is out of range: {what} {reason}", tok)
        return value

    return convert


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
        noun = "material name" if what in ("material name", "'material'") else "name"
        raise p.error(
            f"{_quote(tok.text)} is not a valid {noun}: a NAME is a letter or '_' "
            "followed by letters, digits, '_' or '-'", tok,
        )
    return tok.text


def _parser_kind(kind: sc.Kind) -> _Kind:
    """The parser's reading of a value kind declared in the scene schema."""
    if kind.name == "word":
        return _Kind(kind.arity, kind.noun, _word(kind.choices), numeric=False)
    if kind.name == "name":
        return _Kind(kind.arity, kind.noun, _name, numeric=False)
    assert kind.rule is not None
    return _Kind(kind.arity, kind.noun, _ruled(kind.rule))


RGB = _parser_kind(sc.RGB_KIND)
_NAME_ATTRIBUTE = (_Kind(1, "a name", _name, numeric=False), False)


def _table(cls: type, named: bool) -> dict[str, tuple[_Kind, bool]]:
    """Attribute name -> (how to read it, required), from the class's schema."""
    table = {key: (_parser_kind(a.kind), a.required) for key, a in sc.schema(cls).items()}
    if named:
        table["name"] = _NAME_ATTRIBUTE
    return table


_CAMERA = _table(Camera, named=False)
_LIGHTS = {t: _table(cls, named=True) for t, cls in _LIGHT_CLASSES.items()}
_MATERIALS = {t: _table(cls, named=False) for t, cls in _MATERIAL_CLASSES.items()}
_OBJECTS = {k: _table(cls, named=True) for k, cls in _OBJECT_CLASSES.items()}


def _looks_numeric(text: str) -> bool:
    return text[0] in "0123456789+-." or bool(_NONFINITE_RE.fullmatch(text))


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
        self.materials: dict[str, tuple[Material, _Token]] = {}
        self.objects: list[tuple[Object, _Token]] = []  # with the token of its material name
        self.names: dict[str, tuple[str, int]] = {}  # name -> (what, line)
        self.statements: dict[str, int] = dict.fromkeys(STATEMENTS, 0)
        self.kind_counts: dict[str, int] = {}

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

    def model(self, cls: type, values: dict[str, Any], blame: _Token, **extra: Any) -> Any:
        """``cls(**values)``; the model's own checks have been made token by token already."""
        try:
            return cls(**values, **extra)
        except SceneError as exc:  # a rule the token checks above do not cover
            raise self.error(str(exc), blame) from None

    def units(self, cls: type, a: dict[str, _Attr], statement: str) -> None:
        """Normalise direction attributes; the zero vector is an error at its key."""
        for key, spec in sc.schema(cls).items():
            if spec.unit and key in a:
                unit = sc.normalised(a[key].value)
                if unit is None:
                    raise self.error(f"{statement} {_quote(key)} is the zero vector", a[key].key)
                a[key].value = unit

    def claim(self, name: str, what: str, tok: _Token) -> None:
        """Record ``name`` in the shared namespace of materials, lights and objects."""
        if name in sc.RESERVED_NAMES:
            raise self.error(f"the name {_quote(name)} is reserved: "
                             f"{_one_of(sc.RESERVED_NAMES)} name rtfit's own objects", tok)
        if name in self.names:
            first_what, first_line = self.names[name]
            if what == first_what == "material":
                raise self.error(f"duplicate material name {_quote(name)} "
                                 f"(first defined at line {first_line})", tok)
            raise self.error(f"duplicate name {_quote(name)}: the {first_what} at line "
                             f"{first_line} has it already", tok)
        self.names[name] = (what, tok.line)

    def default_name(self, prefix: str) -> str:
        n = self.kind_counts.get(prefix, 0)
        self.kind_counts[prefix] = n + 1
        return f"{prefix}{n}"

    def own_name(self, line: _Line, a: dict[str, _Attr], prefix: str, what: str) -> str:
        """The statement's explicit or default name, claimed in the namespace."""
        default = self.default_name(prefix)
        if "name" in a:
            name = a.pop("name")
            self.claim(name.value, what, self.value_token(line, name.key))
            return name.value
        self.claim(default, what, line.tokens[0])
        return default

    @staticmethod
    def value_token(line: _Line, key: _Token) -> _Token:
        """The token after attribute key ``key`` (the first of its values)."""
        return line.tokens[line.tokens.index(key) + 1]

    # ----------------------------------------------------------------- statements

    def statement(self, line: _Line) -> None:
        keyword = line.tokens[0]
        name = keyword.text
        if name not in STATEMENTS:
            raise self.error(_unknown("statement", name, STATEMENTS), keyword)
        self.statements[name] += 1
        if name in _HEADERS:
            if name in self.headers:
                first = self.headers[name][1].number
                raise self.error(f"repeated statement {_quote(name)} (first given at line {first})",
                                 keyword)
            self.headers[name] = (getattr(self, "s_" + name)(line), line)
        elif name in _OBJECTS:
            self.s_object(line)
        else:
            getattr(self, "s_" + name)(line)

    def s_image(self, line: _Line) -> Image:
        kind = _Kind(2, "2 integers, width and height", _integer(1, sc.MAX_IMAGE))
        w, h = self.positional(line, kind, 2, "the image size")
        return Image(w, h)

    def s_camera(self, line: _Line) -> Camera:
        kw = line.tokens[0]
        a = self.attributes(line, 1, _CAMERA, kw, "'camera'")
        problem = sc.camera_problem(a["eye"].value, a["lookat"].value, a["up"].value)
        if problem:
            raise self.error(problem[1], a[problem[0]].key)
        return self.model(Camera, {k: v.value for k, v in a.items()}, kw)

    def s_background(self, line: _Line) -> tuple[float, ...]:
        return tuple(self.positional(line, RGB, 3, "'background'"))

    def s_ambient(self, line: _Line) -> tuple[float, ...]:
        return tuple(self.positional(line, RGB, 3, "'ambient'"))

    def s_max_depth(self, line: _Line) -> int:
        kind = _Kind(1, "an integer", _integer(0, sc.MAX_DEPTH))
        return self.positional(line, kind, 1, "'max_depth'")[0]

    def s_light(self, line: _Line) -> None:
        if len(line.tokens) < 2:
            raise self.error_at(f"'light' needs a type ({_one_of(_LIGHT_TYPES)})",
                                line.number, line.end_column)
        type_tok = line.tokens[1]
        kind = type_tok.text
        if kind not in _LIGHTS:
            raise self.error(_unknown("light type", kind, _LIGHT_TYPES), type_tok)
        cls = _LIGHT_CLASSES[kind]
        a = self.attributes(line, 2, _LIGHTS[kind], type_tok, f"'light {kind}'")
        self.units(cls, a, "light")
        name = self.own_name(line, a, "light", "light")
        self.lights.append(self.model(cls, {k: v.value for k, v in a.items()}, type_tok,
                                      name=name))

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
        cls = _MATERIAL_CLASSES[mtype]
        self.claim(name, "material", name_tok)
        a = self.attributes(line, 3, _MATERIALS[mtype], type_tok, f"{mtype} material '{name}'")
        self.checker(cls, a)
        material = self.model(cls, {k: v.value for k, v in a.items()}, type_tok, name=name)
        self.materials[name] = (material, name_tok)

    def checker(self, cls: type, a: dict[str, _Attr]) -> None:
        """A checker's attributes come together (``kd2``/``radiance2`` with ``check_size``)."""
        members = [k for k, s in sc.schema(cls).items() if s.group == "checker"]
        given = [k for k in members if k in a]
        if given and len(given) != len(members):
            have = given[0]
            lack = next(k for k in members if k not in a)
            raise self.error(f"{_quote(have)} needs {_quote(lack)} (a checker takes both)",
                             a[have].key)

    def s_object(self, line: _Line) -> None:
        kw = line.tokens[0]
        cls = _OBJECT_CLASSES[kw.text]
        a = self.attributes(line, 1, _OBJECTS[kw.text], kw, _quote(kw.text))
        self.units(cls, a, kw.text)
        values = {k: v.value for k, v in a.items() if k != "name"}
        problem = sc.geometry_problem(kw.text, values)
        if problem:
            raise self.error(problem[1], a[problem[0]].key if problem[0] else kw)
        material_tok = self.value_token(line, a["material"].key)
        name = self.own_name(line, a, kw.text, kw.text)
        self.objects.append((self.model(cls, values, kw, name=name), material_tok))

    # ----------------------------------------------------------------- whole file

    def resolve(self) -> None:
        names = list(self.materials)
        for obj, tok in self.objects:
            if obj.material not in self.materials:
                raise self.error(f"undefined material {_quote(obj.material)}"
                                 + _suggest(obj.material, names), tok)
            material, _ = self.materials[obj.material]
            if material.checker is not None and obj.kind not in sc.CHECKER_OBJECTS:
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
            materials=tuple(m for m, _ in self.materials.values()),
            objects=tuple(o for o, _ in self.objects),
            filename=None if self.filename == "<string>" else self.filename,
            statements=types.MappingProxyType(self.statements),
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
        raise ArgumentError(f"parse_cfg needs str or bytes, not {type(text).__name__}")
    if text.startswith("\ufeff"):
        text = text[1:]
    parser = _Parser(name)
    for line in _lines(text, name):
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
    if not isinstance(path, str | os.PathLike):
        raise ArgumentError(f"load_cfg needs the path of a .cfg file, not {type(path).__name__}")
    name = os.fspath(path)
    if not isinstance(name, str):
        raise ArgumentError(f"load_cfg needs a str path, not {type(name).__name__}")
    try:
        data = _read(name)
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise CfgError(f"cannot read the file: {reason}", name, 1, 1) from None
    return parse_cfg(data, name)


def _read(name: str) -> bytes:
    """The file's bytes, read in pieces that stop early where the parser will stop anyway:
    at the first byte that is not UTF-8, or once a line is surely longer than
    :data:`MAX_LINE_LENGTH` (so ``/dev/zero`` or ``/dev/urandom`` end in a moment).
    More than :data:`MAX_FILE_BYTES` is a CfgError."""
    decoder = codecs.getincrementaldecoder("utf-8")()
    chunks: list[bytes] = []
    total = line = 0
    with open(name, "rb") as f:
        while chunk := f.read(_READ_CHUNK):
            chunks.append(chunk)
            total += len(chunk)
            try:
                decoder.decode(chunk)
            except UnicodeDecodeError:
                break  # parse_cfg reports the first bad byte
            end = chunk.rfind(b"\n")
            line = line + len(chunk) if end < 0 else len(chunk) - end - 1
            if line > 4 * MAX_LINE_LENGTH:  # a character is at most 4 bytes
                pending = len(decoder.getstate()[0])  # a character cut in two: drop it
                chunks[-1] = chunk[:len(chunk) - pending]
                break
            if total > MAX_FILE_BYTES:
                raise CfgError(f"the file is larger than {MAX_FILE_BYTES >> 20} MiB, more than "
                               "any scene needs", name, 1, 1)
    return b"".join(chunks)


def _num(x: float) -> str:
    return repr(float(x))


def _vec(v: Sequence[float]) -> str:
    return " ".join(_num(c) for c in v)


def _attributes(item: Any, skip: Sequence[str] = ()) -> list[str]:
    """``key value…`` for every attribute of ``item`` that differs from its default."""
    parts = []
    for f in dataclasses.fields(item):
        spec = f.metadata.get("cfg")
        value = getattr(item, f.name)
        if spec is None or f.name in skip or value is None:
            continue
        if not spec.required and value == f.default:
            continue
        if spec.kind.numeric:
            text = _num(value) if spec.kind.arity == 1 else _vec(value)
        else:
            text = str(value)
        parts.append(f"{f.name} {text}")
    return parts


def _with_name(parts: list[str], item: Any, default: str) -> str:
    if item.name != default:
        parts.append(f"name {item.name}")
    return " ".join(parts)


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
    if not isinstance(scene, Scene):
        hint = " (parse_cfg turns .cfg text into one)" if isinstance(scene, str | bytes) else ""
        raise ArgumentError(f"dump_cfg needs a Scene, not {type(scene).__name__}{hint}")
    c = scene.camera
    lines = [
        f"image {int(scene.image.width)} {int(scene.image.height)}",
        " ".join(["camera", *_attributes(c)]),
        f"background {_vec(scene.background)}",
        f"ambient {_vec(scene.ambient)}",
        f"max_depth {int(scene.max_depth)}",
    ]
    if scene.lights:
        lines.append("")
    for i, light in enumerate(scene.lights):
        lines.append(_with_name(["light", light.type, *_attributes(light)], light, f"light{i}"))
    if scene.materials:
        lines.append("")
    for m in scene.materials:
        lines.append(" ".join(["material", m.name, m.type, *_attributes(m)]))
    if scene.objects:
        lines.append("")
    counts: dict[str, int] = {}
    for o in scene.objects:
        n = counts.get(o.kind, 0)
        counts[o.kind] = n + 1
        parts = [o.kind, *_attributes(o, skip=("material",)), f"material {o.material}"]
        lines.append(_with_name(parts, o, f"{o.kind}{n}"))
    return "\n".join(lines) + "\n"
