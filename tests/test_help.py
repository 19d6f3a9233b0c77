"""``rtfit --help``, ``rtfit CMD --help`` and ``rtfit --version`` against the docs.

The README's command-line table lists every option of every command; these tests
compare it with the options argparse really has, both ways, and check that the
command lines shown in README.md and scenes/README.md use only real options.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import HEAVY, subparsers

from rtfit.cli import COMMANDS, main

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"
OPTION = re.compile(r"(?<![\w-])(--?[a-z][a-z0-9-]*)")


def real_options(parser: argparse.ArgumentParser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings} - {"-h", "--help"}


def section(text: str, heading: str) -> str:
    start = text.index(f"\n## {heading}\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end >= 0 else None]


def readme_table() -> dict[str, set[str]]:
    """command -> the options the README's command-line table lists for it."""
    rows = {}
    for line in section(README.read_text(encoding="utf-8"), "Command line").splitlines():
        m = re.match(r"\| `rtfit (\w+)[^`]*` \|[^|]*\|(.*)\|\s*$", line)
        if m:
            assert m.group(1) not in rows, f"{m.group(1)} is listed twice"
            rows[m.group(1)] = set(OPTION.findall(m.group(2)))
    return rows


def command_lines(path: Path) -> list[tuple[str, str]]:
    """(command, line) for every ``rtfit CMD …`` line in a code block of ``path``."""
    out, fenced, previous = [], False, ""
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            fenced, previous = not fenced, ""
            continue
        if not fenced:
            continue
        line = previous + line.split("#")[0]
        previous = line[:-1] if line.endswith("\\") else ""
        m = re.match(r"\s*(?:\$ )?(?:\.venv/bin/)?rtfit (\w+)", line)
        if m and not previous:
            out.append((m.group(1), line))
    return out


def test_the_readme_table_lists_every_command_and_every_option() -> None:
    table, parsers = readme_table(), subparsers()
    assert set(table) == set(COMMANDS) == set(parsers)
    for name, parser in parsers.items():
        real = real_options(parser)
        assert table[name] - real == set(), f"README lists options rtfit {name} lacks"
        assert real - table[name] == set(), f"README's table misses options of rtfit {name}"


@pytest.mark.parametrize("path", [README, REPO / "scenes" / "README.md",
                                  REPO / "reference" / "README.md"],
                         ids=lambda p: str(p.relative_to(REPO)))
def test_command_lines_in_the_docs_use_real_options(path: Path) -> None:
    parsers = subparsers()
    lines = command_lines(path)
    for command, line in lines:
        assert command in parsers, f"{path.name}: unknown command in {line!r}"
        used = {o.split("=")[0] for o in OPTION.findall(line.split(command, 1)[1])}
        assert used <= real_options(parsers[command]), (line, used - real_options(
            parsers[command]))


def test_options_named_in_the_scene_guide_exist() -> None:
    text = (REPO / "scenes" / "README.md").read_text(encoding="utf-8")
    everything = set().union(*(real_options(p) for p in subparsers().values()))
    named = {o for o in re.findall(r"`(--[a-z][a-z0-9-]*)", text)}
    assert named <= everything, named - everything


def test_every_option_has_help_and_help_runs(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    top = capsys.readouterr().out
    for name, parser in subparsers().items():
        assert re.search(rf"^\s+{name}\s+\S", top, re.M), f"rtfit --help omits {name}"
        assert parser.description, name
        for action in parser._actions:
            assert action.help and action.help.strip(), (name, action.dest)
        assert main([name, "--help"]) == 0
        text = capsys.readouterr().out
        assert text.startswith(f"usage: rtfit {name}")
        for option in real_options(parser):
            assert option in text, (name, option)


def test_version_answers_without_importing_the_heavy_libraries() -> None:
    # Not a wall-clock assertion: the import log of the real console script shows that
    # `rtfit --version` loads none of the libraries that take seconds to import.
    script = Path(sys.executable).with_name("rtfit")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "rtfit.cli"]
    proc = subprocess.run([*command, "--version"], capture_output=True, text=True,
                          timeout=60, env={**os.environ, "PYTHONPROFILEIMPORTTIME": "1"})
    assert proc.returncode == 0, proc.stderr
    from rtfit import __version__

    assert proc.stdout == f"rtfit {__version__}\n"
    imported = {line.rsplit("|", 1)[-1].strip() for line in proc.stderr.splitlines()
                if line.startswith("import time:")}
    assert "rtfit.cli" in imported  # the log is there
    heavy = {m for m in imported if m.split(".")[0] in HEAVY}
    assert not heavy, f"rtfit --version imports {sorted(heavy)}"


def test_the_readme_exit_status_table_is_the_command_lines() -> None:
    from rtfit import cli

    rows = re.findall(r"^\| (\d+) \|", section(README.read_text(encoding="utf-8"),
                                              "Command line"), re.M)
    assert [int(r) for r in rows] == sorted({
        cli.EXIT_OK, cli.EXIT_BAD_INPUT, cli.EXIT_FAILED, cli.EXIT_INTERRUPTED,
        cli.EXIT_BROKEN_PIPE, cli.EXIT_TERMINATED})
    assert main(["fit"]) == cli.EXIT_BAD_INPUT  # an argument error is bad input
