"""Translate a parsed .cfg scene into Mitsuba scene dictionaries.

Two translations share the geometry:

* :func:`to_mitsuba` — rtfit's own plugins and the ``course`` integrator, which
  follow the course rules of SPEC section 2 exactly;
* :func:`to_mitsuba_stock` — Mitsuba's stock plugins (``diffuse``,
  ``roughplastic``, ``conductor``, ``dielectric``, area emitters, ``path``) for
  comparisons with physically based transport.

Geometry: spheres are analytic ``sphere`` shapes, quads are ``rectangle`` shapes
(affine ``to_world``, so their front normal is ``edge1 × edge2``) — or, when their
material is a checker, two-triangle meshes whose uv are the checker coordinates —
triangles are one-face meshes (PLY files in a content-addressed cache). An
infinite plane becomes a *ring mesh*: a disc of concentric rings around the point
below the camera whose radii grow geometrically up to 10⁷ times the camera
height, so that it reaches beyond the horizon by far less than a pixel while
vertices near the camera stay exact in float32 (one huge rectangle would misplace
hits near the camera). Its uv are the plane's checker coordinates (SPEC 2.6). The
sensor's far clip is set beyond the ring, so nothing clips the horizon.

Emission: in :func:`to_mitsuba` an emissive material is rtfit's ``course_emissive``
BSDF (its radiance, and checker, are read by the ``course`` integrator); the stock
translation uses ``area`` emitters with ``checkerboard`` radiance.

Ids: materials keep their .cfg names (so ``mi.traverse`` shows ``glass.eta``),
lights are ``light0``, ``light1``… in file order, the background emitter is
``background``, the ambient light ``ambient``, and objects ``obj<N>_<kind>``.
"""

from __future__ import annotations

import hashlib
import math
import os
import pathlib
import tempfile
from typing import Any

import numpy as np

from rtfit import _atomic
from rtfit import scene as sc
from rtfit.errors import TranslationError

RING_SEGMENTS = 96
RING_GROWTH = 1.25
RING_REACH = 1e7  # outer radius in units of the camera's height above the plane
FAR_CLIP = 1e12
FRESNEL_MODES = ("schlick", "exact")
BRANCHING_MODES = ("deterministic", "stochastic")
_RESERVED = ("background", "ambient", "sensor", "integrator")


def _check_modes(fresnel: str, branching: str) -> None:
    if fresnel not in FRESNEL_MODES:
        raise TranslationError(
            f"fresnel must be one of {', '.join(FRESNEL_MODES)}, not {fresnel!r}")
    if branching not in BRANCHING_MODES:
        raise TranslationError(
            f"branching must be one of {', '.join(BRANCHING_MODES)}, not {branching!r}")


def _check_ids(scene: sc.Scene) -> None:
    for m in scene.materials:
        if m.name in _RESERVED or m.name.startswith(("light", "obj")) and m.name[-1:].isdigit():
            raise TranslationError(
                f"material name {m.name!r} clashes with an id rtfit gives to Mitsuba objects "
                f"({', '.join(_RESERVED)}, lightN, objN_*); rename it")


def _size(scene: sc.Scene, size: tuple[int, int] | None) -> tuple[int, int]:
    if size is None:
        return scene.image.width, scene.image.height
    w, h = (int(size[0]), int(size[1]))
    if not (1 <= w <= 16384 and 1 <= h <= 16384):
        raise TranslationError(f"image size must be 1..16384 in each axis, not {w}x{h}")
    return w, h


def sensor_dict(scene: sc.Scene, *, spp: int = 1, size: tuple[int, int] | None = None) -> dict:
    """A perspective sensor: vertical ``fovy``, box-filtered film, far clip beyond the planes."""
    import mitsuba as mi

    w, h = _size(scene, size)
    cam = scene.camera
    return {
        "type": "perspective",
        "fov_axis": "y",
        "fov": float(cam.fovy),
        "near_clip": 1e-4,
        "far_clip": FAR_CLIP,
        "to_world": mi.ScalarTransform4f().look_at(
            origin=list(cam.eye), target=list(cam.lookat), up=list(cam.up)),
        "film": {"type": "hdrfilm", "width": w, "height": h, "pixel_format": "rgb",
                 "rfilter": {"type": "box"}},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


def _rectangle_to_world(q: sc.Quad) -> Any:
    """Affine map of Mitsuba's [-1, 1]² rectangle onto corner + s·edge1 + t·edge2."""
    import mitsuba as mi

    c, e1, e2 = (np.array(v, dtype=np.float64) for v in (q.corner, q.edge1, q.edge2))
    n = np.cross(e1, e2)
    n /= np.linalg.norm(n)
    m = np.eye(4)
    m[:3, 0] = e1 / 2
    m[:3, 1] = e2 / 2
    m[:3, 2] = n
    m[:3, 3] = c + (e1 + e2) / 2
    return mi.ScalarTransform4f(m.tolist())


def mesh_cache_dir() -> pathlib.Path:
    """Where translated meshes are kept as PLY files (``$RTFIT_CACHE`` or the temp dir)."""
    root = os.environ.get("RTFIT_CACHE") or os.path.join(tempfile.gettempdir(), "rtfit-cache")
    return pathlib.Path(root) / "meshes"


def _mesh_file(name: str, vertices: np.ndarray, faces: np.ndarray,
               uv: np.ndarray | None = None) -> dict:
    """A ``ply`` shape dict for a mesh, written once into the cache (content-addressed)."""
    import mitsuba as mi

    v = np.ascontiguousarray(vertices, dtype=np.float32)
    f = np.ascontiguousarray(faces, dtype=np.uint32)
    t = None if uv is None else np.ascontiguousarray(uv, dtype=np.float32)
    digest = hashlib.sha1(v.tobytes() + f.tobytes() + (b"" if t is None else t.tobytes()))
    path = mesh_cache_dir() / f"{digest.hexdigest()}.ply"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        mesh = mi.Mesh(name, vertex_count=len(v), face_count=len(f), has_vertex_normals=False,
                       has_vertex_texcoords=t is not None)
        params = mi.traverse(mesh)
        params["vertex_positions"] = v.ravel()
        params["faces"] = f.ravel()
        if t is not None:
            params["vertex_texcoords"] = t.ravel()
        params.update()
        with _atomic.replacing(path) as tmp:
            mesh.write_ply(str(tmp))
    return {"type": "ply", "filename": str(path), "face_normals": True}


def _triangle_mesh(name: str, t: sc.Triangle) -> dict:
    return _mesh_file(name, np.array([t.v0, t.v1, t.v2], dtype=np.float64), np.array([[0, 1, 2]]))


def _checkered_quad_mesh(name: str, q: sc.Quad) -> dict:
    """Two triangles whose uv are the checker coordinates (s·|edge1|, t·|edge2|) (SPEC 2.6).

    Unlike a ``rectangle``'s [0, 1]² uv, these survive Mitsuba's merging of shapes.
    """
    c, e1, e2 = (np.array(v, dtype=np.float64) for v in (q.corner, q.edge1, q.edge2))
    v = np.array([c, c + e1, c + e1 + e2, c + e2])
    a, b = float(np.linalg.norm(e1)), float(np.linalg.norm(e2))
    uv = np.array([[0, 0], [a, 0], [a, b], [0, b]], dtype=np.float64)
    return _mesh_file(name, v, np.array([[0, 1, 2], [0, 2, 3]]), uv)


def plane_axes(normal: sc.Vec3) -> tuple[int, int]:
    """World axes used as checker coordinates: all but the largest |normal| component."""
    drop = max(range(3), key=lambda i: (abs(normal[i]), -i))
    return tuple(i for i in range(3) if i != drop)  # type: ignore[return-value]


def plane_ring(p: sc.Plane, eye: sc.Vec3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, faces and uv of the ring mesh that stands in for plane ``p`` (float64)."""
    n = np.array(p.normal, dtype=np.float64)
    n /= np.linalg.norm(n)
    p0 = np.array(p.point, dtype=np.float64)
    e = np.array(eye, dtype=np.float64)
    height = abs(float(np.dot(e - p0, n)))
    centre = e - np.dot(e - p0, n) * n
    scale = max(height, 1e-3 * max(1.0, float(np.abs(e).max())), 1e-6)
    helper = np.eye(3)[int(np.argmin(np.abs(n)))]
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    radii = [0.0]
    r = 0.05 * scale
    while r < RING_REACH * scale:
        radii.append(r)
        r *= RING_GROWTH
    radii.append(RING_REACH * scale)
    # Keep vertices and edges off the symmetric rays (straight down, centre rows/columns):
    # a ray through an edge shared by two triangles may slip between them.
    ang = np.linspace(0.0, 2 * np.pi, RING_SEGMENTS, endpoint=False) + 0.6180339887
    ring = np.cos(ang)[:, None] * t1 + np.sin(ang)[:, None] * t2
    centre = centre + 0.0137 * scale * (0.6 * t1 + 0.8 * t2)
    verts = [centre[None, :]] + [centre + rad * ring for rad in radii[1:]]
    v = np.concatenate(verts, axis=0)
    faces = []
    m = RING_SEGMENTS
    for j in range(m):  # centre fan
        faces.append((0, 1 + j, 1 + (j + 1) % m))
    for k in range(1, len(radii) - 1):
        a, b = 1 + (k - 1) * m, 1 + k * m
        for j in range(m):
            j2 = (j + 1) % m
            faces += [(a + j, b + j, b + j2), (a + j, b + j2, a + j2)]
    f = np.array(faces, dtype=np.int64)
    # Orient faces so that (v1 - v0) x (v2 - v0) points along the plane's front normal.
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    flip = fn @ n < 0
    f[flip] = f[flip][:, [0, 2, 1]]
    i, j = plane_axes(p.normal)
    uv = v[:, [i, j]]
    return v, f, uv


def _plane_mesh(name: str, p: sc.Plane, eye: sc.Vec3) -> dict:
    v, f, uv = plane_ring(p, eye)
    return _mesh_file(name, v, f, uv)


def _shape(i: int, obj: sc.Object, scene: sc.Scene) -> tuple[str, dict]:
    """The Mitsuba shape of ``obj`` (without its BSDF)."""
    name = f"obj{i}_{obj.kind}"
    if isinstance(obj, sc.Sphere):
        return name, {"type": "sphere", "center": list(obj.center), "radius": float(obj.radius)}
    if isinstance(obj, sc.Quad):
        if getattr(scene.material_of(obj), "checker", None) is not None:
            return name, _checkered_quad_mesh(name, obj)
        return name, {"type": "rectangle", "to_world": _rectangle_to_world(obj)}
    if isinstance(obj, sc.Triangle):
        return name, _triangle_mesh(name, obj)
    if isinstance(obj, sc.Plane):
        return name, _plane_mesh(name, obj, scene.camera.eye)
    raise TranslationError(f"unknown object {obj!r}")


def _checker_texture(base: sc.RGB, checker: sc.Checker, obj: sc.Object) -> dict:
    import mitsuba as mi

    s = 2.0 * checker.size  # the texture's period holds two cells
    return {"type": "checkerboard",
            "color0": {"type": "rgb", "value": list(base)},
            "color1": {"type": "rgb", "value": list(checker.color2)},
            "to_uv": mi.ScalarTransform4f().scale([1.0 / s, 1.0 / s, 1.0])}


def _area_emitter(m: sc.Emissive, obj: sc.Object) -> dict:
    if m.checker is not None and max(*m.radiance, *m.checker.color2) > 1.0:
        raise TranslationError(
            f"material {m.name!r}: Mitsuba's stock checkerboard texture holds values <= 1 only; "
            "a checkered emitter brighter than 1 has no stock form")
    if m.checker is None:
        radiance: dict = {"type": "rgb", "value": list(m.radiance)}
    else:
        radiance = _checker_texture(m.radiance, m.checker, obj)
    return {"type": "area", "radiance": radiance}


def _course_material(m: sc.Material) -> dict:
    if isinstance(m, (sc.Diffuse, sc.BlinnPhong)):
        d: dict = {"type": "course_diffuse" if isinstance(m, sc.Diffuse) else "course_blinn_phong",
                   "kd": list(m.kd)}
        if isinstance(m, sc.BlinnPhong):
            d["ks"] = list(m.ks)
            d["shininess"] = float(m.shininess)
        if m.ka is not None:
            d["ka"] = list(m.ka)
        if m.checker is not None:
            d["kd2"] = list(m.checker.color2)
            d["check_size"] = float(m.checker.size)
        return d
    if isinstance(m, sc.PerfectSpecular):
        return {"type": "course_mirror", "kr": list(m.kr)}
    if isinstance(m, sc.SpecularRefraction):
        return {"type": "course_glass", "eta": float(m.eta)}
    if isinstance(m, sc.Emissive):
        d = {"type": "course_emissive", "radiance": list(m.radiance)}
        if m.checker is not None:
            d["radiance2"] = list(m.checker.color2)
            d["check_size"] = float(m.checker.size)
        return d
    raise TranslationError(f"unknown material {m!r}")


def _course_light(light: sc.Light) -> dict:
    if isinstance(light, sc.PointLight):
        return {"type": "course_point", "position": list(light.position),
                "intensity": list(light.intensity), "falloff": light.falloff}
    return {"type": "course_directional", "direction": list(light.direction),
            "intensity": list(light.intensity)}


def to_mitsuba(scene: sc.Scene, *, fresnel: str = "schlick", branching: str = "deterministic",
               max_depth: int | None = None, spp: int = 1,
               size: tuple[int, int] | None = None) -> dict:
    """The scene as a Mitsuba dict for rtfit's ``course`` integrator.

    Args:
        scene: a parsed scene (``rtfit.load_cfg``).
        fresnel: ``"schlick"`` (the course default) or ``"exact"``.
        branching: ``"deterministic"`` or ``"stochastic"``.
        max_depth: overrides the scene's ``max_depth``.
        spp: samples per pixel of the sensor's sampler.
        size: ``(width, height)`` overriding the image size (same field of view).

    Returns:
        A dict for ``mi.load_dict``; materials keep their .cfg names as ids.
    """
    from rtfit import _mitsuba

    _mitsuba.mitsuba()
    _check_modes(fresnel, branching)
    _check_ids(scene)
    depth = scene.max_depth if max_depth is None else int(max_depth)
    if not 0 <= depth <= 64:
        raise TranslationError(f"max_depth must be 0..64, not {depth}")
    out: dict[str, Any] = {
        "type": "scene",
        "integrator": {"type": "course", "max_depth": depth, "fresnel": fresnel,
                       "branching": branching},
        "sensor": sensor_dict(scene, spp=spp, size=size),
        "background": {"type": "constant",
                       "radiance": {"type": "rgb", "value": list(scene.background)}},
        "ambient": {"type": "course_ambient", "radiance": list(scene.ambient)},
    }
    for i, light in enumerate(scene.lights):
        out[f"light{i}"] = _course_light(light)
    used = {o.material for o in scene.objects}
    for m in scene.materials:
        if m.name in used:
            out[m.name] = _course_material(m)
    for i, obj in enumerate(scene.objects):
        name, shape = _shape(i, obj, scene)
        shape["bsdf"] = {"type": "ref", "id": obj.material}
        out[name] = shape
    return out


def _stock_material(m: sc.Material, obj: sc.Object, dielectric: str) -> dict:
    if isinstance(m, (sc.Diffuse, sc.BlinnPhong)):
        refl: dict = ({"type": "rgb", "value": list(m.kd)} if m.checker is None
                      else _checker_texture(m.kd, m.checker, obj))
        if isinstance(m, sc.Diffuse):
            return {"type": "diffuse", "reflectance": refl}
        alpha = math.sqrt(2.0 / (m.shininess + 2.0))  # Blinn-Phong exponent ↔ Beckmann roughness
        return {"type": "roughplastic", "distribution": "beckmann", "alpha": alpha,
                "diffuse_reflectance": refl,
                "specular_reflectance": {"type": "rgb", "value": list(m.ks)}}
    if isinstance(m, sc.PerfectSpecular):
        return {"type": "conductor", "material": "none",
                "specular_reflectance": {"type": "rgb", "value": list(m.kr)}}
    if isinstance(m, sc.SpecularRefraction):
        if dielectric == "schlick":
            return {"type": "course_schlick_dielectric", "eta": float(m.eta)}
        return {"type": "dielectric", "int_ior": float(m.eta), "ext_ior": 1.0}
    if isinstance(m, sc.Emissive):
        return {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
    raise TranslationError(f"unknown material {m!r}")


def stock_point_intensity(scene: sc.Scene, light: sc.PointLight) -> list[float]:
    """Stock ``point`` intensity: as given for 1/r² falloff; for ``none``, Il·r² at the look-at."""
    if light.falloff == "inverse_square":
        return list(light.intensity)
    r2 = float(np.sum((np.array(light.position) - np.array(scene.camera.lookat)) ** 2))
    return [c * r2 for c in light.intensity]


def to_mitsuba_stock(scene: sc.Scene, *, spp: int = 64, max_depth: int | None = None,
                     dielectric: str = "stock", size: tuple[int, int] | None = None,
                     mitsuba_max_depth: int | None = None) -> dict:
    """The scene with Mitsuba's stock plugins and the ``path`` integrator.

    Materials: diffuse → ``diffuse``; blinn_phong → ``roughplastic`` (Beckmann, α =
    √(2/(shininess+2))); perfect_specular → ``conductor`` (perfect reflector × kr);
    specular_refraction → ``dielectric`` (or rtfit's ``course_schlick_dielectric`` with
    ``dielectric="schlick"``); emissive → black ``diffuse`` + ``area`` emitter (one-sided,
    front only). Lights: point → ``point`` (always 1/r²; for ``falloff none`` the
    intensity is scaled by r² at the look-at point), directional → ``directional``.
    The course's ambient term has no stock equivalent and is left out.

    Args:
        max_depth: the course depth D (rays k = 0..D are traced); default the scene's.
        mitsuba_max_depth: the ``path`` integrator's own ``max_depth`` (it counts vertices);
            default D + 1, which matches the course's k = 0..D rays (measured).
    """
    from rtfit import _mitsuba

    _mitsuba.mitsuba()
    _check_ids(scene)
    if dielectric not in ("stock", "schlick"):
        raise TranslationError(f"dielectric must be 'stock' or 'schlick', not {dielectric!r}")
    depth = scene.max_depth if max_depth is None else int(max_depth)
    mdepth = depth + 1 if mitsuba_max_depth is None else int(mitsuba_max_depth)
    out: dict[str, Any] = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": mdepth, "rr_depth": mdepth + 1,
                       "hide_emitters": False},
        "sensor": sensor_dict(scene, spp=spp, size=size),
        "background": {"type": "constant",
                       "radiance": {"type": "rgb", "value": list(scene.background)}},
    }
    for i, light in enumerate(scene.lights):
        if isinstance(light, sc.PointLight):
            out[f"light{i}"] = {"type": "point", "position": list(light.position),
                                "intensity": {"type": "rgb",
                                              "value": stock_point_intensity(scene, light)}}
        else:
            out[f"light{i}"] = {"type": "directional", "direction": list(light.direction),
                                "irradiance": {"type": "rgb", "value": list(light.intensity)}}
    for i, obj in enumerate(scene.objects):
        name, shape = _shape(i, obj, scene)
        m = scene.material_of(obj)
        shape["bsdf"] = _stock_material(m, obj, dielectric)
        if isinstance(m, sc.Emissive):
            shape["emitter"] = _area_emitter(m, obj)
        out[name] = shape
    return out
