"""The forward model of a fit: fitted values θ → a course render, and its Jacobian.

:class:`RenderModel` loads the scene into Mitsuba once, for one image size and sample
count, and renders it after putting θ into the Mitsuba parameters through
:meth:`rtfit.scene.Scene.with_values` and :func:`rtfit.translate.mitsuba_values` (so
every attribute reaches Mitsuba the way the translation puts it there). Jacobians:

* ``"fd"`` — central differences over steps that move edges by about a pixel
  (:mod:`rtfit.fitting._steps`), one sample pattern on both sides, 2 renders per
  parameter; they include the motion of edges;
* ``"ad"`` — Dr.Jit forward-mode AD, one differentiated render for all parameters,
  edges included (:mod:`rtfit.integrator.footprint`).

The model knows nothing of solvers. Renders are memoised by their exact inputs, and a
finite-difference Jacobian also serves nearby points (:meth:`RenderModel.pattern_jacobians`).
"""

from __future__ import annotations

import copy
import dataclasses
import re
import time
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import numpy as np

from rtfit import modes, seeds
from rtfit import scene as sc
from rtfit.bridge import ForwardModel
from rtfit.fitting._params import FitParameter, scene_values

_CACHE = 8  # renders kept per pattern
# a finite-difference Jacobian centred this close to θ (in units of each step) serves at θ
REUSE = 0.05


@dataclasses.dataclass
class Tally:
    """Renders made by a model and by every copy of it, and the wall time they took."""

    renders: int = 0
    seconds: float = 0.0


class RenderModel(ForwardModel):
    """θ (physical values of ``params``) → the flat (H·W·3) linear render, float64.

    Args:
        scene: the scene; its values are used for everything not fitted.
        size: ``(width, height)`` of the render.
        spp: samples per pixel (1: pixel centres; more: stratified, box-filtered).
        patterns: how many sample patterns (``rtfit.seeds.seed("pattern", k, seed)``) each
            render averages; :meth:`pattern_images` gives them one by one.
        steps: central-difference steps, one per parameter (physical units).
        prefilter: renders read checkers box-filtered over each sample's cell and share
            spheres' rims with twin rays (:mod:`rtfit.integrator.primal`).
        tally: where this model and its copies add their renders (default: a new one).

    Attributes:
        renders: renders this model made (an AD Jacobian is one, whatever its columns);
            a copy counts its own from zero, and :attr:`tally` counts them all.
    """

    def __init__(self, scene: sc.Scene, params: Sequence[FitParameter], *,
                 size: tuple[int, int], spp: int, seed: int = 0, patterns: int = 1,
                 fresnel: str = modes.DEFAULT_FRESNEL, steps: np.ndarray,
                 jacobian: str = modes.DEFAULT_JACOBIAN,
                 ray_offset: str = modes.DEFAULT_RAY_OFFSET, prefilter: bool = False,
                 tally: Tally | None = None):
        from rtfit import _mitsuba
        from rtfit.translate import INTEGRATOR_ID, load, mitsuba_keys, to_mitsuba

        width, height = int(size[0]), int(size[1])
        super().__init__(len(params), width * height * 3)
        self.mi = _mitsuba.mitsuba()
        self.scene = scene
        self.params = tuple(params)
        self.size = (width, height)
        self.spp = int(spp)
        self.seed = int(seed) % seeds.SEED_RANGE
        self.patterns = int(patterns)
        self.steps = np.asarray(steps, dtype=np.float64)
        self.jacobian = jacobian
        self.edges = True  # AD Jacobians: with the motion of edges
        self.directions: np.ndarray | None = None
        self.shrunk = False  # steps other than those that move edges by half a pixel
        self.reuse = REUSE
        self.region: Region | None = None
        self.sources = tuple(dict.fromkeys(q.source for q in self.params))
        description = to_mitsuba(scene, fresnel=fresnel, spp=self.spp, size=self.size,
                                 ray_offset=ray_offset)
        if prefilter:
            description[INTEGRATOR_ID]["prefilter"] = True
        self.mi_scene = load(description)
        self.mi_params = self.mi.traverse(self.mi_scene)
        # only the values a fit sets: update() then visits those alone
        self.mi_params.keep([re.escape(k) + "$" for name in self.sources
                             for k in mitsuba_keys(scene, name)])
        self.tally = Tally() if tally is None else tally
        self.renders = 0
        self._images: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self._jacobians: OrderedDict[bytes, tuple[np.ndarray, int, np.ndarray]] = OrderedDict()

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.size[1], self.size[0], 3)

    def _mitsuba_values(self, theta: Sequence[float]) -> dict[str, Any]:
        from rtfit.translate import mitsuba_values

        scene = self.scene.with_values(scene_values(self.scene, self.params, theta))  # validated
        return mitsuba_values(scene, self.sources, self.size)

    def _assign(self, values: dict[str, Any]) -> None:
        for key, value in values.items():
            self.mi_params[key] = value
        self.mi_params.update()

    def image(self, theta: Sequence[float], seed: int | None = None, *,
              keep: bool = True) -> np.ndarray:
        """The flat render at θ: the average of the model's patterns, or the one pattern
        ``seed``; ``keep=False`` does not memoise it (finite-difference renders)."""
        if seed is None:
            if self.patterns == 1:
                return self.image(theta, self.seed, keep=keep)
            return np.mean(self.pattern_images(theta, keep=keep), axis=0)
        theta = np.asarray(theta, dtype=np.float64)
        seed = int(seed) % seeds.SEED_RANGE
        key = _key(theta, seed)
        if (hit := self._images.get(key)) is not None:
            self._images.move_to_end(key)
            return hit
        region, base = self.region, None
        if region is not None and not np.array_equal(theta, region.base) and \
                region.holds(theta, self._vectors) and \
                (base := region.images.get(seed)) is None:
            base = region.images[seed] = self.image(region.base, seed)
        t0 = time.perf_counter()
        self._assign(self._mitsuba_values(theta))
        integrator = self.mi_scene.integrator()
        if base is None:
            out = np.asarray(integrator.render(self.mi_scene, seed=seed, spp=self.spp),
                             dtype=np.float64).reshape(-1)
        else:
            out = base.reshape(-1, 3).copy()
            out[region.pixels] = integrator.render_pixels(self.mi_scene, region.pixels,
                                                          seed=seed, spp=self.spp)
            out = out.reshape(-1)
        out.setflags(write=False)
        self._count(t0)
        if keep:
            self._images[key] = out
            if len(self._images) > _CACHE * self.patterns:
                self._images.popitem(last=False)
        return out

    def pattern_images(self, theta: Sequence[float], *, keep: bool = True) -> list[np.ndarray]:
        """The render of each of the model's sample patterns at θ."""
        return [self.image(theta, seed, keep=keep) for seed in self._seeds()]

    def _seeds(self) -> list[int]:
        return [seeds.seed("pattern", k, self.seed) for k in range(self.patterns)]

    def _evaluate(self, theta: np.ndarray) -> np.ndarray:
        return self.image(theta)

    def _linearize(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.image(theta), self.jacobian_at(theta)

    def _count(self, t0: float) -> None:
        self.renders += 1
        self.tally.renders += 1
        self.tally.seconds += time.perf_counter() - t0

    def _copy(self, **attributes: Any) -> RenderModel:
        """A shallow copy with ``attributes`` set, sharing the Mitsuba scene, the memoised
        renders and the tally and counting its own renders from zero; any attribute but
        ``patterns`` and ``reuse`` changes the Jacobians, so the copy memoises its own."""
        other = copy.copy(self)
        other.renders = 0
        other.__dict__.update(attributes)
        if set(attributes) - {"patterns", "reuse"}:
            other._jacobians = OrderedDict()
        return other

    def with_patterns(self, patterns: int) -> RenderModel:
        """The same model averaging ``patterns`` sample patterns (sharing its renders)."""
        return self._copy(patterns=int(patterns))

    def with_seed(self, seed: int) -> RenderModel:
        """The same model with its patterns starting at ``seed``."""
        return self._copy(seed=int(seed) % seeds.SEED_RANGE)

    def with_steps(self, steps: np.ndarray) -> RenderModel:
        """The same model with other central-difference steps (along each parameter)."""
        return self._copy(steps=np.asarray(steps, dtype=np.float64), shrunk=True, directions=None)

    def with_reuse(self, reuse: float) -> RenderModel:
        """The same model (sharing its renders and Jacobians) letting a finite-difference
        Jacobian centred within ``reuse`` of every step from θ serve at θ."""
        return self._copy(reuse=float(reuse))

    def with_region(self, region: Region) -> RenderModel:
        """The same model (sharing its renders) rendering only ``region``'s pixels at the
        points it holds, the rest taken from its base render."""
        return self._copy(region=region)

    def with_jacobian(self, jacobian: str) -> RenderModel:
        """The same model with another Jacobian mode (``"fd"`` or ``"ad"``)."""
        return self._copy(jacobian=jacobian)

    def with_point_derivatives(self) -> RenderModel:
        """The same model whose Jacobian is the point samples' own derivative (AD without
        the motion of edges): the render's derivative between sample flips."""
        return self._copy(jacobian="ad", edges=False)

    def with_directions(self, directions: np.ndarray) -> RenderModel:
        """The same model differencing along the columns of ``directions`` (p × p, physical
        units) instead of along each parameter; J = D·directions⁻¹ with D the differences.
        Along a valley the image's own change is then measured, not the small remainder
        of large columns that the FD's curvature error does not cancel."""
        return self._copy(directions=np.array(directions, dtype=np.float64))

    @property
    def _vectors(self) -> np.ndarray:
        """The central differences' half-steps, as columns (physical units)."""
        return np.diag(self.steps) if self.directions is None else self.directions

    def jacobian_at(self, theta: Sequence[float]) -> np.ndarray:
        """d(render)/dθ (n_outputs × n_params), averaged over the model's patterns."""
        return np.mean(self.pattern_jacobians(theta), axis=0)

    def pattern_jacobians(self, theta: Sequence[float]) -> list[np.ndarray]:
        """d(render)/dθ of each sample pattern (by the model's Jacobian mode). A central
        difference over ±h of a pixel-integrated render is the secant of the anti-aliased
        image across that interval, so one centred within :attr:`reuse` (:data:`REUSE`
        unless :meth:`with_reuse` says) of every step from θ serves at θ as well as a new
        one would: the solvers' last small steps and the error bars reuse it instead of
        rendering 2 per parameter and pattern."""
        theta = np.asarray(theta, dtype=np.float64)
        out = []
        for seed in self._seeds():
            key = _key(theta, seed)
            hit = self._jacobians.get(key) or self._nearby_jacobian(theta, seed)
            if hit is None:
                jac = (self._jacobian_ad(theta, seed) if self.jacobian == "ad"
                       else self._jacobian_fd(theta, seed))
                jac.setflags(write=False)
                hit = (theta, seed, jac)
                if len(self._jacobians) >= 2 * max(self.patterns, 4):
                    self._jacobians.popitem(last=False)
            self._jacobians[key] = hit
            self._jacobians.move_to_end(key)
            out.append(hit[2])
        return out

    def _nearby_jacobian(self, theta: np.ndarray, seed: int
                         ) -> tuple[np.ndarray, int, np.ndarray] | None:
        """A finite-difference Jacobian of pattern ``seed`` centred within :attr:`reuse` of
        every step from θ (the nearest), or None."""
        if self.jacobian != "fd" or self.spp == 1 or self.shrunk:
            # AD is the derivative at its point; at pixel centres (1 spp), and over steps
            # shrunk below the sample staircase, the secant jumps whenever an edge crosses
            # a sample at either end of its interval
            return None
        reach = self.reuse * np.max(np.abs(self._vectors), axis=1)
        near = [(float(np.max(np.abs(c - theta) / np.maximum(reach, 1e-300))), (c, s, jac))
                for c, s, jac in self._jacobians.values()
                if s == seed and np.all(np.abs(c - theta) <= reach)]
        return min(near, key=lambda d_hit: d_hit[0])[1] if near else None

    def _jacobian_fd(self, theta: np.ndarray, seed: int) -> np.ndarray:
        """Central differences with one sample pattern on both sides (common random
        numbers), along each parameter or along :attr:`directions`."""
        vectors = self._vectors
        cols = [(self.image(theta + e, seed, keep=False)
                 - self.image(theta - e, seed, keep=False)) / 2.0 for e in vectors.T]
        return np.stack(cols, axis=1) @ np.linalg.inv(vectors)

    def _jacobian_ad(self, theta: np.ndarray, seed: int) -> np.ndarray:
        """Forward-mode AD: one differentiated render for every column, each parameter's
        tangent of the Mitsuba values a central difference of
        :func:`rtfit.translate.mitsuba_values` over :func:`tangent_step` (smooth in the
        parameters), so no second mapping from the scene to Mitsuba is needed."""
        base = self._mitsuba_values(theta)
        offsets = np.diag([tangent_step(t) for t in theta])  # a row per parameter
        slopes = [_slopes(base, self._mitsuba_values(theta + e), self._mitsuba_values(theta - e),
                          e[j]) for j, e in enumerate(offsets)]
        t0 = time.perf_counter()
        deltas = linearise_along(self.mi, self.mi_params, base, slopes)
        images = self.mi_scene.integrator().render_forward_columns(
            self.mi_scene, deltas, spp=self.spp, edges=self.edges,
            # (point derivatives: those of the pattern's own samples)
            seed=self.mi.sample_tea_32(seed, 1)[0] if self.edges else seed)
        cols = [np.asarray(img, dtype=np.float64).reshape(-1) for img in images]
        self._count(t0)
        self._assign(base)  # leave no gradient-tracked values behind
        return np.stack(cols, axis=1)


@dataclasses.dataclass(frozen=True)
class Region:
    """The pixels (flat indices) where renders near ``base`` can differ from its render:
    those where a central difference along some column of the model's half-steps
    changed the image, and their neighbours (:func:`region`). A move Δθ = Σ cⱼ·vⱼ along
    those columns with Σ |cⱼ| ≤ 1 carries every edge no further than one of them does
    (edges move linearly); a point is held within ``REGION_REACH`` of that. ``images``:
    the base's render by seed, kept while the region is."""

    pixels: np.ndarray
    base: np.ndarray
    images: dict[int, np.ndarray] = dataclasses.field(default_factory=dict)

    def holds(self, theta: np.ndarray, vectors: np.ndarray) -> bool:
        c = np.linalg.solve(vectors, np.asarray(theta, dtype=np.float64) - self.base)
        return bool(np.sum(np.abs(c)) <= REGION_REACH)


#: A region holds the points within this fraction of its steps' reach (see :class:`Region`).
REGION_REACH = 0.5


def region(changed: np.ndarray, base: np.ndarray) -> Region:
    """The :class:`Region` of the (H, W) pixels that ``changed`` over the steps at
    ``base`` and of their four neighbours."""
    grown = changed.copy()
    grown[1:] |= changed[:-1]
    grown[:-1] |= changed[1:]
    grown[:, 1:] |= changed[:, :-1]
    grown[:, :-1] |= changed[:, 1:]
    return Region(np.flatnonzero(grown).astype(np.uint32), np.array(base, dtype=np.float64))


def _key(theta: np.ndarray, seed: int) -> bytes:
    return theta.astype(np.float32).tobytes() + seed.to_bytes(8, "little", signed=True)


def _array(value: Any) -> np.ndarray:
    if hasattr(value, "matrix"):  # a transform: its 4×4 matrix
        value = np.asarray(value.matrix)
    return np.atleast_1d(np.asarray(value, dtype=np.float64)).ravel()


def _owned(mi: Any, values: np.ndarray) -> Any:
    """``values`` as an opaque float32 array in Dr.Jit's own memory: an array made from
    NumPy's reads NumPy's memory, whose alignment (and with it the kernels that read it)
    varies from call to call."""
    import drjit as dr

    out = mi.Float(values.astype(np.float32).tolist())
    dr.make_opaque(out)
    return out


#: the step of the tangents' central differences, relative to max(|θ|, 1). Mitsuba's
#: transforms and vertices are float32: each side's rounding (half an ulp of the value)
#: over a step of 1e-6 puts errors of a few per cent into the slope of a sphere's centre
#: or a quad's corner; at 1e-3 they are below 1e-4, and the values are linear in θ
#: (translations, scales, vertices) or smooth (the camera's look-at, its field of view)
TANGENT_STEP = 1e-3


def tangent_step(theta: float) -> float:
    """The central-difference step of θ's Mitsuba values' tangents."""
    return TANGENT_STEP * max(abs(theta), 1.0)


def _slopes(base: dict[str, Any], plus: dict[str, Any], minus: dict[str, Any],
            eps: float) -> dict[str, np.ndarray]:
    """Every value's central difference of ``plus`` and ``minus`` over ``2·eps``."""
    return {key: (_array(plus[key]) - _array(minus[key])) / (2 * eps) for key in base}


def linearise(mi: Any, mi_params: Any, base: dict[str, Any], plus: dict[str, Any],
              minus: dict[str, Any], eps: float) -> Any:
    """:func:`linearise_along` with one tangent, the central difference of ``plus`` and
    ``minus`` over ``2·eps``: returns its δ."""
    return linearise_along(mi, mi_params, base, [_slopes(base, plus, minus, eps)])[0]


def linearise_along(mi: Any, mi_params: Any, base: dict[str, Any],
                    slopes: list[dict[str, np.ndarray]]) -> list[Any]:
    """Put ``v0 + Σⱼ δⱼ·v'ⱼ`` into ``mi_params`` for every value (``v'ⱼ`` its tangent in
    ``slopes[j]``) and return the δⱼ: differentiated variables at 0. Scalars, vectors,
    flat arrays (mesh vertices) and transforms (by the rows of their matrix) are
    linearised; values without a tangent are set as they are."""
    import drjit as dr

    deltas = [mi.Float(0.0) for _ in slopes]
    dr.enable_grad(deltas)
    for key, value in base.items():
        v0 = _array(value)
        terms = [(delta, slope[key]) for delta, slope in zip(deltas, slopes, strict=True)
                 if np.any(slope[key])]
        kind = type(mi_params[key])
        if not terms:
            mi_params[key] = value
        elif kind is mi.Float:
            out = _owned(mi, v0)
            for delta, tangent in terms:
                out = out + delta * _owned(mi, tangent)
            mi_params[key] = out
        else:
            entries = [dr.opaque(mi.Float, float(a)) for a in v0]
            for delta, tangent in terms:
                entries = [x + delta * dr.opaque(mi.Float, float(b))
                           for x, b in zip(entries, tangent, strict=True)]
            mi_params[key] = (kind(mi.Matrix4f([entries[4 * i:4 * i + 4] for i in range(4)]))
                              if hasattr(value, "matrix") else kind(*entries))
    mi_params.update()
    return deltas
