"""Fitting benchmark: basins of convergence, noise, speed (fitting.json).

* **basin** — the final η against 6 starts η₀ spread evenly over [1.05, 3.0]
  (every other one for Adam and the AD Jacobian, whose refinement of a noise-free target
  takes thousands of renders) for every solver and Jacobian mode on a noise-free
  refract.cfg render (80 × 60, 1 spp);
* **noise** — the error of η against the noise level (σ = 0.003, 0.01, 0.03)
  of a photo-like target of the ball scene (64 × 48, 6 noise seeds each) and its 8-bit
  quantisation, with the reported standard error beside it;
* **convergence** (chart 6) — renders and wall time until η first lies within
  1e-4 of the truth, for every solver and both Jacobian modes, on a noise-free 16-spp
  render of refract.cfg (80 × 60) fitted by the same model (``patterns=1``); and the
  same for a joint fit of η, the ball's centre and radius on the calibration photo scene
  (80 × 60, FD and AD). A fit that has reached is stopped
  :data:`TAIL` seconds later (the time to reach is what chart 6 measures; the long
  refinements after it, up to thousands of renders for Adam and the AD Jacobians, are
  not): its status is then ``stopped``, and its final error, renders and seconds are
  those at the stop;
* **speed** — a photo fit (200 × 150 stock-Mitsuba JPEG, η and exposure,
  16-spp model) and a joint fit of :data:`JOINT` and the exposure, each warm in-process
  and as a whole ``rtfit fit`` process (quick: the joint fit warm only), each the
  fastest of :data:`SPEED_RUNS` runs (all recorded), with its time split (imports,
  compilation, renders, solver, statistics);
* **stages** — what each stage of a fit buys (:data:`STAGES`): the fits of a stock-Mitsuba
  photo (η and exposure; η, the ball's centre and radius and exposure from a scene file
  with the sphere 1 % of its radius aside), of a noise-free refract.cfg render (from
  η₀ 1.45 and from η's bound; at pixel centres with a Huber loss and a free exposure
  from η₀ 1.49) and of a refract.cfg photo (from the truth and from η's bound), each with
  one stage switched off in turn.

Charts: ``fitting.png``; :func:`summary` is ``RESULTS.md`` §6. ``quick``
shrinks everything so that a test runs it: smaller images, fewer solvers, starts and
noise levels, no diagnostics after the basin and convergence fits, and the joint fit of
**speed** warm in-process without a valley search (``"process": false``; the photo fit's
is then the one whole process).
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

from rtfit.benchmarks import (
    _measure,
    calibration,
    fmt,
    machine_info,
    pyplot,
    record,
    save_figure,
    table,
)

SCENE = _measure.SCENES / "refract.cfg"
SOLVERS = ("lm", "gauss-newton", "dogleg", "bfgs", "adam")
BALL = _measure.SCENES / "ball.cfg"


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


def basin(quick: bool) -> dict[str, Any]:
    """Final η against η₀ for each solver and Jacobian mode."""
    import rtfit

    scene = _refract(40, 30) if quick else _refract(80, 60)
    target = rtfit.render(scene)
    starts = (1.5, 2.9) if quick else tuple(np.round(np.linspace(1.05, 3.0, 6), 3))
    solvers = ("lm",) if quick else SOLVERS
    modes = ("fd",) if quick else ("fd", "ad")
    out: dict[str, Any] = {"truth": 1.5, "starts": list(map(float, starts)), "runs": {}}
    for solver in solvers:
        for jac in modes:
            rows = []
            costly = solver == "adam" or jac == "ad"
            for eta0 in (starts[::2] if costly and not quick else starts):
                r = _quiet_fit(scene, target, ["glass.eta"], init={"glass.eta": float(eta0)},
                               solver=solver, jacobian=jac, max_steps=80,
                               **({"diagnose": False} if quick else {}))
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

    scene = rtfit.load_cfg(BALL)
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


REACH = 1e-4  # chart 6: renders and time until |η − truth| < REACH
TAIL = 10.0  # seconds a fit that has reached goes on before it is stopped
QUICK_TAIL = 1.0  # the same in a quick run


class _Stop(Exception):
    """Raised by the progress callback to end a fit some seconds after reaching."""


def _to_reach(scene: Any, target: np.ndarray, params: list[str], truth: float,
              init: dict[str, Any], tail: float, **kw: Any) -> dict[str, Any]:
    """One fit, with the renders and seconds at the first step that brings η within
    :data:`REACH` of the truth (None if none does); stopped ``tail`` seconds after
    that step (status ``stopped``, the last step's values, renders and seconds)."""
    first: list[Any] = []
    last: list[Any] = []
    steps = [0]

    def progress(step: Any) -> None:
        last[:] = [step]
        steps[0] += 1
        if not first and abs(step.values["glass.eta"] - truth) < REACH:
            first.append(step)
        if first and step.seconds > first[0].seconds + tail:
            raise _Stop

    try:
        r = _quiet_fit(scene, target, params, init=init, progress=progress, **kw)
        end = {"final_error": r["glass.eta"] - truth, "status": r.status,
               "renders": r.renders, "seconds": r.seconds, "steps": r.steps,
               "timing": dict(r.timing)}
    except _Stop:
        s = last[0]
        end = {"final_error": s.values["glass.eta"] - truth, "status": "stopped",
               "renders": s.renders, "seconds": s.seconds, "steps": steps[0], "timing": None}
    reached = first[0] if first else None
    return {"reached": reached is not None,
            "renders_to_reach": None if reached is None else reached.renders,
            "seconds_to_reach": None if reached is None else reached.seconds,
            "stage_reached": None if reached is None else reached.stage, **end}


def convergence(quick: bool) -> dict[str, Any]:
    """Chart 6: time and renders to |Δη| < 1e-4 per solver and Jacobian mode; a joint fit."""
    import rtfit

    solvers = ("lm",) if quick else SOLVERS
    size = (40, 30) if quick else (80, 60)  # full: where tests check noise-free fits' 2e-5
    scene = _refract(*size)
    target = rtfit.render(scene, spp=16)  # seed 0: the model's own first pattern
    eta0 = 1.45
    # quick: no diagnostics after the fits (they cost renders; chart 6 counts the
    # renders to reach)
    extra = {"diagnose": False} if quick else {}
    tail = QUICK_TAIL if quick else TAIL
    single: dict[str, Any] = {}
    for solver in solvers:
        for jac in ("fd", "ad"):
            single[f"{solver}/{jac}"] = _to_reach(
                scene, target, ["glass.eta"], 1.5, {"glass.eta": eta0}, tail, solver=solver,
                jacobian=jac, spp=16, patterns=1, **extra)
    jsize = (40, 30) if quick else (80, 60)
    truth = calibration.photo_scene(calibration.TABLE_ETA, jsize)
    jtarget = rtfit.render(truth, spp=16)
    ball = truth.owner("sphere0")
    r0 = ball.radius
    start = {"glass.eta": 1.48, "sphere0.radius": 1.01 * r0,
             "sphere0.center": tuple(np.array(ball.center) + [0.01 * r0, 0, 0.02 * r0])}
    params = ["glass.eta", "sphere0.center", "sphere0.radius"]
    joint = {f"{solver}/{jac}": _to_reach(truth, jtarget, params, calibration.TABLE_ETA,
                                          start, tail, solver=solver, jacobian=jac, spp=16,
                                          patterns=1, **extra)
             for solver in solvers for jac in ("fd", "ad")}
    return {"reach": REACH, "tail_seconds": tail, "diagnose": not quick,
            "eta": {"scene": "refract.cfg", "size": list(size), "spp": 16, "truth": 1.5,
                    "start": eta0, "runs": single},
            "joint": {"scene": "calibration photo scene", "size": list(jsize), "spp": 16,
                      "truth": calibration.TABLE_ETA, "params": params,
                      "start": {k: v if isinstance(v, float) else list(v)
                                for k, v in start.items()},
                      "runs": joint}}


# the stages of a fit, each switched off in turn: (name, options, internal switches)
STAGES = (("all stages", {}, ()), ("coarse level", {"coarse": False}, ()),
          ("η scan", {}, ("eta_scan",)), ("FD steps chosen again", {}, ("steps_again",)),
          ("local scan", {}, ("local_scan",)),
          ("rotated FD directions", {}, ("rotated",)),
          ("noise-free refinement", {}, ("refine",)),
          ("valley search", {"valley_patterns": 0}, ()),
          ("staircase verdict", {}, ("staircase",)),
          ("staircase judge", {}, ("staircase_judge",)))


#: The stages table's cases in a quick run.
QUICK_STAGE_CASES = ("stock photo: η, exposure", "refract.cfg noise-free from η₀ at its bound")


def _without(switches: tuple[str, ...], fit: Any) -> Any:
    """``fit()`` with the fitting stages named by ``switches`` switched off."""
    from rtfit.fitting import _run

    saved = _run.OFF
    _run.OFF = frozenset(switches)
    try:
        return fit()
    finally:
        _run.OFF = saved


def _stage_sizes(quick: bool) -> tuple[tuple[int, int], ...]:
    """The stages table's sizes: the stock photo (at 120×90 and 16 spp the coarse level is
    on), the noise-free refract.cfg render, the refract.cfg photo."""
    return ((48, 36), (40, 30), (48, 36)) if quick else ((120, 90), (80, 60), (96, 72))


def stage_cases(d: pathlib.Path, quick: bool) -> dict[str, tuple[float, Any]]:
    """The stages table's cases (photos written to ``d``): name -> (the true η,
    ``fit(options)``)."""
    import rtfit
    from rtfit.fitting import make_photo_target

    size, refract_size, photo_size = _stage_sizes(quick)
    truth = calibration.TABLE_ETA
    linear = calibration.stock_render(calibration.photo_scene(truth, size),
                                      64 if quick else 256, seed=11)
    photo = calibration.write_photo(d / "photo.jpg", linear, 0.8, 0.01, 3)
    start = calibration.photo_scene(1.5, size)
    side = calibration.table_scenes(start)[calibration.TABLE_ROWS[1]]
    kw = dict(exposure="free", fresnel="exact", ray_offset="mitsuba")
    joint = ["glass.eta", "sphere0.center", "sphere0.radius"]
    refract = _refract(*refract_size)
    clean = rtfit.render(refract)
    small = _refract(*photo_size)
    float_photo = make_photo_target(rtfit.render(small, spp=16), exposure=0.8,
                                    noise=0.01, seed=1)
    fits = {
        "stock photo: η, exposure": (truth, lambda o: _quiet_fit(
            start, photo, ["glass.eta"], **kw, **o)),
        "stock photo: η, centre, radius, exposure (sphere 1 % aside)": (
            truth, lambda o: _quiet_fit(side, photo, joint, **kw, **o)),
        "refract.cfg noise-free from η₀ 1.45": (1.5, lambda o: _quiet_fit(
            refract, clean, ["glass.eta"], init={"glass.eta": 1.45}, **o)),
        "refract.cfg noise-free from η₀ at its bound": (1.5, lambda o: _quiet_fit(
            refract, clean, ["glass.eta"], init={"glass.eta": 1.0}, **o)),
        "refract.cfg photo from the truth": (1.5, lambda o: _quiet_fit(
            small, float_photo, ["glass.eta"], exposure="free", **o)),
        "refract.cfg photo from η₀ at its bound": (1.5, lambda o: _quiet_fit(
            small, float_photo, ["glass.eta"], init={"glass.eta": 1.0}, exposure="free",
            **o)),
        "refract.cfg noise-free, pixel centres, Huber loss, exposure free, from η₀ "
        "1.49": (1.5, lambda o: _quiet_fit(refract, clean, ["glass.eta"],
                                           init={"glass.eta": 1.49}, exposure="free",
                                           loss="huber", spp=1, **o))}
    if quick:  # one case of each target kind, the scan's row only
        fits = {k: fits[k] for k in QUICK_STAGE_CASES}
    return fits


def stages(quick: bool) -> dict[str, Any]:
    """What each stage of a fit buys: representative fits with each stage switched off in
    turn (|Δη|, within 2 SE, status, renders, seconds); a row with the baseline's renders
    is a case where that stage did not run."""
    cases: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        fits = stage_cases(pathlib.Path(tmp), quick)
        fits["stock photo: η, exposure"][1]({})  # warm-up: imports, compilation
        for case, (eta, fit) in fits.items():  # (lists: the JSON keeps their order)
            rows = []
            for name, options, switches in (STAGES[0], STAGES[2]) if quick else STAGES:
                r = _without(switches, lambda fit=fit, options=options: fit(options))
                se = r.stderr["glass.eta"]
                rows.append({"off": name, "error": abs(r["glass.eta"] - eta), "stderr": se,
                             "within_2se": bool(abs(r["glass.eta"] - eta) < 2 * se),
                             "status": r.status, "renders": r.renders,
                             "seconds": r.seconds})
            cases.append({"case": case, "rows": rows})
    size, refract_size, photo_size = _stage_sizes(quick)
    return {"size": list(size), "refract_size": list(refract_size),
            "photo_size": list(photo_size), "load_average": list(os.getloadavg()), "cases": cases}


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


#: The joint fit of the speed table (the exposure free as well).
JOINT = ("glass.eta", "sphere0.center", "sphere0.radius")
#: Seconds each fit of the speed table should take at most.
SPEED_TARGETS = {"photo_warm": 1.0, "photo_process": 2.5, "joint_warm": 3.0,
                 "joint_process": 5.0}
#: Runs of each fit of the speed table (quick: one); the table gives the fastest, as
#: other work on the machine only ever slows a run down, and records every run's time.
SPEED_RUNS = 3


def _fastest(run_once: Any, seconds: Any, runs: int) -> tuple[Any, list[float]]:
    """The fastest of ``runs`` results of ``run_once()`` by ``seconds(result)``, and
    every run's seconds."""
    results = [run_once() for _ in range(runs)]
    times = [float(seconds(r)) for r in results]
    return results[int(np.argmin(times))], times


def speed_case(d: pathlib.Path, quick: bool) -> tuple[Any, pathlib.Path, pathlib.Path]:
    """The speed table's photo (a stock-Mitsuba JPEG in ``d``), the scene file it is
    fitted from (written to ``d``, η 1.5) and that scene."""
    import rtfit

    size = (48, 36) if quick else (200, 150)
    truth = calibration.photo_scene(calibration.TABLE_ETA, size)
    linear = calibration.stock_render(truth, 32 if quick else 256, seed=7)
    photo = calibration.write_photo(d / "photo.jpg", linear, 0.8, 0.01, 1)
    cfg = d / "photo.cfg"
    cfg.write_text(rtfit.dump_cfg(calibration.photo_scene(1.5, size)))
    return rtfit.load_cfg(cfg), cfg, photo


def speed_fit(start: Any, photo: pathlib.Path, joint: bool, **options: Any) -> Any:
    """One fit of the speed table, in process: η and exposure, or (``joint``)
    :data:`JOINT` and exposure."""
    params = list(JOINT) if joint else ["glass.eta"]
    return _quiet_fit(start, photo, params, exposure="free", fresnel="exact", **options)


def speed(quick: bool) -> dict[str, Any]:
    """The photo fit (η, exposure) and the joint fit (:data:`JOINT`, exposure), each warm
    in process and as a whole ``rtfit fit`` process (quick: the joint fit warm only)."""
    out: dict[str, Any] = {"size": [48, 36] if quick else [200, 150]}
    with tempfile.TemporaryDirectory() as tmp:
        d = pathlib.Path(tmp)
        start, cfg, photo = speed_case(d, quick)
        runs = 1 if quick else SPEED_RUNS
        speed_fit(start, photo, False)  # warm-up: imports, compilation
        warm, times = _fastest(lambda: speed_fit(start, photo, False),
                               lambda r: r.seconds, runs)
        out["photo_warm"] = {"seconds": warm.seconds, "runs": times,
                             "timing": dict(warm.timing), "renders": warm.renders,
                             "estimate": warm["glass.eta"], "stderr": warm.stderr["glass.eta"],
                             "status": warm.status}
        args = [str(cfg), "--target", str(photo), "--fresnel", "exact", "--exposure", "free"]
        (wall, data), times = _fastest(lambda: _cli([*args, "--param", "glass.eta"], d),
                                       lambda r: r[0], runs)
        out["photo_process"] = {"seconds": wall, "runs": times, "timing": data["timing"],
                                "renders": data["renders"], "status": data["status"]}
        # quick: the valley search (tests of its own) would take half of the joint
        # fit's renders
        extra = {"valley_patterns": 0} if quick else {}
        r, times = _fastest(lambda: speed_fit(start, photo, True, **extra),
                            lambda r: r.seconds, runs)
        out["joint_warm"] = {"seconds": r.seconds, "runs": times, "timing": dict(r.timing),
                             "renders": r.renders, "status": r.status,
                             "estimates": dict(r.estimates), **extra}
        if quick:  # one whole process (the photo fit's) shows that path runs
            out["joint_process"] = {**out["joint_warm"], "process": False}
        else:
            joint_args = [*args, *(a for p in JOINT for a in ("--param", p))]
            (wall, data), times = _fastest(lambda: _cli(joint_args, d), lambda r: r[0], runs)
            out["joint_process"] = {"seconds": wall, "runs": times, "timing": data["timing"],
                                    "renders": data["renders"], "status": data["status"],
                                    "estimates": {k: v["value"]
                                                  for k, v in data["params"].items()},
                                    "process": True}
    for key, seconds in SPEED_TARGETS.items():
        out[key]["target_seconds"] = seconds
        out[key]["params"] = ["glass.eta"] if key.startswith("photo") else list(JOINT)
        out[key]["met"] = bool(out[key]["seconds"] <= seconds)
    return out


def run(out_dir: pathlib.Path, quick: bool = False) -> dict[str, Any]:
    data: dict[str, Any] = {"machine": machine_info(), "quick": quick}
    data["basin"] = basin(quick)
    data["noise"] = noise(quick)
    data["convergence"] = convergence(quick)
    data["speed"] = speed(quick)
    data["stages"] = stages(quick)
    return record(out_dir, "fitting", data, _chart)


def _chart(data: dict[str, Any], path: pathlib.Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(14, 9))
    ax = axes[0, 0]
    for label, rows in data["basin"]["runs"].items():
        ax.plot([r["start"] for r in rows], [r["estimate"] for r in rows], "o-", label=label,
                ms=4)
    ax.axhline(data["basin"]["truth"], color="k", lw=0.8, ls="--")
    ax.set_xlabel("η₀")
    ax.set_ylabel("final η")
    ax.set_title("basin: refract.cfg, noise-free, 1 spp")
    ax.legend(fontsize=7, ncol=2)
    ax = axes[0, 1]
    for eight in (False, True):
        rows = [r for r in data["noise"]["levels"] if r["eight_bit"] == eight]
        x = [r["noise"] for r in rows]
        tag = "8-bit" if eight else "float"
        ax.loglog(x, [r["rms_error"] for r in rows], "o-", label=f"RMS error ({tag})")
        ax.loglog(x, [r["mean_stderr"] for r in rows], "s--", label=f"mean SE ({tag})")
    ax.set_xlabel("noise σ (linear)")
    ax.set_ylabel("η")
    ax.set_title("error against noise; the reported SE beside it")
    ax.legend(fontsize=7)
    ax = axes[1, 0]
    conv = data["convergence"]
    runs = {f"η {k}": v for k, v in conv["eta"]["runs"].items()}
    runs.update({f"joint {k}": v for k, v in conv["joint"]["runs"].items()})
    names = list(runs)
    x = np.arange(len(names))
    secs = [runs[n]["seconds_to_reach"] or 0.0 for n in names]
    ax.bar(x, secs, color=["C0" if runs[n]["reached"] else "C3" for n in names])
    for xi, n in zip(x, names, strict=True):
        r = runs[n]
        ax.annotate(f"{r['renders_to_reach']}" if r["reached"] else "never", (xi, secs[xi]),
                    ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, names, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel(f"seconds to |Δη| < {conv['reach']:g} (labels: renders)")
    ax.set_title("chart 6: time and renders to reach η (red: never)")
    ax = axes[1, 1]
    sp = data["speed"]
    names = [n for n in ("photo_warm", "photo_process", "joint_warm", "joint_process")
             if n in sp]
    parts = ("imports", "setup", "compile", "renders", "solver", "statistics", "diagnostics")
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
    ax.set_title(f"speed ({sp['size'][0]}×{sp['size'][1]} photo): the split of a fit's time")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def summary(data: dict[str, Any]) -> str:
    """``RESULTS.md`` §6: chart 6 and the fitting targets."""
    conv = data["convergence"]
    reach = conv["reach"]

    def rows(runs: dict[str, Any]) -> list[list[Any]]:
        return [[name, r["renders_to_reach"], r["seconds_to_reach"], abs(r["final_error"]),
                 r["status"], r["renders"], r["seconds"]] for name, r in runs.items()]

    head = ["solver / Jacobian", f"renders to abs(Δη) < {reach:g}", "seconds to it",
            "final abs(Δη)", "status", "renders in all", "seconds in all"]
    e, j = conv["eta"], conv["joint"]
    # (a record from before the tail was a time: renders, and the joint fit FD only)
    tail = f"{fmt(conv['tail_seconds'])} s" if "tail_seconds" in conv else \
        f"{conv.get('tail', 'no')} renders"
    ad = f"AD is {j['ad']}" if "ad" in j else "each solver with FD and AD Jacobians"
    sp = data["speed"]
    speed_runs = max(len(sp[k].get("runs", [0])) for k in SPEED_TARGETS if k in sp)
    speed_rows = []
    for key in ("photo_warm", "photo_process", "joint_warm", "joint_process"):
        if key not in sp:
            continue
        fitted = ", ".join(sp[key].get("params", ["glass.eta"] if key.startswith("photo")
                                       else ["η", "centre", "radius", "fovy"]))
        how = "whole `rtfit fit` process" if key.endswith("process") and \
            sp[key].get("process", True) else "warm in-process"
        label = f"{key.split('_')[0]} fit ({fitted}, exposure), {how}"
        t = sp[key]["timing"]
        speed_rows.append([label, sp[key]["seconds"],
                           ", ".join(fmt(x) for x in sp[key].get("runs", [sp[key]["seconds"]])),
                           sp[key]["target_seconds"],
                           sp[key]["met"], t.get("imports"), t.get("compile"),
                           t.get("renders"), t.get("solver"), sp[key]["renders"]])
    basin = data["basin"]
    basin_rows = [[name, sum(r["status"] == "converged" and abs(r["error"]) < 1e-3
                             for r in runs), len(runs),
                   max(abs(r["error"]) for r in runs)]
                  for name, runs in basin["runs"].items()]
    noise_rows = [[r["noise"], "8-bit sRGB" if r["eight_bit"] else "float", r["rms_error"],
                   r["mean_stderr"], f"{r['within_2se']}/{len(r['errors'])}"]
                  for r in data["noise"]["levels"]]
    w, h = sp["size"]
    st = data.get("stages")
    stage_blocks = [] if st is None else [
        f"Stages: each stage of a fit switched off in turn (a row with the first row's "
        f"renders: the stage did not run there); stock-Mitsuba 8-bit photos "
        f"{st['size'][0]}×{st['size'][1]} (the joint fit from a scene file with the sphere 1 % "
        f"of its radius to the side), refract.cfg noise-free at "
        f"{st['refract_size'][0]}×{st['refract_size'][1]} (1 spp) and as an 8-bit photo at "
        f"{st['photo_size'][0]}×{st['photo_size'][1]}; load average "
        f"{', '.join(fmt(x) for x in st['load_average'])}:", "",
        table(["case", "switched off", "abs(Δη)", "SE", "within 2 SE", "status", "renders",
               "seconds"],
              [[c["case"], r["off"], r["error"], r["stderr"], r["within_2se"], r["status"],
                r["renders"], r["seconds"]] for c in st["cases"] for r in c["rows"]]), ""]
    return "\n".join([
        "## 6. Fitting",
        "",
        f"Renders and wall time until η first lies within {reach:g} of the truth (warm, in "
        f"process): `{e['scene']}` {e['size'][0]}×{e['size'][1]}, a noise-free {e['spp']}-spp "
        f"render fitted by the same model from η₀ = {e['start']}; a fit that has reached "
        f"is stopped {tail} later (status `stopped`: the final columns are those at the "
        f"stop):",
        "",
        table(head, rows(e["runs"])),
        "",
        f"Joint fit of {', '.join(j['params'])} ({j['scene']}, {j['size'][0]}×{j['size'][1]}, "
        f"noise-free {j['spp']} spp, start η 1.48, centre off by 1 % and 2 % of the radius, "
        f"radius 1 % large); {ad}:",
        "",
        table(head, rows(j["runs"])),
        "",
        f"Speed on a {w}×{h} stock-Mitsuba JPEG, η and a free exposure, 16-spp "
        "model; seconds"
        + (f", the fastest of {speed_runs} runs (*all runs*: each run's)" if speed_runs > 1
           else "") + ", with the split of the fit's own time:",
        "",
        table(["fit", "seconds", "all runs", "target", "met", "imports", "compile",
               "renders", "solver", "renders made"], speed_rows),
        "",
        f"Basin: final η from up to {len(basin['starts'])} starts η₀ in "
        f"[{min(basin['starts']):g}, {max(basin['starts']):g}] (column *starts*), "
        "noise-free refract.cfg, "
        f"1 spp; converged within 1e-3. "
        f"The default (lm/fd) converges from every start: "
        f"{fmt(basin['default_converges_everywhere'])}.",
        "",
        table(["solver / Jacobian", "converged", "starts", "largest abs(Δη)"], basin_rows),
        "",
        "Noise: η's error against the target's noise, with the reported SE:",
        "",
        table(["σ (linear)", "target", "RMS error", "mean reported SE", "within 2 SE"],
              noise_rows),
        "",
        *stage_blocks,
    ])
