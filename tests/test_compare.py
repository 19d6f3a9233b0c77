"""Tests of ``rtfit.compare`` / ``rtfit compare``: course integrator against Mitsuba's stock path.

The agreement on ``scenes/crosscheck.cfg`` is asserted from the report's own
statistics, and the verdict is shown to fail when the stock side's glass has
η + 0.05. The statistics are also checked on synthetic batches with known
noise.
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


def _rule(p):
    """The verdict rule, restated: what the numbers in a pair entry imply."""
    if p["kind"] == "deterministic":
        return IDENTICAL if p["fraction_beyond_rounding"] == 0 else DIFFER
    if p["verdict"] == IDENTICAL:
        return IDENTICAL
    ok = abs(p["t_mean"]) < 3 and p["fraction_abs_z_gt_3"] <= p["bound_fraction_abs_z_gt_3"]
    return AGREE if ok else DIFFER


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
def test_every_verdict_follows_from_its_numbers(crosscheck):
    report, _, _ = crosscheck
    for p in [*report.pairs, report.noise_calibration]:
        assert p["verdict"] == _rule(p), p
    assert report.ok and not report.surprises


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
    cmp = importlib.import_module("rtfit.compare")
    course, _ = cmp._course(black, fresnel="exact", depth=1, spp=64, batches=16, size=(48, 36),
                            progress=cmp._Progress(None), stage="course")
    results = {}
    for m in (1, 2):
        stock, _ = cmp._stock(black, dielectric="stock", depth=1, mitsuba_depth=m, spp=64,
                              batches=16, size=(48, 36), progress=cmp._Progress(None),
                              stage="stock")
        results[m] = compare_batches(course, stock)["verdict"]
    assert results == {1: DIFFER, 2: AGREE}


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
    ({"max_depth": 64}, "max_depth must be 0..63"),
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
    (["--spp", "many"], "--spp must be an integer"),
    (["--size", "0x3"], "--size must be WxH"),
    (["--max-depth", "99"], "--max-depth must be 0..63"),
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
    rc = cli.main(["compare", str(tmp_path / "missing.cfg")])
    assert rc == 1 and capsys.readouterr().err.startswith("rtfit compare: error: ")
