"""A fit as a sequence of stages (:data:`STAGES`), each taking the fit's immutable
:class:`State` and returning a new one; each stage's docstring says what it does.

The *final* level renders at the problem's size with its spp, each render and Jacobian
the average of ``patterns`` sample patterns. When that is expensive (more than
``COARSE_SAMPLES`` samples per render) the search runs on a *coarse* level — the target
box-downsampled 2×, a quarter of the samples per pixel — and the final level only
finishes. Error bars, diagnostics and the verdict follow in :mod:`rtfit.fitting._verdict`.
What each stage buys is measured by ``rtfit bench fitting`` (its *stages* table: each
stage switched off in turn through :data:`OFF` or an option).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
import types
from collections.abc import Callable

import numpy as np

from rtfit import _runtime, seeds
from rtfit.fitting import _diagnose, _solve, _valley
from rtfit.fitting._levels import Clock, Fit, Level, State, make_level
from rtfit.fitting._model import RenderModel
from rtfit.fitting._options import FitOptions
from rtfit.fitting._params import derivative
from rtfit.fitting._problem import FitProblem
from rtfit.fitting._residual import Residual, best_log_gain, loss_value, psi
from rtfit.fitting._result import FitResult, FitStatus, FitStep
from rtfit.fitting._steps import fd_steps
from rtfit.fitting._targets import factor, frozen
from rtfit.fitting._verdict import constant, failed, finish

SCAN_ETA = (1.02, 3.0)
SCAN_POINTS = 24
SCAN_PIXELS = 160 * 120
SCAN_RATIO = 1.5
COARSE_SAMPLES = 150_000
RESTARTS = 2
# the coarse search ends at steps below a tenth of an FD step (the polish takes them)
COARSE_TOLERANCES = _solve.Tolerances(gtol=1.0, stol=4.0, xtol=0.1, retry=1.0)
# the polish: Levenberg–Marquardt on the final level, inside the region where the FD
# Jacobian describes the smooth part of the render (steps below LINEAR of every FD step);
# after a rejection, no step within one standard error (the patterns' staircase decides)
POLISH_TOLERANCES = _solve.Tolerances(gtol=0.25, stol=math.inf, retry=1.0)
POLISH_STEPS = 16
LINEAR = 0.5
# a solver step moves a bounded parameter's unconstrained value away from its nearer bound by
# at most this much: near a bound, where the value is exponential in it, a larger step leaves
# where the linear model holds (from a start on a bound it overshoots, or lands in the far
# bound's flat tail)
BOUNDED_REACH = 2.0
REFINE_TOLERANCES = _solve.Tolerances(gtol=0.0, stol=0.0, xtol=1e-3, ctol=0.0)
ROTATION_CAP = 3.0
# FD directions are rotated only where a pair of fitted parameters correlates beyond this in
# the search's Jacobian: without a valley there is no small remainder to measure, and the
# rotated steps' own staircase could stall the polish
ROTATION_CORRELATION = 0.5
# the valley's point takes the polish end's differences when it lies within this many steps of
# their centre (it moved along the valley, where the image barely changes)
VALLEY_REUSE = 0.5
AD_CHECK = 2.0  # standard errors from the FD model's minimum a converged AD fit may stop
# the staircase verdict's bar on the residual (:func:`_staircase`) is the scan's, not 1: the
# noise estimate (flat regions) misses the target's own sampling error on edges (a 64-spp
# render against the 2×16-spp model: √1.5 of it)
STAIRCASE = 8.0
STAIRCASE_VERDICT = SCAN_RATIO
STAIRCASE_JUDGED = 2.0  # a stall's predicted minimum this many SE away is judged (below: bars)
STAIRCASE_SIGMAS = 2.0  # ... and taken when its judged loss is lower by this many SD
STEPS_AGAIN = 2.0  # FD steps this far from those at the search's end are chosen again
STAIRCASE_RATIO = 1.1  # the local scan runs while the residual is above this
LOCAL_PARAMS = 3  # fits of at most this many parameters get a local scan
LOCAL_POINTS = 13  # ... of this many points per parameter
LOCAL_REACH = 0.6  # ... within this many FD steps
BASIN_STEPS = 3.0  # another parameter moved this many FD steps: the search may have bent it
BASIN_MARGIN = 1.1  # the start's scan competes with a best loss within this of the end's
BASIN_PATTERNS = 16  # patterns of the loss judging two ends
BASIN_SIGMAS = 3.0  # a loss lower by this many standard deviations of the difference decides
# stages switched off by name (the benchmark's ablation): "eta_scan" (the check of another
# basin too), "steps_again", "local_scan", "rotated", "refine", "staircase" (and with it
# "staircase_judge", its judge alone)
OFF: frozenset[str] = frozenset()


def _default_delta(problem: FitProblem) -> float:
    if problem.options.loss_scale is not None:
        return float(problem.options.loss_scale)
    values = np.asarray(problem.target.image)[problem.mask]
    values = values[np.isfinite(values)]
    top = float(np.percentile(values, 99)) if values.size else 1.0
    return 0.02 * (top if top > 0 else 1.0)


def _rotated(level: Level, res: Residual, outcome: _solve.Outcome) -> Level:
    """Where two fitted parameters correlate beyond ``ROTATION_CORRELATION``, the level
    with its FD directions along the principal axes of the Jacobian found by the search
    (the gain projected out), each step scaled so that it changes the image
    about as much as one FD step of the strongest axis (at most ``ROTATION_CAP`` times
    the parameters' own steps): a valley's own change is measured, not left as the small
    remainder of large columns."""
    jac = None if outcome.at is None else outcome.at.jacobian
    if jac is None or not _valley.correlated(jac, res.p, ROTATION_CORRELATION):
        return level
    p, h = res.p, level.model.steps
    # ∂r/∂(θ/h): columns per FD step
    cols = jac[:, :p] * res.scale[:p] / derivative((outcome.y / res.scale)[:p], res.params) * h
    if res.free_gain:
        g = jac[:, p:]
        cols = cols - g @ np.linalg.lstsq(g, cols, rcond=None)[0]
    w, vec = np.linalg.eigh(cols.T @ cols)
    scale = np.minimum(ROTATION_CAP, 1.0 / np.sqrt(np.maximum(w / w.max(), 1e-12)))
    return _with_model(level, level.model.with_directions((vec * scale) * h[:, None]))


def _noise_free(level: Level, theta: np.ndarray, log_gain: float) -> bool:
    """Whether the target shows no noise where the render is locally linear: together with a
    model of one sample pattern, a target that this model can match exactly (a render
    made with the same samples)."""
    if level.quantisation is not None:
        return False
    image = math.exp(log_gain) * level.model.image(theta).reshape(level.model.shape)
    sigma, _ = _diagnose.target_noise(level.image, image, level.mask, None)
    scale = float(np.sqrt(np.mean(level.residual.target ** 2))) if level.residual.n else 0.0
    return bool(sigma <= 1e-5 * max(scale, 1e-12))  # NaN (unknown) is not noise-free


def _quality(opts: FitOptions, level: Level, theta: np.ndarray, log_gain: float) -> float:
    """Residual RMS over the noise expected from the target (the ``noise`` option, or the
    model's own sampling error at ``target_spp``, or estimated) and the model's sampling.
    Unlike the diagnostics' (:func:`rtfit.fitting._verdict._diagnostics`), a one-pattern
    model's sampling error counts here (against a second pattern), and a given noise does
    not replace an 8-bit target's estimate that exceeds it."""
    model, res, gain = level.model, level.residual, math.exp(log_gain)
    image = model.image(theta)
    raw = res.raw(image, log_gain)
    rms = math.sqrt(float(raw @ raw) / max(raw.size, 1))
    render = (gain * image).reshape(model.shape)
    sigma, _ = _diagnose.target_noise(level.image, render, level.mask, level.quantisation)
    sigma = 0.0 if math.isnan(sigma) else sigma
    per_pattern = model_sigma = 0.0  # the sampling error of one pattern, of their mean
    if model.spp > 1:  # (one pattern: against a second one)
        images = model.pattern_images(theta) if model.patterns > 1 else \
            [image, model.image(theta, seed=seeds.seed("pattern", 1, model.seed))]
        per_pattern = gain * _diagnose.pattern_sigma(np.array(images)[:, res.used])
        model_sigma = per_pattern / math.sqrt(model.patterns)
    if opts.noise is not None:
        sigma = max(opts.noise, sigma if level.quantisation is not None else 0.0)
    elif opts.target_spp is not None:
        sigma = per_pattern * math.sqrt(model.spp / opts.target_spp)
    expected = math.hypot(sigma, model_sigma)
    floor = 1e-3 * math.sqrt(float(res.target @ res.target) / max(res.n, 1))
    return rms / max(expected, floor, 1e-12)


def _raw_at(model: RenderModel, res: Residual, free_gain: bool, log_gain: float,
            theta: np.ndarray) -> np.ndarray:
    """The raw residual of ``model``'s image at ``theta`` (a free exposure's best gain there)."""
    image = model.image(theta)
    return res.raw(image, best_log_gain(image[res.used], res.target) if free_gain else log_gain)


def _loss_at(level: Level, free_gain: bool, log_gain: float, theta: np.ndarray) -> float:
    """The level's loss at ``theta``, with the best gain there for a free exposure."""
    res = level.residual
    return loss_value(_raw_at(level.model, res, free_gain, log_gain, theta), res.loss, res.delta)


def _with_model(level: Level, model: RenderModel) -> Level:
    return dataclasses.replace(level, model=model, residual=level.residual.with_model(model))


def _is_constant(level: Level) -> bool:
    target = level.residual.target
    return target.size == 0 or bool(np.all(np.isfinite(target)) and np.ptp(target) == 0)


def _start(problem: FitProblem, progress: Callable[[FitStep], None] | None) -> tuple[Fit, State]:
    """The levels, the solvers (compiled) and the starting point, its gain the best one."""
    clock = Clock()
    with clock.phase("imports"):  # Mitsuba first (the two never initialise at once), then
        from rtfit import _mitsuba

        _mitsuba.mitsuba()  # JAX loading in the background (the solver steps wait for it)
        _runtime.preload()
    opts = problem.options
    with clock.phase("setup"):
        solver, solver_name = _solve.make_solver(opts.solver)
        polisher, _ = _solve.make_solver("lm")
        delta = _default_delta(problem)
        (width, height), spp = problem.size, int(opts.spp)
        coarse = opts.coarse is True or (
            opts.coarse == "auto" and width * height * spp > COARSE_SAMPLES and spp >= 4)
        coarse = coarse and width % 2 == 0 and height % 2 == 0 and min(width, height) >= 32
        final = make_level(problem, "final", 1, spp, clock, delta, patterns=opts.patterns)
        search = make_level(problem, "coarse", 2, max(spp // 4, 1), clock, delta,
                            patterns=opts.patterns) if coarse else final
        _solve.warm_up_later((solver, polisher), final.residual.q)
    state = State(problem, search, final, np.array(problem.theta0, dtype=np.float64), 0.0)
    if not _is_constant(search):
        with clock.phase("solver"):  # the search's first renders, while JAX loads
            state = _moved_to(state, state.theta)
            if opts.scan is not True:  # its own call finds them memoised
                search.residual.preconditioned(state.theta, state.log_gain)
    with clock.phase("compile"):  # after the first renders: JAX loads meanwhile
        for each in (solver, polisher):
            _solve.warm_up(each, final.residual.q)
    return Fit(opts, clock, progress, solver, polisher, solver_name, delta), state


def _report_step(fit: Fit, problem: FitProblem, res: Residual, name: str,
                 step: _solve.Step) -> None:
    if fit.progress is not None:
        t, g = res.split(step.y)
        fit.progress(FitStep(name, step.step, step.loss, types.MappingProxyType(
            {q.name: float(v) for q, v in zip(problem.params, t, strict=True)}),
            math.exp(g) if problem.free_gain else None, step.accepted,
            time.perf_counter() - fit.clock.start, fit.clock.tally.renders))


def _solved(fit: Fit, state: State, level: Level, theta: np.ndarray, log_gain: float,
            kind: str = "search") -> State:
    """``state`` after one solve on ``level`` from ``theta``: the search's (coarser on the
    coarse level), the polish (Levenberg–Marquardt within the FD's linear region) or a
    refinement round."""
    problem = state.problem
    tolerances, solver, limit, max_steps, name = {
        "search": (COARSE_TOLERANCES if level.name == "coarse" else _solve.Tolerances(),
                   fit.solver, None, problem.options.max_steps, level.name),
        "polish": (POLISH_TOLERANCES, fit.polisher, LINEAR, POLISH_STEPS, "polish"),
        "refine": (REFINE_TOLERANCES, fit.solver, None, problem.options.max_steps, "refine"),
    }[kind]
    with fit.clock.phase("solver"):
        res = level.residual.preconditioned(theta, log_gain)
        floor = (2.0**-23 * float(np.sqrt(np.mean(level.residual.target ** 2)))) ** 2
        outcome = _solve.solve(
            res, res.y_of(theta, log_gain), solver, max_steps=max_steps,
            tolerances=tolerances, restarts=RESTARTS if res.q > 1 else 0, floor=floor,
            limit=functools.partial(_allowed, res, limit),
            on_step=functools.partial(_report_step, fit, problem, res, name))
        theta, log_gain = res.split(outcome.y)
    if kind == "polish" and outcome.status is FitStatus.MAX_STEPS:  # its own budget
        outcome = dataclasses.replace(outcome, reason=(
            f"the polish ran out of its {POLISH_STEPS} steps (Levenberg-Marquardt; the "
            f"search's step budget is {problem.options.max_steps})"))
    return dataclasses.replace(
        state, outcome=outcome, res=res, theta=theta, log_gain=log_gain,
        history=state.history + tuple(outcome.history), steps=state.steps + outcome.steps,
        accepted=state.accepted + outcome.accepted)


def _allowed(res: Residual, region: float | None, y_a: np.ndarray, y_b: np.ndarray) -> bool:
    """Whether a solve may propose y_a → y_b: moving each bounded parameter's
    unconstrained value away from its nearer bound by at most ``BOUNDED_REACH``
    (:meth:`Residual.within_reach`), and (``region``) each parameter by less than
    that share of its FD step (the render is linear in the gain: only the parameters
    need the FD's region)."""
    return res.within_reach(y_a, y_b, BOUNDED_REACH) and (
        region is None or res.below(y_a, y_b, xtol=region, gain=False))


def _search(fit: Fit, state: State) -> State:
    """The search: the chosen solver on the search level."""
    return _solved(fit, state, state.search, state.theta, state.log_gain)


def _has_eta(state: State) -> bool:
    return any(q.is_eta for q in state.problem.params) and "eta_scan" not in OFF


def _scanned(fit: Fit, state: State, origins: tuple[np.ndarray, ...] = ()) -> tuple[State, bool]:
    """Each fitted η scanned on a cheap 1-spp copy (``SCAN_POINTS`` points uniform in
    1/η), the other parameters held at the current point or at each of ``origins``: the
    state at the best point (the ``(value, loss)`` points of its scans in ``scans``), and
    whether that beats the current one."""
    problem = state.problem
    with fit.clock.phase("solver"):
        loss = _scan_loss(fit, state)
        current = loss(state.theta)
        tried = [_scan_from(problem, loss, state.theta.copy(), current),
                 *(_scan_from(problem, loss, origin.copy(), loss(origin)) for origin in origins)]
        best, theta, scans = min(tried, key=lambda scanned: scanned[0])  # ties: the first
        better = best < 0.99 * current
        moved = _moved_to(state, theta) if better else dataclasses.replace(state, theta=theta)
    return dataclasses.replace(moved, scans=state.scans + scans), better


def _moved_to(state: State, theta: np.ndarray) -> State:
    """``state`` at ``theta``, a free exposure's gain the best one there."""
    search, log_gain = state.search, state.log_gain
    if state.problem.free_gain:
        log_gain = best_log_gain(search.model.image(theta)[search.residual.used],
                                 search.residual.target)
    return dataclasses.replace(state, theta=theta, log_gain=log_gain)


def _scan_loss(fit: Fit, state: State) -> Callable[[np.ndarray], float]:
    """The loss on a cheap 1-spp copy of the target (``SCAN_PIXELS``)."""
    problem = state.problem
    level = make_level(problem, "scan", factor(*problem.size, SCAN_PIXELS), 1, fit.clock, fit.delta)
    return functools.partial(_loss_at, level, problem.free_gain, state.log_gain)


def _scan_from(problem: FitProblem, loss: Callable[[np.ndarray], float], theta: np.ndarray,
               best: float) -> tuple[float, np.ndarray, tuple]:
    """Each η of ``theta`` (whose loss is ``best``) in turn set to the best of its scan:
    the best loss, its point and the scans' points."""
    scans = []
    for j, q in enumerate(problem.params):
        if not q.is_eta:
            continue
        lo = max(SCAN_ETA[0], q.lo + 1e-3 * (1 + abs(q.lo)))
        hi = min(SCAN_ETA[1], q.hi - 1e-3 * (1 + abs(q.hi)))
        if not lo < hi:
            continue
        points, best_value = [], theta[j]
        for value in 1.0 / np.linspace(1.0 / lo, 1.0 / hi, SCAN_POINTS):
            trial = theta.copy()
            trial[j] = value
            points.append((float(value), float(cost := loss(trial))))
            if cost < best:
                best, best_value = cost, value
        theta[j] = best_value
        scans.append((q.name, tuple(points)))
    return best, theta, tuple(scans)


def _scan_first(fit: Fit, state: State) -> State:
    """``scan=True``: each η scanned before the search."""
    return _scanned(fit, state)[0] if fit.opts.scan is True and _has_eta(state) else state


def _scan_if_poor(fit: Fit, state: State) -> State:
    """``scan="auto"``: when the search left the residual above ``SCAN_RATIO``× the noise
    (at the noise, a search that stopped short of its tolerances explains the image), each
    η scanned beside the search's end and beside the start (a search from an η far off can
    bend the other parameters to fit that η, hiding the right one from a scan beside
    them), and the search repeated from the best point if it fits better."""
    if fit.opts.scan != "auto" or not _has_eta(state):
        return state
    with fit.clock.phase("solver"):
        poor = _quality(fit.opts, state.search, state.theta, state.log_gain) > SCAN_RATIO
    if not poor:
        return state
    scanned, better = _scanned(fit, state, (state.problem.theta0,))
    return _search(fit, scanned) if better else dataclasses.replace(state, scans=scanned.scans)


def _other_basin(fit: Fit, state: State) -> State:
    """A search that moved a parameter besides η by more than ``BASIN_STEPS`` FD steps
    may have bent it to the start's η (a ball's distance and size trade against its η),
    into another basin than the truth's with the residual at the noise: each η is scanned
    beside the start. A best more than a scan interval from the fit's η and within
    ``BASIN_MARGIN`` of the end's loss on the scan's copy starts the search again; if that
    ends as far away, a ``BASIN_PATTERNS``-pattern loss on the final level judges the two
    ends: one lower by ``BASIN_SIGMAS`` standard deviations of the difference (√Σc² of the
    values' shares c, random through the noise and the sampling) is kept, else both
    explain the image (``State.ambiguous``; the lower one kept)."""
    problem, theta = state.problem, state.theta
    eta = np.array([q.is_eta for q in problem.params])
    moved = np.abs(theta - problem.theta0) / np.maximum(problem.steps, 1e-300)
    if fit.opts.scan != "auto" or not _has_eta(state) or state.scans or \
            not np.any(moved[~eta] > BASIN_STEPS):
        return state
    interval = (1 / SCAN_ETA[0] - 1 / SCAN_ETA[1]) / (SCAN_POINTS - 1)
    def apart(a: np.ndarray) -> bool:  # η more than a scan interval from the fit's
        return bool(np.any(np.abs(1 / a[eta] - 1 / theta[eta]) > interval))

    with fit.clock.phase("solver"):
        loss = _scan_loss(fit, state)
        best, start, scans = _scan_from(problem, loss, problem.theta0.copy(), math.inf)
        state = dataclasses.replace(state, scans=scans)
        if not (apart(start) and best < BASIN_MARGIN * loss(theta)):
            return state
    other = _search(fit, _moved_to(state, start))
    if other.failed or not apart(other.theta):  # (back in the fit's basin)
        return state.counted(other)
    with fit.clock.phase("solver"):
        losses, spread = _judged(state, [(state.theta, state.log_gain),
                                         (other.theta, other.log_gain)])
    kept = (other if losses[1] < losses[0] else state).counted(other)
    difference = abs(losses[0] - losses[1])
    if difference > BASIN_SIGMAS * spread:
        return kept
    j = int(np.argmax(eta))
    both = " and ".join(f"{problem.params[j].name} = {each.theta[j]:.5g} (loss {value:.6g})"
                        for value, each in sorted(zip(losses, (state, other), strict=True),
                                                  key=lambda pair: pair[0]))
    return dataclasses.replace(kept, ambiguous=(
        f"two answers explain the image equally well, {both}: their losses differ by "
        f"{difference:.2g}, {difference / spread:.2g} times the spread the noise and the "
        f"model's sampling give the difference ({BASIN_SIGMAS:g} would decide); fix or bound "
        f"another parameter, or start nearer one of them"))


def _judged(state: State, points: list[tuple[np.ndarray, float]]) -> tuple[list[float], float]:
    """The losses of two points (θ, log gain; a free exposure's best gain at each) under
    ``BASIN_PATTERNS`` patterns of the final level's model (one at pixel centres; the valley
    search's judge seeds), and the standard deviation of their difference that the noise
    and the sampling give it (√Σc² of the values' shares c)."""
    model, free_gain = state.final.model, state.problem.free_gain
    judge = model.with_patterns(BASIN_PATTERNS if model.spp > 1 else 1).with_seed(
        seeds.seed("valley", 0, model.seed))
    res = state.final.residual.with_model(judge)
    shares = [0.5 * psi(_raw_at(judge, res, free_gain, log_gain, theta), res.loss,
                        res.delta)[0] ** 2 for theta, log_gain in points]
    return [float(np.sum(share)) for share in shares], float(np.linalg.norm(shares[0] - shares[1]))


def _steps_again(fit: Fit, state: State) -> State:
    """FD steps are chosen at the start; a start far from the answer (η at its bound)
    gives steps that do not fit it: where they would be chosen more than
    ``STEPS_AGAIN``× otherwise, they are chosen there again and the search repeated (not
    at a bound, where a step kept inside it is none: the verdict sees the bound)."""
    problem = state.problem
    here = fd_steps(problem.scene, problem.params, state.theta, problem.size)
    ratio = here / np.maximum(problem.steps, 1e-300)
    if "steps_again" in OFF or not np.all(here > 0) or not np.any(
            (ratio > STEPS_AGAIN) | (ratio < 1 / STEPS_AGAIN)):
        return state
    final = _with_model(state.final, state.final.model.with_steps(here))
    search = final if state.search is state.final else _with_model(
        state.search, state.search.model.with_steps(
            fd_steps(problem.scene, problem.params, state.theta, state.search.model.size)))
    return _search(fit, dataclasses.replace(
        state, problem=dataclasses.replace(problem, steps=frozen(here)), search=search,
        final=final))


def _local_scan(fit: Fit, state: State) -> State:
    """While the residual stays above ``STAIRCASE_RATIO`` × the noise, each parameter of a
    fit of at most ``LOCAL_PARAMS`` on its own at ``LOCAL_POINTS`` points within
    ±``LOCAL_REACH`` FD steps: the FD Jacobian averages the loss over a step, so a minimum
    closer than that to the search's end is found by looking; the search is repeated
    from the best point if its loss is lower than the current one's by more than 1 %."""
    problem, level, theta = state.problem, state.search, state.theta
    if fit.opts.scan is False or len(problem.params) > LOCAL_PARAMS or "local_scan" in OFF:
        return state
    with fit.clock.phase("solver"):
        if _quality(fit.opts, level, theta, state.log_gain) <= STAIRCASE_RATIO:
            return state
        loss = functools.partial(_loss_at, level, problem.free_gain, state.log_gain)
        current = best = loss(theta)
        best_theta = theta
        steps = fd_steps(problem.scene, problem.params, theta, level.model.size)
        for j, q in enumerate(problem.params):
            for t in np.linspace(-LOCAL_REACH, LOCAL_REACH, LOCAL_POINTS):
                trial = best_theta.copy()
                trial[j] = theta[j] + t * steps[j]
                if t != 0 and q.lo < trial[j] < q.hi and (cost := loss(trial)) < best:
                    best, best_theta = cost, trial
    if not best < 0.99 * current:
        return state
    return _search(fit, dataclasses.replace(state, theta=best_theta))


def _final_stage(fit: Fit, state: State) -> State:
    """On the final level, with FD directions along the search's principal axes where
    fitted parameters correlate (:func:`_rotated`): a target
    without noise fitted by a one-pattern model is refined (:func:`_refine`), a
    pixel-integrated model polished, a pixel-centre model keeps the search's answer. A
    final stage that did not move leaves the search's verdict standing."""
    opts, same_level, final = fit.opts, state.search is state.final, state.final
    if opts.jacobian == "fd" and "rotated" not in OFF:
        final = _rotated(final, state.res, state.outcome)
    state = dataclasses.replace(state, final=final)
    if final.model.patterns == 1 and opts.target_spp is None and not opts.noise and \
            "refine" not in OFF and _noise_free(final, state.theta, state.log_gain):
        done = _refine(fit, dataclasses.replace(state, wide=final.model))
    elif final.model.spp > 1:
        done = _solved(fit, state, final, state.theta, state.log_gain, "polish")
    else:  # pixel centres: the search's answer stands (no sampling error to average)
        return state
    if done.failed:
        return state.counted(done)
    out, searched = done.outcome, state.outcome
    if out.accepted == 0 and (
            (same_level and searched.status is FitStatus.CONVERGED)
            or (searched.status is FitStatus.STALLED and out.status is FitStatus.CONVERGED)):
        # the final stage did not move: the search's verdict stands (the point, and its
        # linearization in the final stage's coordinates, are the same)
        out = dataclasses.replace(out, status=searched.status, reason=searched.reason)
    return dataclasses.replace(done, outcome=out)


def _refine(fit: Fit, state: State) -> State:
    """A target without noise (a render) fitted down to the model's float32 precision:
    rounds of the search solver with FD steps shrinking from an eighth of the usual ones,
    so that the Jacobian becomes the local derivative of the render between sample flips,
    until the loss is zero or the steps reach 1e-6 of the usual ones. The search's status
    stands unless a round does better."""
    h0 = state.final.model.steps
    steps = h0 / 8
    best = last = state
    while np.all(steps >= 1e-6 * h0) and best.outcome.history[-1] > 0.0:
        level = _with_model(best.final, best.final.model.with_steps(steps))
        last = _solved(fit, last, level, best.theta, best.log_gain, "refine")
        if last.failed:
            break
        moved = np.abs(last.theta - best.theta)
        if last.outcome.accepted and last.outcome.history[-1] < best.outcome.history[-1]:
            best = dataclasses.replace(last, final=level, outcome=dataclasses.replace(
                last.outcome, status=FitStatus.CONVERGED,
                reason="refined to the model's precision (a target without noise): FD "
                       "steps shrunk until no step lowers the loss"))
        steps = np.clip(4 * moved, steps / 64, steps / 8)
    return best.counted(last)


def _valley_search(fit: Fit, state: State) -> State:
    """When two fitted parameters correlate beyond ``_valley.CORRELATION``, the weakest
    direction settled by its profile under a many-pattern loss (:mod:`rtfit.fitting._valley`;
    pixel-integrated models of several patterns: one pattern means a target rendered with
    the model's own samples), with FD or AD Jacobians (small errors in AD's edge terms
    move where the solver stops along the valley by several of its standard errors). The
    profile's minimum is the fit's unless the polish ran out of steps with the other
    directions' last correction there beyond √ctol standard errors. The point there is
    linearised with the polish end's differences when it lies within ``VALLEY_REUSE`` of
    their steps from their centre."""
    opts, model, res, problem, out = (fit.opts, state.final.model, state.res,
                                      state.problem, state.outcome)
    if not (opts.valley_patterns > 0 and model.spp > 1 and model.patterns > 1):
        return state
    with fit.clock.phase("solver"):
        judge = model.with_patterns(opts.valley_patterns).with_seed(  # the search's own
            seeds.seed("valley", 0, model.seed))
        valley = _valley.search(res, res.with_model(judge), out, functools.partial(
            _report_step, fit, problem, res, "valley"))
        if valley is None:
            return dataclasses.replace(state, valley_searched=True)
        found, log_gain = res.split(valley.y)
        moved = found - state.theta
        j = int(np.argmax(np.abs(moved) / np.maximum(problem.steps, 1e-300)))
        text = (f"a valley search ({len(valley.profile)} points of a "
                f"{opts.valley_patterns}-pattern loss) moved {problem.names[j]} by "
                f"{moved[j]:+.3g}")
        if out.status in (FitStatus.CONVERGED, FitStatus.STALLED) or (
                out.status is FitStatus.MAX_STEPS
                and valley.strong ** 2 <= _solve.Tolerances().ctol):
            status, reason = FitStatus.CONVERGED, (
                f"{text} to the minimum of its profile, the other directions re-solved at "
                f"each of its points")
        else:
            status, reason = out.status, f"{out.reason}; {text}"
        model = model.with_reuse(VALLEY_REUSE)
        res = res.with_model(model)
        out = dataclasses.replace(out, y=valley.y, at=res.linearize(valley.y), status=status,
                                  reason=reason)
    return dataclasses.replace(state, final=_with_model(state.final, model), res=res,
                               theta=found, log_gain=log_gain, outcome=out, valley=valley,
                               moved=moved, valley_searched=True)


def _staircase(fit: Fit, state: State, judge: bool = True) -> State:
    """A stall within ``STAIRCASE`` standard errors of the solver's predicted minimum: no
    step lowers the loss, though the solver's linear model puts its minimum a few standard
    errors away (the model's sampling staircase, whose steps the FD Jacobian does not see).
    Where that minimum is more than ``STAIRCASE_JUDGED`` standard errors away
    (pixel-integrated models), a :func:`_judged` loss compares it with the stall: lower by
    ``STAIRCASE_SIGMAS`` standard deviations of the difference, the polish starts again from
    it (its end judged here once more, without a judge). Otherwise, where the judge found it
    no lower or the residual is within ``STAIRCASE_VERDICT``× the noise (nearer minima are
    not judged), the point is a minimum of the loss actually rendered: converged, the
    predicted step (in v = y/scale) joining the error bars, so that the minimum the model
    predicts lies within them; a residual above the noise is the diagnostics' to judge
    (:mod:`rtfit.fitting._verdict`). A converged pixel-integrated
    fit's bars take its predicted remaining step likewise (where no smaller step lowered
    the loss, up to √ctol standard errors; the valley search's bars have their own)."""
    out = state.outcome
    if out.status is FitStatus.CONVERGED and out.at is not None and out.decrement > 0 and \
            state.final.model.spp > 1 and state.valley is None and "staircase" not in OFF:
        return _bars_with_step(state, out.at.gauss_newton_step())
    if "staircase" in OFF or out.status is not FitStatus.STALLED or out.at is None or \
            not out.decrement <= STAIRCASE:  # (NaN: no prediction)
        return state
    with fit.clock.phase("solver"):
        quality = _quality(fit.opts, state.final, state.theta, state.log_gain)
    judged = judge and out.decrement > STAIRCASE_JUDGED and state.final.model.spp > 1 and \
        "staircase_judge" not in OFF
    if quality > STAIRCASE_VERDICT and not judged:
        return state
    step = out.at.gauss_newton_step()
    if judged:
        theta, log_gain = state.res.split(out.y + step)
        with fit.clock.phase("solver"):
            (here, there), spread = _judged(state, [(state.theta, state.log_gain),
                                                    (theta, log_gain)])
        if (lower := here - there) > STAIRCASE_SIGMAS * spread:
            done = _solved(fit, state, state.final, theta, log_gain, "polish")
            if done.failed:
                return state.counted(done)
            done = _staircase(fit, done, judge=False)
            return dataclasses.replace(done, outcome=dataclasses.replace(
                done.outcome, reason=(
                    f"a {BASIN_PATTERNS}-pattern loss put the solver's predicted minimum, "
                    f"{out.decrement:.2g} standard errors from where no step lowered the "
                    f"loss, lower by {lower / max(spread, 1e-300):.2g} standard deviations of "
                    f"the difference; polished from there: {done.outcome.reason}")))
    if quality <= STAIRCASE_VERDICT:
        reason = (f"no step lowers the loss and the residual is at the noise; the solver's "
                  f"model puts the minimum {out.decrement:.2g} standard errors away, on the "
                  f"model's sampling staircase, and the error bars include that step")
    else:
        reason = (f"no step lowers the loss, and a {BASIN_PATTERNS}-pattern loss does not put "
                  f"the solver's predicted minimum, {out.decrement:.2g} standard errors "
                  f"away, lower; the error bars include that step")
    return _bars_with_step(dataclasses.replace(state, outcome=dataclasses.replace(
        out, status=FitStatus.CONVERGED, reason=reason)), step)


def _bars_with_step(state: State, step: np.ndarray) -> State:
    """``state`` with the solver's predicted ``step`` (its coordinates y) joining the error
    bars, as a covariance in v = y/scale."""
    step = step / state.res.scale
    return dataclasses.replace(state, extra=state.extra + (np.outer(step, step),))


def _noise_free_bars(fit: Fit, state: State) -> State:
    """The staircase's share of a noise-free fit's covariance (in v = y/scale): a model
    sampled at pixel centres matches a target only to the pixels its staircase flips. The
    whole residual as one systematic error through the usual FD steps' Jacobian (whose
    secant sees edges move smoothly, as the flips do), ‖r‖² (JᵀJ)⁻¹, bounds how far the
    estimate may sit from where the flips vanish (l2 fits; zero for the robust losses,
    whose residual holds outliers the loss sets aside). An estimate on a flip itself can
    leave a smooth residual that the point samples' own derivative, which no central
    difference across the flip gives, still reduces: its Gauss–Newton step, where rendered
    it lowers the loss, joins the bars too."""
    res, wide, theta, log_gain = state.res, state.wide, state.theta, state.log_gain
    if wide is None:
        return state
    term = np.zeros((res.q, res.q))
    p, gain = res.p, math.exp(log_gain)
    with fit.clock.phase("statistics"):
        r = res.raw(wide.image(theta), log_gain)
        if res.loss == "l2":
            fd = wide if wide.jacobian == "fd" else wide.with_jacobian("fd")  # AD fits too
            jac = gain * fd.jacobian_at(theta)[res.used]
            chain = 1.0 / derivative((res.y_of(theta, log_gain) / res.scale)[:p], res.params)
            term[:p, :p] = float(r @ r) * np.linalg.pinv(jac.T @ jac) * np.outer(chain, chain)
            points = gain * wide.with_point_derivatives().jacobian_at(theta)[res.used]
            step = np.linalg.lstsq(points, -r, rcond=None)[0]
            there = theta + step
            if np.any(step) and all(q.lo < t < q.hi for q, t in zip(res.params, there,
                                                                       strict=True)):
                moved = res.raw(wide.image(there, keep=False), log_gain)
                if moved @ moved < r @ r:
                    term[:p, :p] += np.outer(step * chain, step * chain)
    return dataclasses.replace(state, extra=state.extra + (term,))


def _check_ad(fit: Fit, state: State) -> State:
    """An AD fit's end point linearised again with central differences, whose Jacobian
    gives the error bars (AD's edge terms only approximate edges' motion and miss quads'
    edges in mirrors and through glass; the FD secant sees the staircase as an FD fit's
    does). A converged fit whose FD model puts the minimum within ``AD_CHECK`` standard
    errors stands; otherwise the FD model's step is rendered: one that does not lower the
    loss, with the residual at the noise, leaves a minimum (:func:`_staircase`); else the
    polish goes on with central differences from there, :func:`_staircase` judging its end."""
    out = state.outcome
    if fit.opts.jacobian != "ad":
        return state
    base = state.final.model if state.wide is None else state.wide  # (before a refinement)
    final = _with_model(state.final, base.with_jacobian("fd"))
    res = state.res.with_model(final.model)
    with fit.clock.phase("solver"):
        lin = res.linearize(out.y)
    if not lin.finite:
        return state
    d2 = lin.decrement2()
    dec = math.sqrt(d2 / lin.sigma2()) if d2 > 0 else 0.0
    state = dataclasses.replace(state, final=final, res=res,
                                outcome=dataclasses.replace(out, at=lin, decrement=dec))
    if out.status is FitStatus.CONVERGED and dec <= AD_CHECK:
        return dataclasses.replace(state, outcome=dataclasses.replace(
            state.outcome, reason=f"{out.reason}; central differences at its end put their "
                                  f"model's minimum {dec:.2g} standard errors away"))
    step = lin.gauss_newton_step()
    with fit.clock.phase("solver"):
        lowers = res.evaluate(out.y + step) < lin.loss
    if not lowers:
        judged = _staircase(fit, dataclasses.replace(state, outcome=dataclasses.replace(
            state.outcome, status=FitStatus.STALLED)))
        if judged.outcome.status is FitStatus.CONVERGED:
            return judged
    done = _staircase(fit, _solved(fit, state, final, state.theta, state.log_gain, "polish"))
    return dataclasses.replace(done, outcome=dataclasses.replace(done.outcome, reason=(
        f"continued with central differences from the end of the AD Jacobian's fit "
        f"({dec:.2g} standard errors from their model's minimum): {done.outcome.reason}")))


STAGES = (_scan_first, _search, _scan_if_poor, _other_basin, _steps_again, _local_scan,
          _final_stage, _valley_search, _staircase, _noise_free_bars, _check_ad)


def run(problem: FitProblem, progress: Callable[[FitStep], None] | None = None) -> FitResult:
    """Fit ``problem``: its :data:`STAGES` in turn, each from the state the one before
    left, until one fails (see the module docstring); never raises for a failed fit. Error
    bars, diagnostics and the verdict: :mod:`rtfit.fitting._verdict`."""
    fit, state = _start(problem, progress)
    if _is_constant(state.search):
        return constant(fit, state)
    for stage in STAGES:
        state = stage(fit, state)
        if state.failed:
            return failed(fit, state)
    return finish(fit, state)
