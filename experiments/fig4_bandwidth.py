"""Fig. 4 of the paper: F1 over bandwidth (nodes per round) x interactions, DGMC vs ours.

    python experiments/fig4_bandwidth.py            # scenario normal-2, k = 1..16, R = 1..8
    python experiments/fig4_bandwidth.py --quick    # tiny smoke version
    python experiments/fig4_bandwidth.py --data data/cache/normal-2-<hash> --steps 1600 \
        --batch 32 --baseline-steps 1600 --seed 1 \
        --ours-run data/experiments/runs/table1-scale/normal-2-s1 \
        --dgmc-run data/experiments/runs/table1-scale/normal-2-dgmc-s1

Trains our model and DGMC on the scenario's training runs (as table1.py does), chooses
each threshold on the validation run at the paper's operating point (k = 4, R = 3), and
scores the test run at every (k, R). Ours is one vmapped, jitted sweep over budgets with
the rounds axis from the scan; DGMC gets random query nodes under the same budgets; the
learning-free temporal-mean appearance (`ref_appearance_mean`) is swept as ours is.
`--data` uses a built dataset; `--ours-run` takes our model from a finished training
run folder (its model config must be this one's), `--dgmc-run` is DGMC's run folder (a
finished run of the same settings, e.g. a Table I part's, is loaded, not retrained).
Writes experiments/results/fig4_bandwidth{,-quick}.{csv,png} (`--tag`: another name).
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import _common as C
import numpy as np

from acoid_jax import cli, eval_inputs, pipeline


def main(argv=None) -> int:
    p = C.experiment_parser(__doc__)
    p.add_argument("--scenario", default="normal-2")
    p.add_argument("--max-budget", type=int, default=None)
    p.add_argument("--max-rounds", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", default=None, help="a built dataset folder of --scenario")
    p.add_argument("--ours-run", default=None, help="a finished training run of ours")
    p.add_argument("--dgmc-run", default=None, help="DGMC's run folder (reused if finished)")
    p.add_argument("--tag", default=None)
    args = C.parse(p, argv)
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

    # ours: one trained model, one sweep program; DGMC: random query nodes, same budgets.
    # Each τ is chosen on the validation run at the operating point (k = 4, R = 3).
    if args.ours_run:
        params, saved, meta = eval_inputs.load_checkpoint(args.ours_run)
        if saved.model != cfg.model:
            raise SystemExit(f"{args.ours_run} was trained with another model config")
        if meta.get("step") != saved.train.steps:
            raise SystemExit(
                f"{args.ours_run} stopped at step {meta.get('step')} of {saved.train.steps}"
            )
        print(f"ours: {args.ours_run}, trained {meta.get('step')} steps")
        ours = pipeline.Ours(params, saved.model)
    else:
        run = work / "runs" / tag / f"ours-s{args.seed}"
        ours = pipeline.fit("ours", cfg, splits, seed=cfg.train.seed, out=run)
    ours = pipeline.score(ours, cfg, splits, policy="ours", grid=ks, seed=args.seed)
    ref = pipeline.score(
        pipeline.Reference("appearance_mean"), cfg, splits, policy="ours", grid=ks, seed=args.seed
    )
    drun = args.dgmc_run or work / "runs" / tag / f"dgmc-s{args.seed}"
    dgmc = pipeline.fit("dgmc", cfg, splits, seed=args.seed, out=drun, **C.fit_options(args))
    dgmc = pipeline.score(dgmc, cfg, splits, grid=ks, seed=args.seed)
    f1_ours = ours.metrics.f1[..., 0]  # [K, R], collaborator -> ego
    f1_dgmc = dgmc.metrics.f1[..., 0]
    f1_ref = ref.metrics.f1[..., 0]
    tau, dtau = ours.tau.value, dgmc.tau.value
    grids = (("dgmc", f1_dgmc, dtau), ("ours", f1_ours, tau), (ref.method, f1_ref, ref.tau.value))

    with open(out / f"{tag}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "budget", "rounds", "f1", "tau"])
        for name, grid, t in grids:
            for i, k in enumerate(budgets):
                for r in range(rmax):
                    w.writerow([name, int(k), r + 1, f"{grid[i, r]:.4f}", f"{t:.3f}"])
    try:
        from acoid_jax.plots import plot_sweep_heatmaps

        names = ["DGMC", "Ours", "Temporal mean (no learning)"]
        plot_sweep_heatmaps(
            np.stack([f1_dgmc, f1_ours, f1_ref]), budgets, names, out / f"{tag}.png"
        )
    except ImportError as err:
        print(f"no plot: {err}")
    print(
        f"{tag}: wall {time.perf_counter() - t0:.0f} s; best F1 ours {f1_ours.max():.3f}, "
        f"dgmc {f1_dgmc.max():.3f}, reference {f1_ref.max():.3f}; at k=4, R=3: ours "
        f"{f1_ours[3 if kmax > 3 else -1, 2]:.3f}, dgmc {f1_dgmc[3 if kmax > 3 else -1, 2]:.3f}, "
        f"reference {f1_ref[3 if kmax > 3 else -1, 2]:.3f}; ours above DGMC at "
        f"{int((f1_ours > f1_dgmc).sum())} of {f1_ours.size} settings, above the reference at "
        f"{int((f1_ours > f1_ref).sum())}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
