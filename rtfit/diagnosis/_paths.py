"""A coarse class of each pixel's course-rules ray tree, from renders of edited scenes.

Each class is found by one primal render of the scene with its materials replaced
(no hook in the integrator, so it works wherever rtfit renders):

* ``glass``: glass becomes white emissive, mirrors reflect everything (kr 1), every
  other material and the background black: a pixel is lit where its tree reaches glass;
* ``mirror``: the same with the roles of mirror and glass swapped (glass kept);
* ``deep``: the course render cut at depth 2 differs from the full one (rays of depth
  3 or more matter there);
* ``shadowed``: every local material white diffuse (no ambient, no emitters, mirrors at
  kr 1, background black), rendered with shadow rays and without (the integrator's
  ``shadows`` setting): darker with them where a light is hidden from a surface the
  tree meets;
* ``background``: every material white emissive at depth 0: dark where the camera
  ray meets nothing;
* ``direct``: a surface seen directly, reaching no mirror or glass.

A pixel may be in several of ``glass``, ``mirror``, ``deep`` and ``shadowed``;
:data:`PRIORITY` picks the one a difference map shows.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable

import numpy as np

from rtfit import scene as sc
from rtfit.diagnosis._agreement import MIN_AGREEING, TOLERANCE

CLASSES = ("glass", "mirror", "deep", "shadowed", "direct", "background")
#: What each class's pixels do, for "only pixels whose rays …".
WORDS = {
    "glass": "pass through glass",
    "mirror": "reflect in a mirror",
    "deep": "go three or more bounces deep",
    "shadowed": "meet a surface in shadow",
    "direct": "see a surface directly (no mirror or glass)",
    "background": "see the background directly",
}
#: Short names of the classes, for the report.
LABELS = {"glass": "through glass", "mirror": "via mirror", "deep": "deep (3+ bounces)",
          "shadowed": "shadowed", "direct": "direct only", "background": "background"}
#: The class a difference map colours a pixel by, first first.
PRIORITY = ("deep", "glass", "mirror", "shadowed", "direct", "background")
#: Colours of a difference map (linear RGB).
COLOURS = {
    "deep": (1.0, 0.9, 0.0),
    "glass": (0.0, 0.75, 1.0),
    "mirror": (1.0, 0.2, 1.0),
    "shadowed": (0.2, 0.3, 1.0),
    "direct": (1.0, 0.25, 0.1),
    "background": (0.8, 0.8, 0.8),
}
#: Pixels that agree show the course render in grey, this dim.
AGREEING_GREY = 0.3

Render = Callable[..., np.ndarray]


def _black(m: sc.Material) -> sc.Emissive:
    return sc.Emissive(m.name, (0.0, 0.0, 0.0))


def _white(m: sc.Material) -> sc.Emissive:
    return sc.Emissive(m.name, (1.0, 1.0, 1.0))


def _reaches(scene: sc.Scene, target: type, kept: type, render: Render) -> np.ndarray:
    """(H, W) mask of the pixels whose ray tree reaches a ``target`` material, through
    ``kept`` materials (mirrors at kr 1)."""
    def edit(m: sc.Material) -> sc.Material:
        if isinstance(m, target):
            return _white(m)
        if isinstance(m, kept):
            return sc.PerfectSpecular(m.name, (1.0, 1.0, 1.0)) if isinstance(
                m, sc.PerfectSpecular) else m
        return _black(m)

    edited = dataclasses.replace(scene, background=(0.0, 0.0, 0.0),
                                 materials=tuple(edit(m) for m in scene.materials))
    return (render(edited) > 0).any(axis=-1)


def _shadowed(scene: sc.Scene, render: Render) -> np.ndarray:
    """(H, W) mask of the pixels whose tree meets a surface that some light cannot reach."""
    def edit(m: sc.Material) -> sc.Material:
        if isinstance(m, sc.PerfectSpecular):
            return sc.PerfectSpecular(m.name, (1.0, 1.0, 1.0))
        if isinstance(m, sc.SpecularRefraction):
            return m
        if isinstance(m, sc.Emissive):
            return _black(m)
        return sc.Diffuse(m.name, (1.0, 1.0, 1.0))

    lit = dataclasses.replace(scene, background=(0.0, 0.0, 0.0), ambient=(0.0, 0.0, 0.0),
                              materials=tuple(edit(m) for m in scene.materials))
    with np.errstate(invalid="ignore"):
        return (render(lit) < render(lit, shadows=False) - TOLERANCE).any(axis=-1)


def classify(scene: sc.Scene, course: np.ndarray, render: Render) -> dict[str, np.ndarray]:
    """Each class's (H, W) mask for ``scene``; ``course`` is its course render, ``render``
    renders a scene (``render(scene, max_depth=None, shadows=True)``) as ``course`` was."""
    h, w = course.shape[:2]
    none = np.zeros((h, w), dtype=bool)
    types = {type(m) for m in scene.materials}
    glass = (_reaches(scene, sc.SpecularRefraction, sc.PerfectSpecular, render)
             if sc.SpecularRefraction in types else none)
    mirror = (_reaches(scene, sc.PerfectSpecular, sc.SpecularRefraction, render)
              if sc.PerfectSpecular in types else none)
    deep = none
    if scene.max_depth > 2 and types & {sc.SpecularRefraction, sc.PerfectSpecular}:
        cut = render(scene, max_depth=2)
        with np.errstate(invalid="ignore"):
            deep = ~(np.abs(cut - course) <= TOLERANCE).all(axis=-1)
    white = dataclasses.replace(scene, background=(0.0, 0.0, 0.0),
                                materials=tuple(_white(m) for m in scene.materials))
    background = ~(render(white, max_depth=0) > 0).any(axis=-1)
    shadowed = _shadowed(scene, render) if scene.lights else none
    direct = ~(glass | mirror | deep | background)
    return {"glass": glass, "mirror": mirror, "deep": deep, "shadowed": shadowed,
            "direct": direct, "background": background}


def counts(classes: dict[str, np.ndarray], differing: np.ndarray) -> dict[str, int]:
    """How many differing pixels each class holds (a pixel may count in several)."""
    return {name: int(np.count_nonzero(mask & differing)) for name, mask in classes.items()}


def summary(by_class: dict[str, int], total: int) -> str:
    """One line: ``only pixels whose rays pass through glass`` when one class holds every
    differing pixel, else each class's count and share (a pixel may count in several)."""
    if total == 0:
        return "no pixel differs"
    whole = [c for c in CLASSES if by_class.get(c, 0) == total]
    if whole:
        return "only pixels whose rays " + " and ".join(WORDS[c] for c in whole)
    # all but the few pixels whose edges rounding moves (MIN_AGREEING's allowance)
    most = [c for c in CLASSES if by_class.get(c, 0) >= MIN_AGREEING * total]
    if most:
        return (f"all but {total - min(by_class[c] for c in most)} of the {total} differing "
                "pixels' rays " + " and ".join(WORDS[c] for c in most))
    parts = [f"{LABELS[c]} {by_class[c]} ({100 * by_class[c] / total:.0f} %)"
             for c in CLASSES if by_class.get(c, 0)]
    return "by path: " + ", ".join(parts)


def difference_map(classes: dict[str, np.ndarray], differing: np.ndarray,
                   course: np.ndarray) -> np.ndarray:
    """(H, W, 3): differing pixels coloured by their class (:data:`PRIORITY`), the others
    the course render's luminance, dimmed."""
    grey = np.clip(np.nan_to_num(course.astype(np.float64)), 0.0, 1.0) @ (0.2126, 0.7152,
                                                                         0.0722)
    out = np.repeat((AGREEING_GREY * grey)[:, :, None], 3, axis=2)
    left = differing.copy()
    for name in PRIORITY:
        mask = left & classes[name]
        out[mask] = COLOURS[name]
        left &= ~mask
    return out


def write_map(path: str | os.PathLike[str], image: np.ndarray) -> None:
    """Write a difference map as an 8-bit sRGB PNG (atomically, by :mod:`rtfit.imageio`)."""
    from rtfit.imageio import write_image

    write_image(path, image, transfer="srgb")
