"""Error bars of a fit: noise, correlated residuals and the model's own sampling error.

At the solution v̂ (unconstrained parameters and log gain) with Jacobian J = ∂r/∂v and
residual r, both of the model averaged over its sample patterns, the covariance is the
cluster-robust ("sandwich") estimate

    (JᵀJ)⁻¹ [Σ_b (J_bᵀ r_b)(J_bᵀ r_b)ᵀ] (JᵀJ)⁻¹ · B/(B − q)

over B square blocks of pixels, never below the classic s²(JᵀJ)⁻¹ nor the model's share
(below) parameter by parameter. It holds when residuals correlate within a block (JPEG,
demosaicing, edges that do not quite match) and when their size varies (8-bit steps, noise
that grows with brightness, the model's sampling error, which sits on edges where J is
large).

The block's side is chosen by the data, as block-bootstrap and HAC practice do: from
``BLOCK`` pixels it doubles (at most ``BLOCK_SIZES`` sides, each leaving ``MIN_BLOCKS``
blocks, which keeps the standard error's own sampling error near 1/√(2·``MIN_BLOCKS``))
while some parameter's variance grows by more than ``GROWTH_Z`` times its sampling error
(the scatter of the blocks' terms). Residual correlated beyond a block (light the model
lacks) correlates neighbouring blocks' terms, which larger blocks hold; white noise gives
each side the same expectation. Each parameter's variance is the largest over the sides
up to the chosen one (one whose scores cancel between neighbouring blocks, as on both
sides of an edge, keeps the smaller blocks').

The model's share is reported apart: with d_k the deviation of pattern k's residual from
the mean of the model's P patterns and J_x the rows of pixel x,

    (JᵀJ)⁻¹ [Σ_x Σ_k (J_xᵀ d_k,x)(J_xᵀ d_k,x)ᵀ / (P(P − 1))] (JᵀJ)⁻¹

is what the estimate owes to the model's sampling. It sums over pixels, not values: a
pixel's three channels share its samples and err together (a sample crossing an edge moves
all three), which a sum over values, each with its own variance, misses. The noise of the
correction that debiases the loss for this variance
(:meth:`rtfit.fitting._residual.Residual._loss`), summed over pixels likewise, and after a
valley search the width of its profile and the scatter of its vertex
(:mod:`rtfit.fitting._valley`), join both the model's share and the total. Standard errors
reach physical units through the reparameterisation's derivative. The renderer holds each
value in float32, so the total never falls below one ulp's uniform spread (ulp/√12): a
fit that matches its target exactly knows its values no better.

A parameter whose FD step changes the render by less than a few float32 roundings is
*unconstrained*; two whose estimates correlate beyond ``DEGENERATE`` in (JᵀJ)⁻¹ are *not
separately constrained* (the image fixes a combination only).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rtfit.fitting._params import FitParameter, derivative, to_physical

BLOCK = 8  # the smallest block's side in pixels
BLOCK_SIZES = 4  # sides BLOCK·2ᵏ, k < BLOCK_SIZES: 8, 16, 32, 64 pixels
MIN_BLOCKS = 40  # a larger side only while this many blocks hold used values
GROWTH_Z = 3.0  # the side doubles while a variance grows by GROWTH_Z of its sampling error
DEGENERATE = 0.999
VALLEY = 0.99  # a pair's valley to warn of (rtfit.fitting._verdict.valley_warnings)
NOTABLE = 0.5  # correlations worth a line in the summary
# unconstrained below this change of the render (relative to its norm: ~20 float32 roundings)
_SENSITIVITY_FLOOR = 20 * 2.0**-24


@dataclass(frozen=True, eq=False)
class Uncertainty:
    """The ``covariance`` (physical units; the exposure as a gain) over ``names``
    (parameters, then ``exposure`` when free) and its ``model`` sampling share; the
    parameters the image leaves ``unconstrained``, the ``degenerate`` pairs ``(a, b, ρ)``
    with |ρ| > ``DEGENERATE``, the ``condition`` number of the column-normalised JᵀJ, and
    the ``block`` side (pixels) of the sandwich's blocks."""

    names: tuple[str, ...]
    covariance: np.ndarray
    model: np.ndarray
    unconstrained: tuple[str, ...] = ()
    degenerate: tuple[tuple[str, str, float], ...] = ()
    condition: float = math.nan
    block: int = BLOCK

    @property
    def stderr(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0, None))

    @property
    def stderr_model(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.model), 0, None))

    @property
    def stderr_noise(self) -> np.ndarray:
        """The rest of the standard error (target noise, mismatch), in quadrature."""
        return np.sqrt(np.clip(np.diag(self.covariance) - np.diag(self.model), 0, None))

    @property
    def correlation(self) -> np.ndarray:
        se = self.stderr
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.covariance / np.outer(se, se)


def blocks(used: np.ndarray, width: int, block: int = BLOCK) -> np.ndarray:
    """The block number of each used value (flat indices into an (H, W, 3) image), the blocks
    numbered along a Z-order curve: ``label >> 2k`` numbers the blocks 2ᵏ times larger."""
    pixel = used // 3
    row, col = pixel // width // block, pixel % width // block
    code = np.zeros_like(row)
    for bit in range(int(max(row.max(initial=0), col.max(initial=0))).bit_length()):
        code |= ((col >> bit) & 1) << (2 * bit) | ((row >> bit) & 1) << (2 * bit + 1)
    return code


def _sandwich(jac: np.ndarray, r: np.ndarray, groups: np.ndarray,
              bread: np.ndarray) -> tuple[np.ndarray, int]:
    """The sandwich over the blocks of the side the data choose (the module docstring),
    and that side in pixels; ``groups`` from :func:`blocks`."""
    q = jac.shape[1]
    finest, inverse = np.unique(groups, return_inverse=True)
    scores = np.zeros((finest.size, q))
    np.add.at(scores, inverse, jac * r[:, None])
    chosen = variance = floor = None
    for k in range(BLOCK_SIZES):
        labels, inverse = np.unique(finest >> (2 * k), return_inverse=True)
        if k and labels.size < MIN_BLOCKS:
            break
        terms = np.zeros((labels.size, q))
        np.add.at(terms, inverse, scores)
        terms = terms @ bread  # each block's term of the parameters' deviation
        factor = labels.size / max(labels.size - q, 1)
        squares = terms**2
        v = squares.sum(axis=0) * factor
        with np.errstate(invalid="ignore", divide="ignore"):
            error = np.sqrt(np.sum((squares - squares.mean(axis=0)) ** 2, axis=0)) * factor / v
        if chosen is not None and not np.any(v > variance * (1 + GROWTH_Z * error)):
            break
        chosen, variance, side = terms.T @ terms * factor, v, BLOCK << k
        floor = v if floor is None else np.maximum(floor, v)
    lift = np.sqrt(floor / np.maximum(variance, 1e-300))
    return chosen * np.outer(lift, lift), side


def pixel_sums(rows: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """``rows`` (one per used value) summed over each run of values of one pixel,
    ``pixels`` the pixel of each value (a pixel's used values are consecutive: the flat
    index of an (H, W, 3) image over 3)."""
    if not len(rows):
        return rows[:0]
    starts = np.flatnonzero(np.concatenate([[True], pixels[1:] != pixels[:-1]]))
    return np.add.reduceat(rows, starts, axis=0)


def uncertainty(params: Sequence[FitParameter], free_gain: bool, v: np.ndarray,
                jac: np.ndarray, r: np.ndarray, groups: np.ndarray,
                deviations: np.ndarray | None, sensitivity: np.ndarray,
                image_norm: float, debias: np.ndarray | None = None,
                extra: np.ndarray | None = None, pixels: np.ndarray | None = None
                ) -> Uncertainty:
    """The covariance at v̂ (the module docstring) of ``params`` (a log gain follows them
    in v when ``free_gain``), from ``jac`` = ∂r/∂v (n × q) and ``r`` in the blocks
    ``groups`` (:func:`blocks`). The model's share: ``deviations`` (P × n, each pattern's
    residual less the patterns' mean; None for a deterministic model), ``debias`` (n × q,
    each value's term of the gradient's spread correction), both summed over ``pixels``
    (:func:`pixel_sums`; default: each value its own pixel), and ``extra`` (q × q in v, from
    :meth:`rtfit.fitting._valley.Valley.extra_covariance`). ``sensitivity``: the norm of
    the render's change for one FD step of each parameter, against ``image_norm``."""
    p = len(params)
    q = p + bool(free_gain)
    names = tuple(x.name for x in params) + (("exposure",) if free_gain else ())
    nan = np.full((q, q), np.nan)
    if not (np.all(np.isfinite(jac)) and np.all(np.isfinite(r))):
        return Uncertainty(names, nan, nan)
    unconstrained = tuple(params[j].name for j in range(p)
                          if not sensitivity[j] > _SENSITIVITY_FLOOR * max(image_norm, 1e-30))
    keep = [j for j in range(q) if (j >= p or names[j] not in unconstrained)
            and np.linalg.norm(jac[:, j]) > 0]
    if not keep:
        return Uncertainty(names, nan, nan, unconstrained)
    jk = jac[:, keep]
    norms = np.linalg.norm(jk, axis=0)
    scaled = jk / norms
    jtj_s = scaled.T @ scaled
    eig = np.linalg.eigvalsh(jtj_s)
    condition = float(eig[-1] / eig[0]) if eig[0] > 0 else math.inf
    bread = np.linalg.pinv(jtj_s) / np.outer(norms, norms)
    classic = float(r @ r) / max(r.size - len(keep), 1) * bread
    robust, side = _sandwich(jk, r, groups, bread)
    pixels = np.arange(r.size) if pixels is None else pixels
    model_k = np.zeros_like(robust)
    if deviations is not None and len(deviations) > 1:
        scores = [pixel_sums(jk * d[:, None], pixels) for d in deviations]
        meat = sum(s.T @ s for s in scores) / (len(deviations) * (len(deviations) - 1))
        model_k = bread @ meat @ bread
    # never below the classic estimate, nor below the model's share (one of its parts)
    floor = np.maximum(np.diag(classic), np.diag(model_k))
    lift = np.sqrt(np.maximum(1.0, floor / np.maximum(np.diag(robust), 1e-300)))
    total_k = robust * np.outer(lift, lift)
    # the correction's own noise (independent between pixels), then the extra covariance
    summed = None if debias is None else pixel_sums(debias[:, keep], pixels)
    for more in (None if summed is None else bread @ (summed.T @ summed) @ bread,
                 None if extra is None else extra[np.ix_(keep, keep)]):
        if more is not None:
            model_k, total_k = model_k + more, total_k + more
    # to physical units: dθ/du for the parameters, d(gain)/d(log gain) = gain
    c = np.append(derivative(v[:p], params), [math.exp(v[p])] if free_gain else [])[keep]

    def full(block: np.ndarray) -> np.ndarray:
        out = np.full((q, q), np.nan)
        out[np.ix_(keep, keep)] = block * np.outer(c, c)
        return out

    total, model = full(total_k), full(model_k)
    # the renderer's float32 resolution of each value, uniform over one ulp
    ulp = np.spacing(np.abs(to_physical(v[:p], params)).astype(np.float32)).astype(np.float64)
    total[np.arange(p), np.arange(p)] += ulp ** 2 / 12.0
    # whether the image separates two parameters is a property of its Jacobian: judged on
    # (JᵀJ)⁻¹, not on the sandwich, whose meat is rank-deficient when the residual lives in
    # a few blocks only (a noise-free target matched but for a few sample flips)
    corr = Uncertainty(names, full(bread), model).correlation
    degenerate = tuple((names[a], names[b], float(corr[a, b])) for a in range(q)
                       for b in range(a + 1, q)
                       if np.isfinite(corr[a, b]) and abs(corr[a, b]) > DEGENERATE)
    return Uncertainty(names, total, model, unconstrained, degenerate, condition, side)
