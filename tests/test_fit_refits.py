"""``refits``: the whole fit again with other sample patterns, their mean and spread.

The combination is checked against the single fits it is made of (the same seeds run
alone: renders are deterministic, so they give the same numbers), on a small photo-like
target of a glass ball before a checker (pixel-integrated model, free exposure).
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from helpers import ball_scene

import rtfit
from rtfit.cli import main
from rtfit.errors import ParameterError
from rtfit.fitting import _refits

# the combination is float64 arithmetic of the single fits' numbers: a mean of two
# (a few ulp, 1e-15) and sums of 3×3 covariances (cancellation: 1e-12)
MEAN_RTOL = 1e-15
SUM_RTOL = 1e-12


def _ball(eta: float) -> rtfit.Scene:
    # the calibration photo's scene, small and with max_depth 6 (a faster test)
    return ball_scene("photo.cfg", (64, 48), max_depth=6, values={"glass.eta": eta})


@pytest.fixture(scope="module")
def ball(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("refits")
    cfg = d / "ball.cfg"
    cfg.write_text(rtfit.dump_cfg(_ball(1.5)))
    truth = _ball(1.52)
    target = d / "target.exr"
    rtfit.write_image(target, 0.8 * rtfit.render(truth, spp=256, fresnel="exact", seed=9))
    return cfg, target


def _fit(cfg, target, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return rtfit.fit(cfg, target, ["glass.eta", "sphere0.radius"], exposure="free",
                         fresnel="exact", throw=False, **kw)


def test_the_result_is_the_mean_of_the_single_fits_and_their_spread_joins_the_error_bars(ball):
    cfg, target = ball
    combined = _fit(*ball, refits=1)
    singles = [_fit(cfg, target, seed=_refits.REFIT_SEED_STRIDE * k) for k in range(2)]
    assert [r["seed"] for r in combined.refits] == [0, 1000]
    names = combined.names
    points = np.array([[s[n] for n in names] + [s.exposure] for s in singles])
    # the same seeds render the same images: the single fits are reproduced exactly
    np.testing.assert_array_equal([[r[n] for n in names] + [r["exposure"]]
                                   for r in combined.refits], points)
    np.testing.assert_allclose([combined[n] for n in names], points[:, :-1].mean(axis=0),
                               rtol=MEAN_RTOL)
    assert combined.exposure == pytest.approx(points[:, -1].mean(), rel=MEAN_RTOL)
    own = np.mean([s.covariance for s in singles], axis=0)
    spread = np.cov(points, rowvar=False, ddof=1) / 2
    np.testing.assert_allclose(combined.covariance, own + spread, rtol=SUM_RTOL)
    for j, n in enumerate(names):
        assert combined.stderr[n] ** 2 == pytest.approx(own[j, j] + spread[j, j], rel=SUM_RTOL)
        model = np.mean([s.stderr_model[n] ** 2 for s in singles]) + spread[j, j]
        assert combined.stderr_model[n] ** 2 == pytest.approx(model, rel=SUM_RTOL)
    assert combined.renders == sum(s.renders for s in singles)
    assert combined.settings["refits"] == 1 and combined.settings["seeds"] == [0, 1000]
    assert combined.converged == all(s.converged for s in singles)
    assert any(w.startswith("the estimates are the mean of 2 fits") for w in combined.warnings)
    assert combined.scene.owner("glass").eta == pytest.approx(combined["glass.eta"])
    # the patterns do move this fit: the spread is a measured, non-zero term
    assert spread[0, 0] > 0


@pytest.mark.parametrize("value", [-1, 1.5, True, 65, "2"])
def test_refits_must_be_a_small_non_negative_integer(ball, value):
    with pytest.raises(ParameterError, match="refits must be"):
        _fit(*ball, refits=value)


def test_refits_need_a_pixel_integrated_model(ball):
    with pytest.raises(ParameterError, match="pixel-integrated"):
        _fit(*ball, refits=1, spp=1)


def test_refits_on_the_command_line(ball, tmp_path, capsys):
    cfg, target = ball
    out = tmp_path / "fit.json"
    code = main(["fit", str(cfg), "--target", str(target), "--param", "glass.eta",
                 "--exposure", "free", "--fresnel", "exact", "--refits", "1", "--quiet",
                 "--json", str(out)])
    assert code == 0, capsys.readouterr().err
    data = json.loads(out.read_text())
    assert data["settings"]["refits"] == 1 and len(data["refits"]) == 2
    assert data["params"]["glass.eta"]["value"] == pytest.approx(
        np.mean([r["glass.eta"] for r in data["refits"]]), rel=SUM_RTOL)  # via JSON


def test_seeds_wrap_at_32_bits(ball):
    """The largest seed the CLI accepts: its second pattern (seed + 1) and its refit wrap
    around as the renders' 32-bit seeds do, instead of failing."""
    assert _refits.seeds(7, 3) == [7, 1007, 2007]
    assert _refits.seeds(2**32 - 1, 2) == [2**32 - 1, _refits.REFIT_SEED_STRIDE - 1]
    result = _fit(*ball, seed=2**32 - 1, refits=1)
    assert result.settings["seeds"] == [2**32 - 1, _refits.REFIT_SEED_STRIDE - 1]
    assert all(r["status"] in ("converged", "stalled") for r in result.refits)
    assert abs(result["glass.eta"] - 1.52) < 0.01  # a sanity bound: this test is about seeds
