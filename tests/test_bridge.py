"""The JAX ↔ Dr.Jit bridge (rtfit.bridge) with a small analytic Dr.Jit model.

The model is a real Dr.Jit computation — a Gaussian blob on a 40×30 grid whose
centre and width are the parameters — with its Jacobian from Dr.Jit forward-mode
AD, so the bridge is tested against the analytic derivative and with real
optimistix solvers, independently of the renderer.
"""

from __future__ import annotations

import numpy as np
import pytest

from rtfit import _mitsuba, bridge

W, H = 40, 30

# Blob evaluates exp(−((x − a)² + y²)·b) ≤ 1 in float32 (u = 6e-8): a few roundings of
# the exponent (|·| ≤ 8) and of exp; its AD derivatives (factors ≤ 8) the same, ×8
FLOAT32_VALUE = 1e-6
FLOAT32_DERIVATIVE = 1e-5
# least squares of a float32 model: the minimum is found to ~√u of the parameters' scale
FLOAT32_SOLUTION = 1e-4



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


def test_values_and_jvp_match_the_analytic_model():
    import jax
    import jax.numpy as jnp

    theta = np.array([0.2, 1.7])
    model = Blob()
    with bridge.bridged(model) as f:
        value = np.asarray(f(jnp.asarray(theta)))
        tangent = jnp.asarray([0.3, -0.5])
        primal, out_tangent = jax.jvp(f, (jnp.asarray(theta),), (tangent,))
        jac = np.asarray(jax.jacfwd(f)(jnp.asarray(theta)))
    f_ref, j_ref = analytic(theta)
    assert value.dtype == np.float64 and value.shape == (W * H,)
    np.testing.assert_allclose(value, f_ref, atol=FLOAT32_VALUE)
    np.testing.assert_allclose(np.asarray(primal), f_ref, atol=FLOAT32_VALUE)
    np.testing.assert_allclose(np.asarray(out_tangent), j_ref @ np.array([0.3, -0.5]),
                               atol=FLOAT32_DERIVATIVE)
    np.testing.assert_allclose(jac, j_ref, atol=FLOAT32_DERIVATIVE)
    assert model.linearizations >= 1


def test_reverse_mode_works_through_the_transposed_jvp():
    import jax
    import jax.numpy as jnp

    theta = np.array([-0.1, 2.2])
    f_ref, j_ref = analytic(theta)
    with bridge.bridged(Blob()) as f:
        grad = jax.grad(lambda t: 0.5 * jnp.sum(f(t) ** 2))(jnp.asarray(theta))
    np.testing.assert_allclose(np.asarray(grad), j_ref.T @ f_ref, rtol=FLOAT32_DERIVATIVE,
                               atol=FLOAT32_VALUE)


@pytest.mark.parametrize("solver", ["lm", "gn", "dogleg", "bfgs"])
def test_optimistix_solvers_recover_the_parameters(solver):
    import jax.numpy as jnp
    import lineax as lx
    import optimistix as optx

    truth = np.array([0.3, 2.0])
    target = jnp.asarray(analytic(truth)[0])
    with bridge.bridged(Blob()) as f:
        def residual(theta, args):  # noqa: ANN001, ANN202
            return f(theta) - args

        y0 = jnp.asarray([0.0, 1.5])
        if solver == "bfgs":
            sol = optx.minimise(lambda t, a: 0.5 * jnp.sum(residual(t, a) ** 2),
                                optx.BFGS(1e-7, 1e-9), y0, args=target, max_steps=200,
                                throw=False)
        else:
            s = {"lm": optx.LevenbergMarquardt(1e-7, 1e-9,
                                               linear_solver=lx.Normal(lx.Cholesky())),
                 "gn": optx.GaussNewton(1e-7, 1e-9, linear_solver=lx.SVD()),
                 "dogleg": optx.Dogleg(1e-7, 1e-9, linear_solver=lx.SVD())}[solver]
            sol = optx.least_squares(residual, s, y0, args=target, max_steps=100, throw=False)
    assert sol.result == optx.RESULTS.successful
    np.testing.assert_allclose(np.asarray(sol.value), truth, atol=FLOAT32_SOLUTION)


def test_a_failing_model_returns_nan_and_keeps_the_error():
    import jax.numpy as jnp
    import optimistix as optx

    model = Blob(fail="raise")
    with bridge.bridged(model) as f:
        out = np.asarray(f(jnp.asarray([0.1, 1.0])))
        sol = optx.least_squares(lambda t, a: f(t), optx.GaussNewton(1e-6, 1e-8),
                                 jnp.asarray([0.1, 1.0]), max_steps=5, throw=False)
    assert np.all(np.isnan(out))
    assert isinstance(model.error, RuntimeError) and "exploded" in str(model.error)
    assert sol.result != optx.RESULTS.successful


def test_a_model_of_the_wrong_shape_returns_nan():
    import jax.numpy as jnp

    model = Blob(fail="shape")
    with bridge.bridged(model) as f:
        out = np.asarray(f(jnp.asarray([0.1, 1.0])))
    assert out.shape == (W * H,) and np.all(np.isnan(out))
    assert model.error is not None


def test_one_jax_function_per_shape_and_no_model_after_the_block():
    import jax.numpy as jnp

    assert bridge.jax_function(2, W * H) is bridge.jax_function(2, W * H)
    assert bridge.jax_function(2, W * H) is not bridge.jax_function(3, W * H)
    with bridge.bridged(Blob()) as f:
        inside = np.asarray(f(jnp.asarray([0.0, 1.0])))
    after = np.asarray(f(jnp.asarray([0.0, 1.0])))
    assert np.all(np.isfinite(inside)) and np.all(np.isnan(after))


def test_the_bridge_runs_in_float64():
    import jax
    import jax.numpy as jnp

    bridge.enable_x64()
    assert jax.config.jax_enable_x64
    with bridge.bridged(Blob()) as f:
        out = f(jnp.asarray([0.0, 1.0]))
    assert out.dtype == jnp.float64
    assert float(out[0] + 1e-12) != float(out[0])  # float32 would lose the 1e-12
