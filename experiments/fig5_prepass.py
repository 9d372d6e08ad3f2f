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

import time
from pathlib import Path

import _common as C
import jax
import numpy as np

from acoid_jax import cli, pipeline, sharing
from acoid_jax.baselines import protocol
from acoid_jax.embedding import embed_split


def retrieved_sets(ours: pipeline.Ours, cfg, split, budgets, seed):
    """Our `ours` policy's held sets after every round, for every pair of `split`."""
    emb = embed_split(ours.params, ours.model, split)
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
    args = C.parse(p, argv)
    cli.enable_compile_cache()
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = "fig5_prepass-quick" if args.quick else "fig5_prepass"
    t0 = time.perf_counter()
    cfg = C.scenario_config(args.scenario, args, logs=work / "logs", cache=work / "cache")
    splits = pipeline.splits(cfg, log=lambda s: print("   ", s))
    budgets = pipeline.operating_point(cfg)

    gm = pipeline.fit("gcn_gm", cfg, splits, seed=args.seed, **C.fit_options(args))
    run = work / "runs" / tag / f"ours-s{args.seed}"
    ours = pipeline.fit("ours", cfg, splits, seed=cfg.train.seed, out=run)  # as train.seed says
    rows = []
    for name in ("random", "retrieved"):
        if name == "random":  # the baselines' protocol
            s = pipeline.score(gm, cfg, splits, seed=args.seed)
            tau, met = s.tau.value, s.metrics
        else:  # the same matcher on the nodes our retrieval sends; its τ on val likewise
            val_sets = retrieved_sets(ours, cfg, splits["val"], budgets, args.seed)
            val = splits["val"].pair
            tau = best_tau(gm.module, gm.params, gm.cfg, val, budgets, val_sets, cfg.sharing.k_max)
            test_sets = retrieved_sets(ours, cfg, splits["test"], budgets, args.seed)
            met, _ = protocol.evaluate(
                gm.module,
                gm.params,
                gm.cfg,
                splits["test"].pair,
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
