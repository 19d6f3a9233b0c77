"""``rtfit fit``: progress, the table, outputs, destinations checked first, exit statuses.

(Ctrl-C during a fit is tested with the other signals in ``tests/test_interrupts.py``.)
"""

from __future__ import annotations

import json
import os
import pathlib

import numpy as np
import pytest
from helpers import small_refract

import rtfit
from rtfit.cli import main

# A 1-spp fit stops on the staircase of pixel centres that edges cross: at 80×60, 1e-3 of
# η moves the edges seen through the large ball by ~1/40 pixel (its FD step, 0.03, moves
# them half a pixel); a free gain, fitted with it, is held by the same few pixels.
ETA_STAIRCASE = 1e-3
GAIN_STAIRCASE = 1e-3
# a fit of a noise-free target leaves no pixel centre on the wrong side of an edge (that
# would differ by the edge's contrast, ≫ this): only the rounding of near-exact values
FITTED_RENDER = 0.05
# error bars cover the truth within this many standard errors (a normal deviate beyond
# 4 σ: once in 16 000)
COVERAGE = 4.0
# residual.exr is render − target in float32: ulp ≤ 6e-8 for values ≤ 1, with margin
FLOAT32_DIFFERENCE = 1e-5


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, pathlib.Path]:
    """A small refract.cfg, its noise-free render as an EXR target, and a blank image."""
    d = tmp_path_factory.mktemp("fitcli")
    scene, target = small_refract(d, 80, 60)
    blank = d / "blank.exr"
    rtfit.write_image(blank, np.full((60, 80, 3), 0.5, dtype=np.float32))
    return {"dir": d, "scene": scene, "target": target, "blank": blank}


def fit_args(files: dict[str, pathlib.Path], *extra: object) -> list[str]:
    return ["fit", str(files["scene"]), "--target", str(files["target"]), *map(str, extra)]


def test_a_converged_fit_prints_progress_and_writes_every_output(files, capsys):
    d = files["dir"]
    code = main(fit_args(files, "--param", "glass.eta", "--param", "mirror.kr:grey",
                         "--init", "glass.eta=1.48", "--init", "mirror.kr=0.8,0.8,0.8",
                         "--json", d / "result.json", "--save-render", d / "fit.exr",
                         "--save-residual", d / "residual.exr", "--save-scene", d / "fit.cfg"))
    captured = capsys.readouterr()
    assert code == 0, captured.err
    lines = captured.out.splitlines()
    assert any(line.startswith("step   1  cost") and "glass.eta=" in line
               for line in captured.err.splitlines())  # progress goes to standard error
    assert any(line.startswith("glass.eta") and "±" in line for line in lines)
    assert any(line.startswith("converged:") for line in lines)
    data = json.loads((d / "result.json").read_text())
    eta = data["params"]["glass.eta"]
    assert abs(eta["value"] - 1.5) < ETA_STAIRCASE and eta["initial"] == pytest.approx(1.48)
    assert data["converged"] is True and data["status"] == "converged"
    assert set(data["timing"]) >= {"imports", "compile", "renders", "solver", "total"}
    assert data["steps"] >= 1 and data["renders"] >= data["steps"]
    render = rtfit.read_image(d / "fit.exr")
    np.testing.assert_allclose(render, rtfit.read_image(files["target"]), atol=FITTED_RENDER)
    residual = rtfit.read_image(d / "residual.exr")
    np.testing.assert_allclose(residual, render - rtfit.read_image(files["target"]),
                               atol=FLOAT32_DIFFERENCE)
    fitted = rtfit.load_cfg(d / "fit.cfg")
    assert fitted.parameters()["glass.eta"].value[0] == pytest.approx(eta["value"])


def test_a_fit_that_does_not_converge_exits_3_and_still_writes_json(files, capsys):
    out_json = files["dir"] / "failed.json"
    code = main(fit_args(files, "--param", "glass.eta", "--init", "glass.eta=1.3",
                         "--no-scan", "--max-steps", "1", "--json", out_json, "--quiet"))
    captured = capsys.readouterr()
    assert code == 3
    assert "did not converge: max_steps: " in captured.err and "step budget" in captured.err
    assert captured.err.count("max_steps") == 1, captured.err  # the status once
    assert "step   1" not in captured.err  # --quiet
    data = json.loads(out_json.read_text())
    assert data["converged"] is False and data["status"] == "max_steps"


def test_a_constant_target_is_unidentifiable_not_converged(files, capsys):
    code = main(["fit", str(files["scene"]), "--target", str(files["blank"]),
                 "--param", "glass.eta", "--quiet"])
    captured = capsys.readouterr()
    assert code == 3
    assert "constant" in captured.err and "converged:" not in captured.out


@pytest.mark.parametrize("extra, fragment", [
    (["--param", "glas.eta"], "unknown parameter 'glas.eta'; did you mean 'glass.eta'?"),
    (["--param", "sphere0.center:w"], "unknown selector 'w'"),
    (["--param", "glass.eta", "--init", "glass.eta:1.4"], "must be NAME=VALUE"),
    (["--param", "glass.eta", "--bound", "glass.eta=2"], "must be NAME=LO:HI"),
    (["--param", "glass.eta", "--method", "newton"], "invalid choice: 'newton'"),
    (["--param", "glass.eta", "--spp", "0"], "must be an integer 1..4096"),
    (["--param", "glass.eta", "--save-render", "x.bmp"], "unknown image extension"),
    (["--param", "glass.eta", "--json", "result.txt"], "unknown JSON file extension"),
])
def test_bad_input_is_one_line_and_exit_1(files, capsys, extra, fragment):
    code = main(fit_args(files, *extra))
    err = capsys.readouterr().err
    assert code == 1
    assert fragment in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_destinations_are_checked_before_the_fit(files, capsys, tmp_path):
    """A missing or read-only directory, or an output that is an input, is refused at
    once: no solver step runs, nothing is written."""
    readonly = tmp_path / "ro"
    readonly.mkdir()
    readonly.chmod(0o555)
    try:
        cases = [
            (["--json", tmp_path / "missing" / "r.json"], "does not exist"),
            (["--save-residual", tmp_path / "missing" / "r.exr"], "does not exist"),
            (["--save-render", readonly / "r.exr"], "not writable")
            if not os.access(readonly, os.W_OK) else None,
            (["--save-render", files["target"]], "is the --target input"),
            (["--save-scene", files["scene"]], "is the SCENE.cfg input"),
        ]
        for case in filter(None, cases):
            option, fragment = case
            before = files["scene"].read_bytes()
            code = main(fit_args(files, "--param", "glass.eta", *option))
            captured = capsys.readouterr()
            assert code == 1 and fragment in captured.err, captured.err
            assert "step" not in captured.err
            assert files["scene"].read_bytes() == before
    finally:
        readonly.chmod(0o755)


def test_geometry_and_camera_parameters_on_the_command_line(files, capsys):
    out_json = files["dir"] / "geometry.json"
    code = main(fit_args(files, "--param", "glass.eta", "--param", "sphere4.radius",
                         "--param", "camera.fovy", "--init", "glass.eta=1.48",
                         "--quiet", "--json", out_json))
    captured = capsys.readouterr()
    data = json.loads(out_json.read_text())
    assert code == 0, captured.err
    assert set(data["params"]) == {"glass.eta", "sphere4.radius", "camera.fovy"}
    assert data["correlation"]["names"] == ["glass.eta", "sphere4.radius", "camera.fovy"]
    for name, truth in (("glass.eta", 1.5), ("sphere4.radius", 0.7), ("camera.fovy", 40.0)):
        value, se = data["params"][name]["value"], data["params"][name]["stderr"]
        assert abs(value - truth) < COVERAGE * se, (name, value, se)


def test_bounds_mask_exposure_and_loss_options(files, capsys):
    mask = files["dir"] / "mask.png"
    m = np.ones((60, 80, 3), dtype=np.float32)
    m[:, :10] = 0.0
    rtfit.write_image(mask, m)
    out_json = files["dir"] / "options.json"
    # (the start is the truth: this checks that the options reach the fit, not the basin
    # of a robust loss on a pixel-centre staircase, whose local minima near the answer
    # test_fit_verdicts_cli.py meets)
    code = main(fit_args(files, "--param", "glass.eta", "--bound", "glass.eta=1.2:2.0",
                         "--init", "glass.eta=1.5", "--mask", mask, "--exposure", "free",
                         "--spp", "1", "--loss", "huber", "--quiet", "--json", out_json))
    assert code == 0, capsys.readouterr().err
    data = json.loads(out_json.read_text())
    assert abs(data["params"]["glass.eta"]["value"] - 1.5) < ETA_STAIRCASE
    assert data["exposure"] == pytest.approx(1.0, abs=GAIN_STAIRCASE)
    assert data["settings"]["loss"] == "huber" and data["settings"]["spp"] == 1
