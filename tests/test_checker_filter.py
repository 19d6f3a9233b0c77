"""The checker's box filter over a sample's footprint (``rtfit.integrator.footprint``):
the share of the footprint's parallelogram on the checker's odd cells."""

from __future__ import annotations

import types

import numpy as np
import pytest
from helpers import load_mitsuba

from rtfit.integrator import footprint

COUNT = 64


def _spreads(mi, x_uv, y_uv):
    """A footprint's change over one sample spacing along the image's x and y."""
    def column(v):
        return mi.Vector2f(np.full(COUNT, v[0], np.float32), np.full(COUNT, v[1], np.float32))

    p = mi.Vector3f(np.full(COUNT, 0.01, np.float32), 0.0, 0.0)
    return [types.SimpleNamespace(p=p, uv=column(x_uv)),
            types.SimpleNamespace(p=p, uv=column(y_uv))]


def _exact_share(uv: np.ndarray, a: np.ndarray, b: np.ndarray, steps: int = 301) -> np.ndarray:
    """The share of the parallelogram uv + s·a + t·b (s, t in [-1, 1]) on the odd cells
    of a unit checker, on a grid of steps² points."""
    s = np.linspace(-1.0, 1.0, steps)
    S, T = np.meshgrid(s, s)
    out = []
    for u, v in uv:
        U, V = u + S * a[0] + T * b[0], v + S * a[1] + T * b[1]
        out.append(np.mean((np.floor(U) + np.floor(V)) % 2 == 1))
    return np.array(out)


def _errors(x_uv, y_uv):
    """Mean absolute error of the filter's share, and of the box around the footprint's
    parallelogram, against the parallelogram's exact share, at random positions."""
    mi = load_mitsuba()
    K = types.SimpleNamespace(spp=1)
    _, box, probes = footprint.at_hit(K, _spreads(mi, x_uv, y_uv), True)
    uv = np.random.default_rng(1).uniform(0.0, 4.0, (COUNT, 2))
    at = mi.Vector2f(uv[:, 0].astype(np.float32), uv[:, 1].astype(np.float32))
    half = 0.5 * footprint.TEXTURE_PIXELS
    exact = _exact_share(uv, np.multiply(x_uv, half), np.multiply(y_uv, half))
    around = mi.Vector3f(half * (abs(x_uv[0]) + abs(y_uv[0])),
                         half * (abs(x_uv[1]) + abs(y_uv[1])), 1.0)
    share = np.array(footprint.box_share(at, 1.0, box, probes))
    boxed = np.array(footprint.box_share(at, 1.0, around))
    return float(np.abs(share - exact).mean()), float(np.abs(boxed - exact).mean())


@pytest.mark.parametrize("x_uv, y_uv", [((0.8, 0.8), (-0.05, 0.05)),  # squeezed, diagonal
                                        ((0.5, 0.5), (-0.5, 0.5))])   # square, turned 45°
def test_a_footprint_along_the_checkers_diagonal_is_filtered_over_its_parallelogram(x_uv, y_uv):
    probes, around = _errors(x_uv, y_uv)
    # Measured: 0.0105 and 0.0248 against 0.053 and 0.060 for the box around the
    # parallelogram. Four boxes along its longer side still overhang it (each by its
    # shorter side's extent): half the box's error leaves room for that, and the grid's
    # own error (a few thousandths) is far below both.
    assert probes <= 0.5 * around, (probes, around)


def test_a_footprint_along_the_checkers_axes_is_filtered_exactly():
    probes, around = _errors((1.2, 0.0), (0.0, 0.1))
    # An axis-aligned footprint is its own box: both agree with the grid to its
    # resolution (1/300 of the footprint per border crossed; measured 0.0005).
    assert probes <= 0.003 and around <= 0.003, (probes, around)
