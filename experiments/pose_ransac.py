"""RANSAC's settings for the relative pose, chosen on the validation runs (issue 15).

    python experiments/pose_ransac.py --data normal-1=data/cache/normal-1-<hash>,... \
        --runs table1-w128 --steps 4000 --batch 32 --tag pose_ransac-w128
    python experiments/pose_ransac.py --quick --runs pose-quick   # tiny smoke version

For every scenario, training seed and setting (inlier threshold in metres × minimum
inliers × putative correspondences, `--putative matched,received`): our finished model
from its run folder (`--runs TAG`, Table I's; never retrained: a missing or unfinished
run stops the script), τ chosen on the validation run as experiments/pose.py chooses
it, then the pose success on the **validation** run of ours and of random sharing (the
same model and matcher, random query nodes). The test runs are not read. The setting
with the best mean ours success over the scenarios and seeds is the one to score the
test runs with: `pose.py --inlier-m X --min-inliers N --putative P`. Writes
experiments/results/{tag}.{csv,md} (tag: pose_ransac / pose_ransac-quick).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import _common as C
import pose as P

from acoid_jax import cli, pipeline
from acoid_jax.pose_eval import PUTATIVE, PoseOptions

FIELDS = (
    "scenario", "seed", "inlier_m", "min_inliers", "putative", "ours_success", "random_success",
    "ratio", "ours_no_estimate", "random_no_estimate", "ours_inliers_per_pair", "tau",
)  # fmt: skip


def parse(argv):
    p = C.experiment_parser(__doc__)
    p.add_argument("--scenarios", default=",".join(C.SCENARIOS))
    p.add_argument("--seeds", default="0", help="training seeds (their run folders)")
    p.add_argument("--runs", required=True, help="run folders under WORK/runs/ (ours' finished)")
    p.add_argument("--inlier-m", default="0.5,1,1.5,2,3", help="inlier thresholds, metres")
    p.add_argument("--min-inliers", default="3", help="minimum inlier counts")
    p.add_argument("--putative", default=PoseOptions().putative,
                   help=f"RANSAC's correspondences, any of {','.join(PUTATIVE)}")  # fmt: skip
    p.add_argument("--tag", default=None, help="output name (default pose_ransac[-quick])")
    C.add_datasets_flag(p)
    return C.parse(p, argv)


def settings(args) -> list[PoseOptions]:
    """Every (putatives, inlier threshold, minimum inliers) of the grid, as PoseOptions."""
    try:
        ms = [float(x) for x in args.inlier_m.split(",") if x]
        ns = [int(x) for x in args.min_inliers.split(",") if x]
    except ValueError as err:
        raise SystemExit(f"--inlier-m / --min-inliers: expected numbers ({err})") from None
    if not ms or not ns or min(ms) <= 0 or min(ns) < 2:
        raise SystemExit("--inlier-m needs thresholds > 0, --min-inliers counts >= 2")
    ps = [x for x in getattr(args, "putative", PoseOptions().putative).split(",") if x]
    if not ps or set(ps) - set(PUTATIVE):
        raise SystemExit(f"--putative {ps}: choose from {', '.join(PUTATIVE)}")
    return [PoseOptions(inlier_m=m, min_inliers=n, putative=q) for q in ps for n in ns for m in ms]


def row(scen: str, seed: int, opts: PoseOptions, got: dict) -> dict:
    ours, rand = got["ours"], got["random_sharing"]
    ratio = ours["success_rate"] / rand["success_rate"] if rand["success_rate"] else float("nan")
    return {
        "scenario": scen,
        "seed": seed,
        "inlier_m": opts.inlier_m,
        "min_inliers": opts.min_inliers,
        "putative": opts.putative,
        "ours_success": ours["success_rate"],
        "random_success": rand["success_rate"],
        "ratio": ratio,
        "ours_no_estimate": ours["no_estimate_rate"],
        "random_no_estimate": rand["no_estimate_rate"],
        "ours_inliers_per_pair": ours["inliers_per_pair"],
        "tau": ours["tau"],
    }


def best(rows: list[dict]) -> tuple[float, int, str, float]:
    """(inlier_m, min_inliers, putative, mean ours success) with the best mean over every
    scenario and seed; ties keep the default's setting, then the earlier one."""
    default = PoseOptions()
    keys = list(dict.fromkeys(_key(r) for r in rows))
    mean = {
        k: sum(float(r["ours_success"]) for r in rows if _key(r) == k)
        / sum(1 for r in rows if _key(r) == k)
        for k in keys
    }
    top = max(mean.values())
    tied = [k for k in keys if mean[k] == top]
    own = (default.inlier_m, default.min_inliers, default.putative)
    return (*(own if own in tied else tied[0]), top)


def _key(r: dict) -> tuple[float, int, str]:
    return float(r["inlier_m"]), int(r["min_inliers"]), r.get("putative") or "matched"


def markdown(rows: list[dict], note: str) -> str:
    lines = ["# RANSAC's settings on the validation runs (issue 15)", "", note, ""]
    lines += ["| scenario | seed | putatives | inlier m | min inliers | ours success "
              "| random success | ours / random | ours no estimate |"]  # fmt: skip
    lines += ["|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['scenario']} | {r['seed']} | {_key(r)[2]} | {float(r['inlier_m']):g} "
            f"| {r['min_inliers']} "
            f"| {float(r['ours_success']):.4f} | {float(r['random_success']):.4f} "
            f"| {float(r['ratio']):.2f} | {float(r['ours_no_estimate']):.4f} |"
        )
    if rows:
        m, n, q, top = best(rows)
        d = PoseOptions()
        lines += ["", f"Best mean ours success on validation: {q} putatives, inlier {m:g} m, "
                  f"min inliers {n} ({top:.4f}); default {d.putative}, {d.inlier_m:g} m, "
                  f"{d.min_inliers}."]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = parse(argv)
    cli.enable_compile_cache()
    grid = settings(args)
    scenarios = args.scenarios.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = args.tag or ("pose_ransac-quick" if args.quick else "pose_ransac")
    data = C.datasets(args.data, C.SCENARIOS)
    runs = work / "runs" / args.runs
    rows, t0 = [], time.perf_counter()
    cmd = " ".join(sys.argv[1:] if argv is None else argv)
    for scen in scenarios:
        cfg = C.scenario_config(scen, args, logs=work / "logs", cache=work / "cache")
        splits = pipeline.splits(cfg, data.get(scen), ("train", "val", "test"), log=print)
        for seed in seeds:
            for opts in grid:
                got = P.ours_rows(
                    cfg, splits, runs / f"{scen}-s{seed}", seed, ["ours", "random_sharing"],
                    log=lambda s: None, require_run=True, split="val", opts=opts,
                )  # fmt: skip
                rows.append(row(scen, seed, opts, got))
                r = rows[-1]
                what = f"{opts.putative}, inlier {opts.inlier_m:g} m, min {opts.min_inliers}"
                print(f"[{scen}] seed {seed}, {what}: ours {r['ours_success']:.3f}, "
                      f"random {r['random_success']:.3f}")  # fmt: skip
    note = (
        f"Command: `python experiments/pose_ransac.py {cmd}` "
        f"({(time.perf_counter() - t0) / 60:.1f} min). Validation runs only; collaborator -> "
        "ego, k = 4 nodes per round, R = 3 rounds, after the last round; success = "
        "translation error < 1 m and yaw error < 5° (no estimate = failure)."
    )
    C.write_csv(out / f"{tag}.csv", rows, list(FIELDS))
    (out / f"{tag}.md").write_text(markdown(rows, note))
    print((out / f"{tag}.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
