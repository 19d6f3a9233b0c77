"""Where a fit stands: what its stages share (:class:`Fit`) and the state each stage
passes on (:class:`State`); the stages are :mod:`rtfit.fitting._run`'s."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from rtfit.fitting import _solve, _valley
from rtfit.fitting._levels import Clock, Level
from rtfit.fitting._model import RenderModel
from rtfit.fitting._options import FitOptions
from rtfit.fitting._problem import FitProblem
from rtfit.fitting._residual import Residual
from rtfit.fitting._result import FitStatus, FitStep


@dataclass(frozen=True)
class Fit:
    """What every stage of one fit shares and none changes."""

    opts: FitOptions
    clock: Clock
    progress: Callable[[FitStep], None] | None
    solver: Any  # the search's
    polisher: Any  # the final stage's (Levenberg–Marquardt)
    solver_name: str
    delta: float  # the robust losses' scale


@dataclass(frozen=True)
class State:
    """Where a fit stands between two stages; each stage returns a new one.

    Attributes:
        problem: the problem (its FD steps as last chosen).
        search, final: the levels the search and the final stage fit.
        theta, log_gain: the point.
        outcome, res: the last solve's outcome and the residual it solved (None before
            the search).
        history, steps, accepted: the losses after accepted steps and the step counts of
            every solve so far.
        scans: each scanned η's ``(value, loss)`` points.
        extra: covariances (in v = y/scale) the error bars gain beyond the Jacobian's.
        wide: a noise-free fit's model with the usual FD steps (before its refinement).
        valley, moved, valley_searched: the valley search's result, how far it moved the
            estimates, and whether it ran.
        ambiguous: why two search ends in different basins both explain the image, or None.
    """

    problem: FitProblem
    search: Level
    final: Level
    theta: np.ndarray
    log_gain: float
    outcome: _solve.Outcome | None = None
    res: Residual | None = None
    history: tuple[float, ...] = ()
    steps: int = 0
    accepted: int = 0
    scans: tuple[tuple[str, tuple[tuple[float, float], ...]], ...] = ()
    extra: tuple[np.ndarray, ...] = ()
    wide: RenderModel | None = None
    valley: _valley.Valley | None = None
    moved: np.ndarray | None = None
    valley_searched: bool = False
    ambiguous: str | None = None

    @property
    def failed(self) -> bool:
        return self.outcome is not None and self.outcome.status is FitStatus.NONFINITE

    def counted(self, other: State) -> State:
        """This state with ``other``'s losses and step counts (a later solve's)."""
        return dataclasses.replace(self, history=other.history, steps=other.steps,
                                   accepted=other.accepted)
