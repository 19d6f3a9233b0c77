"""``rtfit bench``: run the benchmarks and record their results under reference/bench/.

Results go to ``--out DIR``, by default ``reference/bench`` of the source checkout
rtfit runs from (elsewhere ``--out`` is required), whatever the current directory.
Each benchmark's JSON and chart appear together when it finishes
(``rtfit._atomic.outputs``); an interrupted or failed benchmark replaces nothing.
After the runs, ``RESULTS.md`` is regenerated from every ``NAME.json`` in the output
directory (``--report`` only regenerates it).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

from rtfit.commands import _args


def register(sub: argparse._SubParsersAction) -> None:
    from rtfit.benchmarks import NAMES

    p = sub.add_parser("bench", help="run benchmarks; results go to reference/bench/",
                       description="Run benchmarks, record NAME.json and NAME.png, and "
                                   "regenerate RESULTS.md from all the JSON there.")
    p.add_argument("names", nargs="*", metavar="NAME", type=_args.one_of(NAMES),
                   help=f"benchmarks to run (default: all of {', '.join(NAMES)})")
    p.add_argument("--out", type=_args.output_directory, default=None, metavar="DIR",
                   help="directory for NAME.json, charts and RESULTS.md, created if missing "
                        "(default: reference/bench of the rtfit checkout being run; "
                        "required elsewhere)")
    p.add_argument("--quick", action="store_true", help="small sizes, to check it runs")
    p.add_argument("--report", action="store_true",
                   help="run nothing: regenerate DIR/RESULTS.md from the NAME.json there")
    _args.add_quiet(p, "no progress lines: only the files written")
    p.set_defaults(func=run)


def checkout_directory() -> pathlib.Path | None:
    """``reference/bench`` of the source checkout rtfit runs from, or None when rtfit is
    installed elsewhere."""
    from rtfit import _paths

    root = _paths.checkout()
    return None if root is None else root / "reference" / "bench"


def run(args: argparse.Namespace) -> int:
    import contextlib
    import io

    from rtfit import _atomic
    from rtfit.benchmarks import NAMES, load, report
    from rtfit.errors import ExitCode, UsageError

    if args.report and (args.names or args.quick):
        raise UsageError("--report runs nothing: give it no benchmark names and no --quick")
    if args.out is None:
        default = checkout_directory()
        if default is None:
            raise UsageError("give --out DIR: rtfit is not run from its source checkout, "
                             "which holds reference/bench")
        args.out = _args.convert("--out", _args.output_directory, str(default))
    out = pathlib.Path(args.out)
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
        if args.report:
            raise UsageError(f"--report: no NAME.json in {out}, so no RESULTS.md written")
        print(f"rtfit bench: no NAME.json in {out}: no RESULTS.md written", file=sys.stderr)
        return ExitCode.OK
    print(f"   wrote {path}", flush=True)
    return ExitCode.OK
