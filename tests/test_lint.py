"""House style: the package and the tests are ruff-clean with the repository's configuration."""

from __future__ import annotations

import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_ruff_is_clean():
    ruff = pathlib.Path(sys.executable).with_name("ruff")
    out = subprocess.run([str(ruff), "check", "rtfit", "tests"], cwd=ROOT, capture_output=True,
                         text=True)
    assert out.returncode == 0, out.stdout[-3000:]
