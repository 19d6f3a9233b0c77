"""``rtfit bench``: run the benchmarks and record their results under reference/bench/.

Each benchmark's JSON and chart appear together when it finishes
(``rtfit._atomic.outputs``); an interrupted or failed benchmark replaces nothing.
After the runs, ``RESULTS.md`` is regenerated from every ``NAME.json`` in the output
directory (``--report`` only regenerates it).
"""

from __future__ import annotations

import argparse
import pathlib
import time

from rtfit.commands import _args


def register(sub: argparse._SubParsersAction) -> None:
    from rtfit.benchmarks import NAMES

    p = sub.add_parser("bench", help="run benchmarks; results go to reference/bench/",
                       description="Run benchmarks, record NAME.json and NAME.png, and "
                                   "regenerate RESULTS.md from all the JSON there.")
    p.add_argument("names", nargs="*", metavar="NAME", type=_args.one_of(NAMES),
                   help=f"benchmarks to run (default: all of {', '.join(NAMES)})")
    p.add_argument("--out", type=_args.output_directory, default="reference/bench",
                   metavar="DIR",
                   help="directory for NAME.json, charts and RESULTS.md, created if missing "
                        "(default: reference/bench)")
    p.add_argument("--quick", action="store_true", help="small sizes, to check it runs")
    p.add_argument("--report", action="store_true",
                   help="run nothing: regenerate DIR/RESULTS.md from the NAME.json there")
    _args.add_quiet(p, "no progress lines: only the files written")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import contextlib
    import io

    from rtfit import _atomic
    from rtfit.benchmarks import NAMES, load, report
    from rtfit.errors import ExitCode, UsageError

    out = pathlib.Path(args.out)
    if args.report and (args.names or args.quick):
        raise UsageError("--report runs nothing: give it no benchmark names and no --quick")
    if not args.report:
        from rtfit import _mitsuba
        from rtfit.errors import require_matplotlib

        require_matplotlib()  # the charts: say so before the first benchmark runs

        _mitsuba.mitsuba()
        for name in args.names or NAMES:
            if not args.quiet:
                print(f"== bench {name}", flush=True)
            t0 = time.perf_counter()
            quiet = contextlib.redirect_stdout(io.StringIO()) if args.quiet else \
                contextlib.nullcontext()
            with _atomic.outputs(), quiet:
                load(name).run(out, quick=args.quick)
            print(f"   wrote {out / (name + '.json')} ({time.perf_counter() - t0:.0f} s)",
                  flush=True)
    path = report(out)
    if path is None:
        print(f"no NAME.json in {out}: no RESULTS.md written", flush=True)
        return ExitCode.BAD_INPUT if args.report else ExitCode.OK
    print(f"   wrote {path}", flush=True)
    return ExitCode.OK
