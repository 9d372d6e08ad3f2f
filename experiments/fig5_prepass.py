"""Fig. 5 (right) of the paper: a plain graph-matching step with and without our
retrieval as a pre-process.

    python experiments/fig5_prepass.py            # normal-1, GCN-GM as the matcher
    python experiments/fig5_prepass.py --quick

The matcher is GCN-GM (a plain graph-matching network, current frame only). Without the
pre-process it receives random query nodes (as in the paper's baselines); with it, the
nodes our model's `ours` policy retrieves under the same budget (k = 4, R = 3). Both are
scored with GCN-GM's own threshold chosen on validation (for the retrieved variant on
validation nodes retrieved the same way). Writes experiments/results/fig5_prepass{,-quick}.csv.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as C  # noqa: E402

from acoid_jax import evaluate, sharing, train  # noqa: E402


def retrieved_sets(params, cfg, split, budgets, seed):
    """Our `ours` policy's held sets after every round, for every pair of `split`."""
    emb = evaluate.embed_split(params, cfg.model, split)
    fn = jax.jit(
        jax.vmap(
            lambda p: sharing.share(
                p, budgets, policy="ours", key=jax.random.key(seed), k_max=cfg.sharing.k_max
            )
        )
    )
    return fn(emb)


def best_tau(module, params, bcfg, pairs, budgets, sent, k_max):
    """τ with the best F1 on validation, over a grid (the sets are given)."""
    from acoid_jax.baselines import protocol

    grid = np.linspace(0.0, 1.0, 41)
    f1 = [
        float(
            protocol.evaluate(module, params, bcfg, pairs, budgets, t, k_max=k_max, sent=sent)[
                0
            ].f1[-1, 0]
        )
        for t in grid
    ]
    return float(grid[int(np.argmax(f1))])


def main(argv=None) -> int:
    p = C.experiment_parser(__doc__)
    p.add_argument("--scenario", default="normal-1")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    sizes = C.sizes_from(args)
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = "fig5_prepass-quick" if args.quick else "fig5_prepass"
    t0 = time.perf_counter()
    cfg = C.scenario_config(args.scenario, sizes, logs=work / "logs", cache=work / "cache")
    splits, _ = C.dataset(cfg, log=lambda s: print("   ", s))
    budgets = evaluate.round_budgets(cfg.sharing.budget, cfg.sharing.rounds, cfg.sharing.k_max)

    from acoid_jax.baselines import protocol

    fitted = C.fit_baseline("gcn_gm", cfg, splits, args.seed, sizes)
    gm, gcfg = fitted.module, fitted.cfg
    ours = train.train(
        cfg,
        splits["train"],
        splits.get("val"),
        work / "runs" / tag / f"ours-s{args.seed}",
        quiet=True,
    )
    rows = []
    for name in ("random", "retrieved"):
        if name == "random":
            tau = fitted.tau
            met, _ = protocol.evaluate(
                gm,
                fitted.params,
                gcfg,
                C.as_pair(splits["test"]),
                budgets,
                tau,
                seed=args.seed,
                k_max=cfg.sharing.k_max,
            )
        else:
            val_sets = retrieved_sets(ours.params, cfg, splits["val"], budgets, args.seed)
            tau = best_tau(
                gm,
                fitted.params,
                gcfg,
                C.as_pair(splits["val"]),
                budgets,
                val_sets,
                cfg.sharing.k_max,
            )
            test_sets = retrieved_sets(ours.params, cfg, splits["test"], budgets, args.seed)
            met, _ = protocol.evaluate(
                gm,
                fitted.params,
                gcfg,
                C.as_pair(splits["test"]),
                budgets,
                tau,
                k_max=cfg.sharing.k_max,
                sent=test_sets,
            )
        row = {"query_nodes": name, "tau": tau}
        row |= {k: float(np.asarray(getattr(met, k))[-1, 0]) for k in C.METRICS}
        row["covis_precision"] = float(np.asarray(met.covis_precision)[-1, 0])
        rows.append(row)
        print(row)
    C.write_csv(out / f"{tag}.csv", rows)
    print(f"{tag}: wall {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
