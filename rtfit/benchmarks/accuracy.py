"""Chart 1, error against time (``rtfit bench accuracy``).

``scenes/crosscheck.cfg`` at 256×256 (an emissive checker behind a glass and a mirror
ball: a scene that the course rules and a stock path tracer render alike), exact
Fresnel. Each renderer runs at increasing sample counts; each point is a warm render
(its kernel compiled by an earlier render) and its RMSE against a converged,
pixel-integrated reference:

* course integrator, deterministic branching, stratified 1 … 256 spp;
* course integrator, stochastic branching, 1 … 1024 spp;
* Mitsuba's stock ``path`` + ``dielectric`` (``rtfit.to_mitsuba_stock``), 1 … 4096 spp,
  in passes of at most 256 spp (independent seeds, averaged; their times summed).

Every point's time is the best of up to :data:`REPEATS` runs within
:data:`REPEAT_BUDGET` seconds, the same rule for every renderer.

The reference is the course integrator's deterministic render at
:data:`REFERENCE_SPP` stratified samples per pixel: no Monte-Carlo noise, only the
pixel integration's own error, which is estimated by the RMSE between it and the
256-spp render (an upper bound: that render's error is larger than the reference's).
The stock renderer converges to nearly the same image (it differs in details the
course rules leave out); its curve flattens where that difference dominates.

The speed ratio at equal error is read off the curves: the time at which each curve
reaches an RMSE, interpolated log-log between its two points around it.
"""

from __future__ import annotations

import pathlib
import time
from typing import Any

import numpy as np

from rtfit.benchmarks import _measure, finish, fmt, machine_info, pyplot, record, section, table

SIZE = (256, 256)
REFERENCE_SPP = 1024
DETERMINISTIC_SPP = (1, 4, 9, 16, 25, 36, 64, 256)
STOCHASTIC_SPP = (1, 4, 16, 64, 128, 256, 512, 1024)
STOCK_SPP = (1, 4, 16, 64, 256, 512, 1024, 2048, 4096)
STOCK_PASS = 256
REPEATS = 3
REPEAT_BUDGET = 20.0
#: Kernel target (RESULTS.md §9): time to RMSE ≤ 0.005, course against stock path + dielectric.
TARGET_RMSE = 0.005
TARGET_SPEEDUP = 20.0
STRETCH_SPEEDUP = 50.0
ERRORS = (0.02, 0.01, 0.005, 0.002)


def _course_curve(scene: Any, size: tuple[int, int], reference: np.ndarray, spps: tuple,
                  branching: str) -> list[dict]:
    from rtfit.rendering import Renderer

    rows = []
    for spp in spps:
        r = Renderer(scene, size=size, spp=spp, fresnel="exact", branching=branching)
        r.render(seed=1)  # compiles
        seconds = _measure.best_time(lambda r=r: r.render(seed=2), REPEATS, REPEAT_BUDGET)
        image = r.render(seed=2)
        rows.append({"spp": spp, "seconds": seconds, "rmse": _measure.rmse(image, reference),
                     "rays_per_sample": r.stats.rays / (size[0] * size[1] * spp)})
        print(f"   course {branching} {spp} spp: {seconds:.3f} s, RMSE {rows[-1]['rmse']:.5f}",
              flush=True)
    return rows


def _stock_curve(scene: Any, size: tuple[int, int], reference: np.ndarray,
                 spps: tuple) -> list[dict]:
    import drjit as dr

    from rtfit import _mitsuba
    from rtfit.translate import load, to_mitsuba_stock

    mi = _mitsuba.mitsuba()
    mi_scene = load(to_mitsuba_stock(scene, size=size, spp=1, dielectric="stock"))

    def render(spp: int, seed: int) -> np.ndarray:
        image = mi.render(mi_scene, spp=spp, seed=seed)
        dr.eval(image)
        dr.sync_thread()
        return image

    rows = []
    for spp in spps:
        per = min(spp, STOCK_PASS)
        passes = spp // per
        render(per, 0)  # compiles this pass size
        images: list[np.ndarray] = []

        def run(per: int = per, passes: int = passes, images: list = images) -> None:
            images[:] = [np.asarray(render(per, 1 + i), np.float64) for i in range(passes)]

        seconds = _measure.best_time(run, REPEATS, REPEAT_BUDGET)
        acc = sum(images)
        rows.append({"spp": spp, "seconds": seconds,
                     "rmse": _measure.rmse(acc / passes, reference), "passes": passes})
        print(f"   stock {spp} spp: {seconds:.3f} s, RMSE {rows[-1]['rmse']:.5f}", flush=True)
    return rows


def measure(quick: bool = False) -> dict[str, Any]:
    """The three curves, the reference's own error and the speed ratios at equal error."""
    from rtfit.cfg import load_cfg
    from rtfit.rendering import Renderer

    size = (48, 48) if quick else SIZE
    ref_spp = 64 if quick else REFERENCE_SPP
    det = (1, 4, 16) if quick else DETERMINISTIC_SPP
    sto = (1, 4, 16) if quick else STOCHASTIC_SPP
    stock = (1, 4, 16) if quick else STOCK_SPP
    scene = load_cfg(_measure.SCENES / "crosscheck.cfg")
    t0 = time.perf_counter()
    reference = Renderer(scene, size=size, spp=ref_spp, fresnel="exact").render(seed=99)
    ref_seconds = time.perf_counter() - t0
    reference = reference.astype(np.float64)
    curves = {"deterministic": _course_curve(scene, size, reference, det, "deterministic"),
              "stochastic": _course_curve(scene, size, reference, sto, "stochastic"),
              "stock": _stock_curve(scene, size, reference, stock)}
    # Quick renders are too small and short to reach 0.005: read them at 0.05.
    target_rmse = 0.05 if quick else TARGET_RMSE
    at_error = []
    for e in (target_rmse,) if quick else ERRORS:
        times = {k: _measure.time_at_error(v, e) for k, v in curves.items()}
        row = {"rmse": e, **{f"{k}_seconds": t for k, t in times.items()}}
        for k in ("deterministic", "stochastic"):
            row[f"stock_over_{k}"] = (times["stock"] / times[k]
                                      if times["stock"] and times[k] else None)
        at_error.append(row)
    target = next(r for r in at_error if r["rmse"] == target_rmse)
    speedup = target["stock_over_deterministic"]
    return {
        "scene": "crosscheck.cfg", "size": list(size), "fresnel": "exact",
        "reference": {"how": f"course integrator, deterministic branching, exact Fresnel, "
                             f"{ref_spp} stratified spp (no Monte-Carlo noise)",
                      "spp": ref_spp, "seconds": ref_seconds,
                      "own_error_bound": curves["deterministic"][-1]["rmse"],
                      "own_error_note": f"RMSE of the {det[-1]}-spp render against it; "
                                        "the reference's own error is below this"},
        "curves": curves, "at_error": at_error,
        "target": {"rmse": target_rmse, "speedup": speedup, "target": TARGET_SPEEDUP,
                   "stretch": STRETCH_SPEEDUP,
                   "met": speedup is not None and speedup >= TARGET_SPEEDUP,
                   "stretch_met": speedup is not None and speedup >= STRETCH_SPEEDUP,
                   "deterministic_seconds": target["deterministic_seconds"],
                   "stock_seconds": target["stock_seconds"]},
    }


def run(out_dir: pathlib.Path, quick: bool = False) -> dict[str, Any]:
    data = {"benchmark": "accuracy", "quick": quick, "machine": machine_info(),
            **measure(quick)}
    return record(out_dir, "accuracy", data, chart)


LABELS = {"deterministic": "course, deterministic (stratified)",
          "stochastic": "course, stochastic branching",
          "stock": "stock path + dielectric"}


def chart(data: dict[str, Any], path: pathlib.Path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.8))
    for key, label in LABELS.items():
        pts = data["curves"][key]
        line, = ax.loglog([p["seconds"] for p in pts], [max(p["rmse"], 1e-6) for p in pts],
                          "o-", label=label)
        for p in pts:
            ax.annotate(str(p["spp"]), (p["seconds"], max(p["rmse"], 1e-6)), fontsize=7,
                        color=line.get_color(), xytext=(3, 3), textcoords="offset points")
    t = data["target"]
    ax.axhline(t["rmse"], color="grey", ls=":", lw=1)
    if t["speedup"]:
        ax.plot([t["deterministic_seconds"], t["stock_seconds"]], [t["rmse"]] * 2, "k-", lw=2)
        ax.annotate(f"{t['speedup']:.0f}× faster at RMSE {t['rmse']}",
                    (t["deterministic_seconds"], t["rmse"]), xytext=(0, -14),
                    textcoords="offset points", fontsize=8)
    ref = data["reference"]
    w, h = data["size"]
    ax.set_xlabel("render time, s (warm)")
    ax.set_ylabel(f"RMSE against the {ref['spp']}-spp reference")
    ax.set_title(f"crosscheck.cfg {w}×{h}, exact Fresnel: error against time "
                 "(labels: spp)", fontsize=10)
    finish(fig, path, [ax])


def summary(data: dict[str, Any]) -> str:
    t, ref = data["target"], data["reference"]
    w, h = data["size"]
    rows = [[r["rmse"], r["deterministic_seconds"], r["stochastic_seconds"],
             r["stock_seconds"], r["stock_over_deterministic"], r["stock_over_stochastic"]]
            for r in data["at_error"]]
    return section(
        "## 1. Error against time",
        f"`crosscheck.cfg` at {w}×{h}, exact Fresnel, warm renders. Reference: {ref['how']}; "
        f"its own error is below {fmt(ref['own_error_bound'])} RMSE ({ref['own_error_note']}). "
        "Times at equal error are read off the curves (log-log interpolation).",
        table(["RMSE", "course deterministic, s", "course stochastic, s",
               "stock path, s", "stock / deterministic", "stock / stochastic"], rows),
        f"Time to RMSE ≤ {t['rmse']}: course {fmt(t['deterministic_seconds'])} s against stock "
        f"{fmt(t['stock_seconds'])} s, **{fmt(t['speedup'])}×** (target ≥ {fmt(t['target'])}×: "
        f"{'met' if t['met'] else 'not met'}; stretch {fmt(t['stretch'])}×: "
        f"{'met' if t['stretch_met'] else 'not met'}).",
    )
