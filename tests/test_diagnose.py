"""``rtfit.diagnose`` and ``rtfit diagnose`` on images made by the C++ program.

The images come from the independent C++ reference program (its mistakes build for
the mistaken ones), never from rtfit: each catalogued mistake must be named, alone
and in pairs, on the scene that shows it (tests/helpers.py's MISTAKE_CASES); a correct
image must match, as a float PFM and as an 8-bit PNG; an image of another scene is
unrelated; a scene's own edit that no mistake makes is unexplained.
"""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from helpers import (  # noqa: E402
    MISTAKE_CASES,
    MISTAKE_PAIRS,
    MISTAKE_SIZE,
    ball_scene,
    mistake_scene,
    refused_writing_nothing,
    rtfit_argv,
    run,
)

import rtfit  # noqa: E402
from rtfit import reference  # noqa: E402
from rtfit.cli import main  # noqa: E402
from rtfit.diagnosis import (  # noqa: E402
    MAX_WIDENED,
    MIN_AGREEING,
    TOLERANCE,
    VERDICTS,
    Variants,
    _paths,
    _tree,
)
from rtfit.errors import ExitCode, ImageError  # noqa: E402
from rtfit.integrator import mistakes as catalogue  # noqa: E402

# Mistakes whose differing pixels all have rays that meet one kind of material.
WHERE = {**{m: "glass" for m in catalogue.GLASS},
         "fresnel-swapped": "glass", "no-one-minus-f": "glass", "mirror-sign": "mirror",
         "glass-no-shadow": "shadowed", "shadow-transmits": "shadowed"}
MORE_PAIRS = {("camera-handedness", "ambient-per-light"): "reflect.cfg"}
# A scene no other test renders: a mirror quad, a glass triangle, a checkered emitter, a
# directional and an inverse-square light, a glossy ball, and a square image.
OWN_SCENE = """image 40 40
camera eye 0.5 2 7 lookat 0 0.8 0 up 0 1 0 fovy 45
background 0.1 0.15 0.2
ambient 0.05 0.05 0.05
max_depth 4
light directional direction -1 -2 -1 intensity 0.5 0.5 0.45
light point position 2 4 3 intensity 20 20 20 falloff inverse_square
material floor blinn_phong kd 0.7 0.7 0.6 ks 0.3 0.3 0.3 shininess 20
material lamp emissive radiance 1 0.8 0.5 radiance2 0.2 0.1 0 check_size 0.5
material mirror perfect_specular kr 0.85 0.9 0.9
material glass specular_refraction eta 1.45
plane point 0 0 0 normal 0 1 0 material floor
quad corner -3 0 -2 edge1 6 0 0 edge2 0 2.5 0 material mirror
triangle v0 -1.5 0.2 1 v1 0.5 0.2 1.5 v2 -0.5 2 1.2 material glass
quad corner 1 0.1 0 edge1 1.5 0 0 edge2 0 1.5 0 material lamp
sphere center 1.6 0.6 1.8 radius 0.5 material floor
"""


def _close(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return ((np.abs(a - b) <= TOLERANCE) | (np.isnan(a) & np.isnan(b))).all(axis=-1)


def _same_but_for_acne(scene, image, made, other) -> bool:
    """Whether the C++ program's image with the mistakes ``other`` (acne among them)
    differs from ``image`` (made with ``made`` and acne) only where acne shows in either
    (where each differs from its mistakes' image without acne), but for the agreement's
    allowance."""
    acne = "ray-offset-missing"
    theirs = reference.run(scene, mistakes=other)
    plain = {m: reference.run(scene, mistakes=tuple(x for x in m if x != acne))
             for m in (tuple(made), tuple(other))}
    shows = ~_close(image, plain[tuple(made)]) | ~_close(theirs, plain[tuple(other)])
    return np.count_nonzero(~_close(theirs, image) & ~shows) <= (1 - MIN_AGREEING) * shows.size


@pytest.fixture(scope="module")
def mistakes_binary() -> pathlib.Path:
    return reference.build(mistakes=True)


@pytest.fixture(scope="module")
def refract() -> rtfit.scene.Scene:
    return ball_scene("refract.cfg", MISTAKE_SIZE)


def write_cfg(directory: pathlib.Path, scene, name: str = "scene.cfg") -> pathlib.Path:
    path = directory / name
    path.write_text(rtfit.dump_cfg(scene), encoding="utf-8")
    return path


@pytest.mark.parametrize("mistake", list(MISTAKE_CASES))
def test_each_mistake_the_cpp_program_makes_is_named(mistake, mistakes_binary):
    scene = mistake_scene(mistake)
    image = reference.run(scene, mistakes=(mistake,))
    d = rtfit.diagnose(image, scene)
    label = f"{mistake} on {MISTAKE_CASES[mistake][0]}: {d.lines()}"
    assert d.verdict == "mistakes" and d.mistakes == (mistake,), label
    assert d.explained >= MIN_AGREEING, label
    if mistake in catalogue.BY_PATTERN:  # where it shows, not its values (test_acne_…)
        named = next(c for c in d.candidates if c.mistakes == (mistake,))
        assert named.widened > MAX_WIDENED, label
        for tie in d.ties:  # the same image but for the acne (at the allowance)
            assert _same_but_for_acne(scene, image, (), tie), (tie, label)
    else:
        assert d.rms_after < d.rms_before / 10, label
    assert d.differing > 0 and sum(d.paths.values()) >= d.differing, label
    if mistake in WHERE:
        assert d.paths[WHERE[mistake]] == d.differing, label
        assert d.path_summary.startswith(f"only pixels whose rays {_paths.WORDS[WHERE[mistake]]}")


def test_an_ill_conditioned_mistake_is_named_at_the_scenes_full_depth(mistakes_binary, refract):
    # Without the flip Schlick's F grows up to 32× per level inside glass: float32 and
    # the C++ program's float64 part at many pixels past depth 2. The diagnosis renders
    # the mistake, and every pair with it, in double precision, judged as it is.
    assert refract.max_depth > 2
    variants = Variants(refract, "schlick")
    d = rtfit.diagnose(reference.run(refract, mistakes=("normal-not-flipped",)), refract)
    assert d.verdict == "mistakes" and d.mistakes == ("normal-not-flipped",), d.lines()
    assert variants.ill_conditioned("normal-not-flipped")
    assert variants.double(("normal-not-flipped",))
    assert variants.double(("mirror-sign", "normal-not-flipped"))
    assert not variants.double(("mirror-sign",)) and not variants.double(())
    named = next(c for c in d.candidates if c.mistakes == ("normal-not-flipped",))
    assert named.widened == 0 and named.explained >= MIN_AGREEING
    # Pairs that explain the image as well are ties, each with the flip missing.
    assert all("normal-not-flipped" in t for t in d.ties), d.lines()
    # The well-conditioned variants' spread widens the tolerance at a few edge pixels only.
    assert all(c.widened < 0.01 for c in d.candidates
               if "normal-not-flipped" not in c.mistakes), d.lines()


def test_a_pair_with_the_ill_conditioned_mistake_is_named_at_full_depth(mistakes_binary,
                                                                         refract):
    pair = ("normal-not-flipped", "mirror-sign")
    d = rtfit.diagnose(reference.run(refract, mistakes=pair), refract)
    assert d.verdict == "mistakes" and set(d.mistakes) == set(pair), d.lines()
    named = next(c for c in d.candidates if c.mistakes == d.mistakes)
    assert named.widened == 0  # rendered in double precision, judged as it is
    assert not any(c.matches() for c in d.candidates if len(c.mistakes) == 1)


def test_a_pair_that_gives_a_singles_image_is_reported_as_a_tie(mistakes_binary):
    # At reflect.cfg's depth one level more changes the corridor's far end at fewer
    # pixels than the agreement lets differ: with the mirror's sign wrong too, the C++
    # program's image is the sign mistake's, and both explain it.
    scene = ball_scene("reflect.cfg", MISTAKE_SIZE)
    image = reference.run(scene, mistakes=("mirror-sign", "depth-off-by-one"))
    alone = reference.run(scene, mistakes=("mirror-sign",))
    assert (np.abs(image - alone) <= TOLERANCE).all(axis=-1).mean() >= MIN_AGREEING
    d = rtfit.diagnose(image, scene)
    assert d.verdict == "mistakes" and d.mistakes == ("mirror-sign",), d.lines()
    assert d.ties == [("depth-off-by-one", "mirror-sign")], d.lines()
    assert d.lines()[1] == ("  explained equally by mirror-sign or by depth-off-by-one + "
                            "mirror-sign: the same image within what the file holds on this "
                            "scene")
    assert d.to_json()["explanations"] == [["mirror-sign"], ["depth-off-by-one", "mirror-sign"]]


def test_acne_is_judged_by_its_pattern_only_when_nothing_else_explains(mistakes_binary,
                                                                        refract):
    # Small shadow regions at 64x48 have as large a share of edge pixels as acne has: so
    # acne is judged by where the image differs only after every mistake and pair by
    # value. Glass that casts no shadow is named; acne is compared by its values alone.
    d = rtfit.diagnose(reference.run(refract, mistakes=("glass-no-shadow",)), refract)
    assert d.mistakes == ("glass-no-shadow",), d.lines()
    assert all("ray-offset-missing" not in t for t in d.ties), d.lines()
    acne = next(c for c in d.candidates if c.mistakes == ("ray-offset-missing",))
    assert not acne.matches() and acne.widened == 0
    assert not any("ray-offset-missing" in c.mistakes for c in d.candidates
                   if len(c.mistakes) == 2)  # nor tried in pairs


def test_pairs_with_an_ill_conditioned_mistake_are_judged_as_they_are(mistakes_binary,
                                                                      refract):
    # With the flip missing the glass pixels' float32 renders are rounding noise at full
    # depth; rendered in double precision, its pairs match only an image they explain by
    # their values (judged within a spread at many pixels only where their values grow
    # huge, as with the refracted ray weighted by 1), none this one.
    pair = ("eta-not-inverted", "fresnel-swapped")
    d = rtfit.diagnose(reference.run(refract, mistakes=pair), refract)
    assert d.verdict == "mistakes" and set(d.mistakes) == set(pair), d.lines()
    assert d.ties == [] and d.to_json()["explanations"] == [list(d.mistakes)]
    assert not any(c.matches() for c in d.candidates if "normal-not-flipped" in c.mistakes)
    assert all("normal-not-flipped" in c.mistakes for c in d.candidates
               if c.widened > 1 - MIN_AGREEING), d.lines()


@pytest.mark.parametrize("pair", [*MISTAKE_PAIRS, *MORE_PAIRS], ids="+".join)
def test_two_mistakes_at_once_are_named_together(pair, mistakes_binary):
    scene = ball_scene({**MISTAKE_PAIRS, **MORE_PAIRS}[pair], MISTAKE_SIZE)
    d = rtfit.diagnose(reference.run(scene, mistakes=pair), scene)
    assert d.verdict == "mistakes" and set(d.mistakes) == set(pair), d.lines()
    singles = {c.mistakes: c for c in d.candidates if len(c.mistakes) == 1}
    assert not any(c.matches() for c in singles.values())  # neither alone explains it
    assert all(singles[(m,)].explained < d.explained for m in pair)


def test_a_correct_image_matches_as_float_and_as_8_bit(tmp_path, refract):
    image = reference.run(refract)
    for name in ("student.pfm", "student.png"):
        rtfit.write_image(tmp_path / name, image)  # PNG: the course's linear transfer
        d = rtfit.diagnose(tmp_path / name, refract)
        assert d.verdict == "matches" and d.mistakes == () and d.differing <= (
            1 - MIN_AGREEING) * d.pixels, (name, d.lines())
        assert d.explained is None and d.to_json()["explained"] is None
        assert d.lines() == [f"{tmp_path / name}: 64x48 "
                             f"{'float' if name.endswith('pfm') else '8-bit'}: "
                             "matches the course rules"]
    # RGBE's shared exponent rounds each value to 1/256 of it.
    rtfit.write_image(tmp_path / "student.hdr", image)
    assert rtfit.diagnose(tmp_path / "student.hdr", refract).verdict == "matches"
    # An sRGB-encoded PNG matches when told so, or by its metadata; not as the course's.
    rtfit.write_image(tmp_path / "srgb.png", image, transfer="srgb")
    for transfer, verdict in (("srgb", "matches"), ("auto", "matches"),
                              ("linear", "unexplained")):
        d = rtfit.diagnose(tmp_path / "srgb.png", refract, transfer=transfer)
        assert d.verdict == verdict, (transfer, d.lines())


def test_a_ppm_a_course_program_writes_is_read_as_its_linear_codes(tmp_path, refract):
    # P6, code = round(255 clip(v)), as a course program writes it (no colour metadata:
    # rtfit.read_image's "auto" would take it as sRGB; the diagnosis takes the course's).
    codes = np.rint(np.clip(reference.run(refract), 0, 1) * 255).astype(np.uint8)
    ppm = tmp_path / "student.ppm"
    ppm.write_bytes(b"P6\n64 48\n255\n" + codes.tobytes())
    d = rtfit.diagnose(ppm, refract)
    assert (d.verdict, d.kind) == ("matches", "8-bit"), d.lines()


def test_nan_pixels_agree_only_with_nan(mistakes_binary):
    # no-tir with exact Fresnel: the C++ program's F of sqrt(g² < 0) is NaN, and so are
    # the pixels whose trees meet total internal reflection; rtfit's too.
    scene = ball_scene("tir.cfg", MISTAKE_SIZE)
    image = reference.run(scene, fresnel="exact", mistakes=("no-tir",))
    assert np.isnan(image).any()
    d = rtfit.diagnose(image, scene, fresnel="exact")
    assert (d.verdict, d.mistakes) == ("mistakes", ("no-tir",)), d.lines()
    json.dumps(d.to_json(), allow_nan=False)  # the report is strict JSON


def test_a_mistake_in_an_8_bit_image_is_named(tmp_path, mistakes_binary):
    scene = mistake_scene("mirror-sign")
    rtfit.write_image(tmp_path / "s.png", reference.run(scene, mistakes=("mirror-sign",)))
    d = rtfit.diagnose(tmp_path / "s.png", scene)
    assert (d.verdict, d.mistakes, d.kind) == ("mistakes", ("mirror-sign",), "8-bit")
    # Only the mistakes asked for are tried (and the pair that adds one to the explaining
    # single, which might tie); an unknown one is refused in one line.
    some = rtfit.diagnose(tmp_path / "s.png", scene, mistakes=["fov-axis", "mirror-sign"])
    assert {c.mistakes for c in some.candidates} == {
        (), ("fov-axis",), ("mirror-sign",), ("fov-axis", "mirror-sign")}
    assert some.mistakes == ("mirror-sign",) and some.ties == []
    with pytest.raises(rtfit.RtfitError, match=r"^unknown mistake 'typo'; valid: "):
        rtfit.diagnose(tmp_path / "s.png", scene, mistakes=["typo"])


def test_an_image_of_another_scene_is_unrelated(refract):
    d = rtfit.diagnose(reference.run(ball_scene("reflect.cfg", MISTAKE_SIZE)), refract)
    assert d.verdict == "unrelated" and d.mistakes == (), d.lines()
    assert d.differing > d.pixels / 2


def test_a_difference_no_mistake_makes_is_unexplained(refract):
    # The gold ball's colour changed: no catalogued mistake, alone or paired, does that.
    red = refract.with_values({"gold.kd": (0.2, 0.6, 0.1)})
    d = rtfit.diagnose(reference.run(red), refract)
    assert d.verdict == "unexplained" and d.mistakes == (), d.lines()
    assert d.explained < MIN_AGREEING  # the most any mistake or pair explains
    assert any(len(c.mistakes) == 2 for c in d.candidates)  # pairs were tried
    x, y = d.first_differing
    assert not np.allclose(reference.run(red)[y, x], reference.run(refract)[y, x])
    assert d.paths["direct"] > 0
    # Its course ray tree is listed, and meets the material that changed.
    assert d.tree[0].kind == "camera" and d.tree[0].depth == 0
    assert any("(gold, blinn_phong)" in n.meets for n in d.tree), [n.line() for n in d.tree]
    text = d.lines()
    assert any(line.startswith(f"  first differing pixel: x={x}, y={y}: image ")
               for line in text)
    assert "  its ray tree by the course rules:" in text


def test_the_ray_tree_meets_what_the_cpp_program_meets(refract):
    # The camera ray's object, traced in float64 here, is the C++ program's first hit
    # (its --aov), but at the rims where the two programs' rounding differs.
    _, aov = reference.run_with_aov(refract)
    first = np.full((MISTAKE_SIZE[1], MISTAKE_SIZE[0]), -1)
    for y in range(MISTAKE_SIZE[1]):
        for x in range(MISTAKE_SIZE[0]):
            hit = _tree.nearest(refract, *_tree.camera_ray(refract, x, y))
            if hit is not None:
                first[y, x] = refract.objects.index(hit[1])
    assert (first == aov.first_id).mean() >= MIN_AGREEING
    assert set(np.unique(first)) == set(np.unique(aov.first_id).astype(int))
    assert len(np.unique(first)) > len(refract.objects) / 2  # many objects, and misses


def test_a_scene_of_its_own(tmp_path, mistakes_binary):
    scene = rtfit.parse_cfg(OWN_SCENE)
    assert rtfit.diagnose(reference.run(scene), scene).verdict == "matches"
    for mistake in ("falloff-distance", "mirror-sign", "eta-not-inverted"):
        d = rtfit.diagnose(reference.run(scene, mistakes=(mistake,)), scene)
        assert (d.verdict, d.mistakes) == ("mistakes", (mistake,)), (mistake, d.lines())
    # A square image: fovy as the horizontal field of view changes nothing.
    assert "fov-axis" in d.skipped and "does not change" in d.skipped["fov-axis"]


def test_pairs_skip_mistakes_that_do_not_change_the_scene(refract):
    d = rtfit.diagnose(reference.run(refract.with_values({"red.kd": (0, 0, 1)})), refract)
    tried = {m for c in d.candidates if len(c.mistakes) == 2 for m in c.mistakes}
    assert {"no-tir", "falloff-distance"} <= set(d.skipped)  # no TIR, no 1/r² light
    assert tried and not tried & set(d.skipped)
    exact = rtfit.diagnose(reference.run(refract, fresnel="exact"), refract, fresnel="exact")
    assert exact.verdict == "matches"
    assert all(m not in catalogue.SCHLICK for c in exact.candidates for m in c.mistakes)


def test_the_path_summary_names_a_class_that_holds_the_differing_pixels():
    none = dict.fromkeys(_paths.CLASSES, 0)
    assert _paths.summary({**none, "glass": 500, "deep": 500}, 500) == (
        "only pixels whose rays pass through glass and go three or more bounces deep")
    # Up to 1 - MIN_AGREEING of them may be edges that rounding moved.
    assert _paths.summary({**none, "mirror": 996, "direct": 4}, 1000) == (
        "all but 4 of the 1000 differing pixels' rays reflect in a mirror")
    assert _paths.summary({**none, "mirror": 600, "direct": 400}, 1000) == (
        "by path: via mirror 600 (60 %), direct only 400 (40 %)")
    assert _paths.summary(none, 0) == "no pixel differs"


# --- the command line ---------------------------------------------------------------------


def test_the_command_line_exit_status_json_and_difference_map(tmp_path, capsys, refract,
                                                               mistakes_binary):
    cfg = write_cfg(tmp_path, refract)
    rtfit.write_image(tmp_path / "ok.pfm", reference.run(refract))
    assert main(["diagnose", str(tmp_path / "ok.pfm"), str(cfg)]) == ExitCode.OK
    assert capsys.readouterr().out.endswith("matches the course rules\n")

    rtfit.write_image(tmp_path / "eta.png", reference.run(refract, mistakes=("eta-not-inverted",)))
    out, report = tmp_path / "maps", tmp_path / "report.json"
    status = main(["diagnose", str(tmp_path / "eta.png"), str(cfg), "--out", str(out),
                   "--json", str(report)])
    assert status == ExitCode.FAILED
    text = capsys.readouterr().out
    # One level deeper changes too few of refract.cfg's pixels to show: the same image.
    assert ("explained equally by eta-not-inverted or by depth-off-by-one + eta-not-inverted"
            in text)
    assert "only pixels whose rays pass through glass" in text
    data = json.loads(report.read_text())
    assert data["verdict"] == "mistakes" and data["mistakes"] == ["eta-not-inverted"]
    assert data["explanations"] == [["eta-not-inverted"], ["depth-off-by-one", "eta-not-inverted"]]
    assert data["explained"] >= MIN_AGREEING and data["verdict"] in VERDICTS
    assert set(data["paths"]) == set(_paths.CLASSES)
    assert data["files"] == {"difference": str(out / "difference.png"), "json": str(report)}
    picture = rtfit.read_image(out / "difference.png", transfer="linear")
    assert picture.shape == (48, 64, 3)
    glass = np.all(np.abs(picture - np.array(_paths.COLOURS["glass"]) ** (1 / 2.2)) < 0.1,
                   axis=-1) | np.all(picture[..., :2] > 0.9, axis=-1)  # glass or deep
    assert glass.sum() >= data["differing_pixels"] * MIN_AGREEING

    # --json - prints the JSON alone.
    status = main(["diagnose", str(tmp_path / "eta.png"), str(cfg), "--json", "-"])
    assert status == ExitCode.FAILED
    assert json.loads(capsys.readouterr().out)["mistakes"] == ["eta-not-inverted"]
    assert main(["diagnose", str(tmp_path / "eta.png"), str(cfg), "-q"]) == ExitCode.FAILED
    assert capsys.readouterr().out == ""


def test_the_program_says_unrelated_with_status_3(tmp_path, refract):
    cfg = write_cfg(tmp_path, refract)
    other = reference.run(ball_scene("reflect.cfg", MISTAKE_SIZE))
    rtfit.write_image(tmp_path / "other.exr", other)
    proc = run(rtfit_argv("diagnose", tmp_path / "other.exr", cfg, "--json", "-"))
    assert proc.returncode == ExitCode.FAILED, proc.stderr
    assert json.loads(proc.stdout)["verdict"] == "unrelated"


@pytest.mark.parametrize("case", ["unreadable", "wrong size", "malformed cfg", "missing"])
def test_bad_input_is_one_line_and_writes_nothing(case, tmp_path, capsys, refract):
    cfg = write_cfg(tmp_path, refract)
    image = tmp_path / "student.pfm"
    rtfit.write_image(image, reference.run(refract))
    if case == "unreadable":
        image = tmp_path / "student.png"
        image.write_text("not an image\n")
    elif case == "wrong size":
        image = tmp_path / "small.pfm"
        rtfit.write_image(image, np.zeros((24, 32, 3)))
    elif case == "malformed cfg":
        cfg.write_text(rtfit.dump_cfg(refract) + "sphere center 0 0 0 radius -1 material red\n")
    else:
        image = tmp_path / "none.exr"
    line = refused_writing_nothing(["diagnose", str(image), str(cfg), "--out",
                                    str(tmp_path / "maps"), "--json",
                                    str(tmp_path / "report.json")], tmp_path, capsys)
    expected = {"unreadable": f"rtfit diagnose: error: {image}: ",
                "wrong size": f"rtfit diagnose: error: {image}: image is 32x24, but the "
                              "scene's image statement is 64x48",
                "malformed cfg": f"{cfg}:",
                "missing": f"rtfit diagnose: error: {image}: no such file"}[case]
    assert line.startswith(expected), line


def test_the_library_refuses_a_wrong_size_in_one_line(refract):
    with pytest.raises(ImageError, match=r"^<array>: image is 32x24, but the scene's image "
                                         r"statement is 64x48$"):
        rtfit.diagnose(np.zeros((24, 32, 3)), refract)
    with pytest.raises(ImageError, match=r"^an image must have shape \(H, W, 3\)"):
        rtfit.diagnose(np.zeros((48, 64)), refract)


def test_possible_ties_are_screened_on_a_grid_of_pixels_only_in_large_images():
    from rtfit.diagnosis import SCREEN_PIXELS, SCREEN_STEP
    from rtfit.diagnosis._agreement import observe

    assert observe(np.zeros((48, 64, 3))).sampled(SCREEN_STEP, SCREEN_PIXELS) is None
    values = np.random.default_rng(0).random((480, 640, 3)).astype(np.float32)
    grid = observe(values).sampled(SCREEN_STEP, SCREEN_PIXELS)
    assert grid.values.shape == (120, 160, 3) and grid.kind == "float"
    # A render off by more than the tolerance in its left half: a quarter-resolution grid
    # sees the same share agree.
    render = values.copy()
    render[:, :320] += 0.1
    assert grid.agrees(render[::SCREEN_STEP, ::SCREEN_STEP]).mean() == pytest.approx(
        observe(values).agrees(render).mean(), abs=0.01)


@pytest.mark.parametrize("pair,name", [
    (("camera-handedness", "ray-offset-missing"), "reflect.cfg"),
    (("mirror-sign", "ray-offset-missing"), "reflect.cfg"),
    (("eta-not-inverted", "ray-offset-missing"), "refract.cfg"),
    (("ray-offset-missing", "shadow-transmits"), "refract.cfg")], ids=lambda p: "+".join(p)
    if isinstance(p, tuple) else p)
def test_acne_is_named_on_top_of_a_second_mistake(pair, name, mistakes_binary):
    # The second mistake explains part of the image by its values; what differs from its
    # render is acne's speckle, on surfaces.
    scene = ball_scene(name, MISTAKE_SIZE)
    d = rtfit.diagnose(reference.run(scene, mistakes=pair), scene)
    assert d.verdict == "mistakes" and d.mistakes == pair and d.ties == [], d.lines()
    assert d.explained >= MIN_AGREEING, d.lines()
    other = next(m for m in pair if m != "ray-offset-missing")
    single = next(c for c in d.candidates if c.mistakes == (other,))
    assert not single.matches() and single.explained < d.explained


def test_ties_are_only_mistakes_that_render_the_same(mistakes_binary, refract):
    # The C++ program's image of eta-not-inverted + normal-not-flipped is
    # normal-not-flipped's alone (inside the glass the flip's absence leaves n = η): the
    # two, and depth-off-by-one with the flip missing, are the ties; a wrong r0 with it
    # changes the image, which double precision resolves: neither a tie nor possible.
    pair = ("eta-not-inverted", "normal-not-flipped")
    image = reference.run(refract, mistakes=pair)
    d = rtfit.diagnose(image, refract)
    assert d.verdict == "mistakes" and d.mistakes == ("normal-not-flipped",), d.lines()
    assert pair in d.ties, d.lines()
    assert ("normal-not-flipped", "schlick-wrong-r0") not in d.ties, d.lines()
    r0 = next(c for c in d.candidates if c.mistakes == ("normal-not-flipped",
                                                        "schlick-wrong-r0"))
    assert not r0.matches() and d.possible == [], d.lines()
    for tie in d.explanations:  # each gives the C++ program's image
        theirs = reference.run(refract, mistakes=tie)
        assert (np.abs(theirs - image) <= TOLERANCE).all(axis=-1).mean() >= MIN_AGREEING, tie
    assert d.lines()[1].endswith("the same image within what the file holds on this scene")


def test_a_pair_float32_cannot_tell_from_the_ill_conditioned_mistake_is_named(mistakes_binary,
                                                                              refract):
    # Schlick's r0 wrong too changes the glass pixels by less than float32's rounding of
    # the flip's missing, grown over five levels: in double precision it is named.
    pair = ("normal-not-flipped", "schlick-wrong-r0")
    d = rtfit.diagnose(reference.run(refract, mistakes=pair), refract)
    assert d.verdict == "mistakes" and d.mistakes == pair, d.lines()
    assert d.ties == [] and d.possible == [], d.lines()
    alone = next(c for c in d.candidates if c.mistakes == ("normal-not-flipped",))
    assert not alone.matches(), d.lines()


def test_acne_on_top_of_an_ill_conditioned_mistake_is_named(mistakes_binary, refract):
    # At full depth the missing flip's float32 render is rounding noise at many glass
    # pixels; in double precision it explains the image by its values but for acne's
    # speckle, which leaves fewer pixels to acne than any other mistake under it.
    pair = ("normal-not-flipped", "ray-offset-missing")
    d = rtfit.diagnose(reference.run(refract, mistakes=pair), refract)
    assert d.verdict == "mistakes" and d.mistakes == pair, d.lines()
    assert d.explained >= MIN_AGREEING, d.lines()


@pytest.mark.parametrize("pair,name", [
    (("ray-offset-missing", "schlick-wrong-cosine"), "refract.cfg"),
    (("normal-not-flipped", "ray-offset-missing"), "own")], ids=lambda p: "+".join(p)
    if isinstance(p, tuple) else p)
def test_acne_over_a_mistake_whose_pixels_it_covers_is_a_tie(pair, name, mistakes_binary):
    # The second mistake shows only where acne shows too (glass, whose every ray may
    # meet the surface it leaves): acne alone and acne on top of it leave the same
    # pixels to acne's speckle, so both are reported, each the same image but for the acne.
    scene = rtfit.parse_cfg(OWN_SCENE) if name == "own" else ball_scene(name, MISTAKE_SIZE)
    image = reference.run(scene, mistakes=pair)
    d = rtfit.diagnose(image, scene)
    assert d.verdict == "mistakes" and pair in d.explanations, d.lines()
    assert all("ray-offset-missing" in e for e in d.explanations), d.lines()
    assert d.lines()[1].endswith("the same image on this scene but for the acne, judged by "
                                 "where it shows"), d.lines()
    for other in d.explanations:
        assert _same_but_for_acne(scene, image, pair, other), (other, d.lines())
