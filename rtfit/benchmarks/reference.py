"""Benchmark: the C++ reference program against rtfit's ``course`` integrator.

``rtfit bench reference`` times, on the same scenes and at one ray per pixel:

* the C++ program (``reference/RecursiveRayTracer.cpp``: scalar, recursive,
  brute-force intersection, double precision, OpenMP over rows with
  ``OMP_NUM_THREADS=2``) — its render loop alone, as the program reports it with
  ``--stats``, and the whole process (parse, render, write the PFM);
* rtfit (``rtfit.Renderer``, deterministic branching, Schlick Fresnel): a warm
  ``render_tensor()`` followed by ``dr.sync_thread()`` (Dr.Jit launches kernels
  asynchronously), the kernel compiled by an earlier call, scene loading excluded —
  the render loop against the render loop;

each the best of several runs, the two alternating so that load from other
processes hits both alike. Scenes: ``scenes/refract.cfg`` at 320×240 … 2048×1536,
and refract.cfg with 1 … 1000 extra small spheres (same camera and lights) at
640×480, to see how each grows with the object count (the exponent k of
time ∝ objects^k, fitted log-log). The results go to ``reference.json`` and the
log-log chart ``reference.png``; the speed-up at 1024×768 is a kernel target (RESULTS.md §9).
"""

from __future__ import annotations

import dataclasses
import gc
import os
import pathlib
import random
import subprocess
import tempfile
import time
from typing import Any

from rtfit.benchmarks import _measure, finish, fmt, machine_info, pyplot, record, section, table

SCENE = _measure.SCENES / "refract.cfg"
THREADS = 2
SPHERE_COUNTS = (1, 3, 10, 30, 100, 300, 1000)
SIZES = ((320, 240), (640, 480), (1024, 768), (2048, 1536))
TARGET_SIZE = (1024, 768)
FIELD_SIZE = (640, 480)
TARGET_SPEEDUP = 3.0  # at 1024×768, warm render against the program's render loop
STRETCH_SPEEDUP = 6.0


def sphere_field(scene: Any, count: int, seed: int = 0) -> Any:
    """``scene`` with ``count`` extra small spheres resting on its floor, behind and around it.

    They use the scene's own diffuse, glossy and mirror materials in turn, so the
    camera and lights stay as they are and only the object count changes.
    """
    from rtfit.scene import Sphere

    rng = random.Random(seed)
    names = [m.name for m in scene.materials
             if m.type in ("diffuse", "blinn_phong", "perfect_specular")
             and getattr(m, "checker", None) is None]  # no checkers on spheres
    extra = []
    for i in range(count):
        r = rng.uniform(0.08, 0.22)
        x, z = rng.uniform(-7.0, 7.0), rng.uniform(-14.0, 6.0)
        extra.append(Sphere((x, r, z), r, names[i % len(names)]))
    return dataclasses.replace(scene, objects=scene.objects + tuple(extra))


def _cxx_version() -> str:
    from rtfit.reference import _compiler

    try:
        out = subprocess.run([_compiler(), "--version"], capture_output=True, text=True)
        return out.stdout.splitlines()[0] if out.stdout else "unknown"
    except OSError:
        return "unknown"


def _time_cxx(binary: pathlib.Path, cfg: pathlib.Path, out: pathlib.Path) -> dict[str, float]:
    env = dict(os.environ, OMP_NUM_THREADS=str(THREADS))
    t0 = time.perf_counter()
    proc = subprocess.run([str(binary), str(cfg), str(out), "--stats"], capture_output=True,
                          text=True, env=env)
    process_s = time.perf_counter() - t0
    if proc.returncode != 0:
        from rtfit.errors import ReferenceProgramError

        raise ReferenceProgramError(f"reference program failed (exit {proc.returncode}): "
                                    f"{proc.stderr.strip()}")
    words = proc.stdout.split()
    stats = dict(zip(words[::2], words[1::2], strict=True))
    return {"render_s": float(stats["render_seconds"]), "process_s": process_s,
            "rays": int(stats["rays"]), "shadow_rays": int(stats["shadow_rays"]),
            "threads": int(stats["threads"])}


def measure(scene: Any, label: str, repeats: int, tmp: pathlib.Path) -> dict[str, Any]:
    """Best-of-``repeats`` times of both renderers on ``scene``."""
    import drjit as dr

    from rtfit import Renderer
    from rtfit.cfg import dump_cfg
    from rtfit.reference import build

    binary = build()
    cfg = tmp / "scene.cfg"
    cfg.write_text(dump_cfg(scene), encoding="utf-8")
    out = tmp / "out.pfm"

    t0 = time.perf_counter()
    renderer = Renderer(scene, spp=1, fresnel="schlick")
    load_s = time.perf_counter() - t0
    def render(r: Any) -> float:
        # Dr.Jit's LLVM backend launches kernels asynchronously: wait for the result.
        t0 = time.perf_counter()
        r.render_tensor()
        dr.sync_thread()
        return time.perf_counter() - t0

    first_s = render(renderer)  # compiles the kernel
    renderer.render()
    rt_stats = renderer.stats
    cxx_runs, rt_runs = [], []
    for _ in range(repeats):
        cxx_runs.append(_time_cxx(binary, cfg, out))
        rt_runs.append(render(renderer))
    del renderer
    gc.collect()

    cxx_best = min(cxx_runs, key=lambda r: r["render_s"])
    rtfit_s = min(rt_runs)
    result = {
        "label": label,
        "width": scene.image.width,
        "height": scene.image.height,
        "objects": len(scene.objects),
        "cxx_render_s": cxx_best["render_s"],
        "cxx_process_s": min(r["process_s"] for r in cxx_runs),
        "cxx_rays": cxx_best["rays"],
        "cxx_shadow_rays": cxx_best["shadow_rays"],
        "cxx_threads": cxx_best["threads"],
        "rtfit_render_s": rtfit_s,
        "rtfit_first_render_s": first_s,
        "rtfit_load_s": load_s,
        "rtfit_rays": rt_stats.rays if rt_stats else None,
        "rtfit_shadow_rays": rt_stats.shadow_rays if rt_stats else None,
        "speedup": cxx_best["render_s"] / rtfit_s,
        "repeats": repeats,
    }
    total = cxx_best["rays"] + cxx_best["shadow_rays"]
    result["cxx_mrays_per_s"] = total / cxx_best["render_s"] / 1e6
    if rt_stats:
        result["rtfit_mrays_per_s"] = (rt_stats.rays + rt_stats.shadow_rays) / rtfit_s / 1e6
    print(f"   {label}: C++ {cxx_best['render_s']:.3f}s, rtfit {rtfit_s:.3f}s, "
          f"rtfit/C++ speed-up {result['speedup']:.2f}x", flush=True)
    return result


def chart(data: dict[str, Any], path: pathlib.Path) -> None:
    """Log-log charts: render time against pixels, and against object count."""
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.4))
    rows = data["refract"]
    px = [r["width"] * r["height"] for r in rows]
    g = data["growth"]
    a.loglog(px, [r["cxx_render_s"] for r in rows], "o-",
             label=f"C++ reference ({THREADS} threads), k = {g['cxx_pixel_exponent']:.2f}")
    a.loglog(px, [r["rtfit_render_s"] for r in rows], "s-",
             label=f"rtfit course integrator, k = {g['rtfit_pixel_exponent']:.2f}")
    a.set_xticks(px, [f"{r['width']}×{r['height']}" for r in rows], fontsize=7)
    a.set_xlabel("image size")
    a.set_ylabel("render time, s (best of runs)")
    a.set_title("refract.cfg, 1 spp: time against pixels (time ∝ pixels^k)", fontsize=10)
    rows = data["sphere_field"]
    objs = [r["objects"] for r in rows]
    b.loglog(objs, [r["cxx_render_s"] for r in rows], "o-",
             label=f"C++ reference (brute force), k = {g['cxx_time_exponent']:.2f}")
    b.loglog(objs, [r["rtfit_render_s"] for r in rows], "s-",
             label="rtfit (analytic in-kernel, Embree beyond), "
                   f"k = {g['rtfit_time_exponent']:.2f}")
    ref = rows[0]["cxx_render_s"]
    b.loglog(objs, [ref * o / objs[0] for o in objs], ":", color="grey", label="linear growth")
    w, h = rows[0]["width"], rows[0]["height"]
    b.set_xlabel("objects in the scene (refract.cfg + extra spheres)")
    b.set_title(f"refract.cfg + N spheres, {w}×{h}, 1 spp (time ∝ objects^k)", fontsize=10)
    finish(fig, path, [a, b])


def target_row(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The row at :data:`TARGET_SIZE` (or the largest measured)."""
    return next((r for r in rows if (r["width"], r["height"]) == TARGET_SIZE), rows[-1])


def run(out_dir: pathlib.Path, quick: bool = False) -> dict[str, Any]:
    """Measure, write ``reference.json`` and ``reference.png`` into ``out_dir``, return the data."""
    from rtfit.cfg import load_cfg

    out_dir = pathlib.Path(out_dir)
    machine = machine_info()
    base = load_cfg(SCENE)
    repeats = 1 if quick else 5
    sizes = ((80, 60), (160, 120)) if quick else SIZES
    counts = (10, 30) if quick else SPHERE_COUNTS
    field_size = (160, 120) if quick else FIELD_SIZE
    with tempfile.TemporaryDirectory(prefix="rtfit-bench-") as tmp:
        tmpdir = pathlib.Path(tmp)
        scenes = [measure(_measure.resized(base, w, h), f"refract.cfg {w}x{h}", repeats, tmpdir)
                  for w, h in sizes]
        field = []
        sized = _measure.resized(base, *field_size)
        fw, fh = field_size
        field.append(dict(measure(sized, f"refract.cfg {fw}x{fh} (+0 spheres)", repeats, tmpdir),
                          extra_spheres=0))
        for n in counts:
            # Fewer repeats for the slowest brute-force cases.
            reps = max(1, repeats // 2) if n >= 300 else repeats
            field.append(dict(measure(sphere_field(sized, n), f"refract.cfg {fw}x{fh} +{n} "
                                      "spheres", reps, tmpdir), extra_spheres=n))
    objs = [r["objects"] for r in field]
    px = [r["width"] * r["height"] for r in scenes]
    growth = {
        "cxx_time_exponent": _measure.slope(objs, [r["cxx_render_s"] for r in field]),
        "rtfit_time_exponent": _measure.slope(objs, [r["rtfit_render_s"] for r in field]),
        "cxx_pixel_exponent": _measure.slope(px, [r["cxx_render_s"] for r in scenes]),
        "rtfit_pixel_exponent": _measure.slope(px, [r["rtfit_render_s"] for r in scenes]),
        "cxx_slowdown_at_max": field[-1]["cxx_render_s"] / field[0]["cxx_render_s"],
        "rtfit_slowdown_at_max": field[-1]["rtfit_render_s"] / field[0]["rtfit_render_s"],
        "note": "exponent k of time ∝ objects^k (or pixels^k), least squares, log-log",
    }
    at = target_row(scenes)
    data = {
        "benchmark": "reference",
        "quick": quick,
        "machine": machine,
        "cxx": {"compiler": _cxx_version(), "flags": ["-O2", "-std=c++17", "-fopenmp"],
                "omp_num_threads": THREADS},
        "rtfit": {"integrator": "course", "branching": "deterministic", "fresnel": "schlick",
                  "spp": 1,
                  "timed": "warm Renderer.render_tensor() + dr.sync_thread(), best of runs"},
        "refract": scenes,
        "sphere_field": field,
        "growth": growth,
        "targets": {
            "speedup_target": TARGET_SPEEDUP,
            "speedup_measured": at["speedup"],
            "speedup_at": at["label"],
            "speedup_met": at["speedup"] >= TARGET_SPEEDUP,
            "speedup_stretch": STRETCH_SPEEDUP,
            "speedup_stretch_met": at["speedup"] >= STRETCH_SPEEDUP,
            "sublinear_growth_met": growth["rtfit_time_exponent"] < 1.0,
        },
    }
    return record(out_dir, "reference", data, chart)


def summary(data: dict[str, Any]) -> str:
    t, g = data["targets"], data["growth"]
    rows = [[r["label"], r["objects"], r["cxx_render_s"], r["rtfit_render_s"], r["speedup"],
             r["cxx_process_s"], r.get("cxx_mrays_per_s"), r.get("rtfit_mrays_per_s")]
            for r in data["refract"] + data["sphere_field"]]
    heads = ["scene (1 spp)", "objects", "C++ render, s", "rtfit render, s", "C++ / rtfit",
             "C++ process, s", "C++ Mrays/s", "rtfit Mrays/s"]
    return section(
        "## 3. Against the course program",
        f"The C++ reference program ({data['cxx']['compiler']}, "
        f"{' '.join(data['cxx']['flags'])}, {data['cxx']['omp_num_threads']} OpenMP threads; "
        "its render loop as it reports it) against rtfit's warm render "
        f"({data['rtfit']['branching']}, {data['rtfit']['fresnel']} Fresnel).",
        table(heads, rows),
        table(["growth exponent k (time ∝ n^k)", "C++", "rtfit"],
              [["objects", g["cxx_time_exponent"], g["rtfit_time_exponent"]],
               ["pixels", g["cxx_pixel_exponent"], g["rtfit_pixel_exponent"]]]),
        f"At {t['speedup_at']}: rtfit **{fmt(t['speedup_measured'])}×** faster than the C++ "
        f"render (target ≥ {fmt(t['speedup_target'])}×: "
        f"{'met' if t['speedup_met'] else 'not met'}; stretch {fmt(t['speedup_stretch'])}×: "
        f"{'met' if t['speedup_stretch_met'] else 'not met'}).",
    )
