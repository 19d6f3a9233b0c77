"""The C++ reference program: its build, its parser, analytic scenes, and agreement with rtfit.

The first part checks the program on its own against answers computed here from
scenes/README.md §2 (mirror before a constant background, glass at normal incidence,
a lit diffuse floor, shadows, total internal reflection, depth limits). The last
part renders every scene in ``scenes/`` and seeded random scenes with both the C++
program and rtfit's ``course`` integrator and requires them to agree.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from helpers import CLASS_BOUNDS, FRESNEL, MIN_AGREEING, TOLERANCE, camera_rays, classify, r0  # noqa: E402
from scenegen import random_scene  # noqa: E402

from rtfit import reference  # noqa: E402
from rtfit.cfg import parse_cfg  # noqa: E402
from rtfit.errors import CfgError, ReferenceProgramError  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCENES = sorted((ROOT / "scenes").glob("*.cfg"))
RANDOM_SEEDS = range(12)
MODES = ("schlick", "exact")

# The program computes in double and writes float32: its values carry one float32
# rounding (u = 6e-8) of a double result; analytic answers here are float64 too.
# one rounding of a value, with margin for the few roundings before it: 16 u
WRITTEN_RTOL = 1e-6
# a Fresnel-weighted radiance (values ≤ 3, F of a double ray direction): 2e-6
FRESNEL_RTOL = 2e-6
# long products (mirror halls) and Phong powers in double, then float32: 1e-5
PRODUCT_RTOL = 1e-5
# near total internal reflection the spawned ray's offset (RayEpsilon) moves exact F
STEEP_FRESNEL = {"rtol": 1e-5, "atol": 2e-5}
# shading through a double hit point, written as float32; black pixels exactly 0 ± 1e-7
SHADING = {"rtol": 1e-5, "atol": 1e-7}
# the AOV's float32 cosine of a double normal, where the hit is not grazing (disc > 1e-3)
COSINE_RTOL = 1e-4


@pytest.fixture(scope="module")
def binary() -> pathlib.Path:
    return reference.build()


def render_text(tmp_path: pathlib.Path, text: str, **kwargs) -> np.ndarray:
    path = tmp_path / "scene.cfg"
    path.write_text(text, encoding="utf-8")
    return reference.run(path, **kwargs)




# --------------------------------------------------------------------------------------------
# Build and driver
# --------------------------------------------------------------------------------------------


def test_build_makes_an_executable_and_reuses_it(binary):
    assert binary == reference.BINARY
    assert os.access(binary, os.X_OK)
    before = binary.stat().st_mtime_ns
    assert reference.build() == binary
    assert binary.stat().st_mtime_ns == before  # up to date: not rebuilt


def test_missing_compiler_is_a_clear_error(binary, monkeypatch):
    monkeypatch.setenv("CXX", "/nonexistent/c++")
    with pytest.raises(ReferenceProgramError, match="compiler '/nonexistent/c\\+\\+' not found"):
        reference.build(force=True)
    assert binary.exists()  # the old binary is left alone


def test_failed_compilation_is_a_one_line_error(tmp_path, monkeypatch):
    (tmp_path / "RecursiveRayTracer.cpp").write_text("int main() { return undefined_name; }\n")
    monkeypatch.setattr(reference, "REFERENCE_DIR", tmp_path)
    monkeypatch.setattr(reference, "BINARY", tmp_path / "bin" / "RecursiveRayTracer")
    with pytest.raises(ReferenceProgramError) as info:
        reference.build()
    message = str(info.value)
    assert "building the reference program failed" in message
    assert "undefined_name" in message
    assert "\n" not in message
    assert not (tmp_path / "bin" / "RecursiveRayTracer").exists()
    assert list((tmp_path / "bin").iterdir()) == []  # no temporary file left behind


def test_run_accepts_a_scene_and_rejects_bad_options(tmp_path):
    text = """image 5 4
camera eye 0 0 5 lookat 0 0 0 up 0 1 0 fovy 40
background 0.25 0.5 0.75
"""
    scene = parse_cfg(text)
    image = reference.run(scene, threads=1)
    assert image.shape == (4, 5, 3) and image.dtype == np.float32
    np.testing.assert_array_equal(image, np.broadcast_to([0.25, 0.5, 0.75], (4, 5, 3)))
    with pytest.raises(ReferenceProgramError, match="unknown fresnel mode 'fast'"):
        reference.run(scene, fresnel="fast")
    with pytest.raises(ReferenceProgramError, match="threads must be a positive integer"):
        reference.run(scene, threads=0)
    with pytest.raises(ReferenceProgramError, match="no such scene file"):
        reference.run(tmp_path / "missing.cfg")
    bad = tmp_path / "bad.cfg"
    bad.write_text("image 4 4\ncamera eye 0 0 1 lookat 0 0 0 up 0 1 0 fovy 40\nsphre\n")
    with pytest.raises(ReferenceProgramError, match=r"bad\.cfg:3: unknown statement 'sphre'"):
        reference.run(bad)


def test_pfm_rows_are_read_top_to_bottom(tmp_path):
    # The camera looks level at a floor: the top rows see the sky, the bottom rows the floor.
    image = render_text(tmp_path, """image 8 6
camera eye 0 1 5 lookat 0 1 0 up 0 1 0 fovy 60
background 0 0 1
ambient 1 1 1
material floor diffuse kd 1 0 0
plane point 0 0 0 normal 0 1 0 material floor
""")
    np.testing.assert_array_equal(image[0], np.broadcast_to([0, 0, 1], (8, 3)))
    np.testing.assert_array_equal(image[-1], np.broadcast_to([1, 0, 0], (8, 3)))


def test_reference_images_match_the_scenes_and_the_program():
    # reference/images/ is made by `python -m rtfit.reference --regenerate`; a scene edited
    # since then (or a changed program) shows here. Rerun that command to fix it.
    import hashlib
    import json

    import rtfit

    manifest = json.loads((reference.REFERENCE_DIR / "images" / "manifest.json").read_text())
    assert [e["scene"] for e in manifest["images"]] == list(reference.REGENERATED_SCENES)
    for entry in manifest["images"]:
        cfg = ROOT / entry["scene"]
        assert hashlib.sha256(cfg.read_bytes()).hexdigest() == entry["scene_sha256"], (
            f"{entry['scene']} changed since reference/images was made; run make reference")
        stored = rtfit.read_image(ROOT / entry["exr"])
        np.testing.assert_allclose(stored, reference.run(cfg), rtol=PRODUCT_RTOL,
                                   atol=WRITTEN_RTOL)
        shown = rtfit.read_image(ROOT / entry["png"])  # decoded from sRGB by its metadata
        np.testing.assert_allclose(shown, np.clip(stored, 0, 1), atol=0.01)  # 8-bit sRGB: ≤ 0.01


# --------------------------------------------------------------------------------------------
# The program's parser rejects what rtfit's parser rejects, on the same line
# --------------------------------------------------------------------------------------------

HEAD = "image 8 6\ncamera eye 0 1 5 lookat 0 1 0 up 0 1 0 fovy 45\n"
MALFORMED = {
    "unknown statement": HEAD + "sphree center 0 0 0 radius 1 material m\n",
    "unknown material type": HEAD + "material m difuse kd 1 1 1\n",
    "unknown attribute": HEAD + "material m diffuse kd 1 1 1 kz 1 1 1\n",
    "unknown light type": HEAD + "light spot position 0 0 0 intensity 1 1 1\n",
    "bad falloff": HEAD + "light point position 0 0 0 intensity 1 1 1 falloff linear\n",
    "missing attribute": HEAD + "material m blinn_phong kd 1 1 1 ks 1 1 1\n",
    "repeated attribute": HEAD + "material m diffuse kd 1 1 1 kd 1 1 1\n",
    "repeated header": HEAD + "max_depth 3\nmax_depth 4\n",
    "too few values": HEAD + "material m diffuse kd 1 1\n",
    "too many values": HEAD + "material m diffuse kd 1 1 1 1\n",
    "too many header values": HEAD + "background 1 1 1 1\n",
    "not a number": HEAD + "ambient 1 one 1\n",
    "not finite": HEAD + "ambient 1 inf 1\n",
    "overflow": HEAD + "ambient 1 1e999 1\n",
    "negative rgb": HEAD + "background 0 -0.1 0\n",
    "zero radius": HEAD + "material m diffuse kd 1 1 1\nsphere center 0 0 0 radius 0 material m\n",
    "eta not positive": HEAD + "material g specular_refraction eta -1.5\n",
    "image too large": "image 16385 6\ncamera eye 0 1 5 lookat 0 1 0 up 0 1 0 fovy 45\n",
    "image not integer": "image 8.0 6\ncamera eye 0 1 5 lookat 0 1 0 up 0 1 0 fovy 45\n",
    "max_depth out of range": HEAD + "max_depth 65\n",
    "fovy out of range": "image 8 6\ncamera eye 0 1 5 lookat 0 1 0 up 0 1 0 fovy 180\n",
    "undefined material": HEAD + "sphere center 0 0 0 radius 1 material nothing\n",
    "duplicate material": HEAD + "material m diffuse kd 1 1 1\nmaterial m diffuse kd 0 0 0\n",
    "bad material name": HEAD + "material 9m diffuse kd 1 1 1\n",
    "zero plane normal": HEAD + "material m diffuse kd 1 1 1\n"
                                "plane point 0 0 0 normal 0 0 0 material m\n",
    "zero quad edge": HEAD + "material m diffuse kd 1 1 1\n"
                             "quad corner 0 0 0 edge1 0 0 0 edge2 0 1 0 material m\n",
    "parallel quad edges": HEAD + "material m diffuse kd 1 1 1\n"
                                  "quad corner 0 0 0 edge1 1 0 0 edge2 2 0 0 material m\n",
    "zero-area triangle": HEAD + "material m diffuse kd 1 1 1\n"
                                 "triangle v0 0 0 0 v1 1 1 1 v2 2 2 2 material m\n",
    "zero light direction": HEAD + "light directional direction 0 0 0 intensity 1 1 1\n",
    "up parallel to view": "image 8 6\ncamera eye 0 0 5 lookat 0 0 0 up 0 0 1 fovy 45\n",
    "eye equals lookat": "image 8 6\ncamera eye 1 1 1 lookat 1 1 1 up 0 1 0 fovy 45\n",
    "checker on a sphere": HEAD + "material c diffuse kd 1 1 1 kd2 0 0 0 check_size 1\n"
                                  "sphere center 0 0 0 radius 1 material c\n",
    "checker on a triangle": HEAD + "material c emissive radiance 1 1 1 radiance2 0 0 0 "
                                    "check_size 1\n"
                                    "triangle v0 0 0 0 v1 1 0 0 v2 0 1 0 material c\n",
    "kd2 without check_size": HEAD + "material c diffuse kd 1 1 1 kd2 0 0 0\n",
    "missing image": "camera eye 0 1 5 lookat 0 1 0 up 0 1 0 fovy 45\n# end\n",
    "missing camera": "image 8 6\n",
    "camera missing fovy": "image 8 6\ncamera eye 0 1 5 lookat 0 1 0 up 0 1 0\n",
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_scene_is_rejected_on_the_same_line(case, tmp_path, binary):
    text = MALFORMED[case]
    path = tmp_path / "bad.cfg"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(CfgError) as info:
        parse_cfg(text, str(path))
    proc = subprocess.run([str(binary), str(path), str(tmp_path / "out.pfm")],
                          capture_output=True, text=True)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith(f"{path}:{info.value.line}: "), (lines[0], str(info.value))
    assert not (tmp_path / "out.pfm").exists()


def test_program_reads_valid_files_as_rtfit_does(tmp_path):
    # A byte-order mark, CRLF line ends, tabs, comments, signs and exponents, attributes in
    # any order, a material defined after its use, a non-unit plane normal: the program's
    # render of the file equals its render of rtfit's canonical dump of the parsed scene.
    from rtfit.cfg import dump_cfg

    text = (
        "\ufeff# odd but valid\r\n"
        "image\t+24 18\r\n"
        "camera fovy 4.5e1 up 0 1 0 lookat 0 .5 0 eye 0 2. 6   # trailing comment\r\n"
        "background 0.1 0.2 0.3\r\nambient 0.2 0.2 0.2\r\nmax_depth 3\r\n"
        "light point intensity 0.7 0.7 0.7 position 2 5 3 falloff none\r\n"
        "sphere material ball radius 0.8 center 0 0.8 0\r\n"
        "plane normal 0 3 0 point 0 0 0 material floor\r\n"
        "material floor diffuse kd2 0.1 0.1 0.1 check_size 0.5 kd 0.9 0.9 0.9\r\n"
        "material ball specular_refraction eta 1.5\r\n"
    )
    original = tmp_path / "odd.cfg"
    original.write_bytes(text.encode("utf-8"))
    canonical = tmp_path / "canonical.cfg"
    canonical.write_text(dump_cfg(parse_cfg(text)), encoding="utf-8")
    a, b = reference.run(original), reference.run(canonical)
    assert a.shape == (18, 24, 3)
    np.testing.assert_array_equal(a, b)
    assert len(np.unique(a.reshape(-1, 3), axis=0)) > 20  # a real picture, not a blank


def test_invalid_utf8_is_rejected_at_its_line(tmp_path, binary):
    path = tmp_path / "bad.cfg"
    path.write_bytes(HEAD.encode() + b"# caf\xe9\n")
    proc = subprocess.run([str(binary), str(path), str(tmp_path / "out.pfm")],
                          capture_output=True, text=True, errors="replace")
    assert proc.returncode == 1
    assert proc.stderr.startswith(f"{path}:3: ")


def test_command_line_errors_exit_2(tmp_path, binary):
    path = tmp_path / "ok.cfg"
    path.write_text(HEAD)
    for args in ([], [str(path)], [str(path), "o.pfm", "--fresnel", "fast"], ["a", "b", "-x"]):
        proc = subprocess.run([str(binary), *args], capture_output=True, text=True)
        assert proc.returncode == 2 and proc.stderr.startswith("usage:"), args


# --------------------------------------------------------------------------------------------
# Analytic scenes
# --------------------------------------------------------------------------------------------

MIRROR_HALL = """image 9 7
camera eye 0 0 5 lookat 0 0 0 up 0 1 0 fovy 40
background 0.2 0.4 0.8
max_depth {depth}
material front perfect_specular kr 0.9 0.7 0.5
material back {back}
quad corner -50 -50 0 edge1 100 0 0 edge2 0 100 0 material front
quad corner -50 -50 10 edge1 0 100 0 edge2 100 0 0 material back
"""


@pytest.mark.parametrize("depth", [0, 1, 3])
def test_mirror_before_constant_background_is_kr_background(tmp_path, depth):
    # Nothing but the background behind the camera: every pixel shows kr ⊙ background.
    text = MIRROR_HALL.format(depth=depth, back="diffuse kd 1 1 1").replace(
        "quad corner -50 -50 10", "quad corner -50 -50 -20")
    image = render_text(tmp_path, text)
    np.testing.assert_allclose(image, np.broadcast_to([0.18, 0.28, 0.4], image.shape),
                               rtol=WRITTEN_RTOL)


@pytest.mark.parametrize("depth", [0, 1, 4])
def test_mirror_depth_limit(tmp_path, depth):
    # An emissive wall behind the camera: seen in the mirror when D >= 1, cut off when D = 0.
    image = render_text(tmp_path, MIRROR_HALL.format(
        depth=depth, back="emissive radiance 1 2 3"))
    kr = np.array([0.9, 0.7, 0.5])
    seen = [0.2, 0.4, 0.8] if depth == 0 else [1, 2, 3]
    np.testing.assert_allclose(image, np.broadcast_to(kr * seen, image.shape), rtol=WRITTEN_RTOL)


@pytest.mark.parametrize("depth", [0, 1, 2, 7])
def test_facing_mirrors_hit_exactly_depth_plus_one_times(tmp_path, depth):
    image = render_text(tmp_path, MIRROR_HALL.format(
        depth=depth, back="perfect_specular kr 0.5 0.6 0.8"))
    front, back = np.array([0.9, 0.7, 0.5]), np.array([0.5, 0.6, 0.8])
    hits = depth + 1  # the primary hit and D reflections, then the depth cut-off
    expected = front ** ((hits + 1) // 2) * back ** (hits // 2) * np.array([0.2, 0.4, 0.8])
    np.testing.assert_allclose(image, np.broadcast_to(expected, image.shape), rtol=PRODUCT_RTOL)


GLASS_PANE = """image 31 21
camera eye 0 0 5 lookat 0 0 0 up 0 1 0 fovy 50
background 0 0 0
max_depth 2
material glass specular_refraction eta {eta}
material behind emissive radiance 0.2 0.5 1.0
material camera_side emissive radiance 3 2 1
quad corner -50 -50 0 edge1 100 0 0 edge2 0 100 0 material glass
quad corner -50 -50 -3 edge1 100 0 0 edge2 0 100 0 material behind
quad corner -50 -50 8 edge1 0 100 0 edge2 100 0 0 material camera_side
"""


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("eta", [1.05, 1.5, 2.5])
def test_glass_pane_blends_reflection_and_transmission(tmp_path, mode, eta):
    # A single glass surface: the reflected ray sees the wall behind the camera, the refracted
    # one the wall behind the pane; I = F·C + (1 − F)·A with F of the incident cosine c.
    image = render_text(tmp_path, GLASS_PANE.format(eta=eta), fresnel=mode)
    d = camera_rays((0, 0, 5), (0, 0, 0), (0, 1, 0), 50, 31, 21)
    c = -d[..., 2]
    F = FRESNEL[mode](eta, c)[..., None]
    expected = F * np.array([3, 2, 1]) + (1 - F) * np.array([0.2, 0.5, 1.0])
    np.testing.assert_allclose(image, expected, rtol=FRESNEL_RTOL)
    # At normal incidence (the centre pixel looks straight along the axis) F = r0 in both modes.
    f0 = r0(eta)
    np.testing.assert_allclose(image[10, 15], f0 * np.array([3, 2, 1]) + (1 - f0) * np.array(
        [0.2, 0.5, 1.0]), rtol=WRITTEN_RTOL)


INSIDE_GLASS = """image 41 31
camera eye {ex} 0 0 lookat {ex} 0 -1 up 0 1 0 fovy 100
background 0.1 0.2 0.3
max_depth {depth}
material glass specular_refraction eta {eta}
material sky emissive radiance 1.0 0.8 0.6
sphere center 0 0 0 radius 1 material glass
sphere center 0 0 0 radius 20 material sky
"""


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize(("ex", "eta", "depth"),
                         [(0.0, 1.5, 3), (0.75, 1.5, 4), (0.8, 2.2, 0), (0.8, 2.2, 6)])
def test_inside_a_glass_sphere(tmp_path, mode, ex, eta, depth):
    # Seen from inside, every chord meets the sphere at the same angle again. The hits at depths
    # 0..D-1 send (1 − F) to the sky (exiting F, n = 1/η); at depth D both children are cut off
    # and see the background. So each pixel is F^D·background + (1 − F^D)·sky, or the
    # background past the critical angle (total internal reflection at every bounce).
    image = render_text(tmp_path, INSIDE_GLASS.format(ex=ex, eta=eta, depth=depth), fresnel=mode)
    eye = np.array([ex, 0.0, 0.0])
    d = camera_rays(eye, eye + [0, 0, -1], (0, 1, 0), 100, 41, 31)
    b = d @ eye
    t = -b + np.sqrt(b * b - (eye @ eye - 1))
    normal = eye + t[..., None] * d  # unit: the sphere has radius 1
    c = np.sum(d * normal, axis=-1)  # cosine on the inside, with N flipped inwards
    n = 1 / eta
    g2 = n * n + c * c - 1
    tir = g2 <= 0
    F = FRESNEL[mode](n, np.where(tir, 1.0, c))
    Fk = F**depth
    background, sky = np.array([0.1, 0.2, 0.3]), np.array([1.0, 0.8, 0.6])
    expected = Fk[..., None] * background + (1 - Fk[..., None]) * sky
    expected[tir] = background
    # Each spawned ray starts (1 + max|p|)·RayEpsilon inside the surface, which shrinks the
    # chord's distance from the centre by that fraction per bounce; near the critical angle
    # (g² → 0) the exact F has an infinite slope and that shift shows. Compare away from it.
    margin = np.abs(g2) > 0.05
    assert margin.mean() > 0.75
    np.testing.assert_allclose(image[margin], expected[margin], **STEEP_FRESNEL)
    assert tir.any() == (ex > 0.5)  # the off-centre views do reach total internal reflection


FLOOR = """image 48 36
camera eye {eye} lookat 0 0 0 up 0 1 0 fovy 55
background 0.3 0.3 0.3
ambient 0.05 0.1 0.15
light point position 1 3 1 intensity 0.6 0.5 0.4
light point position -4 5 2 intensity 12 15 18 falloff inverse_square
light directional direction 1 -2 -0.5 intensity 0.2 0.3 0.1
material floor {material}
plane point 0 0 0 normal 0 1 0 material floor
"""
FLOOR_LIGHTS = [
    ((1.0, 3.0, 1.0), np.array([0.6, 0.5, 0.4]), False),
    ((-4.0, 5.0, 2.0), np.array([12.0, 15.0, 18.0]), True),
]
FLOOR_SUN = (np.array([1.0, -2.0, -0.5]) / np.linalg.norm([1.0, -2.0, -0.5]),
             np.array([0.2, 0.3, 0.1]))


@pytest.mark.parametrize("kind", ["diffuse", "blinn_phong"])
@pytest.mark.parametrize("eye", ["0 2 5", "1 -2 4"])
def test_lit_floor_is_local_illumination(tmp_path, kind, eye):
    # kd·Il·cosθ per light (Il/r² for inverse_square), plus ka·Ia, plus a Blinn-Phong lobe;
    # from below the floor the seen side faces away from the lights and only ambient remains.
    kd, kd2, ks, shin, ka = (np.array([0.7, 0.5, 0.3]), np.array([0.1, 0.2, 0.6]),
                             np.array([0.4, 0.3, 0.2]), 25.0, np.array([0.3, 0.2, 0.1]))
    material = "diffuse kd 0.7 0.5 0.3 kd2 0.1 0.2 0.6 check_size 0.7"
    if kind == "blinn_phong":
        material = ("blinn_phong kd 0.7 0.5 0.3 ks 0.4 0.3 0.2 shininess 25 ka 0.3 0.2 0.1 "
                    "kd2 0.1 0.2 0.6 check_size 0.7")
    image = render_text(tmp_path, FLOOR.format(eye=eye, material=material))
    e = np.array([float(v) for v in eye.split()])
    d = camera_rays(e, (0, 0, 0), (0, 1, 0), 55, 48, 36)
    t = -e[1] / d[..., 1]
    hit = t > 0
    p = e + t[..., None] * d
    u, v = p[..., 0] / 0.7, p[..., 2] / 0.7
    odd = ((np.floor(u) + np.floor(v)) % 2 == 1)[..., None]
    kd_px = np.where(odd, kd2, kd)
    ka_px = ka if kind == "blinn_phong" else kd_px
    ks_px = ks if kind == "blinn_phong" else np.zeros(3)
    ns = np.array([0.0, 1.0, 0.0]) if e[1] > 0 else np.array([0.0, -1.0, 0.0])
    expected = ka_px * np.array([0.05, 0.1, 0.15])
    lights = [(np.asarray(pos) - p, il, sq) for pos, il, sq in FLOOR_LIGHTS]
    lights.append((np.broadcast_to(-FLOOR_SUN[0], p.shape), FLOOR_SUN[1], False))
    for to_light, il, inverse_square in lights:
        dist = np.linalg.norm(to_light, axis=-1, keepdims=True)
        L = to_light / dist
        cos = L @ ns
        h = L - d
        h /= np.linalg.norm(h, axis=-1, keepdims=True)
        spec = np.maximum(h @ ns, 0) ** shin
        term = kd_px * cos[..., None] + ks_px * spec[..., None]
        scale = 1 / dist**2 if inverse_square else 1.0
        expected = expected + np.where((cos > 0)[..., None], il * scale * term, 0)
    expected = np.where(hit[..., None], expected, [0.3, 0.3, 0.3])
    frac_u, frac_v = u - np.floor(u), v - np.floor(v)
    away = np.minimum.reduce([frac_u, 1 - frac_u, frac_v, 1 - frac_v]) > 1e-6
    np.testing.assert_allclose(image[away], expected[away], **SHADING)
    if e[1] < 0:  # from below: ambient only
        ambient = np.broadcast_to(ka_px * [0.05, 0.1, 0.15], image.shape)
        np.testing.assert_allclose(image[hit & away], ambient[hit & away], rtol=WRITTEN_RTOL)


SHADOW = """image 9 7
camera eye 0 1 6 lookat 0 0 0 up 0 1 0 fovy 30
ambient 0.1 0.1 0.1
light {light}
material floor diffuse kd 0.5 0.5 0.5
material blocker {blocker}
plane point 0 0 0 normal 0 1 0 material floor
sphere center {center} radius 0.5 material blocker
"""
BLOCKERS = {
    "diffuse": "diffuse kd 1 1 1",
    "mirror": "perfect_specular kr 1 1 1",
    "glass": "specular_refraction eta 1.5",
    "emissive": "emissive radiance 5 5 5",
}


@pytest.mark.parametrize("blocker", sorted(BLOCKERS))
@pytest.mark.parametrize("light", ["point position 0 4 0 intensity 0.8 0.8 0.8",
                                   "directional direction 0 -1 0 intensity 0.8 0.8 0.8"])
def test_any_surface_blocks_shadow_rays(tmp_path, blocker, light):
    # The centre pixel sees the floor at the origin; the blocker sits between it and the light.
    def centre(center: str) -> np.ndarray:
        text = SHADOW.format(light=light, blocker=BLOCKERS[blocker], center=center)
        return render_text(tmp_path, text)[3, 4]

    np.testing.assert_allclose(centre("0 1 0"), [0.05, 0.05, 0.05], rtol=WRITTEN_RTOL)  # ka·Ia only
    np.testing.assert_allclose(centre("3 1 0"), [0.45, 0.45, 0.45], rtol=WRITTEN_RTOL)  # + kd·Il


def test_point_light_shadow_rays_end_at_the_light(tmp_path):
    text = SHADOW.format(light="point position 0 4 0 intensity 0.8 0.8 0.8",
                         blocker=BLOCKERS["diffuse"], center="0 6 0")
    np.testing.assert_allclose(render_text(tmp_path, text)[3, 4], [0.45, 0.45, 0.45],
                               rtol=WRITTEN_RTOL)


@pytest.mark.parametrize("flip", [False, True])
def test_emissive_checker_quad_from_both_sides(tmp_path, flip):
    # Cells of side 0.5 in (s·|edge1|, t·|edge2|); the back of the quad shows the same radiance.
    e1, e2 = ("3 0 0", "0 2 0") if not flip else ("0 2 0", "3 0 0")
    image = render_text(tmp_path, f"""image 40 30
camera eye 0.3 0.2 4 lookat 0.3 0.2 0 up 0 1 0 fovy 60
background 0 0 0
material lamp emissive radiance 1 0.5 0.25 radiance2 0.1 0.2 0.3 check_size 0.5
quad corner -1.5 -1 0 edge1 {e1} edge2 {e2} material lamp
""")
    e = np.array([0.3, 0.2, 4.0])
    d = camera_rays(e, (0.3, 0.2, 0), (0, 1, 0), 60, 40, 30)
    p = e + (-e[2] / d[..., 2])[..., None] * d
    x, y = p[..., 0] + 1.5, p[..., 1] + 1
    inside = (x >= 0) & (x <= 3) & (y >= 0) & (y <= 2)
    u, v = (x, y) if not flip else (y, x)
    odd = ((np.floor(u / 0.5) + np.floor(v / 0.5)) % 2 == 1)[..., None]
    expected = np.where(odd, [0.1, 0.2, 0.3], [1, 0.5, 0.25])
    expected = np.where(inside[..., None], expected, 0)
    fu, fv = (u / 0.5) % 1, (v / 0.5) % 1
    away = (np.minimum.reduce([fu, 1 - fu, fv, 1 - fv]) > 1e-6) & (
        np.minimum.reduce([np.abs(x), np.abs(x - 3), np.abs(y), np.abs(y - 2)]) > 1e-6)
    np.testing.assert_allclose(image[away], expected[away], rtol=WRITTEN_RTOL)
    assert inside.mean() > 0.15 and (~inside).any()


def test_camera_formula_and_first_hit_aov(tmp_path):
    # A wide image (aspect 2) of one sphere: which pixels hit it follows the course camera.
    text = """image 60 30
camera eye 1 2 6 lookat 0.5 0.2 0 up 0 1 0 fovy 35
background 0 0 0
ambient 1 1 1
material m diffuse kd 0.5 0.5 0.5
sphere center 1.2 0.5 -0.3 radius 0.9 material m
"""
    path = tmp_path / "s.cfg"
    path.write_text(text)
    image, aov = reference.run_with_aov(path)
    eye, c = np.array([1.0, 2.0, 6.0]), np.array([1.2, 0.5, -0.3])
    d = camera_rays(eye, (0.5, 0.2, 0), (0, 1, 0), 35, 60, 30)
    oc = eye - c
    b = d @ oc
    disc = b * b - (oc @ oc - 0.81)
    away = np.abs(disc) > 1e-3
    np.testing.assert_array_equal((aov.first_id == 0)[away], (disc > 0)[away])
    np.testing.assert_array_equal((image[..., 0] == 0.5)[away], (disc > 0)[away])
    np.testing.assert_array_equal(aov.first_id[disc < -1e-3], -1)
    t = -b - np.sqrt(np.maximum(disc, 0))
    normal = (eye + t[..., None] * d - c) / 0.9
    cos = np.abs(np.sum(normal * d, axis=-1))
    np.testing.assert_allclose(aov.first_cos[disc > 1e-3], cos[disc > 1e-3], rtol=COSINE_RTOL)
    assert 0.05 < (disc > 0).mean() < 0.6


# --------------------------------------------------------------------------------------------
# Agreement with rtfit's course integrator
# --------------------------------------------------------------------------------------------

def check_agreement(scene, mode: str, label: str) -> None:
    import rtfit

    ours = rtfit.render(scene, spp=1, fresnel=mode)
    theirs, aov = reference.run_with_aov(scene, fresnel=mode)
    assert ours.shape == theirs.shape
    assert np.isfinite(ours).all()
    bad = (np.abs(ours - theirs) > TOLERANCE).any(axis=-1)
    total = bad.size
    counts = classify(bad, aov)
    worst = np.unravel_index(np.argmax(np.abs(ours - theirs).max(axis=-1)), bad.shape)
    report = (
        f"{label} [{mode}]: {np.count_nonzero(bad)}/{total} pixels differ by > {TOLERANCE} "
        f"({', '.join(f'{k} {v}' for k, v in counts.items())}); worst at (row, col) = "
        f"{tuple(int(i) for i in worst)}: rtfit {ours[worst]} vs C++ {theirs[worst]}"
    )
    assert np.count_nonzero(bad) <= (1 - MIN_AGREEING) * total, report
    for name, bound in CLASS_BOUNDS.items():
        assert counts[name] <= bound * total, report


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("path", SCENES, ids=[p.stem for p in SCENES])
def test_course_integrator_agrees_on_scene_files(path, mode):
    scene = parse_cfg(path.read_text(encoding="utf-8"), str(path))
    check_agreement(scene, mode, path.name)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("seed", RANDOM_SEEDS)
def test_course_integrator_agrees_on_random_scenes(seed, mode):
    check_agreement(random_scene(seed), mode, f"random_scene({seed})")


def test_random_scenes_cover_every_feature():
    scenes = [random_scene(s) for s in RANDOM_SEEDS]
    materials = [m for s in scenes for m in s.materials]
    assert {m.type for m in materials} == {
        "diffuse", "blinn_phong", "perfect_specular", "specular_refraction", "emissive"}
    assert any(getattr(m, "checker", None) and m.type == "emissive" for m in materials)
    assert any(getattr(m, "checker", None) and m.type != "emissive" for m in materials)
    etas = [m.eta for m in materials if m.type == "specular_refraction"]
    assert min(etas) >= 1.05 and max(etas) <= 2.5
    lights = [light for s in scenes for light in s.lights]
    assert {getattr(light, "falloff", "directional") for light in lights} == {
        "none", "inverse_square", "directional"}
    kinds = {o.kind for s in scenes for o in s.objects}
    assert kinds == {"sphere", "plane", "quad", "triangle"}
    depths = {s.max_depth for s in scenes}
    assert 0 in depths and max(depths) >= 6
    assert random_scene(5) == random_scene(5)


def test_benchmark_runs_end_to_end(tmp_path):
    # Only that it runs and records what it should; speed itself is not tested.
    import json

    from rtfit.benchmarks import reference as bench

    data = bench.run(tmp_path, quick=True)
    stored = json.loads((tmp_path / "reference.json").read_text())
    assert stored["benchmark"] == "reference" and stored["quick"] is True
    assert (tmp_path / "reference.png").stat().st_size > 1000
    rows = stored["refract"] + stored["sphere_field"]
    for row in rows:
        assert row["cxx_render_s"] > 0 and row["rtfit_render_s"] > 0
        assert row["cxx_threads"] == bench.THREADS
        # The same ray trees on both sides: equal counts of rays and shadow rays.
        assert (row["cxx_rays"], row["cxx_shadow_rays"]) == (row["rtfit_rays"],
                                                            row["rtfit_shadow_rays"])
    assert [r["extra_spheres"] for r in stored["sphere_field"]] == [0, 10, 30]
    assert set(data["targets"]) >= {"speedup_measured", "speedup_met", "sublinear_growth_met"}
