"""Diagnose a student's image of a scene: the course rules, or which common mistakes.

:func:`diagnose` renders the scene by the course rules at one sample per pixel centre
(as a course program does) and compares the image with it pixel by pixel, within
what the file can hold (:mod:`rtfit.diagnosis._agreement`: float rounding, or half a
code of an 8-bit image's transfer). The verdict is one of:

* ``"matches"``: the image agrees with the course rules;
* ``"mistakes"``: it agrees with a render that makes one catalogued mistake
  (:mod:`rtfit.integrator.mistakes`), or else two at once, named in ``mistakes``;
* ``"unrelated"``: neither the course rules nor any variant comes near (most pixels
  differ and the values hardly correlate): an image of another scene;
* ``"unexplained"``: none of the above.

Every variant's effect is reported: the share of the pixels that differ from the
course rules that it explains, and the RMS difference after it. A mistake that makes
the tracer ill-conditioned (weights that grow level by level, up to 32× per level
when the normal is not flipped inside glass) cannot be rendered to TOLERANCE in
float32: where its float32 render's rounding spread (:meth:`Variants.spread`) is wide
at more pixels than the agreement lets differ (:meth:`Variants.ill_conditioned`),
it and every pair with it (but acne's, judged by its pattern) are rendered in double
precision (the course plugin's ``precision="double"``, as the student's program
computes), on scenes whose shapes the kernel intersects itself. A variant that does
not explain the image at TOLERANCE is judged again within its own rounding spread,
where that is wide at few enough pixels (in double, that of the scene's float32
values, which matters only where values grow huge). Variants that do not change the
scene's render (glass mistakes without glass) are not tried in pairs, nor are pairs
the renderer refuses.

Pairs are tried when no single mistake explains the image, and otherwise those that
add a mistake to an explaining single (one that changes nothing there gives the same
image; in a large image each is first compared on a grid of its pixels, SCREEN_STEP).
Of the candidates that explain it, the fewest mistakes is named (then the one judged
within its spread at the fewest pixels, then the closest); another one is reported as
explaining it equally well (``ties``) when it explains it as it is, or, with a named one
judged within its spread (or by acne's pattern) too, when it nearly does within its
own (TIE_MARGIN) and both render the same (:meth:`Variants.same_rules`); one that
matches so but renders otherwise is reported as not ruled out (``possible``). Acne
(``ray-offset-missing``) is judged by the pattern of the pixels it changes
(ACNE_SPECKLE), last: on top of a
single mistake whose render (as it is) explains by its values more of the image than
acne alone does, by more than the agreement's allowance, the one that leaves the fewest
pixels to acne; else alone. Acne on top of another single that leaves to acne no more
pixels than the named one, give or take that allowance, ties with it: where a mistake
shows only where acne shows too (glass whose every ray may meet the surface it leaves),
the image cannot tell whether it is there.

Differing pixels are grouped by a coarse class of their course ray tree
(:mod:`rtfit.diagnosis._paths`).

A batch (a list of images of one scene, a teacher's class) shares every render that
does not depend on the image (:class:`Variants`): the course render, each mistake's
and each pair's, made once and only when some image needs it, and the path classes.

Example:
    >>> import rtfit
    >>> d = rtfit.diagnose("student.png", "scenes/refract.cfg")   # doctest: +SKIP
    >>> d.verdict, d.mistakes                                      # doctest: +SKIP
    ('mistakes', ('eta-not-inverted',))
    >>> [d.verdict for d in rtfit.diagnose(["a.png", "b.png"], "scenes/refract.cfg")]
    ['matches', 'mistakes']                                        # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import os
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtfit import modes
from rtfit.diagnosis import _paths, _tree
from rtfit.diagnosis._agreement import MIN_AGREEING, TOLERANCE, Observed, observe
from rtfit.errors import ImageError, RtfitError

__all__ = ["Diagnosis", "Candidate", "Variants", "diagnose", "map_names", "VERDICTS",
           "TOLERANCE", "MIN_AGREEING", "UNRELATED_AGREEING", "UNRELATED_CORRELATION",
           "MAX_WIDENED", "TIE_MARGIN", "SPREAD_SAFETY", "SPREAD_ULPS", "ACNE_SPECKLE",
           "SCREEN_STEP", "SCREEN_MARGIN", "SCREEN_PIXELS"]

VERDICTS = ("matches", "mistakes", "unexplained", "unrelated")
#: An image is unrelated when no candidate makes more than this share of its pixels agree…
UNRELATED_AGREEING = 0.5
#: … and none correlates with it more than this (a shifted or mirrored camera of the
#: same scene still correlates; another scene does not).
UNRELATED_CORRELATION = 0.5
#: Each glass η of a variant's render is moved by this many float32 ulps (relative),
#: once up and once down, to see how far float32 rounding moves the render: a change
#: at the rounding level that changes no rule.
SPREAD_ULPS = (4, -4)
#: The tolerance grows by this multiple of the largest move: two samples of rounding's
#: effect understate its range where the weights grow up to 32× per level.
SPREAD_SAFETY = 16
#: A variant is judged within its spread only where the spread widens the tolerance at
#: no more than this share of the pixels: the image must then agree at TOLERANCE with
#: at least MIN_AGREEING − MAX_WIDENED (59 %) of it, more than UNRELATED_AGREEING, so a
#: variant whose render is rounding noise at most pixels explains nothing.
MAX_WIDENED = 0.4
#: A pair that might tie with a matching single is compared in full only if it agrees at
#: MIN_AGREEING − SCREEN_MARGIN of every SCREEN_STEP-th pixel, both ways, where those
#: are at least SCREEN_PIXELS: the share on such a grid is within a few 0.001 of the
#: whole image's (a region's area, sampled on a grid), far inside the margin.
SCREEN_STEP = 4
SCREEN_MARGIN = 0.05
SCREEN_PIXELS = 10_000
#: A candidate judged within its rounding spread at more pixels than the agreement lets
#: differ ties with a named one judged so too only where it agrees with the image at
#: MIN_AGREEING − TIE_MARGIN (and gives the image the named one's rules give).
TIE_MARGIN = 0.05
#: Acne (``ray-offset-missing``) is judged by where the image differs: at least this
#: share of the differing pixels must have a 4-neighbour that agrees. Acne's, in rtfit's
#: float32 and the C++ program's float64 alike, are isolated or in small clusters; a
#: mistaken rule's fill regions, whose edges hold a smaller share.
ACNE_SPECKLE = 0.3


@dataclass(frozen=True)
class Candidate:
    """One render compared with the image: the course rules (no mistakes) or a variant."""

    mistakes: tuple[str, ...]
    agreeing: float  # share of the image's pixels it explains
    explained: float  # share of the pixels differing from the course rules it explains
    rms: float  # RMS difference from the image
    correlation: float
    changes: bool  # its render differs from the course rules' (at some pixel)
    widened: float = 0.0  # share of the pixels judged within its rounding spread

    def matches(self) -> bool:
        return self.agreeing >= MIN_AGREEING

    def to_json(self) -> dict[str, Any]:
        return {"mistakes": list(self.mistakes), "agreeing": self.agreeing,
                "explained": self.explained, "rms": self.rms,
                "correlation": self.correlation, "changes_render": self.changes,
                "widened": self.widened}


@dataclass
class Diagnosis:
    """What :func:`diagnose` found (see the module docstring)."""

    verdict: str
    mistakes: tuple[str, ...]
    #: share of the differing pixels the named mistakes explain; without a verdict
    #: "mistakes", the most any mistake or pair explains (None: the image matches)
    explained: float | None
    size: tuple[int, int]
    image: str
    kind: str  # "float", "8-bit", "16-bit"
    fresnel: str
    differing: int  # pixels that differ from the course rules
    rms_before: float
    rms_after: float
    candidates: list[Candidate]
    #: other sets of mistakes whose renders explain the image as well (verdict
    #: "mistakes"): on this scene they give the same image within what the file holds
    ties: list[tuple[str, ...]] = field(default_factory=list)
    #: other sets of mistakes that explain the image within their rounding spread or by
    #: acne's pattern, as the named one does, but render otherwise (verdict
    #: "mistakes"): the pixels so judged cannot rule them out
    possible: list[tuple[str, ...]] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)  # mistake id -> why not tried
    paths: dict[str, int] = field(default_factory=dict)  # class -> differing pixels in it
    path_summary: str = ""
    #: (x, y) of the first differing pixel, row by row, whose 8 neighbours differ too
    #: (the first differing pixel where no such pixel exists)
    first_differing: tuple[int, int] | None = None
    #: there: the image's value and the course rules' (linear, or code/N of an integer
    #: image; None for a value that is not finite, as JSON has no NaN)
    first_values: tuple[list[float | None], list[float | None]] | None = None
    tree: list[_tree.Node] = field(default_factory=list)  # its course ray tree (unexplained)
    files: dict[str, str] = field(default_factory=dict)
    #: renders made for this image (in a batch, not those an earlier image made) and
    #: their seconds; the seconds of its whole diagnosis (renders, comparisons, map)
    renders: int = field(default=0, compare=False)
    render_seconds: float = field(default=0.0, compare=False)
    seconds: float = field(default=0.0, compare=False)

    @property
    def explanations(self) -> list[tuple[str, ...]]:
        """Every equally good explanation, the named one first (none unless the verdict
        is "mistakes")."""
        return [self.mistakes, *self.ties] if self.verdict == "mistakes" else []

    @property
    def pixels(self) -> int:
        return self.size[0] * self.size[1]

    def to_json(self) -> dict[str, Any]:
        return {
            "verdict": self.verdict, "mistakes": list(self.mistakes),
            "explanations": [list(m) for m in self.explanations],
            "possible": [list(m) for m in self.possible],
            "explained": self.explained, "image": self.image, "kind": self.kind,
            "size": list(self.size), "fresnel": self.fresnel,
            "tolerance": {"value": TOLERANCE, "min_agreeing": MIN_AGREEING},
            "differing_pixels": self.differing, "rms_before": self.rms_before,
            "rms_after": self.rms_after,
            "first_differing": list(self.first_differing) if self.first_differing else None,
            "first_values": ({"image": self.first_values[0], "course": self.first_values[1]}
                             if self.first_values else None),
            "tree": [n.to_json() for n in self.tree],
            "paths": self.paths, "path_summary": self.path_summary,
            "candidates": [c.to_json() for c in self.candidates],
            "skipped": self.skipped, "files": self.files,
            "renders": self.renders, "render_seconds": self.render_seconds,
            "seconds": self.seconds,
        }

    def lines(self) -> list[str]:
        """The report, as the command line prints it."""
        w, h = self.size
        head = f"{self.image}: {w}x{h} {self.kind}"
        if self.verdict == "matches":
            return [f"{head}: matches the course rules"]
        share = self.differing / self.pixels
        out = [f"{head}: {self.differing} pixels ({100 * share:.1f} %) differ from the course "
               f"rules, RMS {self.rms_before:.3g}"]
        if self.verdict == "mistakes" and self.ties:
            from rtfit.integrator.mistakes import BY_PATTERN

            named = next(c for c in self.candidates if c.mistakes == self.mistakes)
            if named.widened <= 1 - MIN_AGREEING:
                why = "the same image within what the file holds on this scene"
            elif set(self.mistakes) & BY_PATTERN:
                why = ("the same image on this scene but for the acne, judged by where it "
                       "shows")
            else:
                why = (f"at {100 * named.widened:.0f} % of the pixels rounding cannot tell "
                       "these renders apart, and elsewhere they render the same")
            out.append("  explained equally by " + " or by ".join(
                " + ".join(m) for m in self.explanations) + f": {why}")
            out.append(f"  {' + '.join(self.mistakes)} (the fewest mistakes) explains "
                       f"{100 * self.explained:.1f} % of the differing pixels, "
                       f"RMS {self.rms_before:.3g} -> {self.rms_after:.3g}")
        elif self.verdict == "mistakes":
            out.append(f"  explained by {' + '.join(self.mistakes)}: "
                       f"{100 * self.explained:.1f} % of the differing pixels, "
                       f"RMS {self.rms_before:.3g} -> {self.rms_after:.3g}")
        if self.possible:
            out.append("  not ruled out, as the pixels judged within rounding or by acne's "
                       "pattern hide how they differ: "
                       + " or ".join(" + ".join(m) for m in self.possible))
        if self.verdict == "unrelated":
            out.append("  unrelated: neither the course rules nor any catalogued mistake "
                       "comes near; an image of another scene?")
        elif self.verdict == "unexplained":
            out.append("  unexplained: no catalogued mistake, alone or in pairs, explains it")
        if self.path_summary:
            out.append(f"  where: {self.path_summary}")
        singles = sorted((c for c in self.candidates if len(c.mistakes) == 1
                          and c.changes and c.explained >= 0.005), key=lambda c: -c.explained)
        if singles and self.verdict != "unrelated" and len(self.mistakes) != 1:
            out.append("  alone, each mistake explains: " + ", ".join(
                f"{c.mistakes[0]} {100 * c.explained:.0f} %" for c in singles[:5]))
        if self.first_differing is not None and self.verdict != "mistakes":
            x, y = self.first_differing
            line = f"  first differing pixel: x={x}, y={y}"
            if self.first_values:
                seen, course = (", ".join("NaN" if v is None else f"{v:.4g}" for v in vs)
                                for vs in self.first_values)
                line += f": image {seen}, course rules {course}"
            out.append(line)
            if self.tree:
                out.append("  its ray tree by the course rules:")
                out += [f"    {n.line()}" for n in self.tree]
        return out


def _finite_or_none(values: np.ndarray) -> list[float | None]:
    return [float(v) if np.isfinite(v) else None for v in values]


def _inside(mask: np.ndarray) -> np.ndarray:
    """``mask`` without the pixels that have a neighbour (of 8) outside it, where any
    remain: a lone differing pixel is usually an edge that rounding moved."""
    padded = np.pad(mask, 1, constant_values=False)
    h, w = mask.shape
    inner = mask.copy()
    for dy in range(3):
        for dx in range(3):
            inner &= padded[dy:dy + h, dx:dx + w]
    return inner if inner.any() else mask


def _size_check(observed: Observed, scene: Any) -> None:
    want = (scene.image.width, scene.image.height)
    if observed.size != want:
        raise ImageError(f"{observed.source}: image is {observed.size[0]}x{observed.size[1]}, "
                         f"but the scene's image statement is {want[0]}x{want[1]}")


class Variants:
    """The renders of one scene that images are compared with, each made once.

    One :class:`~rtfit.rendering.Renderer` per scene (the course plugin's settings
    replaced per render; Dr.Jit caches the kernels). :meth:`render` keeps each set of
    mistakes' render (and a refusal), in double precision where float32 does not
    resolve it (:meth:`double`), :meth:`classes` the path classes; ``count`` and
    ``seconds`` say how many renders were made and how long they took.
    """

    def __init__(self, scene: Any, fresnel: str) -> None:
        self.scene = scene
        self.fresnel = fresnel
        self.count = 0
        self.seconds = 0.0
        self._loaded: dict[int, tuple[Any, Any, Any]] = {}  # id(scene) -> (scene, R, settings)
        self._renders: dict[tuple[tuple[str, ...], str], np.ndarray | Exception] = {}
        self._changes: dict[tuple[str, ...], bool] = {}
        self._spreads: dict[tuple[tuple[str, ...], str], np.ndarray | None] = {}
        self._backgrounds: dict[tuple[str, ...], np.ndarray] = {}
        self._ill: dict[str, bool] = {}
        self._classes: dict[str, np.ndarray] | None = None

    def draw(self, s: Any = None, made: tuple[str, ...] = (), max_depth: int | None = None,
             shadows: bool = True, eta_ulps: int = 0, precision: str = "single") -> np.ndarray:
        """``s`` (default: the scene) rendered with the mistakes ``made`` (not kept), each
        η moved by ``eta_ulps`` float32 ulps (relative), in ``precision``."""
        from rtfit.rendering import Renderer

        s = self.scene if s is None else s
        t0 = time.perf_counter()
        try:
            if id(s) not in self._loaded:
                r = Renderer(s, fresnel=self.fresnel)
                self._loaded[id(s)] = (s, r, r.integrator.settings)
            _, r, settings = self._loaded[id(s)]
            depth = settings.max_depth if max_depth is None else max_depth
            r.integrator.settings = dataclasses.replace(
                settings, mistakes=frozenset(made), max_depth=depth, shadows=shadows,
                precision=precision)
            if not eta_ulps:
                return r.render()
            etas = {k: float(r.params[k][0]) for k in _eta_keys(r)}
            try:
                for k, eta in etas.items():
                    r.params[k] = eta * (1 + eta_ulps * 2.0 ** -23)
                r.params.update()
                return r.render()
            finally:
                for k, eta in etas.items():
                    r.params[k] = eta
                r.params.update()
        finally:
            self.count += 1
            self.seconds += time.perf_counter() - t0

    def render(self, made: tuple[str, ...] = ()) -> np.ndarray:
        """The scene with the mistakes ``made``, rendered once: in double precision where
        one of them is ill-conditioned (:meth:`ill_conditioned`) and the scene's shapes
        allow it (:meth:`double`), else in single.

        Raises:
            RtfitError, ValueError: the course plugin refuses them (again at every call).
        """
        key = tuple(sorted(made))
        return self._render(key, "double" if self.double(key) else "single")

    def _render(self, key: tuple[str, ...], precision: str) -> np.ndarray:
        """The render of the (sorted) mistakes ``key`` in ``precision``, made once."""
        at = (key, precision)
        if at not in self._renders:
            try:
                self._renders[at] = self.draw(made=key, precision=precision)
            except (RtfitError, ValueError) as exc:
                self._renders[at] = exc
        picture = self._renders[at]
        if isinstance(picture, Exception):
            raise picture
        return picture

    def double(self, made: tuple[str, ...]) -> bool:
        """Whether :meth:`render` renders the mistakes ``made`` in double precision: one
        of them is ill-conditioned and the course plugin renders them so (not on a scene
        whose shapes need Embree). Never with acne among them: where acne shows follows
        how each hit rounds, and in double it would show nearer where the student's
        program shows it than in the float32 renders of acne's other pairs, which
        :func:`_diagnose_one` weighs against it by the pixels they leave to its pattern."""
        from rtfit.integrator.mistakes import BY_PATTERN

        key = tuple(sorted(made))
        if set(key) & BY_PATTERN or not any(self.ill_conditioned(m) for m in key):
            return False
        try:
            self._render(key, "double")
        except (RtfitError, ValueError):
            try:
                self._render(key, "single")
            except (RtfitError, ValueError):  # refused in either: the refusal
                return True
            return False
        return True

    def changes(self, made: tuple[str, ...]) -> bool:
        """Whether the mistakes ``made`` change the scene's render (at some pixel)."""
        key = tuple(sorted(made))
        if key not in self._changes:
            with np.errstate(invalid="ignore"):
                self._changes[key] = bool(key) and not (
                    np.abs(self.render(key) - self.render()) <= TOLERANCE).all()
        return self._changes[key]

    def spread(self, made: tuple[str, ...], precision: str | None = None
               ) -> np.ndarray | None:
        """How far float32 rounding can move the render with the mistakes ``made`` in
        ``precision`` (default: :meth:`render`'s), value by value: the largest move of
        two renders with each η moved by :data:`SPREAD_ULPS` (the second only where the
        first widens the tolerance anywhere; a value that turns NaN moves infinitely),
        once per set of mistakes and precision. In single precision that is the
        rounding of every step; in double, that of the scene's float32 values (the
        student's program reads them in double), which matters where values are huge.
        None for a scene without glass (nothing to move)."""
        key = tuple(sorted(made))
        if precision is None:
            precision = "double" if self.double(key) else "single"
        if (key, precision) not in self._spreads:
            picture = self._render(key, precision)
            _, r, _ = self._loaded[id(self.scene)]
            spread = None
            if _eta_keys(r):
                spread = np.zeros_like(picture)
                for ulps in SPREAD_ULPS:
                    other = self.draw(made=key, eta_ulps=ulps, precision=precision)
                    with np.errstate(invalid="ignore"):
                        move = np.where(np.isnan(picture) & np.isnan(other), 0.0,
                                        np.nan_to_num(np.abs(other - picture), nan=np.inf))
                    spread = np.maximum(spread, move)
                    if not (SPREAD_SAFETY * spread > TOLERANCE).any():
                        break
            self._spreads[(key, precision)] = spread
        return self._spreads[(key, precision)]

    def ill_conditioned(self, mistake: str) -> bool:
        """Whether float32 does not resolve the render with ``mistake`` alone: its
        rounding spread (:meth:`spread`) widens the tolerance at more pixels than the
        agreement lets differ. Its renders, and those of pairs with it, are then made in
        double precision (:meth:`render`). False for a mistake the plugin refuses, and
        for one judged by the pattern of the pixels it changes (acne)."""
        from rtfit.integrator.mistakes import BY_PATTERN

        if mistake in BY_PATTERN:  # judged by where it shows, not by its values
            return False
        if mistake not in self._ill:
            try:
                spread = self.spread((mistake,), "single")
            except (RtfitError, ValueError):
                spread = None
            self._ill[mistake] = spread is not None and float(
                (SPREAD_SAFETY * spread > TOLERANCE).any(axis=-1).mean()) > 1 - MIN_AGREEING
        return self._ill[mistake]

    def same_rules(self, a: tuple[str, ...], b: tuple[str, ...]) -> bool:
        """Whether the mistakes ``a`` and ``b`` give this scene the same image: their
        renders agree at MIN_AGREEING of the pixels within TOLERANCE (False when the
        plugin refuses one)."""
        if tuple(sorted(a)) == tuple(sorted(b)):
            return True
        try:
            x, y = self.render(a), self.render(b)
        except (RtfitError, ValueError):
            return False
        with np.errstate(invalid="ignore"):
            close = (np.abs(x - y) <= TOLERANCE) | (np.isnan(x) & np.isnan(y))
        return bool(close.all(axis=-1).mean() >= MIN_AGREEING)

    def surface(self, made: tuple[str, ...] = ()) -> np.ndarray:
        """(H, W) mask of the pixels whose camera ray meets a surface, with the camera
        mistakes among ``made`` (every other mistake leaves the camera rays alone)."""
        from rtfit.integrator.mistakes import CAMERA

        key = tuple(sorted(set(made) & CAMERA))
        if key not in self._backgrounds:
            if not key:
                self._backgrounds[key] = ~self.classes()["background"]
            else:
                white = dataclasses.replace(self.scene, background=(0.0, 0.0, 0.0),
                                            materials=tuple(_paths._white(m)
                                                            for m in self.scene.materials))
                self._backgrounds[key] = (self.draw(white, made=key, max_depth=0) > 0
                                          ).any(axis=-1)
        return self._backgrounds[key]

    def speckle(self, made: tuple[str, ...]) -> float:
        """:func:`_speckle` of the pixels where the mistakes ``made`` change the render."""
        with np.errstate(invalid="ignore"):
            close = (np.abs(self.render(made) - self.render()) <= TOLERANCE) | (
                np.isnan(self.render(made)) & np.isnan(self.render()))
        return _speckle(~close.all(axis=-1))

    def classes(self) -> dict[str, np.ndarray]:
        """Each path class's (H, W) mask (:func:`rtfit.diagnosis._paths.classify`)."""
        if self._classes is None:
            self._classes = _paths.classify(
                self.scene, self.render(),
                lambda s, max_depth=None, shadows=True: self.draw(s, max_depth=max_depth,
                                                                   shadows=shadows))
        return self._classes


def _speckle(mask: np.ndarray) -> float:
    """The share of ``mask``'s pixels that have a 4-neighbour outside it (0 when empty)."""
    n = np.count_nonzero(mask)
    if not n:
        return 0.0
    padded = np.pad(mask, 1, constant_values=False)
    h, w = mask.shape
    inner = mask.copy()
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        inner &= padded[dy:dy + h, dx:dx + w]
    return float(np.count_nonzero(mask & ~inner)) / n


def _eta_keys(renderer: Any) -> list[str]:
    """The scene parameters that are a glass material's η."""
    return [k for k in renderer.params.keys() if k.endswith(".eta")]


def _same(variants: Variants, a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    """Whether the mistakes ``a`` and ``b`` give the same image: the same mistakes judged
    by their pattern, and the rest the same rules (:meth:`Variants.same_rules`)."""
    from rtfit.integrator.mistakes import BY_PATTERN

    if set(a) & BY_PATTERN != set(b) & BY_PATTERN:
        return False
    return variants.same_rules(tuple(m for m in a if m not in BY_PATTERN),
                               tuple(m for m in b if m not in BY_PATTERN))


def _ranked(matching: list[Candidate], candidates: list[Candidate], variants: Variants
            ) -> tuple[Candidate, list[tuple[str, ...]]]:
    """The explanation named among the ``matching`` candidates, and the ``candidates``
    that tie with it: the fewest mistakes, then the least share judged within a
    rounding spread (or by a pattern), then the smallest RMS difference is named.

    A candidate that matches as it is (judged within its spread, or by a pattern, at no
    more pixels than the agreement's allowance) ties. One judged so at more pixels ties
    only with a named one judged so too, when it agrees with the image at MIN_AGREEING
    − TIE_MARGIN and its mistakes give the image the named ones give (:func:`_same`):
    where rounding hides the difference, a wide tolerance would let rules that differ
    explain the image."""
    def widened(c: Candidate) -> bool:
        return c.widened > 1 - MIN_AGREEING

    named = min(matching, key=lambda c: (len(c.mistakes), c.widened, c.rms))
    ties, possible = [], []
    for c in sorted(candidates, key=lambda c: (len(c.mistakes), c.rms)):
        if c is named or not c.mistakes or not c.changes:
            continue
        if not widened(c):
            tie = c.matches()
        else:
            tie = (widened(named) and c.agreeing >= MIN_AGREEING - TIE_MARGIN
                   and _same(variants, c.mistakes, named.mistakes))
            if not tie and widened(named) and c.matches():
                possible.append(c.mistakes)
        if tie:
            ties.append(c.mistakes)
    return named, ties, possible


def _diagnose_one(observed: Observed, variants: Variants, ids: tuple[str, ...],
                  want_map: bool) -> tuple[Diagnosis, np.ndarray | None]:
    """The diagnosis of one image, and (``want_map``) its difference map."""
    from rtfit.integrator import mistakes as catalogue

    t0, renders0, seconds0 = time.perf_counter(), variants.count, variants.seconds
    scene, fresnel = variants.scene, variants.fresnel
    course = variants.render()
    agree0 = observed.agrees(course)
    differing = ~agree0
    n_diff = int(np.count_nonzero(differing))

    def candidate(made: tuple[str, ...], picture: np.ndarray,
                  widen: np.ndarray | None = None) -> Candidate:
        ok = observed.agrees(picture, widen)
        explained = (float(np.count_nonzero(ok & differing)) / n_diff) if n_diff else 1.0
        widened = 0.0 if widen is None else float(
            (widen > TOLERANCE).any(axis=-1).mean())
        return Candidate(made, float(ok.mean()), explained, observed.rms(picture),
                         observed.correlation(picture), variants.changes(made), widened)

    def within_spread(c: Candidate, picture: np.ndarray) -> Candidate:
        """``c`` judged again within its render's rounding spread (:meth:`Variants.
        spread`), where that can make it match and widens the tolerance at few enough
        pixels."""
        if (c.matches() or not c.changes or c.agreeing < MIN_AGREEING - MAX_WIDENED
                or c.mistakes[0] in catalogue.BY_PATTERN):  # acne: by_pattern
            return c
        spread = variants.spread(c.mistakes)
        if spread is None:
            return c
        widen = SPREAD_SAFETY * spread
        if (widen > TOLERANCE).any(axis=-1).mean() > MAX_WIDENED:
            return c
        return candidate(c.mistakes, picture, widen)

    def by_pattern(c: Candidate) -> Candidate:
        """``c`` (``ray-offset-missing``) judged by where the image differs, not by how:
        where secondary rays meet the surface they leave depends on how the hit point
        rounds, so float32 and a float64 program show acne at different pixels, each
        at a pixel's own value. It explains the pixels that differ from the course
        rules when nearly all of them (MIN_AGREEING) lie where the camera ray meets a
        surface, and they are speckle: at least ACNE_SPECKLE of them have a 4-neighbour
        that agrees (a mistaken rule changes whole regions), as rtfit's acne render's
        do on this scene."""
        surface = ~variants.classes()["background"]
        inside = differing & surface
        if not (np.count_nonzero(inside) >= MIN_AGREEING * n_diff
                and _speckle(differing) >= ACNE_SPECKLE
                and variants.speckle(c.mistakes) >= ACNE_SPECKLE):
            return c
        ok = agree0 | inside
        return dataclasses.replace(c, agreeing=float(ok.mean()),
                                   explained=float(np.count_nonzero(inside)) / n_diff,
                                   widened=float(surface.mean()))

    @functools.cache
    def left_alone() -> float:
        """The share of the pixels that acne alone leaves to its pattern: those that
        neither the course rules' render nor rtfit's acne render explains."""
        acne = next(iter(catalogue.BY_PATTERN))
        return float((differing & ~observed.agrees(variants.render((acne,)))).mean())

    def by_pattern_on(c: Candidate, pattern: str) -> Candidate | None:
        """The mistake ``pattern`` (acne) on top of the single ``c``, as :func:`by_pattern`
        judges it alone, with ``c``'s render in place of the course rules'. A pixel is
        explained by its value where the image agrees with ``c``'s render or with rtfit's
        render of the two (where acne's rounding happens to agree); the rest are left to
        the pattern: nearly all must lie where ``c``'s camera rays meet a surface, and be
        speckle. None otherwise. Its ``rms`` is ``c``'s; its ``widened`` the share left to
        the pattern (:func:`beats_pattern` says whether that names it)."""
        try:
            both = variants.render((pattern, *c.mistakes))
        except (RtfitError, ValueError):
            return None
        ok = observed.agrees(variants.render(c.mistakes)) | observed.agrees(both)
        off = ~ok
        surface = variants.surface(c.mistakes)
        inside = off & surface
        if not (np.count_nonzero(inside) >= MIN_AGREEING * np.count_nonzero(off)
                and _speckle(off) >= ACNE_SPECKLE
                and variants.speckle((pattern,)) >= ACNE_SPECKLE):
            return None
        agree = ok | inside
        explained = float(np.count_nonzero(agree & differing)) / n_diff
        return Candidate(tuple(sorted((pattern, *c.mistakes))), float(agree.mean()), explained,
                         c.rms, c.correlation, True, float(off.mean()))

    def beats_pattern(pair: Candidate) -> bool:
        """Whether acne on top of a mistake (:func:`by_pattern_on`) leaves fewer pixels to
        the pattern than acne alone does (the course rules' render or acne's explaining
        the rest), by more than the agreement's allowance: only then is the mistake
        under it named."""
        return pair.widened < left_alone() - (1 - MIN_AGREEING)

    def pattern_ties(named: Candidate, pairs: list[Candidate]) -> list[tuple[str, ...]]:
        """With acne named (alone or on top of a mistake): the others of acne on top of a
        single (:func:`by_pattern_on`) that leave to the pattern no more pixels than the
        named one does, give or take the agreement's allowance. Their renders differ
        only where acne shows in the image (or at fewer pixels than that allowance): the
        image cannot tell them apart."""
        left = named.widened if len(named.mistakes) == 2 else left_alone()
        return [p.mistakes for p in sorted(pairs, key=lambda p: p.widened)
                if p.mistakes != named.mistakes and p.widened <= left + (1 - MIN_AGREEING)]

    sample = observed.sampled(SCREEN_STEP, SCREEN_PIXELS)

    def may_match(made: tuple[str, ...], picture: np.ndarray) -> bool:
        """Whether a possible tie can match: not when it agrees at fewer than
        MIN_AGREEING − SCREEN_MARGIN of every SCREEN_STEP-th pixel (both ways), where
        those are at least SCREEN_PIXELS."""
        if sample is None:
            return True
        s = picture[::SCREEN_STEP, ::SCREEN_STEP]
        return float(sample.agrees(s).mean()) >= MIN_AGREEING - SCREEN_MARGIN

    base = candidate((), course)
    candidates = [base]
    skipped: dict[str, str] = {}
    found: Candidate | None = base if base.matches() else None
    ties: list[tuple[str, ...]] = []
    possible: list[tuple[str, ...]] = []
    patterned_pairs: list[Candidate] = []  # acne on top of a single, by_pattern_on
    if found is None:
        singles = []
        for m in ids:
            if m in catalogue.SCHLICK and fresnel != "schlick":
                skipped[m] = "alters Schlick's F (the image is diagnosed with exact Fresnel)"
                continue
            c = candidate((m,), variants.render((m,)))
            candidates.append(c)
            if not c.changes:
                skipped[m] = "does not change this scene's render"
            singles.append(c)
        matching = [c for c in singles if c.changes and c.matches()]
        if not matching:  # then within each one's own rounding spread
            widened = {c.mistakes: within_spread(c, variants.render(c.mistakes))
                       for c in singles}
            candidates = [widened.get(c.mistakes, c) for c in candidates]
            singles = [widened[c.mistakes] for c in singles]
            matching = [c for c in singles if c.changes and c.matches()]
        applying = [c.mistakes[0] for c in singles
                    if c.changes and c.mistakes[0] not in catalogue.BY_PATTERN]
        screen = bool(matching)
        if matching:
            # A pair that adds a mistake to a matching single may give the same image.
            tried = sorted({tuple(sorted((c.mistakes[0], b))) for c in matching
                            for b in applying if b != c.mistakes[0]})
        else:
            tried = list(itertools.combinations(applying, 2))
        pairs = []
        for pair in tried:
            try:
                picture = variants.render(pair)
            except (RtfitError, ValueError):  # a pair the course plugin refuses
                continue
            if screen and not may_match(pair, picture):
                continue
            c = candidate(pair, picture)
            # within its spread where it is rendered in double (huge values)
            if variants.double(pair):
                c = within_spread(c, picture)
            pairs.append(c)
        candidates += pairs
        matching += [c for c in pairs if c.matches()]
        if not matching:  # then the mistakes judged by the pattern of the pixels they change,
            # on top of a single that explains part of the image by its values, or alone
            patterned = [m for m in ids if m in catalogue.BY_PATTERN and m not in skipped
                         and variants.changes((m,))]
            for m in patterned:
                for c in singles:
                    if c.changes and c.mistakes[0] not in catalogue.BY_PATTERN:
                        pair = by_pattern_on(c, m)
                        if pair is None:
                            continue
                        patterned_pairs.append(pair)
                        if beats_pattern(pair):
                            candidates.append(pair)
                            matching.append(pair)
        if not matching:
            for i, c in enumerate(candidates):
                if c.mistakes and c.mistakes[0] in catalogue.BY_PATTERN and c.changes:
                    candidates[i] = c = by_pattern(c)
                    if c.matches():
                        matching.append(c)
        if matching:
            found, ties, possible = _ranked(matching, candidates, variants)
            if set(found.mistakes) & catalogue.BY_PATTERN:
                ties += [t for t in pattern_ties(found, patterned_pairs) if t not in ties]
                possible = [p for p in possible if p not in ties]
        candidates += [p for p in patterned_pairs if p.mistakes in ties and p not in candidates]
    if found is base:
        verdict = "matches"
    elif found is not None:
        verdict = "mistakes"
    elif (max(c.agreeing for c in candidates) < UNRELATED_AGREEING
          and max(c.correlation for c in candidates) < UNRELATED_CORRELATION):
        verdict = "unrelated"
    else:
        verdict = "unexplained"
    best = found or min(candidates, key=lambda c: c.rms)
    first = None
    if n_diff:
        y, x = np.argwhere(_inside(differing))[0]
        first = (int(x), int(y))
    result = Diagnosis(
        verdict=verdict, mistakes=found.mistakes if found else (),
        explained=None if found is base else found.explained if found else max(
            c.explained for c in candidates), size=observed.size,
        image=observed.source, kind=observed.kind, fresnel=fresnel, differing=n_diff,
        rms_before=base.rms, rms_after=best.rms, candidates=candidates, skipped=skipped,
        first_differing=first, ties=ties, possible=possible)
    if first is not None:
        x, y = first
        result.first_values = (_finite_or_none(observed.values[y, x]),
                               _finite_or_none(observed.encode(course)[y, x]))
        if verdict == "unexplained":
            result.tree = _tree.ray_tree(scene, x, y, fresnel)
    picture = None
    classes = None
    if verdict != "matches":
        classes = variants.classes()
        result.paths = _paths.counts(classes, differing)
        result.path_summary = _paths.summary(result.paths, n_diff)
    if want_map:  # a match's few differing (edge) pixels are in no class's colour
        if classes is None:
            classes = {name: np.zeros(differing.shape, dtype=bool) for name in _paths.CLASSES}
        picture = _paths.difference_map(classes, differing, course)
    result.renders = variants.count - renders0
    result.render_seconds = variants.seconds - seconds0
    result.seconds = time.perf_counter() - t0
    return result, picture


def map_names(sources: Sequence[str]) -> list[str]:
    """The difference maps' names in a batch's ``out_dir``: each image file's path
    relative to the images' common directory, its suffix replaced by
    ``-difference.png`` (``alice/out.png`` → ``alice/out-difference.png``); an array's
    ``image<N>-difference.png`` (N its place in the batch, from 1).

    Raises:
        RtfitError: two images would share a name (the same stem in one directory).
    """
    files = [os.path.abspath(s) for s in sources if s != "<array>"]
    common = os.path.commonpath(files) if files else ""
    if len(files) == 1 or (files and os.path.isfile(common)):
        common = os.path.dirname(common)
    names: list[str] = []
    seen: dict[str, str] = {}
    for i, source in enumerate(sources, start=1):
        if source == "<array>":
            name = f"image{i}-difference.png"
        else:
            stem = os.path.splitext(os.path.relpath(os.path.abspath(source), common))[0]
            name = stem + "-difference.png"
        if name in seen:
            raise RtfitError(f"{seen[name]} and {source} would share the difference map "
                             f"{name}; rename one")
        seen[name] = source
        names.append(name)
    return names


def diagnose(image: Any, scene: Any, *, fresnel: str = modes.DEFAULT_FRESNEL,
             out_dir: str | os.PathLike[str] | None = None,
             json_path: str | os.PathLike[str] | None = None,
             mistakes: Iterable[str] | None = None, transfer: str = "linear"
             ) -> Diagnosis | list[Diagnosis]:
    """Diagnose ``image`` (a file, or a linear (H, W, 3) array), made for ``scene`` (a
    :class:`~rtfit.scene.Scene` or a ``.cfg`` path); or a batch, a list (any iterable
    that is not a path or an array) of such images: a list of diagnoses, in order,
    sharing every render (:class:`Variants`). Each image of a batch is read and its
    size checked before anything is rendered.

    Args:
        fresnel: the Fresnel term the student's program was to use (the Schlick mistakes
            are tried only with ``"schlick"``).
        out_dir: write a difference map there, the differing pixels coloured by path
            class: ``difference.png`` for one image; for a batch, one per image, named
            by :func:`map_names`.
        json_path: write :meth:`Diagnosis.to_json` there, for a batch a JSON array of
            them in order (atomically, with the maps).
        mistakes: the ids to try (default: the whole catalogue).
        transfer: what an 8- or 16-bit image's codes encode: ``"linear"`` (default: the
            course's, code = round(255 v)), ``"srgb"``, or ``"auto"`` (the file's
            metadata, as :func:`rtfit.read_image` reads it).

    Raises:
        ImageError: an unreadable image, or one of another size than the scene's.
        CfgError: a malformed scene file.
        RtfitError: two images of a batch whose difference maps would share a name.
    """
    from rtfit import _atomic, _mitsuba

    _mitsuba.mitsuba()  # before the integrator package, which imports Mitsuba itself
    from rtfit.integrator import mistakes as catalogue
    from rtfit.rendering import as_scene

    batch = isinstance(image, Iterable) and not isinstance(image, (str, os.PathLike,
                                                                   np.ndarray))
    images = list(image) if batch else [image]
    scene = as_scene(scene)
    modes.check("fresnel", fresnel, modes.FRESNELS, RtfitError)
    ids = catalogue.IDS if mistakes is None else tuple(sorted(catalogue.parse(mistakes,
                                                                              RtfitError)))
    modes.check("transfer", transfer, modes.READ_TRANSFERS, RtfitError)
    observed = [observe(i, transfer) for i in images]
    for o in observed:
        _size_check(o, scene)
    names = (map_names([o.source for o in observed]) if batch else ["difference.png"])
    if out_dir is None:
        names = []
    variants = Variants(scene, fresnel)
    results, pictures = [], []
    for o in observed:
        result, picture = _diagnose_one(o, variants, ids, out_dir is not None)
        results.append(result)
        pictures.append(picture)
    with _atomic.outputs() as group:
        for result, picture, name in zip(results, pictures, names, strict=False):
            path = os.path.join(os.fspath(out_dir), name)  # type: ignore[arg-type]
            group.directory(os.path.dirname(path))
            _paths.write_map(path, picture)
            result.files["difference"] = path
        if json_path is not None:
            for result in results:
                result.files["json"] = os.fspath(json_path)
            data = [r.to_json() for r in results]
            _atomic.write_json(json_path, data if batch else data[0])
    return results if batch else results[0]
