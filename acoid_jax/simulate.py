"""Simulate connected-driving scenarios on SUMO and record them as MCAP logs.

    python -m acoid_jax.simulate --scenario normal-1 --seconds 60 --seed 0 --out runs/sim
    python -m acoid_jax.simulate --scenario normal-1,crowd --seeds 0,1,2 --workers 2 --out runs/sim
    python -m acoid_jax.simulate --net my.net.xml.gz --seconds 30 --seed 3 --out runs/sim
    python -m acoid_jax.simulate --osm my-city.osm --seconds 60 --seed 0 --out runs/sim
    python -m acoid_jax.simulate --config my.toml --sim.seconds 30 --seeds 0,1

One ``.mcap`` and one ``.summary.json`` per run, plus ``summary.json`` over all runs.
Runs go to a ``spawn`` process pool (libsumo holds one simulation per process). A run
steps SUMO in a second process while the first senses and records (``--no-pipeline``:
one process); with ``--workers`` the workers fill the cores and each runs in-process
unless there are two cores per worker.

Like every command it takes ``--config FILE`` and ``--section.key value``: every default
is the ``[sim]`` section's, and the flags are aliases that override it: ``--scenario``
(sim.scenario; a comma list runs each), ``--net`` (sim.net), ``--osm`` (sim.osm),
``--seconds``, ``--equipped``, ``--sensor``, ``--hz``, ``--workers``, ``--pose-noise``,
``--detection-noise`` (sim.*), ``--out`` (default sim.logs). The two noise levels scale
the sensor preset's object position / yaw noise and its miss / false-positive rates
(1 = the preset; `acoid_jax.sim.sensor.with_noise`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from acoid_jax import cli
from acoid_jax import config as config_lib

# The flags that are [sim] values: (flag attribute, key).
SIM_FLAGS = (
    ("seconds", "seconds"),
    ("equipped", "equipped"),
    ("sensor", "sensor"),
    ("hz", "hz"),
    ("workers", "workers"),
    ("pose_noise", "pose_noise"),
    ("detection_noise", "detection_noise"),
)


def _parser() -> argparse.ArgumentParser:
    ap = cli.parser("python -m acoid_jax.simulate", __doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group()
    src.add_argument(
        "--scenario",
        help="scenario name(s), comma-separated: normal-1, normal-2, normal-3, crowd "
        "(sim.scenario)",
    )
    src.add_argument("--net", help="a SUMO network file (.net.xml or .net.xml.gz) (sim.net)")
    src.add_argument(
        "--osm",
        help="an OpenStreetMap extract (.osm or .osm.xml), converted by netconvert and "
        "cached in --out (docs/own-map.md) (sim.osm)",
    )
    ap.add_argument("--seconds", type=float, help="recorded simulated seconds (sim.seconds)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", help="comma-separated seeds (overrides --seed)")
    ap.add_argument("--out", help="output folder (default: sim.logs)")
    ap.add_argument("--workers", type=int, help="parallel processes (sim.workers)")
    ap.add_argument(
        "--equipped", type=int, help="connected vehicles (sim.equipped; 0 = per scenario)"
    )
    ap.add_argument("--sensor", choices=["camera", "lidar360"], help="sim.sensor")
    ap.add_argument("--hz", type=float, help="sensor frame rate (sim.hz)")
    ap.add_argument(
        "--pose-noise",
        type=float,
        help="times the sensor's object position and yaw noise (sim.pose_noise; 1 = preset)",
    )
    ap.add_argument(
        "--detection-noise",
        type=float,
        help="times the sensor's miss and false-positive rates (sim.detection_noise; 1 = preset)",
    )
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


def resolve_config(args, rest) -> tuple[config_lib.Config, list[str]]:
    """Defaults <- --config FILE <- --section.key overrides <- the flags, checked; and the
    scenario names of a comma-separated --scenario list (else None: the config's one)."""
    cfg = config_lib.resolve(args.config, list(rest))
    names = None
    where = dict(scenario=None, net=args.net, osm=args.osm)
    if args.scenario is not None:
        names = [s.strip() for s in args.scenario.split(",") if s.strip()]
        if not names:
            raise cli.UserError("--scenario: give at least one scenario name")
        where["scenario"] = names[0]
    if any(v is not None for v in where.values()):  # one network source replaces the other
        for key, value in where.items():
            default = "" if key != "scenario" else cfg.sim.scenario
            cfg = config_lib.update(cfg, "sim", key, default if value is None else value)
    for attr, key in SIM_FLAGS:
        if getattr(args, attr) is not None:
            cfg = config_lib.update(cfg, "sim", key, getattr(args, attr))
    return config_lib.check(cfg), names


@cli.entry
def main(argv=None) -> int:
    try:
        args, rest = _parser().parse_known_args(argv)
    except SystemExit as e:  # argparse printed its message (or --help); return, don't exit
        return int(e.code or 0)
    from acoid_jax.progress import bar
    from acoid_jax.sim import SimError, resolve, run_many
    from acoid_jax.sim import sensor as sensor_lib
    from acoid_jax.sim.runner import check_out_dir
    from acoid_jax.sim.sumo_proc import default_pipeline

    cfg, scenarios = resolve_config(args, rest)
    sim = cfg.sim
    out = args.out or sim.logs
    if sim.osm:
        from acoid_jax.sim import osm

        osm.check_osm(sim.osm)  # converted into --out below, once that is known good
        names = []
    else:
        names = [sim.net] if sim.net else scenarios or [sim.scenario]
    for n in names:
        resolve(n)  # unknown names and missing / malformed networks fail here, early
    try:
        seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else [args.seed]
    except ValueError:
        raise SimError(f"--seeds must be comma-separated integers, got {args.seeds!r}") from None
    check_out_dir(out)
    if sim.osm:
        names = [osm.convert(sim.osm, out, log=print)]
        resolve(names[0])
    (Path(out) / "config.toml").write_text(config_lib.dumps(cfg))

    common = dict(
        out_dir=out,
        equipped=sim.equipped or None,
        sensor=sensor_lib.of_config(sim),
        hz=sim.hz,
        warmup=args.warmup,
        scene_hz=args.scene_hz,
    )
    jobs = [
        dict(name_or_spec=n, seconds=sim.seconds, seed=s, **common) for n in names for s in seeds
    ]
    # W workers already keep W cores busy: a SUMO child per run pays off only with 2W.
    at_once = 1 if len(jobs) == 1 else max(1, min(sim.workers, len(jobs)))
    pipe = not args.no_pipeline and default_pipeline(at_once)
    jobs = [{**job, "pipeline": pipe} for job in jobs]
    show = not args.no_progress
    if len(jobs) == 1 or sim.workers == 1:
        results = []
        for job in jobs:
            b = bar(
                round(sim.seconds * sim.hz),
                f"{job['name_or_spec']} seed {job['seed']}",
                disable=not show,
            )
            results += run_many([job], 1, progress=b.update)
            b.close()
    else:
        b = bar(len(jobs), "runs", disable=not show)
        results = run_many(jobs, sim.workers, on_done=lambda _r: b.update(1))
        b.close()

    failed = [r for r in results if "error" in r]
    with open(os.path.join(out, "summary.json"), "w") as f:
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
    raise SystemExit(main())
