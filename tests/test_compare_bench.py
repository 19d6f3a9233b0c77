"""``rtfit bench compare --quick`` runs end to end, and its RESULTS.md section comes from its
JSON alone (the recorded numbers in reference/bench/compare.json come from a full run)."""

from __future__ import annotations

import pytest
from helpers import quick_bench

from rtfit.benchmarks import NAMES, load
from rtfit.benchmarks import compare as bench


def test_the_full_run_has_enough_scenes_and_the_course_scenes():
    assert "compare" in NAMES
    assert len(bench.AGREE_SCENES) + len(bench.COURSE_SCENES) >= 20
    etas = [float(n.rsplit("_", 1)[1]) for n in bench.AGREE_SCENES if n.startswith("ball_eta")]
    assert min(etas) == 1.2 and max(etas) == 2.0
    assert bench.COURSE_SCENES == ("reflect.cfg", "refract.cfg", "crosscheck.cfg")
    assert len(bench.POWER_SCENES) >= 3


@pytest.mark.slow  # about 20 s: seven small comparisons
def test_quick_compare_bench_writes_its_json_chart_and_section(tmp_path):
    data = quick_bench("compare", tmp_path)
    # Every quick scene with each ray offset, then the power scenes.
    expected = len(bench.QUICK_AGREE) + 1
    for offset in bench.RAY_OFFSETS:
        rows = [r for r in data["agree"] if r["ray_offset"] == offset]
        assert len(rows) == expected
        assert data["summary"]["by_ray_offset"][offset]["scenes"] == expected
        for r in rows:
            assert r["false_alarm"] == (not r["ok"])
            main = next(p for p in r["pairs"] if p["b"] == "stock_dielectric"
                        and p["a"] == "course_exact")
            assert main["difference"] in ("none", "localised", "material")
            assert main["count_bound"] >= 0 and main["mean_threshold"] >= 3
    assert [r["scene"] for r in data["power"]] == list(bench.QUICK_POWER)
    targets = data["summary"]["targets"]
    assert all(isinstance(t["met"], bool) for t in targets.values())
    section = load("compare").summary(data).strip()
    assert section.startswith("## 10. Compare verdicts") and "|---|" in section
    results = (tmp_path / "RESULTS.md").read_text(encoding="utf-8")
    assert section in results and "![compare](compare.png)" in results
