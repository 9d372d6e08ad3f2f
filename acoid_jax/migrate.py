"""Configs of older checkpoints, read with the meaning they were trained with.

An option added after a checkpoint was written takes, for that checkpoint, the value
that reproduces how it was trained, not today's default. Evaluation
(`evaluate.load_checkpoint`) and `train --resume` (`train.check_resume`) both read a
checkpoint's config through `config`, so a run folder means the same thing to both.
"""

from __future__ import annotations

import dataclasses

from acoid_jax import config as config_lib

# option of [model] -> its value in checkpoints written before the option existed
MODEL_DEFAULTS_BEFORE = {
    "distance_scale": 1.0,  # distances were fed in metres
    "last_activation": True,  # every layer, the last included, had the activation
}


def config(meta_config: dict) -> config_lib.Config:
    """The Config of a checkpoint's metadata "config" dict, migrated (see module doc).

    Raises KeyError / TypeError / ValueError on a malformed dict (callers turn them into
    a CheckpointError naming the file)."""
    cfg = config_lib.from_dict(meta_config)
    saved = meta_config.get("model", {})
    missing = {k: v for k, v in MODEL_DEFAULTS_BEFORE.items() if k not in saved}
    if missing:
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **missing))
    return cfg
