"""The host-side forward model a fit evaluates: fitted values → render, and its Jacobian.

:class:`ForwardModel` wraps a Dr.Jit computation ``theta (n_params,) -> outputs
(n_outputs,)`` for the solvers: it counts evaluations, returns fresh float64 arrays of
the declared shape, and never raises — a model that fails returns NaN (the solver then
reports a non-finite result) and the exception is kept in :attr:`ForwardModel.error`.
:func:`enable_x64` switches JAX's 64-bit mode on for the process, in which the fit's
optimistix steps run.
"""

from __future__ import annotations

import abc
import threading
from typing import Any

import numpy as np

__all__ = ["ForwardModel", "enable_x64"]


class ForwardModel(abc.ABC):
    """A host-side model ``theta (n_params,) -> outputs (n_outputs,)`` with its Jacobian.

    Subclasses implement :meth:`_evaluate` and :meth:`_linearize`; the public
    methods add bookkeeping, float64 conversion, shape checks and the never-raise rule.
    :class:`rtfit.fitting.RenderModel` is one.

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
        # a model that sets scene parameters and renders must see one call at a time
        self._call_lock = threading.RLock()

    # -- to implement --------------------------------------------------------------------

    @abc.abstractmethod
    def _evaluate(self, theta: np.ndarray) -> np.ndarray:
        """The outputs at ``theta`` (any float array of n_outputs values)."""

    @abc.abstractmethod
    def _linearize(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The outputs and the Jacobian (n_outputs, n_params) at ``theta``."""

    # -- called by the fit ---------------------------------------------------------------

    def evaluate(self, theta: Any) -> np.ndarray:
        """Outputs at ``theta`` as float64 (n_outputs,); NaN if the model fails."""
        theta = np.asarray(theta, dtype=np.float64).reshape(self.n_params)
        with self._call_lock:
            self.evaluations += 1
            try:
                # always a fresh array: the caller may keep it
                out = np.array(self._evaluate(theta), dtype=np.float64, copy=True)
                out = out.reshape(self.n_outputs)
            except Exception as exc:  # noqa: BLE001  (a model must not raise)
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
    """Switch on JAX's 64-bit mode for this process (a thread-local ``jax.enable_x64``
    context would not reach every thread the fit's steps run on)."""
    import jax

    if not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
