"""Diagnosis (``rtfit bench diagnose``): which mistakes ``rtfit diagnose`` names, and how fast.

* **Accuracy**: on ``scenes/reflect.cfg``, ``scenes/refract.cfg`` and a scene of this
  benchmark's own (:data:`OWN_SCENE`: a glass prism, a mirror ball, an inverse-square
  and a directional light, a wide image), at :data:`ACCURACY_SIZE`, images made by the
  C++ reference program's mistakes build: every catalogued mistake alone, and every pair
  of mistakes that both change the scene's render (pairs that rtfit or the C++ program
  refuses are skipped and counted; acne, judged by the pattern of the pixels it
  changes, :data:`~rtfit.integrator.mistakes.BY_PATTERN`, is paired with each of the
  others). A case
  is right when its ids are the named explanation or one of those that tie with it
  (:attr:`~rtfit.diagnosis.Diagnosis.ties`, counted); a single whose render agrees with
  the course rules' at
  :data:`~rtfit.diagnosis.MIN_AGREEING` of the pixels (it changes nothing, or fewer
  pixels than the agreement lets differ) is right when the image is called a match, and
  a pair with such a mistake also when the other one is named alone. A
  miss whose named explanation's C++ image agrees with the case's in the same way
  (float64: the two give the same image) is marked indistinguishable.
  The correct image must match, and an image of another course scene be unrelated.
  Each scene's images are one batch (:func:`rtfit.diagnose` with a list).
* **Speed**: a teacher's batch of :data:`BATCH` 8-bit PNGs of ``scenes/refract.cfg`` at
  its own size (10 correct, 16 with one mistake, 4 with two), diagnosed by one whole
  ``rtfit diagnose IMAGE... SCENE.cfg`` process: its wall time against
  :data:`TARGET_SECONDS`, and from its ``--json`` array the seconds spent rendering and
  the rest of the diagnoses (comparisons, path classes' counts, maps); for scale, one
  two-mistake image alone in its own process.
"""

from __future__ import annotations

import dataclasses
import itertools
import pathlib
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

from rtfit.benchmarks import _measure, finish, fmt, machine_info, pyplot, record, table

COURSE_SCENES = ("reflect.cfg", "refract.cfg")
#: The scene whose image each scene's "another scene" case shows.
OTHER = {"reflect.cfg": "refract.cfg", "refract.cfg": "reflect.cfg", "own": "refract.cfg"}
ACCURACY_SIZE = (160, 120)
QUICK_SIZE = (40, 30)
#: The mistakes tried in --quick (the diagnosis too tries only these).
QUICK_IDS = ("camera-handedness", "eta-not-inverted", "mirror-sign")
SPEED_SCENE = "refract.cfg"
BATCH = {"correct": 10, "single": 16, "pair": 4}
QUICK_BATCH = {"correct": 1, "single": 1, "pair": 1}
QUICK_SPEED_SIZE = (64, 48)
#: The speed batch's pairs (each mistake changes refract.cfg).
SPEED_PAIRS = (("eta-not-inverted", "glass-no-shadow"), ("fresnel-swapped", "ambient-per-light"),
               ("mirror-sign", "fov-axis"), ("schlick-wrong-r0", "camera-handedness"))
TARGET_SECONDS = 60.0

#: The benchmark's own scene (no test renders it).
OWN_SCENE = """image 160 100
camera eye -1.2 2.3 7.8 lookat 0.2 0.8 0 up 0 1 0 fovy 42
background 0.25 0.2 0.3
ambient 0.08 0.08 0.08
max_depth 6
light point position 3 6 4 intensity 40 40 38 falloff inverse_square
light directional direction 1 -2 -0.5 intensity 0.4 0.4 0.45
material floor diffuse kd 0.85 0.8 0.7 kd2 0.2 0.25 0.3 check_size 0.8
material teal blinn_phong kd 0.1 0.5 0.5 ks 0.5 0.5 0.5 shininess 30
material mirror perfect_specular kr 0.9 0.85 0.8
material glass specular_refraction eta 1.6
plane point 0 0 0 normal 0 1 0 material floor
quad corner -1 0.01 1 edge1 2 0 0 edge2 0 1.8 0 material glass
quad corner -1 0.01 -1 edge1 0 0 2 edge2 0 1.8 0 material glass
quad corner 1 0.01 1 edge1 -2 0 -2 edge2 0 1.8 0 material glass
triangle v0 -1 1.81 1 v1 1 1.81 1 v2 -1 1.81 -1 material glass
triangle v0 -1 0.01 1 v1 -1 0.01 -1 v2 1 0.01 1 material glass
sphere center 2.4 0.9 -0.8 radius 0.9 material mirror
sphere center -2.6 0.6 0.8 radius 0.6 material teal
"""


def _scene(name: str, size: tuple[int, int]) -> Any:
    from rtfit.cfg import load_cfg, parse_cfg

    scene = parse_cfg(OWN_SCENE) if name == "own" else load_cfg(_measure.SCENES / name)
    return dataclasses.replace(scene, image=dataclasses.replace(
        scene.image, width=size[0], height=size[1]))


def _agree(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two renders agree at MIN_AGREEING of the pixels, within TOLERANCE."""
    from rtfit.diagnosis import MIN_AGREEING, TOLERANCE

    with np.errstate(invalid="ignore"):
        close = (np.abs(a - b) <= TOLERANCE) | (np.isnan(a) & np.isnan(b))
    return bool(close.all(axis=-1).mean() >= MIN_AGREEING)


def scene_accuracy(name: str, quick: bool) -> dict[str, Any]:
    """Every case of one scene, diagnosed as one batch."""
    from rtfit import reference
    from rtfit.diagnosis import Variants, diagnose
    from rtfit.errors import RtfitError
    from rtfit.integrator import mistakes as catalogue

    size = QUICK_SIZE if quick else ACCURACY_SIZE
    scene = _scene(name, size)
    ids = QUICK_IDS if quick else catalogue.IDS
    variants = Variants(scene, "schlick")
    changing = [m for m in ids if variants.changes((m,))]
    cases: list[tuple[str, tuple[str, ...]]] = [("correct", ()), ("other", ())]
    cases += [("single", (m,)) for m in ids]
    refused: list[list[str]] = []
    t0 = time.perf_counter()
    images = [reference.run(scene), reference.run(_scene(OTHER[name], size))]
    for m in ids:
        images.append(reference.run(scene, mistakes=(m,)))
    paired = [m for m in changing if m not in catalogue.BY_PATTERN]
    with_pattern = [tuple(sorted((p, m))) for p in changing if p in catalogue.BY_PATTERN
                    for m in paired]
    for pair in [*itertools.combinations(paired, 2), *with_pattern]:
        try:
            variants.render(pair)
            image = reference.run(scene, mistakes=pair)
        except (RtfitError, ValueError):
            refused.append(list(pair))
            continue
        cases.append(("pair", pair))
        images.append(image)
    cxx_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    results = diagnose(images, scene, mistakes=ids)
    seconds = time.perf_counter() - t0
    rows = []
    # A single is visible when its render differs from the course rules' at more pixels
    # than the agreement allows (a change below that is a match, by design).
    shown = {m for m in changing if not _agree(variants.render((m,)), variants.render())}
    for (kind, made), d, image in zip(cases, results, images, strict=True):
        visible = kind == "pair" or (kind == "single" and made[0] in shown)
        if kind == "correct" or (kind == "single" and not visible):
            right = d.verdict == "matches"
        elif kind == "other":
            right = d.verdict == "unrelated"
        else:
            named = [set(e) for e in d.explanations]
            # a pair with a mistake that alone shows at too few pixels: or the other alone
            right = set(made) in named or (kind == "pair" and bool(set(made) - shown)
                                           and set(made) & shown in named)
        row = {"kind": kind, "mistakes": list(made), "visible": visible, "verdict": d.verdict,
               "named": list(d.mistakes), "ties": [list(t) for t in d.ties],
               "possible": [list(t) for t in d.possible], "right": right,
               "tied": right and bool(d.ties), "explained": d.explained}
        if not right and kind == "pair" and d.verdict == "mistakes":
            row["indistinguishable"] = _agree(reference.run(scene, mistakes=d.mistakes),
                                              image)
        rows.append(row)
        if not right:
            print(f"   {name}: {kind} {'+'.join(made) or '-'} called {d.verdict} "
                  f"{'+'.join(d.mistakes)}", flush=True)

    def score(kind: str, visible: bool = True) -> list[int]:
        picked = [r for r in rows if r["kind"] == kind and r["visible"] == visible]
        return [sum(r["right"] for r in picked), len(picked)]

    def score_pattern(rows: list[dict[str, Any]]) -> list[int]:
        picked = [r for r in rows if r["kind"] == "pair"
                  and set(r["mistakes"]) & catalogue.BY_PATTERN]
        return [sum(r["right"] for r in picked), len(picked)]

    def tied(kind: str) -> int:
        return sum(r["tied"] for r in rows if r["kind"] == kind and r["visible"])

    out = {"scene": name, "size": list(size), "images": len(rows),
           "singles": score("single"), "invisible_singles": score("single", False),
           "pairs": score("pair"), "pairs_tied": tied("pair"), "singles_tied": tied("single"),
           "pairs_refused": refused, "by_pattern": sorted(catalogue.BY_PATTERN & set(ids)),
           "pattern_pairs": score_pattern(rows),
           "correct_matches": rows[0]["right"], "other_unrelated": rows[1]["right"],
           "misses": [r for r in rows if not r["right"]], "cases": rows,
           "cxx_seconds": cxx_seconds, "diagnose_seconds": seconds,
           "renders": sum(d.renders for d in results)}
    print(f"   {name} {size[0]}x{size[1]}: singles {out['singles']}, pairs {out['pairs']} "
          f"({out['pairs_tied']} among ties; {len(rows)} images in {seconds:.1f} s)",
          flush=True)
    return out


def _batch_cases(batch: dict[str, int], changing: list[str]) -> list[tuple[str, ...]]:
    """The batch's mistakes: none, then the ``changing`` ones in turn, then pairs."""
    singles = list(itertools.islice(itertools.cycle(changing), batch["single"]))
    pairs = [p for p in (*SPEED_PAIRS, *itertools.combinations(changing, 2))
             if set(p) <= set(changing)][:batch["pair"]]
    return [()] * batch["correct"] + [(m,) for m in singles] + list(pairs)


def _process(args: list[str], json_path: pathlib.Path) -> tuple[float, list[dict[str, Any]]]:
    """Wall seconds of one ``rtfit diagnose`` process, and its --json diagnoses."""
    import json

    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "rtfit.cli", "diagnose", *args,
                           "--json", str(json_path), "-q"], capture_output=True, text=True,
                          cwd=str(_measure.ROOT), timeout=900)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 3):
        raise RuntimeError(f"rtfit diagnose failed: {proc.stderr.strip()}")
    data = json.loads(json_path.read_text(encoding="utf-8"))
    return wall, data if isinstance(data, list) else [data]


def speed(quick: bool) -> dict[str, Any]:
    """A teacher's batch of PNGs, one whole ``rtfit diagnose`` process."""
    from rtfit import _atomic, reference
    from rtfit.cfg import dump_cfg, load_cfg
    from rtfit.diagnosis import Variants
    from rtfit.imageio import write_image

    scene = load_cfg(_measure.SCENES / SPEED_SCENE)
    if quick:
        scene = _scene(SPEED_SCENE, QUICK_SPEED_SIZE)
    w, h = scene.image.width, scene.image.height
    batch = QUICK_BATCH if quick else BATCH
    ids = QUICK_IDS if quick else None
    from rtfit.integrator import mistakes as catalogue

    probe = Variants(_scene(SPEED_SCENE, QUICK_SIZE if quick else ACCURACY_SIZE),
                     "schlick")  # which mistakes show
    shown = [m for m in (ids or catalogue.IDS) if probe.changes((m,))
             and not _agree(probe.render((m,)), probe.render())]
    cases = _batch_cases(batch, shown)
    with tempfile.TemporaryDirectory(prefix="rtfit-bench-diagnose-") as tmp:
        d = pathlib.Path(tmp)
        cfg = d / SPEED_SCENE
        cfg.write_text(dump_cfg(scene), encoding="utf-8")
        made: dict[tuple[str, ...], np.ndarray] = {}
        paths = []
        for i, case in enumerate(cases, start=1):
            if case not in made:
                made[case] = reference.run(scene, mistakes=case)
            path = d / f"student{i:02d}.png"
            with _atomic.independent():  # read by the process below, not a result
                write_image(path, made[case])  # the course's linear codes
            paths.append(path)
        wall, diagnoses = _process([*map(str, paths), str(cfg)], d / "batch.json")
        pair_path = paths[-1]
        alone_wall, _ = _process([str(pair_path), str(cfg)], d / "alone.json")
    misses = [{"mistakes": list(c), "verdict": dg["verdict"], "named": dg["mistakes"]}
              for c, dg in zip(cases, diagnoses, strict=True)
              if dg["verdict"] != ("mistakes" if c else "matches")
              or set(dg["mistakes"]) != set(c)]
    right = len(cases) - len(misses)
    diagnosing = sum(dg["seconds"] for dg in diagnoses)
    rendering = sum(dg["render_seconds"] for dg in diagnoses)
    out = {"scene": SPEED_SCENE, "size": [w, h], "images": len(cases),
           "correct": batch["correct"], "single": batch["single"],
           "pair": len(cases) - batch["correct"] - batch["single"], "named_right": right,
           "misses": misses,
           "wall_s": wall, "diagnose_s": diagnosing, "render_s": rendering,
           "comparison_s": diagnosing - rendering, "startup_and_reading_s": wall - diagnosing,
           "renders": sum(dg["renders"] for dg in diagnoses),
           "per_image_s": wall / len(cases), "pair_alone_wall_s": alone_wall,
           "target_s": TARGET_SECONDS, "met": wall < TARGET_SECONDS}
    print(f"   batch of {len(cases)} at {w}x{h}: {wall:.1f} s ({rendering:.1f} s rendering, "
          f"{diagnosing - rendering:.1f} s comparing); one pair image alone {alone_wall:.1f} s",
          flush=True)
    return out


def run(out_dir: pathlib.Path, quick: bool = False) -> dict[str, Any]:
    from rtfit import reference

    reference.build(mistakes=True)
    reference.build()
    data = {"benchmark": "diagnose", "quick": quick, "machine": machine_info(),
            "fresnel": "schlick",
            "accuracy": [scene_accuracy(name, quick) for name in (*COURSE_SCENES, "own")],
            "speed": speed(quick)}
    return record(out_dir, "diagnose", data, chart)


def chart(data: dict[str, Any], path: pathlib.Path) -> None:
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [3, 2]})
    names = [s["scene"] for s in data["accuracy"]]
    x = np.arange(len(names))
    for k, (key, label) in enumerate((("singles", "one mistake"), ("pairs", "two mistakes"))):
        shares = [s[key][0] / s[key][1] if s[key][1] else 0.0 for s in data["accuracy"]]
        bars = a.bar(x + (k - 0.5) * 0.38, shares, 0.38, label=label)
        for bar, s in zip(bars, data["accuracy"], strict=True):
            a.annotate(f"{s[key][0]}/{s[key][1]}", (bar.get_x() + bar.get_width() / 2,
                                                    bar.get_height()),
                       ha="center", va="bottom", fontsize=7)
    a.set_xticks(x, names)
    a.set_ylim(0, 1.12)
    a.set_ylabel("share named right")
    w, h = data["accuracy"][0]["size"]
    a.set_title(f"accuracy ({w}×{h}, C++ mistakes build)", fontsize=10)
    s = data["speed"]
    parts = (("rendering", s["render_s"]), ("comparing", s["comparison_s"]),
             ("start-up, reading", s["startup_and_reading_s"]))
    bottom = 0.0
    for label, value in parts:
        b.bar([0], [value], 0.5, bottom=bottom, label=label)
        bottom += value
    b.bar([1], [s["pair_alone_wall_s"]], 0.5, color="tab:grey", label="one image alone")
    b.axhline(s["target_s"], color="tab:red", ls="--", label=f"target {fmt(s['target_s'])} s")
    b.set_xticks([0, 1], [f"batch of {s['images']}", "1 image"])
    b.set_ylabel("wall seconds, one process")
    b.set_title(f"{s['scene']} {s['size'][0]}×{s['size'][1]}, 8-bit PNGs", fontsize=10)
    finish(fig, path, [a, b], grid=False)


def summary(data: dict[str, Any]) -> str:
    rows = []
    for s in data["accuracy"]:
        w, h = s["size"]
        alike = sum(bool(r.get("indistinguishable")) for r in s["misses"])
        rows.append([s["scene"], f"{w}×{h}", f"{s['singles'][0]} / {s['singles'][1]}",
                     f"{s['invisible_singles'][0]} / {s['invisible_singles'][1]}",
                     f"{s['pairs'][0]} / {s['pairs'][1]}",
                     f"{s['pattern_pairs'][0]} / {s['pattern_pairs'][1]}", s["pairs_tied"], alike,
                     len(s["pairs_refused"]),
                     s["correct_matches"], s["other_unrelated"], s["diagnose_seconds"]])
    misses = []
    for s in data["accuracy"]:
        for r in s["misses"]:
            named = " or ".join("+".join(e) for e in [r["named"], *r["ties"]]) or "—"
            note = " (indistinguishable)" if r.get("indistinguishable") else ""
            if r.get("possible"):
                note += " (not ruled out: " + ", ".join("+".join(e) for e in r["possible"]) + ")"
            misses.append([s["scene"], r["kind"], "+".join(r["mistakes"]) or "—",
                           f"{r['verdict']} {named}{note}"])
    sp = data["speed"]
    speed_rows = [[f"{sp['images']} ({sp['correct']} correct, {sp['single']} one mistake, "
                   f"{sp['pair']} two)", f"{sp['size'][0]}×{sp['size'][1]}",
                   f"{sp['named_right']} / {sp['images']}", sp["wall_s"], sp["render_s"],
                   sp["comparison_s"], sp["startup_and_reading_s"], sp["renders"],
                   sp["pair_alone_wall_s"], f"< {fmt(sp['target_s'])}",
                   "met" if sp["met"] else "NOT met"]]
    parts = [
        "## 12. Diagnosis", "",
        "`rtfit diagnose` on images made by the C++ reference program's mistakes build "
        f"({data['fresnel']} Fresnel). Per scene: every catalogued mistake alone and every "
        "pair of mistakes that both change the render (acne's pairs, judged by where it "
        "shows on top of the other mistake's render, counted apart too), each right when "
        "its ids are the "
        "named explanation or one of those the diagnosis reports as explaining the image "
        "equally well (a tie; such pairs are counted); a single whose render agrees with "
        "the course rules' at the share of pixels the diagnosis requires (changing nothing "
        "or too few pixels) must be called a match, and a pair with such a mistake may be "
        "called the other mistake alone. A miss is indistinguishable when the "
        "C++ program's image of the named mistakes agrees with the case's in the same way "
        "(in float64 they give the same image). The correct image "
        "must match, another course scene's image be "
        "unrelated. `own` is this benchmark's scene (a glass prism, a mirror ball, an "
        "inverse-square and a directional light). Each scene's images are one batch; "
        "seconds are that batch's diagnosis.", "",
        table(["scene", "size", "singles named", "singles below the agreement matched",
               "pairs named", "of them with acne", "of them among ties",
               "misses indistinguishable",
               "pairs refused",
               "correct matches", "other scene unrelated", "seconds"], rows),
        "",
        ("Misses:" if misses else "Misses: none."),
    ]
    if misses:
        parts += ["", table(["scene", "case", "mistakes made", "diagnosis"], misses)]
    parts += ["", "A teacher's batch: 8-bit PNGs diagnosed by one whole `rtfit diagnose "
              "IMAGE... SCENE.cfg` process (wall time; rendering and comparing from its "
              "`--json`, the rest start-up and reading the images), and one two-mistake image "
              "alone in its own process:", "",
              table(["images", "size", "named right", "wall s", "rendering s", "comparing s",
                     "start-up, reading s", "renders", "one image alone s", "target s",
                     "status"], speed_rows), "",
              "The one-mistake images take, in turn, the mistakes that show in the scene "
              "(beyond the agreement). Misses in the batch: " + (", ".join(
                  f"{'+'.join(m['mistakes']) or 'correct'} called {m['verdict']} "
                  f"{'+'.join(m['named'])}".rstrip() for m in sp["misses"]) or "none") + "."]
    return "\n".join(parts)
