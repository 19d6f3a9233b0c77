"""rtfit's Mitsuba plugins: the course materials (BSDFs) and lights (emitters).

Their coefficients are differentiable Dr.Jit variables exposed to ``mi.traverse``
under the names of the .cfg (``glass.eta``, ``mirror.kr``, ``floor.kd``,
``light0.intensity``). The ``course`` integrator reads them directly; the BSDFs
also implement ``eval``/``sample`` so that stock integrators can render them
(Lambertian local materials, delta mirror, delta Schlick dielectric).

=====================  ====================================================
plugin                 properties (all differentiable)
=====================  ====================================================
course_diffuse         kd, [ka], [kd2, check_size]
course_blinn_phong     kd, ks, shininess, [ka], [kd2, check_size]
course_mirror          kr
course_glass           eta
course_emissive        radiance, [radiance2, check_size]
course_point           position, intensity, falloff ("none" | "inverse_square")
course_directional     direction, intensity
course_ambient         radiance
=====================  ====================================================
"""

from __future__ import annotations

from typing import Any

import drjit as dr
import mitsuba as mi

from rtfit import optics

# Type codes shared with the integrator.
EMISSIVE, LOCAL, MIRROR, GLASS = 0, 1, 2, 3


def _rgb(props: Any, name: str, default: Any = None) -> Any:
    if name not in props:
        if default is None:
            raise ValueError(f"property {name!r} is required")
        return mi.Color3f(default)
    return mi.Color3f(props[name])


def _float(props: Any, name: str, default: float | None = None) -> Any:
    if name not in props:
        if default is None:
            raise ValueError(f"property {name!r} is required")
        return mi.Float(default)
    return mi.Float(props[name])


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


class _CourseBSDF(mi.BSDF):
    code = LOCAL
    _fields: tuple[str, ...] = ()

    def __init__(self, props: Any):
        mi.BSDF.__init__(self, props)
        self.m_flags = mi.BSDFFlags.Empty
        self.m_components = [mi.BSDFFlags.Empty]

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


class CourseLocal(_CourseBSDF):
    """Local illumination (diffuse or Blinn-Phong); Lambertian ``kd`` for stock integrators."""

    def __init__(self, props: Any, glossy: bool):
        super().__init__(props)
        self.glossy = glossy
        self.kd = _rgb(props, "kd")
        fields = ["kd"]
        if glossy:
            self.ks = _rgb(props, "ks")
            self.shininess = _float(props, "shininess")
            fields += ["ks", "shininess"]
        self.ka_follows_kd = "ka" not in props
        if not self.ka_follows_kd:
            self.ka = _rgb(props, "ka")
            fields.append("ka")
        self.has_checker = "kd2" in props
        if self.has_checker:
            self.kd2 = _rgb(props, "kd2")
            self.check_size = _float(props, "check_size")
            fields += ["kd2", "check_size"]
        self._fields = tuple(fields)
        self.parameters_changed()
        self.m_flags = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide
        self.m_components = [self.m_flags]

    def albedo(self, si: Any) -> Any:
        """kd, or the checker colour of the cell at ``si.uv``."""
        if not self.has_checker:
            return self.kd
        return dr.select(checker_odd(si.uv, self.check_size), self.kd2, self.kd)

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


class CourseMirror(_CourseBSDF):
    """Perfect mirror I = kr ⊙ Ir."""

    code = MIRROR
    _fields = ("kr",)

    def __init__(self, props: Any):
        super().__init__(props)
        self.kr = _rgb(props, "kr")
        self.parameters_changed()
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


class CourseGlass(_CourseBSDF):
    """Specular refraction with the outside at index 1 (handout eqs. 4-13)."""

    code = GLASS
    _fields = ("eta",)

    def __init__(self, props: Any):
        super().__init__(props)
        self.eta = _float(props, "eta")
        self.parameters_changed()
        self.m_flags = (mi.BSDFFlags.DeltaReflection | mi.BSDFFlags.DeltaTransmission
                        | mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
                        | mi.BSDFFlags.NonSymmetric)
        self.m_components = [mi.BSDFFlags.DeltaReflection, mi.BSDFFlags.DeltaTransmission]

    def sample(self, ctx, si, sample1, sample2, active=True):  # noqa: ANN001, ANN201
        # Local frame: the ray direction is d = -wi, the outward normal is +z.
        d = -si.wi
        n, N = optics.orient_for_refraction(d, mi.Vector3f(0, 0, 1), self.eta)
        c, g2 = optics.refraction_terms(d, N, n)
        tir = g2 <= 0
        g = dr.safe_sqrt(g2)
        F = dr.select(tir, 1.0, optics.fresnel_schlick(n, c))
        reflected = sample1 < F
        bs = dr.zeros(mi.BSDFSample3f)
        bs.wo = dr.select(reflected, optics.reflect(d, N), optics.refract(d, N, n, c, g))
        bs.pdf = dr.select(reflected, F, 1.0 - F)
        bs.eta = dr.select(reflected, 1.0, n)
        bs.sampled_type = dr.select(reflected, mi.UInt32(+mi.BSDFFlags.DeltaReflection),
                                    mi.UInt32(+mi.BSDFFlags.DeltaTransmission))
        bs.sampled_component = dr.select(reflected, mi.UInt32(0), mi.UInt32(1))
        return bs, mi.Color3f(dr.select(active, 1.0, 0.0))


class CourseEmissive(_CourseBSDF):
    """An emitting surface: shows ``radiance`` (or its checker) from both sides."""

    code = EMISSIVE

    def __init__(self, props: Any):
        super().__init__(props)
        self.radiance = _rgb(props, "radiance")
        fields = ["radiance"]
        self.has_checker = "radiance2" in props
        if self.has_checker:
            self.radiance2 = _rgb(props, "radiance2")
            self.check_size = _float(props, "check_size")
            fields += ["radiance2", "check_size"]
        self._fields = tuple(fields)
        self.parameters_changed()

    def emitted(self, si: Any) -> Any:
        if not self.has_checker:
            return self.radiance
        return dr.select(checker_odd(si.uv, self.check_size), self.radiance2, self.radiance)


def checker_odd(uv: Any, size: Any) -> Any:
    """True where cell (floor(u/size), floor(v/size)) has an odd index sum (SPEC 2.6)."""
    i = mi.Int32(dr.floor(uv.x / size))
    j = mi.Int32(dr.floor(uv.y / size))
    return ((i + j) & 1) != 0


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
    _fields = ("position", "intensity")

    def __init__(self, props: Any):
        super().__init__(props)
        self.position = mi.Point3f(props["position"])
        self.intensity = _rgb(props, "intensity")
        self.falloff = props.get("falloff", "none")
        if self.falloff not in ("none", "inverse_square"):
            raise ValueError(f"falloff must be 'none' or 'inverse_square', not {self.falloff!r}")
        self.parameters_changed()


class CourseDirectional(_CourseEmitter):
    _fields = ("direction", "intensity")

    def __init__(self, props: Any):
        super().__init__(props)
        self.direction = dr.normalize(mi.Vector3f(props["direction"]))
        self.intensity = _rgb(props, "intensity")
        self.parameters_changed()


class CourseAmbient(_CourseEmitter):
    _fields = ("radiance",)

    def __init__(self, props: Any):
        super().__init__(props)
        self.radiance = _rgb(props, "radiance")
        self.parameters_changed()


BSDFS = {
    "course_diffuse": lambda props: CourseLocal(props, glossy=False),
    "course_blinn_phong": lambda props: CourseLocal(props, glossy=True),
    "course_mirror": CourseMirror,
    "course_glass": CourseGlass,
    "course_emissive": CourseEmissive,
}
EMITTERS = {
    "course_point": CoursePoint,
    "course_directional": CourseDirectional,
    "course_ambient": CourseAmbient,
}


def register() -> None:
    """Register rtfit's BSDF and emitter plugins for the current Mitsuba variant."""
    for name, make in BSDFS.items():
        mi.register_bsdf(name, make)
    for name, make in EMITTERS.items():
        mi.register_emitter(name, make)
    try:
        from rtfit import schlick_bsdf
    except ImportError:
        return
    schlick_bsdf.register()
