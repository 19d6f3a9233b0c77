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
* **Error bars** (:mod:`rtfit.fitting._stats`) and **diagnostics**
  (:mod:`rtfit.fitting._diagnose`) at the final level.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
import types
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from rtfit import seeds
from rtfit.fitting import _diagnose, _solve, _stats, _steps, _valley
from rtfit.fitting._model import RenderModel
from rtfit.fitting._params import FitParameter, derivative, resolve
from rtfit.fitting._problem import FitProblem
from rtfit.fitting._residual import Residual, best_log_gain, loss_value, psi, used_indices
from rtfit.fitting._result import FitResult, FitStep, frozen
from rtfit.fitting._steps import fd_steps
from rtfit.fitting._targets import box, box_all, factor

SCAN_ETA = (1.02, 3.0)
SCAN_POINTS = 24
SCAN_PIXELS = 160 * 120
SCAN_RATIO = 1.5
COARSE_SAMPLES = 150_000
DIAGNOSE_PIXELS = 100 * 75
SUGGEST_STEP = 1.0  # FD steps of candidate parameters, in units of the usual ones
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


class _Clock:
    """Wall time of a fit by phase, render time counted apart."""

    PHASES = ("imports", "setup", "compile", "renders", "solver", "statistics", "diagnostics")

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.split = dict.fromkeys(self.PHASES, 0.0)
        self.models: list[RenderModel] = []

    def rendered(self) -> float:
        return sum(m.render_seconds for m in self.models)

    def renders(self) -> int:
        return sum(m.renders for m in self.models)

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        t, r = time.perf_counter(), self.rendered()
        try:
            yield
        finally:
            spent = self.rendered() - r
            self.split[name] += time.perf_counter() - t - spent
            self.split["renders"] += spent

    def total(self) -> dict[str, float]:
        out = dict(self.split)
        out["total"] = time.perf_counter() - self.start
        return out


@dataclass
class _Level:
    name: str
    model: RenderModel
    residual: Residual
    mask: np.ndarray
    image: np.ndarray  # the level's target (H, W, 3), float64
    quantisation: np.ndarray | None


def _imports(clock: _Clock) -> None:
    with clock.phase("imports"):
        import equinox  # noqa: F401
        import jax  # noqa: F401
        import lineax  # noqa: F401
        import optimistix  # noqa: F401

        from rtfit import _mitsuba

        _mitsuba.mitsuba()
        _solve.configure_cache()


def _level(problem: FitProblem, name: str, k: int, spp: int, clock: _Clock,
           delta: float, params: tuple[FitParameter, ...] | None = None,
           values: np.ndarray | None = None, patterns: int = 1) -> _Level:
    params = problem.params if params is None else params
    values = problem.theta0 if values is None else values
    width, height = problem.size
    size = (width // k, height // k)
    image = box(np.asarray(problem.target.image, dtype=np.float64), k)
    mask = box_all(np.asarray(problem.mask), k)
    excluded = ~box_all(~np.asarray(problem.excluded), k)
    quant = problem.quantisation
    if quant is not None and k > 1:
        quant = np.sqrt(box(quant * quant, k)) / k
    used = used_indices(mask, excluded)
    steps = fd_steps(problem.scene, params, values, size)
    opts = problem.options
    model = RenderModel(problem.scene, params, size=size, spp=spp, seed=opts.seed,
                        patterns=patterns, fresnel=opts.fresnel, steps=steps,
                        jacobian=opts.jacobian, ray_offset=opts.ray_offset)
    clock.models.append(model)
    residual = Residual(model, params, image.reshape(-1)[used], used, problem.free_gain,
                        opts.loss, delta, np.ones(len(params) + problem.free_gain))
    return _Level(name, model, residual, mask, image, quant)


def _start(problem: FitProblem, q: FitParameter) -> float:
    value = problem.scene.parameters()[q.source].value
    return float(np.mean([value[c] for c in q.components])) if q.components else value[0]


def _default_delta(problem: FitProblem) -> float:
    if problem.options.loss_scale is not None:
        return float(problem.options.loss_scale)
    values = np.asarray(problem.target.image)[problem.mask]
    values = values[np.isfinite(values)]
    top = float(np.percentile(values, 99)) if values.size else 1.0
    return 0.02 * (top if top > 0 else 1.0)


def _nonfinite_message(level: _Level, problem: FitProblem) -> str:
    if level.model.error is not None:
        return f"the renderer failed: {level.model.error}"
    bad = int(np.count_nonzero(~np.isfinite(level.residual.target)))
    if bad:
        return (f"the residuals are not finite: the target has {bad} non-finite value(s) "
                f"inside the mask")
    return "the residuals are not finite at the starting point"


# -- stages -------------------------------------------------------------------------------------


def _solve_level(level: _Level, theta: np.ndarray, log_gain: float, solver: Any,
                 problem: FitProblem, tolerances: _solve.Tolerances, clock: _Clock,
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


def _fit_step(problem: FitProblem, res: Residual, clock: _Clock, stage: str, step: int,
              loss: float, y: np.ndarray, accepted: bool) -> FitStep:
    t, g = res.split(y)
    return FitStep(stage, step, loss, types.MappingProxyType(
        {q.name: float(v) for q, v in zip(problem.params, t, strict=True)}),
        math.exp(g) if problem.free_gain else None, accepted,
        time.perf_counter() - clock.start, clock.renders())


def _rotated(level: _Level, res: Residual, outcome: _solve.Outcome, clock: _Clock,
             cap: float = ROTATION_CAP) -> _Level:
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
    clock.models.append(model)
    return _Level(level.name, model, level.residual.with_model(model), level.mask, level.image,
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


def _verify_ad(level: _Level, res: Residual, outcome: _solve.Outcome,
               clock: _Clock) -> _solve.Outcome:
    """An AD Jacobian sees the smooth part of the render only, so a fit with it can
    stop where that part is flat while moving edges still pull: check the solution with
    central differences (2 renders a parameter)."""
    fd = level.model.with_jacobian("fd")
    clock.models.append(fd)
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
        reason=(f"the AD Jacobian misses the image's moving edges: central differences at "
                f"the end point put the minimum {dec:.3g} standard errors away "
                f"(use jacobian='fd')"))


def _noise_free(level: _Level, theta: np.ndarray, log_gain: float) -> bool:
    """Whether the target shows no noise where the render is locally linear: together with a
    model of one sample pattern, a target that this model can match exactly (a render
    made with the same samples)."""
    if level.quantisation is not None:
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


def _quality(level: _Level, theta: np.ndarray, log_gain: float) -> float:
    """Residual RMS over the noise expected from the target and the model's sampling."""
    model = level.model
    res = level.residual
    image = model.image(theta)
    raw = res.raw(image, log_gain)
    rms = math.sqrt(float(raw @ raw) / max(raw.size, 1))
    gain = math.exp(log_gain)
    render = (gain * image).reshape(model.shape)
    sigma, _ = _diagnose.target_noise(level.image, render, level.mask, level.quantisation)
    sigma = 0.0 if math.isnan(sigma) else sigma
    model_sigma = 0.0
    if model.spp > 1:
        other = model.image(theta, seed=seeds.seed("pattern", 1, model.seed))
        d = gain * (other - image)[res.used]
        model_sigma = math.sqrt(0.5 * float(d @ d) / max(d.size, 1))
    expected = math.hypot(sigma, model_sigma)
    floor = 1e-3 * math.sqrt(float(res.target @ res.target) / max(res.n, 1))
    return rms / max(expected, floor, 1e-12)


def _scan(level: _Level, problem: FitProblem, theta: np.ndarray, log_gain: float,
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


def run(problem: FitProblem, progress: Callable[[FitStep], None] | None = None) -> FitResult:
    """Fit ``problem`` (see the module docstring); never raises for a failed fit."""
    from rtfit import bridge

    clock = _Clock()
    _imports(clock)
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
        final = _level(problem, "final", 1, spp, clock, delta, patterns=patterns)
        coarse_spp = max(spp // 4, 1)
        search = (_level(problem, "coarse", 2, coarse_spp, clock, delta,
                         patterns=patterns if coarse_spp > 1 else 1) if coarse else final)
    with clock.phase("compile"):
        _solve.warm_up(solver, final.residual.q)
        _solve.warm_up(polisher, final.residual.q)
    theta = np.array(problem.theta0, dtype=np.float64)
    target = search.residual.target
    if target.size == 0 or (np.all(np.isfinite(target)) and np.ptp(target) == 0):
        return _constant(problem, final, theta, clock, solver_name, delta)
    with clock.phase("solver"):
        log_gain = (best_log_gain(search.model.image(theta)[search.residual.used], target)
                    if problem.free_gain else 0.0)
    scans: dict[str, tuple[tuple[float, float], ...]] = {}
    has_eta = any(q.is_eta for q in problem.params)
    history: list[float] = []
    counts = [0, 0]  # steps, accepted
    scan_level: list[_Level] = []

    def scan(level: _Level, theta: np.ndarray, log_gain: float
             ) -> tuple[np.ndarray, float, bool]:
        with clock.phase("solver"):
            if not scan_level:
                k = factor(width, height, SCAN_PIXELS)
                scan_level.append(_level(problem, "scan", k, 1, clock, delta))
            best, better = _scan(scan_level[0], problem, theta, log_gain, scans)
            if better and problem.free_gain:
                log_gain = best_log_gain(level.model.image(best)[level.residual.used],
                                         level.residual.target)
        return best, log_gain, better

    def stage(level: _Level, theta: np.ndarray, log_gain: float, polish: bool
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
                _quality(search, theta, log_gain) > SCAN_RATIO
        if poor:
            best, best_gain, better = scan(search, theta, log_gain)
            if better:
                outcome, res, theta, log_gain = stage(search, best, best_gain, polish=False)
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
            clock.models.append(model)
            level = _Level(final.name, model, final.residual.with_model(model), final.mask,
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
                done = dataclasses.replace(out[0], status="converged",
                                           reason=f"{best[0].reason}; refined to the model's "
                                                  f"precision (a target without noise)")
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
            clock.models.append(model)
            final = _Level(final.name, model, final.residual.with_model(model), final.mask,
                           final.image, final.quantisation)
            if out[0].accepted:
                theta, log_gain = out[2], out[3]

    same_level = search is final
    if outcome.status != "nonfinite" and opts.jacobian == "fd":
        final = _rotated(final, res, outcome, clock)
    if outcome.status != "nonfinite":
        searched = outcome
        if final.model.patterns == 1 and _noise_free(final, theta, log_gain):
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
            clock.models.append(judge)

            def on_point(k: int, loss: float, y: np.ndarray) -> None:
                if progress is not None:
                    progress(_fit_step(problem, res, clock, "valley", k, loss, y, False))

            valley = _valley.search(res, res.with_model(judge), outcome, on_point)
            if valley is not None:
                found, log_gain = res.split(valley.y)
                moved, theta = found - theta, found
                outcome = _after_valley(outcome, valley, res.linearize(valley.y), problem,
                                        moved)
    if outcome.status == "converged" and opts.jacobian == "ad":
        outcome = _verify_ad(final, res, outcome, clock)
    steps, accepted = counts
    if outcome.status == "nonfinite":
        level = final if res.model is final.model else search
        return _failed(problem, final, theta, log_gain, outcome,
                       _nonfinite_message(level, problem), history, steps, accepted, clock,
                       solver_name, delta, scans)
    return _finish(problem, final, res, outcome, theta, log_gain, history, steps, accepted,
                   clock, solver_name, delta, scans, valley, moved, searched)


# -- results ------------------------------------------------------------------------------------


def _settings(problem: FitProblem, solver_name: str, delta: float) -> dict[str, Any]:
    o = problem.options
    return {"solver": solver_name, "jacobian": o.jacobian, "loss": o.loss, "loss_scale": delta,
            "fresnel": o.fresnel, "ray_offset": o.ray_offset, "spp": o.spp,
            "exposure": o.exposure, "size": list(problem.size), "downsample": o.downsample,
            "seed": o.seed,
            "patterns": o.patterns if o.spp > 1 else 1, "refits": o.refits,
            "valley_patterns": o.valley_patterns}


def _mapping(names: tuple[str, ...], values: Any) -> types.MappingProxyType:
    return types.MappingProxyType({n: float(v) for n, v in zip(names, values, strict=True)})


def _fitted_scene(problem: FitProblem, theta: np.ndarray) -> Any:
    from rtfit.fitting._params import scene_values

    if not np.all(np.isfinite(theta)):
        return None
    try:
        return problem.scene.with_values(scene_values(problem.scene, problem.params, theta))
    except Exception:  # noqa: BLE001 (a value outside the representable range)
        return None


def _empty_result(problem: FitProblem, final: _Level, theta: np.ndarray, log_gain: float,
                  status: str, message: str, history: list[float], steps: int, accepted: int,
                  clock: _Clock, solver_name: str, delta: float,
                  scans: dict[str, tuple[tuple[float, float], ...]],
                  unconstrained: tuple[str, ...] = ()) -> FitResult:
    names = problem.names
    q = len(names) + problem.free_gain
    nan = np.full(q, np.nan)
    mnames = names + (("exposure",) if problem.free_gain else ())
    try:
        image = final.model.image(theta) if np.all(np.isfinite(theta)) else None
    except Exception:  # noqa: BLE001
        image = None
    gain = math.exp(log_gain) if math.isfinite(log_gain) else math.nan
    shape = final.model.shape
    render = np.full(shape, np.nan) if image is None else image.reshape(shape)
    residual = np.zeros(shape)
    flat = residual.reshape(-1)
    if image is not None:
        flat[final.residual.used] = final.residual.raw(image, log_gain)
    return FitResult(
        names=names, estimates=_mapping(names, theta), stderr=_mapping(names, nan[:len(names)]),
        stderr_noise=_mapping(mnames, nan), stderr_model=_mapping(mnames, nan),
        steps_px=_mapping(names, nan[:len(names)]),
        initial=_mapping(names, problem.theta0),
        exposure=gain if problem.free_gain else 1.0,
        exposure_stderr=math.nan if problem.free_gain else None, matrix_names=mnames,
        covariance=frozen(np.full((q, q), np.nan)), correlation=frozen(np.full((q, q), np.nan)),
        condition_number=math.nan, unconstrained=unconstrained, degenerate=(),
        converged=False, status=status, message=message, steps=steps, accepted=accepted,
        renders=clock.renders(), seconds=time.perf_counter() - clock.start,
        timing=types.MappingProxyType(clock.total()), cost=tuple(history),
        final_cost=history[-1] if history else math.nan,
        rms=math.sqrt(float(flat @ flat) / max(final.residual.n, 1)),
        render=frozen(render.astype(np.float32)), residual=frozen(residual.astype(np.float32)),
        mask=frozen(final.mask), scene=_fitted_scene(problem, theta), diagnostics=None,
        scan=types.MappingProxyType(scans), settings=types.MappingProxyType(
            _settings(problem, solver_name, delta)),
        warnings=problem.warnings)


def _constant(problem: FitProblem, final: _Level, theta: np.ndarray, clock: _Clock,
              solver_name: str, delta: float) -> FitResult:
    target = final.residual.target
    if target.size == 0:
        what = "no value of the target can be used (the mask is empty or every value is clipped)"
    else:
        what = (f"the target is constant (every used value is {float(target[0]):.6g}): it "
                f"constrains none of the parameters")
    return _empty_result(problem, final, theta, 0.0, "unidentifiable", what, [], 0, 0, clock,
                         solver_name, delta, {}, unconstrained=problem.names)


def _failed(problem: FitProblem, final: _Level, theta: np.ndarray, log_gain: float,
            outcome: _solve.Outcome, message: str, history: list[float], steps: int,
            accepted: int, clock: _Clock, solver_name: str, delta: float,
            scans: dict[str, tuple[tuple[float, float], ...]]) -> FitResult:
    return _empty_result(problem, final, theta, log_gain, outcome.status, message, history,
                         steps, accepted, clock, solver_name, delta, scans)


def _finish(problem: FitProblem, final: _Level, res: Residual, outcome: _solve.Outcome,
            theta: np.ndarray, log_gain: float, history: list[float], steps: int,
            accepted: int, clock: _Clock, solver_name: str, delta: float,
            scans: dict[str, tuple[tuple[float, float], ...]],
            valley: _valley.Valley | None = None,
            moved: np.ndarray | None = None, searched: bool = False) -> FitResult:
    opts = problem.options
    model = final.model
    p = len(problem.params)
    names = problem.names
    mnames = names + (("exposure",) if problem.free_gain else ())
    with clock.phase("statistics"):
        y = outcome.y
        r, jac_y = outcome.residual, outcome.jacobian
        if model.shrunk:
            # error bars and identifiability over the standard steps: a refinement's
            # steps end below the float32 resolution of the values, where differences
            # are rounding (an exactly fitted value's column reads 0)
            model = model.with_steps(problem.steps)
            clock.models.append(model)
            res = res.with_model(model)
            jac_y = None
        if r is None or jac_y is None:
            lin = res.linearize(y)
            r, jac_y = lin.residual, lin.jacobian
        jac_v = jac_y * res.scale  # ∂r/∂v
        v = y / res.scale
        images = model.pattern_images(theta)
        mean_image = np.mean(images, axis=0)
        gain = math.exp(log_gain)
        variance = None
        if len(images) > 1:
            _, slope = psi(res.raw(mean_image, log_gain), res.loss, res.delta)
            spread = np.var(np.array(images)[:, res.used], axis=0, ddof=1) / len(images)
            variance = (gain * slope) ** 2 * spread
        jac_theta = model.jacobian_at(theta)
        # one standard FD step (half a pixel of motion), whatever steps a refinement used
        sens = np.linalg.norm(gain * jac_theta[res.used], axis=0) * problem.steps
        image_norm = float(np.linalg.norm(gain * mean_image[res.used]))
        groups = _stats.blocks(res.used, model.size[0])
        debias = None
        if len(images) > 1:
            pats = res._patterns(y, jacobians=True)
            if pats is not None:
                vals, _, cols = pats
                k = len(vals)
                mean_v, mean_c = np.mean(vals, axis=0), np.mean(cols, axis=0)
                terms = sum((c - mean_c) * (val - mean_v)[:, None]
                            for c, val in zip(cols, vals, strict=True)) / (k * (k - 1))
                debias = terms * res.scale  # ∂/∂v, like jac_v
        unc = _stats.uncertainty(problem.params, problem.free_gain, v, jac_v, r, groups,
                                 variance, sens, image_norm, debias,
                                 None if valley is None else valley.extra_covariance(res.scale))
        raw = np.zeros(model.n_outputs)
        raw[res.used] = res.raw(mean_image, log_gain)
        final_cost = loss_value(raw[res.used], res.loss, res.delta)
        rms = math.sqrt(float(raw[res.used] @ raw[res.used]) / max(res.n, 1))
        se, se_noise, se_model = unc.stderr, unc.stderr_noise, unc.stderr_model
        theta_bar, gain_bar = theta, gain
    given = list(problem.warnings)
    diagnostics = None
    if opts.diagnose:
        with clock.phase("diagnostics"):
            diagnostics = _diagnostics(problem, final, theta_bar, gain_bar, mean_image, raw,
                                       images, clock, delta)
    converged = outcome.status == "converged"
    message = outcome.reason if converged else f"{outcome.status}: {outcome.reason}"
    unconstrained = unc.unconstrained
    if unconstrained:
        given.append(_unconstrained_text(unconstrained))
    for a, b, rho in unc.degenerate:
        given.append(f"{a} and {b} are not separately constrained (correlation {rho:+.5f}): "
                     f"the image fixes a combination of them only")
    valley_info = None
    if valley is not None and moved is not None:
        valley_info = types.MappingProxyType({
            "moved": _mapping(names, moved), "t": valley.t, "sigma_t": valley.sigma_t,
            "curvature": valley.curvature, "profile": valley.profile,
            "renders": valley.renders})
    if model.spp > 1:
        given.extend(_valley_warnings(unc, "settled" if valley is not None else
                                      "failed" if searched else "off"))
    if diagnostics is not None and diagnostics.mismatch and converged:
        given.append(diagnostics.text())
    shape = model.shape
    return FitResult(
        names=names, estimates=_mapping(names, theta_bar), stderr=_mapping(names, se[:p]),
        stderr_noise=_mapping(mnames, se_noise), stderr_model=_mapping(mnames, se_model),
        steps_px=_mapping(names, se[:p] / problem.steps * _steps.PIXELS),
        initial=_mapping(names, problem.theta0),
        exposure=gain_bar if problem.free_gain else 1.0,
        exposure_stderr=float(se[p]) if problem.free_gain else None, matrix_names=mnames,
        covariance=frozen(unc.covariance), correlation=frozen(unc.correlation),
        condition_number=unc.condition, unconstrained=unconstrained, degenerate=unc.degenerate,
        converged=converged, status=outcome.status, message=message, steps=steps,
        accepted=accepted, renders=clock.renders(), seconds=time.perf_counter() - clock.start,
        timing=types.MappingProxyType(clock.total()), cost=tuple(history),
        final_cost=final_cost, rms=rms, render=frozen(mean_image.reshape(shape).astype(np.float32)),
        residual=frozen(raw.reshape(shape).astype(np.float32)), mask=frozen(final.mask),
        scene=_fitted_scene(problem, theta_bar), diagnostics=diagnostics,
        scan=types.MappingProxyType(scans),
        settings=types.MappingProxyType(_settings(problem, solver_name, delta)),
        warnings=tuple(given), valley=valley_info)


def _valley_warnings(unc: _stats.Uncertainty, searched: str = "off") -> list[str]:
    """Pairs of fitted parameters correlated beyond ``_stats.VALLEY`` (and not degenerate).

    Along such a valley the image changes so little that a pixel-sampled model's own
    staircase (edges crossing its fixed sample positions) decides where the solver stops:
    on the calibration photos of ``rtfit bench calibration``, η fitted with a sphere's
    centre and radius moved by several standard errors with the model's seed alone. A
    valley search settles it (``searched``: ``"settled"``, ``"failed"`` — its profile
    had no minimum in reach — or ``"off"``); without one the warning says what to do.
    """
    corr = unc.correlation
    names = unc.names
    seen = {(a, b) for a, b, _ in unc.degenerate}
    out = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            rho = corr[i, j]
            if "exposure" in (names[i], names[j]) or (names[i], names[j]) in seen or \
                    not (np.isfinite(rho) and abs(rho) > _stats.VALLEY):
                continue
            head = f"{names[i]} and {names[j]} are correlated {rho:+.4f}: "
            if searched == "settled":
                out.append(head + "the image fixes their combination far better than "
                           "either; a valley search settled it, and the error bars include "
                           "the width of its profile")
            elif searched == "failed":
                out.append(head + "a valley search found no minimum of its profile within "
                           "reach, so along their combination the estimate depends on the "
                           "model's sample pattern and on the start by more than the error "
                           "bars say; fit with refits=4 (--refits 4), or fix one of them")
            else:
                out.append(head + "along their combination the estimate depends on the "
                           "model's sample pattern and on the start by more than the error "
                           "bars say; fit with valley_patterns=16 (--valley-patterns 16) or "
                           "refits=4 (--refits 4), or fix one of them")
    return out


def _unconstrained_text(names: tuple[str, ...]) -> str:
    one = len(names) == 1
    return (f"the target image does not constrain {', '.join(names)}: changing "
            f"{'it' if one else 'them'} leaves the render unchanged (not visible, or seen "
            f"only against a uniform backdrop); fix {'it' if one else 'them'} or use another "
            f"image")


def _diagnostics(problem: FitProblem, final: _Level, theta: np.ndarray, gain: float,
                 mean_image: np.ndarray, raw: np.ndarray, images: list[np.ndarray],
                 clock: _Clock, delta: float) -> _diagnose.Diagnostics:
    model = final.model
    res = final.residual
    shape = model.shape
    render = (gain * mean_image).reshape(shape)
    used_mask = np.zeros(model.n_outputs, dtype=bool)
    used_mask[res.used] = True
    pixel_used = used_mask.reshape(shape).all(axis=2) & final.mask
    sigma, floor = _diagnose.target_noise(final.image, render, pixel_used, final.quantisation)
    model_sigma = 0.0
    if len(images) > 1:
        spread = np.var(np.array(images)[:, res.used], axis=0, ddof=1) / len(images)
        model_sigma = gain * math.sqrt(float(np.mean(spread)))
    expected = math.hypot(sigma, model_sigma)  # NaN when the target's noise is unknown
    rms = math.sqrt(float(raw[res.used] @ raw[res.used]) / max(res.n, 1))
    scale = math.sqrt(float(res.target @ res.target) / max(res.n, 1))
    # no noise in the target nor in the model (a render fitted by a deterministic model):
    # no scale to judge a residual by
    exact = len(images) == 1 and sigma <= 1e-5 * scale  # a render fitted with its samples
    ratio = rms / max(expected, 1e-6 * scale) if expected > 0 and not exact else math.nan
    corr, share = _diagnose.structure(raw.reshape(shape), render, pixel_used)
    mismatch = bool(ratio > _diagnose.MISMATCH or (ratio > _diagnose.STRUCTURED_MISMATCH
                                                   and corr > _diagnose.STRUCTURED))
    suggestions: tuple[_diagnose.Suggestion, ...] = ()
    if mismatch:
        suggestions = _suggestions(problem, theta, gain, clock, delta, rms)
    return _diagnose.Diagnostics(rms, sigma, floor, model_sigma, expected, ratio, corr, share,
                                 mismatch, suggestions)


def _suggestions(problem: FitProblem, theta: np.ndarray, gain: float, clock: _Clock,
                 delta: float, rms: float) -> tuple[_diagnose.Suggestion, ...]:
    """Forward-difference columns of candidate parameters on a cheap copy."""
    names = _diagnose.candidates(problem.scene, problem.names, problem.free_gain)
    extra: list[FitParameter] = []
    for name in names:
        if name == "exposure":
            continue
        try:
            extra += resolve(problem.scene, [name])
        except Exception:  # noqa: BLE001 (a name this scene cannot fit)
            continue
    params = tuple(problem.params) + tuple(extra)
    width, height = problem.size
    k = factor(width, height, DIAGNOSE_PIXELS)
    values = np.concatenate([theta, [_start(problem, q) for q in extra]])
    level = _level(problem, "diagnose", k, max(min(int(problem.options.spp), 16), 1), clock,
                   delta, params=params, values=values)
    model, res = level.model, level.residual
    base = model.image(values)[res.used]
    cols = []
    for j, h in enumerate(model.steps * SUGGEST_STEP):  # a wide secant: the sampling's
        e = np.zeros_like(values)                      # staircase hardly shows in it
        e[j] = h
        cols.append(gain * (model.image(values + e)[res.used]
                            - model.image(values - e)[res.used]) / (2 * h))
    cols.append(base * gain)  # the exposure
    cols = np.stack(cols, axis=1)
    r = gain * base - res.target
    p = len(problem.params)
    fitted = np.concatenate([cols[:, :p], cols[:, -1:]], axis=1) if problem.free_gain \
        else cols[:, :p]
    cand = cols[:, p:] if "exposure" in names else cols[:, p:-1]
    cand_names = [q.name for q in extra] + (["exposure"] if "exposure" in names else [])
    found = _diagnose.suggest(cand, cand_names, fitted, r)
    return tuple(_diagnose.Suggestion(s.name, rms * math.sqrt(max(1 - s.share, 0.0)), s.share)
                 for s in found)

