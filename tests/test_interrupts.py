"""Ctrl-C and SIGTERM at any moment of a real ``rtfit`` process (``os.kill``, no mocks).

Wanted: exit status 130 (143 for SIGTERM) and one line within about a
second, whether the signal comes during start-up, inside a long Dr.Jit kernel,
inside JAX, or while the output is being written; an existing output is left
as it was and nothing half-written is left behind.

The moments are what the process reports, never a guess of how long it takes: a
process stopped by an import hook as a named module begins to execute (start-up,
:data:`helpers.STOP_AT`), a library it has mapped (``/proc/PID/maps``), a line it
printed, the writer's hidden temporary directory beside the output.
"""

from __future__ import annotations

import pathlib
import signal
import subprocess
import sys
import time

import pytest
from helpers import (
    HANG_S,
    SCENES,
    Terminal,
    has_loaded,
    is_stopped,
    listing,
    rtfit_argv,
    signal_stopped,
    start_stopping_at,
    stopping_at_argv,
    wait_until,
)

import rtfit

REFRACT = SCENES / "refract.cfg"
PRECIOUS = b"an earlier result"
# "within about a second", as promised: rtfit's watcher thread answers at once, not when
# a kernel or an import ends, so a loaded machine adds only scheduling delays (ms)
LATENCY_S = 1.0


@pytest.fixture
def workdir(tmp_path):
    (tmp_path / "scene.cfg").write_text(REFRACT.read_text())
    (tmp_path / "out.exr").write_bytes(PRECIOUS)
    return tmp_path


def start(*args: object, cwd: pathlib.Path) -> subprocess.Popen[str]:
    return subprocess.Popen(rtfit_argv(*args), cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def interrupt(proc: subprocess.Popen[str], sig: signal.Signals | None = signal.SIGINT,
              t0: float | None = None) -> tuple[float, str, str]:
    """Send ``sig`` (None: sent already, at ``t0``); the seconds until the process ended,
    and its output."""
    if sig is not None:
        t0 = time.monotonic()
        proc.send_signal(sig)
    try:
        out, err = proc.communicate(timeout=HANG_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"still running {HANG_S} s after the signal: {err}")
    return time.monotonic() - t0, out, err


def assert_interrupted(proc, seconds, out, err, command="render", status=130,
                       word="interrupted"):
    assert (proc.returncode, out, err) == (status, "", f"rtfit {command}: {word}\n")
    assert seconds < LATENCY_S, seconds


def render_args(size: str, spp: int) -> list[str]:
    return ["render", "scene.cfg", "-o", "out.exr", "--size", size, "--spp", str(spp)]


# phases of start-up, by the module that begins to execute there (in this order)
START_UP = {"parser": "rtfit.commands.render", "imports": "numpy", "scene": "rtfit.cfg",
            "mitsuba": "drjit", "variant": "mitsuba.llvm_ad_rgb",
            "plugins": "rtfit.integrator"}


@pytest.mark.parametrize("phase", START_UP)
def test_sigint_during_start_up(workdir, phase):
    proc = start_stopping_at(START_UP[phase], *render_args("2048x1536", 64), cwd=workdir)
    wait_until(proc, lambda: is_stopped(proc.pid), f"rtfit stopped at {START_UP[phase]}")
    t0 = time.monotonic()
    signal_stopped(proc, signal.SIGINT)
    seconds, out, err = interrupt(proc, None, t0)
    assert_interrupted(proc, seconds, out, err)
    assert (workdir / "out.exr").read_bytes() == PRECIOUS
    assert listing(workdir) == ["out.exr", "scene.cfg"]


def test_sigint_during_a_long_render(workdir):
    """A render of 2048x1536 at 64 spp, in pieces of a fraction of a second each, once its
    progress bar shows that pieces are done; before this was fixed, rtfit reacted only
    when its one kernel ended. (rtfit is stopped as the render begins until the bar's
    delay has passed, so the bar shows at the first piece on any machine.)"""
    from rtfit.commands.render import PROGRESS_DELAY_S

    terminal = Terminal()
    proc = terminal.spawn(stopping_at_argv("rtfit.rendering:Renderer.render",
                                           *render_args("2048x1536", 64)), cwd=workdir)
    try:
        wait_until(proc, lambda: is_stopped(proc.pid), "rtfit stopped as the render began")
        time.sleep(2 * PROGRESS_DELAY_S)  # not a guess: the stopped process waits it out
        proc.send_signal(signal.SIGCONT)
        wait_until(proc, lambda: "render:" in terminal.read(), "the progress bar showed")
        seconds, out, _ = interrupt(proc)
        assert (proc.returncode, out) == (130, "") and seconds < LATENCY_S
        assert terminal.lines()[-1] == "rtfit render: interrupted"  # over the bar
    finally:
        terminal.close()
    assert (workdir / "out.exr").read_bytes() == PRECIOUS
    assert listing(workdir) == ["out.exr", "scene.cfg"]


def test_sigint_while_the_output_is_written(workdir):
    proc = start(*render_args("2048x1536", 1), cwd=workdir)  # a 38 MB EXR: ~1 s to write
    wait_until(proc, lambda: any(p.name.startswith(".out.exr.") for p in workdir.iterdir()),
               "the output was being written")
    assert_interrupted(proc, *interrupt(proc))
    assert (workdir / "out.exr").read_bytes() == PRECIOUS
    assert listing(workdir) == ["out.exr", "scene.cfg"]


def test_sigterm_is_answered_the_same_way(workdir):
    proc = start(*render_args("2048x1536", 64), cwd=workdir)
    wait_until(proc, lambda: has_loaded(proc.pid, "drjit"), "Dr.Jit was loaded")
    assert_interrupted(proc, *interrupt(proc, signal.SIGTERM), status=143, word="terminated")
    assert listing(workdir) == ["out.exr", "scene.cfg"]


def test_an_uninterrupted_render_still_replaces_the_output(workdir):
    proc = start(*render_args("64x48", 1), cwd=workdir)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0 and err == "" and out.startswith("out.exr: 64x48, 1 spp, ")
    assert rtfit.read_image(workdir / "out.exr").shape == (48, 64, 3)


@pytest.fixture
def fit_files(workdir):
    target = workdir / "target.exr"
    rtfit.write_image(target, rtfit.render(workdir / "scene.cfg", size=(64, 48)))
    (workdir / "fit.json").write_bytes(PRECIOUS)
    return workdir


@pytest.mark.parametrize("moment", ["jax", "solver"])
def test_sigint_during_a_fit(fit_files, moment):
    """The command line's handler also covers the fit, JAX included."""
    proc = start("fit", "scene.cfg", "--target", "target.exr", "--param", "glass.eta",
                 "--init", "glass.eta=1.4", "--json", "fit.json", cwd=fit_files)
    if moment == "jax":
        wait_until(proc, lambda: has_loaded(proc.pid, "jaxlib"), "JAX was loaded")
    else:
        wait_until(proc, lambda: proc.stderr.readline().startswith("step "), "a solver step")
    seconds, out, err = interrupt(proc)
    assert proc.returncode == 130 and err.endswith("rtfit fit: interrupted\n"), err
    assert "Traceback" not in err and seconds < LATENCY_S
    assert (fit_files / "fit.json").read_bytes() == PRECIOUS
    assert not [p for p in fit_files.iterdir() if p.name.startswith(".")]


# --- the library: Ctrl-C while Dr.Jit and Mitsuba initialise ------------------------------

# Ctrl-C (SIGINT to itself) exactly as the named module begins to execute, from an
# import hook in the importing thread; Python runs the handler before the next bytecode.
LIBRARY_PROBE = """
import importlib.abc, os, signal, sys
import rtfit
phase = sys.argv[1]

class InterruptAt(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path=None, target=None):
        if fullname != phase:
            return None
        sys.meta_path.remove(self)
        spec = next(filter(None, (f.find_spec(fullname, path, target) for f in sys.meta_path
                                  if hasattr(f, "find_spec"))), None)
        exec_module = spec.loader.exec_module

        def interrupt_then_exec(module):
            print("signalled", flush=True)
            os.kill(os.getpid(), signal.SIGINT)
            exec_module(module)

        spec.loader.exec_module = interrupt_then_exec
        return spec

sys.meta_path.insert(0, InterruptAt())
try:
    rtfit.render(sys.argv[2], size=(8, 6))
    print("no exception")
except BaseException as exc:
    print(type(exc).__name__, exc)
"""


@pytest.mark.parametrize("module", ["drjit.config", "drjit._drjit_ext", "mitsuba.mitsuba_ext",
                                    "mitsuba.llvm_ad_rgb", "rtfit.integrator"])
def test_a_ctrl_c_while_mitsuba_initialises_is_a_keyboard_interrupt(module):
    """Before, these gave NameError "_drjit_ext is not defined", RenderError "cannot use
    variant 'llvm_ad_rgb'", or a C++ abort (status 134)."""
    proc = subprocess.run([sys.executable, "-c", LIBRARY_PROBE, module, str(REFRACT)],
                          capture_output=True, text=True, timeout=HANG_S)
    assert (proc.returncode, proc.stdout, proc.stderr) == (
        0, "signalled\nKeyboardInterrupt \n", "")
