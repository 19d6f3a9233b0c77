"""rtfit's layers point one way: cfg → scene → Mitsuba description → kernel → image → fit.

Only module-level imports count: a function-level import (Mitsuba's plugin
registration, the lazy ``rtfit._mitsuba`` accessor) runs after every module exists.
"""

from __future__ import annotations

import ast
import os
import pathlib
import subprocess
import sys

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "rtfit"

#: Each module may import (at module level) only modules of a lower layer or its own.
LAYERS = (
    ("rtfit.errors", "rtfit.modes", "rtfit.optics", "rtfit._atomic", "rtfit._signals",
     "rtfit._compare_stats", "rtfit.bridge", "rtfit._paths", "rtfit.seeds", "rtfit._runtime"),
    ("rtfit._llvm", "rtfit.scene"),
    ("rtfit.cfg", "rtfit._mitsuba", "rtfit.imageio"),
    ("rtfit.translate", "rtfit.schlick_bsdf", "rtfit.reference", "rtfit.xml",
     "rtfit._compare_figures", "rtfit._compare_sides"),
    ("rtfit.plugins",),
    ("rtfit.integrator",),
    ("rtfit.rendering",),
)
#: Modules that build on everything above (the fit, the comparison, benchmarks, the CLI).
TOP = ("rtfit.fitting", "rtfit.comparison", "rtfit.diagnosis", "rtfit.benchmarks",
       "rtfit.commands", "rtfit.cli")
#: Model layers never import the heavy libraries at module level (``import rtfit`` is light).
LIGHT = ("rtfit", "rtfit.errors", "rtfit.modes", "rtfit.scene", "rtfit.cfg", "rtfit._llvm",
         "rtfit._atomic", "rtfit._signals", "rtfit.cli")
HEAVY = ("mitsuba", "drjit", "jax", "optimistix", "OpenImageIO", "matplotlib")


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _top_level_imports(path: pathlib.Path) -> set[str]:
    """Modules imported by the statements at the top level of ``path`` (not in functions)."""
    out: set[str] = set()
    tree = ast.parse(path.read_text(encoding="utf-8"))
    body = list(tree.body)
    while body:
        node = body.pop(0)
        if isinstance(node, (ast.If, ast.Try)):  # guarded imports still run at import time
            body.extend(node.body)
            body.extend(getattr(node, "orelse", []))
            body.extend(getattr(node, "finalbody", []))
            for handler in getattr(node, "handlers", []):
                body.extend(handler.body)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for a in node.names:  # a submodule by name, else the module itself
                sub = f"{node.module}.{a.name}"
                out.add(sub if (PACKAGE.parent / (sub.replace(".", "/") + ".py")).exists()
                        or (PACKAGE.parent / sub.replace(".", "/")).is_dir() else node.module)
    return out


MODULES = {_module_name(p): _top_level_imports(p) for p in sorted(PACKAGE.rglob("*.py"))}


def _rtfit_imports(name: str) -> set[str]:
    return {m for m in MODULES[name] if m in MODULES and m != name and m != "rtfit"}


def _layer(name: str) -> int:
    for i, layer in enumerate(LAYERS):
        if name in layer or any(name.startswith(f"{m}.") for m in layer):  # a package's modules
            return i
    if name.startswith(TOP):
        return len(LAYERS)
    raise AssertionError(f"{name} has no layer in tests/test_layers.py: add it to LAYERS or TOP")


@pytest.mark.parametrize("name", sorted(n for n in MODULES if n != "rtfit"))
def test_every_module_imports_only_lower_layers(name):
    upward = {m for m in _rtfit_imports(name)
              if _layer(m) > _layer(name) and not (m.startswith(TOP) and name.startswith(TOP))}
    assert not upward, f"{name} imports a higher layer at module level: {sorted(upward)}"


def test_the_module_level_import_graph_has_no_cycle():
    state: dict[str, int] = {}

    def visit(name: str, path: tuple[str, ...]) -> None:
        if state.get(name) == 2:
            return
        assert state.get(name) != 1, "import cycle: " + " → ".join((*path, name))
        state[name] = 1
        for dep in sorted(_rtfit_imports(name)):
            visit(dep, (*path, name))
        state[name] = 2

    for name in sorted(MODULES):
        visit(name, ())


@pytest.mark.parametrize("name", LIGHT)
def test_the_model_layers_do_not_import_heavy_libraries(name):
    heavy = {m for m in MODULES[name] if m.split(".")[0] in HEAVY}
    assert not heavy, f"{name} imports {sorted(heavy)} at module level"


def _run(code: str) -> str:
    """``code`` run by a fresh Python with this checkout's rtfit; its stdout."""
    env = {**os.environ, "PYTHONPATH": str(PACKAGE.parent)}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_import_rtfit_changes_no_import_machinery_and_needs_no_variant():
    out = _run("""
import sys
finders = list(sys.meta_path)
import rtfit, rtfit.plugins, rtfit.integrator
assert sys.meta_path == finders, sys.meta_path
import mitsuba as mi
assert mi.variant() is None
print("ok")
""")
    assert out.split() == ["ok"]


def test_plugin_classes_are_built_per_variant():
    out = _run("""
import mitsuba as mi
from rtfit import plugins
from rtfit.integrator import plugin
built = {}
for variant in ("llvm_ad_rgb", "scalar_rgb"):
    mi.set_variant(variant)
    built[variant] = (plugins.classes().bsdf, plugin.integrator_class())
    assert issubclass(built[variant][0], mi.BSDF), variant
    assert issubclass(built[variant][1], mi.SamplingIntegrator), variant
assert built["llvm_ad_rgb"][0] is not built["scalar_rgb"][0]
assert built["llvm_ad_rgb"][1] is not built["scalar_rgb"][1]
mi.set_variant("llvm_ad_rgb")
assert plugins.classes().bsdf is built["llvm_ad_rgb"][0]
print("ok")
""")
    assert out.split() == ["ok"]
