"""Write a scene description (:func:`rtfit.translate.course_description`) as Mitsuba XML.

``rtfit convert`` uses it: meshes become PLY files beside the XML, everything else
XML elements, so that ``mi.load_file`` (after ``import rtfit``) loads the same scene.
"""

from __future__ import annotations

import os
import pathlib
from typing import Any
from xml.sax.saxutils import quoteattr

from rtfit import _atomic
from rtfit.errors import TranslationError

_TAGS = {
    "integrator": ("course", "path"),
    "sensor": ("perspective",),
    "film": ("hdrfilm",),
    "rfilter": ("box",),
    "sampler": ("independent",),
    "emitter": ("constant", "course_ambient", "course_point", "course_directional", "point",
                "directional", "area"),
    "shape": ("sphere", "rectangle", "disk", "ply"),
    "texture": ("checkerboard",),
}
_POINTS = ("center", "position")


def _tag(plugin: str) -> str:
    for tag, types in _TAGS.items():
        if plugin in types:
            return tag
    if plugin.startswith("course_") or plugin in ("diffuse", "roughplastic", "conductor",
                                                   "dielectric"):
        return "bsdf"
    raise TranslationError(f"no XML form for plugin type {plugin!r}")


def _fmt(x: float) -> str:
    return repr(float(x))


def _property(name: str, value: Any, pad: str) -> str:
    n = quoteattr(name)
    if isinstance(value, bool):
        return f'{pad}<boolean name={n} value="{str(value).lower()}"/>'
    if isinstance(value, int):
        return f'{pad}<integer name={n} value="{value}"/>'
    if isinstance(value, float):
        return f'{pad}<float name={n} value="{_fmt(value)}"/>'
    if isinstance(value, str):
        return f"{pad}<string name={n} value={quoteattr(value)}/>"
    if isinstance(value, (list, tuple)) and len(value) == 3:
        tag = "point" if name in _POINTS else "vector"
        return f'{pad}<{tag} name={n} value="{", ".join(_fmt(v) for v in value)}"/>'
    if hasattr(value, "matrix"):
        import numpy as np

        m = np.array(value.matrix, dtype=np.float64).reshape(4, 4)
        flat = " ".join(_fmt(v) for v in m.ravel())
        return f'{pad}<transform name={n}>\n{pad}    <matrix value="{flat}"/>\n{pad}</transform>'
    raise TranslationError(f"no XML form for property {name!r} = {value!r}")


def _object(key: str | None, d: dict, pad: str, meshes: dict[str, dict], mesh_dir: str) -> str:
    if d["type"] == "mesh":  # arrays in the description: a PLY file beside the XML
        assert key is not None
        meshes[f"{key}.ply"] = d
        d = {"type": "ply", "filename": f"{mesh_dir}/{key}.ply",
             **{k: v for k, v in d.items() if k not in ("type", "vertices", "faces", "uv")}}
    plugin = d["type"]
    if plugin == "ref":
        name = "" if key is None else f" name={quoteattr(key)}"
        return f"{pad}<ref{name} id={quoteattr(d['id'])}/>"
    if plugin == "rgb":
        return f'{pad}<rgb name={quoteattr(key)} value="{", ".join(_fmt(v) for v in d["value"])}"/>'
    tag = _tag(plugin)
    attrs = f" type={quoteattr(plugin)}"
    if key is not None and tag in ("texture",):
        attrs += f" name={quoteattr(key)}"
    elif key is not None:
        attrs += f" id={quoteattr(key)}" if pad == "    " else f" name={quoteattr(key)}"
    lines = [f"{pad}<{tag}{attrs}>"]
    for name, value in d.items():
        if name == "type":
            continue
        if isinstance(value, dict):
            lines.append(_object(name, value, pad + "    ", meshes, mesh_dir))
        else:
            lines.append(_property(name, value, pad + "    "))
    lines.append(f"{pad}</{tag}>")
    return "\n".join(lines)


def scene_to_xml(scene_dict: dict, mesh_dir: str = "meshes") -> tuple[str, dict[str, dict]]:
    """XML text for a scene description, and its meshes (file name in mesh_dir → mesh entry)."""
    meshes: dict[str, dict] = {}
    body = []
    for key, value in scene_dict.items():
        if key == "type":
            continue
        body.append(_object(key, value, "    ", meshes, mesh_dir))
    text = '<?xml version="1.0" encoding="utf-8"?>\n<scene version="3.0.0">\n'
    text += "\n".join(body) + "\n</scene>\n"
    return text, meshes


def _write_ply(path: pathlib.Path, entry: dict) -> None:
    """A mesh entry of a description as a PLY file."""
    from rtfit import _mitsuba, translate

    mi = _mitsuba.mitsuba()
    geometry = {k: v for k, v in entry.items() if k not in ("bsdf", "emitter")}
    mesh = translate.mesh_object(mi, path.stem, geometry, {})
    mesh.write_ply(str(path))


def mesh_directory(path: str | os.PathLike) -> pathlib.Path:
    """Where :func:`write_xml` puts the meshes of the XML file ``path``: ``<stem>_meshes/``."""
    path = pathlib.Path(path)
    return path.parent / f"{path.stem}_meshes"


def write_xml(description: dict, path: str | os.PathLike) -> pathlib.Path:
    """Write a scene description as Mitsuba XML at ``path``, meshes into ``<stem>_meshes/``.

    The XML and its meshes appear together or not at all (:func:`rtfit._atomic.outputs`):
    a failure or an interrupt leaves existing files as they were and nothing new.

    Raises:
        TranslationError: ``path``'s directory does not exist, or the description has
            no XML form.
        OSError: a file cannot be written (its path in ``filename``).
    """
    path = pathlib.Path(path)
    problem = _atomic.target_problem(path)
    if problem is not None:
        raise TranslationError(f"cannot write {path}: {problem}")
    meshes_at = mesh_directory(path)
    text, meshes = scene_to_xml(description, meshes_at.name)
    with _atomic.outputs() as group:
        if meshes:
            group.directory(meshes_at)
            for name, entry in meshes.items():
                with group.file(meshes_at / name) as tmp:
                    _write_ply(tmp, entry)
        with group.file(path) as tmp:
            tmp.write_text(text, encoding="utf-8")
    return path
