"""The piece scheduler of primal renders; the ray-tree size and edge-terms checks.

A render runs as one kernel when it is small, or known (from this scene's last render
at this size) to take at most two pieces' time. Otherwise it runs in pieces of whole
rows (or row segments), in interleaved order (every 16th row first) so that each piece
samples the whole image and the pieces so far predict the next one's cost; each piece
aims at :data:`~rtfit.integrator.limits.PIECE_SECONDS`. A pixel's samples run in
passes of at most :data:`~rtfit.integrator.limits.PASS_SAMPLES`. The image does not
depend on how a render is split: sample positions are hashes of (pixel, sample, seed).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import drjit as dr
import mitsuba as mi
import numpy as np

from rtfit.integrator import limits
from rtfit.integrator.kernel import Kernel
from rtfit.integrator.primal import primal


class RayTreeWarning(UserWarning):
    """A sample's deterministic ray tree can grow beyond ``TREE_WARN_RAYS`` rays."""


class EdgeTermsWarning(UserWarning):
    """A derivative render of a scene intersected by Embree: its bounded shapes' edges
    (spheres' rims and shadows, quads' edges) get no edge terms."""


@dataclass
class Memory:
    """What an integrator remembers between renders."""

    rates: dict[tuple, float] = field(default_factory=dict)  # seconds per sample
    warned: set[tuple[int, Any]] = field(default_factory=set)  # (scene, depth or check)


def whole(K: Kernel) -> tuple[Any, Any, Any]:
    """The image of a render in one piece, and each pixel's ray counts (not evaluated)."""
    W, H, spp = K.camera.width, K.camera.height, K.spp
    L, rays, shadows = primal(K, W * H, 0, 0, spp, chunks=K.light_chunks())
    if spp > 1:
        L = L / spp
    return mi.TensorXf(dr.ravel(L), shape=(H, W, 3)), rays, shadows


def subset(K: Kernel) -> Any:
    """The flat (n·3) radiance of the pixels ``K.rows`` (``K.lanes`` of them), not
    evaluated: the values a whole render gives them."""
    L, _, _ = primal(K, K.lanes, 0, 0, K.spp, rows=K.rows, chunks=K.light_chunks())
    return dr.ravel(L / K.spp if K.spp > 1 else L)


def render(K: Kernel, memory: Memory, progress: Callable[[int, int], None] | None,
           image: Callable[[Kernel], Any] | None = None) -> tuple[Any, int, int]:
    """The image (an evaluated-on-demand tensor), nearest-hit rays and shadow rays.

    With ``image`` (K → the image of :func:`whole`, evaluated), a render in one piece
    is that image, and counts no rays (0, 0).
    """
    W, H, spp = K.camera.width, K.camera.height, K.spp
    total = W * H * spp
    passes = [(s, min(s + limits.PASS_SAMPLES, spp)) for s in range(0, spp, limits.PASS_SAMPLES)]
    # A sample's cost grows with the lights its shading tests (a few are cheap).
    weight = max(1.0, K.t.n_lights / 4)
    chunks = K.light_chunks()
    key = (id(K.scene), W, H, spp, chunks, K.D)
    known = memory.rates.get(key)
    started = time.perf_counter()
    if len(passes) == 1 and (total * weight <= limits.SINGLE_PIECE_SAMPLES or (
            known is not None and known * total <= 2 * limits.PIECE_SECONDS)):
        if image is not None:
            out, n_rays, n_shadows = image(K), 0, 0
            dr.sync_thread()  # the rate below counts the kernels' time
        else:
            out, rays, shadows = whole(K)
            dr.schedule(out, rays, shadows)
            n_rays, n_shadows = int(dr.sum(rays)[0]), int(dr.sum(shadows)[0])
        memory.rates[key] = (time.perf_counter() - started) / total
        if progress is not None:
            progress(total, total)
        return out, n_rays, n_shadows

    acc = np.zeros((H, W, 3), dtype=np.float64 if len(passes) > 1 else np.float32)
    n_rays = n_shadows = done = 0
    # Units of U pixels (whole rows unless one row is already a big piece).
    budget = limits.SINGLE_PIECE_SAMPLES / 4
    U = W
    while U > 1 and U * min(spp, limits.PASS_SAMPLES) * weight > budget:
        U = max(d for d in range(1, U) if W % d == 0)
    per_row_units = W // U
    firsts = np.array([r * W + b * U for phase in range(16) for r in range(phase, H, 16)
                       for b in range(per_row_units)], dtype=np.uint32)
    flat = acc.reshape(H * W, 3)
    rate = known  # seconds per sample, measured on the pieces so far
    count = 0
    for s0, s1 in passes:
        at = 0
        while at < len(firsts):
            per_unit = U * (s1 - s0)
            if rate is None:
                count = max(1, int(budget / (per_unit * weight)))
            else:
                fit = int(limits.PIECE_SECONDS / (rate * per_unit))
                count = max(1, min(2 * count, fit) if count else fit)
            count = min(count, len(firsts) - at)
            chosen = firsts[at:at + count]
            t0 = time.perf_counter()
            L, rays, shadows = primal(K, count * U, 0, s0, s1, rows=mi.UInt32(chosen),
                                      unit=U, chunks=chunks)
            if len(passes) == 1 and spp > 1:
                L = L / spp
            dr.eval(L, rays, shadows)
            where = (chosen[:, None] + np.arange(U, dtype=np.uint32)).ravel()
            flat[where] += np.array(dr.ravel(L)).reshape(count * U, 3)
            n_rays += int(dr.sum(rays)[0])
            n_shadows += int(dr.sum(shadows)[0])
            rate = (time.perf_counter() - t0) / (count * per_unit)
            at += count
            done += count * per_unit
            if progress is not None:
                progress(done, total)
    memory.rates[key] = (time.perf_counter() - started) / total
    if len(passes) > 1:
        acc = (acc / spp).astype(np.float32)
    return mi.TensorXf(acc), n_rays, n_shadows


def check_tree(K: Kernel, memory: Memory) -> None:
    """Warn once per scene and depth when a deterministic ray tree can exceed
    ``TREE_WARN_RAYS`` rays per sample."""
    D = K.D
    if not (K.deterministic and K.t.has_glass) or 2 ** (D + 1) - 1 <= limits.TREE_WARN_RAYS:
        return
    key = (id(K.scene), D)
    if key in memory.warned:
        return
    memory.warned.add(key)
    estimate = estimate_tree(K)
    if estimate > limits.TREE_WARN_RAYS:
        warnings.warn(
            f"course: at max_depth {D} a sample's ray tree can grow to about {estimate:.2g} "
            f"rays (deterministic branching doubles the rays at every glass hit); lower "
            "max_depth, use branching='stochastic', or set the weight cut-off",
            RayTreeWarning, stacklevel=5)


def check_edges(K: Kernel, memory: Memory) -> None:
    """Warn once per scene when a derivative render with edge terms meets a scene beyond
    the analytic budget: :mod:`~rtfit.integrator.footprint` draws rims, shadows and quads'
    edges from the analytic primitives, which such a scene does not list."""
    key = (id(K.scene), "edges")
    if not K.settings.edges or K.t.analytic or key in memory.warned:
        return
    memory.warned.add(key)
    warnings.warn(
        f"course: this scene's shapes cost {K.t.cost:g}, beyond the analytic budget "
        f"({limits.ANALYTIC_BUDGET:g}), so Embree intersects them and derivative renders "
        "include no edge terms for their spheres' rims and shadows or quads' edges (the "
        "motion of those edges is missing); use fewer shapes, or finite differences",
        EdgeTermsWarning, stacklevel=5)


def estimate_tree(K: Kernel, depths: tuple[int, int] = (8, 10)) -> float:
    """Largest rays per sample at max_depth D, extrapolated from probes at two depths."""
    W, H = K.camera.width, K.camera.height
    gx, gy = min(W, 32), min(H, 24)
    counts = []
    for depth in depths:
        _, rays, _ = primal(K.with_depth(depth, spp=1), W * H, 0, 0, 1,
                            ray_cap=2 ** (depth + 1))
        rays = np.array(rays).reshape(H, W)
        ys = np.linspace(0, H - 1, gy).astype(int)
        xs = np.linspace(0, W - 1, gx).astype(int)
        counts.append(float(rays[np.ix_(ys, xs)].max()))
    lo, hi = max(counts[0], 1.0), max(counts[1], 1.0)
    growth = (hi / lo) ** (1.0 / (depths[1] - depths[0]))
    return hi * growth ** (K.D - depths[1])
