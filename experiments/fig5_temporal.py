"""Fig. 5 (left) of the paper: BIS against the window length T = 1..8.

    python experiments/fig5_temporal.py             # normal-1, T = 1..8
    python experiments/fig5_temporal.py --quick     # T = 1, 3; tiny sizes

For each T the dataset is rebuilt from the same logs with `data.window = T`, our model
is trained, τ chosen on validation and the test run scored at k = 4, R = 3.
Writes experiments/results/fig5_temporal{,-quick}.{csv,png}.
"""

from __future__ import annotations

import csv
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _common as C  # noqa: E402


def main(argv=None) -> int:
    p = C.experiment_parser(__doc__)
    p.add_argument("--scenario", default="normal-1")
    p.add_argument("--windows", default=None, help="comma list (default 1..8; quick 1,3)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    base = C.sizes_from(args)
    windows = [
        int(t) for t in (args.windows or ("1,3" if args.quick else "1,2,3,4,5,6,7,8")).split(",")
    ]
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = "fig5_temporal-quick" if args.quick else "fig5_temporal"
    rows, t0 = [], time.perf_counter()
    for t in windows:
        sizes = dataclasses.replace(base, window=t)
        cfg = C.scenario_config(args.scenario, sizes, logs=work / "logs", cache=work / "cache")
        splits, _ = C.dataset(cfg, log=lambda s: print("   ", s))
        got = C.run_ours(cfg, splits, work / "runs" / tag / f"T{t}", args.seed, log=print)
        rows.append({"window": t, **{m: got["ours"][m] for m in C.METRICS}})
        print(f"T={t}: BIS {got['ours']['bis']:.4f}, F1 {got['ours']['f1']:.4f}")
    with open(out / f"{tag}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, ["window", *C.METRICS])
        w.writeheader()
        w.writerows(rows)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(4, 3))
        ax.plot([r["window"] for r in rows], [r["bis"] for r in rows], "o-")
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
