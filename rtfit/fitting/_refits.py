"""Refits with other sample patterns: the model's own pattern error, measured.

A pixel-integrated model renders each pixel from a finite sample pattern, and moving
edges cross its samples one by one: the loss is a staircase. Where the image constrains
parameters well that staircase is far finer than the error bars; along a *valley* — a
combination of correlated parameters the image barely changes with (a glass ball's η,
radius and distance, correlated near 1) — the solver stops wherever the pattern's steps happen to
hold it, and the error bars of one fit, computed at its end point, cannot see how far
that is: on the table photo of ``rtfit bench calibration`` (η, the ball's centre and
radius, exposure) fits that differ only in their seed spread η by several times their
own reported error without the valley search (``RESULTS.md`` §8). The valley search
(:mod:`rtfit.fitting._valley`, on by default) settles such a valley and widens the
error bars by its profile; what spread the pattern still leaves, refits measure.

With ``refits = N`` the whole fit runs N more times with other sample patterns (seeds
``rtfit.seeds.seed("refit", k, seed)``: ``seed + 1000·k`` mod 2³²), and the result is
their mean. Its covariance is the fits' own covariance (their mean: the target's noise
is the same in every fit, so it does not average down) plus the covariance of the mean
owed to the patterns, estimated from the fits' spread (S / (N + 1)); the latter joins
the model's share of the error bars. With few refits that spread is itself uncertain:
with N = 4 its standard error is about a third of it.
"""

from __future__ import annotations

import dataclasses
import math
import time
import types
from collections.abc import Callable, Sequence

import numpy as np

from rtfit import seeds as seed_plan
from rtfit.fitting import _steps
from rtfit.fitting._problem import FitProblem
from rtfit.fitting._result import FitNote, FitResult, FitStatus, FitStep, frozen

REFIT_SEED_STRIDE = seed_plan.FIT_SPAN


def seeds(seed: int, count: int) -> list[int]:
    """The first seed of each fit's sample patterns (the first fit's and its refits')."""
    return [seed_plan.seed("refit", k, seed) for k in range(count)]


def solve(problem: FitProblem, run: Callable[[FitProblem, Callable[[FitStep], None] | None],
                                             FitResult],
          progress: Callable[[FitStep], None] | None = None) -> FitResult:
    """``run`` the problem once per sample pattern set and combine the results."""
    count = problem.options.refits + 1
    if count == 1:
        return run(problem, progress)
    t0 = time.perf_counter()
    results = []
    for seed in seeds(problem.options.seed, count):
        opts = dataclasses.replace(problem.options, seed=seed)
        results.append(run(dataclasses.replace(problem, options=opts), progress))
        if not _usable(results[-1]):
            return results[-1]
    return combine(problem, results, time.perf_counter() - t0)


def _usable(result: FitResult) -> bool:
    return result.status not in (FitStatus.NONFINITE, FitStatus.UNIDENTIFIABLE) and all(
        math.isfinite(result.estimates[n]) for n in result.names)


def combine(problem: FitProblem, results: Sequence[FitResult], seconds: float) -> FitResult:
    """The mean of fits that differ only in their sample patterns (see the module
    docstring); render, residual, diagnostics, costs and the valley search's report are
    the first fit's."""
    from rtfit.fitting import _verdict

    first = results[0]
    k = len(results)
    names = first.names
    mnames = first.matrix_names
    q = len(mnames)
    free = first.exposure_stderr is not None

    def vector(r: FitResult) -> np.ndarray:
        values = [r.estimates[n] for n in names]
        return np.array(values + ([r.exposure] if free else []), dtype=np.float64)

    points = np.stack([vector(r) for r in results])
    mean = points.mean(axis=0)
    spread = np.cov(points, rowvar=False, ddof=1).reshape(q, q) / k
    own = np.mean([r.covariance for r in results], axis=0)  # NaN stays NaN (undefined)
    total = own + spread
    se = np.sqrt(np.clip(np.diag(total), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        correlation = total / np.outer(se, se)

    def part(attr: str) -> np.ndarray:
        return np.array([np.mean([getattr(r, attr)[n] ** 2 for r in results]) for n in mnames])

    se_model = np.sqrt(part("stderr_model") + np.diag(spread))
    se_noise = np.sqrt(part("stderr_noise"))
    p = len(names)
    estimates = mean[:p]
    converged = all(r.converged for r in results)
    failed = [r for r in results if not r.converged]
    if converged:
        status, message = FitStatus.CONVERGED, f"all {k} fits converged; {first.message}"
    else:
        status = failed[0].status
        message = (f"{k - len(failed)} of {k} fits converged; {failed[0].message}")
    used = seeds(problem.options.seed, k)
    # the parameter whose error bar the spread widens most
    j = int(np.argmax(np.sqrt(np.diag(spread))[:p] / np.maximum(se[:p], 1e-300)))
    widest = names[j]
    note = (f"the estimates are the mean of {k} fits with other sample patterns (seeds "
            f"{', '.join(map(str, used))}); their spread adds ±{math.sqrt(spread[j, j]):.3g} "
            f"to {widest}'s error bar (its single fits: ±{math.sqrt(own[j, j]):.3g})")
    given = [FitNote("refits", note)] + [
        w for w in dict.fromkeys(w for r in results for w in r.warnings) if "refits" not in w]
    timing = {key: sum(r.timing.get(key, 0.0) for r in results) for key in first.timing}
    timing["total"] = seconds
    mapping = types.MappingProxyType

    def named(values: np.ndarray, keys: Sequence[str]) -> types.MappingProxyType:
        return mapping({n: float(v) for n, v in zip(keys, values, strict=True)})

    return dataclasses.replace(
        first, estimates=named(estimates, names), stderr=named(se[:p], names),
        stderr_noise=named(se_noise, mnames), stderr_model=named(se_model, mnames),
        steps_px=named(se[:p] / problem.steps * _steps.PIXELS, names),
        exposure=float(mean[p]) if free else 1.0,
        exposure_stderr=float(se[p]) if free else None,
        covariance=frozen(total), correlation=frozen(correlation),
        unconstrained=tuple(dict.fromkeys(n for r in results for n in r.unconstrained)),
        degenerate=tuple({(a, b): (a, b, rho) for r in results
                          for a, b, rho in r.degenerate}.values()),
        converged=converged, status=status, message=message,
        steps=sum(r.steps for r in results), accepted=sum(r.accepted for r in results),
        renders=sum(r.renders for r in results), seconds=seconds,
        timing=mapping(timing), scene=_verdict.fitted_scene(problem, estimates),
        settings=mapping(dict(first.settings) | {"seed": problem.options.seed,
                                                  "refits": k - 1, "seeds": used}),
        refits=tuple(mapping({"seed": s, "status": r.status, **dict(r.estimates),
                              **({"exposure": r.exposure} if free else {})})
                     for s, r in zip(used, results, strict=True)),
        warnings=tuple(given))
