"""Benchmark of the ``course`` integrator (``rtfit bench integrator``).

Measures, on ``scenes/refract.cfg``:

* the deterministic render at 1024×768, 1 spp, against the raw ray-cast time of
  the same number of rays in the same scene (``scene.ray_intersect`` of jittered
  camera rays plus ``scene.ray_test`` shadow rays from their hits, in batches of
  one image), best of several warm runs, side by side in one process;
* the first render in a fresh process with an empty kernel cache, beyond imports;
* the reverse-mode gradient of a scalar loss: time relative to the primal render
  and the extra peak memory of the process;
* speed against accuracy: RMSE to the deterministic 64-spp image against wall time
  for deterministic and stochastic branching at increasing spp (chart).
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

from rtfit.benchmarks import machine_info, save_figure, write_json

SCENE = pathlib.Path(__file__).resolve().parents[2] / "scenes" / "refract.cfg"


def _best(fn: Any, repeats: int) -> float:
    import drjit as dr

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        dr.sync_thread()  # kernels run asynchronously: wait for them
        times.append(time.perf_counter() - t0)
    return min(times)


def raw_raycast_seconds(renderer: Any, rays: int, shadow_rays: int, repeats: int) -> float:
    """Best time to cast ``rays`` nearest-hit and ``shadow_rays`` shadow rays in the scene."""
    import drjit as dr
    import mitsuba as mi

    from rtfit.integrator import _Camera, pixel_samples

    scene = renderer.mi_scene
    camera = _Camera(scene.sensors()[0])
    w, h = renderer.width, renderer.height
    batch = w * h
    lights = [e.position for e in scene.emitters() if hasattr(e, "position")]
    origin = mi.Point3f(*(float(v) for v in camera.eye))

    def batches(total: int) -> list[int]:
        full, rest = divmod(total, batch)
        return [batch] * full + ([rest] if rest else [])

    def prepared(seed: int, n: int) -> Any:
        x, y = pixel_samples(w, h, 4, seed)  # jittered positions: no two batches alike
        d = camera.directions(x, y, w, h)
        d = dr.gather(mi.Vector3f, d, dr.arange(mi.UInt32, n) * 4)
        dr.eval(d)
        return d

    dirs = [prepared(i, n) for i, n in enumerate(batches(rays))]
    sdirs = [prepared(100 + i, n) for i, n in enumerate(batches(shadow_rays))]
    hits = []
    for j, d in enumerate(sdirs):
        si = scene.ray_intersect(mi.Ray3f(origin, d), ray_flags=mi.RayFlags.Minimal, coherent=False)
        target = lights[j % len(lights)] if lights else mi.Point3f(0, 100, 0)
        ray = si.spawn_ray_to(target)
        dr.eval(ray, si.is_valid())
        hits.append((ray, si.is_valid()))

    def cast() -> None:
        for d in dirs:
            si = scene.ray_intersect(mi.Ray3f(origin, d), ray_flags=mi.RayFlags.Minimal,
                                     coherent=False)
            dr.eval(si.t, si.n, si.p)
        for ray, valid in hits:
            dr.eval(scene.ray_test(ray, valid))

    cast()
    return _best(cast, repeats)


_COLD = r"""
import json, sys, time
t0 = time.perf_counter()
import rtfit, mitsuba as mi, drjit as dr
from rtfit.rendering import Renderer
rtfit._mitsuba.mitsuba()
t1 = time.perf_counter()
r = Renderer(sys.argv[1], size=(640, 480))
r.render_tensor()
t2 = time.perf_counter()
print(json.dumps({"imports": t1 - t0, "first_render": t2 - t1}))
"""

_GRAD = r"""
import json, resource, sys, time
import rtfit, drjit as dr, mitsuba as mi
from rtfit.rendering import Renderer
w, h = int(sys.argv[2]), int(sys.argv[3])
r = Renderer(sys.argv[1], size=(w, h))
p = r.params
keys = ["glass.eta", "water.eta", "mirror.kr", "floor.kd", "red.kd"]
def primal():
    img = mi.render(r.mi_scene, p, spp=1); dr.eval(img)
def gradient():
    for k in keys: dr.enable_grad(p[k])
    p.update()
    img = mi.render(r.mi_scene, p, spp=1)
    loss = dr.mean(dr.square(img - 0.5), axis=None)
    dr.backward(loss)
    grads = [dr.grad(p[k]) for k in keys]
    dr.eval(*grads)
    for k in keys: dr.disable_grad(p[k])
    return grads
primal(); primal()
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
def best(fn, n):
    times = []
    for _ in range(n):
        t = time.perf_counter(); fn(); times.append(time.perf_counter() - t)
    return min(times)
tp = best(primal, 5)
gradient()
rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
tg = best(gradient, 3)
print(json.dumps({"primal": tp, "gradient": tg, "peak_rss_before_mb": rss0 / 1024,
                  "peak_rss_after_mb": rss1 / 1024, "params": keys}))
"""


def _python(code: str, *args: str, env: dict | None = None) -> dict:
    out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                         env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run(out_dir: pathlib.Path, quick: bool = False) -> dict:
    from rtfit.rendering import Renderer

    size = (256, 192) if quick else (1024, 768)
    repeats = 2 if quick else 5
    renderer = Renderer(SCENE, size=size)
    renderer.render()
    stats = renderer.stats
    render_s = _best(renderer.render_tensor, repeats)
    raw_s = raw_raycast_seconds(renderer, stats.rays, stats.shadow_rays, repeats)
    # Time the course render again right after the baseline: both under the same load.
    render_s = min(render_s, _best(renderer.render_tensor, repeats))

    with tempfile.TemporaryDirectory() as home:
        env = dict(os.environ, HOME=home)  # Dr.Jit keeps its kernel cache under $HOME
        cold = _python(_COLD, str(SCENE), env=env)
    grad = _python(_GRAD, str(SCENE), str(size[0]), str(size[1]))

    curve = speed_accuracy(SCENE, (160, 120) if quick else (320, 240), quick)
    data = {
        "machine": machine_info(),
        "scene": SCENE.name,
        "size": list(size),
        "rays": stats.rays,
        "shadow_rays": stats.shadow_rays,
        "course_seconds": render_s,
        "raw_raycast_seconds": raw_s,
        "ratio_course_to_raw": render_s / raw_s,
        "course_mrays_per_s": stats.total_rays / render_s / 1e6,
        "raw_mrays_per_s": stats.total_rays / raw_s / 1e6,
        "cold_start": cold,
        "gradient": {**grad, "ratio_gradient_to_primal": grad["gradient"] / grad["primal"],
                     "extra_peak_mb": grad["peak_rss_after_mb"] - grad["peak_rss_before_mb"]},
        "speed_accuracy": curve,
    }
    write_json(out_dir / "integrator.json", data)
    chart(data, out_dir / "integrator.png")
    return data


def speed_accuracy(scene: pathlib.Path, size: tuple[int, int], quick: bool) -> dict:
    """RMSE to a deterministic high-spp image against wall time, per branching mode."""
    from rtfit.rendering import Renderer

    ref_spp = 16 if quick else 64
    reference = Renderer(scene, size=size, spp=ref_spp).render()
    out: dict[str, list[dict]] = {}
    for mode, counts in (("deterministic", (1, 4, 16)), ("stochastic", (1, 4, 16, 64))):
        rows = []
        for spp in counts:
            if quick and spp > 16:
                continue
            r = Renderer(scene, size=size, spp=spp, branching=mode)
            r.render(seed=1)
            seconds = min(_best(lambda r=r: r.render_tensor(seed=2), 2), 1e9)
            img = r.render(seed=3)
            rows.append({"spp": spp, "seconds": seconds,
                         "rmse": float(np.sqrt(np.mean((img - reference) ** 2)))})
        out[mode] = rows
    return {"size": list(size), "reference_spp": ref_spp, "modes": out}


def chart(data: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    labels = ["course render", "raw ray casts"]
    values = [data["course_seconds"], data["raw_raycast_seconds"]]
    a.bar(labels, values, color=["tab:blue", "tab:gray"])
    a.set_ylabel("seconds (best of runs)")
    a.set_title(f"{data['scene']} {data['size'][0]}×{data['size'][1]}, "
                f"{(data['rays'] + data['shadow_rays']) / 1e6:.2f} M rays: "
                f"ratio {data['ratio_course_to_raw']:.2f}")
    for mode, rows in data["speed_accuracy"]["modes"].items():
        b.loglog([r["seconds"] for r in rows], [max(r["rmse"], 1e-6) for r in rows], "o-",
                 label=mode)
        for r in rows:
            b.annotate(f"{r['spp']} spp", (r["seconds"], max(r["rmse"], 1e-6)), fontsize=7)
    b.set_xlabel("render time [s]")
    b.set_ylabel(f"RMSE vs {data['speed_accuracy']['reference_spp']}-spp deterministic")
    b.set_title("speed against accuracy")
    b.legend()
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
