"""``rtfit compare SCENE.cfg``: cross-check the course integrator against Mitsuba's stock plugins.

Renders the scene four ways (course Schlick, course exact, stock ``path`` with
stock ``dielectric``, stock ``path`` with ``course_schlick_dielectric``), writes
the renders (EXR), false-colour difference and z-score images and the F(θ)
chart (PNG) and ``report.json`` into ``--out`` (all of them together, when the
comparison has finished: an interrupted one replaces nothing), and prints one
line per compared pair with its verdict and effect sizes. A verdict is "agree
within noise", "differs by less than X at N edge pixels" (a small difference at a
few pixels, mostly edges, which agree elsewhere), "differs by less than X % of the
image mean" (a mean shift below the material threshold) or "differs,
materially". Exit
status 0 when no pair expected to agree differs materially, 3 when one does, 1 for
bad input. A pair expected to differ whose difference is below the noise is
marked "unresolved" (more samples).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Any

from rtfit.commands import _args
from rtfit.errors import ExitCode, exit_statuses


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compare", help="compare the course integrator with Mitsuba's stock path tracer",
        description="Render a .cfg scene with the course integrator (Schlick and exact Fresnel) "
                    "and with Mitsuba's stock path tracer (stock dielectric and rtfit's Schlick "
                    "dielectric), and report where they agree and why they differ.",
        epilog=exit_statuses({ExitCode.OK: "no pair expected to agree differs materially",
                              ExitCode.FAILED: "one differs materially",
                              ExitCode.BAD_INPUT: "bad input",
                              ExitCode.INTERRUPTED: "interrupted"}) + ".",
    )
    p.add_argument("scene", metavar="SCENE.cfg", help="the scene file")
    _args.add_spp(p, default=256, low=2, high=1 << 20,
                  help="samples per pixel of every render (default 256)")
    p.add_argument("--batches", default=None, metavar="K", type=_args.integer(2, 1024),
                   help="independent seeds per render for the noise estimate (default 16)")
    _args.add_max_depth(p, "course depth limit", "Mitsuba gets D + 1; ")
    _args.add_size(p)
    p.add_argument("--out", default=None, metavar="DIR", type=_args.output_directory,
                   help="output directory, created if missing (default: SCENE_compare in the "
                        "current directory)")
    p.add_argument("--json", default=None, metavar="FILE", type=_args.output_file(None, "JSON"),
                   help="where to write the JSON report (default: DIR/report.json)")
    p.add_argument("--allow-no-glass", action="store_true",
                   help="compare a scene without glass (only the integrator pairs mean much)")
    p.add_argument("--no-experiments", action="store_true",
                   help="skip the small experiments that quantify each systematic difference")
    _args.add_ray_offset(p, help=(
        "where the course integrator starts secondary rays: rtfit's relative rule "
        "(default) or stock Mitsuba's, which removes that difference"))
    _args.add_quiet(p, "no progress bars")
    p.set_defaults(func=run)


class _Bars:
    """One progress bar per render stage, on standard error."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.bar: Any = None
        self.stage: str | None = None

    def __call__(self, stage: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        from rtfit.commands._progress import Bar

        if stage != self.stage:
            self.close()
            self.stage = stage
            self.bar = Bar(total=total, desc=stage, unit=" batches", file=sys.stderr)
        self.bar.n = done
        self.bar.refresh()
        if done >= total:
            self.close()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
            self.stage = None


def run(args: argparse.Namespace) -> int:
    from rtfit.cfg import load_cfg
    from rtfit.comparison import compare

    out = args.out if args.out is not None else _args.convert(
        "--out", _args.output_directory, f"{pathlib.Path(args.scene).stem}_compare")
    _args.distinct({"SCENE.cfg": args.scene}, {"--json": args.json})
    scene = load_cfg(args.scene)
    bars = _Bars(not args.quiet and sys.stderr.isatty())
    try:
        report = compare(scene, spp=args.spp, batches=args.batches, max_depth=args.max_depth,
                         size=args.size, out_dir=out, json_path=args.json,
                         allow_no_glass=args.allow_no_glass,
                         experiments=not args.no_experiments, ray_offset=args.ray_offset,
                         progress=bars)
    finally:
        bars.close()
    s = report.settings
    print(f"{report.scene}: {s['size'][0]}x{s['size'][1]}, {s['spp']} spp in {s['batches']} "
          f"batches, course depth {s['course_max_depth']} = Mitsuba max_depth "
          f"{s['mitsuba_max_depth']}, ray offset {s['ray_offset']}; edge pixels "
          f"{100 * s['edge_pixels']['fraction']:.3g} % of the image")
    for p in report.pairs:
        mark = {True: "ok", None: "info"}.get(
            p["as_expected"], "FAILED" if p["expected"] == "agree" else "unresolved")
        print(f"  [{mark}] {p['a']} vs {p['b']}: {p['verdict']} (expected {p['expected']})")
        print(f"      {_effects(p)}")
    print(f"wrote {out}/ and {report.files.get('report')}")
    return ExitCode.OK if report.ok else ExitCode.FAILED


def _effects(p: dict[str, Any]) -> str:
    """The effect sizes of one pair, on one line."""
    if p["kind"] == "stochastic":
        text = (f"mean diff {p['mean_diff']:+.3g} ({p['t_mean']:+.2f} SE, "
                f"{100 * p['relative_mean_diff']:+.2g} % of the mean), RMSE {p['rmse']:.3g}")
    else:
        text = (f"mean diff {p['mean_diff']:+.3g}, max |diff| {p['max_abs_diff']:.3g}, "
                f"RMSE {p['rmse']:.3g} (no noise)")
    d = p.get("differing_pixels")
    if d:
        text += (f"; {d['count']} differing pixels ({100 * d['fraction']:.2g} %), "
                 f"{100 * d['edge_share']:.0f} % on edges, largest |diff| {d['max_abs_diff']:.3g}, "
                 f"image-level effect {100 * d['relative_image_effect']:.2g} % of the mean")
    return text
