"""A scene's shapes as the kernel sees them: per-scene facts, and the tables of Embree hits.

What does not change while a scene's shapes live (each shape's material, kind and
Mitsuba registry id, the scene's analytic cost) is read once for them. On scenes beyond the
analytic budget, Embree's preliminary intersection (distance, shape and primitive,
barycentrics) is completed by the kernel from per-shape and per-face tables: a
sphere's centre and radius, a mesh face's normal, plane offset and texture
coordinates. A sphere's come from its bounding box, a mesh's are read again only when
it holds other buffers, so a render's host work is a few operations per shape. Scenes
with other bounded shapes use Mitsuba's full surface interaction instead.

A sphere whose intersection test works at a scale (its radius, or its distance from the
camera) where float32 is too coarse for the scene's smallest objects renders wrong
(its hits shift by up to that scale × 2⁻²⁴): :class:`PrecisionWarning` says so once.
"""

from __future__ import annotations

import warnings
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import drjit as dr
import mitsuba as mi
import numpy as np

from rtfit.integrator import limits

#: Kind codes of the per-shape Embree table.
OTHER, SPHERE, MESH, PLANE = 0, 1, 2, 3
#: Warn when float32's resolution at a sphere's scale exceeds this fraction of the
#: scene's smallest object.
PRECISION_FRACTION = 1e-3


class PrecisionWarning(UserWarning):
    """A sphere's intersection cannot resolve the scene's smallest objects in float32."""


@dataclass(frozen=True)
class Facts:
    """What does not change while a scene's shapes live."""

    ids: np.ndarray  # each shape's Mitsuba registry id (what a hit's shape pointer holds)
    mids: list[int]  # each shape's material index
    bsdfs: list[Any]  # the materials, by index
    kinds: list[str]
    cost: float  # the analytic intersection cost
    shapes: list[Any]  # held, so that no other shape takes one of their ids


def _kind(shape: Any, planes: frozenset[str]) -> str:
    name = shape.class_name()
    if name == "Disk":
        return "plane" if shape.id() in planes else "disk"
    if name == "Sphere":
        return "sphere"
    if shape.is_mesh():
        return "mesh"
    return name


_FACTS: OrderedDict[tuple, Facts] = OrderedDict()


def facts(scene: Any, planes: frozenset[str], bsdf_class: type) -> Facts:
    """The scene's :class:`Facts`, read once for a scene's shapes (known by their ids)."""
    ids = np.array(dr.reinterpret_array(mi.UInt32, scene.shapes_dr()), dtype=np.uint32)
    key = (ids.tobytes(), planes)
    known = _FACTS.get(key)
    if known is not None:
        _FACTS.move_to_end(key)
        return known
    shapes = scene.shapes()
    bsdfs: list[Any] = []
    by_bsdf: dict[int, int] = {}
    mids = []
    for shape in shapes:
        bsdf = shape.bsdf()
        if not isinstance(bsdf, bsdf_class):
            raise ValueError(
                f"shape {shape.id()!r} has BSDF {type(bsdf).__name__}; the course integrator "
                "needs rtfit's course_* materials (use rtfit.to_mitsuba)")
        if id(bsdf) not in by_bsdf:
            by_bsdf[id(bsdf)] = len(bsdfs)
            bsdfs.append(bsdf)
        mids.append(by_bsdf[id(bsdf)])
    kinds = [_kind(s, planes) for s in shapes]
    cost = 0.0
    for shape, kind in zip(shapes, kinds, strict=True):
        if kind == "mesh":  # a quad's two faces are intersected as one parallelogram
            cost += limits.COST["triangle"] * (1 if shape.face_count() == 2
                                               else shape.face_count())
        elif kind in limits.COST:
            cost += limits.COST[kind]
    ids = np.array([int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(s))[0]) for s in shapes],
                   dtype=np.uint32)
    _check_precision(scene, shapes, kinds)
    found = Facts(ids, mids, bsdfs, kinds, cost, shapes)
    _FACTS[key] = found
    while len(_FACTS) > 4:
        _FACTS.popitem(last=False)
    return found


def _check_precision(scene: Any, shapes: list, kinds: list[str]) -> None:
    """Warn when a sphere's intersection test cannot resolve the scene's smallest objects.

    The test subtracts squares of the ray origin's distance to the centre and of the
    radius: a hit's distance is good to about max(distance, radius) × 2⁻²⁴.
    """
    boxes = [s.bbox() for s, k in zip(shapes, kinds, strict=True) if k != "plane"]
    spheres = [s.bbox() for s, k in zip(shapes, kinds, strict=True) if k == "sphere"]
    if not spheres:
        return
    lo, hi = (np.array([[getattr(b, side).x, getattr(b, side).y, getattr(b, side).z]
                        for b in boxes], dtype=np.float64) for side in ("min", "max"))
    sizes = (hi - lo).max(axis=1)
    if not (sizes > 0).any():
        return
    smallest = float(sizes[sizes > 0].min())
    eyes = []
    for sensor in scene.sensors():
        eye = sensor.world_transform().translation()
        eyes.append([float(eye.x[0]), float(eye.y[0]), float(eye.z[0])])
    slo, shi = (np.array([[getattr(b, side).x, getattr(b, side).y, getattr(b, side).z]
                          for b in spheres], dtype=np.float64) for side in ("min", "max"))
    centre, radius = (slo + shi) / 2, (shi - slo).max(axis=1) / 2
    distance = np.max([np.linalg.norm(centre - np.array(e), axis=1) for e in eyes] or [0.0],
                      axis=0)
    scale = float(np.maximum(distance, radius).max())
    resolution = scale * 2.0**-24
    if resolution > PRECISION_FRACTION * smallest:
        warnings.warn(
            f"course: a sphere's intersection works at a scale of {scale:.3g} units, where "
            f"float32 resolves {resolution:.2g}, more than {PRECISION_FRACTION:g} of the "
            f"scene's smallest object ({smallest:.3g} across): its hits and shading will be "
            "wrong; scale the large spheres down (a plane for a huge ground sphere)",
            PrecisionWarning, stacklevel=6)


#: A mesh's face table by shape, with the buffers it was read from.
_MESHES: dict[int, tuple[tuple, dict[str, np.ndarray]]] = {}


def _mesh_faces(shape: Any) -> dict[str, np.ndarray]:
    """A mesh's faces: unit normal, plane offset h = N·p0, uv0 and the uv steps du, dv.

    Kept with the buffers it was read from (alive, so their ids stay theirs) and read
    again when the mesh holds other buffers.
    """
    buffers = (shape.vertex_positions_buffer(), shape.faces_buffer(),
               shape.vertex_texcoords_buffer() if shape.has_vertex_texcoords() else None)
    indices = tuple(None if b is None else b.index for b in buffers)
    known = _MESHES.get(id(shape))
    if known is not None and tuple(None if b is None else b.index for b in known[0]) == indices:
        return known[1]
    pos = np.array(buffers[0], dtype=np.float64).reshape(-1, 3)
    faces = np.array(buffers[1], dtype=np.int64).reshape(-1, 3)
    p0, p1, p2 = (pos[faces[:, i]] for i in range(3))
    normal = np.cross(p1 - p0, p2 - p0)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    out = {"normal": normal, "h": np.sum(normal * p0, axis=1)}
    if buffers[2] is not None:
        uv = np.array(buffers[2], dtype=np.float64).reshape(-1, 2)
        u0, u1, u2 = (uv[faces[:, i]] for i in range(3))
        out |= {"uv0": u0, "du": u1 - u0, "dv": u2 - u0}
    else:  # Mitsuba's default uv of a face: its barycentrics
        n = len(faces)
        out |= {"uv0": np.zeros((n, 2)), "du": np.tile([1.0, 0.0], (n, 1)),
                "dv": np.tile([0.0, 1.0], (n, 1))}
    if len(_MESHES) > 1 << 16:
        _MESHES.clear()
    _MESHES[id(shape)] = (buffers, out)
    return out


def _vector(kind: Any, columns: np.ndarray) -> Any:
    return kind(*(mi.Float(np.ascontiguousarray(columns[:, i], dtype=np.float32))
                  for i in range(columns.shape[1])))


class EmbreeTables:
    """Per Mitsuba shape id: kind, material, sphere centre and radius, first face; and the
    faces of every mesh."""

    def __init__(self, shapes: list, f: Facts):
        self.complete = all(k in ("sphere", "mesh", "plane") for k in f.kinds)
        size = int(f.ids.max(initial=0)) + 1
        kind = np.zeros(size, dtype=np.uint32)
        mids = np.zeros(size, dtype=np.uint32)
        radius = np.zeros(size, dtype=np.float64)
        centre = np.zeros((size, 3), dtype=np.float64)
        first_face = np.zeros(size, dtype=np.uint32)
        kind[f.ids] = [{"sphere": SPHERE, "mesh": MESH, "plane": PLANE}.get(k, OTHER)
                       for k in f.kinds]
        mids[f.ids] = f.mids
        faces: list[dict[str, np.ndarray]] = []
        count = 0
        spheres, boxes = [], []
        for sid, shape, k in zip(f.ids, shapes, f.kinds, strict=True):
            if k == "sphere":  # centre ± radius: its bounding box (float32)
                b = shape.bbox()
                spheres.append(sid)
                boxes.append((b.min.x, b.min.y, b.min.z, b.max.x, b.max.y, b.max.z))
            elif k == "mesh" and self.complete:
                first_face[sid] = count
                faces.append(_mesh_faces(shape))
                count += len(faces[-1]["h"])
        if spheres:
            box = np.array(boxes, dtype=np.float64)
            centre[spheres] = (box[:, :3] + box[:, 3:]) / 2
            radius[spheres] = (box[:, 3:] - box[:, :3]).mean(axis=1) / 2
        self.shape_kind = mi.UInt32(kind)
        self.shape_mid = mi.UInt32(mids)
        self.shape_radius = mi.Float(radius.astype(np.float32))
        self.shape_centre = _vector(mi.Point3f, centre)
        self.shape_face = mi.UInt32(first_face)
        self.faces = bool(faces)
        if faces:
            table = {k: np.concatenate([x[k] for x in faces]) for k in faces[0]}
            self.face_normal = _vector(mi.Vector3f, table["normal"])
            self.face_h = mi.Float(table["h"].astype(np.float32))
            self.face_uv0 = _vector(mi.Point2f, table["uv0"])
            self.face_du = _vector(mi.Vector2f, table["du"])
            self.face_dv = _vector(mi.Vector2f, table["dv"])
