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
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as C  # noqa: E402

from acoid_jax import evaluate, sweep, train  # noqa: E402


def main(argv=None) -> int:
    p = C.experiment_parser(__doc__)
    p.add_argument("--scenario", default="normal-2")
    p.add_argument("--max-budget", type=int, default=None)
    p.add_argument("--max-rounds", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    sizes = C.sizes_from(args)
    kmax = args.max_budget or (4 if args.quick else 16)
    rmax = args.max_rounds or (3 if args.quick else 8)
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = "fig4_bandwidth-quick" if args.quick else "fig4_bandwidth"
    t0 = time.perf_counter()
    cfg = C.scenario_config(args.scenario, sizes, logs=work / "logs", cache=work / "cache")
    splits, _ = C.dataset(cfg, log=lambda s: print("   ", s))
    budgets = np.arange(1, kmax + 1)
    paper_point = evaluate.round_budgets(cfg.sharing.budget, cfg.sharing.rounds, cfg.sharing.k_max)

    # ours: one trained model, embeddings computed once, one sweep program
    res = train.train(
        cfg,
        splits["train"],
        splits.get("val"),
        work / "runs" / tag / f"ours-s{args.seed}",
        quiet=True,
    )
    match = evaluate.match_options(cfg.eval.matcher, cfg.eval.scale)
    val = evaluate.embed_split(res.params, cfg.model, splits["val"])
    tau = float(evaluate.choose_tau(val, paper_point, "ours", k_max=cfg.sharing.k_max, **match).tau)
    test = evaluate.embed_split(res.params, cfg.model, splits["test"])
    ours = sweep.sweep_embeddings(
        test,
        budgets,
        rmax,
        "ours",
        jax.random.key(args.seed),
        tau,
        k_max=cfg.sharing.k_max,
        **match,
    )
    f1_ours = np.asarray(ours.metrics.f1)[..., 0]  # [K, R], collaborator -> ego

    # DGMC: random query nodes under the same budgets
    from acoid_jax.baselines import protocol

    dgmc = C.fit_baseline("dgmc", cfg, splits, args.seed, sizes)
    dtau = dgmc.tau
    f1_dgmc = np.zeros((kmax, rmax))
    for i, k in enumerate(budgets):
        met, _ = protocol.evaluate(
            dgmc.module,
            dgmc.params,
            dgmc.cfg,
            C.as_pair(splits["test"]),
            np.full(rmax, k, np.int32),
            dtau,
            seed=args.seed,
            k_max=cfg.sharing.k_max,
        )
        f1_dgmc[i] = np.asarray(met.f1)[:, 0]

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
