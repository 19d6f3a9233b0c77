"""``rtfit bench --quick`` runs the charts' benchmarks end to end and RESULTS.md is
generated from the JSON they wrote.

The recorded numbers (reference/bench/) come from full runs; here only that every
benchmark runs in its quick mode, writes NAME.json and NAME.png, and that every
RESULTS.md section is made from that JSON.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from rtfit.benchmarks import NAMES, fmt, load

# The fitting and calibration benchmarks have their own test (test_fit_bench.py).
MINE = ("accuracy", "throughput", "reference", "depth", "fresnel", "startup", "integrator")
HEADINGS = {"accuracy": "## 1. ", "throughput": "## 2. ", "reference": "## 3. ",
            "depth": "## 4. ", "fresnel": "## 5. ", "startup": "## 7. ",
            "integrator": "## 9. "}


def _bench(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rtfit.cli", "bench", *args],
                          capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_quick_bench_writes_every_chart_and_section_from_its_json(tmp_path):
    assert set(MINE) <= set(NAMES)
    proc = _bench("--quick", *MINE, "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    results = (tmp_path / "RESULTS.md").read_text(encoding="utf-8")
    assert "Do not edit by hand" in results.splitlines()[2]
    absent = [n for n in NAMES if n not in MINE]  # the report names what it lacks
    assert "Not recorded: " + ", ".join(f"`{n}`" for n in absent) in results
    datas = {}
    for name in MINE:
        assert (tmp_path / f"{name}.png").stat().st_size > 1000, name
        data = datas[name] = json.loads((tmp_path / f"{name}.json").read_text())
        m = data["machine"]
        assert data["quick"] is True and m["commit"] and m["cpu_model"] and m["date"]
        assert len(m["load_average_before"]) == 3 and len(data["load_average_after"]) == 3
        section = load(name).summary(data).strip()
        assert section.startswith(HEADINGS[name]) and "|---|" in section
        assert section in results, name  # the section is made from the JSON alone
        assert f"![{name}]({name}.png)" in results
        assert m["commit"][:10] in results
    # Sections in NAMES order; spot checks of headline numbers against the JSON.
    at = [results.index(HEADINGS[n]) for n in MINE]
    assert at == sorted(at)
    ref = datas["reference"]["targets"]["speedup_measured"]
    assert f"**{fmt(ref)}×**" in results
    assert fmt(datas["throughput"]["by_size"][0]["course_mrays_per_s"]) in results
    assert fmt(datas["depth"]["scenes"][0]["deterministic"][0]["rmse"]) in results
    assert f"{datas['fresnel']['eta'][0]['schlick']['estimate']:.5f}" in results
    assert fmt(datas["startup"]["warm_command"]["wall_s"]) in results
    targets = datas["integrator"]["targets"]
    assert len(targets) == 6 and all(isinstance(t["met"], bool) for t in targets.values())
    assert targets["cxx_render_speedup"]["value"] == ref  # read from reference.json
    assert targets["cxx_render_speedup"]["source"].startswith("reference.json (")
    assert targets["time_to_accuracy_speedup"]["source"].startswith("accuracy.json (")
    for t in targets.values():
        assert fmt(t["value"]) in results

    # --report regenerates the same file from the JSON without running anything.
    (tmp_path / "RESULTS.md").unlink()
    proc = _bench("--report", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "RESULTS.md").read_text(encoding="utf-8") == results

    # A re-recorded reference.json reaches the kernel targets' table at the next report.
    path = tmp_path / "reference.json"
    rerecorded = json.loads(path.read_text())
    rerecorded["targets"]["speedup_measured"] = 123.0
    path.write_text(json.dumps(rerecorded))
    assert _bench("--report", "--out", str(tmp_path)).returncode == 0
    assert "| 123 | >= 3 | met" in (tmp_path / "RESULTS.md").read_text(encoding="utf-8")


def test_report_without_json_says_so(tmp_path):
    proc = _bench("--report", "--out", str(tmp_path))
    assert proc.returncode == 1 and "no NAME.json" in proc.stderr and proc.stdout == ""
    assert not (tmp_path / "RESULTS.md").exists()
    proc = _bench("--report", "accuracy", "--out", str(tmp_path))
    assert proc.returncode != 0 and "--report runs nothing" in proc.stderr
