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
RTOL = 1e-5
ATOL = 1e-7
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
    """Static (hashable) description of the residual; part of the jitted functions' key."""

    params: tuple[fp.Param, ...]
    free_gain: bool
    loss: str
    scale: float  # robust-loss scale δ (unused for l2)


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


def model_output(y: Any, args: Any) -> Any:
    """The (gain-scaled) render at unconstrained ``y``: the part before the target."""
    import jax.numpy as jnp

    render, _target, _sqrt_w, spec = args
    p = len(spec.params)
    theta = fp.to_physical(y[:p], spec.params, jnp)
    image = render(theta)
    if spec.free_gain:
        image = jnp.exp(y[p]) * image
    return image


def residuals(y: Any, args: Any) -> Any:
    """Weighted, robustified residuals ψ(√w · (gain · render(θ(y)) − target))."""
    _render, target, sqrt_w, spec = args
    r = (model_output(y, args) - target) * sqrt_w
    return psi(r, spec.loss, spec.scale)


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
        f_struct, aux_struct = jax.eval_shape(fn, y, args)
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
    def jacobian(y: Any, args: Any) -> Any:
        return jax.jacfwd(residuals)(y, args)

    _jitted.update(init=init, step=step, loss_at=loss_at, jacobian=jacobian)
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


def run(solver: Any, y0: np.ndarray, args: Any, *, max_steps: int,
        on_step: Callable[[StepInfo], None] | None = None) -> LoopOutcome:
    """Run ``solver`` from ``y0`` step by step (optimistix semantics, Python loop)."""
    import jax.numpy as jnp

    funcs = _functions()
    fn = _lsq_fn if is_least_squares(solver) else _min_fn
    t0 = time.perf_counter()
    y = jnp.asarray(y0, dtype=jnp.float64)
    state, terminate, result = funcs["init"](solver, fn, y, args)
    history: list[float] = []
    steps = 0
    name = result_name(result)
    while not bool(terminate) and name == "successful" and steps < max_steps:
        y, state, terminate, result, cost = funcs["step"](solver, fn, y, args, state)
        steps += 1
        name = result_name(result)
        history.append(float(cost))
        if on_step is not None:
            on_step(StepInfo(steps, float(cost), np.asarray(y), time.perf_counter() - t0))
    if name == "successful" and not bool(terminate):
        name = "nonlinear_max_steps_reached"
    return LoopOutcome(np.asarray(y, dtype=np.float64), name, steps, history,
                       time.perf_counter() - t0)


def loss_at(y: np.ndarray, args: Any) -> float:
    """The loss ½Σψ² at ``y`` (one render)."""
    import jax.numpy as jnp

    value = _functions()["loss_at"](_lsq_fn, jnp.asarray(y, jnp.float64), args)
    return float(value)


def residual_jacobian(y: np.ndarray, args: Any) -> np.ndarray:
    """d ψ / d y at ``y`` (one linearization of the model)."""
    import jax.numpy as jnp

    return np.asarray(_functions()["jacobian"](jnp.asarray(y, jnp.float64), args))


def finite_or_nan(x: float) -> float:
    return x if math.isfinite(x) else math.nan


def names_of(params: Sequence[fp.Param]) -> list[str]:
    return [p.name for p in params]
