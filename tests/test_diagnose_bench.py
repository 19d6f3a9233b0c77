"""``rtfit bench diagnose --quick`` runs end to end, and its RESULTS.md section comes from its
JSON alone (the recorded numbers in reference/bench/diagnose.json come from a full run)."""

from __future__ import annotations

from helpers import quick_bench

from rtfit.benchmarks import NAMES, load
from rtfit.benchmarks import diagnose as bench
from rtfit.integrator import mistakes as catalogue


def test_the_full_run_covers_the_catalogue_and_a_teachers_batch():
    assert "diagnose" in NAMES and bench.COURSE_SCENES == ("reflect.cfg", "refract.cfg")
    assert sum(bench.BATCH.values()) == 30 and bench.TARGET_SECONDS == 60
    assert all(set(p) <= set(catalogue.IDS) for p in bench.SPEED_PAIRS)
    assert len(bench.SPEED_PAIRS) >= bench.BATCH["pair"]


def test_quick_diagnose_bench_writes_its_json_chart_and_section(tmp_path):
    data = quick_bench("diagnose", tmp_path)
    assert len(data["machine"]["load_average_before"]) == 3
    assert [s["scene"] for s in data["accuracy"]] == [*bench.COURSE_SCENES, "own"]
    for s in data["accuracy"]:
        singles = [r for r in s["cases"] if r["kind"] == "single"]
        assert [r["mistakes"] for r in singles] == [[m] for m in bench.QUICK_IDS]
        assert s["singles"][1] + s["invisible_singles"][1] == len(bench.QUICK_IDS)
        assert s["singles"][1] >= 2 and s["pairs"][1] >= 1  # each scene shows some
        assert s["misses"] == [r for r in s["cases"] if not r["right"]]
        assert s["correct_matches"] and s["other_unrelated"], s["misses"]
    sp = data["speed"]
    assert sp["images"] == sum(bench.QUICK_BATCH.values()) == sp["named_right"]
    assert 0 < sp["render_s"] < sp["diagnose_s"] < sp["wall_s"] and isinstance(sp["met"], bool)
    section = load("diagnose").summary(data).strip()
    assert section.startswith("## 12. Diagnosis") and "|---|" in section
    results = (tmp_path / "RESULTS.md").read_text(encoding="utf-8")
    assert section in results and "![diagnose](diagnose.png)" in results
