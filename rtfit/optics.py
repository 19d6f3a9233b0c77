"""Reflection, refraction and Fresnel terms as in the course handout (equations 1-13).

Small Dr.Jit functions that work on any Dr.Jit vector types (and are traced into
the integrator's kernel). ``d`` is the unit ray direction (the handout's L), ``N``
the unit normal.
"""

from __future__ import annotations

from typing import Any

import drjit as dr


def reflect(d: Any, N: Any) -> Any:
    """Mirror direction R = d - 2 (d·N) N (handout eq. 1)."""
    return d - 2.0 * dr.dot(d, N) * N


def orient_for_refraction(d: Any, N: Any, eta: Any) -> tuple[Any, Any]:
    """The handout's entering/exiting test: the relative index n and the normal facing ``d``.

    Leaving the object (d·N > 0): n = 1/η and N ← −N; entering: n = η.
    """
    leaving = dr.dot(d, N) > 0
    n = dr.select(leaving, dr.rcp(eta), eta)
    N = dr.select(leaving, -N, N)
    return n, N


def refraction_terms(d: Any, N: Any, n: Any) -> tuple[Any, Any]:
    """c = −d·N (eq. 6) and g² = n² + c² − 1 (eq. 7); g² ≤ 0 means total internal reflection."""
    c = -dr.dot(d, N)
    g2 = dr.square(n) + dr.square(c) - 1.0
    return c, g2


def refract(d: Any, N: Any, n: Any, c: Any, g: Any) -> Any:
    """Transmitted direction T = (d + (c − g) N) / n (eq. 4)."""
    return (d + (c - g) * N) / n


def fresnel_schlick(n: Any, c: Any) -> Any:
    """Schlick's approximation F = r0 + (1 − r0)(1 − c)^5, r0 = ((n−1)/(n+1))² (eqs. 12, 13).

    ``c`` is the cosine on the incident side, as in the handout.
    """
    r0 = dr.square((n - 1.0) / (n + 1.0))
    m = 1.0 - c
    m2 = m * m
    return r0 + (1.0 - r0) * (m2 * m2 * m)


def fresnel_exact(n: Any, c: Any, g: Any) -> Any:
    """Unpolarised Fresnel reflectance F = ½[((c−g)/(c+g))² + ((n²c−g)/(n²c+g))²] (eq. 11)."""
    n2c = dr.square(n) * c
    return 0.5 * (dr.square((c - g) / (c + g)) + dr.square((n2c - g) / (n2c + g)))
