"""Translate a parsed .cfg scene into Mitsuba scenes.

Two translations share the geometry:

* :func:`to_mitsuba` — rtfit's own plugins and the ``course`` integrator, which
  follow the course rules of scenes/README.md §2 exactly;
* :func:`to_mitsuba_stock` — Mitsuba's stock plugins (``diffuse``,
  ``roughplastic``, ``conductor``, ``dielectric``, area emitters, ``path``) for
  comparisons with physically based transport.

Each is built in two steps: a *description* (:func:`course_description`,
:func:`stock_description`) — plain dicts in Mitsuba's ``load_dict`` form, except
that meshes are ``{"type": "mesh", "vertices", "faces", "uv"}`` entries holding
float64 arrays — and its instantiation (:func:`instantiate`), which builds the
meshes in memory (``mi.Mesh``) and the materials they need. Translation writes no
files; ``rtfit convert`` writes the description as XML with PLY files
(:mod:`rtfit.xml`).

Ids are the scene's names (scenes/README.md §1.5): materials (``glass``), lights (``light0``),
objects (``sphere0``, ``floor``), the sensor ``camera``, the emitters
``background`` and ``ambient`` and the ``integrator``; ``mi.traverse`` therefore
shows ``glass.eta``, ``light0.intensity``, ``sphere0.to_world``, ``quad0.vertex_positions``,
``camera.to_world``. :func:`mitsuba_values` gives the Mitsuba value of every
fittable parameter (scenes/README.md §4.2) of a scene under those keys. Load with
``mi.load_dict(d, optimize=False)`` (as :func:`load` does) to keep one Mitsuba
shape per object: Mitsuba merges meshes that share a material otherwise.

Geometry: spheres are analytic ``sphere`` shapes; quads are two-triangle meshes
whose uv are the checker coordinates (s·|edge1|, t·|edge2|) (scenes/README.md §2.6) and
triangles one-face meshes. An infinite plane is, for the ``course`` integrator, a
``disk`` whose ``to_world`` maps the unit disk onto the plane (columns R·t1, R·t2,
the unit normal; translation the plane's point); the integrator, told the plane
ids by its ``planes`` property, intersects the exact unbounded plane. Stock
integrators get a *ring mesh* instead: concentric rings around the point below
the camera whose radii grow geometrically up to 10⁷ times the camera height, so
that it reaches the horizon to far less than a pixel while vertices near the
camera stay exact in float32; its uv are the plane's checker coordinates. The
sensor's far clip is set beyond the ring, so nothing clips the horizon.

Emission: in :func:`to_mitsuba` an emissive material is rtfit's ``course_emissive``
BSDF (its radiance, and checker, are read by the ``course`` integrator); the stock
translation uses ``area`` emitters with ``checkerboard`` radiance.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

from rtfit import modes
from rtfit import scene as sc
from rtfit.errors import TranslationError

RING_SEGMENTS = 96
RING_GROWTH = 1.25
RING_REACH = 1e7  # outer radius in units of the camera's height above the plane
PLANE_DISK_REACH = 1e7  # the course disk's radius in units of the camera's distance to it
FAR_CLIP = 1e12
SENSOR_ID = "camera"
INTEGRATOR_ID = "integrator"
MATERIAL_PLUGINS = {
    "diffuse": "course_diffuse",
    "blinn_phong": "course_blinn_phong",
    "perfect_specular": "course_mirror",
    "specular_refraction": "course_glass",
    "emissive": "course_emissive",
}
LIGHT_PLUGINS = {"point": "course_point", "directional": "course_directional"}


# --------------------------------------------------------------------------- helpers


def image_size(size: Any, error: type[Exception] = TranslationError) -> tuple[int, int]:
    """``size`` as ``(width, height)``, two integers 1..16384, or ``error`` with one line."""
    try:
        w, h = size
    except (TypeError, ValueError):
        raise error(f"size must be (width, height), not {size!r}") from None
    if not (sc.is_integer(w) and sc.is_integer(h)):
        raise error(f"size must be (width, height) of integers, not {size!r}")
    if not (1 <= w <= sc.MAX_IMAGE and 1 <= h <= sc.MAX_IMAGE):
        raise error(f"image size must be 1..{sc.MAX_IMAGE} in each axis, not {w}x{h}")
    return int(w), int(h)


def _size(scene: sc.Scene, size: tuple[int, int] | None) -> tuple[int, int]:
    if size is None:
        return scene.image.width, scene.image.height
    return image_size(size)


def _depth(scene: sc.Scene, max_depth: int | None) -> int:
    depth = scene.max_depth if max_depth is None else max_depth
    if not sc.is_integer(depth) or not 0 <= depth <= sc.MAX_DEPTH:
        raise TranslationError(f"max_depth must be an integer 0..{sc.MAX_DEPTH}, not {depth!r}")
    return int(depth)


def _scene(scene: Any, function: str) -> sc.Scene:
    """``scene`` if it is a Scene, else a TranslationError saying how to get one."""
    if not isinstance(scene, sc.Scene):
        hint = " (read the file with rtfit.load_cfg first)" if isinstance(
            scene, str | os.PathLike) else ""
        raise TranslationError(f"{function} needs a Scene, not {type(scene).__name__}{hint}")
    return scene


def x_fov(fovy: float, width: int, height: int) -> float:
    """Mitsuba's horizontal field of view (degrees) for a vertical ``fovy`` and an aspect."""
    return math.degrees(2.0 * math.atan(math.tan(math.radians(fovy) / 2.0) * width / height))


def camera_to_world(camera: sc.Camera) -> Any:
    import mitsuba as mi

    return mi.ScalarTransform4f().look_at(origin=list(camera.eye), target=list(camera.lookat),
                                          up=list(camera.up))


def sensor_dict(scene: sc.Scene, *, spp: int = 1, size: tuple[int, int] | None = None) -> dict:
    """A perspective sensor: vertical ``fovy``, box-filtered film, far clip beyond the planes."""
    w, h = _size(scene, size)
    if not sc.is_integer(spp) or spp < 1:
        raise TranslationError(f"spp must be an integer >= 1, not {spp!r}")
    return {
        "type": "perspective",
        "fov_axis": "y",
        "fov": float(scene.camera.fovy),
        "near_clip": 1e-4,
        "far_clip": FAR_CLIP,
        "to_world": camera_to_world(scene.camera),
        "film": {"type": "hdrfilm", "width": w, "height": h, "pixel_format": "rgb",
                 "rfilter": {"type": "box"}},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


def _frame(normal: sc.Vec3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An orthonormal frame (t1, t2, n) with n the unit ``normal`` and t1 × t2 = n."""
    n = np.array(normal, dtype=np.float64)
    n /= np.linalg.norm(n)
    helper = np.eye(3)[int(np.argmin(np.abs(n)))]
    t1 = np.cross(helper, n)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    return t1, t2, n


def plane_disk_to_world(p: sc.Plane, eye: sc.Vec3) -> Any:
    """The ``to_world`` of the disk that stands in for plane ``p`` (course translation)."""
    import mitsuba as mi

    t1, t2, n = _frame(p.normal)
    p0 = np.array(p.point, dtype=np.float64)
    reach = PLANE_DISK_REACH * max(float(np.linalg.norm(np.array(eye) - p0)), 1e-6)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = reach * t1, reach * t2, n, p0
    # float32 entries first, as XML gives them, so both routes build the same transform
    return mi.ScalarTransform4f(m.astype(np.float32).astype(np.float64).tolist())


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
    i, j = sc.plane_axes(p.normal)
    uv = v[:, [i, j]]
    return v, f, uv


def quad_mesh(q: sc.Quad) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two triangles whose uv are the checker coordinates (s·|edge1|, t·|edge2|)
    (scenes/README.md §2.6)."""
    c, e1, e2 = (np.array(v, dtype=np.float64) for v in (q.corner, q.edge1, q.edge2))
    v = np.array([c, c + e1, c + e1 + e2, c + e2])
    a, b = float(np.linalg.norm(e1)), float(np.linalg.norm(e2))
    uv = np.array([[0, 0], [a, 0], [a, b], [0, b]], dtype=np.float64)
    return v, np.array([[0, 1, 2], [0, 2, 3]]), uv


def triangle_mesh(t: sc.Triangle) -> tuple[np.ndarray, np.ndarray, None]:
    return np.array([t.v0, t.v1, t.v2], dtype=np.float64), np.array([[0, 1, 2]]), None


def _mesh(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None) -> dict:
    return {"type": "mesh", "vertices": vertices, "faces": faces, "uv": uv}


def _shape(obj: sc.Object, scene: sc.Scene, stock: bool) -> dict:
    """The Mitsuba shape of ``obj`` (without its BSDF)."""
    if isinstance(obj, sc.Sphere):
        return {"type": "sphere", "center": list(obj.center), "radius": float(obj.radius)}
    if isinstance(obj, sc.Quad):
        return _mesh(*quad_mesh(obj))
    if isinstance(obj, sc.Triangle):
        return _mesh(*triangle_mesh(obj))
    if isinstance(obj, sc.Plane):
        if stock:
            return _mesh(*plane_ring(obj, scene.camera.eye))
        return {"type": "disk", "to_world": plane_disk_to_world(obj, scene.camera.eye)}
    raise TranslationError(f"unknown object {obj!r}")


def _value(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def course_material(m: sc.Material) -> dict:
    """rtfit's plugin for material ``m``: its .cfg attributes as plugin properties."""
    d: dict[str, Any] = {"type": MATERIAL_PLUGINS[m.type]}
    for key in sc.schema(type(m)):
        value = getattr(m, key)
        if value is not None:
            d[key] = _value(value)
    return d


def course_light(light: sc.Light) -> dict:
    d: dict[str, Any] = {"type": LIGHT_PLUGINS[light.type]}
    for key in sc.schema(type(light)):
        d[key] = _value(getattr(light, key))
    return d


def course_light_table(lights: Any) -> dict:
    """All ``lights`` as one ``course_lights`` table (a few hundred bytes per light).

    Built column by column with NumPy, without a dict per light: 1 M lights take about
    a second.
    """
    import mitsuba as mi

    point = np.fromiter((isinstance(x, sc.PointLight) for x in lights), dtype=np.float32,
                        count=len(lights))
    where = np.array([x.position if p else x.direction for x, p in zip(lights, point, strict=True)],
                     dtype=np.float32).reshape(-1, 3)
    il = np.array([x.intensity for x in lights], dtype=np.float32).reshape(-1, 3)
    inv2 = np.fromiter((getattr(x, "falloff", modes.DEFAULT_FALLOFF) == "inverse_square"
                        for x in lights),
                       dtype=np.float32, count=len(lights))
    return {"type": "course_lights", "position": mi.TensorXf(where),
            "intensity": mi.TensorXf(il), "point": mi.TensorXf(point),
            "inverse_square": mi.TensorXf(inv2)}


# --------------------------------------------------------------------------- descriptions


def course_description(scene: sc.Scene, *, fresnel: str = modes.DEFAULT_FRESNEL,
                       branching: str = modes.DEFAULT_BRANCHING, max_depth: int | None = None,
                       spp: int = 1, size: tuple[int, int] | None = None,
                       light_table: bool = False,
                       ray_offset: str = modes.DEFAULT_RAY_OFFSET) -> dict:
    """The course translation as plain data (meshes as arrays); see the module docstring.

    With ``light_table`` the lights become one ``course_lights`` entry named ``lights``
    (see :func:`course_light_table`) instead of one entry per light.
    """
    from rtfit import _mitsuba

    scene = _scene(scene, "course_description")
    _mitsuba.mitsuba()  # transforms are Mitsuba's ScalarTransform4f
    try:
        modes.check("fresnel", fresnel, modes.FRESNELS)
        modes.check("branching", branching, modes.BRANCHINGS)
        modes.check("ray_offset", ray_offset, modes.RAY_OFFSETS)
    except ValueError as exc:
        raise TranslationError(str(exc)) from None
    planes = [o.name for o in scene.objects if isinstance(o, sc.Plane)]
    out: dict[str, Any] = {
        "type": "scene",
        INTEGRATOR_ID: {"type": "course", "max_depth": _depth(scene, max_depth),
                        "fresnel": fresnel, "branching": branching},
        SENSOR_ID: sensor_dict(scene, spp=spp, size=size),
        "background": {"type": "constant",
                       "radiance": {"type": "rgb", "value": list(scene.background)}},
        "ambient": {"type": "course_ambient", "radiance": list(scene.ambient)},
    }
    if planes:
        out[INTEGRATOR_ID]["planes"] = " ".join(planes)
    if ray_offset != modes.DEFAULT_RAY_OFFSET:
        out[INTEGRATOR_ID]["ray_offset"] = ray_offset
    if light_table:
        out["lights"] = course_light_table(scene.lights)
    else:
        for light in scene.lights:
            out[light.name] = course_light(light)
    used = {o.material for o in scene.objects}
    for m in scene.materials:
        if m.name in used:
            out[m.name] = course_material(m)
    for obj in scene.objects:
        shape = _shape(obj, scene, stock=False)
        shape["bsdf"] = {"type": "ref", "id": obj.material}
        if shape["type"] == "mesh":
            shape["face_normals"] = True
        out[obj.name] = shape
    return out


def _checker_texture(base: sc.RGB, checker: sc.Checker) -> dict:
    import mitsuba as mi

    s = 2.0 * checker.size  # the texture's period holds two cells
    return {"type": "checkerboard",
            "color0": {"type": "rgb", "value": list(base)},
            "color1": {"type": "rgb", "value": list(checker.color2)},
            "to_uv": mi.ScalarTransform4f().scale([1.0 / s, 1.0 / s, 1.0])}


def _area_emitter(m: sc.Emissive) -> dict:
    checker = m.checker
    if checker is not None and max(*m.radiance, *checker.color2) > 1.0:
        raise TranslationError(
            f"material {m.name!r}: Mitsuba's stock checkerboard texture holds values <= 1 only; "
            "a checkered emitter brighter than 1 has no stock form")
    if checker is None:
        radiance: dict = {"type": "rgb", "value": list(m.radiance)}
    else:
        radiance = _checker_texture(m.radiance, checker)
    return {"type": "area", "radiance": radiance}


def _stock_material(m: sc.Material, dielectric: str) -> dict:
    if isinstance(m, sc.Diffuse | sc.BlinnPhong):
        checker = m.checker
        refl: dict = ({"type": "rgb", "value": list(m.kd)} if checker is None
                      else _checker_texture(m.kd, checker))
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


def stock_description(scene: sc.Scene, *, spp: int = 64, max_depth: int | None = None,
                      dielectric: str = "stock", size: tuple[int, int] | None = None,
                      mitsuba_max_depth: int | None = None) -> dict:
    """The stock translation as plain data (meshes as arrays); see :func:`to_mitsuba_stock`."""
    from rtfit import _mitsuba

    scene = _scene(scene, "stock_description")
    _mitsuba.mitsuba()
    if dielectric not in ("stock", "schlick"):
        raise TranslationError(f"dielectric must be 'stock' or 'schlick', not {dielectric!r}")
    depth = _depth(scene, max_depth)
    mdepth = depth + 1 if mitsuba_max_depth is None else int(mitsuba_max_depth)
    out: dict[str, Any] = {
        "type": "scene",
        INTEGRATOR_ID: {"type": "path", "max_depth": mdepth, "rr_depth": mdepth + 1,
                        "hide_emitters": False},
        SENSOR_ID: sensor_dict(scene, spp=spp, size=size),
        "background": {"type": "constant",
                       "radiance": {"type": "rgb", "value": list(scene.background)}},
    }
    for light in scene.lights:
        if isinstance(light, sc.PointLight):
            out[light.name] = {"type": "point", "position": list(light.position),
                               "intensity": {"type": "rgb",
                                             "value": stock_point_intensity(scene, light)}}
        else:
            out[light.name] = {"type": "directional", "direction": list(light.direction),
                               "irradiance": {"type": "rgb", "value": list(light.intensity)}}
    for obj in scene.objects:
        shape = _shape(obj, scene, stock=True)
        m = scene.material_of(obj)
        shape["bsdf"] = _stock_material(m, dielectric)
        if isinstance(m, sc.Emissive):
            shape["emitter"] = _area_emitter(m)
        if shape["type"] == "mesh":
            shape["face_normals"] = True
        out[obj.name] = shape
    return out


# --------------------------------------------------------------------------- instantiation


def mesh_object(mi: Any, name: str, d: dict, objects: dict[str, Any]) -> Any:
    """An in-memory ``mi.Mesh`` for a ``{"type": "mesh"}`` entry, with its BSDF and emitter."""
    props = mi.Properties()
    for key in ("bsdf", "emitter"):
        if key in d:
            ref = d[key]
            props[key] = objects[ref["id"]] if ref.get("type") == "ref" else mi.load_dict(ref)
    props["face_normals"] = bool(d.get("face_normals", True))
    v, f, uv = d["vertices"], d["faces"], d["uv"]
    mesh = mi.Mesh(name, vertex_count=len(v), face_count=len(f), props=props,
                   has_vertex_normals=False, has_vertex_texcoords=uv is not None)
    params = mi.traverse(mesh)
    params["vertex_positions"] = np.ascontiguousarray(v, dtype=np.float32).ravel()
    params["faces"] = np.ascontiguousarray(f, dtype=np.uint32).ravel()
    if uv is not None:
        params["vertex_texcoords"] = np.ascontiguousarray(uv, dtype=np.float32).ravel()
    params.update()
    return mesh


def instantiate(description: dict) -> dict:
    """A ``load_dict``-ready dict: meshes built in memory, with the materials they reference.

    Top-level materials become Mitsuba objects (meshes hold them); everything else
    stays a dict. Load the result once (its objects belong to one scene).
    """
    from rtfit import _mitsuba

    mi = _mitsuba.mitsuba()
    objects: dict[str, Any] = {}
    out: dict[str, Any] = {}
    for key, d in description.items():
        if isinstance(d, dict) and d.get("type") in MATERIAL_PLUGINS.values():
            objects[key] = mi.load_dict(d)
            objects[key].set_id(key)
    for key, d in description.items():
        if key in objects:
            out[key] = objects[key]
        elif isinstance(d, dict) and d.get("type") == "mesh":
            out[key] = mesh_object(mi, key, d, objects)
        elif isinstance(d, dict) and isinstance(d.get("bsdf"), dict) \
                and d["bsdf"].get("type") == "ref" and d["bsdf"]["id"] in objects:
            # A ref cannot name an object; a shape built around it keeps the material's id.
            material = objects[d["bsdf"]["id"]]
            out[key] = mi.load_dict({**d, "bsdf": material})
            out[key].set_id(key)
            material.set_id(d["bsdf"]["id"])
        else:
            out[key] = d
    return out


def to_mitsuba(scene: sc.Scene, *, fresnel: str = modes.DEFAULT_FRESNEL,
               branching: str = modes.DEFAULT_BRANCHING,
               max_depth: int | None = None, spp: int = 1,
               size: tuple[int, int] | None = None, light_table: bool = False,
               ray_offset: str = modes.DEFAULT_RAY_OFFSET) -> dict:
    """The scene as a Mitsuba dict for rtfit's ``course`` integrator.

    Args:
        scene: a parsed scene (``rtfit.load_cfg``).
        fresnel: ``"schlick"`` (the course default) or ``"exact"``.
        branching: ``"deterministic"`` or ``"stochastic"``.
        max_depth: overrides the scene's ``max_depth``.
        spp: samples per pixel of the sensor's sampler.
        size: ``(width, height)`` overriding the image size (same vertical field of view).
        light_table: hold the lights as one ``course_lights`` table named ``lights``
            (parameters ``lights.position``/``lights.intensity``, three values per light
            in file order) instead of one emitter per light; :class:`rtfit.Renderer`
            does this beyond 4096 lights.
        ray_offset: ``"relative"`` (rtfit's) or ``"mitsuba"`` (stock Mitsuba's
            secondary-ray offset; see :mod:`rtfit.integrator`).

    Returns:
        A dict for ``mi.load_dict(d, optimize=False)``; ids are the scene's names.
    """
    scene = _scene(scene, "to_mitsuba")
    return instantiate(course_description(scene, fresnel=fresnel, branching=branching,
                                          max_depth=max_depth, spp=spp, size=size,
                                          light_table=light_table, ray_offset=ray_offset))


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
            default D + 1, which matches the course's k = 0..D rays (the comparison's
            depth-counting experiment checks it).
    """
    scene = _scene(scene, "to_mitsuba_stock")
    return instantiate(stock_description(scene, spp=spp, max_depth=max_depth,
                                         dielectric=dielectric, size=size,
                                         mitsuba_max_depth=mitsuba_max_depth))


def load(scene_dict: dict) -> Any:
    """``mi.load_dict`` without shape merging, so every object keeps its own shape and id."""
    from rtfit import _mitsuba

    mi = _mitsuba.mitsuba()
    return mi.load_dict(scene_dict, optimize=False)


# --------------------------------------------------------------------------- parameter values


def mitsuba_keys(scene: sc.Scene, name: str) -> tuple[str, ...]:
    """The ``mi.traverse`` keys of a course scene that fittable parameter ``name`` sets."""
    if name == "background":
        return ("background.radiance.value",)
    if name == "ambient":
        return ("ambient.radiance",)
    owner, _, attr = name.partition(".")
    if owner == "camera":
        return (f"{SENSOR_ID}.x_fov",) if attr == "fovy" else (f"{SENSOR_ID}.to_world",)
    item = scene.owner(owner)
    if isinstance(item, sc.Sphere | sc.Plane):
        return (f"{owner}.to_world",)
    if isinstance(item, sc.Quad):
        return (f"{owner}.vertex_positions", f"{owner}.vertex_texcoords")
    if isinstance(item, sc.Triangle):
        return (f"{owner}.vertex_positions",)
    return (name,)


def mitsuba_values(scene: sc.Scene, names: Any, size: tuple[int, int] | None = None
                   ) -> dict[str, Any]:
    """``{mi.traverse key: value}`` that put the values of ``names`` into a course scene.

    Values are Python floats, float lists (RGB and points), flat float32 arrays
    (mesh vertices and uv) or ``mi.ScalarTransform4f`` (spheres, planes, the camera);
    assign them to ``mi.traverse(scene)`` and call ``update()``.
    """
    import mitsuba as mi

    width, height = _size(scene, size)
    out: dict[str, Any] = {}
    for name in names:
        keys = mitsuba_keys(scene, name)
        if keys[0] in out:
            continue
        if name in ("background", "ambient"):
            out[keys[0]] = list(getattr(scene, name))
            continue
        owner, _, attr = name.partition(".")
        if owner == "camera":
            cam = scene.camera
            out[keys[0]] = (x_fov(cam.fovy, width, height) if attr == "fovy"
                            else camera_to_world(cam))
            continue
        item = scene.owner(owner)
        if isinstance(item, sc.Sphere):
            out[keys[0]] = (mi.ScalarTransform4f().translate(list(item.center))
                            @ mi.ScalarTransform4f().scale(float(item.radius)))
        elif isinstance(item, sc.Plane):
            out[keys[0]] = plane_disk_to_world(item, scene.camera.eye)
        elif isinstance(item, sc.Quad | sc.Triangle):
            v, _, uv = quad_mesh(item) if isinstance(item, sc.Quad) else triangle_mesh(item)
            out[keys[0]] = np.ascontiguousarray(v, dtype=np.float32).ravel()
            if uv is not None:
                out[keys[1]] = np.ascontiguousarray(uv, dtype=np.float32).ravel()
        else:
            value = getattr(item, attr)
            out[keys[0]] = list(value) if isinstance(value, tuple) else float(value)
    return out
