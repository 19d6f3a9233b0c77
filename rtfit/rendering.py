"""Render .cfg scenes with the ``course`` integrator: ``render()`` and the reusable ``Renderer``."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from rtfit import scene as sc
from rtfit.errors import RenderError, RtfitError, TranslationError

ProgressCallback = Callable[[int, int], None]


@dataclass(frozen=True)
class RenderStats:
    """What the last render cost: wall time and the rays it traced."""

    seconds: float
    rays: int  # nearest-hit rays (camera, reflected, refracted)
    shadow_rays: int  # visibility tests towards lights

    @property
    def total_rays(self) -> int:
        return self.rays + self.shadow_rays

    @property
    def rays_per_second(self) -> float:
        return self.total_rays / self.seconds if self.seconds > 0 else float("nan")


def as_scene(scene_or_path: sc.Scene | str | os.PathLike) -> sc.Scene:
    """A Scene from a Scene or a .cfg path."""
    if isinstance(scene_or_path, sc.Scene):
        return scene_or_path
    from rtfit.cfg import load_cfg

    return load_cfg(scene_or_path)


class Renderer:
    """A scene loaded once into Mitsuba for repeated course renders.

    ``params`` (``mi.SceneParameters``) holds the materials' and lights'
    coefficients (``glass.eta``, ``mirror.kr``, ``light0.intensity`` …); change
    them, call ``params.update()``, and render again without recompiling.

    Example:
        >>> r = Renderer("scenes/refract.cfg", size=(160, 120))   # doctest: +SKIP
        >>> r.params["glass.eta"] = 1.6; r.params.update()        # doctest: +SKIP
        >>> image = r.render()                                    # doctest: +SKIP
    """

    def __init__(self, scene_or_path: sc.Scene | str | os.PathLike, *, spp: int = 1,
                 fresnel: str = "schlick", branching: str = "deterministic",
                 max_depth: int | None = None, variant: str | None = None,
                 size: tuple[int, int] | None = None):
        from rtfit import _mitsuba
        from rtfit.translate import load, to_mitsuba

        if int(spp) < 1:
            raise RenderError(f"spp must be at least 1, not {spp}")
        self.scene = as_scene(scene_or_path)
        self.spp = int(spp)
        self.mi = _mitsuba.mitsuba(variant)
        try:
            self.mi_scene = load(to_mitsuba(
                self.scene, fresnel=fresnel, branching=branching, max_depth=max_depth,
                spp=self.spp, size=size))
        except RtfitError:
            raise
        except Exception as exc:  # Mitsuba reports plugin errors as RuntimeError
            raise TranslationError(str(exc).strip().splitlines()[-1]) from None
        self.integrator = self.mi_scene.integrator()
        self.params = self.mi.traverse(self.mi_scene)
        film = self.mi_scene.sensors()[0].film()
        self.width, self.height = (int(v) for v in film.crop_size())
        self.stats: RenderStats | None = None

    def render_tensor(self, seed: int = 0, count_rays: bool = False) -> Any:
        """The image as an evaluated Dr.Jit tensor (H, W, 3)."""
        import drjit as dr

        self.integrator.count_rays = count_rays
        try:
            image = self.integrator.render(self.mi_scene, seed=seed, spp=self.spp)
            dr.eval(image)
        finally:
            self.integrator.count_rays = False
        return image

    def render(self, seed: int = 0, progress: ProgressCallback | None = None) -> np.ndarray:
        """Render and return a linear (H, W, 3) float32 array; sets ``self.stats``."""
        import drjit as dr

        t0 = time.perf_counter()
        if progress is not None:
            progress(0, 1)
        image = self.render_tensor(seed, count_rays=True)
        rays, shadows = self.integrator.ray_counts
        out = np.array(image, dtype=np.float32)
        seconds = time.perf_counter() - t0
        n_rays = int(dr.sum(rays)[0]) if dr.width(rays) else 0
        n_shadows = int(dr.sum(shadows)[0]) if dr.width(shadows) else 0
        self.integrator.ray_counts = None
        self.stats = RenderStats(seconds, n_rays, n_shadows)
        if progress is not None:
            progress(1, 1)
        return out


def render(scene_or_path: sc.Scene | str | os.PathLike, spp: int = 1, fresnel: str = "schlick",
           branching: str = "deterministic", max_depth: int | None = None, seed: int = 0,
           variant: str | None = None, size: tuple[int, int] | None = None) -> np.ndarray:
    """Render a scene with the course integrator.

    Args:
        scene_or_path: a Scene or the path of a .cfg file.
        spp: samples per pixel; 1 shoots through pixel centres, more are stratified
            and box-filtered.
        fresnel: ``"schlick"`` (course default) or ``"exact"``.
        branching: ``"deterministic"`` (both branches at glass) or ``"stochastic"``.
        max_depth: overrides the scene's ``max_depth``.
        seed: seed of the sample positions and stochastic choices.
        variant: Mitsuba variant, ``llvm_ad_rgb`` (default) or ``cuda_ad_rgb``.
        size: ``(width, height)`` overriding the scene's image size.

    Returns:
        Linear RGB, float32, shape (H, W, 3).
    """
    renderer = Renderer(scene_or_path, spp=spp, fresnel=fresnel, branching=branching,
                        max_depth=max_depth, variant=variant, size=size)
    return np.array(renderer.render_tensor(seed), dtype=np.float32)
