"""Where the covisibility retrieval AUC is lost (issue 12's AUC target).

    python experiments/auc_ceiling.py --data normal-1=data/cache/normal-1-<hash>,... \
        --runs table1-long --seeds 0,1,2 --tag auc_ceiling-long

The retrieval AUC ranks a vehicle's nodes by cos(m_i, z'), z' the other vehicle's graph
embedding. A low AUC can come from the node embeddings m (they do not tell covisible
objects from the rest) or from z' (one vector does not summarise the other scene well
enough). This scores the same trained node embeddings (ours' finished runs in
WORK/runs/RUNS/<scenario>-s<seed> or --pattern, loaded, never trained) against other queries
(`diagnostics.retrieval_ceilings`): the learned z', the mean of the other side's valid
nodes (a learning-free z'), the mean of its covisible nodes (one vector that knows the
answer), and the best single node (max_j cos(m_i, m'_j)), with the contrast of true
matches over the non-match cosines (`diagnostics.match_contrast`). The learning-free temporal-mean
reference is scored the same way, once per scenario. Writes
experiments/results/{tag}.{csv,md} (default tag: auc_ceiling).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import _common as C
import numpy as np

from acoid_jax import config as config_lib
from acoid_jax import diagnostics, eval_inputs
from acoid_jax.embedding import embed_split

SCENARIOS = C.SCENARIOS
QUERIES = diagnostics.RETRIEVAL_QUERIES
CONTRAST = ("match_mean", "nonmatch_std", "contrast")
TITLES = {
    "z": "learned z' (the protocol's)",
    "mean": "mean of the other side's nodes",
    "oracle": "mean of its covisible nodes (knows the answer)",
    "any_node": "best single node, max_j cos(m_i, m'_j)",
}


def parser():
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    C.add_datasets_flag(p)
    p.add_argument("--runs", required=True, help="run folders under WORK/runs/ (ours')")
    p.add_argument("--work", default="data/experiments", help="where runs/ is")
    p.add_argument("--out", default=str(C.RESULTS), help="results folder")
    p.add_argument("--scenarios", default=",".join(SCENARIOS))
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--split", default="test")
    p.add_argument("--tag", default="auc_ceiling")
    p.add_argument("--pattern", default="{scenario}-s{seed}",
                   help="a run's folder name under WORK/runs/RUNS/ (e.g. val_study's "
                   "'{scenario}-w128s1-s{seed}')")  # fmt: skip
    return p


def row(scenario: str, model: str, seed, split: str, pairs) -> dict:
    aucs = diagnostics.retrieval_ceilings(pairs)
    head = {"scenario": scenario, "model": model, "seed": seed, "split": split}
    share = {"covisible_share": diagnostics.covisible_share(pairs)}
    contrast = diagnostics.match_contrast(pairs)
    return head | share | {f"auc_{k}": aucs[k] for k in QUERIES} | contrast


def markdown(rows: list[dict], command: str) -> str:
    lines = [
        "# Where the retrieval AUC is lost",
        "",
        f"Command: `{command}`. Retrieval AUC of each scenario's {rows[0]['split']} nodes "
        "against four queries (experiments/auc_ceiling.py); ours: mean ± std over seeds.",
        "",
        "| scenario | model | seeds | covisible share | "
        + " | ".join(TITLES[k] for k in QUERIES)
        + " | match cos / non-match std = contrast |",
        "|---|---|---|---|" + "---|" * (len(QUERIES) + 1),
    ]
    for scen in dict.fromkeys(r["scenario"] for r in rows):
        for model in ("ours", "ref_appearance_mean"):
            got = [r for r in rows if r["scenario"] == scen and r["model"] == model]
            if not got:
                continue
            cells = [C.mean_std([r[f"auc_{k}"] for r in got]) for k in QUERIES]
            share = C.fmt(float(np.mean([r["covisible_share"] for r in got])), 3)
            means = [float(np.mean([r[k] for r in got])) for k in CONTRAST]
            cells.append(" / ".join(C.fmt(x, 3) for x in means))
            cells = " | ".join(cells)
            lines.append(f"| {scen} | {model} | {len(got)} | {share} | {cells} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    scenarios = [s for s in args.scenarios.split(",") if s]
    data = C.datasets(args.data, SCENARIOS)
    missing = [s for s in scenarios if s not in data]
    if missing:
        raise SystemExit(f"--data has no dataset for {', '.join(missing)}")
    seeds = [int(s) for s in args.seeds.split(",") if s]
    rows = []
    for scen in scenarios:
        split = eval_inputs.load_splits(data[scen], [args.split])[0][args.split]
        models = []
        for seed in seeds:
            name = args.pattern.format(scenario=scen, seed=seed)
            run = Path(args.work) / "runs" / args.runs / name
            models.append((seed, *eval_inputs.load_checkpoint(run)[:2]))
        features = (models[0][2] if models else config_lib.Config()).data.features
        ref = diagnostics.reference_embeddings(split, "appearance_mean", features)
        rows.append(row(scen, "ref_appearance_mean", "", args.split, ref))
        for seed, params, cfg in models:
            rows.append(row(scen, "ours", seed, args.split, embed_split(params, cfg.model, split)))
            aucs = ", ".join(f"{k} {rows[-1][f'auc_{k}']:.3f}" for k in QUERIES)
            print(f"[{scen}] seed {seed}: {aucs}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    C.write_csv(out / f"{args.tag}.csv", rows)
    given = sys.argv[1:] if argv is None else argv
    command = "python experiments/auc_ceiling.py " + " ".join(given)
    (out / f"{args.tag}.md").write_text(markdown(rows, command))
    print(f"wrote {out / args.tag}.csv and .md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
