"""Measuring helpers shared by the benchmark modules (not a benchmark itself)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import pathlib
import random
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

from rtfit import _paths

#: The repository root (the current directory in an installed rtfit); the shipped scenes.
ROOT = _paths.checkout() or pathlib.Path.cwd()
SCENES = _paths.scenes_dir()


def python_json(code: str, *args: str, root: pathlib.Path | None = None,
                env: dict | None = None, timeout: float = 900) -> dict:
    """Run ``code`` in a fresh Python (``root`` first on its path); its last stdout line
    is JSON, returned."""
    environ = dict(env or os.environ)
    if root is not None:
        environ["PYTHONPATH"] = str(root)
    out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                         env=environ, check=True, cwd=str(root or ROOT), timeout=timeout)
    return json.loads(out.stdout.strip().splitlines()[-1])


def best_time(fn: Callable[[], Any], repeats: int = 3, budget: float = 20.0) -> float:
    """The shortest of up to ``repeats`` timed calls of ``fn`` (fewer once ``budget`` s
    have been spent)."""
    times: list[float] = []
    spent = 0.0
    while len(times) < max(1, repeats) and (not times or spent < budget):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        spent += times[-1]
    return min(times)


def warm_render_seconds(renderer: Any, repeats: int = 3, budget: float = 20.0) -> float:
    """Best time of ``renderer.render_tensor()`` waited for (Dr.Jit launches kernels
    asynchronously); the first call, which compiles, is not timed."""
    import drjit as dr

    def once() -> None:
        renderer.render_tensor()
        dr.sync_thread()

    once()
    return best_time(once, repeats, budget)


@contextlib.contextmanager
def recorded_warnings(into: list[str]) -> Iterator[None]:
    """Collect the warnings raised in the block (each message once) into ``into``."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    for w in caught:
        text = f"{w.category.__name__}: {w.message}"
        if text not in into:
            into.append(text)


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - b) ** 2)))


def slope(xs: Sequence[float], ys: Sequence[float]) -> float:
    """Least-squares slope of log(y) against log(x)."""
    lx, ly = [math.log(x) for x in xs], [math.log(y) for y in ys]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    num = sum((a - mx) * (b - my) for a, b in zip(lx, ly, strict=True))
    den = sum((a - mx) ** 2 for a in lx)
    return num / den


def time_at_error(points: Sequence[dict], error: float) -> float | None:
    """Seconds at which a curve of ``{"seconds", "rmse"}`` points (by increasing work)
    first reaches RMSE ``error``, interpolated log-log between the two points around it;
    None if it never does."""
    prev = None
    for p in points:
        if p["rmse"] <= error:
            if prev is None:  # the cheapest point is already good enough: its time
                return p["seconds"]
            f = math.log(prev["rmse"] / error) / math.log(prev["rmse"] / p["rmse"])
            return math.exp(math.log(prev["seconds"])
                            + f * math.log(p["seconds"] / prev["seconds"]))
        prev = p
    return None


def field_cfg(count: int, kind: str = "sphere", seed: int = 0) -> str:
    """refract.cfg with ``count`` extra small spheres, triangles or quads on its floor."""
    rng = random.Random(seed)
    lines = [(SCENES / "refract.cfg").read_text(encoding="utf-8")]
    for _ in range(count):
        x, z, r = rng.uniform(-7.0, 7.0), rng.uniform(-14.0, 6.0), rng.uniform(0.08, 0.22)
        if kind == "sphere":
            lines.append(f"sphere center {x} {r} {z} radius {r} material red")
        elif kind == "triangle":
            lines.append(f"triangle v0 {x} 0.01 {z} v1 {x + 2 * r} 0.01 {z} v2 {x + r} {2 * r} "
                         f"{z} material red")
        else:
            lines.append(f"quad corner {x} 0.01 {z} edge1 {2 * r} 0 0 edge2 0 {2 * r} {0.1 * r} "
                         "material red")
    return "\n".join(lines) + "\n"


def resized(scene: Any, width: int, height: int) -> Any:
    """``scene`` with another image size (same vertical field of view)."""
    import dataclasses

    return dataclasses.replace(scene, image=dataclasses.replace(scene.image, width=width,
                                                                height=height))
