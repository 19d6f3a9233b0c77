"""Chart 5, Schlick against exact Fresnel (``rtfit bench fresnel``).

* **Image error**: the course render with Schlick's approximation against the same
  render with the exact Fresnel equations (handout eq. 11), deterministic, 1 spp, on
  ``scenes/refract.cfg``, ``scenes/crosscheck.cfg`` and the photo scene of the
  calibration benchmark (a glass ball before an emissive checker): RMSE, largest pixel
  difference, share of pixels that differ by more than one 8-bit step.
* **η bias**: the photo scene rendered by Mitsuba's stock ``path`` + ``dielectric``
  (physically based, exact Fresnel; ``rtfit.benchmarks.calibration.stock_render``),
  200×150 at 1024 spp, for η = 1.33, 1.5046, 1.8; ``glass.eta`` fitted to each linear
  render with ``rtfit.fit(..., fresnel="schlick")`` and with ``fresnel="exact"``
  (exposure fixed, a pixel-integrated 16-spp model). The Schlick fit's error is the
  bias the approximation puts into η; the exact fit shows what is left without it.
"""

from __future__ import annotations

import pathlib
import time
import warnings
from typing import Any

import numpy as np

from rtfit.benchmarks import _measure, finish, fmt, machine_info, pyplot, record, section, table

ETAS = (1.33, 1.5046, 1.8)
PHOTO_SIZE = (200, 150)
STOCK_SPP = 1024
MODEL_SPP = 16


def image_error(scene: Any, size: tuple[int, int] | None) -> dict[str, Any]:
    from rtfit.rendering import Renderer

    s = Renderer(scene, size=size, fresnel="schlick").render().astype(np.float64)
    e = Renderer(scene, size=size, fresnel="exact").render().astype(np.float64)
    diff = np.abs(s - e)
    return {"width": s.shape[1], "height": s.shape[0], "rmse": _measure.rmse(s, e),
            "max_abs": float(diff.max()),
            "share_over_8bit_step": float(np.mean(diff.max(axis=2) > 1 / 255)),
            "mean_exact": float(e.mean())}


def eta_bias(eta: float, size: tuple[int, int], stock_spp: int, model_spp: int,
             seed: int) -> dict[str, Any]:
    import rtfit
    from rtfit.benchmarks import calibration

    t0 = time.perf_counter()
    target = calibration.stock_render(calibration.photo_scene(eta, size), stock_spp, seed)
    row: dict[str, Any] = {"truth": eta, "stock_seconds": time.perf_counter() - t0}
    start = calibration.photo_scene(1.5, size)  # the scene file's nominal η
    for fresnel in ("schlick", "exact"):
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = rtfit.fit(start, target, ["glass.eta"], fresnel=fresnel, spp=model_spp,
                          throw=False)
        est = float(r["glass.eta"])
        row[fresnel] = {"estimate": est, "error": est - eta,
                        "stderr": float(r.stderr["glass.eta"]), "status": str(r.status),
                        "seconds": time.perf_counter() - t0}
    print(f"   η = {eta}: Schlick fit {row['schlick']['estimate']:.5f}, exact fit "
          f"{row['exact']['estimate']:.5f}", flush=True)
    return row


def run(out_dir: pathlib.Path, quick: bool = False) -> dict[str, Any]:
    from rtfit.benchmarks import calibration
    from rtfit.cfg import load_cfg

    size = (64, 48) if quick else PHOTO_SIZE
    stock_spp = 64 if quick else STOCK_SPP
    model_spp = 4 if quick else MODEL_SPP
    data: dict[str, Any] = {"benchmark": "fresnel", "quick": quick, "machine": machine_info(),
                            "photo_size": list(size), "stock_spp": stock_spp,
                            "model_spp": model_spp}
    img_size = (80, 60) if quick else (320, 240)
    images = {name: image_error(load_cfg(_measure.SCENES / name), img_size)
              for name in ("refract.cfg", "crosscheck.cfg")}
    images["photo scene"] = image_error(calibration.photo_scene(1.5046, size), None)
    data["images"] = images
    etas = (1.5046,) if quick else ETAS
    data["eta"] = [eta_bias(eta, size, stock_spp, model_spp, 300 + i)
                   for i, eta in enumerate(etas)]
    return record(out_dir, "fresnel", data, chart)


def chart(data: dict[str, Any], path: pathlib.Path) -> None:
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.2))
    names = list(data["images"])
    x = np.arange(len(names))
    a.bar(x - 0.2, [data["images"][n]["rmse"] for n in names], 0.4, label="RMSE")
    a.bar(x + 0.2, [data["images"][n]["max_abs"] for n in names], 0.4,
          label="largest pixel difference")
    a.set_yscale("log")
    a.set_xticks(x, names)
    a.set_title("Schlick against exact Fresnel: image difference (1 spp)", fontsize=10)
    a.legend(fontsize=7)
    rows = data["eta"]
    truth = [r["truth"] for r in rows]
    for key, style in (("schlick", "o-"), ("exact", "s-")):
        b.errorbar(truth, [r[key]["error"] for r in rows],
                   yerr=[2 * r[key]["stderr"] for r in rows], fmt=style, capsize=3,
                   label=f"fit with fresnel=\"{key}\" (±2 SE)")
    b.axhline(0, color="grey", lw=1)
    b.set_xlabel("true η (stock Mitsuba path + dielectric render)")
    b.set_ylabel("fitted η − true η")
    w, h = data["photo_size"]
    b.set_title(f"η fitted to a physically based target ({w}×{h}, {data['stock_spp']} spp)",
                fontsize=10)
    finish(fig, path, [b])


def summary(data: dict[str, Any]) -> str:
    imgs = [[name, f"{v['width']}×{v['height']}", v["rmse"], v["max_abs"],
             v["share_over_8bit_step"]] for name, v in data["images"].items()]
    etas = [[str(r["truth"]), f"{r['schlick']['estimate']:.5f}", r["schlick"]["error"],
             r["schlick"]["stderr"], f"{r['exact']['estimate']:.5f}", r["exact"]["error"],
             r["exact"]["stderr"], f"{r['schlick']['status']} / {r['exact']['status']}"]
            for r in data["eta"]]
    w, h = data["photo_size"]
    def worst(key: str) -> dict:
        return max(data["eta"], key=lambda r: abs(r[key]["error"]))

    ws, we = worst("schlick"), worst("exact")
    inside = all(abs(r["schlick"]["error"]) <= 2 * r["schlick"]["stderr"] for r in data["eta"])
    return section(
        "## 5. Fresnel: Schlick against exact",
        "Image difference between the course render with Schlick's approximation and with "
        "the exact Fresnel equations (deterministic, 1 spp):",
        table(["scene", "size", "RMSE", "largest pixel difference",
               "share of pixels > 1/255"], imgs),
        f"η fitted to stock Mitsuba `path` + `dielectric` renders of the photo scene ({w}×{h}, "
        f"{data['stock_spp']} spp, linear, exposure fixed; {data['model_spp']}-spp model):",
        table(["true η", "Schlick fit", "Schlick error", "Schlick SE", "exact fit",
               "exact error", "exact SE", "status (Schlick / exact)"], etas),
        f"Largest |error| of the Schlick fits: **{fmt(abs(ws['schlick']['error']))}** (at η = "
        f"{ws['truth']}, SE {fmt(ws['schlick']['stderr'])}); of the exact fits: "
        f"{fmt(abs(we['exact']['error']))} (at η = {we['truth']}). Every Schlick fit is "
        f"{'within' if inside else 'not always within'} 2 SE of the truth.",
    )
