"""``rtfit convert SCENE.cfg -o OUT.xml``: a .cfg scene as Mitsuba XML.

With ``--stock`` the XML uses Mitsuba's own plugins and ``path`` integrator;
``--fresnel`` then picks the dielectric (exact, the default: Mitsuba's
``dielectric``; schlick: rtfit's Schlick dielectric), and ``--branching`` is
refused. The XML loads with ``mi.load_file`` after ``import rtfit``; meshes (quads,
triangles, checkered surfaces) go to PLY files in ``OUT_meshes/`` beside it.
The output is checked before the scene is read, and the XML and its meshes
appear together or not at all (``rtfit._atomic.outputs``).
"""

from __future__ import annotations

import argparse

from rtfit import modes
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
    _args.add_fresnel(p, default=None, help=(
        f"Fresnel term of dielectrics (default {modes.DEFAULT_FRESNEL}; with --stock: exact, "
        "Mitsuba's dielectric, and schlick is rtfit's Schlick dielectric)"))
    _args.add_branching(p, default=None, help=(
        f"branching of the course integrator (default {modes.DEFAULT_BRANCHING}; not with "
        "--stock)"))
    _args.add_spp(p, default=1, help="samples per pixel written into the XML (default 1)")
    _args.add_quiet(p, "print nothing on success")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rtfit import _atomic
    from rtfit.cfg import load_cfg
    from rtfit.translate import course_description, stock_description
    from rtfit.xml import mesh_directory, write_xml

    if args.stock and args.branching is not None:
        raise UsageError("--branching applies to the course integrator; --stock writes "
                         "Mitsuba's path integrator, which chooses one branch by itself")
    meshes = mesh_directory(args.output)
    problem = _atomic.directory_problem(meshes)
    if problem is not None:
        raise UsageError(f"{meshes} (for the meshes): {problem}")
    _args.distinct({"SCENE.cfg": args.scene}, {"-o": args.output})
    scene = load_cfg(args.scene)
    if args.stock:
        dielectric = "schlick" if args.fresnel == "schlick" else "stock"  # stock is exact
        d = stock_description(scene, spp=args.spp, dielectric=dielectric)
    else:
        d = course_description(scene, fresnel=args.fresnel or modes.DEFAULT_FRESNEL,
                               branching=args.branching or modes.DEFAULT_BRANCHING, spp=args.spp)
    out = write_xml(d, args.output)
    if not args.quiet:
        print(f"wrote {out}")
    return ExitCode.OK
