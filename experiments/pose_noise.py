"""Pose success against the sensor's noise (issue 15, item 4).

    python experiments/pose_noise.py --data normal-1=data/cache/normal-1-<hash> \
        --runs table1-scale --steps 1600 --batch 32 --baseline-steps 1600 --seeds 1,2 \
        --pose-noise 0,0.5,1,1.5,2,3 --detection-noise 0,1,2,3,4 --methods ours,random_sharing
    python experiments/pose_noise.py --quick            # tiny smoke version (trains)

The trained models of a Table I run (ours must be finished in WORK/runs/RUNS, as
experiments/pose.py --runs) are scored on the scenario's held-out test run simulated
again with a noisier (or cleaner) sensor: the same SUMO traffic (same scenario, seed,
length and rate), the sensor preset's object position / yaw noise times the pose-noise
level (`sim.pose_noise`) or its miss probabilities and false-positive rate times the
detection-noise level (`sim.detection_noise`; `acoid_jax.sim.sensor.with_noise`), one
axis at a time, the other at 1. Level 1 on both axes is the test run itself. Each τ is
chosen on the clean validation run, as in Table I, so the curve shows how a deployed
model degrades, not a model retuned per noise level. Per level: pose success
(translation error < 1 m, yaw error < 5°, k = 4, R = 3), no-estimate rate, median
errors, correspondences per pair, CoID F1.

The noisy runs are logged next to the test run's log (its name plus -pnX / -dnY) and
built into one-split datasets cached beside the dataset; both are reused. Resumable:
rows in the output CSV are kept (`--fresh` starts over). Writes
experiments/results/{tag}.{csv,md,png} (tag: pose_noise / pose_noise-quick, or --tag).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import _common as C
import numpy as np
import pose as P

from acoid_jax import cli, pipeline
from acoid_jax import config as config_lib
from acoid_jax import data as data_lib

FIELDS = (
    "scenario", "axis", "level", "method", "seed", "pairs", "nodes_per_pair",
    "covisible_per_pair", "success_rate",
    "no_estimate_rate", "median_t_err_m", "median_yaw_err_deg", "corr_per_pair",
    "inliers_per_pair", "f1", "bis", "tau", "seconds",
)  # fmt: skip
AXES = {"pose": "sim.pose_noise", "detection": "sim.detection_noise"}


def parse(argv):
    p = C.experiment_parser(__doc__)
    p.add_argument("--scenarios", default=None, help="default: those of --data (quick: normal-1)")
    p.add_argument("--methods", default="ours,random_sharing")
    p.add_argument("--seeds", default=None, help="training seeds (default 0,1,2; quick: 0)")
    p.add_argument("--pose-noise", default="0,0.5,1,1.5,2,3", help="levels of sim.pose_noise")
    p.add_argument("--detection-noise", default="0,1,2,3,4", help="sim.detection_noise levels")
    p.add_argument("--tag", default=None)
    p.add_argument("--fresh", action="store_true", help="ignore rows already in the CSV")
    C.add_datasets_flag(p)
    p.add_argument("--runs", default=None, help="ours' run folders under WORK/runs/ (as pose.py)")
    p.add_argument("--baseline-runs", default=None, help="the baselines' (default: --runs)")
    return C.parse(p, argv)


def levels(spec: str) -> list[float]:
    try:
        out = [float(x) for x in spec.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"noise levels must be comma-separated numbers, got {spec!r}") from None
    if any(x < 0 for x in out):
        raise SystemExit(f"noise levels must be >= 0, got {spec!r}")
    return out


def test_run(cfg: config_lib.Config, data_dir: Path | None) -> tuple[config_lib.Config, int, Path]:
    """(a config whose `data.log_path` is the test run's log, its seed, that log): of the
    built dataset `data_dir` (its manifest's one test source, read back from the log's
    metadata), else of `cfg`'s own test run."""
    if data_dir is None:
        seed = cfg.data.test_seeds[0]
        return cfg, seed, data_lib.log_path(cfg, seed)
    from acoid_jax.io import read_metadata

    sources = data_lib.read_manifest(data_dir).get("sources", {}).get("test", [])
    if len(sources) != 1:
        raise SystemExit(f"{data_dir}: expected one test run in the manifest, got {len(sources)}")
    path = Path(sources[0]["path"])
    meta = read_metadata(path)
    sim = dict(scenario=meta["scenario"], seconds=float(meta["seconds"]), hz=float(meta["hz"]))
    sim |= dict(sensor=meta["sensor"]["name"], logs=str(path.parent), net="", osm="")
    for equipped in (0, len(meta["equipped"])):  # the scenario's own number, or a set one
        got = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, **sim, equipped=equipped))
        if data_lib.log_path(got, int(meta["seed"])) == path:
            return got, int(meta["seed"]), path
    raise SystemExit(f"{path}: its name is not one this config gives a run ({meta['scenario']})")


def noisy_test(cfg, seed: int, data_dir: Path | None, axis: str, level: float, log=print):
    """The test split of the run `cfg`/`seed` simulated with `axis` noise at `level`
    (`cfg` from `test_run`): simulated where its log is missing, built into a one-split
    dataset (cached under data.cache, or beside `data_dir`)."""
    noisy = config_lib.apply_overrides(cfg, [f"--{AXES[axis]}", str(level)])
    path = data_lib.log_path(noisy, seed)
    if not path.is_file():
        log(f"    simulating {path.name}")
        data_lib.simulate(noisy, [seed])
    dcfg = noisy.data
    if data_dir is not None:  # the dataset's own windowing, cached beside it
        saved = data_lib.read_manifest(data_dir)["config"]
        fields = {f.name for f in dataclasses.fields(data_lib.DataConfig)}
        fields.discard("cache")
        saved = {k: tuple(v) if isinstance(v, list) else v for k, v in saved.items() if k in fields}
        dcfg = dataclasses.replace(dcfg, **saved, cache=str(Path(data_dir).parent))
    folder, _ = data_lib.build({"test": [path]}, dcfg, f"{path.stem}-test", log=log)
    return pipeline.splits(noisy, folder, ("test",), log=log)["test"]


def scene_counts(d: data_lib.PairData) -> dict:
    """Per test pair: the ego's current-frame detections and how many of them the
    collaborator's current frame sees too (ground-truth ids; false positives never match)."""
    ego = np.where(d.ego.mask[:, -1], d.ego.obj[:, -1], -1)  # [P, O]
    col = np.where(d.collab.mask[:, -1], d.collab.obj[:, -1], -2)
    covis = ((ego[:, :, None] == col[:, None, :]) & (ego[:, :, None] >= 0)).any(-1)
    return {
        "nodes_per_pair": float(np.asarray(d.ego.mask[:, -1]).sum(-1).mean()),
        "covisible_per_pair": float(covis.sum(-1).mean()),
    }


def _row(r: dict) -> dict:
    return {k: r[k] for k in FIELDS if k in r}


def plot(rows: list[dict], path: Path) -> bool:
    """Pose success against each axis' level, one line per method (mean ± std over seeds)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    fig, axes = plt.subplots(len(scenarios), 2, figsize=(9, 3.2 * len(scenarios)), squeeze=False)
    for i, scen in enumerate(scenarios):
        for j, axis in enumerate(AXES):
            ax = axes[i, j]
            sub = [r for r in rows if r["scenario"] == scen and r["axis"] == axis]
            for m in dict.fromkeys(r["method"] for r in sub):
                lv = sorted({float(r["level"]) for r in sub if r["method"] == m})
                ys = [[float(r["success_rate"]) for r in sub
                       if r["method"] == m and float(r["level"]) == x] for x in lv]  # fmt: skip
                mean, std = np.array([np.mean(y) for y in ys]), np.array([np.std(y) for y in ys])
                ax.errorbar(lv, mean, yerr=std, marker="o", capsize=3, label=m)
            ax.set_xlabel(f"{axis} noise (x the camera preset's)")
            ax.set_ylabel("pose success")
            ax.set_title(scen)
            ax.set_ylim(0, None)
            ax.grid(alpha=0.3)
            if sub:
                ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def markdown(rows: list[dict], note: str) -> str:
    lines = ["# Pose success against the sensor's noise (issue 15)", "", note, ""]
    for scen in dict.fromkeys(r["scenario"] for r in rows):
        for axis in AXES:
            sub = [r for r in rows if r["scenario"] == scen and r["axis"] == axis]
            if not sub:
                continue
            lv = sorted({float(r["level"]) for r in sub})
            methods = list(dict.fromkeys(r["method"] for r in sub))
            lines += [f"## {scen}: {axis} noise (pose success; mean ± std over seeds)", ""]
            lines += ["| method | seeds | " + " | ".join(f"× {x:g}" for x in lv) + " |"]
            lines += ["|---" * (2 + len(lv)) + "|"]
            for m in methods:
                cells = [
                    C.mean_std(
                        [
                            float(r["success_rate"])
                            for r in sub
                            if r["method"] == m and float(r["level"]) == x
                        ]
                    )  # fmt: skip
                    for x in lv
                ]
                n = len({int(r["seed"]) for r in sub if r["method"] == m})
                lines.append(f"| {m} | {n} | " + " | ".join(cells) + " |")
            if {"ours", "random_sharing"} <= set(methods):
                ratio = []
                for x in lv:
                    o, r_ = ([float(r["success_rate"]) for r in sub
                              if r["method"] == m and float(r["level"]) == x]
                             for m in ("ours", "random_sharing"))  # fmt: skip
                    ratio.append(f"{np.mean(o) / np.mean(r_):.2f}" if r_ and np.mean(r_) else "–")
                lines.append("| ours / random | | " + " | ".join(ratio) + " |")
            pairs = [next(int(r["pairs"]) for r in sub if float(r["level"]) == x) for x in lv]
            lines.append("| test pairs | | " + " | ".join(str(n) for n in pairs) + " |")
            for k, name in (("nodes_per_pair", "ego detections / pair"),
                            ("covisible_per_pair", "covisible / pair")):  # fmt: skip
                cells = [next(float(r[k]) for r in sub if float(r["level"]) == x) for x in lv]
                lines.append(f"| {name} | | " + " | ".join(f"{c:.2f}" for c in cells) + " |")
            lines.append("")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = parse(argv)
    cli.enable_compile_cache()
    methods = args.methods.split(",")
    unknown = set(methods) - set(P.METHODS)
    if unknown:
        raise SystemExit(f"unknown methods {sorted(unknown)}; allowed: {', '.join(P.METHODS)}")
    grid = [("pose", x) for x in levels(args.pose_noise)]
    grid += [("detection", x) for x in levels(args.detection_noise)]
    seeds = [int(s) for s in (args.seeds or ("0" if args.quick else "0,1,2")).split(",")]
    data = C.datasets(args.data, P.SCENARIOS)
    scenarios = (args.scenarios or ",".join(data) or "normal-1").split(",")
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = args.tag or ("pose_noise-quick" if args.quick else "pose_noise")
    runs = work / "runs" / (args.runs or tag)
    base_runs = work / "runs" / args.baseline_runs if args.baseline_runs else runs
    rows = [] if args.fresh else P.read_rows(out / f"{tag}.csv")
    key = lambda r: (r["scenario"], r["axis"], float(r["level"]), r["method"], int(r["seed"]))  # noqa: E731
    have = {key(r) for r in rows}
    t0, sizes = time.perf_counter(), None
    cmd = " ".join(sys.argv[1:] if argv is None else argv)

    def flush():
        note = (
            f"Command (last run): `python experiments/pose_noise.py {cmd}`; {sizes}. "
            "Each level re-simulates the test run (same traffic) with the sensor's noise "
            "scaled on one axis; τ from the clean validation run; collaborator -> ego, "
            "k = 4 nodes per round, R = 3 rounds; success = translation error < 1 m and yaw "
            "error < 5° (no estimate = failure)."
        )
        order = {m: i for i, m in enumerate(P.METHODS)}
        rows.sort(key=lambda r: (r["scenario"], r["axis"], order.get(r["method"], 99),
                                 float(r["level"]), int(r["seed"])))  # fmt: skip
        C.write_csv(out / f"{tag}.csv", rows, list(FIELDS))
        (out / f"{tag}.md").write_text(markdown(rows, note))
        plot(rows, out / f"{tag}.png")

    for scen in scenarios:
        cfg = C.scenario_config(scen, args, logs=work / "logs", cache=work / "cache")
        sizes = sizes or C.describe(cfg, args)
        data_dir = Path(data[scen]) if scen in data else None
        names = ("train", "val", "test")
        splits = pipeline.splits(cfg, data_dir, names, log=lambda s: print("   ", s))
        run_cfg, test_seed, _ = test_run(cfg, data_dir)
        for axis, level in grid:
            todo = [(m, s) for s in seeds for m in methods
                    if (scen, axis, level, m, s) not in have]  # fmt: skip
            if not todo:
                continue
            print(f"[{scen}] {axis} noise x{level:g} ({time.perf_counter() - t0:.0f} s)")
            test = splits["test"]  # level 1: the test run itself
            if level != 1.0:
                test = noisy_test(run_cfg, test_seed, data_dir, axis, level)
            here = {**splits, "test": test}
            counts = scene_counts(test)
            for seed in seeds:
                mine = [m for m, s in todo if s == seed]
                got = {}
                if set(mine) & set(P.OURS):
                    got |= P.ours_rows(cfg, here, runs / f"{scen}-s{seed}", seed, mine,
                                       require_run=bool(args.runs))  # fmt: skip
                for name in [m for m in mine if m not in P.OURS]:
                    out_b = base_runs / f"{scen}-{name}-s{seed}"
                    got[name] = P.baseline_row(name, cfg, here, seed, args, out=out_b)
                for name, r in got.items():
                    r = {"scenario": scen, "axis": axis, "level": level, "method": name,
                         "seed": seed, **counts, **r}  # fmt: skip
                    rows.append(_row(r))
                flush()
    flush()
    print((out / f"{tag}.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
