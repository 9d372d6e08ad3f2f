"""How much pose success the choice of shared nodes can buy: ours and random sharing
beside an oracle selector and every node shared (issue 15's ≥ 2× random-sharing target).

    python experiments/pose_bound.py --data normal-1=data/cache/normal-1-<hash>,... \
        --runs table1-w128 --steps 4000 --batch 32 --seeds 0 --tag pose_bound-w128
    python experiments/pose_bound.py --quick --runs table1-quick   # tiny smoke version

For every scenario and training seed: our finished model from its run folder (`--runs
TAG`, never retrained), τ chosen on the validation run with policy "ours" (one τ for
every row, so only the held set differs), then on the test run (`--split val` for the
validation run) the collaborator -> ego pose after the operating point's R rounds,
with the collaborator's held set chosen four ways:

* ours, random: the protocol itself (`sharing.share`, the pair keys of `pose_eval`);
* oracle: the collaborator sends its truly covisible current-frame nodes first (ground
  truth: a bound on any selector, not a method), as many nodes as the protocol's
  collaborator rounds carry (k = 4, R = 3: rounds 1 and 3, 8 nodes);
* all: every valid node (the ceiling of this matcher and RANSAC).

Each row: pose success (translation < 1 m, yaw < 5°, as pose.py), the covisible nodes
received and the covisible nodes there are per pair. Writes
experiments/results/{tag}.{csv,md} (tag: pose_bound / pose_bound-quick).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import _common as C
import jax
import jax.numpy as jnp
import numpy as np
import pose as P

from acoid_jax import cli, coid_eval, pipeline, pose_eval, sharing
from acoid_jax.graph import same_object
from acoid_jax.pose import pose_success

SELECTORS = ("ours", "random", "oracle", "all")
FIELDS = ("scenario", "seed", "split", "putative", "selector", "pairs", "success_rate",
          "covisible_received", "covisible", "sent", "tau")  # fmt: skip


def parse(argv):
    p = C.experiment_parser(__doc__)
    p.add_argument("--scenarios", default=",".join(C.SCENARIOS))
    p.add_argument("--seeds", default="0", help="training seeds (their run folders)")
    p.add_argument("--runs", required=True, help="run folders under WORK/runs/ (ours' finished)")
    p.add_argument("--split", default="test", choices=("test", "val"))
    p.add_argument(
        "--putative",
        default="matched,received",
        help=f"RANSAC's correspondences, any of {','.join(pose_eval.PUTATIVE)}",
    )
    p.add_argument("--tag", default=None, help="output name (default pose_bound[-quick])")
    C.add_datasets_flag(p)
    return C.parse(p, argv)


def covisible(pair) -> jax.Array:
    """`[O]` bool: the collaborator's valid current-frame nodes the ego also sees."""
    return same_object(pair.ego.obj, pair.ego.mask, pair.col.obj, pair.col.mask).any(0)


def oracle_held(pair, key, n_send: int) -> jax.Array:
    """`[O]` bool: `n_send` valid collaborator nodes, the covisible ones first (random
    order within each group)."""
    score = covisible(pair) * 2.0 + jax.random.uniform(key, pair.col.mask.shape)
    score = jnp.where(pair.col.mask, score, -1.0)
    rank = jnp.argsort(jnp.argsort(-score))
    return pair.col.mask & (rank < n_send)


def held(pair, key, selector: str, budgets, k_max: int, lam: float) -> jax.Array:
    """`[O]` the collaborator nodes the ego holds after the last round."""
    if selector in ("ours", "random"):
        res = sharing.share(pair, budgets, policy=selector, key=key, k_max=k_max, lam=lam)
        return res.sent_col[-1]
    if selector == "oracle":
        col_rounds = sharing.senders(budgets.shape[0]) == sharing.COL
        return oracle_held(pair, key, int(np.asarray(budgets)[col_rounds].sum()))
    return pair.col.mask


def pair_outcome(pair, inp, key, selector, budgets, tau, opts, k_max, lam, match_kw):
    """(PairPose, covisible received, covisible, received) of one pair; the keys as
    `pose_eval`: the pair key shares, fold_in(key, 1) seeds RANSAC."""
    recv = held(pair, key, selector, budgets, k_max, lam)
    m = pose_eval.match(pair.ego.m, pair.ego.mask, pair.col.m, recv, tau, **match_kw)
    out = pose_eval.pose_from_match(pair, inp, recv, m, jax.random.fold_in(key, 1), opts)
    cov = covisible(pair)
    return out, (recv & cov).sum(), cov.sum(), recv.sum()


def rows_for(cfg, splits, run: Path, seed: int, split: str, putatives) -> list[dict]:
    """One row per (putatives, selector) for our finished model in `run`."""
    emb, tau = P.ours_embedded(cfg, splits, run, seed, split, require_run=True)
    tau = tau.value
    pairs, inp = emb.pairs[split], pose_eval.pose_inputs(splits[split])
    budgets = jnp.asarray(pipeline.operating_point(cfg))
    match_kw = coid_eval.match_options(cfg.eval.matcher, cfg.eval.scale)
    keys = jax.random.split(jax.random.key(seed), pairs.ego.m.shape[0])
    out = []
    for putative in putatives:
        opts = pose_eval.PoseOptions(putative=putative)
        for sel in SELECTORS:
            one = lambda p, i, k, sel=sel, opts=opts: pair_outcome(  # noqa: E731
                p, i, k, sel, budgets, tau, opts, cfg.sharing.k_max, cfg.sharing.lam, match_kw
            )
            got, cov_recv, cov, recv = jax.jit(jax.vmap(one))(pairs, inp, keys)
            ok = pose_success(got.t_err, got.yaw_err, opts.t_thresh, opts.yaw_thresh_deg, got.ok)
            out.append({
                "seed": seed, "split": split, "putative": putative, "selector": sel,
                "pairs": int(ok.shape[0]), "success_rate": float(np.mean(ok)),
                "covisible_received": float(np.mean(cov_recv)), "covisible": float(np.mean(cov)),
                "sent": float(np.mean(recv)), "tau": tau,
            })  # fmt: skip
    return out


def markdown(rows: list[dict], note: str) -> str:
    lines = ["# Pose success against the choice of shared nodes (issue 15)", "", note, ""]
    lines += [
        "| scenario | seed | putatives | selector | pose success | / random "
        "| covisible received / there | received |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        (rand,) = [x for x in rows if _same(x, r) and x["selector"] == "random"]
        ratio = r["success_rate"] / rand["success_rate"] if rand["success_rate"] else float("nan")
        lines.append(
            f"| {r['scenario']} | {r['seed']} | {r['putative']} | {r['selector']} "
            f"| {r['success_rate']:.4f} | {ratio:.2f} | {r['covisible_received']:.2f} / "
            f"{r['covisible']:.2f} | {r['sent']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def _same(a: dict, b: dict) -> bool:
    return all(a[k] == b[k] for k in ("scenario", "seed", "putative"))


def main(argv=None) -> int:
    args = parse(argv)
    cli.enable_compile_cache()
    scenarios = args.scenarios.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    putatives = [x for x in args.putative.split(",") if x]
    if not putatives or set(putatives) - set(pose_eval.PUTATIVE):
        raise SystemExit(f"--putative {putatives}: choose from {', '.join(pose_eval.PUTATIVE)}")
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = args.tag or ("pose_bound-quick" if args.quick else "pose_bound")
    data = C.datasets(args.data, C.SCENARIOS)
    rows, t0 = [], time.perf_counter()
    cmd = " ".join(sys.argv[1:] if argv is None else argv)
    for scen in scenarios:
        cfg = C.scenario_config(scen, args, logs=work / "logs", cache=work / "cache")
        splits = pipeline.splits(cfg, data.get(scen), ("train", "val", "test"), log=print)
        for seed in seeds:
            run = work / "runs" / args.runs / f"{scen}-s{seed}"
            for r in rows_for(cfg, splits, run, seed, args.split, putatives):
                rows.append({"scenario": scen, **r})
                print(f"[{scen}] seed {seed}, {r['putative']}, {r['selector']}: "
                      f"{r['success_rate']:.3f}")  # fmt: skip
    note = (
        f"Command: `python experiments/pose_bound.py {cmd}` "
        f"({(time.perf_counter() - t0) / 60:.1f} min). The {args.split} split; ours' model, "
        "matcher and τ (policy ours, chosen on validation) in every row; collaborator -> "
        "ego after the operating point's rounds; RANSAC 3 m, 3 inliers; success = "
        "translation error < 1 m and yaw error < 5°. oracle: the covisible nodes first "
        "(ground truth, a bound); all: every node. Per pair means of the covisible nodes "
        "received, of those the collaborator has, and of the nodes received."
    )
    C.write_csv(out / f"{tag}.csv", rows, list(FIELDS))
    (out / f"{tag}.md").write_text(markdown(rows, note))
    print((out / f"{tag}.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
