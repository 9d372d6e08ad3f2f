"""What the experiment scripts share: scenario datasets, training, scoring every method.

Every script is a thin loop over these functions; results go to experiments/results/.
Thresholds are always chosen on the validation runs; the test runs are only scored.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from acoid_jax import cli, evaluate, train
from acoid_jax import config as config_lib
from acoid_jax import data as data_lib
from acoid_jax.graph import Pair

cli.enable_compile_cache()
RESULTS = Path(__file__).resolve().parent / "results"
METHODS = ("ours", "ours_ne", "gcn_gm", "dgmc", "bdgm")
METRICS = ("precision", "recall", "f1", "bis")


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Compute knobs of one experiment.

    The defaults are what fits issue 6's budget (the full Table I, 4 scenarios x 5
    methods x 3 seeds, within 2 h on a 2-core CPU): 30-s runs, 2 training runs, 300
    steps for every method, width 64, 2 layers. The paper's sizes stay reachable by
    flags (e.g. --seconds 300 --train-runs 8 --steps 20000 --width 128 --layers 3
    --in-proj 256).
    """

    seconds: float = 30.0  # simulated seconds per run
    train_runs: int = 2  # simulation runs (seeds) for training; +1 val, +1 test
    steps: int = 300  # our model's training steps
    baseline_steps: int = 300  # every baseline's training steps (the same budget)
    batch: int = 16
    width: int = 64  # our model's width (paper: 128)
    layers: int = 2  # (paper: 3)
    in_proj: int = 64  # (paper: 256)
    lr: float = 1e-3
    baseline_lr: float = 1e-3
    window: int = 5


QUICK = Sizes(
    seconds=10.0, train_runs=1, steps=20, baseline_steps=20, batch=8, width=32, layers=1, in_proj=32
)


def experiment_parser(doc: str) -> argparse.ArgumentParser:
    """The flags every experiment script shares: --quick, --work, --out, and one flag
    per Sizes field (--seconds, --train-runs, --steps, ...; None = the default)."""
    p = argparse.ArgumentParser(description=doc.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes: a smoke test")
    p.add_argument("--work", default="data/experiments", help="logs, datasets and runs")
    p.add_argument("--out", default=str(RESULTS), help="results folder")
    for f in dataclasses.fields(Sizes):
        p.add_argument(
            f"--{f.name.replace('_', '-')}",
            type={"int": int, "float": float}[str(f.type)],
            default=None,
            help=f"override Sizes.{f.name}",
        )
    return p


def sizes_from(args) -> Sizes:
    """Sizes (QUICK with --quick) with the size flags given on the command line applied."""
    base = QUICK if args.quick else Sizes()
    kw = {f.name: getattr(args, f.name) for f in dataclasses.fields(Sizes)}
    kw = {k: type(getattr(base, k))(v) for k, v in kw.items() if v is not None}
    return dataclasses.replace(base, **kw)


def scenario_config(
    scenario: str, sizes: Sizes, *, logs: Path, cache: Path, extra: list[str] | None = None
) -> config_lib.Config:
    """The Config of one scenario: runs 0..n-1 train, n val, n+1 test."""
    n = sizes.train_runs
    seeds = ",".join(str(s) for s in range(n))
    return config_lib.apply_overrides(
        config_lib.Config(),
        [
            "--sim.scenario",
            scenario,
            "--sim.seconds",
            str(sizes.seconds),
            "--sim.logs",
            str(logs),
            "--data.cache",
            str(cache),
            "--data.train_seeds",
            seeds,
            "--data.val_seeds",
            str(n),
            "--data.test_seeds",
            str(n + 1),
            "--data.window",
            str(sizes.window),
            "--model.width",
            str(sizes.width),
            "--model.layers",
            str(sizes.layers),
            "--model.in_proj",
            str(sizes.in_proj),
            "--train.steps",
            str(sizes.steps),
            "--train.batch",
            str(sizes.batch),
            "--train.lr",
            str(sizes.lr),
            "--train.eval_every",
            str(max(sizes.steps, 1)),
            "--train.checkpoint_every",
            str(max(sizes.steps, 1)),
            *(extra or []),
        ],
    )


def dataset(cfg: config_lib.Config, log=print) -> tuple[dict, dict]:
    """({split: PairData}, manifest), simulating and building as needed."""
    _, manifest, splits = train.load_dataset(cfg, None, log=log)
    return splits, manifest


def as_pair(d: data_lib.PairData) -> Pair:
    return Pair(d.ego, d.collab)


def _row(m: dict, direction: str = "col_to_ego") -> dict:
    """P, R, BIS in the paper's direction (collaborator -> ego) and F1."""
    d = m[direction]
    return {k: (float("nan") if d[k] is None else float(d[k])) for k in METRICS}


REFERENCE_METHODS = ("ref_appearance", "ref_appearance_mean")  # learning-free rows
DIAGNOSTICS = ("node_acc", "retrieval_auc")


def run_ours(cfg, splits, out: Path, seed: int, *, log=print) -> dict[str, dict]:
    """Train our model with `seed`; {"ours": row, "ours_ne": row, "ref_appearance": row,
    "ref_appearance_mean": row} on the test split. Every row has P, R, F1, BIS, tau and the
    budget-free diagnostics (node accuracy, retrieval AUC) of its embeddings; the
    references (raw appearance, its temporal mean) use the policy "ours" and their own tau
    chosen on the validation split, and do not depend on the seed."""
    cfg = config_lib.apply_overrides(cfg, ["--train.seed", str(seed)])
    t0 = time.perf_counter()
    res = train.train(cfg, splits["train"], splits.get("val"), out, quiet=True)
    rep = evaluate.report(cfg, res.params, splits, policies=("ours", "ours_ne"), seed=seed)
    log(
        f"    ours (seed {seed}): {res.step} steps in {time.perf_counter() - t0:.0f} s, "
        f"tau={rep['tau']:.3f}, node acc {rep['diagnostics']['node_acc']:.3f}, "
        f"retrieval AUC {rep['diagnostics']['retrieval_auc']:.3f}"
    )
    rows = {
        p: _row(rep["policies"][p]) | {"tau": rep["tau"]} | rep["diagnostics"]
        for p in ("ours", "ours_ne")
    }
    for kind, entry in rep["references"].items():
        row = _row(entry["policies"][cfg.sharing.policy]) | {"tau": entry["tau"]}
        rows[f"ref_{kind}"] = row | entry["diagnostics"]
    return rows


class FittedBaseline(NamedTuple):
    module: object
    cfg: object
    params: object
    tau: float  # chosen on the validation split (random query nodes)


def fit_baseline(name: str, cfg, splits, seed: int, sizes: Sizes) -> FittedBaseline:
    """Train baseline `name` with `seed` and choose its τ on the validation split at the
    configured operating point (k per round × R rounds, random query nodes)."""
    from acoid_jax.baselines import BASELINES, protocol
    from acoid_jax.baselines.common import fit

    module = BASELINES[name]
    bcfg = module.Config()
    fitted = fit(
        module,
        bcfg,
        splits["train"],
        steps=sizes.baseline_steps,
        batch=sizes.batch,
        lr=sizes.baseline_lr,
        seed=seed,
    )
    tau = protocol.choose_tau(
        module,
        fitted.params,
        bcfg,
        as_pair(splits["val"]),
        paper_budgets(cfg),
        seed=seed + 1,
        k_max=cfg.sharing.k_max,
    )
    return FittedBaseline(module, bcfg, fitted.params, tau)


def paper_budgets(cfg) -> np.ndarray:
    """`[R]` budgets of the configured operating point (the paper: 4 nodes × 3 rounds)."""
    return evaluate.round_budgets(cfg.sharing.budget, cfg.sharing.rounds, cfg.sharing.k_max)


def run_baseline(name: str, cfg, splits, seed: int, sizes: Sizes, *, log=print) -> dict:
    """Train a baseline with `seed`, choose tau on val, score the test split."""
    from acoid_jax.baselines import protocol

    t0 = time.perf_counter()
    b = fit_baseline(name, cfg, splits, seed, sizes)
    met, _ = protocol.evaluate(
        b.module,
        b.params,
        b.cfg,
        as_pair(splits["test"]),
        paper_budgets(cfg),
        b.tau,
        seed=seed,
        k_max=cfg.sharing.k_max,
    )
    last = {k: np.asarray(getattr(met, k))[-1] for k in METRICS}  # after the last round
    row = {k: float(v[0]) for k, v in last.items()} | {"tau": b.tau}
    # node accuracy (no budget), as ours and the references report it (issue 17)
    row["node_acc"] = protocol.node_accuracy(b.module, b.params, b.cfg, as_pair(splits["test"]))
    row["val_node_acc"] = protocol.node_accuracy(b.module, b.params, b.cfg, as_pair(splits["val"]))
    log(f"    {name} (seed {seed}): {time.perf_counter() - t0:.0f} s, tau={b.tau:.3f}")
    return row


def appearance_floor(cfg, log=print) -> dict:
    """The appearance-only mutual-NN matcher on the test runs (no bandwidth limit)."""
    from acoid_jax.sim.calibration import evaluate_log

    paths = [data_lib.log_path(cfg, s) for s in cfg.data.test_seeds]
    res = [evaluate_log(str(p), comm_range=cfg.data.comm_range) for p in paths]
    return {k: float(np.mean([r[k] for r in res])) for k in ("precision", "recall", "f1")}


def write_csv(path: Path, rows: list[dict], fields: list[str] | None = None) -> None:
    """rows as CSV at path (columns: `fields`, default the first row's keys)."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fields or list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def mean_std(values) -> str:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if not len(v):
        return "n/a"
    return f"{v.mean():.4f} ± {v.std(ddof=1) if len(v) > 1 else 0.0:.4f}"
