"""Helpers shared by the test files (pytest puts tests/ on ``sys.path``: ``from helpers import``).

* scenes: the repository's ``scenes/`` folder and its ball scenes at other sizes, and
  the scene on which each catalogued mistake shows (alone and in pairs);
* independent float64 NumPy references (camera rays, Schlick and exact Fresnel) — they
  must not use ``rtfit.optics`` or the integrator, so that they check them;
* real ``rtfit`` processes: the program's argv, running without root's file-mode
  override, a pseudo-terminal, waiting for what a process reports, and stopping a
  process at a named phase (for signals sent, or delays waited out, at that phase);
* Mitsuba with rtfit's variant, and forward derivatives of several parameters from one
  compiled kernel.
"""

from __future__ import annotations

import argparse
import dataclasses
import fcntl
import math
import os
import pathlib
import pty
import re
import shutil
import signal
import struct
import subprocess
import sys
import termios
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import pytest

if TYPE_CHECKING:
    from rtfit.reference import Aov

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"
DATA = ROOT / "tests" / "data"
PROGRAM = pathlib.Path(sys.executable).with_name("rtfit")
HEAVY = ("numpy", "mitsuba", "drjit", "jax", "OpenImageIO", "matplotlib", "scipy")


# --- scenes -------------------------------------------------------------------------------


def ball_scene(name: str = "ball.cfg", size: tuple[int, int] | None = None, *,
               max_depth: int | None = None, values: dict | None = None):
    """``scenes/<name>`` (``ball.cfg``: a glass ball before a checker lamp; ``photo.cfg``:
    the calibration photo's ball) at another ``size`` and ``max_depth``, with ``values``
    (``{"glass.eta": 1.52}``)."""
    import rtfit

    scene = rtfit.load_cfg(SCENES / name)
    if size is not None:
        scene = dataclasses.replace(scene, image=dataclasses.replace(
            scene.image, width=size[0], height=size[1]))
    if max_depth is not None:
        scene = dataclasses.replace(scene, max_depth=max_depth)
    return scene.with_values(values) if values else scene


# --- the mistakes' cases ------------------------------------------------------------------

MISTAKE_SIZE = (64, 48)
#: The scene (and max_depth, None: the scene's) on which each catalogued mistake shows.
MISTAKE_CASES = {
    "eta-not-inverted": ("refract.cfg", None),
    # Inside the glass c = −d·N < 0, so Schlick's F = r0 + (1 − r0)(1 − c)^5 reaches 32 and
    # the weights F and 1 − F grow by up to 32 (with opposite signs) per level: float32's
    # rounding grows with them, and beyond depth 2 it exceeds the tolerance, where the C++
    # program's float64 does not. Depth 2 still shows the mistake on every glass pixel.
    "normal-not-flipped": ("refract.cfg", 2),
    "no-tir": ("tir.cfg", None),  # refract.cfg has no total internal reflection
    "fresnel-swapped": ("refract.cfg", None),
    "no-one-minus-f": ("refract.cfg", None),
    "schlick-wrong-cosine": ("refract.cfg", None),
    "schlick-wrong-r0": ("refract.cfg", None),
    "mirror-sign": ("reflect.cfg", None),
    # At the scene's depth only the far end of the mirror corridor changes; at depth 0 every
    # mirror shows a reflection instead of the background.
    "depth-off-by-one": ("reflect.cfg", 0),
    "glass-no-shadow": ("refract.cfg", None),
    "shadow-transmits": ("refract.cfg", None),
    # Acne: where it shows depends on how each hit rounds (judged by its pattern).
    "ray-offset-missing": ("reflect.cfg", None),
    "ambient-per-light": ("refract.cfg", None),
    "falloff-distance": ("refract.cfg", None),  # its lights made inverse_square (MISTAKE_EDITS)
    "camera-handedness": ("reflect.cfg", None),
    "fov-axis": ("refract.cfg", None),
}
#: Edits of a case's scene text: refract.cfg's lights made inverse_square, about as
#: bright at the balls (some 10 units away) as before.
MISTAKE_EDITS = {"falloff-distance": (
    ("intensity 0.6 0.6 0.6", "intensity 60 60 60 falloff inverse_square"),
    ("intensity 0.35 0.35 0.4", "intensity 35 35 40 falloff inverse_square"))}
#: Pairs of mistakes made at once, and the scene that shows both.
MISTAKE_PAIRS = {
    ("eta-not-inverted", "glass-no-shadow"): "refract.cfg",
    ("no-tir", "schlick-wrong-r0"): "tir.cfg",
    ("shadow-transmits", "mirror-sign"): "reflect.cfg",
}


def mistake_scene(mistake: str):
    """The scene of ``MISTAKE_CASES[mistake]`` at ``MISTAKE_SIZE``."""
    import rtfit

    name, depth = MISTAKE_CASES[mistake]
    scene = ball_scene(name, MISTAKE_SIZE, max_depth=depth)
    if mistake not in MISTAKE_EDITS:
        return scene
    text = rtfit.dump_cfg(scene)
    for old, new in MISTAKE_EDITS[mistake]:
        assert old in text
        text = text.replace(old, new)
    return rtfit.parse_cfg(text)


def small_refract(directory: pathlib.Path, width: int, height: int
                  ) -> tuple[pathlib.Path, pathlib.Path]:
    """``scenes/refract.cfg`` at ``width``×``height`` written into ``directory`` as
    ``small.cfg``, and its noise-free render as ``target.exr``: the scene file and target."""
    import rtfit

    scene = directory / "small.cfg"
    scene.write_text((SCENES / "refract.cfg").read_text().replace(
        "image 640 480", f"image {width} {height}"))
    target = directory / "target.exr"
    rtfit.write_image(target, rtfit.render(scene))
    return scene, target


# --- independent float64 references ---------------------------------------------------------


def camera_rays(eye, lookat, up, fovy: float, w: int, h: int) -> np.ndarray:
    """Unit directions (H, W, 3) through the pixel centres of the course camera, in float64."""
    eye, lookat, up = (np.asarray(v, dtype=np.float64) for v in (eye, lookat, up))
    f = (lookat - eye) / np.linalg.norm(lookat - eye)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    t = math.tan(math.radians(fovy) / 2)
    x = (np.arange(w) + 0.5)[None, :, None]
    y = (np.arange(h) + 0.5)[:, None, None]
    d = f + (2 * x / w - 1) * t * (w / h) * r + (1 - 2 * y / h) * t * u
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def scene_rays(scene) -> tuple[np.ndarray, np.ndarray]:
    """The eye and the unit pixel-centre directions (H, W, 3) of a ``rtfit.Scene``."""
    c = scene.camera
    d = camera_rays(c.eye, c.lookat, c.up, c.fovy, scene.image.width, scene.image.height)
    return np.array(c.eye, dtype=np.float64), d


def r0(n):
    """Reflectance at normal incidence, ((n − 1)/(n + 1))²."""
    return ((np.asarray(n, dtype=np.float64) - 1) / (np.asarray(n, dtype=np.float64) + 1)) ** 2


def schlick(n, c):
    """The handout's Schlick reflectance for relative index ``n`` and incident cosine ``c``
    (no total internal reflection: see :func:`schlick_tir`)."""
    c = np.asarray(c, dtype=np.float64)
    f0 = r0(n)
    return f0 + (1 - f0) * (1 - c) ** 5


def schlick_tir(n, c):
    """Schlick, and 1 where n² + c² − 1 ≤ 0 (total internal reflection)."""
    n, c = np.asarray(n, dtype=np.float64), np.asarray(c, dtype=np.float64)
    return np.where(n * n + c * c - 1 <= 0, 1.0, schlick(n, c))


def schlick_by_side(cos_i, eta: float):
    """Schlick with n by side (η entering, 1/η leaving: ``cos_i`` < 0) and TIR."""
    cos_i = np.asarray(cos_i, dtype=np.float64)
    return schlick_tir(np.where(cos_i >= 0, eta, 1.0 / eta), np.abs(cos_i))


def exact_fresnel(n, c):
    """The unpolarised dielectric Fresnel reflectance (g = √(n² + c² − 1); no TIR)."""
    n, c = np.asarray(n, dtype=np.float64), np.asarray(c, dtype=np.float64)
    g = np.sqrt(n * n + c * c - 1)
    return 0.5 * (((c - g) / (c + g)) ** 2 + ((n * n * c - g) / (n * n * c + g)) ** 2)


FRESNEL = {"schlick": schlick, "exact": exact_fresnel}


# --- cfg test data --------------------------------------------------------------------------


def expectation(path: pathlib.Path) -> tuple[int, int, str]:
    """The ``# expect: LINE:COLUMN substring`` header of a bad_*.cfg file."""
    first = path.read_bytes().split(b"\n", 1)[0].decode()
    m = re.fullmatch(r"# expect: (\d+):(\d+) (.+)", first.strip())
    assert m, f"{path.name} has no '# expect:' line"
    return int(m[1]), int(m[2]), m[3]


# --- the command line -----------------------------------------------------------------------


def subparsers() -> dict[str, argparse.ArgumentParser]:
    """Each command's parser, by name."""
    from rtfit import cli

    parser = cli.build_parser()
    (group,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(group.choices)


def rtfit_argv(*args: object) -> list[str]:
    """The rtfit program with ``args`` (``python -m rtfit.cli`` where no script is installed)."""
    base = [str(PROGRAM)] if PROGRAM.exists() else [sys.executable, "-m", "rtfit.cli"]
    return [*base, *map(str, args)]


def unprivileged(argv: list[str]) -> list[str]:
    """``argv`` run so that file modes bind: as it is for a normal user; for root without
    CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH (setpriv), which otherwise ignore them."""
    if os.geteuid() != 0:
        return argv
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("root without setpriv: file modes cannot be made to bind")
    return [setpriv, "--bounding-set=-dac_override,-dac_read_search", *argv]


def run(argv: list[str], **kwargs) -> subprocess.CompletedProcess[str]:
    # the timeout only ends a process that hangs; nothing here is timed
    return subprocess.run(argv, capture_output=True, text=True, timeout=600, **kwargs)


def one_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def refused_writing_nothing(argv: list[str], folder: pathlib.Path, capsys) -> str:
    """Run ``rtfit argv`` in process: bad input, one line on stderr, nothing on stdout and
    nothing new in ``folder``; the line."""
    from rtfit.cli import main
    from rtfit.errors import ExitCode

    before = sorted(p.name for p in folder.iterdir())
    assert main(argv) == ExitCode.BAD_INPUT
    captured = capsys.readouterr()
    assert captured.out == ""
    assert sorted(p.name for p in folder.iterdir()) == before  # nothing written
    return one_line(captured.err)


def read_only_directory(path: pathlib.Path) -> pathlib.Path:
    path.mkdir()
    path.chmod(0o555)
    return path


def listing(directory: pathlib.Path) -> list[str]:
    """Every path under ``directory`` (recursively, hidden ones included), sorted."""
    return sorted(str(p.relative_to(directory)) for p in directory.rglob("*"))


HANG_S = 600.0  # waiting longer than this means the process hangs (not a speed limit)


def wait_until(proc: subprocess.Popen, ready: Callable[[], bool], what: str,
               timeout: float = HANG_S) -> None:
    """Wait until ``ready()`` holds, a state the process reports and keeps (a file that
    exists, a library it mapped, a line it printed); fail if ``proc`` ends first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if ready():
            return
        if proc.poll() is not None:
            pytest.fail(f"rtfit ended (status {proc.returncode}) before {what}: "
                        f"{proc.stderr.read() if proc.stderr else ''}")
        time.sleep(0.002)  # a poll interval: the state persists, so any interval sees it
    pytest.fail(f"{what}: not after {timeout:.0f} s (the process hangs)")


def has_loaded(pid: int, library: str) -> bool:
    """Whether process ``pid`` has mapped a shared library whose path contains ``library``."""
    try:
        return library in pathlib.Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


def is_stopped(pid: int) -> bool:
    """Whether process ``pid`` is stopped (state T in ``/proc/PID/stat``)."""
    try:
        stat = pathlib.Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] == "T"


# Runs the rtfit program, stopping itself (SIGSTOP) at the phase named by its first
# argument: ``module`` as that module begins to execute, ``module:Class.method`` as that
# method is first called (the call then goes on unchanged). The test signals it there.
STOP_AT = """
import importlib.abc, os, signal, sys
phase = sys.argv.pop(1)
name, _, attribute = phase.partition(":")

def stop():
    os.kill(os.getpid(), signal.SIGSTOP)

def stop_at_first_call(module):
    owner_name, _, method_name = attribute.rpartition(".")
    owner = getattr(module, owner_name) if owner_name else module
    method = getattr(owner, method_name)
    calls = []

    def stopping(*args, **kwargs):
        if not calls:
            calls.append(1)
            stop()
        return method(*args, **kwargs)

    setattr(owner, method_name, stopping)

class StopAt(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path=None, target=None):
        if fullname != name:
            return None
        sys.meta_path.remove(self)
        spec = next(filter(None, (f.find_spec(fullname, path, target) for f in sys.meta_path
                                  if hasattr(f, "find_spec"))), None)
        if spec is not None and spec.loader is not None:
            exec_module = spec.loader.exec_module

            def exec_at_phase(module):
                if not attribute:
                    stop()
                exec_module(module)
                if attribute:
                    stop_at_first_call(module)

            spec.loader.exec_module = exec_at_phase
        return spec

sys.meta_path.insert(0, StopAt())
from rtfit.cli import main
sys.exit(main())
"""


def stopping_at_argv(phase: str, *args: object) -> list[str]:
    """The rtfit program with ``args``, to stop at ``phase`` (see :data:`STOP_AT`)."""
    return [sys.executable, "-c", STOP_AT, phase, *map(str, args)]


def start_stopping_at(phase: str, *args: object, **kwargs) -> subprocess.Popen[str]:
    """The rtfit program with ``args``, stopped at ``phase`` (wait for :func:`is_stopped`,
    signal it, then ``SIGCONT``)."""
    return subprocess.Popen(stopping_at_argv(phase, *args), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


def signal_stopped(proc: subprocess.Popen, sig: signal.Signals) -> None:
    """Send ``sig`` to a process stopped by :data:`STOP_AT` and let it go on: the signal is
    pending when it resumes, so it arrives at exactly the phase where it stopped."""
    proc.send_signal(sig)
    proc.send_signal(signal.SIGCONT)


class Terminal:
    """A pseudo-terminal (100 columns) for a process's standard error, as a user sees it."""

    def __init__(self) -> None:
        self.master, self.slave = pty.openpty()
        fcntl.ioctl(self.slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
        os.set_blocking(self.master, False)
        self.text = ""

    def spawn(self, argv: list[str], **kwargs) -> subprocess.Popen[str]:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=self.slave, text=True,
                                **kwargs)
        os.close(self.slave)
        return proc

    def read(self) -> str:
        """Everything written so far (a closed terminal reads as EIO on Linux)."""
        while True:
            try:
                data = os.read(self.master, 65536)
            except (BlockingIOError, OSError):
                return self.text
            if not data:
                return self.text
            self.text += data.decode(errors="replace")

    def lines(self) -> list[str]:
        """What is left on the screen line by line (carriage returns overwrite)."""
        return [ln.rsplit("\r", 1)[-1].replace("\x1b[K", "")
                for ln in self.read().replace("\r\n", "\n").split("\n") if ln.strip()]

    def close(self) -> None:
        os.close(self.master)


# --- Mitsuba and derivatives of renders ------------------------------------------------------


def load_mitsuba():
    """The ``mitsuba`` module with rtfit's variant set and its plugins registered."""
    from rtfit import _mitsuba

    return _mitsuba.mitsuba()


def forward_derivatives(renderer, directions: list[dict], spp: int = 1) -> list[np.ndarray]:
    """The forward-mode derivative image along each direction ``{key: tangent}`` of the
    renderer's Mitsuba parameters (a float, or a 3-tuple for a colour).

    Every key of every direction has its gradient enabled at once and the tangents are
    opaque values, so one compiled kernel serves all directions (a tangent baked in as a
    literal compiles a kernel per direction and parameter).
    """
    import drjit as dr
    import mitsuba as mi

    p = renderer.params
    keys = list(dict.fromkeys(k for d in directions for k in d))
    for k in keys:
        dr.enable_grad(p[k])
    p.update()

    def opaque(value, tangent: float | tuple[float, ...]):
        if dr.size_v(value) == 3:  # a colour: one tangent per channel
            channels = tangent if isinstance(tangent, tuple) else (tangent,) * 3
            return type(value)(*(dr.opaque(mi.Float, float(t)) for t in channels))
        return dr.opaque(type(value), float(tangent))

    out = []
    try:
        for direction in directions:
            img = mi.render(renderer.mi_scene, p, spp=spp)
            for k in keys:
                dr.set_grad(p[k], opaque(p[k], direction.get(k, 0.0)))
            dr.forward_to(img)
            out.append(np.array(dr.grad(img), dtype=np.float64))
    finally:
        for k in keys:
            dr.disable_grad(p[k])
        p.update()
    return out


# -- agreement with the C++ program ----------------------------------------------------------

# Agreement of rtfit (float32) with the C++ program (float64): per value, and the share
# of pixels that must meet it (the rest: edges that rounding moves across a pixel centre)
TOLERANCE = 2e-3
MIN_AGREEING = 0.99

# Thresholds for classifying a differing pixel.
GRAZING_COS = 0.03       # |d·N| below this somewhere along the ray tree
TERMINATOR_NSL = 0.03    # |Ns·L| below this at a shaded hit
EDGE_CELLS = 0.03        # within this many cell sizes of a checker cell edge
# Upper bounds, as fractions of all pixels, for each class of differing pixel.
CLASS_BOUNDS = {
    "silhouette": 0.01,
    "shadow edge": 0.005,
    "texture edge": 0.005,
    "terminator": 0.005,
    "grazing": 0.005,
    "unexplained": 0.002,
}


def _differs_from_neighbour(a: np.ndarray) -> np.ndarray:
    """True where ``a`` differs from any of its 8 neighbours."""
    p = np.pad(a, 1, mode="edge")
    h, w = a.shape
    out = np.zeros(a.shape, dtype=bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            out |= p[1 + dy:1 + dy + h, 1 + dx:1 + dx + w] != a
    return out


def classify(bad: np.ndarray, aov: Aov) -> dict[str, int]:
    """Count the differing pixels ``bad`` by their likely cause, first matching class wins."""
    classes = [
        ("silhouette", _differs_from_neighbour(aov.tree_hash)
         | _differs_from_neighbour(aov.first_id)),
        ("shadow edge", _differs_from_neighbour(aov.shadow_hash)),
        ("texture edge", _differs_from_neighbour(aov.cell_hash) | (aov.tree_edge < EDGE_CELLS)),
        ("terminator", aov.min_nsl < TERMINATOR_NSL),
        ("grazing", aov.tree_cos < GRAZING_COS),
    ]
    left = bad.copy()
    counts = {}
    for name, mask in classes:
        counts[name] = int(np.count_nonzero(left & mask))
        left &= ~mask
    counts["unexplained"] = int(np.count_nonzero(left))
    return counts


def quick_bench(name: str, out: pathlib.Path) -> dict:
    """Run ``rtfit bench --quick NAME --out OUT`` as a process; check that it succeeded and
    wrote its chart; return its JSON (a quick run's)."""
    import json

    proc = subprocess.run([sys.executable, "-m", "rtfit.cli", "bench", "--quick", name,
                           "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert (out / f"{name}.png").stat().st_size > 1000
    data = json.loads((out / f"{name}.json").read_text(encoding="utf-8"))
    assert data["quick"] is True
    return data
