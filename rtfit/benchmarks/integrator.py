"""Benchmark of the ``course`` integrator (``rtfit bench integrator``): the targets of issue 9.

Each measurement is a function returning a dict; :func:`run` calls them all and
records ``integrator.json`` and ``integrator.png``. Ratios against *today's main*
(:data:`BASELINE_COMMIT`, the integrator before this kernel) are measured side by
side in the same run: the baseline is checked out into a temporary git worktree and
both codes render in subprocesses, alternately, best of several runs each. With
``quick=True`` sizes shrink and the baseline is skipped (a test checks the benchmark
runs). The C++ comparison lives in ``rtfit bench reference``.

Measurements:

* :func:`spp_throughput` — rays per second on ``crosscheck.cfg`` 256² at 1, 4, 16 spp;
* :func:`deep_glass` — one glass sphere before an emissive checker, max_depth 12,
  200×150, 16 spp, exact Fresnel (a photo-fitting model): time per render;
* :func:`gradient` — reverse-mode gradient of a scalar loss over five parameters on
  ``refract.cfg`` 1024×768, against the primal render;
* :func:`sphere_field` — ``refract.cfg`` with 1 000 extra spheres at 640×480;
* :func:`many_lights` — ``refract.cfg`` with 1 000 extra point lights at 80×60;
* :func:`crossover` — analytic in-kernel intersection against Embree, per kind;
* :func:`light_crossover` — lights unrolled into the kernel against a table loop;
* :func:`time_to_accuracy` — ``crosscheck.cfg`` 256²: time to RMSE ≤ 0.005 against a
  converged pixel-integrated reference, course integrator against stock ``path`` +
  ``dielectric``;
* :func:`startup` — ``rtfit render refract.cfg`` at 1024×768 from a fresh process.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import random
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from rtfit.benchmarks import machine_info, save_figure, write_json

ROOT = pathlib.Path(__file__).resolve().parents[2]
SCENES = ROOT / "scenes"
#: Today's main before the kernel of issue 9 (the integrator the targets compare with).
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
           "sphere_field_over_baseline": 1.0, "time_to_accuracy_speedup": 20.0,
           "time_to_accuracy_stretch": 50.0, "rmse": 0.005}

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


def _python(code: str, *args: str, root: pathlib.Path | None = None,
            env: dict | None = None, timeout: float = 900) -> dict:
    environ = dict(env or os.environ)
    if root is not None:
        environ["PYTHONPATH"] = str(root)
    out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                         env=environ, check=True, cwd=str(root or ROOT), timeout=timeout)
    return json.loads(out.stdout.strip().splitlines()[-1])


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
        runs["current"].append(_python(_MEASURE, json.dumps(spec)))
        if baseline is not None:
            runs["baseline"].append(_python(_MEASURE, json.dumps(spec), root=baseline))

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
    for spp in (1, 4, 16):
        m = _side_by_side({"scene": str(SCENES / "crosscheck.cfg"), "size": size, "spp": spp},
                          baseline)
        rows.append({"spp": spp, "seconds": m["current"]["seconds"],
                     "mrays_per_s": _mrays(m["current"]),
                     "rays_per_sample": (m["current"]["rays"] / (size[0] * size[1] * spp)),
                     "baseline_mrays_per_s": _mrays(m["baseline"])})
    ratio = rows[2]["mrays_per_s"] / rows[0]["mrays_per_s"]
    return {"scene": "crosscheck.cfg", "size": size, "rows": rows, "ratio_16_over_1": ratio,
            "target": TARGETS["spp_16_over_1"], "met": ratio >= TARGETS["spp_16_over_1"]}


def deep_glass(baseline: pathlib.Path | None, quick: bool = False) -> dict:
    """Time per render of the depth-12 glass sphere (200×150, 16 spp, exact Fresnel)."""
    spec = {"cfg": DEEP_GLASS, "spp": 4 if quick else 16, "fresnel": "exact",
            "size": [50, 38] if quick else [200, 150]}
    m = _side_by_side(spec, baseline)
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
            "size": [256, 192] if quick else [1024, 768],
            "keys": ["glass.eta", "water.eta", "mirror.kr", "floor.kd", "red.kd"]}
    m = _side_by_side(spec, baseline)
    cur, base = m["current"], m["baseline"]
    ratio = cur["gradient"] / cur["primal"]
    return {"spec": spec | {"scene": "refract.cfg"}, "primal": cur["primal"],
            "gradient": cur["gradient"], "ratio": ratio,
            "baseline": base and {"primal": base["primal"], "gradient": base["gradient"],
                                  "ratio": base["gradient"] / base["primal"]},
            "target": TARGETS["gradient_over_primal"],
            "met": ratio <= TARGETS["gradient_over_primal"]}


def _field_cfg(count: int, kind: str = "sphere", seed: int = 0) -> str:
    rng = random.Random(seed)
    lines = [(SCENES / "refract.cfg").read_text(encoding="utf-8")]
    for _ in range(count):
        x, z, r = rng.uniform(-7.0, 7.0), rng.uniform(-14.0, 6.0), rng.uniform(0.08, 0.22)
        if kind == "sphere":
            lines.append(f"sphere center {x} {r} {z} radius {r} material red")
        elif kind == "triangle":
            lines.append(f"triangle v0 {x} 0.01 {z} v1 {x + 2 * r} 0.01 {z} v2 {x + r} {2 * r} "
                         f"{z} material red")
        else:
            lines.append(f"quad corner {x} 0.01 {z} edge1 {2 * r} 0 0 edge2 0 {2 * r} {0.1 * r} "
                         "material red")
    return "\n".join(lines) + "\n"


def sphere_field(baseline: pathlib.Path | None, quick: bool = False) -> dict:
    """refract.cfg with 1 000 extra spheres (Embree's BVH) at 640×480, against the baseline."""
    count = 100 if quick else 1000
    m = _side_by_side({"cfg": _field_cfg(count), "size": [160, 120] if quick else [640, 480]},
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
from rtfit import integrator as I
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
                with tempfile.TemporaryDirectory() as home:
                    m = _python(_CROSS, _field_cfg(n, kind), mode, "8",
                                env=dict(os.environ, HOME=home))
                row[mode] = m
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
            with tempfile.TemporaryDirectory() as home:
                row[mode] = _python(_CROSS, cfg, "auto", str(unroll),
                                    env=dict(os.environ, HOME=home))
        rows.append(row)
    return {"size": [320, 240], "rows": rows, "rule": "unrolled up to UNROLL_LIGHTS (8)"}


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a.astype(np.float64) - b) ** 2)))


def time_to_accuracy(quick: bool = False) -> dict:
    """crosscheck.cfg 256²: time to RMSE ≤ 0.005 against a converged reference.

    The reference is the course integrator's deterministic render with exact Fresnel at
    4096 spp (pixel-integrated, noise-free). The course integrator renders at increasing
    square sample counts; Mitsuba's stock ``path`` + ``dielectric`` (exact Fresnel too) at
    increasing spp. Times are warm renders.
    """
    import drjit as dr

    from rtfit import _mitsuba
    from rtfit.cfg import load_cfg
    from rtfit.rendering import Renderer
    from rtfit.translate import load, to_mitsuba_stock

    mi = _mitsuba.mitsuba()
    size = (64, 64) if quick else (256, 256)
    scene = load_cfg(SCENES / "crosscheck.cfg")
    reference = Renderer(scene, size=size, spp=256 if quick else 4096,
                         fresnel="exact").render(seed=99).astype(np.float64)
    course = []
    for spp in (1, 4, 9, 16, 25, 36, 64):
        r = Renderer(scene, size=size, spp=spp, fresnel="exact")
        r.render(seed=1)
        t0 = time.perf_counter()
        image = r.render(seed=2)
        course.append({"spp": spp, "seconds": time.perf_counter() - t0,
                       "rmse": _rmse(image, reference)})
    stock = []
    mi_scene = load(to_mitsuba_stock(scene, size=size, spp=1, dielectric="stock"))
    for spp in (16, 64, 256, 1024, 4096) if not quick else (16, 64):
        dr.eval(mi.render(mi_scene, spp=spp, seed=0))
        t0 = time.perf_counter()
        image = np.array(mi.render(mi_scene, spp=spp, seed=1))
        stock.append({"spp": spp, "seconds": time.perf_counter() - t0,
                      "rmse": _rmse(image, reference)})

    def first_below(rows: list[dict]) -> dict | None:
        return next((r for r in rows if r["rmse"] <= TARGETS["rmse"]), None)

    c, s = first_below(course), first_below(stock)
    speedup = s["seconds"] / c["seconds"] if c and s else None
    return {"size": list(size), "reference_spp": 256 if quick else 4096, "course": course,
            "stock": stock, "course_at_target": c, "stock_at_target": s, "speedup": speedup,
            "target": TARGETS["time_to_accuracy_speedup"],
            "stretch": TARGETS["time_to_accuracy_stretch"],
            "met": speedup is not None and speedup >= TARGETS["time_to_accuracy_speedup"]}


def startup(quick: bool = False) -> dict:
    """``rtfit render refract.cfg --size 1024x768`` from a fresh process: where the time goes.

    Cold: an empty kernel cache (a fresh ``$HOME``); warm: the kernel cached on disk.
    ``render_s`` is the render's own time as the command reports it.
    """
    size = "64x48" if quick else "1024x768"
    out: dict[str, Any] = {"size": size}
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, HOME=tmp)
        env.pop("PYTHONDONTWRITEBYTECODE", None)  # as users run it: bytecode cached
        target = pathlib.Path(tmp) / "out.exr"
        for label in ("cold", "warm") if quick else ("cold", "warm", "warm2"):
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "rtfit.cli", "render",
                                   str(SCENES / "refract.cfg"), "-o", str(target), "--size",
                                   size], capture_output=True, text=True, env=env, check=True)
            wall = time.perf_counter() - t0
            render_s = float(proc.stdout.split(" spp, ")[1].split(" s,")[0])
            out[label] = {"wall_s": wall, "render_s": render_s, "other_s": wall - render_s}
    if "warm2" in out:
        out["warm"] = min(out["warm"], out.pop("warm2"), key=lambda m: m["wall_s"])
    return out


# ---------------------------------------------------------------------------- run and chart


def run(out_dir: pathlib.Path, quick: bool = False) -> dict:
    print("   measuring (current code against the baseline side by side) ...", flush=True)
    with (contextlib.nullcontext(None) if quick else baseline_checkout()) as baseline:
        data: dict[str, Any] = {
            "machine": machine_info(), "quick": quick,
            "baseline_commit": BASELINE_COMMIT if baseline else None,
            "spp_throughput": spp_throughput(baseline, quick),
            "deep_glass": deep_glass(baseline, quick),
            "gradient": gradient(baseline, quick),
            "sphere_field": sphere_field(baseline, quick),
            "many_lights": many_lights(baseline, quick),
        }
    data["crossover"] = crossover(quick)
    data["light_crossover"] = light_crossover(quick)
    data["time_to_accuracy"] = time_to_accuracy(quick)
    data["startup"] = startup(quick)
    data["targets"] = {name: {"met": data[name]["met"], "target": data[name]["target"]}
                       for name in ("spp_throughput", "deep_glass", "gradient", "sphere_field",
                                    "time_to_accuracy")}
    write_json(out_dir / "integrator.json", data)
    chart(data, out_dir / "integrator.png")
    return data


def chart(data: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b, c) = plt.subplots(1, 3, figsize=(15, 4.2))
    rows = data["spp_throughput"]["rows"]
    x = np.arange(len(rows))
    a.bar(x - 0.2, [r["mrays_per_s"] for r in rows], 0.4, label="course (this kernel)")
    if rows[0]["baseline_mrays_per_s"] is not None:
        a.bar(x + 0.2, [r["baseline_mrays_per_s"] for r in rows], 0.4, label="baseline")
    a.set_xticks(x, [f"{r['spp']} spp" for r in rows])
    a.set_ylabel("Mrays/s")
    a.set_title(f"crosscheck.cfg {data['spp_throughput']['size'][0]}²: throughput by spp")
    a.legend()
    tta = data["time_to_accuracy"]
    for key, label in (("course", "course (deterministic)"), ("stock", "stock path + dielectric")):
        pts = tta[key]
        b.loglog([p["seconds"] for p in pts], [max(p["rmse"], 1e-6) for p in pts], "o-",
                 label=label)
        for p in pts:
            b.annotate(f"{p['spp']}", (p["seconds"], max(p["rmse"], 1e-6)), fontsize=7)
    b.axhline(TARGETS["rmse"], color="grey", ls=":")
    b.set_xlabel("render time [s]")
    b.set_ylabel(f"RMSE vs {tta['reference_spp']}-spp reference")
    b.set_title("time to accuracy (labels: spp)")
    b.legend()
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
    c.set_title("intersection crossover")
    c.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
