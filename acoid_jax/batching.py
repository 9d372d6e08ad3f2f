"""Fixed-shape batches over a split: the one padding rule of every host loop.

Every compiled program over pairs (embedding, evaluation, the baselines' protocol) sees
batches of one static size, so it compiles once; the last batch of a split is padded by
repeating the split's last pair, and a mask says which entries are real. Host side
(NumPy), no JAX.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import NamedTuple

import numpy as np


class Chunk(NamedTuple):
    """One batch of a split of n pairs.

    index: [batch] int  pair indices; past the end of the split, the last pair again
    real:  [batch] bool True on real entries, False on the padding
    """

    index: np.ndarray
    real: np.ndarray


def padded_chunks(n: int, batch: int) -> Iterator[Chunk]:
    """Consecutive `Chunk`s of `batch` entries covering pairs 0 .. n-1 (n >= 1)."""
    if n < 1 or batch < 1:
        raise ValueError(f"need n >= 1 and batch >= 1, got n={n}, batch={batch}")
    for start in range(0, n, batch):
        pos = np.arange(start, start + batch)
        yield Chunk(np.minimum(pos, n - 1), pos < n)
