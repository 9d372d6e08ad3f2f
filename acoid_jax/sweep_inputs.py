"""Host-side inputs of the sweep and evaluate commands: precomputed embeddings and specs.

* `load_embeddings(path)` / `embeddings_from_arrays(**arrays)`: an .npz of per-pair
  embeddings (the arrays of `ARRAY_NAMES`: ego_m [P,O,D], ego_mask [P,O], ego_z [P,D],
  ego_obj [P,O] and the same with the col_ prefix), checked, as a batched PairEmbeddings;
* `parse_budgets('1:32')`, `parse_policies('all')`: the command-line specs.

NumPy and file I/O only; every problem is one ValueError message (the commands turn it
into a user error). The pure sweep core (`acoid_jax.sweep`) never imports this module.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from acoid_jax.sharing import POLICIES, Embeddings, PairEmbeddings

ARRAY_NAMES = tuple(f"{s}_{f}" for s in ("ego", "col") for f in ("m", "mask", "z", "obj"))


def embeddings_from_arrays(
    ego_m, ego_mask, ego_z, ego_obj, col_m, col_mask, col_z, col_obj
) -> PairEmbeddings:
    """Validate host arrays `m [P,O,D]`, `mask [P,O]`, `z [P,D]`, `obj [P,O]` per side and
    return a batched PairEmbeddings. Raises ValueError with one clear message."""
    sides = []
    for name, (m, mask, z, obj) in (
        ("ego", (ego_m, ego_mask, ego_z, ego_obj)),
        ("col", (col_m, col_mask, col_z, col_obj)),
    ):
        m, mask, z, obj = (np.asarray(x) for x in (m, mask, z, obj))
        if m.ndim != 3:
            raise ValueError(f"{name}_m must be [P, O, D], got shape {m.shape}")
        p, o, d = m.shape
        for arr, nm, shape in ((mask, "mask", (p, o)), (z, "z", (p, d)), (obj, "obj", (p, o))):
            if arr.shape != shape:
                raise ValueError(f"{name}_{nm} must have shape {shape}, got {arr.shape}")
        if not np.issubdtype(m.dtype, np.floating) or not np.isfinite(m).all():
            raise ValueError(f"{name}_m must be finite floats")
        if not np.isfinite(np.asarray(z, np.float64)).all():
            raise ValueError(f"{name}_z must be finite")
        if not np.issubdtype(obj.dtype, np.integer):
            raise ValueError(f"{name}_obj must be integers (-1 = none), got {obj.dtype}")
        sides.append(
            Embeddings(
                m=jnp.asarray(m, jnp.float32),
                mask=jnp.asarray(mask.astype(bool)),
                z=jnp.asarray(z, jnp.float32),
                obj=jnp.asarray(np.where(mask.astype(bool), obj, -1), jnp.int32),
            )
        )
    ego, col = sides
    if ego.m.shape != col.m.shape:
        raise ValueError(f"ego_m {ego.m.shape} and col_m {col.m.shape} must have equal shapes")
    return PairEmbeddings(ego=ego, col=col)


def load_embeddings(path) -> PairEmbeddings:
    """Read an .npz with the arrays of ARRAY_NAMES; ValueError on anything wrong."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"embeddings file not found: {path}")
    try:
        with np.load(path) as f:
            missing = [n for n in ARRAY_NAMES if n not in f.files]
            if missing:
                raise ValueError(f"{path} lacks arrays {missing} (needs {list(ARRAY_NAMES)})")
            arrays = {n: f[n] for n in ARRAY_NAMES}
    except (OSError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"cannot read {path} as .npz: {e}") from None
    return embeddings_from_arrays(**arrays)


def parse_budgets(spec: str) -> list[int]:
    """'1:32' (inclusive), '1:32:2', '4' or '1,2,4,8' -> a list of non-negative ints."""
    try:
        if ":" in spec:
            parts = [int(x) for x in spec.split(":")]
            if len(parts) not in (2, 3):
                raise ValueError
            lo, hi, step = parts[0], parts[1], parts[2] if len(parts) == 3 else 1
            if step <= 0 or hi < lo:
                raise ValueError
            out = list(range(lo, hi + 1, step))
        else:
            out = [int(x) for x in spec.split(",")]
    except ValueError:
        raise ValueError(
            f"bad budget spec {spec!r}: use '1:32', '1:32:2', '4' or '1,2,4'"
        ) from None
    if not out or min(out) < 0:
        raise ValueError(f"budgets must be non-negative, got {spec!r}")
    return out


def parse_policies(spec: str) -> list[str]:
    """'ours', 'ours,random' or 'all' -> a list of policy names (ValueError otherwise)."""
    pols = list(POLICIES) if spec == "all" else [p.strip() for p in spec.split(",")]
    bad = [p for p in pols if p not in POLICIES]
    if bad or not pols:
        raise ValueError(f"unknown policy {bad}; choose from {POLICIES} or 'all'")
    return pols
