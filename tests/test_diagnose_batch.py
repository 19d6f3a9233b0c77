"""A batch of images of one scene (``rtfit.diagnose([...], scene)``, ``rtfit diagnose
IMAGE... SCENE.cfg``): the same diagnoses as one image at a time, every render made once.

The images come from the C++ reference program (its mistakes build for the mistaken
ones), as in tests/test_diagnose.py.
"""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from helpers import MISTAKE_PAIRS, MISTAKE_SIZE, ball_scene, refused_writing_nothing  # noqa: E402

import rtfit  # noqa: E402
from rtfit import reference  # noqa: E402
from rtfit.cli import main  # noqa: E402
from rtfit.diagnosis import map_names  # noqa: E402
from rtfit.errors import ExitCode  # noqa: E402

PAIR = next(p for p, name in MISTAKE_PAIRS.items() if name == "refract.cfg")


@pytest.fixture(scope="module")
def refract() -> rtfit.scene.Scene:
    return ball_scene("refract.cfg", MISTAKE_SIZE)


@pytest.fixture(scope="module")
def images(refract) -> dict[str, np.ndarray]:
    """A correct image, one with one mistake, one with two."""
    reference.build(mistakes=True)
    return {"correct": reference.run(refract),
            "single": reference.run(refract, mistakes=("mirror-sign",)),
            "pair": reference.run(refract, mistakes=PAIR)}


def write_cfg(directory: pathlib.Path, scene) -> pathlib.Path:
    path = directory / "scene.cfg"
    path.write_text(rtfit.dump_cfg(scene), encoding="utf-8")
    return path


def test_a_batch_gives_the_single_results_and_renders_each_variant_once(refract, images):
    alone = [rtfit.diagnose(image, refract) for image in images.values()]
    batch = rtfit.diagnose([*images.values(), images["single"], images["pair"]], refract)
    assert isinstance(batch, list) and batch[:3] == alone  # every field but the render counts
    assert batch[3:] == alone[1:] and batch[3].renders == batch[4].renders == 0
    batch = batch[:3]
    assert [d.to_json()["verdict"] for d in batch] == ["matches", "mistakes", "mistakes"]
    assert batch[1].mistakes == ("mirror-sign",) and set(batch[2].mistakes) == set(PAIR)
    # Alone, each image renders the course rules, and what it needs of the variants; in
    # the batch, each render is made once (an image again renders nothing, above).
    assert alone[0].renders == batch[0].renders == 1
    assert batch[1].renders == alone[1].renders - 1  # the course render kept
    # and the singles, the classes and the single's pairs that the pair image needs too
    assert alone[2].renders - alone[1].renders <= batch[2].renders < alone[2].renders - 1
    assert all(0 < d.render_seconds <= d.seconds for d in alone)
    # Any iterable that is not a path or an array is a batch, of one image too.
    assert rtfit.diagnose(iter([images["correct"]]), refract) == [alone[0]]


def test_the_maps_of_a_batch_are_named_by_the_images_paths():
    assert map_names(["/c/alice/out.png", "/c/bob/out.png"]) == [
        "alice/out-difference.png", "bob/out-difference.png"]
    assert map_names(["/c/a.png", "/c/b.exr", "<array>"]) == [
        "a-difference.png", "b-difference.png", "image3-difference.png"]
    assert map_names(["/c/alice/out.png"]) == ["out-difference.png"]
    with pytest.raises(rtfit.RtfitError, match=r"^/c/s.png and /c/s.exr would share the "
                                               r"difference map s-difference.png; rename one$"):
        map_names(["/c/s.png", "/c/s.exr"])


def test_the_command_line_batch(tmp_path, capsys, refract, images):
    cfg = write_cfg(tmp_path, refract)
    paths = {}
    for name, image in images.items():
        paths[name] = tmp_path / name / "out.png"
        paths[name].parent.mkdir()
        rtfit.write_image(paths[name], image)
    ok = tmp_path / "ok.pfm"
    rtfit.write_image(ok, images["correct"])
    # Every image matches: status 0; one block per image, then the count.
    assert main(["diagnose", str(ok), str(paths["correct"]), str(cfg)]) == ExitCode.OK
    text = capsys.readouterr().out
    assert text == (f"{ok}: 64x48 float: matches the course rules\n\n"
                    f"{paths['correct']}: 64x48 8-bit: matches the course rules\n\n"
                    "2 images: 2 matches\n")

    out, report = tmp_path / "maps", tmp_path / "report.json"
    argv = ["diagnose", *map(str, paths.values()), str(cfg), "--out", str(out),
            "--json", str(report)]
    assert main(argv) == ExitCode.FAILED  # one image does not match: status 3
    text = capsys.readouterr().out
    assert "3 images: 1 matches, 2 mistakes\n" in text
    assert text.count(": 64x48 8-bit: ") == 3
    data = json.loads(report.read_text())
    assert isinstance(data, list) and [d["image"] for d in data] == list(map(str,
                                                                             paths.values()))
    assert [d["verdict"] for d in data] == ["matches", "mistakes", "mistakes"]
    assert data[1]["mistakes"] == ["mirror-sign"] and set(data[2]["mistakes"]) == set(PAIR)
    maps = sorted(str(p.relative_to(out)) for p in out.rglob("*.png"))
    assert maps == [f"{name}/out-difference.png" for name in sorted(images)]
    for d, name in zip(data, images, strict=True):
        assert d["files"] == {"difference": str(out / name / "out-difference.png"),
                              "json": str(report)}
    assert rtfit.read_image(out / "pair" / "out-difference.png").shape == (48, 64, 3)

    # --json - prints the array alone.
    assert main(["diagnose", str(ok), str(paths["single"]), str(cfg), "--json", "-"]) == (
        ExitCode.FAILED)
    assert [d["verdict"] for d in json.loads(capsys.readouterr().out)] == ["matches",
                                                                           "mistakes"]


@pytest.mark.parametrize("case", ["unreadable", "wrong size", "colliding maps"])
def test_a_bad_image_in_a_batch_is_one_line_and_writes_nothing(case, tmp_path, capsys,
                                                              refract, images):
    cfg = write_cfg(tmp_path, refract)
    good = tmp_path / "good.pfm"
    rtfit.write_image(good, images["single"])
    bad = tmp_path / "bad.png"
    if case == "unreadable":
        bad.write_text("not an image\n")
    elif case == "wrong size":
        rtfit.write_image(bad, np.zeros((24, 32, 3)))
    else:
        bad = tmp_path / "good.png"  # the same stem as good.pfm
        rtfit.write_image(bad, images["correct"])
    line = refused_writing_nothing(["diagnose", str(good), str(bad), str(cfg), "--out",
                                    str(tmp_path / "maps"), "--json",
                                    str(tmp_path / "report.json")], tmp_path, capsys)
    expected = {"unreadable": f"rtfit diagnose: error: {bad}: ",
                "wrong size": f"rtfit diagnose: error: {bad}: image is 32x24, but the "
                              "scene's image statement is 64x48",
                "colliding maps": f"rtfit diagnose: error: {good} and {bad} would share the "
                                  "difference map good-difference.png; rename one"}[case]
    assert line.startswith(expected), line
