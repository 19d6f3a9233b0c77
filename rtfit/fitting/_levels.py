"""Where a fit stands: its levels (the target box-downsampled k×, with the render model and the
residual that fit it), its :class:`Clock`, what its stages share (:class:`Fit`) and the state each
stage passes on (:class:`State`); the stages are :mod:`rtfit.fitting._run`'s."""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from rtfit import seeds
from rtfit.fitting import _solve, _valley
from rtfit.fitting._model import RenderModel, Tally
from rtfit.fitting._options import FitOptions
from rtfit.fitting._params import FitParameter
from rtfit.fitting._problem import FitProblem
from rtfit.fitting._residual import Residual
from rtfit.fitting._result import FitStatus, FitStep
from rtfit.fitting._steps import fd_steps
from rtfit.fitting._targets import downsampled


class Clock:
    """Wall time of a fit by phase, render time counted apart; its :attr:`tally` counts the
    renders of every model made for the fit (:func:`make_level`) and of their copies."""

    PHASES = ("imports", "setup", "compile", "renders", "solver", "statistics", "diagnostics")

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.split = dict.fromkeys(self.PHASES, 0.0)
        self.tally = Tally()

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        t, r = time.perf_counter(), self.tally.seconds
        try:
            yield
        finally:
            spent = self.tally.seconds - r
            self.split[name] += time.perf_counter() - t - spent
            self.split["renders"] += spent

    def total(self) -> dict[str, float]:
        return {**self.split, "total": time.perf_counter() - self.start}


@dataclass(frozen=True)
class Level:
    name: str
    model: RenderModel
    residual: Residual
    mask: np.ndarray
    image: np.ndarray  # the level's target (H, W, 3), float64
    quantisation: np.ndarray | None


def make_level(problem: FitProblem, name: str, k: int, spp: int, clock: Clock,
           delta: float, params: tuple[FitParameter, ...] | None = None,
           values: np.ndarray | None = None, patterns: int = 1) -> Level:
    params = problem.params if params is None else params
    values = problem.theta0 if values is None else values
    size = (problem.size[0] // k, problem.size[1] // k)
    image, mask, excluded, quant = downsampled(problem.target.image, problem.mask,
                                               problem.excluded, problem.quantisation, k)
    used = np.flatnonzero((np.repeat(mask[:, :, None], 3, axis=2) & ~excluded).reshape(-1))
    opts = problem.options
    model = RenderModel(problem.scene, params, size=size, spp=spp,
                        seed=seeds.run_base(opts.seed),
                        patterns=patterns if spp > 1 else 1, fresnel=opts.fresnel,
                        steps=fd_steps(problem.scene, params, values, size),
                        jacobian=opts.jacobian, ray_offset=opts.ray_offset,
                        prefilter=opts.prefilter and spp > 1, tally=clock.tally)
    residual = Residual(model, params, image.reshape(-1)[used], used, problem.free_gain,
                        opts.loss, delta, np.ones(len(params) + problem.free_gain))
    return Level(name, model, residual, mask, image, quant)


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
    """Where a fit stands between two stages; each stage returns a new one."""

    problem: FitProblem  # its FD steps as last chosen
    search: Level  # the level the search fits
    final: Level  # the level the final stage fits
    theta: np.ndarray  # the point
    log_gain: float
    outcome: _solve.Outcome | None = None  # the last solve's (None before the search)
    res: Residual | None = None  # the residual it solved
    history: tuple[float, ...] = ()  # the losses after accepted steps of every solve so far
    steps: int = 0  # the step counts of every solve so far
    accepted: int = 0
    scans: tuple[tuple[str, tuple[tuple[float, float], ...]], ...] = ()  # η's (value, loss)
    extra: tuple[np.ndarray, ...] = ()  # covariances (in v) the error bars gain beyond J's
    wide: RenderModel | None = None  # a noise-free fit's model with the usual FD steps
    valley: _valley.Valley | None = None  # the valley search's result
    moved: np.ndarray | None = None  # how far it moved the estimates
    valley_searched: bool = False  # whether it ran
    ambiguous: str | None = None  # why two ends in different basins both explain the image

    @property
    def failed(self) -> bool:
        return self.outcome is not None and self.outcome.status is FitStatus.NONFINITE

    def counted(self, other: State) -> State:
        """This state with ``other``'s losses and step counts (a later solve's)."""
        return dataclasses.replace(self, history=other.history, steps=other.steps,
                                   accepted=other.accepted)
