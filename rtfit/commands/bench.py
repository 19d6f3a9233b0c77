"""``rtfit bench``: run the benchmarks and record their results under reference/bench/.

Each benchmark's JSON and charts appear together when it finishes
(``rtfit._atomic.outputs``); an interrupted or failed benchmark replaces nothing.
"""

from __future__ import annotations

import argparse
import pathlib

from rtfit.commands import _args


def register(sub: argparse._SubParsersAction) -> None:
    from rtfit.benchmarks import NAMES

    p = sub.add_parser("bench", help="run benchmarks; results go to reference/bench/",
                       description="Run benchmarks and record NAME.json and charts.")
    p.add_argument("names", nargs="*", metavar="NAME", type=_args.one_of(NAMES),
                   help=f"benchmarks to run (default: all of {', '.join(NAMES)})")
    p.add_argument("--out", type=_args.output_directory, default="reference/bench",
                   metavar="DIR",
                   help="directory for NAME.json and charts, created if missing "
                        "(default: reference/bench)")
    p.add_argument("--quick", action="store_true", help="small sizes, to check it runs")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rtfit import _atomic, _mitsuba
    from rtfit.benchmarks import NAMES, load

    out = pathlib.Path(args.out)
    _mitsuba.mitsuba()
    for name in args.names or NAMES:
        print(f"== bench {name}", flush=True)
        with _atomic.outputs():
            load(name).run(out, quick=args.quick)
        print(f"   wrote {out / (name + '.json')}", flush=True)
    return 0
