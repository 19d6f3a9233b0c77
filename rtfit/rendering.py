"""Render .cfg scenes with the ``course`` integrator: ``render()`` and the reusable ``Renderer``."""

from __future__ import annotations

import functools
import numbers
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from rtfit import modes
from rtfit import scene as sc
from rtfit.errors import ParameterError, RenderError, RtfitError, TranslationError

ProgressCallback = Callable[[int, int], None]
#: Beyond this many lights a scene's lights become one ``course_lights`` table.
LIGHT_TABLE_MIN = 4096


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


MAX_SEED = 2**32 - 1


def as_scene(scene_or_path: sc.Scene | str | os.PathLike) -> sc.Scene:
    """A Scene from a Scene or a .cfg path; RenderError for anything else."""
    if isinstance(scene_or_path, sc.Scene):
        return scene_or_path
    if not isinstance(scene_or_path, str | os.PathLike):
        raise RenderError(f"a scene must be a Scene or the path of a .cfg file, not "
                          f"{type(scene_or_path).__name__}")
    from rtfit.cfg import load_cfg

    return load_cfg(scene_or_path)


def check_spp(spp: Any) -> int:
    """``spp`` as an int >= 1; RenderError for anything else (floats and bools included)."""
    if not sc.is_integer(spp) or int(spp) < 1:
        raise RenderError(f"spp must be an integer >= 1, not {spp!r}")
    return int(spp)


def check_seed(seed: Any) -> int:
    """``seed`` as an int 0..2³²−1; RenderError for anything else (floats and bools included)."""
    if not sc.is_integer(seed) or not 0 <= int(seed) <= MAX_SEED:
        raise RenderError(f"seed must be an integer 0..{MAX_SEED}, not {seed!r}")
    return int(seed)


def _finite_or_raise(key: str, value: Any) -> None:
    """ParameterError unless every number of ``value`` is finite (values that are not
    numbers, such as textures, pass)."""
    if value is None or isinstance(value, str | bytes | bool):
        raise ParameterError(f"{key} must be numbers, not {value!r}")
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, RuntimeError):
        return
    if not np.isfinite(array).all():
        shown = repr(value) if array.size <= 3 else f"{array.size} values, some not finite"
        raise ParameterError(f"{key} must be finite, not {shown}")


def _known_or_raise(params: Any, key: str) -> None:
    """ParameterError naming some of the parameters when ``key`` is not one of them."""
    if key not in params.properties:
        import difflib

        near = difflib.get_close_matches(str(key), list(params.properties), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else " (see Renderer.params.keys())"
        raise ParameterError(f"{key!r} is not a parameter of this scene{hint}")


@functools.cache
def _checked_parameters(base: type) -> type:
    """``mi.SceneParameters`` that refuse unknown keys and, when they are set, values that
    are not finite numbers (ParameterError, one line)."""

    class CheckedParameters(base):  # type: ignore[misc, valid-type]
        __doc__ = base.__doc__

        def __getitem__(self, key: str) -> Any:
            _known_or_raise(self, key)
            return super().__getitem__(key)

        def __setitem__(self, key: str, value: Any) -> None:
            _known_or_raise(self, key)
            _finite_or_raise(key, value)
            super().__setitem__(key, value)

    CheckedParameters.__name__ = CheckedParameters.__qualname__ = base.__name__
    return CheckedParameters


class Renderer:
    """A scene loaded once into Mitsuba for repeated course renders.

    ``params`` (``mi.SceneParameters``) holds the materials' and lights'
    coefficients (``glass.eta``, ``mirror.kr``, ``light0.intensity`` …); change
    them, call ``params.update()``, and render again without recompiling. An
    unknown key, or a value that is not finite numbers (NaN, ±inf, text), is refused
    with a ParameterError.

    Large renders run in pieces (bands of rows, and passes of at most 4096 samples
    per pixel), each a fraction of a second: :meth:`render` reports progress after
    each and a ``KeyboardInterrupt`` stops it between two. The image does not depend
    on how a render was split.

    Scenes with more than :data:`LIGHT_TABLE_MIN` lights hold them as one
    ``course_lights`` table (a few hundred bytes per light instead of a Mitsuba object
    each); their parameters are then ``lights.position`` and ``lights.intensity``
    (flat arrays, three values per light, in file order) instead of one key per light.

    Derivative renders (``mi.render`` with ``dr.forward``/``dr.backward``) include the
    motion of edges across each sample's footprint; ``edges=False`` differentiates the
    point samples alone.

    ``mistakes`` (ids of :mod:`rtfit.integrator.mistakes`, or one space-separated
    string) renders with those common mistakes in place of the course rules (primal
    renders with deterministic branching only). ``precision="double"`` renders in float64
    (primal renders of analytic scenes only; the image is float32). ``prefilter=True``
    reads checkers box-filtered over each sample's cell, carried through mirrors and
    glass, and shares spheres' rims with twin rays (:mod:`rtfit.integrator.primal`;
    primal renders of analytic scenes, single precision): less noise, and an image
    continuous in what moves the checker's borders and the rims.

    Threads: renders are serialised by a process-wide lock in the integrator, so
    two threads may render the same scene or share one ``Renderer``; their renders
    run one after the other. Changing ``params`` while another thread renders is
    not safe.

    Example:
        >>> r = Renderer("scenes/refract.cfg", size=(160, 120))   # doctest: +SKIP
        >>> r.params["glass.eta"] = 1.6; r.params.update()        # doctest: +SKIP
        >>> image = r.render()                                    # doctest: +SKIP
    """

    def __init__(self, scene_or_path: sc.Scene | str | os.PathLike, *, spp: int = 1,
                 fresnel: str = modes.DEFAULT_FRESNEL,
                 branching: str = modes.DEFAULT_BRANCHING,
                 max_depth: int | None = None, variant: str | None = None,
                 size: tuple[int, int] | None = None, cutoff: float = 0.0,
                 ray_offset: str = modes.DEFAULT_RAY_OFFSET, edges: bool = True,
                 mistakes: str | Iterable[str] = (),
                 precision: str = modes.DEFAULT_PRECISION, prefilter: bool = False):
        from rtfit import _mitsuba
        from rtfit.translate import INTEGRATOR_ID, image_size, load, to_mitsuba

        self.spp = check_spp(spp)
        modes.check("precision", precision, modes.PRECISIONS, RenderError)
        if not isinstance(prefilter, bool):
            raise RenderError(f"prefilter must be True or False, not {prefilter!r}")
        if prefilter and precision != modes.DEFAULT_PRECISION:
            raise RenderError(f"prefilter needs precision={modes.DEFAULT_PRECISION}")
        if size is not None:
            size = image_size(size, RenderError)
        if isinstance(cutoff, bool) or not isinstance(cutoff, numbers.Real) or not (
                np.isfinite(cutoff) and cutoff >= 0):
            raise RenderError(f"cutoff must be a finite number >= 0, not {cutoff!r}")
        self.scene = as_scene(scene_or_path)
        self.mi = _mitsuba.mitsuba(variant)
        # the integrator package imports Mitsuba: only once _mitsuba has initialised it
        from rtfit.integrator import mistakes as catalogue

        made = catalogue.parse(mistakes, RenderError)
        try:
            description = to_mitsuba(self.scene, fresnel=fresnel, branching=branching,
                                     max_depth=max_depth, spp=self.spp, size=size,
                                     light_table=len(self.scene.lights) > LIGHT_TABLE_MIN,
                                     ray_offset=ray_offset)
            if cutoff:
                description[INTEGRATOR_ID]["cutoff"] = float(cutoff)
            if not edges:
                description[INTEGRATOR_ID]["edges"] = False
            if made:
                description[INTEGRATOR_ID]["mistakes"] = " ".join(sorted(made))
            if precision != modes.DEFAULT_PRECISION:
                description[INTEGRATOR_ID]["precision"] = precision
            if prefilter:
                description[INTEGRATOR_ID]["prefilter"] = True
            self.mi_scene = load(description)
        except RtfitError:
            raise
        except Exception as exc:  # Mitsuba reports plugin errors as RuntimeError
            raise TranslationError(str(exc).strip().splitlines()[-1]) from None
        self.integrator = self.mi_scene.integrator()
        if precision != modes.DEFAULT_PRECISION or prefilter:
            from rtfit.integrator.kernel import SceneTables, analytic_refusal

            why = analytic_refusal(SceneTables(self.mi_scene, self.integrator.settings.planes),
                                   "prefilter" if prefilter else "precision=double")
            if why is not None:
                raise RenderError(why)
        self.params = self.mi.traverse(self.mi_scene)
        self.params.__class__ = _checked_parameters(type(self.params))
        film = self.mi_scene.sensors()[0].film()
        self.width, self.height = (int(v) for v in film.crop_size())
        self.stats: RenderStats | None = None

    def render_tensor(self, seed: int = 0) -> Any:
        """The image as an evaluated Dr.Jit tensor (H, W, 3) (``mi.render``'s result)."""
        import drjit as dr

        image = self.integrator.render(self.mi_scene, seed=check_seed(seed), spp=self.spp)
        dr.eval(image)
        return image

    def render(self, seed: int = 0, progress: ProgressCallback | None = None) -> np.ndarray:
        """Render and return a linear (H, W, 3) float32 array; sets ``self.stats``.

        ``progress(done, total)`` is called after each piece with the samples done.
        """
        seed = check_seed(seed)
        t0 = time.perf_counter()
        if progress is not None:
            progress(0, self.width * self.height * self.spp)
        result = self.integrator.render_image(self.mi_scene, seed=seed, spp=self.spp,
                                              progress=progress)
        self.stats = RenderStats(time.perf_counter() - t0, result.rays, result.shadow_rays)
        return result.image


def render(scene_or_path: sc.Scene | str | os.PathLike, spp: int = 1,
           fresnel: str = modes.DEFAULT_FRESNEL, branching: str = modes.DEFAULT_BRANCHING,
           max_depth: int | None = None, seed: int = 0,
           variant: str | None = None, size: tuple[int, int] | None = None,
           cutoff: float = 0.0, ray_offset: str = modes.DEFAULT_RAY_OFFSET,
           mistakes: str | Iterable[str] = (),
           precision: str = modes.DEFAULT_PRECISION, prefilter: bool = False) -> np.ndarray:
    """Render a scene with the course integrator.

    Args:
        scene_or_path: a Scene or the path of a .cfg file.
        spp: samples per pixel; 1 shoots through pixel centres, more are stratified
            and box-filtered.
        fresnel: ``"schlick"`` (course default) or ``"exact"``.
        branching: ``"deterministic"`` (both branches at glass) or ``"stochastic"``.
        max_depth: overrides the scene's ``max_depth``.
        seed: seed of the sample positions and stochastic choices, an integer 0..2³²−1.
        variant: Mitsuba variant, ``llvm_ad_rgb`` (default) or ``cuda_ad_rgb``.
        size: ``(width, height)`` overriding the scene's image size.
        cutoff: the integrator's weight cut-off τ (0, the default, is exact): a child
            ray whose weight bound × the scene's largest radiance is below τ returns
            its weight × the background instead; each cut changes a pixel by < τ.
        ray_offset: ``"relative"`` (default) or ``"mitsuba"``: where secondary rays
            start (:mod:`rtfit.integrator`); ``"mitsuba"`` renders as stock Mitsuba does.
        mistakes: ids of common mistakes (:mod:`rtfit.integrator.mistakes`) to make in
            place of the course rules, or one space-separated string; none by default.
        precision: ``"single"`` (default) or ``"double"``: float64 arithmetic in the
            kernel (analytic scenes only).
        prefilter: read checkers box-filtered over each sample's cell and share spheres'
            rims with twin rays (:class:`Renderer`).

    Returns:
        Linear RGB, float32, shape (H, W, 3).
    """
    renderer = Renderer(scene_or_path, spp=spp, fresnel=fresnel, branching=branching,
                        max_depth=max_depth, variant=variant, size=size, cutoff=cutoff,
                        ray_offset=ray_offset, mistakes=mistakes, precision=precision,
                        prefilter=prefilter)
    return renderer.render(seed)
