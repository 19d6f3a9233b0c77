"""The end of a fit: its error bars, diagnostics and verdict, as a :class:`FitResult`.

A converged fit whose estimate sits at a bound is ``at_bound``; one with a parameter the
image does not constrain (or whose error bar moves edges by more than ``WEAK`` of the
image) ``unidentifiable``; one whose render explains less than ``_diagnose.EXPLAINED``
of the target's variance, that leaves a target without noise unmatched beyond its
staircase's flips, or whose residual beyond noise is smooth (``_diagnose.SMOOTH``:
light the model lacks, which the parameters absorb), ``mismatch``: no error bar covers
such a residual. A parameter whose FD step changes fewer than ``MIN_PIXELS`` pixels is
``unidentifiable`` also when the solver stalled on it or ran out of steps (its loss is a
staircase of a few sample flips). A converged fit whose search found two ends in different
basins of η that explain the image equally well (:func:`rtfit.fitting._run._other_basin`) is
``ambiguous``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
import types
from typing import Any

import numpy as np

from rtfit.fitting import _diagnose, _stats, _steps
from rtfit.fitting._levels import Clock, Fit, State, make_level
from rtfit.fitting._params import FitParameter, component_value, resolve, scene_values
from rtfit.fitting._problem import FitProblem
from rtfit.fitting._residual import Residual, loss_value, psi
from rtfit.fitting._result import FitNote, FitResult, FitStatus
from rtfit.fitting._steps import fd_steps
from rtfit.fitting._targets import factor, frozen

DIAGNOSE_PIXELS = 100 * 75
WEAK = 0.25  # an error bar of FD steps moving edges by this share of the image: no constraint
AT_BOUND = 0.1  # an estimate within this many FD steps of a bound is pinned there
MIN_PIXELS = 16  # fewer pixels changed by an FD step: a speck (:func:`_specks`)
CHANGED = 1e-4  # ... each by more than this share of the target's RMS
_STOPPED = {FitStatus.STALLED: "stalled", FitStatus.MAX_STEPS: "ran out of steps"}


def _mapping(names: tuple[str, ...], values: Any) -> types.MappingProxyType:
    return types.MappingProxyType({n: float(v) for n, v in zip(names, values, strict=True)})


def _result(fit: Fit, state: State, gain: float, **fields: Any) -> FitResult:
    """A :class:`FitResult` of ``fields`` and what every result says of the fit."""
    problem, o, clock = state.problem, state.problem.options, fit.clock
    names = problem.names
    settings = {"solver": fit.solver_name, "jacobian": o.jacobian, "loss": o.loss,
                "loss_scale": fit.delta, "fresnel": o.fresnel, "ray_offset": o.ray_offset,
                "spp": o.spp, "exposure": o.exposure, "size": list(problem.size),
                "downsample": o.downsample, "seed": o.seed,
                "patterns": o.patterns if o.spp > 1 else 1,
                "valley_patterns": o.valley_patterns,
                "prefilter": o.prefilter and o.spp > 1,  # (pixel-integrated models only)
                "noise": o.noise,
                "target_spp": o.target_spp}
    scene = None
    with contextlib.suppress(Exception):  # a value outside the representable range
        if np.all(np.isfinite(state.theta)):
            scene = problem.scene.with_values(scene_values(problem.scene, problem.params,
                                                           state.theta))
    return FitResult(
        names=names, estimates=_mapping(names, state.theta),
        initial=_mapping(names, problem.theta0), exposure=gain if problem.free_gain else 1.0,
        matrix_names=names + (("exposure",) if problem.free_gain else ()),
        steps=state.steps, accepted=state.accepted, renders=clock.tally.renders,
        seconds=time.perf_counter() - clock.start, timing=types.MappingProxyType(clock.total()),
        cost=tuple(state.history), mask=frozen(state.final.mask),
        scene=scene, scan=types.MappingProxyType(dict(state.scans)),
        settings=types.MappingProxyType(settings), **fields)


def _empty_result(fit: Fit, state: State, status: FitStatus, message: str,
                  unconstrained: tuple[str, ...] = ()) -> FitResult:
    problem, final, theta, log_gain = state.problem, state.final, state.theta, state.log_gain
    names, mnames = problem.names, problem.names + (("exposure",) if problem.free_gain else ())
    nan = np.full(len(mnames), np.nan)
    image = None
    with contextlib.suppress(Exception):
        image = final.model.image(theta) if np.all(np.isfinite(theta)) else None
    shape = final.model.shape
    render = np.full(shape, np.nan) if image is None else image.reshape(shape)
    residual = np.zeros(shape)
    flat = residual.reshape(-1)
    if image is not None:
        flat[final.residual.used] = final.residual.raw(image, log_gain)
    return _result(
        fit, state, math.exp(log_gain) if math.isfinite(log_gain) else math.nan,
        stderr=_mapping(names, nan[:len(names)]), stderr_noise=_mapping(mnames, nan),
        stderr_model=_mapping(mnames, nan), steps_px=_mapping(names, nan[:len(names)]),
        exposure_stderr=math.nan if problem.free_gain else None,
        covariance=frozen(np.outer(nan, nan)), correlation=frozen(np.outer(nan, nan)),
        condition_number=math.nan, unconstrained=unconstrained, degenerate=(),
        converged=False, status=status, message=message,
        final_cost=state.history[-1] if state.history else math.nan,
        rms=math.sqrt(float(flat @ flat) / max(final.residual.n, 1)),
        render=frozen(render.astype(np.float32)), residual=frozen(residual.astype(np.float32)),
        diagnostics=None, warnings=problem.warnings)


def constant(fit: Fit, state: State) -> FitResult:
    """The result for a target that constrains nothing: empty, or one value throughout."""
    target = state.final.residual.target
    if target.size == 0:
        what = "no value of the target can be used (the mask is empty or every value is clipped)"
    else:
        what = (f"the target is constant (every used value is {float(target[0]):.6g}): it "
                f"constrains none of the parameters")
    return _empty_result(fit, state, FitStatus.UNIDENTIFIABLE, what,
                         unconstrained=state.problem.names)


def failed(fit: Fit, state: State) -> FitResult:
    """The result for a fit whose renders or residuals were not finite."""
    level = state.final if state.res.model is state.final.model else state.search
    if level.model.error is not None:
        message = f"the renderer failed: {level.model.error}"
    elif bad := int(np.count_nonzero(~np.isfinite(level.residual.target))):
        message = (f"the residuals are not finite: the target has {bad} non-finite value(s) "
                   f"inside the mask")
    else:
        message = "the residuals are not finite at the starting point"
    return _empty_result(fit, state, state.outcome.status, message)


def finish(fit: Fit, state: State) -> FitResult:
    """Error bars, diagnostics and the verdict of a fit that ran every stage."""
    problem, final, res, outcome = state.problem, state.final, state.res, state.outcome
    theta, log_gain, valley, wide = state.theta, state.log_gain, state.valley, state.wide
    opts, model, p, names = problem.options, final.model, len(problem.params), problem.names
    with fit.clock.phase("statistics"):
        y, at = outcome.y, outcome.at
        r, jac_y = (None, None) if at is None else (at.residual, at.jacobian)
        if model.shrunk:
            # error bars and identifiability over the standard steps: a refinement's
            # steps end below the float32 resolution of the values, where differences
            # are rounding (an exactly fitted value's column reads 0)
            model = model.with_steps(problem.steps)
            res = res.with_model(model)
            jac_y = None
        if r is None or jac_y is None:
            lin = res.linearize(y)
            r, jac_y = lin.residual, lin.jacobian
        jac_v, v = jac_y * res.scale, y / res.scale  # ∂r/∂v at v
        images = model.pattern_images(theta)
        mean_image, gain = np.mean(images, axis=0), math.exp(log_gain)
        deviations = per_pattern = None  # per_pattern: one pattern's sampling error (no gain)
        if len(images) > 1:
            _, slope = psi(res.raw(mean_image, log_gain), res.loss, res.delta)
            used_images = np.array(images)[:, res.used]
            per_pattern = _diagnose.pattern_sigma(used_images)
            deviations = gain * slope * (used_images - mean_image[res.used])
        jac_theta = model.jacobian_at(theta)
        # one standard FD step (half a pixel of motion), whatever steps a refinement used
        jac_wide = jac_theta if wide is None else wide.jacobian_at(theta)
        sens = np.linalg.norm(gain * jac_wide[res.used], axis=0) * problem.steps
        image_norm = float(np.linalg.norm(gain * mean_image[res.used]))
        debias = None
        if (pats := None if per_pattern is None else res._patterns(y, jacobians=True)) is not None:
            vals, cols = pats
            k = len(vals)
            mean_v, mean_c = np.mean(vals, axis=0), np.mean(cols, axis=0)
            debias = sum((c - mean_c) * (val - mean_v)[:, None]  # ∂/∂v, like jac_v
                         for c, val in zip(cols, vals, strict=True)) / (k * (k - 1)) * res.scale
        extra = None if valley is None else valley.extra_covariance(res.scale)
        args = (problem.params, problem.free_gain, v, jac_v, r,
                _stats.blocks(res.used, model.size[0]), deviations, sens, image_norm, debias)
        pixels = res.used // 3  # a pixel's channels share its samples
        plain = _stats.uncertainty(*args, extra, pixels)  # what the image constrains
        for more in state.extra:
            extra = more + (0.0 if extra is None else extra)
        unc = _stats.uncertainty(*args, extra, pixels) if state.extra else plain
        raw = np.zeros(model.n_outputs)
        raw[res.used] = res.raw(mean_image, log_gain)
        final_cost = loss_value(raw[res.used], res.loss, res.delta)
        rms = math.sqrt(float(raw[res.used] @ raw[res.used]) / max(res.n, 1))
        se, se_noise, se_model = unc.stderr, unc.stderr_noise, unc.stderr_model
    given = list(problem.warnings)
    diagnostics = None
    if opts.diagnose:
        with fit.clock.phase("diagnostics"):
            diagnostics = _diagnostics(fit, state, gain, mean_image, raw, per_pattern)
    status, reason, unconstrained = outcome.status, outcome.reason, unc.unconstrained
    # the final model's Jacobian: an AD fit's end is linearised with FD (_run._check_ad)
    if status is FitStatus.CONVERGED and model.jacobian == "fd":  # AD misses edges
        unconstrained += _weak(problem, theta, plain.stderr, unconstrained)
    specks = {} if model.jacobian != "fd" else \
        _specks(problem, theta, gain * jac_wide[res.used, :p], res, unconstrained)
    unconstrained += tuple(specks)
    why = _unconstrained_text(unconstrained, tuple(specks.values()))
    if unconstrained:
        given.append(FitNote("unconstrained", why))
    for a, b, rho in unc.degenerate:
        given.append(FitNote("degenerate", f"{a} and {b} are not separately constrained "
                                           f"(correlation {rho:+.5f}): the image fixes a "
                                           f"combination of them only"))
    if status is FitStatus.CONVERGED:
        if pinned := _at_bound(problem, theta, gain * jac_theta[res.used, :p], raw[res.used]):
            status, reason = FitStatus.AT_BOUND, pinned
            given.append(FitNote("at_bound", pinned))
        elif unconstrained:
            status, reason = FitStatus.UNIDENTIFIABLE, why
        elif diagnostics is not None and diagnostics.unexplained:
            status, reason = FitStatus.MISMATCH, diagnostics.unexplained_text()
            given.append(FitNote("unexplained", reason))
        elif diagnostics is not None and diagnostics.mismatch and \
                (diagnostics.noise_source == "none" or diagnostics.smooth):
            # no noise in the target nor in the model (a residual beyond the staircase's
            # flips is the model's), or a smooth residual: no error bar covers it
            status, reason = FitStatus.MISMATCH, diagnostics.text()
            given.append(FitNote("mismatch", reason))
        elif state.ambiguous:
            status, reason = FitStatus.AMBIGUOUS, state.ambiguous
    elif status in _STOPPED and unconstrained:
        # a loss the parameter hardly changes stops any solver: say why
        status, reason = FitStatus.UNIDENTIFIABLE, f"{why} (the solver {_STOPPED[status]})"
    if state.ambiguous:
        given.append(FitNote("ambiguous", state.ambiguous))
    converged = status is FitStatus.CONVERGED
    valley_info = None if valley is None else types.MappingProxyType({
        "moved": _mapping(names, state.moved), "t": valley.t, "sigma_t": valley.sigma_t,
        "curvature": valley.curvature, "profile": valley.profile, "renders": valley.renders})
    if model.spp > 1:
        how = "settled" if valley is not None else "failed" if state.valley_searched else "off"
        given.extend(FitNote("valley", w) for w in valley_warnings(unc, how))
    if diagnostics is not None and diagnostics.mismatch and converged:
        given.append(FitNote("mismatch", diagnostics.text()))
    return _result(
        fit, state, gain, stderr=_mapping(names, se[:p]),
        stderr_noise=_mapping(unc.names, se_noise), stderr_model=_mapping(unc.names, se_model),
        steps_px=_mapping(names, se[:p] / problem.steps * _steps.PIXELS),
        exposure_stderr=float(se[p]) if problem.free_gain else None,
        covariance=frozen(unc.covariance), correlation=frozen(unc.correlation),
        condition_number=unc.condition, unconstrained=unconstrained, degenerate=unc.degenerate,
        converged=converged, status=status, message=reason, final_cost=final_cost, rms=rms,
        render=frozen(mean_image.reshape(model.shape).astype(np.float32)),
        residual=frozen(raw.reshape(model.shape).astype(np.float32)), diagnostics=diagnostics,
        warnings=tuple(given), valley=valley_info)


def valley_warnings(unc: _stats.Uncertainty, searched: str = "off") -> list[str]:
    """Pairs of fitted parameters correlated beyond ``_stats.VALLEY`` (and not degenerate),
    along whose valley a pixel-sampled model's own staircase decides where the solver stops
    (:mod:`rtfit.fitting._valley`): a valley search settles it (``searched``:
    ``"settled"``, ``"failed"`` — its profile had no minimum in reach — or ``"off"``);
    without one the warning says what to do."""
    corr, names = unc.correlation, unc.names
    seen = {(a, b) for a, b, _ in unc.degenerate}
    loose = ("along their combination the estimate depends on the model's sample pattern "
             "and on the start by more than the error bars say; ")
    tail = {"settled": "the image fixes their combination far better than either; a valley "
                       "search settled it, and the error bars include the width of its profile",
            "failed": "a valley search found no minimum of its profile within reach, so "
                      f"{loose}fix one of them",
            "off": f"{loose}fit with valley_patterns=16 (--valley-patterns 16), or fix one of "
                   "them"}[searched]
    return [f"{a} and {b} are correlated {corr[i, j]:+.4f}: {tail}"
            for i, a in enumerate(names) for j, b in enumerate(names)
            if i < j and "exposure" not in (a, b) and (a, b) not in seen
            and np.isfinite(corr[i, j]) and abs(corr[i, j]) > _stats.VALLEY]


def _weak(problem: FitProblem, theta: np.ndarray, se: np.ndarray,
          known: tuple[str, ...]) -> tuple[str, ...]:
    """Fitted parameters whose error bar is as wide as what they could be: it moves edges by
    more than a quarter of the image's size (``WEAK``), or spans half the range their bounds
    allow (a glass the camera does not see, whose η only faintly changes a shadow)."""
    steps = _open_steps(problem, theta)
    return tuple(q.name for j, q in enumerate(problem.params)
                 if q.name not in known and math.isfinite(se[j]) and (
                     se[j] > WEAK * max(problem.size) * steps[j] or se[j] > 0.5 * (q.hi - q.lo)))


def _specks(problem: FitProblem, theta: np.ndarray, jac: np.ndarray, res: Residual,
            known: tuple[str, ...]) -> dict[str, str]:
    """Fitted parameters whose FD step (``jac`` = ∂(gain·render)/∂θ of the used values)
    changes fewer than ``MIN_PIXELS`` pixels by more than ``CHANGED`` of the target's RMS,
    with why: a glass seen only as a speck (in a mirror, through a sample or two at the
    edge of a pixel). Their loss is a staircase of a few sample flips with a minimum at
    each, so no solver finds the minimum and no error bar of a linearisation holds."""
    scale = math.sqrt(float(res.target @ res.target) / max(res.n, 1))
    moved = np.abs(jac * _open_steps(problem, theta)) > CHANGED * scale  # (near a bound too)
    pixel = res.used // 3
    total = np.unique(pixel).size
    counts = [np.unique(pixel[moved[:, j]]).size for j in range(len(problem.params))]
    return {q.name: f"{q.name} changes only {count} of the {total} pixels of the render"
            for q, count in zip(problem.params, counts, strict=True)
            if q.name not in known and count < min(MIN_PIXELS, total)}


def _open_steps(problem: FitProblem, theta: np.ndarray) -> np.ndarray:
    """The FD steps at ``theta`` as if no bound were near (those kept inside the bounds
    shrink to nothing at a bound)."""
    params = [dataclasses.replace(q, lo=-math.inf, hi=math.inf) for q in problem.params]
    return fd_steps(problem.scene, params, theta, problem.size)


def _at_bound(problem: FitProblem, theta: np.ndarray, jac: np.ndarray, r: np.ndarray) -> str | None:
    """Why an estimate is pinned at one of its bounds, or None: it lies within a tenth of
    its FD step of the bound, or (l2 fits) the Gauss–Newton step of the physical
    parameters (``jac`` = ∂r/∂θ at the residual ``r``) would cross it (the
    reparameterisation's derivative vanishes there, so the solver stops short of it)."""
    steps = _open_steps(problem, theta)
    ok = problem.options.loss == "l2" and np.all(np.isfinite(jac)) and np.all(np.isfinite(r))
    step = np.linalg.lstsq(jac, -r, rcond=None)[0] if ok else np.zeros(len(theta))
    for j, q in enumerate(problem.params):
        for side, bound in (("lower", q.lo), ("upper", q.hi)):
            beyond = (theta[j] + step[j] - bound) * (1 if side == "upper" else -1) >= 0
            if math.isfinite(bound) and (abs(theta[j] - bound) <= AT_BOUND * steps[j] or beyond):
                return (f"{q.name} ended at its {side} bound {bound:g}: the loss falls "
                        f"towards the bound, so the minimum is not inside the range; check "
                        f"the scene, the target or the bound")
    return None


def _unconstrained_text(names: tuple[str, ...], specks: tuple[str, ...] = ()) -> str:
    one = len(names) == 1
    seen = f" ({'; '.join(specks)})" if specks else ""
    return (f"the target image does not constrain {', '.join(names)}: changing "
            f"{'it' if one else 'them'} leaves the render unchanged (not visible, or seen "
            f"only against a uniform backdrop or as a speck{seen}); fix "
            f"{'it' if one else 'them'} or use another image")


def _diagnostics(fit: Fit, state: State, gain: float, mean_image: np.ndarray, raw: np.ndarray,
                 per_pattern: float | None) -> _diagnose.Diagnostics:
    """The fit's :class:`_diagnose.Diagnostics`; ``per_pattern``: one sample pattern's
    sampling error per value before the gain (:func:`_diagnose.pattern_sigma`), None for
    a model of one pattern (deterministic: no sampling error of its own)."""
    problem, final, theta = state.problem, state.final, state.theta
    model, res, shape = final.model, final.residual, final.model.shape
    render = (gain * mean_image).reshape(shape)
    used_mask = np.zeros(model.n_outputs, dtype=bool)
    used_mask[res.used] = True
    pixel_used = used_mask.reshape(shape).all(axis=2) & final.mask
    # the target's noise per value: the noise option, the model's sampling error at
    # target_spp, or estimated
    opts = problem.options
    sigma, floor = _diagnose.target_noise(final.image, render, pixel_used, final.quantisation)
    source = "estimated"
    if opts.noise is not None:
        sigma, source = max(float(opts.noise), floor), "given"
    elif opts.target_spp is not None and per_pattern is not None:
        at_target = gain * per_pattern * math.sqrt(model.spp / opts.target_spp)
        sigma, source = max(at_target, floor), "target_spp"
    model_sigma = 0.0 if per_pattern is None else gain * per_pattern / math.sqrt(model.patterns)
    expected = math.hypot(sigma, model_sigma)  # NaN when the target's noise is unknown
    used_raw = raw[res.used]
    rms = math.sqrt(float(used_raw @ used_raw) / max(res.n, 1))
    scale = math.sqrt(float(res.target @ res.target) / max(res.n, 1))
    centred = res.target - float(np.mean(res.target)) if res.n else res.target
    total = float(centred @ centred)
    explained = 1.0 - float(used_raw @ used_raw) / total if total > 0 else math.nan
    # no noise in the target nor in the model: a render fitted by a deterministic model
    exact = per_pattern is None and source == "estimated" and sigma <= 1e-5 * scale
    ratio = rms / max(expected, 1e-6 * scale) if expected > 0 and not exact else math.nan
    corr, share, smooth = _diagnose.structure(raw.reshape(shape), render, pixel_used)
    if exact:
        source = "none"
        mismatch = _diagnose.off_share(used_raw, res.target) > _diagnose.EXACT_SHARE
    else:
        mismatch = bool(ratio > _diagnose.MISMATCH or (
            ratio > _diagnose.STRUCTURED_MISMATCH and (corr > _diagnose.STRUCTURED
                                                       or smooth > _diagnose.SMOOTH)))
    suggestions = _suggestions(problem, theta, gain, fit.clock, fit.delta, rms) if mismatch else ()
    return _diagnose.Diagnostics(rms, sigma, floor, model_sigma, expected, ratio, corr, share,
                                 smooth, mismatch, suggestions, explained, source)


def _suggestions(problem: FitProblem, theta: np.ndarray, gain: float, clock: Clock,
                 delta: float, rms: float) -> tuple[_diagnose.Suggestion, ...]:
    """Central-difference columns of candidate parameters on a cheap copy."""
    names = _diagnose.candidates(problem.scene, problem.names, problem.free_gain)
    extra: list[FitParameter] = []
    for name in (n for n in names if n != "exposure"):
        with contextlib.suppress(Exception):  # a name this scene cannot fit
            extra += resolve(problem.scene, [name])
    params = tuple(problem.params) + tuple(extra)
    k = factor(*problem.size, DIAGNOSE_PIXELS)
    table = problem.scene.parameters()
    values = np.concatenate([theta, [component_value(table[q.source].value, q) for q in extra]])
    level = make_level(problem, "diagnose", k, max(min(int(problem.options.spp), 16), 1), clock,
                   delta, params=params, values=values)
    model, res = level.model, level.residual
    base = model.image(values)[res.used]
    cols = []
    # the usual FD steps: a wide secant, in which the sampling's staircase hardly shows
    for j, h in enumerate(model.steps):
        if not h > 0:
            cols.append(np.zeros_like(base))  # a value at its bound: no room for a secant
            continue
        e = np.zeros_like(values)
        e[j] = h
        cols.append(gain * (model.image(values + e)[res.used]
                            - model.image(values - e)[res.used]) / (2 * h))
    cols.append(base * gain)  # the exposure
    cols = np.stack(cols, axis=1)
    p = len(problem.params)
    fitted = cols[:, [*range(p), -1]] if problem.free_gain else cols[:, :p]
    cand = cols[:, p:] if "exposure" in names else cols[:, p:-1]
    cand_names = [q.name for q in extra] + (["exposure"] if "exposure" in names else [])
    found = _diagnose.suggest(cand, cand_names, fitted, gain * base - res.target)
    return tuple(_diagnose.Suggestion(s.name, rms * math.sqrt(max(1 - s.share, 0.0)), s.share)
                 for s in found)
