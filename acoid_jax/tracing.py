"""Trace counters: how often a jitted program was traced (its Python body run).

JAX runs a jitted function's Python body once per trace, not per call, so a counter
bumped inside it counts compilations: the tests that say "compiled once" (no retrace per
batch, budget or τ) read these. One registry for every program of the package, keyed by
a name and, where a module keeps one program per config, that config. Pure Python.
"""

from __future__ import annotations

import collections
from collections.abc import Hashable

_COUNTS: collections.Counter = collections.Counter()


def count(key: Hashable) -> None:
    """Call inside a jitted function's body: one more trace of program `key`."""
    _COUNTS[key] += 1


def traces(key: Hashable) -> int:
    """How often program `key` was traced so far (0 if never)."""
    return _COUNTS[key]


def total(name: str) -> int:
    """Traces of every program whose key is `name` or a tuple starting with `name`."""
    return sum(
        n for k, n in _COUNTS.items() if k == name or (isinstance(k, tuple) and k[:1] == (name,))
    )
