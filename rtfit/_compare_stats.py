"""Statistics of ``rtfit compare``: differences of two renders and a verdict that follows from them.

A render is a stack of ``K`` independent *batches* (``K`` seeds, ``spp/K`` samples
each), or a single deterministic image. A pair ``(a, b)`` is compared through
its batch differences ``d_k = a_k − b_k`` (a deterministic side repeats its one
image), which are independent and identically distributed over ``k``:

* per pixel and channel: ``d̄ = mean_k d_k``, ``SE = sd_k(d_k)/√K`` and
  ``z = d̄ / max(SE, floor)``; under "no systematic difference" and Gaussian
  batch means, ``z`` follows Student's t with ``K − 1`` degrees of freedom;
* image mean: ``m_k = mean_pixels d_k``, ``SE(mean) = sd_k(m_k)/√K``,
  ``t_mean = mean_k m_k / SE(mean)``.

The SE floor is the float32 rounding of a ``N``-sample average,
``N·ε₃₂·max(|a|, |b|)`` (``ε₃₂ = 2⁻²³``, ``N`` = samples per pixel): pixels
whose batches are bit-identical (a directly seen flat emitter, the background)
then count as agreeing when their difference is rounding, and as a real
difference otherwise.

Verdict of a stochastic pair: "agree within noise" only when
``|t_mean| < 3`` *and* the number of pixel-channels with ``|z| > 3`` is at
most ``2·p₀·m + 3·√(m·p₀(1 − p₀))``. Here ``p₀ = P(|t_{K−1}| > 3)`` is the
null expectation (0.27 % for a Gaussian; 0.90 % for t with 15 dof) and ``m``
the number of pixel-channels whose SE is above the floor; the others carry no
measurable noise, so any ``|z| > 3`` there is a real difference. The factor 2
leaves room for batch means that are not Gaussian (few samples per batch,
rare bright paths); the second term is the binomial 3σ of the count. The noise
calibration (two halves of one stochastic render compared with the same rule)
measures how much of that room real renders use.

A deterministic pair has no noise: it is "identical" when every difference is
within the rounding floor, and "differ" otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

EPS32 = float(np.finfo(np.float32).eps)  # 2^-23
Z_THRESHOLD = 3.0
MEAN_THRESHOLD = 3.0
EXCESS_FACTOR = 2.0

AGREE = "agree within noise"
DIFFER = "differ"
IDENTICAL = "identical"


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


def null_fraction(dof: int, threshold: float = Z_THRESHOLD) -> float:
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


def fraction_bound(p0: float, n: int) -> float:
    """Largest |z|>3 fraction still called noise: 2·p0 plus the binomial 3σ of the count."""
    return EXCESS_FACTOR * p0 + 3.0 * math.sqrt(p0 * (1.0 - p0) / max(n, 1))


def _differences(a: Batches, b: Batches) -> np.ndarray:
    if a.stochastic and b.stochastic and a.count != b.count:
        raise ValueError(f"paired batches need equal counts, not {a.count} and {b.count}")
    k = max(a.count, b.count)
    ai = a.images if a.count == k else np.broadcast_to(a.images[:1], (k, *a.images.shape[1:]))
    bi = b.images if b.count == k else np.broadcast_to(b.images[:1], (k, *b.images.shape[1:]))
    return ai.astype(np.float64) - bi.astype(np.float64)


def compare_batches(a: Batches, b: Batches) -> dict[str, Any]:
    """Statistics of ``a − b`` and the verdict (see the module docstring).

    Returns:
        A JSON-ready dict; ``z`` and ``abs_diff`` images are returned under the
        private keys ``_z`` and ``_abs_diff`` (arrays, not for JSON).
    """
    if a.images.shape[1:] != b.images.shape[1:]:
        raise ValueError(f"image shapes differ: {a.images.shape[1:]} vs {b.images.shape[1:]}")
    d = _differences(a, b)
    k = d.shape[0]
    diff = d.mean(axis=0)
    absd = np.abs(diff)
    n = int(diff.size)
    spp = max(a.spp, b.spp)
    floor = spp * EPS32 * np.maximum(np.abs(a.mean), np.abs(b.mean))
    out: dict[str, Any] = {
        "rmse": float(np.sqrt(np.mean(diff * diff))),
        "mean_diff": float(diff.mean()),
        "mean_abs_diff": float(absd.mean()),
        "max_abs_diff": float(absd.max()),
        "mean_a": float(a.mean.mean()),
        "mean_b": float(b.mean.mean()),
        "relative_mean_diff": float(diff.mean() / max(abs(b.mean.mean()), 1e-30)),
        "batches": k,
        "spp": spp,
        "pixels": int(diff.shape[0] * diff.shape[1]),
        "se_floor": "spp * 2^-23 * max(|a|, |b|) per pixel-channel (float32 rounding)",
    }
    stochastic = a.stochastic or b.stochastic
    out["kind"] = "stochastic" if stochastic else "deterministic"
    if stochastic and not d.any():  # e.g. the two stock renders of a scene without glass
        out.update({"se_mean": 0.0, "t_mean": 0.0, "fraction_noisy": 0.0,
                    "fraction_abs_z_gt_3": 0.0, "expected_fraction_abs_z_gt_3": 0.0,
                    "bound_fraction_abs_z_gt_3": 0.0, "verdict": IDENTICAL,
                    "reasons": ["every batch difference is exactly zero"],
                    "_z": np.zeros_like(diff), "_abs_diff": absd, "_diff": diff})
        return out
    if not stochastic:
        within = absd <= floor
        out.update({
            "fraction_beyond_rounding": float(1.0 - within.mean()),
            "verdict": IDENTICAL if within.all() else DIFFER,
            "reasons": ["no noise: every difference is float32 rounding"] if within.all() else [
                f"no noise: {100 * (1 - within.mean()):.3g} % of pixel-channels differ beyond "
                f"float32 rounding; mean difference {diff.mean():.4g}, "
                f"max |diff| {absd.max():.4g}"],
            "_z": None,
            "_abs_diff": absd,
            "_diff": diff,
        })
        return out
    if k < 2:
        raise ValueError("a stochastic comparison needs at least 2 batches")
    se = d.std(axis=0, ddof=1) / math.sqrt(k)
    noisy = se > floor  # pixel-channels with measurable noise; the rest must match to rounding
    se_eff = np.maximum(se, floor)
    # floor > 0 wherever diff != 0 (diff != 0 implies max(|a|, |b|) > 0), so z is finite.
    z = np.divide(diff, se_eff, out=np.zeros_like(diff), where=diff != 0)
    frac = float(np.mean(np.abs(z) > Z_THRESHOLD))
    p0 = null_fraction(k - 1)
    n_noisy = int(noisy.sum())
    expected = p0 * n_noisy / n
    bound = fraction_bound(p0, n_noisy) * n_noisy / n
    means = d.reshape(k, -1).mean(axis=1)
    se_mean = float(means.std(ddof=1) / math.sqrt(k))
    t_mean = float(diff.mean() / se_mean) if se_mean > 0 else (
        0.0 if diff.mean() == 0 else math.copysign(math.inf, diff.mean()))
    reasons = []
    mean_ok = abs(t_mean) < MEAN_THRESHOLD
    frac_ok = frac <= bound
    reasons.append(
        f"mean difference {diff.mean():.4g} = {t_mean:.3g} SE(mean) (SE {se_mean:.3g}); "
        + ("within" if mean_ok else "beyond") + f" ±{MEAN_THRESHOLD:g} SE")
    reasons.append(
        f"|z| > {Z_THRESHOLD:g} in {100 * frac:.3g} % of pixel-channels; null expectation "
        f"{100 * expected:.3g} % ({100 * p0:.3g} % of the {100 * n_noisy / n:.3g} % with noise, "
        f"t with {k - 1} dof), bound {100 * bound:.3g} %: "
        + ("consistent with noise" if frac_ok else "too many"))
    out.update({
        "se_mean": se_mean,
        "t_mean": t_mean,
        "median_pixel_se": float(np.median(se)),
        "fraction_noisy": n_noisy / n,
        "fraction_abs_z_gt_3": frac,
        "fraction_abs_z_gt_3_noise_free": float(np.mean(np.abs(z[~noisy]) > Z_THRESHOLD))
        if n_noisy < n else 0.0,
        "null_fraction_per_noisy_pixel": p0,
        "expected_fraction_abs_z_gt_3": expected,
        "bound_fraction_abs_z_gt_3": bound,
        "mean_abs_z": float(np.mean(np.abs(z))),
        "max_abs_z": float(np.max(np.abs(z))),
        "verdict": AGREE if (mean_ok and frac_ok) else DIFFER,
        "reasons": reasons,
        "_z": z,
        "_abs_diff": absd,
        "_diff": diff,
    })
    return out


def public(stats: dict[str, Any]) -> dict[str, Any]:
    """``stats`` without the private image entries (for JSON)."""
    return {k: v for k, v in stats.items() if not k.startswith("_")}
