"""The repository's documents cite only what the repository holds, and its numbers are recorded.

* Every citation of a section, ``FILE.md §N.M``, names a heading ``N.M`` of that file
  (a bare ``§N.M`` in a Markdown file cites the file itself); sections are cited that
  way only, never as "section N".
* No file cites an issue or sections of a specification outside the repository.
* README.md's block of benchmark numbers is what ``rtfit bench --report`` makes from
  ``reference/bench/*.json``, RESULTS.md is what the report makes from the same JSON,
  and the demo's caption quotes the recorded ``reference/images/demo/demo.json``.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from rtfit import benchmarks

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "reference" / "bench"


def _files() -> list[Path]:
    out = [*sorted((ROOT / "rtfit").rglob("*.py")), *sorted((ROOT / "tests").rglob("*.py")),
           ROOT / "README.md", *sorted((ROOT / "scenes").iterdir()),
           *sorted((ROOT / "reference").glob("*.md")), BENCH / "RESULTS.md",
           *sorted((ROOT / "notebooks").iterdir()), ROOT / "pyproject.toml",
           ROOT / "Makefile", *sorted((ROOT / ".ci").iterdir())]
    return [p for p in out if p.is_file() and p.suffix not in (".exr", ".png", ".pyc")]


FILES = _files()
MARKDOWN = {p for p in ROOT.rglob("*.md") if ".venv" not in p.parts and "out" not in p.parts}

CITATION = re.compile(r"§\s?(\d+(?:\.\d+)*)")
DOCUMENT = re.compile(r"[\w./-]*\w\.md\b")
HEADING = re.compile(r"^#{1,6}\s+(\d+(?:\.\d+)*)\.?\s", re.M)
#: what no file may say, with what to write instead
FORBIDDEN = {
    re.compile(r"\bSPEC\b"): "cite the repository's own section (scenes/README.md §N)",
    re.compile(r"\b[Ii]ssues?\s+#?\d"): "say what is meant, not which issue asked for it",
    re.compile(r"\.\./shared|shared/SPEC"): "nothing outside the repository",
    re.compile(r"\b[Ss]ections?\s+\d"): "cite a section as FILE.md §N",
}


def _id(path: Path) -> str:
    return str(path.relative_to(ROOT))


def _document(name: str, citing: Path) -> Path | None:
    """The Markdown file a citation names: a path from the root, else a unique basename."""
    if (ROOT / name).is_file():
        return ROOT / name
    if name == "README.md":
        return ROOT / "README.md"
    matches = [p for p in MARKDOWN if p.name == Path(name).name]
    return matches[0] if len(matches) == 1 else None


def _headings(path: Path) -> set[str]:
    return set(HEADING.findall(path.read_text(encoding="utf-8")))


def citations(path: Path) -> list[tuple[int, str, Path | None]]:
    """(line, section, cited file) of every ``§`` citation in ``path``."""
    text = path.read_text(encoding="utf-8")
    out = []
    for m in CITATION.finditer(text):
        before = text[max(0, m.start() - 80):m.start()].split("\n\n")[-1]
        names = DOCUMENT.findall(before)
        if names:
            cited = _document(names[-1], path)
        else:
            cited = path if path.suffix == ".md" else None
        out.append((text.count("\n", 0, m.start()) + 1, m.group(1), cited))
    return out


@pytest.mark.parametrize("path", [p for p in FILES if "§" in p.read_text(encoding="utf-8")
                                  and p != Path(__file__).resolve()], ids=_id)
def test_every_cited_section_is_a_heading_of_the_cited_file(path: Path) -> None:
    wrong = []
    for line, number, cited in citations(path):
        if cited is None:
            wrong.append(f"line {line}: §{number} names no file (write FILE.md §{number})")
        elif number not in _headings(cited):
            wrong.append(f"line {line}: {_id(cited)} has no section {number}")
    assert not wrong, f"{_id(path)}: " + "; ".join(wrong)


@pytest.mark.parametrize("path", [p for p in FILES if p != Path(__file__).resolve()], ids=_id)
def test_no_file_cites_issues_or_an_outside_specification(path: Path) -> None:
    text = path.read_text(encoding="utf-8")
    found = [f"line {text.count(chr(10), 0, m.start()) + 1}: {m.group(0)!r} ({advice})"
             for pattern, advice in FORBIDDEN.items() for m in pattern.finditer(text)]
    assert not found, f"{_id(path)}: " + "; ".join(found)


def test_the_scene_guide_numbers_the_sections_others_cite() -> None:
    headings = _headings(ROOT / "scenes" / "README.md")
    assert {"1", "1.1", "1.7", "2", "2.1", "2.4.4", "2.5", "2.6", "2.7", "3", "4", "4.2",
            "5"} <= headings


def test_a_citation_of_a_missing_section_is_found(tmp_path: Path) -> None:
    doc = tmp_path / "guide.md"
    doc.write_text("# Guide\n\n## 1. One\n\nSee §1 and §2.\n", encoding="utf-8")
    assert [(n, c) for _, n, c in citations(doc)] == [("1", doc), ("2", doc)]
    assert _headings(doc) == {"1"}
    code = tmp_path / "x.py"
    code.write_text('"""As scenes/README.md §2.6 says."""\n\n# bare: §3\n', encoding="utf-8")
    assert [(n, c) for _, n, c in citations(code)] == [
        ("2.6", ROOT / "scenes" / "README.md"), ("3", None)]


def _block(text: str) -> str:
    start = text.index(benchmarks.README_BEGIN) + len(benchmarks.README_BEGIN)
    return text[start:text.index(benchmarks.README_END)].strip("\n")


def test_the_readme_benchmark_block_is_generated_from_the_recorded_json() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert _block(readme) == benchmarks.readme_block(benchmarks.recorded(BENCH)), \
        "README.md's bench block differs from the JSON: run `rtfit bench --report`"


def test_results_md_is_the_report_of_the_recorded_json(tmp_path: Path) -> None:
    for path in BENCH.iterdir():
        if path.suffix in (".json", ".png"):
            shutil.copy(path, tmp_path / path.name)
    assert benchmarks.report(tmp_path) == tmp_path / "RESULTS.md"
    assert (tmp_path / "RESULTS.md").read_text(encoding="utf-8") == \
        (BENCH / "RESULTS.md").read_text(encoding="utf-8"), \
        "reference/bench/RESULTS.md is not the report of its JSON: run `rtfit bench --report`"


def test_the_demo_caption_quotes_the_recorded_demo() -> None:
    demo = json.loads((ROOT / "reference" / "images" / "demo" / "demo.json").read_text())
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    # the demo prints its result with these formats (rtfit/commands/demo.py)
    caption = (f"fitted η = {demo['glass.eta']:.5f} ± {demo['stderr']:.2g}, exposure "
               f"{demo['exposure']:.3f}")
    assert caption in readme
    assert demo["ok"] and abs(demo["glass.eta"] - demo["truth"]) < 3 * demo["stderr"]


def test_the_report_rewrites_only_the_block_between_the_markers(tmp_path: Path) -> None:
    readme = tmp_path / "README.md"
    before, after = "# Title\n\nText before.\n\n", "\n\nText after.\n"
    readme.write_text(f"{before}{benchmarks.README_BEGIN}\nstale 1.23 s\n"
                      f"{benchmarks.README_END}{after}", encoding="utf-8")
    datas = benchmarks.recorded(BENCH)
    assert benchmarks.update_readme(readme, datas)
    assert readme.read_text(encoding="utf-8") == (
        f"{before}{benchmarks.README_BEGIN}\n{benchmarks.readme_block(datas)}\n"
        f"{benchmarks.README_END}{after}")
    unmarked = tmp_path / "other.md"
    unmarked.write_text("no markers\n", encoding="utf-8")
    assert not benchmarks.update_readme(unmarked, datas)
    assert unmarked.read_text(encoding="utf-8") == "no markers\n"
