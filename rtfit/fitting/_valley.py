"""The valley search: the weakest direction of a fit settled by a many-pattern loss.

Where fitted parameters are strongly correlated (η, a sphere's distance and radius),
the image changes so little along their valley that a pixel-sampled model's staircase
(edges crossing its fixed sample positions) decides where Levenberg–Marquardt stops
along it, by the model's seed and by the start (``rtfit bench calibration``,
RESULTS.md §8). The Jacobian misjudges the valley too: its weakest column is the
small remainder of large ones (an FD secant's staircase, AD's edge terms' small errors).

So after the polish, with J = UΣVᵀ at its end point, the search walks the weakest
direction (the last column of V, in units t of the standard error J gives it) and
measures the *profile* there: each point is read off straight lines in t through the
re-solved points before it (the first, t = 0, is the polish's end), its other directions
re-solved once more (a Gauss–Newton step with J's strong part, on the polish's patterns),
and the loss there judged by ``valley_patterns`` patterns of its own (seeds
``rtfit.seeds.seed("valley", k, seed)``, so that the polish's staircase does not pull it
back), the strong part of the residual projected out and the patterns' spread debiased
(:meth:`Residual._loss`). Points ``SPACING`` apart, outwards from t = 0, are added until
the lowest one is inside and they reach where the parabola rises ``RISE`` above its vertex
on both sides.
The least-squares parabola through them gives the estimate (its vertex; the point there is
read off the straight lines through the re-solved points near it, not rendered) and two
error terms J does not know, which join the error bars (:meth:`Valley.extra_covariance`): the
profile's width (1/curvature, in units of J's variance along the direction) and the
vertex's scatter about the parabola (the judge's own staircase).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rtfit.fitting._model import region
from rtfit.fitting._residual import Residual
from rtfit.fitting._solve import Outcome, Step

# a fit searches its weakest direction when a pair of fitted parameters correlates beyond
# this (η and a sphere's radius do on the wrong-scene table, RESULTS.md §8)
CORRELATION = 0.95
SPACING = 6.0  # between profile points, in standard errors that J gives the direction
WINDOW = 3  # points within this many spacings of the lowest one shape the parabola
MAX_POINTS = 24
RISE = 4.0  # loss / σ² the parabola should rise across the points it is fitted to
MAX_REACH = 40.0


@dataclass(frozen=True)
class Valley:
    """What the valley search found: the new point ``y`` (the polish's coordinates), ``t`` units
    of ``direction`` (one standard error that the Jacobian gives the weakest direction) from the
    polish's end point, with the vertex's own scatter ``sigma_t`` (same units); the profile's
    ``curvature`` (1: as the Jacobian predicts) and its points ``(t, loss / σ²)``; the
    ``renders`` it made; ``strong``: the correction of the other directions (the polish's
    patterns) in standard errors at the points read off their neighbours, i.e. how far their
    re-solve is from settled, at ``y`` as read off the points near it."""

    y: np.ndarray
    t: float
    sigma_t: float
    curvature: float
    profile: tuple[tuple[float, float], ...]
    direction: np.ndarray
    renders: int
    strong: float

    def extra_covariance(self, scale: np.ndarray) -> np.ndarray:
        """Covariance (in the preconditioned problem's v = y/scale) to add to the
        Jacobian's: the profile's width beyond the one unit of t that J gives the
        direction, and the vertex's scatter."""
        d = self.direction / scale
        return (max(1.0 / self.curvature, 1.0) - 1.0 + self.sigma_t ** 2) * np.outer(d, d)


def correlated(jac: np.ndarray, p: int, limit: float = CORRELATION) -> bool:
    """Whether two of the fitted parameters (jac's first p columns) correlate beyond
    ``limit`` in (JᵀJ)⁻¹."""
    if p < 2:
        return False
    try:
        cov = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return False
    d = np.sqrt(np.abs(np.diag(cov)))
    with np.errstate(invalid="ignore", divide="ignore"):
        return bool(np.nanmax(np.abs(cov / np.outer(d, d))[:p, :p] - np.eye(p)) > limit)


def search(res: Residual, judge: Residual, outcome: Outcome,
           on_point: Callable[[Step], None] | None = None) -> Valley | None:
    """The valley search from the polish's end point (see the module docstring); None
    when there is no valley, a render fails, or the profile has no minimum within
    ``MAX_POINTS``.
    ``on_point`` is given each point of the profile as a (not accepted) step."""
    at = outcome.at
    if at is None or (jac := at.jacobian) is None or not correlated(jac, res.p):
        return None
    u_mat, s, vt = np.linalg.svd(jac, full_matrices=False)
    s2 = at.sigma2()
    if not (s[-1] > 0 and np.all(np.isfinite(s)) and s2 > 0):
        return None
    strong, s_strong, v_strong = u_mat[:, :-1], s[:-1], vt[:-1].T
    unit = math.sqrt(s2) / s[-1] * vt[-1]
    seen: dict[float, tuple[float, np.ndarray, float]] = {}  # t: loss, judged point, size
    floor: dict[float, tuple[np.ndarray, float]] = {}  # t: the polish's re-solved point, size

    def strong_step(values: list[np.ndarray]) -> np.ndarray:
        """The Gauss–Newton step of the strong directions for these patterns' residuals."""
        return -v_strong @ ((strong.T @ np.mean(values, axis=0)) / s_strong)

    def point(t: float) -> bool:
        """The point at t: read off the polish's re-solved points near it, re-solved once
        more with the polish's patterns, then judged (false: a render failed)."""
        y = outcome.y + t * unit if not floor else _on_lines(floor, t, window, unit)[0]
        if (out := res._patterns(y, jacobians=False)) is None:
            return False
        left = strong.T @ np.mean(out[0], axis=0)  # the correction, in standard errors
        y = y + strong_step(out[0])
        if (judged := judge._patterns(y, jacobians=False)) is None:
            return False
        projected = [v - strong @ (strong.T @ v) for v in judged[0]]
        size = math.sqrt(float(left @ left) / s2)
        seen[t] = (Residual._loss(projected) / s2, y + strong_step(judged[0]), size)
        floor[t] = (y, size)
        if on_point is not None:
            on_point(Step(len(seen), seen[t][0] * s2, seen[t][1], False))
        return True

    window = WINDOW * SPACING
    # the first point (re-solved from the polish's end, whose renders it has) is each
    # model's base: the points after it render the pixels that the steps change
    first = res._patterns(outcome.y, jacobians=False)
    if first is None:
        return None
    width, height = res.model.size
    changed = np.zeros(width * height, dtype=bool)
    changed[res.used[np.any(jac[:, :res.p] != 0, axis=1)] // 3] = True
    changed = changed.reshape(height, width)
    y0 = outcome.y + strong_step(first[0])
    res = res.with_model(res.model.with_region(region(changed, res.split(outcome.y)[0])))
    judge = judge.with_model(judge.model.with_region(region(changed, judge.split(y0)[0])))
    renders0 = judge.model.renders + res.model.renders
    # outwards from the polish's end, each point read off those before it
    if not all(point(k * SPACING) for k in (0, -1, 1, -2, 2)):
        return None
    while len(seen) <= MAX_POINTS:
        ts, i, fit = _around_lowest(seen, window)
        lo, hi = float(ts[0]), float(ts[-1])
        if i in (0, ts.size - 1) or fit is None or not lo <= fit[0] <= hi:
            # the lowest point at an end: beyond it; a dip of the judge's staircase, or a
            # minimum beyond the points: on both sides
            extend = (i != ts.size - 1, i != 0)
        else:
            vertex, var, curvature = fit
            # the parabola is judged where it rises RISE above its vertex, on both sides: a
            # flat profile needs points further out than the judge's staircase noise
            reach = min(math.sqrt(2 * RISE / curvature), MAX_REACH)
            extend = (vertex - reach < lo, vertex + reach > hi)
            if reach <= window + 1e-9 and not any(extend):
                break
            window = max(window, reach)
        if (extend[0] and not point(lo - SPACING)) or (extend[1] and not point(hi + SPACING)):
            return None
    else:
        return None
    y, strong_v = _on_lines({t: v[1:] for t, v in seen.items()}, vertex, window, unit)
    return Valley(y, float(vertex), math.sqrt(var), float(curvature),
                  tuple((float(t), float(seen[t][0])) for t in sorted(seen)), unit,
                  judge.model.renders + res.model.renders - renders0, strong_v)


def _on_lines(points: dict[float, tuple[np.ndarray, float]], t: float, window: float,
              unit: np.ndarray) -> tuple[np.ndarray, float]:
    """A point and a correction's size at ``t``, from ``points`` (t: point, size): straight
    lines in t fitted through those within ``window`` of it (through one: that point moved
    along ``unit``, its size kept)."""
    ts = np.array([s for s in sorted(points) if abs(s - t) <= window])
    x = np.stack([ts - t, np.ones_like(ts)], axis=1)[:, 1 if ts.size == 1 else 0:]
    ys = np.array([points[s][0] - s * unit for s in ts])
    sizes = np.array([points[s][1] for s in ts])
    return (np.linalg.lstsq(x, ys, rcond=None)[0][-1] + t * unit,
            max(float(np.linalg.lstsq(x, sizes, rcond=None)[0][-1]), 0.0))


def _around_lowest(seen: dict[float, tuple[float, np.ndarray, float]], window: float
                   ) -> tuple[np.ndarray, int, tuple[float, float, float] | None]:
    """The profile's points t in order, the lowest one's index, and :func:`_parabola`
    through the points within ``window`` of it (its vertex as a t)."""
    ts = np.array(sorted(seen))
    ls = np.array([seen[t][0] for t in ts])
    i = int(np.argmin(ls))
    centre = float(ts[i])
    near = np.abs(ts - centre) <= window
    fit = _parabola(ts[near] - centre, ls[near])
    return ts, i, None if fit is None else (centre + fit[0], fit[1], fit[2])


def _parabola(t: np.ndarray, loss: np.ndarray) -> tuple[float, float, float] | None:
    """The vertex of the least-squares parabola through (t, loss), the vertex's variance
    from the points' scatter about it, and the curvature; None unless it opens upwards."""
    if t.size < 4:
        return None
    x = np.stack([t * t, t, np.ones_like(t)], axis=1)
    coef, *_ = np.linalg.lstsq(x, loss, rcond=None)
    a, b, _ = coef
    if not a > 0:
        return None
    rest = loss - x @ coef
    cov = float(rest @ rest) / max(t.size - 3, 1) * np.linalg.inv(x.T @ x)
    g = np.array([b / (2 * a * a), -1 / (2 * a), 0.0])
    return float(-b / (2 * a)), float(g @ cov @ g), float(2 * a)
