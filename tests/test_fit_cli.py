"""``rtfit fit``: progress, the final table, --json, --save-render and exit statuses."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest

import rtfit
from rtfit.cli import main

SCENES = pathlib.Path(__file__).resolve().parents[1] / "scenes"


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, pathlib.Path]:
    """A small refract.cfg and its noise-free render as an EXR target."""
    d = tmp_path_factory.mktemp("fitcli")
    text = (SCENES / "refract.cfg").read_text().replace("image 640 480", "image 80 60")
    scene = d / "small.cfg"
    scene.write_text(text)
    target = d / "target.exr"
    rtfit.write_image(target, rtfit.render(scene))
    uniform = d / "uniform.cfg"
    uniform.write_text("image 40 30\ncamera eye 0 0 5 lookat 0 0 0 up 0 1 0 fovy 40\n"
                       "background 0.5 0.5 0.5\nmaterial glass specular_refraction eta 1.5\n"
                       "sphere center 0 0 0 radius 1 material glass\n")
    blank = d / "blank.exr"
    rtfit.write_image(blank, np.full((30, 40, 3), 0.5, dtype=np.float32))
    return {"dir": d, "scene": scene, "target": target, "uniform": uniform, "blank": blank}


def test_a_converged_fit_prints_progress_and_writes_json_and_render(files, capsys):
    out_json = files["dir"] / "result.json"
    out_png = files["dir"] / "fit.exr"
    code = main(["fit", str(files["scene"]), "--target", str(files["target"]),
                 "--param", "glass.eta", "--param", "mirror.kr:grey",
                 "--init", "glass.eta=1.3", "--init", "mirror.kr=0.7,0.7,0.7",
                 "--json", str(out_json), "--save-render", str(out_png)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    lines = captured.out.splitlines()
    assert any(line.startswith("step   1  cost") and "glass.eta=" in line for line in lines)
    assert any(line.startswith("glass.eta") and "±" in line for line in lines)
    assert any(line.startswith("converged:") for line in lines)
    data = json.loads(out_json.read_text())
    eta = data["params"]["glass.eta"]
    assert abs(eta["value"] - 1.5) < 1e-3 and eta["initial"] == pytest.approx(1.3)
    assert eta["stderr"] >= 0
    assert data["params"]["mirror.kr:grey"]["initial"] == pytest.approx(0.7)
    assert data["converged"] is True and data["result"] == "successful"
    assert data["exposure"] == 1.0
    assert data["steps"] >= 1 and data["renders"] >= data["steps"] and data["seconds"] > 0
    assert len(data["cost"]) >= data["steps"] and data["cost"][-1] <= data["cost"][0]
    render = rtfit.read_image(out_png)
    assert render.shape == (60, 80, 3)
    np.testing.assert_allclose(render, rtfit.read_image(files["target"]), atol=0.05)


def test_a_fit_that_does_not_converge_exits_non_zero_and_still_writes_json(files, capsys):
    out_json = files["dir"] / "failed.json"
    code = main(["fit", str(files["scene"]), "--target", str(files["target"]),
                 "--param", "glass.eta", "--init", "glass.eta=1.3", "--no-scan",
                 "--max-steps", "1", "--json", str(out_json), "--quiet"])
    captured = capsys.readouterr()
    assert code == 3
    assert "did not converge" in captured.err
    assert "step   1" not in captured.out  # --quiet
    data = json.loads(out_json.read_text())
    assert data["converged"] is False and data["result"] == "nonlinear_max_steps_reached"


def test_an_unconstrained_parameter_exits_non_zero(files, capsys):
    code = main(["fit", str(files["uniform"]), "--target", str(files["blank"]),
                 "--param", "glass.eta", "--quiet"])
    captured = capsys.readouterr()
    assert code == 3
    assert "does not constrain glass.eta" in captured.err
    assert "warning:" in captured.err


@pytest.mark.parametrize("extra, fragment", [
    (["--param", "glass.ior"], "unknown parameter 'glass.ior'; valid parameters"),
    (["--param", "glass.eta", "--init", "glass.eta:1.4"], "--init must be NAME=VALUE"),
    (["--param", "glass.eta", "--bound", "glass.eta=2"], "--bound must be NAME=LO:HI"),
    (["--param", "glass.eta", "--method", "newton"], "--method must be one of"),
    (["--param", "glass.eta", "--spp", "0"], "--spp must be a positive integer"),
    (["--param", "glass.eta", "--save-render", "x.bmp"], "unknown image extension"),
])
def test_bad_input_is_one_line_and_exit_1(files, capsys, extra, fragment):
    code = main(["fit", str(files["scene"]), "--target", str(files["target"]), *extra])
    err = capsys.readouterr().err
    assert code == 1
    assert fragment in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_a_missing_target_is_an_error(files, capsys):
    code = main(["fit", str(files["scene"]), "--target", str(files["dir"] / "nope.png"),
                 "--param", "glass.eta"])
    err = capsys.readouterr().err
    assert code == 1 and "no such file" in err


def test_bounds_mask_exposure_and_loss_options(files, capsys):
    mask = files["dir"] / "mask.png"
    m = np.ones((60, 80, 3), dtype=np.float32)
    m[:, :10] = 0.0
    rtfit.write_image(mask, m)
    out_json = files["dir"] / "options.json"
    code = main(["fit", str(files["scene"]), "--target", str(files["target"]),
                 "--param", "glass.eta", "--bound", "glass.eta=1.2:2.0", "--mask", str(mask),
                 "--exposure", "free", "--spp", "1", "--loss", "huber", "--quiet",
                 "--json", str(out_json)])
    assert code == 0, capsys.readouterr().err
    data = json.loads(out_json.read_text())
    assert abs(data["params"]["glass.eta"]["value"] - 1.5) < 1e-3
    assert data["exposure"] == pytest.approx(1.0, abs=1e-3)
    assert data["settings"]["loss"] == "huber" and data["settings"]["spp"] == 1
