"""The residual of a fit: solver coordinates y → robust, masked residuals and their Jacobian.

The unknowns are v = (u, [log gain]): u the unconstrained fitted parameters
(:mod:`rtfit.fitting._params`), then the log of the exposure gain when it is free. The
solver sees y = D ⊙ v, a fixed diagonal D giving every Jacobian column the same norm at
the start (so Levenberg–Marquardt's damping λI treats the parameters alike). The residual
on the used values (mask, not saturated) is ψ(g · render(θ) − target), ψ the robust loss;
its Jacobian is the chain rule through ψ, the gain and the reparameterisation, in float64.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from rtfit.fitting._model import RenderModel
from rtfit.fitting._params import FitParameter, derivative, to_physical, to_unconstrained
from rtfit.fitting._solve import Linearization, compress

# column norms of the Jacobian in y at the start
PRECONDITION = 10.0


def psi(r: np.ndarray, loss: str, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """ψ(r), with ½Σψ(r)² = Σρ(r) the loss, and dψ/dr (ψ keeps r's sign, smooth at 0): l2
    ρ = r²/2; huber ρ = r²/2 for |r| ≤ δ, δ|r| − δ²/2 beyond; cauchy ρ = δ²/2 · log(1 + (r/δ)²)."""
    r = np.asarray(r, dtype=np.float64)
    if loss == "l2":
        return r, np.ones_like(r)
    a = np.abs(r)
    if loss == "huber":
        big = a > delta
        root = np.sqrt(np.where(big, 2 * delta * a - delta * delta, 1.0))
        return (np.where(big, np.sign(r) * root, r), np.where(big, delta / root, 1.0))
    x2 = (r / delta) ** 2
    small = x2 < 1e-8
    log = np.log1p(np.where(small, 1.0, x2))
    root = np.sqrt(log)
    value = np.where(small, r * (1 - x2 / 4), np.sign(r) * delta * root)
    slope = np.where(small, 1 - 0.75 * x2, (a / delta) / (root * (1 + x2)))
    return value, slope


def loss_value(r: np.ndarray, loss: str, delta: float) -> float:
    """½Σψ(r)² of raw residuals r."""
    value, _ = psi(r, loss, delta)
    return 0.5 * float(value @ value)


@dataclass(frozen=True, eq=False)
class Residual:
    """The residual of one level of a fit (the module docstring): ``target`` holds the used
    values (flat, float64), ``used`` their indices in the flat (H·W·3) image, ``scale``
    the preconditioning D of y = D ⊙ v; with ``free_gain`` a log gain follows the
    parameters in v."""

    model: RenderModel
    params: tuple[FitParameter, ...]
    target: np.ndarray
    used: np.ndarray
    free_gain: bool
    loss: str
    delta: float
    scale: np.ndarray

    @property
    def p(self) -> int:
        return len(self.params)

    @property
    def q(self) -> int:
        return self.p + (1 if self.free_gain else 0)

    @property
    def n(self) -> int:
        return int(self.used.size)

    def split(self, y: np.ndarray) -> tuple[np.ndarray, float]:
        """Physical θ and the log gain at y."""
        v = np.asarray(y, dtype=np.float64) / self.scale
        return to_physical(v[:self.p], self.params), (float(v[self.p]) if self.free_gain else 0.0)

    def y_of(self, theta: np.ndarray, log_gain: float = 0.0) -> np.ndarray:
        u = to_unconstrained(theta, self.params)
        return (np.concatenate([u, [log_gain]]) if self.free_gain else u) * self.scale

    def preconditioned(self, theta: np.ndarray, log_gain: float) -> Residual:
        """This residual with D set so that every column of ∂r/∂y has norm PRECONDITION at
        (θ, log gain) (1 where a column is zero or not finite)."""
        unit = dataclasses.replace(self, scale=np.ones(self.q))
        jac = unit.linearize(unit.y_of(theta, log_gain)).jacobian
        norms = np.linalg.norm(jac, axis=0) / PRECONDITION
        return dataclasses.replace(self, scale=np.where(np.isfinite(norms) & (norms > 0),
                                                        norms, 1.0))

    def raw(self, image: np.ndarray, log_gain: float) -> np.ndarray:
        """g · render − target on the used values."""
        return math.exp(log_gain) * image[self.used] - self.target

    def _patterns(self, y: np.ndarray, jacobians: bool
                  ) -> tuple[list[np.ndarray], list[np.ndarray]] | None:
        """ψ and (with ``jacobians``) ∂ψ/∂y for each of the model's patterns."""
        theta, log_gain = self.split(y)
        try:
            images = self.model.pattern_images(theta)
            jacs = self.model.pattern_jacobians(theta) if jacobians else []
        except Exception as exc:  # noqa: BLE001 (a failed render is a non-finite point)
            self.model._record(exc)
            return None
        gain = math.exp(log_gain)
        values, cols = [], []
        chain = derivative((np.asarray(y, dtype=np.float64) / self.scale)[:self.p], self.params)
        for k, image in enumerate(images):
            value, slope = psi(self.raw(image, log_gain), self.loss, self.delta)
            values.append(value)
            if jacobians:
                c = gain * jacs[k][self.used] * chain
                if self.free_gain:
                    c = np.concatenate([c, (gain * image[self.used])[:, None]], axis=1)
                cols.append(slope[:, None] * c / self.scale)
        return values, cols

    @staticmethod
    def _loss(values: list[np.ndarray]) -> float:
        """½‖mean ψ‖² less the patterns' own variance in it: an unbiased estimate of the
        loss of the model's expectation (left in, the variance, which changes with the
        parameters, pulls the minimum towards those that render with less noise)."""
        mean = np.mean(values, axis=0)
        loss = 0.5 * float(mean @ mean)
        if len(values) > 1:
            loss -= 0.5 * float(np.sum(np.var(values, axis=0, ddof=1))) / len(values)
        return loss

    def evaluate(self, y: np.ndarray) -> float:
        """The loss at y (NaN when the render fails)."""
        out = self._patterns(y, jacobians=False)
        return math.nan if out is None else self._loss(out[0])

    def linearize(self, y: np.ndarray) -> Linearization:
        """The loss, its gradient and the Gauss–Newton matrix at y (all debiased for the
        patterns' spread, see :meth:`_loss`), with the mean residual and Jacobian."""
        out = self._patterns(y, jacobians=True)
        if out is None:
            return compress(np.full(self.n, np.nan), np.full((self.n, self.q), np.nan))
        values, cols = out
        r, jac = np.mean(values, axis=0), np.mean(cols, axis=0)
        gradient = jac.T @ r
        k = len(values)
        if k > 1:  # the gradient of the spread term of the loss
            spread = sum((c - jac).T @ (v - r) for c, v in zip(cols, values, strict=True))
            gradient = gradient - spread / (k * (k - 1))
        return compress(r, jac, gradient, self._loss(values))

    def with_model(self, model: RenderModel) -> Residual:
        return dataclasses.replace(self, model=model)

    def within_reach(self, y_a: np.ndarray, y_b: np.ndarray, reach: float) -> bool:
        """Whether y_a → y_b moves each bounded parameter's unconstrained value u away from
        its nearer bound by at most ``reach`` (near a bound the value is exponential in u,
        and a step's linear model of it holds only so far; towards the bound, a minimum
        beyond it must be reached)."""
        u_a = np.asarray(y_a, dtype=np.float64)[:self.p] / self.scale[:self.p]
        moved = np.asarray(y_b, dtype=np.float64)[:self.p] / self.scale[:self.p] - u_a
        for q, u, m in zip(self.params, u_a, moved, strict=True):
            lo, hi = math.isfinite(q.lo), math.isfinite(q.hi)
            near_lo = lo and (not hi or u < 0)  # (two bounds: u = 0 is their middle)
            if (lo or hi) and (m if near_lo else -m) > reach:
                return False
        return True

    def below(self, y_a: np.ndarray, y_b: np.ndarray, xtol: float, gain: bool = True) -> bool:
        """Whether y_a → y_b moves every parameter by less than ``xtol`` of its FD step
        (and, with ``gain``, the gain by less than ``xtol`` of a percent)."""
        (t_a, g_a), (t_b, g_b) = self.split(y_a), self.split(y_b)
        ok = bool(np.all(np.abs(t_b - t_a) <= xtol * self.model.steps))
        return ok and (not gain or abs(g_b - g_a) <= xtol * 1e-2)


def best_log_gain(image: np.ndarray, target: np.ndarray) -> float:
    """log of the least-squares gain ⟨I, T⟩/⟨I, I⟩ (0 when undefined)."""
    ok = np.isfinite(image) & np.isfinite(target)
    num = float(np.dot(image[ok], target[ok]))
    den = float(np.dot(image[ok], image[ok]))
    return 0.0 if den <= 0 or num <= 0 else math.log(num / den)
