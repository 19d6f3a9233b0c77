"""``rtfit render SCENE.cfg -o OUT``: render a .cfg scene with the course integrator.

Every option is checked before anything is rendered (``rtfit.commands._args``),
the output's directory included; a bad one is reported in one line (exit status
1). A malformed scene prints ``FILE:LINE:COLUMN: message`` and exits 1. The
output is written atomically after the render, so a failed or interrupted
render leaves an existing file as it was. On a terminal a progress bar shows
the renderer's pieces as they finish. On success one line is printed: output
path, size, samples per pixel, time and ray throughput (``--quiet``: neither).
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from rtfit.commands import _args
from rtfit.errors import ExitCode, UsageError

PROGRESS_DELAY_S = 0.5  # renders shorter than this show no progress bar


def register(sub: argparse._SubParsersAction) -> None:
    from rtfit.imageio import EIGHT_BIT_EXTENSIONS, WRITE_EXTENSIONS

    p = sub.add_parser(
        "render", help="render a .cfg scene to an image",
        description="Render a .cfg scene with the course integrator and write the image "
                    f"({', '.join(WRITE_EXTENSIONS)}; {', '.join(EIGHT_BIT_EXTENSIONS)} are "
                    "8-bit, the others linear float).",
    )
    p.add_argument("scene", metavar="SCENE.cfg", help="the scene file")
    p.add_argument("-o", "--output", metavar="OUT", required=True,
                   type=_args.output_file(WRITE_EXTENSIONS, "image"),
                   help="the output image (its directory must exist)")
    _args.add_spp(p, default=1, help="samples per pixel, >= 1 (default 1: one ray through "
                                     "each pixel centre)")
    _args.add_fresnel(p)
    _args.add_branching(p)
    _args.add_ray_offset(p)
    _args.add_precision(p)
    p.add_argument("--prefilter", action="store_true",
                   help="read checkers box-filtered over each sample's cell and share "
                        "spheres' rims with twin rays (less noise; single precision)")
    _args.add_max_depth(p)
    _args.add_size(p)
    _args.add_seed(p)
    _args.add_variant(p)
    _args.add_write_transfer(p)
    _args.add_quiet(p, "no progress bar and no summary line")
    p.set_defaults(func=run)


def _check(args: argparse.Namespace) -> None:
    """What argparse cannot check alone: options that depend on each other."""
    from rtfit.imageio import EIGHT_BIT_EXTENSIONS

    ext = os.path.splitext(args.output)[1].lower()
    if args.transfer is not None and ext not in EIGHT_BIT_EXTENSIONS:
        raise UsageError(f"--transfer applies only to 8-bit outputs "
                               f"({', '.join(EIGHT_BIT_EXTENSIONS)}); {ext} is linear float")
    _args.distinct({"SCENE.cfg": args.scene}, {"-o": args.output})


def _rays_per_second(rays: float, seconds: float) -> str:
    """Throughput of all rays traced (camera, reflected, refracted and shadow rays)."""
    if seconds <= 0 or rays <= 0:
        return "- Mrays/s"
    return f"{rays / seconds / 1e6:.3g} Mrays/s"


def _is_terminal(stream: Any) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # replaced or closed streams
        return False


def run(args: argparse.Namespace) -> int:
    _check(args)
    from rtfit.cfg import load_cfg

    scene = load_cfg(args.scene)

    from rtfit.imageio import write_image
    from rtfit.rendering import Renderer

    renderer = Renderer(scene, spp=args.spp, fresnel=args.fresnel, branching=args.branching,
                        max_depth=args.max_depth, size=args.size, variant=args.variant,
                        ray_offset=args.ray_offset, precision=args.precision,
                        prefilter=args.prefilter)
    if args.quiet or not _is_terminal(sys.stderr):  # no bar
        image = renderer.render(seed=args.seed)
    else:
        from rtfit.commands._progress import Bar

        # Only once the render has taken PROGRESS_DELAY_S; it moves when the renderer
        # reports a finished piece (samples done of all samples).
        with Bar(total=1, desc="render", unit=" samples", unit_scale=True, file=sys.stderr,
                 delay=PROGRESS_DELAY_S) as bar:

            def progress(done: int, total: int) -> None:
                if bar.total != total:
                    bar.total = total
                bar.update(done - bar.n)

            image = renderer.render(seed=args.seed, progress=progress)
    write_image(args.output, image, transfer=args.transfer)

    if args.quiet:
        return ExitCode.OK
    height, width = image.shape[:2]
    stats: Any = renderer.stats
    print(f"{args.output}: {width}x{height}, {args.spp} spp, {stats.seconds:.2f} s, "
          f"{_rays_per_second(stats.total_rays, stats.seconds)}")
    return ExitCode.OK
