"""``rtfit demo`` (what ``make demo`` runs): renders both course scenes and recovers η."""

from __future__ import annotations

import pytest

from rtfit.cli import main
from rtfit.imageio import read_image


@pytest.mark.slow
def test_demo_renders_both_scenes_and_recovers_eta(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path)]) == 0
    for name in ("reflect", "refract"):
        assert read_image(tmp_path / f"{name}.exr").shape == (480, 640, 3)
        assert read_image(tmp_path / f"{name}.png").shape == (480, 640, 3)
    assert read_image(tmp_path / "target.png").shape == (240, 320, 3)
    line = next(l for l in capsys.readouterr().out.splitlines() if l.startswith("fit from"))
    eta = float(line.split(":")[1].split("±")[0])
    # the demo's target: noise 0.01 and 8-bit codes at 320×240; 1e-3 is over 10 of the
    # error bars its fit reports
    assert abs(eta - 1.5) < 1e-3
