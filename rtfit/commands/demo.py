"""``rtfit demo``: render the course scenes and recover η from a photo-like target.

Each picture is written atomically as soon as it is made, and ``demo.json`` holds the
fit's numbers (the README's demo caption quotes the recorded
``reference/images/demo/demo.json``). Exit status :attr:`~rtfit.errors.ExitCode.OK` when
the fit converged to an identifiable answer, ``FAILED`` when it did not (the pictures are
still written).
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from rtfit.commands import _args
from rtfit.errors import ExitCode, exit_statuses


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="render reflect.cfg and refract.cfg, then fit η",
                       description="Render reflect.cfg and refract.cfg, make a photo-like "
                                   "target of refract.cfg and fit glass.eta to it.",
                       epilog=exit_statuses({
                           ExitCode.OK: "the fit converged",
                           ExitCode.FAILED: "it did not (the pictures are still written)",
                           ExitCode.BAD_INPUT: "an unwritable directory",
                           ExitCode.INTERRUPTED: "interrupted"}) + ".")
    p.add_argument("--out", type=_args.output_directory, default="out", metavar="DIR",
                   help="directory for the pictures, created if missing (default: out)")
    _args.add_quiet(p, "no progress lines: only the fit's result and where the pictures are")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np

    import rtfit
    from rtfit import _atomic
    from rtfit._paths import scene_file
    from rtfit.fitting import make_photo_target
    from rtfit.imageio import write_image
    from rtfit.rendering import Renderer
    from rtfit.scene import Image

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"scenes from {scene_file('refract').parent}")
    for name in ("reflect", "refract"):
        r = Renderer(scene_file(name))
        image = r.render()
        write_image(out / f"{name}.exr", image)
        write_image(out / f"{name}.png", image, transfer="srgb")
        s = r.stats
        if not args.quiet:
            print(f"rendered {name}.cfg: {r.width}x{r.height} in {s.seconds:.2f} s "
                  f"({s.rays_per_second / 1e6:.1f} Mrays/s) -> {out / name}.png, "
                  f"{out / name}.exr")

    # A photo-like target: η = 1.5, exposure 0.8, noise, 8-bit sRGB, at 320×240.
    scene = dataclasses.replace(rtfit.load_cfg(scene_file("refract")), image=Image(320, 240))
    truth = Renderer(scene, spp=16).render(seed=7)
    target = make_photo_target(truth, exposure=0.8, noise=0.01, seed=1)
    write_image(out / "target.png", target, transfer="srgb")
    if not args.quiet:
        print(f"target: refract.cfg at glass.eta = 1.5, exposure 0.8, noise 0.01, 8-bit sRGB "
              f"-> {out / 'target.png'}")
    result = rtfit.fit(scene, out / "target.png", params=["glass.eta"],
                       init={"glass.eta": 1.3}, exposure="free", throw=False)
    eta, se = result.estimates["glass.eta"], result.stderr["glass.eta"]
    print(f"fit from glass.eta = 1.3: {eta:.5f} ± {se:.2g} (exposure {result.exposure:.3f}); "
          f"{result.steps} steps, {result.renders} renders, {result.seconds:.1f} s")
    write_image(out / "fit.png", np.clip(result.render * result.exposure, 0, None),
                transfer="srgb")
    _atomic.write_json(out / "demo.json", {
        "glass.eta": eta, "stderr": se, "exposure": result.exposure, "truth": 1.5,
        "start": 1.3, "steps": result.steps, "renders": result.renders,
        "seconds": result.seconds, "ok": bool(result.ok)}, sort_keys=True)
    print(f"pictures are in {out.resolve()}")
    if not result.ok:
        print(f"rtfit demo: the fit failed: {result.ending}", file=sys.stderr)
        return ExitCode.FAILED
    return ExitCode.OK
