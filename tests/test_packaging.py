"""rtfit as an installed library: the wheel, its package data, and its dependencies.

The wheel is built for real (``pip wheel --no-deps --no-build-isolation`` with this
environment's setuptools and wheel) from a copy of the files it is made of; an unpacked
wheel is imported in a fresh interpreter with no checkout in sight. The Student-t tail
that replaced scipy's ``stdtr`` in ``rtfit compare`` is checked against closed forms and
against scipy (a test dependency only).
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from rtfit import _paths
from rtfit._compare_stats import null_fraction, regularized_beta

ROOT = Path(__file__).resolve().parents[1]
SCENES = sorted(p.name for p in (ROOT / "scenes").iterdir() if p.suffix == ".cfg")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import importlib.util

    assert importlib.util.find_spec("wheel"), \
        "the test extra's wheel package is missing: pip install -e '.[test,bench]'"
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for name in ("rtfit", "scenes"):
        shutil.copytree(ROOT / name, src / name,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    dist = tmp_path_factory.mktemp("dist")
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                           "--no-build-isolation", "--disable-pip-version-check", "-q",
                           "-w", str(dist), str(src)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (path,) = dist.glob("rtfit-*.whl")
    return path


@pytest.fixture(scope="module")
def unpacked(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    site = tmp_path_factory.mktemp("site")
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)
    return site


def test_the_wheel_holds_the_scenes_and_no_repository_files(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        for name in [*SCENES, "README.md"]:
            assert f"rtfit/scenes/{name}" in names
            assert z.read(f"rtfit/scenes/{name}") == (ROOT / "scenes" / name).read_bytes()
        assert not [n for n in names if n.startswith(("reference/", "tests/", "notebooks/"))]
        modules = {p.relative_to(ROOT).as_posix() for p in (ROOT / "rtfit").rglob("*.py")
                   if "__pycache__" not in p.parts}
        assert modules and modules <= names, sorted(modules - names)  # every subpackage ships
        metadata = z.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    core = [line.split(":", 1)[1].strip() for line in metadata.splitlines()
            if line.startswith("Requires-Dist:") and "extra ==" not in line]
    assert core and not [r for r in core if r.split("=")[0].lower() in
                         ("matplotlib", "tqdm", "scipy")], core
    assert 'matplotlib==3.11.2; extra == "bench"' in metadata


def _python(code: str, site: Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(site)  # the unpacked wheel before the editable checkout
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=120)


def test_an_installed_copy_finds_its_scenes_and_says_it_lacks_reference(
        unpacked: Path, tmp_path: Path) -> None:
    code = (
        "import rtfit, rtfit._paths as p, rtfit.reference as r\n"
        "from rtfit.errors import RtfitError\n"
        "print(rtfit.__file__)\n"
        "print(p.checkout())\n"
        "print(p.scenes_dir())\n"
        "print(rtfit.load_cfg(p.scene_file('refract')).image)\n"
        "try:\n"
        "    r.build()\n"
        "except RtfitError as exc:\n"
        "    print(exc)\n")
    proc = _python(code, unpacked, tmp_path)
    assert proc.returncode == 0, proc.stderr
    module, root, scenes, image, error = proc.stdout.splitlines()
    assert Path(module).parent == unpacked / "rtfit"
    assert root == "None"
    assert Path(scenes) == unpacked / "rtfit" / "scenes"
    assert image == "Image(width=640, height=480)"
    assert error == _paths.REPOSITORY_ONLY


def test_an_installed_copy_renders_with_its_own_modules(unpacked: Path, tmp_path: Path) -> None:
    code = (
        "import dataclasses, rtfit, rtfit.integrator\n"
        "from rtfit.scene import Image\n"
        "scene = rtfit.load_cfg(rtfit.scene_file('refract'))\n"
        "image = rtfit.render(dataclasses.replace(scene, image=Image(16, 12)))\n"
        "print(rtfit.integrator.__file__)\n"
        "print(image.shape)\n")
    proc = _python(code, unpacked, tmp_path)
    assert proc.returncode == 0, proc.stderr
    integrator, shape = proc.stdout.splitlines()
    # a subpackage missing from the wheel would come from the editable checkout instead
    assert Path(integrator).parent == unpacked / "rtfit" / "integrator"
    assert shape == "(12, 16, 3)"


def test_a_checkout_uses_its_own_scenes_and_reference() -> None:
    assert _paths.checkout() == ROOT
    assert _paths.scenes_dir() == ROOT / "scenes"
    assert _paths.scene_file("refract.cfg") == _paths.scene_file("refract") == \
        ROOT / "scenes" / "refract.cfg"
    assert _paths.reference_dir() == ROOT / "reference"


def test_without_matplotlib_bench_says_so_in_one_line_and_runs_nothing(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    code = ("import sys\nsys.modules['matplotlib'] = None  # as if not installed\n"
            "from rtfit.cli import main\n"
            f"sys.exit(main(['bench', 'throughput', '--out', {str(out)!r}]))\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=tmp_path, env=env, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr == ("rtfit bench: error: charts and figures need matplotlib: "
                           "pip install 'rtfit[bench]'\n")
    assert not out.exists()


def test_core_commands_import_no_plotting_or_progress_library() -> None:
    code = ("import sys\nimport rtfit.cli, rtfit.fitting, rtfit.comparison, rtfit.rendering\n"
            "import rtfit.commands.render, rtfit.commands.compare, rtfit.commands.fit\n"
            "print(sorted(m for m in ('matplotlib', 'tqdm', 'scipy') if m in sys.modules))")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


# --- the Student-t tail (P(|T| > t), used for the comparison's null fraction) ----------------

def test_student_t_tail_matches_closed_forms() -> None:
    # P(|T| > t) for 1, 2 and 4 degrees of freedom: 1 − (2/π)·atan t, 1 − t/√(2 + t²)
    # and 1 − s·(3 − s²)/2 with s = t/√(4 + t²)
    for t in (0.1, 1.0, 3.0, 10.0, 100.0):
        s = t / math.sqrt(4 + t * t)
        cases = [(1, 1 - 2 / math.pi * math.atan(t)), (2, 1 - t / math.sqrt(2 + t * t)),
                 (4, 1 - s * (3 - s * s) / 2)]
        for dof, want in cases:
            # the closed forms themselves lose ~1e-16/want to cancellation at large t
            assert null_fraction(dof, t) == pytest.approx(want, rel=1e-13 + 1e-16 / want)
    assert null_fraction(math.inf, 3.0) == pytest.approx(math.erfc(3 / math.sqrt(2)), rel=1e-15)


def test_student_t_tail_and_incomplete_beta_match_scipy() -> None:
    from scipy.special import betainc, stdtr

    for dof in (1, 2, 3, 5, 15, 31, 100, 1000):
        for t in (0.5, 1.0, 2.0, 3.0, 5.0, 10.0):
            # rel 1e-12: float64 with margin; scipy's own error is ~1e-15
            assert null_fraction(dof, t) == pytest.approx(2 * stdtr(dof, -t), rel=1e-12)
    for a in (0.5, 1.0, 2.5, 7.5, 50.0, 400.0):
        for b in (0.5, 1.0, 3.0, 20.0, 300.0):
            for x in (1e-6, 0.01, 0.3, 0.5, 0.7, 0.99, 1 - 1e-6):
                want = betainc(a, b, x)
                if want < 1e-280:  # underflows in both
                    continue
                assert regularized_beta(x, a, b) == pytest.approx(want, rel=1e-11, abs=1e-300)
    assert regularized_beta(0.0, 2.0, 3.0) == 0.0 and regularized_beta(1.0, 2.0, 3.0) == 1.0
    with pytest.raises(ValueError):
        regularized_beta(1.5, 2.0, 3.0)
