"""Vectorised JSON text for arrays of numbers, byte for byte what ``json.dumps`` writes.

On this project's machines Python's ``float.__repr__`` costs about 1 us a number, and
the logs hold millions of them, so the bulk numeric fields are formatted with NumPy
integer arithmetic instead: each number becomes a fixed-width row of ASCII digits,
padded with spaces, and the spaces are removed at the end (no template text here holds
a space). For a float already rounded to ``d`` decimals (``np.round(x, d)``, d <= 4) and
below 1e12 in magnitude, the digits of round(x * 10^d) with trailing fractional zeros
dropped (at least one kept) are exactly its shortest round-trip repr, which is what the
json module writes; ints are written as ``int.__repr__`` does. Larger magnitudes and
non-finite values make ``cells`` return None, and callers fall back to ``json.dumps``.
"""

from __future__ import annotations

import numpy as np

_SPACE, _ZERO, _MINUS, _DOT = 32, 48, 45, 46
_LIMIT = 10**12


def cells(x: np.ndarray, decimals: int | None = None) -> np.ndarray | None:
    """uint8[n, w]: the JSON text of each value of the 1-D ``x``, space-padded.

    ``decimals=None``: ``x`` holds integers. Otherwise ``x`` are floats already rounded
    to ``decimals`` places. None when a value is out of the exact range (or not finite)."""
    x = np.asarray(x)
    n = len(x)
    if decimals is None:
        a = np.abs(x.astype(np.int64))
        neg = x < 0
        d = 0
    else:
        if decimals > 4 or not np.all(np.isfinite(x)):  # repr turns to 1e-05 below 1e-4
            return None
        scale = 10.0**decimals
        k = np.rint(x * scale)
        if n and np.max(np.abs(k)) >= _LIMIT:
            return None
        a = np.abs(k).astype(np.int64)
        neg = np.signbit(x)  # -0.0 is written "-0.0"
        d = decimals
    p10 = 10**d
    ip, fp = (a // p10, a % p10) if d else (a, None)
    top = int(ip.max()) if n else 0
    nd = len(str(top))  # integer digits of the widest value
    width = 1 + nd + (1 + d if d else 0)
    out = np.full((n, width), _SPACE, dtype=np.uint8)
    out[:, 0] = np.where(neg, _MINUS, _SPACE)
    pw = 10 ** np.arange(nd - 1, -1, -1, dtype=np.int64)
    dig = (ip[:, None] // pw) % 10
    show = ip[:, None] >= pw
    show[:, -1] = True
    out[:, 1 : 1 + nd] = np.where(show, _ZERO + dig, _SPACE)
    if d:
        out[:, 1 + nd] = _DOT
        pf = 10 ** np.arange(d - 1, -1, -1, dtype=np.int64)
        fdig = (fp[:, None] // pf) % 10
        fshow = (fp[:, None] % (pf * 10)) != 0  # a nonzero digit here or further right
        fshow[:, 0] = True
        out[:, 2 + nd :] = np.where(fshow, _ZERO + fdig, _SPACE)
    return out


def rows(parts: list, n: int) -> np.ndarray:
    """uint8[n, L]: row i = the concatenation of ``parts`` (bytes, the same on every row,
    or uint8[n, w] cells) followed by a comma."""
    parts = [*parts, b","]
    widths = [len(p) if isinstance(p, bytes) else p.shape[1] for p in parts]
    out = np.empty((n, sum(widths)), dtype=np.uint8)
    at = 0
    for p, w in zip(parts, widths, strict=True):
        out[:, at : at + w] = np.frombuffer(p, dtype=np.uint8) if isinstance(p, bytes) else p
        at += w
    return out


def join(block: np.ndarray) -> bytes:
    """Rows of ``rows`` (or a contiguous slice of them) -> "r0,r1,...,rn" without padding."""
    text = block.tobytes().replace(b" ", b"")
    return text[:-1]


def array_1d(x: np.ndarray, decimals: int | None = None) -> np.ndarray | None:
    """Rows of ``rows`` for a flat JSON array ``[x0,x1,...]`` (one row per value)."""
    c = cells(x, decimals)
    return None if c is None else rows([c], len(x))


def array_2d(x: np.ndarray, decimals: int | None = None) -> np.ndarray | None:
    """Rows of ``rows`` for a nested JSON array ``[[..],[..]]`` (one row per row of x)."""
    n, m = x.shape
    cols = [cells(x[:, j], decimals) for j in range(m)]
    if any(c is None for c in cols):
        return None
    parts: list = [b"["]
    for j, c in enumerate(cols):
        parts += [c, b"," if j < m - 1 else b"]"]
    return rows(parts, n)
