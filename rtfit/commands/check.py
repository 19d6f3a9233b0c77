"""``rtfit check FILE``: validate a .cfg scene and print a one-screen summary of it.

A malformed file prints one line, ``FILE:LINE:COLUMN: message`` (the form
editors and compilers use), on standard error and exits with status 1.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Sequence

MAX_OBJECT_LINES = 15


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check", help="validate a .cfg scene and summarise it",
        description="Validate a .cfg scene file and print a summary of its contents. "
                    "Errors are reported as FILE:LINE:COLUMN: message; the exit status is 1.",
    )
    p.add_argument("file", metavar="FILE", help="the .cfg scene file")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="print only 'FILE: ok' for a valid file")
    p.set_defaults(func=run)


def _g(x: float) -> str:
    return f"{x:.6g}"


def _v(v: Sequence[float]) -> str:
    return "(" + ", ".join(_g(c) for c in v) + ")"


def _material(m) -> str:
    from rtfit import scene as sc

    if isinstance(m, (sc.Diffuse, sc.BlinnPhong)):
        parts = [f"kd {_v(m.kd)}"]
        if isinstance(m, sc.BlinnPhong):
            parts += [f"ks {_v(m.ks)}", f"shininess {_g(m.shininess)}"]
        parts.append(f"ka {_v(m.ka)}" if m.ka is not None else "ka = kd")
        if m.checker is not None:
            parts.append(f"checker kd2 {_v(m.checker.color2)} size {_g(m.checker.size)}")
    elif isinstance(m, sc.PerfectSpecular):
        parts = [f"kr {_v(m.kr)}"]
    elif isinstance(m, sc.SpecularRefraction):
        parts = [f"eta {_g(m.eta)}"]
    else:
        parts = [f"radiance {_v(m.radiance)}"]
        if m.checker is not None:
            parts.append(f"checker radiance2 {_v(m.checker.color2)} size {_g(m.checker.size)}")
    return "  ".join(parts)


def _object(o) -> str:
    from rtfit import scene as sc

    if isinstance(o, sc.Sphere):
        body = f"center {_v(o.center)}  radius {_g(o.radius)}"
    elif isinstance(o, sc.Plane):
        body = f"point {_v(o.point)}  normal {_v(o.normal)}"
    elif isinstance(o, sc.Quad):
        body = f"corner {_v(o.corner)}  edge1 {_v(o.edge1)}  edge2 {_v(o.edge2)}"
    else:
        body = f"v0 {_v(o.v0)}  v1 {_v(o.v1)}  v2 {_v(o.v2)}"
    return f"{o.kind:<9} {body}  material {o.material}"


def summary(scene) -> str:
    """A one-screen description of ``scene`` (a :class:`rtfit.scene.Scene`)."""
    from rtfit import scene as sc

    c = scene.camera
    out = [
        f"image       {scene.image.width} x {scene.image.height}",
        f"camera      eye {_v(c.eye)}  lookat {_v(c.lookat)}  up {_v(c.up)}  fovy {_g(c.fovy)}",
        f"background  {_v(scene.background)}",
        f"ambient     {_v(scene.ambient)}",
        f"max_depth   {scene.max_depth}",
        f"lights      {len(scene.lights)}",
    ]
    for light in scene.lights:
        if isinstance(light, sc.PointLight):
            out.append(f"  point        position {_v(light.position)}  "
                       f"intensity {_v(light.intensity)}  falloff {light.falloff}")
        else:
            out.append(f"  directional  direction {_v(light.direction)}  "
                       f"intensity {_v(light.intensity)}")
    out.append(f"materials   {len(scene.materials)}")
    width = max((len(m.name) for m in scene.materials), default=0)
    for m in scene.materials:
        out.append(f"  {m.name:<{width}}  {m.type:<19} {_material(m)}")
    counts = Counter(o.kind for o in scene.objects)
    kinds = ", ".join(f"{n} {k}{'s' if n > 1 else ''}" for k, n in counts.items())
    out.append(f"objects     {len(scene.objects)}" + (f" ({kinds})" if kinds else ""))
    shown = scene.objects if len(scene.objects) <= MAX_OBJECT_LINES else \
        scene.objects[: MAX_OBJECT_LINES - 1]
    out += [f"  {_object(o)}" for o in shown]
    if len(shown) < len(scene.objects):
        out.append(f"  ... and {len(scene.objects) - len(shown)} more")
    return "\n".join(out)


def run(args: argparse.Namespace) -> int:
    from rtfit.cfg import load_cfg
    from rtfit.errors import CfgError

    try:
        scene = load_cfg(args.file)
    except CfgError as exc:
        print(exc, file=sys.stderr)
        return 1
    print(f"{args.file}: ok")
    if not args.quiet:
        print(summary(scene))
    return 0
