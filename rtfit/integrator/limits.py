"""The integrator's numeric rules and size limits, each defined once.

Modules read them as ``limits.NAME`` at call time, so that a benchmark may change
one for a process.
"""

from __future__ import annotations

from rtfit import scene

#: Secondary-ray origins move RAY_EPSILON × the hit's scale along the normal.
RAY_EPSILON = 2.0**-16
#: ``ray_offset="mitsuba"``: Mitsuba's own spawn_ray rule, (1 + max|p|) × 1500 × 2⁻²⁴.
MITSUBA_RAY_EPSILON = 1500 * 2.0**-24
#: Shadow rays to a point light end this fraction of their length short of it.
SHADOW_EPSILON = 2.0**-13
#: The deepest ``max_depth`` (the scene format's limit).
MAX_DEPTH = scene.MAX_DEPTH
#: Analytic intersection up to this cost (a sphere costs 1, a flat face 2.5); Embree beyond.
ANALYTIC_BUDGET = 64.0
COST = {"sphere": 1.0, "quad": 2.5, "disk": 2.5, "triangle": 2.5}
#: Lights unrolled into the kernel up to this count; a table loop beyond.
UNROLL_LIGHTS = 8
#: Beyond this many lights a pixel's lights are split over several lanes (at most
#: MAX_LIGHT_CHUNKS), each shading its share of the light table.
LIGHTS_PER_LANE = 4096
MAX_LIGHT_CHUNKS = 256
#: Warn when a sample's ray tree can exceed this many rays.
TREE_WARN_RAYS = 2**16
#: Pieces: renders of more samples than this are split into bands of rows ...
SINGLE_PIECE_SAMPLES = 2**20
#: ... each aiming at this many seconds; a pixel's samples run in passes of at most:
PIECE_SECONDS = 0.25
PASS_SAMPLES = 4096
#: Derivative renders hold each depth level's rays in memory (about 200 bytes each).
MAX_LEVEL_RAYS = 2**26

#: Guards divisions by a quantity that can be exactly 0.
TINY = 1e-30
#: "No primitive" in a primitive-index array.
NONE = 0xFFFFFFFF
