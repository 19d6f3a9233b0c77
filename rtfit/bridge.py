"""The JAX ↔ Dr.Jit bridge: a Dr.Jit forward model as a differentiable JAX function.

``dr.wrap`` cannot call Dr.Jit from inside a traced JAX function, so the bridge
is a :func:`jax.custom_jvp` around a :func:`jax.pure_callback`:

* the primal calls :meth:`ForwardModel.evaluate` (one render) on the host;
* the JVP rule calls :meth:`ForwardModel.linearize`, which returns the outputs and
  the whole Jacobian J (n_outputs × n_params) computed on the Dr.Jit side, and
  returns ``J @ tangent`` as an ordinary JAX op. JAX can therefore linearize and
  transpose it, which is what every optimistix least-squares solver (``jax.linearize``),
  BFGS (``jax.linear_transpose``) and optax (``jax.value_and_grad``) need.

The JAX side works in float64 (:func:`enable_x64` switches JAX's 64-bit mode on for
the process: a thread-local ``jax.enable_x64`` context does not reach the threads
that run host callbacks). Callbacks return exactly the declared dtype and shape and
never raise: a model that fails returns NaN (optimistix then reports a non-finite
result) and the exception is kept in :attr:`ForwardModel.error`.

One function object is built per (n_outputs, n_params) shape and the model is
looked up through an integer key passed as an argument, so solvers jitted over the
bridge are compiled once per problem shape, not once per fit.

Example::

    model = MyModel()                         # a ForwardModel
    with bridged(model) as f:                 # f(theta) -> jax.Array (n_outputs,)
        r = lambda theta, args: f(theta) - target
        sol = optx.least_squares(r, optx.LevenbergMarquardt(1e-6, 1e-8), theta0)
"""

from __future__ import annotations

import abc
import contextlib
import functools
import itertools
import threading
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

__all__ = ["ForwardModel", "bridged", "enable_x64", "jax_function"]


class ForwardModel(abc.ABC):
    """A host-side model ``theta (n_params,) -> outputs (n_outputs,)`` with its Jacobian.

    Subclasses implement :meth:`_evaluate` and :meth:`_linearize`; the public
    methods add bookkeeping, float64 conversion, shape checks and the never-raise rule.
    :class:`rtfit.fitting.RenderModel` is one: ``bridged(model)`` makes a fit's render a
    differentiable JAX function.

    Attributes:
        n_params: number of inputs.
        n_outputs: number of outputs.
        evaluations: how many times :meth:`evaluate` ran.
        linearizations: how many times :meth:`linearize` ran.
        error: the first exception a model method raised (then NaN was returned), or None.
    """

    def __init__(self, n_params: int, n_outputs: int):
        self.n_params = int(n_params)
        self.n_outputs = int(n_outputs)
        self.evaluations = 0
        self.linearizations = 0
        self.error: BaseException | None = None
        # XLA may run independent callbacks of one jitted call on several threads at once;
        # a model that sets scene parameters and renders must see one call at a time
        self._call_lock = threading.RLock()

    # -- to implement --------------------------------------------------------------------

    @abc.abstractmethod
    def _evaluate(self, theta: np.ndarray) -> np.ndarray:
        """The outputs at ``theta`` (any float array of n_outputs values)."""

    @abc.abstractmethod
    def _linearize(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The outputs and the Jacobian (n_outputs, n_params) at ``theta``."""

    # -- called by the bridge ------------------------------------------------------------

    def evaluate(self, theta: Any) -> np.ndarray:
        """Outputs at ``theta`` as float64 (n_outputs,); NaN if the model fails."""
        theta = np.asarray(theta, dtype=np.float64).reshape(self.n_params)
        with self._call_lock:
            self.evaluations += 1
            try:
                # always a fresh array: XLA may keep (and reuse) a buffer a callback returns
                out = np.array(self._evaluate(theta), dtype=np.float64, copy=True)
                out = out.reshape(self.n_outputs)
            except Exception as exc:  # noqa: BLE001  (a callback must not raise)
                self._record(exc)
                out = np.full(self.n_outputs, np.nan)
        return out

    def linearize(self, theta: Any) -> tuple[np.ndarray, np.ndarray]:
        """Outputs (n_outputs,) and Jacobian (n_outputs, n_params) at ``theta``, float64."""
        theta = np.asarray(theta, dtype=np.float64).reshape(self.n_params)
        with self._call_lock:
            self.linearizations += 1
            try:
                out, jac = self._linearize(theta)
                out = np.array(out, dtype=np.float64, copy=True).reshape(self.n_outputs)
                jac = np.array(jac, dtype=np.float64, copy=True).reshape(self.n_outputs,
                                                                         self.n_params)
            except Exception as exc:  # noqa: BLE001
                self._record(exc)
                out = np.full(self.n_outputs, np.nan)
                jac = np.full((self.n_outputs, self.n_params), np.nan)
        return out, jac

    def _record(self, exc: BaseException) -> None:
        if self.error is None:
            self.error = exc


def enable_x64() -> None:
    """Switch on JAX's 64-bit mode for this process (needed by the bridge's callbacks)."""
    import jax

    if not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)


# -- the model registry: integer key -> model ------------------------------------------------

_models: dict[int, ForwardModel] = {}
_keys = itertools.count(1)
_lock = threading.Lock()


def _lookup(key: Any) -> ForwardModel | None:
    with _lock:
        return _models.get(int(np.asarray(key)))


def _evaluate_cb(n_outputs: int, theta: Any, key: Any) -> np.ndarray:
    model = _lookup(key)
    if model is None:  # a function called outside its `bridged` block
        return np.full(n_outputs, np.nan)
    return model.evaluate(theta)


def _linearize_cb(n_outputs: int, n_params: int, theta: Any,
                  key: Any) -> tuple[np.ndarray, np.ndarray]:
    model = _lookup(key)
    if model is None:
        return np.full(n_outputs, np.nan), np.full((n_outputs, n_params), np.nan)
    return model.linearize(theta)


@functools.cache
def jax_function(n_params: int, n_outputs: int) -> Callable[[Any, Any], Any]:
    """The bridged JAX function ``f(theta, key) -> outputs`` for one problem shape.

    ``key`` is the integer that :func:`bridged` hands out for a registered model.
    The same function object is returned for the same shape, so code jitted over it
    is compiled once per shape.
    """
    import jax
    import jax.numpy as jnp

    enable_x64()
    out_struct = jax.ShapeDtypeStruct((n_outputs,), jnp.float64)
    jac_struct = jax.ShapeDtypeStruct((n_outputs, n_params), jnp.float64)

    @jax.custom_jvp
    def f(theta: Any, key: Any) -> Any:
        return jax.pure_callback(
            functools.partial(_evaluate_cb, n_outputs), out_struct,
            jnp.asarray(theta, jnp.float64), key, vmap_method="sequential")

    @f.defjvp
    def f_jvp(primals: Any, tangents: Any) -> Any:
        theta, key = primals
        t_theta, _ = tangents
        out, jac = jax.pure_callback(
            functools.partial(_linearize_cb, n_outputs, n_params), (out_struct, jac_struct),
            jnp.asarray(theta, jnp.float64), key, vmap_method="sequential")
        return out, jac @ jnp.asarray(t_theta, jnp.float64)

    return f


@contextlib.contextmanager
def bridged(model: ForwardModel) -> Iterator[Callable[[Any], Any]]:
    """Register ``model`` and yield a JAX function ``theta -> outputs`` for it.

    The yielded function is a :class:`jax.tree_util.Partial` (a pytree whose array
    leaf is the model's key), so it can be passed into jitted code as data: code
    jitted over it is not recompiled for another model of the same shape. The model is
    unregistered when the block ends; a function called after that returns NaN.
    """
    import jax.numpy as jnp
    from jax.tree_util import Partial

    with _lock:
        key = next(_keys)
        _models[key] = model
    f = jax_function(model.n_params, model.n_outputs)
    key_array = jnp.asarray(key, dtype=jnp.int64)
    try:
        yield Partial(_call, f, key_array)
    finally:
        with _lock:
            _models.pop(key, None)


def _call(f: Callable[[Any, Any], Any], key: Any, theta: Any) -> Any:
    return f(theta, key)

