"""``rtfit diagnose IMAGE... SCENE.cfg``: does a student's image follow the course rules?

Renders the scene by the course rules at one sample per pixel centre, at the scene's
image size, and compares the image with it within what the file can hold (float
rounding, or half a code of an 8-bit image, whose codes are the course's linear ones
unless ``--transfer`` says otherwise); if it differs, renders each catalogued
mistake (alone, then in pairs) and names the one that explains it
(:mod:`rtfit.diagnosis`). Prints the verdict, how much each mistake explains and
where the differing pixels' rays go; ``--json`` writes the same as JSON (to a file,
atomically, or with ``-`` to standard output instead of the text), ``--out DIR`` a
difference map, ``DIR/difference.png``. Exit status 0 when the image matches the
course rules, 3 when it does not (the verdict says how), 1 for bad input: an
unreadable image, one of another size than the scene's, a malformed scene.

Several images of one scene (a class's) are one batch, the scene last: every render
is made once for all of them. The text has one block per image, then a count of the
verdicts; ``--json`` writes an array of the diagnoses, in the images' order; ``--out
DIR`` one map per image, named by :func:`rtfit.diagnosis.map_names` (``alice/out.png``
→ ``DIR/alice/out-difference.png``). Exit status 0 only when every image matches, 3
when any does not, 1 for bad input in any image (every image is read before anything
is rendered, and nothing is written).
"""

from __future__ import annotations

import argparse
import json
import sys

from rtfit import modes
from rtfit.commands import _args
from rtfit.errors import ExitCode, exit_statuses

STDOUT = "-"


def _json_target(text: str) -> str:
    return text if text == STDOUT else _args.output_file((".json",), "JSON")(text)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "diagnose", help="tell whether a student's image follows the course rules, "
                         "or which common mistake it makes",
        description="Compare IMAGE, what a student's ray tracer wrote for SCENE.cfg, with "
                    "rtfit's render of the course rules (one ray per pixel centre) within "
                    "float rounding or half a code of an 8-bit image; if it differs, name "
                    "the catalogued mistake (or pair of mistakes) that explains it, and say "
                    "which pixels differ by the path of their rays.",
        epilog=exit_statuses({
            ExitCode.OK: "the image (every image of a batch) matches the course rules",
            ExitCode.FAILED: "it does not, or one of the batch does not (verdict mistakes, "
                             "unexplained or unrelated)",
            ExitCode.BAD_INPUT: "bad input (an unreadable image, one of another size than "
                                "the scene's, a malformed scene)",
            ExitCode.INTERRUPTED: "interrupted"}) + ".",
    )
    p.add_argument("images", nargs="+", metavar="IMAGE",
                   help="the student's image (.exr, .pfm, .ppm, .png, …: any image "
                        "OpenImageIO reads); several: a batch, each diagnosed, sharing the "
                        "renders")
    p.add_argument("scene", metavar="SCENE.cfg", help="the scene file it was rendered from")
    _args.add_fresnel(p, help="the Fresnel term the student's program was to use (default "
                              "schlick; the Schlick mistakes need it)")
    p.add_argument("--transfer", default="linear", choices=modes.READ_TRANSFERS,
                   help="what an 8-bit image's codes encode: linear (default: the course's, "
                        "code = round(255 v)), srgb, or auto (the file's metadata)")
    p.add_argument("--out", default=None, metavar="DIR", type=_args.output_directory,
                   help="write DIR/difference.png: differing pixels coloured by the path "
                        "of their rays (created if missing); for several images one map "
                        "each, DIR/STEM-difference.png (STEM: the image's path relative to "
                        "the images' common directory, without its suffix)")
    p.add_argument("--json", default=None, metavar="FILE", type=_json_target,
                   help="write the diagnosis as JSON to FILE (.json), or with '-' to "
                        "standard output instead of the text; for several images a JSON "
                        "array of them, in order")
    _args.add_quiet(p, "print nothing (the exit status and --json tell the verdict)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    to_stdout = args.json == STDOUT
    json_file = None if to_stdout else args.json
    batch = len(args.images) > 1
    inputs = ({f"IMAGE {i}": path for i, path in enumerate(args.images, start=1)} if batch
              else {"IMAGE": args.images[0]})
    _args.distinct({**inputs, "SCENE.cfg": args.scene}, {"--json": json_file})
    from rtfit.cfg import load_cfg
    from rtfit.diagnosis import VERDICTS, diagnose

    scene = load_cfg(args.scene)
    found = diagnose(args.images if batch else args.images[0], scene, fresnel=args.fresnel,
                     out_dir=args.out, json_path=json_file, transfer=args.transfer)
    results = found if batch else [found]
    if to_stdout:
        data = [r.to_json() for r in results]
        json.dump(data if batch else data[0], sys.stdout, indent=2)
        sys.stdout.write("\n")
    elif not args.quiet:
        for i, result in enumerate(results):
            if i:
                print()
            for line in result.lines():
                print(line)
        if batch:
            counts = {v: sum(r.verdict == v for r in results) for v in VERDICTS}
            print(f"\n{len(results)} images: " + ", ".join(
                f"{n} {v}" for v, n in counts.items() if n))
        for path in dict.fromkeys(p for r in results for p in r.files.values()):
            print(f"wrote {path}")
    ok = all(r.verdict == "matches" for r in results)
    return ExitCode.OK if ok else ExitCode.FAILED
