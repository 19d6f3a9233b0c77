"""``course_schlick_dielectric``: Mitsuba's smooth dielectric with the course's Schlick Fresnel.

A drop-in replacement for Mitsuba's stock ``dielectric`` BSDF that lets the
stock ``path`` integrator follow the course's Fresnel rule, so that integrator
and Fresnel differences can be told apart (``rtfit compare``).

.. list-table:: Plugin parameters
   :header-rows: 1

   * - Parameter
     - Type
     - Meaning
   * - ``eta``
     - float
     - relative index of refraction (interior / exterior); excludes the two below
   * - ``int_ior``
     - float or name
     - interior index (default ``bk7`` = 1.5046); names as in Mitsuba's IOR table
   * - ``ext_ior``
     - float or name
     - exterior index (default ``air`` = 1.000277, as in Mitsuba; rtfit
       passes ``eta`` so that the outside is index 1)
   * - ``specular_reflectance``, ``specular_transmittance``
     - texture
     - optional factors on the two lobes, as in the stock plugin (default 1)

Behaviour (the course's glass rule, with Mitsuba's conventions for everything else):

* In the local frame ``wi`` points away from the surface. ``cos θi ≥ 0`` means
  the light path is outside (entering): ``n = η``; otherwise it is inside
  (leaving): ``n = 1/η``. ``c = |cos θi|`` is the cosine on the incident side,
  as in the handout.
* ``g² = n² + c² − 1``; ``g² ≤ 0`` is total internal reflection (F = 1);
  otherwise ``F = r0 + (1 − r0)(1 − c)^5`` with ``r0 = ((n − 1)/(n + 1))²``.
  These rules are :mod:`rtfit.optics`', shared with the ``course`` integrator.
* ``sample()`` picks reflection when ``sample1 ≤ F`` (probability F) and
  transmission otherwise; both lobes are delta lobes, so ``eval()`` and
  ``pdf()`` are zero. The returned weight is the lobe factor (1 by default),
  exactly as in the stock plugin, *except*:
* **No η² radiance scaling.** Mitsuba's ``dielectric`` multiplies radiance
  transmitted into a denser medium by ``η_ti²`` (solid-angle compression);
  the course rule does not, and neither does this plugin (in either transport
  mode). For paths that enter and leave an object the factors cancel, so the
  difference shows only for paths that end inside glass (a camera inside an
  object, an emitter inside one); there, stock ``dielectric`` is ``η²`` (or
  ``1/η²``) times this plugin.
* ``bs.eta`` is the relative index crossed (``η`` entering, ``1/η`` leaving,
  1 on reflection), which the ``path`` integrator uses for Russian roulette.

``eta`` is exposed by ``mi.traverse`` as a differentiable ``mi.Float``
(the stock plugin keeps it as a non-differentiable scalar); the lobe choice
carries the Fresnel derivative through ``dr.replace_grad``, as the stock plugin
does for its exact Fresnel term.

Use it by name after :func:`register` (rtfit registers it whenever a Mitsuba
variant is set)::

    mi.load_dict({"type": "course_schlick_dielectric", "eta": 1.5})
"""

from __future__ import annotations

import math
from typing import Any

from rtfit import _mitsuba, modes, optics

PLUGIN_NAME = "course_schlick_dielectric"

# Mitsuba's IOR table (include/mitsuba/render/ior.h), so names mean the same here.
IOR_TABLE: dict[str, float] = {
    "vacuum": 1.0,
    "helium": 1.000036,
    "hydrogen": 1.000132,
    "air": 1.000277,
    "carbon dioxide": 1.00045,
    "water": 1.3330,
    "acetone": 1.36,
    "ethanol": 1.361,
    "carbon tetrachloride": 1.461,
    "glycerol": 1.4729,
    "benzene": 1.501,
    "silicone oil": 1.52045,
    "bromine": 1.661,
    "water ice": 1.31,
    "fused quartz": 1.458,
    "pyrex": 1.470,
    "acrylic glass": 1.49,
    "polypropylene": 1.49,
    "bk7": 1.5046,
    "sodium chloride": 1.544,
    "amber": 1.55,
    "pet": 1.5750,
    "diamond": 2.419,
}

_classes: dict[str, type] = {}


def schlick_fresnel(cos_theta_i: Any, eta: Any) -> tuple[Any, Any, Any, Any]:
    """The course's Schlick Fresnel term for a dielectric interface (Dr.Jit arrays).

    The rule is :func:`rtfit.optics.glass_interface` (entering/exiting test, relative
    index, TIR, Schlick) for a ray along the local z axis; this adds Mitsuba's
    conventions for the refracted cosine.

    Args:
        cos_theta_i: cosine between the incident direction ``wi`` (pointing
            away from the surface) and the front normal; negative inside.
        eta: relative index interior / exterior.

    Returns:
        ``(F, cos_theta_t, eta_it, eta_ti)`` like Mitsuba's ``mi.fresnel``:
        the reflected fraction (1 under total internal reflection), the signed
        cosine of the refracted direction, the relative index crossed and its
        reciprocal.
    """
    import drjit as dr
    import mitsuba as mi

    zero = dr.zeros(type(cos_theta_i), dr.width(cos_theta_i))
    glass = optics.glass_interface(mi.Vector3f(zero, zero, -cos_theta_i), mi.Vector3f(0, 0, 1),
                                   eta, modes.DEFAULT_FRESNEL)
    inside = optics.leaving(cos_theta_i)
    eta_ti = dr.rcp(glass.n)
    cos_t_abs = dr.safe_sqrt(glass.g2) * eta_ti  # |cos θt| = g / n
    cos_theta_t = dr.select(glass.tir, 0, dr.select(inside, cos_t_abs, -cos_t_abs))
    return glass.F, cos_theta_t, glass.n, eta_ti


def _read_ior(props: Any, mi: Any, name: str, default: float) -> float:
    if name not in props:
        return default
    kind = props.type(name)
    if kind in (mi.Properties.Type.Float, mi.Properties.Type.Integer):
        return float(props.get(name))
    if kind == mi.Properties.Type.String:
        key = str(props.get(name)).lower()
        if key not in IOR_TABLE:
            raise ValueError(
                f"{PLUGIN_NAME}: unknown {name} {key!r}; use a number or one of "
                + ", ".join(sorted(IOR_TABLE))
            )
        return IOR_TABLE[key]
    raise ValueError(f"{PLUGIN_NAME}: {name} must be a number or an IOR name")


def _relative_eta(props: Any, mi: Any) -> float:
    has_eta = "eta" in props
    if has_eta and ("int_ior" in props or "ext_ior" in props):
        raise ValueError(f"{PLUGIN_NAME}: give either eta or int_ior/ext_ior, not both")
    if has_eta:
        eta = _read_ior(props, mi, "eta", 1.5)
    else:
        int_ior = _read_ior(props, mi, "int_ior", IOR_TABLE["bk7"])
        ext_ior = _read_ior(props, mi, "ext_ior", IOR_TABLE["air"])
        if not (int_ior > 0 and ext_ior > 0):
            raise ValueError(f"{PLUGIN_NAME}: int_ior and ext_ior must be positive")
        eta = int_ior / ext_ior
    if not (math.isfinite(eta) and eta > 0):
        raise ValueError(f"{PLUGIN_NAME}: eta must be a positive finite number, got {eta}")
    return eta


def _make_class(mi: Any) -> type:
    """The plugin class for the current variant (``mi.BSDF`` differs per variant)."""
    import drjit as dr

    class CourseSchlickDielectric(mi.BSDF):
        """Smooth dielectric, Schlick Fresnel, no η² radiance scaling (see module docstring)."""

        def __init__(self, props: Any) -> None:
            mi.BSDF.__init__(self, props)
            self.m_eta = mi.Float(_relative_eta(props, mi))
            dr.make_opaque(self.m_eta)
            self.m_specular_reflectance = None
            self.m_specular_transmittance = None
            if "specular_reflectance" in props:
                self.m_specular_reflectance = props.get_texture("specular_reflectance", 1.0)
            if "specular_transmittance" in props:
                self.m_specular_transmittance = props.get_texture("specular_transmittance", 1.0)
            both = mi.BSDFFlags.FrontSide | mi.BSDFFlags.BackSide
            reflection = mi.BSDFFlags.DeltaReflection | both
            transmission = mi.BSDFFlags.DeltaTransmission | both
            self.m_components = [reflection, transmission]
            self.m_flags = reflection | transmission

        def sample(self, ctx, si, sample1, sample2, active=True):  # noqa: ANN001, ANN201
            has_r = ctx.is_enabled(mi.BSDFFlags.DeltaReflection, 0)
            has_t = ctx.is_enabled(mi.BSDFFlags.DeltaTransmission, 1)
            bs = dr.zeros(mi.BSDFSample3f)
            if not (has_r or has_t):
                return bs, mi.Spectrum(0.0)

            cos_theta_i = mi.Frame3f.cos_theta(si.wi)
            f, cos_theta_t, eta_it, eta_ti = schlick_fresnel(cos_theta_i, self.m_eta)
            t = 1 - f

            if has_r and has_t:
                selected_r = (sample1 <= f) & active
                bs.pdf = dr.detach(dr.select(selected_r, f, t))
                weight = mi.Spectrum(1.0)
                if dr.grad_enabled(f):  # carry dF/dη through the discrete lobe choice
                    r_diff, t_diff = optics.choice_weights(f)
                    weight = mi.Spectrum(dr.select(selected_r, r_diff, t_diff))
            else:
                selected_r = mi.Bool(has_r) & active
                bs.pdf = mi.Float(1.0)
                weight = mi.Spectrum(f if has_r else t)
            selected_t = ~selected_r & active

            bs.sampled_component = dr.select(selected_r, mi.UInt32(0), mi.UInt32(1))
            bs.sampled_type = dr.select(
                selected_r,
                mi.UInt32(int(mi.BSDFFlags.DeltaReflection)),
                mi.UInt32(int(mi.BSDFFlags.DeltaTransmission)),
            )
            bs.wo = dr.select(selected_r, mi.reflect(si.wi), mi.refract(si.wi, cos_theta_t, eta_ti))
            bs.eta = dr.select(selected_r, mi.Float(1.0), eta_it)
            if self.m_specular_reflectance is not None:
                weight = dr.select(
                    selected_r, weight * self.m_specular_reflectance.eval(si, selected_r), weight
                )
            if self.m_specular_transmittance is not None:
                weight = dr.select(
                    selected_t, weight * self.m_specular_transmittance.eval(si, selected_t), weight
                )
            # Course rule: no η² factor on transmission (the stock plugin has one).
            return bs, dr.select(active, weight, mi.Spectrum(0.0))

        def eval(self, ctx, si, wo, active=True):  # noqa: ANN001, ANN201
            return mi.Spectrum(0.0)

        def pdf(self, ctx, si, wo, active=True):  # noqa: ANN001, ANN201
            return mi.Float(0.0)

        def eval_pdf(self, ctx, si, wo, active=True):  # noqa: ANN001, ANN201
            return mi.Spectrum(0.0), mi.Float(0.0)

        def traverse(self, cb):  # noqa: ANN001, ANN201
            cb.put("eta", self.m_eta, mi.ParamFlags.Differentiable)
            if self.m_specular_reflectance is not None:
                cb.put("specular_reflectance", self.m_specular_reflectance,
                       mi.ParamFlags.Differentiable)
            if self.m_specular_transmittance is not None:
                cb.put("specular_transmittance", self.m_specular_transmittance,
                       mi.ParamFlags.Differentiable)

        def parameters_changed(self, keys):  # noqa: ANN001, ANN201
            if "eta" in keys:
                self.m_eta = mi.Float(self.m_eta)
                dr.make_opaque(self.m_eta)

        def to_string(self) -> str:
            return f"CourseSchlickDielectric[eta={dr.slice(self.m_eta, 0):.6g}]"

    return CourseSchlickDielectric


def register() -> None:
    """Register ``course_schlick_dielectric`` for the current Mitsuba variant.

    Does nothing when no variant is set. Safe to call again (the latest
    registration wins; the class is built once per variant).
    """
    import mitsuba as mi

    if mi.variant() is None:
        return
    cls = _mitsuba.per_variant(_classes, lambda: _make_class(mi), PLUGIN_NAME)
    mi.register_bsdf(PLUGIN_NAME, lambda props: cls(props))
