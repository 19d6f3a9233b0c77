"""Driver for the independent C++ reference program ``reference/RecursiveRayTracer.cpp``.

The program is a plain course-style recursive ray tracer (scalar, brute force,
double precision, OpenMP over rows) with its own ``.cfg`` parser. rtfit uses it
to check the ``course`` integrator against a second, independent implementation
of the rendering rules (scenes/README.md §2), and as the speed baseline in
``rtfit bench reference``.

:func:`build` compiles it with the system C++ compiler into
``reference/bin/RecursiveRayTracer``; :func:`run` renders a scene with it and
returns the image as numpy. ``build(mistakes=True)`` compiles the test-only mistakes
build (``-DRTFIT_MISTAKES``, ``reference/bin/RecursiveRayTracer-mistakes``), and
``run(..., mistakes=(ID, ...))`` renders with it, making those mistakes of
:mod:`rtfit.integrator.mistakes`. ``python -m rtfit.reference --regenerate`` (``make
reference``) rewrites the reference images in ``reference/images/``.

Example:
    >>> from rtfit import reference
    >>> image = reference.run("scenes/refract.cfg", fresnel="exact")  # doctest: +SKIP
    >>> image.shape  # doctest: +SKIP
    (480, 640, 3)
"""

from __future__ import annotations

import argparse
import os
import pathlib
import shlex
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterable
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from rtfit import _atomic, _paths, modes
from rtfit.errors import ReferenceProgramError, RtfitError

if TYPE_CHECKING:
    from rtfit.scene import Scene

__all__ = [
    "REFERENCE_DIR", "BINARY", "MISTAKES_BINARY", "CXXFLAGS", "Aov", "build", "build_command",
    "run", "run_with_aov", "regenerate", "main",
]

#: The folder that holds the program's sources, ``bin/``, ``images/`` and ``bench/`` (in the
#: repository only: an installed rtfit lacks it, and :func:`build` says so).
REFERENCE_DIR = _paths.reference_path()
#: Where :func:`build` puts the program (ignored by git).
BINARY = REFERENCE_DIR / "bin" / "RecursiveRayTracer"
#: The mistakes build (``-DRTFIT_MISTAKES``: the option ``--mistake ID``), for tests only.
MISTAKES_BINARY = REFERENCE_DIR / "bin" / "RecursiveRayTracer-mistakes"
MISTAKES_DEFINE = "-DRTFIT_MISTAKES"
#: Compiler flags (the compiler is ``$CXX``, or ``g++``).
CXXFLAGS = ("-O2", "-std=c++17", "-fopenmp")
#: Scenes whose renders :func:`regenerate` writes, relative to the repository root.
REGENERATED_SCENES = ("scenes/reflect.cfg", "scenes/refract.cfg")
FRESNEL_MODES = modes.FRESNELS


class Aov(NamedTuple):
    """Per-pixel diagnostics written by the program's ``--aov`` option; each (H, W) float32.

    Attributes:
        first_id: index (file order) of the object the primary ray hits; -1 for a miss.
        first_cos: |d·N| at the primary hit (1 for a miss).
        first_edge: distance from the primary hit to the nearest checker cell edge, in
            cell units (0..0.5; 1 where the surface has no checker).
        tree_hash: 24-bit hash of the objects hit along the whole ray tree, in order.
        tree_cos: smallest |d·N| over every hit in the ray tree.
        tree_edge: smallest checker-edge distance over every hit in the ray tree.
        shadow_hash: 24-bit hash of the shadow-ray outcomes of every shaded hit.
        min_nsl: smallest |Ns·L| over the shaded hits and lights (1 where none).
        cell_hash: 24-bit hash of the checker cell parities seen along the ray tree.
    """

    first_id: np.ndarray
    first_cos: np.ndarray
    first_edge: np.ndarray
    tree_hash: np.ndarray
    tree_cos: np.ndarray
    tree_edge: np.ndarray
    shadow_hash: np.ndarray
    min_nsl: np.ndarray
    cell_hash: np.ndarray


def _sources() -> list[pathlib.Path]:
    return sorted(p for ext in ("*.cpp", "*.h") for p in REFERENCE_DIR.glob(ext))


def _compiler() -> str:
    return os.environ.get("CXX") or "g++"


def build_command(output: os.PathLike[str] | str = BINARY, mistakes: bool = False
                  ) -> list[str]:
    """The compiler command line :func:`build` runs (to ``output``; with ``mistakes``, the
    mistakes build's)."""
    cpp = [str(p) for p in _sources() if p.suffix == ".cpp"]
    define = [MISTAKES_DEFINE] if mistakes else []
    return [_compiler(), *CXXFLAGS, *define, *cpp, "-o", os.fspath(output)]


def build(force: bool = False, mistakes: bool = False) -> pathlib.Path:
    """Compile the reference program when it is missing or older than its sources.

    Args:
        force: compile even when the binary is up to date.
        mistakes: the test-only mistakes build instead (``-DRTFIT_MISTAKES``).

    Returns:
        The path of the executable, ``reference/bin/RecursiveRayTracer`` (or
        ``RecursiveRayTracer-mistakes``).

    Raises:
        ReferenceProgramError: no sources, no C++ compiler, or the compilation failed
            (the message holds the compiler's first error line).
    """
    if not REFERENCE_DIR.is_dir():
        raise ReferenceProgramError(_paths.REPOSITORY_ONLY)
    sources = _sources()
    if not any(p.suffix == ".cpp" for p in sources):
        raise ReferenceProgramError(f"no C++ sources in {REFERENCE_DIR}")
    binary = MISTAKES_BINARY if mistakes else BINARY
    if not force and binary.exists():
        newest = max(p.stat().st_mtime for p in sources)
        if binary.stat().st_mtime >= newest:
            return binary
    compiler = _compiler()
    if shutil.which(compiler) is None:
        raise ReferenceProgramError(
            f"cannot build the reference program: C++ compiler {compiler!r} not found "
            "(install g++ or set CXX)"
        )
    binary.parent.mkdir(parents=True, exist_ok=True)
    with _atomic.independent(), _atomic.replacing(binary, suffix=".tmp") as tmp:
        proc = subprocess.run(build_command(str(tmp), mistakes), capture_output=True, text=True)
        if proc.returncode != 0:
            lines = [ln for ln in proc.stderr.splitlines() if "error" in ln.lower()]
            first = (lines or proc.stderr.strip().splitlines() or ["(no output)"])[0]
            command = shlex.join(build_command(binary, mistakes))
            raise ReferenceProgramError(
                f"building the reference program failed ({command}): {first}"
            )
        os.chmod(tmp, 0o755)
    return binary


def _read_pfm(path: pathlib.Path) -> np.ndarray:
    from rtfit.imageio import read_image

    return read_image(path)


def _render(scene_or_path: Scene | str | os.PathLike[str], fresnel: str, threads: int | None,
            aov: bool, mistakes: Iterable[str] = ()) -> tuple[np.ndarray, np.ndarray | None]:
    if fresnel not in FRESNEL_MODES:
        raise ReferenceProgramError(
            f"unknown fresnel mode {fresnel!r}; choose {' or '.join(FRESNEL_MODES)}"
        )
    if threads is not None and (not isinstance(threads, int) or threads < 1):
        raise ReferenceProgramError(f"threads must be a positive integer, got {threads!r}")
    mistakes = [mistakes] if isinstance(mistakes, str) else list(mistakes)
    binary = build(mistakes=bool(mistakes))
    env = dict(os.environ)
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    with tempfile.TemporaryDirectory(prefix="rtfit-reference-") as tmp:
        tmpdir = pathlib.Path(tmp)
        if isinstance(scene_or_path, (str, os.PathLike)):
            cfg = pathlib.Path(scene_or_path)
            if not cfg.is_file():
                raise ReferenceProgramError(f"{cfg}: no such scene file")
        else:
            from rtfit.cfg import dump_cfg

            cfg = tmpdir / "scene.cfg"
            cfg.write_text(dump_cfg(scene_or_path), encoding="utf-8")
        out = tmpdir / "out.pfm"
        cmd = [str(binary), str(cfg), str(out), "--fresnel", fresnel]
        if aov:
            cmd += ["--aov", str(tmpdir / "aov.pfm")]
        for mistake in mistakes:
            cmd += ["--mistake", mistake]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            first = (proc.stderr.strip().splitlines() or ["(no message)"])[0]
            raise ReferenceProgramError(
                f"reference program failed (exit {proc.returncode}): {first}"
            )
        image = _read_pfm(out)
        planes = _read_pfm(tmpdir / "aov.pfm") if aov else None
    return image, planes


def run(scene_or_path: Scene | str | os.PathLike[str], *, fresnel: str = modes.DEFAULT_FRESNEL,
        threads: int | None = None, mistakes: Iterable[str] = ()) -> np.ndarray:
    """Render a scene with the C++ reference program (building it first if needed).

    Args:
        scene_or_path: a :class:`~rtfit.scene.Scene` (written with ``dump_cfg`` to a
            temporary file) or the path of a ``.cfg`` file (read by the program's own parser).
        fresnel: ``"schlick"`` (default) or ``"exact"`` (handout equation 11).
        threads: OpenMP threads (``OMP_NUM_THREADS``); None keeps the environment's.
        mistakes: ids of :mod:`rtfit.integrator.mistakes` (or one id): render with the
            mistakes build, making them (the program refuses an unknown id).

    Returns:
        The linear image, (H, W, 3) float32, row 0 at the top.

    Raises:
        ReferenceProgramError: the program cannot be built, or it rejects the scene
            (the message is its ``FILE:LINE: message`` line) or fails otherwise.
    """
    return _render(scene_or_path, fresnel, threads, aov=False, mistakes=mistakes)[0]


def run_with_aov(scene_or_path: Scene | str | os.PathLike[str], *,
                 fresnel: str = modes.DEFAULT_FRESNEL,
                 threads: int | None = None, mistakes: Iterable[str] = ()
                 ) -> tuple[np.ndarray, Aov]:
    """Like :func:`run`, and also return the program's per-pixel diagnostics (:class:`Aov`)."""
    image, planes = _render(scene_or_path, fresnel, threads, aov=True, mistakes=mistakes)
    assert planes is not None
    h = image.shape[0]
    if planes.shape[0] != 3 * h:
        raise ReferenceProgramError(
            f"reference program wrote an AOV of {planes.shape[0]} rows, expected {3 * h}"
        )
    stack = planes.reshape(3, h, image.shape[1], 3)
    fields = [stack[k, :, :, ch] for k in range(3) for ch in range(3)]
    return image, Aov(*fields)


def regenerate(root: pathlib.Path | None = None, *,
               fresnel: str = modes.DEFAULT_FRESNEL) -> list[pathlib.Path]:
    """Render ``scenes/reflect.cfg`` and ``scenes/refract.cfg`` into ``reference/images/``.

    Each scene gives ``NAME.exr`` (linear float32) and ``NAME.png`` (8-bit, sRGB
    transfer, for people to look at); ``manifest.json`` records how (scene checksums,
    compiler, flags, command line).

    Args:
        root: the repository root (default: the one holding this package).
        fresnel: the Fresnel mode to render with.

    Returns:
        The files written.
    """
    import hashlib

    from rtfit.imageio import write_image

    if not REFERENCE_DIR.is_dir():
        raise ReferenceProgramError(_paths.REPOSITORY_ONLY)
    root = root or REFERENCE_DIR.parent
    out_dir = REFERENCE_DIR / "images"
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[pathlib.Path] = []
    images = []
    for rel in REGENERATED_SCENES:
        cfg = root / rel
        image = run(cfg, fresnel=fresnel)
        stem = cfg.stem
        write_image(out_dir / f"{stem}.exr", image)
        write_image(out_dir / f"{stem}.png", image, transfer="srgb")
        written += [out_dir / f"{stem}.exr", out_dir / f"{stem}.png"]
        images.append({
            "scene": rel,
            "scene_sha256": hashlib.sha256(cfg.read_bytes()).hexdigest(),
            "exr": f"reference/images/{stem}.exr",
            "png": f"reference/images/{stem}.png",
            "command": f"reference/bin/RecursiveRayTracer {rel} OUT.pfm --fresnel {fresnel}",
        })
    version = subprocess.run([_compiler(), "--version"], capture_output=True, text=True)
    manifest = {
        "program": "reference/RecursiveRayTracer.cpp",
        "build": shlex.join(
            [_compiler(), *CXXFLAGS, "reference/RecursiveRayTracer.cpp", "-o", "reference/bin/"
             "RecursiveRayTracer"]),
        "compiler": (version.stdout.splitlines() or ["unknown"])[0],
        "fresnel": fresnel,
        "spp": 1,
        "regenerate": "python -m rtfit.reference --regenerate  (make reference)",
        "images": images,
    }
    path = out_dir / "manifest.json"
    _atomic.write_json(path, manifest)
    written.append(path)
    return written


def main(argv: list[str] | None = None) -> int:
    """``python -m rtfit.reference``: build the program, optionally regenerate the images."""
    parser = argparse.ArgumentParser(
        prog="python -m rtfit.reference",
        description="Build the C++ reference program; with --regenerate, re-render "
                    "reference/images/ from scenes/reflect.cfg and scenes/refract.cfg.",
    )
    parser.add_argument("--regenerate", action="store_true",
                        help="rewrite reference/images/NAME.exr and NAME.png")
    parser.add_argument("--force", action="store_true", help="recompile even if up to date")
    args = parser.parse_args(argv)
    try:
        binary = build(force=args.force)
        print(f"reference program: {binary}")
        if args.regenerate:
            for path in regenerate():
                print(f"wrote {path}")
    except RtfitError as exc:
        print(f"python -m rtfit.reference: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
