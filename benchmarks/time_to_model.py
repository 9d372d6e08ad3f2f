"""Time to a trained model (issue 13): wall-clock of the embedded default training
(`python -m acoid_jax.train`'s config, `train.default_config()`) until its validation
plateau, for several speed settings, one after the other in one process.

    python benchmarks/time_to_model.py [--settings off@32 16,20,24,28@8] [--data DIR]

A setting is BUCKETS@MICROBATCH (`train.buckets`, `train.microbatch`). Each run trains
the default's step budget on the default's dataset (simulated and cached where missing,
or --data) and evaluates on validation every `train.eval_every` steps. The plateau is
`diagnostics.plateau_step` (the first evaluation no later one beats by more than 0.5
points of validation node accuracy); its time is the run's wall clock at that
evaluation (`time_s` of the training log: evaluations and the first step's compilation
included, the data loading not). Also reported: the wall time of the whole budget and
the final validation node accuracy and retrieval AUC, so a faster setting that learns
worse shows it. XLA's persistent compile cache is not switched on (cold compiles count,
as on a user's first run). Run it on a quiet machine: it measures wall time.
Results: benchmarks/results/time_to_model.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from acoid_jax import config as config_lib
from acoid_jax import diagnostics, pipeline, train, training
from benchmarks import machine_info


def run(cfg, splits, setting: str) -> dict:
    caps, _, mb = setting.partition("@")
    cfg = config_lib.apply_overrides(
        cfg, ["--train.buckets", caps or "off", "--train.microbatch", mb or "32"]
    )
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        res = training.train(cfg, splits["train"], splits["val"], Path(out), quiet=True)
        wall = time.perf_counter() - t0
    evals = [r for r in res.history if "val_node_acc" in r]
    step = diagnostics.plateau_step(evals)
    at = next(r for r in evals if r["step"] == step)
    last = evals[-1]
    return {
        "setting": setting,
        "steps": res.step,
        "plateau_step": step,
        "plateau_s": at["time_s"],
        "budget_s": wall,
        "val_node_acc_at_plateau": at["val_node_acc"],
        "val_node_acc": last["val_node_acc"],
        "val_retrieval_auc": last["val_retrieval_auc"],
        "curve": [(r["step"], r["time_s"], r["val_node_acc"]) for r in evals],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--settings", nargs="+", default=["off@32", "16,20,24,28@8"])
    ap.add_argument("--data", help="a dataset folder instead of the default's own")
    ap.add_argument("--out", default="benchmarks/results/time_to_model.json")
    args = ap.parse_args(argv)
    cfg = train.default_config()
    splits = pipeline.splits(cfg, args.data, ("train", "val"))
    info = machine_info(train_pairs=splits["train"].size, val_pairs=splits["val"].size,
                        steps=cfg.train.steps, eval_every=cfg.train.eval_every)  # fmt: skip
    print(json.dumps(info), flush=True)
    rows = []
    for setting in args.settings:
        row = run(cfg, splits, setting)
        rows.append(row)
        base = rows[0]
        print(
            f"{setting:>16s}: plateau at step {row['plateau_step']} after {row['plateau_s']:.0f} s"
            f" ({base['plateau_s'] / row['plateau_s']:.2f}x faster than {base['setting']});"
            f" {row['steps']} steps in {row['budget_s']:.0f} s"
            f" ({base['budget_s'] / row['budget_s']:.2f}x); final val node acc"
            f" {row['val_node_acc']:.4f}, AUC {row['val_retrieval_auc']:.4f}",
            flush=True,
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**info, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
