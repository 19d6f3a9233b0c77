"""Calibration benchmark: do rtfit's error bars hold on photos it did not render?

The "photos" are renders by Mitsuba's stock ``path`` integrator with its stock
``dielectric`` (``rtfit.to_mitsuba_stock``), not by rtfit's integrator: a glass ball
(η = 1.33, 1.5046, 1.8) before an emissive checker, 200 × 150,
converged with 1024 spp, one render (its own Monte Carlo seed) per photo (``quick``:
64 × 48 at 64 spp, two η, two photos each, one of them also fitted with rtfit's own
ray offset, one table row on a 48 × 36 photo, one physically based photo at 64 × 48),
then made photo-like — an exposure gain (0.6, 0.8, 1.0), sensor noise (σ = 0.01 linear,
five seeds), 8-bit sRGB JPEG.

* **coverage** — each photo is fitted with ``glass.eta`` and a free exposure
  (``fresnel="exact"``, the scene's geometry exact); the share of fits whose truth lies
  within 2 reported standard errors (target: ≥ 80 %). The model uses stock Mitsuba's
  secondary-ray offset (``ray_offset="mitsuba"``), as the photos were made with it; the
  same fits with rtfit's own offset are recorded beside them (``coverage_relative``):
  Mitsuba's larger offset moves refracted rays and so shifts η low, an artefact of the
  photo's renderer that no real photo has. Each photo's fits use its own model seed (its
  index), so that the model's sampling error, a part of every error bar, differs between
  trials as the photos' noise does (one seed for all would give every fit the same error);
* **table** — the wrong-scene table: the scene file wrong as each row of
  :data:`TABLE_ROWS` says (the sphere 1 % of its radius off along x, y or z, its radius
  ±1 %, the camera's eye 1 % of its distance to the look-at point to the side, fovy
  +0.3°), fitted with ``glass.eta``, a free exposure and the parameters of what is off
  (:data:`TABLE_PARAMS`), ``ray_offset="mitsuba"``, with the model seeds
  :data:`SEEDS` (the fit ends with a valley search where η and the geometry correlate
  beyond 0.95), with seed 0 without the valley search (``valley_patterns=0``), and with
  the AD Jacobian (``jacobian="ad"``) and each seed.
  Target: converged, η within 1e-3 of the truth and within 2 reported SE, every row
  and seed;
* **photos** — physically based photos (:mod:`rtfit.benchmarks._photos`: global
  illumination, a small area light, a thin lens, a tone curve, JPEG) of two layouts,
  η = :data:`PHOTO_ETAS`, fitted from a rough scene file (the ball's centre and radius
  ~1 % off; ``glass.eta``, ``sphere0.center``, ``sphere0.radius``, exposure free) and
  from the exact file (``glass.eta``, exposure free), each photo's fits with its own model
  seed (its index). Target for the rough fits:
  converged, η within 2e-3 and within 3 reported SE; for every fit: none converged yet
  more than 3 SE off. The first floor photo's rough fit is also timed as a whole
  ``rtfit fit`` process (the CLI in a subprocess, from the rough file written out):
  target converged within :data:`PROCESS_TARGET` seconds.

Results: ``calibration.json`` (every fit: estimate, error bar and its parts, status,
renders, seconds; each photo fit also its message and its residual's smooth share and
RMS over the expected noise) and ``calibration.png``; :func:`summary` is ``RESULTS.md`` §8.
"""

from __future__ import annotations

import math
import os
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
SEEDS = (0, 1, 2)  # the model seeds of the wrong-scene table
SPHERE = ["glass.eta", "sphere0.center", "sphere0.radius"]
TABLE_ROWS = ("none", "sphere +1 % of its radius along x", "sphere +1 % of its radius along y",
              "sphere 1 % of its radius nearer the camera (z)", "radius +1 %", "radius −1 %",
              "eye 1 % of its distance to the look-at point to the side", "fovy +0.3°")
#: What each row fits besides the exposure.
TABLE_PARAMS = dict.fromkeys(TABLE_ROWS[:6], SPHERE) | {
    TABLE_ROWS[6]: ["glass.eta", "camera.eye"], TABLE_ROWS[7]: ["glass.eta", "camera.fovy"]}
PHOTO_ETAS = tuple(float(e) for e in np.round(np.linspace(1.33, 1.75, 8), 4))
PHOTO_EXPOSURES = (2.0, 2.4)  # the photos' gain, alternating (the stock renders are dim)
PHOTO_SPP = 128
#: Seconds a whole ``rtfit fit`` process of a photo from its rough file should take.
PROCESS_TARGET = 10.0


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
    """A photo-like JPEG of a linear render (gain, noise, 8-bit sRGB), on disk at once
    (:func:`rtfit.benchmarks._photos.write`)."""
    from rtfit.benchmarks import _photos
    from rtfit.fitting import make_photo_target

    return _photos.write(path, make_photo_target(linear, exposure=exposure, noise=noise,
                                                 seed=seed))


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
    """The scene files of the wrong-scene table: the photo's scene, then each one wrong."""
    s, cam = base.owner("sphere0"), base.camera
    c, r = np.array(s.center), s.radius
    eye, lookat = np.array(cam.eye), np.array(cam.lookat)
    view = (lookat - eye) / np.linalg.norm(lookat - eye)
    side = np.cross(view, np.array(cam.up))
    side /= np.linalg.norm(side)
    shift = 0.01 * float(np.linalg.norm(lookat - eye)) * side
    return {TABLE_ROWS[0]: base,
            TABLE_ROWS[1]: base.with_values({"sphere0.center": tuple(c + [0.01 * r, 0, 0])}),
            TABLE_ROWS[2]: base.with_values({"sphere0.center": tuple(c + [0, 0.01 * r, 0])}),
            TABLE_ROWS[3]: base.with_values({"sphere0.center": tuple(c + [0, 0, 0.01 * r])}),
            TABLE_ROWS[4]: base.with_values({"sphere0.radius": 1.01 * r}),
            TABLE_ROWS[5]: base.with_values({"sphere0.radius": 0.99 * r}),
            TABLE_ROWS[6]: base.with_values({"camera.eye": tuple(eye + shift)}),
            TABLE_ROWS[7]: base.with_values({"camera.fovy": cam.fovy + 0.3})}


def _correlation(result: Any) -> dict[str, Any]:
    return {"names": list(result.matrix_names),
            "matrix": [[None if not math.isfinite(v) else float(v) for v in row]
                       for row in result.correlation]}


def _meets(fits: list[dict[str, Any]], eta_bound: float, se_bound: float) -> bool:
    return all(f["converged"] and abs(f["error"]) < eta_bound
               and abs(f["error"]) < se_bound * f["stderr"] for f in fits)


def _table(path: pathlib.Path, base: Any, rows: tuple[str, ...],
           seeds: tuple[int, ...]) -> dict[str, Any]:
    scenes = table_scenes(base)
    fits: list[dict[str, Any]] = []
    searchless: dict[str, Any] = {}
    with_ad: list[dict[str, Any]] = []
    for name in rows:
        for seed in seeds:
            r = _fit(scenes[name], path, TABLE_PARAMS[name], "mitsuba", seed=seed)
            fits.append(_row(r, TABLE_ETA, row=name, seed=seed, correlation=_correlation(r)))
            r = _fit(scenes[name], path, TABLE_PARAMS[name], "mitsuba", seed=seed,
                     jacobian="ad")
            with_ad.append(_row(r, TABLE_ETA, row=name, seed=seed))
        r = _fit(scenes[name], path, TABLE_PARAMS[name], "mitsuba", valley_patterns=0)
        searchless[name] = _row(r, TABLE_ETA)
    by_row = {name: [f for f in fits if f["row"] == name] for name in rows}
    verdicts = {name: {"converged": all(f["converged"] for f in fs),
                       "eta_within_1e-3": all(abs(f["error"]) < 1e-3 for f in fs),
                       "truth_within_2se": all(f["within_2se"] for f in fs),
                       "met": _meets(fs, 1e-3, 2)} for name, fs in by_row.items()}
    return {"fits": fits, "verdicts": verdicts, "seeds": list(seeds),
            "params": {name: TABLE_PARAMS[name] + ["exposure free"] for name in rows},
            "converged": all(f["converged"] for f in fits),
            "eta_within_1e-3": all(abs(f["error"]) < 1e-3 for f in fits),
            "truth_within_2se": all(f["within_2se"] for f in fits),
            "met": _meets(fits, 1e-3, 2),
            "rows_without_valley_search": searchless, "rows_with_ad": with_ad}


def _photo_row(result: Any, truth: float, **extra: Any) -> dict[str, Any]:
    """A photo fit's row: :func:`_row`, the targets met, and why the fit ended (its message;
    the residual's smooth share and its RMS over the expected noise, the numbers behind a
    ``mismatch``)."""
    row = _row(result, truth, **extra)
    d = result.diagnostics
    return row | {"within_3se": bool(abs(row["error"]) < 3 * row["stderr"]),
                  "within_2e-3": bool(abs(row["error"]) < 2e-3), "message": result.message,
                  "smooth_share": None if d is None else d.smooth_share,
                  "noise_ratio": None if d is None else d.ratio}


def _process_fit(tmp_dir: pathlib.Path, rough: Any, photo: pathlib.Path) -> dict[str, Any]:
    """The rough fit of ``photo`` as a whole ``rtfit fit`` process: its wall time, renders,
    status and η, against :data:`PROCESS_TARGET`."""
    import rtfit
    from rtfit.benchmarks.fitting import _cli

    cfg = tmp_dir / "rough.cfg"
    cfg.write_text(rtfit.dump_cfg(rough))
    wall, data = _cli([str(cfg), "--target", str(photo), "--fresnel", "exact", "--exposure",
                       "free", "--ray-offset", "mitsuba",
                       *(a for p in SPHERE for a in ("--param", p))], tmp_dir)
    return {"seconds": wall, "renders": data["renders"], "status": data["status"],
            "timing": data["timing"], "estimate": data["params"]["glass.eta"]["value"],
            "params": SPHERE + ["exposure free"], "target_seconds": PROCESS_TARGET,
            "load_average": list(os.getloadavg()), "cpus": os.cpu_count(),
            "met": bool(data["status"] == "converged" and wall <= PROCESS_TARGET)}


def _photos_part(tmp_dir: pathlib.Path, quick: bool) -> dict[str, Any]:
    """Physically based photos, fitted from a rough and from the exact scene file."""
    from rtfit.benchmarks import _photos

    size = (64, 48) if quick else (320, 240)
    spp = 16 if quick else PHOTO_SPP
    etas = PHOTO_ETAS[3:4] if quick else PHOTO_ETAS
    layouts = list(_photos.LAYOUTS)
    photos: list[dict[str, Any]] = []
    for i, eta in enumerate(etas):
        layout, exposure = layouts[i % 2], PHOTO_EXPOSURES[(i // 2) % 2]
        truth = _photos.scene(layout, eta, size)
        t0 = time.perf_counter()
        linear = _photos.render(truth, spp, seed=300 + i)
        seconds = time.perf_counter() - t0
        path = _photos.write(tmp_dir / f"pbr_{i}.jpg",
                             _photos.camera_image(linear, exposure, NOISE, seed=i))
        common = {"layout": layout, "exposure_truth": exposure, "photo": i, "model_seed": i}
        rough = _photos.rough(truth, i)
        r = _fit(rough, path, SPHERE, "mitsuba", seed=i)
        photo = {"layout": layout, "eta": eta, "render_seconds": seconds,
                 "rough_file": {"center": list(rough.owner("sphere0").center),
                               "radius": rough.owner("sphere0").radius},
                 "rough": _photo_row(r, eta, **common, correlation=_correlation(r))}
        r = _fit(truth.with_values({"glass.eta": 1.5}), path, ["glass.eta"], "mitsuba", seed=i)
        photo["exact"] = _photo_row(r, eta, **common)
        photos.append(photo)
        if i == 0:
            process = _process_fit(tmp_dir, rough, path) | {"layout": layout, "photo": i}
    rough_fits = [p["rough"] for p in photos]
    every = rough_fits + [p["exact"] for p in photos]
    return {"photos": photos, "size": list(size), "spp": spp, "noise": NOISE,
            "light_radius": _photos.LIGHT_RADIUS, "aperture": _photos.APERTURE,
            "tone_shoulder": _photos.SHOULDER, "layouts": dict(_photos.LAYOUTS),
            "rough_met": _meets(rough_fits, 2e-3, 3),
            "exact_met": _meets([p["exact"] for p in photos], 2e-3, 3),
            "coverage": _coverage(every), "process": process}


def run(out_dir: pathlib.Path, quick: bool = False) -> dict[str, Any]:
    size = (64, 48) if quick else (200, 150)
    table_size = (48, 36) if quick else size  # quick: the table's joint fits take most time
    spp = 64 if quick else 1024
    etas = ETAS[1:] if quick else ETAS
    variants = VARIANTS[:2] if quick else VARIANTS
    rows = TABLE_ROWS[:1] if quick else TABLE_ROWS
    seeds = SEEDS[:1] if quick else SEEDS
    data: dict[str, Any] = {"machine": machine_info(), "size": list(size), "stock_spp": spp,
                            "noise": NOISE, "quick": quick}
    fits: list[dict[str, Any]] = []
    fits_relative: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tmp_dir = pathlib.Path(tmp)
        stock_seconds = 0.0
        for i, eta in enumerate(etas):
            start = photo_scene(1.5, size)  # the scene file's η: a nominal value
            for k, (exposure, seed) in enumerate(variants):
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
                    model_seed = i * len(variants) + k
                    r = _fit(start, path, ["glass.eta"], offset, seed=model_seed)
                    out.append(_row(r, eta, exposure_truth=exposure, noise_seed=seed,
                                    model_seed=model_seed))
        data["stock_seconds"] = stock_seconds
        data["coverage_seconds"] = time.perf_counter() - t_start
        t0 = time.perf_counter()
        linear = stock_render(photo_scene(TABLE_ETA, table_size), spp, seed=200)
        path = write_photo(tmp_dir / "table.jpg", linear, 0.8, NOISE, 0)
        data["table"] = _table(path, photo_scene(1.5, table_size), rows, seeds) | {
            "size": list(table_size), "seconds": time.perf_counter() - t0}
        t0 = time.perf_counter()
        data["photos"] = _photos_part(tmp_dir, quick) | {"seconds": time.perf_counter() - t0}
    data["coverage"] = _coverage(fits) | {"ray_offset": "mitsuba"}
    data["coverage_relative"] = _coverage(fits_relative) | {"ray_offset": "relative"}
    data["seconds"] = time.perf_counter() - t_start
    return record(out_dir, "calibration", data, _chart)


def _chart(data: dict[str, Any], path: pathlib.Path) -> None:
    plt = pyplot()
    fig, (a, b, c) = plt.subplots(1, 3, figsize=(17, 4.8))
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
                f"within 2 SE", fontsize=9)
    tab = data["table"]
    names = [n for n in TABLE_ROWS if n in tab["verdicts"]]  # the JSON sorts its keys
    for k, seed in enumerate(tab["seeds"]):
        fs = [f for f in tab["fits"] if f["seed"] == seed]
        b.errorbar([names.index(f["row"]) + 0.15 * (k - 1) for f in fs],
                   [f["error"] for f in fs], yerr=[2 * f["stderr"] for f in fs], fmt="o",
                   capsize=3, label=f"seed {seed}")
    plain = tab["rows_without_valley_search"]
    b.errorbar([i + 0.3 for i in range(len(names))], [plain[n]["error"] for n in names],
               yerr=[2 * plain[n]["stderr"] for n in names], fmt="x", capsize=3,
               color="0.5", label="seed 0, no valley search")
    if ad := [f for f in tab.get("rows_with_ad", []) if f["seed"] == tab["seeds"][0]]:
        b.errorbar([names.index(f["row"]) + 0.4 for f in ad], [f["error"] for f in ad],
                   yerr=[2 * f["stderr"] for f in ad], fmt="s", capsize=3, color="C3",
                   label=f"seed {tab['seeds'][0]}, AD Jacobian")
    b.axhspan(-1e-3, 1e-3, color="C2", alpha=0.12, lw=0)
    b.axhline(0, color="k", lw=0.8)
    b.legend(fontsize=7)
    b.set_xticks(range(len(names)), [n.replace(" of its", "\nof its") for n in names],
                 fontsize=6, rotation=30, ha="right")
    b.set_ylabel("η − truth (bars: ±2 SE; band: ±1e-3)")
    b.set_title("wrong-scene table: η, exposure and what is off fitted", fontsize=9)
    ph = data["photos"]["photos"]
    for k, kind in enumerate(("rough", "exact")):
        c.errorbar([i + 0.15 * k for i in range(len(ph))], [p[kind]["error"] for p in ph],
                   yerr=[3 * p[kind]["stderr"] for p in ph], fmt="os"[k], capsize=3,
                   label=f"{kind} scene file")
    c.axhspan(-2e-3, 2e-3, color="C2", alpha=0.12, lw=0)
    c.axhline(0, color="k", lw=0.8)
    limit = 0.008  # a failed fit far off would hide the others: it is written at the edge
    c.set_ylim(-limit, limit)
    for i, p in enumerate(ph):
        for k, kind in enumerate(("rough", "exact")):
            if abs(p[kind]["error"]) > limit:
                c.annotate(f"{p[kind]['error']:+.3g}\n({p[kind]['status']})",
                           (i + 0.15 * k, math.copysign(0.9 * limit, p[kind]["error"])),
                           fontsize=6, ha="center", va="center", color="C3")
    c.legend(fontsize=7)
    c.set_xticks(range(len(ph)), [f"{p['layout']}\nη {p['eta']:g}" for p in ph], fontsize=6)
    c.set_ylabel("η − truth (bars: ±3 SE; band: ±2e-3)")
    w, h = data["photos"]["size"]
    c.set_title(f"physically based {w}×{h} photos (GI, area light, thin lens, tone curve)",
                fontsize=9)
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


def _row_order(item: tuple[str, Any]) -> int:
    return TABLE_ROWS.index(item[0]) if item[0] in TABLE_ROWS else len(TABLE_ROWS)


def _yes(value: bool) -> str:
    return "yes" if value else "no"


def summary(data: dict[str, Any]) -> str:
    """``RESULTS.md`` §8: coverage of the error bars, the wrong-scene table, the
    physically based photos."""
    cov, tab, ph = data["coverage"], data["table"], data["photos"]
    eta_rows = _by_eta(cov)
    other = data.get("coverage_relative")
    if other:
        eta_rows += _by_eta(other)

    def line(name: str, how: str, r: dict[str, Any]) -> list[Any]:
        return [name, how, f"{r['estimate']:.5f}", r["error"], r["stderr"], r["error_in_se"],
                r["valley_moved_eta"], r["status"], r["renders"], r["seconds"]]

    verdict_rows = [[name, ", ".join(tab["params"][name]), _yes(v["converged"]),
                     _yes(v["eta_within_1e-3"]), _yes(v["truth_within_2se"]), _yes(v["met"])]
                    for name, v in sorted(tab["verdicts"].items(), key=_row_order)]
    fit_rows = [line(f["row"], f"seed {f['seed']}", f) for f in tab["fits"]]
    fit_rows += [line(name, "seed 0, no valley search", r) for name, r in
                 sorted(tab["rows_without_valley_search"].items(), key=_row_order)]
    plain = tab["rows_without_valley_search"]
    ad = tab.get("rows_with_ad", [])  # a record made before the AD rows has none
    fit_rows += [line(f["row"], f"seed {f['seed']}, AD Jacobian", f) for f in ad]
    ad_text = "" if not ad else (
        f" With the AD Jacobian (`jacobian=\"ad\"`, the same seeds): converged in "
        f"{sum(f['converged'] for f in ad)} of {len(ad)} fits, η within 1e-3 in "
        f"{sum(abs(f['error']) < 1e-3 for f in ad)}, the truth within 2 SE in "
        f"{sum(f['within_2se'] for f in ad)} and within 3 SE in "
        f"{sum(abs(f['error']) < 3 * f['stderr'] for f in ad)}; target met: "
        f"{_yes(_meets(ad, 1e-3, 2))}.")
    photo_rows = [[p["layout"], f"{p['eta']:g}", kind, f"{p[kind]['estimate']:.5f}",
                   abs(p[kind]["error"]), p[kind]["stderr"], p[kind]["error_in_se"],
                   # a record made before the smooth share was kept shows —
                   p[kind]["status"], p[kind].get("smooth_share"), p[kind]["seconds"],
                   p[kind]["renders"]]
                  for p in ph["photos"] for kind in ("rough", "exact")]
    rough = [p["rough"] for p in ph["photos"]]
    wrong = [f["converged"] and not f["within_3se"]
             for f in rough + [p["exact"] for p in ph["photos"]]]
    pc = ph["coverage"]
    pr = ph.get("process")  # a record made before the process was timed has none
    process = "" if pr is None else (
        f" The {pr['layout']} photo {pr['photo']}'s rough fit as a whole `rtfit fit` process "
        f"(the CLI in a subprocess, imports included): {fmt(pr['seconds'])} s, "
        f"{pr['renders']} renders, {pr['status']}, the machine's load average "
        f"{fmt(pr['load_average'][0])} on {pr['cpus']} CPUs; target converged within "
        f"{fmt(pr['target_seconds'])} s: **{'met' if pr['met'] else 'not met'}**.")
    w, h = data["size"]
    tw, th = tab["size"]
    pw, phh = ph["size"]
    table_photo = f", a {tw}×{th} photo" if [tw, th] != [w, h] else ""
    n_fits = len(tab["fits"])
    return "\n".join([
        "## 8. Calibration of the error bars",
        "",
        f"Stock-Mitsuba photos ({w}×{h}, `path` + `dielectric` at {data['stock_spp']} spp, one "
        f"render per photo, exposure gain, σ = {data['noise']} noise, 8-bit sRGB JPEG) fitted "
        "with `glass.eta` and a free exposure, exact Fresnel, the geometry exact"
        + (", each photo with its own model seed" if "model_seed" in cov["fits"][0] else "")
        + ". Coverage: "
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
        f"named, fitted with η, a free exposure and the parameters of what is off, model "
        f"seeds {', '.join(map(str, tab['seeds']))} ({n_fits} fits). Target: converged, η "
        f"within 1e-3 and the truth within 2 reported SE in every row and seed: "
        f"**{'met' if tab['met'] else 'not met'}** (converged {_yes(tab['converged'])}, "
        f"within 1e-3 in {sum(abs(f['error']) < 1e-3 for f in tab['fits'])} of {n_fits}, "
        f"within 2 SE in {sum(f['within_2se'] for f in tab['fits'])} of {n_fits}). "
        f"Without the valley search (`valley_patterns=0`, seed 0): η within 1e-3 in "
        f"{sum(abs(r['error']) < 1e-3 for r in plain.values())} of {len(plain)} rows, the "
        f"truth within 2 SE in {sum(r['within_2se'] for r in plain.values())}." + ad_text,
        "",
        table(["scene file", "fitted", "converged", "η within 1e-3", "within 2 SE",
               "met (every seed)"], verdict_rows),
        "",
        table(["scene file", "fit", "fitted η", "error", "reported SE", "error / SE",
               "valley search moved η", "status", "renders", "seconds"], fit_rows),
        "",
        f"Physically based photos ({len(ph['photos'])}, {pw}×{phh}, two layouts: a ball over "
        f"a checker floor, a smaller ball on a checkered table before a wall): stock Mitsuba "
        f"`path` (global illumination), the point light a sphere light of radius "
        f"{ph['light_radius']:g} and the same power, a `thinlens` camera (aperture radius "
        f"{ph['aperture']:g}) focused at the ball, stock `dielectric`, {ph['spp']} spp, then "
        f"gain, σ = {ph['noise']} noise, the tone curve y = (1 + 1/K)·x/(1 + x/K) with "
        f"K = {ph['tone_shoulder']:g}, 8-bit sRGB JPEG. rtfit's model is the course's (local "
        "illumination, a pinhole), `ray_offset=mitsuba`, exact Fresnel"
        + (", each photo's fits with its own model seed" if "model_seed" in rough[0] else "")
        + ". From the rough file "
        "(the ball's centre 1 % of its radius off, its radius ±1 %; η, the centre, the "
        "radius and the exposure fitted), target converged, |Δη| < 2e-3 and within 3 SE: "
        f"**{'met' if ph['rough_met'] else 'not met'}** ("
        f"{sum(f['converged'] for f in rough)} converged, "
        f"{sum(f['within_2e-3'] for f in rough)} within 2e-3, "
        f"{sum(f['within_3se'] for f in rough)} within 3 SE, of {len(rough)}); from the "
        f"exact file (η and the exposure): {'met' if ph['exact_met'] else 'not met'}. "
        f"Coverage over these {pc['count']} fits: {pc['within_2se']}/{pc['count']} = "
        f"{fmt(100 * pc['share'])} % within 2 SE (target ≥ {fmt(100 * pc['target'])} %: "
        f"{'met' if pc['share'] >= pc['target'] else 'not met'}). Converged yet more than "
        f"3 SE off (confidently wrong; target none): {sum(wrong)} of {len(wrong)}." + process,
        "",
        table(["layout", "η", "scene file", "fitted η", "abs(error)", "reported SE",
               "error / SE", "status", "smooth share", "seconds", "renders"], photo_rows),
    ])
