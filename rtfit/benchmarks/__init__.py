"""Benchmarks run by ``rtfit bench``; results are recorded under ``reference/bench/``.

Each module ``rtfit/benchmarks/NAME.py`` defines ``run(out_dir: pathlib.Path,
quick: bool = False) -> dict``: it measures, writes ``NAME.json`` (the raw
numbers, machine and versions included) and any charts ``NAME*.png`` into
``out_dir`` atomically, and returns the JSON data. ``quick`` shrinks sizes so
that a test can check the benchmark runs end to end.
"""

from __future__ import annotations

import importlib
import os
import pathlib
import platform
from typing import Any

from rtfit import _atomic

NAMES = ("integrator", "reference", "fitting", "calibration")


def load(name: str) -> Any:
    return importlib.import_module(f"rtfit.benchmarks.{name}")


def machine_info() -> dict[str, Any]:
    """What a recorded number was measured on."""
    import drjit as dr
    import mitsuba as mi

    return {
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "mitsuba": mi.__version__,
        "drjit": dr.__version__,
        "variant": mi.variant(),
    }


def write_json(path: pathlib.Path, data: dict[str, Any]) -> None:
    """Write ``data`` as JSON atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic.write_json(path, data, sort_keys=True)


def save_figure(fig: Any, path: pathlib.Path) -> None:
    """Save a matplotlib figure atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with _atomic.replacing(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
