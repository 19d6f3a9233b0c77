"""Reverse-mode derivatives of ``course`` renders: each depth level's radiance receives its
pixels' adjoint directly (no image is formed in ``render_backward``); the result must be
the forward derivative weighted by the image's adjoint, at 1 and several samples per pixel.
"""

from __future__ import annotations

import numpy as np
import pytest

from rtfit.rendering import Renderer


@pytest.mark.parametrize("spp", [1, 3])
def test_reverse_is_the_adjoint_weighted_forward_derivative(spp):
    import drjit as dr
    import mitsuba as mi

    r = Renderer("scenes/refract.cfg", size=(48, 36))
    p = r.params
    keys = ["glass.eta", "floor.kd", "mirror.kr"]
    fwd = {}
    for k in keys:
        dr.enable_grad(p[k])
        p.update()
        comps = 3 if k != "glass.eta" else 1
        fwd[k] = []
        for c in range(comps):
            seed = [0.0] * comps
            seed[c] = 1.0
            dr.set_grad(p[k], type(p[k])(*seed) if comps > 1 else mi.Float(1.0))
            img = mi.render(r.mi_scene, p, spp=spp)
            dr.forward_to(img)
            fwd[k].append(np.array(dr.grad(img), dtype=np.float64))
        dr.disable_grad(p[k])
        p.update()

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
