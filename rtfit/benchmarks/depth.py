"""Chart 4, depth (``rtfit bench depth``).

The error that the depth limit D (``max_depth``) leaves, and what each D costs, on
``scenes/refract.cfg`` and ``scenes/crosscheck.cfg`` at 320×240, Schlick Fresnel:

* deterministic branching at 1 spp for D = 0 … 16: RMSE and largest pixel error
  against the same render at :data:`REFERENCE_DEPTH` (the truncation error alone, no
  noise), and the warm render time;
* stochastic branching at 16 spp for the same D, against the deterministic 16-spp
  render at :data:`REFERENCE_DEPTH` with the same sample positions (branching noise plus
  truncation);
* the weight cut-off ``cutoff`` = τ at D = :data:`REFERENCE_DEPTH`, deterministic:
  error against the exact render and time, for a few τ (each cut changes a pixel by
  less than τ).

Warnings the renders raise (a deterministic ray tree that can grow large) are recorded.
"""

from __future__ import annotations

import pathlib
from typing import Any

import numpy as np

from rtfit.benchmarks import _measure, finish, fmt, machine_info, pyplot, record, table

SCENE_NAMES = ("refract.cfg", "crosscheck.cfg")
SIZE = (320, 240)
DEPTHS = tuple(range(17))
REFERENCE_DEPTH = 24
CUTOFFS = (1e-4, 1e-3, 1e-2, 3e-2)
STOCHASTIC_SPP = 16


def _render(scene: Any, size: tuple[int, int], warnings_seen: list[str], repeats: int,
            **kw: Any) -> tuple[np.ndarray, float, float]:
    """Image, warm seconds and rays per sample of one render."""
    from rtfit.rendering import Renderer

    with _measure.recorded_warnings(warnings_seen):
        r = Renderer(scene, size=size, **kw)
        image = r.render()
        seconds = _measure.best_time(r.render, repeats)
    return image, seconds, r.stats.rays / (size[0] * size[1] * r.spp)


def _errors(image: np.ndarray, reference: np.ndarray) -> dict[str, float]:
    return {"rmse": _measure.rmse(image, reference),
            "max_abs": float(np.max(np.abs(image.astype(np.float64) - reference)))}


def scene_depths(name: str, quick: bool) -> dict[str, Any]:
    from rtfit.cfg import load_cfg

    scene = load_cfg(_measure.SCENES / name)
    size = (64, 48) if quick else SIZE
    depths = (0, 1, 2, 4) if quick else DEPTHS
    ref_depth = 6 if quick else REFERENCE_DEPTH
    spp = 4 if quick else STOCHASTIC_SPP
    repeats = 1 if quick else 3
    seen: list[str] = []
    ref1, ref_s, ref_rays = _render(scene, size, seen, repeats, max_depth=ref_depth)
    ref16, *_ = _render(scene, size, seen, 1, max_depth=ref_depth, spp=spp)
    det, sto = [], []
    for D in depths:
        image, s, rays = _render(scene, size, seen, repeats, max_depth=D)
        det.append({"max_depth": D, "seconds": s, "rays_per_sample": rays,
                    **_errors(image, ref1)})
        image, s, rays = _render(scene, size, seen, 1, max_depth=D, spp=spp,
                                 branching="stochastic")
        sto.append({"max_depth": D, "seconds": s, "rays_per_sample": rays,
                    **_errors(image, ref16)})
        print(f"   {name} D={D}: deterministic RMSE {det[-1]['rmse']:.2e} in "
              f"{det[-1]['seconds']:.3f} s; stochastic RMSE {sto[-1]['rmse']:.2e} in "
              f"{sto[-1]['seconds']:.3f} s", flush=True)
    cut = []
    for tau in CUTOFFS[:2] if quick else CUTOFFS:
        image, s, rays = _render(scene, size, seen, repeats, max_depth=ref_depth, cutoff=tau)
        cut.append({"cutoff": tau, "seconds": s, "rays_per_sample": rays,
                    **_errors(image, ref1)})
    return {"scene": name, "size": list(size), "reference_depth": ref_depth,
            "reference_seconds": ref_s, "reference_rays_per_sample": ref_rays,
            "stochastic_spp": spp, "deterministic": det, "stochastic": sto, "cutoff": cut,
            "warnings": seen}


def run(out_dir: pathlib.Path, quick: bool = False) -> dict[str, Any]:
    data = {"benchmark": "depth", "quick": quick, "machine": machine_info(),
            "fresnel": "schlick",
            "scenes": [scene_depths(name, quick) for name in SCENE_NAMES]}
    return record(out_dir, "depth", data, chart)


def chart(data: dict[str, Any], path: pathlib.Path) -> None:
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.4))
    for s, colour in zip(data["scenes"], ("tab:blue", "tab:orange"), strict=False):
        D = [r["max_depth"] for r in s["deterministic"]]
        a.semilogy(D, [max(r["rmse"], 1e-7) for r in s["deterministic"]], "o-", color=colour,
                   label=f"{s['scene']}: deterministic, 1 spp")
        a.semilogy(D, [max(r["rmse"], 1e-7) for r in s["stochastic"]], "s--", color=colour,
                   label=f"{s['scene']}: stochastic, {s['stochastic_spp']} spp")
        b.semilogy(D, [r["seconds"] for r in s["deterministic"]], "o-", color=colour,
                   label=f"{s['scene']}: deterministic, 1 spp")
        b.semilogy(D, [r["seconds"] for r in s["stochastic"]], "s--", color=colour,
                   label=f"{s['scene']}: stochastic, {s['stochastic_spp']} spp")
        for c in s["cutoff"]:
            b.plot([s["reference_depth"]], [c["seconds"]], "x", color=colour)
            b.annotate(f"τ={c['cutoff']:g}", (s["reference_depth"], c["seconds"]), fontsize=6,
                       xytext=(3, 0), textcoords="offset points")
        b.plot([s["reference_depth"]], [s["reference_seconds"]], "*", color=colour, ms=9)
    ref = data["scenes"][0]["reference_depth"]
    w, h = data["scenes"][0]["size"]
    a.set_xlabel("max_depth D")
    a.set_ylabel(f"RMSE against D = {ref} (0 drawn at 1e-7)")
    a.set_title(f"truncation error ({w}×{h}, Schlick)", fontsize=10)
    b.set_xlabel(f"max_depth D (at D = {ref}: ★ exact, × weight cut-off τ)")
    b.set_ylabel("warm render time, s")
    b.set_title("time per render", fontsize=10)
    finish(fig, path, [a, b])


def summary(data: dict[str, Any]) -> str:
    parts = ["## 4. Depth", "",
             f"Truncation error against `max_depth` D ({data['fresnel']} Fresnel): RMSE "
             "against the same render at a large D, and the warm render time. Deterministic "
             "branching at 1 spp has no noise (its error is the truncation alone); stochastic "
             "branching is compared with the deterministic render at the same sample "
             "positions."]
    for s in data["scenes"]:
        w, h = s["size"]
        pick = [r for r in s["deterministic"] if r["max_depth"] in (0, 1, 2, 4, 8, 12, 16)]
        sto = {r["max_depth"]: r for r in s["stochastic"]}
        rows = [[r["max_depth"], r["rmse"], r["max_abs"], r["seconds"], r["rays_per_sample"],
                 sto[r["max_depth"]]["rmse"], sto[r["max_depth"]]["seconds"]] for r in pick]
        parts += ["", f"**{s['scene']}** {w}×{h}, reference D = {s['reference_depth']} "
                      f"({fmt(s['reference_seconds'])} s, "
                      f"{fmt(s['reference_rays_per_sample'])} rays per sample):", "",
                  table(["D", "deterministic RMSE", "largest pixel error", "seconds",
                         "rays/sample", f"stochastic {s['stochastic_spp']} spp RMSE",
                         "stochastic seconds"], rows), "",
                  table([f"cut-off τ (D = {s['reference_depth']})", "RMSE", "largest pixel error",
                         "seconds", "rays/sample"],
                        [[c["cutoff"], c["rmse"], c["max_abs"], c["seconds"],
                          c["rays_per_sample"]] for c in s["cutoff"]])]
        if s["warnings"]:
            parts += ["", "Warnings: " + "; ".join(s["warnings"])]
    return "\n".join(parts)
