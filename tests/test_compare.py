"""Tests of ``rtfit.compare`` (module ``rtfit.comparison``) and ``rtfit compare``.

The agreement on ``scenes/crosscheck.cfg`` is asserted from the report's own
statistics, and the verdict is shown to fail when the stock side's glass has
η + 0.05. The verdict rule is checked on constructed batches whose statistics
are known exactly (a mean of t SE, a given number of |z| > 3 pixels), against
the rule as the module documents it, with its null fraction computed here
from the t density; and on synthetic batches with known noise.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import pathlib

import numpy as np
import pytest

import rtfit
from rtfit import cli
from rtfit import scene as sc
from rtfit._compare_stats import (
    AGREE,
    DIFFER,
    IDENTICAL,
    Batches,
    compare_batches,
    null_fraction,
)
from rtfit.errors import CompareError

ROOT = pathlib.Path(__file__).resolve().parents[1]
CROSSCHECK = ROOT / "scenes" / "crosscheck.cfg"
SIZE = (96, 72)
SPP = 256

HEADER = """image 48 36
camera eye 0 0.3 6 lookat 0 0 0 up 0 1 0 fovy 40
background 0.6 0.4 0.2
max_depth 4
material backdrop emissive radiance 0.9 0.9 0.9 radiance2 0.1 0.15 0.5 check_size 0.5
material mirror perfect_specular kr 0.8 0.8 0.8
sphere center 1.2 0 0 radius 0.9 material mirror
"""


@pytest.fixture(scope="module")
def crosscheck(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    stages: list[tuple[str, int, int]] = []
    report = rtfit.compare(CROSSCHECK, spp=SPP, size=SIZE, out_dir=out,
                           progress=lambda s, d, t: stages.append((s, d, t)))
    return report, out, stages


def _eta_shifted(scene, delta):
    mats = tuple(dataclasses.replace(m, eta=m.eta + delta)
                 if isinstance(m, sc.SpecularRefraction) else m
                 for m in scene.materials)
    return dataclasses.replace(scene, materials=mats)


# --- the agreement on crosscheck.cfg --------------------------------------------------------


@pytest.mark.slow  # shares one ~15 s comparison at 96x72, 256 spp
@pytest.mark.parametrize("a, b", [("course_exact", "stock_dielectric"),
                                  ("course_schlick", "stock_schlick")])
def test_course_agrees_with_stock_path_within_noise(crosscheck, a, b):
    report, _, _ = crosscheck
    p = report.pair(a, b)
    assert p["expected"] == "agree" and p["kind"] == "stochastic"
    assert abs(p["mean_diff"]) < 3 * p["se_mean"]
    assert p["fraction_abs_z_gt_3"] <= p["bound_fraction_abs_z_gt_3"]
    assert p["verdict"] == AGREE and p["as_expected"] is True
    # Both sides integrate over the pixel: their images are close, not just their means.
    assert p["rmse"] < 0.03 and abs(p["relative_mean_diff"]) < 2e-3


@pytest.mark.slow  # shares one ~15 s comparison at 96x72, 256 spp
def test_the_report_is_ok_exactly_when_the_expected_agreements_hold(crosscheck):
    report, _, _ = crosscheck
    assert report.ok and not report.surprises
    assert [p["as_expected"] for p in report.pairs if p["expected"] == "agree"] == [True, True]
    assert report.noise_calibration["verdict"] == AGREE


@pytest.mark.slow  # shares one ~15 s comparison at 96x72, 256 spp
def test_schlick_error_is_a_deterministic_difference(crosscheck):
    report, _, _ = crosscheck
    p = report.pair("course_schlick", "course_exact")
    assert p["kind"] == "deterministic" and p["verdict"] == DIFFER and p["as_expected"]
    schlick = rtfit.render(CROSSCHECK, fresnel="schlick", size=SIZE)
    exact = rtfit.render(CROSSCHECK, fresnel="exact", size=SIZE)
    diff = np.abs(schlick.astype(np.float64) - exact)
    assert p["max_abs_diff"] == pytest.approx(diff.max(), rel=1e-6)
    assert p["fraction_beyond_rounding"] == pytest.approx(np.mean(diff > 0), abs=0.02)
    # Schlick against exact Fresnel in the path tracer: a real difference there too.
    q = report.pair("stock_schlick", "stock_dielectric")
    assert q["verdict"] == DIFFER and abs(q["t_mean"]) > 5


@pytest.mark.slow  # shares one ~15 s comparison at 96x72, 256 spp
def test_noise_calibration_stays_within_the_bound(crosscheck):
    report, _, _ = crosscheck
    c = report.noise_calibration
    assert c["verdict"] == AGREE
    assert c["expected_fraction_abs_z_gt_3"] > 0
    assert c["excess_ratio"] < 2.0  # the bound's factor 2 is not used up by real renders


@pytest.mark.slow  # shares one ~15 s comparison at 96x72, 256 spp
def test_explanations_quantify_each_systematic_difference(crosscheck):
    report, _, _ = crosscheck
    counting = report.explanation("max_depth_counts_vertices")["measured"]
    assert counting["course_1_vs_mitsuba_2"]["verdict"] == AGREE
    assert counting["course_1_vs_mitsuba_1"]["verdict"] == DIFFER
    assert counting["course_1_vs_mitsuba_1"]["mean_diff"] > 0  # Mitsuba 1 misses a ray
    assert counting["course_1_vs_mitsuba_3"]["verdict"] == DIFFER
    assert counting["course_1_vs_mitsuba_3"]["mean_diff"] < 0  # Mitsuba 3 adds one

    cutoff = report.explanation("depth_cutoff_value")["measured"]
    assert cutoff["with_scene_background"]["verdict"] == DIFFER
    assert cutoff["with_scene_background"]["mean_diff"] > 0  # background for cut-off rays
    assert cutoff["with_black_background"]["verdict"] == AGREE

    (eta2,) = report.explanation("eta_squared_scaling")["measured"]["results"]
    assert eta2["eta"] == 1.5
    assert abs(eta2["ratio"] - 2.25) < max(4 * eta2["ratio_se"], 1e-4)
    assert eta2["schlick_plugin_mean"] == pytest.approx(1 - 0.04**2, abs=0.01)

    black = report.explanation("emitter_black_bsdf")["measured"]
    assert black["pixels_dark_in_course"] > 100
    assert black["max_stock_radiance_there"] == 0.0
    assert black["mean_stock_radiance_elsewhere"] > 0.01

    pix = report.explanation("pixel_integration")["measured"]
    assert pix["pixel_centre_course_vs_stock"]["verdict"] == DIFFER
    assert pix["pixel_integrated_course_vs_stock"]["verdict"] == AGREE

    errors = report.fresnel
    assert errors["1.5"]["entering"]["max_abs_error"] < 0.05
    assert errors["1.5"]["exiting"]["max_abs_error"] > 0.5  # near the critical angle
    assert errors["2.42"]["exiting"]["critical_angle_deg"] == pytest.approx(
        math.degrees(math.asin(1 / 2.42)))


@pytest.mark.slow  # shares one ~15 s comparison at 96x72, 256 spp
def test_outputs_are_written_and_match_the_report(crosscheck):
    report, out, stages = crosscheck
    data = json.loads((out / "report.json").read_text(encoding="utf-8"))
    assert data == json.loads(json.dumps(report.to_dict()))
    for key, name in report.files["renders"].items():
        img = rtfit.read_image(out / name)
        assert img.shape == (SIZE[1], SIZE[0], 3), key
        if key in report.renders:
            assert img.mean() == pytest.approx(report.renders[key]["mean"], rel=1e-5)
    for name in report.files["standard_errors"].values():
        assert rtfit.read_image(out / name).min() >= 0
    pngs = [report.files["montage"], report.files["fresnel_chart"],
            *report.files["differences"].values()]
    assert len(pngs) == 2 + len(report.pairs)
    for name in pngs:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary files
    # Progress was reported for each stock render, batch by batch.
    stock = [s for s in stages if s[0] == "stock_dielectric"]
    assert stock[0][1] == 0 and stock[-1][1] == stock[-1][2] == report.settings["batches"]


# --- the verdict must fail when it should ---------------------------------------------------


@pytest.mark.parametrize("delta", [0.05, -0.05])
def test_verdict_fails_when_eta_differs_by_005(delta):
    scene = rtfit.load_cfg(CROSSCHECK)
    report = rtfit.compare(scene, spp=128, size=SIZE, experiments=False,
                           stock_scene=_eta_shifted(scene, delta))
    for a, b in (("course_exact", "stock_dielectric"), ("course_schlick", "stock_schlick")):
        p = report.pair(a, b)
        assert p["verdict"] == DIFFER and p["as_expected"] is False
        assert p["fraction_abs_z_gt_3"] > 2 * p["bound_fraction_abs_z_gt_3"]
    assert not report.ok and len(report.surprises) == 2


def test_verdict_fails_for_a_depth_off_by_one():
    """Course depth 1 against Mitsuba max_depth 1 (vertex counting ignored): not noise."""
    scene = rtfit.load_cfg(CROSSCHECK)
    black = dataclasses.replace(scene, background=(0.0, 0.0, 0.0))
    cmp = importlib.import_module("rtfit.comparison")
    course, _ = cmp._course(black, fresnel="exact", depth=1, spp=64, batches=16, size=(48, 36),
                            progress=cmp._Progress(None), stage="course")
    results = {}
    for m in (1, 2):
        stock, _ = cmp._stock(black, dielectric="stock", depth=1, mitsuba_depth=m, spp=64,
                              batches=16, size=(48, 36), progress=cmp._Progress(None),
                              stage="stock")
        results[m] = compare_batches(course, stock)["verdict"]
    assert results == {1: DIFFER, 2: AGREE}


# --- the verdict on constructed statistics with known answers -------------------------------

K = 16  # batches: t with 15 degrees of freedom
SHAPE = (40, 50, 3)  # 6000 pixel-channels
S_PIXEL, S_MEAN = 0.04, 0.004  # per-batch noise: pixel by pixel, and shared by the image


def t_tail(dof: int, threshold: float = 3.0) -> float:
    """P(|T| > threshold) for Student's t, by the trapezoid rule on its density: 2·10⁶
    steps leave a relative error near 1e-8; the tail beyond 400 is below 1e-30."""
    c = math.lgamma((dof + 1) / 2) - math.lgamma(dof / 2) - 0.5 * math.log(dof * math.pi)
    t = np.linspace(threshold, 400.0, 2_000_001)
    return float(2 * np.trapezoid(np.exp(c - (dof + 1) / 2 * np.log1p(t * t / dof)), t))


def unit_noise(count: int, seed: int = 0) -> np.ndarray:
    """``count`` mutually orthogonal batch sequences (K, count), each of mean 0 and sample
    standard deviation 1 exactly."""
    x = np.random.default_rng(seed).standard_normal((K, count))
    q, _ = np.linalg.qr(x - x.mean(axis=0))  # centred columns span a zero-mean space
    return q * math.sqrt(K - 1)


def constructed(mu: np.ndarray) -> tuple[Batches, Batches]:
    """A stochastic render whose batch differences from a deterministic one are
    d_k = mu + S_PIXEL·sign·e_k + S_MEAN·f_k, with sign = ±1 in equal numbers.

    Then the mean difference is mu per pixel (and mu.mean() for the image), every pixel's
    SE is sqrt(S_PIXEL² + S_MEAN²)/√K, and the image mean's SE is S_MEAN/√K (the ±e terms
    cancel in it): z and t_mean are known exactly.
    """
    e, f = unit_noise(2).T
    sign = np.where(np.arange(mu.size) % 2 == 0, 1.0, -1.0).reshape(mu.shape)
    d = mu + S_PIXEL * sign * e[:, None, None, None] + S_MEAN * f[:, None, None, None]
    base = np.full(mu.shape, 0.5)
    return Batches(base + d, 256, True), Batches(base[None], 256, False)


PIXEL_SE = math.hypot(S_PIXEL, S_MEAN) / math.sqrt(K)
MEAN_SE = S_MEAN / math.sqrt(K)


@pytest.mark.parametrize("t, verdict", [(0.0, AGREE), (2.9, AGREE), (-2.9, AGREE),
                                        (3.1, DIFFER), (-3.1, DIFFER), (8.0, DIFFER)])
def test_the_mean_alone_decides_when_every_pixel_is_within_noise(t, verdict):
    st = compare_batches(*constructed(np.full(SHAPE, t * MEAN_SE)))
    assert st["t_mean"] == pytest.approx(t, abs=1e-9)
    assert st["se_mean"] == pytest.approx(MEAN_SE, rel=1e-9)
    assert st["median_pixel_se"] == pytest.approx(PIXEL_SE, rel=1e-9)
    assert st["fraction_abs_z_gt_3"] == 0  # |z| = |t|·MEAN_SE/PIXEL_SE < 0.8 everywhere
    assert st["verdict"] == verdict


def test_the_null_fraction_is_the_t_tail():
    p0 = t_tail(K - 1)
    assert p0 == pytest.approx(0.0090, abs=5e-5)  # the module's "0.90 % for t with 15 dof"
    assert null_fraction(K - 1) == pytest.approx(p0, rel=1e-7)  # t_tail's own error: 1e-8
    assert null_fraction(math.inf) == pytest.approx(math.erfc(3 / math.sqrt(2)), rel=1e-12)


def hot_pixels(count: int, z: float = 5.0) -> np.ndarray:
    """mu that puts ``count`` pixel-channels at |z| = ``z`` (alternating signs) and the rest
    at 0."""
    mu = np.zeros(SHAPE).ravel()
    mu[:count] = z * PIXEL_SE * np.where(np.arange(count) % 2 == 0, 1.0, -1.0)
    return mu.reshape(SHAPE)


def test_the_count_of_large_z_decides_at_the_documented_bound():
    m = math.prod(SHAPE)
    p0 = t_tail(K - 1)
    bound = 2 * p0 * m + 3 * math.sqrt(m * p0 * (1 - p0))  # 129.6 of 6000
    assert 0.1 < bound % 1 < 0.9  # not on an integer: the answer does not hinge on rounding
    for count, verdict in [(0, AGREE), (60, AGREE), (int(bound), AGREE),
                           (int(bound) + 1, DIFFER), (200, DIFFER)]:
        st = compare_batches(*constructed(hot_pixels(count)))
        assert st["fraction_abs_z_gt_3"] == count / m
        assert abs(st["t_mean"]) < 0.05  # the signs alternate: the mean stays near 0
        assert st["fraction_noisy"] == 1.0
        assert st["expected_fraction_abs_z_gt_3"] == pytest.approx(p0, rel=1e-7)
        assert st["bound_fraction_abs_z_gt_3"] == pytest.approx(bound / m, rel=1e-7)
        assert st["verdict"] == verdict, count


def test_pixels_without_noise_must_agree_to_float32_rounding():
    """A pixel whose batches are identical has no noise to hide in: its difference counts
    against the rounding floor spp·2⁻²³·max(|a|, |b|)."""
    a, b = constructed(np.zeros(SHAPE))
    floor = 256 * 2.0**-23 * 0.5
    quiet = a.images.copy()
    quiet[:, :10] = 0.5 + 0.5 * floor  # 1500 noise-free pixel-channels, within rounding
    st = compare_batches(Batches(quiet, 256, True), b)
    assert st["fraction_noisy"] == pytest.approx(0.75)
    assert st["fraction_abs_z_gt_3"] == 0 and st["verdict"] == AGREE
    quiet[:, :10] = 0.5 + 4 * floor  # beyond rounding: z = 4 on every one of them
    st = compare_batches(Batches(quiet, 256, True), b)
    assert st["fraction_abs_z_gt_3"] == pytest.approx(0.25)
    assert st["verdict"] == DIFFER


def test_batches_that_do_not_differ_at_all_are_identical():
    a, _ = constructed(np.zeros(SHAPE))
    st = compare_batches(a, a)
    assert st["verdict"] == IDENTICAL and st["reasons"] == ["every batch difference is "
                                                            "exactly zero"]


# --- the statistics on synthetic batches ----------------------------------------------------


def test_statistics_hold_their_false_alarm_rate_on_gaussian_noise():
    rng = np.random.default_rng(12345)
    k, shape = 16, (30, 40, 3)
    truth = rng.uniform(0.2, 0.8, shape)
    alarms, fracs = 0, []
    for _ in range(100):
        a = Batches(truth + rng.normal(0, 0.01, (k, *shape)), 256, True)
        b = Batches(truth[None] + rng.normal(0, 0.02, (k, *shape)), 256, True)
        st = compare_batches(a, b)
        alarms += st["verdict"] != AGREE
        fracs.append(st["fraction_abs_z_gt_3"])
    assert alarms <= 5  # the mean test alone has a 0.9 % false-alarm rate at 15 dof
    assert np.mean(fracs) == pytest.approx(null_fraction(k - 1), rel=0.15)


def test_statistics_detect_a_small_systematic_shift():
    rng = np.random.default_rng(7)
    k, shape = 16, (30, 40, 3)
    truth = rng.uniform(0.2, 0.8, shape)
    noise = rng.normal(0, 0.02, (k, *shape))
    st = compare_batches(Batches(truth[None], 256, False),
                         Batches(truth + 0.002 + noise, 256, True))  # 0.4 SE per pixel
    assert st["verdict"] == DIFFER and st["t_mean"] < -3
    # A difference in a pixel without noise counts, however small against the others' SE.
    exact = truth.copy()
    exact[0, 0, 0] += 1e-3
    det = Batches(exact[None], 256, False)
    flat = Batches(np.repeat(truth[None], k, axis=0), 256, True)
    st = compare_batches(det, flat)
    assert st["verdict"] == DIFFER and st["fraction_abs_z_gt_3"] > 0


def test_deterministic_pairs_have_no_noise_and_honour_rounding():
    img = np.random.default_rng(1).uniform(0, 1, (8, 8, 3)).astype(np.float32)
    a = Batches(img[None], 1, False)
    assert compare_batches(a, a)["verdict"] == IDENTICAL
    nudged = Batches(np.nextafter(img, np.float32(2))[None], 1, False)  # one ulp
    assert compare_batches(a, nudged)["verdict"] == IDENTICAL
    moved = Batches((img + 1e-4)[None], 1, False)
    st = compare_batches(a, moved)
    assert st["verdict"] == DIFFER and st["mean_diff"] == pytest.approx(-1e-4, rel=1e-3)


# --- bad input ------------------------------------------------------------------------------


def test_scene_without_glass_is_refused_with_a_clear_message():
    scene = rtfit.parse_cfg(HEADER + "quad corner -5 -3.5 -3 edge1 10 0 0 edge2 0 7 0 "
                                     "material backdrop\n", "noglass.cfg")
    with pytest.raises(CompareError, match="noglass.cfg has no glass"):
        rtfit.compare(scene, spp=16)
    report = rtfit.compare(scene, spp=32, experiments=False, allow_no_glass=True)
    assert report.pair("course_schlick", "course_exact")["verdict"] == IDENTICAL
    assert report.pair("course_exact", "stock_dielectric")["verdict"] == AGREE
    assert report.ok


def test_emitter_seen_from_behind_cannot_be_expressed():
    scene = rtfit.parse_cfg(HEADER + "material glass specular_refraction eta 1.5\n"
                            "sphere center -1.1 0 0 radius 1 material glass\n"
                            "quad corner -5 -3.5 -3 edge1 0 7 0 edge2 10 0 0 "
                            "material backdrop\n", "behind.cfg")
    with pytest.raises(CompareError, match=r"object 3 \(quad.*seen from behind.*front only"):
        rtfit.compare(scene, spp=16)


@pytest.mark.parametrize("kwargs, message", [
    ({"spp": 1}, "at least 2 batches"),
    ({"max_depth": 65}, "max_depth must be 0..64"),
    ({"stock_scene": "other"}, "same camera"),
])
def test_bad_settings_are_reported(kwargs, message):
    scene = rtfit.load_cfg(CROSSCHECK)
    if kwargs.get("stock_scene") == "other":
        kwargs = {"stock_scene": dataclasses.replace(
            scene, camera=dataclasses.replace(scene.camera, fovy=30.0))}
    with pytest.raises(CompareError, match=message):
        rtfit.compare(scene, size=(8, 6), **kwargs)


# --- the command line -----------------------------------------------------------------------


def test_cli_writes_the_report_and_prints_verdicts(tmp_path, capsys):
    out, js = tmp_path / "cmp", tmp_path / "r.json"
    rc = cli.main(["compare", str(CROSSCHECK), "--size", "48x36", "--spp", "64",
                   "--no-experiments", "--out", str(out), "--json", str(js)])
    text = capsys.readouterr().out
    assert rc == 0
    assert "[ok] course_exact vs stock_dielectric: agree within noise" in text
    assert "FAILED" not in text  # a difference below the noise at 64 spp is "unresolved"
    assert "Mitsuba max_depth 9" in text
    data = json.loads(js.read_text(encoding="utf-8"))
    assert data["settings"]["spp"] == 64 and data["ok"] is True
    assert (out / "stock_dielectric.exr").exists() and not (out / "report.json").exists()


@pytest.mark.parametrize("argv, message", [
    (["--spp", "many"], "argument --spp: must be an integer 2..1048576"),
    (["--size", "0x3"], "argument --size: must be WxH"),
    (["--max-depth", "99"], "argument --max-depth: must be an integer 0..64"),
])
def test_cli_bad_options_are_one_line_errors(argv, message, capsys, tmp_path):
    rc = cli.main(["compare", str(CROSSCHECK), "--out", str(tmp_path / "x"), *argv])
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith("rtfit compare: error: ") and message in err
    assert err.count("\n") == 1 and not (tmp_path / "x").exists()


def test_cli_scene_without_glass_is_a_one_line_error(tmp_path, capsys):
    path = tmp_path / "noglass.cfg"
    path.write_text(HEADER, encoding="utf-8")
    rc = cli.main(["compare", str(path), "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 1 and "has no glass" in err and "--allow-no-glass" in err
    assert err.count("\n") == 1
    rc = cli.main(["compare", str(tmp_path / "missing.cfg"), "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith(f"{tmp_path / 'missing.cfg'}:1:1: cannot read the file")
    assert not (tmp_path / "x").exists()
