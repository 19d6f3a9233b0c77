"""``rtfit compare SCENE.cfg``: cross-check the course integrator against Mitsuba's stock plugins.

Renders the scene four ways (course Schlick, course exact, stock ``path`` with
stock ``dielectric``, stock ``path`` with ``course_schlick_dielectric``), writes
the renders (EXR), false-colour difference and z-score images and the F(θ)
chart (PNG) and ``report.json`` into ``--out``, and prints one line per
compared pair with its verdict. Exit status 0 when every pair expected to
agree does, 3 when one does not, 1 for bad input. A pair expected to differ
whose difference is below the noise is marked "unresolved" (more samples).
"""

from __future__ import annotations

import argparse
import pathlib
import re
import sys
from typing import Any

from rtfit.errors import CompareError

MAX_SIZE = 16384


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compare", help="compare the course integrator with Mitsuba's stock path tracer",
        description="Render a .cfg scene with the course integrator (Schlick and exact Fresnel) "
                    "and with Mitsuba's stock path tracer (stock dielectric and rtfit's Schlick "
                    "dielectric), and report where they agree and why they differ.",
    )
    p.add_argument("scene", metavar="SCENE.cfg", help="the scene file")
    p.add_argument("--spp", default="256", metavar="N",
                   help="samples per pixel of every render (default 256)")
    p.add_argument("--batches", default=None, metavar="K",
                   help="independent seeds per render for the noise estimate (default 16)")
    p.add_argument("--max-depth", default=None, metavar="D",
                   help="course depth limit 0..63 (Mitsuba gets D + 1; default: the scene's)")
    p.add_argument("--size", default=None, metavar="WxH",
                   help="image size in pixels (default: the scene's image statement)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default: SCENE_compare beside the current directory)")
    p.add_argument("--json", default=None, metavar="FILE",
                   help="where to write the JSON report (default: DIR/report.json)")
    p.add_argument("--allow-no-glass", action="store_true",
                   help="compare a scene without glass (only the integrator pairs mean much)")
    p.add_argument("--no-experiments", action="store_true",
                   help="skip the small experiments that quantify each systematic difference")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def _integer(text: str | None, option: str, low: int, high: int) -> int | None:
    if text is None:
        return None
    if not re.fullmatch(r"\s*[+-]?\d+\s*", text):
        raise CompareError(f"{option} must be an integer {low}..{high}, not {text!r}")
    value = int(text)
    if not low <= value <= high:
        raise CompareError(f"{option} must be {low}..{high}, not {value}")
    return value


def _size(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m or not all(1 <= int(v) <= MAX_SIZE for v in m.groups()):
        raise CompareError(f"--size must be WxH with 1..{MAX_SIZE} pixels each, not {text!r}")
    return int(m.group(1)), int(m.group(2))


class _Bars:
    """One tqdm bar per render stage, on standard error."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.bar: Any = None
        self.stage: str | None = None

    def __call__(self, stage: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        from tqdm import tqdm

        if stage != self.stage:
            self.close()
            self.stage = stage
            self.bar = tqdm(total=total, desc=stage, unit="batch", file=sys.stderr,
                            leave=False, dynamic_ncols=True)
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
    from rtfit.compare import compare

    spp = _integer(args.spp, "--spp", 2, 1 << 20)
    batches = _integer(args.batches, "--batches", 2, 1024)
    depth = _integer(args.max_depth, "--max-depth", 0, 63)
    size = _size(args.size)
    scene = load_cfg(args.scene)
    out = pathlib.Path(args.out) if args.out else pathlib.Path(
        f"{pathlib.Path(args.scene).stem}_compare")
    if out.exists() and not out.is_dir():
        raise CompareError(f"--out {out} exists and is not a directory")
    bars = _Bars(not args.quiet and sys.stderr.isatty())
    try:
        report = compare(scene, spp=spp, batches=batches, max_depth=depth, size=size,
                         out_dir=out, json_path=args.json, allow_no_glass=args.allow_no_glass,
                         experiments=not args.no_experiments, progress=bars)
    finally:
        bars.close()
    s = report.settings
    print(f"{report.scene}: {s['size'][0]}x{s['size'][1]}, {s['spp']} spp in {s['batches']} "
          f"batches, course depth {s['course_max_depth']} = Mitsuba max_depth "
          f"{s['mitsuba_max_depth']}")
    for p in report.pairs:
        extra = (f", mean diff {p['mean_diff']:+.3g} ({p['t_mean']:+.2f} SE), |z|>3 "
                 f"{100 * p['fraction_abs_z_gt_3']:.2f} % (bound "
                 f"{100 * p['bound_fraction_abs_z_gt_3']:.2f} %)" if p["kind"] == "stochastic"
                 else f", mean diff {p['mean_diff']:+.3g}, max |diff| {p['max_abs_diff']:.3g}")
        mark = {True: "ok", None: "info"}.get(
            p["as_expected"], "FAILED" if p["expected"] == "agree" else "unresolved")
        print(f"  [{mark}] {p['a']} vs {p['b']}: {p['verdict']} (expected {p['expected']})"
              f"; RMSE {p['rmse']:.3g}{extra}")
    print(f"wrote {out}/ and {report.files.get('report')}")
    return 0 if report.ok else 3
