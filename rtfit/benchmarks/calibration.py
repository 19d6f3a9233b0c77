"""Calibration benchmark: do rtfit's error bars hold on photos it did not render?

The "photos" are renders by Mitsuba's stock ``path`` integrator with its stock
``dielectric`` (``rtfit.to_mitsuba_stock``), not by rtfit's integrator: a glass ball
(η = 1.33, 1.5046, 1.8) before an emissive checker, 200 × 150,
converged with 1024 spp, one render (its own Monte Carlo seed) per photo (``quick``:
64 × 48 at 64 spp, two η, two photos each, one of them also fitted with rtfit's own
ray offset, one table row on a 48 × 36 photo), then made photo-like — an
exposure gain (0.6, 0.8, 1.0), sensor noise (σ = 0.01 linear, five seeds), 8-bit sRGB
JPEG.

* **coverage** — each photo is fitted with ``glass.eta`` and a free exposure
  (``fresnel="exact"``, the scene's geometry exact); the share of fits whose truth lies
  within 2 reported standard errors (target: ≥ 80 %). The model uses stock Mitsuba's
  secondary-ray offset (``ray_offset="mitsuba"``), as the photos were made with it; the
  same fits with rtfit's own offset are recorded beside them (``coverage_relative``):
  Mitsuba's larger offset moves refracted rays and so shifts η low, an artefact of the
  photo's renderer that no real photo has (``RESULTS.md`` §8 has the numbers);
* **table** — the wrong-scene table: the scene file wrong by the sphere 1 % of its
  radius to the side, 2 % nearer the camera, or its radius 1 % too large, fitted with
  ``glass.eta``, ``sphere0.center``, ``sphere0.radius`` and a free exposure
  (``ray_offset="mitsuba"``): as it is (the fit ends with a valley search, η, distance
  and radius correlating beyond 0.95), with ``refits=REFITS`` (the mean of REFITS + 1
  fits with other sample patterns, their spread in the error bars), with the model seeds
  ``OTHER_SEEDS``, and without the valley search (``valley_patterns=0``).

Results: ``calibration.json`` (every fit: estimate, error bar and its parts, status,
renders, seconds) and ``calibration.png``; :func:`summary` is ``RESULTS.md`` §8.
"""

from __future__ import annotations

import concurrent.futures
import math
import pathlib
import tempfile
import time
from typing import Any

import numpy as np

from rtfit.benchmarks import _measure, fmt, machine_info, pyplot, record, save_figure, table

PHOTO_SCENE = _measure.SCENES / "photo.cfg"
ETAS = (1.33, 1.5046, 1.8)
TABLE_ETA = 1.5046
VARIANTS = ((0.8, 0), (0.6, 1), (1.0, 2), (0.8, 3), (0.6, 4))  # (exposure, noise seed)
NOISE = 0.01
REFITS = 3
OTHER_SEEDS = [1, 2]  # the table again with these model seeds
TABLE_ROWS = ("none", "sphere 1 % of its radius to the side",
              "sphere 2 % of its radius nearer the camera", "radius 1 % too large")


def photo_scene(eta: float = TABLE_ETA, size: tuple[int, int] = (200, 150)) -> Any:
    """The photographed scene (rtfit's description of it)."""
    import rtfit

    scene = _measure.resized(rtfit.load_cfg(PHOTO_SCENE), *size)
    return scene.with_values({"glass.eta": eta})


def stock_render(scene: Any, spp: int, seed: int) -> np.ndarray:
    """The scene rendered by Mitsuba's stock path tracer and dielectric (linear)."""
    import rtfit
    from rtfit import _mitsuba

    mi = _mitsuba.mitsuba()
    stock = mi.load_dict(rtfit.to_mitsuba_stock(scene, spp=spp))
    return np.asarray(mi.render(stock, spp=spp, seed=seed), dtype=np.float32)


def write_photo(path: pathlib.Path, linear: np.ndarray, exposure: float, noise: float,
                seed: int) -> pathlib.Path:
    """A photo-like JPEG of a linear render (gain, noise, 8-bit sRGB), on disk at once.

    ``rtfit bench`` runs a benchmark inside one output group (:func:`rtfit._atomic.outputs`),
    which holds every file back until the benchmark ends; a scratch photo has to exist
    now, so it is written from another thread (groups belong to their thread).
    """
    import rtfit
    from rtfit.fitting import make_photo_target

    image = make_photo_target(linear, exposure=exposure, noise=noise, seed=seed)
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        pool.submit(rtfit.write_image, path, image, transfer="srgb").result()
    return path


def _row(result: Any, truth: float, **extra: Any) -> dict[str, Any]:
    eta, se = result["glass.eta"], result.stderr["glass.eta"]
    return {"estimate": eta, "truth": truth, "error": eta - truth, "stderr": se,
            "stderr_noise": result.stderr_noise["glass.eta"],
            "stderr_model": result.stderr_model["glass.eta"],
            "error_in_se": (eta - truth) / se if se > 0 else None,
            "within_2se": bool(abs(eta - truth) < 2 * se), "status": result.status,
            "converged": result.converged, "exposure": result.exposure,
            "renders": result.renders, "seconds": result.seconds,
            "rms": result.rms, "estimates": dict(result.estimates),
            "stderrs": dict(result.stderr),
            "valley_moved_eta": None if result.valley is None
            else result.valley["moved"]["glass.eta"], **extra}


def _fit(scene: Any, photo: pathlib.Path, params: list[str], ray_offset: str,
         **options: Any) -> Any:
    import warnings

    import rtfit

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return rtfit.fit(scene, photo, params, exposure="free", fresnel="exact",
                         ray_offset=ray_offset, throw=False, **options)


def _coverage(fits: list[dict[str, Any]]) -> dict[str, Any]:
    inside = sum(f["within_2se"] for f in fits)
    return {"fits": fits, "within_2se": inside, "count": len(fits),
            "share": inside / len(fits), "target": 0.8}


def table_scenes(base: Any) -> dict[str, Any]:
    """The four scene files of the wrong-scene table (the photo's scene, three wrong ones)."""
    s = base.owner("sphere0")
    c, r = np.array(s.center), s.radius
    return {TABLE_ROWS[0]: base,
            TABLE_ROWS[1]: base.with_values({"sphere0.center": tuple(c + [0.01 * r, 0, 0])}),
            TABLE_ROWS[2]: base.with_values({"sphere0.center": tuple(c + [0, 0, 0.02 * r])}),
            TABLE_ROWS[3]: base.with_values({"sphere0.radius": 1.01 * r})}


def run(out_dir: pathlib.Path, quick: bool = False) -> dict[str, Any]:
    size = (64, 48) if quick else (200, 150)
    table_size = (48, 36) if quick else size  # quick: the table's joint fits take most time
    spp = 64 if quick else 1024
    etas = ETAS[1:] if quick else ETAS
    variants = VARIANTS[:2] if quick else VARIANTS
    rows = TABLE_ROWS[:1] if quick else TABLE_ROWS
    data: dict[str, Any] = {"machine": machine_info(), "size": list(size), "stock_spp": spp,
                            "noise": NOISE, "quick": quick}
    fits: list[dict[str, Any]] = []
    fits_relative: list[dict[str, Any]] = []
    table: dict[str, Any] = {}
    refitted: dict[str, Any] = {}
    searchless: dict[str, Any] = {}
    seeded: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp_dir = pathlib.Path(tmp)
        stock_seconds = 0.0
        for i, eta in enumerate(etas):
            start = photo_scene(1.5, size)  # the scene file's η: a nominal value
            for exposure, seed in variants:
                # every photo its own stock render: the renders' own Monte Carlo error
                # varies from photo to photo as a camera's would, so the fits are
                # independent trials of the error bars
                t0 = time.perf_counter()
                linear = stock_render(photo_scene(eta, size), spp, seed=100 + 10 * i + seed)
                stock_seconds += time.perf_counter() - t0
                path = write_photo(tmp_dir / f"photo_{eta}_{seed}.jpg", linear, exposure,
                                   NOISE, seed)
                for offset, out in (("mitsuba", fits), ("relative", fits_relative)):
                    if quick and offset == "relative" and fits_relative:
                        continue  # quick: one fit with rtfit's own offset shows that runs
                    r = _fit(start, path, ["glass.eta"], offset)
                    out.append(_row(r, eta, exposure_truth=exposure, noise_seed=seed))
        data["stock_seconds"] = stock_seconds
        linear = stock_render(photo_scene(TABLE_ETA, table_size), spp, seed=200)
        path = write_photo(tmp_dir / "table.jpg", linear, 0.8, NOISE, 0)
        scenes = table_scenes(photo_scene(1.5, table_size))
        joint = ["glass.eta", "sphere0.center", "sphere0.radius"]
        for name in rows:
            r = _fit(scenes[name], path, joint, "mitsuba")
            table[name] = _row(r, TABLE_ETA, correlation={
                "names": list(r.matrix_names),
                "matrix": [[None if not math.isfinite(v) else float(v) for v in row]
                           for row in r.correlation]})
            r = _fit(scenes[name], path, joint, "mitsuba", refits=1 if quick else REFITS)
            refitted[name] = _row(r, TABLE_ETA, refits=[dict(f) for f in r.refits])
            r = _fit(scenes[name], path, joint, "mitsuba", valley_patterns=0)
            searchless[name] = _row(r, TABLE_ETA)
            for seed in () if quick else OTHER_SEEDS:
                r = _fit(scenes[name], path, joint, "mitsuba", seed=seed)
                seeded.append(_row(r, TABLE_ETA, row=name, seed=seed))
    data["coverage"] = _coverage(fits) | {"ray_offset": "mitsuba"}
    data["coverage_relative"] = _coverage(fits_relative) | {"ray_offset": "relative"}
    data["table"] = {"rows": table, "size": list(table_size),
                     "params": ["glass.eta", "sphere0.center", "sphere0.radius",
                                "exposure free"],
                     "eta_within_1e-3": all(abs(t["error"]) < 1e-3 for t in table.values()),
                     "truth_within_2se": all(t["within_2se"] for t in table.values()),
                     "refits": REFITS if not quick else 1, "rows_refits": refitted,
                     "refits_eta_within_1e-3": all(abs(t["error"]) < 1e-3
                                                   for t in refitted.values()),
                     "refits_truth_within_2se": all(t["within_2se"]
                                                    for t in refitted.values()),
                     "rows_without_valley_search": searchless,
                     "other_seeds": OTHER_SEEDS if not quick else [],
                     "rows_other_seeds": seeded}
    return record(out_dir, "calibration", data, _chart)


def _chart(data: dict[str, Any], path: pathlib.Path) -> None:
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
    fits = data["coverage"]["fits"]
    z = [f["error_in_se"] if f["error_in_se"] is not None else np.nan for f in fits]
    labels = [f"η {f['truth']:g}\ng {f['exposure_truth']:g} s{f['noise_seed']}" for f in fits]
    a.bar(range(len(z)), z, color=["C0" if abs(v) < 2 else "C3" for v in z])
    a.axhline(2, color="k", lw=0.8, ls="--")
    a.axhline(-2, color="k", lw=0.8, ls="--")
    a.set_xticks(range(len(z)), labels, fontsize=6)
    a.set_ylabel("(estimate − truth) / reported SE")
    cov = data["coverage"]
    a.set_title(f"η + exposure on stock-Mitsuba photos: {cov['within_2se']}/{cov['count']} "
                f"within 2 SE")
    rows = data["table"]["rows"]
    names = list(rows)
    errs = [rows[n]["error"] for n in names]
    ses = [2 * rows[n]["stderr"] for n in names]
    b.errorbar(range(len(names)), errs, yerr=ses, fmt="o", capsize=4, label="one fit")
    plain = data["table"].get("rows_without_valley_search")
    if plain:
        b.errorbar([i - 0.15 for i in range(len(names))], [plain[n]["error"] for n in names],
                   yerr=[2 * plain[n]["stderr"] for n in names], fmt="x", capsize=4,
                   color="0.5", label="one fit, no valley search")
    more = data["table"].get("rows_refits")
    if more:
        b.errorbar([i + 0.15 for i in range(len(names))], [more[n]["error"] for n in names],
                   yerr=[2 * more[n]["stderr"] for n in names], fmt="s", capsize=4,
                   label=f"mean of {data['table']['refits'] + 1} fits (refits)")
        b.legend(fontsize=7)
    b.axhline(0, color="k", lw=0.8)
    b.set_xticks(range(len(names)), [n.replace(" of its", "\nof its") for n in names],
                 fontsize=7)
    b.set_ylabel("η − truth (bars: ±2 SE)")
    b.set_title("wrong-scene table with η, sphere0.center, sphere0.radius, exposure fitted")
    fig.suptitle(f"Calibration on {data['size'][0]}×{data['size'][1]} stock-Mitsuba photos "
                 f"({data['stock_spp']} spp, JPEG)")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def _by_eta(cov: dict[str, Any]) -> list[list[Any]]:
    by_eta: dict[float, list[dict[str, Any]]] = {}
    for f in cov["fits"]:
        by_eta.setdefault(f["truth"], []).append(f)
    offset = cov.get("ray_offset", "relative")
    return [[offset, f"{truth:g}", f"{sum(f['within_2se'] for f in fits)}/{len(fits)}",
             float(np.mean([f["error"] for f in fits])),
             float(np.sqrt(np.mean([f["error"] ** 2 for f in fits]))),
             float(np.mean([f["stderr"] for f in fits])),
             max(abs(f["error_in_se"] or math.inf) for f in fits),
             sum(f["status"] == "converged" for f in fits)]
            for truth, fits in by_eta.items()]


def summary(data: dict[str, Any]) -> str:
    """``RESULTS.md`` §8: coverage of the error bars and the wrong-scene table."""
    cov, tab = data["coverage"], data["table"]
    eta_rows = _by_eta(cov)
    other = data.get("coverage_relative")
    if other:
        eta_rows += _by_eta(other)
    def line(name: str, how: str, r: dict[str, Any]) -> list[Any]:
        return [name, how, f"{r['estimate']:.5f}", r["error"], r["stderr"], r["error_in_se"],
                r["valley_moved_eta"], r["status"], r["seconds"]]

    table_rows = [line(name, "one fit", r) for name, r in tab["rows"].items()]
    table_rows += [line(name, f"refits={tab['refits']}", r)
                   for name, r in tab.get("rows_refits", {}).items()]
    table_rows += [line(r["row"], f"seed {r['seed']}", r)
                   for r in tab.get("rows_other_seeds", [])]
    table_rows += [line(name, "no valley search", r)
                   for name, r in tab.get("rows_without_valley_search", {}).items()]
    seeded = list(tab["rows"].values()) + list(tab.get("rows_other_seeds", []))
    seeds_text = ""
    if tab.get("rows_other_seeds"):
        seeds_text = (f" Over the model seeds 0, {', '.join(map(str, tab['other_seeds']))} "
                      f"({len(seeded)} fits): η within 1e-3 in "
                      f"{sum(abs(r['error']) < 1e-3 for r in seeded)}, the truth within 2 SE "
                      f"in {sum(r['within_2se'] for r in seeded)}.")
    plain = tab.get("rows_without_valley_search")
    if plain:
        seeds_text += (f" Without the valley search (`valley_patterns=0`): η within 1e-3 in "
                       f"{sum(abs(r['error']) < 1e-3 for r in plain.values())} of "
                       f"{len(plain)} rows, the truth within 2 SE in "
                       f"{sum(r['within_2se'] for r in plain.values())}.")
    w, h = data["size"]
    tw, th = tab.get("size", data["size"])
    table_photo = f", a {tw}×{th} photo" if [tw, th] != [w, h] else ""
    return "\n".join([
        "## 8. Calibration of the error bars",
        "",
        f"Stock-Mitsuba photos ({w}×{h}, `path` + `dielectric` at {data['stock_spp']} spp, one "
        f"render per photo, exposure gain, σ = {data['noise']} noise, 8-bit sRGB JPEG) fitted "
        "with `glass.eta` and a free exposure, exact Fresnel, the geometry exact. Coverage: "
        f"**{cov['within_2se']}/{cov['count']} = {fmt(100 * cov['share'])} %** within 2 "
        f"reported SE (target ≥ {fmt(100 * cov['target'])} %: "
        f"{'met' if cov['share'] >= cov['target'] else 'not met'}), the model using "
        f"Mitsuba's secondary-ray offset (`ray_offset={cov.get('ray_offset', 'relative')}`) "
        "as the photos' renderer does."
        + (f" With rtfit's own offset: {other['within_2se']}/{other['count']} = "
           f"{fmt(100 * other['share'])} % — Mitsuba's offset (≈ 2·10⁻⁴ here, ~10× rtfit's) "
           "moves refracted rays and biases every such fit low; a real photo has no "
           "offset." if other else ""),
        "",
        table(["model's ray offset", "η", "within 2 SE", "mean error", "RMS error",
               "mean SE", "largest error / SE", "converged"], eta_rows),
        "",
        f"The wrong-scene table (η = {TABLE_ETA}{table_photo}): the scene file wrong as "
        f"named, fitted "
        f"with {', '.join(tab['params'])}. η within 1e-3 in every row: "
        f"{fmt(tab['eta_within_1e-3'])}; the truth within 2 SE in every row: "
        f"{fmt(tab['truth_within_2se'])}."
        + (f" With `refits={tab['refits']}` (the mean of {tab['refits'] + 1} fits with "
           f"other sample patterns, their spread in the error bars): η within 1e-3 "
           f"{fmt(tab['refits_eta_within_1e-3'])}, the truth within 2 SE "
           f"{fmt(tab['refits_truth_within_2se'])}." if "rows_refits" in tab else "")
        + seeds_text,
        "",
        table(["scene file", "fit", "fitted η", "error", "reported SE", "error / SE",
               "valley search moved η", "status", "seconds"], table_rows),
    ])
