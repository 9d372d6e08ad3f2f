"""Checkpoints: params + optimizer state + step + config, written atomically.

One ``.npz`` holds every leaf under its tree path ("params/layers/0/spat/w_q"), and a
JSON string with the step, the config and the dataset manifest hash. The tree
structure is rebuilt from a template (never pickled). The file is written to a
temporary name in the same folder, flushed, then renamed, so a checkpoint name always
means a complete checkpoint, even if the process is killed mid-write.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

_META = "__meta__"


class CheckpointError(Exception):
    """A missing, corrupt or mismatched checkpoint; the message names the file."""


def _key_str(entry) -> str:
    for attr in ("key", "idx", "name"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def flatten(tree: Any, prefix: str) -> dict[str, np.ndarray]:
    """{path: array} for every leaf of `tree`; typed PRNG keys stored as key data."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = "/".join([prefix, *(_key_str(p) for p in path)])
        if jax.dtypes.issubdtype(getattr(leaf, "dtype", None), jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        arr = np.asarray(leaf)
        if arr.dtype.name == "bfloat16":
            raise CheckpointError(f"{name}: bfloat16 leaves are not supported; cast to float32")
        out[name] = arr
    return out


def unflatten(template: Any, arrays: dict[str, np.ndarray], prefix: str, source: str) -> Any:
    """Rebuild `template`'s structure from `arrays`, checking every shape and dtype."""
    leaves = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(template)[0]:
        name = "/".join([prefix, *(_key_str(p) for p in path)])
        if name not in arrays:
            raise CheckpointError(f"{source}: missing entry {name!r} (different model config?)")
        arr = arrays[name]
        want = np.shape(leaf)
        if arr.shape != want:
            raise CheckpointError(f"{source}: {name} has shape {arr.shape}, expected {want}")
        dtype = np.asarray(leaf).dtype
        if arr.dtype != dtype and not np.can_cast(arr.dtype, dtype, "same_kind"):
            raise CheckpointError(f"{source}: {name} has dtype {arr.dtype}, expected {dtype}")
        leaves.append(arr.astype(dtype, copy=False))
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), leaves)


def save(path: str | Path, trees: dict[str, Any], meta: dict[str, Any]) -> Path:
    """Write {name: pytree} and JSON-able `meta` to `path` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {}
    for name, tree in trees.items():
        arrays.update(flatten(tree, name))
    arrays[_META] = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), np.uint8)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def read(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """All arrays and the meta of a checkpoint, without rebuilding trees."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise ValueError("a single array, not an .npz archive")
            arrays = {k: data[k] for k in data.files}
    except IsADirectoryError:
        raise CheckpointError(f"checkpoint {path} is a folder, not a file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise CheckpointError(f"checkpoint {path} is corrupt or not a checkpoint: {err}") from None
    except Exception as err:  # zlib, struct, KeyError...: a damaged archive all the same
        raise CheckpointError(
            f"checkpoint {path} is corrupt or not a checkpoint: {type(err).__name__}: {err}"
        ) from None
    if _META not in arrays:
        raise CheckpointError(f"checkpoint {path} has no metadata (not written by acoid_jax?)")
    try:
        meta = json.loads(arrays.pop(_META).tobytes().decode())
    except ValueError as err:  # JSON and UTF-8 errors
        raise CheckpointError(f"checkpoint {path} has corrupt metadata: {err}") from None
    if (
        not isinstance(meta, dict)
        or not isinstance(meta.get("step"), int)
        or isinstance(meta.get("step"), bool)
        or meta["step"] < 0
        or not isinstance(meta.get("config"), dict)
    ):
        raise CheckpointError(f"checkpoint {path} has malformed metadata (no step or config)")
    return arrays, meta


def restore(path: str | Path, templates: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Load {name: pytree} shaped like `templates`, and the meta."""
    arrays, meta = read(path)
    trees = {name: unflatten(t, arrays, name, str(path)) for name, t in templates.items()}
    return trees, meta
