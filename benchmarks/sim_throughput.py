"""Simulation throughput: simulated seconds per wall second and sensor frames per second.

    python benchmarks/sim_throughput.py [--seconds 60] [--target] [--out benchmarks/results]

For normal-1 and crowd: one run as a two-process pipeline (SUMO stepping in a child,
sensing + recording in the parent) and one in-process, back to back, then two seeds in
two ``spawn`` Pool workers (aggregate rate; Pool workers are daemonic, so each runs
in-process). ``--target`` adds the acceptance run: 300 s of crowd, 10 connected vehicles
at 10 Hz, simulated, sensed and recorded (goal: < 60 s wall on a 2-core machine), also
both ways back to back. Each run reports its phase times (setup = network + demand
generation + SUMO load + equipped vehicles; sumo = warm-up, steps and state queries, in
the child for the pipeline; wait = the parent blocked on the child's frames; sense =
sensor model; record = encoding, writing, statistics) and the 1-min load around it.
Frames/s counts vehicle frames (one equipped vehicle's detections at one time step).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import machine_info


def _run(job: dict) -> dict:
    from acoid_jax.sim import run_scenario

    with tempfile.TemporaryDirectory() as d:
        s = run_scenario(job["scenario"], job["seconds"], job["seed"], d, **job.get("kw", {}))
        s["mcap_bytes"] = os.path.getsize(s["path"])
        with open(s["path"], "rb") as f:
            s["sha256"] = hashlib.sha256(f.read()).hexdigest()
    return s


def _row(label: str, runs: list, wall: float, load0: tuple) -> dict:
    sim = sum(r["seconds"] for r in runs)
    vframes = sum(r["frames"] * r["equipped"] for r in runs)
    return {
        "case": label,
        "runs": len(runs),
        "pipeline": [r["pipeline"] for r in runs],
        "load_1min": [round(load0[0], 2), round(os.getloadavg()[0], 2)],
        "simulated_s": sim,
        "wall_s": round(wall, 2),
        "sim_s_per_wall_s": round(sim / wall, 3),
        "frames_per_s": round(sum(r["frames"] for r in runs) / wall, 1),
        "vehicle_frames_per_s": round(vframes / wall, 1),
        "detections": sum(r["detections"] for r in runs),
        "mcap_mb": round(sum(r["mcap_bytes"] for r in runs) / 1e6, 2),
        "timing": [r["timing"] for r in runs],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--target", action="store_true", help="also the 300-s crowd acceptance run")
    ap.add_argument("--only-target", action="store_true")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args(argv)
    import libsumo

    env = machine_info(
        sumo=libsumo.getVersion()[1], machine=platform.machine(), loadavg_start=os.getloadavg()
    )
    print(json.dumps(env))
    rows = []
    ctx = multiprocessing.get_context("spawn")
    cases = [] if args.only_target else ["normal-1", "crowd"]
    ways = (("pipeline", True), ("in-process", False))
    for name in cases:
        for how, pipe in ways:
            t, load0 = time.perf_counter(), os.getloadavg()
            one = _run(
                {"scenario": name, "seconds": args.seconds, "seed": 0, "kw": {"pipeline": pipe}}
            )
            rows.append(_row(f"{name} 1 run, {how}", [one], time.perf_counter() - t, load0))
            print(json.dumps(rows[-1]), flush=True)
        jobs = [{"scenario": name, "seconds": args.seconds, "seed": s} for s in (1, 2)]
        t, load0 = time.perf_counter(), os.getloadavg()
        with ctx.Pool(2) as pool:
            two = pool.map(_run, jobs)
        rows.append(_row(f"{name} 2 workers", two, time.perf_counter() - t, load0))
        print(json.dumps(rows[-1]), flush=True)
    if args.target or args.only_target:
        kw = {"equipped": 10, "hz": 10.0}
        for how, pipe in ways:
            t, load0 = time.perf_counter(), os.getloadavg()
            r = _run(
                {"scenario": "crowd", "seconds": 300.0, "seed": 0, "kw": {**kw, "pipeline": pipe}}
            )
            label = f"crowd 300 s, 10 equipped, 10 Hz, {how} (target < 60 s)"
            rows.append(_row(label, [r], time.perf_counter() - t, load0))
            rows[-1]["sha256"] = r["sha256"]
            print(json.dumps(rows[-1]), flush=True)
    env["loadavg_end"] = os.getloadavg()
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "sim_throughput.json"), "w") as f:
        json.dump({"env": env, "rows": rows}, f, indent=2)
    print(
        f"{'case':64s} {'sim s/wall s':>12s} {'frames/s':>9s} {'veh-frames/s':>12s} "
        f"{'wall s':>8s} {'load':>10s}"
    )
    for r in rows:
        load = "-".join(f"{x:.1f}" for x in r["load_1min"])
        print(
            f"{r['case']:64s} {r['sim_s_per_wall_s']:12.2f} {r['frames_per_s']:9.1f} "
            f"{r['vehicle_frames_per_s']:12.1f} {r['wall_s']:8.1f} {load:>10s}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
