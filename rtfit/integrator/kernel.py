"""A render's fixed inputs (:class:`Kernel`) and the per-call way its rules evaluate
(:class:`Context`).

The plugin's properties become :class:`Settings`; a render builds one :class:`Kernel`
from them, the scene and the sensor, with the array types of its values
(:class:`Reals`: float32, or float64 for ``precision="double"``). Each traced call of
the rules receives a :class:`Context`, an immutable value passed down the calls: whether
branches are symbolic or selects, the share of the light table a lane shades, the
shadow-ray record or replay of a derivative level, and the differentiated coefficients
bound for a group of lanes. Nothing the rules read is changed while they are traced.
"""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import drjit as dr
import mitsuba as mi
import numpy as np

from rtfit import modes
from rtfit.integrator import limits
from rtfit.integrator import mistakes as catalogue
from rtfit.integrator.camera import Camera
from rtfit.integrator.tables import SceneTables


@dataclass(frozen=True)
class Settings:
    """The ``course`` plugin's properties, validated (see :mod:`rtfit.integrator`)."""

    max_depth: int = 5
    fresnel: str = modes.DEFAULT_FRESNEL
    branching: str = modes.DEFAULT_BRANCHING
    cutoff: float = 0.0
    ray_offset: str = modes.DEFAULT_RAY_OFFSET
    planes: frozenset[str] = frozenset()
    #: derivative renders include the motion of edges (:mod:`~rtfit.integrator.footprint`)
    edges: bool = True
    #: ids of :mod:`~rtfit.integrator.mistakes` the rules make (none: the course rules)
    mistakes: frozenset[str] = frozenset()
    #: shadow rays are tested (False: every light reaches every surface it faces; the
    #: path classes of :mod:`rtfit.diagnosis` compare the two)
    shadows: bool = True
    #: the primal kernel's values: float32 (``"single"``) or float64 (``"double"``;
    #: primal renders of analytic scenes only, see :class:`Reals`)
    precision: str = modes.DEFAULT_PRECISION
    #: primal renders read checkers box-filtered over each sample's cell, carried through
    #: mirrors and glass as ray differentials, and share spheres' rims with twin rays
    #: (:mod:`~rtfit.integrator.primal`)
    prefilter: bool = False

    def __post_init__(self) -> None:
        if not 0 <= self.max_depth <= limits.MAX_DEPTH:
            raise ValueError(f"course: max_depth must be 0..{limits.MAX_DEPTH}, "
                             f"not {self.max_depth}")
        for name, choices in (("fresnel", modes.FRESNELS), ("branching", modes.BRANCHINGS),
                              ("ray_offset", modes.RAY_OFFSETS),
                              ("precision", modes.PRECISIONS)):
            modes.check(f"course: {name}", getattr(self, name), choices)
        if not (math.isfinite(self.cutoff) and self.cutoff >= 0):
            raise ValueError(f"course: cutoff must be a finite number >= 0, not {self.cutoff}")
        try:
            catalogue.parse(self.mistakes)
        except ValueError as exc:
            raise ValueError(f"course: {exc}") from None
        if self.prefilter and self.precision != "single":
            raise ValueError("course: prefilter needs precision=single")
        if self.mistakes and self.branching != "deterministic":
            raise ValueError("course: mistakes need branching=deterministic")
        schlick = sorted(self.mistakes & catalogue.SCHLICK)
        if schlick and self.fresnel != "schlick":
            raise ValueError(f"course: {' '.join(schlick)} alter Schlick's F and need "
                             "fresnel=schlick")

    @classmethod
    def from_props(cls, props: Any) -> Settings:
        return cls(max_depth=int(props.get("max_depth", cls.max_depth)),
                   fresnel=str(props.get("fresnel", cls.fresnel)),
                   branching=str(props.get("branching", cls.branching)),
                   cutoff=float(props.get("cutoff", cls.cutoff)),
                   ray_offset=str(props.get("ray_offset", cls.ray_offset)),
                   planes=frozenset(str(props.get("planes", "")).split()),
                   edges=bool(props.get("edges", cls.edges)),
                   mistakes=frozenset(str(props.get("mistakes", "")).split()),
                   shadows=bool(props.get("shadows", cls.shadows)),
                   precision=str(props.get("precision", cls.precision)),
                   prefilter=bool(props.get("prefilter", cls.prefilter)))


@dataclass(frozen=True)
class Reals:
    """The array types of the kernel's real values: rays, weights, hits, radiance.

    ``"single"``: Mitsuba's float32 types. ``"double"``: their float64 counterparts
    (the variant stays llvm_ad_rgb; the scene's float32 coefficients are widened where
    they meet these values), so that rounding stays far below the agreement tolerance
    where weights grow level by level; the image is rounded to float32 at the end.
    """

    Float: type
    Point2: type
    Vector2: type
    Point3: type
    Vector3: type
    Color3: type

    @property
    def double(self) -> bool:
        return self.Float is mi.Float64


def reals(precision: str) -> Reals:
    """The :class:`Reals` of ``precision`` (``"single"`` or ``"double"``)."""
    if precision == "double":
        return Reals(mi.Float64, mi.Point2d, mi.Vector2d, mi.Point3d, mi.Vector3d, mi.Color3d)
    return Reals(mi.Float, mi.Point2f, mi.Vector2f, mi.Point3f, mi.Vector3f, mi.Color3f)


@dataclass(frozen=True)
class Chunk:
    """A lane's share of the light table: indices first..stop-1; ``owner`` lanes also add
    everything else (background, emission, ambient, ray counts)."""

    first: Any
    stop: Any
    owner: Any


class ShadowRecord:
    """Collects a depth level's shadow-ray visibility masks in the order shading tests them."""

    replay = False

    def __init__(self) -> None:
        self.masks: list[Any] = []

    def add(self, blocked: Any) -> None:
        self.masks.append(blocked)


class ShadowReplay:
    """Hands back recorded visibility masks, in the order they were recorded."""

    replay = True

    def __init__(self, masks: list[Any]) -> None:
        self._next = iter(masks)

    def next(self) -> Any:
        return next(self._next)


_NO_VALUES: Mapping[tuple[int, str], Any] = types.MappingProxyType({})


@dataclass(frozen=True)
class Context:
    """How one traced call evaluates the rules (passed down; never changed)."""

    #: Selects instead of symbolic branches (derivative renders: Dr.Jit does not
    #: differentiate what a symbolic branch reads from its enclosing scope).
    select: bool = False
    chunk: Chunk | None = None
    shadows: ShadowRecord | ShadowReplay | None = None
    #: Differentiated coefficients read in place of ``owner.attr``, by (id(owner), attr).
    values: Mapping[tuple[int, str], Any] = field(default_factory=lambda: _NO_VALUES)

    def value(self, owner: Any, attr: str) -> Any:
        """``owner.attr``, or the value bound for it in this call."""
        bound = self.values.get((id(owner), attr))
        return getattr(owner, attr) if bound is None else bound

    def replace(self, **changes: Any) -> Context:
        return dataclasses.replace(self, **changes)

    def owner(self, active: Any) -> Any:
        """Lanes that add the terms other than lights (all of them unless lights are split)."""
        return active if self.chunk is None else active & self.chunk.owner


@dataclass(frozen=True)
class Kernel:
    """A render's fixed inputs: scene tables, camera, samples, the plugin's settings."""

    scene: Any
    t: SceneTables
    camera: Camera
    seed: Any
    spp: int
    settings: Settings
    D: int  # max_depth (the ray-tree probe traces others)
    background: Any
    flags: Any  # ray flags of Embree queries
    light_table: tuple | None  # lights as arrays, when a loop runs over them
    table_kinds: tuple[bool, bool, bool]  # the table has point, directional, 1/r² lights
    geometry_grad: bool
    radiance_bound: float = 0.0  # the weight cut-off's bounds
    gain: float = 1.0
    real: Reals = field(default_factory=lambda: reals("single"))  # the values' types
    rows: Any = None  # a subset render's pixel indices (UInt32) ...
    lanes: int = 0  # ... and their count (part of a frozen subset render's key)

    @property
    def fresnel(self) -> str:
        return self.settings.fresnel

    @property
    def deterministic(self) -> bool:
        return self.settings.branching == "deterministic"

    @property
    def cutoff(self) -> float:
        return self.settings.cutoff

    def with_depth(self, depth: int, spp: int) -> Kernel:
        return dataclasses.replace(self, D=depth, spp=spp)

    def camera_ray(self, pixel: Any, sub: Any, shift: Any = None) -> tuple[Any, Any]:
        return self.camera.ray(pixel, sub, self.spp, self.seed, shift, self.real.double)

    def light_chunks(self) -> int:
        """Lanes per sample that share its lights (1 unless the light table is long)."""
        if self.light_table is None:
            return 1
        return max(1, min(limits.MAX_LIGHT_CHUNKS,
                          -(-self.t.n_lights // limits.LIGHTS_PER_LANE)))

    def codes(self, valid: Any, mid: Any) -> Any:
        """The material type code of each hit (None when the scene has one type)."""
        if len(self.t.by_code) <= 1:
            return None
        return dr.gather(mi.UInt32, self.t.codes, mid, valid)


def analytic_refusal(tables: SceneTables, option: str = "precision=double") -> str | None:
    """Why a scene with these tables cannot render with ``option``, which needs analytic
    shapes (None: it can)."""
    if tables.analytic:
        return None
    return (f"course: {option} needs a scene of spheres, planes, disks, quads and "
            f"triangles of analytic cost <= {limits.ANALYTIC_BUDGET:g} (this one's shapes are "
            "found by Embree, in float32)")


def make_kernel(settings: Settings, scene: mi.Scene, sensor: Any, seed: int,
                spp: int) -> Kernel:
    """The kernel of one render of ``scene`` through ``sensor``.

    Raises:
        ValueError: double precision on a scene whose shapes need Embree.
    """
    real = reals(settings.precision)
    t = SceneTables(scene, settings.planes)
    if real.double:
        if (why := analytic_refusal(t)) is not None:
            raise ValueError(why)
        t.widen(real)
    flags = mi.RayFlags.Minimal | mi.RayFlags.DetachShape
    if t.any_checker:
        flags |= mi.RayFlags.UV
    light_table = (t.light_table() if t.n_lights > limits.UNROLL_LIGHTS or t.sets else None)
    table_kinds = (False, False, False)
    if light_table is not None:  # which light types the table loop must trace
        kinds = np.array(light_table[2], dtype=np.uint32)
        inverse_square = bool(np.array(light_table[3], dtype=np.uint32).any())
        table_kinds = (bool(kinds.any()), not bool(kinds.all()), inverse_square)
    geometry_grad = any(dr.grad_enabled(s.centre, s.radius) for s in t.spheres) or any(
        dr.grad_enabled(f.normal, f.h) for f in t.flat_primitives)
    bounds = {}
    if settings.cutoff > 0:
        bounds = {"radiance_bound": t.largest_radiance(), "gain": t.largest_gain()}
    return Kernel(scene, t, Camera(sensor), dr.opaque(mi.UInt32, seed), int(spp), settings,
                  settings.max_depth, t.background_radiance(), flags, light_table, table_kinds,
                  geometry_grad, real=real, **bounds)
