"""``rtfit bench edges --quick``: every row of the table of AD against finite differences,
forward mode equal to reverse mode, and finite differences that agree with themselves
across seeds (the recorded numbers in reference/bench/edges.json come from a full run)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import quick_bench

from rtfit.benchmarks import NAMES, load
from rtfit.benchmarks import edges as bench


@pytest.fixture(scope="module")
def quick(tmp_path_factory) -> tuple[dict, str]:
    out = tmp_path_factory.mktemp("edges")
    return quick_bench("edges", out), (out / "RESULTS.md").read_text(encoding="utf-8")


def test_the_cases_cover_every_parameter_kind_on_the_ball_and_course_scenes():
    assert "edges" in NAMES
    names = [name for _, _, names in bench.CASES for name in names]
    for kind in ("glass.eta", ".kr:grey", ".kd:grey", ".center:x", ".radius", ".corner:x",
                 "camera.eye:x", "camera.fovy", ".position:x"):
        assert any(name.endswith(kind) for name in names), kind
    assert [source for _, source, _ in bench.CASES] == ["crosscheck.cfg", "photo", "refract.cfg",
                                                         "reflect.cfg", "lamp"]


@pytest.mark.slow  # about 30 s with Dr.Jit's kernel cache warm, a few minutes cold
def test_quick_run_has_every_row_and_its_section(quick):
    data, results = quick
    assert data["quick"] is True
    expected = [(label, name) for label, _, names in bench.QUICK_CASES for name in names]
    assert [(r["scene"], r["parameter"]) for r in data["rows"]] == expected
    for r in data["rows"]:
        for key in ("ad_forward_sum", "ad_reverse_sum", "fd_sum", "fd_half_sum", "step"):
            assert math.isfinite(r[key]), (r["parameter"], key)
        assert r["step"] > 0 and r["correlation_fd_fd"] is not None
        # the quick run leaves REFERENCES to the full run: a fit's step and FD_SPP throughout
        assert r["step"] == r["fit_step"] and r["fd_spp"] == data["fd_spp"]
        assert r["step_converged"] == bench.step_converged(r["fd_sums"], r["fd_half_sums"])
        # the AD sums over seeds start with the row's own render
        assert len(r["ad_seed_sums"]) == 1 + len(bench.AD_SPREAD_SEEDS)
        assert r["ad_seed_sums"][0] == r["ad_forward_sum"]
        assert r["met"] == (r["sum_within_tolerance"] and r["correlation_met"])
    assert data["met"] == sum(r["met"] for r in data["rows"])
    section = load("edges").summary(data).strip()
    assert section.startswith("## 11. Edge derivatives") and "|---|" in section
    assert section in results and "![edges](edges.png)" in results


@pytest.mark.slow
def test_forward_mode_equals_reverse_mode(quick):
    data, _ = quick
    for r in data["rows"]:
        # The same per-sample derivatives, accumulated in float32 in another order: a
        # rounding of ~6e-8 per addition over ~1e4 samples; 1e-5 of Σ|dI| (plus 1e-6 for an
        # image AD sees no change in) leaves a margin of 10× over its typical √N growth.
        tol = 1e-5 * r["ad_forward_abs_sum"] + 1e-6
        assert abs(r["ad_forward_sum"] - r["ad_reverse_sum"]) <= tol, r["parameter"]
    assert any(abs(r["ad_forward_sum"]) > 1 for r in data["rows"])  # not vacuous


@pytest.mark.slow
def test_finite_differences_agree_with_themselves_and_with_ad_where_no_edge_moves(quick):
    data, _ = quick
    for r in data["rows"]:
        # Geometry and η move silhouettes and edges seen through glass by half a pixel:
        # with 64 common samples per pixel two seeds agree pixel by pixel (measured ≥ 0.96).
        # A light moves shadow edges by less (a step of ~1 % of its distance), which few
        # of a 40×30 image's samples cross: those rows are noisier (measured 0.4–0.7).
        floor = 0.3 if r["parameter"].startswith("light") else 0.9
        assert r["correlation_fd_fd"] >= floor, (r["scene"], r["parameter"])
    # Colours move no edge: there AD is the whole derivative, and the harness says so (the
    # sums differ by the 4-spp AD render's noise, 1–2 % here, against a 5 % target).
    colours = [r for r in data["rows"] if r["parameter"].endswith(("kd:grey", "kr:grey"))]
    assert len(colours) == 2
    for r in colours:
        assert r["met"], (r["scene"], r["parameter"], r["ad_over_fd"], r["correlation_ad_fd"])
    # Where only an edge moves (the quad's corner moves the emissive checker's borders,
    # whose colour is piecewise constant; the emitter's rim), the point samples' AD is
    # exactly zero and the edge-aware AD is not.
    only_edges = [r for r in data["rows"] if (r["scene"], r["parameter"]) in
                  (("ball", "quad0.corner:x"), ("lamp", "sphere0.radius"))]
    for r in only_edges:
        assert r["points_sum"] == 0 and abs(r["fd_sum"]) > 1, r["parameter"]
        assert abs(r["ad_forward_sum"]) > 0.1 * abs(r["fd_sum"]), r["parameter"]


def test_correlation_is_pearson_over_pixels_and_channels():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 4, 3))
    assert bench.correlation(a, 2 * a + 1) == pytest.approx(1.0)
    assert bench.correlation(a, -a) == pytest.approx(-1.0)
    assert bench.correlation(a, np.zeros_like(a)) is None
    b = rng.normal(size=a.shape)
    assert bench.correlation(a, b) == pytest.approx(np.corrcoef(a.ravel(), b.ravel())[0, 1])


def test_the_block_error_counts_a_bias_and_not_the_noise():
    rng = np.random.default_rng(4)
    truth = rng.normal(size=(30, 40, 3))

    def noisy(count, sd, shift=0.0):
        return [truth + shift + rng.normal(scale=sd, size=truth.shape) for _ in range(count)]

    # 48 blocks of 75 pixel-channels: the signal's squared block sums are about
    # 48·(75 + 12.5) ≈ 4200, the two means' difference has a variance of 25 per block.
    # Two noisy estimates of one image: the noise's expected share is taken out, and what
    # is left scatters about 0 by √(48·2·25²)/4200 ≈ 0.06.
    unbiased = bench.block_error(noisy(6, 1.0), noisy(6, 1.0))
    assert abs(unbiased) < 0.25, unbiased
    # A bias of 0.1 in every pixel-channel: 7.5 per block, 48·7.5²/4200 ≈ 0.64 (± 0.1).
    biased = bench.block_error(noisy(6, 1.0, shift=0.1), noisy(6, 1.0))
    assert biased > 0.3, biased
    # Identical estimates: exactly none; a half-size copy: a quarter of the energy.
    assert bench.block_error([truth] * 3, [truth] * 3) == pytest.approx(0.0, abs=1e-12)
    assert bench.block_error([0.5 * truth] * 3, [truth] * 3) == pytest.approx(0.25)
    assert bench.block_error([truth] * 3, [np.zeros_like(truth)] * 3) is None


@pytest.mark.slow
def test_a_rim_moving_is_the_edge_aware_derivative(quick):
    data, _ = quick
    radius = next(r for r in data["rows"] if (r["scene"], r["parameter"])
                  == ("lamp", "sphere0.radius"))
    # A uniform emitter's radius moves its rim only. The quick run puts 4 samples in each
    # pixel of a 40×30 image, ~2 on each pixel the rim crosses: the edge term's noise is a
    # few per cent of its sum (about 1/√(samples along the rim)), so 15 % is the bound
    # here (the full run's target is 5 %).
    assert radius["ad_over_fd"] == pytest.approx(1.0, abs=0.15)
    assert radius["correlation_ad_fd"] >= 0.8 * radius["correlation_fd_fd"]


def test_the_sums_bound_adds_the_differences_standard_error_to_the_tolerance():
    # Six seeds' sums with mean 100 and standard deviation √50: standard error √50/√6 ≈ 2.89,
    # so the bound is 5 % of 100 plus twice that, ≈ 10.8.
    sums = [90.0, 110.0, 100.0, 100.0, 95.0, 105.0]
    assert bench.standard_error(sums) == pytest.approx(math.sqrt(50 / 6))
    assert bench.sum_within(110.0, sums) and bench.sum_within(89.5, sums)
    assert not bench.sum_within(111.0, sums) and not bench.sum_within(-100.0, sums)
    # Seeds that agree leave the 5 % alone.
    assert bench.sum_within(104.9, [100.0] * 6) and not bench.sum_within(105.1, [100.0] * 6)
    assert bench.FD_SUM_SEEDS[:2] == bench.FD_SEEDS and len(set(bench.FD_SUM_SEEDS)) >= 6


def test_a_reference_is_converged_in_its_step_when_its_half_steps_differences_agree():
    sums = [90.0, 110.0, 100.0, 100.0, 95.0, 105.0]  # standard error √(50/6) ≈ 2.89
    # The means' difference against 1 % of 100 plus twice √2 · 2.89 ≈ 9.17.
    assert bench.step_converged(sums, [s + 9.1 for s in sums])
    assert not bench.step_converged(sums, [s + 9.3 for s in sums])
    assert not bench.step_converged(sums, [s - 9.3 for s in sums])
    # Seeds that agree leave the 1 %.
    assert bench.step_converged([100.0] * 6, [100.9] * 6)
    assert not bench.step_converged([100.0] * 6, [101.1] * 6)


def test_own_references_name_rows_of_the_table():
    rows = {(label, name) for label, _, names in bench.CASES for name in names}
    assert set(bench.REFERENCES) <= rows
    for divisor, samples in bench.REFERENCES.values():
        # a finer step takes at least as many times the samples; no entry is a no-op
        assert isinstance(divisor, int) and isinstance(samples, int)
        assert 1 <= divisor <= samples and samples > 1


@pytest.mark.parametrize(("label", "name"), [("lamp", "sphere0.center:x"),
                                             ("lamp", "sphere0.radius"),
                                             ("ball", "quad0.corner:x")])
def test_the_probes_tangents_are_the_values_slopes(label, name):
    """The probe (as a fit's AD Jacobian) moves Mitsuba's float32 transforms and vertices
    along the central difference of their values: its step keeps their rounding out of
    the slope (each value's moves by exactly 1 per unit of θ, or not at all)."""
    from rtfit.fitting._model import _slopes, tangent_step

    source = {"lamp": "lamp", "ball": "crosscheck.cfg"}[label]
    probe = bench.Probe(bench._scene(source, bench.QUICK_SIZE), name, bench.QUICK_SIZE, 1)
    eps = tangent_step(probe.theta)
    slopes = _slopes(probe.values(probe.theta), probe.values(probe.theta + eps),
                     probe.values(probe.theta - eps), eps)
    moved = np.concatenate([np.ravel(s) for s in slopes.values()])
    moved = moved[np.abs(moved) > 0.5]
    assert moved.size > 0
    # Each side's value is rounded by half a float32 ulp (6e-8 of |v|), the two over a
    # step of 2e-3·max(|θ|, 1): at most 6e-5 of the slope here (|v| ≤ max(|θ|, 1)).
    np.testing.assert_allclose(np.abs(moved), 1.0, atol=2e-4)
