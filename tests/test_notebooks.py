"""The guide notebooks in notebooks/, executed as tests: every cell must run, and the
``assert`` cells in them are the checks.

Each notebook runs in a fresh ``python3`` kernel started from a kernelspec written into a
temporary directory for this interpreter, so the kernel is always this virtual
environment's Python whatever other kernelspecs the machine has.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient
from nbclient.exceptions import CellExecutionError

REPO = Path(__file__).resolve().parent.parent
NOTEBOOKS = REPO / "notebooks"
CELL_TIMEOUT_S = 300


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
    assert names == ["01_render_and_check.ipynb", "02_fit_eta.ipynb"]
    for name in names:
        nb = notebook(name)
        nbformat.validate(nb)
        assert nb.metadata.kernelspec.name == "python3"
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert code, name
        assert all(not c.outputs and c.execution_count is None for c in code), \
            f"{name} is stored with outputs; store it stripped"
        assert "assert " in code[-1].source, f"the last cell of {name} must check something"


def test_kernel_runs_this_interpreter(kernel_env: None) -> None:
    nb = nbformat.v4.new_notebook()
    nb.cells.append(nbformat.v4.new_code_cell(
        "import os, sys\nprint(sys.prefix)\nprint(os.getcwd())"))
    out = execute(nb)
    prefix, cwd = stdout_of(out.cells[0]).split("\n")[:2]
    assert Path(prefix).resolve() == Path(sys.prefix).resolve()
    assert Path(cwd).resolve() == REPO


def test_a_failing_assert_fails_the_run(kernel_env: None) -> None:
    nb = nbformat.v4.new_notebook()
    nb.cells.append(nbformat.v4.new_code_cell("x = 1.49\nassert abs(x - 1.5) < 0.001, x"))
    nb.cells.append(nbformat.v4.new_code_cell("print('not reached')"))
    with pytest.raises(CellExecutionError, match="AssertionError"):
        execute(nb)
    assert not nb.cells[1].get("outputs")


def test_render_and_check(kernel_env: None) -> None:
    out = execute(notebook("01_render_and_check.ipynb"))
    assert "all checks passed" in stdout_of(out.cells[-1])


@pytest.mark.slow
def test_fit_eta(kernel_env: None) -> None:
    out = execute(notebook("02_fit_eta.ipynb"))
    assert "recovered η =" in stdout_of(out.cells[-1])
