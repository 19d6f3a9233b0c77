"""The guide notebooks in notebooks/, executed as tests.

Every cell must run, the ``assert`` cells in the notebooks are checks, and each test
reads one number back from its notebook and holds it to the tolerance rtfit's own
tests use for that kind of result (see ``CHECKS``). The notebooks run at
``RTFIT_NOTEBOOK_SIZE`` = :data:`SIZE` (they read it; their default is larger), each in a
fresh ``python3`` kernel started from a kernelspec written into a temporary directory
for this interpreter, so the kernel is always this virtual environment's Python
whatever other kernelspecs the machine has. The notebooks are stored stripped: no
outputs, no execution counts.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

REPO = Path(__file__).resolve().parent.parent
NOTEBOOKS = REPO / "notebooks"
CELL_TIMEOUT_S = 300
SIZE = "64x48"  # small: the notebooks take ~2.5 min together on 2 cores at this size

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
}


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """A ``python3`` kernelspec for ``sys.executable``, first on ``JUPYTER_PATH``."""
    from ipykernel.kernelspec import install

    prefix = tmp_path_factory.mktemp("jupyter")
    install(kernel_name="python3", prefix=str(prefix))
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JUPYTER_PATH", os.pathsep.join(
            [str(prefix / "share" / "jupyter"), os.environ.get("JUPYTER_PATH", "")]).rstrip(
            os.pathsep))
        mp.setenv("RTFIT_NOTEBOOK_SIZE", SIZE)
        # the kernel must not draw to a window; the notebooks draw inline
        mp.delenv("MPLBACKEND", raising=False)
        yield


def execute(nb: nbformat.NotebookNode) -> nbformat.NotebookNode:
    """Run every cell of ``nb`` in a python3 kernel with the repository root as cwd.

    Raises:
        nbclient.exceptions.CellExecutionError: a cell raised (an assert included).
    """
    client = NotebookClient(nb, kernel_name="python3", timeout=CELL_TIMEOUT_S,
                            resources={"metadata": {"path": str(REPO)}})
    return client.execute()


def notebook(name: str) -> nbformat.NotebookNode:
    return nbformat.read(NOTEBOOKS / name, as_version=4)


def stdout_of(cell: nbformat.NotebookNode) -> str:
    return "".join(o.get("text", "") for o in cell.get("outputs", [])
                   if o.get("output_type") == "stream" and o.get("name") == "stdout")


def test_notebooks_are_listed_and_stripped() -> None:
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
        for cell in code:
            assert not cell.outputs and cell.execution_count is None, \
                f"{name} is stored with outputs; store it stripped"
            assert not cell.metadata, f"{name}: a cell carries metadata {dict(cell.metadata)}"
        assert "assert " in code[-1].source, f"the last cell of {name} must check something"
        variable = CHECKS[name][0]
        assert f"{variable} =" in code[-1].source, f"{name} must set {variable} at the end"
        assert "RTFIT_NOTEBOOK_SIZE" in code[0].source or name.startswith("05"), name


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
    out = execute(nb)
    value = json.loads(stdout_of(out.cells[-1]).strip().splitlines()[-1])["value"]
    assert math.isfinite(value) and holds(value), f"{name}: {variable} = {value} ({why})"
