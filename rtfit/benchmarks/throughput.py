"""Chart 2, throughput against the limit (``rtfit bench throughput``).

On ``scenes/refract.cfg`` (7 spheres and a plane), across image sizes at 1 spp and
across sample counts at one size, three rates in million rays per second:

* ``course``: the whole course render (warm ``Renderer.render_tensor()``), all the
  rays it traces (camera, reflected, refracted and shadow rays) over its time;
* ``embree``: Embree's raw ray casts (``scene.ray_intersect_preliminary``: hit distance
  and primitive, nothing shaded) of the render's camera rays, incoherent and with
  ``coherent=True``;
* ``analytic``: the integrator's own in-kernel nearest-hit search (an unrolled test
  against the scene's analytic spheres and plane) of the same camera rays.

The camera rays (the render's first generation, the integrator's own sample
positions) are generated and evaluated first; only the intersection kernel is
timed, best of several runs. The two raw rates are the limit the whole render is
measured against: a render does more per ray (shading, shadow rays, the stack).
"""

from __future__ import annotations

import pathlib
from typing import Any

from rtfit.benchmarks import _measure, finish, machine_info, pyplot, record, section, table

SIZES = ((320, 240), (640, 480), (1024, 768), (2048, 1536))
SPPS = (1, 4, 16, 64)
SPP_SIZE = (320, 240)


def _camera_rays(renderer: Any) -> tuple[Any, Any, Any]:
    """The render's camera rays (all samples), evaluated; and the integrator's kernel."""
    import drjit as dr
    import mitsuba as mi

    K = renderer.integrator._kernel(renderer.mi_scene, 0, 0, renderer.spp)
    n = renderer.width * renderer.height * renderer.spp
    index = dr.arange(mi.UInt32, n)
    o, d = K.camera_ray(index // renderer.spp, index % renderer.spp)
    o, d = mi.Point3f(o), mi.Vector3f(d)
    dr.eval(o, d)
    dr.sync_thread()
    return K, o, d


def rates(scene: Any, size: tuple[int, int], spp: int, repeats: int = 3) -> dict[str, Any]:
    """The three rates for one image size and sample count."""
    import drjit as dr
    import mitsuba as mi

    from rtfit.rendering import Renderer

    r = Renderer(scene, size=size, spp=spp)
    course_s = _measure.warm_render_seconds(r, repeats)
    r.render()
    rays, shadows = r.stats.rays, r.stats.shadow_rays
    K, o, d = _camera_rays(r)
    n = dr.width(o)
    active = dr.full(mi.Bool, True, n)
    ray = mi.Ray3f(o, d)

    def embree(coherent: bool) -> None:
        pi = r.mi_scene.ray_intersect_preliminary(ray, coherent=coherent, active=active)
        dr.eval(pi.t, pi.prim_index, pi.shape_index)
        dr.sync_thread()

    from rtfit.integrator.intersect import search

    def analytic() -> None:
        hit = search(K, o, d, active, False).hit
        dr.eval(hit.t, hit.mid)
        dr.sync_thread()

    out = {"width": size[0], "height": size[1], "spp": spp, "camera_rays": n,
           "rays": rays, "shadow_rays": shadows, "course_seconds": course_s,
           "course_mrays_per_s": (rays + shadows) / course_s / 1e6,
           "analytic_kernel": bool(K.t.analytic)}
    for label, fn in (("embree", lambda: embree(False)),
                      ("embree_coherent", lambda: embree(True)), ("analytic", analytic)):
        fn()  # compiles
        s = _measure.best_time(fn, repeats)
        out[f"{label}_seconds"] = s
        out[f"{label}_mrays_per_s"] = n / s / 1e6
    print(f"   {size[0]}x{size[1]} {spp} spp: course {out['course_mrays_per_s']:.1f}, "
          f"Embree {out['embree_mrays_per_s']:.1f} ({out['embree_coherent_mrays_per_s']:.1f} "
          f"coherent), analytic {out['analytic_mrays_per_s']:.1f} Mrays/s", flush=True)
    return out


def run(out_dir: pathlib.Path, quick: bool = False) -> dict[str, Any]:
    from rtfit.cfg import load_cfg

    data: dict[str, Any] = {"benchmark": "throughput", "quick": quick,
                            "machine": machine_info(), "scene": "refract.cfg"}
    scene = load_cfg(_measure.SCENES / "refract.cfg")
    sizes = ((64, 48), (128, 96)) if quick else SIZES
    spps = (1, 4) if quick else SPPS
    spp_size = (64, 48) if quick else SPP_SIZE
    repeats = 2 if quick else 5
    data["by_size"] = [rates(scene, s, 1, repeats) for s in sizes]
    data["by_spp"] = [rates(scene, spp_size, spp, repeats) for spp in spps]
    return record(out_dir, "throughput", data, chart)


SERIES = (("course", "course render (all rays)", "o-"),
          ("embree", "Embree raw casts (camera rays)", "s--"),
          ("embree_coherent", "Embree, coherent=True", "s:"),
          ("analytic", "analytic in-kernel search (camera rays)", "^-"))


def chart(data: dict[str, Any], path: pathlib.Path) -> None:
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.4))
    rows = data["by_size"]
    px = [r["width"] * r["height"] for r in rows]
    for key, label, style in SERIES:
        a.loglog(px, [r[f"{key}_mrays_per_s"] for r in rows], style, label=label)
    a.set_xticks(px, [f"{r['width']}×{r['height']}" for r in rows], fontsize=7)
    a.set_xlabel("image size (1 spp)")
    a.set_ylabel("million rays per second")
    a.set_title(f"{data['scene']}: throughput by image size", fontsize=10)
    rows = data["by_spp"]
    spp = [r["spp"] for r in rows]
    for key, label, style in SERIES:
        b.semilogx(spp, [r[f"{key}_mrays_per_s"] for r in rows], style, label=label)
    b.set_yscale("log")
    b.set_xticks(spp, [str(s) for s in spp])
    b.set_xlabel(f"samples per pixel ({rows[0]['width']}×{rows[0]['height']})")
    b.set_title(f"{data['scene']}: throughput by spp", fontsize=10)
    a.grid(True, which="both", alpha=0.3)
    finish(fig, path, [b])


def summary(data: dict[str, Any]) -> str:
    def row(r: dict) -> list:
        return [f"{r['width']}×{r['height']}", r["spp"], r["course_mrays_per_s"],
                r["embree_mrays_per_s"], r["embree_coherent_mrays_per_s"],
                r["analytic_mrays_per_s"],
                r["course_mrays_per_s"] / r["embree_mrays_per_s"],
                r["analytic_mrays_per_s"] / r["embree_mrays_per_s"]]

    heads = ["image", "spp", "course render", "Embree raw", "Embree coherent",
             "analytic search", "course / Embree", "analytic / Embree"]
    return section(
        "## 2. Throughput against the limit",
        f"`{data['scene']}`, million rays per second. The course render counts all its rays "
        "(camera, secondary, shadow); Embree's raw casts and the integrator's analytic "
        "in-kernel search are timed on the render's camera rays alone (intersection only).",
        table(heads, [row(r) for r in data["by_size"] + data["by_spp"][1:]]),
    )
