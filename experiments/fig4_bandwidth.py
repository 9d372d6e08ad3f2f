"""Fig. 4 of the paper: F1 over bandwidth (nodes per round) x interactions, DGMC vs ours.

    python experiments/fig4_bandwidth.py            # scenario normal-2, k = 1..16, R = 1..8
    python experiments/fig4_bandwidth.py --quick    # tiny smoke version

Trains our model and DGMC on the scenario's training runs (as table1.py does), chooses
each threshold on the validation run at the paper's operating point (k = 4, R = 3), and
scores the test run at every (k, R). Ours is one vmapped, jitted sweep over budgets with
the rounds axis from the scan; DGMC gets random query nodes under the same budgets.
Writes experiments/results/fig4_bandwidth{,-quick}.{csv,png}.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import _common as C
import numpy as np

from acoid_jax import cli, pipeline


def main(argv=None) -> int:
    p = C.experiment_parser(__doc__)
    p.add_argument("--scenario", default="normal-2")
    p.add_argument("--max-budget", type=int, default=None)
    p.add_argument("--max-rounds", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    args = C.parse(p, argv)
    cli.enable_compile_cache()
    kmax = args.max_budget or (4 if args.quick else 16)
    rmax = args.max_rounds or (3 if args.quick else 8)
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = "fig4_bandwidth-quick" if args.quick else "fig4_bandwidth"
    t0 = time.perf_counter()
    cfg = C.scenario_config(args.scenario, args, logs=work / "logs", cache=work / "cache")
    splits = pipeline.splits(cfg, log=lambda s: print("   ", s))
    budgets = np.arange(1, kmax + 1)
    ks = pipeline.budget_grid(budgets, rmax)  # [K, R]: k nodes in each of R rounds

    # ours: one trained model, one sweep program; DGMC: random query nodes, same budgets.
    # Each τ is chosen on the validation run at the operating point (k = 4, R = 3).
    run = work / "runs" / tag / f"ours-s{args.seed}"
    ours = pipeline.fit("ours", cfg, splits, seed=cfg.train.seed, out=run)
    ours = pipeline.score(ours, cfg, splits, policy="ours", grid=ks, seed=args.seed)
    dgmc = pipeline.fit("dgmc", cfg, splits, seed=args.seed, **C.fit_options(args))
    dgmc = pipeline.score(dgmc, cfg, splits, grid=ks, seed=args.seed)
    f1_ours = ours.metrics.f1[..., 0]  # [K, R], collaborator -> ego
    f1_dgmc = dgmc.metrics.f1[..., 0]
    tau, dtau = ours.tau.value, dgmc.tau.value

    with open(out / f"{tag}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "budget", "rounds", "f1", "tau"])
        for name, grid, t in (("dgmc", f1_dgmc, dtau), ("ours", f1_ours, tau)):
            for i, k in enumerate(budgets):
                for r in range(rmax):
                    w.writerow([name, int(k), r + 1, f"{grid[i, r]:.4f}", f"{t:.3f}"])
    try:
        from acoid_jax.plots import plot_sweep_heatmaps

        plot_sweep_heatmaps(
            np.stack([f1_dgmc, f1_ours]), budgets, ["DGMC", "Ours"], out / f"{tag}.png"
        )
    except ImportError as err:
        print(f"no plot: {err}")
    print(
        f"{tag}: wall {time.perf_counter() - t0:.0f} s; best F1 ours {f1_ours.max():.3f}, "
        f"dgmc {f1_dgmc.max():.3f}; at k=4, R=3: ours {f1_ours[3 if kmax > 3 else -1, 2]:.3f}, "
        f"dgmc {f1_dgmc[3 if kmax > 3 else -1, 2]:.3f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
