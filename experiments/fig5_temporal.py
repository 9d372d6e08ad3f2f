"""Fig. 5 (left) of the paper: BIS against the window length T = 1..8.

    python experiments/fig5_temporal.py             # normal-1, T = 1..8, seeds 0,1,2
    python experiments/fig5_temporal.py --quick     # T = 1, 3; seed 0; tiny sizes
    python experiments/fig5_temporal.py --data data/cache/normal-1-<hash> --windows 1,3,5


For each T the dataset is rebuilt from the same logs with `data.window = T` (with `--data`,
the last T frames of that built dataset's windows: the same graphs), our model
is trained once per seed, τ chosen on validation and the test run scored at k = 4, R = 3.
One seed's spread in Table I (BIS ± 0.1) is as large as the differences between windows,
so the figure is the mean ± std over seeds. Writes experiments/results/
fig5_temporal{,-quick}.csv (one row per T and seed, with node accuracy, retrieval AUC
and the temporal-mean reference's values at that T), fig5_temporal{,-quick}-mean.csv
(mean and std per T) and .png.

Resumable in parts: rows already in the output CSV (same T and seed) are kept, not
recomputed, and the mean, std and plot cover every row there, so
`--windows 3 --seeds 1` adds one cell to a figure made before. Rows of other settings
belong under another `--tag`.
"""

from __future__ import annotations

import time
from pathlib import Path

import _common as C
import numpy as np

from acoid_jax import cli, pipeline

COLUMNS = (*C.METRICS, *C.DIAGNOSTICS)  # per run: P, R, F1, BIS, node accuracy, AUC


def kept_rows(path: Path) -> list[dict]:
    """The rows of the CSV at `path` (an earlier call's output), window and seed as ints
    and every metric as a float; [] when there is none."""
    return [
        {k: int(v) if k in ("window", "seed") else float(v) for k, v in r.items()}
        for r in C.read_csv(path)
    ]


def seeds_label(summary: list[dict]) -> str:
    """'3 seeds', or '2-3 seeds' where the windows have different numbers of them."""
    lo, hi = min(r["seeds"] for r in summary), max(r["seeds"] for r in summary)
    return f"{lo if lo == hi else f'{lo}-{hi}'} seed{'s' * (hi > 1)}"


def summarise(rows: list[dict], windows: list[int]) -> list[dict]:
    """Per window: mean and sample std (0 for one seed) of every metric over the seeds."""
    out = []
    for t in windows:
        mine = [r for r in rows if r["window"] == t]
        row = {"window": t, "seeds": len(mine)}
        for m in (*COLUMNS, *(f"ref_mean_{c}" for c in COLUMNS)):
            v = np.array([r[m] for r in mine], float)
            row[f"{m}_mean"] = float(v.mean())
            row[f"{m}_std"] = float(v.std(ddof=1)) if len(v) > 1 else 0.0
        out.append(row)
    return out


def main(argv=None) -> int:
    p = C.experiment_parser(__doc__)
    p.add_argument("--scenario", default="normal-1")
    p.add_argument("--windows", default=None, help="comma list (default 1..8; quick 1,3)")
    p.add_argument("--seeds", default=None, help="training seeds (default 0,1,2; quick 0)")
    p.add_argument("--tag", default=None, help="output name (default fig5_temporal[-quick])")
    p.add_argument("--data", default=None, help="a built dataset of --scenario, window >= max T")
    args = C.parse(p, argv)
    cli.enable_compile_cache()
    windows = [
        int(t) for t in (args.windows or ("1,3" if args.quick else "1,2,3,4,5,6,7,8")).split(",")
    ]
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = args.tag or ("fig5_temporal-quick" if args.quick else "fig5_temporal")
    seeds = [int(s) for s in (args.seeds or ("0" if args.quick else "0,1,2")).split(",")]
    rows, t0 = kept_rows(out / f"{tag}.csv"), time.perf_counter()
    done = {(r["window"], r["seed"]) for r in rows}
    for t in windows:
        todo = [s for s in seeds if (t, s) not in done]
        if not todo:
            print(f"T={t}: seeds {seeds} kept from {out / f'{tag}.csv'}")
            continue
        cfg = C.scenario_config(
            args.scenario,
            args,
            logs=work / "logs",
            cache=work / "cache",
            extra=["--data.window", str(t)],
        )
        splits = pipeline.splits(cfg, args.data, log=lambda s: print("   ", s))
        for seed in todo:
            run_dir = work / "runs" / tag / f"T{t}-s{seed}"
            got = C.ours_rows(cfg, splits, run_dir, seed)
            ref = got["ref_appearance_mean"]  # the learning-free level at this T
            rows.append(
                {"window": t, "seed": seed, **{m: got["ours"][m] for m in COLUMNS}}
                | {f"ref_mean_{m}": ref[m] for m in COLUMNS}
            )
            print(f"T={t} seed {seed}: BIS {got['ours']['bis']:.4f}, F1 {got['ours']['f1']:.4f}")
    rows.sort(key=lambda r: (r["window"], r["seed"]))
    windows = sorted({r["window"] for r in rows})  # the figure covers every kept row
    refs = [f"ref_mean_{m}" for m in COLUMNS]
    C.write_csv(out / f"{tag}.csv", rows, ["window", "seed", *COLUMNS, *refs])
    summary = summarise(rows, windows)
    C.write_csv(out / f"{tag}-mean.csv", summary)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(4, 3))
        ax.plot([r["window"] for r in rows], [r["bis"] for r in rows], ".", color="0.6")
        ax.errorbar(
            windows,
            [r["bis_mean"] for r in summary],
            yerr=[r["bis_std"] for r in summary],
            fmt="o-",
            capsize=3,
            label=f"mean ± std, {seeds_label(summary)}",
        )
        ax.legend(fontsize=7)
        ax.set_xlabel("window length T (frames)")
        ax.set_ylabel("BIS (collaborator → ego)")
        ax.set_title(f"{args.scenario}, k = 4, R = 3")
        fig.tight_layout()
        fig.savefig(out / f"{tag}.png", dpi=120)
    except ImportError:
        print("matplotlib not installed (pip install '.[plot]'): CSV only")
    print(f"{tag}: wall {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
