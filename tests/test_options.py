"""One home per fact: the commands' shared options, the fit's options from FitOptions,
the exit statuses, the mode defaults, the seed plan and the checker rule.

Parsers are rtfit's own (``rtfit.cli.build_parser``); commands run for real through
``rtfit.cli.main`` on tiny scenes.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import pathlib

import numpy as np
import pytest

from rtfit import cli, modes, seeds
from rtfit import scene as sc
from rtfit.errors import EXIT_MEANINGS, ExitCode, ParameterError
from rtfit.fitting import FitOptions

SCENE = """\
image 8 6
camera eye 0 0 3 lookat 0 0 0 up 0 1 0 fovy 40
background 0.2 0.4 0.6
max_depth 4
light point position 2 2 2 intensity 1 1 1
material grey diffuse kd 0.5 0.5 0.5
sphere center 0 0 0 radius 0.5 material grey
"""

CROSSCHECK = pathlib.Path(__file__).resolve().parents[1] / "scenes" / "crosscheck.cfg"
# The arguments each command needs besides an option under test.
REQUIRED = {
    "check": ["s.cfg"], "convert": ["s.cfg", "-o", "s.xml"], "render": ["s.cfg", "-o", "s.exr"],
    "fit": ["s.cfg", "--target", "t.exr", "--param", "glass.eta"], "compare": ["s.cfg"],
    "bench": [], "demo": [], "diagnose": ["i.png", "s.cfg"],
}


def subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = cli.build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def option(parser: argparse.ArgumentParser, flag: str) -> argparse.Action:
    return next(a for a in parser._actions if flag in a.option_strings)


@pytest.fixture
def scene(tmp_path: pathlib.Path) -> pathlib.Path:
    path = tmp_path / "s.cfg"
    path.write_text(SCENE)
    return path


def error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# -- consistent options --------------------------------------------------------------------

def test_every_command_has_the_quiet_option_and_its_short_form() -> None:
    parsers = subparsers()
    assert set(parsers) == set(cli.COMMANDS) == set(REQUIRED)
    for name, parser in parsers.items():
        for flag in ("-q", "--quiet"):
            args = parser.parse_args([*REQUIRED[name], flag])
            assert args.quiet is True, (name, flag)
        assert parser.parse_args(REQUIRED[name]).quiet is False, name


@pytest.mark.parametrize("command", cli.COMMANDS)
def test_abbreviated_options_are_refused(command: str, capsys) -> None:
    # argparse would otherwise take --qui for --quiet (and --si for --size)
    assert cli.main([command, *REQUIRED[command], "--qui"]) == ExitCode.BAD_INPUT
    line = error_line(capsys)
    assert line.startswith("rtfit") and "unrecognized arguments: --qui" in line, line


def test_an_abbreviated_size_is_refused_before_rendering(tmp_path, scene, capsys) -> None:
    out = tmp_path / "out.exr"
    assert cli.main(["render", str(scene), "-o", str(out), "--si", "4x3"]) == 1
    assert "unrecognized arguments: --si" in error_line(capsys)
    assert not out.exists()


@pytest.mark.parametrize("text", ["64X48", " 64x48", "64x48 ", "64 x 48", "064x48", "+64x48",
                                  "64x48x2", "0x48", "64x16385", "64×48"])
@pytest.mark.parametrize("command", ["render", "compare"])
def test_size_is_parsed_strictly(command: str, text: str, capsys) -> None:
    assert cli.main([command, *REQUIRED[command], "--size", text]) == ExitCode.BAD_INPUT
    line = error_line(capsys)
    assert f"argument --size: must be WxH with width and height 1..{sc.MAX_IMAGE}" in line


def test_size_accepts_its_limits() -> None:
    parsers = subparsers()
    for command in ("render", "compare"):
        args = parsers[command].parse_args([*REQUIRED[command], "--size", f"1x{sc.MAX_IMAGE}"])
        assert args.size == (1, sc.MAX_IMAGE)


@pytest.mark.parametrize("command", ["render", "compare"])
def test_max_depth_takes_the_scenes_whole_range(command: str, capsys) -> None:
    parser = subparsers()[command]
    assert parser.parse_args([*REQUIRED[command], "--max-depth", str(sc.MAX_DEPTH)]
                             ).max_depth == sc.MAX_DEPTH
    assert parser.parse_args([*REQUIRED[command], "--max-depth", "0"]).max_depth == 0
    assert cli.main([command, *REQUIRED[command], "--max-depth", str(sc.MAX_DEPTH + 1)]) == 1
    assert f"must be an integer 0..{sc.MAX_DEPTH}" in error_line(capsys)


def test_compare_runs_at_the_deepest_max_depth(tmp_path, capsys) -> None:
    # the stock side gets max_depth D + 1 = 65: Mitsuba's path integrator takes it
    out = tmp_path / "cmp"
    status = cli.main(["compare", str(CROSSCHECK), "--no-experiments", "-q",
                       "--size", "8x6", "--spp", "16",
                       "--max-depth", str(sc.MAX_DEPTH), "--out", str(out)])
    text = capsys.readouterr().out
    assert status in (ExitCode.OK, ExitCode.FAILED), text
    assert f"course depth {sc.MAX_DEPTH} = Mitsuba max_depth {sc.MAX_DEPTH + 1}" in text


def test_shared_options_mean_the_same_in_every_command() -> None:
    parsers = subparsers()
    for flag in ("--spp", "--seed", "--fresnel", "--branching", "--ray-offset", "--max-depth",
                 "--size", "--variant", "--transfer", "--quiet"):
        users = {n: option(p, flag) for n, p in parsers.items()
                 if flag in {s for a in p._actions for s in a.option_strings}}
        assert users, flag
        for attribute in ("choices", "metavar"):
            values = {n: getattr(a, attribute) for n, a in users.items()}
            if flag in ("--transfer", "--spp"):  # read vs write transfer; ranges per command
                continue
            assert len({repr(v) for v in values.values()}) == 1, (flag, attribute, values)


def test_render_quiet_prints_nothing_and_still_writes(tmp_path, scene, capsys) -> None:
    out = tmp_path / "out.exr"
    assert cli.main(["render", str(scene), "-o", str(out), "--quiet"]) == ExitCode.OK
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""
    assert out.stat().st_size > 0


def test_convert_quiet_prints_nothing_and_still_writes(tmp_path, scene, capsys) -> None:
    out = tmp_path / "out.xml"
    assert cli.main(["convert", str(scene), "-o", str(out), "-q"]) == ExitCode.OK
    assert capsys.readouterr().out == ""
    assert out.read_text().startswith("<?xml") or "<scene" in out.read_text()


# -- mode defaults ---------------------------------------------------------------------------

def test_mode_defaults_are_among_their_choices_and_used_everywhere() -> None:
    from rtfit.rendering import Renderer, render
    from rtfit.translate import course_description, to_mitsuba

    pairs = [(modes.DEFAULT_FRESNEL, modes.FRESNELS), (modes.DEFAULT_BRANCHING, modes.BRANCHINGS),
             (modes.DEFAULT_RAY_OFFSET, modes.RAY_OFFSETS),
             (modes.DEFAULT_FALLOFF, modes.FALLOFFS), (modes.DEFAULT_SOLVER, modes.SOLVERS),
             (modes.DEFAULT_JACOBIAN, modes.JACOBIANS), (modes.DEFAULT_LOSS, modes.LOSSES),
             (modes.DEFAULT_EXPOSURE, modes.EXPOSURES),
             (modes.DEFAULT_READ_TRANSFER, modes.READ_TRANSFERS),
             (modes.DEFAULT_WRITE_TRANSFER, modes.WRITE_TRANSFERS)]
    for default, choices in pairs:
        assert default in choices
    for function in (Renderer, render, course_description, to_mitsuba):
        params = inspect.signature(function).parameters
        assert params["fresnel"].default == modes.DEFAULT_FRESNEL, function
        assert params["branching"].default == modes.DEFAULT_BRANCHING, function
        assert params["ray_offset"].default == modes.DEFAULT_RAY_OFFSET, function
    assert sc.PointLight.__dataclass_fields__["falloff"].default == modes.DEFAULT_FALLOFF
    parsers = subparsers()
    for name in ("render", "fit"):
        assert option(parsers[name], "--fresnel").default == modes.DEFAULT_FRESNEL
    assert option(parsers["render"], "--branching").default == modes.DEFAULT_BRANCHING
    # convert's defaults depend on --stock (its dielectric): None, and the help names both
    for flag, default in (("--fresnel", modes.DEFAULT_FRESNEL),
                          ("--branching", modes.DEFAULT_BRANCHING)):
        assert option(parsers["convert"], flag).default is None
        assert f"default {default}" in option(parsers["convert"], flag).help
    for name in ("render", "fit"):
        assert option(parsers[name], "--ray-offset").default == modes.DEFAULT_RAY_OFFSET


# -- rtfit fit's options come from FitOptions ----------------------------------------------

def test_fit_options_parser_defaults_are_the_dataclass_defaults() -> None:
    parser = subparsers()["fit"]
    defaults = vars(parser.parse_args(REQUIRED["fit"]))
    offered = [f for f in dataclasses.fields(FitOptions) if f.metadata["help"] is not None]
    assert {f.name for f in offered} >= {"solver", "jacobian", "fresnel", "spp", "transfer",
                                         "exposure", "loss", "scan", "max_steps", "seed",
                                         "patterns", "ray_offset", "valley_patterns"}
    assert set(defaults["fit_options"]) == {f.name for f in offered}
    for f in offered:
        assert defaults[f.name] == f.default, f.name
    assert FitOptions(**{f.name: defaults[f.name] for f in offered}) == FitOptions()


def test_fit_options_ranges_and_choices_bind_the_parser_and_the_dataclass(capsys) -> None:
    parser = subparsers()["fit"]
    for f in dataclasses.fields(FitOptions):
        meta = f.metadata
        if meta["help"] is None:
            continue
        flag = meta["flag"] or "--" + f.name.replace("_", "-")
        if meta["choices"] is not None:
            assert tuple(option(parser, flag).choices) == meta["choices"], f.name
        if meta["range"] is not None:
            low, high = meta["range"]
            assert parser.parse_args([*REQUIRED["fit"], flag, str(high)]).__dict__[f.name] \
                == high
            assert FitOptions(**{f.name: high}).__dict__[f.name] == high
            for bad in (low - 1, high + 1):
                assert cli.main(["fit", *REQUIRED["fit"], flag, str(bad)]) == 1
                assert f"argument {flag}: must be an integer {low}..{high}" in \
                    error_line(capsys)
                with pytest.raises(ParameterError, match=f"{f.name} must be"):
                    FitOptions(**{f.name: bad})
    help_text = parser.format_help()
    assert "(default lm: Levenberg-Marquardt)" in help_text and "{default}" not in help_text


# -- exit statuses ---------------------------------------------------------------------------

def test_exit_codes_keep_their_values_and_meanings() -> None:
    assert {c.name: int(c) for c in ExitCode} == {
        "OK": 0, "BAD_INPUT": 1, "FAILED": 3, "INTERRUPTED": 130, "BROKEN_PIPE": 141,
        "TERMINATED": 143}
    assert set(EXIT_MEANINGS) == set(ExitCode)
    epilog = cli.build_parser().epilog
    for code, meaning in EXIT_MEANINGS.items():
        assert f"{int(code)} {meaning}" in epilog
    for name in ("fit", "compare", "demo"):
        assert "exit status: 0 " in subparsers()[name].epilog
        assert f"{int(ExitCode.FAILED)} " in subparsers()[name].epilog


# -- the seed plan ---------------------------------------------------------------------------

def fit_seeds(base: int, patterns: int, valley: int) -> list[int]:
    """Every seed one fit can render with: its patterns and its valley judge's."""
    used = max(patterns, 2)  # 2: the noise check's pattern 1
    return ([seeds.seed("pattern", k, base) for k in range(used)]
            + [seeds.seed("valley", k, base) for k in range(valley)])


@pytest.mark.parametrize("base", [0, 7, 2**31, seeds.SEED_RANGE - 1])
def test_a_fits_seeds_are_disjoint_for_every_allowed_option(base: int) -> None:
    from rtfit.fitting import _options

    worst = fit_seeds(base, _options.MAX_PATTERNS, _options.MAX_VALLEY_PATTERNS)
    assert len(set(worst)) == len(worst)
    assert all(0 <= s < 2**32 for s in worst)


def test_fits_with_nearby_seeds_share_no_render_seed() -> None:
    """Bases of seeds d apart lie d · RUN_MULTIPLIER apart (mod 2³²): every d below
    DISTINCT_RUNS keeps them a fit's whole span apart, so nearby seeds are independent."""
    from rtfit.fitting import _options

    assert seeds.run_base(0) == 0  # seed 0 renders the recorded seeds
    d = np.arange(1, seeds.DISTINCT_RUNS, dtype=np.uint64)
    gap = (d * np.uint64(seeds.RUN_MULTIPLIER)) % np.uint64(seeds.SEED_RANGE)
    assert int(np.minimum(gap, np.uint64(seeds.SEED_RANGE) - gap).min()) >= seeds.RUN_SPAN
    worst = [set(fit_seeds(seeds.run_base(s), _options.MAX_PATTERNS,
                           _options.MAX_VALLEY_PATTERNS)) for s in range(4)]
    assert all(not a & b for i, a in enumerate(worst) for b in worst[i + 1:])


def test_options_that_would_leave_their_seed_block_are_refused() -> None:
    from rtfit.fitting import _options

    # 100 patterns would have rendered the valley judge's seeds
    assert _options.MAX_PATTERNS < seeds.PLAN["valley"].start
    for name, value in (("patterns", 100), ("valley_patterns", 100), ("seed", 2**32)):
        with pytest.raises(ParameterError, match=f"{name} must be"):
            FitOptions(**{name: value})
    with pytest.raises(ValueError, match="pattern seed index must be 0..99"):
        seeds.seed("pattern", 100)


def test_the_seed_plan_keeps_the_recorded_seeds() -> None:
    # the recorded fits and comparisons rendered these: s + k, s + 100 + k
    assert [seeds.seed("pattern", k, 5) for k in range(3)] == [5, 6, 7]
    assert [seeds.seed("valley", k, 5) for k in range(3)] == [105, 106, 107]
    assert seeds.seed("valley", 1, seeds.SEED_RANGE - 1) == 100  # wraps around
    assert [seeds.seed("compare-course", k) for k in (0, 15)] == [0, 15]
    assert [seeds.seed("compare-stock", k) for k in (0, 15)] == [1_000_003, 1_000_018]
    # a model whose first pattern is a block's first seed renders the block's seeds
    first = seeds.seed("valley", 0, 5)
    assert [seeds.seed("pattern", k, first) for k in range(16)] == \
        [seeds.seed("valley", k, 5) for k in range(16)]


def test_a_comparisons_seeds_are_disjoint_for_every_batch_count() -> None:
    batches = 1024  # rtfit compare --batches at most
    course = {seeds.seed("compare-course", k) for k in range(batches)}
    stock = {seeds.seed("compare-stock", k) for k in range(batches)}
    assert len(course) == len(stock) == batches and not course & stock


# -- the checker rule ------------------------------------------------------------------------

def test_checker_parity_is_the_cell_index_sums_oddness() -> None:
    rng = np.random.default_rng(3)
    u, v = rng.uniform(-5, 5, 1000), rng.uniform(-5, 5, 1000)
    size = 0.37
    odd = (np.floor(u / size) + np.floor(v / size)) % 2 == 1
    np.testing.assert_array_equal(sc.checker_parity(u, v, size), odd)
    assert [sc.checker_parity(float(a), float(b), size) for a, b in zip(u[:50], v[:50],
                                                                         strict=True)] \
        == list(odd[:50])


def test_plane_axes_drop_the_largest_normal_component_ties_to_x_first() -> None:
    assert sc.plane_axes((0, 1, 0)) == (0, 2)
    assert sc.plane_axes((0, 0, -2)) == (0, 1)
    assert sc.plane_axes((1, 1, 1)) == (1, 2)  # a tie: x is dropped
    assert sc.plane_axes((0, -1, 1)) == (0, 2)
