"""Reflection, refraction and Fresnel as in the course handout (equations 1-13): one home.

Every optical rule rtfit uses lives here once: the integrator traces these functions
into its kernel, the ``course_glass`` and ``course_schlick_dielectric`` BSDFs call them,
and the comparison figures evaluate them in float64 NumPy. They accept Dr.Jit arrays
or NumPy arrays (and Python floats). ``d`` is the unit ray direction (the handout's L),
``N`` the unit geometric normal, ``n`` the relative index of refraction.

The entering/exiting test: a ray *leaves* the object when d·N > 0 — equivalently,
the cosine ``-d·N`` on the incident side is negative. A ray with d·N = 0 (exactly
tangent) counts as entering, here and in every caller.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np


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


def _dot(a: Any, b: Any) -> Any:
    if _is_drjit(a, b):
        import drjit as dr

        return dr.dot(a, b)
    return np.sum(np.asarray(a) * np.asarray(b), axis=-1)


def reflect(d: Any, N: Any) -> Any:
    """Mirror direction R = d − 2 (d·N) N (eq. 1); the mirror rule reflects about N."""
    return d - 2.0 * _dot(d, N) * N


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
    return relative_index(eta, out), _where(out, -N, N)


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
    return (d + (c - g) * N) / n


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
        tiny = 1e-30
        F = fresnel_exact(n, c + tiny, g + tiny)
    else:
        raise ValueError(f"fresnel must be schlick or exact, not {mode!r}")
    return _where(tir, 1.0, F)
