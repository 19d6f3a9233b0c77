"""``rtfit render SCENE.cfg -o OUT``: render a .cfg scene with the course integrator.

Every option is checked before anything is rendered, and a bad one is reported
in one line (exit status 1). A malformed scene prints ``FILE:LINE:COLUMN:
message`` on standard error and exits 1. The output is written atomically
after the render, so a failed or interrupted render leaves an existing file as
it was. On success one line is printed: output path, size, samples per pixel,
time and ray throughput.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import threading
from typing import Any

from rtfit.errors import ImageError, RenderError

FRESNEL_MODES = ("schlick", "exact")
BRANCHING_MODES = ("deterministic", "stochastic")
TRANSFERS = ("linear", "srgb")
MAX_SIZE = 16384
MAX_DEPTH = 64
MAX_SEED = 2**32 - 1
PROGRESS_DELAY_S = 0.5  # renders shorter than this show no progress bar


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "render", help="render a .cfg scene to an image",
        description="Render a .cfg scene with the course integrator and write the image "
                    "(.exr/.pfm/.hdr/.tif: linear float; .png/.jpg: 8-bit).",
    )
    p.add_argument("scene", metavar="SCENE.cfg", help="the scene file")
    p.add_argument("-o", "--output", metavar="OUT",
                   help="output image, required (.png, .jpg, .exr, .pfm, .hdr, .tif)")
    p.add_argument("--spp", default="1", metavar="N",
                   help="samples per pixel, >= 1 (default 1: one ray through each pixel centre)")
    p.add_argument("--fresnel", default="schlick", metavar="|".join(FRESNEL_MODES),
                   help="Fresnel term of dielectrics (default schlick)")
    p.add_argument("--branching", default="deterministic", metavar="|".join(BRANCHING_MODES),
                   help="trace both dielectric branches, or one chosen by F (default "
                        "deterministic)")
    p.add_argument("--max-depth", default=None, metavar="D",
                   help=f"recursion depth limit 0..{MAX_DEPTH} (default: the scene's max_depth)")
    p.add_argument("--size", default=None, metavar="WxH",
                   help="image size in pixels (default: the scene's image statement)")
    p.add_argument("--seed", default="0", metavar="S", help="random seed (default 0)")
    p.add_argument("--variant", default=None, metavar="V",
                   help="Mitsuba variant (default llvm_ad_rgb)")
    p.add_argument("--transfer", default=None, metavar="|".join(TRANSFERS),
                   help="transfer of 8-bit outputs (default linear, the course convention)")
    p.set_defaults(func=run)


def _integer(text: str, option: str, low: int, high: int) -> int:
    if not re.fullmatch(r"[+-]?\d+", text.strip()):
        raise RenderError(f"{option} must be an integer {low}..{high}, not {text!r}")
    value = int(text)
    if not low <= value <= high:
        raise RenderError(f"{option} must be {low}..{high}, not {value}")
    return value


def _choice(text: str, option: str, choices: tuple[str, ...]) -> str:
    if text not in choices:
        raise RenderError(f"{option} must be one of {', '.join(choices)}, not {text!r}")
    return text


def parse_size(text: str) -> tuple[int, int]:
    """Parse ``WxH`` (positive integers up to 16384) into ``(width, height)``.

    Raises:
        RenderError: the text is not of that form.
    """
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not match:
        raise RenderError(f"--size must be WxH (e.g. 320x240), not {text!r}")
    width, height = int(match.group(1)), int(match.group(2))
    for value in (width, height):
        if not 1 <= value <= MAX_SIZE:
            raise RenderError(f"--size {text}: width and height must be 1..{MAX_SIZE}")
    return width, height


def _options(args: argparse.Namespace) -> dict[str, Any]:
    """Validate every option (no rendering, no Mitsuba); the renderer's keyword arguments."""
    from rtfit.imageio import EIGHT_BIT_EXTENSIONS, WRITE_EXTENSIONS

    if not args.output:
        raise RenderError("missing -o OUT (the output image)")
    out = args.output
    ext = os.path.splitext(out)[1].lower()
    if ext not in WRITE_EXTENSIONS:
        raise RenderError(f"-o {out}: unknown image extension {ext or '(none)'!r}; "
                          f"supported: {', '.join(WRITE_EXTENSIONS)}")
    if args.transfer is not None:
        _choice(args.transfer, "--transfer", TRANSFERS)
        if ext not in EIGHT_BIT_EXTENSIONS:
            raise RenderError(f"--transfer applies only to 8-bit outputs "
                              f"({', '.join(EIGHT_BIT_EXTENSIONS)}); {ext} is linear float")
    directory = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(directory):
        raise ImageError(f"-o {out}: directory {directory} does not exist")
    if os.path.isdir(out):
        raise ImageError(f"-o {out}: is a directory")
    return {
        "spp": _integer(args.spp, "--spp", 1, 2**31 - 1),
        "fresnel": _choice(args.fresnel, "--fresnel", FRESNEL_MODES),
        "branching": _choice(args.branching, "--branching", BRANCHING_MODES),
        "max_depth": (None if args.max_depth is None
                      else _integer(args.max_depth, "--max-depth", 0, MAX_DEPTH)),
        "size": None if args.size is None else parse_size(args.size),
        "variant": args.variant,
    }


def _rays_per_second(rays: float, seconds: float) -> str:
    """Throughput of all rays traced (camera, reflected, refracted and shadow rays)."""
    if seconds <= 0 or rays <= 0:
        return "- Mrays/s"
    return f"{rays / seconds / 1e6:.3g} Mrays/s"


def _tick(bar: Any, stop: threading.Event) -> None:
    while not stop.wait(0.25):
        bar.update(0)


def run(args: argparse.Namespace) -> int:
    from rtfit.cfg import load_cfg
    from rtfit.errors import CfgError

    options = _options(args)
    seed = _integer(args.seed, "--seed", 0, MAX_SEED)
    try:
        scene = load_cfg(args.scene)
    except CfgError as exc:
        print(exc, file=sys.stderr)  # FILE:LINE:COLUMN: message, as compilers print it
        return 1

    from tqdm import tqdm

    from rtfit.imageio import write_image
    from rtfit.rendering import Renderer

    renderer = Renderer(scene, **options)
    # The bar appears only on a terminal and only once the render has taken
    # PROGRESS_DELAY_S; a ticker thread keeps its elapsed time current while one
    # long kernel runs between two progress reports.
    with tqdm(total=1, desc="render", file=sys.stderr, leave=False,
              delay=PROGRESS_DELAY_S, miniters=0, mininterval=0.2, disable=None,
              bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} "
                         "passes [{elapsed}]") as bar:

        def progress(done: int, total: int) -> None:
            if bar.total != total:
                bar.total = total
            bar.update(done - bar.n)

        stop = threading.Event()
        ticker = threading.Thread(target=_tick, args=(bar, stop), daemon=True)
        if not bar.disable:
            ticker.start()
        try:
            image = renderer.render(seed=seed, progress=progress)
        finally:
            stop.set()
            if ticker.is_alive():
                ticker.join()
    write_image(args.output, image, transfer=args.transfer)

    height, width = image.shape[:2]
    stats = renderer.stats
    print(f"{args.output}: {width}x{height}, {options['spp']} spp, {stats.seconds:.2f} s, "
          f"{_rays_per_second(stats.total_rays, stats.seconds)}")
    return 0
