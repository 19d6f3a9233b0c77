"""The catalogue of common mistakes: each agrees with the C++ program's own implementation.

For every mistake of :mod:`rtfit.integrator.mistakes`, rtfit's render with that mistake
must agree with the C++ reference program's mistakes build (``-DRTFIT_MISTAKES``,
``--mistake ID``) by the agreement rule tests/test_reference.py holds the correct rules
to, and must differ visibly from the correct render, so that the comparison can fail.
"""

from __future__ import annotations

import doctest
import pathlib
import subprocess
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from helpers import (  # noqa: E402
    CLASS_BOUNDS,
    MIN_AGREEING,
    MISTAKE_CASES,
    MISTAKE_PAIRS,
    MISTAKE_SIZE,
    TOLERANCE,
    ball_scene,
    classify,
    mistake_scene,
)

import rtfit  # noqa: E402
from rtfit import reference  # noqa: E402
from rtfit.diagnosis import ACNE_SPECKLE, Variants, _speckle  # noqa: E402
from rtfit.errors import ReferenceProgramError, RenderError  # noqa: E402
from rtfit.integrator import mistakes, rules  # noqa: E402

# A mistake is visible when more pixels than the agreement lets differ (1 − MIN_AGREEING),
# twice over, change by more than VISIBLE from the correct render: ten times the agreement
# tolerance, about 5 of 255 levels.
VISIBLE = 10 * TOLERANCE
VISIBLE_SHARE = 2 * (1 - MIN_AGREEING)


@pytest.fixture(scope="module")
def mistakes_binary() -> pathlib.Path:
    return reference.build(mistakes=True)


def check_agreement(scene, made: tuple[str, ...], label: str) -> None:
    """rtfit and the C++ program agree on ``scene`` with the mistakes ``made``, as
    tests/test_reference.py requires of the correct rules; and the mistakes show."""
    ours = rtfit.render(scene, mistakes=made)
    theirs, aov = reference.run_with_aov(scene, mistakes=made)
    assert ours.shape == theirs.shape
    assert np.isfinite(ours).all() and np.isfinite(theirs).all()
    bad = (np.abs(ours - theirs) > TOLERANCE).any(axis=-1)
    counts = classify(bad, aov)
    report = (f"{label}: {np.count_nonzero(bad)}/{bad.size} pixels differ by > {TOLERANCE} "
              f"({', '.join(f'{k} {v}' for k, v in counts.items())})")
    assert np.count_nonzero(bad) <= (1 - MIN_AGREEING) * bad.size, report
    for name, bound in CLASS_BOUNDS.items():
        assert counts[name] <= bound * bad.size, report
    correct = rtfit.render(scene)
    changed = (np.abs(ours - correct) > VISIBLE).any(axis=-1).mean()
    assert changed > VISIBLE_SHARE, f"{label}: only {changed:.2%} of the pixels change"


def test_docstring_examples():
    result = doctest.testmod(mistakes, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 2 and result.failed == 0


def test_the_catalogue_names_each_mistake_once_with_its_rule():
    assert set(MISTAKE_CASES) == set(mistakes.IDS)
    assert len(mistakes.IDS) == len(mistakes.CATALOGUE)
    for m in mistakes.CATALOGUE:
        assert m.id.replace("-", "").isalnum() and m.id == m.id.lower(), m.id
        assert m.description and "\n" not in m.description
        assert callable(getattr(rules, m.rule)), m.rule


@pytest.mark.parametrize("mistake", [m for m in MISTAKE_CASES if m not in mistakes.BY_PATTERN])
def test_each_mistake_agrees_with_the_cpp_program(mistake, mistakes_binary):
    check_agreement(mistake_scene(mistake), (mistake,), f"{mistake} on {MISTAKE_CASES[mistake][0]}")


def test_shadow_rays_pass_mirrors_by_their_kr(mistakes_binary):
    # On reflect.cfg only mirrors cast shadows (one of them tinted, kr 0.8 0.88 0.9):
    # with the mistake they pass kr of the light, so the shadows take the mirror's colour.
    scene = ball_scene("reflect.cfg", MISTAKE_SIZE)
    made = ("shadow-transmits",)
    check_agreement(scene, made, "shadow-transmits on reflect.cfg")
    # It only lets light into shadows: no pixel darkens.
    assert (rtfit.render(scene, mistakes=made) >= rtfit.render(scene) - TOLERANCE).all()


@pytest.mark.parametrize("name", ["reflect.cfg", "refract.cfg"])
def test_acne_agrees_with_the_cpp_program_where_it_shows(name, mistakes_binary):
    # Without the offset a secondary ray meets the surface it leaves where the hit point
    # rounds to its far side: float32 and float64 round differently, so the two show acne
    # at different pixels. They agree on where it can show (surfaces, not the background),
    # on how much of the image it covers, and that it is speckle.
    scene = ball_scene(name, MISTAKE_SIZE)
    made = ("ray-offset-missing",)
    changed = {}
    for label, image, correct in (
            ("rtfit", rtfit.render(scene, mistakes=made), rtfit.render(scene)),
            ("C++", reference.run(scene, mistakes=made), reference.run(scene))):
        assert np.isfinite(image).all()
        changed[label] = (np.abs(image - correct) > TOLERANCE).any(axis=-1)
        assert changed[label].mean() > VISIBLE_SHARE, label
        assert _speckle(changed[label]) >= ACNE_SPECKLE, label
    background = Variants(scene, "schlick").classes()["background"]
    assert not any((c & background).any() for c in changed.values())
    share = {k: v.mean() for k, v in changed.items()}
    # How many pixels a hit's rounding puts on the far side: within a factor of 2.
    assert 0.5 < share["rtfit"] / share["C++"] < 2, share


def test_no_tir_with_exact_fresnel_is_nan_where_the_cpp_program_writes_nan(mistakes_binary):
    # Exact F of g = sqrt(g² < 0) is NaN in C++, and so is every pixel whose tree meets
    # total internal reflection; rtfit's pixels are NaN there too, and agree elsewhere.
    scene = ball_scene("tir.cfg", MISTAKE_SIZE)
    ours = rtfit.render(scene, fresnel="exact", mistakes=("no-tir",))
    theirs = reference.run(scene, fresnel="exact", mistakes=("no-tir",))
    nan = np.isnan(theirs).any(axis=-1)
    assert nan.mean() > VISIBLE_SHARE
    np.testing.assert_array_equal(np.isnan(ours).any(axis=-1), nan)
    bad = (np.abs(ours - theirs)[~nan] > TOLERANCE).any(axis=-1)
    assert np.count_nonzero(bad) <= (1 - MIN_AGREEING) * nan.size


@pytest.mark.parametrize("pair", list(MISTAKE_PAIRS), ids="+".join)
def test_two_mistakes_at_once(pair, mistakes_binary):
    scene = ball_scene(MISTAKE_PAIRS[pair], MISTAKE_SIZE)
    check_agreement(scene, pair, f"{' + '.join(pair)} on {MISTAKE_PAIRS[pair]}")
    # Each of the two shows: the pair differs from either alone.
    both = rtfit.render(scene, mistakes=pair)
    for one in pair:
        alone = rtfit.render(scene, mistakes=(one,))
        assert (np.abs(both - alone) > VISIBLE).any(axis=-1).mean() > VISIBLE_SHARE, one


def test_no_mistakes_is_the_course_render():
    scene = ball_scene("refract.cfg", MISTAKE_SIZE)
    np.testing.assert_array_equal(rtfit.render(scene, mistakes=()), rtfit.render(scene))
    assert rtfit.Renderer(scene, size=MISTAKE_SIZE).integrator.settings.mistakes == frozenset()


def test_an_unknown_mistake_is_refused_with_one_line(mistakes_binary, tmp_path):
    scene = ball_scene("refract.cfg", MISTAKE_SIZE)
    for given in (["no-such-mistake"], "mirror-sign no-such-mistake"):
        with pytest.raises(RenderError) as info:
            rtfit.render(scene, mistakes=given)
        message = str(info.value)
        assert message.startswith("unknown mistake 'no-such-mistake'; valid: ")
        assert "\n" not in message and all(i in message for i in mistakes.IDS)
    import mitsuba as mi

    with pytest.raises(RuntimeError, match="course: unknown mistake 'typo'; valid: "):
        mi.load_dict({"type": "course", "mistakes": "no-tir typo"})
    # The C++ program's own check: exit 2, one line naming the valid ids.
    cfg = tmp_path / "scene.cfg"
    cfg.write_text(rtfit.dump_cfg(scene))
    proc = subprocess.run([str(mistakes_binary), str(cfg), str(tmp_path / "o.pfm"),
                           "--mistake", "typo"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.startswith("unknown mistake 'typo'; valid: eta-not-inverted, ")
    assert len(proc.stderr.splitlines()) == 1
    with pytest.raises(ReferenceProgramError, match="unknown mistake 'typo'"):
        reference.run(cfg, mistakes=("typo",))


def test_the_plain_program_has_no_mistakes(tmp_path):
    # Without -DRTFIT_MISTAKES the program knows no --mistake option.
    cfg = tmp_path / "scene.cfg"
    cfg.write_text(rtfit.dump_cfg(ball_scene("refract.cfg", (8, 6))))
    proc = subprocess.run([str(reference.build()), str(cfg), str(tmp_path / "o.pfm"),
                           "--mistake", "no-tir"], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.startswith("usage:")


def test_settings_that_cannot_make_mistakes_are_refused():
    scene = ball_scene("refract.cfg", MISTAKE_SIZE)
    with pytest.raises(rtfit.errors.RtfitError, match="mistakes need branching=deterministic"):
        rtfit.render(scene, branching="stochastic", mistakes=("no-tir",))
    with pytest.raises(rtfit.errors.RtfitError, match="schlick-wrong-r0 alter Schlick's F"):
        rtfit.render(scene, fresnel="exact", mistakes=("schlick-wrong-r0",))
    r = rtfit.Renderer(scene, size=MISTAKE_SIZE, mistakes=("no-tir",))
    with pytest.raises(RuntimeError, match="derivative renders do not make mistakes"):
        r.integrator.render_forward(r.mi_scene, r.params)
