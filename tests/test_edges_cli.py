"""The command line at its edges: closed and full standard streams, Ctrl-C at the first
moment, outputs kept when nobody reads the summary, warnings and messages in the words
of the command line, and options that only make sense together.

Processes are real ``rtfit`` programs; moments are events the process reports (the
file descriptor named by ``RTFIT_REPORT_START_FD``), never sleeps.
"""

from __future__ import annotations

import json
import os
import pathlib
import select
import shutil
import signal
import subprocess
import sys

import pytest
from helpers import listing, one_line, rtfit_argv, run, small_refract

import rtfit
from rtfit import _signals
from rtfit.cli import main
from rtfit.commands import bench

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"
# Three glass panes at max_depth 32: the deterministic ray tree explodes (a RayTreeWarning)
PANES = """image 4 3
camera eye 0 0 5 lookat 0 0 0 up 0 1 0 fovy 40
max_depth 32
material g specular_refraction eta 1.5
material lamp emissive radiance 1 1 1
quad corner -50 -50 0 edge1 100 0 0 edge2 0 100 0 material g
quad corner -50 -50 -1 edge1 100 0 0 edge2 0 100 0 material g
quad corner -50 -50 -2 edge1 100 0 0 edge2 0 100 0 material g
quad corner -50 -50 -6 edge1 100 0 0 edge2 0 100 0 material lamp
"""


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> dict[str, pathlib.Path]:
    """refract.cfg at 40x30 and its render as a target."""
    d = tmp_path_factory.mktemp("edges")
    scene, target = small_refract(d, 40, 30)
    return {"dir": d, "scene": scene, "target": target}


def closed_pipe() -> int:
    """The write end of a pipe whose reader has gone, as with ``| true``."""
    read, write = os.pipe()
    os.close(read)
    return write


# --- standard output that cannot be written --------------------------------------------------


@pytest.mark.parametrize("args, prog", [(["--version"], "rtfit"), (["--help"], "rtfit"),
                                        (["render", "--help"], "rtfit render")])
def test_text_into_a_full_disk_is_one_line(args, prog):
    """Before: an OSError traceback for --version; argparse swallows the failed write of a
    long help text, so that was status 0 and nothing said."""
    with open("/dev/full", "w") as full:
        proc = subprocess.run(rtfit_argv(*args), stdout=full, stderr=subprocess.PIPE,
                              text=True, timeout=120)
    assert proc.returncode == 1
    assert one_line(proc.stderr) == f"{prog}: error: standard output: No space left on device"


@pytest.mark.parametrize("args", [["check", SCENES / "refract.cfg"], ["--version"]])
def test_a_process_started_without_standard_output_says_so_in_one_line(args):
    """``>&-``: Python leaves ``sys.stdout`` None; before, an AttributeError traceback."""
    proc = run(["sh", "-c", 'exec "$0" "$@" >&-', *rtfit_argv(*args)])
    assert proc.returncode == 1
    assert one_line(proc.stderr).endswith("error: standard output: Bad file descriptor")


def test_a_process_started_without_standard_error_still_succeeds(tmp_path):
    proc = run(["sh", "-c", 'exec "$0" "$@" 2>&-', *rtfit_argv("check", SCENES / "refract.cfg")])
    assert proc.returncode == 0 and proc.stdout.startswith(f"{SCENES / 'refract.cfg'}: ok")


def test_a_fit_whose_reader_has_gone_keeps_its_outputs(small):
    """``rtfit fit … --json r.json --save-render r.png | true``: before, exit 141 and
    neither file (the table was printed before the outputs were written)."""
    d = small["dir"]
    write = closed_pipe()
    proc = subprocess.Popen(
        rtfit_argv("fit", small["scene"], "--target", small["target"], "--param", "glass.eta",
                   "--init", "glass.eta=1.45", "--json", d / "r.json",
                   "--save-render", d / "r.png"),
        stdout=write, stderr=subprocess.PIPE, text=True)
    os.close(write)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 141 and "Traceback" not in err, err
    assert json.loads((d / "r.json").read_text())["converged"] is True
    assert rtfit.read_image(d / "r.png").shape == (30, 40, 3)
    # progress went to standard error, one line per change: no two lines alike but the step
    steps = [ln.split(None, 2)[2] for ln in err.splitlines() if ln.startswith("step ")]
    assert steps and all(a != b for a, b in zip(steps, steps[1:], strict=False)), err


# --- Ctrl-C from the first moment ------------------------------------------------------------


@pytest.mark.parametrize("args, sig", [
    (["check", SCENES / "refract.cfg"], signal.SIGINT),
    (["render", SCENES / "refract.cfg", "-o", "out.exr"], signal.SIGINT),
    (["render", SCENES / "refract.cfg", "-o", "out.exr"], signal.SIGTERM),
])
def test_ctrl_c_during_the_first_imports_is_one_line_and_130(tmp_path, args, sig):
    """The signal comes once rtfit reports, from the first line of ``import rtfit``, that
    its handling is installed: before the rest of rtfit, numpy, Mitsuba are imported.
    Before, a KeyboardInterrupt traceback from an import (exit 1)."""
    read, write = os.pipe()
    env = dict(os.environ, **{_signals.REPORT_START_FD: str(write)})
    proc = subprocess.Popen(rtfit_argv(*args), cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, pass_fds=(write,), env=env)
    os.close(write)
    ready, _, _ = select.select([read], [], [], 120)
    assert ready and os.read(read, 1) == b"s", "rtfit never reported its start"
    os.close(read)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    status, word = (130, "interrupted") if sig == signal.SIGINT else (143, "terminated")
    assert (proc.returncode, out, err) == (status, "", f"rtfit {args[0]}: {word}\n")
    assert listing(tmp_path) == []


def test_the_library_installs_no_signal_handler():
    """Only the ``rtfit`` program is handled early; ``import rtfit`` in a script is not."""
    code = ("import signal, rtfit, rtfit._signals as s; "
            "print(s.early() is None, signal.getsignal(signal.SIGINT) is "
            "signal.default_int_handler)")
    proc = run([sys.executable, "-c", code])
    assert proc.stdout == "True True\n", proc.stderr


# --- warnings and messages in the command line's words ---------------------------------------


def test_a_ray_tree_warning_is_one_line_with_the_commands_options(tmp_path):
    (tmp_path / "panes.cfg").write_text(PANES)
    proc = run(rtfit_argv("render", "panes.cfg", "-o", "out.exr"), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    line = one_line(proc.stderr)
    assert line.startswith("rtfit render: warning: course: at max_depth 32 ")
    assert line.endswith("; lower --max-depth or use --branching stochastic"), line
    assert "cut-off" not in line and ".py" not in line  # render has no cut-off option


def test_messages_name_options_not_keyword_arguments(small, capsys):
    code = main(["compare", str(SCENES / "reflect.cfg"), "--out", str(small["dir"] / "cmp")])
    err = one_line(capsys.readouterr().err)
    assert code == 1 and "; pass --allow-no-glass to compare" in err and "=True" not in err


def test_a_parameter_given_twice_is_said_plainly(small, capsys):
    code = main(["fit", str(small["scene"]), "--target", str(small["target"]),
                 "--param", "sphere0.center:x", "--param", "sphere0.center:x"])
    err = one_line(capsys.readouterr().err)
    assert code == 1 and err == ("rtfit fit: error: parameter sphere0.center:x is given "
                                 "twice; give it once")


# --- options that belong together -------------------------------------------------------------


def test_convert_stock_honours_fresnel_and_refuses_branching(tmp_path, capsys):
    scene = SCENES / "refract.cfg"
    assert main(["convert", str(scene), "-o", str(tmp_path / "e.xml"), "--stock"]) == 0
    assert main(["convert", str(scene), "-o", str(tmp_path / "x.xml"), "--stock",
                 "--fresnel", "exact"]) == 0
    assert main(["convert", str(scene), "-o", str(tmp_path / "s.xml"), "--stock",
                 "--fresnel", "schlick"]) == 0
    exact, schlick = (tmp_path / "x.xml").read_text(), (tmp_path / "s.xml").read_text()
    default = (tmp_path / "e.xml").read_text().replace("e_meshes", "x_meshes")
    assert default == exact  # stock Mitsuba's dielectric is the exact Fresnel term
    assert 'type="dielectric"' in exact and "course_schlick_dielectric" not in exact
    assert "course_schlick_dielectric" in schlick
    capsys.readouterr()
    assert main(["convert", str(scene), "-o", str(tmp_path / "b.xml"), "--stock",
                 "--branching", "stochastic"]) == 1
    assert "--branching applies to the course integrator" in one_line(capsys.readouterr().err)
    assert not (tmp_path / "b.xml").exists()


def test_bench_writes_into_the_checkout_whatever_the_directory(tmp_path, monkeypatch):
    assert bench.checkout_directory() == ROOT / "reference" / "bench"
    monkeypatch.chdir(tmp_path)
    # --report reads the checkout's recorded JSON and rewrites RESULTS.md only if it differs
    results = ROOT / "reference" / "bench" / "RESULTS.md"
    before = results.read_text()
    proc = run(rtfit_argv("bench", "--report"), cwd=tmp_path)
    assert proc.returncode == 0 and str(results) in proc.stdout, proc.stderr
    assert results.read_text() == before and listing(tmp_path) == []


def test_bench_report_of_an_empty_directory_is_an_error_on_standard_error(tmp_path):
    proc = run(rtfit_argv("bench", "--report", "--out", tmp_path / "none"))
    assert proc.returncode == 1 and proc.stdout == ""
    assert one_line(proc.stderr) == (f"rtfit bench: error: --report: no NAME.json in "
                                     f"{tmp_path / 'none'}, so no RESULTS.md written")


def test_bench_outside_a_checkout_asks_for_out(tmp_path):
    """An installed copy (a package directory without the checkout around it)."""
    shutil.copytree(ROOT / "rtfit", tmp_path / "site" / "rtfit",
                    ignore=shutil.ignore_patterns("__pycache__"))
    env = dict(os.environ, PYTHONPATH=str(tmp_path / "site"))
    proc = subprocess.run([sys.executable, "-m", "rtfit.cli", "bench", "--report"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and proc.stdout == ""
    assert one_line(proc.stderr).startswith("rtfit bench: error: give --out DIR")


def test_convert_through_a_symbolic_link_loads_by_the_link(tmp_path, capsys):
    """The XML replaces the link's target; the meshes go beside the path given, where
    Mitsuba looks for them when the XML is loaded by that path."""
    (tmp_path / "data").mkdir()
    link = tmp_path / "scene.xml"
    link.symlink_to(tmp_path / "data" / "real.xml")
    assert main(["convert", str(SCENES / "tir.cfg"), "-o", str(link)]) == 0
    assert link.is_symlink() and listing(tmp_path / "data") == ["real.xml"]
    assert (tmp_path / "scene_meshes").is_dir()
    import mitsuba as mi

    mi.load_file(str(link))
