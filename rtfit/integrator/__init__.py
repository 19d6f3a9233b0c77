"""The ``course`` integrator: the course's recursive ray tracer as Dr.Jit kernels.

A ray's radiance follows the course rules (scenes/README.md): find the nearest hit
(:mod:`~rtfit.integrator.intersect`); a ray that hits nothing, or a child beyond
``max_depth``, returns its weight times the background; an emitter returns its radiance,
a local material its local illumination (ambient, and per light a Lambert and
Blinn-Phong term if a shadow ray reaches the light); a mirror adds kr times its
reflected ray, glass F times its reflected and 1 − F times its refracted ray (total
internal reflection: the reflected ray alone) (:mod:`~rtfit.integrator.rules`,
:func:`rtfit.optics.glass_interface`).

The package's modules:

* :mod:`~rtfit.integrator.limits` — the numeric rules and size limits;
* :mod:`~rtfit.integrator.tables` — the scene as the kernel sees it: materials, lights,
  analytic primitives; :mod:`~rtfit.integrator.shapes` — its shapes' fixed facts and the
  tables that complete Embree's hits;
* :mod:`~rtfit.integrator.camera` — camera rays and the sample pattern in a pixel;
* :mod:`~rtfit.integrator.kernel` — a render's fixed inputs and the per-call context;
* :mod:`~rtfit.integrator.mistakes` — the catalogue of common mistakes the rules can make;
* :mod:`~rtfit.integrator.intersect` and :mod:`~rtfit.integrator.rules` — the rules;
* :mod:`~rtfit.integrator.primal` — primal renders: one loop, a lane per pixel;
  :mod:`~rtfit.integrator.frozen` — their kernels recorded once per layout and replayed
  for new values (``render``);
* :mod:`~rtfit.integrator.derivative` — derivative renders, level by level;
* :mod:`~rtfit.integrator.footprint` — the edges derivative renders see move: checker
  borders, shadow boundaries, spheres' rims and quads' edges across each sample's
  footprint, seen directly and through mirrors and glass;
* :mod:`~rtfit.integrator.schedule` — primal renders in pieces; the ray-tree warning and
  the edge-terms warning (a derivative render of a scene beyond the analytic budget,
  which Embree intersects, has no edge terms for its spheres and quads);
* :mod:`~rtfit.integrator.plugin` — the Mitsuba plugin, built and registered per variant.

Deterministic branching doubles the rays at every glass hit: a sample can trace up to
2^(D+1) − 1 rays; when a render's tree can exceed :data:`TREE_WARN_RAYS` rays per
sample, a :class:`RayTreeWarning` says so once, with an estimate. The optional weight
cut-off τ > 0 replaces a child whose weight bound w (the largest of its RGB weights
times the largest factor a subtree can gain, ``max(1, kr)^levels``) times the scene's
largest radiance M is below τ by ``w · background``: each cut changes a pixel by less
than τ. It is off by default (τ = 0: exact). How fast the kernels run is recorded in
reference/bench/RESULTS.md §2 (throughput) and §9 (kernel targets).

.. list-table:: Plugin parameters
   :header-rows: 1

   * - ``max_depth``
     - int, 0..64 (default 5): rays of depth k > max_depth return the background
   * - ``fresnel``
     - ``"schlick"`` (default) or ``"exact"``
   * - ``branching``
     - ``"deterministic"`` (default; both branches at every glass hit) or
       ``"stochastic"`` (one branch, chosen with probability F, weight 1)
   * - ``planes``
     - string: space-separated ids of the disks that stand for infinite planes
   * - ``cutoff``
     - float ≥ 0 (default 0, off): the weight cut-off τ described above
   * - ``ray_offset``
     - ``"relative"`` (default) or ``"mitsuba"``: the secondary-ray offset rule
       (:mod:`~rtfit.integrator.intersect`)
   * - ``edges``
     - bool (default true): derivative renders include the motion of edges
       (:mod:`~rtfit.integrator.footprint`); false: the derivative of the point samples
       alone, zero where only an edge moves
   * - ``mistakes``
     - string (default empty): space-separated ids of common mistakes to make in place
       of the course rules (:mod:`~rtfit.integrator.mistakes`; primal renders only)
   * - ``precision``
     - ``"single"`` (default) or ``"double"``: the primal kernel's rays, hits, weights
       and sums in float32 or float64 (the scene's float32 values widened; the image
       rounded to float32 at the end), for rules whose weights grow level by level
       (:class:`~rtfit.integrator.kernel.Reals`); primal renders of scenes whose
       shapes the kernel intersects itself only (derivative renders, and scenes whose
       bounded shapes Embree finds, refuse it)
   * - ``prefilter``
     - bool (default false): primal renders read checkers box-filtered over each
       sample's cell, carried through mirrors and glass as ray differentials, and share
       spheres' rims with twin rays (:mod:`~rtfit.integrator.primal`); single precision,
       scenes whose shapes the kernel intersects itself
"""

from __future__ import annotations

from typing import Any

from rtfit.integrator.camera import Camera, pixel_shift, sample_offset
from rtfit.integrator.limits import (
    ANALYTIC_BUDGET,
    COST,
    LIGHTS_PER_LANE,
    MAX_DEPTH,
    MAX_LEVEL_RAYS,
    MAX_LIGHT_CHUNKS,
    MITSUBA_RAY_EPSILON,
    PASS_SAMPLES,
    PIECE_SECONDS,
    RAY_EPSILON,
    SHADOW_EPSILON,
    SINGLE_PIECE_SAMPLES,
    TREE_WARN_RAYS,
    UNROLL_LIGHTS,
)
from rtfit.integrator.plugin import Result, integrator_class, register
from rtfit.integrator.rules import glass_rule, mirror_rule
from rtfit.integrator.schedule import EdgeTermsWarning, RayTreeWarning, estimate_tree
from rtfit.integrator.shapes import PrecisionWarning

__all__ = [
    "ANALYTIC_BUDGET", "COST", "LIGHTS_PER_LANE", "MAX_DEPTH", "MAX_LEVEL_RAYS",
    "MAX_LIGHT_CHUNKS", "MITSUBA_RAY_EPSILON", "PASS_SAMPLES", "PIECE_SECONDS", "RAY_EPSILON",
    "SHADOW_EPSILON", "SINGLE_PIECE_SAMPLES", "TREE_WARN_RAYS", "UNROLL_LIGHTS", "Camera",
    "CourseIntegrator", "EdgeTermsWarning", "PrecisionWarning", "RayTreeWarning", "Result",
    "estimate_tree", "glass_rule", "integrator_class", "mirror_rule", "pixel_shift", "register",
    "sample_offset",
]


def __getattr__(name: str) -> Any:
    if name == "CourseIntegrator":  # the current variant's class
        return integrator_class()
    raise AttributeError(f"module 'rtfit.integrator' has no attribute {name!r}")
