"""The pinhole camera and the sample pattern within a pixel.

Camera rays start at the eye and pass through image positions (x, y) ∈ [0, W] × [0, H]:
d = normalize(forward + (2x/W − 1)·tan·right + (1 − 2y/H)·tan·(H/W)·up), tan the
tangent of half the horizontal field of view, evaluated in float64 and rounded to
float32 (which keeps the horizon rows stable). One sample per pixel passes through
the pixel's centre; more are stratified (:func:`sample_offset`).
"""

from __future__ import annotations

import math
from typing import Any

import drjit as dr
import mitsuba as mi

from rtfit.integrator.tables import columns, opaque


class Camera:
    """Pinhole camera from a Mitsuba perspective sensor, evaluated in float64.

    ``eye``, ``right``, ``up``, ``forward`` and ``tan_x`` are differentiable views of the
    sensor's ``to_world`` and ``x_fov``; :meth:`directions` maps image positions to unit
    directions, computed in float64 and rounded to float32.
    """

    def __init__(self, sensor: mi.Sensor):
        if sensor.class_name() != "PerspectiveCamera":
            raise ValueError(f"the course integrator needs a perspective sensor, "
                             f"not {sensor.class_name()}")
        params = mi.traverse(sensor)
        col0, col1, col2, eye = columns(opaque(params["to_world"].matrix))
        self.eye = mi.Point3f(eye)
        self.right = -dr.normalize(mi.Vector3d(col0))
        self.up = dr.normalize(mi.Vector3d(col1))
        self.forward = dr.normalize(mi.Vector3d(col2))
        self.tan_x = dr.tan(mi.Float64(opaque(params["x_fov"])) * (math.pi / 360.0))
        self.width, self.height = (int(v) for v in sensor.film().crop_size())

    def directions(self, x: Any, y: Any, width: int | None = None,
                   height: int | None = None, double: bool = False) -> Any:
        """Unit directions through image positions (x, y) ∈ [0, W] × [0, H] (Float64),
        rounded to float32 unless ``double``."""
        unit = self._unit64(x, y, width or self.width, height or self.height)
        return unit if double else mi.Vector3f(unit)

    def _unit64(self, x: Any, y: Any, width: int, height: int) -> Any:
        tx = self.tan_x
        ty = tx * (height / width)
        # (2x/W − 1)·tan and (1 − 2y/H)·tan, multiplied rather than divided: float64
        # keeps them exact to far below float32's ulp.
        a = dr.fma(mi.Float64(x), 2.0 / width, -1.0) * tx
        b = dr.fma(mi.Float64(y), -2.0 / height, 1.0) * ty
        return dr.normalize(self.forward + a * self.right + b * self.up)

    def differentials(self, pixel: Any, sub: Any, spp: int, seed: Any,
                      spacing: float) -> tuple[Any, Any]:
        """How the direction of sample ``sub`` of ``pixel`` changes over ``spacing`` pixels
        along x and along y (central differences in float64; detached)."""
        with dr.suspend_grad():
            fx, fy = sample_offset(pixel, sub, spp, seed)
            x = mi.Float64(pixel % self.width) + fx
            y = mi.Float64(pixel // self.width) + fy
            h = 0.5 * spacing
            W, H = self.width, self.height
            dx = self._unit64(x + h, y, W, H) - self._unit64(x - h, y, W, H)
            dy = self._unit64(x, y + h, W, H) - self._unit64(x, y - h, W, H)
            return mi.Vector3f(dx), mi.Vector3f(dy)

    def ray(self, pixel: Any, sub: Any, spp: int, seed: Any,
            shift: Any = None, double: bool = False) -> tuple[Any, Any]:
        """Ray of sample ``sub`` of ``pixel`` (``shift``: :func:`pixel_shift`, if known),
        in float32, or float64 where ``double``."""
        fx, fy = sample_offset(pixel, sub, spp, seed, shift)
        x = mi.Float64(pixel % self.width) + fx
        y = mi.Float64(pixel // self.width) + fy
        d = self.directions(x, y, double=double)
        eye = mi.Point3d(self.eye) if double else self.eye
        return dr.zeros(type(eye), dr.width(d)) + eye, d


def _coprime_step(n: int) -> int:
    for p in (3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47):
        if math.gcd(p, n) == 1:
            return p % n or 1
    return 1


def unit_float(bits: Any) -> Any:
    """A float in [0, 1) from the top 24 bits of a UInt32."""
    return mi.Float(bits >> 8) * (1.0 / 16777216.0)


def pixel_shift(pixel: Any, spp: int, seed: Any) -> Any:
    """The per-pixel part of :func:`sample_offset`'s pattern (computed once per pixel)."""
    if spp == 1:
        return None
    k = math.isqrt(spp)
    if k * k == spp:
        return mi.sample_tea_32(pixel, seed ^ 0x51ED270B)
    return mi.sample_tea_32(pixel, seed)[0] % spp


def sample_offset(pixel: Any, sub: Any, spp: int, seed: Any,
                  shift: Any = None) -> tuple[Any, Any]:
    """Position (x, y) ∈ [0, 1)² of sample ``sub`` within pixel ``pixel``.

    One sample: the pixel centre. A square count k²: one sample in each cell of the
    k×k grid, multi-jittered (the x and y positions also fall into k² distinct
    strata each). Otherwise Latin-hypercube strata (x stratum s, y stratum a
    permutation of s), jittered.
    The jitter is a hash of (pixel, sample, seed), so any split of a render into
    pieces gives the same positions. ``shift`` is :func:`pixel_shift` of the pixel, if
    the caller has it already.
    """
    if spp == 1:
        return mi.Float64(0.5), mi.Float64(0.5)
    if shift is None:
        shift = pixel_shift(pixel, spp, seed)
    jx, jy = mi.sample_tea_32(pixel, sub ^ (seed * 0x9E3779B9))
    fx, fy = mi.Float64(unit_float(jx)), mi.Float64(unit_float(jy))
    k = math.isqrt(spp)
    if k * k == spp:
        # One sample in each cell of the k×k grid, and the k² x (and y) positions in
        # distinct 1/k² strata (correlated multi-jittered, Kensler 2013): cell column sx
        # holds x strata sx·k + (sy + a) mod k, a a per-pixel shift (likewise for y).
        sx, sy = sub % k, sub // k
        cell = 1.0 / k
        x = (mi.Float64(sx) + (mi.Float64((sy + shift[1]) % k) + fx) * cell) * cell
        y = (mi.Float64(sy) + (mi.Float64((sx + shift[0]) % k) + fy) * cell) * cell
        return x, y
    step = _coprime_step(spp)
    sy = mi.UInt32((mi.UInt64(sub) * step + mi.UInt64(shift)) % spp)
    return (mi.Float64(sub) + fx) * (1.0 / spp), (mi.Float64(sy) + fy) * (1.0 / spp)
