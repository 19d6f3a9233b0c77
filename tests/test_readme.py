"""README.md's Python example runs as written, and the README's links and pictures exist."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.M | re.S)


def test_the_readme_example_is_the_first_python_block_and_covers_the_api() -> None:
    code = python_blocks(README.read_text(encoding="utf-8"))[0]
    for call in ("rtfit.load_cfg(", "rtfit.render(", "rtfit.fit(", "rtfit.compare(",
                 "result.summary()", "result.stderr["):
        assert call in code, call


@pytest.mark.slow
def test_the_readme_example_runs(tmp_path: Path) -> None:
    code = python_blocks(README.read_text(encoding="utf-8"))[0]
    (tmp_path / "scenes").symlink_to(REPO / "scenes")  # the example's relative paths
    script = tmp_path / "example.py"
    # Any warning is an error: the example must run cleanly (no size or mismatch warning).
    script.write_text("import warnings\nwarnings.simplefilter('error')\n" + code +
                      textwrap.dedent("""
                          print("CHECK", eta, se, result.ok)
                      """), encoding="utf-8")
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert "agree within noise" in lines
    eta, se, ok = next(line for line in lines if line.startswith("CHECK")).split()[1:]
    # 3 standard errors: the tolerance rtfit's own fitting tests hold estimates to
    assert ok == "True" and abs(float(eta) - 1.5) < 3 * float(se), (eta, se)
    assert (tmp_path / "refract.png").is_file()


def test_links_and_pictures_in_the_readme_exist() -> None:
    text = README.read_text(encoding="utf-8")
    targets = re.findall(r"\]\(([^)#\s]+)\)", text)
    assert targets
    missing = [t for t in targets if not t.startswith("http") and not (REPO / t).exists()]
    assert not missing, missing


def test_the_readme_names_modules_that_exist() -> None:
    text = README.read_text(encoding="utf-8")
    for path in re.findall(r"`(rtfit/[\w/.]+)`", text):
        assert (REPO / path).exists(), path
    import importlib
    import importlib.util

    for dotted in re.findall(r"`(rtfit\.[\w.]+)", text):
        parts = dotted.split(".")
        # a module, or a name of the deepest module the path reaches
        for k in range(len(parts), 0, -1):
            module = ".".join(parts[:k])
            if importlib.util.find_spec(module) is not None:
                obj = importlib.import_module(module)
                for attr in parts[k:]:
                    assert hasattr(obj, attr), dotted
                    obj = getattr(obj, attr)
                break
        else:
            raise AssertionError(dotted)


def test_the_tests_the_readme_names_exist() -> None:
    text = README.read_text(encoding="utf-8")
    named = re.findall(r"`(test_\w+\.py)::(test_\w+)`", text)
    named += [(None, name) for name in re.findall(r"`::(test_\w+)`", text)]
    assert len(named) > 10
    for module, name in named:
        files = [REPO / "tests" / module] if module else sorted((REPO / "tests").glob("test_*.py"))
        assert any(re.search(rf"^def {name}\(", f.read_text(encoding="utf-8"), re.M)
                   for f in files if f.exists()), (module, name)


def test_the_scene_guide_shows_what_rtfit_check_prints(capsys: pytest.CaptureFixture[str],
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    from rtfit.cli import main

    guide = (REPO / "scenes" / "README.md").read_text(encoding="utf-8")
    shown = guide.split("$ rtfit check scenes/crosscheck.cfg\n", 1)[1].split("```", 1)[0]
    monkeypatch.chdir(REPO)
    assert main(["check", "scenes/crosscheck.cfg"]) == 0
    assert capsys.readouterr().out == shown
