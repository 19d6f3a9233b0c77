"""Benchmark of the ``course`` integrator (``rtfit bench integrator``): the kernel targets
(``RESULTS.md`` §9).

Each measurement is a function returning a dict; :func:`run` calls them all and
records ``integrator.json`` and ``integrator.png``. Ratios against *today's main*
(:data:`BASELINE_COMMIT`, the integrator before this kernel) are measured side by
side in the same run: the baseline is checked out into a temporary git worktree and
both codes render in subprocesses, alternately, best of several runs each. With
``quick=True`` sizes shrink and the baseline is skipped (a test checks the benchmark
runs).

Measurements:

* :func:`spp_throughput` — rays per second on ``crosscheck.cfg`` 256² at 1, 4, 16 spp;
* :func:`deep_glass` — one glass sphere before an emissive checker, max_depth 12,
  200×150, 16 spp, exact Fresnel (a photo-fitting model): time per render;
* :func:`gradient` — reverse-mode gradient of a scalar loss over five parameters on
  ``refract.cfg`` 1024×768, against the primal render;
* :func:`sphere_field` — ``refract.cfg`` with 1 000 extra spheres at 640×480;
* :func:`many_lights` — ``refract.cfg`` with 1 000 extra point lights at 80×60;
* :func:`crossover` — analytic in-kernel intersection against Embree, per kind;
* :func:`light_crossover` — lights unrolled into the kernel against a table loop.

``targets`` lists all the kernel targets met or not: the two that other benchmarks
measure (the C++ program: ``reference``; time to accuracy against stock ``path``:
``accuracy``) are read from their JSON in the same output directory (``rtfit bench``
runs them first; the source, commit and date are recorded), and measured here if it
is missing.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import random
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from typing import Any

import numpy as np

from rtfit.benchmarks import _measure, finish, fmt, machine_info, pyplot, record, section, table

ROOT = _measure.ROOT
SCENES = _measure.SCENES
#: The commit before the current kernel (the integrator the targets compare with).
BASELINE_COMMIT = "446cb71182c5a4e77927b30375c569cb925ea2bd"
DEEP_GLASS = """# one glass sphere before an emissive checker (a photo-fitting model)
image 200 150
camera eye 0 0 4 lookat 0 0 0 up 0 1 0 fovy 40
background 0.2 0.2 0.2
max_depth 12
material glass specular_refraction eta 1.5
material backdrop emissive radiance 0.9 0.9 0.9 radiance2 0.1 0.15 0.5 check_size 0.25
sphere center 0 0 0 radius 1 material glass
quad corner -4 -3 -2 edge1 8 0 0 edge2 0 6 0 material backdrop
"""
TARGETS = {"spp_16_over_1": 0.8, "deep_glass_speedup": 8.0, "gradient_over_primal": 4.0,
           "sphere_field_over_baseline": 1.0}

# One measurement in a subprocess, with whichever rtfit is first on sys.path. The same
# script drives the current code and the baseline, so both are timed alike.
_MEASURE = r"""
import json, sys, time
spec = json.loads(sys.argv[1])
import drjit as dr, mitsuba as mi
import rtfit
from rtfit.rendering import Renderer
scene = rtfit.parse_cfg(spec["cfg"]) if "cfg" in spec else rtfit.load_cfg(spec["scene"])
kw = {k: spec[k] for k in ("spp", "fresnel", "max_depth", "size") if k in spec}
if "size" in kw:
    kw["size"] = tuple(kw["size"])
t0 = time.perf_counter()
r = Renderer(scene, **kw)
load = time.perf_counter() - t0

def once():
    t = time.perf_counter(); r.render_tensor(); dr.sync_thread(); return time.perf_counter() - t

out = {"load": load}
if spec.get("what", "render") == "render":
    out["first"] = once()
    r.render()
    out["rays"], out["shadow_rays"] = r.stats.rays, r.stats.shadow_rays
    out["seconds"] = min(once() for _ in range(spec.get("repeats", 3)))
else:
    p = r.params
    keys = spec["keys"]
    def gradient():
        t = time.perf_counter()
        for k in keys: dr.enable_grad(p[k])
        p.update()
        img = mi.render(r.mi_scene, p, spp=1)
        dr.backward(dr.mean(dr.square(img - 0.5), axis=None))
        dr.eval(*[dr.grad(p[k]) for k in keys])
        for k in keys: dr.disable_grad(p[k])
        p.update()
        dr.sync_thread()
        return time.perf_counter() - t
    once(); gradient()
    out["primal"] = min(once() for _ in range(spec.get("repeats", 3)))
    out["gradient"] = min(gradient() for _ in range(spec.get("repeats", 3)))
print(json.dumps(out))
"""


@contextlib.contextmanager
def baseline_checkout(commit: str = BASELINE_COMMIT) -> Iterator[pathlib.Path | None]:
    """A temporary git worktree of ``commit``, or None where git or the commit is missing."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        yield None
        return
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="rtfit-baseline-")) / "main"
    proc = subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tmp),
                           commit], capture_output=True, text=True)
    if proc.returncode != 0:
        yield None
        return
    try:
        yield tmp
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tmp)],
                       capture_output=True, text=True)
        shutil.rmtree(tmp.parent, ignore_errors=True)


def _side_by_side(spec: dict, baseline: pathlib.Path | None, rounds: int = 2) -> dict:
    """The measurement ``spec`` for the current code and the baseline, alternately."""
    runs: dict[str, list[dict]] = {"current": [], "baseline": []}
    for _ in range(rounds):
        runs["current"].append(_measure.python_json(_MEASURE, json.dumps(spec)))
        if baseline is not None:
            runs["baseline"].append(_measure.python_json(_MEASURE, json.dumps(spec), root=baseline))

    def best(items: list[dict]) -> dict | None:
        if not items:
            return None
        out = dict(items[0])
        for key in ("seconds", "first", "load", "primal", "gradient"):
            if key in out:
                out[key] = min(i[key] for i in items)
        return out

    return {"current": best(runs["current"]), "baseline": best(runs["baseline"])}


def _mrays(m: dict | None) -> float | None:
    if not m:
        return None
    return (m["rays"] + m["shadow_rays"]) / m["seconds"] / 1e6


# ---------------------------------------------------------------------------- measurements


def spp_throughput(baseline: pathlib.Path | None, quick: bool = False) -> dict:
    """Rays per second at 1, 4 and 16 spp on crosscheck.cfg 256²."""
    size = [64, 64] if quick else [256, 256]
    rows = []
    for spp in (1, 16) if quick else (1, 4, 16):
        m = _side_by_side({"scene": str(SCENES / "crosscheck.cfg"), "size": size, "spp": spp},
                          baseline, rounds=1 if quick else 2)
        rows.append({"spp": spp, "seconds": m["current"]["seconds"],
                     "mrays_per_s": _mrays(m["current"]),
                     "rays_per_sample": (m["current"]["rays"] / (size[0] * size[1] * spp)),
                     "baseline_mrays_per_s": _mrays(m["baseline"])})
    ratio = rows[-1]["mrays_per_s"] / rows[0]["mrays_per_s"]
    return {"scene": "crosscheck.cfg", "size": size, "rows": rows, "ratio_16_over_1": ratio,
            "target": TARGETS["spp_16_over_1"], "met": ratio >= TARGETS["spp_16_over_1"]}


def deep_glass(baseline: pathlib.Path | None, quick: bool = False) -> dict:
    """Time per render of the depth-12 glass sphere (200×150, 16 spp, exact Fresnel)."""
    spec = {"cfg": DEEP_GLASS, "spp": 4 if quick else 16, "fresnel": "exact",
            "size": [50, 38] if quick else [200, 150]}
    m = _side_by_side(spec, baseline, rounds=1 if quick else 2)
    cur, base = m["current"], m["baseline"]
    speedup = base["seconds"] / cur["seconds"] if base else None
    return {"spec": {k: v for k, v in spec.items() if k != "cfg"}, "seconds": cur["seconds"],
            "rays_per_sample": cur["rays"] / (spec["size"][0] * spec["size"][1] * spec["spp"]),
            "mrays_per_s": _mrays(cur), "baseline_seconds": base and base["seconds"],
            "speedup": speedup, "target": TARGETS["deep_glass_speedup"],
            "met": speedup is not None and speedup >= TARGETS["deep_glass_speedup"]}


def gradient(baseline: pathlib.Path | None, quick: bool = False) -> dict:
    """Reverse-mode gradient of mean((I − 0.5)²) over five parameters, against the primal."""
    spec = {"what": "gradient", "scene": str(SCENES / "refract.cfg"),
            "size": [128, 96] if quick else [1024, 768],
            "keys": ["glass.eta", "water.eta", "mirror.kr", "floor.kd", "red.kd"]}
    m = _side_by_side(spec, baseline, rounds=1 if quick else 2)
    cur, base = m["current"], m["baseline"]
    ratio = cur["gradient"] / cur["primal"]
    return {"spec": spec | {"scene": "refract.cfg"}, "primal": cur["primal"],
            "gradient": cur["gradient"], "ratio": ratio,
            "baseline": base and {"primal": base["primal"], "gradient": base["gradient"],
                                  "ratio": base["gradient"] / base["primal"]},
            "target": TARGETS["gradient_over_primal"],
            "met": ratio <= TARGETS["gradient_over_primal"]}


def sphere_field(baseline: pathlib.Path | None, quick: bool = False) -> dict:
    """refract.cfg with 1 000 extra spheres (Embree's BVH) at 640×480, against the baseline."""
    count = 100 if quick else 1000
    m = _side_by_side({"cfg": _measure.field_cfg(count),
                       "size": [160, 120] if quick else [640, 480]},
                      baseline, rounds=1 if quick else 2)
    cur, base = m["current"], m["baseline"]
    ratio = cur["seconds"] / base["seconds"] if base else None
    return {"extra_spheres": count, "seconds": cur["seconds"], "first": cur["first"],
            "baseline_seconds": base and base["seconds"],
            "baseline_first": base and base["first"], "ratio_to_baseline": ratio,
            "target": TARGETS["sphere_field_over_baseline"],
            "met": ratio is not None and ratio <= TARGETS["sphere_field_over_baseline"]}


def many_lights(baseline: pathlib.Path | None, quick: bool = False) -> dict:
    """refract.cfg with 1 000 extra point lights at 80×60: first and warm render."""
    count = 100 if quick else 998
    rng = random.Random(0)
    cfg = (SCENES / "refract.cfg").read_text(encoding="utf-8") + "\n".join(
        f"light point position {rng.uniform(-9, 9):.3f} {rng.uniform(3, 9):.3f} "
        f"{rng.uniform(-9, 9):.3f} intensity 0.001 0.001 0.001" for _ in range(count)) + "\n"
    m = _side_by_side({"cfg": cfg, "size": [80, 60], "repeats": 2}, baseline, rounds=1)
    cur, base = m["current"], m["baseline"]
    return {"lights": count + 2, "first": cur["first"], "seconds": cur["seconds"],
            "load": cur["load"], "baseline_first": base and base["first"],
            "baseline_seconds": base and base["seconds"]}


_CROSS = r"""
import json, sys, time
import rtfit
from rtfit import _mitsuba
_mitsuba.mitsuba()
from rtfit.integrator import limits as I
from rtfit.rendering import Renderer
cfg, mode, unroll = sys.argv[1], sys.argv[2], int(sys.argv[3])
I.ANALYTIC_BUDGET = {"analytic": 1e18, "embree": -1.0, "auto": I.ANALYTIC_BUDGET}[mode]
I.UNROLL_LIGHTS = unroll
r = Renderer(rtfit.parse_cfg(cfg), size=(320, 240))
t = time.perf_counter(); r.render(); first = time.perf_counter() - t
cpu = []
for _ in range(3):
    c = time.process_time(); r.render(); cpu.append(time.process_time() - c)
print(json.dumps({"first": first, "cpu": min(cpu)}))
"""


@contextlib.contextmanager
def _kernel_cache(quick: bool) -> Iterator[dict]:
    """The environment of a cold start: an empty kernel cache (a fresh ``$HOME``); with
    ``quick``, the usual one (a check that it runs need not compile everything again)."""
    if quick:
        yield dict(os.environ)
        return
    with tempfile.TemporaryDirectory() as home:
        yield dict(os.environ, HOME=home)


def crossover(quick: bool = False) -> dict:
    """Analytic intersection against Embree's BVH: warm CPU time and cold compile, per kind.

    refract.cfg (7 spheres, a plane) plus N extra spheres, triangles or quads at 320×240,
    each forced onto one path; the kernel cache is empty for every cold start.
    """
    counts = (8,) if quick else (8, 32, 64, 128)
    rows = []
    for kind in ("sphere",) if quick else ("sphere", "triangle", "quad"):
        for n in counts:
            row = {"kind": kind, "extra": n}
            for mode in ("analytic", "embree"):
                with _kernel_cache(quick) as env:
                    row[mode] = _measure.python_json(_CROSS, _measure.field_cfg(n, kind), mode,
                                                     "8", env=env)
            rows.append(row)
    return {"size": [320, 240], "rows": rows,
            "rule": "analytic while cost <= ANALYTIC_BUDGET (64): sphere 1, flat face 2.5"}


def light_crossover(quick: bool = False) -> dict:
    """Lights unrolled into the kernel against a loop over a light table (320×240)."""
    counts = (4,) if quick else (4, 8, 16, 32, 64)
    rows = []
    rng = random.Random(0)
    for n in counts:
        cfg = (SCENES / "refract.cfg").read_text(encoding="utf-8") + "\n".join(
            f"light point position {rng.uniform(-9, 9):.3f} {rng.uniform(3, 9):.3f} "
            f"{rng.uniform(-9, 9):.3f} intensity 0.01 0.01 0.01" for _ in range(n - 2)) + "\n"
        row = {"lights": n}
        for mode, unroll in (("unrolled", 10**6), ("table", 0)):
            with _kernel_cache(quick) as env:
                row[mode] = _measure.python_json(_CROSS, cfg, "auto", str(unroll), env=env)
        rows.append(row)
    return {"size": [320, 240], "rows": rows, "rule": "unrolled up to UNROLL_LIGHTS (8)"}


# ---------------------------------------------------------------------------- run and chart


def _recorded(out_dir: pathlib.Path, name: str, quick: bool) -> tuple[dict, str] | None:
    """``NAME.json`` in ``out_dir`` if it is there and from the same mode (quick or full),
    and where it came from (file, commit, date)."""
    path = pathlib.Path(out_dir) / f"{name}.json"
    if not path.is_file():
        return None
    data = json.loads(path.read_text(encoding="utf-8"))
    if data.get("quick") != quick:
        return None
    m = data.get("machine") or {}
    return data, f"{name}.json ({(m.get('commit') or '?')[:10]}, {m.get('date', '?')})"


def cxx_target(out_dir: pathlib.Path, quick: bool) -> dict:
    """refract.cfg 1024×768, 1 spp, warm: rtfit against the C++ program's render time."""
    from rtfit.benchmarks import reference

    found = _recorded(out_dir, "reference", quick)
    if found is not None:
        t = found[0]["targets"]
        return {"speedup": t["speedup_measured"], "at": t["speedup_at"], "source": found[1]}
    from rtfit.cfg import load_cfg

    w, h = (160, 120) if quick else reference.TARGET_SIZE
    with tempfile.TemporaryDirectory(prefix="rtfit-bench-") as tmp:
        row = reference.measure(_measure.resized(load_cfg(reference.SCENE), w, h),
                                f"refract.cfg {w}x{h}", 1 if quick else 5, pathlib.Path(tmp))
    return {"speedup": row["speedup"], "at": row["label"], "source": "measured here"}


def accuracy_target(out_dir: pathlib.Path, quick: bool) -> dict:
    """crosscheck.cfg 256²: time to RMSE ≤ 0.005, course against stock path."""
    from rtfit.benchmarks import accuracy

    found = _recorded(out_dir, "accuracy", quick)
    data, source = found if found is not None else (accuracy.measure(quick), "measured here")
    return dict(data["target"], source=source)


#: The kernel targets in the order RESULTS.md lists them (the JSON's keys are sorted).
TARGET_ORDER = ("cxx_render_speedup", "time_to_accuracy_speedup", "deep_glass_speedup",
                "sphere_field_over_baseline", "gradient_over_primal", "spp_16_over_1")


def _target(what: str, value: float | None, target: float, op: str,
            stretch: float | None = None, source: str = "this run") -> dict:
    """One target: its value, the bound, met or not (None counts as not met)."""
    def meets(bound: float) -> bool:
        return value is not None and (value >= bound if op == ">=" else value <= bound)

    out = {"what": what, "value": value, "target": target, "op": op, "met": meets(target),
           "source": source}
    if stretch is not None:
        out.update(stretch=stretch, stretch_met=meets(stretch))
    return out


def targets(data: dict, out_dir: pathlib.Path, quick: bool) -> dict:
    """The kernel targets: value, target, met (and the stretch where there is one)."""
    from rtfit.benchmarks import accuracy, reference

    cxx = cxx_target(out_dir, quick)
    acc = accuracy_target(out_dir, quick)
    return {
        "cxx_render_speedup": _target(
            f"{cxx['at']}, 1 spp, warm: C++ render time / rtfit render time", cxx["speedup"],
            reference.TARGET_SPEEDUP, ">=", reference.STRETCH_SPEEDUP, cxx["source"]),
        "time_to_accuracy_speedup": _target(
            f"crosscheck.cfg: time to RMSE <= {acc['rmse']}, stock path / course",
            acc["speedup"], accuracy.TARGET_SPEEDUP, ">=", accuracy.STRETCH_SPEEDUP,
            acc["source"]),
        "deep_glass_speedup": _target(
            "deep glass (depth 12, 200x150, 16 spp): baseline time / this time",
            data["deep_glass"]["speedup"], TARGETS["deep_glass_speedup"], ">="),
        "sphere_field_over_baseline": _target(
            "refract.cfg + 1000 spheres, 640x480: this time / baseline time",
            data["sphere_field"]["ratio_to_baseline"], TARGETS["sphere_field_over_baseline"],
            "<="),
        "gradient_over_primal": _target(
            "reverse-mode gradient over five parameters / primal render",
            data["gradient"]["ratio"], TARGETS["gradient_over_primal"], "<="),
        "spp_16_over_1": _target(
            "crosscheck.cfg 256²: Mrays/s at 16 spp / at 1 spp",
            data["spp_throughput"]["ratio_16_over_1"], TARGETS["spp_16_over_1"], ">="),
    }


def refresh(data: dict, out_dir: pathlib.Path) -> dict:
    """``data`` with its C++ and time-to-accuracy targets read again from the
    ``reference.json`` and ``accuracy.json`` recorded beside it (the report's view of
    them is then the one ``RESULTS.md`` §1 and §3 show); unchanged where either is missing."""
    quick = bool(data.get("quick"))
    if _recorded(out_dir, "reference", quick) is None or \
            _recorded(out_dir, "accuracy", quick) is None:
        return data
    return dict(data, targets=targets(data, out_dir, quick))


def run(out_dir: pathlib.Path, quick: bool = False) -> dict:
    print("   measuring (current code against the baseline side by side) ...", flush=True)
    data: dict[str, Any] = {"benchmark": "integrator", "machine": machine_info(),
                            "quick": quick}
    with (contextlib.nullcontext(None) if quick else baseline_checkout()) as baseline:
        data.update({
            "baseline_commit": BASELINE_COMMIT if baseline else None,
            "spp_throughput": spp_throughput(baseline, quick),
            "deep_glass": deep_glass(baseline, quick),
            "gradient": gradient(baseline, quick),
            "sphere_field": sphere_field(baseline, quick),
            "many_lights": many_lights(baseline, quick),
        })
    data["crossover"] = crossover(quick)
    data["light_crossover"] = light_crossover(quick)
    data["targets"] = targets(data, out_dir, quick)
    return record(out_dir, "integrator", data, chart)


def chart(data: dict, path: pathlib.Path) -> None:
    plt = pyplot()
    fig, (a, b, c) = plt.subplots(1, 3, figsize=(15, 4.2))
    rows = data["spp_throughput"]["rows"]
    x = np.arange(len(rows))
    a.bar(x - 0.2, [r["mrays_per_s"] for r in rows], 0.4, label="course (this kernel)")
    if rows[0]["baseline_mrays_per_s"] is not None:
        a.bar(x + 0.2, [r["baseline_mrays_per_s"] for r in rows], 0.4, label="baseline")
    a.set_xticks(x, [f"{r['spp']} spp" for r in rows])
    a.set_ylabel("Mrays/s")
    a.set_title(f"crosscheck.cfg {data['spp_throughput']['size'][0]}²: throughput by spp",
                fontsize=10)
    cases = [("deep glass", data["deep_glass"]["seconds"],
              data["deep_glass"]["baseline_seconds"]),
             (f"+{data['sphere_field']['extra_spheres']} spheres", data["sphere_field"]["seconds"],
              data["sphere_field"]["baseline_seconds"]),
             ("gradient", data["gradient"]["gradient"],
              (data["gradient"]["baseline"] or {}).get("gradient")),
             ("primal", data["gradient"]["primal"],
              (data["gradient"]["baseline"] or {}).get("primal"))]
    x = np.arange(len(cases))
    b.bar(x - 0.2, [cur for _, cur, _ in cases], 0.4, label="this kernel")
    if all(base is not None for *_, base in cases):
        b.bar(x + 0.2, [base for *_, base in cases], 0.4, label="baseline")
    b.set_xticks(x, [name for name, *_ in cases])
    b.set_yscale("log")
    b.set_ylabel("seconds per render (warm)")
    b.set_title("against the integrator before this kernel", fontsize=10)
    for kind, colour in (("sphere", "tab:blue"), ("triangle", "tab:orange"),
                         ("quad", "tab:green")):
        pts = [r for r in data["crossover"]["rows"] if r["kind"] == kind]
        if not pts:
            continue
        n = [r["extra"] for r in pts]
        c.plot(n, [r["analytic"]["cpu"] for r in pts], "o-", color=colour,
               label=f"{kind}: analytic")
        c.plot(n, [r["embree"]["cpu"] for r in pts], "s--", color=colour,
               label=f"{kind}: Embree")
    c.set_xlabel("extra objects in refract.cfg")
    c.set_ylabel("CPU seconds per render (320×240)")
    c.set_title("intersection crossover", fontsize=10)
    finish(fig, path, [a, b, c], grid=False)


def summary(data: dict) -> str:
    def status(t: dict) -> str:
        text = "met" if t["met"] else "**not met**"
        if "stretch" in t:
            text += f"; stretch {fmt(t['stretch'])}: {'met' if t['stretch_met'] else 'not met'}"
        return text

    rows = [[t["what"], t["value"], f"{t['op']} {fmt(t['target'])}", status(t),
             t["source"]] for t in (data["targets"][k] for k in TARGET_ORDER)]
    spp = data["spp_throughput"]["rows"]
    dg, sf, ml = data["deep_glass"], data["sphere_field"], data["many_lights"]
    cases = [[f"crosscheck.cfg {data['spp_throughput']['size'][0]}², {r['spp']} spp",
              r["seconds"], None, r["mrays_per_s"], r["baseline_mrays_per_s"]] for r in spp]
    cases += [["deep glass (depth 12)", dg["seconds"], dg["baseline_seconds"], dg["mrays_per_s"],
               None],
              [f"refract.cfg + {sf['extra_spheres']} spheres", sf["seconds"],
               sf["baseline_seconds"], None, None],
              [f"refract.cfg with {ml['lights']} lights (80×60)", ml["seconds"],
               ml["baseline_seconds"], None, None]]
    return section(
        "## 9. Kernel targets",
        "Baseline: the integrator before this kernel (commit "
        f"`{(data.get('baseline_commit') or 'not measured')[:10]}`), run side by side in "
        "subprocesses, best of runs.",
        table(["target", "value", "target", "status", "measured in"], rows),
        table(["case", "seconds", "baseline seconds", "Mrays/s", "baseline Mrays/s"], cases),
    )
