"""Reverse-mode derivatives of ``course`` renders: each depth level's radiance receives its
pixels' adjoint directly (no image is formed in ``render_backward``); the result must be
the forward derivative weighted by the image's adjoint, at 1 and several samples per pixel.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import forward_derivatives

from rtfit.rendering import Renderer


@pytest.mark.parametrize("spp", [1, 3])
def test_reverse_is_the_adjoint_weighted_forward_derivative(spp):
    import drjit as dr
    import mitsuba as mi

    r = Renderer("scenes/refract.cfg", size=(48, 36))
    p = r.params
    keys = ["glass.eta", "floor.kd", "mirror.kr"]
    # each channel of each parameter alone
    directions = {"glass.eta": [{"glass.eta": 1.0}]}
    for k in ("floor.kd", "mirror.kr"):
        directions[k] = [{k: tuple(float(i == c) for i in range(3))} for c in range(3)]
    images = iter(forward_derivatives(r, [d for k in keys for d in directions[k]], spp=spp))
    fwd = {k: [next(images) for _ in directions[k]] for k in keys}

    weights = np.random.default_rng(1).random(fwd[keys[0]][0].shape)
    for k in keys:
        dr.enable_grad(p[k])
    p.update()
    img = mi.render(r.mi_scene, p, spp=spp)
    dr.backward(dr.sum(img * mi.TensorXf(weights.astype(np.float32)), axis=None))
    for k in keys:
        rev = np.array(dr.grad(p[k]), dtype=np.float64).ravel()
        expect = np.array([(weights * f).sum() for f in fwd[k]])
        # the reverse pass sums ~5k float32 terms by atomic adds in a thread-dependent
        # order: typically √N·2⁻²⁴ ≈ 4e-6 relative; 1e-4 leaves a factor 25
        assert rev == pytest.approx(expect, rel=1e-4, abs=1e-6), k
        dr.disable_grad(p[k])
    p.update()
