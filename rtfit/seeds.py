"""Every seed rtfit derives from a run's seed, from one plan: (purpose, index) → 32 bits.

A run's seed ``s`` (a fit's ``seed`` option) becomes its ``base`` = :func:`run_base` (s)
= s · :data:`RUN_MULTIPLIER` mod 2³², which keeps 0 and spreads nearby seeds far
apart, so that fits whose seeds differ by less than :data:`DISTINCT_RUNS` share no
render's seed: each is an independent trial. A purpose owns a block of offsets from
``base``; its ``index``-th render takes ``(base + start + stride · index) mod 2³²``:

===============  ==========  ==========  ======  =============================================
purpose          start       indices     stride  the renders
===============  ==========  ==========  ======  =============================================
pattern          0           0..99       1       a fit's sample patterns (``patterns``, the
                                                 noise check's second)
valley           100         0..99       1       the valley search's judge patterns
                                                 (``valley_patterns``)
compare-course   0           0..999999   1       a comparison's course batches
compare-stock    1_000_003   0..999999   1       its stock batches (and experiments)
===============  ==========  ==========  ======  =============================================

The blocks of one group (a fit: pattern, valley; a comparison:
compare-course, compare-stock) are disjoint by construction, which this module
asserts when imported: two renders of one run never share a seed unless they are
the same render. A block of stride 1 is consecutive, so a model whose first pattern
is ``seed(purpose, 0, base)`` renders ``seed(purpose, k, base)`` as its pattern k.
The options that count renders (``FitOptions.patterns``, ``valley_patterns``,
a comparison's batches) are bounded within their block's indices.
"""

from __future__ import annotations

from typing import NamedTuple

SEED_RANGE = 2**32  # renders take 32-bit seeds
#: An odd multiplier (a bijection of the 32-bit seeds) near 2³² over the golden ratio.
RUN_MULTIPLIER = 0x9E3779B1
#: Runs whose seeds differ by less than this get bases at least :data:`RUN_SPAN` apart.
DISTINCT_RUNS = 2**20


class Block(NamedTuple):
    """Offsets ``start + stride · index`` for ``index`` in ``0..size-1``."""

    start: int
    size: int
    stride: int = 1

    def offsets(self) -> range:
        return range(self.start, self.start + self.stride * self.size, self.stride)


PLAN: dict[str, Block] = {
    "pattern": Block(0, 100),
    "valley": Block(100, 100),
    "compare-course": Block(0, 1_000_000),
    "compare-stock": Block(1_000_003, 1_000_000),
}
#: Purposes whose seeds meet within one run.
GROUPS = {"fit": ("pattern", "valley"), "compare": ("compare-course", "compare-stock")}
#: The offsets one fit's blocks span from its base.
RUN_SPAN = max(PLAN[p].offsets()[-1] for p in GROUPS["fit"]) + 1


def run_base(seed: int) -> int:
    """The base of the run whose seed is ``seed``: ``seed · RUN_MULTIPLIER mod 2³²``.

    Examples:
        >>> run_base(0), run_base(1)
        (0, 2654435761)
    """
    return (int(seed) * RUN_MULTIPLIER) % SEED_RANGE


def seed(purpose: str, index: int = 0, base: int = 0) -> int:
    """The 32-bit seed of render ``index`` of ``purpose`` in a run whose seed is ``base``.

    Examples:
        >>> seed("pattern", 1, base=7), seed("valley", 0, base=7)
        (8, 107)

    Raises:
        ValueError: an unknown purpose, or an index outside its block.
    """
    block = PLAN.get(purpose)
    if block is None:
        raise ValueError(f"no seed purpose {purpose!r}; purposes: {', '.join(PLAN)}")
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < block.size:
        raise ValueError(f"{purpose} seed index must be 0..{block.size - 1}, not {index!r}")
    return (int(base) + block.start + block.stride * index) % SEED_RANGE


def _disjoint() -> None:
    """Within a group the blocks do not overlap."""
    for group, purposes in GROUPS.items():
        spans = sorted((PLAN[p].start, PLAN[p].offsets()[-1], p) for p in purposes)
        for (_, end, a), (start, _, b) in zip(spans, spans[1:], strict=False):
            assert end < start, f"seed blocks {a} and {b} of {group} overlap"
        assert spans[-1][1] < SEED_RANGE, f"seed blocks of {group} wrap around"


_disjoint()
