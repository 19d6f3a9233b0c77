"""``rtfit bench``: run the benchmarks and record their results under reference/bench/."""

from __future__ import annotations

import argparse
import pathlib


def register(sub: argparse._SubParsersAction) -> None:
    from rtfit.benchmarks import NAMES

    p = sub.add_parser("bench", help="run benchmarks; results go to reference/bench/")
    p.add_argument("names", nargs="*", metavar="NAME",
                   help=f"benchmarks to run (default: all of {', '.join(NAMES)})")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("reference/bench"),
                   help="directory for NAME.json and charts (default: reference/bench)")
    p.add_argument("--quick", action="store_true", help="small sizes, to check it runs")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rtfit import _mitsuba
    from rtfit.benchmarks import NAMES, load
    from rtfit.errors import RenderError

    unknown = [n for n in args.names if n not in NAMES]
    if unknown:
        raise RenderError(f"unknown benchmark {unknown[0]!r}; choose from {', '.join(NAMES)}")
    _mitsuba.mitsuba()
    for name in args.names or NAMES:
        print(f"== bench {name}", flush=True)
        load(name).run(args.out, quick=args.quick)
        print(f"   wrote {args.out / (name + '.json')}", flush=True)
    return 0
