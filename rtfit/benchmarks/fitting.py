"""Fitting benchmark: Jacobians, solvers and the speed target, recorded in fitting.json.

Measured on refract.cfg at 320×240 (``quick``: 80×60) with a noise-free course
target at η = 1.5:

* **d(Σ pixels)/dη** by Dr.Jit forward AD and by central finite differences at
  several steps — AD sees only the smooth part of the image (moving edges are
  missed);
* **solvers** (LM, Gauss–Newton, Dogleg, BFGS, Adam) from η₀ = 1.875 (25 % off):
  steps, renders and wall time (after warm-up) until |η − 1.5| < 1e-4, with the
  default scan and, to compare the local solvers alone, without it from η₀ = 1.47;
* **Jacobians**: LM with adaptive FD (the default), fixed-step FD and AD;
* **speed target**: η alone from 25 % off in ≤ 8 steps and ≤ 3 s;
* **photo**: an 8-bit sRGB target (64 spp, exposure 0.8, noise 0.01) fitted with
  ``exposure="free"`` and the defaults.

Charts: ``fitting.png`` (renders and seconds to 1e-4 per solver; |Δη| against
renders).
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import time
from typing import Any

import numpy as np

from rtfit.benchmarks import machine_info, save_figure, write_json

SCENE = pathlib.Path(__file__).resolve().parents[2] / "scenes" / "refract.cfg"
TRUTH = 1.5
TOLERANCE = 1e-4
SOLVERS = ("lm", "gauss-newton", "dogleg", "bfgs", "adam")


def _scene(width: int, height: int) -> Any:
    import rtfit

    scene = rtfit.load_cfg(SCENE)
    return dataclasses.replace(scene, image=dataclasses.replace(scene.image, width=width,
                                                                height=height))


def _fit_trace(scene: Any, target: np.ndarray, **kw: Any) -> dict[str, Any]:
    """One fit with its trajectory: per step |Δη|, renders and seconds since the start."""
    from rtfit.fit import fit

    trace: list[dict[str, float]] = []
    t0 = time.perf_counter()

    def progress(step: Any) -> None:
        trace.append({"step": step.step, "error": abs(step.values["glass.eta"] - TRUTH),
                      "renders": step.renders, "seconds": time.perf_counter() - t0})

    r = fit(scene, target, ["glass.eta"], progress=progress, throw=False, **kw)
    reached = next((t for t in trace if t["error"] < TOLERANCE), None)
    return {
        "estimate": r["glass.eta"], "error": abs(r["glass.eta"] - TRUTH),
        "stderr": r.stderr["glass.eta"], "converged": r.converged, "result": r.result,
        "steps": r.steps, "renders": r.renders, "seconds": r.seconds,
        "steps_to_tol": None if reached is None else reached["step"],
        "renders_to_tol": None if reached is None else reached["renders"],
        "seconds_to_tol": None if reached is None else reached["seconds"],
        "trace": trace,
    }


def _derivatives(scene: Any) -> dict[str, Any]:
    """d(sum)/dη at η = 1.5 by AD and by central differences."""
    import drjit as dr

    from rtfit import _mitsuba
    from rtfit.translate import to_mitsuba

    mi = _mitsuba.mitsuba()
    s = mi.load_dict(to_mitsuba(scene))
    params = mi.traverse(s)

    def render(eta: float) -> np.ndarray:
        params["glass.eta"] = mi.Float(eta)
        params.update()
        return np.asarray(mi.render(s, params, spp=1, seed=0)).astype(np.float64)

    x = mi.Float(TRUTH)
    dr.enable_grad(x)
    params["glass.eta"] = x
    params.update()
    image = mi.render(s, params, spp=1, seed=0)
    dr.forward(x)
    ad = np.asarray(dr.grad(image)).astype(np.float64)
    dr.disable_grad(x)
    out: dict[str, Any] = {"ad_dsum": float(ad.sum()), "ad_norm2": float(np.sum(ad**2)),
                           "fd": []}
    for rel in (3e-2, 1e-2, 3e-3, 1e-3, 3e-4, 1e-4):
        h = rel * TRUTH
        fd = (render(TRUTH + h) - render(TRUTH - h)) / (2 * h)
        out["fd"].append({"relative_step": rel, "dsum": float(fd.sum()),
                          "norm2": float(np.sum(fd**2)),
                          "correlation_with_ad": float(np.sum(fd * ad) / math.sqrt(
                              np.sum(fd**2) * np.sum(ad**2)))})
    return out


def run(out_dir: pathlib.Path, quick: bool = False) -> dict[str, Any]:
    import rtfit
    from rtfit.fit import fit, make_photo_target

    width, height = (80, 60) if quick else (320, 240)
    scene = _scene(width, height)
    target = rtfit.render(scene)
    start = TRUTH * 1.25
    data: dict[str, Any] = {"machine": machine_info(), "size": [width, height],
                            "truth": TRUTH, "start": start, "tolerance": TOLERANCE}
    data["derivatives"] = _derivatives(scene)

    fit(scene, target, ["glass.eta"], throw=False)  # warm-up: JAX compiles, kernels cache
    solvers: dict[str, Any] = {}
    local: dict[str, Any] = {}
    for name in SOLVERS:
        steps = 120 if quick else 400
        fit(scene, target, ["glass.eta"], solver=name, max_steps=2, throw=False)  # warm-up
        solvers[name] = _fit_trace(scene, target, init={"glass.eta": start}, solver=name,
                                   max_steps=steps)
        local[name] = _fit_trace(scene, target, init={"glass.eta": 1.47}, solver=name,
                                 scan=False, max_steps=steps)
    data["solvers_from_25_percent_off"] = solvers
    data["solvers_without_scan_from_1.47"] = local

    jac: dict[str, Any] = {}
    for label, kw in (("fd (adaptive, default)", {}), ("fd (fixed 1e-3)", {"fd_step": 1e-3}),
                      ("ad", {"jacobian": "ad"})):
        jac[label] = {eta0: _fit_trace(scene, target, init={"glass.eta": eta0}, scan=False,
                                       max_steps=60, **kw)
                      for eta0 in (1.47, 1.53)}
    data["jacobians_without_scan"] = jac

    speed = solvers["lm"]
    data["speed_target"] = {"steps": speed["steps"], "seconds": speed["seconds"],
                            "met": bool(speed["converged"] and speed["error"] < TOLERANCE
                                        and speed["steps"] <= 8 and speed["seconds"] <= 3.0)}

    clean = rtfit.render(scene, spp=64)
    photo = make_photo_target(clean, exposure=0.8, noise=0.01, seed=0)
    r = fit(scene, photo, ["glass.eta"], init={"glass.eta": 1.3}, exposure="free",
            throw=False)
    data["photo"] = {"estimate": r["glass.eta"], "error": abs(r["glass.eta"] - TRUTH),
                     "stderr": r.stderr["glass.eta"], "exposure": r.exposure,
                     "exposure_stderr": r.exposure_stderr, "spp": r.spp, "steps": r.steps,
                     "renders": r.renders, "seconds": r.seconds, "converged": r.converged}

    out_dir = pathlib.Path(out_dir)
    write_json(out_dir / "fitting.json", data)
    _chart(data, out_dir / "fitting.png")
    return data


def _chart(data: dict[str, Any], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(14, 8))
    w, h = data["size"]
    rows = (("solvers_from_25_percent_off", f"from η₀ = {data['start']:g}, scan first"),
            ("solvers_without_scan_from_1.47", "from η₀ = 1.47, no scan"))
    for row, (key, label) in zip(axes, rows, strict=True):
        solvers = data[key]
        names = list(solvers)
        renders = [solvers[n]["renders_to_tol"] or solvers[n]["renders"] for n in names]
        seconds = [solvers[n]["seconds_to_tol"] or solvers[n]["seconds"] for n in names]
        colours = ["C0" if solvers[n]["renders_to_tol"] else "0.6" for n in names]
        row[0].bar(names, renders, color=colours)
        row[0].set_ylabel(f"renders to |Δη| < {data['tolerance']:g}")
        row[0].set_title(label)
        row[1].bar(names, seconds, color=colours)
        row[1].set_ylabel("seconds (after warm-up)")
        row[1].set_title(label)
        for ax in row[:2]:
            ax.set_yscale("log")
            ax.tick_params(axis="x", rotation=30)
        for n in names:
            trace = solvers[n]["trace"]
            if trace:
                row[2].semilogy([t["renders"] for t in trace],
                                [max(t["error"], 1e-8) for t in trace], label=n)
        row[2].axhline(data["tolerance"], color="k", lw=0.8, ls="--")
        row[2].set_xlabel("renders")
        row[2].set_ylabel("|η − 1.5|")
        row[2].set_title(label)
        row[2].legend()
    fig.suptitle(f"Fitting η on refract.cfg at {w}×{h} (noise-free course target; "
                 f"grey bars: tolerance not reached)")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
