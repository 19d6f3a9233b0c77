"""Inverse fitting: recover η, kr, geometry and the camera of a scene from a target image.

:func:`fit` renders the scene with the ``course`` integrator, compares the render
with the target value by value, and solves the least-squares problem with an
optimistix solver. Any fittable parameter (scenes/README.md §4.2) can be fitted, alone or
together with others and with an unknown exposure.

Example::

    scene = rtfit.load_cfg("photo.cfg")                 # a rough description
    first = rtfit.fit(scene, "photo.jpg", ["sphere0.center", "sphere0.radius"],
                      exposure="free")                   # pose and size first
    result = rtfit.fit(first.scene, "photo.jpg",
                       ["glass.eta", "sphere0.center", "sphere0.radius"],
                       exposure="free")                  # then η, with the geometry free
    print(result.summary())

For custom workflows: :class:`FitOptions` (how to fit), :meth:`FitProblem.build` (what
to fit, checked), :class:`RenderModel` (fitted values to a render and its Jacobian),
:func:`solve` (a built problem's fit) and :class:`FitResult`. Error bars:
:mod:`rtfit.fitting._stats`; convergence: :mod:`rtfit.fitting._solve`; valleys:
:mod:`rtfit.fitting._valley`; mismatches: :mod:`rtfit.fitting._diagnose`; measured
accuracy, coverage and speed: ``reference/bench/fitting.json`` and ``calibration.json``.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
import types
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from rtfit.errors import ConvergenceError, IdentifiabilityError, ParameterError
from rtfit.fitting._options import FIT_PIXELS as FIT_PIXELS
from rtfit.fitting._options import PHOTO_SPP, FitOptions

if TYPE_CHECKING:
    from rtfit.fitting._problem import FitProblem
    from rtfit.fitting._result import FitResult, FitStep
    from rtfit.scene import Scene

# The rest is imported when first asked for: ``rtfit.fitting._options`` (which the
# command line reads while it builds its parser) stays light.
_LAZY = {
    "Diagnostics": "_diagnose", "Suggestion": "_diagnose", "RenderModel": "_model",
    "FitParameter": "_params", "resolve": "_params", "valid_names": "_params",
    "FitProblem": "_problem", "FitWarning": "_problem", "IdentifiabilityWarning": "_problem",
    "MismatchWarning": "_problem", "PixelIntegratedWarning": "_problem",
    "TargetSizeWarning": "_problem", "STATUSES": "_result", "FitResult": "_result",
    "FitStep": "_result", "FitStatus": "_result", "FitNote": "_result",
    "Target": "_targets", "load_target": "_targets", "make_photo_target": "_targets",
}

__all__ = sorted([*_LAZY, "FIT_PIXELS", "PHOTO_SPP", "FitOptions", "fit", "solve"])


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'rtfit.fitting' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"rtfit.fitting.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(__all__) | set(globals()))


def solve(problem: FitProblem, progress: Callable[[FitStep], None] | None = None) -> FitResult:
    """Fit a built :class:`FitProblem`; a failed fit is data in the result (no raise).
    numpy's OpenBLAS runs on one thread meanwhile (:func:`rtfit._runtime.one_blas_thread`)."""
    from rtfit._runtime import one_blas_thread
    from rtfit.fitting._run import run

    with one_blas_thread():
        return run(problem, progress)


def fit(scene: Scene | str | os.PathLike[str], target: Any,
        params: Sequence[str] | str = ("glass.eta",), *,
        init: Mapping[str, Any] | None = None,
        bounds: Mapping[str, tuple[float | None, float | None]] | None = None,
        mask: Any = None,
        options: FitOptions | None = None,
        progress: Callable[[FitStep], None] | None = None,
        throw: bool = True,
        **settings: Any) -> FitResult:
    """Fit scene parameters so that the course render matches ``target``.

    Args:
        scene: a :class:`~rtfit.scene.Scene` or a ``.cfg`` path: the start, and the values
            of everything not fitted.
        target: an image file or an (H, W, 3) array (float: linear; ``uint8``: 8-bit
            codes), rendered at its own size (:class:`TargetSizeWarning`).
        params: parameter names with selectors (:mod:`rtfit.fitting._params`):
            ``glass.eta``, ``mirror.kr:grey``, ``sphere0.center:z``, ``camera.fovy`` …
        init: starting values ``{name: value}`` overriding the scene's.
        bounds: ``{name: (lo, hi)}`` replacing the default constraints (None: a side open).
        mask: an image or (H, W) array; pixels ≥ 0.5 are fitted (an 8-bit target's
            clipped values never are).
        options: a :class:`FitOptions`; ``settings`` (``spp=16`` …) replace its fields.
        progress: called after each solver step with a :class:`FitStep`.
        throw: raise on failure; with False the failure is in the result.

    Raises:
        ParameterError: an unknown parameter (with the nearest valid one), a bad option,
            init or bound. ImageError: an unreadable or misshapen target or mask.
        ConvergenceError: (``throw``) not converged, or status ``at_bound`` or
            ``mismatch``; ``.result`` holds the :class:`FitResult`.
        IdentifiabilityError: (``throw``) the image does not constrain a parameter or
            separate two; without ``throw`` an :class:`IdentifiabilityWarning`.

    Warnings: :class:`MismatchWarning` when the residual is far above the expected noise
    or structured; :class:`PixelIntegratedWarning` when a float target that a model of
    pixel centres cannot match (noise-free, or beyond its noise) was fitted again with
    :data:`PHOTO_SPP` samples per pixel (``spp`` left to its default).
    """
    if unknown := sorted(set(settings) - set(FitOptions.fields())):
        raise ParameterError(f"fit() got unknown option(s) {', '.join(unknown)}; options: "
                             f"{', '.join(FitOptions.fields())}")
    if options is not None and not isinstance(options, FitOptions):
        raise ParameterError(f"options must be a FitOptions (or give its fields as keywords: "
                             f"fit(..., spp=2)), not {type(options).__name__}")
    options = dataclasses.replace(options or FitOptions(), **settings)
    from rtfit.fitting._problem import FitProblem, TargetSizeWarning

    problem = FitProblem.build(scene, target, params, init=init, bounds=bounds, mask=mask,
                               options=options)
    result = solve(problem, progress)
    if options.spp is None and _not_pixel_centres(result):
        with warnings.catch_warnings():  # the first build said it
            warnings.simplefilter("ignore", TargetSizeWarning)
            again = FitProblem.build(problem.scene, problem.target, params, init=init,
                                     bounds=bounds, mask=mask,
                                     options=dataclasses.replace(options, spp=PHOTO_SPP))
        result = _pixel_integrated(result, again, progress)
    return _report(result, throw)


def _not_pixel_centres(result: FitResult) -> bool:
    """Whether a fit at pixel centres (1 spp) may have missed its target only because the
    target is pixel-integrated (rtfit's own renders at several samples per pixel, a photo
    passed as a float array): it ended a mismatch with a noise-free target, or converged
    with a residual beyond a noisy target's noise, which a pixel-integrated target leaves
    on every edge and which biases the estimate beyond its error bars. A fit that explains
    nothing of the target is no such mismatch."""
    from rtfit.fitting._result import FitStatus

    d = result.diagnostics
    if result.settings["spp"] != 1 or d is None or d.unexplained:
        return False
    if d.noise_source == "none":
        return result.status is FitStatus.MISMATCH
    return result.status is FitStatus.CONVERGED and d.mismatch


def _pixel_integrated(first: FitResult, problem: FitProblem,
                      progress: Callable[[FitStep], None] | None) -> FitResult:
    """The fit of ``problem`` (a pixel-integrated model), its warnings led by why: the
    first fit's own, at pixel centres, are set aside; its renders and time count."""
    from rtfit.fitting._result import FitNote

    result = solve(problem, progress)
    hint = "for a render of N samples per pixel give target_spp=N (--target-spp N)"
    d = first.diagnostics
    if d.noise_source == "none":
        seen = (f"the target shows no noise, yet a model of pixel centres (1 spp) leaves a "
                f"residual beyond the few pixels its staircase flips (RMS {d.rms:.3g}): it "
                f"is pixel-integrated")
    else:
        seen = (f"a model of pixel centres (1 spp) leaves a residual {d.ratio:.2g} times the "
                f"target's noise (RMS {d.rms:.3g}), as it does on the edges of a "
                f"pixel-integrated target")
    why = FitNote("pixel_integrated", f"{seen}: the target was fitted again with "
                                      f"{PHOTO_SPP} samples per pixel; {hint}")
    message = result.message
    if not result.converged:
        message += f"; the target is pixel-integrated: {hint}"
    timing = {k: first.timing.get(k, 0.0) + result.timing.get(k, 0.0)
              for k in {**first.timing, **result.timing}}
    return dataclasses.replace(result, warnings=(why, *result.warnings), message=message,
                               renders=first.renders + result.renders,
                               seconds=first.seconds + result.seconds,
                               timing=types.MappingProxyType(timing))


def _report(result: FitResult, throw: bool) -> FitResult:
    """Warn about (or raise for) what went wrong; return the result otherwise."""
    from rtfit.fitting import _problem
    from rtfit.fitting._result import NO_ANSWER, FitStatus

    for note in result.warnings:
        if getattr(note, "code", None) == "pixel_integrated":
            warnings.warn(str(note), _problem.PixelIntegratedWarning, stacklevel=3)
    if not result.identifiable:
        text = next((w for w in result.warnings if "constrain" in w), result.message)
        if throw:
            raise IdentifiabilityError(text, result)
        warnings.warn(text, _problem.IdentifiabilityWarning, stacklevel=3)
    if result.converged and result.diagnostics is not None and result.diagnostics.mismatch:
        warnings.warn(result.diagnostics.text(), _problem.MismatchWarning, stacklevel=3)
    if not result.converged and result.status is not FitStatus.UNIDENTIFIABLE and throw:
        what = "has no answer to use" if result.status in NO_ANSWER else "did not converge"
        raise ConvergenceError(f"the fit {what}: {result.ending}", result)
    return result
