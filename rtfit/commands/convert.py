"""``rtfit convert SCENE.cfg -o OUT.xml``: a .cfg scene as Mitsuba XML.

The XML loads with ``mi.load_file`` after ``import rtfit``; meshes (quads,
triangles, checkered surfaces) go to PLY files in ``OUT_meshes/`` beside it.
The output is checked before the scene is read, and the XML and its meshes
appear together or not at all (``rtfit._atomic.outputs``).
"""

from __future__ import annotations

import argparse

from rtfit.commands import _args
from rtfit.errors import ExitCode, UsageError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "convert", help="write a .cfg scene as Mitsuba XML",
        description="Write a .cfg scene as Mitsuba XML (meshes as PLY files in OUT_meshes/ "
                    "beside it), for mi.load_file after 'import rtfit'.")
    p.add_argument("scene", metavar="SCENE.cfg", help="the scene file")
    p.add_argument("-o", "--output", metavar="OUT.xml", required=True,
                   type=_args.output_file((".xml",), "XML"),
                   help="the XML file to write (its directory must exist)")
    p.add_argument("--stock", action="store_true",
                   help="use Mitsuba's stock plugins and the path integrator")
    _args.add_fresnel(p, "the course integrator's dielectrics")
    _args.add_branching(p)
    _args.add_spp(p, default=1, help="samples per pixel written into the XML (default 1)")
    _args.add_quiet(p, "print nothing on success")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rtfit import _atomic
    from rtfit.cfg import load_cfg
    from rtfit.translate import course_description, stock_description
    from rtfit.xml import mesh_directory, write_xml

    meshes = mesh_directory(args.output)
    problem = _atomic.directory_problem(meshes)
    if problem is not None:
        raise UsageError(f"{meshes} (for the meshes): {problem}")
    _args.distinct({"SCENE.cfg": args.scene}, {"-o": args.output})
    scene = load_cfg(args.scene)
    if args.stock:
        d = stock_description(scene, spp=args.spp)
    else:
        d = course_description(scene, fresnel=args.fresnel, branching=args.branching,
                               spp=args.spp)
    out = write_xml(d, args.output)
    if not args.quiet:
        print(f"wrote {out}")
    return ExitCode.OK
