"""What a fit's process sets up beside Mitsuba: JAX, imported in a background thread
(:func:`preload`) with its persistent compilation cache (:func:`cache_directory`), and
numpy's OpenBLAS held to one thread while a fit runs (:func:`one_blas_thread`)."""

from __future__ import annotations

import contextlib
import functools
import os
import pathlib
import threading
from typing import Any

import numpy as np


def cache_directory() -> pathlib.Path | None:
    """Where JAX's persistent compilation cache keeps rtfit's compiled solver steps:
    ``$RTFIT_CACHE_DIR`` or the user's cache directory (``$XDG_CACHE_HOME/rtfit`` or
    ``~/.cache/rtfit``), ``jax`` inside it; None when ``RTFIT_CACHE_DIR`` is empty."""
    root = os.environ.get("RTFIT_CACHE_DIR")
    if root == "":
        return None
    if root is None:
        root = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"),
                            "rtfit")
    return pathlib.Path(root) / "jax"


def configure_cache() -> None:
    """Switch JAX's persistent compilation cache on (unless the user configured one):
    a later process loads the solver steps instead of compiling them."""
    import jax

    path = cache_directory()
    if jax.config.jax_compilation_cache_dir or path is None:
        return
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # no cache: compile every time
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# -- numpy's BLAS threads ------------------------------------------------------------------

_BLAS_THREADS = tuple((f"{lib}_get_num_threads{end}", f"{lib}_set_num_threads{end}")
                      for lib in ("scipy_openblas", "openblas") for end in ("64_", ""))


@functools.cache
def _openblas() -> tuple[Any, Any] | None:
    """The thread-count getter and setter of the OpenBLAS that numpy loaded (found among
    the process's mapped libraries), or None (another BLAS, or not Linux)."""
    import ctypes

    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as maps:
            paths = {line.split()[-1] for line in maps if "openblas" in line.lower()}
    except OSError:
        return None
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get, put in _BLAS_THREADS:
            if hasattr(lib, get) and hasattr(lib, put):
                getter, setter = getattr(lib, get), getattr(lib, put)
                getter.restype, setter.argtypes, setter.restype = ctypes.c_int, [ctypes.c_int], None
                return getter, setter
    return None


@contextlib.contextmanager
def one_blas_thread() -> Any:
    """numpy's OpenBLAS limited to one thread while the block runs, its own count restored
    after (process-wide while it lasts). A fit's matrices are tall and thin (pixels ×
    parameters), and its QR factorisations and products gain little from more threads,
    which spin while other work (Dr.Jit's renders, other processes) holds the cores."""
    blas = _openblas()
    before = blas[0]() if blas is not None else 1
    if before == 1:
        yield
        return
    blas[1](1)
    try:
        yield
    finally:
        blas[1](before)


# -- JAX, set up in the background ---------------------------------------------------------

_jax_thread: threading.Thread | None = None
_jax_error: list[BaseException] = []
_jax_lock = threading.Lock()


def _set_up_jax() -> None:
    try:
        import jax
        import scipy.linalg.cython_lapack  # noqa: F401 (JAX's CPU LAPACK kernels)
        from jax import export  # noqa: F401

        from rtfit import bridge

        bridge.enable_x64()
        configure_cache()
        # what a solver step's first lowering loads (those kernels, JAX's MLIR dialects,
        # its CPU backend) is loaded here rather than while the fit waits for that step
        jax.jit(lambda x: x + 1.0).lower(np.zeros(1))
    except BaseException as exc:  # noqa: BLE001 (raised again by the thread that waits)
        _jax_error.append(exc)


def preload() -> None:
    """Start importing and setting up JAX in a background thread (once per process) while
    the caller reads the target and renders (Dr.Jit releases the GIL); :func:`solve` and
    :func:`warm_up` wait for it. Python 3.11 breaks when two threads build ASTs at once
    ("AST constructor recursion depth mismatch"), as Mitsuba's import, rtfit's integrator
    (``drjit.syntax``) and ``numpy.ma``'s import do; JAX's builds none beside its
    ``numpy.ma``, so that is imported here first, and JAX may then load while Mitsuba does."""
    import numpy.ma  # noqa: F401

    global _jax_thread
    with _jax_lock:
        if _jax_thread is None:
            _jax_thread = threading.Thread(target=_set_up_jax, name="rtfit-jax")
            _jax_thread.start()


def wait_for_jax() -> None:
    preload()
    _jax_thread.join()
    if _jax_error:
        raise _jax_error[0]
