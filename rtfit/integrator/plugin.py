"""The ``course`` Mitsuba plugin: its properties, its render entry points, its registration.

The plugin class derives from the current variant's ``mi.SamplingIntegrator``, so it
is built once per variant (:func:`integrator_class`) and :func:`register` registers it
for the current variant.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import drjit as dr
import mitsuba as mi
import numpy as np

from rtfit import _mitsuba
from rtfit.integrator import limits, rules, schedule
from rtfit.integrator.derivative import backward, forward_columns
from rtfit.integrator.frozen import Freezer
from rtfit.integrator.kernel import Kernel, Settings, make_kernel

#: Renders are serialised: one at a time in the process.
_lock = threading.RLock()


@dataclass
class Result:
    """One render: the image (H, W, 3) float32 and the rays it traced."""

    image: np.ndarray
    rays: int  # nearest-hit rays: camera, reflected, refracted
    shadow_rays: int  # visibility tests towards lights


def kernel(settings: Settings, memory: schedule.Memory, scene: mi.Scene, sensor: Any,
           seed: Any, spp: int) -> Kernel:
    """The kernel of one render (warns once when its ray tree can grow very large)."""
    if isinstance(sensor, int):
        sensor = scene.sensors()[sensor]
    if spp == 0:
        spp = sensor.sampler().sample_count()
    seed = int(seed[0] if hasattr(seed, "__len__") else seed)
    K = make_kernel(settings, scene, sensor, seed, spp)
    if rules.depth_limit(settings) != K.D:
        K = K.with_depth(rules.depth_limit(settings), spp)
    camera = rules.camera_rule(K.camera, settings)
    if camera is not K.camera:
        K = dataclasses.replace(K, camera=camera)
    schedule.check_tree(K, memory)
    return K


def _make_class() -> type:
    class CourseIntegrator(mi.SamplingIntegrator):
        """Mitsuba plugin ``course``: the course's ray tracer (:mod:`rtfit.integrator`)."""

        def __init__(self, props: mi.Properties):
            super().__init__(props)
            self.settings = Settings.from_props(props)
            self.memory = schedule.Memory()
            #: primal renders (``render``) replay the kernels recorded for their layout
            self.frozen = Freezer(lambda K: schedule.whole(K)[0])
            self.frozen_subsets = Freezer(schedule.subset)

        # -- Mitsuba's integrator interface ---------------------------------------------
        def render(self, scene: mi.Scene, sensor: Any = 0, seed: Any = 0, spp: int = 0,
                   develop: bool = True, evaluate: bool = True) -> mi.TensorXf:
            with _lock, dr.suspend_grad():
                image = schedule.render(self._kernel(scene, sensor, seed, spp), self.memory,
                                        None, self.frozen)[0]
                # Evaluate now, whatever ``evaluate`` says: the kernel may call into the
                # scene's ray-tracing structures, which must still exist when it runs.
                dr.eval(image)
            return image

        def render_forward(self, scene: mi.Scene, params: Any, sensor: Any = 0,
                           seed: Any = 0, spp: int = 0) -> mi.TensorXf:
            with _lock, dr.resume_grad():
                return forward_columns(self._derivative_kernel(scene, sensor, seed, spp))[0]

        def render_forward_columns(self, scene: mi.Scene, sources: list[Any], sensor: Any = 0,
                                   seed: Any = 0, spp: int = 0,
                                   edges: bool | None = None) -> list[mi.TensorXf]:
            """The image's forward-mode derivative along each of ``sources`` (grad-enabled
            variables at 0 that the scene's parameters depend on), from one render;
            ``edges`` replaces the plugin's setting for it (False: the point samples' own
            derivative)."""
            with _lock, dr.resume_grad():
                K = self._derivative_kernel(scene, sensor, seed, spp)
                if edges is not None and edges != K.settings.edges:
                    K = dataclasses.replace(K, settings=dataclasses.replace(K.settings,
                                                                            edges=edges))
                return forward_columns(K, sources)

        def render_backward(self, scene: mi.Scene, params: Any, grad_in: mi.TensorXf,
                            sensor: Any = 0, seed: Any = 0, spp: int = 0) -> None:
            with _lock, dr.resume_grad():
                backward(self._derivative_kernel(scene, sensor, seed, spp), grad_in)

        def _derivative_kernel(self, scene: mi.Scene, sensor: Any, seed: Any,
                               spp: int) -> Kernel:
            if self.settings.precision != "single":
                raise RuntimeError(f"course: derivative renders are single precision "
                                   f"(precision={self.settings.precision}); render with "
                                   "precision=single")
            if self.settings.mistakes:
                raise RuntimeError("course: derivative renders do not make mistakes (mistakes "
                                   f"{' '.join(sorted(self.settings.mistakes))}); render "
                                   "without them")
            K = self._kernel(scene, sensor, seed, spp)
            schedule.check_edges(K, self.memory)
            return K

        def aov_names(self) -> list[str]:
            return []

        def to_string(self) -> str:
            s = self.settings
            made = f", mistakes={' '.join(sorted(s.mistakes))}" if s.mistakes else ""
            return (f"CourseIntegrator[max_depth={s.max_depth}, fresnel={s.fresnel}, "
                    f"branching={s.branching}, cutoff={s.cutoff}, ray_offset={s.ray_offset}, "
                    f"edges={s.edges}, precision={s.precision}{made}]")

        # -- rtfit's interface --------------------------------------------------------------
        def render_image(self, scene: mi.Scene, sensor: Any = 0, seed: int = 0, spp: int = 0,
                         progress: Callable[[int, int], None] | None = None) -> Result:
            """Render in pieces where the render is large; returns the image and ray counts.

            ``progress(done, total)`` is called after each piece with the samples done so
            far; a ``KeyboardInterrupt`` raised between pieces stops the render.
            """
            with _lock, dr.suspend_grad():
                image, rays, shadows = schedule.render(
                    self._kernel(scene, sensor, seed, spp), self.memory, progress)
                return Result(np.array(image, dtype=np.float32), rays, shadows)

        def render_pixels(self, scene: mi.Scene, pixels: np.ndarray, sensor: Any = 0,
                          seed: int = 0, spp: int = 0) -> np.ndarray:
            """The (n, 3) float32 values of the pixels ``pixels`` (flat indices): those a
            whole render gives them, bit for bit (in pieces of at most
            ``limits.SINGLE_PIECE_SAMPLES`` samples)."""
            with _lock, dr.suspend_grad():
                K = self._kernel(scene, sensor, seed, spp)
                rows = np.asarray(pixels, dtype=np.uint32)
                piece = max(1, limits.SINGLE_PIECE_SAMPLES // (K.spp * K.light_chunks()))
                out = []
                for at in range(0, rows.size, piece):
                    part = rows[at:at + piece]
                    values = self.frozen_subsets(dataclasses.replace(
                        K, rows=mi.UInt32(part), lanes=int(part.size)))
                    dr.eval(values)
                    out.append(np.array(values, dtype=np.float32).reshape(-1, 3))
                return np.concatenate(out) if out else np.zeros((0, 3), np.float32)

        def _kernel(self, scene: mi.Scene, sensor: Any, seed: Any, spp: int) -> Kernel:
            return kernel(self.settings, self.memory, scene, sensor, seed, spp)

    return CourseIntegrator


_CLASSES: dict[str, type] = {}


def integrator_class(variant: str | None = None) -> type:
    """The ``course`` plugin class of ``variant`` (default: the current one)."""
    return _mitsuba.per_variant(_CLASSES, _make_class, "the course integrator", variant)


def register() -> None:
    """Register the ``course`` integrator for the current Mitsuba variant."""
    cls = integrator_class()
    mi.register_integrator("course", lambda props: cls(props))
