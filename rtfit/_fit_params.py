"""Fit parameters: names, channels, initial values and constraint reparameterisations.

A parameter request is ``MATERIAL.ATTRIBUTE`` (or ``lightN.intensity``), optionally
with a channel selector for RGB attributes:

=====================  ==========================================================
request                fitted values
=====================  ==========================================================
``glass.eta``          one scalar
``mirror.kr``          three: ``mirror.kr[r]``, ``mirror.kr[g]``, ``mirror.kr[b]``
``mirror.kr:grey``     one value shared by the three channels (``:gray`` too)
``mirror.kr:g``        one channel; the others keep their values
=====================  ==========================================================

Constraints are reparameterisations, never clipping: the solver works on an
unconstrained u and the physical value is ``lo + (hi - lo) * sigmoid(u)`` (two
bounds), ``lo + softplus(u)`` (a lower bound), ``hi - softplus(-u)`` style (an upper
bound) or ``u`` (none). Defaults: η > 1, kr in [0, 1], every other colour and
intensity ≥ 0, shininess > 0.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rtfit.errors import ParameterError
from rtfit.scene import Scene

CHANNELS = ("r", "g", "b")
GREY = ("grey", "gray")

# attribute -> (is_rgb, default bounds)
_INF = math.inf
_ATTRIBUTES: dict[str, dict[str, tuple[bool, tuple[float, float]]]] = {
    "diffuse": {"kd": (True, (0.0, _INF)), "ka": (True, (0.0, _INF)),
                "kd2": (True, (0.0, _INF))},
    "blinn_phong": {"kd": (True, (0.0, _INF)), "ks": (True, (0.0, _INF)),
                    "shininess": (False, (0.0, _INF)), "ka": (True, (0.0, _INF)),
                    "kd2": (True, (0.0, _INF))},
    "perfect_specular": {"kr": (True, (0.0, 1.0))},
    "specular_refraction": {"eta": (False, (1.0, _INF))},
    "emissive": {"radiance": (True, (0.0, _INF)), "radiance2": (True, (0.0, _INF))},
}
_LIGHT = {"intensity": (True, (0.0, _INF))}
_NAME = re.compile(r"^(?P<key>[A-Za-z_][A-Za-z0-9_-]*\.[A-Za-z_][A-Za-z0-9_]*)"
                   r"(?::(?P<sel>[A-Za-z]+))?$")
# keep initial values this far inside a finite bound (relative to the range, or absolute)
_INSIDE = 1e-4


@dataclass(frozen=True)
class Attribute:
    """One fittable scene coefficient (a key of ``mi.traverse``)."""

    key: str  # "glass.eta", "mirror.kr", "light0.intensity"
    rgb: bool
    bounds: tuple[float, float]
    value: tuple[float, ...]  # the scene's value (3 for RGB)


@dataclass(frozen=True)
class Param:
    """One fitted scalar: which attribute, which channels it drives, and its bounds.

    Attributes:
        name: the reported name (``glass.eta``, ``mirror.kr[g]``, ``mirror.kr:grey``).
        key: the ``mi.traverse`` key it sets.
        channels: channel indices it sets (``()`` for a scalar attribute).
        lo, hi: the bounds of the physical value.
    """

    name: str
    key: str
    channels: tuple[int, ...]
    lo: float
    hi: float

    @property
    def is_eta(self) -> bool:
        return self.key.endswith(".eta")


def _default_value(material: Any, attr: str) -> tuple[float, ...] | None:
    if attr == "kd2":
        checker = getattr(material, "checker", None)
        return None if checker is None else tuple(checker.color2)
    if attr == "radiance2":
        checker = getattr(material, "checker", None)
        return None if checker is None else tuple(checker.color2)
    if attr == "ka":  # a ka left out follows kd and is not a coefficient of its own
        return None if material.ka is None else tuple(material.ka)
    value = getattr(material, attr)
    return (float(value),) if isinstance(value, int | float) else tuple(value)


def scene_attributes(scene: Scene) -> dict[str, Attribute]:
    """Every fittable attribute of ``scene``, keyed ``MATERIAL.ATTRIBUTE`` in file order."""
    out: dict[str, Attribute] = {}
    for m in scene.materials:
        for attr, (rgb, bounds) in _ATTRIBUTES.get(m.type, {}).items():
            value = _default_value(m, attr)
            if value is None:
                continue
            key = f"{m.name}.{attr}"
            out[key] = Attribute(key, rgb, bounds, tuple(float(v) for v in value))
    for i, light in enumerate(scene.lights):
        for attr, (rgb, bounds) in _LIGHT.items():
            key = f"light{i}.{attr}"
            out[key] = Attribute(key, rgb, bounds, tuple(float(v) for v in light.intensity))
    return out


def _valid_list(attributes: Mapping[str, Attribute]) -> str:
    names = [k + (" (RGB; :grey or :r/:g/:b)" if a.rgb else "") for k, a in attributes.items()]
    return ", ".join(names) if names else "(none: the scene has no materials or lights)"


def resolve(scene: Scene, requests: Sequence[str],
            bounds: Mapping[str, tuple[float | None, float | None]] | None = None,
            available: set[str] | None = None) -> list[Param]:
    """Turn parameter requests into fitted scalars.

    Args:
        scene: the scene whose materials and lights are fitted.
        requests: names such as ``"glass.eta"``, ``"mirror.kr"``, ``"mirror.kr:grey"``.
        bounds: optional ``{name: (lo, hi)}`` overriding the default bounds; ``name`` is
            an attribute (``"glass.eta"``) or one fitted name (``"mirror.kr[g]"``);
            ``None`` leaves that side unbounded.
        available: the keys the Mitsuba scene exposes (a sanity check), or None.

    Raises:
        ParameterError: an unknown or malformed name (the message lists the valid ones),
            a repeated parameter, or bad bounds.
    """
    if isinstance(requests, str):
        requests = [requests]
    if not requests:
        raise ParameterError("no parameters to fit; name at least one, e.g. glass.eta")
    attributes = scene_attributes(scene)
    if available is not None:
        attributes = {k: a for k, a in attributes.items() if k in available}
    params: list[Param] = []
    for request in requests:
        m = _NAME.match(str(request).strip())
        key = m.group("key") if m else None
        if key not in attributes:
            raise ParameterError(
                f"unknown parameter {request!r}; valid parameters of this scene: "
                f"{_valid_list(attributes)}")
        attr = attributes[key]
        sel = (m.group("sel") or "").lower() if m else ""
        lo, hi = attr.bounds
        if not attr.rgb:
            if sel:
                raise ParameterError(f"{request!r}: {key} is a scalar; it takes no "
                                     f"channel selector")
            params.append(Param(key, key, (), lo, hi))
        elif not sel:
            params += [Param(f"{key}[{c}]", key, (i,), lo, hi) for i, c in enumerate(CHANNELS)]
        elif sel in GREY:
            params.append(Param(f"{key}:grey", key, (0, 1, 2), lo, hi))
        elif sel in CHANNELS:
            params.append(Param(f"{key}[{sel}]", key, (CHANNELS.index(sel),), lo, hi))
        else:
            raise ParameterError(f"{request!r}: unknown channel selector {sel!r}; use "
                                 f":grey or one of :r, :g, :b")
    _check_overlap(params)
    return _apply_bounds(params, bounds or {})


def _check_overlap(params: list[Param]) -> None:
    seen: dict[tuple[str, int], str] = {}
    for p in params:
        for c in p.channels or (-1,):
            other = seen.get((p.key, c))
            if other is not None:
                raise ParameterError(f"parameter {p.name} overlaps {other}; fit each "
                                     f"coefficient once")
            seen[(p.key, c)] = p.name


def _apply_bounds(params: list[Param],
                  bounds: Mapping[str, tuple[float | None, float | None]]) -> list[Param]:
    names = {p.name for p in params} | {p.key for p in params}
    for name in bounds:
        if name not in names:
            raise ParameterError(f"bounds given for {name!r}, which is not fitted; fitted: "
                                 f"{', '.join(p.name for p in params)}")
    out = []
    for p in params:
        b = bounds.get(p.name, bounds.get(p.key))
        if b is None:
            out.append(p)
            continue
        try:
            lo, hi = b
            lo = -_INF if lo is None else float(lo)
            hi = _INF if hi is None else float(hi)
        except (TypeError, ValueError):
            raise ParameterError(f"bounds for {p.name} must be (lo, hi), got {b!r}") from None
        if math.isnan(lo) or math.isnan(hi) or not lo < hi:
            raise ParameterError(f"bounds for {p.name} must have lo < hi, got ({lo}, {hi})")
        out.append(Param(p.name, p.key, p.channels, lo, hi))
    return out


def initial_values(scene: Scene, params: Sequence[Param],
                   init: Mapping[str, Any] | None) -> np.ndarray:
    """Initial physical values: ``init`` (by fitted name or attribute) or the scene's.

    An RGB attribute's init may be one number (all channels) or three.

    Raises:
        ParameterError: an init for a parameter that is not fitted, a value of the
            wrong length, a non-finite value, or one outside the parameter's bounds.
    """
    attributes = scene_attributes(scene)
    init = dict(init or {})
    names = {p.name for p in params} | {p.key for p in params}
    for name in init:
        if name not in names:
            raise ParameterError(f"initial value given for {name!r}, which is not fitted; "
                                 f"fitted: {', '.join(p.name for p in params)}")
    out = []
    for p in params:
        if p.name in init:
            values = _as_values(p.name, init[p.name], 1)
            value = values[0]
        elif p.key in init:
            values = _as_values(p.key, init[p.key], 3 if attributes[p.key].rgb else 1)
            value = float(np.mean([values[c] for c in p.channels])) if p.channels else values[0]
        else:
            v = attributes[p.key].value
            value = float(np.mean([v[c] for c in p.channels])) if p.channels else v[0]
            value = _inside(p, value)
        if not p.lo <= value <= p.hi:
            raise ParameterError(f"initial {p.name} = {value:g} is outside its bounds "
                                 f"[{p.lo:g}, {p.hi:g}]")
        out.append(_inside(p, value))
    return np.asarray(out, dtype=np.float64)


def _as_values(name: str, value: Any, n: int) -> list[float]:
    arr = np.atleast_1d(np.asarray(value, dtype=np.float64)).ravel()
    if arr.size == 1 and n == 3:
        arr = np.repeat(arr, 3)
    if arr.size != n:
        raise ParameterError(f"initial value of {name} needs {n} number(s), got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"initial value of {name} must be finite, got {value!r}")
    return [float(v) for v in arr]


def _inside(p: Param, value: float) -> float:
    """Move a value that sits on a finite bound slightly inside (u would be infinite)."""
    if math.isfinite(p.lo) and math.isfinite(p.hi):
        eps = _INSIDE * (p.hi - p.lo)
        return min(max(value, p.lo + eps), p.hi - eps)
    if math.isfinite(p.lo):
        return max(value, p.lo + _INSIDE * max(1.0, abs(p.lo)))
    if math.isfinite(p.hi):
        return min(value, p.hi - _INSIDE * max(1.0, abs(p.hi)))
    return value


# -- reparameterisation (JAX and NumPy) -------------------------------------------------------


def to_physical(u: Any, params: Sequence[Param], xp: Any = np) -> Any:
    """Physical values from unconstrained ``u`` (``xp`` is numpy or jax.numpy)."""
    out = []
    for i, p in enumerate(params):
        ui = u[i]
        if math.isfinite(p.lo) and math.isfinite(p.hi):
            out.append(p.lo + (p.hi - p.lo) * _sigmoid(ui, xp))
        elif math.isfinite(p.lo):
            out.append(p.lo + _softplus(ui, xp))
        elif math.isfinite(p.hi):
            out.append(p.hi - _softplus(-ui, xp))
        else:
            out.append(ui)
    return xp.stack(out) if out else xp.zeros(0)


def to_unconstrained(x: np.ndarray, params: Sequence[Param]) -> np.ndarray:
    """The inverse of :func:`to_physical` (values must lie strictly inside their bounds)."""
    out = []
    for xi, p in zip(np.asarray(x, dtype=np.float64), params, strict=True):
        if math.isfinite(p.lo) and math.isfinite(p.hi):
            t = (xi - p.lo) / (p.hi - p.lo)
            out.append(math.log(t) - math.log1p(-t))
        elif math.isfinite(p.lo):
            out.append(_softplus_inv(xi - p.lo))
        elif math.isfinite(p.hi):
            out.append(-_softplus_inv(p.hi - xi))
        else:
            out.append(float(xi))
    return np.asarray(out, dtype=np.float64)


def derivative(u: np.ndarray, params: Sequence[Param]) -> np.ndarray:
    """dθ/du of :func:`to_physical` at ``u`` (NumPy)."""
    out = []
    for ui, p in zip(np.asarray(u, dtype=np.float64), params, strict=True):
        if math.isfinite(p.lo) and math.isfinite(p.hi):
            s = _sigmoid(ui, np)
            out.append((p.hi - p.lo) * s * (1 - s))
        elif math.isfinite(p.lo):
            out.append(_sigmoid(ui, np))
        elif math.isfinite(p.hi):
            out.append(_sigmoid(-ui, np))
        else:
            out.append(1.0)
    return np.asarray(out, dtype=np.float64)


def _sigmoid(u: Any, xp: Any) -> Any:
    return 0.5 * (xp.tanh(0.5 * u) + 1.0)


def _softplus(u: Any, xp: Any) -> Any:
    return xp.logaddexp(u, 0.0)


def _softplus_inv(y: float) -> float:
    # log(exp(y) - 1), stable for small and large y
    return y + math.log(-math.expm1(-y)) if y < 30 else y
