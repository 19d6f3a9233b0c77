"""The guide notebooks in notebooks/, executed as tests.

Every cell must run, the ``assert`` cells in the notebooks are checks, and each test
reads one number back from its notebook and holds it to the tolerance rtfit's own
tests use for that kind of result (see ``CHECKS``). The notebooks run at
``RTFIT_NOTEBOOK_SIZE`` = :data:`SIZE` (they read it; their default is larger), each in a
fresh ``python3`` kernel started from a kernelspec written into a temporary directory
for this interpreter, so the kernel is always this virtual environment's Python
whatever other kernelspecs the machine has. The tests run copies in memory and never
rewrite the files.

The notebooks are stored with the outputs of a full-size run, top to bottom, so that
their pictures and plots show where the repository is browsed. ``python
tests/test_notebooks.py`` (``make notebooks``) makes that run and stores it.
"""

from __future__ import annotations

import base64
import json
import math
import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

REPO = Path(__file__).resolve().parent.parent
NOTEBOOKS = REPO / "notebooks"
CELL_TIMEOUT_S = 300
SIZE = "64x48"  # small: the test runs take minutes, not the full size's
MAX_IMAGE_BYTES = 300_000  # a stored picture or plot (PNG)
MAX_NOTEBOOK_BYTES = 1_500_000
#: Notebooks that cannot yet be stored as a full-size run, and why (stored stripped).
NOT_YET_STORED: dict[str, str] = {}

# notebook -> (variable read back, check, why this tolerance)
CHECKS: dict[str, tuple[str, Callable[[float], bool], str]] = {
    "01_render_course_scenes.ipynb": (
        "agreement", lambda v: v >= 0.99,
        "share of pixels within 2e-3 of the C++ program's image: tests/test_reference.py "
        "requires 99 % (TOLERANCE, MIN_AGREEING)"),
    "02_fit_eta_from_a_photo.ipynb": (
        "eta_error_in_se", lambda v: v < 3,  # (an absolute value: NaN fails too)
        "|η − truth| in standard errors on a stock-Mitsuba photo: tests/test_fit.py holds "
        "fitted values to 3 standard errors"),
    "03_fit_with_a_rough_scene.ipynb": (
        "eta_error_in_se", lambda v: v < 3,  # (an absolute value: NaN fails too)
        "|η − truth| in standard errors with geometry and camera fitted too: 3 standard "
        "errors, as tests/test_fit.py"),
    "04_crosscheck_with_mitsuba.ipynb": (
        "mean_difference_in_se", lambda v: abs(v) < 3,
        "mean difference course (exact) − stock Mitsuba in standard errors: "
        "rtfit._compare_stats.MEAN_THRESHOLD = 3 is the comparison's own rule"),
    "05_speed_vs_accuracy.ipynb": (
        "benchmarks_read", lambda v: v >= 1,
        "benchmark files read from reference/bench/: at least one is committed"),
    "06_diagnose_a_students_image.ipynb": (
        "diagnosed_right", lambda v: v == 1,
        "share of the C++ program's images whose mistakes the diagnosis names: every one, "
        "as tests/test_diagnose.py requires"),
}


def _kernelspec(prefix: Path) -> str:
    """Install a ``python3`` kernelspec for ``sys.executable`` under ``prefix``; its
    ``JUPYTER_PATH`` with it first."""
    from ipykernel.kernelspec import install

    install(kernel_name="python3", prefix=str(prefix))
    return os.pathsep.join([str(prefix / "share" / "jupyter"),
                            os.environ.get("JUPYTER_PATH", "")]).rstrip(os.pathsep)


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """A ``python3`` kernelspec for ``sys.executable``, first on ``JUPYTER_PATH``."""
    path = _kernelspec(tmp_path_factory.mktemp("jupyter"))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JUPYTER_PATH", path)
        mp.setenv("RTFIT_NOTEBOOK_SIZE", SIZE)
        # the kernel must not draw to a window; the notebooks draw inline
        mp.delenv("MPLBACKEND", raising=False)
        yield


def execute(nb: nbformat.NotebookNode, timeout: int = CELL_TIMEOUT_S) -> nbformat.NotebookNode:
    """Run every cell of ``nb`` in a python3 kernel with the repository root as cwd.

    Raises:
        nbclient.exceptions.CellExecutionError: a cell raised (an assert included).
    """
    client = NotebookClient(nb, kernel_name="python3", timeout=timeout, record_timing=False,
                            resources={"metadata": {"path": str(REPO)}})
    return client.execute()


def notebook(name: str) -> nbformat.NotebookNode:
    return nbformat.read(NOTEBOOKS / name, as_version=4)


def stdout_of(cell: nbformat.NotebookNode) -> str:
    return "".join(o.get("text", "") for o in cell.get("outputs", [])
                   if o.get("output_type") == "stream" and o.get("name") == "stdout")


def images(cell: nbformat.NotebookNode) -> list[bytes]:
    return [base64.b64decode("".join(o["data"]["image/png"])) for o in cell.get("outputs", [])
            if "image/png" in o.get("data", {})]


def test_notebooks_are_listed_and_stored_with_their_outputs() -> None:
    names = sorted(p.name for p in NOTEBOOKS.glob("*.ipynb"))
    assert names == sorted(CHECKS)
    readme = (NOTEBOOKS / "README.md").read_text(encoding="utf-8")
    for name in names:
        assert f"`{name}`" in readme, f"notebooks/README.md does not describe {name}"
        nb = notebook(name)
        nbformat.validate(nb)
        assert nb.metadata.kernelspec.name == "python3"
        assert set(nb.metadata) <= {"kernelspec", "language_info"}, name
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert code, name
        assert "assert " in code[-1].source, f"the last cell of {name} must check something"
        variable = CHECKS[name][0]
        assert f"{variable} =" in code[-1].source, f"{name} must set {variable} at the end"
        assert "RTFIT_NOTEBOOK_SIZE" in code[0].source or name.startswith("05"), name
        if name in NOT_YET_STORED:
            assert all(not c.outputs and c.execution_count is None for c in code), name
            continue
        # run top to bottom once, in one kernel, without an error
        assert [c.execution_count for c in code] == list(range(1, len(code) + 1)), \
            f"{name} is not stored as one full run: python tests/test_notebooks.py"
        pictures = []
        for cell in code:
            assert not cell.metadata, f"{name}: a cell carries metadata {dict(cell.metadata)}"
            assert not [o for o in cell.outputs if o.output_type == "error"], name
            pictures += images(cell)
        assert pictures, f"{name} shows no picture or plot"
        for png in pictures:
            assert png.startswith(b"\x89PNG") and len(png) <= MAX_IMAGE_BYTES, \
                (name, len(png))
        assert (NOTEBOOKS / name).stat().st_size <= MAX_NOTEBOOK_BYTES, name


def test_kernel_runs_this_interpreter(kernel_env: None) -> None:
    nb = nbformat.v4.new_notebook()
    nb.cells.append(nbformat.v4.new_code_cell(
        "import os, sys\nprint(sys.prefix)\nprint(os.getcwd())\n"
        "print(os.environ['RTFIT_NOTEBOOK_SIZE'])"))
    out = execute(nb)
    prefix, cwd, size = stdout_of(out.cells[0]).split("\n")[:3]
    assert Path(prefix).resolve() == Path(sys.prefix).resolve()
    assert Path(cwd).resolve() == REPO
    assert size == SIZE


def test_a_failing_assert_fails_the_run(kernel_env: None) -> None:
    nb = nbformat.v4.new_notebook()
    nb.cells.append(nbformat.v4.new_code_cell("x = 1.49\nassert abs(x - 1.5) < 0.001, x"))
    nb.cells.append(nbformat.v4.new_code_cell("print('not reached')"))
    with pytest.raises(CellExecutionError, match="AssertionError"):
        execute(nb)
    assert not nb.cells[1].get("outputs")


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CHECKS))
def test_notebook_runs_and_its_number_holds(kernel_env: None, name: str) -> None:
    variable, holds, why = CHECKS[name]
    nb = notebook(name)
    nb.cells.append(nbformat.v4.new_code_cell(
        f"import json as _json\nprint(_json.dumps({{'value': float({variable})}}))"))
    stored = (NOTEBOOKS / name).read_bytes()
    out = execute(nb)
    value = json.loads(stdout_of(out.cells[-1]).strip().splitlines()[-1])["value"]
    assert math.isfinite(value) and holds(value), f"{name}: {variable} = {value} ({why})"
    assert (NOTEBOOKS / name).read_bytes() == stored  # the test ran a copy


def store(names: list[str]) -> None:
    """Run each notebook at its full size in a fresh kernel and store it with its outputs."""
    os.environ.pop("RTFIT_NOTEBOOK_SIZE", None)
    os.environ.pop("MPLBACKEND", None)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["JUPYTER_PATH"] = _kernelspec(Path(tmp))
        for name in names:
            nb = execute(notebook(name), timeout=3600)
            nb.metadata = {k: v for k, v in nb.metadata.items()
                           if k in ("kernelspec", "language_info")}
            path = NOTEBOOKS / name
            tmp_path = path.with_suffix(".ipynb.tmp")
            nbformat.write(nb, tmp_path)
            tmp_path.replace(path)
            print(f"stored {path.relative_to(REPO)} ({path.stat().st_size // 1024} KiB)")


if __name__ == "__main__":
    store(sys.argv[1:] or sorted(set(CHECKS) - set(NOT_YET_STORED)))
