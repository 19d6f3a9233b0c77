"""The stages of a fit: search, (η scan), final stage, error bars, diagnostics.

* **Levels.** The *final* level renders at the problem's size with its spp, each
  render and Jacobian the average of ``patterns`` sample patterns. When that is
  expensive (more than ``COARSE_SAMPLES`` samples per render) the *search* runs on a
  *coarse* level — the target box-downsampled 2×, a quarter of the samples per pixel —
  and the final level only finishes; otherwise the search runs on the final level.
* **Scan.** A fitted η has narrow basins. With ``scan="auto"`` the search starts from
  the given values; only when it ends with a residual far above the noise expected
  (``SCAN_RATIO``×), or does not converge, is each η scanned over [1.02, 3.0] at 24
  points uniform in 1/η on a cheap 1-spp copy, and the search repeated from the best
  point if that point fits better.
* **Again near the answer.** FD steps are chosen at the start; when the search ends
  where they would be chosen more than ``STEPS_AGAIN``× otherwise (a start at η's
  bound), they are chosen there again and the search repeated. While the residual stays
  above ``STAIRCASE_RATIO`` × the noise, each parameter is scanned within ±``LOCAL_REACH``
  FD steps (a minimum closer than one FD step, which the FD Jacobian averages over).
* **Final stage.** On the final level, with FD steps along the principal axes of the
  search's Jacobian (:func:`_rotated`), Levenberg–Marquardt on the patterns' debiased
  loss (:meth:`rtfit.fitting._residual.Residual._loss`), kept inside the region where
  the FD Jacobian holds (``LINEAR`` of every step); while the patterns' own Jacobians
  disagree about the step by more than a standard error, the patterns are doubled (up to
  ``MAX_PATTERNS``). A pixel-centre model (1 spp) keeps the search's answer. A target
  without noise fitted by a one-pattern model (a render made with the model's samples)
  is *refined* instead: FD steps shrink until the render matches to the staircase.
* **Valley search.** When two fitted parameters correlate beyond 0.95, the polish's
  end point is only where its patterns' staircase held it along their valley: the
  weakest direction is settled by its profile under a many-pattern loss
  (:mod:`rtfit.fitting._valley`), whose width joins the error bars.
* **Staircase.** A stall within ``STAIRCASE`` standard errors of the solver's predicted
  minimum, with the residual within ``STAIRCASE_VERDICT``× the noise (the target's own
  sampling on edges is not in its estimate), is a minimum of the sampled loss: converged,
  its predicted step joining the error bars. A noise-free fit's error bars include
  its residual carried through the usual FD steps' Jacobian (:func:`_wide_covariance`).
* **Error bars, diagnostics and verdict** at the final level: :mod:`rtfit.fitting._verdict`
  (with :mod:`rtfit.fitting._stats` and :mod:`rtfit.fitting._diagnose`).
"""

from __future__ import annotations

import dataclasses
import math
import time
import types
from collections.abc import Callable
from typing import Any

import numpy as np

from rtfit import seeds
from rtfit.fitting import _diagnose, _solve, _valley
from rtfit.fitting._levels import Clock, Level, imports, make_level
from rtfit.fitting._model import RenderModel
from rtfit.fitting._params import derivative
from rtfit.fitting._problem import FitProblem
from rtfit.fitting._residual import Residual, best_log_gain, loss_value
from rtfit.fitting._result import FitResult, FitStep, frozen
from rtfit.fitting._steps import fd_steps
from rtfit.fitting._targets import factor
from rtfit.fitting._verdict import constant, failed, finish

SCAN_ETA = (1.02, 3.0)
SCAN_POINTS = 24
SCAN_PIXELS = 160 * 120
SCAN_RATIO = 1.5
COARSE_SAMPLES = 150_000
RESTARTS = 2
COARSE_TOLERANCES = _solve.Tolerances(gtol=1.0, stol=4.0, xtol=1e-3)
# the polish: Levenberg–Marquardt on the final level, inside the region where the FD
# Jacobian describes the smooth part of the render (steps below LINEAR of every FD step)
POLISH_TOLERANCES = _solve.Tolerances(gtol=0.25, stol=math.inf)
POLISH_STEPS = 16
LINEAR = 0.5
# more patterns cost renders without shrinking the errors of the wrong-scene table's fits
# (RESULTS.md §8): the valley's pattern error dominates them
MAX_PATTERNS = 4
REFINE_TOLERANCES = _solve.Tolerances(gtol=0.0, stol=0.0, xtol=1e-3, ctol=0.0)
ROTATION_CAP = 3.0
# a stall whose predicted remaining step is at most STAIRCASE standard errors, with the
# residual at most STAIRCASE_VERDICT times the noise, is a minimum on the staircase: the
# noise estimate (flat regions) misses the target's own sampling error on edges (a 64-spp
# render against the 2×16-spp model: √1.5 of it), so the bar is the scan's, not 1
STAIRCASE = 8.0
STAIRCASE_VERDICT = SCAN_RATIO
STAIRCASE_RATIO = 1.1  # the local scan runs while the residual is above this
STEPS_AGAIN = 2.0  # FD steps this far from those at the search's end are chosen again
LOCAL_PARAMS = 3  # fits of at most this many parameters get a local scan
LOCAL_POINTS = 13  # ... of this many points per parameter
LOCAL_REACH = 0.6  # ... within this many FD steps




def _default_delta(problem: FitProblem) -> float:
    if problem.options.loss_scale is not None:
        return float(problem.options.loss_scale)
    values = np.asarray(problem.target.image)[problem.mask]
    values = values[np.isfinite(values)]
    top = float(np.percentile(values, 99)) if values.size else 1.0
    return 0.02 * (top if top > 0 else 1.0)


def _nonfinite_message(level: Level, problem: FitProblem) -> str:
    if level.model.error is not None:
        return f"the renderer failed: {level.model.error}"
    bad = int(np.count_nonzero(~np.isfinite(level.residual.target)))
    if bad:
        return (f"the residuals are not finite: the target has {bad} non-finite value(s) "
                f"inside the mask")
    return "the residuals are not finite at the starting point"


# -- stages -------------------------------------------------------------------------------------


def _solve_level(level: Level, theta: np.ndarray, log_gain: float, solver: Any,
                 problem: FitProblem, tolerances: _solve.Tolerances, clock: Clock,
                 progress: Callable[[FitStep], None] | None, limit: float | None = None,
                 max_steps: int | None = None, name: str | None = None
                 ) -> tuple[_solve.Outcome, Residual, np.ndarray, float]:
    with clock.phase("solver"):
        res = level.residual.preconditioned(theta, log_gain)

        def report(step: _solve.Step) -> None:
            if progress is not None:
                progress(_fit_step(problem, res, clock, name or level.name, step.step,
                                   step.loss, step.y, step.accepted))

        floor = (2.0**-23 * float(np.sqrt(np.mean(level.residual.target ** 2)))) ** 2

        def inside(y_a: np.ndarray, y_b: np.ndarray) -> bool:
            # the render is linear in the gain: only the parameters need the FD's region
            return res.below(y_a, y_b, limit, gain=False)

        outcome = _solve.solve(res, res.y_of(theta, log_gain), solver,
                               max_steps=max_steps or problem.options.max_steps,
                               tolerances=tolerances, restarts=RESTARTS if res.q > 1 else 0,
                               floor=floor, limit=None if limit is None else inside,
                               on_step=report)
        theta, log_gain = res.split(outcome.y)
    return outcome, res, theta, log_gain


def _fit_step(problem: FitProblem, res: Residual, clock: Clock, stage: str, step: int,
              loss: float, y: np.ndarray, accepted: bool) -> FitStep:
    t, g = res.split(y)
    return FitStep(stage, step, loss, types.MappingProxyType(
        {q.name: float(v) for q, v in zip(problem.params, t, strict=True)}),
        math.exp(g) if problem.free_gain else None, accepted,
        time.perf_counter() - clock.start, clock.renders())


def _rotated(level: Level, res: Residual, outcome: _solve.Outcome,
             cap: float = ROTATION_CAP) -> Level:
    """The level with its FD directions along the principal axes of the Jacobian found
    by the search (the gain projected out), each step scaled so that it changes the
    image about as much as one FD step of the strongest axis (at most ``cap`` times the
    parameters' own steps): a valley's own change is measured, not left as the small
    remainder of large columns."""
    jac = outcome.jacobian
    if jac is None or res.p < 2:
        return level
    p = res.p
    h = level.model.steps
    y = outcome.y
    v = y / res.scale
    dtheta = derivative(v[:p], res.params)
    # ∂r/∂(θ/h): columns per FD step
    cols = jac[:, :p] * res.scale[:p] / dtheta * h
    if res.free_gain:
        g = jac[:, p:]
        cols = cols - g @ np.linalg.lstsq(g, cols, rcond=None)[0]
    w, vec = np.linalg.eigh(cols.T @ cols)
    lam = w / w.max()
    scale = np.minimum(cap, 1.0 / np.sqrt(np.maximum(lam, 1e-12)))
    directions = (vec * scale) * h[:, None]
    model = level.model.with_directions(directions)
    return Level(level.name, model, level.residual.with_model(model), level.mask, level.image,
                  level.quantisation)


def _after_valley(outcome: _solve.Outcome, valley: _valley.Valley, at: _solve.Linearization,
                  problem: FitProblem, moved: np.ndarray) -> _solve.Outcome:
    """The outcome at the valley search's point. The search found its profile's minimum
    inside the points it measured, with the other directions re-solved at every point:
    a polish that converged or stalled on its patterns' staircase has then reached a
    minimum (one that ran out of steps keeps its status)."""
    j = int(np.argmax(np.abs(moved) / np.maximum(problem.steps, 1e-300)))
    text = (f"a valley search ({len(valley.profile)} points of a "
            f"{problem.options.valley_patterns}-pattern loss) moved {problem.names[j]} by "
            f"{moved[j]:+.3g}")
    out = dataclasses.replace(outcome, y=valley.y, at=at)
    if outcome.status in ("converged", "stalled"):
        return dataclasses.replace(out, status="converged",
                                   reason=f"{text} to the minimum of its profile, the other "
                                          f"directions re-solved at each of its points")
    return dataclasses.replace(out, reason=f"{outcome.reason}; {text}")


def _verify_ad(level: Level, res: Residual, outcome: _solve.Outcome,
               clock: Clock) -> _solve.Outcome:
    """An AD Jacobian's edge terms approximate the motion of edges (quads' edges in
    mirrors and through glass are not among them), so a fit with it can stop where
    moving edges still pull: check the solution with central differences (2 renders a
    parameter)."""
    fd = level.model.with_jacobian("fd")
    with clock.phase("solver"):
        lin = res.with_model(fd).linearize(outcome.y)
    if not lin.finite:
        return outcome
    d2 = lin.decrement2()
    dec = math.sqrt(d2 / lin.sigma2()) if d2 > 0 else 0.0
    if dec <= 2.0:
        return outcome
    return dataclasses.replace(
        outcome, status="stalled", decrement=dec,
        reason=(f"central differences at the end point of the AD Jacobian's fit put the "
                f"minimum {dec:.3g} standard errors away "
                f"(use jacobian='fd')"))


def _on_staircase(outcome: _solve.Outcome, res: Residual
                  ) -> tuple[_solve.Outcome, np.ndarray]:
    """A stall where the residual sits at the noise: no step lowers the loss, though the
    solver's linear model puts its minimum a few standard errors away (the model's
    sampling staircase, whose steps the FD Jacobian does not see). The point is a minimum
    of the loss actually rendered; the predicted step (in v = y/scale) joins the error
    bars, so that the minimum the model predicts lies within them."""
    r, jac = outcome.residual, outcome.jacobian
    step, *_ = np.linalg.lstsq(jac, -r, rcond=None)
    reason = (f"no step lowers the loss and the residual is at the noise; the solver's "
              f"model puts the minimum {outcome.decrement:.2g} standard errors away, on the "
              f"model's sampling staircase, and the error bars include that step")
    return dataclasses.replace(outcome, status="converged", reason=reason), step / res.scale


def _wide_covariance(problem: FitProblem, wide: RenderModel, res: Residual,
                     theta: np.ndarray, log_gain: float) -> np.ndarray:
    """The staircase's share of a noise-free fit's covariance (in v = y/scale): a model
    sampled at pixel centres matches a target only to the pixels its staircase flips.
    The whole residual, taken as one systematic error and carried through the usual FD
    steps' Jacobian (whose secant sees edges move smoothly, as the flips do), bounds how
    far the estimate may sit from where the flips vanish, ‖r‖² (JᵀJ)⁻¹, and as much from
    where a mismatch leaves it (l2 fits; zero for the robust losses)."""
    out = np.zeros((res.q, res.q))
    r = res.raw(wide.image(theta), log_gain)
    if res.loss != "l2":
        return out  # a robust loss: the residual holds outliers the loss sets aside
    jac = math.exp(log_gain) * wide.jacobian_at(theta)[res.used]
    bread = np.linalg.pinv(jac.T @ jac)
    cov = float(r @ r) * bread
    v = res.y_of(theta, log_gain) / res.scale
    chain = 1.0 / derivative(v[:res.p], res.params)
    out[:res.p, :res.p] = cov * np.outer(chain, chain)
    return out


def _noise_free(level: Level, theta: np.ndarray, log_gain: float,
                noise: float | None = None) -> bool:
    """Whether the target shows no noise where the render is locally linear: together with a
    model of one sample pattern, a target that this model can match exactly (a render
    made with the same samples)."""
    if level.quantisation is not None or noise:
        return False
    image = math.exp(log_gain) * level.model.image(theta).reshape(level.model.shape)
    sigma, _ = _diagnose.target_noise(level.image, image, level.mask, None)
    scale = float(np.sqrt(np.mean(level.residual.target ** 2))) if level.residual.n else 0.0
    return bool(sigma <= 1e-5 * max(scale, 1e-12))  # NaN (unknown) is not noise-free


def _jacobian_scatter(res: Residual, outcome: _solve.Outcome) -> float:
    """How far apart (in standard errors) the Gauss–Newton steps at the solution are when
    each sample pattern's Jacobian is used alone: the noise of the averaged Jacobian."""
    r, jac = outcome.residual, outcome.jacobian
    if r is None or jac is None or outcome.at is None:
        return 0.0
    s2 = max(outcome.at.sigma2(), 1e-300)
    mean, *_ = np.linalg.lstsq(jac, -r, rcond=None)
    worst = 0.0
    for jk in res.pattern_jacobians(outcome.y):
        step, *_ = np.linalg.lstsq(jk, -r, rcond=None)
        move = jac @ (step - mean)
        worst = max(worst, float(move @ move) / s2)
    return math.sqrt(worst)


def _quality(level: Level, theta: np.ndarray, log_gain: float, noise: float | None = None,
             target_spp: int | None = None) -> float:
    """Residual RMS over the noise expected from the target (``noise``, or the model's own
    sampling error at ``target_spp``, or estimated) and the model's sampling."""
    model = level.model
    res = level.residual
    image = model.image(theta)
    raw = res.raw(image, log_gain)
    rms = math.sqrt(float(raw @ raw) / max(raw.size, 1))
    gain = math.exp(log_gain)
    render = (gain * image).reshape(model.shape)
    sigma, _ = _diagnose.target_noise(level.image, render, level.mask, level.quantisation)
    sigma = 0.0 if math.isnan(sigma) else sigma
    per_pattern = model_sigma = 0.0  # the sampling error of one pattern, of their mean
    if model.spp > 1 and model.patterns > 1:
        images = np.array(model.pattern_images(theta))[:, res.used]
        per_pattern = gain * math.sqrt(float(np.mean(np.var(images, axis=0, ddof=1))))
        model_sigma = per_pattern / math.sqrt(model.patterns)
    elif model.spp > 1:
        other = model.image(theta, seed=seeds.seed("pattern", 1, model.seed))
        d = gain * (other - image)[res.used]
        per_pattern = model_sigma = math.sqrt(0.5 * float(d @ d) / max(d.size, 1))
    if noise is not None:
        sigma = max(noise, sigma if level.quantisation is not None else 0.0)
    elif target_spp is not None:
        sigma = per_pattern * math.sqrt(model.spp / target_spp)
    expected = math.hypot(sigma, model_sigma)
    floor = 1e-3 * math.sqrt(float(res.target @ res.target) / max(res.n, 1))
    return rms / max(expected, floor, 1e-12)


def _scan(level: Level, problem: FitProblem, theta: np.ndarray, log_gain: float,
          scans: dict[str, tuple[tuple[float, float], ...]]) -> tuple[np.ndarray, bool]:
    """Scan each fitted η (24 points uniform in 1/η); the best point and whether it beats
    the current one."""
    res = level.residual
    free = problem.free_gain

    def loss(th: np.ndarray) -> float:
        image = level.model.image(th)
        lg = best_log_gain(image[res.used], res.target) if free else log_gain
        return loss_value(res.raw(image, lg), res.loss, res.delta)

    theta = theta.copy()
    current = best = loss(theta)
    for j, q in enumerate(problem.params):
        if not q.is_eta:
            continue
        lo = max(SCAN_ETA[0], q.lo + 1e-3 * (1 + abs(q.lo)))
        hi = min(SCAN_ETA[1], q.hi - 1e-3 * (1 + abs(q.hi)))
        if not lo < hi:
            continue
        points = []
        best_value = theta[j]
        for value in 1.0 / np.linspace(1.0 / lo, 1.0 / hi, SCAN_POINTS):
            trial = theta.copy()
            trial[j] = value
            cost = loss(trial)
            points.append((float(value), float(cost)))
            if cost < best:
                best, best_value = cost, value
        theta[j] = best_value
        scans[q.name] = tuple(points)
    return theta, best < 0.99 * current


def _local_scan(level: Level, problem: FitProblem, theta: np.ndarray, log_gain: float
                ) -> tuple[np.ndarray, bool]:
    """Each fitted parameter on its own at ``LOCAL_POINTS`` points within ±``LOCAL_REACH``
    FD steps: the FD Jacobian averages the loss over a step, so a minimum closer than
    that to the search's end is found by looking (the best point, and whether it beats
    the current one by more than the noise would)."""
    res = level.residual

    def loss(th: np.ndarray) -> float:
        image = level.model.image(th)
        lg = best_log_gain(image[res.used], res.target) if problem.free_gain else log_gain
        return loss_value(res.raw(image, lg), res.loss, res.delta)

    current = best = loss(theta)
    best_theta = theta
    steps = fd_steps(problem.scene, problem.params, theta, level.model.size)
    for j, q in enumerate(problem.params):
        for t in np.linspace(-LOCAL_REACH, LOCAL_REACH, LOCAL_POINTS):
            trial = best_theta.copy()
            trial[j] = theta[j] + t * steps[j]
            if t == 0 or not q.lo < trial[j] < q.hi:
                continue
            cost = loss(trial)
            if cost < best:
                best, best_theta = cost, trial
    return best_theta, best < 0.99 * current


def run(problem: FitProblem, progress: Callable[[FitStep], None] | None = None) -> FitResult:
    """Fit ``problem`` (see the module docstring); never raises for a failed fit."""
    from rtfit import bridge

    clock = Clock()
    imports(clock)
    opts = problem.options
    with clock.phase("setup"):
        bridge.enable_x64()
        solver, solver_name = _solve.make_solver(opts.solver)
        polisher, _ = _solve.make_solver("lm")
        delta = _default_delta(problem)
        width, height = problem.size
        spp = int(opts.spp)
        patterns = opts.patterns if spp > 1 else 1
        coarse = opts.coarse is True or (
            opts.coarse == "auto" and width * height * spp > COARSE_SAMPLES and spp >= 4)
        coarse = coarse and width % 2 == 0 and height % 2 == 0 and min(width, height) >= 32
        final = make_level(problem, "final", 1, spp, clock, delta, patterns=patterns)
        coarse_spp = max(spp // 4, 1)
        search = (make_level(problem, "coarse", 2, coarse_spp, clock, delta,
                         patterns=patterns if coarse_spp > 1 else 1) if coarse else final)
    with clock.phase("compile"):
        _solve.warm_up(solver, final.residual.q)
        _solve.warm_up(polisher, final.residual.q)
    theta = np.array(problem.theta0, dtype=np.float64)
    target = search.residual.target
    if target.size == 0 or (np.all(np.isfinite(target)) and np.ptp(target) == 0):
        return constant(problem, final, theta, clock, solver_name, delta)
    with clock.phase("solver"):
        log_gain = (best_log_gain(search.model.image(theta)[search.residual.used], target)
                    if problem.free_gain else 0.0)
    scans: dict[str, tuple[tuple[float, float], ...]] = {}
    has_eta = any(q.is_eta for q in problem.params)
    history: list[float] = []
    counts = [0, 0]  # steps, accepted
    scan_level: list[Level] = []

    def scan(level: Level, theta: np.ndarray, log_gain: float
             ) -> tuple[np.ndarray, float, bool]:
        with clock.phase("solver"):
            if not scan_level:
                k = factor(width, height, SCAN_PIXELS)
                scan_level.append(make_level(problem, "scan", k, 1, clock, delta))
            best, better = _scan(scan_level[0], problem, theta, log_gain, scans)
            if better and problem.free_gain:
                log_gain = best_log_gain(level.model.image(best)[level.residual.used],
                                         level.residual.target)
        return best, log_gain, better

    def stage(level: Level, theta: np.ndarray, log_gain: float, polish: bool
              ) -> tuple[_solve.Outcome, Residual, np.ndarray, float]:
        if polish:
            tol, use, limit, steps, name = POLISH_TOLERANCES, polisher, LINEAR, POLISH_STEPS, \
                "polish"
        else:
            tol = COARSE_TOLERANCES if level is not final and level.name == "coarse" \
                else _solve.Tolerances()
            use, limit, steps, name = solver, None, None, level.name
        out = _solve_level(level, theta, log_gain, use, problem, tol, clock, progress,
                           limit=limit, max_steps=steps, name=name)
        if polish and out[0].status == "max_steps":  # its budget is not max_steps: say so
            out = (dataclasses.replace(out[0], reason=(
                f"the polish ran out of its {POLISH_STEPS} steps (Levenberg-Marquardt; the "
                f"search's step budget is {problem.options.max_steps})")), *out[1:])
        history.extend(out[0].history)
        counts[0] += out[0].steps
        counts[1] += out[0].accepted
        return out

    if opts.scan is True and has_eta:
        theta, log_gain, _ = scan(search, theta, log_gain)
    outcome, res, theta, log_gain = stage(search, theta, log_gain, polish=False)
    if outcome.status != "nonfinite" and opts.scan == "auto" and has_eta:
        with clock.phase("solver"):
            poor = outcome.status != "converged" or \
                _quality(search, theta, log_gain, opts.noise, opts.target_spp) > SCAN_RATIO
        if poor:
            best, best_gain, better = scan(search, theta, log_gain)
            if better:
                outcome, res, theta, log_gain = stage(search, best, best_gain, polish=False)
    if outcome.status != "nonfinite":
        # FD steps are chosen at the start; a start far from the answer (η at its bound)
        # gives steps that do not fit it: choose them again there and search again
        # (not at a bound, where a step kept inside it is none: the verdict sees the bound)
        here = fd_steps(problem.scene, problem.params, theta, problem.size)
        ratio = here / np.maximum(problem.steps, 1e-300)
        if np.all(here > 0) and np.any((ratio > STEPS_AGAIN) | (ratio < 1 / STEPS_AGAIN)):
            problem = dataclasses.replace(problem, steps=frozen(here))
            for level in {id(search): search, id(final): final}.values():
                level.model = level.model.with_steps(
                    fd_steps(problem.scene, problem.params, theta, level.model.size))
                level.residual = level.residual.with_model(level.model)
            outcome, res, theta, log_gain = stage(search, theta, log_gain, polish=False)
    if outcome.status != "nonfinite" and opts.scan is not False and len(problem.params) <= \
            LOCAL_PARAMS:
        with clock.phase("solver"):
            above = _quality(search, theta, log_gain, opts.noise, opts.target_spp) > \
                STAIRCASE_RATIO
            best, better = _local_scan(search, problem, theta, log_gain) if above \
                else (theta, False)
        if better:
            outcome, res, theta, log_gain = stage(search, best, log_gain, polish=False)

    def refine(theta: np.ndarray, log_gain: float, outcome: _solve.Outcome, res: Residual
               ) -> tuple[_solve.Outcome, Residual, np.ndarray, float]:
        """A target without noise (a render) is fitted down to the model's float32
        precision: rounds of the search solver with FD steps shrinking from an eighth of
        the usual ones, so that the Jacobian becomes the local derivative of the render
        between sample flips, until the loss is zero or the steps reach 1e-6 of the usual
        ones. The search's status stands unless a round does better."""
        nonlocal final
        h0 = final.model.steps
        steps = h0 / 8
        best = (outcome, res, theta, log_gain)
        level = final
        while np.all(steps >= 1e-6 * h0) and best[0].history[-1] > 0.0:
            model = final.model.with_steps(steps)
            level = Level(final.name, model, final.residual.with_model(model), final.mask,
                           final.image, final.quantisation)
            out = _solve_level(level, best[2], best[3], solver, problem, REFINE_TOLERANCES,
                               clock, progress, name="refine")
            history.extend(out[0].history)
            counts[0] += out[0].steps
            counts[1] += out[0].accepted
            if out[0].status == "nonfinite":
                break
            moved = np.abs(out[2] - best[2])
            if out[0].accepted and out[0].history[-1] < best[0].history[-1]:
                done = dataclasses.replace(
                    out[0], status="converged",
                    reason="refined to the model's precision (a target without noise): FD "
                           "steps shrunk until no step lowers the loss")
                best = (done, *out[1:])
                final = level
            steps = np.clip(4 * moved, steps / 64, steps / 8)
        return best

    def polish(theta: np.ndarray, log_gain: float
               ) -> tuple[_solve.Outcome, Residual, np.ndarray, float]:
        """Gauss–Newton on the final level; more sample patterns while their Jacobians
        disagree by more than a standard error about the step."""
        nonlocal final
        moved: _solve.Outcome | None = None  # the last round that accepted a step
        accepted = 0
        while True:
            out = stage(final, theta, log_gain, polish=True)
            accepted += out[0].accepted
            if moved is not None and out[0].accepted == 0 and out[0].status != "nonfinite":
                # more patterns found no better point: the last round's verdict stands, at
                # this round's linearization of the same point
                return (dataclasses.replace(
                    out[0], status=moved.status, accepted=accepted,
                    reason=f"{moved.reason}; with {final.model.patterns} sample patterns no "
                           f"step lowers the loss further"), *out[1:])
            if out[0].accepted:
                moved = out[0]
            if out[0].status == "nonfinite" or final.model.patterns >= MAX_PATTERNS \
                    or final.model.patterns < 2 or (out[0].status == "stalled"
                                                    and out[0].accepted == 0):
                return out
            with clock.phase("solver"):
                scatter = _jacobian_scatter(out[1], out[0])
            if scatter <= 1.0:
                return out
            model = final.model.with_patterns(2 * final.model.patterns)
            final = Level(final.name, model, final.residual.with_model(model), final.mask,
                           final.image, final.quantisation)
            if out[0].accepted:
                theta, log_gain = out[2], out[3]

    same_level = search is final
    wide = None  # a noise-free fit's model with the usual FD steps, before refinement
    if outcome.status != "nonfinite" and opts.jacobian == "fd":
        final = _rotated(final, res, outcome)
    if outcome.status != "nonfinite":
        searched = outcome
        if final.model.patterns == 1 and opts.target_spp is None and \
                _noise_free(final, theta, log_gain, opts.noise):
            wide = final.model
            polished = refine(theta, log_gain, outcome, res)
        elif final.model.spp > 1:
            polished = polish(theta, log_gain)
        else:  # pixel centres: the search's answer stands (no sampling error to average)
            polished = (outcome, res, theta, log_gain)
        if polished[0].status == "stalled" and polished[0].accepted == 0 and search.name == \
                "coarse":
            # the coarse answer lies outside the final level's linear region: search there
            searched, res, theta, log_gain = stage(final, theta, log_gain, polish=False)
            same_level = True  # the search's verdict is now the final level's own
            if searched.status != "nonfinite":
                polished = polish(theta, log_gain)
        outcome = polished[0] if polished[0].status != "nonfinite" else searched
        if polished[0].status != "nonfinite":
            _, res, theta, log_gain = polished
        if polished[0].accepted == 0 and polished[0].status != "nonfinite" and (
                (same_level and searched.status == "converged")
                or (searched.status == "stalled" and outcome.status == "converged")):
            # the polish did not move: the search's verdict stands (the point, and its
            # linearization in the polish's coordinates, are the same)
            outcome = dataclasses.replace(outcome, status=searched.status,
                                          reason=searched.reason)
    valley, moved = None, None
    searched = outcome.status != "nonfinite" and opts.valley_patterns > 0 and \
        final.model.spp > 1 and final.model.patterns > 1 and opts.jacobian == "fd"
    if searched:
        # (one pattern: the target was rendered with the model's own samples)
        with clock.phase("solver"):
            judge = _valley.judge_model(final.model, opts.valley_patterns)

            def on_point(k: int, loss: float, y: np.ndarray) -> None:
                if progress is not None:
                    progress(_fit_step(problem, res, clock, "valley", k, loss, y, False))

            valley = _valley.search(res, res.with_model(judge), outcome, on_point)
            if valley is not None:
                found, log_gain = res.split(valley.y)
                moved, theta = found - theta, found
                outcome = _after_valley(outcome, valley, res.linearize(valley.y), problem,
                                        moved)
    staircase = []
    if outcome.status == "stalled" and math.isfinite(outcome.decrement) and \
            outcome.decrement <= STAIRCASE and outcome.at is not None:
        with clock.phase("solver"):
            quality = _quality(final, theta, log_gain, opts.noise, opts.target_spp)
        if quality <= STAIRCASE_VERDICT:
            outcome, step = _on_staircase(outcome, res)
            staircase.append(np.outer(step, step))
    if wide is not None and outcome.status != "nonfinite":
        with clock.phase("statistics"):
            staircase.append(_wide_covariance(problem, wide, res, theta, log_gain))
    if outcome.status == "converged" and opts.jacobian == "ad":
        outcome = _verify_ad(final, res, outcome, clock)
    steps, accepted = counts
    if outcome.status == "nonfinite":
        level = final if res.model is final.model else search
        return failed(problem, final, theta, log_gain, outcome,
                       _nonfinite_message(level, problem), history, steps, accepted, clock,
                       solver_name, delta, scans)
    return finish(problem, final, res, outcome, theta, log_gain, history, steps, accepted,
                   clock, solver_name, delta, scans, valley, moved, searched, staircase, wide)


# -- results ------------------------------------------------------------------------------------
