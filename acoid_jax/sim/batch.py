"""Many simulation runs, in parallel ``spawn`` processes (libsumo: one simulation each)."""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

from acoid_jax.sim import sensor as sensor_lib
from acoid_jax.sim.scenarios import SimError


def _job(job: dict) -> dict:
    """One run in a worker process; a SimError comes back as data, not a traceback."""
    from acoid_jax.sim.runner import run_scenario

    try:
        return run_scenario(**job)
    except SimError as exc:
        return {"error": str(exc), "scenario": str(job["name_or_spec"]), "seed": job["seed"]}


def run_many(jobs: list, workers: int = 1, on_done=None, progress=None) -> list:
    """Summaries of ``run_scenario(**job)`` for each job, in job order.

    ``workers > 1`` uses a ``spawn`` pool (never ``fork``: the parent may hold JAX).
    Failed runs give ``{"error": message, ...}``. ``on_done(summary)`` is called as runs
    finish; ``progress`` (frame callback) is passed to in-process runs only. A job's
    ``pipeline`` is passed on as given (default in-process; see ``run_scenario``).
    """
    results = []
    if workers <= 1 or len(jobs) == 1:
        for job in jobs:
            res = _job({**job, "progress": progress} if progress else job)
            results.append(res)
            if on_done:
                on_done(res)
        return results
    n = min(workers, len(jobs))
    ctx = multiprocessing.get_context("spawn")
    # An executor, not mp.Pool: a worker that dies (a crash inside SUMO) raises
    # BrokenProcessPool here instead of hanging the pool forever.
    with ProcessPoolExecutor(n, mp_context=ctx) as pool:
        for res in pool.map(_job, jobs):
            results.append(res)
            if on_done:
                on_done(res)
    return results


def simulate_many(sim_cfg, seeds: list, paths: list, workers: int | None = None) -> list:
    """Simulate ``sim_cfg`` (acoid_jax.config.SimConfig) once per seed into ``paths``.

    Raises SimError naming every failed run.
    """
    jobs = [
        dict(
            name_or_spec=sim_cfg.net or sim_cfg.scenario,
            seconds=sim_cfg.seconds,
            seed=int(seed),
            out_dir=os.path.dirname(os.fspath(path)) or ".",
            name=os.path.basename(os.fspath(path)).removesuffix(".mcap"),
            equipped=sim_cfg.equipped or None,  # 0 = the scenario's own number
            sensor=sensor_lib.of_config(sim_cfg),
            hz=sim_cfg.hz,
        )
        for seed, path in zip(seeds, paths, strict=True)
    ]
    res = run_many(jobs, workers if workers is not None else sim_cfg.workers)
    failed = [r["error"] for r in res if "error" in r]
    if failed:
        raise SimError("; ".join(failed))
    return res
