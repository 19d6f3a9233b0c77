"""Tests of ``rtfit.cli`` and ``rtfit.commands._args``: help, argument errors, one
error path, closed pipes, unwritable outputs, and ``rtfit convert``.

Processes are real (the ``rtfit`` program or ``python -m rtfit.cli``). Permission tests
run the program without the capabilities that let root ignore file modes (``setpriv``),
so they mean the same as root and as a normal user. The helpers are shared with
the other test files (``tests/helpers.py``).
"""

from __future__ import annotations

import argparse
import os
import signal
import stat
import subprocess
import sys

import pytest
from helpers import (
    HANG_S,
    SCENES,
    is_stopped,
    listing,
    one_line,
    read_only_directory,
    rtfit_argv,
    run,
    stopping_at_argv,
    subparsers,
    unprivileged,
    wait_until,
)

from rtfit import cli
from rtfit.commands import _args
from rtfit.errors import UsageError

# --- help ----------------------------------------------------------------------


def test_help_of_every_command_lists_every_option_argparse_knows(capsys):
    parsers = subparsers()
    assert tuple(parsers) == cli.COMMANDS
    assert cli.main(["--help"]) == 0
    top = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert f"    {name} " in top, name  # each command with its one-line help
    for name, parser in parsers.items():
        assert cli.main([name, "--help"]) == 0
        text = capsys.readouterr().out
        assert text.startswith(f"usage: rtfit {name} ")
        assert parser.description, name
        for action in parser._actions:
            assert action.help, (name, action.dest)  # every option is explained
            for option in action.option_strings:
                assert option in text, (name, option)
            if not action.option_strings:
                assert (action.metavar or action.dest) in text, (name, action.dest)
            for choice in action.choices or ():
                assert str(choice) in text, (name, action.dest, choice)


# --- one error path ------------------------------------------------------------------------


@pytest.mark.parametrize("argv, message", [
    (["render", "s.cfg", "-o", "x.png", "--bogus"], "unrecognized arguments: --bogus"),
    (["render", "s.cfg"], "the following arguments are required: -o/--output"),
    (["render", "s.cfg", "-o", "x.png", "--spp", "1.5"],
     "argument --spp: must be an integer 1..2147483647, not '1.5'"),
    (["render", "s.cfg", "-o", "x.png", "--fresnel", "fresh"],
     "argument --fresnel: invalid choice: 'fresh'"),
    (["convert", "s.cfg", "-o", "x.json"], "unknown XML extension '.json'; supported: .xml"),
    (["convert", "s.cfg", "-o", "x.xml", "--spp", "0"], "argument --spp: must be an integer"),
    (["compare", "s.cfg", "--size", "10x0"], "argument --size: must be WxH"),
    (["compare", "s.cfg", "--batches", "1"], "argument --batches: must be an integer 2..1024"),
    (["bench", "speed"], "argument NAME: invalid choice: 'speed'"),
    (["check"], "the following arguments are required: FILE"),
    (["demo", "--out", "{scene}"], "exists and is not a directory"),
])
def test_argument_errors_are_one_line_and_exit_1(tmp_path, monkeypatch, capsys, argv, message):
    scene = tmp_path / "s.cfg"
    scene.write_text("image 4 3\n")
    argv = [a.replace("{scene}", str(scene)) for a in argv]
    monkeypatch.chdir(tmp_path)  # relative outputs would land here
    assert cli.main(argv) == _args.EXIT_BAD_INPUT == 1
    out, err = capsys.readouterr()
    line = one_line(err)
    assert out == "" and line.startswith(f"rtfit {argv[0]}: error: ") and message in line, line
    assert listing(tmp_path) == ["s.cfg"]


def test_no_command_is_a_one_line_error(capsys):
    assert cli.main([]) == 1
    assert "choose a command: check, convert, render" in one_line(capsys.readouterr().err)


def test_converters_accept_what_they_promise(tmp_path):
    assert _args.size("640x480") == (640, 480) and _args.size("1x16384") == (1, 16384)
    assert _args.integer(0, 64)("+7") == 7 and _args.seed(str(2**32 - 1)) == 2**32 - 1
    for text in ("0x5", "16385x2", "640", "-3x4", "3.5x2"):
        with pytest.raises(argparse.ArgumentTypeError, match="must be WxH"):
            _args.size(text)
    for text in ("65", "-1", "2.5", "", "1e3"):
        with pytest.raises(argparse.ArgumentTypeError, match="must be an integer 0..64"):
            _args.integer(0, 64)(text)
    image = _args.output_file((".png", ".exr"), "image")
    assert image(str(tmp_path / "a.PNG")) == str(tmp_path / "a.PNG")
    (tmp_path / "d.png").mkdir()
    fifo = tmp_path / "f.png"
    os.mkfifo(fifo)
    for path, reason in [(tmp_path / "a.bmp", "unknown image extension '.bmp'"),
                         (tmp_path / "d.png", "is a directory"),
                         (fifo, "exists and is not a regular file"),
                         (tmp_path / "no" / "a.png", "does not exist")]:
        with pytest.raises(argparse.ArgumentTypeError, match=reason):
            image(str(path))
    assert _args.output_directory(str(tmp_path / "new" / "deeper")) == str(tmp_path / "new" /
                                                                         "deeper")
    assert not (tmp_path / "new").exists()  # checked, not created
    with pytest.raises(argparse.ArgumentTypeError, match="exists and is not a directory"):
        _args.output_directory(str(fifo))


def test_distinct_refuses_to_overwrite_an_input(tmp_path, monkeypatch):
    target = tmp_path / "target.png"
    target.write_bytes(b"photo")
    monkeypatch.chdir(tmp_path)
    _args.distinct({"--target": target}, {"--json": "fit.json", "--save-render": "r.png"})
    with pytest.raises(UsageError, match="--save-render target.png is the --target"):
        _args.distinct({"--target": str(target)}, {"--save-render": "target.png"})
    with pytest.raises(UsageError, match="--json and --save-render name the same file"):
        _args.distinct({}, {"--json": "x.out", "--save-render": "./x.out", "--other": None})


def test_render_refuses_to_overwrite_its_scene(tmp_path, capsys):
    scene = tmp_path / "scene.png"  # a scene file with an image's name
    scene.write_text("image 4 3\n")
    assert cli.main(["render", str(scene), "-o", str(scene)]) == 1
    assert "refusing to overwrite it" in one_line(capsys.readouterr().err)
    assert scene.read_text() == "image 4 3\n"


# --- the program: broken commands, closed pipes -------------------------------------------


def test_a_command_module_that_fails_to_import_is_an_error_not_skipped():
    code = ("import sys; sys.modules['rtfit.commands.demo'] = None; from rtfit.cli import main; "
            f"sys.exit(main(['check', {str(SCENES / 'refract.cfg')!r}]))")
    proc = run([sys.executable, "-c", code])
    assert proc.returncode != 0 and proc.stdout == ""
    assert "rtfit.commands.demo" in proc.stderr


@pytest.mark.parametrize("args, status", [
    (["check", SCENES / "refract.cfg"], cli.EXIT_BROKEN_PIPE),
    (["render", "--help"], 0),  # argparse itself ignores a failed write of the help
])
def test_a_closed_standard_output_ends_quietly(args, status):
    read, write = os.pipe()
    os.close(read)  # the reader has gone before rtfit writes, as with | head
    proc = subprocess.Popen(rtfit_argv(*args), stdout=write, stderr=subprocess.PIPE, text=True)
    os.close(write)
    _, err = proc.communicate(timeout=HANG_S)
    assert (proc.returncode, err) == (status, "")


# --- outputs that cannot be written --------------------------------------------------------


def test_convert_into_a_read_only_directory_is_one_line(tmp_path):
    ro = read_only_directory(tmp_path / "ro")
    proc = run(unprivileged(rtfit_argv("convert", SCENES / "crosscheck.cfg", "-o",
                                       ro / "s.xml")))
    assert proc.returncode == 1 and proc.stdout == ""
    assert one_line(proc.stderr) == (f"rtfit convert: error: argument -o/--output: {ro}/s.xml: "
                                     f"directory {ro} is not writable")
    assert listing(ro) == []


def test_a_directory_made_read_only_during_the_render_is_one_line(tmp_path):
    """The check before the work passes; the write after it fails: still one line."""
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    scene = tmp_path / "scene.cfg"
    scene.write_text((SCENES / "refract.cfg").read_text())
    # stopped as Dr.Jit begins to load: after the arguments were checked, before the render
    proc = subprocess.Popen(unprivileged(stopping_at_argv(
        "drjit", "render", scene, "-o", out_dir / "x.exr", "--size", "64x48")),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_until(proc, lambda: is_stopped(proc.pid), "rtfit stopped as Dr.Jit began to load")
    out_dir.chmod(0o555)
    proc.send_signal(signal.SIGCONT)
    out, err = proc.communicate(timeout=HANG_S)
    out_dir.chmod(0o755)
    assert proc.returncode == 1 and out == "", err
    line = one_line(err)
    assert line.startswith(f"rtfit render: error: {out_dir}/x.exr: ")
    assert "is not writable" in line or "Permission denied" in line
    assert listing(out_dir) == []


def test_compare_checks_its_outputs_before_rendering(tmp_path, capsys):
    ro = read_only_directory(tmp_path / "ro")
    proc = run(unprivileged(rtfit_argv("compare", SCENES / "crosscheck.cfg", "--out",
                                       ro / "cmp")))
    assert proc.returncode == 1 and "is not writable" in one_line(proc.stderr)
    scene = tmp_path / "scene.cfg"
    scene.write_text((SCENES / "crosscheck.cfg").read_text())
    assert cli.main(["compare", str(scene), "--json", str(scene), "--out",
                     str(tmp_path / "c")]) == 1
    assert "--json" in one_line(capsys.readouterr().err)
    assert not (tmp_path / "c").exists()


# --- rtfit convert -------------------------------------------------------------------------


def test_convert_writes_the_xml_and_its_meshes_with_the_usual_modes(tmp_path, capsys):
    out = tmp_path / "c.xml"
    assert cli.main(["convert", str(SCENES / "crosscheck.cfg"), "-o", str(out)]) == 0
    assert capsys.readouterr().out == f"wrote {out}\n"
    assert listing(tmp_path) == ["c.xml", "c_meshes", "c_meshes/quad0.ply"]
    umask = os.umask(0)
    os.umask(umask)
    for path in (out, tmp_path / "c_meshes" / "quad0.ply"):
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask, path
    assert '<string name="filename" value="c_meshes/quad0.ply"/>' in out.read_text()


def test_convert_failure_leaves_earlier_outputs_as_they_were(tmp_path, capsys):
    out = tmp_path / "c.xml"
    assert cli.main(["convert", str(SCENES / "crosscheck.cfg"), "-o", str(out)]) == 0
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    bad = tmp_path / "bad.cfg"
    bad.write_text("image 4 3\nbogus\n")
    assert cli.main(["convert", str(bad), "-o", str(out)]) == 1
    assert one_line(capsys.readouterr().err).startswith(f"{bad}:")
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == {
        **before, bad: bad.read_bytes()}
    (tmp_path / "m_meshes").write_text("in the way")
    assert cli.main(["convert", str(SCENES / "crosscheck.cfg"), "-o",
                     str(tmp_path / "m.xml")]) == 1
    assert "(for the meshes): exists and is not a directory" in one_line(
        capsys.readouterr().err)
    assert not (tmp_path / "m.xml").exists()
