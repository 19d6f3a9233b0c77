"""Inverse fitting: recover η, kr and other coefficients of a scene from a target image.

:func:`fit` renders the scene with the ``course`` integrator, compares the render
with the target pixel by pixel, and solves the least-squares problem with an
optimistix solver over the JAX ↔ Dr.Jit bridge (:mod:`rtfit.bridge`). It returns
a frozen :class:`FitResult`: estimates, standard errors, correlations, the solver's
status, the history and the final render.

Example::

    scene = rtfit.load_cfg("scenes/refract.cfg")
    target = rtfit.read_image("photo.jpg")          # 8-bit without metadata: sRGB
    result = rtfit.fit(scene, target, ["glass.eta"], exposure="free")
    print(result.summary())
"""

from __future__ import annotations

import math
import os
import time
import types
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtfit import _fit_params as fp
from rtfit import _fit_solve as fs
from rtfit.errors import (
    ConvergenceError,
    IdentifiabilityError,
    ImageError,
    ParameterError,
)
from rtfit.scene import Scene

__all__ = [
    "FitResult",
    "FitStep",
    "FitWarning",
    "IdentifiabilityWarning",
    "TargetSizeWarning",
    "fit",
    "load_target",
    "make_photo_target",
]

JACOBIANS = ("fd", "ad")
TRANSFERS = ("auto", "srgb", "linear")
EXPOSURES = ("fixed", "free")
FRESNELS = ("schlick", "exact")
PHOTO_SPP = 16
DEFAULT_MAX_STEPS = 64
# the η scan: points uniform in 1/η between these (within the parameter's bounds)
SCAN_ETA = (1.02, 3.0)
SCAN_POINTS = 24
# a scan that would trace more than SCAN_PIXELS·SCAN_SPP samples per render runs on a
# box-downsampled copy of at most SCAN_PIXELS pixels, at SCAN_SPP
SCAN_PIXELS = 160 * 120
SCAN_SPP = 1
# pixel-integrated (spp > 1) fits run on a box-downsampled copy of at most this many pixels
FIT_PIXELS = 320 * 240
# fresh starts of the solver after a trust-region collapse (fits of several coefficients)
RESTARTS = 2
# a parameter whose 1 % change moves the image by less than this (relative to the
# image's norm: ~20 float32 rounding steps) is not constrained by the image
_SENSITIVITY_FLOOR = 20 * 2.0**-24
_CORRELATION_WARN = 0.999


class FitWarning(UserWarning):
    """Base class of the warnings :func:`fit` gives."""


class TargetSizeWarning(FitWarning):
    """The target's size or aspect ratio differs from the scene camera's image."""


class IdentifiabilityWarning(FitWarning):
    """The target does not constrain a parameter (or a combination of parameters)."""


@dataclass(frozen=True, eq=False)
class FitResult:
    """The outcome of :func:`fit` (immutable; arrays are read-only).

    Attributes:
        names: fitted parameter names, in order (``glass.eta``, ``mirror.kr[r]``, …).
        estimates: ``name -> value`` at the solution.
        stderr: ``name -> standard error`` (``cov = s²(JᵀJ)⁻¹``; NaN when undefined).
        initial: ``name -> starting value`` (before any scan).
        exposure: the gain applied to the render (1.0 unless ``exposure="free"``).
        exposure_stderr: its standard error (None when the exposure was fixed).
        matrix_names: the rows/columns of ``covariance`` and ``correlation`` (``names``,
            then ``"exposure"`` when it was free).
        covariance: covariance matrix of the estimates.
        correlation: correlation matrix of the estimates.
        condition_number: of the column-normalised JᵀJ (large: parameters trade off).
        unconstrained: names the image does not constrain.
        converged: True when the solver reported success.
        result: optimistix's RESULTS name (``successful``, ``nonlinear_max_steps_reached``,
            ``nonfinite``, …).
        message: a human-readable status.
        steps: solver steps taken.
        renders: renders made (Jacobian columns and the scan included).
        seconds: wall time of the whole fit.
        cost: the loss ½Σψ(r)² at the start and after each step (scan included as one
            entry when it ran).
        final_cost: the loss at the solution.
        rms: RMS of the weighted residual at the solution.
        render: the final render (H, W, 3), linear, before the exposure gain.
        residual: ``exposure · render − target`` (H, W, 3); zero outside the mask.
        mask: the (H, W) boolean mask of the pixels used.
        scan: ``name -> ((value, loss), …)`` for each parameter that was scanned.
        solver, jacobian, loss, fresnel, spp: the settings used.
        warnings: the warnings given, as text.
    """

    names: tuple[str, ...]
    estimates: Mapping[str, float]
    stderr: Mapping[str, float]
    initial: Mapping[str, float]
    exposure: float
    exposure_stderr: float | None
    matrix_names: tuple[str, ...]
    covariance: np.ndarray
    correlation: np.ndarray
    condition_number: float
    unconstrained: tuple[str, ...]
    converged: bool
    result: str
    message: str
    steps: int
    renders: int
    seconds: float
    cost: tuple[float, ...]
    final_cost: float
    rms: float
    render: np.ndarray = field(repr=False)
    residual: np.ndarray = field(repr=False)
    mask: np.ndarray = field(repr=False)
    scan: Mapping[str, tuple[tuple[float, float], ...]] = field(repr=False)
    solver: str = "lm"
    jacobian: str = "fd"
    loss: str = "l2"
    fresnel: str = "schlick"
    spp: int = 1
    warnings: tuple[str, ...] = ()

    def __getitem__(self, name: str) -> float:
        return self.estimates[name]

    @property
    def identifiable(self) -> bool:
        """True when every parameter is constrained by the image."""
        return not self.unconstrained

    def summary(self) -> str:
        """A table ``name  estimate  ± stderr`` (and the exposure when it was free)."""
        rows = [(n, self.estimates[n], self.stderr[n]) for n in self.names]
        if self.exposure_stderr is not None:
            rows.append(("exposure", self.exposure, self.exposure_stderr))
        width = max(len(r[0]) for r in rows)
        lines = [f"{'parameter':<{width}}  {'estimate':>12}  {'± stderr':>12}"]
        for name, value, err in rows:
            lines.append(f"{name:<{width}}  {value:12.6f}  ± {err:10.3g}")
        status = "converged" if self.converged else f"NOT converged ({self.result})"
        lines.append(f"{status}: {self.steps} steps, {self.renders} renders, "
                     f"{self.seconds:.2f} s, rms residual {self.rms:.3g}")
        return "\n".join(lines)

    def to_json(self) -> dict[str, Any]:
        """The result as JSON-ready data (the ``rtfit fit --json`` layout)."""
        return {
            "params": {n: {"value": _num(self.estimates[n]), "stderr": _num(self.stderr[n]),
                           "initial": _num(self.initial[n])} for n in self.names},
            "exposure": _num(self.exposure),
            "exposure_stderr": None if self.exposure_stderr is None
            else _num(self.exposure_stderr),
            "converged": bool(self.converged),
            "result": self.result,
            "message": self.message,
            "steps": int(self.steps),
            "renders": int(self.renders),
            "seconds": _num(self.seconds),
            "cost": [_num(c) for c in self.cost],
            "final_cost": _num(self.final_cost),
            "rms": _num(self.rms),
            "correlation": {"names": list(self.matrix_names),
                            "matrix": [[_num(v) for v in row] for row in self.correlation]},
            "condition_number": _num(self.condition_number),
            "unconstrained": list(self.unconstrained),
            "settings": {"solver": self.solver, "jacobian": self.jacobian, "loss": self.loss,
                         "fresnel": self.fresnel, "spp": self.spp},
            "warnings": list(self.warnings),
        }


def _num(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


# -- targets ---------------------------------------------------------------------------------


def make_photo_target(image: Any, *, exposure: float = 0.8, noise: float = 0.01,
                      seed: int = 0) -> np.ndarray:
    """Make a render look like a photo: gain, sensor noise, 8-bit sRGB quantisation.

    The linear image is multiplied by ``exposure``, Gaussian noise of standard
    deviation ``noise`` (linear units) is added, and the result is clamped to
    [0, 1], sRGB-encoded and quantised to 8 bits, as a camera JPEG/PNG would be.

    Returns:
        The *linear* float32 image that reading such an 8-bit sRGB file gives back.
    """
    from rtfit.imageio import srgb_decode, srgb_encode

    x = np.asarray(image, dtype=np.float64) * float(exposure)
    if noise > 0:
        x = x + float(noise) * np.random.default_rng(seed).standard_normal(x.shape)
    codes = np.rint(srgb_encode(np.clip(x, 0.0, 1.0)) * 255.0)
    return srgb_decode(codes / 255.0).astype(np.float32)


def load_target(target: Any, transfer: str = "auto") -> tuple[np.ndarray, bool]:
    """A target as linear float32 (H, W, 3) and whether it is photo-like (8-bit).

    Args:
        target: a path (read with OpenImageIO honouring its colour-space metadata; 8-bit
            without metadata is sRGB) or an array: float arrays are linear, ``uint8``
            arrays are 8-bit codes (sRGB unless ``transfer="linear"``).
        transfer: ``"auto"``, ``"srgb"`` or ``"linear"``; overrides the file's metadata.

    Raises:
        ImageError: an unreadable file or an array of the wrong shape.
    """
    from rtfit import imageio

    if transfer not in TRANSFERS:
        raise ImageError(f"unknown transfer {transfer!r}; choose from {', '.join(TRANSFERS)}")
    if isinstance(target, str | os.PathLike):
        info = imageio.read_image_info(target)
        image = imageio.read_image(target, transfer=transfer)
        photo = info.pixel_type not in ("half", "float", "double")
        return image, photo
    arr = np.asarray(target)
    if arr.ndim == 2:
        arr = np.repeat(arr[:, :, None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ImageError(f"a target image must have shape (H, W, 3); got {tuple(arr.shape)}")
    arr = arr[:, :, :3]
    if arr.dtype == np.uint8:
        codes = arr.astype(np.float64) / 255.0
        decoded = codes if transfer == "linear" else imageio.srgb_decode(codes)
        return decoded.astype(np.float32), True
    if not np.issubdtype(arr.dtype, np.number):
        raise ImageError(f"a target image must be numeric, not {arr.dtype}")
    arr = arr.astype(np.float32)
    if transfer == "srgb":
        arr = imageio.srgb_decode(np.clip(arr, 0, 1)).astype(np.float32)
    return arr, False


def _load_mask(mask: Any, shape: tuple[int, int]) -> np.ndarray:
    """A boolean (H, W) mask: pixels whose value (mean over channels) is ≥ 0.5."""
    from rtfit import imageio

    if isinstance(mask, str | os.PathLike):
        arr = imageio.read_image(mask, transfer="linear")
    else:
        arr = np.asarray(mask)
    if arr.dtype == bool:
        arr = arr.astype(np.float32)
    if arr.ndim == 3:
        arr = arr.astype(np.float32).mean(axis=2)
    if arr.ndim != 2 or arr.shape != shape:
        raise ImageError(f"the mask must be {shape[1]}x{shape[0]} like the target; got shape "
                         f"{tuple(np.shape(arr))}")
    out = np.asarray(arr, dtype=np.float32) >= 0.5
    if not out.any():
        raise ImageError("the mask selects no pixels (pixels >= 0.5 are used)")
    return out


def _check_option(name: str, value: Any, allowed: Sequence[str]) -> str:
    if not isinstance(value, str) or value.lower() not in allowed:
        raise ParameterError(f"{name} must be one of {', '.join(allowed)}, not {value!r}")
    return value.lower()


# -- the fit ---------------------------------------------------------------------------------


def fit(scene: Scene | str | os.PathLike[str], target: Any,
        params: Sequence[str] | str = ("glass.eta",), *,
        init: Mapping[str, Any] | None = None,
        solver: Any = None,
        jacobian: str = "fd",
        fd_step: float | None = None,
        fresnel: str = "schlick",
        spp: int | None = None,
        mask: Any = None,
        transfer: str = "auto",
        exposure: str = "fixed",
        loss: str = "l2",
        loss_scale: float | None = None,
        bounds: Mapping[str, tuple[float | None, float | None]] | None = None,
        scan: bool | str = "auto",
        downsample: int | None = None,
        max_steps: int = DEFAULT_MAX_STEPS,
        seed: int = 0,
        progress: Callable[[FitStep], None] | None = None,
        throw: bool = True) -> FitResult:
    """Fit scene coefficients so that the course render matches ``target``.

    Args:
        scene: a :class:`~rtfit.scene.Scene` or the path of a ``.cfg`` file. Its
            values are the starting point (and the values of everything not fitted).
        target: the image to match: an array (H, W, 3) (float: linear; ``uint8``: 8-bit
            codes) or an image file. A target whose size differs from the scene's image
            is matched by rendering at the target's size (a :class:`TargetSizeWarning`
            says so; a different aspect ratio also changes the horizontal field of view).
        params: parameter names ``MATERIAL.ATTRIBUTE`` (``glass.eta``, ``mirror.kr``,
            ``floor.kd``, ``light0.intensity``). An RGB attribute is fitted per channel
            (``mirror.kr`` → ``mirror.kr[r]``, ``[g]``, ``[b]``), as one grey value
            (``mirror.kr:grey``) or one channel (``mirror.kr:g``).
        init: starting values ``{name: value}`` overriding the scene's (an RGB attribute
            takes one number or three).
        solver: ``"lm"`` (default: Levenberg–Marquardt composed of optimistix's
            ``DampedNewtonDescent`` and ``ClassicalTrustRegion``, with a floor on the
            damping), ``"gauss-newton"``, ``"dogleg"``, ``"bfgs"`` (optimistix's), ``"adam"``
            (optax's, a first-order baseline), or an optimistix solver object. rtfit's
            Gauss–Newton-type solvers use Cholesky/SVD linear solves: with jaxlib 0.10.2 a
            QR solve (optimistix's default) of a Jacobian from a host callback sometimes
            returns a wrong step.
        jacobian: ``"fd"`` (default) or ``"ad"``; see *Jacobians* below.
        fd_step: a fixed relative central-difference step instead of the adaptive one.
        fresnel: ``"schlick"`` (the course) or ``"exact"`` (handout eq. 11).
        spp: samples per pixel of the model. None: 1 for a linear float target with a
            fixed exposure, 16 (pixel-integrated, like a camera) for 8-bit targets or
            ``exposure="free"``.
        mask: an image or (H, W) array; pixels ≥ 0.5 are fitted, the rest ignored.
        transfer: how an image file is decoded: ``"auto"`` (its metadata; 8-bit without
            metadata is sRGB), ``"srgb"`` or ``"linear"``.
        exposure: ``"fixed"`` or ``"free"`` (an unknown gain on the render, fitted as a
            nuisance parameter and reported as ``FitResult.exposure``).
        loss: ``"l2"``, ``"huber"`` or ``"cauchy"`` (robust to outliers such as
            highlights or objects missing from the scene).
        loss_scale: δ of the robust losses, in linear units; default 2 % of the target's
            99th percentile.
        bounds: ``{name: (lo, hi)}`` replacing the default constraints (η > 1, kr in
            [0, 1], other colours ≥ 0); ``None`` leaves a side open.
        scan: ``"auto"``/True: before the solver, scan each fitted η over
            [1.02, 3.0] (within its bounds) at 24 points uniform in 1/η and start from
            the best, which makes the fit global; False: start from ``init``. A scan
            that would be expensive (pixel-integrated models, large images) runs on a
            box-downsampled copy of at most 160×120 pixels at 1 spp.
        downsample: fit a k×k box-downsampled copy of the target (k must divide its
            size). None: for pixel-integrated models (spp > 1) the smallest k that
            leaves at most 320×240 pixels, else 1. A box-downsampled photo is exactly
            the photo of a camera with k× larger pixels, so nothing is biased; the
            result's ``render``, ``residual`` and ``mask`` have the fitted size.
        max_steps: the solver's step budget.
        seed: the sampler seed (the same for every render, so renders are deterministic).
        progress: called after each solver step with a :class:`FitStep` (step number,
            cost, parameter values).
        throw: raise on failure (see *Raises*); with False the failure is in the result.

    Returns:
        A :class:`FitResult`.

    Raises:
        ParameterError: an unknown parameter (the message lists the valid ones), a bad
            option, init or bound.
        ImageError: an unreadable target or mask, or one of the wrong shape.
        ConvergenceError: (``throw=True``) the solver did not converge or met NaN
            residuals; ``.result`` holds the :class:`FitResult`.
        IdentifiabilityError: (``throw=True``) the image does not constrain a parameter
            (a mirror that is not visible, η before a uniform backdrop); ``.result``
            holds the :class:`FitResult`. With ``throw=False`` an
            :class:`IdentifiabilityWarning` is given instead.

    Jacobians:
        When η changes, checker edges and object borders seen through the glass move.
        Plain AD differentiates the smooth part of the image only. Measured on
        refract.cfg at 320×240 (``reference/bench/fitting.json``): d(Σ pixels)/dη is
        913 by AD and 2388, 3118, 5495, 692, −4681, −10132 by central differences with
        relative steps 3e-2 … 1e-4; the FD and AD Jacobian columns correlate by less
        than 0.06, and ‖J_FD‖² grows as 1/h (1.3e5 … 1.1e8) because at one sample per
        pixel every edge crossing is a jump. The loss near the solution is therefore a
        fine staircase of edge flips, and what a Gauss–Newton step needs is the secant
        at the scale of the remaining distance. ``"fd"`` (the default) gives exactly
        that: renders are deterministic (pixel centres or a fixed seed), and the
        central-difference step follows the solver, twice its last move, between
        3e-4 and 2e-2 of the value (the first step uses 2e-2). Measured from
        η₀ = 1.47 without the scan: adaptive FD 9 steps / 25 renders to |Δη| = 7e-6;
        a fixed 1e-3 step 38 steps / 112 renders; AD 20 steps to 9e-5, and from
        η₀ = 1.53 AD stalls 3e-2 away. ``"ad"`` (forward-mode Dr.Jit AD, one
        differentiated render per parameter) is exact where dependence is smooth
        (kr, kd, intensities: it gives the same fits there).

    Convergence:
        The solver ends when a step moves every parameter by less than 1e-5 of its
        value, or when after a rejected step the next trial point is that close (the
        trust region has collapsed, as MINPACK's ``xtol`` test), or when the loss can
        no longer fall by 1 % of the noise variance s² (≈ 0.14 standard errors). With
        several coefficients a collapse is followed by up to two fresh starts (one
        staircase parameter must not freeze a smooth one). Speed (320×240, η from
        25 % off, after warm-up, 2 cores): 7 steps, 49 renders, 1.7–1.9 s with LM.

    Uncertainty:
        ``cov = s² (JᵀJ)⁻¹`` at the solution, s² = Σψ²/(n − q), with J from central
        differences of 1 % (edges then move by about a pixel, so J is the derivative
        of the pixel-integrated image rather than a sum of jumps); the exposure is one
        of the q parameters. Calibration (tests): photo-like targets (16 spp model,
        8-bit sRGB, noise 0.02) 10 of 10 seeds within 2 SE; kr under Gaussian noise
        ≥ 8 of 10. On 1-spp targets with Gaussian noise η lands in a neighbouring
        stair of the staircase more often than the SE says (5 of 10 within 2 SE at
        120×90), so use pixel-integrated targets for error bars on η. A parameter
        whose 1 % change moves the render by less than ~20 float32 rounding steps is
        *unconstrained*; pairs correlated beyond 0.999 are reported too.

    Note:
        The bridge needs JAX's 64-bit mode; :func:`fit` switches it on for the process
        (``jax_enable_x64``).
    """
    t_start = time.perf_counter()
    from rtfit import _fit_model as fm
    from rtfit import _mitsuba, bridge

    jacobian = _check_option("jacobian", jacobian, JACOBIANS)
    fresnel = _check_option("fresnel", fresnel, FRESNELS)
    exposure = _check_option("exposure", exposure, EXPOSURES)
    loss = _check_option("loss", loss, fs.LOSSES)
    transfer = _check_option("transfer", transfer, TRANSFERS)
    if not isinstance(max_steps, int) or max_steps < 1:
        raise ParameterError(f"max_steps must be a positive integer, not {max_steps!r}")
    if spp is not None and (not isinstance(spp, int) or spp < 1):
        raise ParameterError(f"spp must be a positive integer, not {spp!r}")
    if loss_scale is not None and not (math.isfinite(loss_scale) and loss_scale > 0):
        raise ParameterError(f"loss_scale must be a positive number, not {loss_scale!r}")
    if scan not in (True, False, "auto"):
        raise ParameterError(f"scan must be True, False or 'auto', not {scan!r}")
    solver_obj, solver_name = fs.make_solver(solver)

    if not isinstance(scene, Scene):
        from rtfit.cfg import load_cfg

        scene = load_cfg(scene)
    image, photo = load_target(target, transfer)
    height, width = image.shape[:2]
    given: list[str] = []
    _check_size(scene, width, height, given)
    pixel_mask = (np.ones((height, width), dtype=bool) if mask is None
                  else _load_mask(mask, (height, width)))
    if spp is None:
        spp = PHOTO_SPP if (photo or exposure == "free") else 1
    if downsample is None:
        downsample = _factor(width, height, FIT_PIXELS) if spp > 1 else 1
    elif not isinstance(downsample, int) or downsample < 1 or width % downsample \
            or height % downsample:
        raise ParameterError(f"downsample must be a positive integer dividing the target's "
                             f"size {width}x{height}, not {downsample!r}")
    if downsample > 1:
        image, pixel_mask = _box(image, downsample), _box_mask(pixel_mask, downsample)
        height, width = image.shape[:2]

    mi = _mitsuba.mitsuba()
    from rtfit.translate import load, to_mitsuba

    mi_scene = load(to_mitsuba(scene, fresnel=fresnel, spp=spp, size=(width, height)))
    mi_params = mi.traverse(mi_scene)
    fit_params = fp.resolve(scene, params, bounds, available=set(mi_params.keys()))
    theta0 = fp.initial_values(scene, fit_params, init)
    attributes = fp.scene_attributes(scene)
    base = {q.key: attributes[q.key].value for q in fit_params}
    model = fm.RenderModel(mi, mi_scene, mi_params, fit_params, base, (height, width), None,
                           spp=spp, seed=seed, jacobian=jacobian,
                           fd_step=fm.FD_STEP if fd_step is None else float(fd_step))
    weight = np.repeat(pixel_mask.reshape(-1), 3).astype(np.float64)
    target_flat = np.where(weight > 0, image.reshape(-1).astype(np.float64), 0.0)
    p = len(fit_params)
    free_gain = exposure == "free"
    if loss_scale is None:
        used = target_flat[(weight > 0) & np.isfinite(target_flat)]
        top = float(np.percentile(used, 99)) if used.size else 1.0
        loss_scale = 0.02 * (top if top > 0 else 1.0)
    spec = fs.Spec(tuple(fit_params), free_gain, loss, float(loss_scale))
    names = tuple(q.name for q in fit_params)
    initial = {q.name: float(v) for q, v in zip(fit_params, theta0, strict=True)}
    scans: dict[str, tuple[tuple[float, float], ...]] = {}
    history: list[float] = []

    adaptive_fd = jacobian == "fd" and fd_step is None
    with bridge.bridged(model) as render_fn:
        import jax.numpy as jnp

        coords = _Coords(fit_params, free_gain)
        args = [render_fn, jnp.asarray(target_flat), jnp.asarray(weight),
                jnp.ones(coords.size), jnp.asarray(float(loss_scale)), spec]
        theta = theta0.copy()
        log_gain = (_best_log_gain(model.evaluate(theta), target_flat, weight)
                    if free_gain else 0.0)
        v = coords.v_of(theta, log_gain)
        history.append(fs.loss_at(v, tuple(args)))
        steps = 0
        if not math.isfinite(history[0]):
            result_name = "nonfinite"
            message = _nonfinite_message(model, target_flat, weight)
        else:
            if scan is True or (scan == "auto" and any(q.is_eta for q in fit_params)):
                if width * height * spp > SCAN_PIXELS * SCAN_SPP:
                    # scan a box-downsampled copy with a cheap pixel-integrated model
                    k = _factor(width, height, SCAN_PIXELS)
                    s_img, s_mask = _box(image, k), _box_mask(pixel_mask, k)
                    s_scene = load(to_mitsuba(scene, fresnel=fresnel, spp=SCAN_SPP,
                                                      size=(width // k, height // k)))
                    s_model = fm.RenderModel(mi, s_scene, mi.traverse(s_scene), fit_params,
                                             base, s_img.shape[:2], None, spp=SCAN_SPP,
                                             seed=seed)
                    s_weight = np.repeat(s_mask.reshape(-1), 3).astype(np.float64)
                    s_target = np.where(s_weight > 0, s_img.reshape(-1).astype(np.float64), 0.0)
                else:  # cheap enough: scan with the model itself
                    s_model, s_weight, s_target = model, weight, target_flat
                theta, log_gain = _scan_eta(s_model, fit_params, theta, log_gain, free_gain,
                                            s_target, s_weight, spec, scans)
                if s_model is not model:
                    model.renders += s_model.renders
                    if free_gain:  # the gain at full resolution
                        log_gain = _best_log_gain(model.evaluate(theta), target_flat, weight)
                v = coords.v_of(theta, log_gain)
                history.append(fs.loss_at(v, tuple(args)))
            if adaptive_fd:
                model.adapt(theta, fm.FD_MAX * model.scale(theta))
            # precondition: unit-ish Jacobian columns in the solver's coordinates
            args[3] = jnp.asarray(coords.preconditioner(v, tuple(args)))
            args = tuple(args)
            d = np.asarray(args[3])
            outcome = fs.run(
                solver_obj, v * d, args, max_steps=max_steps,
                on_step=None if progress is None else coords.progress(progress, d, model),
                before_step=coords.before_step(model, d, adaptive_fd,
                                               fs.is_gauss_newton(solver_obj), target_flat,
                                               weight, loss, float(loss_scale)),
                small_step=coords.small_step(model, d) if fs.takes_steps(solver_obj) else None,
                restarts=RESTARTS if coords.p > 1 else 0,
                dof=max(int(np.count_nonzero(weight)) - coords.size, 0),
                on_restart=coords.restarter(model, d) if adaptive_fd else None)
            v = outcome.y / d
            history += outcome.cost
            steps = outcome.steps
            result_name = outcome.result
            message = fs.result_message(result_name)
            if result_name == "successful" and outcome.reason:
                message = f"converged ({outcome.reason})"
            if result_name == "nonfinite" and model.error is not None:
                message += f" (the renderer failed: {model.error})"
        finite = bool(np.all(np.isfinite(v)))
        theta, log_gain = coords.split(v) if finite else (np.full(p, np.nan), math.nan)
        gain = math.exp(log_gain) if free_gain else 1.0
        if adaptive_fd and finite:  # error bars from differences over ~a pixel of edge motion
            model.adapt(theta, fm.FD_STATS * model.scale(theta))
        stats = _statistics(v, tuple(args), model, fit_params, spec, weight, target_flat)

    if finite:
        final = model.evaluate(theta)
    else:
        final = np.full(target_flat.size, np.nan)
    r = (gain * final - target_flat) * weight
    n_used = int(np.count_nonzero(weight))
    rms = float(np.sqrt(np.sum(r * r) / max(n_used, 1)))
    final_cost = fs.loss_value(r, loss, float(loss_scale))
    for text in stats["correlated"]:
        given.append(text)
        warnings.warn(text, IdentifiabilityWarning, stacklevel=2)
    result = FitResult(
        names=names,
        estimates=types.MappingProxyType({n: float(v) for n, v in zip(names, theta,
                                                                      strict=True)}),
        stderr=types.MappingProxyType(dict(zip(names, stats["stderr"][:p], strict=True))),
        initial=types.MappingProxyType(initial),
        exposure=gain,
        exposure_stderr=(gain * stats["stderr"][p]) if free_gain else None,
        matrix_names=names + (("exposure",) if free_gain else ()),
        covariance=_frozen(stats["covariance"]),
        correlation=_frozen(stats["correlation"]),
        condition_number=stats["condition"],
        unconstrained=tuple(stats["unconstrained"]),
        converged=result_name == "successful",
        result=result_name,
        message=message,
        steps=int(steps),
        renders=int(model.renders),
        seconds=time.perf_counter() - t_start,
        cost=tuple(float(c) for c in history),
        final_cost=final_cost,
        rms=rms,
        render=_frozen(final.astype(np.float32).reshape(height, width, 3)),
        residual=_frozen(r.astype(np.float32).reshape(height, width, 3)),
        mask=_frozen(pixel_mask),
        scan=types.MappingProxyType(scans),
        solver=solver_name,
        jacobian=jacobian,
        loss=loss,
        fresnel=fresnel,
        spp=int(spp),
        warnings=tuple(given),
    )
    return _report(result, throw)


def _report(result: FitResult, throw: bool) -> FitResult:
    """Raise (``throw``) or warn about what went wrong; return the result otherwise."""
    if result.unconstrained:
        text = _unconstrained_text(result.unconstrained)
        if throw:
            raise IdentifiabilityError(text, result)
        warnings.warn(text, IdentifiabilityWarning, stacklevel=3)
    if not result.converged and throw:
        raise ConvergenceError(f"the fit did not converge: {result.message}", result)
    return result


def _unconstrained_text(names: Sequence[str]) -> str:
    return (f"the target image does not constrain {', '.join(names)}: changing "
            f"{'it' if len(names) == 1 else 'them'} leaves the render unchanged (not visible, "
            f"or seen only against a uniform backdrop); fix "
            f"{'it' if len(names) == 1 else 'them'} or use another image")


def _check_size(scene: Scene, width: int, height: int, given: list[str]) -> None:
    sw, sh = scene.image.width, scene.image.height
    if (sw, sh) == (width, height):
        return
    same_aspect = abs(width * sh - height * sw) <= max(sw, sh) // 100 + 1
    text = (f"the target is {width}x{height} but the scene's image is {sw}x{sh}; "
            f"rendering at {width}x{height}")
    if not same_aspect:
        text += (f" (aspect {width / height:.3f} instead of {sw / sh:.3f}: the horizontal "
                 f"field of view changes, so the fit is probably wrong)")
    given.append(text)
    warnings.warn(text, TargetSizeWarning, stacklevel=3)


def _factor(width: int, height: int, pixels: int) -> int:
    """The smallest k dividing both sides with (W/k)·(H/k) ≤ pixels (1 if none does)."""
    for k in range(1, min(width, height) + 1):
        if width % k == 0 and height % k == 0 and (width // k) * (height // k) <= pixels:
            return k
    return 1


def _box(image: np.ndarray, k: int) -> np.ndarray:
    """Box-downsample (H, W, 3) by k (a pixel-integrated image stays pixel-integrated)."""
    h, w = image.shape[0] // k, image.shape[1] // k
    return image.reshape(h, k, w, k, 3).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)


def _box_mask(mask: np.ndarray, k: int) -> np.ndarray:
    """A coarse pixel is used when all its k×k fine pixels are."""
    h, w = mask.shape[0] // k, mask.shape[1] // k
    out = mask.reshape(h, k, w, k).all(axis=(1, 3))
    if not out.any():
        raise ImageError(f"the mask selects no whole {k}x{k} block of pixels; use "
                         f"downsample=1")
    return out


def _nonfinite_message(model: Any, target: np.ndarray, weight: np.ndarray) -> str:
    if model.error is not None:
        return f"the renderer failed: {model.error}"
    bad = int(np.count_nonzero(~np.isfinite(target) & (weight > 0)))
    if bad:
        return (f"the residuals are not finite: the target has {bad} non-finite value(s) "
                f"inside the mask")
    return "the residuals are not finite at the starting point"


def fm_stats() -> float:
    from rtfit import _fit_model as fm

    return fm.FD_STATS


class _Coords:
    """Conversions between physical values, unconstrained v and the solver's y = D ⊙ v.

    v = (u, [log gain]) with u the unconstrained parameters (:mod:`rtfit._fit_params`).
    """

    PRECONDITION = 10.0  # column norms of the Jacobian in y at the start

    def __init__(self, params: Sequence[fp.Param], free_gain: bool):
        self.params = tuple(params)
        self.free_gain = free_gain
        self.p = len(self.params)
        self.size = self.p + (1 if free_gain else 0)

    def v_of(self, theta: np.ndarray, log_gain: float) -> np.ndarray:
        u = fp.to_unconstrained(theta, self.params)
        return np.concatenate([u, [log_gain]]) if self.free_gain else u

    def split(self, v: np.ndarray) -> tuple[np.ndarray, float]:
        theta = fp.to_physical(np.asarray(v[:self.p], dtype=np.float64), self.params)
        return theta, (float(v[self.p]) if self.free_gain else 0.0)

    def preconditioner(self, v: np.ndarray, args: Any) -> np.ndarray:
        """D with ‖∂ψ/∂y_j‖ = PRECONDITION at v (1 where a column is zero or not finite)."""
        theta, log_gain = self.split(v)
        x = np.concatenate([theta, [log_gain]]) if self.free_gain else theta
        jac = fs.physical_jacobian(x, args)
        dx_dv = np.ones(self.size)
        dx_dv[:self.p] = fp.derivative(np.asarray(v[:self.p]), self.params)
        norms = np.linalg.norm(jac, axis=0) * np.abs(dx_dv)
        d = norms / self.PRECONDITION
        return np.where(np.isfinite(d) & (d > 0), d, 1.0)

    def progress(self, callback: Callable[[FitStep], None], d: np.ndarray,
                 model: Any) -> Callable[[fs.StepInfo], None]:
        names = [q.name for q in self.params]

        def report(info: fs.StepInfo) -> None:
            theta, log_gain = self.split(info.y / d)
            values = dict(zip(names, (float(t) for t in theta), strict=True))
            exposure = math.exp(log_gain) if self.free_gain else None
            callback(FitStep(info.step, info.cost, values, exposure, info.seconds,
                             model.renders))

        return report

    def before_step(self, model: Any, d: np.ndarray, adaptive: bool, gauss_newton: bool,
                    target: np.ndarray, weight: np.ndarray, loss: str,
                    delta: float) -> Callable[[np.ndarray, np.ndarray, float], None]:
        """Before each step: adaptive FD steps, and no Jacobian for a trial that fails.

        FD steps are made as large as the solver's last move (twice it). And a
        Gauss–Newton-type step discards the Jacobian of a trial point it rejects — as it
        does whenever the loss there is not below the accepted one — so the model
        renders the trial point first and skips its Jacobian renders in that case.
        """
        def before(y_acc: np.ndarray, y_eval: np.ndarray, accepted_loss: float) -> None:
            if np.all(y_acc == y_eval):
                model.skip_jacobian = None
                return
            t_acc, _ = self.split(y_acc / d)
            t_eval, g_eval = self.split(y_eval / d)
            if adaptive:
                model.adapt(t_eval, 2.0 * (t_eval - t_acc))
            if gauss_newton and math.isfinite(accepted_loss):
                gain = math.exp(g_eval) if self.free_gain else 1.0
                key = model.key_of(t_eval)

                def fails(theta: np.ndarray, image: np.ndarray) -> bool:
                    if model.key_of(theta) != key:
                        return False
                    r = (gain * image - target) * weight
                    value = fs.loss_value(r, loss, delta)
                    return value >= accepted_loss * (1 - 1e-10)

                model.skip_jacobian = fails
            else:
                model.skip_jacobian = None

        return before

    def restarter(self, model: Any, d: np.ndarray) -> Callable[[np.ndarray], None]:
        """On a restart: FD steps back to the error-bar scale (see through a staircase)."""

        def restart(y: np.ndarray) -> None:
            theta, _ = self.split(y / d)
            model.adapt(theta, fm_stats() * model.scale(theta))

        return restart

    def small_step(self, model: Any, d: np.ndarray) -> Callable[[np.ndarray, np.ndarray], bool]:
        def small(y_a: np.ndarray, y_b: np.ndarray) -> bool:
            t_a, g_a = self.split(y_a / d)
            t_b, g_b = self.split(y_b / d)
            ok = bool(np.all(np.abs(t_b - t_a) <= fs.XTOL * model.scale(t_a)))
            return ok and abs(g_b - g_a) <= fs.XTOL

        return small


@dataclass(frozen=True)
class FitStep:
    """What the ``progress`` callback of :func:`fit` receives after each solver step.

    Attributes:
        step: the step number (1, 2, …).
        cost: the loss at the last accepted point.
        values: ``name -> value`` at the last accepted point.
        exposure: the gain there (None when the exposure is fixed).
        seconds: time since the solver started.
        renders: renders made so far (the scan's included).
    """

    step: int
    cost: float
    values: Mapping[str, float]
    exposure: float | None
    seconds: float
    renders: int = 0


def _best_log_gain(render: np.ndarray, target: np.ndarray, weight: np.ndarray) -> float:
    """log of the least-squares gain g = <I, T>/<I, I> over the mask (0 when undefined)."""
    ok = np.isfinite(render) & np.isfinite(target) & (weight > 0)
    num = float(np.dot(render[ok], target[ok]))
    den = float(np.dot(render[ok], render[ok]))
    if den <= 0 or num <= 0:
        return 0.0
    return math.log(num / den)


def _scan_eta(model: Any, params: Sequence[fp.Param], theta: np.ndarray, log_gain: float,
              free_gain: bool, target: np.ndarray, weight: np.ndarray, spec: fs.Spec,
              scans: dict[str, tuple[tuple[float, float], ...]]) -> tuple[np.ndarray, float]:
    """Scan each η over a grid uniform in 1/η; keep the best point (the start included)."""
    theta = theta.copy()

    def loss_of(th: np.ndarray) -> tuple[float, float]:
        img = model.evaluate(th)
        lg = _best_log_gain(img, target, weight) if free_gain else log_gain
        r = (math.exp(lg) * img - target) * weight
        return fs.loss_value(r, spec.loss, spec.scale), lg

    best_loss, best_lg = loss_of(theta)
    for j, q in enumerate(params):
        if not q.is_eta:
            continue
        lo = max(SCAN_ETA[0], q.lo + 1e-3 * (1 + abs(q.lo)))
        hi = min(SCAN_ETA[1], q.hi - 1e-3 * (1 + abs(q.hi)))
        if not lo < hi:
            continue
        grid = 1.0 / np.linspace(1.0 / lo, 1.0 / hi, SCAN_POINTS)
        points = []
        best_value = theta[j]
        for value in grid:
            trial = theta.copy()
            trial[j] = value
            cost, lg = loss_of(trial)
            points.append((float(value), float(cost)))
            if cost < best_loss:
                best_loss, best_lg, best_value = cost, lg, value
        theta[j] = best_value
        scans[q.name] = tuple(points)
    return theta, (best_lg if free_gain else log_gain)


def _statistics(v: np.ndarray, args: Any, model: Any, params: Sequence[fp.Param],
                spec: fs.Spec, weight: np.ndarray, target: np.ndarray) -> dict[str, Any]:
    """Standard errors, correlations, conditioning and identifiability at ``v``."""
    p = len(params)
    q = p + (1 if spec.free_gain else 0)
    nan = np.full((q, q), np.nan)
    out: dict[str, Any] = {"stderr": [math.nan] * q, "covariance": nan, "correlation": nan,
                           "condition": math.nan, "unconstrained": [], "correlated": []}
    if not np.all(np.isfinite(v)):
        return out
    theta = fp.to_physical(v[:p], params)
    x = np.concatenate([theta, v[p:]])
    jac = fs.physical_jacobian(x, args)  # (n, q)
    image = model.evaluate(theta)
    gain = math.exp(v[p]) if spec.free_gain else 1.0
    raw = (gain * image - target) * weight
    if not (np.all(np.isfinite(jac)) and np.all(np.isfinite(raw))):
        return out
    # identifiability: does a 1 % change of the parameter change the render by more than
    # ~20 float32 rounding steps? (An FD column of a parameter without effect is rounding
    # noise of exactly that size; an AD column is zero.)
    h = fm_stats() * model.scale(theta)
    image_norm = float(np.linalg.norm(gain * image * weight))
    unconstrained = []
    for j, prm in enumerate(params):
        change = float(np.linalg.norm(jac[:, j])) * h[j]
        if not change > _SENSITIVITY_FLOOR * max(image_norm, 1e-30):
            unconstrained.append(prm.name)
    out["unconstrained"] = unconstrained
    n_used = int(np.count_nonzero(weight))
    s2 = float(np.dot(raw, raw)) / max(n_used - q, 1)
    keep = [j for j in range(q) if j >= p or params[j].name not in unconstrained]
    keep = [j for j in keep if np.linalg.norm(jac[:, j]) > 0]
    if not keep:
        return out
    jk = jac[:, keep]
    norms = np.linalg.norm(jk, axis=0)
    scaled = jk / norms
    jtj = scaled.T @ scaled
    eig = np.linalg.eigvalsh(jtj)
    out["condition"] = float(eig[-1] / eig[0]) if eig[0] > 0 else math.inf
    cov_s = s2 * np.linalg.pinv(jtj)
    cov = np.full((q, q), np.nan)
    cov[np.ix_(keep, keep)] = cov_s / np.outer(norms, norms)
    diag = np.sqrt(np.clip(np.diag(cov), 0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(diag, diag)
    out["stderr"] = [float(v) for v in diag]
    out["covariance"] = cov
    out["correlation"] = corr
    names = [prm.name for prm in params] + (["exposure"] if spec.free_gain else [])
    for a in range(q):
        for b in range(a + 1, q):
            if abs(corr[a, b]) > _CORRELATION_WARN:
                out["correlated"].append(
                    f"{names[a]} and {names[b]} are not separately constrained "
                    f"(correlation {corr[a, b]:+.4f})")
    return out


