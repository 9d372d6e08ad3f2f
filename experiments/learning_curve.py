"""Learning curves: validation node accuracy and retrieval AUC of our model against the
training step, beside the learning-free references (raw appearance, its temporal mean).

    python experiments/learning_curve.py --scenarios normal-1 --steps 2000 --eval-every 100
    python experiments/learning_curve.py --data data/cache/normal-1-<hash> --tag n1-scale
    python experiments/learning_curve.py --quick
    python experiments/learning_curve.py --data data/cache/normal-3-<hash> --method gcn_gm \
        --baseline-steps 1600 --batch 32 --eval-every 200 --tag normal-3-gcn_gm

`--method` a baseline (gcn_gm, dgmc, bdgm): its validation node accuracy
(`protocol.node_accuracy`, every collaborator node received) along its own training at
the baselines' steps and lr (`--baseline-steps`, `--baseline-lr`; default the preset's,
as in every experiment), beside the same references; it has no retrieval AUC.

Every point is measured on the validation run only. Writes
experiments/results/learning_curve-<tag>.{csv,png} (one row per evaluation and per
reference) and prints where the curve stops improving (the plateau: the first evaluation
after which no later one beats it by more than 0.5 points of node accuracy; for ours also
of the retrieval AUC). Ours' run folder (`<work>/runs/curve-<tag>`) keeps a checkpoint
every 400 steps: the same command goes on from it after a stop, and a larger --steps
extends a finished curve.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import _common as C

from acoid_jax import baselines, cli, diagnostics, pipeline, run_folders, stepper, training
from acoid_jax import config as config_lib
from acoid_jax.baselines import protocol


def parse(argv):
    p = C.experiment_parser(__doc__)
    p.add_argument("--scenarios", default="normal-1")
    p.add_argument("--data", help="a built dataset folder instead of --scenarios")
    p.add_argument("--eval-every", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--loss", default=None, help="train.loss (default: the config's)")
    p.add_argument("--tag", default=None)
    p.add_argument("--method", default="ours", choices=("ours", *pipeline.BASELINE_NAMES))
    return C.parse(p, argv)


def baseline_history(name: str, cfg, splits, args) -> list[dict]:
    """A baseline's training rows, validation node accuracy every --eval-every steps."""
    module = baselines.BASELINES[name]
    bcfg, val = module.Config(), splits["val"].pair
    res = baselines.fit(
        module, bcfg, splits["train"], **C.fit_options(args), batch=cfg.train.batch,
        seed=args.seed, eval_every=args.eval_every,
        evaluate=lambda p: {"node_acc": protocol.node_accuracy(module, p, bcfg, val)},
    )  # fmt: skip
    return res.history


def ours_history(cfg, splits, out: Path) -> list[dict]:
    """Ours' training rows, every one in `out`/metrics.jsonl. The folder is a run folder
    of ours as every experiment keeps them (`run_folders`): one that holds a shorter or
    stopped run of the same settings and data goes on from its checkpoint (so a larger
    --steps extends a finished curve), a finished one is only read, and one of other
    settings or data is an error before anything is written."""
    train = splits["train"]
    if (out / training.CHECKPOINT).exists():
        step = run_folders.ours_resume_step(out, cfg, train)
        why = run_folders.ours_status(out, cfg, train)
        if step is None and why:  # pipeline.fit would train over it: a curve is kept
            raise SystemExit(f"{why}: give another --tag or remove the folder")
        print(f"    going on from {out}" + (f" (step {step})" if step else " (finished)"))
    pipeline.fit("ours", cfg, splits, seed=cfg.train.seed, out=out)
    lines = (out / stepper.METRICS).read_text().splitlines()
    rows = [json.loads(line) for line in lines if line.strip()]
    return [r for r in rows if r["step"] <= cfg.train.steps]  # a longer run read shorter


def curve(cfg, splits, out: Path, args=None) -> tuple[list[dict], dict]:
    """(evaluation rows, {reference title: diagnostics}) of one training run."""
    if args is not None and args.method != "ours":
        history = baseline_history(args.method, cfg, splits, args)
    else:
        history = ours_history(cfg, splits, out)
    rows = [r for r in history if "val_node_acc" in r]
    refs = {
        diagnostics.REFERENCE_TITLES[k]: diagnostics.diagnose(
            diagnostics.reference_embeddings(splits["val"], k, cfg.data.features)
        )
        for k in diagnostics.REFERENCES
    }
    return rows, refs


def main(argv=None) -> int:
    args = parse(argv)
    cli.enable_compile_cache()
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    extra = ["--train.eval_every", str(args.eval_every), "--train.seed", str(args.seed)]
    extra += ["--train.loss", args.loss] if args.loss else []
    if args.loss and args.loss != "contrastive":  # the preset's term is contrastive's alone
        extra += ["--train.spread_weight", "0"]
    targets = [("data", args.data)] if args.data else [(s, None) for s in args.scenarios.split(",")]
    t0 = time.perf_counter()
    for scen, folder in targets:
        base = "normal-1" if folder else scen
        cfg = C.scenario_config(base, args, logs=work / "logs", cache=work / "cache", extra=extra)
        if folder:
            splits = pipeline.splits(cfg, folder, ("train", "val"))
        else:
            splits = pipeline.splits(cfg, log=lambda s: print("   ", s))
        tag = args.tag or (Path(folder).name if folder else scen) + ("-quick" if args.quick else "")
        rows, refs = curve(cfg, splits, work / "runs" / f"curve-{tag}", args)
        table = [
            {"step": r["step"], "what": args.method if args.method != "ours" else "model",
             "node_acc": r["val_node_acc"], "retrieval_auc": r.get("val_retrieval_auc", ""),
             "loss": r["loss"]}
            for r in rows
        ] + [{"step": "", "what": name, **v, "loss": ""} for name, v in refs.items()]  # fmt: skip
        C.write_csv(out / f"learning_curve-{tag}.csv", table)
        from acoid_jax import plots

        try:
            plots.plot_learning_curve(rows, out / f"learning_curve-{tag}.png", refs)
        except ImportError as err:
            print(f"note: {err}")
        best = max(rows, key=lambda r: r["val_node_acc"])
        plateau = diagnostics.plateau_step(rows)
        auc = ""
        if args.method == "ours":
            top = max(rows, key=lambda r: r["val_retrieval_auc"])
            auc = (
                f"; best val AUC {top['val_retrieval_auc']:.4f} at step {top['step']}, "
                f"AUC plateau from step {diagnostics.plateau_step(rows, 'val_retrieval_auc')}"
            )
        steps = cfg.train.steps if args.method == "ours" else C.fit_options(args)["steps"]
        print(
            f"[{tag}] {len(splits['train'].run)} training pairs, {steps} steps "
            f"({time.perf_counter() - t0:.0f} s): best val node acc {best['val_node_acc']:.4f} "
            f"at step {best['step']}, plateau from step {plateau}{auc}; references "
            + ", ".join(f"{k} {v['node_acc']:.4f}" for k, v in refs.items())
            + f"; config {config_lib.to_dict(cfg)['train']}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
