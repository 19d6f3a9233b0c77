"""The verdict of ``rtfit compare`` (``rtfit._compare_stats``) on constructed batches.

Constructed batches have statistics known exactly (a mean of t SE, a given number
of pixels at a given z, pixels that differ on or off the edges), and are checked
against the rule as the module documents it: the null fraction from the t density
and the count bound from the binomial distribution, both computed here. Random
batches (Gaussian noise, and the rare-path noise of a path tracer choosing a
reflection at glass with probability F) show the false-alarm rate.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtfit._compare_stats import (
    AGREE,
    IDENTICAL,
    MATERIAL,
    Batches,
    compare_batches,
    edge_mask,
    mean_threshold,
    null_fraction,
)

K = 16  # batches: t with 15 degrees of freedom
H, W = 40, 50  # 2000 pixels
SHAPE = (H, W, 3)
S_PIXEL, S_MEAN = 0.04, 0.004  # per-batch noise: pixel by pixel, and shared by the image
BASE = 1.0  # the image's value: the image-level effect is relative to it
PIXEL_SE = math.hypot(S_PIXEL, S_MEAN) / math.sqrt(K)  # every pixel's and channel's SE
MEAN_SE = S_MEAN / math.sqrt(K)  # the image mean's SE


def t_tail(dof: int, threshold: float = 3.0) -> float:
    """P(|T| > threshold) for Student's t, by the trapezoid rule on its density: 2·10⁶
    steps leave a relative error near 1e-8; the tail beyond 400 is below 1e-30."""
    c = math.lgamma((dof + 1) / 2) - math.lgamma(dof / 2) - 0.5 * math.log(dof * math.pi)
    t = np.linspace(threshold, 400.0, 2_000_001)
    return float(2 * np.trapezoid(np.exp(c - (dof + 1) / 2 * np.log1p(t * t / dof)), t))


def binomial_quantile(n: int, p: float, level: float) -> int:
    """The smallest c with P(X <= c) >= level, X ~ Binomial(n, p), by summing the pmf."""
    total, c = 0.0, 0
    while True:
        total += math.comb(n, c) * p**c * (1 - p) ** (n - c)
        if total >= level:
            return c
        c += 1


def unit_noise(count: int, seed: int = 0) -> np.ndarray:
    """``count`` mutually orthogonal batch sequences (K, count), each of mean 0 and sample
    standard deviation 1 exactly."""
    x = np.random.default_rng(seed).standard_normal((K, count))
    q, _ = np.linalg.qr(x - x.mean(axis=0))  # centred columns span a zero-mean space
    return q * math.sqrt(K - 1)


def constructed(mu: np.ndarray, s_mean: float = S_MEAN) -> tuple[Batches, Batches]:
    """A stochastic render whose batch differences from a deterministic one are
    d_k = mu + S_PIXEL·sign·e_k + S_MEAN·f_k, sign = ±1 per pixel in a checkerboard.

    Then the mean difference is mu exactly, every pixel's (and channel's) SE is
    PIXEL_SE, its neighbours' too (so the pooled SE is the same), and the image mean's
    SE is MEAN_SE (the ±e terms cancel in it): z and t_mean are known exactly.
    """
    e, f = unit_noise(2).T
    yy, xx = np.indices((H, W))
    sign = np.where((yy + xx) % 2 == 0, 1.0, -1.0)[..., None]
    d = mu + S_PIXEL * sign * e[:, None, None, None] + s_mean * f[:, None, None, None]
    base = np.full(mu.shape, BASE)
    return Batches(base + d, 256, True), Batches(base[None], 256, False)


def at_pixels(pixels: list[tuple[int, int]], z: float) -> np.ndarray:
    """mu that puts the given pixels (every channel) at ``z`` SE, signs alternating."""
    mu = np.zeros(SHAPE)
    for i, (y, x) in enumerate(pixels):
        mu[y, x] = z * PIXEL_SE * (1 if i % 2 == 0 else -1)
    return mu


EDGES = np.zeros((H, W), bool)
EDGES[:, 20:24] = True  # a vertical band of edge pixels, 8 % of the image
ON_EDGE = [(2 + 3 * i, 21) for i in range(12)]
OFF_EDGE = [(2 + 3 * i, 40) for i in range(12)]


def test_the_null_fraction_and_the_thresholds_follow_the_t_distribution():
    p0 = t_tail(K - 1)
    assert p0 == pytest.approx(0.0090, abs=5e-5)  # "0.90 % for t with 15 dof"
    assert null_fraction(K - 1) == pytest.approx(p0, rel=1e-7)  # t_tail's own error: 1e-8
    assert null_fraction(math.inf) == pytest.approx(math.erfc(3 / math.sqrt(2)), rel=1e-12)
    # The image-mean threshold: 3, or the t quantile at 0.995 where that is larger.
    assert mean_threshold(15) == 3.0  # t_15 quantile 2.947
    assert mean_threshold(1) == pytest.approx(63.657, abs=1e-3)  # two batches
    assert t_tail(3, mean_threshold(3)) == pytest.approx(0.01, rel=1e-4)  # 4 batches


@pytest.mark.parametrize("t, verdict", [(0.0, AGREE), (2.9, AGREE), (-2.9, AGREE),
                                        (3.1, MATERIAL), (-3.1, MATERIAL), (8.0, MATERIAL)])
def test_a_global_offset_is_material_when_the_image_mean_detects_it(t, verdict):
    st = compare_batches(*constructed(np.full(SHAPE, t * MEAN_SE)))
    assert st["t_mean"] == pytest.approx(t, abs=1e-9)
    assert st["se_mean"] == pytest.approx(MEAN_SE, rel=1e-9)
    assert st["median_pixel_se"] == pytest.approx(PIXEL_SE, rel=1e-9)
    assert st["fraction_abs_z_gt_3"] == 0  # |z| = |t|·MEAN_SE/PIXEL_SE < 0.8 everywhere
    assert st["verdict"] == verdict
    if verdict == MATERIAL:  # no pixel stands out: the offset is everywhere, and large
        d = st["differing_pixels"]
        assert d["count"] == 0
        assert d["relative_image_effect"] == pytest.approx(abs(t) * MEAN_SE / BASE, rel=1e-9)
        assert d["relative_image_effect"] > 1e-3  # 3.1 SE = 0.31 % of the image mean
        assert "image-level effect" in " ".join(st["reasons"])


def test_a_significant_mean_shift_below_the_material_threshold_is_small():
    s_mean = 1e-4  # SE(mean) 2.5e-5: 5 SE is 0.0125 % of the image mean
    st = compare_batches(*constructed(np.full(SHAPE, 5 * s_mean / math.sqrt(K)), s_mean))
    assert st["t_mean"] == pytest.approx(5.0, abs=1e-9)
    assert st["difference"] == "small"
    assert st["verdict"] == "differs by less than 0.013 % of the image mean"
    assert st["differing_pixels"]["relative_image_effect"] == pytest.approx(1.25e-4, rel=1e-9)


def test_the_count_of_large_z_decides_at_the_binomial_bound():
    p0 = t_tail(K - 1)
    bound = binomial_quantile(H * W, p0, 0.99)  # 28 of 2000 (18 expected)
    assert bound == 28
    everywhere = [(y, x) for y in range(H) for x in range(W)]
    # z = 3.5: beyond 3, but the extremes test never finds it (its p-value, x 4 for the
    # four statistics of a pixel, is above 1 %), so the count alone decides.
    for count, verdict in [(0, AGREE), (10, AGREE), (bound, AGREE),
                           (bound + 1, MATERIAL), (60, MATERIAL)]:
        st = compare_batches(*constructed(at_pixels(everywhere[:count], 3.5)))
        assert st["fraction_abs_z_gt_3"] == count / (H * W)
        assert st["tests"]["count_abs_z_gt_3"] == count
        assert st["tests"]["extreme_pixels"] == 0
        assert abs(st["t_mean"]) < 0.05  # the signs alternate: the mean stays near 0
        assert st["fraction_noisy"] == 1.0
        assert st["expected_fraction_abs_z_gt_3"] == pytest.approx(p0, rel=1e-7)
        assert st["tests"]["count_bound"] == bound
        assert st["verdict"] == verdict, count


def test_a_few_edge_pixels_that_differ_are_a_localised_difference():
    st = compare_batches(*constructed(at_pixels(ON_EDGE, 8.0)), edges=EDGES)
    d = st["differing_pixels"]
    assert (d["count"], d["on_edges"], d["edge_share"]) == (12, 12, 1.0)
    assert d["max_abs_diff"] == pytest.approx(8 * PIXEL_SE, rel=1e-9)
    # The image-level effect: 12 pixels x 8 SE over 2000 pixels, relative to the image's 1.
    assert d["relative_image_effect"] == pytest.approx(12 * 8 * PIXEL_SE / (H * W), rel=1e-9)
    assert d["relative_image_effect"] < 1e-3
    assert d["bbox_xywh"] == [21, 2, 1, 34]
    x = math.ceil(8 * PIXEL_SE * 1000) / 1000  # 0.0804 rounded up to two digits
    assert st["verdict"] == f"differs by less than {x:.2g} at 12 edge pixels"
    assert st["difference"] == "localised"
    assert st["residual_tests"]["mean_ok"] and st["residual_tests"]["count_ok"]
    assert np.array_equal(np.argwhere(st["_differing"]), ON_EDGE)


def test_many_weak_differences_along_an_edge_are_a_localised_difference():
    """16 edge pixels at z = 3.5 (none beyond noise one by one: their p-value, x 4, is above
    the 5 % false-discovery rate) are too many for the edges' own tail count."""
    weak = [(2 + 2 * i, 22) for i in range(16)]
    st = compare_batches(*constructed(at_pixels(weak, 3.5)), edges=EDGES)
    expected = EDGES.sum() * t_tail(K - 1)  # 160 noisy edge pixels x 0.90 %
    assert st["edge_tests"]["count_abs_z_gt_3"] == 16
    assert st["edge_tests"]["expected_count"] == pytest.approx(expected, rel=1e-7)
    assert st["edge_tests"]["count_bound"] == binomial_quantile(160, t_tail(K - 1), 0.99)
    d = st["differing_pixels"]
    assert d["beyond_noise_one_by_one"] == 0 and d["edge_pixels_with_abs_z_gt_3"] == 16
    assert d["count"] == d["on_edges"] == round(16 - expected) == 15
    assert d["relative_image_effect"] == pytest.approx(
        (16 - expected) * 3.5 * PIXEL_SE / (H * W), rel=1e-9)
    x = math.ceil(3.5 * PIXEL_SE * 1000) / 1000  # 0.0352 rounded up to two digits
    assert st["verdict"] == f"differs by less than {x:.2g} at 15 edge pixels"
    # The same pixels away from the edges are within what noise gives 2000 pixels (28).
    off = [(y, x + 18) for y, x in weak]
    st = compare_batches(*constructed(at_pixels(off, 3.5)), edges=EDGES)
    assert st["tests"]["count_abs_z_gt_3"] == 16 and st["edge_count"]["count_abs_z_gt_3"] == 0
    assert st["verdict"] == AGREE


@pytest.mark.parametrize("pixels, z, why", [
    (OFF_EDGE, 8.0, "0 % of the differing pixels are edge pixels"),
    (ON_EDGE, 30.0, "image-level effect"),  # 12 x 30 SE / 2000 = 1.8e-3 of the mean
    ([(y, x) for y in range(0, H, 2) for x in (20, 22)], 8.0, "2 % of the pixels differ"),
])
def test_differences_off_the_edges_large_or_widespread_are_material(pixels, z, why):
    st = compare_batches(*constructed(at_pixels(pixels, z)), edges=EDGES)
    assert st["differing_pixels"]["count"] == len(pixels)
    assert st["verdict"] == MATERIAL and st["difference"] == "material"
    assert why in " ".join(st["reasons"])


def test_pixels_without_noise_must_agree_to_float32_rounding():
    """Pixels whose batches (and whose neighbours' batches) are identical have no noise to
    hide in: their difference counts against the rounding floor spp·2⁻²³·max(|a|, |b|)."""
    a, b = constructed(np.zeros(SHAPE))
    floor = 256 * 2.0**-23 * BASE
    quiet = a.images.copy()
    quiet[:, :10] = BASE + 0.5 * floor  # rows 0-9 noise-free (row 9 pools noisy row 10)
    st = compare_batches(Batches(quiet, 256, True), b)
    assert st["fraction_noisy"] == pytest.approx(1 - 9 / 40)
    assert st["fraction_abs_z_gt_3"] == 0 and st["verdict"] == AGREE
    quiet[:, :10] = BASE + 4 * floor  # beyond rounding: found, pixel by pixel
    st = compare_batches(Batches(quiet, 256, True), b)
    assert st["differing_pixels"]["count"] == 9 * W
    assert st["verdict"] == MATERIAL


def test_batches_that_do_not_differ_at_all_are_identical():
    a, _ = constructed(np.zeros(SHAPE))
    st = compare_batches(a, a)
    assert st["verdict"] == IDENTICAL and st["reasons"] == ["every batch difference is "
                                                            "exactly zero"]


def test_the_edge_mask_marks_both_sides_of_a_step():
    img = np.zeros((6, 8, 3))
    img[:, 4:] = 1.0  # a vertical step between columns 3 and 4
    img[0, 0] = 0.05  # below 10 % of the 99th percentile (1): no edge
    mask = edge_mask(img)
    assert np.array_equal(np.argwhere(mask.any(axis=0)).ravel(), [3, 4])
    assert mask[:, 3].all() and mask[:, 4].all() and mask.sum() == 12


# --- the statistics on random batches -------------------------------------------------------


def test_gaussian_noise_agrees_in_at_least_95_of_100_trials():
    rng = np.random.default_rng(12345)
    shape = (30, 40, 3)
    truth = rng.uniform(0.2, 0.8, shape)
    alarms, fracs = 0, []
    for _ in range(100):
        a = Batches(truth + rng.normal(0, 0.01, (K, *shape)), 256, True)
        b = Batches(truth[None] + rng.normal(0, 0.02, (K, *shape)), 256, True)
        st = compare_batches(a, b)
        alarms += st["verdict"] != AGREE
        fracs.append(st["fraction_abs_z_gt_3"])
    assert alarms <= 5  # the three tests' levels add up to 3 %
    # The pooled SE only makes |z| smaller: fewer |z| > 3 than the t null, but not none.
    assert 0.1 * null_fraction(K - 1) < np.mean(fracs) < null_fraction(K - 1)


def rare_path_batches(rng: np.random.Generator, shape: tuple[int, int]) -> tuple[Batches, Batches]:
    """A course-like render (the expected value, with a little stratification noise)
    against a path tracer that takes a bright reflection with probability 0.04 per
    sample, 4 samples per batch: in 0.96⁶⁴ = 7 % of the pixels none of the 64 samples
    takes it, and that pixel's own batches are all alike."""
    p, delta, base = 0.04, np.array([2.0, 1.5, 1.0]), 0.5
    events = rng.binomial(4, p, (K, *shape))[..., None]
    stock = base + delta * events / 4.0
    course = base + p * delta + rng.normal(0, 1e-3, (K, *shape, 3))
    return Batches(course, 64, True), Batches(stock, 64, True)


def test_rare_paths_that_a_pixel_missed_are_no_false_alarm():
    rng = np.random.default_rng(2024)
    alarms, missed = 0, []
    for _ in range(100):
        a, b = rare_path_batches(rng, (30, 40))
        missed.append(np.mean(np.all(b.images == 0.5, axis=(0, 3))))
        st = compare_batches(a, b)
        alarms += st["verdict"] != AGREE
        assert st["difference"] != "material"
    assert np.mean(missed) == pytest.approx(0.96**64, abs=0.01)  # the pixels that missed it
    assert alarms <= 5


def test_a_small_systematic_shift_is_found():
    rng = np.random.default_rng(7)
    shape = (30, 40, 3)
    truth = rng.uniform(0.2, 0.8, shape)
    noise = rng.normal(0, 0.02, (K, *shape))
    st = compare_batches(Batches(truth[None], 256, False),
                         Batches(truth + 0.002 + noise, 256, True))  # 0.4 SE per pixel
    assert st["verdict"] == MATERIAL and st["t_mean"] < -3
    # A difference in a pixel without noise counts, however small against the others' SE.
    exact = truth.copy()
    exact[0, 0, 0] += 1e-3
    det = Batches(exact[None], 256, False)
    flat = Batches(np.repeat(truth[None], K, axis=0), 256, True)
    corner = np.zeros(shape[:2], bool)
    corner[0, 0] = True  # that pixel is an edge pixel, as few others are
    st = compare_batches(det, flat, edges=corner)
    assert st["differing_pixels"]["count"] == 1 and st["difference"] == "localised"
    assert st["verdict"] == "differs by less than 0.001 at 1 edge pixel"


def test_deterministic_pairs_have_no_noise_and_honour_rounding():
    img = np.random.default_rng(1).uniform(0, 1, (8, 8, 3)).astype(np.float32)
    a = Batches(img[None], 1, False)
    assert compare_batches(a, a)["verdict"] == IDENTICAL
    nudged = Batches(np.nextafter(img, np.float32(2))[None], 1, False)  # one ulp
    assert compare_batches(a, nudged)["verdict"] == IDENTICAL
    moved = Batches((img + 1e-4)[None], 1, False)
    st = compare_batches(a, moved)
    assert st["verdict"] == MATERIAL and st["mean_diff"] == pytest.approx(-1e-4, rel=1e-3)
    assert st["differing_pixels"]["count"] == 64


def test_two_batches_are_enough():
    rng = np.random.default_rng(3)
    truth = rng.uniform(0.2, 0.8, (12, 16, 3))
    a = Batches(truth + rng.normal(0, 0.01, (2, 12, 16, 3)), 8, True)
    b = Batches(truth + rng.normal(0, 0.01, (2, 12, 16, 3)), 8, True)
    st = compare_batches(a, b)
    assert st["batches"] == 2 and st["mean_threshold"] == pytest.approx(63.657, abs=1e-3)
    assert st["verdict"] == AGREE
