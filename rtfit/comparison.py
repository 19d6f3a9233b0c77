"""Cross-check the course integrator against Mitsuba's stock dielectric and path tracer.

For one scene, the same geometry and camera are rendered four ways:

1. ``course_schlick``: the ``course`` integrator with Schlick Fresnel (the course's rules);
2. ``course_exact``: the ``course`` integrator with the exact Fresnel term (eq. 11);
3. ``stock_dielectric``: Mitsuba's ``path`` with stock ``dielectric``/``conductor``,
   area emitters and a ``constant`` background;
4. ``stock_schlick``: as 3, with rtfit's ``course_schlick_dielectric`` in place of
   ``dielectric``, so that integrator and Fresnel differences can be told apart.

Both sides integrate over the pixel footprint with the same number of samples
(the course side stratified, the stock side independent; both box-filtered), so
edge pixels are no excuse for a difference. Every render is made of ``K``
independent batches (seeds), and each pair is judged from its batch
differences: RMSE, mean and max absolute difference, per-pixel z-scores, the
mean difference against its standard error, and a verdict that follows from
those numbers (see :mod:`rtfit._compare_stats`): "agree within noise", "differs
by less than X at N edge pixels" (a small difference at a few pixels, mostly on
silhouettes and other edges of the noise-free course render, with the images
agreeing elsewhere) or "differs, materially". Only a material difference fails a
pair expected to agree; every pair reports its effect sizes (mean difference,
RMSE, the differing pixels: how many, where, how many on edges, their largest
difference and their image-level effect). ``ray_offset="mitsuba"`` starts the
course side's secondary rays where stock Mitsuba does. ``rtfit bench compare``
measures the false-alarm rate over scenes whose optics agree, and the power
where they do not (reference/bench/RESULTS.md).

Depth: the course traces rays of depth k = 0..D (D = ``max_depth``) and returns
the background for a ray cut off beyond D. Mitsuba's ``max_depth`` counts path
vertices, emission included, so the stock side gets ``max_depth = D + 1`` (the
ray of depth k lands on vertex k + 1) and ``rr_depth = D + 2`` (no Russian
roulette). The report's ``explanations`` quantify, each with a small experiment,
every systematic difference between the two sides:

* ``max_depth_counts_vertices`` — course D ↔ Mitsuba D + 1, measured with the
  background set to 0 at D = 1 (D, D + 1 and D + 2 tried);
* ``depth_cutoff_value`` — a cut-off ray gives the background in the course and
  nothing in Mitsuba; measured at D = 1 with the scene's background, and shown to
  vanish at the comparison depth;
* ``eta_squared_scaling`` — Mitsuba's ``dielectric`` multiplies transmitted
  radiance by η_ti² (it cancels for paths that enter and leave glass; the
  course applies no factor); measured with a camera inside a glass ball;
* ``emitter_black_bsdf`` — an emitter carries a black BSDF in Mitsuba, so it
  reflects nothing, as the course's emissive rule says; measured with the
  scene's emission set to 0;
* ``one_sided_area_emitters`` — Mitsuba's area emitters shine from the front
  only; the course's emissive surfaces from both sides;
* ``pixel_integration`` — what a pixel-centre course render would add to the
  z-scores;
* ``schlick_approximation`` — pair (1, 2) and the F(θ) chart;
* ``local_vs_global_illumination`` — for scenes with diffuse or glossy
  surfaces, which the stock side lights globally (not an agreement test).

On ``scenes/crosscheck.cfg`` the pairs that share their optics, (2) vs (3) and (1) vs
(4), agree within noise, and each experiment measures its difference; the numbers of a
run are in its report (``--json``), and notebook 04 shows one, stored with its outputs.

Example:
    >>> report = compare("scenes/crosscheck.cfg", spp=256, size=(96, 72))  # doctest: +SKIP
    >>> report.pair("course_exact", "stock_dielectric")["verdict"]        # doctest: +SKIP
    'agree within noise'
"""

from __future__ import annotations

import dataclasses
import gc
import os
import pathlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtfit import _atomic, modes, seeds
from rtfit import scene as sc
from rtfit._compare_stats import NONE, Batches, compare_batches, edge_mask, public
from rtfit.errors import CompareError, RtfitError

ProgressCallback = Callable[[str, int, int], None]

LABELS = {
    "course_schlick": "(1) course integrator, Schlick Fresnel",
    "course_exact": "(2) course integrator, exact Fresnel",
    "stock_dielectric": "(3) Mitsuba path + stock dielectric",
    "stock_schlick": "(4) Mitsuba path + course_schlick_dielectric",
}
LOCAL_TYPES = frozenset({"diffuse", "blinn_phong"})
DEFAULT_SPP = 256
DEFAULT_BATCHES = 16
MIN_SAMPLES_PER_BATCH = 4  # what the default number of batches leaves at least
MIN_BATCH_SAMPLES = 2  # what any batch needs (a stratified course batch of 1 is no estimate)
MAX_BATCHES = 1024
_COURSE_SEED = seeds.seed("compare-course")  # batch k: seeds.seed("compare-course", k)
_STOCK_SEED = seeds.seed("compare-stock")


@dataclass
class CompareReport:
    """The result of :func:`compare`, the same data as ``report.json``.

    Attributes:
        scene: the scene's file name (or ``"<scene>"``).
        settings: image size, spp, batches, depths, and what the stock side was given.
        renders: per render: label, seconds, image mean, spp, batches, files.
        pairs: per compared pair: ``a``, ``b``, ``label``, ``expected`` ("agree",
            "differ" or "informational"), the statistics, ``verdict`` and
            ``as_expected`` (None for informational pairs).
        noise_calibration: two halves of the stock render compared with the same rule.
        fresnel: largest Schlick − exact errors per η and side (chart data).
        explanations: every systematic difference, with what was measured.
        files: written files by role (empty when nothing was written).
        ok: no pair expected to agree differs materially (the agreement tests passed).
        surprises: pairs expected to agree that differ materially.
        unresolved: pairs expected to differ whose difference is below the noise at
            this spp (not a failure: more samples would resolve it).
        localised: pairs expected to agree that differ only at a few pixels, mostly
            edge pixels, or by a mean shift, with an image-level effect below the
            material threshold (not a failure; the differing-pixel maps show where).
    """

    scene: str
    settings: dict[str, Any]
    renders: dict[str, dict[str, Any]]
    pairs: list[dict[str, Any]]
    noise_calibration: dict[str, Any]
    fresnel: dict[str, Any]
    explanations: list[dict[str, Any]]
    files: dict[str, Any] = field(default_factory=dict)
    ok: bool = True
    surprises: list[str] = field(default_factory=list)
    unresolved: list[str] = field(default_factory=list)
    localised: list[str] = field(default_factory=list)

    def pair(self, a: str, b: str) -> dict[str, Any]:
        """The entry for pair (a, b) in either order; KeyError if it was not compared."""
        for p in self.pairs:
            if {p["a"], p["b"]} == {a, b}:
                return p
        raise KeyError(f"pair ({a}, {b}) was not compared")

    def explanation(self, key: str) -> dict[str, Any]:
        """The explanation with id ``key``; KeyError if there is none."""
        for e in self.explanations:
            if e["id"] == key:
                return e
        raise KeyError(key)

    def to_dict(self) -> dict[str, Any]:
        return _jsonable(dataclasses.asdict(self))

    def write_json(self, path: str | os.PathLike[str]) -> None:
        """Write the report as JSON, atomically."""
        _write_json(pathlib.Path(path), self.to_dict())


# --- small utilities --------------------------------------------------------------------------


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if np.isfinite(v) else (None if np.isnan(v) else (1e308 if v > 0 else -1e308))
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def _write_json(path: pathlib.Path, data: dict[str, Any]) -> None:
    with _atomic.outputs() as group:
        group.directory(path.parent)
        _atomic.write_json(path, data, ensure_ascii=False, allow_nan=False)


def _load(scene_or_path: sc.Scene | str | os.PathLike[str]) -> sc.Scene:
    if isinstance(scene_or_path, sc.Scene):
        return scene_or_path
    from rtfit.cfg import load_cfg

    return load_cfg(scene_or_path)


def _glass_etas(scene: sc.Scene) -> list[float]:
    used = {o.material for o in scene.objects}
    return sorted({m.eta for m in scene.materials
                   if isinstance(m, sc.SpecularRefraction) and m.name in used})


def _with_background(scene: sc.Scene, rgb: sc.RGB) -> sc.Scene:
    return dataclasses.replace(scene, background=tuple(float(c) for c in rgb))


def _without_emission(scene: sc.Scene) -> sc.Scene:
    mats = tuple(dataclasses.replace(m, radiance=(0.0, 0.0, 0.0),
                                     radiance2=None if m.radiance2 is None else (0.0, 0.0, 0.0))
                 if isinstance(m, sc.Emissive) else m for m in scene.materials)
    return dataclasses.replace(scene, materials=mats)


def _check_stock_scene(scene: sc.Scene, other: sc.Scene) -> None:
    if other.camera != scene.camera or other.image != scene.image:
        raise CompareError("the stock-side scene must have the same camera and image as the scene")
    kinds = [o.kind for o in scene.objects]
    if [o.kind for o in other.objects] != kinds:
        raise CompareError("the stock-side scene must have the same objects as the scene")


# --- rendering --------------------------------------------------------------------------------


class _Progress:
    def __init__(self, callback: ProgressCallback | None):
        self.callback = callback

    def __call__(self, stage: str, done: int, total: int) -> None:
        if self.callback is not None:
            self.callback(stage, done, total)


def _course(scene: sc.Scene, *, fresnel: str, depth: int, spp: int, batches: int,
            size: tuple[int, int], progress: _Progress, stage: str,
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
                image = np.array(renderer.render_tensor(seed=_COURSE_SEED), np.float32)
                progress(stage, batches, batches)
                return Batches(image[None], spp, False), time.perf_counter() - t0
    finally:
        del renderer
        gc.collect()
    return Batches(np.stack(images), spp, True), time.perf_counter() - t0


def _course_centres(scene: sc.Scene, *, fresnel: str, depth: int, size: tuple[int, int],
                    ray_offset: str = "relative") -> Batches:
    """One course render through the pixel centres (1 spp, the course's own reference)."""
    from rtfit.rendering import render

    image = render(scene, spp=1, fresnel=fresnel, max_depth=depth, size=size,
                   ray_offset=ray_offset)
    return Batches(np.asarray(image, np.float32)[None], 1, False)


def _load_stock(mi: Any, scene: sc.Scene, **options: Any) -> Any:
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


def _render_stock(mi: Any, mi_scene: Any, seed: int) -> np.ndarray:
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


def _stock(scene: sc.Scene, *, dielectric: str, depth: int, mitsuba_depth: int, spp: int,
           batches: int, size: tuple[int, int], progress: _Progress, stage: str,
           seed0: int | None = None) -> tuple[Batches, float]:
    """Stock ``path`` renders: ``batches`` independent seeds × ``spp/batches`` samples."""
    from rtfit import _mitsuba

    mi = _mitsuba.mitsuba()
    seed0 = _STOCK_SEED if seed0 is None else seed0
    t0 = time.perf_counter()
    per = spp // batches
    mi_scene = _load_stock(mi, scene, spp=per, max_depth=depth, mitsuba_max_depth=mitsuba_depth,
                           dielectric=dielectric, size=size)
    try:
        images = []
        progress(stage, 0, batches)
        for k in range(batches):
            images.append(_render_stock(mi, mi_scene, seed0 + k))
            progress(stage, k + 1, batches)
    finally:
        del mi_scene
        gc.collect()
    return Batches(np.stack(images), spp, True), time.perf_counter() - t0


# --- experiments for the explanations ---------------------------------------------------------


def _brief(stats: dict[str, Any]) -> dict[str, Any]:
    keys = ("verdict", "difference", "mean_diff", "se_mean", "t_mean", "rmse", "max_abs_diff",
            "fraction_abs_z_gt_3", "expected_fraction_abs_z_gt_3", "bound_fraction_abs_z_gt_3")
    return {k: stats[k] for k in keys if k in stats}


def _eta_squared_experiment(etas: list[float], spp: int, batches: int) -> dict[str, Any]:
    """Camera at the centre of a glass ball in a white sky: stock / Schlick plugin = η²."""
    from rtfit import _mitsuba, schlick_bsdf

    mi = _mitsuba.mitsuba()
    schlick_bsdf.register()
    per = max(spp // batches, 1)
    out = []
    for eta in etas:
        means = {}
        for kind, bsdf in (("stock", {"type": "dielectric", "int_ior": eta, "ext_ior": 1.0}),
                           ("schlick", {"type": schlick_bsdf.PLUGIN_NAME, "eta": eta})):
            scene = mi.load_dict({
                "type": "scene",
                "integrator": {"type": "path", "max_depth": 3, "rr_depth": 4},
                "env": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
                "ball": {"type": "sphere", "radius": 1.0, "bsdf": bsdf},
                "sensor": {"type": "perspective", "fov": 60,
                           "to_world": mi.ScalarTransform4f().look_at(
                               origin=[0, 0, 0], target=[0, 0, 1], up=[0, 1, 0]),
                           "film": {"type": "hdrfilm", "width": 16, "height": 16,
                                    "rfilter": {"type": "box"}},
                           "sampler": {"type": "independent", "sample_count": per}},
            })
            m = np.array([_render_stock(mi, scene, seeds.seed("compare-stock", k))
                          .mean(dtype=np.float64) for k in range(batches)])
            means[kind] = (float(m.mean()), float(m.std(ddof=1) / np.sqrt(batches)))
            del scene
        (s, s_se), (c, c_se) = means["stock"], means["schlick"]
        ratio = s / c
        ratio_se = ratio * float(np.hypot(s_se / s, c_se / c))
        out.append({"eta": eta, "stock_mean": s, "schlick_plugin_mean": c,
                    "ratio": ratio, "ratio_se": ratio_se, "eta_squared": eta * eta,
                    "ratio_minus_eta_squared_in_se": (ratio - eta * eta) / ratio_se
                    if ratio_se > 0 else 0.0})
    gc.collect()
    return {"setup": "camera at the centre of a unit glass ball (every camera ray meets the "
                     "glass head-on, where Schlick's F equals the exact r0), white constant "
                     "sky, path max_depth 3, 16x16 px",
            "results": out}


def _camera_inside(scene: sc.Scene) -> list[float]:
    eye = np.array(scene.camera.eye)
    etas = []
    for o in scene.objects:
        m = scene.material_of(o)
        if isinstance(o, sc.Sphere) and isinstance(m, sc.SpecularRefraction):
            if np.linalg.norm(eye - np.array(o.center)) < o.radius:
                etas.append(m.eta)
    return etas


def _emitters_seen_from_behind(scene: sc.Scene) -> list[str]:
    """Emissive objects whose back the camera sees directly (flat ones facing away, or a
    sphere around the camera)."""
    eye = np.array(scene.camera.eye)
    out = []
    for i, o in enumerate(scene.objects):
        if not isinstance(scene.material_of(o), sc.Emissive):
            continue
        if isinstance(o, sc.Sphere):
            behind = float(np.linalg.norm(eye - np.array(o.center))) < o.radius
        else:
            if isinstance(o, sc.Quad):
                n, p = np.cross(o.edge1, o.edge2), np.array(o.corner)
            elif isinstance(o, sc.Triangle):
                n = np.cross(np.subtract(o.v1, o.v0), np.subtract(o.v2, o.v0))
                p = np.array(o.v0)
            else:
                n, p = np.array(o.normal), np.array(o.point)
            behind = float(np.dot(eye - p, n)) < 0
        if behind:
            out.append(f"object {i + 1} ({o.kind}, material {o.material!r})")
    return out


def _check_stock_expressible(scene: sc.Scene, *, depth: int, mdepth: int,
                             size: tuple[int, int]) -> None:
    """Fail early, with one clear message, for what Mitsuba's stock plugins cannot show."""
    from rtfit import _mitsuba

    behind = _emitters_seen_from_behind(scene)
    if behind:
        raise CompareError(
            f"{behind[0]} is an emitter seen from behind; the course shows emissive surfaces "
            "from both sides, but Mitsuba's area emitters emit from the front only, so the "
            "stock side cannot express it (turn its front towards the camera)")
    mi = _mitsuba.mitsuba()
    try:
        _load_stock(mi, scene, spp=1, max_depth=depth, mitsuba_max_depth=mdepth, size=size)
    finally:
        gc.collect()


# --- the comparison ---------------------------------------------------------------------------


def _whole(name: str, value: Any, low: int, high: int | None = None) -> int:
    """``value`` as an int in low..high, or a CompareError with one line."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low or (
            high is not None and value > high):
        span = f"{low}..{high}" if high is not None else f">= {low}"
        raise CompareError(f"{name} must be an integer {span}, not {value!r}")
    return int(value)


def _settings(spp: Any, batches: Any) -> tuple[int, int]:
    """Samples per pixel (a multiple of the batches) and batches, checked."""
    spp = _whole("spp", spp, 2 * MIN_BATCH_SAMPLES)
    if batches is None:
        k = max(2, min(DEFAULT_BATCHES, spp // MIN_SAMPLES_PER_BATCH))
    else:
        k = _whole("batches", batches, 2, MAX_BATCHES)
    if spp // k < MIN_BATCH_SAMPLES:
        raise CompareError(f"spp {spp} with {k} batches leaves fewer than "
                           f"{MIN_BATCH_SAMPLES} samples per batch: use spp >= "
                           f"{k * MIN_BATCH_SAMPLES} or fewer batches")
    return (spp // k) * k, k


def compare(scene: sc.Scene | str | os.PathLike[str], *, spp: int = DEFAULT_SPP,
            batches: int | None = None, max_depth: int | None = None,
            size: tuple[int, int] | None = None, out_dir: str | os.PathLike[str] | None = None,
            json_path: str | os.PathLike[str] | None = None, allow_no_glass: bool = False,
            experiments: bool = True, stock_scene: sc.Scene | str | os.PathLike[str] | None = None,
            ray_offset: str = "relative",
            progress: ProgressCallback | None = None) -> CompareReport:
    """Render a scene with the course integrator and with Mitsuba's stock plugins, and compare.

    Args:
        scene: a Scene or the path of a .cfg file.
        spp: samples per pixel of every render (course stratified, stock independent),
            at least 4; rounded down to a multiple of ``batches``.
        batches: independent seeds per render for the noise estimate, 2..1024 (default
            16, fewer when ``spp`` is small: at least 4 samples per batch); every batch
            needs at least 2 samples.
        max_depth: the course depth D (default: the scene's); the stock side gets
            Mitsuba ``max_depth`` D + 1.
        size: ``(width, height)`` overriding the scene's image size.
        out_dir: where to write renders (EXR), false-colour differences, maps of the
            differing pixels and the F(θ) chart (PNG) and ``report.json``; nothing is
            written when None. The files appear together at the end
            (``rtfit._atomic.outputs``): a failure or an interrupt replaces none of them.
        json_path: where to write the JSON report (default ``out_dir/report.json``).
        allow_no_glass: compare a scene without glass (the Fresnel pairs are then void).
        experiments: run the small experiments that quantify each systematic difference.
        stock_scene: render the stock side from this scene instead (same camera and
            objects), e.g. with a different η, to see the verdict fail.
        ray_offset: where the course integrator starts secondary rays: ``"relative"``
            (rtfit's rule) or ``"mitsuba"`` (stock Mitsuba's, which removes that
            difference between the two sides; :mod:`rtfit.integrator`).
        progress: ``callback(stage, done, total)`` called as batches finish.

    Returns:
        The :class:`CompareReport` (also written as JSON when a path is given).

    Raises:
        CompareError: no glass in the scene, a scene the stock plugins cannot express,
            or unusable settings.
        CfgError: the .cfg file does not parse.
    """
    from rtfit._compare_figures import fresnel_summary

    spp, k = _settings(spp, batches)
    modes.check("ray_offset", ray_offset, modes.RAY_OFFSETS, CompareError)
    scene = _load(scene)
    name = scene.filename or "<scene>"
    stock_side = scene if stock_scene is None else _load(stock_scene)
    if stock_scene is not None:
        _check_stock_scene(scene, stock_side)
    types = scene.material_types
    etas = _glass_etas(scene)
    if not etas and not allow_no_glass:
        raise CompareError(
            f"{name} has no glass (specular_refraction) object, so the Fresnel comparisons are "
            "empty; pass allow_no_glass=True (--allow-no-glass) to compare the integrators alone")
    if not scene.objects:
        raise CompareError(f"{name} has no objects to compare")
    depth = (scene.max_depth if max_depth is None
             else _whole("max_depth", max_depth, 0, sc.MAX_DEPTH))
    if size is None:
        size = (scene.image.width, scene.image.height)
    try:
        w, h = size
    except (TypeError, ValueError):
        raise CompareError(f"size must be (width, height), not {size!r}") from None
    size = (_whole("width", w, 1, 1 << 14), _whole("height", h, 1, 1 << 14))
    mdepth = depth + 1
    local = bool(types & LOCAL_TYPES)
    prog = _Progress(progress)

    _check_stock_expressible(stock_side, depth=depth, mdepth=mdepth, size=size)

    # --- the four renders, and the course's own pixel-centre images ---
    renders: dict[str, Batches] = {}
    seconds: dict[str, float] = {}
    centres = {f"course_{f}": _course_centres(scene, fresnel=f, depth=depth, size=size,
                                              ray_offset=ray_offset)
               for f in ("schlick", "exact")}
    for fresnel in ("schlick", "exact"):
        key = f"course_{fresnel}"
        renders[key], seconds[key] = _course(scene, fresnel=fresnel, depth=depth, spp=spp,
                                             batches=k, size=size, progress=prog, stage=key,
                                             ray_offset=ray_offset)
    for dielectric, key in (("stock", "stock_dielectric"), ("schlick", "stock_schlick")):
        renders[key], seconds[key] = _stock(stock_side, dielectric=dielectric, depth=depth,
                                            mitsuba_depth=mdepth, spp=spp, batches=k, size=size,
                                            progress=prog, stage=key)
    # Edge pixels: steps in the noise-free pixel-centre render (silhouettes, checker edges,
    # and what mirrors and glass show of them).
    edges = edge_mask(centres["course_exact"].mean)

    # --- pairs ---
    integrator_expectation = "informational" if local else "agree"
    pair_specs = [
        ("course_exact", "stock_dielectric", integrator_expectation,
         "integrators, both with exact Fresnel"),
        ("course_schlick", "stock_schlick", integrator_expectation,
         "integrators, both with Schlick Fresnel"),
        ("course_schlick", "course_exact", "differ" if etas else "agree",
         "Schlick approximation error, course integrator (pixel-centre renders: no noise)"),
        ("stock_schlick", "stock_dielectric", "differ" if etas else "agree",
         "Schlick approximation error, path tracer"),
        ("course_schlick", "stock_dielectric", "informational" if local else
         ("differ" if etas else "agree"), "the course's rules against physically based"),
    ]
    pairs: list[dict[str, Any]] = []
    raw: dict[tuple[str, str], dict[str, Any]] = {}
    for a, b, expected, label in pair_specs:
        deterministic = a.startswith("course") and b.startswith("course")
        st = compare_batches(*((centres[a], centres[b]) if deterministic
                               else (renders[a], renders[b])), edges=edges)
        raw[(a, b)] = st
        entry = {"a": a, "b": b, "label": label, "expected": expected, **public(st)}
        if deterministic:
            entry["images"] = "1-spp pixel-centre renders, the course's own reference images"
            entry["pixel_integrated"] = _brief(compare_batches(renders[a], renders[b],
                                                               edges=edges))
        entry["as_expected"] = (None if expected == "informational" else
                                st["difference"] != "material" if expected == "agree" else
                                st["difference"] != NONE)
        pairs.append(entry)
    calibration = _noise_calibration(renders["stock_dielectric"], edges)

    # --- explanations ---
    pair_main = raw[("course_exact", "stock_dielectric")]
    explanations = _explanations(scene, stock_side, etas=etas, depth=depth, mdepth=mdepth,
                                 spp=spp, batches=k, size=size, local=local,
                                 experiments=experiments, pair_main=pair_main,
                                 pair_schlick=raw[("course_schlick", "course_exact")],
                                 renders=renders, centres=centres, progress=prog,
                                 ray_offset=ray_offset)

    settings = {
        "size": list(size), "spp": spp, "batches": k, "samples_per_batch": spp // k,
        "course_max_depth": depth, "mitsuba_max_depth": mdepth, "mitsuba_rr_depth": mdepth + 1,
        "ray_offset": ray_offset,
        "course": "course integrator, deterministic branching, spp stratified samples per "
                  f"pixel (jittered per seed), box filter, ray_offset {ray_offset}",
        "stock": "Mitsuba path, independent sampler, box filter; dielectric int_ior = eta, "
                 "ext_ior = 1; mirrors as conductor (material none) x kr; emissive as black "
                 "diffuse + area emitter; background as constant emitter",
        "scene_kind": "local_illumination" if local else "specular_only",
        "glass_etas": etas,
        "stock_scene": None if stock_scene is None else (stock_side.filename or "<scene>"),
        "edge_pixels": {"fraction": float(edges.mean()),
                        "rule": "a step of more than 10 % of the 99th percentile to a "
                                "4-neighbour in the course_exact pixel-centre render"},
    }
    render_info = {
        key: {"label": LABELS[key], "seconds": seconds[key], "mean": float(b.mean.mean()),
              "spp": b.spp, "batches": b.count, "stochastic": b.stochastic}
        for key, b in renders.items()
    }
    surprises = [f"{p['a']} vs {p['b']}: expected to agree, verdict {p['verdict']}"
                 for p in pairs if p["as_expected"] is False and p["expected"] == "agree"]
    unresolved = [f"{p['a']} vs {p['b']}: expected to differ, but {p['verdict']} at {spp} spp"
                  for p in pairs if p["as_expected"] is False and p["expected"] == "differ"]
    localised = [f"{p['a']} vs {p['b']}: {p['verdict']}" for p in pairs
                 if p["expected"] == "agree" and p["difference"] in ("localised", "small")]
    report = CompareReport(
        scene=name, settings=settings, renders=render_info, pairs=pairs,
        noise_calibration=calibration, fresnel=fresnel_summary(), explanations=explanations,
        ok=not surprises, surprises=surprises, unresolved=unresolved, localised=localised)
    with _atomic.outputs():  # every file appears when all are written, or none does
        if out_dir is not None:
            _write_outputs(report, pathlib.Path(out_dir), renders, centres, raw)
        if json_path is not None or out_dir is not None:
            path = (pathlib.Path(json_path) if json_path is not None
                    else pathlib.Path(out_dir) / "report.json")  # type: ignore[arg-type]
            report.files["report"] = str(path)
            report.write_json(path)
    return report


def _noise_calibration(stock: Batches, edges: np.ndarray) -> dict[str, Any]:
    """The stock render's two halves compared with the same rule (at least 2 batches each)."""
    what = ("stock_dielectric batches 1..K/2 against K/2+1..K: the same estimator, so any "
            "difference found is a false alarm of the statistics")
    if stock.count < 4:
        return {"what": what, "verdict": None,
                "note": f"not measured: {stock.count} batches make halves of fewer than 2"}
    a_half, b_half = stock.halves()
    calib = public(compare_batches(a_half, b_half, edges=edges))
    return {"what": what, **calib,
            "excess_ratio": (calib["fraction_abs_z_gt_3"] / calib["expected_fraction_abs_z_gt_3"]
                             if calib.get("expected_fraction_abs_z_gt_3") else None)}


def _explanations(scene: sc.Scene, stock_side: sc.Scene, *, etas: list[float], depth: int,
                  mdepth: int, spp: int, batches: int, size: tuple[int, int], local: bool,
                  experiments: bool, pair_main: dict[str, Any], pair_schlick: dict[str, Any],
                  renders: dict[str, Batches], centres: dict[str, Batches],
                  progress: _Progress, ray_offset: str) -> list[dict[str, Any]]:
    from rtfit._compare_figures import fresnel_summary

    out: list[dict[str, Any]] = []
    k = batches
    esize = (max(16, size[0] // 2), max(12, size[1] // 2))
    espp = max(k * MIN_SAMPLES_PER_BATCH, (spp // 2 // k) * k)
    bg = tuple(scene.background)
    d_e = 1  # a depth where truncation matters everywhere the glass or mirror is seen

    def course_e(s: sc.Scene, d: int, stage: str) -> Batches:
        return _course(s, fresnel="exact", depth=d, spp=espp, batches=k, size=esize,
                       progress=progress, stage=stage, ray_offset=ray_offset)[0]

    def stock_e(s: sc.Scene, d: int, m: int, stage: str, dielectric: str = "stock") -> Batches:
        return _stock(s, dielectric=dielectric, depth=d, mitsuba_depth=m, spp=espp, batches=k,
                      size=esize, progress=progress, stage=stage)[0]

    # Depth counting and the cut-off value.
    counting: dict[str, Any] = {
        "id": "max_depth_counts_vertices",
        "title": "Mitsuba's max_depth counts path vertices: course depth D is Mitsuba D + 1",
        "text": ("The course traces rays of depth k = 0..D; the ray of depth k ends on path "
                 "vertex k + 1, where Mitsuba's path tracer adds emission while depth < "
                 "max_depth. So Mitsuba needs max_depth = D + 1 (and rr_depth > max_depth, "
                 "or Russian roulette adds noise). With the background set to 0 (so that "
                 "the cut-off value cannot differ), course D = 1 agrees with Mitsuba 2 only; "
                 "Mitsuba 1 misses the last ray and Mitsuba 3 adds one the course never "
                 "traces."),
        "setting": {"course_max_depth": depth, "mitsuba_max_depth": mdepth,
                    "rr_depth": mdepth + 1},
    }
    cutoff: dict[str, Any] = {
        "id": "depth_cutoff_value",
        "title": "A cut-off ray gives the background in the course, nothing in Mitsuba",
        "text": ("In the course (scenes/README.md §2.1), a ray beyond the depth limit "
                 "returns the background colour; Mitsuba ends the path with no "
                 "contribution. The difference is background x (throughput of the cut-off "
                 "rays); it is large at a small depth, vanishes when the background is black, "
                 "and at the comparison depth it is bounded by the main pair's mean "
                 "difference."),
        "comparison_depth_pair": _brief(pair_main),
    }
    if experiments:
        black = _with_background(scene, (0.0, 0.0, 0.0))
        black_stock = _with_background(stock_side, (0.0, 0.0, 0.0))
        c0 = course_e(black, d_e, "experiment: depth counting, course")
        measured = {}
        for m in (d_e, d_e + 1, d_e + 2):
            st = compare_batches(c0, stock_e(black_stock, d_e, m,
                                             f"experiment: depth counting, Mitsuba {m}"))
            measured[f"course_{d_e}_vs_mitsuba_{m}"] = _brief(st)
        counting["measured"] = {"background": [0.0, 0.0, 0.0], "size": list(esize),
                                "spp": espp, **measured}
        if any(bg):
            c_bg = course_e(scene, d_e, "experiment: cut-off value, course")
            s_bg = stock_e(stock_side, d_e, d_e + 1, "experiment: cut-off value, Mitsuba")
            cutoff["measured"] = {
                "size": list(esize), "spp": espp, "course_max_depth": d_e,
                "mitsuba_max_depth": d_e + 1,
                "with_scene_background": _brief(compare_batches(c_bg, s_bg)),
                "with_black_background": measured[f"course_{d_e}_vs_mitsuba_{d_e + 1}"],
            }
        else:
            cutoff["measured"] = {"note": "the scene's background is black: no difference"}
    out += [counting, cutoff]

    # η² radiance scaling.
    inside = _camera_inside(scene)
    eta2: dict[str, Any] = {
        "id": "eta_squared_scaling",
        "title": "Mitsuba's dielectric scales transmitted radiance by eta^2; the course does not",
        "text": ("In radiance mode the stock dielectric multiplies a transmitted path's weight "
                 "by eta_ti^2 (1/eta^2 entering glass, eta^2 leaving it). A path that enters "
                 "and leaves glass equally often gets a factor 1; only paths that end inside "
                 "glass (a camera or an emitter inside it) keep eta^2. The course rule and "
                 "course_schlick_dielectric apply no factor."),
        "effect_on_this_scene": (
            f"the camera is inside glass of eta {inside}: the stock side is eta^2 brighter"
            if inside else "none: the camera is outside all glass, so the factors cancel on "
                           "every path that reaches an emitter or the background"),
    }
    if experiments and etas:
        eta2["measured"] = _eta_squared_experiment(etas, spp=max(espp, 256), batches=k)
    out.append(eta2)

    # The emitters' black BSDF.
    black_bsdf: dict[str, Any] = {
        "id": "emitter_black_bsdf",
        "title": "Emitters carry a black BSDF in Mitsuba: they reflect nothing",
        "text": ("A Mitsuba shape with an area emitter and no BSDF gets a black diffuse one "
                 "(rtfit's stock translation gives it explicitly), so light arriving at an "
                 "emitter is absorbed: the same as the course rule, where an emissive hit "
                 "returns its radiance and traces nothing further."),
    }
    if experiments and any(isinstance(m, sc.Emissive) for m in scene.materials):
        dark = _without_emission(scene)
        c_dark = _course_centres(dark, fresnel="exact", depth=depth, size=esize,
                                 ray_offset=ray_offset).mean
        s_dark = stock_e(_without_emission(stock_side), depth, mdepth,
                         "experiment: emitters off, Mitsuba").mean
        zero = np.all(c_dark == 0, axis=2)
        core = zero.copy()  # pixels whose 3x3 neighbourhood is all zero in the course render
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                core &= np.roll(np.roll(zero, dy, axis=0), dx, axis=1)
        core[[0, -1], :] = False
        core[:, [0, -1]] = False
        black_bsdf["measured"] = {
            "setup": "the scene with every emissive radiance set to 0, background kept",
            "pixels_dark_in_course": int(core.sum()),
            "max_stock_radiance_there": float(s_dark[core].max()) if core.any() else 0.0,
            "mean_stock_radiance_elsewhere": float(s_dark[~core].mean()) if (~core).any()
            else 0.0,
        }
    out.append(black_bsdf)

    out.append({
        "id": "one_sided_area_emitters",
        "title": "Mitsuba's area emitters shine from the front only",
        "text": ("In the course (scenes/README.md §2.5), emissive surfaces show their "
                 "radiance from both sides; a Mitsuba area emitter is black from behind. A "
                 "scene whose camera sees an emitter from behind is refused; one seen from "
                 "behind only through a mirror or glass would show as a difference there."),
        "effect_on_this_scene": "none: every emitter faces the camera",
    })

    # Pixel integration.
    st_c = compare_batches(centres["course_exact"], renders["stock_dielectric"],
                           edges=pair_main["_edges"])
    out.append({
        "id": "pixel_integration",
        "title": "Both sides integrate over the pixel; a pixel-centre render would not match",
        "text": ("The course's 1-spp render shoots through pixel centres; the stock render "
                 "averages over the pixel (box filter). Edges (object rims, checker edges, "
                 "the refracted backdrop) then differ by far more than the noise, so the "
                 "course side is rendered with the same spp, stratified, instead."),
        "measured": {"pixel_centre_course_vs_stock": _brief(st_c),
                     "pixel_integrated_course_vs_stock": _brief(pair_main)},
    })

    out.append({
        "id": "schlick_approximation",
        "title": "Schlick's approximation with the incident-side cosine",
        "text": ("Schlick's F uses c = cos(theta) on the incident side (handout eq. 12). "
                 "Entering glass it errs by at most a few 1e-2; leaving glass it "
                 "underestimates F badly near the critical angle, where the exact F rises to "
                 "1 (standard Schlick would use the transmitted-side cosine there). Pair "
                 "(course_schlick, course_exact) shows the image-space effect without noise."),
        "measured": {"course_schlick_vs_course_exact": _brief(pair_schlick),
                     "fresnel_max_errors": fresnel_summary()},
    })

    if local:
        out.append({
            "id": "local_vs_global_illumination",
            "title": "Local illumination (course) against global illumination (path tracer)",
            "text": ("Diffuse and glossy surfaces end a course path with the local model "
                     "(ambient + diffuse + Blinn-Phong from point lights with hard shadows, no "
                     "light through glass); the path tracer lights them globally: "
                     "interreflections, light through glass and from mirrors (caustics are "
                     "missed by point lights seen through delta surfaces), sky light from the "
                     "background, no ambient term. Stock point lights fall off as 1/r^2; for "
                     "falloff 'none' the intensity is scaled by r^2 at the look-at point. "
                     "Blinn-Phong is approximated by roughplastic (Beckmann, alpha = "
                     "sqrt(2/(shininess+2))). This is a difference to look at, not an "
                     "agreement test."),
            "measured": {"course_exact_vs_stock_dielectric": _brief(pair_main)},
        })
    return out


def _write_outputs(report: CompareReport, out: pathlib.Path, renders: dict[str, Batches],
                   centres: dict[str, Batches], raw: dict[tuple[str, str], dict[str, Any]]) -> None:
    from rtfit._compare_figures import (
        difference_figure,
        differing_pixels_figure,
        fresnel_chart,
        montage,
    )
    from rtfit.errors import require_matplotlib
    from rtfit.imageio import write_image

    require_matplotlib()  # before anything is written
    with _atomic.outputs() as group:
        group.directory(out)
    files: dict[str, Any] = {"renders": {}, "standard_errors": {}, "differences": {},
                             "differing_pixels": {}}
    for key, b in renders.items():
        path = out / f"{key}.exr"
        write_image(path, b.mean.astype(np.float32))
        files["renders"][key] = path.name
        if b.stochastic:
            path = out / f"{key}_se.exr"
            write_image(path, b.se.astype(np.float32))
            files["standard_errors"][key] = path.name
    for key, b in centres.items():
        path = out / f"{key}_centres.exr"
        write_image(path, b.mean.astype(np.float32))
        files["renders"][f"{key}_centres"] = path.name
    montage(out / "renders.png", {k: b.mean for k, b in renders.items()}, LABELS)
    files["montage"] = "renders.png"
    for entry in report.pairs:
        a, b = entry["a"], entry["b"]
        st = raw[(a, b)]
        path = out / f"diff_{a}__{b}.png"
        title = (f"{LABELS[a]}  minus  {LABELS[b]}\n{entry['label']}: {entry['verdict']} "
                 f"(expected: {entry['expected']})")
        difference_figure(path, title, st["_abs_diff"], st["_z"], st["_diff"])
        entry["figure"] = path.name
        files["differences"][f"{a}__{b}"] = path.name
        path = out / f"differing_{a}__{b}.png"
        differing_pixels_figure(path, f"{a} vs {b}: {entry['verdict']}",
                                centres["course_exact"].mean, st["_differing"], st["_edges"])
        entry["differing_pixels_figure"] = path.name
        files["differing_pixels"][f"{a}__{b}"] = path.name
    fresnel_chart(out / "fresnel.png")
    files["fresnel_chart"] = "fresnel.png"
    report.fresnel["chart"] = "fresnel.png"
    report.files.update(files)
    report.files["directory"] = str(out)
