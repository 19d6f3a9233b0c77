"""``rtfit fit SCENE.cfg --target IMAGE --param NAME …``: fit a scene to an image.

Prints one line per solver step on standard error (``step N  cost …  name=value
…``; a rejected step, which leaves cost and values as they were, prints none) and, on standard
output, a final table ``name  estimate  ± stderr`` with the error bar's parts, the notable
correlations, the status and the noise diagnosis. Every output destination is
checked before the fit (extension, directory, not the scene, target or mask);
outputs are written together and atomically after it, also when the fit fails,
and before the table is printed (a closed standard output loses none of them),
so an interrupted fit leaves earlier files as they were.

Exit status (:class:`rtfit.errors.ExitCode`): OK when the fit converged and the
image constrains every parameter; FAILED when it did not converge (stalled, ran
out of steps, met non-finite values), a parameter or pair of parameters is not
constrained, an estimate ended at a bound, the scene does not explain the target or
two values of η explain it equally well (the outputs are still written); BAD_INPUT;
INTERRUPTED.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import warnings
from typing import Any

from rtfit.commands import _args, _messages
from rtfit.errors import ExitCode, UsageError, exit_statuses

_NUMBER = r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"


def register(sub: argparse._SubParsersAction) -> None:
    from rtfit.fitting._options import FitOptions
    from rtfit.imageio import WRITE_EXTENSIONS

    p = sub.add_parser(
        "fit", help="fit η, kr, geometry or the camera of a scene to a target image",
        description="Fit scene parameters (names as in scenes/README.md §4.2: glass.eta, "
                    "mirror.kr:grey, sphere0.center, sphere0.radius, camera.fovy, "
                    "light0.intensity, background, …) so that the course render of SCENE "
                    "matches the target image. A rough scene is a start: fit pose and size "
                    "first, then η, or all together.",
        epilog=exit_statuses({
            ExitCode.OK: "converged and every parameter constrained",
            ExitCode.FAILED: "not converged, not constrained or ambiguous (outputs still "
                             "written)",
            ExitCode.BAD_INPUT: "bad input", ExitCode.INTERRUPTED: "interrupted"}) + ".")
    p.add_argument("scene", metavar="SCENE.cfg", help="the scene file (its values are the start)")
    p.add_argument("--target", required=True, metavar="IMAGE",
                   help="the image to match (any format OpenImageIO reads)")
    p.add_argument("--param", action="append", required=True, metavar="NAME",
                   help="a parameter to fit; repeat for several. vec3 values take :x :y :z, "
                        "rgb values :r :g :b or :grey (one value for the three channels); "
                        "without a selector every component is fitted")
    p.add_argument("--init", action="append", default=[], metavar="NAME=VALUE",
                   type=_init_item, help="starting value (VALUE or X,Y,Z); default: the scene's")
    p.add_argument("--bound", action="append", default=[], metavar="NAME=LO:HI",
                   type=_bound_item,
                   help="bounds replacing the defaults (eta > 1, kr in [0,1], colours >= 0, "
                        "radius > 0, fovy in (0,180)); leave LO or HI empty for an open side")
    options = _args.add_fields(p, FitOptions)  # the model's options: FitOptions' fields
    p.set_defaults(fit_options=options)
    p.add_argument("--mask", default=None, metavar="IMAGE",
                   help="fit only pixels where this image is >= 0.5")
    p.add_argument("--json", default=None, metavar="FILE", type=_args.output_file((".json",),
                                                                                 "JSON file"),
                   help="write the result as JSON (timing split included)")
    p.add_argument("--save-render", default=None, metavar="IMAGE",
                   type=_args.output_file(WRITE_EXTENSIONS, "image"),
                   help="write the final render times the fitted exposure")
    p.add_argument("--save-residual", default=None, metavar="IMAGE",
                   type=_args.output_file(WRITE_EXTENSIONS, "image"),
                   help="write the residual exposure·render − target (signed in float "
                        "formats; 8-bit formats show 0.5 + residual)")
    p.add_argument("--save-scene", default=None, metavar="FILE",
                   type=_args.output_file((".cfg",), "scene file"),
                   help="write the scene with the fitted values (a start for the next fit)")
    _args.add_quiet(p, "no per-step progress")
    p.set_defaults(func=run)


def _init_item(text: str) -> tuple[str, float | tuple[float, ...]]:
    """``NAME=VALUE`` or ``NAME=X,Y,Z``."""
    name, sep, value = text.partition("=")
    parts = [v.strip() for v in value.split(",")]
    if not sep or not name.strip() or not all(re.fullmatch(_NUMBER, v) for v in parts) \
            or len(parts) not in (1, 3):
        raise argparse.ArgumentTypeError(f"must be NAME=VALUE or NAME=X,Y,Z, not {text!r}")
    values = tuple(float(v) for v in parts)
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"values must be finite, not {text!r}")
    return name.strip(), values[0] if len(values) == 1 else values


def _bound_item(text: str) -> tuple[str, tuple[float | None, float | None]]:
    """``NAME=LO:HI`` with either side possibly empty."""
    m = re.fullmatch(rf"\s*([^=\s]+)\s*=\s*({_NUMBER})?\s*:\s*({_NUMBER})?\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"must be NAME=LO:HI (LO or HI may be empty), "
                                         f"not {text!r}")
    lo = float(m.group(2)) if m.group(2) else None
    hi = float(m.group(3)) if m.group(3) else None
    return m.group(1), (lo, hi)


def _mapping(items: list[tuple[str, Any]], option: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, value in items:
        if name in out:
            raise UsageError(f"argument {option}: {name} given twice")
        out[name] = value
    return out


class _Progress:
    """One line per solver step on standard error; a step whose cost and values are those of
    the line before (a rejected step leaves them as they were) prints nothing."""

    def __init__(self) -> None:
        self.last: str | None = None

    def __call__(self, step: Any) -> None:
        values = "  ".join(f"{k}={v:.6f}" for k, v in step.values.items())
        extra = f"  exposure={step.exposure:.5f}" if step.exposure is not None else ""
        state = f"cost {step.cost:.6e}  {values}{extra}  [{step.stage}]"
        if state != self.last:
            print(f"step {step.step:3d}  {state}", file=sys.stderr, flush=True)
            self.last = state


def _residual_image(result: Any, path: str) -> Any:
    import numpy as np

    from rtfit.imageio import EIGHT_BIT_EXTENSIONS

    residual = np.nan_to_num(np.asarray(result.residual, dtype=np.float32))
    if path.lower().endswith(EIGHT_BIT_EXTENSIONS):
        return np.clip(0.5 + residual, 0.0, 1.0)  # 8-bit cannot hold signs: 0.5 is zero
    return residual


def run(args: argparse.Namespace) -> int:
    init = _mapping(args.init, "--init")
    bounds = _mapping(args.bound, "--bound")
    _args.distinct({"SCENE.cfg": args.scene, "--target": args.target, "--mask": args.mask},
                   {"--json": args.json, "--save-render": args.save_render,
                    "--save-residual": args.save_residual, "--save-scene": args.save_scene})

    from rtfit import _mitsuba, _runtime
    from rtfit.cfg import load_cfg

    scene = load_cfg(args.scene)
    _runtime.preload()  # JAX loads while Mitsuba does, the target is read and renders run
    _mitsuba.mitsuba()

    from rtfit.fitting import FitOptions, fit
    from rtfit.fitting._result import NO_ANSWER

    settings = {name: getattr(args, name) for name in args.fit_options}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = fit(scene, args.target, args.param, init=init or None, bounds=bounds or None,
                     mask=args.mask, options=FitOptions(**settings),
                     progress=None if args.quiet else _Progress(), throw=False)
    for w in caught:
        print(f"rtfit fit: warning: {_messages.warning_text(w.category, w.message)}",
              file=sys.stderr)
    _write(args, result)  # before printing: a closed standard output must not lose them
    print(_messages.option_words(result.summary()), flush=True)
    if not result.converged:
        what = "has no answer to use" if result.status in NO_ANSWER else "did not converge"
        print(f"rtfit fit: the fit {what}: {_messages.cli_text(result.ending)}",
              file=sys.stderr)
        return ExitCode.FAILED
    if not result.identifiable:
        problems = list(result.unconstrained) + [f"{a} and {b} together"
                                                 for a, b, _ in result.degenerate]
        print(f"rtfit fit: the image does not constrain {', '.join(problems)}",
              file=sys.stderr)
        return ExitCode.FAILED
    return ExitCode.OK


def _write(args: argparse.Namespace, result: Any) -> None:
    """Every requested output, replacing its target all together or not at all."""
    import numpy as np

    from rtfit import _atomic
    from rtfit.cfg import dump_cfg
    from rtfit.imageio import write_image

    data = result.to_json()
    data["scene"] = args.scene
    data["target"] = args.target
    with _atomic.outputs():
        if args.json is not None:
            _atomic.write_json(args.json, data)
        if args.save_render is not None:
            write_image(args.save_render, np.nan_to_num(result.render * result.exposure))
        if args.save_residual is not None:
            write_image(args.save_residual, _residual_image(result, args.save_residual))
        if args.save_scene is not None and result.scene is not None:
            _atomic.write_text(args.save_scene, dump_cfg(result.scene))
