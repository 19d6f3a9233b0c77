"""Tests of ``rtfit.compare`` (module ``rtfit.comparison``) and ``rtfit compare``.

The agreement on ``scenes/crosscheck.cfg`` is asserted from the report's own
statistics, and the verdict is shown to fail when the stock side's glass has
η + 0.05. The verdict rule itself is checked on constructed batches in
``test_compare_verdict.py``.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import pathlib
import signal
import time

import numpy as np
import pytest

import rtfit
from rtfit import cli
from rtfit import scene as sc
from rtfit._compare_stats import (
    AGREE,
    IDENTICAL,
    MATERIAL,
    compare_batches,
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
    assert p["kind"] == "deterministic" and p["verdict"] == MATERIAL and p["as_expected"]
    schlick = rtfit.render(CROSSCHECK, fresnel="schlick", size=SIZE)
    exact = rtfit.render(CROSSCHECK, fresnel="exact", size=SIZE)
    diff = np.abs(schlick.astype(np.float64) - exact)
    assert p["max_abs_diff"] == pytest.approx(diff.max(), rel=1e-6)
    assert p["fraction_beyond_rounding"] == pytest.approx(np.mean(diff > 0), abs=0.02)
    # Schlick against exact Fresnel in the path tracer: a real difference there too.
    q = report.pair("stock_schlick", "stock_dielectric")
    assert q["verdict"] == MATERIAL and abs(q["t_mean"]) > 5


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
    assert counting["course_1_vs_mitsuba_1"]["verdict"] == MATERIAL
    assert counting["course_1_vs_mitsuba_1"]["mean_diff"] > 0  # Mitsuba 1 misses a ray
    assert counting["course_1_vs_mitsuba_3"]["verdict"] == MATERIAL
    assert counting["course_1_vs_mitsuba_3"]["mean_diff"] < 0  # Mitsuba 3 adds one

    cutoff = report.explanation("depth_cutoff_value")["measured"]
    assert cutoff["with_scene_background"]["verdict"] == MATERIAL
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
    assert pix["pixel_centre_course_vs_stock"]["verdict"] == MATERIAL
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
            *report.files["differences"].values(), *report.files["differing_pixels"].values()]
    assert len(pngs) == 2 + 2 * len(report.pairs)
    for name in pngs:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary files
    # Progress was reported for each stock render, batch by batch.
    stock = [s for s in stages if s[0] == "stock_dielectric"]
    assert stock[0][1] == 0 and stock[-1][1] == stock[-1][2] == report.settings["batches"]


GLASS_BALL = """image 200 150
camera eye 0.4 0.8 5 lookat 0 0 0 up 0 1 0 fovy 38
background 0.3 0.5 0.7
max_depth 8
material backdrop emissive radiance 0.95 0.9 0.8 radiance2 0.15 0.1 0.4 check_size 0.6
material glass specular_refraction eta 1.5
quad corner -5 -3.5 -2.5 edge1 10 0 0 edge2 0 7 0 material backdrop
sphere center 0 0 0 radius 1.2 material glass
"""


@pytest.mark.slow  # about 15 s: 200x150 at 64 spp
def test_an_unseen_glass_ball_at_64_spp_is_no_false_alarm():
    """At 4 samples per batch, a path tracer's pixel misses a reflection chosen with
    probability F in all its samples now and then; its own SE then says nothing. The
    pooled SE keeps that from reading as a difference (the per-pixel-channel count of
    |z| > 3 against a fixed bound called this scene different)."""
    scene = rtfit.parse_cfg(GLASS_BALL, "ball.cfg")
    report = rtfit.compare(scene, spp=64, batches=16, experiments=False)
    assert report.ok and not report.surprises
    for a, b in (("course_exact", "stock_dielectric"), ("course_schlick", "stock_schlick")):
        p = report.pair(a, b)
        assert p["difference"] != "material", p["reasons"]
        assert p["tests"]["count_abs_z_gt_3"] <= p["tests"]["count_bound"]
    assert report.noise_calibration["verdict"] == AGREE


# --- the verdict must fail when it should ---------------------------------------------------


@pytest.mark.parametrize("delta", [0.05, -0.05])
def test_verdict_fails_when_eta_differs_by_005(delta):
    scene = rtfit.load_cfg(CROSSCHECK)
    report = rtfit.compare(scene, spp=128, size=SIZE, experiments=False,
                           stock_scene=_eta_shifted(scene, delta))
    for a, b in (("course_exact", "stock_dielectric"), ("course_schlick", "stock_schlick")):
        p = report.pair(a, b)
        assert p["verdict"] == MATERIAL and p["as_expected"] is False
        assert p["fraction_abs_z_gt_3"] > 2 * p["bound_fraction_abs_z_gt_3"]
    assert not report.ok and len(report.surprises) == 2


def test_verdict_fails_for_a_depth_off_by_one():
    """Course depth 1 against Mitsuba max_depth 1 (vertex counting ignored): not noise."""
    scene = rtfit.load_cfg(CROSSCHECK)
    black = dataclasses.replace(scene, background=(0.0, 0.0, 0.0))
    sides = importlib.import_module("rtfit._compare_sides")
    course, _ = sides.course(black, fresnel="exact", depth=1, spp=64, batches=16, size=(48, 36),
                             progress=sides.Progress(None), stage="course")
    results = {}
    for m in (1, 2):
        stock, _ = sides.stock(black, dielectric="stock", depth=1, mitsuba_depth=m, spp=64,
                               batches=16, size=(48, 36), progress=sides.Progress(None),
                               stage="stock")
        results[m] = compare_batches(course, stock)["verdict"]
    assert results == {1: MATERIAL, 2: AGREE}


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
    ({"spp": 1}, r"spp must be an integer >= 4, not 1"),
    ({"spp": 0}, r"spp must be an integer >= 4, not 0"),
    ({"spp": 16, "batches": 16}, "spp 16 with 16 batches leaves fewer than 2 samples per "
                                 "batch: use spp >= 32 or fewer batches"),
    ({"batches": 1}, r"batches must be an integer 2..1024, not 1"),
    ({"spp": 64.5}, r"spp must be an integer >= 4, not 64.5"),
    ({"size": (0, 6)}, r"width must be an integer 1..16384, not 0"),
    ({"ray_offset": "far"}, "ray_offset must be one of relative, mitsuba, not 'far'"),
    ({"max_depth": 65}, "max_depth must be an integer 0..64, not 65"),
    ({"stock_scene": "other"}, "same camera"),
])
def test_bad_settings_are_reported(kwargs, message):
    scene = rtfit.load_cfg(CROSSCHECK)
    if kwargs.get("stock_scene") == "other":
        kwargs = {"stock_scene": dataclasses.replace(
            scene, camera=dataclasses.replace(scene.camera, fovy=30.0))}
    with pytest.raises(CompareError, match=message):
        rtfit.compare(scene, **{"size": (8, 6), **kwargs})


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
    (["--spp", "8", "--batches", "16"], "spp 8 with 16 batches leaves fewer than 2 samples "
                                        "per batch: use spp >= 32 or fewer batches"),
    (["--spp", "2"], "spp must be an integer >= 4, not 2"),
    (["--ray-offset", "far"], "argument --ray-offset: invalid choice: 'far'"),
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


def test_cli_two_batches_compare_without_a_noise_calibration(tmp_path, capsys):
    js = tmp_path / "r.json"
    rc = cli.main(["compare", str(CROSSCHECK), "--spp", "64", "--size", "32x24", "--batches",
                   "2", "--no-experiments", "--out", str(tmp_path / "cmp"), "--json", str(js)])
    text = capsys.readouterr().out
    assert rc == 0 and "64 spp in 2 batches" in text
    data = json.loads(js.read_text(encoding="utf-8"))
    assert data["settings"]["samples_per_batch"] == 32
    assert data["noise_calibration"]["verdict"] is None
    assert "2 batches make halves of fewer than 2" in data["noise_calibration"]["note"]
    main = next(p for p in data["pairs"] if p["b"] == "stock_dielectric" and p["expected"]
                == "agree")
    assert main["mean_threshold"] == pytest.approx(63.657, abs=1e-3)  # t with 1 dof at 0.995


def test_ray_offset_mitsuba_moves_only_the_course_side():
    kw = {"spp": 16, "size": (32, 24), "experiments": False}
    rel = rtfit.compare(CROSSCHECK, **kw)
    mit = rtfit.compare(CROSSCHECK, ray_offset="mitsuba", **kw)
    assert (rel.settings["ray_offset"], mit.settings["ray_offset"]) == ("relative", "mitsuba")
    # Same seeds: the stock renders are the same, the course renders start their secondary
    # rays elsewhere.
    assert mit.renders["stock_dielectric"]["mean"] == rel.renders["stock_dielectric"]["mean"]
    assert mit.renders["course_exact"]["mean"] != rel.renders["course_exact"]["mean"]
    assert mit.ok and rel.ok


def test_cli_prints_effect_sizes_and_ray_offset(tmp_path, capsys):
    rc = cli.main(["compare", str(CROSSCHECK), "--spp", "16", "--size", "32x24",
                   "--no-experiments", "--ray-offset", "mitsuba", "--out", str(tmp_path / "c")])
    text = capsys.readouterr().out
    assert rc == 0 and "ray offset mitsuba" in text
    assert "[ok] course_schlick vs course_exact: differs, materially (expected differ)" in text
    assert "differing pixels" in text and "% on edges" in text and "image-level effect" in text
    assert (tmp_path / "c" / "differing_course_schlick__course_exact.png").exists()


@pytest.mark.parametrize("draws", [1, 2], ids=["drawing its bar", "rendering"])
def test_ctrl_c_in_a_stock_render_is_one_line_on_stderr(tmp_path, draws):
    """Mitsuba's path tracer takes SIGINT for itself while it renders (and logs a coloured
    warning on standard output); rtfit compare still ends as an interrupted command, and
    a progress bar a Ctrl-C cut short is not drawn again after its last line."""
    from helpers import Terminal, rtfit_argv

    term = Terminal()
    proc = term.spawn(rtfit_argv("compare", CROSSCHECK, "--size", "320x240", "--spp", "64",
                                 "--batches", "2", "--no-experiments", "--out", tmp_path / "o"),
                      cwd=tmp_path)
    try:
        deadline = time.monotonic() + 300
        # The bar is drawn twice (created, then at 0 of 2 batches) before the first
        # batch's render starts.
        while term.read().count("stock_dielectric:") < draws:
            assert proc.poll() is None and time.monotonic() < deadline, term.read()
            time.sleep(0.002)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        lines, text = term.lines(), term.text
        term.close()
    assert (proc.returncode, out) == (130, "")
    assert lines[-1] == "rtfit compare: interrupted" and "WARN" not in text
    assert not (tmp_path / "o").exists()
