"""The immutable scene model that ``parse_cfg`` returns (scenes/README.md §1), and its schema.

Pure Python: importing it loads neither Mitsuba nor JAX. Vectors are tuples of
floats. Optional attributes that the file left out are ``None`` (``ka`` then
follows ``kd``, cell by cell on a checker).

Every ``.cfg`` attribute is declared once, as a dataclass field whose metadata
(:func:`attribute`) gives its value kind, whether it is required and, when it can
be fitted, its default bounds. That one declaration drives the parser
(:mod:`rtfit.cfg`), the validation of hand-built models (each class checks itself
on construction with the parser's rules and messages), the translation to Mitsuba,
the table of fittable parameters (:meth:`Scene.parameters`) and ``rtfit check``.

Representable range: every number's magnitude is at most :data:`MAX_MAGNITUDE`
(1e9) and every positive quantity (radius, η, shininess, check_size) at least
:data:`MIN_POSITIVE` (1e-9); the field of view lies in [1e-6, 180 − 1e-6] degrees.
Inside that range rtfit renders in float32 without overflow, and its scale-aware
ray offsets keep uniformly scaled scenes free of self-intersection.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

from rtfit.errors import SceneError
from rtfit.modes import DEFAULT_FALLOFF, FALLOFFS, Falloff

Vec3 = tuple[float, float, float]
RGB = tuple[float, float, float]

MAX_MAGNITUDE = 1e9
MIN_POSITIVE = 1e-9
MIN_FOVY = 1e-6
MAX_IMAGE = 16384
MAX_DEPTH = 64
PARALLEL_SINE = 1e-7  # below this sine, two directions count as parallel
#: Owner names that the fittable parameters use for themselves (scenes/README.md §4.2).
RESERVED_NAMES = ("camera", "background", "ambient", "integrator")
_UNIT_TOLERANCE = 4 * 2.220446049250313e-16
_INF = math.inf


# --------------------------------------------------------------------------- value kinds


@dataclass(frozen=True)
class Kind:
    """How one attribute's value is written and checked.

    Attributes:
        name: ``vec3``, ``rgb``, ``pos``, ``deg``, ``int``, ``word`` or ``name``.
        arity: how many tokens the value takes.
        noun: the value as the parser's messages name it (``3 numbers >= 0``).
        rule: for numbers, the reason a finite value is out of range (``must be > 0``),
            or None when it is in range.
        choices: for words, the allowed words.
    """

    name: str
    arity: int
    noun: str
    rule: Callable[[float], str | None] | None = None
    choices: tuple[str, ...] = ()

    @property
    def numeric(self) -> bool:
        return self.rule is not None

    @property
    def selectors(self) -> tuple[str, ...]:
        """Suffixes that select part of a fitted value (scenes/README.md §4.2)."""
        return {"vec3": ("x", "y", "z"), "rgb": ("r", "g", "b", "grey")}.get(self.name, ())


def _any_rule(x: float) -> str | None:
    return None


def _real_rule(x: float) -> str | None:
    if abs(x) > MAX_MAGNITUDE:
        return "must lie within ±1e9 (rtfit's representable range)"
    return None


def _nonneg_rule(x: float) -> str | None:
    if x < 0:
        return "must be >= 0"
    return _real_rule(x)


def _positive_rule(x: float) -> str | None:
    if not x > 0:
        return "must be > 0"
    if not MIN_POSITIVE <= x <= MAX_MAGNITUDE:
        return "must lie in [1e-9, 1e9] (rtfit's representable range)"
    return None


def _degrees_rule(x: float) -> str | None:
    if not 0 < x < 180:
        return "must lie in 0 < DEG < 180"
    if not MIN_FOVY <= x <= 180 - MIN_FOVY:
        return "must lie in [1e-6, 180 - 1e-6] (rtfit's representable range)"
    return None


VEC3 = Kind("vec3", 3, "3 numbers", _real_rule)
DIRECTION = Kind("vec3", 3, "3 numbers", _any_rule)  # normalised on load: any finite size
RGB_KIND = Kind("rgb", 3, "3 numbers >= 0", _nonneg_rule)
POS = Kind("pos", 1, "a number > 0", _positive_rule)
DEG = Kind("deg", 1, "an angle in degrees", _degrees_rule)
FALLOFF = Kind("word", 1, "'none' or 'inverse_square'", choices=FALLOFFS)
NAME = Kind("name", 1, "a name")


@dataclass(frozen=True)
class Bounds:
    """Default bounds of a fitted value (its constraint); either side may be infinite."""

    lo: float = -_INF
    hi: float = _INF


@dataclass(frozen=True)
class Attribute:
    """Schema entry of one ``.cfg`` attribute (the metadata of a model field)."""

    kind: Kind
    required: bool = True
    fit: Bounds | None = None  # fittable, with these default bounds
    unit: bool = False  # a direction: non-zero, stored with unit length
    group: str | None = None  # attributes that must be given together (a checker)

    def check(self, key: str, value: Any) -> Any:
        """``value`` converted to the model's type (float tuples); SceneError if invalid."""
        if self.kind.name == "word":
            if value not in self.kind.choices:
                raise SceneError(f"{value!r} is not a valid {key!r}; expected one of "
                                 f"{', '.join(self.kind.choices)}")
            return value
        if self.kind.name == "name":
            return check_name(value, key)
        numbers = _numbers(key, value, self.kind.arity)
        for x in numbers:
            reason = self.kind.rule(x) if self.kind.rule else None
            if not math.isfinite(x):
                raise SceneError(f"{key!r} must be finite, not {x!r}")
            if reason:
                raise SceneError(f"{x!r} is out of range: {key!r} {reason}")
        if self.kind.arity == 1:
            return numbers[0]
        if self.unit:
            unit = normalised(numbers)  # type: ignore[arg-type]
            if unit is None:
                raise SceneError(f"{key!r} is the zero vector")
            return unit
        return numbers


def attribute(kind: Kind, *, default: Any = dataclasses.MISSING, fit: Bounds | None = None,
              unit: bool = False, group: str | None = None) -> Any:
    """A model field declared as a ``.cfg`` attribute (see :class:`Attribute`)."""
    spec = Attribute(kind, required=default is dataclasses.MISSING, fit=fit, unit=unit,
                     group=group)
    return field(default=default, metadata={"cfg": spec})


def _numbers(key: str, value: Any, arity: int) -> tuple[float, ...]:
    items = (value,) if arity == 1 else value
    try:
        items = tuple(items)
    except TypeError:
        raise SceneError(f"{key!r} needs {arity} numbers, not {value!r}") from None
    if len(items) != arity:
        raise SceneError(f"{key!r} needs {arity} number{'s' if arity > 1 else ''}, "
                         f"not {len(items)}")
    for x in items:
        if type(x) is not float and (isinstance(x, bool) or not isinstance(x, numbers.Real)):
            raise SceneError(f"{key!r} needs numbers, not {x!r}")
    return tuple(map(float, items))


def check_name(value: Any, what: str = "name") -> str:
    """``value`` if it is a valid NAME (``[A-Za-z_][A-Za-z0-9_-]*``), else SceneError."""
    if not isinstance(value, str) or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_-]*", value):
        raise SceneError(f"{value!r} is not a valid {what}: a NAME is a letter or '_' "
                         "followed by letters, digits, '_' or '-'")
    return value


@functools.cache
def schema(cls: type) -> dict[str, Attribute]:
    """``{field name: Attribute}`` of a model class, in declaration order."""
    return {f.name: f.metadata["cfg"] for f in dataclasses.fields(cls) if "cfg" in f.metadata}


def _validate(obj: Any, what: str) -> None:
    """Check and normalise every attribute field of ``obj`` in place (a frozen dataclass)."""
    groups: dict[str, list[str]] = {}
    for key, spec in schema(type(obj)).items():
        value = getattr(obj, key)
        if value is None:
            if spec.required:
                raise SceneError(f"{what} is missing required attribute {key!r}")
            if spec.group:
                groups.setdefault(spec.group, [])
            continue
        try:
            checked = spec.check(key, value)
        except SceneError as exc:
            raise SceneError(f"{what}: {exc}") from None
        object.__setattr__(obj, key, checked)
        if spec.group:
            groups.setdefault(spec.group, []).append(key)
    for group, given in groups.items():
        members = [k for k, s in schema(type(obj)).items() if s.group == group]
        if given and len(given) != len(members):
            missing = [k for k in members if k not in given]
            raise SceneError(f"{what}: {given[0]!r} needs {missing[0]!r} "
                             f"(a {group} takes both)")


# --------------------------------------------------------------------------- vectors


def unit_vector(v: tuple[float, ...]) -> Vec3 | None:
    """``v`` scaled to unit length (overflow-safe), or None for the zero vector."""
    m = max(abs(c) for c in v)
    if m == 0:
        return None
    s = tuple(c / m for c in v)
    h = math.hypot(*s)
    return (s[0] / h, s[1] / h, s[2] / h)


def normalised(v: tuple[float, ...]) -> Vec3 | None:
    """``v`` with unit length; kept as written when it already has unit length."""
    m = max(abs(c) for c in v)
    if m == 0:
        return None
    if m <= 1 and abs(math.hypot(*v) - 1) <= _UNIT_TOLERANCE:
        return (float(v[0]), float(v[1]), float(v[2]))
    return unit_vector(v)


def sine(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    """The sine of the angle between the non-zero vectors ``a`` and ``b``."""
    ua, ub = unit_vector(a), unit_vector(b)
    assert ua is not None and ub is not None
    return math.hypot(ua[1] * ub[2] - ua[2] * ub[1], ua[2] * ub[0] - ua[0] * ub[2],
                      ua[0] * ub[1] - ua[1] * ub[0])


def sub(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float]:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


# --------------------------------------------------------------------------- header


def is_integer(value: Any) -> bool:
    """Whether ``value`` is an integer: a Python or numpy integer, not a bool or a float."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


@dataclass(frozen=True)
class Image:
    width: int
    height: int

    def __post_init__(self) -> None:
        for key in ("width", "height"):
            value = getattr(self, key)
            if not is_integer(value):
                raise SceneError(f"image {key} must be an integer, not {value!r}")
            if not 1 <= value <= MAX_IMAGE:
                raise SceneError(f"image {key} must be 1..{MAX_IMAGE}, not {value}")
            object.__setattr__(self, key, int(value))


def camera_problem(eye: Vec3, lookat: Vec3, up: Vec3) -> tuple[str, str] | None:
    """``(attribute to blame, reason)`` when a camera is degenerate, else None."""
    forward = sub(lookat, eye)
    if forward == (0.0, 0.0, 0.0):
        return "lookat", "camera 'lookat' equals 'eye': the view direction is undefined"
    if up == (0.0, 0.0, 0.0):
        return "up", "camera 'up' is the zero vector"
    if sine(forward, up) < PARALLEL_SINE:
        return "up", "camera 'up' is parallel to the view direction 'lookat' - 'eye'"
    return None


@dataclass(frozen=True)
class Camera:
    eye: Vec3 = attribute(VEC3, fit=Bounds())
    lookat: Vec3 = attribute(VEC3, fit=Bounds())
    up: Vec3 = attribute(VEC3, fit=Bounds())
    fovy: float = attribute(DEG, fit=Bounds(0.0, 180.0))  # vertical field of view, degrees

    statement: ClassVar[str] = "camera"

    def __post_init__(self) -> None:
        _validate(self, "camera")
        problem = camera_problem(self.eye, self.lookat, self.up)
        if problem:
            raise SceneError(problem[1])


# --------------------------------------------------------------------------- lights


@dataclass(frozen=True, slots=True)
class PointLight:
    position: Vec3 = attribute(VEC3, fit=Bounds())
    intensity: RGB = attribute(RGB_KIND, fit=Bounds(0.0))
    falloff: Falloff = attribute(FALLOFF, default=DEFAULT_FALLOFF)
    name: str | None = None

    type: ClassVar[str] = "point"

    def __post_init__(self) -> None:
        _validate(self, "point light")


@dataclass(frozen=True, slots=True)
class DirectionalLight:
    direction: Vec3 = attribute(DIRECTION, fit=Bounds(), unit=True)  # the way the light travels
    intensity: RGB = attribute(RGB_KIND, fit=Bounds(0.0))
    name: str | None = None

    type: ClassVar[str] = "directional"

    def __post_init__(self) -> None:
        _validate(self, "directional light")


Light = PointLight | DirectionalLight
LIGHT_CLASSES: tuple[type, ...] = (PointLight, DirectionalLight)


# --------------------------------------------------------------------------- materials


class Checker(NamedTuple):
    """A checkerboard: cells of side ``size`` alternate between the base colour and ``color2``
    (``color2`` where :func:`checker_parity` is true)."""

    color2: RGB
    size: float


def checker_parity(u: Any, v: Any, size: Any) -> Any:
    """True where the checker cell ``(floor(u/size), floor(v/size))`` has an odd index sum:
    the cells of ``color2``. Works on numbers and, elementwise, on NumPy arrays.

    Examples:
        >>> [checker_parity(u, 0.5, 1.0) for u in (0.5, 1.5, -0.5)]
        [False, True, True]
    """
    return ((u / size) // 1 + (v / size) // 1) % 2 == 1


def plane_axes(normal: Sequence[float]) -> tuple[int, int]:
    """The world axes a plane's checker coordinates (u, v) are taken along: all but the
    largest |normal| component, ties broken x before y before z.

    Examples:
        >>> plane_axes((0.0, 1.0, 0.0)), plane_axes((1.0, 0.0, 1.0))
        ((0, 2), (1, 2))
    """
    drop = max(range(3), key=lambda i: (abs(float(normal[i])), -i))
    a, b = (i for i in range(3) if i != drop)
    return a, b


_COLOUR = Bounds(0.0)


@dataclass(frozen=True, slots=True)
class Diffuse:
    name: str
    kd: RGB = attribute(RGB_KIND, fit=_COLOUR)
    ka: RGB | None = attribute(RGB_KIND, default=None, fit=_COLOUR)
    kd2: RGB | None = attribute(RGB_KIND, default=None, fit=_COLOUR, group="checker")
    check_size: float | None = attribute(POS, default=None, fit=Bounds(0.0), group="checker")

    type: ClassVar[str] = "diffuse"
    base: ClassVar[str] = "kd"  # the colour a checker alternates with its second colour

    def __post_init__(self) -> None:
        check_name(self.name, "material name")
        _validate(self, f"{self.type} material {self.name!r}")

    @property
    def checker(self) -> Checker | None:
        return None if self.kd2 is None else Checker(self.kd2, self.check_size)


@dataclass(frozen=True, slots=True)
class BlinnPhong:
    name: str
    kd: RGB = attribute(RGB_KIND, fit=_COLOUR)
    ks: RGB = attribute(RGB_KIND, fit=_COLOUR)
    shininess: float = attribute(POS, fit=Bounds(0.0))
    ka: RGB | None = attribute(RGB_KIND, default=None, fit=_COLOUR)
    kd2: RGB | None = attribute(RGB_KIND, default=None, fit=_COLOUR, group="checker")
    check_size: float | None = attribute(POS, default=None, fit=Bounds(0.0), group="checker")

    type: ClassVar[str] = "blinn_phong"
    base: ClassVar[str] = "kd"

    __post_init__ = Diffuse.__post_init__
    checker = Diffuse.checker


@dataclass(frozen=True, slots=True)
class PerfectSpecular:
    name: str
    kr: RGB = attribute(RGB_KIND, fit=Bounds(0.0, 1.0))

    type: ClassVar[str] = "perfect_specular"
    checker: ClassVar[None] = None

    __post_init__ = Diffuse.__post_init__


@dataclass(frozen=True, slots=True)
class SpecularRefraction:
    name: str
    eta: float = attribute(POS, fit=Bounds(1.0))

    type: ClassVar[str] = "specular_refraction"
    checker: ClassVar[None] = None

    __post_init__ = Diffuse.__post_init__


@dataclass(frozen=True, slots=True)
class Emissive:
    name: str
    radiance: RGB = attribute(RGB_KIND, fit=_COLOUR)
    radiance2: RGB | None = attribute(RGB_KIND, default=None, fit=_COLOUR, group="checker")
    check_size: float | None = attribute(POS, default=None, fit=Bounds(0.0), group="checker")

    type: ClassVar[str] = "emissive"
    base: ClassVar[str] = "radiance"

    __post_init__ = Diffuse.__post_init__

    @property
    def checker(self) -> Checker | None:
        return None if self.radiance2 is None else Checker(self.radiance2, self.check_size)


Material = Diffuse | BlinnPhong | PerfectSpecular | SpecularRefraction | Emissive
MATERIAL_CLASSES: tuple[type, ...] = (Diffuse, BlinnPhong, PerfectSpecular,
                                      SpecularRefraction, Emissive)
MATERIAL_TYPES = tuple(c.type for c in MATERIAL_CLASSES)


# --------------------------------------------------------------------------- objects


def geometry_problem(kind: str, v: Mapping[str, Any]) -> tuple[str, str] | None:
    """``(attribute to blame, reason)`` when an object's geometry is degenerate, else None.

    ``v`` holds the object's attribute values; ``""`` blames the whole statement.
    """
    zero = (0.0, 0.0, 0.0)
    if kind == "quad":
        for key in ("edge1", "edge2"):
            if tuple(v[key]) == zero:
                return key, f"quad {key!r} is the zero vector"
        if sine(v["edge1"], v["edge2"]) < PARALLEL_SINE:
            return "edge2", "quad 'edge2' is parallel to 'edge1': the quad has no area"
    elif kind == "triangle":
        e1, e2 = sub(v["v1"], v["v0"]), sub(v["v2"], v["v0"])
        if e1 == zero or e2 == zero or sub(v["v2"], v["v1"]) == zero \
                or sine(e1, e2) < PARALLEL_SINE:
            return "", "'triangle' has zero area: v0, v1 and v2 are collinear or repeated"
    return None


class _ObjectBase:
    __slots__ = ()
    kind: ClassVar[str]

    def __post_init__(self) -> None:
        what = f"{self.kind} {self.name!r}" if self.name else self.kind  # type: ignore[attr-defined]
        _validate(self, what)
        if self.name is not None:  # type: ignore[attr-defined]
            check_name(self.name, f"{self.kind} name")  # type: ignore[attr-defined]
        problem = geometry_problem(self.kind, {k: getattr(self, k) for k in schema(type(self))})
        if problem:
            raise SceneError(problem[1])


@dataclass(frozen=True, slots=True)
class Sphere(_ObjectBase):
    center: Vec3 = attribute(VEC3, fit=Bounds())
    radius: float = attribute(POS, fit=Bounds(0.0))
    material: str = attribute(NAME)
    name: str | None = None

    kind: ClassVar[str] = "sphere"


@dataclass(frozen=True, slots=True)
class Plane(_ObjectBase):
    point: Vec3 = attribute(VEC3, fit=Bounds())
    normal: Vec3 = attribute(DIRECTION, fit=Bounds(), unit=True)  # unit front normal
    material: str = attribute(NAME)
    name: str | None = None

    kind: ClassVar[str] = "plane"


@dataclass(frozen=True, slots=True)
class Quad(_ObjectBase):
    corner: Vec3 = attribute(VEC3, fit=Bounds())
    edge1: Vec3 = attribute(VEC3, fit=Bounds())
    edge2: Vec3 = attribute(VEC3, fit=Bounds())
    material: str = attribute(NAME)
    name: str | None = None

    kind: ClassVar[str] = "quad"


@dataclass(frozen=True, slots=True)
class Triangle(_ObjectBase):
    v0: Vec3 = attribute(VEC3, fit=Bounds())
    v1: Vec3 = attribute(VEC3, fit=Bounds())
    v2: Vec3 = attribute(VEC3, fit=Bounds())
    material: str = attribute(NAME)
    name: str | None = None

    kind: ClassVar[str] = "triangle"


Object = Sphere | Plane | Quad | Triangle
OBJECT_CLASSES: tuple[type, ...] = (Sphere, Plane, Quad, Triangle)
#: Objects that may carry a checker material (scenes/README.md §1.4).
CHECKER_OBJECTS = ("plane", "quad")


# --------------------------------------------------------------------------- fittable parameters


@dataclass(frozen=True)
class Parameter:
    """One fittable attribute of a scene (scenes/README.md §4.2): ``glass.eta``, ``ambient`` …

    Attributes:
        name: ``OWNER.ATTRIBUTE``, or ``background`` / ``ambient``.
        owner: the material, light or object name, ``camera``, or ``""`` for the scene.
        attribute: the field name (``eta``, ``center``; ``background``, ``ambient``).
        kind: the value kind (``vec3``, ``rgb`` or ``pos``/``deg`` for scalars).
        bounds: the default constraint.
        value: the scene's value, as a tuple of floats.
    """

    name: str
    owner: str
    attribute: str
    kind: Kind
    bounds: Bounds
    value: tuple[float, ...]


# --------------------------------------------------------------------------- the scene


def _default_names(items: tuple[Any, ...], prefix: Callable[[Any], str]) -> tuple[Any, ...]:
    counts: dict[str, int] = {}
    out = []
    for item in items:
        p = prefix(item)
        n = counts.get(p, 0)
        counts[p] = n + 1
        if item.name is None:
            item = dataclasses.replace(item, name=f"{p}{n}")
        out.append(item)
    return tuple(out)


def default_light_prefix(_: Any) -> str:
    return "light"


def default_object_prefix(obj: Any) -> str:
    return obj.kind


_BACKGROUND = Attribute(RGB_KIND, required=False, fit=_COLOUR)


@dataclass(frozen=True)
class Scene:
    """A parsed .cfg scene. ``materials`` keeps file order; names are unique.

    Lights and objects without a name get their default one on construction
    (``light0``, ``sphere0``, ``quad0``, … counting per kind in order).
    """

    image: Image
    camera: Camera
    background: RGB = (0.0, 0.0, 0.0)
    ambient: RGB = (0.0, 0.0, 0.0)
    max_depth: int = 5
    lights: tuple[Light, ...] = ()
    materials: tuple[Material, ...] = ()
    objects: tuple[Object, ...] = ()
    filename: str | None = field(default=None, compare=False)
    #: statement keyword -> how many the parsed file held (empty for a hand-built scene)
    statements: Mapping[str, int] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.image, Image) or not isinstance(self.camera, Camera):
            raise SceneError("a Scene needs an Image and a Camera")
        for key in ("background", "ambient"):
            object.__setattr__(self, key, _BACKGROUND.check(key, getattr(self, key)))
        depth = self.max_depth
        if not is_integer(depth) or not 0 <= depth <= MAX_DEPTH:
            raise SceneError(f"max_depth must be an integer 0..{MAX_DEPTH}, not {depth!r}")
        object.__setattr__(self, "max_depth", int(depth))
        for key, classes in (("lights", LIGHT_CLASSES), ("materials", MATERIAL_CLASSES),
                             ("objects", OBJECT_CLASSES)):
            items = tuple(getattr(self, key))
            for item in items:
                if not isinstance(item, classes):
                    raise SceneError(f"{key} must hold {', '.join(c.__name__ for c in classes)}, "
                                     f"not {type(item).__name__}")
            object.__setattr__(self, key, items)
        object.__setattr__(self, "lights", _default_names(self.lights, default_light_prefix))
        object.__setattr__(self, "objects", _default_names(self.objects, default_object_prefix))
        seen: dict[str, str] = {}
        for what, item in self._named():
            if item.name in RESERVED_NAMES:
                raise SceneError(f"{what} name {item.name!r} is reserved "
                                 f"({', '.join(RESERVED_NAMES)} name rtfit's own objects)")
            if item.name in seen:
                raise SceneError(f"duplicate name {item.name!r} ({seen[item.name]} and {what})")
            seen[item.name] = what
        materials = {m.name: m for m in self.materials}
        for obj in self.objects:
            m = materials.get(obj.material)
            if m is None:
                raise SceneError(f"{obj.kind} {obj.name!r} uses undefined material "
                                 f"{obj.material!r}")
            if m.checker is not None and obj.kind not in CHECKER_OBJECTS:
                raise SceneError(f"material {m.name!r} has a checker, which is allowed on "
                                 f"planes and quads only, not on a {obj.kind}")

    def _named(self) -> Iterator[tuple[str, Any]]:
        for m in self.materials:
            yield "material", m
        for light in self.lights:
            yield "light", light
        for obj in self.objects:
            yield obj.kind, obj

    def material(self, name: str) -> Material:
        """The material called ``name``; KeyError if there is none."""
        for m in self.materials:
            if m.name == name:
                return m
        raise KeyError(name)

    def material_of(self, obj: Object) -> Material:
        return self.material(obj.material)

    def owner(self, name: str) -> Any:
        """The material, light or object called ``name`` (or the camera); KeyError if none."""
        if name == "camera":
            return self.camera
        for _, item in self._named():
            if item.name == name:
                return item
        raise KeyError(name)

    @property
    def material_types(self) -> frozenset[str]:
        """Types of the materials that objects actually use."""
        return frozenset(self.material(o.material).type for o in self.objects)

    def counts(self) -> dict[str, int]:
        """How many of each statement kind the scene holds (lights, materials, objects)."""
        out: dict[str, int] = {"light": len(self.lights), "material": len(self.materials)}
        for cls in OBJECT_CLASSES:
            out[cls.kind] = sum(1 for o in self.objects if o.kind == cls.kind)
        return out

    # -- fittable parameters ------------------------------------------------------------

    def parameters(self) -> dict[str, Parameter]:
        """Every fittable attribute with a value, by name (scenes/README.md §4.2), in file order.

        Optional attributes the scene leaves out (a ``ka`` that follows ``kd``, a checker
        that is absent) are not listed.
        """
        out: dict[str, Parameter] = {}
        for key in ("background", "ambient"):
            out[key] = Parameter(key, "", key, RGB_KIND, _COLOUR, getattr(self, key))
        owners: list[tuple[str, Any]] = [("camera", self.camera)]
        owners += [(m.name, m) for m in self.materials]
        owners += [(item.name, item) for item in self.lights]
        owners += [(item.name, item) for item in self.objects]
        for owner, item in owners:
            for attr, spec in schema(type(item)).items():
                value = getattr(item, attr)
                if spec.fit is None or value is None:
                    continue
                name = f"{owner}.{attr}"
                values = (float(value),) if spec.kind.arity == 1 else tuple(value)
                out[name] = Parameter(name, owner, attr, spec.kind, spec.fit, values)
        return out

    def with_values(self, values: Mapping[str, Any]) -> Scene:
        """A copy with fittable attributes replaced: ``{"sphere0.radius": 1.2, …}``.

        Values are validated as on construction (SceneError when out of range).
        """
        changes: dict[str, dict[str, Any]] = {}
        top: dict[str, Any] = {}
        for name, value in values.items():
            if name in ("background", "ambient"):
                top[name] = value
                continue
            owner, _, attr = name.partition(".")
            changes.setdefault(owner, {})[attr] = value

        def update(item: Any, owner: str) -> Any:
            return dataclasses.replace(item, **changes[owner]) if owner in changes else item

        camera = update(self.camera, "camera")
        materials = tuple(update(m, m.name) for m in self.materials)
        lights = tuple(update(item, item.name) for item in self.lights)
        objects = tuple(update(item, item.name) for item in self.objects)
        known = {"camera"} | {item.name for _, item in self._named()}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise KeyError(unknown[0])
        return dataclasses.replace(self, camera=camera, materials=materials, lights=lights,
                                   objects=objects, **top)
