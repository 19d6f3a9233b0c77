"""Compare verdicts (``rtfit bench compare``): false alarms where the optics agree, and power.

``rtfit compare`` renders a scene with the course integrator and with Mitsuba's
stock path tracer and judges each pair ("agree within noise", "differs by less
than X at N edge pixels", "differs, materially"; :mod:`rtfit._compare_stats`).
Only "differs, materially" fails a pair expected to agree. Measured here:

* **false alarms**: scenes whose optics agree on both sides: specular-only scenes
  (an emissive checker backdrop, glass and mirror balls, a background colour) with
  η 1.2–2.0, other radii, camera positions, checker sizes, backgrounds and
  glass/mirror mixes, and the three course scenes. A scene is a false alarm when
  a pair expected to agree differs materially (``report.ok`` false). Every scene
  is compared with both secondary-ray offsets (``ray_offset`` relative and
  mitsuba). The stock render's two halves (the report's noise calibration: the
  same estimator twice) measure the statistics' own false-alarm rate;
* **power**: scenes whose optics truly differ (a stock side with another η or
  another mirror kr; Schlick against exact Fresnel where grazing and
  near-critical angles fill much of the image): the pair must differ materially.

Images are small (:data:`SIZE`, :data:`SPP` spp in :data:`BATCHES` batches) and
the report's explanation experiments are skipped.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Any

from rtfit.benchmarks import _measure, finish, fmt, machine_info, pyplot, record, table

SIZE = (80, 60)
SPP = 64
BATCHES = 16
RAY_OFFSETS = ("relative", "mitsuba")
COURSE_SCENES = ("reflect.cfg", "refract.cfg", "crosscheck.cfg")
TARGET_FALSE_ALARM_RATE = 0.05

_HEADER = """camera eye {eye} lookat 0 0 0 up 0 1 0 fovy {fovy}
background {background}
max_depth 8
material backdrop emissive radiance 0.9 0.9 0.9 radiance2 {radiance2} check_size {check}
material glass specular_refraction eta {eta}
material glass2 specular_refraction eta {eta2}
material mirror perfect_specular kr {kr}
quad corner -6 -4.5 -3 edge1 12 0 0 edge2 0 9 0 material backdrop
"""

_BASE = {"eye": "0 0.3 6", "fovy": 40, "background": "0.6 0.4 0.2",
         "radiance2": "0.1 0.15 0.5", "check": 0.5, "eta": 1.5, "eta2": 1.33,
         "kr": "0.8 0.8 0.8"}
_BALL = "sphere center {x} {y} {z} radius {r} material {m}\n"


def _scene(objects: list[tuple[float, float, float, float, str]], **header: Any) -> str:
    text = "image 80 60\n" + _HEADER.format(**{**_BASE, **header})
    return text + "".join(_BALL.format(x=x, y=y, z=z, r=r, m=m) for x, y, z, r, m in objects)


GLASS = [(0.0, 0.0, 0.0, 1.2, "glass")]

#: Specular-only scenes whose optics agree on both sides: name -> (description, cfg text).
AGREE_SCENES: dict[str, tuple[str, str]] = {
    **{f"ball_eta_{eta:g}": (f"one glass ball, eta {eta:g}", _scene(GLASS, eta=eta))
       for eta in (1.2, 1.33, 1.5, 1.7, 2.0)},
    **{f"ball_radius_{r:g}": (f"one glass ball of radius {r:g}",
                              _scene([(0.0, 0.0, 0.0, r, "glass")]))
       for r in (0.8, 1.5)},
    "camera_high": ("one glass ball seen from above", _scene(GLASS, eye="0 3.5 5")),
    "camera_side": ("one glass ball seen from the side", _scene(GLASS, eye="3.5 0.5 4.5")),
    "camera_close": ("one glass ball filling the view", _scene(GLASS, eye="0 0.2 3.2")),
    "camera_wide": ("one glass ball, wide angle", _scene(GLASS, fovy=70)),
    "checker_fine": ("fine checker behind a glass ball", _scene(GLASS, check=0.2)),
    "checker_coarse": ("coarse checker behind a glass ball", _scene(GLASS, check=1.5)),
    "background_black": ("black background", _scene(GLASS, background="0 0 0")),
    "background_bright": ("bright background", _scene(GLASS, background="1.5 1.5 1.5")),
    "glass_and_mirror": ("glass ball and mirror ball",
                         _scene([(-1.1, 0.0, 0.0, 1.0, "glass"), (1.2, 0.0, 0.0, 0.9, "mirror")])),
    "two_glasses": ("glass (1.5) and water (1.33) balls",
                    _scene([(-1.1, 0.0, 0.0, 1.0, "glass"), (1.2, 0.0, 0.5, 0.9, "glass2")])),
    "glass_before_mirror": ("glass ball before a large mirror ball",
                            _scene([(0.0, -0.3, 1.5, 0.7, "glass"),
                                    (0.0, 0.3, -1.5, 1.6, "mirror")])),
    "nested_view": ("glass ball seen in a mirror ball",
                    _scene([(-1.5, 0.0, -0.5, 0.8, "glass"), (1.0, 0.0, 0.5, 1.0, "mirror")],
                           eye="1.5 0.5 6")),
    "three_balls": ("glass balls of eta 2.0 and 1.2 and a tinted mirror ball in a row",
                    _scene([(-2.2, 0.0, 0.0, 0.9, "glass"), (0.0, 0.0, 0.0, 0.9, "glass2"),
                            (2.2, 0.0, 0.0, 0.9, "mirror")], eta=2.0, eta2=1.2,
                           kr="0.9 0.85 0.7")),
    "dense_glass_mirror": ("high-index glass beside a tinted mirror",
                           _scene([(-1.0, 0.2, 0.0, 1.1, "glass"), (1.3, -0.3, 0.6, 0.7, "mirror")],
                                  eta=1.9, kr="0.6 0.7 0.9")),
}

#: Scenes whose optics differ: name -> (description, cfg text, stock-side change, pair).
POWER_SCENES: dict[str, tuple[str, str, dict[str, Any], tuple[str, str]]] = {
    "eta_plus_0.05": ("one glass ball, the stock side's eta 1.55 instead of 1.5",
                      _scene(GLASS), {"eta": 0.05}, ("course_exact", "stock_dielectric")),
    "eta_plus_0.02": ("one glass ball, the stock side's eta 1.52 instead of 1.5",
                      _scene(GLASS), {"eta": 0.02}, ("course_exact", "stock_dielectric")),
    "eta_minus_0.02_pair": ("glass and mirror balls, the stock side's eta 1.48",
                            _scene([(-1.1, 0.0, 0.0, 1.0, "glass"),
                                    (1.2, 0.0, 0.0, 0.9, "mirror")]),
                            {"eta": -0.02}, ("course_exact", "stock_dielectric")),
    "mirror_kr_0.75": ("glass and mirror balls, the stock side's mirror kr 0.75 instead of 0.8",
                       _scene([(-1.1, 0.0, 0.0, 1.0, "glass"), (1.2, 0.0, 0.0, 0.9, "mirror")]),
                       {"kr": 0.75}, ("course_exact", "stock_dielectric")),
    "schlick_grazing": ("Schlick against exact Fresnel: a dense glass ball filling the view",
                        _scene(GLASS, eta=2.0, eye="0 0.2 3.2"), {},
                        ("course_schlick", "stock_dielectric")),
    "schlick_close_glass": ("Schlick against exact Fresnel: an eta 1.5 ball filling the view",
                            _scene(GLASS, eye="0 0.2 3.2"), {},
                            ("course_schlick", "stock_dielectric")),
}

QUICK_AGREE = ("ball_eta_1.5", "glass_and_mirror")
QUICK_POWER = ("eta_plus_0.05",)


def _changed(scene: Any, change: dict[str, Any]) -> Any:
    """``scene`` with every glass's eta shifted by change["eta"] and every mirror's kr set to
    change["kr"]."""
    from rtfit import scene as sc

    mats = []
    for m in scene.materials:
        if "eta" in change and isinstance(m, sc.SpecularRefraction):
            m = dataclasses.replace(m, eta=m.eta + change["eta"])
        if "kr" in change and isinstance(m, sc.PerfectSpecular):
            m = dataclasses.replace(m, kr=(change["kr"],) * 3)
        mats.append(m)
    return dataclasses.replace(scene, materials=tuple(mats))


def _pair_summary(p: dict[str, Any]) -> dict[str, Any]:
    keys = ("a", "b", "expected", "verdict", "difference", "as_expected", "kind", "mean_diff",
            "relative_mean_diff", "t_mean", "mean_threshold", "rmse", "max_abs_diff",
            "fraction_abs_z_gt_3", "bound_fraction_abs_z_gt_3")
    out = {k: p.get(k) for k in keys}
    tests = p.get("tests")
    if tests:
        out["count_abs_z_gt_3"] = tests["count_abs_z_gt_3"]
        out["count_bound"] = tests["count_bound"]
        out["extreme_pixels"] = tests["extreme_pixels"]
    d = p.get("differing_pixels")
    out["differing_pixels"] = None if d is None else {
        k: d[k] for k in ("count", "fraction", "on_edges", "edge_share", "max_abs_diff",
                          "relative_image_effect", "bbox_xywh")}
    return out


def _compare(scene: Any, *, size: tuple[int, int], spp: int, batches: int, ray_offset: str,
             stock_scene: Any = None) -> tuple[Any, float]:
    from rtfit.comparison import compare

    t0 = time.perf_counter()
    report = compare(scene, spp=spp, batches=batches, size=size, experiments=False,
                     allow_no_glass=True, stock_scene=stock_scene, ray_offset=ray_offset)
    return report, time.perf_counter() - t0


def _agree_row(name: str, description: str, scene: Any, course: bool, ray_offset: str,
               settings: dict[str, Any]) -> dict[str, Any]:
    report, seconds = _compare(scene, ray_offset=ray_offset, **settings)
    pairs = [_pair_summary(p) for p in report.pairs]
    calib = report.noise_calibration
    row = {"scene": name, "description": description, "course_scene": course,
           "ray_offset": ray_offset, "scene_kind": report.settings["scene_kind"],
           "seconds": seconds, "ok": report.ok, "false_alarm": not report.ok,
           "localised": report.localised, "surprises": report.surprises,
           "edge_fraction": report.settings["edge_pixels"]["fraction"], "pairs": pairs,
           "calibration": {"verdict": calib.get("verdict"), "difference": calib.get("difference"),
                           "t_mean": calib.get("t_mean"),
                           "count_abs_z_gt_3": (calib.get("tests") or {}).get("count_abs_z_gt_3"),
                           "count_bound": (calib.get("tests") or {}).get("count_bound")}}
    verdicts = "; ".join(f"{p['a']}/{p['b']}: {p['verdict']}" for p in pairs
                         if p["expected"] == "agree")
    print(f"   {name} ({ray_offset}): {'ok' if report.ok else 'FALSE ALARM'} in {seconds:.1f} s; "
          f"{verdicts or 'no pair expected to agree'}", flush=True)
    return row


def _power_row(name: str, description: str, scene: Any, change: dict[str, Any],
               pair: tuple[str, str], settings: dict[str, Any]) -> dict[str, Any]:
    stock = _changed(scene, change) if change else None
    report, seconds = _compare(scene, ray_offset="relative", stock_scene=stock, **settings)
    p = _pair_summary(report.pair(*pair))
    detected = p["difference"] == "material"
    print(f"   {name}: {p['a']}/{p['b']}: {p['verdict']} ({'detected' if detected else 'MISSED'})",
          flush=True)
    return {"scene": name, "description": description, "stock_change": change,
            "seconds": seconds, "pair": p, "detected": detected}


def run(out_dir: pathlib.Path, quick: bool = False) -> dict[str, Any]:
    from rtfit import cfg

    settings = ({"size": (32, 24), "spp": 16, "batches": 4} if quick else
                {"size": SIZE, "spp": SPP, "batches": BATCHES})
    data: dict[str, Any] = {
        "benchmark": "compare", "quick": quick, "machine": machine_info(),
        "settings": {"size": list(settings["size"]), "spp": settings["spp"],
                     "batches": settings["batches"], "experiments": False,
                     "ray_offsets": list(RAY_OFFSETS)},
        "thresholds": _thresholds()}
    t0 = time.perf_counter()
    agree = []
    names = QUICK_AGREE if quick else tuple(AGREE_SCENES)
    course = COURSE_SCENES[2:] if quick else COURSE_SCENES
    for offset in RAY_OFFSETS:
        for name in names:
            description, text = AGREE_SCENES[name]
            scene = cfg.parse_cfg(text, f"{name}.cfg")
            agree.append(_agree_row(name, description, scene, False, offset, settings))
        for name in course:
            scene = cfg.load_cfg(_measure.SCENES / name)
            agree.append(_agree_row(name, f"course scene scenes/{name}", scene, True, offset,
                                    settings))
    power = []
    for name in QUICK_POWER if quick else tuple(POWER_SCENES):
        description, text, change, pair = POWER_SCENES[name]
        power.append(_power_row(name, description, cfg.parse_cfg(text, f"{name}.cfg"), change,
                                pair, settings))
    data["agree"], data["power"] = agree, power
    data["seconds"] = time.perf_counter() - t0
    data["summary"] = _summarise(agree, power)
    return record(out_dir, "compare", data, chart)


def _thresholds() -> dict[str, Any]:
    from rtfit import _compare_stats as cs

    return {"alpha_mean": cs.ALPHA_MEAN, "alpha_count": cs.ALPHA_COUNT,
            "alpha_extremes": cs.ALPHA_EXTREMES, "fdr_map": cs.FDR_MAP,
            "material_effect": cs.MATERIAL_EFFECT, "max_local_fraction": cs.MAX_LOCAL_FRACTION,
            "min_edge_share": cs.MIN_EDGE_SHARE, "edge_step": cs.EDGE_STEP}


def _summarise(agree: list[dict[str, Any]], power: list[dict[str, Any]]) -> dict[str, Any]:
    by_offset: dict[str, Any] = {}
    for offset in RAY_OFFSETS:
        rows = [r for r in agree if r["ray_offset"] == offset]
        if not rows:
            continue
        pairs = [p for r in rows for p in r["pairs"] if p["expected"] == "agree"]
        calib = [r["calibration"] for r in rows if r["calibration"]["verdict"] is not None]
        by_offset[offset] = {
            "scenes": len(rows),
            "false_alarms": sum(r["false_alarm"] for r in rows),
            "false_alarm_rate": sum(r["false_alarm"] for r in rows) / len(rows),
            "course_scene_false_alarms": sum(r["false_alarm"] for r in rows if r["course_scene"]),
            "agree_pairs": len(pairs),
            "pairs_agree_within_noise": sum(p["difference"] == "none" for p in pairs),
            "pairs_localised": sum(p["difference"] == "localised" for p in pairs),
            "pairs_small_shift": sum(p["difference"] == "small" for p in pairs),
            "pairs_material": sum(p["difference"] == "material" for p in pairs),
            "calibrations": len(calib),
            "calibration_false_alarms": sum(c["difference"] != "none" for c in calib),
        }
    detected = sum(r["detected"] for r in power)
    relative = by_offset.get("relative", {})
    return {"by_ray_offset": by_offset,
            "power_scenes": len(power), "power_detected": detected,
            "targets": {
                "false_alarm_rate": {
                    "value": max(v["false_alarm_rate"] for v in by_offset.values()),
                    "target": TARGET_FALSE_ALARM_RATE,
                    "met": all(v["false_alarm_rate"] <= TARGET_FALSE_ALARM_RATE
                               for v in by_offset.values())},
                "course_scene_false_alarms": {
                    "value": sum(v["course_scene_false_alarms"] for v in by_offset.values()),
                    "target": 0,
                    "met": all(v["course_scene_false_alarms"] == 0 for v in by_offset.values())},
                "power": {"value": detected, "target": len(power), "met": detected == len(power)},
                "calibration_false_alarm_rate": {
                    "value": (relative.get("calibration_false_alarms", 0)
                              / max(relative.get("calibrations", 0), 1)),
                    "target": TARGET_FALSE_ALARM_RATE,
                    "met": relative.get("calibration_false_alarms", 0)
                    <= TARGET_FALSE_ALARM_RATE * relative.get("calibrations", 0)},
            }}


_COLOURS = {"none": "tab:green", "localised": "tab:orange", "small": "tab:olive",
            "material": "tab:red"}


def chart(data: dict[str, Any], path: pathlib.Path) -> None:
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 4.8))
    rows = [r for r in data["agree"] if r["ray_offset"] == "relative"]
    labels = []
    for i, r in enumerate(rows):
        for j, p in enumerate(q for q in r["pairs"] if q["kind"] == "stochastic"
                              and q["expected"] == "agree"):
            ratio = (p["count_abs_z_gt_3"] / max(p["count_bound"], 1)
                     if p.get("count_bound") is not None else 0.0)
            a.bar(i + 0.4 * j - 0.2, ratio, width=0.38, color=_COLOURS[p["difference"]])
        labels.append(r["scene"])
    a.axhline(1.0, color="black", lw=0.8, ls="--", label="count bound (binomial 0.99)")
    a.set_xticks(range(len(labels)), labels, rotation=75, fontsize=6)
    a.set_ylabel("|z| > 3 pixels / bound")
    a.set_title("optics agree: integrator pairs (exact, Schlick); colour = verdict", fontsize=9)
    for kind, colour in _COLOURS.items():
        a.bar([0], [0], color=colour, label={"none": "agree within noise",
                                             "localised": "differs locally",
                                             "small": "small mean shift",
                                             "material": "differs, materially"}[kind])
    thr = data["thresholds"]["material_effect"]
    for r in data["power"]:
        p = r["pair"]
        d = p["differing_pixels"] or {}
        b.scatter([max(abs(p["t_mean"] or 0.0), 1e-2)],
                  [max(d.get("relative_image_effect", 0.0), 1e-6)],
                  color=_COLOURS[p["difference"]], s=30)
        b.annotate(r["scene"], (max(abs(p["t_mean"] or 0.0), 1e-2),
                                max(d.get("relative_image_effect", 0.0), 1e-6)),
                   fontsize=6, xytext=(3, 2), textcoords="offset points")
    b.axhline(thr, color="black", lw=0.8, ls="--", label="material threshold")
    b.set_xscale("log")
    b.set_yscale("log")
    b.set_xlabel("|t_mean| (image mean difference in SE)")
    b.set_ylabel("image-level effect of the differing pixels / image mean (0 drawn at 1e-6)")
    b.set_title("optics differ: the verdict must be material", fontsize=9)
    finish(fig, path, [a, b])


def summary(data: dict[str, Any]) -> str:
    s = data["summary"]
    st = data["settings"]
    w, h = st["size"]
    rows = [[off, v["scenes"], v["false_alarms"], v["false_alarm_rate"],
             v["course_scene_false_alarms"], v["pairs_agree_within_noise"], v["pairs_localised"],
             v["pairs_small_shift"], v["pairs_material"],
             f"{v['calibration_false_alarms']} of {v['calibrations']}"]
            for off, v in sorted(s["by_ray_offset"].items(),
                                 key=lambda item: RAY_OFFSETS.index(item[0]))]
    t = s["targets"]
    targets = [[name.replace("_", " "), t[name]["value"], t[name]["target"],
                "met" if t[name]["met"] else "NOT met"] for name in t]
    scenes = []
    for r in data["agree"]:
        if r["ray_offset"] != "relative":
            continue
        main = next((p for p in r["pairs"] if p["a"] == "course_exact"
                     and p["b"] == "stock_dielectric"), None)
        scenes.append([r["scene"], r["scene_kind"].replace("_", " "),
                       main["verdict"] if main else None, main["t_mean"] if main else None,
                       (f"{main['count_abs_z_gt_3']} / {main['count_bound']}"
                        if main and main.get("count_bound") is not None else None),
                       "ok" if r["ok"] else "FALSE ALARM"])
    power = [[r["scene"], f"{r['pair']['a']} / {r['pair']['b']}", r["pair"]["verdict"],
              r["pair"]["t_mean"], (r["pair"]["differing_pixels"] or {}).get("count"),
              (r["pair"]["differing_pixels"] or {}).get("relative_image_effect"),
              "detected" if r["detected"] else "MISSED"] for r in data["power"]]
    return "\n".join([
        "## 10. Compare verdicts", "",
        f"`rtfit compare` on scenes whose optics agree on both sides (specular-only scenes "
        f"with η 1.2–2.0, other radii, camera positions, checkers, backgrounds and "
        f"glass/mirror mixes, and the three course scenes) and on scenes whose optics differ; "
        f"{w}×{h}, {st['spp']} spp in {st['batches']} batches, no experiments "
        f"({fmt(data['seconds'])} s in all). A false alarm is a scene where a pair expected "
        "to agree differs materially; the calibration is the stock render's two halves "
        "judged by the same rule (any difference found is a false alarm of the statistics).",
        "",
        table(["ray offset", "scenes", "false alarms", "rate", "course scenes", "pairs agree",
               "pairs localised", "pairs small shift", "pairs material",
               "calibration false alarms"], rows), "",
        table(["target", "measured", "target", "status"], targets), "",
        "Per scene (ray offset relative; course exact vs stock dielectric; in the lit course "
        "scenes that pair is informational, the path tracer lighting them globally, and the "
        "pairs expected to agree are the Fresnel pairs):", "",
        table(["scene", "kind", "verdict", "t_mean", "pixels with z beyond 3 / bound",
               "scene verdict"],
              scenes), "",
        "Optics that differ (power):", "",
        table(["scene", "pair", "verdict", "t_mean", "differing pixels",
               "image-level effect / mean", "result"], power)])
