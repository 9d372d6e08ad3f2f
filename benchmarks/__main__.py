"""``python -m benchmarks [--full] [--only NAME ...] [--skip NAME ...] [--out DIR]``

Runs every benchmark, each in its own process (a fresh XLA client, no cross-talk
between torch's and XLA's thread pools beyond what each benchmark does itself), one
after the other, and prints a summary with the wall time of each. By default each
benchmark runs in its quick mode (the whole suite in under 10 minutes on a 2-core
machine) and writes to benchmarks/results/quick/; ``--full`` runs the full modes (more
batches, sizes and repetitions; about 40 minutes) into benchmarks/results/.
peer_pyg is skipped with a message when torch / torch_geometric do not import (the
``bench`` extra), sim_throughput when libsumo does not.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def _jobs(quick: bool, out: Path) -> dict[str, tuple[list[str], tuple[str, ...]]]:
    """name -> (argv after `python`, modules that must import)."""
    q = ["--quick"] if quick else []
    o = str(out)
    return {
        "peer_pyg": (
            ["-m", "benchmarks.peer_pyg", *q, "--out", o],
            ("torch", "torch_geometric"),
        ),
        "roofline": (["-m", "benchmarks.roofline", *q, "--out", o], ()),
        "scaling": (["-m", "benchmarks.scaling", *q, "--out", o], ()),
        "embed_throughput": (
            [
                "benchmarks/embed_throughput.py",
                *(
                    ["--sizes", "paper", "--batches", "1", "64", "256", "--min-time", "0.5"]
                    if quick
                    else []
                ),
                "--out",
                str(out / "embed_throughput.json"),
            ],
            (),
        ),
        "train_throughput": (
            [
                "benchmarks/train_throughput.py",
                *(
                    ["--sizes", "paper", "--batches", "64", "--min-time", "0.5"]
                    + ["--profile-batch", "0"]  # the profile is in the full mode only
                    if quick
                    else []
                ),
                "--out",
                str(out / "train_throughput.json"),
            ],
            (),
        ),
        "alternating": (
            [
                "benchmarks/alternating.py",
                *(["--rounds", "3", "--min-time", "0.5"] if quick else []),
                "--out",
                str(out / "alternating.json"),
            ],
            (),
        ),
        "sweep_throughput": (
            ["benchmarks/sweep_throughput.py", *q, "--out", str(out / "sweep_throughput.json")],
            (),
        ),
        "sim_throughput": (
            ["benchmarks/sim_throughput.py", *(["--seconds", "10"] if quick else []), "--out", o],
            ("libsumo",),
        ),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n\n")[1])
    ap.add_argument("--full", action="store_true", help="every benchmark's full mode (~40 min)")
    ap.add_argument("--quick", action="store_true", help="the default (kept for old scripts)")
    ap.add_argument("--only", nargs="+", default=None, help="run only these")
    ap.add_argument("--skip", nargs="+", default=[], help="leave these out")
    ap.add_argument("--out", default=None, help="results folder")
    args = ap.parse_args(argv)
    quick = not args.full
    out = Path(args.out) if args.out else (RESULTS / "quick" if quick else RESULTS)
    out.mkdir(parents=True, exist_ok=True)
    jobs = _jobs(quick, out)
    unknown = set(args.only or []) | set(args.skip)
    unknown -= set(jobs)
    if unknown:
        print(f"unknown benchmark(s) {sorted(unknown)}; choose from {list(jobs)}", file=sys.stderr)
        return 2
    names = [n for n in (args.only or jobs) if n not in args.skip]
    summary = []
    t_all = time.perf_counter()
    for name in names:
        cmd, needs = jobs[name]
        missing = [m for m in needs if importlib.util.find_spec(m) is None]
        if missing:
            print(f"== {name}: SKIPPED ({', '.join(missing)} not installed)", flush=True)
            summary.append(dict(name=name, status="skipped", missing=missing))
            continue
        print(f"== {name}: python {' '.join(cmd)}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call([sys.executable, *cmd], cwd=ROOT)
        wall = time.perf_counter() - t0
        print(
            f"== {name}: {'ok' if rc == 0 else f'FAILED (exit {rc})'} in {wall:.0f} s", flush=True
        )
        summary.append(dict(name=name, status="ok" if rc == 0 else "failed", rc=rc, wall_s=wall))
    total = time.perf_counter() - t_all
    print(f"\nsuite {'(quick) ' if quick else '(full) '}finished in {total:.0f} s")
    for s in summary:
        print(f"  {s['name']:18s} {s['status']:8s} {s.get('wall_s', 0):6.0f} s")
    (out / "suite.json").write_text(
        json.dumps(dict(quick=quick, total_s=total, jobs=summary), indent=1) + "\n"
    )
    return 0 if all(s["status"] != "failed" for s in summary) else 1


if __name__ == "__main__":
    raise SystemExit(main())
