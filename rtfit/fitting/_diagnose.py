"""Does the model fit the target? Noise level, residual structure, and what to free.

* **Noise of the target**: where the fitted render is locally linear (its difference
  from the mean of its four neighbours below ``FLAT`` of the image's range), the target's such
  difference is noise alone; its MAD spread over √(1 + 1/4) estimates σ per value (NaN where too
  few values are locally linear), never below an 8-bit target's rounding (one code step at each
  value's level over √12). The ``noise`` option replaces the estimate; ``target_spp`` makes it
  the model's own sampling error at that many samples per pixel.
* **Noise of the model**: the spread of the renders of different sample patterns.
* **Mismatch**: the residual's RMS against √(σ_target² + σ_model²), and its structure:
  the correlation of neighbouring residuals (≈ 0 for noise), its share on edge pixels, and its
  smooth share, held by its means over ``SMOOTH_BLOCK``² pixels (1/``SMOOTH_BLOCK``² for noise;
  light the model lacks spreads over large regions and the fitted parameters absorb it beyond
  their error bars). A noise-free target fitted by a deterministic model must match on all but
  the few values its staircase flips (``EXACT_SHARE``). A fitted render that explains less than
  ``EXPLAINED`` of the target's variance explains nothing.
* **What to free**: for parameters not fitted, the fall of the residual sum of squares
  if each were freed, (j⊥ᵀ r)² / ‖j⊥‖² with j⊥ its central-difference column with the
  fitted columns projected out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from rtfit.fitting._stats import blocks

FLAT = 2e-3
EDGE_FRACTION = 0.1  # the pixels with the largest render gradient that count as edges
MISMATCH = 2.0  # a residual RMS this many times the expected noise is a mismatch
STRUCTURED = 0.5  # neighbour correlation of the residual beyond this is structure
STRUCTURED_MISMATCH = 1.3  # ... together with an RMS this many times the noise
# a residual beyond STRUCTURED_MISMATCH whose SMOOTH_BLOCK² means hold more than SMOOTH of
# it is smooth: a mismatch the error bars do not cover (noise holds 1/SMOOTH_BLOCK²)
SMOOTH_BLOCK = 16
SMOOTH = 0.2
GAIN_WORTH = 0.1  # suggest freeing a parameter that removes this share of the residual
EXPLAINED = 0.5  # of the target's variance about its mean; below: noise, an unrelated image
EXACT_VALUE = 1e-4  # a noise-free target's residual beyond this share of its RMS: unmatched
EXACT_SHARE = 0.1  # more values unmatched: a mismatch (a pixel-integrated target: every edge)


@dataclass(frozen=True)
class Suggestion:
    """A parameter whose freeing would lower the residual."""

    name: str
    rms_after: float
    share: float  # of the residual sum of squares removed


@dataclass(frozen=True)
class Diagnostics:
    """How well the fitted render matches the target.

    Attributes:
        rms: the residual RMS (linear units; used values).
        noise: the target's noise σ per value; quantisation: its 8-bit rounding floor (0
            for float targets); model_noise: the model's sampling noise per value.
        expected: √(noise² + model_noise²); ratio: rms / expected.
        neighbour_correlation: of the residual, between horizontal and vertical
            neighbours; edge_share: its share on the ``EDGE_FRACTION`` of pixels with the
            largest render gradient; smooth_share: the share its means over
            ``SMOOTH_BLOCK``² pixels hold (each of the residual sum of squares).
        mismatch: whether the residual is far above noise or structured.
        suggestions: parameters whose freeing would lower it most.
        explained: 1 − Σr²/Σ(t − t̄)², the share of the target's variance explained.
        noise_source: ``"estimated"`` (from the target), ``"given"`` (the ``noise``
            option), ``"target_spp"`` (the model's sampling error at the target's spp) or
            ``"none"`` (a noise-free target matched by a deterministic model, judged by
            the share of values it does not match).
    """

    rms: float
    noise: float
    quantisation: float
    model_noise: float
    expected: float
    ratio: float
    neighbour_correlation: float
    edge_share: float
    smooth_share: float
    mismatch: bool
    suggestions: tuple[Suggestion, ...] = field(default=())
    explained: float = math.nan
    noise_source: str = "estimated"

    @property
    def smooth(self) -> bool:
        """The residual, beyond noise, is smooth (see :data:`SMOOTH`)."""
        return bool(self.smooth_share > SMOOTH and self.ratio > STRUCTURED_MISMATCH)

    @property
    def unexplained(self) -> bool:
        """The fitted render explains almost none of the target (see :data:`EXPLAINED`)."""
        return bool(self.explained < EXPLAINED)

    def unexplained_text(self) -> str:
        return (f"the scene does not explain the target: the fitted render accounts for "
                f"{100 * max(self.explained, 0.0):.0f} % of its variance (residual RMS "
                f"{self.rms:.3g}); is it an image of this scene?")

    def text(self) -> str:
        """The warning text for a mismatch."""
        where = []
        if self.neighbour_correlation > STRUCTURED:
            where.append(f"spatially structured (neighbour correlation "
                         f"{self.neighbour_correlation:.2f})")
        if self.smooth:
            where.append(f"smooth (its means over {SMOOTH_BLOCK}×{SMOOTH_BLOCK} pixels hold "
                         f"{100 * self.smooth_share:.0f} % of it: light the model lacks, such "
                         f"as interreflection or a glow, which the fitted parameters can "
                         f"absorb beyond their error bars)")
        if self.edge_share > 2 * EDGE_FRACTION:
            where.append(f"{100 * self.edge_share:.0f} % of it on the "
                         f"{100 * EDGE_FRACTION:.0f} % of pixels at edges")
        if self.noise_source == "none":
            out = (f"the model does not match the target: the target shows no noise, yet the "
                   f"residual (RMS {self.rms:.3g}) is not confined to the few pixels a "
                   f"pixel-centre model's staircase flips; for a target rendered with N "
                   f"samples per pixel give target_spp=N (--target-spp N), else its noise "
                   f"(--noise SIGMA); else the fit stopped at a local minimum of that "
                   f"staircase (a robust loss has them near the answer): start elsewhere")
        else:
            out = (f"the model does not match the target: residual RMS {self.rms:.3g} is "
                   f"{self.ratio:.1f}x the noise expected from the target ({self.noise:.2g}, "
                   f"{self.noise_source}) and the model's sampling ({self.model_noise:.2g})")
        if where:
            out += "; " + ", ".join(where)
        if self.suggestions:
            out += "; freeing " + ", ".join(
                f"{s.name} would lower it to {s.rms_after:.3g}" for s in self.suggestions)
        else:
            out += "; check the scene's geometry, camera and lights"
        return out

    def to_json(self) -> dict:
        return _json(self)


def _json(x: object) -> object:
    """A dataclass as a dict, its tuples as lists, non-finite numbers as None."""
    if isinstance(x, (Diagnostics, Suggestion)):
        return {f.name: _json(getattr(x, f.name)) for f in fields(x)}
    if isinstance(x, tuple):
        return [_json(v) for v in x]
    number = isinstance(x, (float, np.floating))
    return (float(x) if math.isfinite(x) else None) if number else x


def target_noise(target: np.ndarray, render: np.ndarray, mask: np.ndarray,
                 quantisation: np.ndarray | None = None) -> tuple[float, float]:
    """(σ, quantisation floor) of the target's noise per value (the module docstring), from
    (H, W, 3) linear images (the render as fitted, gain included), the (H, W) used pixels
    ``mask`` and each value's 8-bit rounding σ (``quantisation``; None for float targets)."""
    floor = 0.0
    if quantisation is not None:
        q = quantisation[mask]
        floor = float(np.sqrt(np.mean(q * q))) if q.size else 0.0
    unknown = (floor if floor > 0 else math.nan), floor  # too few values to estimate it
    h, w = mask.shape
    if h < 3 or w < 3:
        return unknown
    t, m = (np.asarray(x, dtype=np.float64) for x in (target, render))
    span = float(np.ptp(m[mask])) if mask.any() else 0.0
    span = span if span > 0 else 1.0

    def laplace(x: np.ndarray) -> np.ndarray:
        c = x[1:-1, 1:-1]
        return c - 0.25 * (x[:-2, 1:-1] + x[2:, 1:-1] + x[1:-1, :-2] + x[1:-1, 2:])

    inner = mask[1:-1, 1:-1] & mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
    d = laplace(t)[(np.abs(laplace(m)) < FLAT * span) & inner[:, :, None]]
    if d.size < 50:
        return unknown
    sigma = 1.4826 * float(np.median(np.abs(d - np.median(d)))) / math.sqrt(1.25)
    return max(sigma, floor), floor


def pattern_sigma(images: np.ndarray) -> float:
    """One sample pattern's sampling error per value, from renders of two or more patterns
    (the rows of ``images``): the RMS over the values of their standard deviation."""
    return math.sqrt(float(np.mean(np.var(images, axis=0, ddof=1))))


def off_share(residual: np.ndarray, target: np.ndarray) -> float:
    """The share of values whose residual exceeds ``EXACT_VALUE`` of the target's RMS."""
    if residual.size == 0:
        return 0.0
    scale = math.sqrt(float(target @ target) / target.size)
    return float(np.mean(np.abs(residual) > EXACT_VALUE * scale))


def structure(residual: np.ndarray, render: np.ndarray, mask: np.ndarray
              ) -> tuple[float, float, float]:
    """(neighbour correlation, edge share, smooth share) of an (H, W, 3) residual in mask."""
    r = np.where(mask[:, :, None], np.asarray(residual, dtype=np.float64), 0.0)
    num = float(np.sum(r[:, 1:] * r[:, :-1]) + np.sum(r[1:] * r[:-1]))
    pairs = (mask[:, 1:] & mask[:, :-1]).sum() + (mask[1:] & mask[:-1]).sum()
    energy = float(np.sum(r * r))
    if energy <= 0 or pairs == 0:
        return 0.0, 0.0, 0.0
    corr = num / (3 * pairs) / (energy / (3 * mask.sum()))  # over the mean square
    gy, gx = np.gradient(np.asarray(render, dtype=np.float64).mean(axis=2))
    grad = np.hypot(gx, gy)[mask]
    cut = np.quantile(grad, 1 - EDGE_FRACTION) if grad.size else 0.0
    edges = np.zeros(mask.shape, dtype=bool)
    edges[mask] = grad > cut
    share = float(np.sum(r[edges] ** 2)) / energy
    used = np.flatnonzero(np.repeat(mask[:, :, None], 3, axis=2))
    label = blocks(used, mask.shape[1], SMOOTH_BLOCK) * 3 + used % 3  # block and channel
    sums, counts = np.bincount(label, r.reshape(-1)[used]), np.bincount(label)
    smooth = float(np.sum(sums[counts > 0] ** 2 / counts[counts > 0])) / energy
    return corr, share, smooth


def suggest(columns: np.ndarray, names: Sequence[str], fitted: np.ndarray,
            r: np.ndarray, top: int = 3) -> tuple[Suggestion, ...]:
    """Candidates whose freeing lowers ‖r‖² most (each on its own), with the fitted
    columns projected out."""
    ssr, n, cols = float(r @ r), r.size, columns
    if ssr <= 0 or columns.size == 0:
        return ()
    if fitted.size:
        basis, _ = np.linalg.qr(fitted)
        cols, r = cols - basis @ (basis.T @ cols), r - basis @ (basis.T @ r)
        ssr = float(r @ r)
    out = []
    for j, name in enumerate(names):
        c = cols[:, j]
        cc = float(c @ c)
        if not cc > 0 or not np.isfinite(cc):
            continue
        gain = float(c @ r) ** 2 / cc
        share = gain / ssr if ssr > 0 else 0.0
        if share >= GAIN_WORTH:
            out.append(Suggestion(name, math.sqrt(max(ssr - gain, 0.0) / n), share))
    return tuple(sorted(out, key=lambda s: -s.share)[:top])


def candidates(scene, fitted: Sequence[str], free_gain: bool) -> list[str]:  # noqa: ANN001
    """Parameters worth trying when a fit does not match: geometry, camera, other
    refractive indices, mirrors and light intensities (as single scalars), the background
    and, where diffuse or glossy surfaces are seen, the ambient light (one grey value when
    its channels are equal, else each channel)."""
    from rtfit import scene as sc

    names = ["camera.fovy", *(f"camera.eye:{a}" for a in "xyz"),
             *(f"camera.lookat:{a}" for a in "xy")]
    for obj in scene.objects:
        if isinstance(obj, sc.Sphere):
            names += [*(f"{obj.name}.center:{a}" for a in "xyz"), f"{obj.name}.radius"]
        elif isinstance(obj, sc.Quad):
            names += [f"{obj.name}.corner:{a}" for a in "xyz"]
        elif isinstance(obj, sc.Plane):
            axis = "xyz"[max(range(3), key=lambda i: abs(obj.normal[i]))]
            names.append(f"{obj.name}.point:{axis}")
    used = {o.material for o in scene.objects}
    for m in scene.materials:
        if m.name in used and isinstance(m, sc.SpecularRefraction):
            names.append(f"{m.name}.eta")
        elif m.name in used and isinstance(m, sc.PerfectSpecular):
            names.append(f"{m.name}.kr:grey")
    names += [f"{light.name}.intensity:grey" for light in scene.lights]
    lit = any(isinstance(m, (sc.Diffuse, sc.BlinnPhong)) for m in scene.materials if m.name in used)
    for key in ["background"] + (["ambient"] if lit else []):  # ambient lights those only
        value = getattr(scene, key)
        names += [f"{key}:grey"] if len(set(value)) == 1 else [f"{key}:{c}" for c in "rgb"]
    sources = {n.partition(":")[0] for n in fitted}  # a value fitted in part is taken
    out = [n for n in names if n not in fitted and n.partition(":")[0] not in sources]
    return out if free_gain else [*out, "exposure"]
