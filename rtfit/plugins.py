"""rtfit's Mitsuba plugins: the course materials (BSDFs) and lights (emitters).

Their coefficients are differentiable Dr.Jit variables exposed to ``mi.traverse``
under the names of the .cfg (``glass.eta``, ``mirror.kr``, ``floor.kd``,
``light0.intensity``). The ``course`` integrator reads them directly; the BSDFs
also implement ``eval``/``sample`` so that stock integrators can render them
(Lambertian local materials, delta mirror, delta Schlick dielectric).

Each plugin's properties are the attributes of its .cfg statement, read from the
scene schema (:func:`rtfit.scene.schema`): which ones, RGB or float, required or
optional, and which go together (a checker's second colour and cell size). The
plugin names are :data:`rtfit.translate.MATERIAL_PLUGINS` and ``LIGHT_PLUGINS``;
``course_ambient`` takes ``radiance``. The classes derive from the current variant's
``mi.BSDF`` and ``mi.Emitter``, so they are built once per variant (:func:`classes`)
and :func:`register` registers them for the current one.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import drjit as dr
import mitsuba as mi

from rtfit import _mitsuba, modes, optics, schlick_bsdf
from rtfit import scene as sc
from rtfit.translate import LIGHT_PLUGINS, MATERIAL_PLUGINS

# Type codes shared with the integrator.
EMISSIVE, LOCAL, MIRROR, GLASS = 0, 1, 2, 3

_MATERIAL_CLASS = {c.type: c for c in sc.MATERIAL_CLASSES}
_LIGHT_CLASS = {c.type: c for c in sc.LIGHT_CLASSES}


def _value(props: Any, name: str, kind: str) -> Any:
    if kind == "rgb":
        return mi.Color3f(props[name])
    if kind == "vec3":
        return mi.Vector3f(props[name])
    if kind == "word":
        return str(props[name])
    return mi.Float(props[name])


def read_schema(obj: Any, props: Any, cls: type) -> tuple[str, ...]:
    """Set ``obj``'s attributes from ``props`` by the schema of model class ``cls``.

    Returns the differentiable fields that were given; raises ValueError for a
    missing required property. A group (a checker) counts only when complete.
    """
    fields = []
    groups: dict[str, list[str]] = {}
    for name, spec in sc.schema(cls).items():
        if spec.group:
            groups.setdefault(spec.group, []).append(name)
        if name not in props:
            if spec.required:
                raise ValueError(f"property {name!r} is required")
            if spec.kind.name == "word":
                setattr(obj, name, sc.schema(cls)[name].kind.choices[0])
            continue
        setattr(obj, name, _value(props, name, spec.kind.name))
        if spec.kind.name != "word":
            fields.append(name)
    for group, members in groups.items():
        given = [m for m in members if m in props]
        if given and len(given) != len(members):
            missing = [m for m in members if m not in props]
            raise ValueError(f"property {given[0]!r} needs {missing[0]!r} (a {group} takes both)")
    obj.has_checker = bool(groups.get("checker")) and all(m in props for m in groups["checker"])
    return tuple(fields)


def _put_fields(obj: Any, callback: Any) -> None:
    for name in obj._fields:
        callback.put(name, getattr(obj, name), mi.ParamFlags.Differentiable)


def _make_fields_opaque(obj: Any) -> None:
    """Keep coefficients opaque so that new values reuse compiled kernels."""
    for name in obj._fields:
        dr.make_opaque(getattr(obj, name))


def _describe(obj: Any) -> str:
    inner = ", ".join(f"{n}={getattr(obj, n)}" for n in obj._fields)
    return f"{type(obj).__name__}[{inner}]"


def checker_odd(uv: Any, size: Any) -> Any:
    """The checker rule: True where cell (floor(u/size), floor(v/size)) has an odd index sum."""
    i = mi.Int32(dr.floor(uv.x / size))
    j = mi.Int32(dr.floor(uv.y / size))
    return ((i + j) & 1) != 0


def checker_pick(uv: Any, size: Any, base: Any, second: Any, mask: Any = True) -> Any:
    """The checker's colour at ``uv``: ``second`` on odd cells (where ``mask``), else ``base``."""
    odd = checker_odd(uv, size)
    return dr.select(odd & mask if mask is not True else odd, second, base)


def _make_classes() -> Plugins:
    """The plugin classes for the current variant (``mi.BSDF`` and ``mi.Emitter`` differ per
    variant)."""

    class CourseBSDF(mi.BSDF):
        """Base of the course materials: coefficients from the schema, nothing for stock lights."""

        code = LOCAL
        _fields: tuple[str, ...] = ()
        has_checker = False

        def __init__(self, props: Any, material_type: str | None = None):
            mi.BSDF.__init__(self, props)
            self.m_flags = mi.BSDFFlags.Empty
            self.m_components = [mi.BSDFFlags.Empty]
            if material_type is not None:
                self._fields = read_schema(self, props, _MATERIAL_CLASS[material_type])
                self.parameters_changed()

        def traverse(self, callback: Any) -> None:
            _put_fields(self, callback)

        def parameters_changed(self, keys: Any = None) -> None:
            _make_fields_opaque(self)

        def eval(self, ctx, si, wo, active=True):  # noqa: ANN001, ANN201
            return mi.Color3f(0.0)

        def pdf(self, ctx, si, wo, active=True):  # noqa: ANN001, ANN201
            return mi.Float(0.0)

        def sample(self, ctx, si, sample1, sample2, active=True):  # noqa: ANN001, ANN201
            return dr.zeros(mi.BSDFSample3f), mi.Color3f(0.0)

        def to_string(self) -> str:
            return _describe(self)


    class CourseLocal(CourseBSDF):
        """Local illumination (diffuse or Blinn-Phong); Lambertian ``kd`` for stock integrators."""

        def __init__(self, props: Any, glossy: bool):
            super().__init__(props, "blinn_phong" if glossy else "diffuse")
            self.glossy = glossy
            self.ka_follows_kd = "ka" not in props
            self.m_flags = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide
            self.m_components = [self.m_flags]

        def albedo(self, si: Any) -> Any:
            """kd, or the checker colour of the cell at ``si.uv``."""
            if not self.has_checker:
                return self.kd
            return checker_pick(si.uv, self.check_size, self.kd, self.kd2)

        def eval(self, ctx, si, wo, active=True):  # noqa: ANN001, ANN201
            cos = mi.Frame3f.cos_theta(wo)
            ok = active & (mi.Frame3f.cos_theta(si.wi) > 0) & (cos > 0)
            return dr.select(ok, self.albedo(si) * dr.inv_pi * cos, 0.0)

        def pdf(self, ctx, si, wo, active=True):  # noqa: ANN001, ANN201
            cos = mi.Frame3f.cos_theta(wo)
            ok = active & (mi.Frame3f.cos_theta(si.wi) > 0) & (cos > 0)
            return dr.select(ok, mi.warp.square_to_cosine_hemisphere_pdf(wo), 0.0)

        def sample(self, ctx, si, sample1, sample2, active=True):  # noqa: ANN001, ANN201
            bs = dr.zeros(mi.BSDFSample3f)
            ok = active & (mi.Frame3f.cos_theta(si.wi) > 0)
            bs.wo = mi.warp.square_to_cosine_hemisphere(sample2)
            bs.pdf = mi.warp.square_to_cosine_hemisphere_pdf(bs.wo)
            bs.eta = 1.0
            bs.sampled_type = mi.UInt32(+mi.BSDFFlags.DiffuseReflection)
            bs.sampled_component = 0
            return bs, dr.select(ok & (bs.pdf > 0), self.albedo(si), 0.0)


    class CourseMirror(CourseBSDF):
        """Perfect mirror I = kr ⊙ Ir."""

        code = MIRROR

        def __init__(self, props: Any):
            super().__init__(props, "perfect_specular")
            self.m_flags = mi.BSDFFlags.DeltaReflection | mi.BSDFFlags.FrontSide
            self.m_components = [self.m_flags]

        def sample(self, ctx, si, sample1, sample2, active=True):  # noqa: ANN001, ANN201
            bs = dr.zeros(mi.BSDFSample3f)
            ok = active & (mi.Frame3f.cos_theta(si.wi) > 0)
            bs.wo = mi.reflect(si.wi)
            bs.pdf = 1.0
            bs.eta = 1.0
            bs.sampled_type = mi.UInt32(+mi.BSDFFlags.DeltaReflection)
            bs.sampled_component = 0
            return bs, dr.select(ok, self.kr, 0.0)


    class CourseGlass(CourseBSDF):
        """Specular refraction with the outside at index 1 (handout eqs. 4-13), Schlick's F."""

        code = GLASS

        def __init__(self, props: Any):
            super().__init__(props, "specular_refraction")
            self.m_flags = (mi.BSDFFlags.DeltaReflection | mi.BSDFFlags.DeltaTransmission
                            | mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
                            | mi.BSDFFlags.NonSymmetric)
            self.m_components = [mi.BSDFFlags.DeltaReflection, mi.BSDFFlags.DeltaTransmission]

        def sample(self, ctx, si, sample1, sample2, active=True):  # noqa: ANN001, ANN201
            # Local frame: the ray direction is d = -wi, the outward normal is +z.
            glass = optics.glass_interface(-si.wi, mi.Vector3f(0, 0, 1), self.eta,
                                           modes.DEFAULT_FRESNEL)
            F = glass.F
            reflected = sample1 < F
            bs = dr.zeros(mi.BSDFSample3f)
            bs.wo = dr.select(reflected, glass.R, glass.T)
            bs.pdf = dr.select(reflected, F, 1.0 - F)
            bs.eta = dr.select(reflected, 1.0, glass.n)
            bs.sampled_type = dr.select(reflected, mi.UInt32(+mi.BSDFFlags.DeltaReflection),
                                        mi.UInt32(+mi.BSDFFlags.DeltaTransmission))
            bs.sampled_component = dr.select(reflected, mi.UInt32(0), mi.UInt32(1))
            return bs, mi.Color3f(dr.select(active, 1.0, 0.0))


    class CourseEmissive(CourseBSDF):
        """An emitting surface: shows ``radiance`` (or its checker) from both sides."""

        code = EMISSIVE

        def __init__(self, props: Any):
            super().__init__(props, "emissive")


    class _CourseEmitter(mi.Emitter):
        """Lights read by the course integrator; they do not take part in stock light sampling."""

        _fields: tuple[str, ...] = ()

        def __init__(self, props: Any):
            mi.Emitter.__init__(self, props)
            self.m_flags = mi.EmitterFlags.DeltaPosition

        # Stock integrators trace every emitter instance alive in the process: emit nothing.
        def sample_ray(self, time, sample1, sample2, sample3, active=True):  # noqa: ANN001, ANN201
            return dr.zeros(mi.Ray3f), mi.Color3f(0.0)

        def sample_direction(self, it, sample, active=True):  # noqa: ANN001, ANN201
            return dr.zeros(mi.DirectionSample3f), mi.Color3f(0.0)

        def pdf_direction(self, it, ds, active=True):  # noqa: ANN001, ANN201
            return mi.Float(0.0)

        def eval_direction(self, it, ds, active=True):  # noqa: ANN001, ANN201
            return mi.Color3f(0.0)

        def sample_position(self, time, sample, active=True):  # noqa: ANN001, ANN201
            return dr.zeros(mi.PositionSample3f), mi.Float(0.0)

        def pdf_position(self, ps, active=True):  # noqa: ANN001, ANN201
            return mi.Float(0.0)

        def eval(self, si, active=True):  # noqa: ANN001, ANN201
            return mi.Color3f(0.0)

        def sample_wavelengths(self, si, sample, active=True):  # noqa: ANN001, ANN201
            return dr.zeros(mi.Color0f), mi.Color3f(0.0)

        def bbox(self) -> Any:
            return mi.ScalarBoundingBox3f()

        def traverse(self, callback: Any) -> None:
            _put_fields(self, callback)

        def parameters_changed(self, keys: Any = None) -> None:
            _make_fields_opaque(self)

        def to_string(self) -> str:
            return _describe(self)


    class CoursePoint(_CourseEmitter):
        def __init__(self, props: Any):
            super().__init__(props)
            self._fields = read_schema(self, props, _LIGHT_CLASS["point"])
            self.position = mi.Point3f(self.position)
            self.parameters_changed()


    class CourseDirectional(_CourseEmitter):
        def __init__(self, props: Any):
            super().__init__(props)
            self._fields = read_schema(self, props, _LIGHT_CLASS["directional"])
            self.direction = dr.normalize(self.direction)
            self.parameters_changed()


    class CourseAmbient(_CourseEmitter):
        _fields = ("radiance",)

        def __init__(self, props: Any):
            super().__init__(props)
            if "radiance" not in props:
                raise ValueError("property 'radiance' is required")
            self.radiance = mi.Color3f(props["radiance"])
            self.parameters_changed()


    class CourseLights(_CourseEmitter):
        """Many point and directional lights as one table (``course_lights``).

        Properties: ``position`` (an N×3 tensor: a point light's position, or the direction
        a directional light travels), ``intensity`` (N×3), ``point`` (N: 1 for a point light,
        0 for a directional one) and ``inverse_square`` (N: 1 for 1/r² falloff). ``position``
        and ``intensity`` are exposed as differentiable flat arrays. A few hundred bytes per
        light instead of the ~16 KB of one Mitsuba object per light.
        """

        _fields = ("position", "intensity")

        def __init__(self, props: Any):
            super().__init__(props)
            for key in ("position", "intensity", "point", "inverse_square"):
                if key not in props:
                    raise ValueError(f"property {key!r} is required")
            self.position = mi.Float(dr.ravel(props["position"].array))
            self.intensity = mi.Float(dr.ravel(props["intensity"].array))
            self.point = mi.UInt32(props["point"].array)
            self.inverse_square = mi.UInt32(props["inverse_square"].array)
            self.count = dr.width(self.point)
            if (dr.width(self.position), dr.width(self.intensity)) != (3 * self.count,) * 2:
                raise ValueError("position and intensity need 3 values per light")
            self.parameters_changed()

    def local(glossy: bool) -> Any:
        return lambda props: CourseLocal(props, glossy=glossy)

    bsdfs = {"diffuse": local(False), "blinn_phong": local(True),
             "perfect_specular": CourseMirror, "specular_refraction": CourseGlass,
             "emissive": CourseEmissive}
    emitters = {"point": CoursePoint, "directional": CourseDirectional}
    return Plugins(
        CourseBSDF, CourseLights, CoursePoint, CourseDirectional, CourseAmbient,
        bsdfs={MATERIAL_PLUGINS[t]: make for t, make in bsdfs.items()},
        emitters={**{LIGHT_PLUGINS[t]: make for t, make in emitters.items()},
                  "course_ambient": CourseAmbient, "course_lights": CourseLights})


class Plugins(NamedTuple):
    """One variant's plugin classes, and the constructors rtfit registers by name."""

    bsdf: type  # base of every course material
    lights: type  # ``course_lights``
    point: type
    directional: type
    ambient: type
    bsdfs: dict[str, Any]
    emitters: dict[str, Any]


_CLASSES: dict[str, Plugins] = {}


def classes(variant: str | None = None) -> Plugins:
    """The plugin classes of ``variant`` (default: the current one), built once per variant."""
    return _mitsuba.per_variant(_CLASSES, _make_classes, "rtfit's plugins", variant)


def register() -> None:
    """Register rtfit's BSDF and emitter plugins for the current Mitsuba variant."""
    plugins = classes()
    for name, make in plugins.bsdfs.items():
        mi.register_bsdf(name, make)
    for name, make in plugins.emitters.items():
        mi.register_emitter(name, make)
    schlick_bsdf.register()
