"""What a fit returns: :class:`FitResult` (immutable) and the progress record :class:`FitStep`."""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtfit import scene as sc
from rtfit.errors import ParameterError
from rtfit.fitting._diagnose import Diagnostics
from rtfit.fitting._stats import NOTABLE


class FitStatus(enum.StrEnum):
    """How a fit ended (``FitResult.status``); each value is its JSON text."""

    CONVERGED = "converged"
    STALLED = "stalled"  # the solver stopped short of a minimum
    MAX_STEPS = "max_steps"  # the step budget ran out
    NONFINITE = "nonfinite"  # the renderer or the residuals gave non-finite values
    UNIDENTIFIABLE = "unidentifiable"  # the image does not constrain a parameter
    MISMATCH = "mismatch"  # the scene does not explain the target at any parameter value
    AT_BOUND = "at_bound"  # an estimate ended pinned at one of its bounds
    AMBIGUOUS = "ambiguous"  # two answers in different basins explain the image equally well


#: What ``FitResult.status`` can be.
STATUSES = tuple(s.value for s in FitStatus)
#: Statuses whose estimate is no answer to use (not merely unfinished).
NO_ANSWER = frozenset({FitStatus.MISMATCH, FitStatus.AT_BOUND, FitStatus.UNIDENTIFIABLE,
                       FitStatus.AMBIGUOUS})


class FitNote(str):
    """A warning a fit gives: its text (the ``str`` itself) and a ``code`` naming its kind
    (``"mismatch"``, ``"unconstrained"``, ``"degenerate"``, ``"valley"``, ``"target_size"``,
    ``"at_bound"``, ``"unexplained"``, ``"noise"``, ``"pixel_integrated"``, ``"ambiguous"``)."""

    code: str

    def __new__(cls, code: str, text: str) -> FitNote:
        note = super().__new__(cls, text)
        note.code = code
        return note

    def __reduce__(self) -> tuple[Any, ...]:
        return FitNote, (self.code, str(self))


@dataclass(frozen=True)
class FitStep:
    """What the ``progress`` callback of :func:`rtfit.fit` receives after each solver step:
    the ``stage`` (``"coarse"``, ``"final"``, ``"polish"``, ``"refine"`` or ``"valley"``: a
    point of the valley's profile), the step number in it, the loss (``cost``), ``values``
    and gain (``exposure``, None when fixed) at the last accepted point, whether this step
    moved, the seconds since the fit started and the renders made so far."""

    stage: str
    step: int
    cost: float
    values: Mapping[str, float]
    exposure: float | None
    accepted: bool
    seconds: float
    renders: int


@dataclass(frozen=True, eq=False)
class FitResult:
    """The outcome of :func:`rtfit.fit` (immutable; arrays are read-only).

    Attributes:
        names: fitted parameter names, in order; each is a valid ``params`` entry.
        estimates: ``name -> value``; ``result[name]`` is the same.
        stderr: ``name -> standard error`` (noise, correlated residuals and the model's
            own sampling error; NaN when undefined); stderr_noise, stderr_model: its parts.
        steps_px: stderr in units of the parameter's FD step (which moves edges by about a
            pixel): how strongly the image pins it down.
        initial: the starting values (before any scan).
        exposure, exposure_stderr: the gain on the render (1.0 and None when fixed).
        matrix_names: rows and columns of ``covariance`` and ``correlation`` (exposure as a
            gain); condition_number: of the column-normalised JᵀJ.
        unconstrained: names the image does not constrain; degenerate: pairs ``(a, b, ρ)``
            it does not separate (|ρ| > 0.999).
        converged: a minimum actually reached (:mod:`rtfit.fitting._solve`); status: a
            :class:`FitStatus`; message: why the fit ended so, in words (without the
            status word, which ``status`` holds); ending: the message after the status, unless
            converged.
        steps, accepted, renders: solver steps, steps that moved, renders made.
        seconds: wall time of the whole fit; timing: its split by phase.
        cost: the loss at the start and after each accepted step; final_cost, rms: the
            loss and the residual's RMS at the solution.
        render: the final render (H, W, 3), linear, before the gain (the average of the
            sample patterns); residual: ``exposure · render − target`` (zero where not
            used); mask: the (H, W) pixels used.
        scene: the scene with the fitted values (start a next fit from it).
        diagnostics: noise, residual structure, suggestions, or None.
        scan: ``name -> ((value, loss), …)`` for each scanned parameter.
        settings: what the fit used; warnings: the :class:`FitNote` s given.
        valley: the valley search's (:mod:`rtfit.fitting._valley`) ``moved``, ``t``,
            ``sigma_t``, ``curvature``, ``profile`` and ``renders``, or None.
    """

    names: tuple[str, ...]
    estimates: Mapping[str, float]
    stderr: Mapping[str, float]
    stderr_noise: Mapping[str, float]
    stderr_model: Mapping[str, float]
    steps_px: Mapping[str, float]
    initial: Mapping[str, float]
    exposure: float
    exposure_stderr: float | None
    matrix_names: tuple[str, ...]
    covariance: np.ndarray
    correlation: np.ndarray
    condition_number: float
    unconstrained: tuple[str, ...]
    degenerate: tuple[tuple[str, str, float], ...]
    converged: bool
    status: FitStatus
    message: str
    steps: int
    accepted: int
    renders: int
    seconds: float
    timing: Mapping[str, float]
    cost: tuple[float, ...]
    final_cost: float
    rms: float
    render: np.ndarray = field(repr=False)
    residual: np.ndarray = field(repr=False)
    mask: np.ndarray = field(repr=False)
    scene: sc.Scene | None = field(repr=False, default=None)
    diagnostics: Diagnostics | None = field(repr=False, default=None)
    scan: Mapping[str, tuple[tuple[float, float], ...]] = field(repr=False, default_factory=dict)
    settings: Mapping[str, Any] = field(default_factory=dict)
    warnings: tuple[FitNote, ...] = ()
    valley: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "status", FitStatus(self.status))
        object.__setattr__(self, "warnings", tuple(  # a plain text is a note of code "fit"
            w if isinstance(w, FitNote) else FitNote("fit", w) for w in self.warnings))

    def __getitem__(self, name: str) -> float:
        """The estimate of a fitted parameter; a name without its selector
        (``mirror.kr`` for ``mirror.kr:grey``) names its only fitted component."""
        if name in self.estimates:
            return self.estimates[name]
        parts = [k for k in self.estimates if isinstance(name, str) and k.startswith(name + ":")]
        if len(parts) == 1:
            return self.estimates[parts[0]]
        if parts:
            raise ParameterError(f"{name} was fitted as {', '.join(parts)}; ask for one of them")
        raise ParameterError(f"{name!r} was not fitted; the fitted parameters are "
                             f"{', '.join(self.estimates)}")

    @property
    def identifiable(self) -> bool:
        """True when the image constrains every parameter and separates every pair."""
        return not self.unconstrained and not self.degenerate and \
            self.status is not FitStatus.UNIDENTIFIABLE

    @property
    def ok(self) -> bool:
        """Converged and identifiable: an answer to use."""
        return self.converged and self.identifiable

    @property
    def ending(self) -> str:
        """Why the fit ended: the message, after the status where it did not converge."""
        return self.message if self.converged else f"{self.status}: {self.message}"

    def summary(self) -> str:
        """A table ``name  estimate  ± stderr`` with its parts, the notable correlations
        and the status."""
        rows = [(n, self.estimates[n], self.stderr[n], self.stderr_noise[n],
                 self.stderr_model[n], self.steps_px.get(n, math.nan)) for n in self.names]
        if self.exposure_stderr is not None:
            rows.append(("exposure", self.exposure, self.exposure_stderr,
                         self.stderr_noise.get("exposure", math.nan),
                         self.stderr_model.get("exposure", math.nan), math.nan))
        width = max(len(r[0]) for r in rows)
        lines = [f"{'parameter':<{width}}  {'estimate':>12}  {'± stderr':>11}  "
                 f"{'(noise':>9}  {'model)':>9}  {'± pixels':>8}"]
        for name, value, err, noise, model, px in rows:
            px_text = f"{px:8.2g}" if math.isfinite(px) else f"{'':8}"
            lines.append(f"{name:<{width}}  {value:12.6f}  ± {err:9.3g}  {noise:9.2g}  "
                         f"{model:9.2g}  {px_text}")
        corr = [(a, b, r) for a, b, r in self._pairs() if abs(r) > NOTABLE]
        if corr:
            lines.append("correlated: " + "; ".join(f"{a} and {b} ρ = {r:+.3f}"
                                                    for a, b, r in corr[:6]))
        if self.unconstrained:
            lines.append(f"not constrained by the image: {', '.join(self.unconstrained)}")
        for a, b, r in self.degenerate:
            lines.append(f"not separately constrained: {a} and {b} (ρ = {r:+.5f})")
        state = "converged" if self.converged else f"NOT converged ({self.status})"
        lines.append(f"{state}: {self.steps} steps ({self.accepted} accepted), "
                     f"{self.renders} renders, {self.seconds:.2f} s, rms residual "
                     f"{self.rms:.3g}")
        if (d := self.diagnostics) is not None and d.noise_source == "none":
            lines.append("no noise expected: the target shows none and the model renders one "
                         "sample pattern")
        elif d is not None and math.isfinite(d.expected):
            parts = (f"target {d.noise:.2g}, model {d.model_noise:.2g}" if d.noise > 0 else
                     "the model's sampling alone, the target taken as noise-free")
            lines.append(f"noise {d.expected:.2g} expected ({parts}): residual/noise "
                         f"{d.ratio:.2f}")
        return "\n".join(lines)

    def _pairs(self) -> list[tuple[str, str, float]]:
        names = self.matrix_names
        rows, cols = np.triu_indices(len(names), 1)
        out = [(names[a], names[b], float(self.correlation[a, b]))
               for a, b in zip(rows, cols, strict=True)]
        return sorted((t for t in out if math.isfinite(t[2])), key=lambda t: -abs(t[2]))

    def to_json(self) -> dict[str, Any]:
        """The result as JSON-ready data (the ``rtfit fit --json`` layout)."""
        return {
            "params": {n: {"value": _num(self.estimates[n]), "stderr": _num(self.stderr[n]),
                           "stderr_noise": _num(self.stderr_noise[n]),
                           "stderr_model": _num(self.stderr_model[n]),
                           "stderr_pixels": _num(self.steps_px.get(n, math.nan)),
                           "initial": _num(self.initial[n])} for n in self.names},
            **{k: _num(getattr(self, k)) for k in ("exposure", "exposure_stderr")},
            **{k: bool(getattr(self, k)) for k in ("converged", "identifiable")},
            "status": self.status.value,
            "message": self.message,
            **{k: int(getattr(self, k)) for k in ("steps", "accepted", "renders")},
            "seconds": _num(self.seconds),
            "timing": {k: _num(v) for k, v in self.timing.items()},
            "cost": [_num(c) for c in self.cost],
            **{k: _num(getattr(self, k)) for k in ("final_cost", "rms")},
            "correlation": {"names": list(self.matrix_names),
                            "matrix": [[_num(v) for v in row] for row in self.correlation]},
            "condition_number": _num(self.condition_number),
            "unconstrained": list(self.unconstrained),
            "degenerate": [{"a": a, "b": b, "correlation": _num(r)}
                           for a, b, r in self.degenerate],
            "diagnostics": None if self.diagnostics is None else self.diagnostics.to_json(),
            "settings": dict(self.settings),
            "warnings": [{"code": w.code, "text": str(w)} for w in self.warnings],
            "valley": None if self.valley is None else {
                "moved": {k: _num(v) for k, v in self.valley["moved"].items()},
                **{k: _num(self.valley[k]) for k in ("t", "sigma_t", "curvature")},
                "profile": [[_num(t), _num(v)] for t, v in self.valley["profile"]],
                "renders": int(self.valley["renders"])},
        }


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)
