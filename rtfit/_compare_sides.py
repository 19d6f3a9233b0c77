"""The two sides of a comparison: the course integrator's and stock Mitsuba's renders of a
scene, in independent batches (:class:`rtfit._compare_stats.Batches`), with progress.
"""

from __future__ import annotations

import dataclasses
import gc
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from rtfit import scene as sc
from rtfit import seeds
from rtfit._compare_stats import Batches
from rtfit.errors import CompareError, RtfitError

ProgressCallback = Callable[[str, int, int], None]
COURSE_SEED = seeds.seed("compare-course")  # batch k: seeds.seed("compare-course", k)
STOCK_SEED = seeds.seed("compare-stock")


def with_background(scene: sc.Scene, rgb: sc.RGB) -> sc.Scene:
    return dataclasses.replace(scene, background=tuple(float(c) for c in rgb))


def without_emission(scene: sc.Scene) -> sc.Scene:
    mats = tuple(dataclasses.replace(m, radiance=(0.0, 0.0, 0.0),
                                     radiance2=None if m.radiance2 is None else (0.0, 0.0, 0.0))
                 if isinstance(m, sc.Emissive) else m for m in scene.materials)
    return dataclasses.replace(scene, materials=mats)


class Progress:
    def __init__(self, callback: ProgressCallback | None):
        self.callback = callback

    def __call__(self, stage: str, done: int, total: int) -> None:
        if self.callback is not None:
            self.callback(stage, done, total)


def course(scene: sc.Scene, *, fresnel: str, depth: int, spp: int, batches: int,
            size: tuple[int, int], progress: Progress, stage: str,
            ray_offset: str = "relative") -> tuple[Batches, float]:
    """Course renders: ``batches`` seeds × ``spp/batches`` stratified samples each."""
    from rtfit.rendering import Renderer

    t0 = time.perf_counter()
    per = spp // batches
    renderer = None
    try:
        renderer = Renderer(scene, spp=per, fresnel=fresnel, branching="deterministic",
                            max_depth=depth, size=size, ray_offset=ray_offset)
        images = []
        progress(stage, 0, batches)
        for k in range(batches):
            seed = seeds.seed("compare-course", k)
            images.append(np.array(renderer.render_tensor(seed=seed), np.float32))
            progress(stage, k + 1, batches)
            if k == 1 and np.array_equal(images[0], images[1]):
                # Sample positions do not depend on the seed: one render is the whole estimate.
                renderer = Renderer(scene, spp=spp, fresnel=fresnel, branching="deterministic",
                                    max_depth=depth, size=size, ray_offset=ray_offset)
                image = np.array(renderer.render_tensor(seed=COURSE_SEED), np.float32)
                progress(stage, batches, batches)
                return Batches(image[None], spp, False), time.perf_counter() - t0
    finally:
        del renderer
        gc.collect()
    return Batches(np.stack(images), spp, True), time.perf_counter() - t0


def course_centres(scene: sc.Scene, *, fresnel: str, depth: int, size: tuple[int, int],
                    ray_offset: str = "relative") -> Batches:
    """One course render through the pixel centres (1 spp, the course's own reference)."""
    from rtfit.rendering import render

    image = render(scene, spp=1, fresnel=fresnel, max_depth=depth, size=size,
                   ray_offset=ray_offset)
    return Batches(np.asarray(image, np.float32)[None], 1, False)


def load_stock(mi: Any, scene: sc.Scene, **options: Any) -> Any:
    """The scene in Mitsuba's stock plugins (``to_mitsuba_stock(scene, **options)``), loaded
    with Russian roulette off; a CompareError with one line where they cannot express it."""
    from rtfit.translate import to_mitsuba_stock

    try:
        d = to_mitsuba_stock(scene, **options)
        d["integrator"]["rr_depth"] = options["mitsuba_max_depth"] + 1  # no Russian roulette
        return mi.load_dict(d)
    except RtfitError as exc:
        raise CompareError(f"the stock plugins cannot express this scene: {exc}") from None
    except Exception as exc:  # Mitsuba reports plugin errors as RuntimeError
        msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
        raise CompareError(f"the stock plugins cannot express this scene: {msg}") from None


def render_stock(mi: Any, mi_scene: Any, seed: int) -> np.ndarray:
    """``mi.render`` of a stock scene as a float32 array.

    Mitsuba's sampling integrators take SIGINT for themselves while they render (they
    wind down and log a coloured warning on standard output): the warning is held back
    (log level Error during the render), and an interrupt Mitsuba caught is raised as
    the KeyboardInterrupt it is.
    """
    logger = mi.logger()
    level = logger.log_level()
    logger.set_log_level(mi.LogLevel.Error)
    try:
        try:
            image = np.array(mi.render(mi_scene, seed=seed), np.float32)
        except RuntimeError:
            if mi_scene.integrator().should_stop():
                raise KeyboardInterrupt from None
            raise
    finally:
        logger.set_log_level(level)
    if mi_scene.integrator().should_stop():
        raise KeyboardInterrupt
    return image


def stock(scene: sc.Scene, *, dielectric: str, depth: int, mitsuba_depth: int, spp: int,
           batches: int, size: tuple[int, int], progress: Progress, stage: str,
           seed0: int | None = None) -> tuple[Batches, float]:
    """Stock ``path`` renders: ``batches`` independent seeds × ``spp/batches`` samples."""
    from rtfit import _mitsuba

    mi = _mitsuba.mitsuba()
    seed0 = STOCK_SEED if seed0 is None else seed0
    t0 = time.perf_counter()
    per = spp // batches
    mi_scene = load_stock(mi, scene, spp=per, max_depth=depth, mitsuba_max_depth=mitsuba_depth,
                           dielectric=dielectric, size=size)
    try:
        images = []
        progress(stage, 0, batches)
        for k in range(batches):
            images.append(render_stock(mi, mi_scene, seed0 + k))
            progress(stage, k + 1, batches)
    finally:
        del mi_scene
        gc.collect()
    return Batches(np.stack(images), spp, True), time.perf_counter() - t0
