"""``python -m acoid_jax.train``: simulate, build the dataset, train, evaluate.

With no arguments it runs the embedded default: simulate the default scenario (cached
under data/logs), build the pair dataset (cached under data/cache), train for a few
minutes on a CPU, evaluate on the held-out test runs and print the metrics table.

The training itself (objective, step, loop) is the library module `acoid_jax.training`,
whose names this module re-exports; this one is the command: flags, the run folder, the
final report and the learning curve.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

import jax

from acoid_jax import cli
from acoid_jax import config as config_lib
from acoid_jax import data as data_lib
from acoid_jax.training import (  # noqa: F401 (the library part of this command)
    CHECKPOINT,
    Counts,
    StepOut,
    TrainResult,
    _meta,
    as_pairs,
    batch_gradient,
    batch_indices,
    batch_objective,
    check_resume,
    chunks,
    data_mesh,
    evaluate_split,
    make_optimizer,
    make_stepper,
    objective,
    pair_objective,
    train,
)

# ----------------------------------------------------------------------------------
# CLI.


def load_dataset(cfg: config_lib.Config, data_dir: str | None, log=print):
    """(folder, manifest, {split: PairData}), simulating and building when needed."""
    if data_dir:
        folder = Path(data_dir)
        manifest = data_lib.read_manifest(folder)
    else:
        from acoid_jax import dataset

        folder, manifest = dataset.build(cfg, None, log=log)
    splits = {s: data_lib.load_split(folder / f) for s, f in manifest["splits"].items()}
    return folder, manifest, splits


def _table(rows: dict[str, dict[str, float]]) -> str:
    keys = list(next(iter(rows.values())))
    lines = ["| split | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for name, r in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{r[k]:.4f}" for k in keys) + " |")
    return "\n".join(lines)


def init_distributed(args) -> None:
    """`jax.distributed.initialize` from --distributed and its flags, checked first: a bad
    combination is a user error (exit 2). Flags left out (None) are auto-detected by JAX
    (SLURM, Open MPI, Kubernetes, JAX_COORDINATOR_ADDRESS ...)."""
    n, i, addr = args.num_processes, args.process_id, args.coordinator
    if not args.distributed:
        if (n, i, addr) != (None, None, None):
            raise cli.UserError("--coordinator, --num-processes, --process-id need --distributed")
        return
    if (n is None) != (i is None):
        raise cli.UserError("give --num-processes and --process-id together (or neither)")
    if n is not None and n < 1:
        raise cli.UserError(f"--num-processes must be >= 1, got {n}")
    if n is not None and not 0 <= i < n:
        raise cli.UserError(f"--process-id must be in 0..{n - 1} (--num-processes {n}), got {i}")
    if addr is not None:
        host, _, port = addr.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise cli.UserError(f"--coordinator must be HOST:PORT, got {addr!r}")
    try:
        jax.distributed.initialize(addr, n, i)
    except ValueError as err:  # e.g. nothing to auto-detect the coordinator from
        raise cli.UserError(f"--distributed: {err}") from None


@cli.entry
def main(argv: Sequence[str] | None = None) -> int:
    p = cli.parser("python -m acoid_jax.train", __doc__.split("\n")[0])
    p.add_argument("--data", metavar="DIR", help="a built dataset folder (skips simulation)")
    p.add_argument("--out", metavar="DIR", help="run folder (default: train.out)")
    p.add_argument("--resume", action="store_true", help="continue from DIR/checkpoint.npz")
    p.add_argument(
        "--distributed",
        action="store_true",
        help="call jax.distributed.initialize() first (multi-host runs)",
    )
    p.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address")
    p.add_argument("--num-processes", type=int, metavar="N", help="processes in all")
    p.add_argument("--process-id", type=int, metavar="I", help="this process, 0..N-1")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    cli.add_host_devices(p)
    args, cfg = cli.parse(p, argv, base=default_config())
    cli.use_host_devices(args.host_devices)
    cli.enable_compile_cache()
    init_distributed(args)
    if args.distributed and jax.process_count() > 1 and not args.data:
        raise cli.UserError("--distributed needs --data DIR: build it once (acoid_jax.dataset)")
    out = cli.check_out_dir(args.out or cfg.train.out)
    if args.resume:
        check_resume(cfg, out)  # before any simulation; nothing written yet
    if not args.data:
        cli.check_sim(cfg)
    print(config_lib.dumps(cfg))
    _, manifest, splits = load_dataset(cfg, args.data)
    if args.resume:
        check_resume(cfg, out, int(splits["train"].ego.feat.shape[-1]))
    try:  # the input is known good: only now is the run folder written
        out.mkdir(parents=True, exist_ok=True)
        if jax.process_index() == 0:
            (out / "config.toml").write_text(config_lib.dumps(cfg))
    except OSError as err:
        raise cli.UserError(f"--out {out}: cannot write the run folder: {err}") from None
    mhash = data_lib.manifest_hash(manifest)
    print(f"devices: {jax.device_count()} x {jax.devices()[0].platform}; run folder: {out}")
    res = train(
        cfg,
        splits["train"],
        splits.get("val"),
        out,
        manifest_hash=mhash,
        resume=args.resume,
        quiet=args.quiet,
    )
    if res.stopped == "nan":
        return 3
    print(f"trained {res.step} steps ({res.stopped}); checkpoint: {out / CHECKPOINT}")
    report = final_report(cfg, res.params, splits)
    print(report["table"])
    if jax.process_index() != 0:
        return 0
    (out / "eval.json").write_text(json.dumps(report, indent=2))
    curve = write_learning_curve(out, cfg, splits.get("val"))
    if curve:
        print(f"learning curve: {curve}")
    return 0


def write_learning_curve(out: Path, cfg: config_lib.Config, val_data) -> Path | None:
    """learning_curve.png from out/metrics.jsonl, the references' validation levels as
    lines; None (and a note) without the plot extra."""
    from acoid_jax import diagnostics, plots

    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    refs = {}
    if val_data is not None and val_data.size:
        for kind in diagnostics.REFERENCES:
            emb = diagnostics.reference_embeddings(val_data, kind, cfg.data.features)
            refs[diagnostics.REFERENCE_TITLES[kind]] = diagnostics.diagnose(emb)
    try:
        return plots.plot_learning_curve(rows, out / "learning_curve.png", refs)
    except ImportError as err:
        print(f"note: {err}", file=sys.stderr)
        return None


def final_report(cfg: config_lib.Config, params, splits: dict) -> dict:
    """Metrics on the test split: CoID (P/R/F1/BIS) with the sharing protocol."""
    from acoid_jax import eval_report

    return eval_report.report(cfg, params, splits)


TRAIN_RUNS = (0, 1, 2, 3, 6, 7, 8, 9, 10, 11, 12, 13)  # 4 and 5 are validation and test


def default_config() -> config_lib.Config:
    """The embedded default: normal-1, fourteen 40-s runs (12 train, 1 val, 1 test), a
    small model (width 64, 2 layers, in_proj 64) trained for a fixed number of steps with
    the contrastive loss, so every machine trains the same steps on the same batches and
    it finishes within 10 minutes on a 2-core CPU (docs/training.md has the timing). 800
    steps: where the validation node accuracy peaked in 1,200 (docs/model.md). 12
    training runs, not the library's 4: as good or better on the validation run at every
    column, over two training seeds (docs/model.md, "The embedded default's data").
    Validation stays run 4 and test run 5, so the numbers of earlier sessions compare.

    What differs from the paper, and why: the model is smaller than the supplement's
    (width 128, 3 layers, in_proj 256: about 8x slower per step on a CPU; reachable with
    --model.width 128 --model.layers 3 --model.in_proj 256); lr 1e-3 instead of 1e-4
    (the paper trains 50 epochs on a GPU); the loss is the library default (contrastive,
    chosen on validation runs; --train.loss paper for Eqs. 14-15).
    """
    return config_lib.apply_overrides(
        config_lib.Config(),
        [
            "--sim.seconds",
            "40",
            "--data.train_seeds",
            ",".join(map(str, TRAIN_RUNS)),
            "--model.width",
            "64",
            "--model.layers",
            "2",
            "--model.in_proj",
            "64",
            "--train.lr",
            "1e-3",
            "--train.steps",
            "800",
            "--train.eval_every",
            "100",
        ],
    )


if __name__ == "__main__":
    raise SystemExit(main())
