"""The error bars' block side (``rtfit.fitting._stats``) on synthetic residuals.

A 320×240 image's two fitted parameters act evenly over it (an offset and a horizontal
ramp), so every block carries a like share of each score and the sandwich's own sampling
error follows from the number of blocks alone.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from rtfit.fitting import _stats
from rtfit.fitting._params import FitParameter

W, H = 320, 240
USED = np.arange(H * W * 3)
PARAMS = [FitParameter(name, name, (), -math.inf, math.inf, "value", "float")
          for name in ("offset", "ramp")]
RAMP = np.repeat(np.broadcast_to(np.linspace(-0.5, 0.5, W), (H, W))[:, :, None], 3, axis=2)
JAC = np.stack([np.ones(H * W * 3), RAMP.ravel()], axis=1)


def _uncertainty(r: np.ndarray, jac: np.ndarray = JAC) -> _stats.Uncertainty:
    return _stats.uncertainty(PARAMS, False, np.zeros(2), jac, r, _stats.blocks(USED, W),
                              None, np.ones(2), 1.0)


def _smooth(seed: int) -> np.ndarray:
    """A residual correlated over ~20 pixels (white noise through a Gaussian filter of
    σ = 10 px), with a little white noise."""
    rng = np.random.default_rng(seed)
    field = gaussian_filter(rng.normal(0, 1, (H, W)), 10)
    return (np.repeat(field[:, :, None] / field.std() * 0.01, 3, axis=2).ravel()
            + rng.normal(0, 0.003, H * W * 3))


def _classic(r: np.ndarray) -> np.ndarray:
    s2 = float(r @ r) / (r.size - 2)
    return np.sqrt(s2 * np.diag(np.linalg.inv(JAC.T @ JAC)))


def test_a_larger_block_numbers_the_smaller_ones_merged():
    # the Z-order numbering: dropping two bits per doubling gives the larger blocks
    for k in (1, 2, 3):
        assert np.array_equal(_stats.blocks(USED, W, _stats.BLOCK << k),
                              _stats.blocks(USED, W) >> (2 * k))


@pytest.mark.parametrize("seed", range(5))
def test_white_noise_keeps_the_smallest_blocks_and_the_classic_error(seed):
    r = np.random.default_rng(seed).normal(0, 0.01, H * W * 3)
    unc = _uncertainty(r)
    assert unc.block == _stats.BLOCK
    # the sandwich over 40 × 30 = 1200 blocks estimates an SE with a relative sampling
    # error of 1/√(2·B_eff): B_eff = 1200 for the offset, 1200·E[x²]²/E[x⁴] = 1200·5/9 for
    # the ramp (its scores weigh the sides more), ≈ 2.7 %; never below the classic SE,
    # and at most 4 of those above it
    ratio = unc.stderr / _classic(r)
    assert np.all(ratio >= 1 - 1e-12) and np.all(ratio < 1 + 4 / math.sqrt(2 * 1200 * 5 / 9))


@pytest.mark.parametrize("seed", range(3))
def test_a_smooth_residual_widens_the_error_bars(seed, monkeypatch):
    r = _smooth(seed)
    chosen = _uncertainty(r)
    monkeypatch.setattr(_stats, "BLOCK_SIZES", 1)  # the smallest blocks only
    small = _uncertainty(r)
    assert small.block == _stats.BLOCK and chosen.block > _stats.BLOCK
    # blocks of side s hold the correlation of neighbouring 8-pixel blocks: for a
    # correlation far longer than s each SE would grow as s/8 (4× at 32 pixels); at ~20
    # pixels it grows less, but at least 2× for both parameters
    assert np.all(chosen.stderr >= 2 * small.stderr)
    # and never beyond what the largest blocks allowed (at least MIN_BLOCKS of them) give
    assert (W // chosen.block) * (H // chosen.block) >= _stats.MIN_BLOCKS


def test_scores_that_cancel_in_larger_blocks_keep_the_smaller_blocks_variance(monkeypatch):
    # the second parameter's column flips sign from one 8-pixel block to the next: on a
    # smooth residual its scores cancel in every larger block, while the offset's grow
    rows, cols = np.mgrid[0:H, 0:W] // _stats.BLOCK
    flips = np.repeat((1.0 - 2 * ((rows + cols) % 2))[:, :, None], 3, axis=2).ravel()
    jac = np.stack([np.ones(H * W * 3), flips], axis=1)
    r = _smooth(0)
    chosen = _uncertainty(r, jac)
    monkeypatch.setattr(_stats, "BLOCK_SIZES", 1)
    small = _uncertainty(r, jac)
    assert chosen.block > _stats.BLOCK and chosen.stderr[0] >= 2 * small.stderr[0]
    assert chosen.stderr[1] >= small.stderr[1] * (1 - 1e-12)  # rounding of the rescaling


@pytest.mark.parametrize("seed", range(3))
def test_the_model_share_counts_a_pixels_channels_erring_together(seed):
    # each of P = 2 patterns errs by one N(0, σ²) draw per pixel, the same in all three
    # channels (they share the pixel's samples): the mean of the patterns errs by σ²/P per
    # pixel, so the share is exactly √(3σ²/P · (JᵀJ)⁻¹) (JᵀJ sums 3 like rows a pixel);
    # one draw per value and pattern gives the per-pixel variances P − 1 = 1 degree of
    # freedom each, over 76 800 pixels: the SE within 1/√(2·76 800·5/9) ≈ 0.34 % (the
    # ramp's weights as for the sandwich), 2 % is 6 of those (a sum over values, blind
    # to the channels' correlation, gives 1/√3 of it)
    sigma, patterns = 0.01, 2
    draws = np.random.default_rng(seed).normal(0, sigma, (patterns, H * W))
    errors = np.repeat(draws, 3, axis=1)
    deviations = errors - errors.mean(axis=0)
    r = np.random.default_rng(seed + 10).normal(0, sigma, H * W * 3) + errors.mean(axis=0)
    unc = _stats.uncertainty(PARAMS, False, np.zeros(2), JAC, r, _stats.blocks(USED, W),
                             deviations, np.ones(2), 1.0, pixels=USED // 3)
    closed = np.sqrt(3 * sigma**2 / patterns * np.diag(np.linalg.inv(JAC.T @ JAC)))
    assert unc.stderr_model == pytest.approx(closed, rel=0.02)


def test_the_pixel_sums_add_each_pixels_values():
    pixels = USED // 3
    sums = _stats.pixel_sums(JAC, pixels)
    assert sums.shape == (H * W, 2)
    assert np.allclose(np.sort(sums[:, 1]), np.sort(3 * RAMP[:, :, 0].ravel()))


def test_the_error_bar_is_never_below_the_models_share():
    # a residual far below the patterns' spread (a sandwich the few noisy pixels' cancelling
    # scores leave small): the total is lifted to the share, its noise share 0
    rng = np.random.default_rng(3)
    errors = np.repeat(rng.normal(0, 0.01, (2, H * W)), 3, axis=1)
    unc = _stats.uncertainty(PARAMS, False, np.zeros(2), JAC, rng.normal(0, 1e-4, H * W * 3),
                             _stats.blocks(USED, W), errors - errors.mean(axis=0), np.ones(2),
                             1.0, pixels=USED // 3)
    assert np.all(unc.stderr_model > 10 * _classic(rng.normal(0, 1e-4, H * W * 3)))
    assert unc.stderr == pytest.approx(unc.stderr_model, rel=1e-9)  # rounding of the lift
    assert np.all(unc.stderr_noise < 1e-6 * unc.stderr)
