"""The command line of `python -m acoid_jax.sweep` (the sweep itself is `acoid_jax.sweep`).

Inputs: a trained checkpoint and a built dataset (`--checkpoint C --data D`: the
evaluation split is embedded once, τ chosen on the val split unless given), or
precomputed embeddings (`--embeddings E.npz [--val-embeddings V.npz]`). Then either

* a sweep (default): budgets (`--budgets 1:32`, default 1:sharing.k_max) × interactions
  1..R (R = sharing.rounds) for each policy -> sweep.csv, sweep.json, fig4_heatmap.png
  (F1, one panel per policy), or
* a dynamic trace (`--trace synthetic|bps.csv|bps.npy`): pairs in time order (run,
  frame), one per trace frame, budgets from the bandwidth -> trace.csv, trace.json,
  trace.png.

Like every command it takes `--config FILE` and `--section.key value`; the config is the
checkpoint's (checkpoint mode, its [model] kept) or the defaults (embeddings mode), then
the file, then the overrides, then the flags below, which only override config values:
`--tau` = eval.tau, `--method` = eval.matcher, `--scale` = eval.scale, `--split` =
eval.split; `--rounds R` sets the range of the sweep, 1..R (default sharing.rounds). τ,
when not given, is chosen on validation at the config's operating point (sharing.budget
× sharing.rounds, sharing.policy), as `python -m acoid_jax.evaluate` does, so a sweep and
an evaluation of one config use the same τ. The resolved config is saved as config.toml
beside the outputs.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from acoid_jax import cli, coid_eval, embedding, eval_inputs, pipeline
from acoid_jax import config as config_lib
from acoid_jax.cli import UserError, enable_compile_cache, entry
from acoid_jax.metrics import DIRECTIONS
from acoid_jax.sharing import PairEmbeddings, budgets_from_bandwidth, synthetic_bandwidth
from acoid_jax.sweep import make_trace_fn
from acoid_jax.sweep_inputs import load_embeddings, parse_budgets, parse_policies

DEFAULT_TAU = coid_eval.DEFAULT_TAU


def _parser() -> argparse.ArgumentParser:
    ap = cli.parser(
        "python -m acoid_jax.sweep",
        "F1/BIS over bandwidth x interactions, or over a dynamic bandwidth trace.",
    )
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="checkpoint.npz or a training run folder")
    src.add_argument("--embeddings", help="npz with ego_/col_ m, mask, z, obj (precomputed)")
    ap.add_argument("--data", help="dataset folder (manifest.json); with --checkpoint")
    ap.add_argument("--split", choices=("train", "val", "test"), help="eval.split")
    ap.add_argument("--val-embeddings", help="npz to choose tau on; with --embeddings")
    ap.add_argument("--policy", default="all", help="ours, ours_ne, random, comma list or all")
    ap.add_argument(
        "--budgets", "--budget", dest="budgets", help="k per round swept (default: 1:k_max)"
    )
    ap.add_argument("--rounds", type=int, help="interactions 1..R (default: sharing.rounds)")
    ap.add_argument("--tau", type=float, help="threshold (eval.tau; none: best F1 on val)")
    ap.add_argument("--method", "--matcher", dest="method", choices=("softmax", "sinkhorn"))
    ap.add_argument("--scale", type=float, help="inverse temperature on A (eval.scale)")
    ap.add_argument("--dustbin", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=int, default=64, help="pairs per embedding chunk")
    ap.add_argument("--pair-batch", type=int, default=None, help="pairs per sweep chunk")
    ap.add_argument("--trace", help="'synthetic' or a .npy/.csv of bytes/s per frame")
    ap.add_argument("--fps", type=float, default=10.0)
    ap.add_argument("--window", type=int, default=10, help="frames pooled per trace point")
    ap.add_argument("--out", default="runs/sweep")
    ap.add_argument("--no-plot", action="store_true")
    return ap


# The flags that are config values: (flag attribute, section, key).
CONFIG_FLAGS = (
    ("tau", "eval", "tau"),
    ("method", "eval", "matcher"),
    ("scale", "eval", "scale"),
    ("split", "eval", "split"),
)


def resolve_config(args, rest: Sequence[str], base: config_lib.Config | None = None):
    """base (the checkpoint's, or the defaults) <- --config FILE <- --section.key overrides
    <- this command's flags; checked. A checkpoint's [model] is kept (with a note)."""
    cfg = config_lib.resolve(args.config, list(rest), base)
    if base is not None and cfg.model != base.model:
        print("note: the model config comes from the checkpoint; ignoring [model]", file=sys.stderr)
        cfg = dataclasses.replace(cfg, model=base.model)
    for attr, section, key in CONFIG_FLAGS:
        value = getattr(args, attr)
        if value is not None:
            cfg = config_lib.update(cfg, section, key, value)
    return config_lib.check(cfg)


def _load_trace(spec: str, n_frames: int, seed: int) -> np.ndarray:
    if spec == "synthetic":
        return synthetic_bandwidth(n_frames, seed=seed)
    path = Path(spec)
    if not path.is_file():
        raise ValueError(f"trace file not found: {path}")
    try:
        bps = np.load(path) if path.suffix == ".npy" else np.loadtxt(path, delimiter=",", ndmin=1)
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read trace {path}: {e}") from None
    bps = np.asarray(bps, np.float64).reshape(-1)
    if bps.size == 0:
        raise ValueError(f"trace {path} is empty")
    if bps.size < n_frames:  # repeat a short recording over the sequence of pairs
        bps = np.resize(bps, n_frames)
    return bps[:n_frames]


def _metric_rows(s: pipeline.Score):
    policy, m, budgets = s.policy, s.metrics, s.budgets  # fields [K, R, 3], budgets [K, R]
    num = coid_eval.json_number
    for bi in range(budgets.shape[0]):
        for r in range(budgets.shape[1]):
            for di, d in enumerate(DIRECTIONS):
                yield dict(
                    policy=policy,
                    budget=int(budgets[bi, 0]),
                    rounds=r + 1,
                    direction=d,
                    precision=num(m.precision[bi, r, di]),
                    recall=num(m.recall[bi, r, di]),
                    f1=num(m.f1[bi, r, di]),
                    bis=num(m.bis[bi, r, di]),
                    covis_precision=num(m.covis_precision[bi, r, di]),
                    covis_recall=num(m.covis_recall[bi, r, di]),
                    sent_per_pair=num(m.sent_per_pair[bi, r, di]),
                    bytes_per_pair=num(m.bytes_per_pair[bi, r]),
                )


def _write_csv(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)  # None (undefined BIS) is an empty cell


def _run_sweep(args, inp: dict, out: Path) -> int:
    budgets = parse_budgets(args.budgets)
    grid = pipeline.budget_grid(budgets, args.rounds)  # [K, R]
    emb = pipeline.Embedded("sweep", {"eval": inp["pairs"]})
    tau = pipeline.Tau(float(inp["tau"]), inp["info"]["tau_source"], None)
    rows, f1 = [], []
    for pol in inp["policies"]:
        s = pipeline.score(
            emb,
            inp["cfg"],
            policy=pol,
            grid=grid,
            split="eval",
            seed=args.seed,
            tau=tau,
            dustbin=args.dustbin,
            pair_batch=args.pair_batch,
            diagnose=False,
        )
        rows.extend(_metric_rows(s))
        f1.append(s.metrics.f1[..., 2])
    _write_csv(out / "sweep.csv", rows)
    (out / "sweep.json").write_text(json.dumps(dict(config=_cfg(args, inp), rows=rows), indent=1))
    print(f"wrote {out / 'sweep.csv'} ({len(rows)} rows)")
    if not args.no_plot:
        path = out / "fig4_heatmap.png"
        _try_plot("plot_sweep_heatmaps", np.stack(f1), np.asarray(budgets), inp["policies"], path)
    return 0


def _run_trace(args, inp: dict, out: Path) -> int:
    pairs, pols = inp["pairs"], inp["policies"]
    n, k_slots, dim = pairs.ego.m.shape
    k_max = min(inp["kw"].get("k_max") or k_slots, k_slots)
    bps = inp["bps"]
    try:
        tr = budgets_from_bandwidth(bps, fps=args.fps, dim=dim, rounds=args.rounds, k_max=k_max)
    except ValueError as e:  # negative or non-finite bandwidth, bad --fps
        raise UserError(str(e)) from None
    rows, f1s = [], []
    for pol in pols:
        fn = make_trace_fn(pol, window=args.window, **inp["kw"])
        res = fn(pairs, tr.budgets, jax.random.key(args.seed), jnp.float32(inp["tau"]))
        res = jax.tree.map(np.asarray, res)
        f1s.append(res.f1[:, 2])
        for t in range(n):
            rows.append(
                dict(
                    policy=pol,
                    frame=t,
                    bytes_per_s=float(bps[t]),
                    budget=int(res.budget[t]),
                    clipped=bool((tr.capacity[t] > tr.budgets[t]).any()),
                    sent=int(res.sent[t]),
                    bytes_sent=int(res.bytes_sent[t]),
                    precision=float(res.precision[t, 2]),
                    recall=float(res.recall[t, 2]),
                    f1=float(res.f1[t, 2]),
                )
            )
    _write_csv(out / "trace.csv", rows)
    (out / "trace.json").write_text(json.dumps(dict(config=_cfg(args, inp), rows=rows), indent=1))
    print(f"wrote {out / 'trace.csv'} ({n} frames x {len(pols)} policies)")
    if not args.no_plot:
        _try_plot("plot_trace", tr.budgets.sum(-1), np.stack(f1s), pols, out / "trace.png")
    return 0


def _cfg(args, inp: dict) -> dict:
    """What sweep.json records: the flags with the config's values filled in, the
    inputs' info, the τ used and the resolved config."""
    cfg = inp["cfg"]
    d = dict(vars(args))
    d.update(tau=cfg.eval.tau, method=cfg.eval.matcher)
    d.update(scale=cfg.eval.scale, split=cfg.eval.split)
    d.update(inp["info"])
    d["tau_used"] = float(inp["tau"])
    d["resolved"] = config_lib.to_dict(cfg)
    return d


def _try_plot(name, *a) -> None:
    from acoid_jax import plots

    try:
        path = getattr(plots, name)(*a)
        print(f"wrote {path}")
    except ImportError as e:  # the plot extra is optional: the CSV/JSON are the results
        print(f"note: {e}", file=sys.stderr)


def _choose(cfg, val: PairEmbeddings, seed: int, dustbin: float, src: str) -> float:
    """τ on `val` at the config's operating point, as `pipeline` chooses every τ."""
    tau = pipeline.choose_tau(
        pipeline.Embedded("sweep", {src: val}), cfg, val=src, seed=seed, dustbin=dustbin
    )
    print(
        f"tau chosen on {src}: {tau.value:.3f} (F1 {tau.f1:.3f} at budgets "
        f"{pipeline.operating_point(cfg).tolist()}, policy {cfg.sharing.policy})"
    )
    return tau.value


def _sweep_options(cfg: config_lib.Config, dustbin: float) -> dict:
    """Keyword options of `make_sweep_fn` / `choose_tau` from the config."""
    match = coid_eval.match_options(cfg.eval.matcher, cfg.eval.scale, dustbin)
    return dict(k_max=cfg.sharing.k_max, lam=cfg.sharing.lam, **match)


def _embedding_inputs(args, rest) -> dict:
    """--embeddings: arrays loaded and checked; τ from the config (eval.tau / --tau),
    chosen on --val-embeddings at the config's operating point, or the default."""
    if args.data:
        raise ValueError("--data goes with --checkpoint, not --embeddings")
    cfg = resolve_config(args, rest)
    tau = cfg.eval.tau
    inp = dict(cfg=cfg, pairs=load_embeddings(args.embeddings), val=None, tau=tau)
    inp["kw"] = _sweep_options(cfg, args.dustbin)
    inp["info"] = dict(tau_source="config" if tau is not None else "default")
    if tau is None and args.val_embeddings:
        inp["val"] = load_embeddings(args.val_embeddings)
        inp["info"]["tau_source"] = "val-embeddings"
    if inp["tau"] is None and inp["val"] is None:
        inp["tau"] = DEFAULT_TAU
    return inp


def _checkpoint_inputs(args, rest) -> dict:
    """--checkpoint/--data: params, config and splits loaded and checked (nothing run)."""
    if not args.data:
        raise ValueError("--checkpoint needs --data DATASET_FOLDER")
    params, ck_cfg, meta = eval_inputs.load_checkpoint(args.checkpoint)
    cfg = resolve_config(args, rest, ck_cfg)
    split, tau = cfg.eval.split, cfg.eval.tau
    names = [split] + (["val"] if tau is None else [])
    splits, _ = eval_inputs.load_eval_splits(args.data, names, meta, args.checkpoint)
    data = splits[split]
    if args.trace:  # one pair per trace frame, in time order
        data = data.take(np.lexsort((np.asarray(data.step), np.asarray(data.run))))
    sections = config_lib.to_dict(cfg)
    return dict(
        cfg=cfg,
        params=params,
        model_cfg=cfg.model,
        data=data,
        val=splits.get("val") if tau is None else None,
        tau=tau,
        kw=_sweep_options(cfg, args.dustbin),
        info=dict(
            tau_source="config" if tau is not None else "val",
            split_used=split,
            pairs=data.size,
            checkpoint_step=meta.get("step"),
            model=sections["model"],
            sharing=sections["sharing"],
        ),
    )


def load_inputs(args, rest: Sequence[str] = ()) -> dict:
    """Everything the user gave, checked, then embedded (checkpoint mode) and τ resolved:
    {cfg, pairs, policies, kw (sweep options), tau, info}; `args.budgets` and
    `args.rounds` get their defaults. Input errors are user errors (one line, exit 2);
    nothing is computed before every input has been read."""
    try:
        if (args.rounds is not None and args.rounds < 1) or args.window < 1 or args.batch < 1:
            raise ValueError("--rounds, --window and --batch must be >= 1")
        if args.trace is None and args.budgets is not None:
            parse_budgets(args.budgets)  # fail before any loading
        pols = parse_policies(args.policy)
        inp = _checkpoint_inputs(args, rest) if args.checkpoint else _embedding_inputs(args, rest)
        if args.budgets is None:
            args.budgets = f"1:{inp['cfg'].sharing.k_max}"
        if args.rounds is None:
            args.rounds = inp["cfg"].sharing.rounds
        if args.trace:  # read the trace before any embedding work
            n = inp["data"].size if "data" in inp else int(inp["pairs"].ego.m.shape[0])
            inp["bps"] = _load_trace(args.trace, n, args.seed)
    except ValueError as e:  # ConfigError is one too
        raise UserError(str(e)) from None
    inp["policies"] = pols
    if "params" in inp:
        from acoid_jax.training import capacities  # slot capacities: same embeddings, cheaper

        def embed(d):
            caps = capacities(inp["cfg"].train, d)
            return embedding.embed_split(inp["params"], inp["model_cfg"], d, args.batch, caps)

        inp["pairs"] = embed(inp.pop("data"))
        if inp["val"] is not None:
            inp["val"] = embed(inp["val"])
    if inp["tau"] is None:
        src = inp["info"]["tau_source"]
        inp["tau"] = _choose(inp["cfg"], inp["val"], args.seed, args.dustbin, src)
    return inp


@entry
def main(argv: Sequence[str] | None = None) -> int:
    try:
        args, rest = _parser().parse_known_args(argv)
    except SystemExit as e:  # argparse printed its message (or --help); return, don't exit
        return int(e.code or 0)
    enable_compile_cache()
    inp = load_inputs(args, rest)
    out = cli.check_out_dir(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(config_lib.dumps(inp["cfg"]))
    if args.trace:
        return _run_trace(args, inp, out)
    return _run_sweep(args, inp, out)


if __name__ == "__main__":
    raise SystemExit(main())
