"""Tests of ``rtfit._atomic``, the one writer of every file rtfit makes: real files, real
writers (OpenImageIO, Mitsuba's PLY writer, json), real umasks and file modes."""

from __future__ import annotations

import json
import os
import pathlib
import stat
import subprocess
import sys

import numpy as np
import pytest
from helpers import listing, read_only_directory, unprivileged

import rtfit
from rtfit import _atomic
from rtfit.translate import course_description
from rtfit.xml import write_xml

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(params=[0o022, 0o077, 0o002], ids=lambda u: f"umask{u:03o}")
def umask(request):
    old = os.umask(request.param)
    yield request.param
    os.umask(old)


def mode(path: pathlib.Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _text(path):
    _atomic.write_text(path, "text\n")


def _json(path):
    _atomic.write_json(path, {"a": 1})


def _image(path):
    rtfit.write_image(path, np.full((2, 3, 3), 0.5, np.float32))


WRITERS = {"notes.txt": _text, "report.json": _json, "render.png": _image, "render.exr": _image}


@pytest.mark.parametrize("name", WRITERS)
def test_new_and_replaced_files_get_the_mode_the_umask_gives(tmp_path, umask, name):
    path = tmp_path / name
    WRITERS[name](path)
    assert mode(path) == 0o666 & ~umask
    path.chmod(0o600)
    WRITERS[name](path)  # a replacement is a new file: the umask decides again
    assert mode(path) == 0o666 & ~umask
    assert listing(tmp_path) == [name]


def test_xml_and_ply_get_the_mode_the_umask_gives(tmp_path, umask):
    scene = rtfit.load_cfg(ROOT / "scenes" / "crosscheck.cfg")
    write_xml(course_description(scene), tmp_path / "c.xml")
    assert listing(tmp_path) == ["c.xml", "c_meshes", "c_meshes/quad0.ply"]
    for path in (tmp_path / "c.xml", tmp_path / "c_meshes" / "quad0.ply"):
        assert mode(path) == 0o666 & ~umask, path


@pytest.mark.parametrize("error", [ValueError, KeyboardInterrupt])
def test_a_failed_block_leaves_the_target_and_nothing_else(tmp_path, error):
    path = tmp_path / "out.json"
    path.write_text("old")
    with pytest.raises(error):
        with _atomic.replacing(path) as tmp:
            tmp.write_text("half")
            assert tmp.parent.parent == tmp_path and tmp.name == "out.json"
            raise error
    assert path.read_text() == "old" and listing(tmp_path) == ["out.json"]


def test_a_writer_that_writes_nothing_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="the writer created no file"):
        with _atomic.replacing(tmp_path / "x.png"):
            pass
    assert listing(tmp_path) == []


def test_a_group_replaces_all_of_its_files_or_none(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "sub" / "b.txt"
    a.write_text("old a")
    with pytest.raises(RuntimeError):
        with _atomic.outputs() as group:
            group.directory(b.parent)
            _atomic.write_text(a, "new a")  # joins the group: waits for b
            assert a.read_text() == "old a"
            with group.file(b) as tmp:
                tmp.write_text("half b")
                raise RuntimeError("b failed")
    assert a.read_text() == "old a" and listing(tmp_path) == ["a.txt"]  # sub/ removed too
    with _atomic.outputs() as group:
        group.directory(b.parent)
        _atomic.write_text(a, "new a")
        _atomic.write_json(b, [1])
    assert a.read_text() == "new a" and json.loads(b.read_text()) == [1]
    assert listing(tmp_path) == ["a.txt", "sub", "sub/b.txt"]


def test_an_independent_file_is_there_while_its_group_is_still_open(tmp_path):
    """A file a later step runs (the reference program built inside ``rtfit bench``)."""
    tool, result = tmp_path / "tool", tmp_path / "result.txt"
    with pytest.raises(RuntimeError), _atomic.outputs():
        with _atomic.independent():
            _atomic.write_text(tool, "built")
        assert tool.read_text() == "built"  # before the group ends
        _atomic.write_text(result, "partial")
        raise RuntimeError("a later step failed")
    assert listing(tmp_path) == ["tool"]  # the group's own file never appeared


def test_target_problems_are_found_before_writing(tmp_path):
    (tmp_path / "d").mkdir()
    (tmp_path / "f").write_text("")
    os.mkfifo(tmp_path / "p")
    assert _atomic.target_problem(tmp_path / "ok.json") is None
    assert _atomic.target_problem(tmp_path / "d") == "is a directory"
    assert _atomic.target_problem(tmp_path / "p") == "exists and is not a regular file"
    assert _atomic.target_problem(tmp_path / "no" / "x") == f"directory {tmp_path / 'no'} " \
                                                            "does not exist"
    assert _atomic.target_problem(tmp_path / "f" / "x") == f"{tmp_path / 'f'} is not a directory"
    assert _atomic.directory_problem(tmp_path / "new" / "deeper") is None
    assert _atomic.directory_problem(tmp_path / "f" / "x") == f"{tmp_path / 'f'} is not a " \
                                                               "directory"


def test_an_unwritable_directory_is_an_oserror_naming_the_target(tmp_path):
    ro = read_only_directory(tmp_path / "ro")
    code = ("import sys; from rtfit import _atomic\n"
            f"print(_atomic.target_problem({str(ro / 'x.json')!r}))\n"
            "try:\n"
            f"    _atomic.write_json({str(ro / 'x.json')!r}, [])\n"
            "except OSError as exc:\n"
            "    print(type(exc).__name__, exc.filename, exc.strerror, sep='|')\n")
    proc = subprocess.run(unprivileged([sys.executable, "-c", code]), capture_output=True,
                          text=True, timeout=60)
    assert proc.stdout.splitlines() == [
        f"directory {ro} is not writable",
        f"PermissionError|{ro / 'x.json'}|cannot write in its directory: Permission denied"]
    assert listing(ro) == []


def test_abandon_removes_unfinished_files_and_keeps_finished_ones(tmp_path):
    """What the command line does when a signal ends it (in a process of its own: abandon
    is for a process that ends)."""
    code = f"""
import pathlib
from rtfit import _atomic
d = pathlib.Path({str(tmp_path)!r})
(d / "kept.txt").write_text("old")
_atomic.write_text(d / "done.txt", "finished")
try:
    with _atomic.outputs() as group:
        group.directory(d / "made")
        _atomic.write_text(d / "made" / "x.txt", "staged")
        with _atomic.replacing(d / "kept.txt") as tmp:
            tmp.write_text("half")
            _atomic.abandon()
            print(sorted(p.name for p in d.iterdir()))
except KeyboardInterrupt:
    print("refused")
try:
    _atomic.write_text(d / "later.txt", "x")
except KeyboardInterrupt:
    print("refused")
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == ["['done.txt', 'kept.txt']", "refused", "refused"]
    assert listing(tmp_path) == ["done.txt", "kept.txt"]
    assert (tmp_path / "kept.txt").read_text() == "old"
