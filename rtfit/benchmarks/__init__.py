"""Benchmarks run by ``rtfit bench``; results are recorded under ``reference/bench/``.

Each module ``rtfit/benchmarks/NAME.py`` defines

* ``run(out_dir: pathlib.Path, quick: bool = False) -> dict``: it measures, writes
  ``NAME.json`` (the raw numbers; :func:`machine_info` and :func:`write_json` add the
  machine, versions, commit, date and load averages) and the chart ``NAME.png`` into
  ``out_dir`` atomically, and returns the JSON data. ``quick`` shrinks sizes so that a
  test can check the benchmark runs end to end.
* ``summary(data: dict) -> str``: a markdown section for ``RESULTS.md`` (a
  ``## N. Title`` heading and a table of the headline numbers) made from that JSON alone;
* optionally ``refresh(data: dict, out_dir: pathlib.Path) -> dict``: the data with what it
  quotes from other benchmarks' JSON in ``out_dir`` read again (the report calls it).

:func:`report` writes ``RESULTS.md`` from every ``NAME.json`` in a directory, in
:data:`NAMES` order.
"""

from __future__ import annotations

import datetime
import importlib
import json
import os
import pathlib
import platform
import subprocess
from collections.abc import Iterable, Sequence
from typing import Any

from rtfit import _atomic, _paths

#: Every benchmark, in the order of RESULTS.md (charts 1–7, then the kernel targets).
NAMES = ("accuracy", "throughput", "reference", "depth", "fresnel", "fitting", "calibration",
         "startup", "integrator", "compare", "edges", "diagnose", "prefilter")


def load(name: str) -> Any:
    return importlib.import_module(f"rtfit.benchmarks.{name}")


def _cpu_model() -> str:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gib() -> float | None:
    try:
        for line in pathlib.Path("/proc/meminfo").read_text(encoding="utf-8").splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except (OSError, ValueError, IndexError):
        pass
    return None


def _git(*args: str) -> str | None:
    root = _paths.checkout()
    if root is None:  # an installed rtfit: no commit to record
        return None
    try:
        out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True,
                             timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def machine_info() -> dict[str, Any]:
    """What a recorded number was measured on, and when (call it before measuring).

    ``commit`` is the checked-out commit, ``dirty`` whether the working tree differed
    from it; ``load_average_before`` the 1/5/15-minute load averages now.
    """
    import drjit as dr
    import mitsuba as mi

    from rtfit import __version__

    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpu_model": _cpu_model(),
        "cpus": os.cpu_count(),
        "memory_gib": _memory_gib(),
        "python": platform.python_version(),
        "rtfit": __version__,
        "mitsuba": mi.__version__,
        "drjit": dr.__version__,
        "variant": mi.variant(),
        "commit": _git("rev-parse", "HEAD"),
        "dirty": None if status is None else bool(status),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "load_average_before": list(os.getloadavg()),
    }


def write_json(path: pathlib.Path, data: dict[str, Any]) -> None:
    """Write ``data`` as JSON atomically, with the load average at the end of the run."""
    path.parent.mkdir(parents=True, exist_ok=True)
    data.setdefault("load_average_after", list(os.getloadavg()))
    _atomic.write_json(path, data, sort_keys=True)


def save_figure(fig: Any, path: pathlib.Path) -> None:
    """Save a matplotlib figure atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with _atomic.replacing(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")


def finish(fig: Any, path: pathlib.Path, axes: Iterable[Any] = (), grid: bool = True,
                  legend: bool = True) -> None:
    """Grid and legend on ``axes``, tight layout, save atomically, close."""
    for ax in axes:
        if grid:
            ax.grid(True, which="both", alpha=0.3)
        if legend:
            ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
    pyplot().close(fig)


def record(out_dir: pathlib.Path, name: str, data: dict[str, Any],
           chart: Any) -> dict[str, Any]:
    """Write ``NAME.json`` and the chart ``chart(data, NAME.png)``; return ``data``."""
    out_dir = pathlib.Path(out_dir)
    write_json(out_dir / f"{name}.json", data)
    chart(data, out_dir / f"{name}.png")
    return data


def section(heading: str, *blocks: str) -> str:
    """A RESULTS.md section: the heading, then the blocks, blank lines between."""
    return "\n\n".join((heading, *blocks))


def pyplot() -> Any:
    """matplotlib's pyplot on the non-interactive Agg backend."""
    from rtfit.errors import require_matplotlib

    require_matplotlib()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# ---------------------------------------------------------------------------- RESULTS.md


def fmt(value: Any, digits: int = 3) -> str:
    """A number for a table: ``digits`` significant digits; ``—`` for None."""
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if value == 0 or not (1e-3 <= abs(value) < 1e5):
            return f"{value:.{digits - 1}e}" if value else "0"
        return f"{value:.{digits}g}"
    return str(value)


def table(headers: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A markdown table; cells go through :func:`fmt`."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(fmt(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _machine_name(m: dict[str, Any]) -> str:
    cpu = m.get("cpu_model") or m.get("processor") or "?"
    mem = m.get("memory_gib")
    return (f"{cpu}, {m.get('cpus')} logical cores, {fmt(mem) if mem else '?'} GiB memory "
            f"({m.get('machine')})")


def _header(datas: dict[str, dict[str, Any]]) -> str:
    runs = []
    machines: dict[str, str] = {}
    for name, data in datas.items():
        m = data.get("machine") or {}
        label = machines.setdefault(_machine_name(m), f"M{len(machines) + 1}")
        runs.append([name, label, m.get("date"), (m.get("commit") or "")[:10] or None,
                     m.get("dirty"), "yes" if data.get("quick") else "no",
                     " / ".join(fmt(v, 2) for v in m.get("load_average_before", [])[:1]
                                + data.get("load_average_after", [])[:1]) or None])
    first = next(iter(datas.values()), {}).get("machine") or {}
    lines = [
        "# rtfit benchmark results",
        "",
        "<!-- Generated by `rtfit bench` (or `rtfit bench --report`) from the NAME.json files "
        "in this directory. Do not edit by hand: rerun the benchmark instead. -->",
        "",
        "This file is generated from the recorded JSON; every number below is in it.",
        "",
        *[f"- Machine {label}: {name}" for name, label in machines.items()],
        f"- Software: rtfit {first.get('rtfit', '?')}, Mitsuba {first.get('mitsuba')}, "
        f"Dr.Jit {first.get('drjit')}, variant {first.get('variant')}, "
        f"Python {first.get('python')}",
        "- Absolute times are for the machine each benchmark ran on (column *machine*); "
        "ratios were measured side by side in one run, on one machine.",
        "",
        table(["benchmark", "machine", "date (UTC)", "commit", "dirty tree", "quick",
               "load 1-min before / after"], runs),
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------------------- README.md

#: The markers of README.md's block of headline numbers, which :func:`report` rewrites.
README_BEGIN = "<!-- bench:begin -->"
README_END = "<!-- bench:end -->"


def _met(flag: Any) -> str:
    return "met" if flag else "not met"


def readme_block(datas: dict[str, dict[str, Any]]) -> str:
    """README.md's headline numbers, made from the recorded JSON alone (``datas`` by name).

    Each paragraph comes from one benchmark and is left out when its JSON is missing.
    """
    parts: list[str] = []
    first = next(iter(datas.values()), {}).get("machine") or {}
    parts.append(f"Recorded on {_machine_name(first)}, Mitsuba {first.get('mitsuba')}, "
                 f"Dr.Jit {first.get('drjit')}, `{first.get('variant')}` "
                 "(`reference/bench/RESULTS.md` has every number and the machine of each).")
    if "accuracy" in datas:
        d = datas["accuracy"]
        t, (w, h) = d["target"], d["size"]
        rows = {r["rmse"]: r for r in d["at_error"]}
        ratios = ", ".join(f"{fmt(r['stock_over_deterministic'])}× at {rmse}"
                           for rmse, r in sorted(rows.items(), reverse=True)
                           if r.get("stock_over_deterministic") is not None and rmse != t["rmse"])
        parts.append(
            f"**Chart 1 — error against time** (`reference/bench/accuracy.png`, "
            f"`RESULTS.md` §1). `crosscheck.cfg` at {w} × {h}, exact Fresnel, warm renders. "
            f"To reach an RMSE of {t['rmse']} the course integrator (deterministic, "
            f"stratified samples) takes {fmt(t['deterministic_seconds'])} s and Mitsuba's "
            f"stock path tracer {fmt(t['stock_seconds'])} s: **{fmt(t['speedup'])}×** faster "
            f"(target ≥ {fmt(t['target'])}×: {_met(t['met'])}; stretch "
            f"{fmt(t['stretch'])}×: {_met(t['stretch_met'])}); at other errors {ratios}.")
    if "reference" in datas:
        d = datas["reference"]
        t = d["targets"]
        ratios = [r["speedup"] for r in d["refract"]]
        widest = d["sphere_field"][-1]
        line = (
            f"**Chart 3 — rtfit against the C++ reference program** "
            f"(`reference/bench/reference.png`, `RESULTS.md` §3). `refract.cfg` at 1 spp, "
            f"render loops only. At {t['speedup_at'].split()[-1]} rtfit is "
            f"**{fmt(t['speedup_measured'])}×** faster (target ≥ {fmt(t['speedup_target'])}×: "
            f"{_met(t['speedup_met'])}; stretch {fmt(t['speedup_stretch'])}×: "
            f"{_met(t['speedup_stretch_met'])}); {fmt(min(ratios), 2)}–{fmt(max(ratios), 2)}× "
            f"over the image sizes measured, {fmt(widest['speedup'], 2)}× with "
            f"{widest['objects']} objects.")
        if "startup" in datas:
            s = datas["startup"]
            line += (f" A whole `rtfit render` process takes "
                     f"{fmt(s['command_over_cxx_process'], 2)}× the C++ program's whole "
                     f"process ({fmt(s['warm_command']['wall_s'])} s against "
                     f"{fmt(s['cxx_process_s'])} s, `RESULTS.md` §7).")
        parts.append(line)
    if "fitting" in datas:
        s = datas["fitting"]["speed"]
        w, h = s["size"]
        pw, pp, jp = s["photo_warm"], s["photo_process"], s["joint_process"]
        parts.append(
            f"**Fitting** (`RESULTS.md` §6). A {w} × {h} photo fit of η and the exposure "
            f"takes {fmt(pw['seconds'], 2)} s warm (target {fmt(pw['target_seconds'], 2)} s) "
            f"and {fmt(pp['seconds'], 2)} s as a whole `rtfit fit` process (target "
            f"{fmt(pp['target_seconds'], 2)} s); a joint fit of "
            f"{', '.join(jp.get('params', ['η', 'centre', 'radius', 'fovy']))} and the "
            f"exposure {fmt(jp['seconds'], 3)} s as a whole process, with its valley search "
            f"(target {fmt(jp['target_seconds'], 2)} s)"
            + (f"; each the fastest of {n} runs." if (n := len(pw.get("runs", [0]))) > 1
               else "."))
    if "calibration" in datas:
        c, r = datas["calibration"]["coverage"], datas["calibration"]["coverage_relative"]
        tab = datas["calibration"]["table"]
        parts.append(
            f"**Error bars** (`RESULTS.md` §8). On {c['count']} stock-Mitsuba photos of a glass "
            f"ball, the geometry exact, the truth lies within 2 reported standard errors in "
            f"{c['within_2se']} fits ({fmt(100 * c['share'], 2)} %; target "
            f"{fmt(100 * c['target'], 2)} %) with the model's ray offset "
            f"`{c['ray_offset']}`, in {r['within_2se']} with rtfit's own. On the wrong-scene "
            f"table every row ends within 1e-3 of the truth: "
            f"{'yes' if tab['eta_within_1e-3'] else 'no'}; within 2 standard errors: "
            f"{'yes' if tab['truth_within_2se'] else 'no'}." + _photos_sentence(
                datas["calibration"].get("photos")))
    return "\n\n".join(parts)


def _photos_sentence(photos: dict[str, Any] | None) -> str:
    """The README's sentence on the physically based photos (empty without them)."""
    if not photos:
        return ""

    def good(fit: dict[str, Any]) -> bool:
        return fit["converged"] and fit["within_2e-3"] and fit["within_3se"]

    shots = photos["photos"]
    rough = sum(good(s["rough"]) for s in shots)
    exact = sum(good(s["exact"]) for s in shots)
    return (f" On {len(shots)} physically based photos (global illumination, an area light, "
            f"a thin lens, a tone curve, JPEG), fitted from a rough file, {rough} end "
            f"converged within 2e-3 and 3 standard errors ({exact} from the exact file).")


def update_readme(readme: pathlib.Path, datas: dict[str, dict[str, Any]]) -> bool:
    """Rewrite the block between :data:`README_BEGIN` and :data:`README_END` in ``readme``
    (atomically); False when the file or its markers are missing."""
    try:
        text = readme.read_text(encoding="utf-8")
    except OSError:
        return False
    start, end = text.find(README_BEGIN), text.find(README_END)
    if start < 0 or end < start:
        return False
    new = (text[:start] + README_BEGIN + "\n" + readme_block(datas) + "\n" + text[end:])
    if new != text:
        _atomic.write_text(readme, new)
    return True


def recorded(out_dir: pathlib.Path) -> dict[str, dict[str, Any]]:
    """Every ``NAME.json`` in ``out_dir``, by name, in :data:`NAMES` order."""
    datas: dict[str, dict[str, Any]] = {}
    for name in NAMES:
        path = pathlib.Path(out_dir) / f"{name}.json"
        if path.is_file():
            datas[name] = json.loads(path.read_text(encoding="utf-8"))
    return datas


def report(out_dir: pathlib.Path) -> pathlib.Path | None:
    """Write ``out_dir/RESULTS.md`` from every ``NAME.json`` there (None if there is none);
    when ``out_dir`` is the repository's ``reference/bench``, README.md's block of
    headline numbers too (:func:`update_readme`)."""
    out_dir = pathlib.Path(out_dir)
    datas = recorded(out_dir)
    if not datas:
        return None
    root = _paths.checkout()
    if root is not None and out_dir.resolve() == (root / "reference" / "bench").resolve():
        update_readme(root / "README.md", datas)
    sections = [_header(datas)]
    missing = [name for name in NAMES if name not in datas]
    if missing:
        sections.append("Not recorded: " + ", ".join(f"`{n}`" for n in missing)
                        + " (run `rtfit bench " + " ".join(missing) + "`).")
    for name, data in datas.items():
        module = load(name)
        refresh = getattr(module, "refresh", None)  # re-reads what it takes from others
        if refresh is not None:
            data = refresh(data, out_dir)
        summary = getattr(module, "summary", None)
        if summary is None:
            sections.append(f"## {name}\n\n`{name}.json` is recorded; its module has no "
                            "summary.")
            continue
        try:
            text = summary(data).strip()
        except (KeyError, IndexError, TypeError, ValueError) as exc:  # an older JSON layout
            text = (f"## {name}\n\n`{name}.json` does not have the layout its module reads "
                    f"now ({type(exc).__name__}: {exc}); rerun `rtfit bench {name}`.")
        chart = out_dir / f"{name}.png"
        if chart.is_file():
            text += f"\n\n![{name}]({chart.name})"
        sections.append(text)
    path = out_dir / "RESULTS.md"
    _atomic.write_text(path, "\n\n".join(sections) + "\n")
    return path
