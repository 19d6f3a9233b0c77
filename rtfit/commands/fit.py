"""``rtfit fit SCENE.cfg --target IMAGE --param NAME …``: recover coefficients from an image.

Prints one line per solver step (cost and parameter values) and a final table
``name  estimate  ± stderr``. ``--json FILE`` writes the result (atomically), also
when the fit fails. Exit status: 0 when the fit converged and every parameter is
constrained by the image; 3 when it did not converge or a parameter is
unconstrained (the JSON is still written); 1 for bad input.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import warnings
from typing import Any

from rtfit import _atomic
from rtfit.errors import ParameterError

METHODS = ("lm", "gauss-newton", "dogleg", "bfgs", "adam")
JACOBIANS = ("fd", "ad")
FRESNELS = ("schlick", "exact")
TRANSFERS = ("auto", "srgb", "linear")
EXPOSURES = ("fixed", "free")
LOSSES = ("l2", "huber", "cauchy")
EXIT_NOT_CONVERGED = 3
_NUMBER = r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fit", help="fit η, kr or other coefficients of a scene to a target image",
        description="Fit material coefficients (MATERIAL.ATTRIBUTE, e.g. glass.eta, "
                    "mirror.kr, mirror.kr:grey) so that the course render of SCENE matches "
                    "the target image. Exit status 0 only when the fit converged.")
    p.add_argument("scene", metavar="SCENE.cfg", help="the scene file (its values are the start)")
    p.add_argument("--target", required=True, metavar="IMAGE",
                   help="the image to match (any format OpenImageIO reads)")
    p.add_argument("--param", action="append", required=True, metavar="NAME",
                   help="a parameter to fit; repeat for several (RGB attributes: NAME for "
                        "three channels, NAME:grey for one value, NAME:r for one channel)")
    p.add_argument("--init", action="append", default=[], metavar="NAME=VALUE",
                   help="starting value (VALUE or R,G,B); default: the scene's")
    p.add_argument("--bound", action="append", default=[], metavar="NAME=LO:HI",
                   help="bounds replacing the defaults (eta > 1, kr in [0,1], colours >= 0); "
                        "leave LO or HI empty for an open side")
    p.add_argument("--method", default="lm", metavar="|".join(METHODS),
                   help="solver (default lm: Levenberg-Marquardt)")
    p.add_argument("--jacobian", default="fd", metavar="|".join(JACOBIANS),
                   help="finite differences (default; they see moving edges) or Dr.Jit AD")
    p.add_argument("--fresnel", default="schlick", metavar="|".join(FRESNELS),
                   help="Fresnel term of dielectrics (default schlick)")
    p.add_argument("--spp", default=None, metavar="N",
                   help="samples per pixel of the model (default 1, or 16 for 8-bit targets "
                        "and --exposure free)")
    p.add_argument("--mask", default=None, metavar="IMAGE",
                   help="fit only pixels where this image is >= 0.5")
    p.add_argument("--transfer", default="auto", metavar="|".join(TRANSFERS),
                   help="decoding of the target (default auto: its metadata; 8-bit without "
                        "metadata is sRGB)")
    p.add_argument("--exposure", default="fixed", metavar="|".join(EXPOSURES),
                   help="fit an unknown gain on the render (free) or not (default fixed)")
    p.add_argument("--loss", default="l2", metavar="|".join(LOSSES),
                   help="per-pixel loss (default l2; huber/cauchy are robust to outliers)")
    p.add_argument("--max-steps", default="64", metavar="N", help="solver step budget")
    p.add_argument("--no-scan", action="store_true",
                   help="start the solver at the initial values (no coarse scan over eta)")
    p.add_argument("--json", default=None, metavar="FILE", help="write the result as JSON")
    p.add_argument("--save-render", default=None, metavar="FILE",
                   help="write the final render (times the fitted exposure)")
    p.add_argument("--quiet", action="store_true", help="no per-step progress")
    p.set_defaults(func=run)


def _choice(text: str, option: str, choices: tuple[str, ...]) -> str:
    if text.lower() not in choices:
        raise ParameterError(f"{option} must be one of {', '.join(choices)}, not {text!r}")
    return text.lower()


def _positive_int(text: str | None, option: str) -> int | None:
    if text is None:
        return None
    if not re.fullmatch(r"\s*\d+\s*", text) or int(text) < 1:
        raise ParameterError(f"{option} must be a positive integer, not {text!r}")
    return int(text)


def parse_init(items: list[str]) -> dict[str, float | tuple[float, ...]]:
    """``NAME=VALUE`` or ``NAME=R,G,B`` items into an init mapping.

    Raises:
        ParameterError: an item of another form.
    """
    out: dict[str, float | tuple[float, ...]] = {}
    for item in items:
        name, sep, value = item.partition("=")
        parts = [v.strip() for v in value.split(",")]
        if not sep or not name.strip() or not all(re.fullmatch(_NUMBER, v) for v in parts) \
                or len(parts) not in (1, 3):
            raise ParameterError(f"--init must be NAME=VALUE or NAME=R,G,B, not {item!r}")
        values = tuple(float(v) for v in parts)
        out[name.strip()] = values[0] if len(values) == 1 else values
    return out


def parse_bounds(items: list[str]) -> dict[str, tuple[float | None, float | None]]:
    """``NAME=LO:HI`` items (either side may be empty) into a bounds mapping.

    Raises:
        ParameterError: an item of another form.
    """
    out: dict[str, tuple[float | None, float | None]] = {}
    for item in items:
        m = re.fullmatch(rf"\s*([^=\s]+)\s*=\s*({_NUMBER})?\s*:\s*({_NUMBER})?\s*", item)
        if not m:
            raise ParameterError(f"--bound must be NAME=LO:HI (LO or HI may be empty), "
                                 f"not {item!r}")
        lo = float(m.group(2)) if m.group(2) else None
        hi = float(m.group(3)) if m.group(3) else None
        out[m.group(1)] = (lo, hi)
    return out


def write_json_atomic(path: str, data: dict[str, Any]) -> None:
    """Write JSON to ``path`` through a temporary file in the same directory."""
    from rtfit.errors import ImageError

    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise ImageError(f"{path}: the directory {directory} does not exist")
    _atomic.write_json(path, data)


def _progress(step: Any) -> None:
    values = "  ".join(f"{k}={v:.6f}" for k, v in step.values.items())
    extra = f"  exposure={step.exposure:.5f}" if step.exposure is not None else ""
    print(f"step {step.step:3d}  cost {step.cost:.6e}  {values}{extra}", flush=True)


def run(args: argparse.Namespace) -> int:
    method = _choice(args.method, "--method", METHODS)
    jacobian = _choice(args.jacobian, "--jacobian", JACOBIANS)
    fresnel = _choice(args.fresnel, "--fresnel", FRESNELS)
    transfer = _choice(args.transfer, "--transfer", TRANSFERS)
    exposure = _choice(args.exposure, "--exposure", EXPOSURES)
    loss = _choice(args.loss, "--loss", LOSSES)
    spp = _positive_int(args.spp, "--spp")
    max_steps = _positive_int(args.max_steps, "--max-steps")
    init = parse_init(args.init)
    bounds = parse_bounds(args.bound)
    if args.save_render is not None:
        from rtfit.imageio import WRITE_EXTENSIONS

        ext = os.path.splitext(args.save_render)[1].lower()
        if ext not in WRITE_EXTENSIONS:
            raise ParameterError(f"--save-render: unknown image extension {ext!r}; use one of "
                                 f"{', '.join(WRITE_EXTENSIONS)}")

    from rtfit.cfg import load_cfg
    from rtfit.fit import fit

    scene = load_cfg(args.scene)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = fit(scene, args.target, args.param, init=init or None, solver=method,
                     jacobian=jacobian, fresnel=fresnel, spp=spp, mask=args.mask,
                     transfer=transfer, exposure=exposure, loss=loss, bounds=bounds or None,
                     scan=False if args.no_scan else "auto", max_steps=max_steps,
                     progress=None if args.quiet else _progress, throw=False)
    for w in caught:
        print(f"rtfit fit: warning: {w.message}", file=sys.stderr)

    print(result.summary())
    data = result.to_json()
    data["scene"] = args.scene
    data["target"] = args.target
    if args.json is not None:
        write_json_atomic(args.json, data)
    if args.save_render is not None:
        import numpy as np

        from rtfit.imageio import write_image

        write_image(args.save_render, np.nan_to_num(result.render * result.exposure))
    if not result.converged:
        print(f"rtfit fit: the fit did not converge: {result.message}", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    if result.unconstrained:
        print(f"rtfit fit: the image does not constrain {', '.join(result.unconstrained)}",
              file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return 0
