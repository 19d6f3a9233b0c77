"""Chart 7, start-up (``rtfit bench startup``).

Where a fresh process spends its time before and around a render of
``scenes/refract.cfg`` at 1024×768, 1 spp:

* in a fresh Python: the interpreter alone (``python -c pass``); ``import rtfit`` (lazy);
  Mitsuba and Dr.Jit imported, the variant set and rtfit's plugins registered; the scene
  loaded into Mitsuba (``Renderer``); the first render; a warm render; and the
  per-render overhead (a warm render of an 8×8 image: tracing, compile-cache lookup and
  launch, nearly no rays);
* *cold*: with an empty Dr.Jit kernel cache (a fresh ``$HOME``), so the first render
  compiles; *warm*: the same again with the kernel cached on disk;
* the whole command ``rtfit render refract.cfg --size 1024x768`` (cold and warm cache,
  bytecode cached as users run it) against the C++ reference program's whole process
  (parse, render, write) on the same scene.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import tempfile
import time
from typing import Any

from rtfit.benchmarks import _measure, finish, machine_info, pyplot, record, section, table

SIZE = (1024, 768)

_PHASES = r"""
import json, sys, time
t0 = time.perf_counter()
import rtfit
t1 = time.perf_counter()
from rtfit import _mitsuba
_mitsuba.mitsuba()
import rtfit.integrator
t2 = time.perf_counter()
import drjit as dr
from rtfit.rendering import Renderer
w, h = int(sys.argv[2]), int(sys.argv[3])
r = Renderer(sys.argv[1], size=(w, h))
t3 = time.perf_counter()
def once(r):
    t = time.perf_counter(); r.render_tensor(); dr.sync_thread(); return time.perf_counter() - t
first = once(r)
warm = min(once(r) for _ in range(3))
tiny = Renderer(sys.argv[1], size=(8, 8))
once(tiny)
overhead = min(once(tiny) for _ in range(10))
print(json.dumps({"import_rtfit_s": t1 - t0, "import_mitsuba_s": t2 - t1,
                  "scene_load_s": t3 - t2, "first_render_s": first, "warm_render_s": warm,
                  "per_render_overhead_s": overhead}))
"""


def _interpreter_seconds(repeats: int) -> float:
    return _measure.best_time(lambda: subprocess.run([sys.executable, "-c", "pass"],
                                                     check=True), repeats)


def phases(home: str, size: tuple[int, int]) -> dict[str, float]:
    env = dict(os.environ, HOME=home)
    return _measure.python_json(_PHASES, str(_measure.SCENES / "refract.cfg"), str(size[0]),
                                str(size[1]), env=env)


def command(home: str, size: tuple[int, int], target: pathlib.Path) -> dict[str, float]:
    """``rtfit render`` in a fresh process: wall time, the render's own, and the rest."""
    env = dict(os.environ, HOME=home)
    env.pop("PYTHONDONTWRITEBYTECODE", None)  # as users run it: bytecode cached
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "rtfit.cli", "render",
                           str(_measure.SCENES / "refract.cfg"), "-o", str(target), "--size",
                           f"{size[0]}x{size[1]}"], capture_output=True, text=True, env=env,
                          check=True)
    wall = time.perf_counter() - t0
    render_s = float(proc.stdout.split(" spp, ")[1].split(" s,")[0])
    return {"wall_s": wall, "render_s": render_s, "other_s": wall - render_s}


def run(out_dir: pathlib.Path, quick: bool = False) -> dict[str, Any]:
    from rtfit.benchmarks import reference
    from rtfit.cfg import dump_cfg, load_cfg
    from rtfit.reference import build

    size = (128, 96) if quick else SIZE
    repeats = 1 if quick else 3
    data: dict[str, Any] = {"benchmark": "startup", "quick": quick, "machine": machine_info(),
                            "scene": "refract.cfg", "size": list(size)}
    data["interpreter_s"] = _interpreter_seconds(repeats)
    with tempfile.TemporaryDirectory(prefix="rtfit-startup-") as tmp:
        tmpdir = pathlib.Path(tmp)
        runs: dict[str, list] = {"cold": [], "warm": [], "cold_command": [], "warm_command": []}
        for i in range(repeats):
            # A fresh $HOME per cold run: an empty kernel cache; the warm run re-uses it.
            home = str(tmpdir / f"home{i}")
            os.mkdir(home)
            runs["cold"].append(phases(home, size))
            runs["warm"].append(phases(home, size))
            home = str(tmpdir / f"cmd{i}")
            os.mkdir(home)
            runs["cold_command"].append(command(home, size, tmpdir / "out.exr"))
            runs["warm_command"].append(command(home, size, tmpdir / "out.exr"))
        for key, items in runs.items():  # the best of the runs, per field
            data[key] = {k: min(item[k] for item in items) for k in items[0]}
        cfg = tmpdir / "scene.cfg"
        cfg.write_text(dump_cfg(_measure.resized(load_cfg(_measure.SCENES / "refract.cfg"),
                                                 *size)), encoding="utf-8")
        binary = build()
        cxx = [reference._time_cxx(binary, cfg, tmpdir / "out.pfm") for _ in range(repeats)]
    data["cxx_process_s"] = min(c["process_s"] for c in cxx)
    data["cxx_render_s"] = min(c["render_s"] for c in cxx)
    data["cold"]["compile_s"] = data["cold"]["first_render_s"] - data["warm"]["first_render_s"]
    data["command_over_cxx_process"] = data["warm_command"]["wall_s"] / data["cxx_process_s"]
    return record(out_dir, "startup", data, chart)


PARTS = (("interpreter", "Python interpreter"), ("import_rtfit_s", "import rtfit"),
         ("import_mitsuba_s", "Mitsuba + Dr.Jit + plugins"), ("scene_load_s", "scene load"),
         ("first_render_s", "first render"))


def chart(data: dict[str, Any], path: pathlib.Path) -> None:
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.2))
    labels = ["cold cache", "warm cache"]
    left = [0.0, 0.0]
    for key, label in PARTS:
        vals = [data["interpreter_s"]] * 2 if key == "interpreter" else [
            data["cold"][key], data["warm"][key]]
        a.barh(labels, vals, left=left, label=label)
        left = [x + v for x, v in zip(left, vals, strict=True)]
    a.set_xlabel("seconds in a fresh process")
    w, h = data["size"]
    a.set_title(f"refract.cfg {w}×{h}: phases of a fresh process", fontsize=10)
    names = ["rtfit render\n(cold cache)", "rtfit render\n(warm cache)", "C++ program"]
    renders = [data["cold_command"]["render_s"], data["warm_command"]["render_s"],
               data["cxx_render_s"]]
    others = [data["cold_command"]["other_s"], data["warm_command"]["other_s"],
              data["cxx_process_s"] - data["cxx_render_s"]]
    b.barh(names, renders, label="render")
    b.barh(names, others, left=renders, label="everything else")
    b.set_xlabel("whole-process wall time, s")
    b.set_title("whole process against the C++ program", fontsize=10)
    finish(fig, path, [a, b], grid=False)


def summary(data: dict[str, Any]) -> str:
    c, w = data["cold"], data["warm"]
    rows = [["Python interpreter (`python -c pass`)", data["interpreter_s"], data["interpreter_s"]],
            ["`import rtfit`", c["import_rtfit_s"], w["import_rtfit_s"]],
            ["Mitsuba, Dr.Jit, variant, plugins", c["import_mitsuba_s"], w["import_mitsuba_s"]],
            ["scene load (`Renderer`)", c["scene_load_s"], w["scene_load_s"]],
            ["first render", c["first_render_s"], w["first_render_s"]],
            ["warm render", c["warm_render_s"], w["warm_render_s"]],
            ["per-render overhead (8×8 warm)", c["per_render_overhead_s"],
             w["per_render_overhead_s"]],
            ["kernel compile (first render, cold − warm cache)", c["compile_s"], None]]
    cc, wc = data["cold_command"], data["warm_command"]
    procs = [["`rtfit render`, cold cache", cc["wall_s"], cc["render_s"], cc["other_s"]],
             ["`rtfit render`, warm cache", wc["wall_s"], wc["render_s"], wc["other_s"]],
             ["C++ program", data["cxx_process_s"], data["cxx_render_s"],
              data["cxx_process_s"] - data["cxx_render_s"]]]
    wd, ht = data["size"]
    return section(
        "## 7. Start-up",
        f"`{data['scene']}` at {wd}×{ht}, 1 spp, fresh processes; seconds, best of runs. "
        "Cold: an empty Dr.Jit kernel cache; warm: the kernel cached on disk.",
        table(["phase", "cold cache, s", "warm cache, s"], rows),
        table(["whole process", "wall, s", "render, s", "everything else, s"], procs),
        f"`rtfit render` (warm cache) takes **{data['command_over_cxx_process']:.1f}×** the C++ "
        "program's whole process.",
    )
