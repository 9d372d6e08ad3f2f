"""What an evaluation reads: a trained checkpoint and the splits of a built dataset.

* `load_checkpoint(path)` -> (params, config, meta) of a checkpoint file or a training
  run folder, the config of checkpoints written before an option existed migrated to
  what that model was trained with;
* `load_splits(folder, names)` -> the named splits of a dataset folder;
* `load_eval_splits(data, names, meta)` -> the same, checked against a checkpoint
  (feature size, no empty split) and cut to the windows it was trained on (a dataset
  built with longer windows gives their last frames, `last_frames`).

Used by `python -m acoid_jax.evaluate` and `python -m acoid_jax.sweep`, and by the
experiments; every problem is one line for the user (CheckpointError, DataError or
UserError).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from acoid_jax import checkpoint as ckpt_lib
from acoid_jax import config as config_lib
from acoid_jax import data as data_lib
from acoid_jax import graph, migrate, model
from acoid_jax.cli import UserError

CHECKPOINT_NAME = "checkpoint.npz"  # inside a training run folder


def load_checkpoint(path) -> tuple[Any, config_lib.Config, dict]:
    """(params, config, meta) from a checkpoint file or a training run folder.

    Only the "params" tree is read (an "opt_state" beside it is ignored). The model
    config and the feature size come from the checkpoint's metadata. Raises
    `checkpoint.CheckpointError` with a message naming the file.
    """
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    arrays, meta = ckpt_lib.read(path)
    try:
        cfg = migrate.config(meta["config"])  # as `train --resume` reads it
        feat_dim = int(meta["feat_dim"])
    except (KeyError, TypeError, ValueError) as err:
        raise ckpt_lib.CheckpointError(
            f"checkpoint {path} has unusable metadata (config/feat_dim): {err}"
        ) from None
    shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), cfg.model, feat_dim))
    template = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    params = ckpt_lib.unflatten(template, arrays, "params", str(path))
    return jax.tree.map(jnp.asarray, params), cfg, meta


def load_splits(folder, names: Sequence[str]) -> tuple[dict[str, data_lib.PairData], dict]:
    """({name: PairData}, manifest) of a built dataset folder; DataError when missing."""
    folder = Path(folder)
    manifest = data_lib.read_manifest(folder)
    files = manifest.get("splits", {})
    out = {}
    for name in dict.fromkeys(names):
        if name not in files:
            raise data_lib.DataError(
                f"dataset {folder} has no {name!r} split (it has: {', '.join(files) or 'none'})"
            )
        out[name] = data_lib.load_split(folder / files[name])
    return out, manifest


def window_of(splits: Mapping[str, data_lib.PairData]) -> int:
    """T, the frames per window of loaded splits (0 when there are none)."""
    return next((int(d.ego.mask.shape[1]) for d in splits.values()), 0)


def last_frames(splits: Mapping[str, data_lib.PairData], t: int) -> dict[str, data_lib.PairData]:
    """Every split cut to its windows' last `t` frames (`graph.last_frames`: bitwise the
    graphs a dataset built at window t holds)."""
    cut = graph.last_frames
    return {k: d._replace(ego=cut(d.ego, t), collab=cut(d.collab, t)) for k, d in splits.items()}


def load_eval_splits(
    data, names: Sequence[str], meta: Mapping, checkpoint: str = "the checkpoint"
) -> tuple[dict[str, data_lib.PairData], dict]:
    """({name: PairData}, manifest) of dataset folder `data`, checked against a checkpoint's
    `meta`: the same node feature size F, no empty split. Every problem is a user error
    (DataError or UserError: one line, exit 2)."""
    splits, manifest = load_splits(data, names)
    feat = int(meta["feat_dim"])
    for name, d in splits.items():
        if d.ego.feat.shape[-1] != feat:
            raise UserError(
                f"feature size mismatch: checkpoint {checkpoint} was trained on F={feat} "
                f"node features, dataset {data} ({name}) has F={d.ego.feat.shape[-1]} "
                "(built with other data.features?)"
            )
        if d.size == 0:
            raise UserError(f"dataset {data}: the {name!r} split has no pairs")
    if meta.get("manifest_hash") and meta["manifest_hash"] != data_lib.manifest_hash(manifest):
        print("note: this dataset is not the one the checkpoint was trained on", file=sys.stderr)
    trained, have = _trained_window(meta), window_of(splits)
    if trained and have > trained:  # scored on the windows the model was trained on
        print(f"note: dataset {data} holds windows of {have} frames; using the last "
              f"{trained}, the model's data.window", file=sys.stderr)  # fmt: skip
        splits = last_frames(splits, trained)
    return splits, manifest  # shorter windows than trained: the model reads any T


def _trained_window(meta: Mapping) -> int:
    try:
        return int(migrate.config(meta["config"]).data.window)
    except (KeyError, TypeError, ValueError):
        return 0
