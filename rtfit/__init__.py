"""rtfit: validate and invert a course-style recursive ray tracer on Mitsuba 3 and Dr.Jit.

``import rtfit`` is light: it finds a libLLVM for Dr.Jit, and, if Mitsuba is imported
already, registers the ``course`` integrator and rtfit's plugins for the variant set
and every variant set later. Mitsuba and JAX themselves are imported only by the
functions that need them; those that render register the plugins themselves.
:func:`register` registers them for programs that import rtfit before Mitsuba.
"""

from __future__ import annotations

from rtfit import _signals

_signals.install_early()  # the rtfit program: Ctrl-C ends it cleanly from here on

import importlib  # noqa: E402
from typing import Any  # noqa: E402

from rtfit import _llvm  # noqa: E402
from rtfit.errors import CfgError, RtfitError  # noqa: E402

__version__ = "0.1.0"

try:
    _llvm.ensure_libllvm()
except _llvm.LLVMNotFoundError:
    pass  # raised again, as one line, when Dr.Jit is first needed (rtfit._mitsuba)

from rtfit import _mitsuba  # noqa: E402

_mitsuba.attach_if_imported()


def register(variant: str | None = None) -> Any:
    """Import Mitsuba, set ``variant`` (default: the one set, else llvm_ad_rgb) and register
    rtfit's plugins for it and for every variant set later; returns the ``mitsuba`` module.

    Raises:
        RenderError: an unknown or unavailable variant.
    """
    return _mitsuba.mitsuba(variant)


_LAZY = {
    "parse_cfg": "rtfit.cfg",
    "load_cfg": "rtfit.cfg",
    "dump_cfg": "rtfit.cfg",
    "to_mitsuba": "rtfit.translate",
    "to_mitsuba_stock": "rtfit.translate",
    "render": "rtfit.rendering",
    "Renderer": "rtfit.rendering",
    "read_image": "rtfit.imageio",
    "write_image": "rtfit.imageio",
    "fit": "rtfit.fitting",
    "FitResult": "rtfit.fitting",
    "FitOptions": "rtfit.fitting",
    "make_photo_target": "rtfit.fitting",
    "compare": "rtfit.comparison",
    "CompareReport": "rtfit.comparison",
    "diagnose": "rtfit.diagnosis",
    "Diagnosis": "rtfit.diagnosis",
    "scenes_dir": "rtfit._paths",
    "scene_file": "rtfit._paths",
}

__all__ = ["CfgError", "RtfitError", "__version__", "register", *_LAZY]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'rtfit' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
