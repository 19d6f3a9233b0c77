"""Solver set-up and the step loop of :func:`rtfit.fit`.

The loop is optimistix's own ``iterative_solve`` unrolled into Python (``init``,
then ``step`` / ``terminate`` until done), so that each step can report progress and
the history can be kept; every step is one jitted call. Results are optimistix's
``RESULTS``: ``successful``, ``nonlinear_max_steps_reached``, ``nonfinite``, ….
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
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
# the loss has converged when it cannot fall by more than this fraction of s²
NOISE_FRACTION = 1e-2
ADAM_LEARNING_RATE = 0.02


# Levenberg–Marquardt damping floor, relative to the mean diagonal of JᵀJ
DAMPING_FLOOR = 1e-2

_lm_class: Any = None


def levenberg_marquardt(rtol: float, atol: float, norm: Callable[[Any], Any]) -> Any:
    """optimistix's Levenberg–Marquardt with its damping kept above a floor.

    It is optimistix's own composition — :class:`optimistix.DampedNewtonDescent`
    (λ = 1/step size) driven by :class:`optimistix.ClassicalTrustRegion` — except that
    after each trust-region update λ is kept ≥ ``DAMPING_FLOOR`` · mean diag(JᵀJ).
    Without the floor a run of accepted steps multiplies the step size by 3.5 each,
    and near the solution, where edges make the loss a fine staircase and steps are
    rejected, it then takes ten or more rejections before the damping has any effect.
    """
    global _lm_class
    if _lm_class is None:
        _lm_class = _define_lm()
    return _lm_class(rtol, atol, norm)


def _define_lm() -> Any:
    import jax.numpy as jnp
    import optimistix as optx

    class _FlooredTrustRegion(optx.ClassicalTrustRegion):
        def step(self, first_step, y, y_eval, f_info, f_eval_info, state):  # noqa: ANN001, ANN201
            step_size, accept, result, new_state = super().step(
                first_step, y, y_eval, f_info, f_eval_info, state)
            jac_now = f_eval_info.jac.as_matrix()
            jac_old = f_info.jac.as_matrix()
            jac = jnp.where(accept, jac_now, jac_old)
            scale = jnp.mean(jnp.sum(jac * jac, axis=0))
            ceiling = jnp.where(scale > 0, 1.0 / (DAMPING_FLOOR * scale), jnp.inf)
            step_size = jnp.minimum(step_size, ceiling)
            return step_size, accept, result, type(new_state)(step_size=step_size)

    class LevenbergMarquardt(optx.AbstractGaussNewton):
        """Levenberg–Marquardt (optimistix descent and trust region, floored damping)."""

        rtol: float
        atol: float
        norm: Callable[[Any], Any]
        descent: optx.DampedNewtonDescent
        search: _FlooredTrustRegion
        verbose: Callable[..., None]

        def __init__(self, rtol: float, atol: float, norm: Callable[[Any], Any]):
            self.rtol = rtol
            self.atol = atol
            self.norm = norm
            self.descent = optx.DampedNewtonDescent(linear_solver=linear_solver(damped=True))
            self.search = _FlooredTrustRegion()
            self.verbose = _quiet

    return LevenbergMarquardt


def linear_solver(damped: bool) -> Any:
    """The lineax solver for Gauss–Newton-type steps.

    Not ``lineax.QR`` (optimistix's default for LM, and what ``AutoLinearSolver`` picks
    for tall Jacobians): with jaxlib 0.10.2 on CPU, a QR solve of a Jacobian that came
    out of a host callback sometimes returns a wrong step (measured: 1–20 % of repeated
    identical GN steps on a 57600×1 Jacobian). Normal equations with Cholesky (for
    damped systems, always positive definite) and SVD (undamped, rank-tolerant) gave
    the same answer in 400 of 400 repeats.
    """
    import lineax as lx

    return lx.Normal(lx.Cholesky()) if damped else lx.SVD()


def _quiet(**kwargs: Any) -> None:
    """optimistix's ``verbose`` hook: rtfit reports progress itself."""


_solvers: dict[tuple[str, float, float], Any] = {}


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
    key = (name, rtol, atol)
    if key not in _solvers:  # the same object each time: jitted steps are reused
        _solvers[key] = _new_solver(name, rtol, atol, solver)
    return _solvers[key], name


def _new_solver(name: str, rtol: float, atol: float, given: str) -> Any:
    import optimistix as optx

    norm = optx.rms_norm
    if name == "lm":
        return levenberg_marquardt(rtol, atol, norm)
    if name == "gauss-newton":
        return optx.GaussNewton(rtol, atol, norm=norm, linear_solver=linear_solver(False))
    if name == "dogleg":
        return optx.Dogleg(rtol, atol, norm=norm, linear_solver=linear_solver(False))
    if name == "bfgs":
        return optx.BFGS(rtol, atol, norm=norm)
    if name == "adam":
        import optax

        return optx.OptaxMinimiser(optax.adam(ADAM_LEARNING_RATE), rtol, atol, norm=norm)
    raise ParameterError(f"unknown solver {given!r}; choose one of {', '.join(METHODS)}")


def takes_steps(solver: Any) -> bool:
    """Whether a small step means convergence (not for first-order optax methods, whose
    steps shrink wherever the gradient vanishes, as on the flat treads of an edge
    staircase, and which stop on optimistix's own tolerance test only)."""
    import optimistix as optx

    return not isinstance(solver, optx.OptaxMinimiser)


def is_gauss_newton(solver: Any) -> bool:
    """Gauss–Newton-type solvers (LM, GN, Dogleg) use the Jacobian of accepted points only."""
    import optimistix as optx

    return isinstance(solver, optx.AbstractGaussNewton)


def is_least_squares(solver: Any) -> bool:
    import optimistix as optx

    return isinstance(solver, optx.AbstractLeastSquaresSolver)


# -- the residual on the JAX side -------------------------------------------------------------


@dataclass(frozen=True)
class Spec:
    """Static (hashable) description of the residual; part of the jitted functions' key.

    The arguments of the residual functions are ``(render, target, weight,
    precondition, delta, spec)``: the bridged render, the flat target and 0/1 mask
    weights, the preconditioning scale D of y = D ⊙ v, the robust-loss scale δ (an
    array, so that a new δ does not recompile) and this spec.

    Attributes:
        params: the fitted scalars.
        free_gain: whether a log-gain follows them in y.
        loss: ``l2``, ``huber`` or ``cauchy``.
        scale: robust-loss scale δ (unused for l2), also passed as ``delta``.
    """

    params: tuple[fp.Param, ...]
    free_gain: bool
    loss: str
    scale: float = field(compare=False, hash=False)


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


def _weighted(image: Any, args: Any) -> Any:
    """w · (image − target): the residual before the robust loss (w is the 0/1 mask)."""
    _render, target, weight, _precondition, _delta, _spec = args
    return (image - target) * weight


def model_output(y: Any, args: Any) -> Any:
    """The (gain-scaled) render at the solver's ``y``: the part before the target.

    ``y = D ⊙ (u, [log gain])`` with u the unconstrained parameters and D the fixed
    preconditioning scale in ``args`` (it makes Levenberg–Marquardt's damping λ·I
    comparable across parameters).
    """
    import jax.numpy as jnp

    render, _target, _weight, precondition, _delta, spec = args
    p = len(spec.params)
    v = y / precondition
    theta = fp.to_physical(v[:p], spec.params, jnp)
    image = render(theta)
    if spec.free_gain:
        image = jnp.exp(v[p]) * image
    return image


def residuals(y: Any, args: Any) -> Any:
    """Robustified, masked residuals ψ(w · (gain · render(θ(y)) − target))."""
    delta, spec = args[-2:]
    return psi(_weighted(model_output(y, args), args), spec.loss, delta)


def residuals_physical(x: Any, args: Any) -> Any:
    """As :func:`residuals`, of the physical values ``x = (θ, [log gain])``."""
    import jax.numpy as jnp

    render, _target, _weight, _precondition, delta, spec = args
    p = len(spec.params)
    image = render(x[:p])
    if spec.free_gain:
        image = jnp.exp(x[p]) * image
    return psi(_weighted(image, args), spec.loss, delta)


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
    def predicted(state: Any, y: Any) -> Any:
        """The Gauss–Newton model's decrease of the loss for the next trial step."""
        jac = state.f_info.jac.as_matrix()
        r = state.f_info.residual
        jd = jac @ (state.y_eval - y)
        return -(jnp.dot(r, jd) + 0.5 * jnp.dot(jd, jd))

    _jitted.update(init=init, step=step, loss_at=loss_at, jacobian=jacobian,
                   predicted=predicted)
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
        before_step: Callable[[np.ndarray, np.ndarray, float], None] | None = None,
        small_step: Callable[[np.ndarray, np.ndarray], bool] | None = None,
        restarts: int = 0,
        on_restart: Callable[[np.ndarray], None] | None = None,
        dof: int = 0) -> LoopOutcome:
    """Run ``solver`` from ``y0`` step by step (optimistix semantics, Python loop).

    The solve ends when optimistix's own test says so, or (``small_step``) when a
    step no longer moves the parameters by more than their tolerance: an accepted
    step that small, or — after a rejected step — a next trial point that close
    (the trust region has shrunk below the tolerance, as MINPACK's ``xtol`` test).
    Renders are float32 and edges make the loss a fine staircase, so such a
    parameter-space test is the one that ends a converged fit reliably.

    With ``dof`` (residuals minus parameters) it also ends when the loss can no longer
    fall by a statistically meaningful amount: an accepted step that lowered it, or a
    trial step after a rejection that is predicted to lower it, by less than
    ``NOISE_FRACTION`` · s² (s² = 2·loss/dof). Near a quadratic minimum that is a step
    of ≈ 0.14 standard errors; it spares the rejections that a fine staircase of edge
    flips otherwise causes at the end of a fit of a noisy target.

    With several parameters a trust region can collapse because of one of them (an
    edge staircase in η) while another (a smooth kr) is still off; so when the trust
    region shrinks below the tolerance, the solver is started afresh from the point
    reached (``on_restart(y)`` is called first), at most ``restarts`` times, and only
    if a step was accepted since the last start.

    ``before_step(y, y_eval, loss)`` is called before each step with the last accepted
    point, the point the step will evaluate (and linearize) the residual at, and the
    loss at the accepted point (infinite before the first step).
    """
    import jax.numpy as jnp

    funcs = _functions()
    fn = _lsq_fn if is_least_squares(solver) else _min_fn
    t0 = time.perf_counter()
    y = jnp.asarray(y0, dtype=jnp.float64)
    state, terminate, result = funcs["init"](solver, fn, y, args)
    state = _reuse_static(solver, fn, state)
    history: list[float] = []
    steps = 0
    name = result_name(result)
    reason = ""
    done = bool(terminate)
    accepted = False  # since the last (re)start
    accepted_any = False  # the first step accepts its point whatever its loss
    while not done and name == "successful" and steps < max_steps:
        y_prev = np.asarray(y, dtype=np.float64)
        if before_step is not None:
            y_eval = getattr(state, "y_eval", y)
            before_step(y_prev, np.asarray(y_eval, dtype=np.float64),
                        history[-1] if history and accepted_any else math.inf)
        y, state, terminate, result, cost = funcs["step"](solver, fn, y, args, state)
        steps += 1
        name = result_name(result)
        previous = history[-1] if history else math.inf
        history.append(float(cost))
        accepted_any = True
        done = bool(terminate)
        floor = NOISE_FRACTION * 2.0 * float(cost) / dof if dof > 0 else 0.0
        if done:
            reason = "optimistix's tolerance test"
        elif name == "successful" and small_step is not None:
            y_now = np.asarray(y, dtype=np.float64)
            if np.any(y_now != y_prev):
                accepted = True
                if small_step(y_prev, y_now):
                    done, reason = True, "a step below the parameter tolerance"
                elif 0 <= previous - float(cost) < floor:
                    done, reason = True, "a decrease of the loss below the noise level"
            else:
                y_next = np.asarray(getattr(state, "y_eval", y), dtype=np.float64)
                if floor > 0 and hasattr(state, "f_info") and hasattr(state.f_info, "jac") \
                        and float(funcs["predicted"](state, y)) < floor:
                    done, reason = True, "a predicted decrease of the loss below the noise level"
                elif small_step(y_now, y_next):
                    done, reason = True, "the trust region shrank below the parameter tolerance"
                    if restarts > 0 and accepted:
                        restarts -= 1
                        accepted, done = False, False
                        if on_restart is not None:
                            on_restart(y_now)
                        state, terminate, result = funcs["init"](solver, fn, y, args)
                        state = _reuse_static(solver, fn, state)
        if on_step is not None:
            on_step(StepInfo(steps, float(cost), np.asarray(y), time.perf_counter() - t0))
    if name == "successful" and not done:
        name = "nonlinear_max_steps_reached"
    return LoopOutcome(np.asarray(y, dtype=np.float64), name, steps, history,
                       time.perf_counter() - t0, reason)


_statics: dict[Any, Any] = {}


def _reuse_static(solver: Any, fn: Any, state: Any) -> Any:
    """The initial state with the static part (jaxprs) of an earlier fit of this shape.

    A solver state holds traced jaxprs that compare by identity, so a fresh ``init``
    would make the jitted ``step`` compile again for every fit. As optimistix does
    inside one solve, rtfit keeps the first static part per solver and shape.
    """
    import equinox as eqx
    import jax

    dynamic, static = eqx.partition(state, eqx.is_array)
    shapes = tuple((x.shape, str(x.dtype)) for x in jax.tree_util.tree_leaves(dynamic))
    key = (id(solver), fn, jax.tree_util.tree_structure(dynamic), shapes)
    cached = _statics.get(key)
    if cached is None:
        _statics[key] = (solver, static)  # keep the solver alive: its id stays unique
        return state
    return eqx.combine(dynamic, cached[1])


def loss_at(y: np.ndarray, args: Any) -> float:
    """The loss ½Σψ² at ``y`` (one render)."""
    import jax.numpy as jnp

    value = _functions()["loss_at"](_lsq_fn, jnp.asarray(y, jnp.float64), args)
    return float(value)


def physical_jacobian(x: np.ndarray, args: Any) -> np.ndarray:
    """dψ/dx at the physical values ``x = (θ, [log gain])`` (one model linearization)."""
    import jax.numpy as jnp

    return np.asarray(_functions()["jacobian"](jnp.asarray(x, jnp.float64), args))
