"""Simulate connected-driving scenarios on SUMO and record them as MCAP logs.

    python -m acoid_jax.simulate --scenario normal-1 --seconds 60 --seed 0 --out runs/sim
    python -m acoid_jax.simulate --scenario normal-1,crowd --seeds 0,1,2 --workers 2 --out runs/sim
    python -m acoid_jax.simulate --net my.net.xml.gz --seconds 30 --seed 3 --out runs/sim
    python -m acoid_jax.simulate --osm my-city.osm --seconds 60 --seed 0 --out runs/sim

One ``.mcap`` and one ``.summary.json`` per run, plus ``summary.json`` over all runs.
Runs go to a ``spawn`` process pool (libsumo holds one simulation per process). A run
steps SUMO in a second process while the first senses and records (``--no-pipeline``:
one process); with ``--workers`` the workers fill the cores and each runs in-process
unless there are two cores per worker.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m acoid_jax.simulate", description=__doc__.split("\n\n")[0]
    )
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--scenario", help="scenario name(s), comma-separated: normal-1, normal-2, normal-3, crowd"
    )
    src.add_argument("--net", help="a SUMO network file (.net.xml or .net.xml.gz)")
    src.add_argument(
        "--osm",
        help="an OpenStreetMap extract (.osm or .osm.xml), converted by netconvert and "
        "cached in --out (docs/own-map.md)",
    )
    ap.add_argument("--seconds", type=float, default=60.0, help="recorded simulated seconds")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", help="comma-separated seeds (overrides --seed)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--workers", type=int, default=1, help="parallel processes")
    ap.add_argument(
        "--equipped", type=int, default=None, help="connected vehicles (default: per scenario)"
    )
    ap.add_argument("--sensor", default="camera", choices=["camera", "lidar360"])
    ap.add_argument("--hz", type=float, default=10.0, help="sensor frame rate")
    ap.add_argument("--warmup", type=float, default=None, help="simulated seconds before recording")
    ap.add_argument(
        "--scene-hz", type=float, default=1.0, help="rate of the Foxglove /scene channel (0 = off)"
    )
    ap.add_argument(
        "--no-pipeline",
        action="store_true",
        help="run SUMO in the same process as the sensing and recording (default: a "
        "second process steps SUMO on a machine with two or more cores; not with --workers "
        "filling the cores)",
    )
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from acoid_jax.progress import bar
    from acoid_jax.sim import SimError, resolve, run_many
    from acoid_jax.sim.runner import check_out_dir
    from acoid_jax.sim.sumo_proc import default_pipeline

    try:
        if args.osm:
            from acoid_jax.sim import osm

            osm.check_osm(args.osm)  # converted into --out below, once that is known good
            names = []
        else:
            names = (
                [args.net]
                if args.net
                else [s.strip() for s in args.scenario.split(",") if s.strip()]
            )
        if args.net and not str(args.net).endswith((".net.xml", ".net.xml.gz")):
            raise SimError(f"--net needs a .net.xml or .net.xml.gz file, got {args.net}")
        for n in names:
            resolve(n)  # unknown names and missing / malformed networks fail here, early
        try:
            seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else [args.seed]
        except ValueError:
            raise SimError(
                f"--seeds must be comma-separated integers, got {args.seeds!r}"
            ) from None
        if args.seconds <= 0 or args.hz <= 0 or args.workers < 1:
            raise SimError("--seconds, --hz and --workers must be positive")
        check_out_dir(args.out)
        if args.osm:
            names = [osm.convert(args.osm, args.out, log=print)]
            resolve(names[0])
    except SimError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    common = dict(
        out_dir=args.out,
        equipped=args.equipped,
        sensor=args.sensor,
        hz=args.hz,
        warmup=args.warmup,
        scene_hz=args.scene_hz,
    )
    jobs = [
        dict(name_or_spec=n, seconds=args.seconds, seed=s, **common) for n in names for s in seeds
    ]
    # W workers already keep W cores busy: a SUMO child per run pays off only with 2W.
    at_once = 1 if len(jobs) == 1 else max(1, min(args.workers, len(jobs)))
    pipe = not args.no_pipeline and default_pipeline(at_once)
    jobs = [{**job, "pipeline": pipe} for job in jobs]
    show = not args.no_progress
    if len(jobs) == 1 or args.workers == 1:
        results = []
        for job in jobs:
            b = bar(
                round(args.seconds * args.hz),
                f"{job['name_or_spec']} seed {job['seed']}",
                disable=not show,
            )
            results += run_many([job], 1, progress=b.update)
            b.close()
    else:
        b = bar(len(jobs), "runs", disable=not show)
        results = run_many(jobs, args.workers, on_done=lambda _r: b.update(1))
        b.close()

    failed = [r for r in results if "error" in r]
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump({"runs": results}, f, indent=2, sort_keys=True)
    for r in results:
        if "error" in r:
            print(f"error: {r['error']}", file=sys.stderr)
        else:
            oc = r["object_count"]
            print(
                f"{os.path.basename(r['path'])}: {r['frames']} frames, "
                f"{r['detections']} detections, {r['objects']} objects, "
                f"median {oc.get('median')} per frame, "
                f"{r['covisible_pairs']} covisible pairs, {r['wall_s']} s"
            )
    return 2 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
