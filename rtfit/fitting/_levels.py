"""A fit's levels (the target at one size, its render model and residual) and its clock.

A *level* is the target box-downsampled k× with the render model and the residual that
fit it; :class:`Clock` splits a fit's wall time by phase, render time counted apart, and
counts the renders of every model it was given.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from rtfit.fitting._model import RenderModel, Tally
from rtfit.fitting._params import FitParameter
from rtfit.fitting._problem import FitProblem
from rtfit.fitting._residual import Residual, used_indices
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

    def renders(self) -> int:
        return self.tally.renders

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
    width, height = problem.size
    size = (width // k, height // k)
    image, mask, excluded, quant = downsampled(problem.target.image, problem.mask,
                                               problem.excluded, problem.quantisation, k)
    used = used_indices(mask, excluded)
    steps = fd_steps(problem.scene, params, values, size)
    opts = problem.options
    model = RenderModel(problem.scene, params, size=size, spp=spp, seed=opts.seed,
                        patterns=patterns if spp > 1 else 1, fresnel=opts.fresnel, steps=steps,
                        jacobian=opts.jacobian, ray_offset=opts.ray_offset,
                        tally=clock.tally)
    residual = Residual(model, params, image.reshape(-1)[used], used, problem.free_gain,
                        opts.loss, delta, np.ones(len(params) + problem.free_gain))
    return Level(name, model, residual, mask, image, quant)
