"""The fitting and calibration benchmarks run end to end in their quick modes.

The numbers they record (reference/bench/fitting.json, calibration.json) come from the
full runs of ``rtfit bench fitting`` and ``rtfit bench calibration``; here only that
every part runs, writes its JSON and chart, and says what it measured.
"""

from __future__ import annotations

import json

from rtfit.benchmarks import NAMES, load


def test_the_fitting_benchmark_runs_quickly(tmp_path):
    data = load("fitting").run(tmp_path, quick=True)
    assert (tmp_path / "fitting.png").stat().st_size > 0
    assert json.loads((tmp_path / "fitting.json").read_text())["quick"] is True
    assert data["basin"]["default_converges_everywhere"]
    assert all(level["mean_stderr"] > 0 for level in data["noise"]["levels"])
    for key in ("photo_warm", "photo_process", "joint_warm", "joint_process"):
        assert data["speed"][key]["seconds"] > 0 and "renders" in data["speed"][key]["timing"]
        assert data["speed"][key]["seconds"] == min(data["speed"][key]["runs"])
    conv = data["convergence"]
    assert set(conv["eta"]["runs"]) == set(conv["joint"]["runs"]) == {"lm/fd", "lm/ad"}
    assert conv["eta"]["runs"]["lm/fd"]["reached"]  # a noise-free target: η comes back
    stages = data["stages"]["cases"]
    assert [c["case"] for c in stages] == list(load("fitting").QUICK_STAGE_CASES)
    assert all([r["off"] for r in c["rows"]] == ["all stages", "η scan"] for c in stages)
    text = load("fitting").summary(data)
    assert text.startswith("## 6. Fitting\n") and "| lm/ad |" in text
    assert "| refract.cfg noise-free from η₀ at its bound | η scan |" in text


def test_the_calibration_benchmark_runs_quickly(tmp_path):
    assert "calibration" in NAMES
    data = load("calibration").run(tmp_path, quick=True)
    assert (tmp_path / "calibration.png").stat().st_size > 0
    coverage = data["coverage"]
    assert coverage["count"] == len(coverage["fits"]) == 4
    assert all(f["stderr"] > 0 and f["status"] == "converged" for f in coverage["fits"])
    # the count is of the fits' own errors, in their own error bars
    inside = sum(abs(f["estimate"] - f["truth"]) < 2 * f["stderr"] for f in coverage["fits"])
    assert coverage["within_2se"] == inside and coverage["share"] == inside / 4
    assert data["coverage_relative"]["count"] == 1  # quick: one fit with rtfit's offset
    table = data["table"]  # quick: one row, one seed, and that row without the valley search
    assert [(f["row"], f["seed"]) for f in table["fits"]] == [("none", 0)]
    assert set(table["rows_without_valley_search"]) == set(table["verdicts"]) == {"none"}
    assert table["met"] == _meets(table["fits"], 1e-3, 2)
    photos = data["photos"]  # quick: one physically based photo, fitted from two files
    assert len(photos["photos"]) == 1 and photos["coverage"]["count"] == 2
    assert photos["rough_met"] == _meets([p["rough"] for p in photos["photos"]], 2e-3, 3)
    for row in (photos["photos"][0][kind] for kind in ("rough", "exact")):  # why each ended
        assert row["message"] and 0 <= row["smooth_share"] <= 1 and row["noise_ratio"] > 0
    # the first rough fit again as a whole `rtfit fit` process: the same fit (its renders)
    process, rough = photos["process"], photos["photos"][0]["rough"]
    assert (process["status"], process["renders"]) == (rough["status"], rough["renders"])
    assert process["met"] == (process["status"] == "converged"
                              and process["seconds"] <= process["target_seconds"])
    text = load("calibration").summary(data)
    assert text.startswith("## 8. Calibration") and f"{coverage['within_2se']}/4" in text
    assert "Physically based photos (1, 64×48" in text and "| smooth share |" in text
    assert f"{process['renders']} renders, {process['status']}, the machine" in text


def _meets(fits, eta_bound, se_bound):
    # the benchmark's verdict, recomputed from the fits it records
    return all(f["converged"] and abs(f["estimate"] - f["truth"]) < eta_bound
               and abs(f["estimate"] - f["truth"]) < se_bound * f["stderr"] for f in fits)
