"""The solvers of a fit: optimistix objects driven step by step, and honest termination.

Renders happen on the host; each optimistix step sees the residual r and Jacobian J at
its point ``y_eval`` in compact form: with the thin QR factorisation J = QR, the q+1
numbers ρ = (Qᵀr, ‖r − QQᵀr‖) and R make ``fn(y) = ρ + [R; 0](y − y_eval)`` a function
with the loss ½‖r‖², the gradient Jᵀr and the Gauss–Newton matrix JᵀJ of the full
residual at ``y_eval``. The jitted steps are therefore tiny, independent of the image
size and free of host callbacks; each is traced once, exported with ``jax.export`` and
kept on disk (:class:`_Steps`). A solver that uses a trial point's Jacobian only on
acceptance runs its step with the loss alone first, and renders the Jacobian only when
that step accepts.

Termination (:func:`solve`, :class:`Tolerances`): *converged* when, at the last accepted
point, the Gauss–Newton model predicts the rest of the way to its minimum below ``gtol``
and the last accepted step was below ``stol`` (or the start passed both tests). A trust
region that collapses before that, or a run of rejected steps, is a *stall*; a spent step
budget ``max_steps``; a non-finite residual at the start ``nonfinite``.
"""

from __future__ import annotations

import contextlib
import functools
import math
import pathlib
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from rtfit import _runtime, modes
from rtfit.errors import ParameterError

if TYPE_CHECKING:  # imported when used: the command line starts JAX's loading first
    from rtfit.fitting._result import FitStatus

# optimistix's own Cauchy test would need every residual to settle; its tolerances are
# kept tiny, and the statistical tests in `solve` end the solve instead
RTOL = 1e-10
ATOL = 1e-12
# Levenberg–Marquardt damping floor, relative to the mean diagonal of JᵀJ
DAMPING_FLOOR = 1e-2
ADAM_LEARNING_RATE = 0.02
# a run of this many rejected steps is a stall
MAX_REJECTIONS = 12
_OUTSIDE = 1e12  # the loss a step outside the allowed region is rejected with (relative)


@dataclass(frozen=True)
class Tolerances:
    """When a solve ends, in units of the standard error σ at the current point: the
    Gauss–Newton step still predicted below √gtol (the fit then takes that last step
    itself) and the last accepted step below √stol; a proposed step below ``xtol`` of
    every FD step is no move at all (the trust region has collapsed); after a collapse
    the point is a minimum when the model's lies within √ctol (on a sample pattern's fine
    staircase no smaller step lowers the loss); after a rejected step, a proposal that
    moves the image by at most √max(gtol, retry) standard errors is not tried, nor (retry
    > 0) a fresh start whose first proposal is no move from the first one rejected."""

    gtol: float = 0.25
    stol: float = 1.0
    xtol: float = 1e-4
    ctol: float = 9.0
    retry: float = 0.0


# -- solvers ------------------------------------------------------------------------------

#: the named solvers' (least_squares, lazy): see :class:`Solver`
_KINDS = {"lm": (True, True), "gauss-newton": (True, True), "dogleg": (True, True),
          "bfgs": (False, True), "adam": (False, False)}
_solvers: dict[str, Solver] = {}


@dataclass(frozen=True, eq=False)
class Solver:
    """A solver as the driver uses it: ``least_squares`` (an optimistix
    AbstractLeastSquaresSolver), ``lazy`` (AbstractGaussNewton or AbstractQuasiNewton: it uses
    a trial point's Jacobian only if its step accepts the point). A named solver's optimistix
    object is made only when its steps are traced: steps stored on disk run with JAX alone."""

    name: str
    least_squares: bool
    lazy: bool
    given: Any = None  # a solver object of the caller's

    @functools.cached_property
    def optimistix(self) -> Any:
        return self.given if self.given is not None else _new_solver(self.name)


def make_solver(solver: Any) -> tuple[Solver, str]:
    """A :class:`Solver` and its name, from a name (:data:`rtfit.modes.SOLVERS`) or a
    solver object (any ``optimistix.AbstractLeastSquaresSolver`` or
    ``AbstractMinimiser``; its tolerances are its own)."""
    solver = "lm" if solver is None else solver
    if not isinstance(solver, str):
        import optimistix as optx

        if not isinstance(solver, optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser):
            raise ParameterError(f"solver must be one of {', '.join(modes.SOLVERS)} or an "
                                 f"optimistix least-squares solver or minimiser, not {solver!r}")
        lazy = isinstance(solver, optx.AbstractGaussNewton | optx.AbstractQuasiNewton)
        return Solver(type(solver).__name__, isinstance(
            solver, optx.AbstractLeastSquaresSolver), lazy, solver), type(solver).__name__
    name = modes.check("solver", solver, modes.SOLVERS, ParameterError)
    if name not in _solvers:  # one object per name: its jitted steps are reused
        _solvers[name] = Solver(name, *_KINDS[name])
    return _solvers[name], name


def _new_solver(name: str) -> Any:
    """The optimistix object of a named solver (Levenberg–Marquardt last)."""
    import jax.numpy as jnp
    import lineax as lx
    import optimistix as optx

    if name in ("gauss-newton", "dogleg"):
        kind = optx.GaussNewton if name == "gauss-newton" else optx.Dogleg
        return kind(RTOL, ATOL, norm=optx.rms_norm, linear_solver=lx.SVD())
    if name == "bfgs":
        return optx.BFGS(RTOL, ATOL, norm=optx.rms_norm)
    if name == "adam":
        import optax

        return optx.OptaxMinimiser(optax.adam(ADAM_LEARNING_RATE), RTOL, ATOL, norm=optx.rms_norm)

    class _FlooredTrustRegion(optx.ClassicalTrustRegion):
        """optimistix's trust region, with the LM damping kept above a floor."""

        def step(self, first_step, y, y_eval, f_info, f_eval_info, state):  # noqa: ANN001, ANN201
            step_size, accept, result, new_state = super().step(
                first_step, y, y_eval, f_info, f_eval_info, state)
            jac = jnp.where(accept, f_eval_info.jac.as_matrix(), f_info.jac.as_matrix())
            scale = jnp.mean(jnp.sum(jac * jac, axis=0))
            ceiling = jnp.where(scale > 0, 1.0 / (DAMPING_FLOOR * scale), jnp.inf)
            step_size = jnp.minimum(step_size, ceiling)
            return step_size, accept, result, type(new_state)(step_size=step_size)

    class LevenbergMarquardt(optx.AbstractGaussNewton):
        """Levenberg–Marquardt: optimistix's ``DampedNewtonDescent`` and
        ``ClassicalTrustRegion``, with the damping λ kept ≥ ``DAMPING_FLOOR`` · mean
        diag(JᵀJ) (without the floor a run of accepted steps shrinks λ so far that the
        rejections near a staircase minimum take many steps to have any effect)."""

        rtol: float
        atol: float
        norm: Callable[[Any], Any]
        descent: optx.DampedNewtonDescent
        search: _FlooredTrustRegion
        verbose: Callable[..., None]

        def __init__(self, rtol: float, atol: float):
            self.rtol = rtol
            self.atol = atol
            self.norm = optx.rms_norm
            self.descent = optx.DampedNewtonDescent(linear_solver=lx.Normal(lx.Cholesky()))
            self.search = _FlooredTrustRegion()
            self.verbose = lambda **kwargs: None  # rtfit reports progress itself

    return LevenbergMarquardt(RTOL, ATOL)


# -- the compact problem on the JAX side ----------------------------------------------------


@dataclass(frozen=True, eq=False)
class Linearization:
    """The residual at a point in the compact form the jitted steps take (the module
    docstring): ½‖rho‖² = ``loss``, bigᵀrho = the gradient, bigᵀbig = JᵀJ; ``n`` residuals
    (σ² = 2·loss/(n − q)); ``residual`` and ``jacobian``: r and J themselves, or None."""

    loss: float
    rho: np.ndarray
    big: np.ndarray
    n: int
    residual: np.ndarray | None = None
    jacobian: np.ndarray | None = None

    @property
    def finite(self) -> bool:
        return bool(math.isfinite(self.loss) and np.all(np.isfinite(self.rho))
                    and np.all(np.isfinite(self.big)))

    @functools.cached_property
    def _total(self) -> float:  # asked at every step of a solve
        return 2.0 * self.loss if self.residual is None else float(self.residual @ self.residual)

    def sigma2(self, floor: float = 0.0) -> float:
        """The residual variance per value (of the mean residual where known: a debiased
        loss says how well the model's expectation fits, not how noisy the data are)."""
        return max(self._total / max(self.n - self.big.shape[1], 1), floor)

    def decrement2(self) -> float:
        """Twice the decrease the Gauss–Newton model still predicts (ρ's head, squared)."""
        return float(self.rho[:-1] @ self.rho[:-1])

    def gauss_newton_step(self) -> np.ndarray:
        """The step to the minimum of the linear model, −J⁺r (``residual`` and
        ``jacobian`` known)."""
        return np.linalg.lstsq(self.jacobian, -self.residual, rcond=None)[0]

    def move2(self, step: np.ndarray) -> float:
        """‖J·step‖²."""
        m = self.big @ step
        return float(m @ m)


def compress(r: np.ndarray, jac: np.ndarray, gradient: np.ndarray | None = None,
             loss: float | None = None) -> Linearization:
    """The :class:`Linearization` of residual r with Jacobian J; ``gradient`` and ``loss``
    replace Jᵀr and ½‖r‖² (a debiased estimate of them, say)."""
    n, q = jac.shape
    if n >= q:
        _, rm = np.linalg.qr(jac)
    else:  # fewer residuals than parameters
        rm = np.vstack([jac, np.zeros((q - n, q))])
    grad = jac.T @ r if gradient is None else gradient
    value = 0.5 * float(r @ r) if loss is None else loss
    try:
        head = np.linalg.solve(rm.T, grad)
    except np.linalg.LinAlgError:  # a zero column: least squares on the rest
        head = np.linalg.lstsq(rm.T, grad, rcond=None)[0]
    rest = math.sqrt(max(2.0 * value - float(head @ head), 0.0))
    return Linearization(value, np.concatenate([head, [rest]]), np.vstack([rm, np.zeros((1, q))]),
                         n, r, jac)


def _stub(loss: float, q: int) -> tuple[np.ndarray, np.ndarray]:
    """(ρ, big) of a loss without its Jacobian (a trial point's, to accept or reject it)."""
    rho = np.zeros(q + 1)
    rho[-1] = math.sqrt(max(2.0 * loss, 0.0))  # a debiased loss may dip below zero
    return rho, np.zeros((q + 1, q))


def _lsq_fn(y: Any, args: Any) -> tuple[Any, None]:
    rho, big, y_eval = args
    return rho + big @ (y - y_eval), None


def _min_fn(y: Any, args: Any) -> tuple[Any, None]:
    import jax.numpy as jnp

    out, _ = _lsq_fn(y, args)
    return 0.5 * jnp.sum(out * out), None


@dataclass(frozen=True, eq=False)
class _State:
    """A solver's state as the driver keeps it: the arrays of optimistix's state, with the
    two things the driver reads from it (the point the next step evaluates, and for
    Gauss–Newton-type and quasi-Newton solvers the count of accepted steps)."""

    y_eval: np.ndarray
    num_accepted_steps: int
    leaves: tuple[Any, ...]


class _Steps:
    """One solver's ``init`` and ``step`` for q unknowns, jitted functions of arrays alone
    (optimistix states hold traced jaxprs, compared by identity: :func:`_compiled`)."""

    def __init__(self, init: Callable[..., Any], step: Callable[..., Any]):
        import jax

        self._init = jax.jit(init)
        self._step = jax.jit(step)

    def init(self, y: np.ndarray, args: tuple[np.ndarray, ...]) -> _State:
        return _state(*self._init(y, *args))

    def step(self, y: np.ndarray, args: tuple[np.ndarray, ...], state: _State
             ) -> tuple[np.ndarray, _State]:
        new_y, *rest = self._step(y, *args, *state.leaves)
        return np.asarray(new_y, dtype=np.float64), _state(*rest)


def _state(y_eval: Any, accepted: Any, *leaves: Any) -> _State:
    return _State(np.asarray(y_eval, dtype=np.float64), int(accepted), leaves)


_steps: dict[Any, tuple[Any, _Steps]] = {}


def _example(q: int) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    y = np.zeros(q)
    return y, (np.ones(q + 1), np.eye(q + 1, q), y)


def _trace(solver: Any, fn: Any, q: int) -> tuple[Any, Any]:
    """``init`` and ``step`` of ``solver`` on flat arrays, exported."""
    import equinox as eqx
    import jax
    from jax import export

    def extract(y: Any, state: Any) -> tuple[Any, ...]:
        dynamic, _ = eqx.partition(state, eqx.is_array)
        return (getattr(state, "y_eval", y),
                getattr(state, "num_accepted_steps", jax.numpy.zeros((), "int32")),
                *jax.tree_util.tree_leaves(dynamic))

    def init(y: Any, *args: Any) -> tuple[Any, ...]:
        f_struct, aux_struct = eqx.filter_eval_shape(fn, y, args)
        return extract(y, solver.init(fn, y, args, {}, f_struct, aux_struct, frozenset()))

    y, args = _example(q)
    state = eqx.filter_jit(lambda y, args: solver.init(
        fn, y, args, {}, *eqx.filter_eval_shape(fn, y, args), frozenset()))(y, args)
    dynamic, static = eqx.partition(state, eqx.is_array)
    treedef = jax.tree_util.tree_structure(dynamic)

    def step(y: Any, *flat: Any) -> tuple[Any, ...]:
        args, leaves = flat[:3], flat[3:]
        state = eqx.combine(jax.tree_util.tree_unflatten(treedef, leaves), static)
        new_y, new_state, _aux = solver.step(fn, y, args, {}, state, frozenset())
        return (new_y, *extract(new_y, new_state))

    leaves = jax.tree_util.tree_leaves(dynamic)
    return (export.export(jax.jit(init))(y, *args), export.export(jax.jit(step))(y, *args, *leaves))


def _stored(name: str, fn: Any, q: int) -> pathlib.Path | None:
    """Where the exported steps of the named solver are kept (None: no cache)."""
    import hashlib
    import importlib.metadata as md

    root = _runtime.cache_directory()
    if root is None:
        return None
    parts = [pathlib.Path(__file__).read_bytes()]
    for dist in ("jax", "jaxlib", "optimistix", "equinox", "lineax", "optax"):
        try:
            parts.append(md.version(dist).encode())
        except md.PackageNotFoundError:
            parts.append(b"-")
    digest = hashlib.sha256(b"\0".join(parts)).hexdigest()[:16]
    return root.parent / "steps" / f"{name}-{fn.__name__}-q{q}-{digest}.stablehlo"


def _compiled(solver: Solver, fn: Any, q: int) -> _Steps:
    """The steps of ``solver`` for q unknowns: this process's, the stored ones (StableHLO
    that XLA compiles, :meth:`jax.export.Exported.serialize`: nothing unpickled; a named
    solver's, beside JAX's compilation cache), or traced once per solver and q."""
    _runtime.wait_for_jax()
    from jax import export

    key = (id(solver), fn, q)
    if (hit := _steps.get(key)) is not None:
        return hit[1]
    path = None if solver.given is not None else _stored(solver.name, fn, q)
    exported = None
    # the file: the serialized ``init`` after its length (8 bytes, little-endian), then ``step``
    if path is not None and path.is_file():
        try:
            data = path.read_bytes()
            size = int.from_bytes(data[:8], "little")
            if len(data) <= 8 + size:
                raise ValueError("truncated steps file")
            exported = (export.deserialize(bytearray(data[8:8 + size])),
                        export.deserialize(bytearray(data[8 + size:])))
        except Exception:  # noqa: BLE001 (stale or damaged: trace again)
            exported = None
    if exported is None:
        exported = _trace(solver.optimistix, fn, q)
        if path is not None:
            try:
                # no VJP is stored (vjp_order 0): the steps are never differentiated
                init, step = (bytes(export.Exported.serialize(e)) for e in exported)
                from rtfit import _atomic

                path.parent.mkdir(parents=True, exist_ok=True)
                with _atomic.replacing(path) as tmp:
                    tmp.write_bytes(len(init).to_bytes(8, "little") + init + step)
            except (OSError, ImportError):
                pass  # no cache (or no flatbuffers to write it): trace again next time
    steps = _Steps(exported[0].call, exported[1].call)
    _steps[key] = (solver, steps)  # keeps the solver alive, so its id stays unique
    return steps


_warm: set[tuple[int, int]] = set()
_warm_lock = threading.Lock()


def warm_up(solver: Solver, q: int) -> None:
    """Load or trace, and compile, ``solver``'s steps for q unknowns (once)."""
    with _warm_lock:
        if (id(solver), q) not in _warm:
            steps = _compiled(solver, _lsq_fn if solver.least_squares else _min_fn, q)
            y, args = _example(q)
            steps.step(y, args, steps.init(y, args))
            _warm.add((id(solver), q))


def warm_up_later(solvers: tuple[Solver, ...], q: int) -> None:
    """:func:`warm_up` of each solver in a background thread; a later ``warm_up`` of the
    same waits for it."""
    def run() -> None:
        with contextlib.suppress(Exception):  # the caller's own warm_up meets it again, raising
            for solver in solvers:
                warm_up(solver, q)

    threading.Thread(target=run, name="rtfit-steps").start()


# -- the driver -----------------------------------------------------------------------------


@dataclass
class Step:
    """What the driver reports after each solver step."""

    step: int
    loss: float
    y: np.ndarray
    accepted: bool


@dataclass
class Outcome:
    """How a solve ended: the last accepted point ``y`` and its :class:`Linearization`
    ``at``, the status (``CONVERGED``, ``STALLED``, ``MAX_STEPS`` or ``NONFINITE``) and its
    ``reason``, the steps taken and accepted, the loss at the start and after each step
    (``history``), and the predicted remaining step in standard errors (``decrement``)."""

    y: np.ndarray
    status: FitStatus
    reason: str
    steps: int
    accepted: int
    history: list[float] = field(default_factory=list)
    at: Linearization | None = None
    decrement: float = math.nan


def solve(problem: Any, y0: np.ndarray, solver: Solver, *, max_steps: int,
          tolerances: Tolerances = Tolerances(), restarts: int = 0, floor: float = 0.0,
          limit: Callable[[np.ndarray, np.ndarray], bool] | None = None,
          on_step: Callable[[Step], None] | None = None) -> Outcome:
    """Minimise the loss of ``problem`` (a :class:`rtfit.fitting._residual.Residual`) from
    ``y0`` with ``solver`` (the module docstring).

    Args:
        restarts: fresh starts of the solver allowed after a trust-region collapse that
            followed accepted steps (with several parameters, one on a fine staircase
            must not freeze the others; see :class:`Tolerances`, ``retry``).
        floor: the smallest residual variance σ² the tests use (rounding).
        limit: ``limit(y, y_eval)`` is False for a proposal the solve must not make (the
            solve then ends as ``stalled``).
        on_step: called after each step.
    """
    from rtfit.fitting._result import FitStatus

    q, lazy, y = len(y0), solver.lazy, np.asarray(y0, dtype=np.float64)
    here = problem.linearize(y)
    # after the first renders: JAX may still load
    compiled = _compiled(solver, _lsq_fn if solver.least_squares else _min_fn, q)
    history = [here.loss]
    if not here.finite:
        return Outcome(y, FitStatus.NONFINITE, "the residuals are not finite at the start",
                       0, 0, history, here)
    failed = Linearization(1e300, *_stub(1e300, q), here.n)
    known: dict[bytes, tuple[float, Linearization | None]] = {y.tobytes(): (here.loss, here)}

    def at(point: np.ndarray, with_jacobian: bool) -> tuple[float, Linearization | None]:
        key = point.tobytes()
        loss, lin = known.get(key, (None, None))
        if loss is None or (with_jacobian and lin is None):
            if with_jacobian:  # a failed trial point is a rejected one
                lin = problem.linearize(point)
                loss, lin = (lin.loss, lin) if lin.finite else (failed.loss, failed)
            elif not math.isfinite(loss := problem.evaluate(point)):
                loss, lin = failed.loss, failed
            if len(known) > 8:
                known.pop(next(iter(known)))
            known[key] = (loss, lin)
        return loss, lin

    def start(y: np.ndarray) -> _State:
        return compiled.init(y, (here.rho, here.big, y))

    def tests(step: np.ndarray | None) -> tuple[bool, bool, float]:
        s2, d2 = here.sigma2(floor), here.decrement2()
        g = d2 <= tolerances.gtol * s2
        return g, (g if step is None else here.move2(step) <= tolerances.stol * s2), \
            math.sqrt(d2 / s2)

    state = start(y)
    steps = accepted = accepted_since_start = rejections = 0
    start_ok, _, dec = tests(None)
    last_step: np.ndarray | None = None
    first_rejected = y  # the first proposal rejected since the last move or restart
    while True:
        if steps >= max_steps:
            status, reason = FitStatus.MAX_STEPS, f"the step budget ({max_steps}) ran out"
            break
        y_eval = state.y_eval
        outside = limit is not None and not limit(y, y_eval)
        if outside and rejections + 1 >= MAX_REJECTIONS:
            status = FitStatus.STALLED
            reason = "the next step would leave the region where the Jacobian holds"
            break
        # a step beyond the region where the Jacobian holds is rejected unrendered: the
        # trust region shrinks until the step lies inside it
        loss_e, lin_e = ((_OUTSIDE * (1.0 + abs(here.loss)), None) if outside
                         else at(y_eval, with_jacobian=not lazy))
        new_y = new_state = None
        if lin_e is None:  # decide on the loss alone; render the Jacobian only if accepted
            rho, big = _stub(loss_e, q)
            new_y, new_state = compiled.step(y, (rho, big, y_eval), state)
            if new_state.num_accepted_steps > state.num_accepted_steps and not outside:
                new_y = new_state = None
                loss_e, lin_e = at(y_eval, with_jacobian=True)
        if new_state is None:
            new_y, new_state = compiled.step(y, (lin_e.rho, lin_e.big, y_eval), state)
        steps += 1
        moved = not np.array_equal(new_y, y)
        if moved:
            here, last_step, y = at(new_y, with_jacobian=True)[1], new_y - y, new_y
            accepted, accepted_since_start, rejections = accepted + 1, accepted_since_start + 1, 0
        else:
            rejections += 1
            first_rejected = y_eval if rejections == 1 else first_rejected
        state = new_state
        history.append(here.loss)
        if on_step is not None:
            on_step(Step(steps, here.loss, y.copy(), moved))
        g_ok, s_ok, dec = tests(last_step)
        if g_ok and s_ok and (accepted > 0 or start_ok):
            status = FitStatus.CONVERGED
            reason = (f"the predicted remaining step is below {math.sqrt(tolerances.gtol):.2g} "
                      f"standard errors")
            break
        proposal = state.y_eval
        collapsed = rejections >= MAX_REJECTIONS
        if not moved and not collapsed:
            collapsed = problem.below(y, proposal, tolerances.xtol) or \
                here.move2(proposal - y) <= max(tolerances.gtol, tolerances.retry) * \
                here.sigma2(floor)
        if collapsed:
            # a fresh start (its first step evaluates y itself) whose first proposal is no
            # move from the first one rejected would repeat the rejections that just ended
            if restarts > 0 and accepted_since_start > 0 and not (
                    tolerances.retry > 0 and problem.below(first_rejected, compiled.step(
                        y, (here.rho, here.big, y), start(y))[1].y_eval,
                        tolerances.xtol)):
                restarts -= 1
                accepted_since_start = rejections = 0
                state = start(y)
                continue
            # a minimum on a staircase: reached by an accepted step and within √ctol of the
            # model's minimum, or passing the gradient test
            if (accepted > 0 and dec * dec <= tolerances.ctol) or g_ok:
                status = FitStatus.CONVERGED
                reason = (f"no smaller step lowers the loss, {dec:.2g} standard errors from "
                          f"the minimum of the solver's model")
            else:
                status = FitStatus.STALLED
                reason = (f"the solver stalled {dec:.3g} standard errors from the minimum "
                          f"its own model predicts: the trust region closed after "
                          f"{accepted} accepted step(s)")
            break
    return Outcome(y, status, reason, steps, accepted, history, here, dec)
