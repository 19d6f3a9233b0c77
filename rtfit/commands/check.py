"""``rtfit check FILE``: validate a .cfg scene and print a one-screen summary of it.

A malformed file prints one line, ``FILE:LINE:COLUMN: message`` (the form
editors and compilers use), on standard error and exits with status 1.
"""

from __future__ import annotations

import argparse
from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any

from rtfit.commands import _args
from rtfit.errors import ExitCode

MAX_ITEM_LINES = 15  # lights, materials or objects listed before '... and N more'


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check", help="validate a .cfg scene and summarise it",
        description="Validate a .cfg scene file and print a summary of its contents. "
                    "Errors are reported as FILE:LINE:COLUMN: message; the exit status is 1.",
    )
    p.add_argument("file", metavar="FILE", help="the .cfg scene file")
    _args.add_quiet(p, "print only 'FILE: ok' for a valid file")
    p.set_defaults(func=run)


def _g(x: float) -> str:
    return f"{x:.6g}"


def _v(v: Sequence[float]) -> str:
    return "(" + ", ".join(_g(c) for c in v) + ")"


def _attributes(item: Any, skip: Sequence[str] = ()) -> str:
    """``key value`` for each attribute the item has, in the order the schema declares them."""
    from rtfit import scene as sc

    parts = []
    for key, spec in sc.schema(type(item)).items():
        value = getattr(item, key)
        if key in skip:
            continue
        if value is None:
            if key == "ka":
                parts.append("ka = kd")
            continue
        text = (_g(value) if spec.kind.arity == 1 else _v(value)) if spec.kind.numeric \
            else str(value)
        parts.append(f"{key} {text}")
    return "  ".join(parts)


def _limited(lines: list[str]) -> list[str]:
    if len(lines) <= MAX_ITEM_LINES:
        return lines
    return lines[: MAX_ITEM_LINES - 1] + [f"  ... and {len(lines) - MAX_ITEM_LINES + 1} more"]


def summary(scene: Any, statements: Mapping[str, int] | None = None) -> str:
    """A one-screen description of ``scene`` (a :class:`rtfit.scene.Scene`).

    ``statements`` (statement keyword -> count) adds a line saying what the file held.
    """
    out = []
    if statements is not None:
        total = sum(statements.values())
        counted = ", ".join(f"{n} {k}" for k, n in statements.items() if n)
        out.append(f"statements  {total}: {counted}")
    out += [
        f"image       {scene.image.width} x {scene.image.height}",
        f"camera      {_attributes(scene.camera)}",
        f"background  {_v(scene.background)}",
        f"ambient     {_v(scene.ambient)}",
        f"max_depth   {scene.max_depth}",
        f"lights      {len(scene.lights)}",
    ]
    width = max((len(x.name) for x in scene.lights), default=0)
    out += _limited([f"  {x.name:<{width}}  {x.type:<12} {_attributes(x)}" for x in scene.lights])
    out.append(f"materials   {len(scene.materials)}")
    width = max((len(m.name) for m in scene.materials), default=0)
    out += _limited([f"  {m.name:<{width}}  {m.type:<19} {_attributes(m)}"
                     for m in scene.materials])
    counts = Counter(o.kind for o in scene.objects)
    kinds = ", ".join(f"{n} {k}{'s' if n > 1 else ''}" for k, n in counts.items())
    out.append(f"objects     {len(scene.objects)}" + (f" ({kinds})" if kinds else ""))
    width = max((len(o.name) for o in scene.objects), default=0)
    out += _limited([f"  {o.name:<{width}}  {o.kind:<8}  {_attributes(o, skip=('material',))}"
                     f"  material {o.material}" for o in scene.objects])
    out.append(f"fittable    {len(scene.parameters())} parameters "
               "(OWNER.ATTRIBUTE, scenes/README.md §4.2)")
    return "\n".join(out)


def run(args: argparse.Namespace) -> int:
    from rtfit.cfg import load_cfg

    scene = load_cfg(args.file)  # a CfgError is printed by rtfit.cli as FILE:LINE:COLUMN
    print(f"{args.file}: ok")
    if not args.quiet:
        print(summary(scene, scene.statements))
    return ExitCode.OK
