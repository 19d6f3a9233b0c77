"""Translation of .cfg scenes to Mitsuba (course and stock plugins), XML export, registration."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import numpy as np
import pytest
from helpers import load_mitsuba

import rtfit
from rtfit import scene as sc
from rtfit.cli import main

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCENES = sorted((ROOT / "scenes").glob("*.cfg"))


def analytic_hit(scene: sc.Scene, o: np.ndarray, d: np.ndarray) -> tuple[float, int]:
    """Nearest hit distance and object index along a ray, by brute force in float64."""
    best, which = np.inf, -1
    for i, obj in enumerate(scene.objects):
        t = np.inf
        if isinstance(obj, sc.Sphere):
            oc = o - np.array(obj.center)
            b = oc @ d
            disc = b * b - (oc @ oc - obj.radius ** 2)
            if disc >= 0:
                for cand in (-b - np.sqrt(disc), -b + np.sqrt(disc)):
                    if cand > 1e-9:
                        t = cand
                        break
        elif isinstance(obj, sc.Plane):
            n = np.array(obj.normal)
            den = d @ n
            if abs(den) > 1e-12:
                cand = (np.array(obj.point) - o) @ n / den
                t = cand if cand > 1e-9 else np.inf
        else:
            if isinstance(obj, sc.Quad):
                p0, e1, e2 = (np.array(v) for v in (obj.corner, obj.edge1, obj.edge2))
            else:
                p0 = np.array(obj.v0)
                e1, e2 = np.array(obj.v1) - p0, np.array(obj.v2) - p0
            m = np.column_stack([e1, e2, -d])
            if abs(np.linalg.det(m)) > 1e-12:
                s_, t_, cand = np.linalg.solve(m, o - p0)
                inside = (0 <= s_ <= 1 and 0 <= t_ <= 1) if isinstance(obj, sc.Quad) else (
                    s_ >= 0 and t_ >= 0 and s_ + t_ <= 1)
                if inside and cand > 1e-9:
                    t = cand
        if t < best:
            best, which = t, i
    return best, which


@pytest.mark.parametrize("path", SCENES, ids=[p.name for p in SCENES])
def test_every_scene_translates_loads_and_hits_where_the_cfg_says(path):
    mi = load_mitsuba()
    import drjit as dr

    scene = rtfit.load_cfg(path)
    loaded = mi.load_dict(rtfit.to_mitsuba(scene, size=(65, 49)), optimize=False)
    assert len(loaded.shapes()) == len(scene.objects)
    params = mi.traverse(loaded)
    for m in scene.materials:
        if m.name in {o.material for o in scene.objects}:
            key = {"specular_refraction": "eta", "perfect_specular": "kr",
                   "emissive": "radiance"}.get(m.type, "kd")
            assert f"{m.name}.{key}" in params
    # Rays through a grid of pixel centres hit what a brute-force float64 tracer hits.
    from rtfit.integrator import Camera

    cam = Camera(loaded.sensors()[0])
    xs, ys = np.meshgrid(np.arange(65) + 0.5, np.arange(49) + 0.5)
    xs, ys = xs.ravel()[::7], ys.ravel()[::7]
    d = cam.directions(mi.Float64(xs), mi.Float64(ys), 65, 49)
    o = mi.Point3f(*(float(v) for v in scene.camera.eye))
    si = loaded.ray_intersect(mi.Ray3f(o, d))
    t_mi = np.array(si.t)
    dirs = np.array(d).reshape(3, -1).T if np.array(d).shape[0] == 3 else np.array(d)
    eye = np.array(scene.camera.eye)
    checked = 0
    for k in range(len(xs)):
        t, _ = analytic_hit(scene, eye, dirs[k] / np.linalg.norm(dirs[k]))
        if np.isfinite(t) and t < 1e4:
            # float32 ray-shape intersection (Mitsuba refines t to ~1e-6 of |o|; ×100)
            assert t_mi[k] == pytest.approx(t, rel=1e-4, abs=1e-4)
            checked += 1
        else:
            assert not np.isfinite(t_mi[k]) or t_mi[k] > 1e3
    assert checked > 50
    # The stock translation loads too.
    stock = mi.load_dict(rtfit.to_mitsuba_stock(scene, spp=2, size=(17, 13)))
    assert np.isfinite(np.array(mi.render(stock))).all()
    assert dr.width(si.t) == len(xs)


def test_camera_rays_follow_the_spec_formula():
    mi = load_mitsuba()
    from rtfit.integrator import Camera

    scene = rtfit.load_cfg(ROOT / "scenes" / "refract.cfg")
    loaded = mi.load_dict(rtfit.to_mitsuba(scene))
    w, h = scene.image.width, scene.image.height
    cam = Camera(loaded.sensors()[0])
    x = np.array([0.5, w - 0.5, w / 2, 13.5])
    y = np.array([0.5, h - 0.5, h / 2, 400.5])
    got = np.array(cam.directions(mi.Float64(x), mi.Float64(y), w, h))
    c = scene.camera
    f = np.subtract(c.lookat, c.eye)
    f /= np.linalg.norm(f)
    r = np.cross(f, c.up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    t = np.tan(np.radians(c.fovy) / 2)
    want = f + (2 * x / w - 1)[:, None] * t * (w / h) * r + (1 - 2 * y / h)[:, None] * t * u
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    np.testing.assert_allclose(got.T, want, atol=2e-7)  # unit vectors in float32: ~3 u


def test_stock_plane_reaches_the_horizon_and_keeps_checker_coordinates():
    mi = load_mitsuba()
    scene = rtfit.load_cfg(ROOT / "scenes" / "refract.cfg")
    loaded = rtfit.translate.load(rtfit.to_mitsuba_stock(scene))
    eye = np.array(scene.camera.eye)
    # 1e-5 rad below the horizon: the floor is 2.4e5 away; it must still be hit.
    d = np.array([0.0, -1e-5, -1.0])
    d /= np.linalg.norm(d)
    si = loaded.ray_intersect(mi.Ray3f(mi.Point3f(*map(float, eye)), mi.Vector3f(*map(float, d))))
    assert bool(si.is_valid()[0])
    # t = eye_y / |d_y|: float32 roundings of d_y and of the division, a few u; 1e-3 asks
    # only that the far hit is found where the plane is
    assert float(si.t[0]) == pytest.approx(eye[1] / 1e-5, rel=1e-3)
    # Near the camera, the uv of a plane hit are its world x, z.
    d = np.array([0.3, -1.0, -0.4])
    d /= np.linalg.norm(d)
    si = loaded.ray_intersect(mi.Ray3f(mi.Point3f(*map(float, eye)), mi.Vector3f(*map(float, d))))
    p = eye + d * eye[1] / -d[1]
    np.testing.assert_allclose(np.array(si.uv).ravel(), p[[0, 2]], atol=1e-5)  # float32, |p| ≈ 3


def test_convert_writes_xml_that_mitsuba_loads_and_renders_identically(tmp_path):
    mi = load_mitsuba()
    out = tmp_path / "refract.xml"
    assert main(["convert", str(ROOT / "scenes" / "refract.cfg"), "-o", str(out)]) == 0
    loaded = mi.load_file(str(out))
    img = np.array(mi.render(loaded))
    ref = rtfit.render(ROOT / "scenes" / "refract.cfg")
    # Both routes give the integrator the same float32 disk transform, from which it
    # intersects the plane analytically: the images are identical.
    np.testing.assert_array_equal(img, ref)
    assert "glass.eta" in mi.traverse(loaded)
    stock = tmp_path / "stock.xml"
    assert main(["convert", str(ROOT / "scenes" / "crosscheck.cfg"), "--stock", "-o",
                 str(stock)]) == 0
    assert np.isfinite(np.array(mi.render(mi.load_file(str(stock)), spp=2))).all()


def test_convert_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.cfg"
    bad.write_text("image 10 10\nsphree center 0 0 0\n")
    out = tmp_path / "x.xml"
    assert main(["convert", str(bad), "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "bad.cfg:2:1" in err
    assert not out.exists()
    assert main(["convert", str(ROOT / "scenes" / "refract.cfg"), "-o",
                 str(tmp_path / "nodir" / "x.xml")]) == 1


def test_mitsuba_native_dict_with_course_integrator_and_bad_properties():
    mi = load_mitsuba()
    scene = rtfit.load_cfg(ROOT / "scenes" / "reflect.cfg")
    d = rtfit.to_mitsuba(scene, size=(40, 30))
    d["integrator"] = {"type": "course", "max_depth": 2, "fresnel": "exact"}
    img = np.array(mi.render(mi.load_dict(d)))
    assert img.shape == (30, 40, 3) and np.isfinite(img).all()
    d["integrator"] = {"type": "course", "fresnel": "fresh"}
    with pytest.raises(RuntimeError, match="fresnel"):
        mi.load_dict(d)
    d["integrator"] = {"type": "course", "max_depht": 3}
    with pytest.raises(RuntimeError, match="max_depht"):
        mi.load_dict(d)


def test_ids_are_the_scene_names_and_traverse_keys_follow_them():
    mi = load_mitsuba()
    text = ("image 8 8\ncamera eye 0 0 5 lookat 0 0 0 up 0 1 0 fovy 40\n"
            "light point position 0 1 0 intensity 1 1 1 name sun\n"
            "material m diffuse kd 1 1 1\nmaterial g specular_refraction eta 1.4\n"
            "sphere center 0 0 0 radius 1 material g name ball\n"
            "sphere center 2 0 0 radius 1 material m\n"
            "quad corner 0 0 -1 edge1 1 0 0 edge2 0 1 0 material m\n"
            "triangle v0 0 0 -2 v1 1 0 -2 v2 0 1 -2 material m\n"
            "plane point 0 -1 0 normal 0 1 0 material m name floor\n")
    scene = rtfit.parse_cfg(text)
    loaded = rtfit.translate.load(rtfit.to_mitsuba(scene))
    assert [s.id() for s in loaded.shapes()] == ["ball", "sphere1", "quad0", "triangle0",
                                                 "floor"]
    keys = set(mi.traverse(loaded).keys())
    for key in ("sun.position", "sun.intensity", "g.eta", "m.kd", "ball.to_world",
                "quad0.vertex_positions", "triangle0.vertex_positions", "floor.to_world",
                "camera.to_world", "camera.x_fov", "background.radiance.value",
                "ambient.radiance"):
        assert key in keys, key
    # every fittable parameter maps onto existing keys
    for name in scene.parameters():
        for key in rtfit.translate.mitsuba_keys(scene, name):
            assert key in keys, (name, key)


def test_import_rtfit_after_mitsuba_or_rtfit_register_registers_course():
    code = ("import {first}; import {second}; import mitsuba as mi; mi.set_variant('llvm_ad_rgb');"
            "{register}s = mi.load_dict({{'type': 'scene', 'integrator': {{'type': 'course'}}}});"
            "print(type(s.integrator()).__name__)")
    for first, second, register in (("rtfit", "mitsuba", "import rtfit; rtfit.register();"),
                                    ("mitsuba", "rtfit", "")):
        out = subprocess.run([sys.executable, "-c", code.format(first=first, second=second,
                                                                register=register)],
                             capture_output=True, text=True, check=True)
        assert out.stdout.strip() == "CourseIntegrator"


def test_mitsuba_values_put_a_changed_scene_into_a_loaded_one():
    mi = load_mitsuba()
    scene = rtfit.load_cfg(ROOT / "scenes" / "reflect.cfg")
    changes = {"sphere0.center": (-2.0, 1.1, 0.4), "sphere0.radius": 0.9,
               "plane0.normal": (0.0, 1.0, 0.1), "quad0.edge1": (7.0, 0.0, 0.5),
               "camera.fovy": 35.0, "camera.eye": (0.1, 2.5, 9.2), "light0.position": (4, 7, 5),
               "background": (0.1, 0.2, 0.3), "blue.ks": (0.4, 0.3, 0.2)}
    changed = scene.with_values(changes)
    loaded = rtfit.translate.load(rtfit.to_mitsuba(scene, size=(48, 36)))
    params = mi.traverse(loaded)
    for key, value in rtfit.translate.mitsuba_values(changed, changes, size=(48, 36)).items():
        params[key] = value
    params.update()
    fresh = rtfit.translate.load(rtfit.to_mitsuba(changed, size=(48, 36)))
    np.testing.assert_array_equal(np.array(mi.render(loaded)), np.array(mi.render(fresh)))
