"""rtfit.bridge.ForwardModel with a small analytic Dr.Jit model.

The model is a real Dr.Jit computation — a Gaussian blob on a 40×30 grid whose
centre and width are the parameters — with its Jacobian from Dr.Jit forward-mode
AD, checked against the analytic derivative; a failing model returns NaN and keeps
its error.
"""

from __future__ import annotations

import numpy as np

from rtfit import _mitsuba, bridge

W, H = 40, 30


class Blob(bridge.ForwardModel):
    """exp(−((x − a)² + y²)·b) on a grid, in Dr.Jit."""

    def __init__(self, fail: str | None = None):
        super().__init__(2, W * H)
        self.mi = _mitsuba.mitsuba()
        x, y = np.meshgrid(np.linspace(-1, 1, W), np.linspace(-1, 1, H))
        self.x = self.mi.Float(x.ravel().astype(np.float32))
        self.y = self.mi.Float(y.ravel().astype(np.float32))
        self.fail = fail

    def _f(self, a, b):  # noqa: ANN001, ANN202
        import drjit as dr

        return dr.exp(-((self.x - a) ** 2 + self.y**2) * b)

    def _evaluate(self, theta):  # noqa: ANN001, ANN202
        if self.fail == "raise":
            raise RuntimeError("renderer exploded")
        if self.fail == "shape":
            return np.zeros(7)
        return np.asarray(self._f(self.mi.Float(theta[0]), self.mi.Float(theta[1])))

    def _linearize(self, theta):  # noqa: ANN001, ANN202
        import drjit as dr

        if self.fail == "raise":
            raise RuntimeError("renderer exploded")
        cols = []
        for j in range(2):
            a, b = self.mi.Float(theta[0]), self.mi.Float(theta[1])
            leaf = (a, b)[j]
            dr.enable_grad(leaf)
            out = self._f(a, b)
            dr.forward(leaf)
            cols.append(np.asarray(dr.grad(out)))
        return np.asarray(dr.detach(out)), np.stack(cols, axis=1)


def analytic(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.meshgrid(np.linspace(-1, 1, W), np.linspace(-1, 1, H))
    x, y = x.ravel(), y.ravel()
    a, b = theta
    f = np.exp(-((x - a) ** 2 + y**2) * b)
    return f, np.stack([f * 2 * (x - a) * b, -f * ((x - a) ** 2 + y**2)], axis=1)


def test_values_and_jacobian_match_the_analytic_model():
    theta = np.array([0.2, 1.7])
    model = Blob()
    value = model.evaluate(theta)
    out, jac = model.linearize(theta)
    f_ref, j_ref = analytic(theta)
    assert value.dtype == np.float64 and value.shape == (W * H,)
    assert jac.dtype == np.float64 and jac.shape == (W * H, 2)
    # float32 renders of values of order 1: 1e-6 is a few units of float32 rounding
    np.testing.assert_allclose(value, f_ref, atol=1e-6)
    np.testing.assert_allclose(out, f_ref, atol=1e-6)
    # derivatives up to ~2·b ≈ 3.4 times those values: 1e-5
    np.testing.assert_allclose(jac, j_ref, atol=1e-5)
    assert (model.evaluations, model.linearizations) == (1, 1)


def test_a_failing_model_returns_nan_and_keeps_the_error():
    model = Blob(fail="raise")
    out = model.evaluate([0.1, 1.0])
    lin_out, jac = model.linearize([0.1, 1.0])
    assert np.all(np.isnan(out)) and np.all(np.isnan(lin_out)) and np.all(np.isnan(jac))
    assert isinstance(model.error, RuntimeError) and "exploded" in str(model.error)


def test_a_model_of_the_wrong_shape_returns_nan():
    model = Blob(fail="shape")
    out = model.evaluate([0.1, 1.0])
    assert out.shape == (W * H,) and np.all(np.isnan(out))
    assert model.error is not None


def test_enable_x64_switches_jax_to_float64():
    import jax
    import jax.numpy as jnp

    bridge.enable_x64()
    assert jax.config.jax_enable_x64
    assert jnp.asarray(1.0).dtype == jnp.float64
