"""Fitting benchmark: derivatives, basins of convergence, noise, speed (fitting.json).

* **derivatives** (issue 11) — d(render)/dη of a glass ball before a checker at pixel
  centres: Dr.Jit forward AD against central differences; on pixels where no edge
  crosses the pixel centre they agree, and the pixels where edges do cross carry
  almost all of what a step of η changes, which AD does not see;
* **basin** (issue 11) — the final η against the start η₀ ∈ [1.05, 3.0] for every
  solver and Jacobian mode on a noise-free refract.cfg render (80 × 60, 1 spp);
* **noise** (issue 11) — the error of η against the noise level of a photo-like target
  and its 8-bit quantisation, with the reported standard error beside it;
* **speed** (issue 10) — a photo fit (200 × 150 stock-Mitsuba JPEG, η and exposure,
  16-spp model) warm in-process and as a whole ``rtfit fit`` process, and a whole-process
  joint fit of η, the sphere's centre and radius, camera fovy and the exposure, each
  with its time split (imports, compilation, renders, solver, statistics).

Charts: ``fitting.png``. ``quick`` shrinks everything so that a test runs it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

from rtfit.benchmarks import calibration, machine_info, save_figure, write_json

SCENE = pathlib.Path(__file__).resolve().parents[2] / "scenes" / "refract.cfg"
SOLVERS = ("lm", "gauss-newton", "dogleg", "bfgs", "adam")
BALL = """image 64 48
camera eye 0 0.3 6 lookat 0 0 0 up 0 1 0 fovy 40
background 0.6 0.4 0.2
max_depth 6
material backdrop emissive radiance 0.9 0.9 0.9 radiance2 0.1 0.15 0.5 check_size 0.5
material glass specular_refraction eta 1.5
quad corner -5 -3.5 -3 edge1 10 0 0 edge2 0 7 0 material backdrop
sphere center -0.3 0 0 radius 1.1 material glass
"""


def _refract(width: int, height: int) -> Any:
    import rtfit

    scene = rtfit.load_cfg(SCENE)
    return dataclasses.replace(scene, image=dataclasses.replace(scene.image, width=width,
                                                                height=height))


def _quiet_fit(*args: Any, **kw: Any) -> Any:
    import warnings

    import rtfit

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return rtfit.fit(*args, throw=False, **kw)


def derivatives() -> dict[str, Any]:
    """AD against central differences of η at pixel centres (the ball scene)."""
    import rtfit
    from rtfit.fitting import RenderModel, resolve
    from rtfit.fitting._params import initial_values

    scene = rtfit.parse_cfg(BALL)
    params = resolve(scene, ["glass.eta"])
    theta = initial_values(scene, params)
    h, wide = 1e-4, 1e-2
    fd_model = RenderModel(scene, params, size=(64, 48), spp=1, steps=np.array([h]))
    ad = RenderModel(scene, params, size=(64, 48), spp=1, steps=np.array([h]),
                     jacobian="ad").jacobian_at(theta)[:, 0]
    fd = (fd_model.image(theta + h) - fd_model.image(theta - h)) / (2 * h)
    half = (fd_model.image(theta + h / 2) - fd_model.image(theta - h / 2)) / h
    secant = (fd_model.image(theta + wide) - fd_model.image(theta - wide)) / (2 * wide)
    jump = (np.abs(fd - half) * h > 1e-5) | (np.abs(secant) * 2 * wide > 5e-2)
    smooth = ~jump
    return {"step": h, "wide_step": wide, "values": int(fd.size),
            "jump_values": int(jump.sum()),
            "smooth_max_abs_difference": float(np.max(np.abs(ad[smooth] - fd[smooth]))),
            "smooth_ad_norm": float(np.linalg.norm(ad[smooth])),
            "secant_energy_on_jumps": float(np.sum(secant[jump] ** 2) / np.sum(secant**2)),
            "ad_energy_over_secant": float(np.sum(ad**2) / np.sum(secant**2)),
            "d_sum_ad": float(ad.sum()), "d_sum_secant": float(secant.sum())}


def basin(quick: bool) -> dict[str, Any]:
    """Final η against η₀ for each solver and Jacobian mode."""
    import rtfit

    scene = _refract(40, 30) if quick else _refract(80, 60)
    target = rtfit.render(scene)
    starts = (1.5, 2.9) if quick else tuple(np.round(np.linspace(1.05, 3.0, 12), 3))
    solvers = ("lm",) if quick else SOLVERS
    modes = ("fd",) if quick else ("fd", "ad")
    out: dict[str, Any] = {"truth": 1.5, "starts": list(map(float, starts)), "runs": {}}
    for solver in solvers:
        for jac in modes:
            rows = []
            for eta0 in starts:
                r = _quiet_fit(scene, target, ["glass.eta"], init={"glass.eta": float(eta0)},
                               solver=solver, jacobian=jac, max_steps=80)
                rows.append({"start": float(eta0), "estimate": r["glass.eta"],
                             "error": r["glass.eta"] - 1.5, "status": r.status,
                             "scanned": bool(r.scan), "renders": r.renders,
                             "seconds": r.seconds})
            out["runs"][f"{solver}/{jac}"] = rows
    default = out["runs"]["lm/fd"]
    out["default_converges_everywhere"] = all(
        row["status"] == "converged" and abs(row["error"]) < 1e-3 for row in default)
    return out


def noise(quick: bool) -> dict[str, Any]:
    """η's error against the noise of a photo-like target, with the reported SE."""
    import rtfit
    from rtfit.fitting import make_photo_target
    from rtfit.imageio import srgb_encode

    scene = rtfit.parse_cfg(BALL)
    clean = rtfit.render(scene, spp=256, seed=21)
    levels = (0.01,) if quick else (0.003, 0.01, 0.03)
    seeds = range(1) if quick else range(6)
    out = []
    for sigma in levels:
        for eight in (False, True):
            errors, ses = [], []
            for seed in seeds:
                linear = make_photo_target(clean, exposure=0.9, noise=sigma, seed=seed) \
                    if eight else (0.9 * clean + np.random.default_rng(seed).normal(
                        0, sigma, clean.shape)).astype(np.float32)
                target = (np.rint(srgb_encode(linear.astype(np.float64)) * 255)
                          .astype(np.uint8) if eight else linear)
                r = _quiet_fit(scene, target, ["glass.eta"], exposure="free", spp=16)
                errors.append(r["glass.eta"] - 1.5)
                ses.append(r.stderr["glass.eta"])
            errors_a, ses_a = np.array(errors), np.array(ses)
            out.append({"noise": sigma, "eight_bit": eight, "errors": errors, "stderrs": ses,
                        "rms_error": float(np.sqrt(np.mean(errors_a**2))),
                        "mean_stderr": float(np.mean(ses_a)),
                        "within_2se": int(np.sum(np.abs(errors_a) < 2 * ses_a))})
    return {"truth": 1.5, "size": [64, 48], "levels": out}


def _cli(args: list[str], cwd: pathlib.Path) -> tuple[float, dict[str, Any]]:
    """Wall time of a whole ``rtfit fit`` process and its JSON."""
    out = cwd / f"fit_{len(list(cwd.glob('fit_*.json')))}.json"
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "rtfit.cli", "fit", *args, "--json",
                           str(out), "--quiet"], cwd=cwd, capture_output=True, text=True,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"}, check=False)
    wall = time.perf_counter() - t0
    if not out.exists():
        raise RuntimeError(f"rtfit fit failed: {proc.stderr.strip()[-500:]}")
    return wall, json.loads(out.read_text())


def speed(quick: bool) -> dict[str, Any]:
    """The photo fit warm and whole-process; the joint fit whole-process."""
    import rtfit

    size = (48, 36) if quick else (200, 150)
    out: dict[str, Any] = {"size": list(size)}
    with tempfile.TemporaryDirectory() as tmp:
        d = pathlib.Path(tmp)
        truth = calibration.photo_scene(calibration.TABLE_ETA, size)
        linear = calibration.stock_render(truth, 32 if quick else 256, seed=7)
        photo = calibration.write_photo(d / "photo.jpg", linear, 0.8, 0.01, 1)
        cfg = d / "photo.cfg"
        cfg.write_text(calibration.PHOTO_CFG.format(w=size[0], h=size[1], eta=1.5))
        start = rtfit.load_cfg(cfg)
        kw = dict(exposure="free", fresnel="exact")
        _quiet_fit(start, photo, ["glass.eta"], **kw)  # warm-up: imports, compilation
        warm = _quiet_fit(start, photo, ["glass.eta"], **kw)
        out["photo_warm"] = {"seconds": warm.seconds, "timing": dict(warm.timing),
                             "renders": warm.renders, "estimate": warm["glass.eta"],
                             "stderr": warm.stderr["glass.eta"], "status": warm.status,
                             "target_seconds": 3.0}
        args = [str(cfg), "--target", str(photo), "--fresnel", "exact", "--exposure", "free"]
        wall, data = _cli([*args, "--param", "glass.eta"], d)
        out["photo_process"] = {"seconds": wall, "timing": data["timing"],
                                "renders": data["renders"], "status": data["status"],
                                "target_seconds": 8.0}
        joint = ["--param", "glass.eta", "--param", "sphere0.center", "--param",
                 "sphere0.radius", "--param", "camera.fovy"]
        wall, data = _cli([*args, *joint], d)
        out["joint_process"] = {"seconds": wall, "timing": data["timing"],
                                "renders": data["renders"], "status": data["status"],
                                "estimates": {k: v["value"] for k, v in data["params"].items()},
                                "target_seconds": 20.0}
    for key in ("photo_warm", "photo_process", "joint_process"):
        out[key]["met"] = bool(out[key]["seconds"] <= out[key]["target_seconds"])
    return out


def run(out_dir: pathlib.Path, quick: bool = False) -> dict[str, Any]:
    data: dict[str, Any] = {"machine": machine_info(), "quick": quick}
    data["derivatives"] = derivatives()
    data["basin"] = basin(quick)
    data["noise"] = noise(quick)
    data["speed"] = speed(quick)
    out_dir = pathlib.Path(out_dir)
    write_json(out_dir / "fitting.json", data)
    _chart(data, out_dir / "fitting.png")
    return data


def _chart(data: dict[str, Any], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5))
    ax = axes[0]
    for label, rows in data["basin"]["runs"].items():
        ax.plot([r["start"] for r in rows], [r["estimate"] for r in rows], "o-", label=label,
                ms=4)
    ax.axhline(data["basin"]["truth"], color="k", lw=0.8, ls="--")
    ax.set_xlabel("η₀")
    ax.set_ylabel("final η")
    ax.set_title("basin: refract.cfg 80×60, noise-free")
    ax.legend(fontsize=7)
    ax = axes[1]
    for eight in (False, True):
        rows = [r for r in data["noise"]["levels"] if r["eight_bit"] == eight]
        x = [r["noise"] for r in rows]
        tag = "8-bit" if eight else "float"
        ax.loglog(x, [r["rms_error"] for r in rows], "o-", label=f"RMS error ({tag})")
        ax.loglog(x, [r["mean_stderr"] for r in rows], "s--", label=f"mean SE ({tag})")
    ax.set_xlabel("noise σ (linear)")
    ax.set_ylabel("η")
    ax.set_title("error against noise; the SE beside it")
    ax.legend(fontsize=7)
    ax = axes[2]
    sp = data["speed"]
    names = ["photo_warm", "photo_process", "joint_process"]
    parts = ("imports", "compile", "renders", "solver", "statistics", "diagnostics", "setup")
    bottom = np.zeros(len(names))
    for part in parts:
        vals = np.array([sp[n]["timing"].get(part) or 0.0 for n in names])
        ax.bar(names, vals, bottom=bottom, label=part)
        bottom += vals
    ax.scatter(names, [sp[n]["seconds"] for n in names], color="k", zorder=3,
               label="wall (process: whole)")
    ax.scatter(names, [sp[n]["target_seconds"] for n in names], marker="_", s=400,
               color="C3", zorder=3, label="target")
    ax.set_ylabel("seconds")
    ax.set_title(f"speed ({sp['size'][0]}×{sp['size'][1]})")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
