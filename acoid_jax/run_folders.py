"""Training run folders that experiments reuse: which training data a run saw, whether a
folder holds a finished run of given settings, and the baselines' resumable folders.

A run is identified by its settings and its training data; the data by its pairs' runs
and steps and a strided sample of their current frames' features and ids (`data_id`:
a rebuilt dataset with other sensor settings differs). A change of the code is not
seen: use another folder.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from acoid_jax import checkpoint, eval_inputs, migrate, stepper
from acoid_jax import config as config_lib
from acoid_jax import data as data_lib


def data_id(train: data_lib.PairData) -> dict:
    """{"train_pairs", "train_digest", "train_sample"} of a training split."""
    digest = hashlib.sha256(np.asarray(train.run).tobytes() + np.asarray(train.step).tobytes())
    sample, every = hashlib.sha256(), max(train.size // 256, 1)
    for g in (train.ego, train.collab):
        sample.update(np.ascontiguousarray(g.feat[::every, -1]).tobytes())
        sample.update(np.ascontiguousarray(g.obj[::every, -1]).tobytes())
    return {
        "train_pairs": train.size,
        "train_digest": digest.hexdigest()[:16],
        "train_sample": sample.hexdigest()[:16],
    }


# [train] settings that do not change what is trained: when to evaluate and checkpoint,
# the wall-clock guard and the output folder
BOOKKEEPING = ("eval_every", "checkpoint_every", "max_minutes", "out")


def _training_differences(saved: config_lib.Config, cfg: config_lib.Config, *ignore) -> list:
    """The [model] and [train] settings (but BOOKKEEPING and `ignore`) in which `saved`
    and `cfg` differ. The other sections do not reach training: its data is identified
    by `data_id`, not by the settings that built it."""
    a, b = config_lib.to_dict(saved), config_lib.to_dict(cfg)
    skip = {("train", k) for k in (*BOOKKEEPING, *ignore)}
    return [
        f"{s}.{k}"
        for s in ("model", "train")
        for k in b[s]
        if (s, k) not in skip and a.get(s, {}).get(k) != b[s][k]
    ]


def _read(out):
    """(the saved config, meta) of `out`'s checkpoint, or the reason there is none."""
    ckpt = Path(out) / stepper.CHECKPOINT
    if not ckpt.is_file():
        return f"no checkpoint in {out}"
    try:
        _, meta = checkpoint.read(ckpt)
        return migrate.config(meta["config"]), meta
    except (checkpoint.CheckpointError, KeyError, TypeError, ValueError) as err:
        return f"{ckpt} is unreadable: {err}"


def _other_data(meta: dict, train: data_lib.PairData) -> str:
    if int(meta.get("feat_dim", -1)) != int(train.ego.feat.shape[-1]):
        return "was trained on another feature size"
    want = data_id(train)
    if any(k in meta and meta[k] != v for k, v in want.items()):
        return "was trained on other data"
    return ""


def ours_status(out, cfg: config_lib.Config, train: data_lib.PairData) -> str:
    """Why the folder `out` does not hold a finished run of ours with config `cfg` on
    `train`, or "" when it does. Compared: the [model] and [train] settings but the
    bookkeeping ones (`BOOKKEEPING`), and the training data (`data_id`). A run written
    before its data was recorded (before 2026-12-15 session 8) is identified by its
    settings alone."""
    got = _read(out)
    if isinstance(got, str):
        return got
    (saved, meta), ckpt = got, Path(out) / stepper.CHECKPOINT
    diff = _training_differences(saved, cfg)
    if diff:
        return f"{ckpt} was trained with another config ({', '.join(diff)} differ)"
    if int(meta.get("step", -1)) < cfg.train.steps:
        return f"{ckpt} stopped at step {meta.get('step')} of {cfg.train.steps}"
    why = _other_data(meta, train)
    return f"{ckpt} {why}" if why else ""


def ours_resume_step(out, cfg: config_lib.Config, train: data_lib.PairData) -> int | None:
    """The step of `out`'s unfinished run of ours that a run of `cfg` on `train` goes on
    from, else None: the same settings and data as `ours_status` compares, train.steps
    aside where neither run has a schedule (train.warmup = 0: the learning rate does
    not depend on the step budget, and a step's batch and dropout depend only on the
    seed and the step), so a 1,600-step run continued to 4,000 is the 4,000-step run."""
    got = _read(out)
    if isinstance(got, str):
        return None
    saved, meta = got
    free = saved.train.warmup == 0 and cfg.train.warmup == 0
    if _training_differences(saved, cfg, *(("steps",) if free else ())):
        return None
    step = int(meta.get("step", -1))
    if not 0 < step < cfg.train.steps or _other_data(meta, train):
        return None
    return step


def finished_ours(out, cfg: config_lib.Config, train: data_lib.PairData):
    """The params of a finished run of ours in `out` (`ours_status`), else None."""
    if ours_status(out, cfg, train):
        return None
    params, _, _ = eval_inputs.load_checkpoint(Path(out))
    return params


def baseline(out, name: str, bcfg, data, how: dict) -> tuple[stepper.Run, bool]:
    """(the run folder `out` of a baseline's training, whether to resume it): a folder
    holding a checkpoint of the same baseline, settings, training data and seed resumes
    (a finished one is loaded, nothing trained), and so does a shorter run of them (the
    baselines' Adam has a constant learning rate and a step's batch and keys depend only
    on the seed and the step: 1,600 steps continued to 6,400 are the 6,400-step run); of
    another run, it is an error. Checkpoints every quarter of the run, 400 steps at most."""
    train = data["train"]
    meta = {
        "baseline": name,
        "config": json.loads(json.dumps(dataclasses.asdict(bcfg))),
        **how,
        **data_id(train),
        "feat_dim": int(train.ego.feat.shape[-1]),
    }
    out, ckpt = Path(out), Path(out) / stepper.CHECKPOINT
    resume = ckpt.is_file()
    if resume:
        saved = {k: v for k, v in checkpoint.read(ckpt)[1].items() if k != "step"}
        saved.setdefault("train_sample", meta["train_sample"])  # folders of 2026-12-15 08:00
        diff = sorted(k for k in meta.keys() | saved.keys() if meta.get(k) != saved.get(k))
        if diff == ["steps"] and int(saved["steps"]) < int(meta["steps"]):
            diff = []  # a shorter run of the same settings: continued
        if diff:
            raise ValueError(
                f"{ckpt} holds another run ({', '.join(diff)} differ); use another out"
            )
    every = max(min(int(how["steps"]) // 4, 400), 1)
    return stepper.Run(out, lambda step: meta | {"step": step}, every), resume
