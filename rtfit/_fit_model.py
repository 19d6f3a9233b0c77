"""The Dr.Jit side of :func:`rtfit.fit`: renders and Jacobians of a Mitsuba scene.

:class:`RenderModel` maps fitted physical values θ to the selected pixels of a
render (``mi.render`` with a fixed seed, so renders are deterministic) and gives
its Jacobian by

* ``"fd"`` — central finite differences, 2 renders per parameter. They see the
  motion of edges (checker edges and object borders seen through glass) that plain
  AD misses. The step is relative (``fd_step``) or set by the fit loop
  (:meth:`RenderModel.adapt`) to follow the solver;
* ``"ad"`` — Dr.Jit forward-mode AD through the integrator, one differentiated
  render per parameter. Exact for the smooth part of the image only.

Renders are cached by the float32 values the scene receives (a few entries), so the
render at the solution, the linearization at the same point and the final report
cost nothing extra. The fit loop may also set :attr:`RenderModel.skip_jacobian` to
skip the Jacobian renders of a trial point that the solver is going to reject.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import numpy as np

from rtfit import _fit_params as fp
from rtfit.bridge import ForwardModel

JACOBIANS = ("fd", "ad")
# central-difference steps, relative to |θ| (at least _FD_FLOOR of one unit): the
# adaptive step follows the solver's last step between FD_MIN and FD_MAX
FD_STEP = 1e-3
FD_MIN = 3e-4
FD_MAX = 2e-2
# the step for the Jacobian behind the error bars (edges move about a pixel)
FD_STATS = 1e-2
_FD_FLOOR = 0.05
_CACHE = 6


class RenderModel(ForwardModel):
    """θ → selected pixels of ``mi.render(scene, params, spp, seed)``.

    Args:
        mi: the Mitsuba module (variant set).
        mi_scene: the loaded scene.
        params: ``mi.traverse(mi_scene)``.
        fit_params: the fitted scalars.
        base: the scene's values of every fitted attribute (``key -> tuple``).
        shape: (H, W) of the render.
        select: flat indices into the (H·W·3) image of the residual entries, or None.
        spp: samples per pixel.
        seed: sampler seed (fixed for every render).
        jacobian: ``"fd"`` or ``"ad"``.
        fd_step: relative central-difference step.
    """

    def __init__(self, mi: Any, mi_scene: Any, params: Any, fit_params: Sequence[fp.Param],
                 base: dict[str, tuple[float, ...]], shape: tuple[int, int],
                 select: np.ndarray | None, *, spp: int, seed: int = 0,
                 jacobian: str = "fd", fd_step: float = FD_STEP):
        height, width = shape
        n = height * width * 3 if select is None else int(select.size)
        super().__init__(len(fit_params), n)
        self.mi = mi
        self.scene = mi_scene
        self.params = params
        self.fit_params = tuple(fit_params)
        self.base = {k: tuple(v) for k, v in base.items()}
        self.shape = (height, width)
        self.select = select
        self.spp = int(spp)
        self.seed = int(seed)
        self.jacobian = jacobian
        self.fd_step = float(fd_step)
        self.adaptive: np.ndarray | None = None  # absolute FD steps set by the fit loop
        # set by the fit loop: (theta, image) -> True when the solver will reject this
        # trial point and so never use its Jacobian
        self.skip_jacobian: Any = None
        self.skipped = 0
        self._last_jac: np.ndarray | None = None
        self.renders = 0
        self.render_seconds = 0.0
        self._cache: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self._jac_cache: OrderedDict[bytes, np.ndarray] = OrderedDict()

    # -- setting values ---------------------------------------------------------------------

    def _values(self, theta: np.ndarray) -> dict[str, list[float]]:
        values = {k: list(self.base[k]) for k in {p.key for p in self.fit_params}}
        for p, t in zip(self.fit_params, theta, strict=True):
            if p.channels:
                for c in p.channels:
                    values[p.key][c] = float(t)
            else:
                values[p.key][0] = float(t)
        return values

    def _assign(self, values: dict[str, list[float]], grad_leaf: int | None = None) -> Any:
        """Write values into the scene; with ``grad_leaf`` that parameter gets a gradient."""
        mi = self.mi
        import drjit as dr

        leaf = None
        if grad_leaf is not None:
            p = self.fit_params[grad_leaf]
            leaf = mi.Float(values[p.key][p.channels[0] if p.channels else 0])
            dr.enable_grad(leaf)
        for key, v in values.items():
            current = self.params[key]
            if isinstance(current, mi.Color3f):
                chans: list[Any] = [mi.Float(c) for c in v]
                if leaf is not None and self.fit_params[grad_leaf].key == key:
                    for c in self.fit_params[grad_leaf].channels:
                        chans[c] = leaf
                self.params[key] = mi.Color3f(*chans)
            else:
                value = mi.Float(v[0])
                if leaf is not None and self.fit_params[grad_leaf].key == key:
                    value = leaf
                self.params[key] = value
        self.params.update()
        return leaf

    def _pixels(self, image: Any) -> np.ndarray:
        flat = np.asarray(image).astype(np.float64).reshape(-1)
        expected = self.shape[0] * self.shape[1] * 3
        if flat.size != expected:
            raise RuntimeError(f"render has {flat.size} values, expected {expected}")
        return flat if self.select is None else flat[self.select]

    # -- renders ----------------------------------------------------------------------------

    def render_image(self, theta: np.ndarray) -> np.ndarray:
        """The full (H, W, 3) float32 render at θ (not cached, not counted as a fit render)."""
        self._assign(self._values(np.asarray(theta, dtype=np.float64)))
        img = self.mi.render(self.scene, self.params, spp=self.spp, seed=self.seed)
        return np.asarray(img, dtype=np.float32).reshape(self.shape[0], self.shape[1], 3)

    def key_of(self, theta: np.ndarray) -> bytes:
        """The cache key of θ (equal keys: the same float32 values reach the scene)."""
        return self._key(theta)

    @staticmethod
    def _key(theta: np.ndarray, extra: np.ndarray | None = None) -> bytes:
        """Cache key: the float32 values the scene receives (equal keys, equal renders)."""
        key = np.asarray(theta, dtype=np.float32).tobytes()
        return key if extra is None else key + np.asarray(extra, dtype=np.float32).tobytes()

    def _render(self, theta: np.ndarray) -> np.ndarray:
        key = self._key(theta)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        t0 = time.perf_counter()
        self._assign(self._values(theta))
        img = self.mi.render(self.scene, self.params, spp=self.spp, seed=self.seed)
        out = self._pixels(img)
        self.renders += 1
        self.render_seconds += time.perf_counter() - t0
        self._cache[key] = out
        if len(self._cache) > _CACHE:
            self._cache.popitem(last=False)
        return out

    def _evaluate(self, theta: np.ndarray) -> np.ndarray:
        return self._render(theta)

    def scale(self, theta: np.ndarray) -> np.ndarray:
        """The unit of each parameter that relative FD steps refer to."""
        return np.maximum(np.abs(np.asarray(theta, dtype=np.float64)), _FD_FLOOR)

    def adapt(self, theta: np.ndarray, distance: np.ndarray) -> None:
        """Set FD steps to the expected distance to the solution, within [FD_MIN, FD_MAX]."""
        unit = self.scale(theta)
        self.adaptive = np.clip(np.abs(distance), FD_MIN * unit, FD_MAX * unit)

    def step_sizes(self, theta: np.ndarray, adaptive: bool = True) -> np.ndarray:
        """Central-difference steps, kept inside the bounds.

        The adaptive steps (:meth:`adapt`) when set and ``adaptive``, else relative
        ``fd_step``.
        """
        out = []
        use = self.adaptive if adaptive else None
        for j, (p, t) in enumerate(zip(self.fit_params, theta, strict=True)):
            h = (float(use[j]) if use is not None
                 else self.fd_step * max(abs(float(t)), _FD_FLOOR))
            room = min(t - p.lo, p.hi - t)
            if math.isfinite(room) and room > 0:
                h = min(h, 0.5 * room)
            out.append(h)
        return np.asarray(out)

    def _linearize(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = self._key(theta, self.adaptive)
        hit = self._jac_cache.get(key)
        if hit is not None:
            return self._render(theta), hit
        f = self._render(theta)
        if self.skip_jacobian is not None and self.skip_jacobian(theta, f):
            self.skipped += 1
            stand_in = self._last_jac
            return f, (stand_in if stand_in is not None
                       else np.zeros((self.n_outputs, self.n_params)))
        if self.jacobian == "ad":
            jac = self._jacobian_ad(theta)
        else:
            jac = self._jacobian_fd(theta)
        self._last_jac = jac
        self._jac_cache[key] = jac
        if len(self._jac_cache) > _CACHE:
            self._jac_cache.popitem(last=False)
        return f, jac

    def _jacobian_fd(self, theta: np.ndarray) -> np.ndarray:
        h = self.step_sizes(theta)
        cols = []
        for j in range(self.n_params):
            e = np.zeros_like(theta)
            e[j] = h[j]
            cols.append((self._render(theta + e) - self._render(theta - e)) / (2 * h[j]))
        return np.stack(cols, axis=1)

    def _jacobian_ad(self, theta: np.ndarray) -> np.ndarray:
        import drjit as dr

        values = self._values(theta)
        cols = []
        for j in range(self.n_params):
            t0 = time.perf_counter()
            leaf = self._assign(values, grad_leaf=j)
            img = self.mi.render(self.scene, self.params, spp=self.spp, seed=self.seed)
            dr.forward(leaf)
            cols.append(self._pixels(dr.grad(img)))
            dr.disable_grad(leaf)
            self.renders += 1
            self.render_seconds += time.perf_counter() - t0
        self._assign(values)  # leave no gradient-enabled values behind
        return np.stack(cols, axis=1)
