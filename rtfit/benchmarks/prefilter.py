"""Chart 13, prefiltered renders against point samples (``rtfit bench prefilter``).

* **Renders**: the photo scene of the calibration benchmark (an emissive checker seen
  directly and through a glass ball), ``scenes/refract.cfg`` and ``scenes/reflect.cfg``
  (a lit floor seen directly, in mirrors and through glass) at 100×75, 16 spp, point
  sampled and prefiltered (``prefilter=True``: checkers box-filtered over each sample's
  cell, spheres' rims shared with twin rays): each render's RMS error against the
  pixel integral (the mean of two 4096-spp point renders), the bias (the RMS error of
  the renders' mean over :data:`SEEDS` less what their noise accounts for), and the
  warm render time of each, timed side by side.
* **Continuity**: the largest pixel change of the photo scene's 16-spp render when η
  moves by 1e-4 (point samples jump where a checker border crosses one).
* **Fits**: the wrong-scene fits of the calibration benchmark (η, the ball's centre and
  radius and a free exposure, 200×150, model seeds :data:`FIT_SEEDS`) for the rows
  :data:`FIT_ROWS`, with the model point sampled and prefiltered, on stock-Mitsuba photos
  made as the calibration's (its photo and another render, :data:`PHOTO_SEEDS`) and on a
  photo made the same way from rtfit's own render (the model's physics exactly): η's
  error, its SE, status, renders and seconds.
"""

from __future__ import annotations

import pathlib
import tempfile
import time
from typing import Any

import numpy as np

from rtfit.benchmarks import _measure, finish, fmt, machine_info, pyplot, record, section, table

SIZE = (100, 75)
SPP = 16
SEEDS = tuple(range(8))
REFERENCE_SPP = 4096
SCENE_NAMES = ("photo", "refract.cfg", "reflect.cfg")
STEP = 1e-4  # of η, for the continuity row
FIT_ROWS = ("none", "radius −1 %")
FIT_SEEDS = (0, 1, 2, 3)
#: the stock photos' render seeds: the calibration table's photo, and one more (the fits of
#: one photo share its noise)
PHOTO_SEEDS = (200, 201)


def _scene(name: str, size: tuple[int, int]) -> Any:
    from rtfit.benchmarks import calibration
    from rtfit.cfg import load_cfg

    if name == "photo":
        return calibration.photo_scene(calibration.TABLE_ETA, size)
    return _measure.resized(load_cfg(_measure.SCENES / name), *size)


def render_row(name: str, size: tuple[int, int], seeds: tuple[int, ...],
               reference_spp: int) -> dict[str, Any]:
    from rtfit.rendering import Renderer

    scene = _scene(name, size)
    reference = np.mean([Renderer(scene, spp=reference_spp).render(seed=90 + i)
                         for i in range(2)], axis=0, dtype=np.float64)
    row: dict[str, Any] = {"scene": name}
    renderers = {mode: Renderer(scene, spp=SPP, prefilter=mode == "prefiltered")
                 for mode in ("point", "prefiltered")}
    for mode, r in renderers.items():
        images = np.array([r.render(seed=s) for s in seeds], dtype=np.float64)
        mean_error = float(np.mean((images.mean(axis=0) - reference) ** 2))
        noise = float(images.var(axis=0, ddof=1).mean()) / len(images)
        row[mode] = {"rms_error": float(np.sqrt(np.mean((images - reference) ** 2))),
                     "bias": float(np.sqrt(max(mean_error - noise, 0.0)))}
    # side by side, alternating, so that both see the same load
    seconds: dict[str, list[float]] = {mode: [] for mode in renderers}
    for _ in range(3):
        for mode, r in renderers.items():
            seconds[mode].append(_measure.warm_render_seconds(r, repeats=3, budget=5.0))
    for mode in renderers:
        row[mode]["seconds"] = min(seconds[mode])
    row["error_ratio"] = row["prefiltered"]["rms_error"] / row["point"]["rms_error"]
    row["time_ratio"] = row["prefiltered"]["seconds"] / row["point"]["seconds"]
    print(f"   {name}: error {fmt(row['point']['rms_error'])} → "
          f"{fmt(row['prefiltered']['rms_error'])}, time ×{fmt(row['time_ratio'])}", flush=True)
    return row


def continuity(size: tuple[int, int]) -> dict[str, Any]:
    from rtfit.benchmarks import calibration
    from rtfit.rendering import Renderer

    out: dict[str, Any] = {"step": STEP}
    for mode in ("point", "prefiltered"):
        a, b = (Renderer(calibration.photo_scene(eta, size), spp=SPP,
                         prefilter=mode == "prefiltered").render(seed=3).astype(np.float64)
                for eta in (1.5, 1.5 + STEP))
        out[mode] = float(np.abs(b - a).max())
    return out


def _fits(photo: pathlib.Path, base: Any, rows: tuple[str, ...],
          seeds: tuple[int, ...], target: str) -> list[dict[str, Any]]:
    from rtfit.benchmarks import calibration

    scenes = calibration.table_scenes(base)
    out = []
    for name in rows:
        for seed in seeds:
            for prefilter in (False, True):
                r = calibration._fit(scenes[name], photo, calibration.TABLE_PARAMS[name],
                                     "mitsuba", seed=seed, prefilter=prefilter)
                row = calibration._row(r, calibration.TABLE_ETA, row=name, seed=seed,
                                       target=target, prefilter=prefilter)
                out.append(row)
                print(f"   {target} {name} seed {seed} prefilter {prefilter}: error "
                      f"{fmt(row['error'])} ({fmt(row['error_in_se'])} SE), {r.status}",
                      flush=True)
    return out


def fit_rows(size: tuple[int, int], stock_spp: int, rows: tuple[str, ...],
             seeds: tuple[int, ...], photo_seeds: tuple[int, ...]) -> list[dict[str, Any]]:
    from rtfit.benchmarks import calibration
    from rtfit.rendering import Renderer

    truth = calibration.photo_scene(calibration.TABLE_ETA, size)
    base = calibration.photo_scene(1.5, size)  # the scene file's nominal η
    with tempfile.TemporaryDirectory() as tmp:
        fits = []
        targets = [(f"stock {seed}", seed) for seed in photo_seeds] + [("rtfit", photo_seeds[0])]
        for target, seed in targets:
            if target.startswith("stock"):
                linear = calibration.stock_render(truth, stock_spp, seed=seed)
            else:
                linear = Renderer(truth, spp=stock_spp, fresnel="exact",
                                  ray_offset="mitsuba").render(seed=seed)
            path = calibration.write_photo(pathlib.Path(tmp) / f"{target}.jpg", linear, 0.8,
                                           calibration.NOISE, 0)
            fits += _fits(path, base, rows, seeds, target)
    return fits


def _summarise(fits: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for target in dict.fromkeys(f["target"] for f in fits):
        for prefilter in (False, True):
            fs = [f for f in fits if f["target"] == target and f["prefilter"] is prefilter]
            errors = np.array([f["error"] for f in fs])
            out.append({"target": target, "prefilter": prefilter, "fits": len(fs),
                        "converged": sum(f["converged"] for f in fs),
                        "within_1e-3": int(np.sum(np.abs(errors) < 1e-3)),
                        "within_2se": sum(f["within_2se"] for f in fs),
                        "mean_error": float(errors.mean()),
                        "rms_error": float(np.sqrt(np.mean(errors ** 2))),
                        "mean_stderr": float(np.mean([f["stderr"] for f in fs])),
                        "mean_seconds": float(np.mean([f["seconds"] for f in fs])),
                        "mean_renders": float(np.mean([f["renders"] for f in fs]))})
    return out


def run(out_dir: pathlib.Path, quick: bool = False) -> dict[str, Any]:
    size = (40, 30) if quick else SIZE
    seeds = SEEDS[:3] if quick else SEEDS
    reference_spp = 256 if quick else REFERENCE_SPP
    data: dict[str, Any] = {"benchmark": "prefilter", "quick": quick, "machine": machine_info(),
                            "size": list(size), "spp": SPP, "seeds": list(seeds),
                            "reference_spp": reference_spp}
    t0 = time.perf_counter()
    data["renders"] = [render_row(name, size, seeds, reference_spp) for name in SCENE_NAMES]
    data["continuity"] = continuity(size)
    fit_size = (48, 36) if quick else (200, 150)
    fit_seeds = FIT_SEEDS[:1] if quick else FIT_SEEDS
    data["fit_size"] = list(fit_size)
    data["fit_stock_spp"] = 64 if quick else 1024
    data["photo_seeds"] = list(PHOTO_SEEDS[:1] if quick else PHOTO_SEEDS)
    data["fits"] = fit_rows(fit_size, data["fit_stock_spp"], FIT_ROWS[:1] if quick else FIT_ROWS,
                            fit_seeds, tuple(data["photo_seeds"]))
    data["fit_summary"] = _summarise(data["fits"])
    data["seconds"] = time.perf_counter() - t0
    return record(out_dir, "prefilter", data, chart)


def chart(data: dict[str, Any], path: pathlib.Path) -> None:
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.2))
    rows = data["renders"]
    x = np.arange(len(rows))
    for k, (mode, key) in enumerate((("point", "rms_error"), ("prefiltered", "rms_error"),
                                     ("prefiltered", "bias"))):
        a.bar(x + (k - 1) * 0.27, [r[mode][key] for r in rows], 0.27,
              label=f"{mode}: {'bias' if key == 'bias' else 'error per render'}")
    a.set_xticks(x, [r["scene"] for r in rows])
    a.set_ylabel("RMS against the pixel integral")
    w, h = data["size"]
    a.set_title(f"{w}×{h}, {data['spp']} spp", fontsize=10)
    a.legend(fontsize=7)
    fits = data["fits"]
    labels = list(dict.fromkeys((f["target"], f["row"]) for f in fits))
    for prefilter, style, shift in ((False, "o", -0.12), (True, "s", 0.12)):
        for i, key in enumerate(labels):
            fs = [f for f in fits if (f["target"], f["row"]) == key
                  and f["prefilter"] is prefilter]
            b.errorbar([i + shift] * len(fs), [f["error"] for f in fs],
                       yerr=[2 * f["stderr"] for f in fs], fmt=style, capsize=2,
                       color="C1" if prefilter else "C0",
                       label=("prefiltered" if prefilter else "point") if i == 0 else None)
    b.axhline(0, color="grey", lw=1)
    for y in (-1e-3, 1e-3):
        b.axhline(y, color="grey", lw=0.5, ls="--")
    b.set_xticks(range(len(labels)), [f"{t}: {r}" for t, r in labels], fontsize=7)
    b.set_ylabel("fitted η − true η (±2 SE)")
    b.set_title("joint fits from the wrong-scene table, by model seed", fontsize=10)
    b.legend(fontsize=7)
    finish(fig, path, [a, b])


def summary(data: dict[str, Any]) -> str:
    w, h = data["size"]
    renders = [[r["scene"], r["point"]["rms_error"], r["prefiltered"]["rms_error"],
                r["error_ratio"], r["point"]["bias"], r["prefiltered"]["bias"],
                r["point"]["seconds"] * 1e3, r["prefiltered"]["seconds"] * 1e3,
                r["time_ratio"]] for r in data["renders"]]
    c = data["continuity"]
    fw, fh = data["fit_size"]
    fits = [[s["target"], "prefiltered" if s["prefilter"] else "point",
             f"{s['converged']}/{s['fits']}", f"{s['within_1e-3']}/{s['fits']}",
             f"{s['within_2se']}/{s['fits']}", s["mean_error"], s["rms_error"],
             s["mean_stderr"], s["mean_renders"], s["mean_seconds"]]
            for s in data["fit_summary"]]
    return section(
        "## 13. Prefiltered renders",
        f"Renders at {w}×{h}, {data['spp']} spp, point sampled and prefiltered "
        "(`prefilter=True`: checkers box-filtered over each sample's cell, carried through "
        "mirrors and glass, spheres' rims shared with twin rays): each render's RMS error "
        "against the pixel integral (the mean of "
        f"two {data['reference_spp']}-spp point renders; its own noise counts in the bias), "
        f"the bias (the error of the mean of {len(data['seeds'])} renders less their noise), "
        "and the warm render time, timed side by side:",
        table(["scene", "error, point", "error, prefiltered", "ratio", "bias, point",
               "bias, prefiltered", "ms, point", "ms, prefiltered", "time ratio"], renders),
        f"Moving η by {c['step']:g} on the photo scene ({data['spp']} spp) changes a pixel by "
        f"at most {fmt(c['point'])} point sampled (a border crossing a sample) and "
        f"{fmt(c['prefiltered'])} prefiltered.",
        f"The wrong-scene fits of RESULTS.md §8 (η, the ball's centre and radius, a free "
        f"exposure; {fw}×{fh}; rows {', '.join(dict.fromkeys(f['row'] for f in data['fits']))}; "
        f"model seeds {', '.join(str(s) for s in dict.fromkeys(f['seed'] for f in data['fits']))}"
        ") with the model point sampled and prefiltered, on stock-Mitsuba photos made as "
        f"in RESULTS.md §8 (`stock S`: render seed S; {data['photo_seeds'][0]} is its photo) "
        "and on a photo made the same way from rtfit's own render (`rtfit`: the model's "
        "physics exactly):",
        table(["photo", "model", "converged", "η within 1e-3", "within 2 SE", "mean error",
               "RMS error", "mean SE", "renders", "seconds"], fits),
    )
