"""Validation study: our model's F1 / BIS on a scenario's validation run under variants.

    python experiments/val_study.py --scenario normal-1 --seeds 0,1 \\
        "base=" "sun=--train.loss sun --train.spread_weight 0" "pool1=--model.pool_ratio 1.0"
    python experiments/val_study.py --data data/cache/normal-2-<hash> --steps 800 \\
        --batch 32 "contrastive=--train.loss contrastive" \\
        "paper=--train.loss paper --train.spread_weight 0"

    python experiments/val_study.py --method gcn_gm --data data/cache/normal-3-<hash> \
        --steps 1600 --batch 32 "base=" "distance=pseudo=distance" "drop0=dropout=0.0"

Each variant is NAME=OVERRIDES (config overrides on top of the Table I settings of
`_common.scenario_config`). The model is trained on the training runs (or on the train
split of a dataset built by `python -m acoid_jax.dataset`, `--data DIR`), and τ, the
metrics and the budget-free diagnostics (node accuracy, retrieval AUC) come from the
validation run (k = 4, R = 3, collaborator -> ego): only the
comparison between variants counts, never the test run — this is how settings are
chosen without tuning on test data. Variants that override `--data.*` rebuild the
dataset. With `--method` a baseline (gcn_gm, dgmc, bdgm), a variant's overrides are
FIELD=VALUE settings of that baseline's Config instead, trained for train.steps with
train.batch and train.lr (the budget ours gets) and scored on the validation run with
random query nodes (the protocol); BDGM's rejection threshold is chosen there too.
Prints one JSON row per (variant, seed) and writes
experiments/results/val_study-SCENARIO.csv.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import _common as C

from acoid_jax import baselines, cli, pipeline
from acoid_jax import config as config_lib


def variants(specs: list[str]) -> dict[str, list[str]]:
    out = {}
    for spec in specs:
        name, _, overrides = spec.partition("=")
        out[name] = overrides.split()
    return out


def baseline_options(name: str, settings: list[str]) -> dict:
    """{field: value} of FIELD=VALUE settings, typed by the baseline Config's defaults."""
    defaults = dataclasses.asdict(baselines.BASELINES[name].Config())
    out = {}
    for item in settings:
        field, _, value = item.partition("=")
        if field not in defaults or not value or isinstance(defaults[field], dict):
            raise SystemExit(f"{name}: expected FIELD=VALUE of {sorted(defaults)}, got {item!r}")
        kind = type(defaults[field])
        try:
            out[field] = _bool(value) if kind is bool else kind(value)
        except ValueError as err:
            raise SystemExit(f"{name}: {field}={value!r}: {err}") from None
    return out


def _bool(value: str) -> bool:
    if value.lower() in ("1", "true", "yes"):
        return True
    if value.lower() in ("0", "false", "no"):
        return False
    raise ValueError("expected true or false")


def baseline_row(name: str, cfg, splits, seed: int, options: dict, out) -> dict:
    """A baseline trained on the train split with `options` (run folder `out`, reused
    when finished), scored on validation."""
    fitted = pipeline.fit(name, cfg, splits, seed=seed, options=options, out=out)
    got = pipeline.score(fitted, cfg, splits, split="val", seed=seed)
    row = {k: got.row()[k] for k in ("precision", "recall", "f1", "bis", "tau")}
    row["node_acc"] = got.diagnostics["node_acc"]
    return row | {"reject_threshold": getattr(fitted.cfg, "reject_threshold", "")}


def main(argv=None) -> int:
    p = C.experiment_parser(__doc__)
    p.add_argument("--scenario", default="normal-1")
    p.add_argument("--data", default=None, help="a built dataset folder (its train / val)")
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--references", action="store_true", help="also score the learning-free cues")
    p.add_argument("--tag", default=None, help="names the CSV (default: the scenario)")
    p.add_argument("--method", default="ours", choices=("ours", *pipeline.BASELINE_NAMES))
    p.add_argument("variant", nargs="+", help="NAME=OVERRIDES, e.g. 'sun=--train.loss sun'")
    args = C.parse(p, argv)
    cli.enable_compile_cache()
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.data:
        args.scenario = Path(args.data).name.rsplit("-", 1)[0]
    base = C.scenario_config(args.scenario, args, logs=work / "logs", cache=work / "cache")
    rows = []
    for name, extra in variants(args.variant).items():
        for seed in [int(s) for s in args.seeds.split(",")]:
            t0 = time.perf_counter()
            if args.method != "ours":
                options = baseline_options(args.method, extra)
                splits = pipeline.splits(base, args.data, ("train", "val"), log=print)
                row = {"variant": name, "overrides": " ".join(extra), "seed": seed}
                run = work / "runs" / "val_study" / f"{args.scenario}-{args.method}-{name}-s{seed}"
                row |= baseline_row(args.method, base, splits, seed, options, run)
                rows.append(row | {"seconds": round(time.perf_counter() - t0, 1)})
                print(json.dumps(rows[-1]), flush=True)
                continue
            cfg = config_lib.apply_overrides(base, [*extra, "--train.seed", str(seed)])
            splits = pipeline.splits(
                cfg, args.data, ("train", "val"), log=lambda s: print("   ", s)
            )
            run = work / "runs" / "val_study" / f"{args.scenario}-{name}-s{seed}"
            # trained without a look at the validation run, then scored on it
            ours = pipeline.fit("ours", cfg, {"train": splits["train"]}, seed=seed, out=run)
            emb = pipeline.embed(ours, cfg, splits, ["val"])
            tau = pipeline.choose_tau(emb, cfg, seed=seed)
            row = {"variant": name, "overrides": " ".join(extra), "seed": seed}
            for pol in ("ours", "ours_ne"):
                got = pipeline.score(emb, cfg, policy=pol, split="val", seed=seed, tau=tau).row()
                row |= {f"{pol}_{k}": got[k] for k in ("f1", "bis")}
            row |= {k: got[k] for k in C.DIAGNOSTICS}
            row["seconds"] = round(time.perf_counter() - t0, 1)
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.references:  # the learning-free cues on the same validation run, for scale
        cfg = config_lib.apply_overrides(base, [])
        splits = pipeline.splits(cfg, args.data, ("val",), log=lambda s: print("   ", s))
        for kind in ("appearance", "appearance_mean"):
            ref = pipeline.Reference(kind)
            got = pipeline.score(ref, cfg, splits, split="val", seed=0).row()
            row = {"variant": ref.name, "overrides": "", "seed": 0}
            row |= {f"ours_{k}": got[k] for k in ("f1", "bis")}
            rows.append(row | {k: got[k] for k in C.DIAGNOSTICS})
            print(json.dumps(rows[-1]), flush=True)
    path = out / f"val_study-{args.tag or args.scenario}.csv"
    C.write_csv(path, rows, list(dict.fromkeys(k for r in rows for k in r)))  # refs: own keys
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
