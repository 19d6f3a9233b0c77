"""Primal renders replayed from frozen kernels (``dr.freeze``).

A render builds its :class:`~rtfit.integrator.kernel.Kernel` as always; the kernel's
Python values (sizes, counts, flags, settings, the scene tables' layout) form a key
and its Dr.Jit arrays, with those of the materials and lights its rules read, the
inputs of a frozen function. A key's first render is traced as usual (a render made
once costs no recording), its second is recorded, and later ones launch the recorded
kernels on the new inputs without tracing the loop again. Only scenes whose shapes
the kernel intersects itself are frozen (Embree's scene is no input), and renders
without the weight cut-off (its bounds are read from the scene's values at every
render, so nearly every render would be a new key); a kernel holding a value of an
unknown kind is rendered as usual.
"""

from __future__ import annotations

import dataclasses
import enum
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import drjit as dr
import numpy as np

from rtfit.integrator.kernel import Kernel

#: Keys (kernel layouts) and their frozen functions kept per integrator.
KEEP = 8
#: A layout recorded this many times (its inputs keep changing in ways that need a
#: new trace) renders as usual from then on.
RECORDINGS = 4
#: Mitsuba objects the rules do not read while tracing (the values they stand for are
#: in the kernel): ``Kernel.scene``, ``SceneTables.background``.
_UNREAD = {("Kernel", "scene"), ("SceneTables", "background")}


class Unfreezable(Exception):
    """The kernel holds a value that cannot be an input or part of the key."""


def split(K: Kernel) -> tuple[tuple, list[Any]]:
    """The kernel's key (its Python values, hashable) and its Dr.Jit arrays, in one order."""
    key: list[Any] = []
    arrays: list[Any] = []
    seen: dict[int, int] = {}
    _walk(K, key, arrays, seen)
    return tuple(key), arrays


def _walk(x: Any, key: list, arrays: list, seen: dict[int, int]) -> None:
    if x is None or isinstance(x, (bool, int, float, str, enum.Enum, frozenset, type, np.generic)):
        key.append(x)
    elif dr.is_array_v(x):
        key.append(("array", type(x).__name__))
        arrays.append(x)
    elif isinstance(x, (tuple, list)):
        key.append((type(x).__name__, len(x)))
        for v in x:
            _walk(v, key, arrays, seen)
    elif isinstance(x, dict):
        key.append(("dict", tuple(x)))
        for v in x.values():
            _walk(v, key, arrays, seen)
    elif id(x) in seen:  # an object met before: the same one again
        key.append(("again", seen[id(x)]))
    elif dataclasses.is_dataclass(x) or hasattr(x, "__dict__"):
        seen[id(x)] = len(seen)
        fields = (vars(x) if not dataclasses.is_dataclass(x)
                  else {f.name: getattr(x, f.name) for f in dataclasses.fields(x)})
        key.append((type(x), tuple(fields)))
        for name, v in fields.items():
            if (type(x).__name__, name) in _UNREAD:
                key.append(type(v).__name__)
            else:
                _walk(v, key, arrays, seen)
    else:
        raise Unfreezable(type(x).__name__)


class Freezer:
    """Frozen versions of one render function, by the key of its kernel."""

    def __init__(self, fn: Callable[[Kernel], Any]):
        self._fn = fn
        self._frozen: OrderedDict[tuple, Any] = OrderedDict()
        self._refused: set[tuple] = set()
        self._kernel: Kernel | None = None  # the kernel of the call being traced

    @property
    def recordings(self) -> int:
        """Traces recorded by the frozen functions kept."""
        return sum(f.n_recordings for f in self._frozen.values() if f is not None)

    def __call__(self, K: Kernel) -> Any:
        """``fn(K)``, from the frozen kernels of K's key where it has them."""
        if not K.t.analytic or K.cutoff > 0:
            return self._fn(K)
        try:
            key, arrays = split(K)
        except Unfreezable:
            return self._fn(K)
        if key in self._refused:
            return self._fn(K)
        if key not in self._frozen:  # the key's first render
            self._frozen[key] = None
            if len(self._frozen) > KEEP:
                self._frozen.popitem(last=False)
            return self._fn(K)
        self._frozen.move_to_end(key)
        frozen = self._frozen[key]
        if frozen is None:
            frozen = self._frozen[key] = dr.freeze(self._trace, limit=RECORDINGS,
                                                   warn_after=RECORDINGS + 1)
        self._kernel = K
        try:
            out = frozen(arrays)
        except RuntimeError:  # the trace read an array that is no input: render as usual
            self._refuse(key)
            return self._fn(K)
        finally:
            self._kernel = None
        if frozen.n_recordings >= RECORDINGS:
            self._refuse(key)
        return out

    def _refuse(self, key: tuple) -> None:
        del self._frozen[key]
        self._refused.add(key)

    def _trace(self, arrays: list[Any]) -> Any:
        # The arrays are the kernel's own (updated in place where dr.freeze makes them
        # opaque), so the kernel is traced as it is.
        return self._fn(self._kernel)
