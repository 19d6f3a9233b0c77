"""``rtfit convert``: a .cfg scene as Mitsuba XML, for ``mi.load_file`` after ``import rtfit``."""

from __future__ import annotations

import argparse
import pathlib


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("convert", help="write a .cfg scene as Mitsuba XML")
    p.add_argument("scene", type=pathlib.Path, help="the .cfg file")
    p.add_argument("-o", "--output", type=pathlib.Path, required=True, help="the .xml file")
    p.add_argument("--stock", action="store_true",
                   help="use Mitsuba's stock plugins and the path integrator")
    p.add_argument("--fresnel", choices=("schlick", "exact"), default="schlick")
    p.add_argument("--branching", choices=("deterministic", "stochastic"),
                   default="deterministic")
    p.add_argument("--spp", type=int, default=1)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rtfit.cfg import load_cfg
    from rtfit.errors import TranslationError
    from rtfit.translate import course_description, stock_description
    from rtfit.xml import write_xml

    if args.output.suffix.lower() != ".xml":
        raise TranslationError(f"output must end in .xml, not {args.output.name!r}")
    if args.spp < 1:
        raise TranslationError(f"--spp must be at least 1, not {args.spp}")
    scene = load_cfg(args.scene)
    if args.stock:
        d = stock_description(scene, spp=args.spp)
    else:
        d = course_description(scene, fresnel=args.fresnel, branching=args.branching,
                               spp=args.spp)
    out = write_xml(d, args.output)
    print(f"wrote {out}")
    return 0
