"""Statistics of ``rtfit compare``: differences of two renders and a verdict that follows from them.

A render is a stack of ``K`` independent *batches* (``K`` seeds, ``spp/K`` samples
each), or a single deterministic image. A pair ``(a, b)`` is compared through
its batch differences ``d_k = a_k − b_k`` (a deterministic side repeats its one
image), which are independent and identically distributed over ``k``.

Per pixel, for the mean over RGB and for each channel: ``d̄ = mean_k d_k`` and
its standard error, taken as the larger of the pixel's own ``sd_k(d_k)/√K`` and
the pooled SE of its 3×3 neighbourhood (root mean square of the neighbours' SEs).
The pooled SE guards against a pixel whose own batches happen to be quiet: a rare
path (a reflection chosen with probability F at glass) that none of its few samples
drew leaves the pixel's own SE far too small, while its neighbours drew it. The
larger SE only makes the per-pixel test conservative. A floor
``N·ε₃₂·max(|a|, |b|)`` (``ε₃₂ = 2⁻²³``, ``N`` = samples per pixel; float32 rounding of
an ``N``-sample average) applies where neither the pixel nor its neighbours carry
noise (a directly seen emitter, the background): there any ``|d̄|`` beyond 3 floors
is a real difference. ``z = d̄ / SE``; with Gaussian batch means and no difference,
the own-SE ``z`` follows Student's t with ``K − 1`` degrees of freedom.

Four tests, each with false-alarm probability at most 1 % when the renders agree
(so at most 4 % together), decide whether the pair differs:

* image mean: ``m_k = mean_pixels d_k``; ``|t_mean| = |mean_k m_k| / (sd_k(m_k)/√K)``
  beyond ``max(3, t_{K−1} quantile 0.995)`` (the mean of thousands of pixels is
  Gaussian however skewed the pixels are);
* tail count: the number of noisy pixels whose RGB-mean ``|z| > 3`` beyond the 0.99
  quantile of Binomial(noisy pixels, ``P(|t_{K−1}| > 3)``) (pixels are independent:
  each has its own samples; the channels of one pixel are not, hence one count per
  pixel);
* extremes: per pixel, the smallest of the four two-sided t p-values (RGB mean and
  the three channels) times 4 (Bonferroni over them); Benjamini–Hochberg at 1 % over
  all pixels finds any pixel at all (under no difference, with probability ≤ 1 %);
* edge tail count: the tail count on the edge pixels alone (defined below), where
  a moved silhouette or a refracted edge shows first.

A pair that passes all four "agrees within noise". Otherwise it is judged by
where it differs and by how much. *Edge pixels* are those of a noise-free
reference render with a step of more than 10 % of the image's 99th percentile to
a 4-neighbour (silhouettes, checker edges, their reflections and refractions).
The *differing pixels* are those Benjamini–Hochberg finds one by one at a
false-discovery rate of 5 %, plus, where the other edge pixels fail a tail count
of their own, as many edge pixels as their count of ``|z| > 3`` exceeds its null
expectation (a silhouette moved by a fraction of a pixel shows so). The
*image-level effect* is the sum of ``|d̄|`` (mean over RGB) over the differing
pixels (the weak edge pixels' in that share) per image pixel, plus the mean
difference outside the differing pixels' 3×3 neighbourhood where the mean test
still finds one there. The pair "differs, materially" when
any of these holds:

* away from the edges and the differing pixels' neighbourhood, the tail count
  or the extremes test still fails (with no differing pixels: the difference is
  spread over the image);
* more than 1 % of the pixels differ, or fewer than half of them are edge pixels,
  or no larger a share of them than of the whole image;
* the image-level effect is more than 0.1 % of the image mean.

Otherwise it "differs by less than X at N edge pixels" (X: the largest ``|d̄|``
among them, rounded up to two digits; "N pixels (M on edges)" when some are not),
or, with no differing pixels, "differs by less than X % of the image mean" (a
mean shift below the material threshold). Only a material difference fails a
pair expected to agree.

A deterministic pair has no noise: it is "identical" when every difference is
within the rounding floor; otherwise its differing pixels are those beyond the
floor, judged as above.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

EPS32 = float(np.finfo(np.float32).eps)  # 2^-23
Z_THRESHOLD = 3.0
MEAN_THRESHOLD = 3.0  # the image-mean test's smallest threshold, in SE(mean)
ALPHA_MEAN = 0.01  # false-alarm probability of each of the three tests
ALPHA_COUNT = 0.01
ALPHA_EXTREMES = 0.01
FDR_MAP = 0.05  # false-discovery rate of the differing-pixel map
MATERIAL_EFFECT = 1e-3  # image-level effect, relative to the image mean, that is material
MAX_LOCAL_FRACTION = 0.01  # a localised difference covers at most this share of the pixels
MIN_EDGE_SHARE = 0.5  # and at least this share of its pixels are edge pixels
EDGE_STEP = 0.1  # an edge: a step to a 4-neighbour > EDGE_STEP x the 99th percentile

AGREE = "agree within noise"
IDENTICAL = "identical"
MATERIAL = "differs, materially"
#: ``difference`` of a pair: none (agree or identical), localised (a few pixels), small (a
#: mean shift below the material threshold) or material.
NONE, LOCALISED, SMALL, MATERIAL_KIND = "none", "localised", "small", "material"


@dataclass(frozen=True)
class Batches:
    """A render as ``K`` independent batch images (K, H, W, 3), or one deterministic image.

    Attributes:
        images: array (K, H, W, 3), float32 or float64 (statistics use float64);
            K == 1 with ``stochastic=False`` for a deterministic render.
        spp: samples per pixel behind the mean (all batches together).
        stochastic: whether the batches are independent random estimates.
    """

    images: np.ndarray
    spp: int
    stochastic: bool

    @property
    def count(self) -> int:
        return int(self.images.shape[0])

    @property
    def mean(self) -> np.ndarray:
        return self.images.mean(axis=0, dtype=np.float64)

    @property
    def se(self) -> np.ndarray:
        """Per-pixel standard error of the mean (zero for a deterministic render)."""
        if self.count < 2:
            return np.zeros(self.images.shape[1:])
        return self.images.std(axis=0, ddof=1, dtype=np.float64) / math.sqrt(self.count)

    def halves(self) -> tuple[Batches, Batches]:
        """The first and second half of the batches, as two independent renders."""
        k = self.count // 2
        return (Batches(self.images[:k], self.spp // 2, True),
                Batches(self.images[k:2 * k], self.spp // 2, True))


def null_fraction(dof: float, threshold: float = Z_THRESHOLD) -> float:
    """P(|T| > threshold) for Student's t with ``dof`` degrees of freedom (Gaussian if inf)."""
    if not math.isfinite(dof):
        return math.erfc(threshold / math.sqrt(2.0))
    # P(|T| > t) = I_x(dof/2, 1/2) at x = dof / (dof + t²)
    return regularized_beta(dof / (dof + threshold * threshold), dof / 2.0, 0.5)


def regularized_beta(x: float, a: float, b: float) -> float:
    """The regularized incomplete beta function I_x(a, b) in float64, for a, b > 0.

    Its continued fraction (modified Lentz) converges quickly for x < (a + 1)/(a + b + 2);
    beyond that I_x(a, b) = 1 − I_{1−x}(b, a). The result is exact to float64 rounding
    apart from the rounding of ``x`` itself, which a large ``a`` magnifies (a·δx/x).
    """
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"x must lie in [0, 1], not {x}")
    if x in (0.0, 1.0):
        return x
    if x > (a + 1.0) / (a + b + 2.0):
        return 1.0 - regularized_beta(1.0 - x, b, a)
    log_front = a * math.log(x) + b * math.log1p(-x) - _log_beta(a, b)
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    fraction = d
    for m in range(1, 10_000):
        # the even and the odd step of the fraction's m-th pair of terms
        for numerator in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                          -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 + numerator * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + numerator / c
            c = c if abs(c) > tiny else tiny
            fraction *= c * d
        if abs(c * d - 1.0) < 1e-16:
            break
    return math.exp(log_front) * fraction / a


def _stirling_remainder(x: float) -> float:
    """lnΓ(x) − [(x − ½)ln x − x + ½ln 2π] for x ≥ 10 (Stirling's series, 8 terms)."""
    coefficients = (1 / 12, -1 / 360, 1 / 1260, -1 / 1680, 1 / 1188, -691 / 360360,
                    1 / 156, -3617 / 122400)
    inv2 = 1.0 / (x * x)
    return sum(c * inv2**k for k, c in enumerate(coefficients)) / x


def _log_beta(a: float, b: float) -> float:
    """ln B(a, b) without the cancellation of lnΓ(a) + lnΓ(b) − lnΓ(a + b) at large a, b."""
    p, q = min(a, b), max(a, b)
    if p >= 10:
        corr = _stirling_remainder(p) + _stirling_remainder(q) - _stirling_remainder(p + q)
        return (-0.5 * math.log(q) + 0.5 * math.log(2 * math.pi) + corr
                + (p - 0.5) * math.log(p / (p + q)) + q * math.log1p(-p / (p + q)))
    if q >= 10:
        corr = _stirling_remainder(q) - _stirling_remainder(p + q)
        return (math.lgamma(p) + corr + p - p * math.log(p + q)
                + (q - 0.5) * math.log1p(-p / (p + q)))
    return math.lgamma(p) + math.lgamma(q) - math.lgamma(p + q)


def mean_threshold(dof: int) -> float:
    """|t_mean| beyond which the image means differ: max(3, the t quantile 1 − ALPHA_MEAN/2)."""
    from scipy.special import stdtrit

    return max(MEAN_THRESHOLD, float(stdtrit(dof, 1.0 - ALPHA_MEAN / 2)))


def count_bound(noisy: int, p0: float) -> int:
    """Largest count of |z| > 3 pixels still called noise: the 1 − ALPHA_COUNT quantile of
    Binomial(noisy, p0)."""
    from scipy.stats import binom

    return int(binom.ppf(1.0 - ALPHA_COUNT, noisy, p0)) if noisy else 0


def benjamini_hochberg(p: np.ndarray, q: float) -> np.ndarray:
    """Discoveries (bool, shape of ``p``) of the Benjamini–Hochberg procedure at level q."""
    flat = p.ravel()
    order = np.argsort(flat, kind="stable")
    ranked = flat[order]
    below = ranked <= q * np.arange(1, flat.size + 1) / max(flat.size, 1)
    out = np.zeros(flat.size, bool)
    if below.any():
        out[order[:int(np.nonzero(below)[0][-1]) + 1]] = True
    return out.reshape(p.shape)


def _neighbourhood(x: np.ndarray, reduce: Any) -> np.ndarray:
    """``reduce`` over each pixel's 3×3 neighbourhood (edges replicated), axes 0 and 1."""
    h, w = x.shape[:2]
    pad = np.pad(x, ((1, 1), (1, 1)) + ((0, 0),) * (x.ndim - 2), mode="edge")
    return reduce(np.stack([pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
                            for dy in (-1, 0, 1) for dx in (-1, 0, 1)]), axis=0)


def pooled_se(se: np.ndarray) -> np.ndarray:
    """Root mean square of the SEs over each pixel's 3×3 neighbourhood."""
    return np.sqrt(_neighbourhood(se * se, np.mean))


def dilate(mask: np.ndarray) -> np.ndarray:
    """The pixels of ``mask`` (H, W) and their 8 neighbours."""
    return _neighbourhood(mask, np.any)


def edge_mask(image: np.ndarray) -> np.ndarray:
    """Edge pixels (H, W) of an image: a step of more than EDGE_STEP × the image's 99th
    percentile (any channel) to one of the four neighbours; both sides of a step count."""
    x = np.asarray(image, np.float64)
    scale = max(float(np.percentile(x, 99)), 1e-12)
    dy = np.abs(np.diff(x, axis=0)).max(axis=2) > EDGE_STEP * scale
    dx = np.abs(np.diff(x, axis=1)).max(axis=2) > EDGE_STEP * scale
    out = np.zeros(x.shape[:2], bool)
    out[1:] |= dy
    out[:-1] |= dy
    out[:, 1:] |= dx
    out[:, :-1] |= dx
    return out


def _differences(a: Batches, b: Batches) -> np.ndarray:
    if a.stochastic and b.stochastic and a.count != b.count:
        raise ValueError(f"paired batches need equal counts, not {a.count} and {b.count}")
    k = max(a.count, b.count)
    ai = a.images if a.count == k else np.broadcast_to(a.images[:1], (k, *a.images.shape[1:]))
    bi = b.images if b.count == k else np.broadcast_to(b.images[:1], (k, *b.images.shape[1:]))
    return ai.astype(np.float64) - bi.astype(np.float64)


def _ceil2(x: float) -> float:
    """``x`` rounded up to two significant digits."""
    if x <= 0 or not math.isfinite(x):
        return x
    e = math.floor(math.log10(x)) - 1
    return math.ceil(x / 10.0**e - 1e-9) * 10.0**e


def _pixel_tests(d: np.ndarray, z_lum: np.ndarray, noisy_lum: np.ndarray, p_pixel: np.ndarray,
                 where: np.ndarray) -> dict[str, Any]:
    """The three tests on the pixels in ``where`` (H, W)."""
    k = d.shape[0]
    n_px = int(where.sum())
    means = d[:, where].mean(axis=1) if n_px else np.zeros(k)
    mean = float(means.mean())
    se_mean = float(means.std(ddof=1) / math.sqrt(k))
    t_mean = (mean / se_mean if se_mean > 0
              else 0.0 if mean == 0 else math.copysign(math.inf, mean))
    threshold = mean_threshold(k - 1)
    p0 = null_fraction(k - 1)
    noisy = noisy_lum & where
    n_noisy = int(noisy.sum())
    count = int(np.count_nonzero(np.abs(z_lum[noisy]) > Z_THRESHOLD))
    bound = count_bound(n_noisy, p0)
    extremes = int(benjamini_hochberg(p_pixel[where], ALPHA_EXTREMES).sum()) if n_px else 0
    return {"pixels": n_px, "mean_diff": mean, "se_mean": se_mean, "t_mean": t_mean,
            "mean_threshold": threshold, "mean_ok": bool(abs(t_mean) <= threshold),
            "noisy_pixels": n_noisy, "count_abs_z_gt_3": count, "expected_count": p0 * n_noisy,
            "count_bound": bound, "count_ok": count <= bound,
            "extreme_pixels": extremes, "extremes_ok": extremes == 0}


def _tests_pass(t: dict[str, Any]) -> bool:
    return t["mean_ok"] and t["count_ok"] and t["extremes_ok"]


def _test_reasons(t: dict[str, Any], where: str) -> list[str]:
    k_dof = "t with K - 1 dof"
    return [
        f"{where}: mean difference {t['mean_diff']:.4g} = {t['t_mean']:.3g} SE(mean) (SE "
        f"{t['se_mean']:.3g}); " + ("within" if t["mean_ok"] else "beyond")
        + f" ±{t['mean_threshold']:.3g} SE",
        f"{where}: RGB-mean |z| > {Z_THRESHOLD:g} at {t['count_abs_z_gt_3']} of "
        f"{t['noisy_pixels']} noisy pixels; null expectation {t['expected_count']:.3g} "
        f"({k_dof}), bound {t['count_bound']} (binomial 0.99 quantile): "
        + ("consistent with noise" if t["count_ok"] else "too many"),
        f"{where}: {t['extreme_pixels']} pixels beyond noise at a false-discovery rate of "
        f"{ALPHA_EXTREMES:g} (Benjamini-Hochberg over {t['pixels']} pixels)",
    ]


def _judge(stats: dict[str, Any], diff: np.ndarray, differing: np.ndarray, weak: np.ndarray,
           excess: float, edges: np.ndarray, mean_b: float,
           residual: dict[str, Any] | None, outside: dict[str, Any] | None = None) -> None:
    """Effect sizes of the differing pixels and the verdict, into ``stats``.

    ``weak``: edge pixels with |z| > 3 where the edges' tail count failed, of which
    ``excess`` more than the null expects; ``residual``: the three tests away from the
    edges and the differing pixels' neighbourhood, ``outside``: outside that
    neighbourhood (None for a deterministic pair, which has no difference outside
    its differing pixels).
    """
    n_px = differing.size
    n_strong = int(differing.sum())
    n_weak = round(excess)
    n = n_strong + n_weak
    mag = np.abs(diff).max(axis=2)
    on_edges = int((differing & edges).sum()) + n_weak
    local = float(np.abs(diff[differing]).mean(axis=1).sum()) / n_px if n_strong else 0.0
    if weak.any():  # the share of the weak pixels beyond noise
        local += float(np.abs(diff[weak]).mean(axis=1).sum()) * excess / int(weak.sum()) / n_px
    shift = 0.0  # a mean difference left outside, as a share of the whole image
    if outside is not None and not outside["mean_ok"]:
        shift = abs(outside["mean_diff"]) * outside["pixels"] / n_px
    effect = local + shift
    shown = differing | weak
    scale = max(abs(mean_b), 1e-30)
    ys, xs = np.nonzero(shown)
    share = on_edges / n if n else 0.0
    stats["differing_pixels"] = {
        "count": n, "fraction": n / n_px, "on_edges": on_edges, "edge_share": share,
        "edge_fraction_of_image": float(edges.mean()),
        "beyond_noise_one_by_one": n_strong,
        "edge_pixels_beyond_noise_together": n_weak,
        "edge_pixels_with_abs_z_gt_3": int(weak.sum()),
        "max_abs_diff": float(mag[shown].max()) if shown.any() else 0.0,
        "mean_abs_diff": float(np.abs(diff[shown]).mean()) if shown.any() else 0.0,
        "bbox_xywh": ([int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1),
                       int(ys.max() - ys.min() + 1)] if shown.any() else None),
        "centroid_xy": [float(xs.mean()), float(ys.mean())] if shown.any() else None,
        "local_effect": local,
        "global_shift": shift,
        "image_effect": effect,
        "relative_image_effect": effect / scale,
    }
    why = []
    if residual is not None and not (residual["count_ok"] and residual["extremes_ok"]):
        why.append("away from the edges and the differing pixels the images still differ "
                   "pixel by pixel" if n else
                   "no single pixel stands out: the difference is spread over the image")
    if n > MAX_LOCAL_FRACTION * n_px:
        why.append(f"{100 * n / n_px:.3g} % of the pixels differ (localised: at most "
                   f"{100 * MAX_LOCAL_FRACTION:g} %)")
    base = float(edges.mean())
    if n and (share < MIN_EDGE_SHARE or share <= base):
        why.append(f"{100 * share:.3g} % of the differing pixels are edge pixels (localised: "
                   f"at least {100 * MIN_EDGE_SHARE:g} %, and more than the "
                   f"{100 * base:.3g} % of the image that are edge pixels)")
    if effect > MATERIAL_EFFECT * scale:
        why.append(f"image-level effect {effect:.3g} = {100 * effect / scale:.3g} % of the "
                   f"image mean (material above {100 * MATERIAL_EFFECT:g} %)")
    stats["reasons"].append(
        f"{n} differing pixels ({n_strong} one by one at a false-discovery rate of "
        f"{FDR_MAP:g}, {n_weak} more edge pixels than noise puts beyond |z| = 3), "
        f"{on_edges} on edges; "
        f"largest |diff| {stats['differing_pixels']['max_abs_diff']:.3g}; image-level "
        f"effect {100 * effect / scale:.3g} % of the image mean"
        + (f" (of which a mean shift elsewhere {100 * shift / scale:.3g} %)" if shift else ""))
    if why:
        stats.update(verdict=MATERIAL, difference=MATERIAL_KIND)
        stats["reasons"] += why
    elif n:
        x = _ceil2(stats["differing_pixels"]["max_abs_diff"])
        px = "pixel" if n == 1 else "pixels"
        where = f"{n} edge {px}" if on_edges == n else f"{n} {px} ({on_edges} on edges)"
        stats.update(verdict=f"differs by less than {x:.2g} at {where}", difference=LOCALISED,
                     localised_bound=x)
    else:
        x = _ceil2(100 * shift / scale)
        stats.update(verdict=f"differs by less than {x:.2g} % of the image mean",
                     difference=SMALL, localised_bound=x)


def _edge_reference(a: Batches, b: Batches) -> np.ndarray:
    if not a.stochastic:
        return a.mean
    if not b.stochastic:
        return b.mean
    return 0.5 * (a.mean + b.mean)


def compare_batches(a: Batches, b: Batches, edges: np.ndarray | None = None) -> dict[str, Any]:
    """Statistics of ``a − b`` and the verdict (see the module docstring).

    Args:
        a, b: the two renders.
        edges: edge pixels (H, W) of a noise-free reference render (:func:`edge_mask`);
            by default those of the deterministic side, or of the two means.

    Returns:
        A JSON-ready dict with ``verdict`` (text), ``difference`` ("none", "localised" or
        "material") and the effect sizes; images are returned under private keys
        (``_z``, ``_abs_diff``, ``_diff``, ``_differing``, ``_edges``; not for JSON).
    """
    if a.images.shape[1:] != b.images.shape[1:]:
        raise ValueError(f"image shapes differ: {a.images.shape[1:]} vs {b.images.shape[1:]}")
    if a.stochastic and b.stochastic and a.count != b.count:
        raise ValueError(f"paired batches need equal counts, not {a.count} and {b.count}")
    stochastic = a.stochastic or b.stochastic
    if stochastic and max(a.count, b.count) < 2:
        raise ValueError("a stochastic comparison needs at least 2 batches")
    d = _differences(a, b)
    k = d.shape[0]
    diff = d.mean(axis=0)
    absd = np.abs(diff)
    spp = max(a.spp, b.spp)
    floor = spp * EPS32 * np.maximum(np.abs(a.mean), np.abs(b.mean))
    edges = edge_mask(_edge_reference(a, b)) if edges is None else np.asarray(edges, bool)
    if edges.shape != diff.shape[:2]:
        raise ValueError(f"edge mask shape {edges.shape} is not the images' {diff.shape[:2]}")
    mean_b = float(b.mean.mean())
    out: dict[str, Any] = {
        "rmse": float(np.sqrt(np.mean(diff * diff))),
        "mean_diff": float(diff.mean()),
        "mean_abs_diff": float(absd.mean()),
        "max_abs_diff": float(absd.max()),
        "mean_a": float(a.mean.mean()),
        "mean_b": mean_b,
        "relative_mean_diff": float(diff.mean() / max(abs(mean_b), 1e-30)),
        "batches": k,
        "spp": spp,
        "pixels": int(diff.shape[0] * diff.shape[1]),
        "se_floor": "spp * 2^-23 * max(|a|, |b|) per pixel-channel (float32 rounding)",
        "kind": "stochastic" if stochastic else "deterministic",
        "reasons": [],
        "_abs_diff": absd, "_diff": diff, "_edges": edges,
    }
    no_pixels = np.zeros(diff.shape[:2], bool)
    if not d.any():  # e.g. the two stock renders of a scene without glass
        out.update({"se_mean": 0.0, "t_mean": 0.0, "verdict": IDENTICAL, "difference": NONE,
                    "reasons": ["every batch difference is exactly zero"],
                    "_z": np.zeros_like(diff) if stochastic else None,
                    "_differing": no_pixels})
        if stochastic:
            out.update({"fraction_noisy": 0.0, "fraction_abs_z_gt_3": 0.0,
                        "expected_fraction_abs_z_gt_3": 0.0, "bound_fraction_abs_z_gt_3": 0.0})
        else:
            out["fraction_beyond_rounding"] = 0.0
        return out
    if not stochastic:
        beyond = absd > floor
        differing = beyond.any(axis=2)
        out.update({"fraction_beyond_rounding": float(beyond.mean()), "_z": None,
                    "_differing": differing})
        if not differing.any():
            out.update(verdict=IDENTICAL, difference=NONE,
                       reasons=["no noise: every difference is float32 rounding"])
            return out
        out["reasons"].append(
            f"no noise: {100 * beyond.mean():.3g} % of pixel-channels differ beyond float32 "
            f"rounding; mean difference {diff.mean():.4g}, max |diff| {absd.max():.4g}")
        _judge(out, diff, differing, np.zeros_like(differing), 0.0, edges, mean_b,
               residual=None)
        return out

    # Per-pixel statistics: the RGB mean (index 0) and the three channels.
    comp = np.concatenate([d.mean(axis=3, keepdims=True), d], axis=3)  # (K, H, W, 4)
    comp_floor = np.concatenate([floor.mean(axis=2, keepdims=True), floor], axis=2)
    c_mean = comp.mean(axis=0)
    own = comp.std(axis=0, ddof=1) / math.sqrt(k)
    se = np.maximum(own, pooled_se(own))
    noisy = se > comp_floor
    se_eff = np.maximum(se, comp_floor)
    # floor > 0 wherever the mean difference is nonzero, so z is finite.
    z = np.divide(c_mean, se_eff, out=np.zeros_like(c_mean), where=c_mean != 0)
    from scipy.special import stdtr

    p = np.where(noisy, 2.0 * stdtr(k - 1, -np.abs(z)),
                 np.where(np.abs(z) > Z_THRESHOLD, 0.0, 1.0))
    p_pixel = np.minimum(1.0, 4.0 * p.min(axis=2))
    z_lum, noisy_lum = z[..., 0], noisy[..., 0]

    every = np.ones(diff.shape[:2], bool)
    whole = _pixel_tests(comp[..., 0], z_lum, noisy_lum, p_pixel, every)
    n_px = whole["pixels"]
    out.update({
        "se_mean": whole["se_mean"],
        "t_mean": whole["t_mean"],
        "mean_threshold": whole["mean_threshold"],
        "median_pixel_se": float(np.median(own[..., 0])),
        "fraction_noisy": whole["noisy_pixels"] / n_px,
        "fraction_abs_z_gt_3": whole["count_abs_z_gt_3"] / n_px,
        "null_fraction_per_noisy_pixel": null_fraction(k - 1),
        "expected_fraction_abs_z_gt_3": whole["expected_count"] / n_px,
        "bound_fraction_abs_z_gt_3": whole["count_bound"] / n_px,
        "mean_abs_z": float(np.mean(np.abs(z_lum))),
        "max_abs_z": float(np.max(np.abs(z[..., 1:]))),
        "tests": whole,
        "_z": z[..., 1:],
    })
    out["reasons"] += _test_reasons(whole, "whole image")
    on_edges = _pixel_tests(comp[..., 0], z_lum, noisy_lum, p_pixel, edges)
    out["edge_count"] = {k: on_edges[k] for k in ("noisy_pixels", "count_abs_z_gt_3",
                                                  "expected_count", "count_bound", "count_ok")}
    out["reasons"] += _test_reasons(on_edges, "edge pixels")[1:2]
    if _tests_pass(whole) and on_edges["count_ok"]:
        out.update(verdict=AGREE, difference=NONE, _differing=np.zeros_like(every))
        return out
    differing = benjamini_hochberg(p_pixel, FDR_MAP)
    region = dilate(differing)
    # Edge pixels beyond the differing ones: a tail count of their own, whose excess over
    # the null expectation is a weak difference along the edges (a silhouette moved by a
    # fraction of a pixel).
    edge_tests = _pixel_tests(comp[..., 0], z_lum, noisy_lum, p_pixel, edges & ~region)
    weak = np.zeros_like(differing)
    if not edge_tests["count_ok"]:
        weak = edges & ~region & noisy_lum & (np.abs(z_lum) > Z_THRESHOLD)
    excess = max(0.0, edge_tests["count_abs_z_gt_3"] - edge_tests["expected_count"]) \
        if weak.any() else 0.0
    residual = _pixel_tests(comp[..., 0], z_lum, noisy_lum, p_pixel, ~(region | edges))
    outside = _pixel_tests(comp[..., 0], z_lum, noisy_lum, p_pixel, ~region)
    out.update(residual_tests=residual, edge_tests=edge_tests, outside_tests=outside,
               _differing=differing | weak)
    out["reasons"] += _test_reasons(edge_tests, "other edge pixels")
    out["reasons"] += _test_reasons(residual, "away from edges and differing pixels")
    if not outside["mean_ok"]:
        out["reasons"] += _test_reasons(outside, "outside the differing pixels")[:1]
    _judge(out, diff, differing, weak, excess, edges, mean_b, residual=residual,
           outside=outside)
    return out


def public(stats: dict[str, Any]) -> dict[str, Any]:
    """``stats`` without the private image entries (for JSON)."""
    return {k: v for k, v in stats.items() if not k.startswith("_")}
