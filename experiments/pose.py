"""Relative pose and the fused object list from the correspondences (issue 15, item 5).

    python experiments/pose.py                          # full: 4 scenarios x 3 seeds
    python experiments/pose.py --quick                  # tiny smoke version
    python experiments/pose.py --scenarios normal-1 --seeds 1   # one cell; rows are kept
    python experiments/pose.py --data normal-1=data/cache/normal-1-<hash>,... --tag pose-scale \
        --runs table1-scale --steps 1600 --batch 32 --baseline-steps 1600  # Table I's models

For every scenario and training seed: train our model and each baseline (Table I's
sizes and protocol: k = 4 nodes per round, R = 3 rounds, every τ chosen on the
validation run by CoID F1), then on the held-out test run the collaborator -> ego match
after the last round -> correspondences -> RANSAC -> the collaborator's pose in the ego
frame, scored against the logged ground-truth poses (success: translation error < 1 m
and yaw error < 5°), and the fused object list (duplicates left, objects gained,
merged-position error). Rows:

* ours, ours_ne: our model, sharing policy "ours" / "ours_ne" (`pose_eval`);
* random_sharing: our model's embeddings and matcher, random query nodes
  (policy "random", its own τ chosen on validation with that policy);
* gcn_gm, dgmc, bdgm: the baselines, random query nodes (`baselines.pose`).

`--data` takes built datasets (as table1.py); `--runs TAG` reads and writes the run
folders under WORK/runs/TAG (default: the tag), so with Table I's tag and settings its
trained models are loaded, not retrained (ours must be there, finished, or the script
stops; a baseline's missing folder is trained into); `--baseline-runs` points the
baselines elsewhere (e.g. a plateau-budget Table I).

Resumable: rows already in the output CSV (same scenario, method, seed) are kept and not
recomputed (`--fresh` starts over); results are written after every row, and the
tables show every method in the CSV, not only this call's `--methods`. Writes
experiments/results/{tag}.{csv,md} (tag: pose / pose-quick, or --tag).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import _common as C
import numpy as np

from acoid_jax import cli, coid_eval, pipeline, pose_eval, pose_tally, run_folders
from acoid_jax import config as config_lib
from acoid_jax.baselines import pose as bpose

SCENARIOS = C.SCENARIOS
OURS = ("ours", "ours_ne", "random_sharing")  # one trained model
METHODS = (*OURS, *pipeline.BASELINE_NAMES)
POLICY = {"ours": "ours", "ours_ne": "ours_ne", "random_sharing": "random"}
PUTATIVE_TEXT = {  # what RANSAC's correspondences are (--putative), in the notes
    "matched": "CoID's matches",
    "received": "every received node and its best own node (CoID's τ or not)",
}
FIELDS = (
    "scenario", "method", "seed", "pairs", "success_rate", "no_estimate_rate",
    "median_t_err_m", "median_yaw_err_deg", "success_by_rounds", "corr_per_pair",
    "inliers_per_pair", "duplicates_per_pair", "gained_per_pair", "added_per_pair",
    "merged_per_pair", "merged_correct_frac", "merged_err_m", "f1", "bis", "tau", "seconds",
    "success_by_k", "success_grid", "inlier_m", "min_inliers", "putative",
)  # fmt: skip
SHOWN = (  # (column, header) of the Markdown tables
    ("success_rate", "pose success"),
    ("no_estimate_rate", "no estimate"),
    ("median_t_err_m", "median t err (m)"),
    ("median_yaw_err_deg", "median yaw err (°)"),
    ("corr_per_pair", "correspondences/pair"),
    ("duplicates_per_pair", "duplicates/pair"),
    ("gained_per_pair", "gained/pair"),
    ("merged_err_m", "merged err (m)"),
    ("f1", "CoID F1"),
)


def parse(argv):
    p = C.experiment_parser(__doc__)
    p.add_argument("--scenarios", default=",".join(SCENARIOS))
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--seeds", default=None, help="training seeds (default 0,1,2; quick: 0)")
    p.add_argument("--tag", default=None, help="output name (default pose / pose-quick)")
    p.add_argument("--fresh", action="store_true", help="ignore rows already in the CSV")
    C.add_datasets_flag(p)
    p.add_argument(
        "--runs",
        default=None,
        help="run folders under WORK/runs/ (default: the tag): ours' <scenario>-s<seed> and "
        "the baselines' <scenario>-<method>-s<seed>; a finished run of the same settings "
        "is loaded, not retrained (e.g. Table I's: --runs table1-scale)",
    )
    p.add_argument("--baseline-runs", default=None, help="the baselines' (default: --runs)")
    p.add_argument(
        "--split",
        default="test",
        choices=("test", "val"),
        help="the split scored (τ is chosen on val either way); val for choosing the "
        "RANSAC settings (experiments/pose_ransac.py)",
    )
    p.add_argument("--inlier-m", type=float, default=pose_eval.PoseOptions().inlier_m,
                   help="RANSAC inlier threshold, metres")  # fmt: skip
    p.add_argument("--min-inliers", type=int, default=pose_eval.PoseOptions().min_inliers,
                   help="fewer RANSAC inliers: no estimate")  # fmt: skip
    p.add_argument("--putative", default=pose_eval.PoseOptions().putative,
                   choices=pose_eval.PUTATIVE,
                   help="RANSAC's correspondences: CoID's matches, or every received node "
                        "with its best own node")  # fmt: skip
    p.add_argument(
        "--sweep-k",
        default="",
        help="also pose success at these k per round (e.g. 1,2,8), same τ: after R rounds "
        "in the tables, after every round in {tag}-heatmap-SCENARIO.png (Fig. 4-style)",
    )
    return C.parse(p, argv)


def row_from_metrics(m: dict, extra: dict) -> dict:
    """One CSV row of a `pose_metrics` dict (per-pair fusion rates)."""
    n, f = m["pairs"], m["fusion"]
    nan = float("nan")
    return {
        "pairs": n,
        "success_rate": m["success_rate"],
        "no_estimate_rate": m["no_estimate_rate"],
        "median_t_err_m": nan if m["median_t_err_m"] is None else m["median_t_err_m"],
        "median_yaw_err_deg": nan if m["median_yaw_err_deg"] is None else m["median_yaw_err_deg"],
        "success_by_rounds": ";".join(f"{x:.4f}" for x in m["success_by_rounds"]),
        "corr_per_pair": m["correspondences_per_pair"],
        "inliers_per_pair": m["inliers_per_pair"],
        "duplicates_per_pair": f["duplicates"] / n,
        "gained_per_pair": f["gained"] / n,
        "added_per_pair": f["n_added"] / n,
        "merged_per_pair": f["n_merged"] / n,
        "merged_correct_frac": f["n_merged_correct"] / f["n_merged"] if f["n_merged"] else nan,
        "merged_err_m": nan if f["merged_err_m"] is None else f["merged_err_m"],
    } | extra


def _sweep(grid, ks) -> dict:
    """{"success_by_k": "k:success;..." after the last round, "success_grid":
    "k:round1/round2/...;..." after every round}, grid rows 1.. (`_grid`)."""
    last = [f"{k}:{x:.4f}" for k, x in zip(ks, grid.success_rate[1:, -1], strict=True)]
    every = [
        f"{k}:" + "/".join(f"{x:.4f}" for x in row)
        for k, row in zip(ks, grid.success_rate[1:], strict=True)
    ]
    return {"success_by_k": ";".join(last), "success_grid": ";".join(every)}


def success_grid(row) -> dict[int, list[float]]:
    """{k: [pose success after round 1..R]} of a row's "success_grid" ({} without one)."""
    cells = [c.split(":") for c in (row.get("success_grid") or "").split(";") if c]
    return {int(k): [float(x) for x in v.split("/")] for k, v in cells}


def write_heatmaps(rows, methods, out: Path, tag: str) -> list[Path]:
    """Fig. 4-style heat maps of pose success over k per round × rounds (mean over the
    seeds), one PNG per scenario with a grid, one panel per method: {tag}-heatmap-S.png.
    [] without matplotlib."""
    try:
        from acoid_jax import plots

        plots._pyplot()
    except ImportError:
        return []
    written = []
    for s in dict.fromkeys(r["scenario"] for r in rows):
        by_m = {}
        for m in methods:
            grids = [success_grid(r) for r in rows if r["scenario"] == s and r["method"] == m]
            grids = [g for g in grids if g]
            if grids:
                by_m[m] = grids
        if not by_m:
            continue
        ks = sorted(set.intersection(*(set(g) for gs in by_m.values() for g in gs)))
        if not ks:
            continue
        mean = np.array([[np.mean([g[k] for g in gs], axis=0) for k in ks] for gs in by_m.values()])
        path = out / f"{tag}-heatmap-{s}.png"
        plots.plot_sweep_heatmaps(mean, np.array(ks), list(by_m), path, label="pose success")
        written.append(path)
    return written


def _grid(budgets, ks) -> np.ndarray:
    """[1 + len(ks), R]: the operating point, then each k in every round."""
    sweep = [np.full_like(budgets, k) for k in ks]
    return np.stack([budgets, *sweep])


def _context(score: pipeline.Score, t0: float) -> dict:
    r = score.row()
    return {
        "f1": r["f1"],
        "bis": r["bis"],
        "tau": score.tau.value,
        "seconds": time.perf_counter() - t0,
    }


def _check_settings(rows, opts: pose_eval.PoseOptions, path) -> None:
    """A CSV holds rows of one RANSAC setting: rows kept from it (they record theirs;
    rows from before the columns existed are taken as they are, and as "matched" where
    they have no putative column) must have this call's."""
    got = {
        (float(r["inlier_m"]), int(r["min_inliers"]), r.get("putative") or "matched")
        for r in rows
        if r.get("inlier_m")
    }
    want = (opts.inlier_m, opts.min_inliers, opts.putative)
    if got - {want}:
        raise SystemExit(
            f"{path} holds rows at RANSAC settings {sorted(got)} (inlier m, min inliers, "
            f"putatives), this call's are {want}: pass them (--inlier-m, --min-inliers, "
            "--putative) or another --tag"
        )


def options(args) -> pose_eval.PoseOptions:
    """The RANSAC settings of the command line (the defaults where a script has none; the
    success test stays the default's)."""
    default = pose_eval.PoseOptions()
    inlier_m = getattr(args, "inlier_m", default.inlier_m)
    min_inliers = getattr(args, "min_inliers", default.min_inliers)
    putative = getattr(args, "putative", default.putative)
    if not inlier_m > 0 or min_inliers < 2:
        raise SystemExit(f"--inlier-m {inlier_m} must be > 0 and --min-inliers {min_inliers} >= 2")
    if putative not in pose_eval.PUTATIVE:
        raise SystemExit(f"--putative {putative!r}: choose one of {pose_eval.PUTATIVE}")
    return default._replace(
        inlier_m=float(inlier_m), min_inliers=int(min_inliers), putative=putative
    )


def ours_embedded(cfg, splits, out: Path, seed: int, split: str, require_run: bool):
    """Ours fitted (`require_run`: the finished run in `out` loaded, or the script stops)
    and embedded on val and `split`: (Embedded, τ chosen on val with policy "ours")."""
    if require_run:
        why = run_folders.ours_status(out, config_lib.update(cfg, "train", "seed", seed),
                                      splits["train"])  # fmt: skip
        if why:
            raise SystemExit(f"--runs: {why} (it would be retrained there)")
    ours = pipeline.fit("ours", cfg, splits, seed=seed, out=out)
    emb = pipeline.embed(ours, cfg, splits, sorted({"val", split}))
    return emb, pipeline.choose_tau(emb, cfg, seed=seed)


def ours_rows(
    cfg,
    splits,
    out: Path,
    seed: int,
    methods,
    ks=(),
    log=print,
    require_run: bool = False,
    split: str = "test",
    opts: pose_eval.PoseOptions = pose_eval.PoseOptions(),
) -> dict[str, dict]:
    """Train ours (`require_run`: load the finished run in `out`, or stop); {method: row}
    for ours / ours_ne (one τ, chosen with policy "ours") and random_sharing (its own τ,
    chosen with policy "random"), scored on `split` with the RANSAC settings `opts`;
    `ks`: the bandwidth sweep."""
    t0 = time.perf_counter()
    emb, tau_ours = ours_embedded(cfg, splits, out, seed, split, require_run)
    log(f"    ours (seed {seed}): trained in {time.perf_counter() - t0:.0f} s")
    taus = {"ours": tau_ours}
    rand_cfg = config_lib.update(cfg, "sharing", "policy", "random")
    match_kw = coid_eval.match_options(cfg.eval.matcher, cfg.eval.scale)
    budgets = pipeline.operating_point(cfg)
    grid = _grid(budgets, ks)
    rows = {}
    for name in [m for m in OURS if m in methods]:
        t1 = t0 if not rows else time.perf_counter()  # the first row carries the training
        pol = POLICY[name]
        if pol == "random" and "random" not in taus:
            taus["random"] = pipeline.choose_tau(emb, rand_cfg, seed=seed)
        tau = taus["random" if pol == "random" else "ours"]
        g = pose_eval.pose_grid(
            splits[split], emb.pairs[split], grid, len(budgets), pol, tau.value, seed=seed,
            k_max=cfg.sharing.k_max, lam=cfg.sharing.lam, pair_batch=64, options=opts,
            **match_kw,
        )  # fmt: skip
        score = pipeline.score(emb, cfg, policy=pol, split=split, seed=seed, tau=tau)
        extra = _context(score, t1) | (_sweep(g, ks) if ks else {})
        extra |= {"inlier_m": opts.inlier_m, "min_inliers": opts.min_inliers,
                  "putative": opts.putative}  # fmt: skip
        rows[name] = row_from_metrics(pose_tally.metrics_from_grid(g, opts), extra)
        log(f"    {name}: pose success {rows[name]['success_rate']:.3f} (tau {tau.value:.3f})")
    return rows


def baseline_row(
    name: str, cfg, splits, seed: int, args, ks=(), log=print, out: Path | None = None
) -> dict:
    """Train baseline `name` (into the run folder `out`, where a finished run of the same
    settings is loaded instead), choose τ on val, pose and fusion on `args.split` with
    the RANSAC settings of `args` (and the bandwidth sweep over `ks`)."""
    t0 = time.perf_counter()
    split, opts = getattr(args, "split", "test"), options(args)
    b = pipeline.fit(name, cfg, splits, seed=seed, out=out, **C.fit_options(args))
    tau = pipeline.choose_tau(b, cfg, splits, seed=seed)
    budgets = pipeline.operating_point(cfg)
    g = bpose.pose_grid(
        b.module, b.params, b.cfg, splits[split], _grid(budgets, ks), len(budgets), tau.value,
        seed=seed, k_max=cfg.sharing.k_max, options=opts,
    )  # fmt: skip
    score = pipeline.score(b, cfg, splits, split=split, seed=seed, tau=tau)
    extra = _context(score, t0) | (_sweep(g, ks) if ks else {})
    extra |= {"inlier_m": opts.inlier_m, "min_inliers": opts.min_inliers,
              "putative": opts.putative}  # fmt: skip
    row = row_from_metrics(pose_tally.metrics_from_grid(g, opts), extra)
    log(f"    {name} (seed {seed}): {row['seconds']:.0f} s, pose success {row['success_rate']:.3f}")
    return row


read_rows = C.read_csv  # pose_noise reads its CSV through this name


def _f(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


def _total_minutes(rows) -> float:
    return float(np.nansum([_f(r.get("seconds")) for r in rows])) / 60


def _mean(rows, key) -> float:
    v = np.array([_f(r.get(key)) for r in rows])
    return float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")


def _by_k(row) -> dict[int, float]:
    cells = [c.split(":") for c in (row.get("success_by_k") or "").split(";") if c]
    return {int(k): float(v) for k, v in cells}


def _sweep_table(rows, methods) -> list[str]:
    """Pose success after R rounds against k per round (rows with a sweep), per scenario."""
    ks = sorted({k for r in rows for k in _by_k(r)})
    if not ks:
        return []
    lines = ["## Pose success against the bandwidth (k nodes per round, after R rounds)", ""]
    lines += ["| scenario | method | " + " | ".join(f"k = {k}" for k in ks) + " |"]
    lines += ["|---" * (2 + len(ks)) + "|"]
    for s in dict.fromkeys(r["scenario"] for r in rows):
        for m in methods:
            rs = [_by_k(r) for r in rows if r["scenario"] == s and r["method"] == m]
            if any(rs):
                cells = [C.mean_std([d.get(k, float("nan")) for d in rs]) for k in ks]
                lines.append(f"| {s} | {m} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def markdown(rows: list[dict], methods, note: str) -> str:
    lines = ["# Relative pose and fusion from the correspondences (issue 15)", "", note, ""]
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    targets = []
    for s in scenarios:
        lines += [f"## {s}", ""]
        lines += ["| method | seeds | " + " | ".join(h for _, h in SHOWN) + " |"]
        lines += ["|---" * (2 + len(SHOWN)) + "|"]
        for m in methods:
            rs = [r for r in rows if r["scenario"] == s and r["method"] == m]
            if rs:
                cells = [C.mean_std([_f(r.get(k)) for r in rs]) for k, _ in SHOWN]
                lines.append(f"| {m} | {len(rs)} | " + " | ".join(cells) + " |")
        lines.append("")
        succ = {
            m: _mean([r for r in rows if r["scenario"] == s and r["method"] == m], "success_rate")
            for m in methods
            if any(r["scenario"] == s and r["method"] == m for r in rows)
        }
        targets.append((s, succ))
    lines += _sweep_table(rows, methods)
    lines += ["## Targets (mean pose success over seeds)", ""]
    lines += ["| scenario | ours | random sharing | ours / random (≥ 2) | best baseline | ahead |"]
    lines += ["|---|---|---|---|---|---|"]
    for s, succ in targets:
        ours, rand = succ.get("ours", float("nan")), succ.get("random_sharing", float("nan"))
        base = {m: v for m, v in succ.items() if m in pipeline.BASELINE_NAMES}
        best = max(base, key=base.get) if base else None
        ratio = ours / rand if rand > 0 else float("inf") if ours > 0 else float("nan")
        ahead = "n/a" if best is None else ("yes" if ours > base[best] else "no")
        cell = "–" if best is None else f"{best} {base[best]:.4f}"
        lines.append(f"| {s} | {ours:.4f} | {rand:.4f} | {ratio:.2f} | {cell} | {ahead} |")
    return "\n".join(lines) + "\n"


def write(out: Path, tag: str, rows, methods, note: str) -> None:
    order = {m: i for i, m in enumerate(METHODS)} | {s: i for i, s in enumerate(SCENARIOS)}

    def key(r):
        return (
            order.get(r["scenario"], 99),
            r["scenario"],
            int(r["seed"]),
            order.get(r["method"], 99),
        )

    rows = sorted(rows, key=key)
    C.write_csv(out / f"{tag}.csv", rows, list(FIELDS))
    # every method in the CSV, not only this call's: a one-cell rerun keeps the whole table
    kept = {r["method"] for r in rows}
    shown = [m for m in METHODS if m in methods or m in kept]
    (out / f"{tag}.md").write_text(markdown(rows, shown, note))
    write_heatmaps(rows, shown, out, tag)


def main(argv=None) -> int:
    args = parse(argv)
    cli.enable_compile_cache()
    scenarios = args.scenarios.split(",")
    methods = args.methods.split(",")
    unknown = set(methods) - set(METHODS)
    if unknown:
        raise SystemExit(f"unknown methods {sorted(unknown)}; allowed: {', '.join(METHODS)}")
    seeds = [int(s) for s in (args.seeds or ("0" if args.quick else "0,1,2")).split(",")]
    ks = [int(k) for k in args.sweep_k.split(",") if k]
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = args.tag or ("pose-quick" if args.quick else "pose")
    data = C.datasets(args.data, SCENARIOS)
    runs = work / "runs" / (args.runs or tag)
    base_runs = work / "runs" / args.baseline_runs if args.baseline_runs else runs
    rows = [] if args.fresh else read_rows(out / f"{tag}.csv")
    _check_settings(rows, options(args), out / f"{tag}.csv")
    have = {(r["scenario"], r["method"], int(r["seed"])) for r in rows}
    t0, sizes = time.perf_counter(), None
    cmd = " ".join(sys.argv[1:] if argv is None else argv)

    computed = [0]

    def flush():
        note = (
            f"Command (last run): `python experiments/pose.py {cmd}`; its wall time "
            f"{(time.perf_counter() - t0) / 60:.1f} min ({computed[0]} rows computed, the rest "
            f"kept from the CSV); every row's own time summed (the `seconds` column; ours' "
            f"training counted in its first row): {_total_minutes(rows):.1f} min; sizes: "
            f"{sizes}. Scored on the {args.split} split. Collaborator -> ego, "
            f"k = 4 nodes per round, R = 3 rounds, after the last round; RANSAC inliers within "
            f"{args.inlier_m:g} m, at least {args.min_inliers} (else no estimate), from "
            f"{PUTATIVE_TEXT[args.putative]}; success = "
            "translation error < 1 m and yaw error < 5° (no estimate = failure); medians over "
            "the pairs with an estimate; mean ± std over training seeds; fusion counts per "
            "scored pair."
        )
        write(out, tag, rows, methods, note)

    for scen in scenarios:
        cfg = C.scenario_config(scen, args, logs=work / "logs", cache=work / "cache")
        if sizes is None:
            sizes = C.describe(cfg, args)
            print(f"{tag}: scenarios {scenarios}, methods {methods}, seeds {seeds}, {sizes}")
        todo = [(m, s) for s in seeds for m in methods if (scen, m, s) not in have]
        if not todo:
            print(f"[{scen}] every row already in {tag}.csv")
            continue
        print(f"[{scen}] data ({time.perf_counter() - t0:.0f} s)")
        names = ("train", "val", "test")
        splits = pipeline.splits(cfg, data.get(scen), names, log=lambda s: print("   ", s))
        for seed in seeds:
            mine = [m for m, s in todo if s == seed]
            if set(mine) & set(OURS):
                run = runs / f"{scen}-s{seed}"
                got = ours_rows(cfg, splits, run, seed, mine, ks, require_run=bool(args.runs),
                                split=args.split, opts=options(args))  # fmt: skip
                for name, r in got.items():
                    rows.append({"scenario": scen, "method": name, "seed": seed, **r})
                    computed[0] += 1
                flush()
            for name in [m for m in mine if m not in OURS]:
                out_b = base_runs / f"{scen}-{name}-s{seed}"
                r = baseline_row(name, cfg, splits, seed, args, ks, out=out_b)
                rows.append({"scenario": scen, "method": name, "seed": seed, **r})
                computed[0] += 1
                flush()  # a long run that is stopped keeps every finished row
    flush()
    print((out / f"{tag}.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
