"""Reflection, refraction and Fresnel as in the course handout (equations 1-13): one home.

Every optical rule rtfit uses lives here once: the integrator traces these functions
into its kernel, the ``course_glass`` and ``course_schlick_dielectric`` BSDFs call them,
and the comparison figures evaluate them in float64 NumPy. :func:`glass_interface`
assembles them into the one glass rule all of these use. They accept Dr.Jit arrays
or NumPy arrays (and Python floats). ``d`` is the unit ray direction (the handout's L),
``N`` the unit geometric normal, ``n`` the relative index of refraction.

The entering/exiting test: a ray *leaves* the object when d·N > 0 — equivalently,
the cosine ``-d·N`` on the incident side is negative. A ray with d·N = 0 (exactly
tangent) counts as entering, here and in every caller.
"""

from __future__ import annotations

import sys
from typing import Any, NamedTuple

import numpy as np

#: Guards divisions by a quantity that can be exactly 0.
_TINY = 1e-30


def _is_drjit(*values: Any) -> bool:
    dr = sys.modules.get("drjit")
    return dr is not None and any(isinstance(v, dr.ArrayBase) for v in values)


def _where(cond: Any, a: Any, b: Any) -> Any:
    if _is_drjit(cond, a, b):
        import drjit as dr

        return dr.select(cond, a, b)
    return np.where(cond, a, b)


def _safe_sqrt(x: Any) -> Any:
    """√max(x, 0), with a finite derivative at 0 in Dr.Jit (``dr.safe_sqrt``)."""
    if _is_drjit(x):
        import drjit as dr

        return dr.safe_sqrt(x)
    return np.sqrt(np.maximum(x, 0.0))


def _per_ray(x: Any) -> Any:
    """A per-ray scalar ready to scale per-ray vectors (NumPy: a trailing axis)."""
    if _is_drjit(x) or np.ndim(x) == 0:
        return x
    return np.asarray(x)[..., None]


def _dot(a: Any, b: Any) -> Any:
    if _is_drjit(a, b):
        import drjit as dr

        return dr.dot(a, b)
    return np.sum(np.asarray(a) * np.asarray(b), axis=-1)


def _normalize(v: Any) -> Any:
    if _is_drjit(v):
        import drjit as dr

        return dr.normalize(v)
    v = np.asarray(v)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def reflect(d: Any, N: Any) -> Any:
    """Mirror direction R = d − 2 (d·N) N (eq. 1); the mirror rule reflects about N."""
    return d - 2.0 * _per_ray(_dot(d, N)) * N


def leaving(cos_incident: Any) -> Any:
    """The entering/exiting test on ``c = −d·N``: True where the ray leaves the object (c < 0)."""
    return cos_incident < 0


def relative_index(eta: Any, is_leaving: Any) -> Any:
    """n = 1/η when leaving the object into air, η when entering it (eqs. 4-7)."""
    return _where(is_leaving, 1.0 / eta, eta)


def orient_for_refraction(d: Any, N: Any, eta: Any) -> tuple[Any, Any]:
    """The handout's entering/exiting test: ``(n, N)`` with N turned to face the ray.

    Leaving the object (d·N > 0): n = 1/η and N ← −N; entering: n = η.
    """
    out = leaving(-_dot(d, N))
    return relative_index(eta, out), _where(_per_ray(out), -N, N)


def g_squared(n: Any, c: Any) -> Any:
    """g² = n² + c² − 1 (eq. 7) for the incident-side cosine c."""
    return n * n + c * c - 1.0


def refraction_terms(d: Any, N: Any, n: Any) -> tuple[Any, Any]:
    """c = −d·N (eq. 6) and g² (eq. 7), N facing the ray."""
    c = -_dot(d, N)
    return c, g_squared(n, c)


def total_internal_reflection(g2: Any) -> Any:
    """True where no refracted ray exists: g² ≤ 0."""
    return g2 <= 0


def refract(d: Any, N: Any, n: Any, c: Any, g: Any) -> Any:
    """Transmitted direction T = (d + (c − g) N) / n (eq. 4); unit length when d and N are."""
    return (d + _per_ray(c - g) * N) / _per_ray(n)


def schlick_r0(n: Any) -> Any:
    """Reflectance at normal incidence r0 = ((n − 1)/(n + 1))² (eq. 13)."""
    r = (n - 1.0) / (n + 1.0)
    return r * r


def fresnel_schlick(n: Any, c: Any) -> Any:
    """Schlick's F = r0 + (1 − r0)(1 − c)^5 (eq. 12), ``c`` the incident-side cosine."""
    r0 = schlick_r0(n)
    m = 1.0 - c
    m2 = m * m
    return r0 + (1.0 - r0) * (m2 * m2 * m)


def fresnel_exact(n: Any, c: Any, g: Any) -> Any:
    """Unpolarised F = ½[((c−g)/(c+g))² + ((n²c−g)/(n²c+g))²] (eq. 11), g = √g²."""
    a = (c - g) / (c + g)
    n2c = n * n * c
    b = (n2c - g) / (n2c + g)
    return 0.5 * (a * a + b * b)


def fresnel(mode: str, n: Any, c: Any, g2: Any) -> Any:
    """The reflected fraction F by ``mode`` (``"schlick"`` or ``"exact"``); 1 under TIR.

    ``c`` and ``g2`` come from :func:`refraction_terms`. Exact Fresnel guards its
    divisions at g = c = 0 (a tangent ray), where both rules give F = 1.
    """
    tir = total_internal_reflection(g2)
    if mode == "schlick":
        F = fresnel_schlick(n, c)
    elif mode == "exact":
        g = _safe_sqrt(g2)
        F = fresnel_exact(n, c + _TINY, g + _TINY)
    else:
        raise ValueError(f"fresnel must be schlick or exact, not {mode!r}")
    return _where(tir, 1.0, F)


class Interface(NamedTuple):
    """A ray meeting a glass surface (see :func:`glass_interface`)."""

    n: Any  # relative index crossed: η entering, 1/η leaving
    N: Any  # the normal turned to face the ray
    c: Any  # cosine on the incident side, −d·N
    g2: Any  # n² + c² − 1
    tir: Any  # total internal reflection: no refracted ray, F = 1
    F: Any  # reflected fraction
    R: Any  # mirror direction
    T: Any  # unit refracted direction (meaningless under TIR)


def glass_interface(d: Any, N: Any, eta: Any, mode: str) -> Interface:
    """The glass rule at one hit: orient, c and g², TIR, F (``mode``), then R and T.

    ``d`` is the unit ray direction, ``N`` the object's outward unit normal and
    ``eta`` its index (the outside is index 1); the light splits into F·R and (1 − F)·T.
    """
    n, N = orient_for_refraction(d, N, eta)
    c, g2 = refraction_terms(d, N, n)
    tir = total_internal_reflection(g2)
    F = fresnel(mode, n, c, g2)
    T = _normalize(refract(d, N, n, c, _safe_sqrt(g2)))
    return Interface(n, N, c, g2, tir, F, reflect(d, N), T)


def choice_weights(F: Any) -> tuple[Any, Any]:
    """Weights of a lobe chosen with probability F (reflection) or 1 − F (refraction).

    Both are 1 in value and carry F's and (1 − F)'s relative derivatives (F/F and
    (1 − F)/(1 − F), the denominators detached), so that a stochastic choice has the
    derivative of the F-weighted sum. For a Dr.Jit F that carries derivatives.
    """
    import drjit as dr

    Fd = dr.detach(F)
    one = type(F)(1.0)
    return (dr.replace_grad(one, F / dr.maximum(Fd, _TINY)),
            dr.replace_grad(one, (1.0 - F) / dr.maximum(1.0 - Fd, _TINY)))
