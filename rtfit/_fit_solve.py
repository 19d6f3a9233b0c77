"""Solver set-up and the step loop of :func:`rtfit.fit`.

The loop is optimistix's own ``iterative_solve`` unrolled into Python (``init``,
then ``step`` / ``terminate`` until done), so that each step can report progress and
the history can be kept; every step is one jitted call. Results are optimistix's
``RESULTS``: ``successful``, ``nonlinear_max_steps_reached``, ``nonfinite``, ….
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rtfit import _fit_params as fp
from rtfit.errors import ParameterError

METHODS = ("lm", "gauss-newton", "dogleg", "bfgs", "adam")
LOSSES = ("l2", "huber", "cauchy")
_ALIASES = {
    "levenberg-marquardt": "lm", "levenbergmarquardt": "lm", "levenberg_marquardt": "lm",
    "gaussnewton": "gauss-newton", "gauss_newton": "gauss-newton", "gn": "gauss-newton",
}
# optimistix's own (Cauchy) test needs both y and every residual to settle; with
# float32 renders it rarely fires, and the parameter test in `run` ends the solve
RTOL = 1e-8
ATOL = 1e-8
# parameter tolerance: |Δθ| ≤ XTOL · max(|θ|, 0.05) for every parameter
XTOL = 1e-5
ADAM_LEARNING_RATE = 0.02


def make_solver(solver: Any, *, rtol: float = RTOL, atol: float = ATOL) -> tuple[Any, str]:
    """An optimistix solver and its short name from a method name or a solver object.

    ``None`` is Levenberg–Marquardt. Names: ``lm``, ``gauss-newton``, ``dogleg``,
    ``bfgs``, ``adam`` (optax's Adam through ``optimistix.OptaxMinimiser``, a baseline).
    Termination uses optimistix's RMS norm, so that one flipped pixel does not block
    convergence the way a max norm over all residuals would.
    """
    import optimistix as optx

    if solver is None:
        solver = "lm"
    if not isinstance(solver, str):
        if not isinstance(solver, optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser):
            raise ParameterError(f"solver must be one of {', '.join(METHODS)} or an optimistix "
                                 f"least-squares solver or minimiser, not {solver!r}")
        return solver, type(solver).__name__
    name = _ALIASES.get(solver.lower(), solver.lower())
    norm = optx.rms_norm
    if name == "lm":
        return optx.LevenbergMarquardt(rtol, atol, norm=norm), name
    if name == "gauss-newton":
        return optx.GaussNewton(rtol, atol, norm=norm), name
    if name == "dogleg":
        return optx.Dogleg(rtol, atol, norm=norm), name
    if name == "bfgs":
        return optx.BFGS(rtol, atol, norm=norm), name
    if name == "adam":
        import optax

        return optx.OptaxMinimiser(optax.adam(ADAM_LEARNING_RATE), rtol, atol, norm=norm), name
    raise ParameterError(f"unknown solver {solver!r}; choose one of {', '.join(METHODS)}")


def is_least_squares(solver: Any) -> bool:
    import optimistix as optx

    return isinstance(solver, optx.AbstractLeastSquaresSolver)


# -- the residual on the JAX side -------------------------------------------------------------


@dataclass(frozen=True)
class Spec:
    """Static (hashable) description of the residual; part of the jitted functions' key.

    Attributes:
        params: the fitted scalars.
        free_gain: whether a log-gain follows them in y.
        loss: ``l2``, ``huber`` or ``cauchy``.
        scale: robust-loss scale δ (unused for l2).
        shape: (H, W) of the image.
        smoothing: σ in pixels of the Gaussian applied to the residual image (0: none).
    """

    params: tuple[fp.Param, ...]
    free_gain: bool
    loss: str
    scale: float
    shape: tuple[int, int]
    smoothing: float


def psi(r: Any, loss: str, scale: float) -> Any:
    """Residuals whose half sum of squares is the loss: ½Σψ(r)² = Σρ(r).

    l2: ψ = r. huber: ρ = r²/2 for |r| ≤ δ, δ|r| − δ²/2 beyond. cauchy:
    ρ = δ²/2 · log(1 + (r/δ)²). ψ keeps the sign of r and is smooth at 0.
    """
    import jax.numpy as jnp

    if loss == "l2":
        return r
    a = jnp.abs(r)
    if loss == "huber":
        big = a > scale
        safe = jnp.where(big, a, 2 * scale)
        return jnp.where(big, jnp.sign(r) * jnp.sqrt(2 * scale * safe - scale * scale), r)
    if loss == "cauchy":
        x = r / scale
        x2 = x * x
        small = x2 < 1e-8
        safe = jnp.where(small, 1.0, x2)
        exact = jnp.sign(r) * scale * jnp.sqrt(jnp.log1p(safe))
        return jnp.where(small, r * (1 - x2 / 4), exact)
    raise ValueError(loss)


def gaussian_kernel(sigma: float) -> np.ndarray:
    """Normalised 1-D Gaussian taps out to 3σ (``[1.0]`` for σ = 0)."""
    if sigma <= 0:
        return np.ones(1)
    radius = max(1, int(math.ceil(3.0 * sigma)))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def smooth(image: Any, sigma: float, xp: Any = None) -> Any:
    """Separable Gaussian blur of an (H, W, ...) array with zero padding (linear in image)."""
    if xp is None:
        import jax.numpy as xp
    k = gaussian_kernel(sigma)
    if k.size == 1:
        return image
    radius = k.size // 2
    out = image
    for axis in (0, 1):
        pad = [(0, 0)] * image.ndim
        pad[axis] = (radius, radius)
        padded = xp.pad(out, pad)
        n = out.shape[axis]
        acc = 0.0
        for i, w in enumerate(k):
            sl = [slice(None)] * image.ndim
            sl[axis] = slice(i, i + n)
            acc = acc + float(w) * padded[tuple(sl)]
        out = acc
    return out


def _weighted(image: Any, args: Any) -> Any:
    """√w · (image − target), smoothed: the residual before the robust loss."""
    _render, target, weight, _scale, spec = args
    r = (image - target) * weight
    if spec.smoothing > 0:
        h, w = spec.shape
        r = smooth(r.reshape(h, w, 3), spec.smoothing).reshape(-1)
    return r


def model_output(y: Any, args: Any) -> Any:
    """The (gain-scaled) render at the solver's ``y``: the part before the target.

    ``y = D ⊙ (u, [log gain])`` with u the unconstrained parameters and D the fixed
    preconditioning scale in ``args`` (it makes Levenberg–Marquardt's damping λ·I
    comparable across parameters).
    """
    import jax.numpy as jnp

    render, _target, _weight, scale, spec = args
    p = len(spec.params)
    v = y / scale
    theta = fp.to_physical(v[:p], spec.params, jnp)
    image = render(theta)
    if spec.free_gain:
        image = jnp.exp(v[p]) * image
    return image


def residuals(y: Any, args: Any) -> Any:
    """Robustified, smoothed, weighted residuals ψ(B(w · (gain · render(θ(y)) − target)))."""
    spec = args[-1]
    return psi(_weighted(model_output(y, args), args), spec.loss, spec.scale)


def residuals_physical(x: Any, args: Any) -> Any:
    """As :func:`residuals`, of the physical values ``x = (θ, [log gain])``."""
    import jax.numpy as jnp

    render, _target, _weight, _scale, spec = args
    p = len(spec.params)
    image = render(x[:p])
    if spec.free_gain:
        image = jnp.exp(x[p]) * image
    return psi(_weighted(image, args), spec.loss, spec.scale)


def loss_value(r: np.ndarray, loss: str, scale: float) -> float:
    """½Σψ(r)² of host residuals (NumPy; the same losses as :func:`psi`)."""
    r = np.asarray(r, dtype=np.float64)
    a = np.abs(r)
    if loss == "l2":
        rho = 0.5 * r * r
    elif loss == "huber":
        rho = np.where(a <= scale, 0.5 * r * r, scale * a - 0.5 * scale * scale)
    elif loss == "cauchy":
        rho = 0.5 * scale * scale * np.log1p((r / scale) ** 2)
    else:
        raise ValueError(loss)
    return float(np.sum(rho))


def host_residual(image: np.ndarray, gain: float, target: np.ndarray, weight: np.ndarray,
                  spec: Spec) -> np.ndarray:
    """:func:`_weighted` on the host (NumPy), for scans and reports."""
    r = (gain * image - target) * weight
    if spec.smoothing > 0:
        h, w = spec.shape
        r = smooth(r.reshape(h, w, 3), spec.smoothing, np).reshape(-1)
    return r


def _lsq_fn(y: Any, args: Any) -> tuple[Any, None]:
    return residuals(y, args), None


def _min_fn(y: Any, args: Any) -> tuple[Any, None]:
    import jax.numpy as jnp

    r = residuals(y, args)
    return 0.5 * jnp.sum(r * r), None


# -- jitted pieces (built once; cached by equinox on the solver and the shapes) ------------

_jitted: dict[str, Callable[..., Any]] = {}


def _functions() -> dict[str, Callable[..., Any]]:
    if _jitted:
        return _jitted
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    def cost_of(state: Any) -> Any:
        f_info = getattr(state, "f_info", None)
        if f_info is not None:
            return f_info.as_min()
        return state.f

    @eqx.filter_jit
    def init(solver: Any, fn: Any, y: Any, args: Any) -> Any:
        f_struct, aux_struct = eqx.filter_eval_shape(fn, y, args)
        state = solver.init(fn, y, args, {}, f_struct, aux_struct, frozenset())
        terminate, result = solver.terminate(fn, y, args, {}, state, frozenset())
        return state, terminate, result

    @eqx.filter_jit
    def step(solver: Any, fn: Any, y: Any, args: Any, state: Any) -> Any:
        y, state, _aux = solver.step(fn, y, args, {}, state, frozenset())
        terminate, result = solver.terminate(fn, y, args, {}, state, frozenset())
        finite = jnp.all(jnp.isfinite(y))
        result = optx.RESULTS.where(finite, result, optx.RESULTS.nonfinite)
        return y, state, terminate, result, cost_of(state)

    @eqx.filter_jit
    def loss_at(fn: Any, y: Any, args: Any) -> Any:
        out, _ = fn(y, args)
        return out if out.ndim == 0 else 0.5 * jnp.sum(out * out)

    @eqx.filter_jit
    def jacobian(x: Any, args: Any) -> Any:
        return jax.jacfwd(residuals_physical)(x, args)

    @eqx.filter_jit
    def resid(x: Any, args: Any) -> Any:
        return residuals_physical(x, args)

    _jitted.update(init=init, step=step, loss_at=loss_at, jacobian=jacobian, resid=resid)
    return _jitted


def result_name(result: Any) -> str:
    """The name of an optimistix RESULTS item (``"successful"``, ``"nonfinite"`` …)."""
    import optimistix as optx

    for name in optx.RESULTS._name_to_item:  # the enumeration's names, in order
        if bool(result == getattr(optx.RESULTS, name)):
            return name
    return "unknown"


def result_message(name: str) -> str:
    import optimistix as optx

    if name == "successful":
        return "converged"
    return optx.RESULTS[getattr(optx.RESULTS, name)]


@dataclass
class StepInfo:
    """What a progress callback receives after each solver step."""

    step: int
    cost: float
    y: np.ndarray
    seconds: float


@dataclass
class LoopOutcome:
    y: np.ndarray
    result: str
    steps: int
    cost: list[float]
    seconds: float
    reason: str


def run(solver: Any, y0: np.ndarray, args: Any, *, max_steps: int,
        on_step: Callable[[StepInfo], None] | None = None,
        before_step: Callable[[np.ndarray, np.ndarray], None] | None = None,
        small_step: Callable[[np.ndarray, np.ndarray], bool] | None = None) -> LoopOutcome:
    """Run ``solver`` from ``y0`` step by step (optimistix semantics, Python loop).

    The solve ends when optimistix's own test says so, or (``small_step``) when a
    step no longer moves the parameters by more than their tolerance: an accepted
    step that small, or — after a rejected step — a next trial point that close
    (the trust region has shrunk below the tolerance, as MINPACK's ``xtol`` test).
    Renders are float32 and edges make the loss a fine staircase, so such a
    parameter-space test is the one that ends a converged fit reliably.

    ``before_step(y, y_eval)`` is called before each step with the last accepted point
    and the point the step will evaluate (and linearize) the residual at.
    """
    import jax.numpy as jnp

    funcs = _functions()
    fn = _lsq_fn if is_least_squares(solver) else _min_fn
    t0 = time.perf_counter()
    y = jnp.asarray(y0, dtype=jnp.float64)
    state, terminate, result = funcs["init"](solver, fn, y, args)
    history: list[float] = []
    steps = 0
    name = result_name(result)
    reason = ""
    done = bool(terminate)
    while not done and name == "successful" and steps < max_steps:
        y_prev = np.asarray(y, dtype=np.float64)
        if before_step is not None:
            y_eval = getattr(state, "y_eval", y)
            before_step(y_prev, np.asarray(y_eval, dtype=np.float64))
        y, state, terminate, result, cost = funcs["step"](solver, fn, y, args, state)
        steps += 1
        name = result_name(result)
        history.append(float(cost))
        done = bool(terminate)
        if done:
            reason = "optimistix's tolerance test"
        elif name == "successful" and small_step is not None:
            y_now = np.asarray(y, dtype=np.float64)
            if np.any(y_now != y_prev):
                if small_step(y_prev, y_now):
                    done, reason = True, "a step below the parameter tolerance"
            else:
                y_next = np.asarray(getattr(state, "y_eval", y), dtype=np.float64)
                if small_step(y_now, y_next):
                    done, reason = True, "the trust region shrank below the parameter tolerance"
        if on_step is not None:
            on_step(StepInfo(steps, float(cost), np.asarray(y), time.perf_counter() - t0))
    if name == "successful" and not done:
        name = "nonlinear_max_steps_reached"
    return LoopOutcome(np.asarray(y, dtype=np.float64), name, steps, history,
                       time.perf_counter() - t0, reason)


def loss_at(y: np.ndarray, args: Any) -> float:
    """The loss ½Σψ² at ``y`` (one render)."""
    import jax.numpy as jnp

    value = _functions()["loss_at"](_lsq_fn, jnp.asarray(y, jnp.float64), args)
    return float(value)


def physical_jacobian(x: np.ndarray, args: Any) -> np.ndarray:
    """dψ/dx at the physical values ``x = (θ, [log gain])`` (one model linearization)."""
    import jax.numpy as jnp

    return np.asarray(_functions()["jacobian"](jnp.asarray(x, jnp.float64), args))


def residuals_physical_np(x: np.ndarray, args: Any) -> np.ndarray:
    """ψ at the physical values ``x`` as a NumPy array (one render, usually cached)."""
    import jax.numpy as jnp

    return np.asarray(_functions()["resid"](jnp.asarray(x, jnp.float64), args))


def finite_or_nan(x: float) -> float:
    return x if math.isfinite(x) else math.nan


def names_of(params: Sequence[fp.Param]) -> list[str]:
    return [p.name for p in params]
