"""Fitted parameters: names with selectors, bounds, starting values, reparameterisation.

A request names a fittable scene parameter (scenes/README.md §4.2,
:meth:`rtfit.scene.Scene.parameters`), optionally with a selector; each request becomes
one or more fitted scalars:

========================  ==================================================================
request                   fitted scalars
========================  ==================================================================
``glass.eta``             ``glass.eta``
``sphere0.center``        ``sphere0.center:x``, ``sphere0.center:y``, ``sphere0.center:z``
``sphere0.center:z``      ``sphere0.center:z`` (the other components keep their values)
``mirror.kr``             ``mirror.kr:r``, ``mirror.kr:g``, ``mirror.kr:b``
``mirror.kr:grey``        ``mirror.kr:grey``: one value shared by the three channels
``plane0.normal``         the two components other than the largest one (a direction has
                          two degrees of freedom; it is normalised after each change)
========================  ==================================================================

A fitted scalar's name is itself a valid request, so a result's names can be passed
back as ``params``, ``init`` or ``bounds`` keys.

Constraints are reparameterisations, never clipping: the solver works on an unconstrained
u and the physical value is ``lo + (hi − lo)·sigmoid(u)`` (two bounds), ``lo + softplus(u)``
(a lower bound), ``hi − softplus(−u)`` (an upper bound) or u (none). The default bounds
are the schema's (:class:`rtfit.scene.Bounds`): η > 1, kr in [0, 1], colours ≥ 0, radius
and other positive sizes > 0, fovy in (0, 180), positions free.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rtfit import scene as sc
from rtfit.errors import ParameterError

# starting values this close to a finite bound are moved inside (u would be infinite;
# nearer, a value exponential in u moves too little for any step the solver may take)
_INSIDE = 1e-2


@dataclass(frozen=True)
class FitParameter:
    """One fitted scalar ``name`` (``sphere0.center:x``): the ``components`` of the scene
    parameter ``source`` it sets (all three for ``:grey``, ``()`` for a scalar), the bounds
    of its physical value, the source's ``attribute`` (``eta``, ``center`` …) and value
    ``kind`` (``vec3``, ``rgb`` …); ``unit``: the source is a direction (normalised)."""

    name: str
    source: str
    components: tuple[int, ...]
    lo: float
    hi: float
    attribute: str
    kind: str
    unit: bool = False

    @property
    def is_eta(self) -> bool:
        return self.attribute == "eta"


def valid_names(scene: sc.Scene) -> list[str]:
    """Every request the scene accepts, without and with selectors."""
    return [n for name, p in scene.parameters().items()
            for n in (name, *(f"{name}:{s}" for s in p.kind.selectors))]


def _unknown(request: str, scene: sc.Scene) -> ParameterError:
    near = difflib.get_close_matches(request, valid_names(scene), n=1, cutoff=0.6)
    hint = f"; did you mean {near[0]!r}? " if near else "; "
    listed = ", ".join(scene.parameters()) or "(none)"
    return ParameterError(f"unknown parameter {request!r}{hint}valid parameters of this "
                          f"scene: {listed} (vec3 take :x :y :z, rgb :r :g :b :grey)")


def _is_unit(scene: sc.Scene, p: sc.Parameter) -> bool:
    if not p.owner or p.owner == "camera":
        return False
    spec = sc.schema(type(scene.owner(p.owner))).get(p.attribute)
    return bool(spec is not None and spec.unit)


def resolve(scene: sc.Scene, requests: Sequence[str] | str,
            bounds: Mapping[str, tuple[float | None, float | None]] | None = None
            ) -> tuple[FitParameter, ...]:
    """Parameter requests as fitted scalars (the module docstring); ``bounds``
    ``{request or scalar: (lo, hi)}`` replace the defaults, ``None`` leaving a side open.

    Raises:
        ParameterError: an unknown name (with the valid ones and the nearest), a selector
            the value lacks, a request given twice, a material no object uses, bad bounds.
    """
    requests = [str(r).strip() for r in ([requests] if isinstance(requests, str) else requests)]
    if (twice := next((r for i, r in enumerate(requests) if r in requests[:i]), None)) is not None:
        raise ParameterError(f"parameter {twice} is given twice; give it once")
    if not requests:
        raise ParameterError("no parameters to fit; name at least one, e.g. glass.eta")
    table = scene.parameters()
    used = {o.material for o in scene.objects}
    out: list[FitParameter] = []
    for request in requests:
        name, _, selector = request.partition(":")
        if (p := table.get(name)) is None:
            raise _unknown(request, scene)
        if p.owner and p.owner != "camera" and p.owner not in used and isinstance(
                scene.owner(p.owner), sc.MATERIAL_CLASSES):
            raise ParameterError(f"{request}: no object uses material {p.owner!r}, so no "
                                 f"image can constrain it")
        out += _expand(scene, p, request, selector)
    _check_overlap(out)
    if bounds is not None and not isinstance(bounds, Mapping):
        raise ParameterError(f"bounds must map parameter names to (lo, hi) "
                             f"({{'glass.eta': (1.2, 2.0)}}), not {type(bounds).__name__}")
    bounds = bounds or {}
    _only_fitted("bounds", bounds, out, requests)
    return tuple(q if (b := bounds.get(q.name, bounds.get(q.source))) is None else _bounded(q, b)
                 for q in out)


def _expand(scene: sc.Scene, p: sc.Parameter, request: str, selector: str) -> list[FitParameter]:
    lo, hi = p.bounds.lo, p.bounds.hi
    selectors = p.kind.selectors
    unit = _is_unit(scene, p)

    def one(label: str, components: tuple[int, ...]) -> FitParameter:
        return FitParameter(label, p.name, components, lo, hi, p.attribute, p.kind.name, unit)

    if not selectors:
        if selector:
            raise ParameterError(f"{request!r}: {p.name} is a single number; it takes no selector")
        return [one(p.name, ())]
    if not selector:
        axes = list(range(3))
        if unit:  # a direction: hold its largest component, fit the other two
            axes.remove(max(range(3), key=lambda i: (abs(p.value[i]), -i)))
        return [one(f"{p.name}:{selectors[i]}", (i,)) for i in axes]
    if selector == "grey" and p.kind.name == "rgb":
        return [one(f"{p.name}:grey", (0, 1, 2))]
    if selector in selectors[:3]:
        return [one(f"{p.name}:{selector}", (selectors.index(selector),))]
    raise ParameterError(f"{request!r}: unknown selector {selector!r} for {p.name} "
                         f"({p.kind.name}); use one of "
                         f"{', '.join(':' + s for s in selectors)}")


def _check_overlap(params: list[FitParameter]) -> None:
    seen: dict[tuple[str, int], str] = {}
    for q in params:
        for c in q.components or (-1,):
            if (other := seen.get((q.source, c))) is not None:
                raise ParameterError(f"parameter {q.name} overlaps {other}; fit each value once")
            seen[(q.source, c)] = q.name


def _bounded(q: FitParameter, b: Any) -> FitParameter:
    try:
        lo, hi = b
        lo = -math.inf if lo is None else float(lo)
        hi = math.inf if hi is None else float(hi)
    except (TypeError, ValueError):
        raise ParameterError(f"bounds for {q.name} must be (lo, hi), not {b!r}") from None
    if math.isnan(lo) or math.isnan(hi) or not lo < hi:
        raise ParameterError(f"bounds for {q.name} must have lo < hi, not ({lo}, {hi})")
    return dataclasses.replace(q, lo=lo, hi=hi)


def _only_fitted(what: str, names: Iterable[str], params: Sequence[FitParameter],
                 also: Sequence[str] = ()) -> None:
    """Raise unless each of ``names`` is a fitted scalar, its source or one of ``also``."""
    known = {q.name for q in params} | {q.source for q in params} | set(also)
    if (name := next((n for n in names if n not in known), None)) is not None:
        raise ParameterError(f"{what} given for {name!r}, which is not fitted; fitted: "
                             f"{', '.join(q.name for q in params)}")


def component_value(value: Sequence[float], q: FitParameter) -> float:
    return float(np.mean([value[c] for c in q.components or (0,)]))


def initial_values(scene: sc.Scene, params: Sequence[FitParameter],
                   init: Mapping[str, Any] | None = None) -> np.ndarray:
    """Starting physical values: ``init`` (by fitted or source name; a source's is one
    number for all components or all 3) or the scene's.

    Raises:
        ParameterError: an init for a parameter not fitted, of the wrong length, not
            finite or outside the bounds.
    """
    table = scene.parameters()
    if init is not None and not isinstance(init, Mapping):
        raise ParameterError(f"init must map parameter names to values ({{'glass.eta': 1.4}}), "
                             f"not {type(init).__name__}")
    init = dict(init or {})
    _only_fitted("initial value", init, params)
    out = []
    for q in params:
        if q.name in init:
            value = _numbers(q.name, init[q.name], 1)[0]
        elif q.source in init:
            size = len(table[q.source].value)
            value = component_value(_numbers(q.source, init[q.source], size), q)
        else:
            value = _inside(q, component_value(table[q.source].value, q))
        if not q.lo <= value <= q.hi:
            raise ParameterError(f"initial {q.name} = {value:g} is outside its bounds "
                                 f"[{q.lo:g}, {q.hi:g}]")
        out.append(_inside(q, value))
    return np.asarray(out, dtype=np.float64)


def _numbers(name: str, value: Any, n: int) -> list[float]:
    try:
        arr = np.atleast_1d(np.asarray(value, dtype=np.float64)).ravel()
    except (TypeError, ValueError):
        raise ParameterError(f"initial value of {name} must be numbers, not {value!r}") from None
    if arr.size == 1 and n == 3:
        arr = np.repeat(arr, 3)
    if arr.size != n:
        raise ParameterError(f"initial value of {name} needs {n} number(s), not {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"initial value of {name} must be finite, not {value!r}")
    return [float(v) for v in arr]


def _inside(q: FitParameter, value: float) -> float:
    """A value on a finite bound, moved slightly inside."""
    eps = _INSIDE * (q.hi - q.lo)
    return float(_each([value], [q], lambda x, q: min(max(x, q.lo + eps), q.hi - eps),
                       lambda x, q: max(x, q.lo + _INSIDE * max(1.0, abs(q.lo))),
                       lambda x, q: min(x, q.hi - _INSIDE * max(1.0, abs(q.hi))))[0])


def scene_values(scene: sc.Scene, params: Sequence[FitParameter],
                 theta: Sequence[float]) -> dict[str, Any]:
    """``{source: full value}`` for :meth:`Scene.with_values` with the fitted scalars at θ."""
    table = scene.parameters()
    values: dict[str, list[float]] = {}
    for q, t in zip(params, theta, strict=True):
        v = values.setdefault(q.source, list(table[q.source].value))
        for c in q.components or (0,):
            v[c] = float(t)
    return {k: (v[0] if len(v) == 1 else tuple(v)) for k, v in values.items()}


# -- reparameterisation ---------------------------------------------------------------------


def _each(x: np.ndarray, params: Sequence[FitParameter], both: Any, low: Any, high: Any,
          free: Any = None) -> np.ndarray:
    """``f(x, q)`` for each value, ``f`` chosen by which of its bounds are finite (``free``,
    or the value itself, for none)."""
    out = np.empty(len(params))
    for i, (xi, q) in enumerate(zip(np.asarray(x, dtype=np.float64), params, strict=True)):
        lo, hi = math.isfinite(q.lo), math.isfinite(q.hi)
        f = both if lo and hi else low if lo else high if hi else free
        out[i] = xi if f is None else f(xi, q)
    return out


def to_physical(u: np.ndarray, params: Sequence[FitParameter]) -> np.ndarray:
    """Physical values from unconstrained ``u``."""
    return _each(u, params, lambda u, q: q.lo + (q.hi - q.lo) * _sigmoid(u),
                 lambda u, q: q.lo + _softplus(u), lambda u, q: q.hi - _softplus(-u))


def to_unconstrained(x: np.ndarray, params: Sequence[FitParameter]) -> np.ndarray:
    """The inverse of :func:`to_physical` (values strictly inside their bounds)."""
    return _each(x, params, _logit, lambda x, q: _softplus_inv(max(x - q.lo, 1e-300)),
                 lambda x, q: -_softplus_inv(max(q.hi - x, 1e-300)))


def derivative(u: np.ndarray, params: Sequence[FitParameter]) -> np.ndarray:
    """dθ/du of :func:`to_physical` at ``u``."""
    return _each(u, params, lambda u, q: (q.hi - q.lo) * _sigmoid(u) * (1 - _sigmoid(u)),
                 lambda u, q: _sigmoid(u), lambda u, q: _sigmoid(-u), lambda u, q: 1.0)


def _logit(x: float, q: FitParameter) -> float:
    # a value the sigmoid rounded onto its bound stays a finite u
    t = min(max((x - q.lo) / (q.hi - q.lo), 1e-15), 1 - 1e-15)
    return math.log(t) - math.log1p(-t)


def _sigmoid(u: float) -> float:
    return 0.5 * (math.tanh(0.5 * u) + 1.0)


def _softplus(u: float) -> float:
    return float(np.logaddexp(u, 0.0))


def _softplus_inv(y: float) -> float:
    # log(exp(y) − 1), stable for small and large y
    return y + math.log(-math.expm1(-y)) if y < 30 else y
