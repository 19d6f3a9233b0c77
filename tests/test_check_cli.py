"""Tests of ``rtfit check FILE`` (rtfit.commands.check)."""

from __future__ import annotations

import pathlib
import re

import pytest
from helpers import DATA, SCENES, expectation, rtfit_argv, run

from rtfit.cli import main

SCENE_FILES = sorted(SCENES.glob("*.cfg"))
BAD = sorted(DATA.glob("bad_*.cfg"))


def test_the_three_course_scenes_exist():
    assert {p.name for p in SCENE_FILES} >= {"reflect.cfg", "refract.cfg", "crosscheck.cfg"}


@pytest.mark.parametrize("path", SCENE_FILES, ids=lambda p: p.name)
def test_check_summarises_each_scene(path: pathlib.Path, capsys: pytest.CaptureFixture[str]):
    assert main(["check", str(path)]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    assert out.startswith(f"{path}: ok\n")
    text = path.read_text()
    w, h = re.search(r"^image (\d+) (\d+)", text, re.M).groups()
    assert f"image       {w} x {h}" in out
    depth = re.search(r"^max_depth (\d+)", text, re.M)[1]
    assert f"max_depth   {depth}" in out
    for name in re.findall(r"^material (\S+)", text, re.M):
        assert re.search(rf"^  {re.escape(name)} ", out, re.M), name
    n_objects = len(re.findall(r"^(sphere|plane|quad|triangle) ", text, re.M))
    assert f"objects     {n_objects} (" in out
    n_lights = len(re.findall(r"^light ", text, re.M))
    assert f"lights      {n_lights}\n" in out
    assert len(out.splitlines()) <= 40  # one screen


def test_check_summary_of_every_statement(capsys: pytest.CaptureFixture[str]):
    assert main(["check", str(DATA / "every_statement.cfg")]) == 0
    out = capsys.readouterr().out
    assert "camera      eye (1, 2, 8)  lookat (0.5, 1, -1)  up (0, 2, 0)  fovy 35.5" in out
    assert "background  (0.25, 0.5, 0.75)" in out and "ambient     (0.05, 0.06, 0.07)" in out
    assert "falloff inverse_square" in out
    assert "directional  direction (0, -0.6, 0.8)  intensity (0.3, 0.3, 0.3)" in out
    assert "kd2 (0.1, 0.1, 0.1)  check_size 0.5" in out
    assert "radiance2 (0, 0, 1)  check_size 0.25" in out
    assert "statements  26: 1 image, 1 camera, 1 background, 1 ambient, 1 max_depth, " \
        "4 light, 9 material, 3 sphere, 2 plane, 2 quad, 1 triangle" in out
    assert "  light3  directional" in out and "  triangle0  triangle" in out
    assert "ka (0.2, 0.2, 0.2)" in out and "ka = kd" in out
    assert "eta 1.5" in out and "kr (0.9, 0.8, 0.7)" in out and "shininess 32" in out
    assert "objects     8 (3 spheres, 2 planes, 2 quads, 1 triangle)" in out


def test_check_truncates_a_long_object_list(tmp_path: pathlib.Path,
                                            capsys: pytest.CaptureFixture[str]):
    scene = tmp_path / "many.cfg"
    scene.write_text("image 8 8\ncamera eye 0 0 9 lookat 0 0 0 up 0 1 0 fovy 40\n"
                     "material m diffuse kd 1 1 1\n"
                     + "".join(f"sphere center {i} 0 0 radius 0.5 material m\n"
                               for i in range(40)))
    assert main(["check", str(scene)]) == 0
    out = capsys.readouterr().out
    assert "objects     40 (40 spheres)" in out
    assert "  ... and 26 more" in out
    assert out.count("  sphere ") == 14
    assert len(out.splitlines()) < 30


def test_check_quiet(capsys: pytest.CaptureFixture[str]):
    assert main(["check", "-q", str(SCENE_FILES[0])]) == 0
    assert capsys.readouterr().out == f"{SCENE_FILES[0]}: ok\n"


@pytest.mark.parametrize("path", BAD, ids=lambda p: p.stem)
def test_check_reports_a_malformed_file(path: pathlib.Path, capsys: pytest.CaptureFixture[str]):
    line, column, substring = expectation(path)
    assert main(["check", str(path)]) == 1
    out, err = capsys.readouterr()
    assert out == ""
    assert err.count("\n") == 1 and err.startswith(f"{path}:{line}:{column}: ")
    assert substring in err and "Traceback" not in err


def test_check_missing_file(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]):
    missing = tmp_path / "nope.cfg"
    assert main(["check", str(missing)]) == 1
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1
    assert err.startswith(f"{missing}:1:1: cannot read the file")


def test_check_as_a_program():
    good = run(rtfit_argv("check", SCENE_FILES[0]))
    assert good.returncode == 0 and good.stdout.startswith(f"{SCENE_FILES[0]}: ok")
    bad_file = DATA / "bad_undefined_material.cfg"
    line, column, substring = expectation(bad_file)
    bad = run(rtfit_argv("check", bad_file))
    assert bad.returncode == 1 and bad.stdout == ""
    assert bad.stderr.startswith(f"{bad_file}:{line}:{column}: ")
    assert substring in bad.stderr and "Traceback" not in bad.stderr
    assert bad.stderr.count("\n") == 1
