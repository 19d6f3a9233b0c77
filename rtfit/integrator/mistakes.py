"""The catalogue of common mistakes in a course ray tracer's ``traceRec``.

Each mistake is a variant of one of the course rules, named by a stable kebab-case id,
with a line a student understands and the function of :mod:`rtfit.integrator.rules`
it alters (:attr:`Mistake.rule`); that function holds its branch, under ``if ID in
mistakes``, beside the correct rule. The plugin property ``mistakes`` (a space-separated
list of ids; ``Renderer(..., mistakes=(...))`` and ``render(..., mistakes=...)`` from
Python) switches them on for a render. The rules read them while the kernel is traced,
in Python, so a render without mistakes traces exactly the correct rules.

Primal renders only, and only with deterministic branching (a student's ``traceRec``
follows both rays at glass): derivative renders and ``branching="stochastic"`` refuse
settings with mistakes. The Schlick mistakes alter Schlick's F and need
``fresnel="schlick"``.

A refracted direction computed from a negative g² (``no-tir``) is, in C++, made of
``std::sqrt`` of a negative number: NaN. A ray with a NaN direction meets nothing
(every comparison with NaN is false), so it sees the background; rtfit ends such a ray
at once with its weight times the background. With exact Fresnel the NaN g also makes
F NaN, and the pixel NaN, as in C++.

With ``normal-not-flipped`` Schlick's F reaches 32 inside glass, and the weights F and
1 − F grow by up to 32× per level with opposite signs: a float32 render is rounding
noise at many glass pixels beyond depth 2, where the C++ program's double is not.
The plugin's ``precision="double"`` renders such a mistake in float64 (primal renders of
analytic scenes), which :mod:`rtfit.diagnosis` uses for it and its pairs.

The C++ reference program implements each mistake independently: built with
``-DRTFIT_MISTAKES`` (``rtfit.reference.build(mistakes=True)``), it accepts
``--mistake ID`` once per mistake (reference/README.md); tests/test_mistakes.py
requires the two to agree.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass


@dataclass(frozen=True)
class Mistake:
    """One mistake: its id, what a student reads, and the rule it alters."""

    id: str
    description: str
    rule: str  # the function of rtfit.integrator.rules whose branch it is


CATALOGUE: tuple[Mistake, ...] = (
    Mistake("eta-not-inverted",
            "the index is not inverted (eta instead of 1/eta) when the ray leaves the glass",
            "glass_rule"),
    Mistake("normal-not-flipped",
            "the normal is not flipped (N instead of -N) for rays inside the glass",
            "glass_rule"),
    Mistake("no-tir",
            "no total-internal-reflection branch: the refracted ray is traced even when "
            "g^2 < 0 (its direction is NaN, so it sees the background)",
            "glass_rule"),
    Mistake("fresnel-swapped",
            "reflection weighted by (1 - F) and refraction by F",
            "children"),
    Mistake("no-one-minus-f",
            "the refracted ray is weighted by 1 instead of (1 - F)",
            "children"),
    Mistake("schlick-wrong-cosine",
            "Schlick's F uses the transmitted cosine g/n instead of the incident cosine c",
            "glass_rule"),
    Mistake("schlick-wrong-r0",
            "Schlick's r0 = (n - 1)/(n + 1), not squared",
            "glass_rule"),
    Mistake("mirror-sign",
            "the mirror direction d + 2(d.N)N instead of d - 2(d.N)N",
            "mirror_rule"),
    Mistake("depth-off-by-one",
            "the recursion goes one level deeper than max_depth",
            "depth_limit"),
    Mistake("glass-no-shadow",
            "glass casts no shadow: shadow rays pass through glass",
            "local_illumination"),
    Mistake("shadow-transmits",
            "shadow rays pass through glass and mirrors, attenuated instead of blocked: "
            "by 1 - F at each glass surface they cross (Schlick's F at the shadow ray's "
            "cosine |d.N|, the ray not bent) and by a mirror's kr, so a coloured mirror "
            "casts a coloured shadow",
            "local_illumination"),
    Mistake("ray-offset-missing",
            "secondary rays start exactly at the hit, not offset along the normal: they "
            "can meet the surface they leave (acne)",
            "offset_rule"),
    Mistake("ambient-per-light",
            "the ambient term is added once per light instead of once",
            "local_illumination"),
    Mistake("falloff-distance",
            "an inverse_square light is divided by the distance, not its square",
            "local_illumination"),
    Mistake("camera-handedness",
            "the camera's right vector is up x f instead of f x up: the image is mirrored",
            "camera_rule"),
    Mistake("fov-axis",
            "fovy is used as the horizontal field of view",
            "camera_rule"),
)
BY_ID: dict[str, Mistake] = {m.id: m for m in CATALOGUE}
IDS: tuple[str, ...] = tuple(BY_ID)
#: Mistakes that alter Schlick's approximation (they need fresnel="schlick").
SCHLICK = frozenset({"schlick-wrong-cosine", "schlick-wrong-r0"})
#: Mistakes whose effect depends on how each hit rounds: a float64 program shows them at
#: other pixels than rtfit's float32, so a diagnosis judges them by the pattern of the
#: pixels they change (alone, or where the image differs from another mistake's render).
BY_PATTERN = frozenset({"ray-offset-missing"})
#: Mistakes that alter the camera rays (the pixels where they meet a surface).
CAMERA = frozenset(m.id for m in CATALOGUE if m.rule == "camera_rule")
#: Mistakes that alter how the glass rule orients, refracts and weighs.
GLASS = frozenset(m.id for m in CATALOGUE if m.rule == "glass_rule")


def parse(value: str | Iterable[str] | None, error: type[Exception] = ValueError
          ) -> frozenset[str]:
    """The ids of ``value`` (a space-separated string, or strings), checked against
    the catalogue; ``error`` with one line naming the valid ids for an unknown one.

    Examples:
        >>> sorted(parse("no-tir mirror-sign"))
        ['mirror-sign', 'no-tir']
        >>> parse(["no-such-mistake"])
        Traceback (most recent call last):
        ...
        ValueError: unknown mistake 'no-such-mistake'; valid: eta-not-inverted, ...
    """
    if value is None:
        return frozenset()
    items = value.split() if isinstance(value, str) else list(value)
    for item in items:
        if not isinstance(item, str) or item not in BY_ID:
            raise error(f"unknown mistake {item!r}; valid: {', '.join(IDS)}")
    return frozenset(items)
