"""Mitsuba access for rtfit: variant selection and plugin registration.

``mitsuba(variant)`` imports Mitsuba, sets the variant and makes sure rtfit's
plugins are registered for it; every rtfit entry point that renders calls it.
Importing rtfit after Mitsuba registers the plugins for the variant already set, and
for every variant set later, through Mitsuba's variant callback; a program that
imports rtfit first and sets a variant itself calls :func:`rtfit.register`.

A KeyboardInterrupt raised inside Dr.Jit's and Mitsuba's native start-up leaves
them half-imported (a NameError or SystemError with the interrupt only in its
chain) or aborts the process (a C++ ``terminate``). So ``mitsuba()`` holds a
Ctrl-C that comes while they initialise and raises it as a plain
KeyboardInterrupt once they are done (a fraction of a second); where it cannot
hold it (not the main thread, or another SIGINT handler), it still turns an
error caused by one into the KeyboardInterrupt it is.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator
from typing import Any

from rtfit import _llvm
from rtfit.errors import RenderError

DEFAULT_VARIANT = "llvm_ad_rgb"
SUPPORTED_VARIANTS = ("llvm_ad_rgb", "cuda_ad_rgb")
_registered: set[str] = set()
_attached = False


def per_variant(cache: dict[str, Any], build: Any, what: str, variant: str | None = None) -> Any:
    """``cache[variant]``, built by ``build()`` once while ``variant`` (default: the current
    one) is set: Mitsuba's base classes differ per variant."""
    import mitsuba as mi

    variant = variant or mi.variant()
    if variant is None:
        raise RuntimeError(f"{what} needs a Mitsuba variant: call mi.set_variant first")
    if variant not in cache:
        if variant != mi.variant():
            raise RuntimeError(f"{what} for {variant!r} is built while it is set")
        cache[variant] = build()
    return cache[variant]


def register_plugins(variant: str | None = None) -> None:
    """Register ``course`` and rtfit's BSDFs for the current (or given) variant, once.

    A given variant other than the current one is registered when it is set (the
    variant callback), or by :func:`mitsuba`.
    """
    import mitsuba as mi

    current = mi.variant()
    variant = variant or current
    if variant is None or variant in _registered or variant != current:
        return
    if not variant.endswith("_rgb") or variant.startswith("scalar"):
        return  # rtfit's plugins need a vectorised RGB variant
    from rtfit import integrator, plugins

    plugins.register()
    integrator.register()
    _registered.add(variant)


def _on_variant_change(old: str | None, new: str | None) -> None:
    if new is not None:
        register_plugins(new)


def attach_if_imported() -> None:
    """If Mitsuba is imported already: register for its current variant and for every
    variant set later (Mitsuba's variant callback)."""
    mi = sys.modules.get("mitsuba")
    if mi is None:
        return
    global _attached
    if not _attached:
        mi.detail.add_variant_callback(_on_variant_change)
        _attached = True
    if mi.variant() is not None:
        register_plugins(mi.variant())


def interrupted(exc: BaseException) -> bool:
    """Whether ``exc`` is a KeyboardInterrupt or was caused by one (its chain holds one)."""
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


@contextlib.contextmanager
def _interrupts_held() -> Iterator[None]:
    """Hold SIGINT during the block and raise KeyboardInterrupt after it, if one came."""
    held = (threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is signal.default_int_handler)
    if not held:
        yield
        return
    came: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda number, frame: came.append(number))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if came:
        raise KeyboardInterrupt


def mitsuba(variant: str | None = None) -> Any:
    """Import Mitsuba with ``variant`` (default llvm_ad_rgb, or the one already set) active.

    Raises:
        RenderError: an unknown or unavailable variant, or one that cannot be set.
        KeyboardInterrupt: Ctrl-C during the import or the variant's initialisation.
    """
    try:
        with _interrupts_held():
            return _mitsuba(variant)
    except BaseException as exc:
        if interrupted(exc) and not isinstance(exc, KeyboardInterrupt):
            raise KeyboardInterrupt from None
        raise


def _mitsuba(variant: str | None) -> Any:
    _llvm.ensure_libllvm()
    import mitsuba as mi

    attach_if_imported()
    if variant is None:
        variant = mi.variant() if mi.variant() in SUPPORTED_VARIANTS else DEFAULT_VARIANT
    if variant not in SUPPORTED_VARIANTS:
        raise RenderError(
            f"unsupported variant {variant!r}; use one of {', '.join(SUPPORTED_VARIANTS)}"
        )
    if variant not in mi.variants():
        raise RenderError(f"variant {variant!r} is not available in this Mitsuba build")
    if mi.variant() != variant:
        try:
            mi.set_variant(variant)
        except Exception as exc:  # CUDA missing, LLVM broken: one line for the user
            if interrupted(exc):
                raise KeyboardInterrupt from None
            raise RenderError(f"cannot use variant {variant!r}: {exc}".splitlines()[0]) from None
    register_plugins(variant)
    return mi
