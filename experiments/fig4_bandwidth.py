"""Fig. 4 of the paper: F1 over bandwidth (nodes per round) x interactions, DGMC vs ours.

    python experiments/fig4_bandwidth.py            # scenario normal-2, k = 1..16, R = 1..8
    python experiments/fig4_bandwidth.py --quick    # tiny smoke version
    python experiments/fig4_bandwidth.py --data data/cache/normal-2-<hash> --steps 4000 \
        --batch 32 --baseline-steps 6400 --seeds 0,2 \
        --ours-run 'data/experiments/runs/table1-w128/normal-2-s{seed}' \
        --dgmc-run 'data/experiments/runs/table1-w128/normal-2-dgmc-s{seed}'

Trains our model and DGMC on the scenario's training runs (as table1.py does), chooses
each threshold on the validation run at the paper's operating point (k = 4, R = 3), and
scores the test run at every (k, R). Ours is one vmapped, jitted sweep over budgets with
the rounds axis from the scan; DGMC gets random query nodes under the same budgets; the
learning-free temporal-mean appearance (`ref_appearance_mean`) is swept as ours is.
`--seeds` are training seeds (default 0): one grid per method and seed, the figure is
their mean. Resumable by seed: a seed whose every grid is already in the tag's CSV (an
earlier call's) is kept, not scored again. `--data` uses a built dataset; `--ours-run`
takes our model from a finished training run folder (its model config must be this
one's), `--dgmc-run` is DGMC's run folder (a finished run of the same settings, e.g. a
Table I part's, is loaded, not retrained); with several seeds, either path holds `{seed}`.
Writes experiments/results/fig4_bandwidth{,-quick}.csv (one row per method, seed and
setting), `-mean.csv` (mean ± std over the seeds) and `.png` (`--tag`: another name).
"""

from __future__ import annotations

import time
from pathlib import Path

import _common as C
import numpy as np

from acoid_jax import cli, eval_inputs, pipeline

METHODS = ("dgmc", "ours", "ref_appearance_mean")  # the CSV's and the figure's order
TITLES = {"dgmc": "DGMC", "ours": "Ours", "ref_appearance_mean": "Temporal mean (no learning)"}


def run_path(template: str | None, seed: int) -> str | None:
    """The run folder of `seed`: `template` with `{seed}` filled in."""
    return None if template is None else template.replace("{seed}", str(seed))


def load_ours(path: str, cfg) -> pipeline.Ours:
    params, saved, meta = eval_inputs.load_checkpoint(path)
    if saved.model != cfg.model:
        raise SystemExit(f"{path} was trained with another model config")
    if meta.get("step") != saved.train.steps:
        raise SystemExit(f"{path} stopped at step {meta.get('step')} of {saved.train.steps}")
    print(f"ours: {path}, trained {meta.get('step')} steps")
    return pipeline.Ours(params, saved.model)


def seed_grids(seed, cfg, splits, ks, args, work, tag) -> dict[str, tuple]:
    """{method: (F1 [K, R] collaborator -> ego, τ)} of training seed `seed`; each τ is
    chosen on the validation run at the operating point (k = 4, R = 3)."""
    ours_run = run_path(args.ours_run, seed)
    if ours_run:
        ours = load_ours(ours_run, cfg)
    else:
        ours = pipeline.fit(
            "ours", cfg, splits, seed=seed, out=work / "runs" / tag / f"ours-s{seed}"
        )
    ours = pipeline.score(ours, cfg, splits, policy="ours", grid=ks, seed=seed)
    ref = pipeline.Reference("appearance_mean")
    ref = pipeline.score(ref, cfg, splits, policy="ours", grid=ks, seed=seed)
    drun = run_path(args.dgmc_run, seed) or work / "runs" / tag / f"dgmc-s{seed}"
    dgmc = pipeline.fit("dgmc", cfg, splits, seed=seed, out=drun, **C.fit_options(args))
    dgmc = pipeline.score(dgmc, cfg, splits, grid=ks, seed=seed)
    got = {"dgmc": dgmc, "ours": ours, "ref_appearance_mean": ref}
    return {m: (np.asarray(s.metrics.f1[..., 0]), float(s.tau.value)) for m, s in got.items()}


def kept_grids(rows: list[dict], budgets, rmax: int) -> dict[int, dict]:
    """{seed: {method: (F1 [K, R], τ)}} of the seeds whose every method's full (k, R) grid
    is in `rows` (an earlier call's CSV); other seeds are scored again."""
    want = [(int(k), j + 1) for k in budgets for j in range(rmax)]
    cells: dict[tuple, dict] = {}  # (seed, method) -> {(k, R): row}
    for r in rows:
        if r.get("seed", "") != "":
            key = (int(r["seed"]), r["method"])
            cells.setdefault(key, {})[(int(r["budget"]), int(r["rounds"]))] = r
    kept = {}
    for seed in sorted({s for s, _ in cells}):
        got = [cells.get((seed, m), {}) for m in METHODS]
        if all(set(c) == set(want) for c in got):
            kept[seed] = {
                m: (
                    np.array([float(c[w]["f1"]) for w in want]).reshape(len(budgets), rmax),
                    float(c[want[0]]["tau"]),
                )
                for m, c in zip(METHODS, got, strict=True)
            }
    return kept


def write_csvs(out: Path, tag: str, grids: dict, budgets) -> dict[str, np.ndarray]:
    """Every (method, seed, k, R) into `{tag}.csv`, their mean ± std over the seeds into
    `{tag}-mean.csv`. grids: {seed: {method: (F1 [K, R], τ)}}. Returns {method: [S, K, R]}."""
    seeds = sorted(grids)
    stack = {m: np.stack([grids[s][m][0] for s in seeds]) for m in METHODS}
    cells = [(i, int(k), r) for i, k in enumerate(budgets) for r in range(stack["ours"].shape[2])]
    each = [
        {"method": m, "seed": s, "budget": k, "rounds": r + 1}
        | {"f1": f"{grids[s][m][0][i, r]:.4f}", "tau": f"{grids[s][m][1]:.3f}"}
        for m in METHODS
        for s in seeds
        for i, k, r in cells
    ]
    C.write_csv(out / f"{tag}.csv", each)
    std = {m: v.std(0, ddof=1) if len(seeds) > 1 else None for m, v in stack.items()}
    mean = [
        {"method": m, "budget": k, "rounds": r + 1, "f1_mean": f"{stack[m].mean(0)[i, r]:.4f}"}
        | {"f1_std": "" if std[m] is None else f"{std[m][i, r]:.4f}", "seeds": len(seeds)}
        for m in METHODS
        for i, k, r in cells
    ]
    C.write_csv(out / f"{tag}-mean.csv", mean)
    return stack


def summary(tag: str, stack: dict, wall: float) -> str:
    """One line: best F1, F1 at the operating point (k = 4, R = 3, or the grid's corner
    below it) and where ours is above DGMC and the reference (on the means, and in every
    seed)."""
    mean = {m: v.mean(0) for m, v in stack.items()}
    o, d, r = mean["ours"], mean["dgmc"], mean["ref_appearance_mean"]
    k, n = min(4, o.shape[0]), min(3, o.shape[1])
    every = int((stack["ours"] > stack["dgmc"]).all(0).sum())
    return (
        f"{tag}: wall {wall:.0f} s; {len(stack['ours'])} seed(s), means: best F1 ours "
        f"{o.max():.3f}, dgmc {d.max():.3f}, reference {r.max():.3f}; at k={k}, R={n}: ours "
        f"{o[k - 1, n - 1]:.3f}, dgmc {d[k - 1, n - 1]:.3f}, reference {r[k - 1, n - 1]:.3f}; "
        f"ours above DGMC at {int((o > d).sum())} of {o.size} settings ({every} in every "
        f"seed), above the reference at {int((o > r).sum())}"
    )


def main(argv=None) -> int:
    p = C.experiment_parser(__doc__)
    p.add_argument("--scenario", default="normal-2")
    p.add_argument("--max-budget", type=int, default=None)
    p.add_argument("--max-rounds", type=int, default=None)
    p.add_argument("--seeds", default=None, help="training seeds, comma-separated (default 0)")
    p.add_argument("--seed", type=int, default=None, help="one training seed (= --seeds N)")
    p.add_argument("--data", default=None, help="a built dataset folder of --scenario")
    p.add_argument("--ours-run", default=None, help="a finished training run of ours")
    p.add_argument("--dgmc-run", default=None, help="DGMC's run folder (reused if finished)")
    p.add_argument("--tag", default=None)
    args = C.parse(p, argv)
    if args.seeds is not None and args.seed is not None:
        raise SystemExit("give --seeds or --seed, not both")
    seeds = [int(s) for s in (args.seeds or str(args.seed or 0)).split(",") if s]
    for path in (args.ours_run, args.dgmc_run):
        if len(seeds) > 1 and path is not None and "{seed}" not in path:
            raise SystemExit(f"{path}: with several --seeds a run path must hold {{seed}}")
    cli.enable_compile_cache()
    kmax = args.max_budget or (4 if args.quick else 16)
    rmax = args.max_rounds or (3 if args.quick else 8)
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = args.tag or ("fig4_bandwidth-quick" if args.quick else "fig4_bandwidth")
    t0 = time.perf_counter()
    cfg = C.scenario_config(args.scenario, args, logs=work / "logs", cache=work / "cache")
    splits = pipeline.splits(cfg, args.data, log=lambda s: print("   ", s))
    budgets = np.arange(1, kmax + 1)
    ks = pipeline.budget_grid(budgets, rmax)  # [K, R]: k nodes in each of R rounds
    kept = kept_grids(C.read_csv(out / f"{tag}.csv"), budgets, rmax)
    grids = {s: kept[s] for s in seeds if s in kept}
    print(f"seeds kept from {tag}.csv: {sorted(grids) or 'none'}")
    for s in seeds:
        if s not in grids:
            grids[s] = seed_grids(s, cfg, splits, ks, args, work, tag)
    stack = write_csvs(out, tag, grids, budgets)
    try:
        from acoid_jax.plots import plot_sweep_heatmaps

        names = [TITLES[m] for m in METHODS]
        if len(seeds) > 1:
            names = [f"{n}\n(mean of {len(seeds)} seeds)" for n in names]
        mean = np.stack([stack[m].mean(0) for m in METHODS])
        plot_sweep_heatmaps(mean, budgets, names, out / f"{tag}.png")
    except ImportError as err:
        print(f"no plot: {err}")
    print(summary(tag, stack, time.perf_counter() - t0))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
