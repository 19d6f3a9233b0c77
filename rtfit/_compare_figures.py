"""Figures of ``rtfit compare``: render montage, false-colour differences, the F(θ) chart.

Matplotlib is used through ``matplotlib.figure.Figure`` (no pyplot state, no
display needed); every figure is written atomically.
"""

from __future__ import annotations

import pathlib
from typing import Any

import numpy as np

from rtfit import _atomic, optics
from rtfit.errors import require_matplotlib

CHART_ETAS = (1.33, 1.5, 2.42)


# --- Fresnel terms in float64 (rtfit.optics: handout equations 11-13) --------------------------


def fresnel_curves(eta: float, theta_deg: np.ndarray, side: str) -> dict[str, np.ndarray]:
    """Schlick and exact F against the incident angle, by :mod:`rtfit.optics` in float64.

    Args:
        eta: the glass's index (outside is air, index 1).
        theta_deg: incident angles in degrees on the incident side, 0..90.
        side: ``"entering"`` (n = η) or ``"exiting"`` (n = 1/η).

    Returns:
        ``schlick``, ``exact`` and ``tir`` (bool: total internal reflection, F = 1
        in both rules) arrays.
    """
    theta = np.radians(np.asarray(theta_deg, dtype=np.float64))
    towards = 1.0 if side == "exiting" else -1.0  # d·N > 0: the ray leaves the glass
    d = np.stack([np.sin(theta), np.zeros_like(theta), towards * np.cos(theta)], axis=-1)
    N = np.array([0.0, 0.0, 1.0])
    schlick, exact = (optics.glass_interface(d, N, float(eta), mode)
                      for mode in ("schlick", "exact"))
    return {"schlick": schlick.F, "exact": exact.F, "tir": schlick.tir}


def fresnel_summary(etas: tuple[float, ...] = CHART_ETAS, samples: int = 9001) -> dict[str, Any]:
    """Largest |Schlick − exact| per η and side, and where it occurs (degrees)."""
    theta = np.linspace(0.0, 90.0, samples)
    out: dict[str, Any] = {}
    for eta in etas:
        row = {}
        for side in ("entering", "exiting"):
            cur = fresnel_curves(eta, theta, side)
            err = cur["schlick"] - cur["exact"]
            i = int(np.argmax(np.abs(err)))
            row[side] = {"max_abs_error": float(abs(err[i])), "at_theta_deg": float(theta[i]),
                         "signed_error": float(err[i]),
                         "critical_angle_deg": (float(np.degrees(np.arcsin(1 / eta)))
                                                if side == "exiting" else None)}
        out[f"{eta:g}"] = row
    return out


# --- atomic save ------------------------------------------------------------------------------


def save(fig: Any, path: pathlib.Path, dpi: int = 110) -> None:
    """Save a figure atomically (temporary file in the same directory, then replace)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with _atomic.replacing(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight")


def _figure(width: float, height: float) -> Any:
    require_matplotlib()
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout="constrained")


def _display(img: np.ndarray) -> np.ndarray:
    """Linear RGB → display sRGB in [0, 1] (for viewing only; the EXRs hold the values)."""
    x = np.clip(img, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


# --- figures ----------------------------------------------------------------------------------


def fresnel_chart(path: pathlib.Path, etas: tuple[float, ...] = CHART_ETAS) -> None:
    """F(θ) for each η, entering and exiting, Schlick (dashed) against exact (solid)."""
    theta = np.linspace(0.0, 90.0, 1801)
    fig = _figure(11, 7.5)
    axes = fig.subplots(2, 2, sharex=True)
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")
    for col, side in enumerate(("entering", "exiting")):
        top, bottom = axes[0, col], axes[1, col]
        for eta, colour in zip(etas, colours, strict=False):
            cur = fresnel_curves(eta, theta, side)
            top.plot(theta, cur["exact"], color=colour, label=f"η = {eta:g} exact (eq. 11)")
            top.plot(theta, cur["schlick"], color=colour, ls="--",
                     label=f"η = {eta:g} Schlick (eq. 12)")
            bottom.plot(theta, cur["schlick"] - cur["exact"], color=colour, label=f"η = {eta:g}")
            if side == "exiting":
                crit = np.degrees(np.arcsin(1 / eta))
                for ax in (top, bottom):
                    ax.axvline(crit, color=colour, lw=0.7, ls=":")
        what = ("entering glass: n = η" if side == "entering"
                else "exiting glass: n = 1/η (dotted: critical angle, TIR beyond)")
        top.set_title(f"F(θ), {what}", fontsize=10)
        top.set_ylabel("reflectance F")
        top.set_ylim(-0.02, 1.02)
        bottom.set_ylabel("Schlick − exact")
        bottom.set_xlabel("incident angle θ (degrees); c = cos θ on the incident side")
        bottom.axhline(0.0, color="black", lw=0.6)
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
        top.legend(fontsize=7, loc="upper left")
        bottom.legend(fontsize=7, loc="upper left")
    fig.suptitle("Schlick's approximation with the handout's incident-side cosine vs exact Fresnel")
    save(fig, path)


def montage(path: pathlib.Path, images: dict[str, np.ndarray], labels: dict[str, str]) -> None:
    """The renders side by side (display sRGB, clipped to [0, 1])."""
    n = len(images)
    cols = 2 if n > 1 else 1
    rows = (n + cols - 1) // cols
    h, w = next(iter(images.values())).shape[:2]
    fig = _figure(4.2 * cols, 4.2 * rows * h / w + 0.4 * rows)
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, (name, img) in zip(axes, images.items(), strict=False):
        ax.imshow(_display(img), interpolation="nearest")
        ax.set_title(labels.get(name, name), fontsize=9)
        ax.set_axis_off()
    for ax in axes[n:]:
        ax.set_axis_off()
    save(fig, path)


def difference_figure(path: pathlib.Path, title: str, abs_diff: np.ndarray,
                      z: np.ndarray | None, signed: np.ndarray) -> None:
    """False-colour |a − b| (max over channels) and, for a stochastic pair, the z-scores.

    The z panel shows the channel with the largest |z| per pixel, clipped to ±6,
    with |z| = 3 marked on the colour bar; a deterministic pair shows the signed
    mean-over-channels difference instead.
    """
    require_matplotlib()
    from matplotlib.colors import TwoSlopeNorm

    fig = _figure(11, 4.6 * abs_diff.shape[0] / abs_diff.shape[1] + 0.9)
    ax1, ax2 = fig.subplots(1, 2)
    mag = abs_diff.max(axis=2)
    vmax = float(np.percentile(mag, 99.5)) or float(mag.max()) or 1.0
    im = ax1.imshow(mag, cmap="magma", vmin=0.0, vmax=vmax, interpolation="nearest")
    fig.colorbar(im, ax=ax1, shrink=0.85, label="|a − b| (max over RGB; clipped at 99.5 %)")
    ax1.set_title(f"|difference|, max {mag.max():.3g}", fontsize=9)
    ax1.set_axis_off()
    if z is not None:
        idx = np.argmax(np.abs(z), axis=2)[..., None]
        zz = np.clip(np.take_along_axis(z, idx, axis=2)[..., 0], -6, 6)
        im2 = ax2.imshow(zz, cmap="coolwarm", vmin=-6, vmax=6, interpolation="nearest")
        bar = fig.colorbar(im2, ax=ax2, shrink=0.85, label="z = (a − b)/SE (clipped ±6)")
        bar.set_ticks([-6, -3, 0, 3, 6])
        frac = float(np.mean(np.abs(z) > 3))
        ax2.set_title(f"per-pixel z-score; |z| > 3 in {100 * frac:.2f} % of pixel-channels",
                      fontsize=9)
    else:
        s = signed.mean(axis=2)
        lim = float(np.max(np.abs(s))) or 1.0
        im2 = ax2.imshow(s, cmap="coolwarm", norm=TwoSlopeNorm(0.0, -lim, lim),
                         interpolation="nearest")
        fig.colorbar(im2, ax=ax2, shrink=0.85, label="a − b (mean over RGB)")
        ax2.set_title("signed difference (deterministic pair: no noise)", fontsize=9)
    ax2.set_axis_off()
    fig.suptitle(title, fontsize=10)
    save(fig, path)


EDGE_COLOUR = (1.0, 0.55, 0.0)  # differing pixel on an edge: orange
OTHER_COLOUR = (0.85, 0.0, 0.85)  # differing pixel elsewhere: magenta


def differing_pixels_figure(path: pathlib.Path, title: str, reference: np.ndarray,
                            differing: np.ndarray, edges: np.ndarray) -> None:
    """Where a pair differs: the reference render in grey, its edge pixels tinted blue, the
    differing pixels orange on edges and magenta elsewhere."""
    from matplotlib.patches import Patch

    grey = _display(np.asarray(reference, np.float64)).mean(axis=2)
    rgb = np.repeat((0.25 + 0.5 * grey)[..., None], 3, axis=2)
    rgb[edges] = 0.6 * rgb[edges] + 0.4 * np.array([0.3, 0.6, 1.0])
    rgb[differing & edges] = EDGE_COLOUR
    rgb[differing & ~edges] = OTHER_COLOUR
    h, w = differing.shape
    fig = _figure(6.5, 6.5 * h / w + 0.9)
    ax = fig.subplots()
    ax.imshow(rgb, interpolation="nearest")
    n, on = int(differing.sum()), int((differing & edges).sum())
    ax.set_title(f"{n} differing pixels, {on} on edges ({100 * edges.mean():.3g} % of the image "
                 "are edge pixels)", fontsize=9)
    ax.legend(handles=[Patch(color=EDGE_COLOUR, label="differs, edge pixel"),
                       Patch(color=OTHER_COLOUR, label="differs, elsewhere"),
                       Patch(color=(0.45, 0.6, 0.8), label="edge pixel")],
              fontsize=7, loc="lower right", framealpha=0.8)
    ax.set_axis_off()
    fig.suptitle(title, fontsize=9)
    save(fig, path)
