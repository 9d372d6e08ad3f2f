"""Throughput and scaling benchmarks of acoid_jax (``python -m benchmarks`` runs them all).

Modules: embed_throughput, sweep_throughput, sim_throughput, peer_pyg (against PyTorch
Geometric), scaling, roofline. Each writes its results under benchmarks/results/.
This package's helpers are light: jax, torch and matplotlib are imported by the
functions that need them.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import time
from pathlib import Path

__all__ = ["RESULTS", "cpu_model", "machine_info", "timeit", "write_json", "md_table"]

RESULTS = Path(__file__).resolve().parent / "results"


# Flags that set a CPU's matmul peak: the kinds our sessions alternate between differ here.
_VECTOR_UNITS = (("avx512f", "AVX-512"), ("avx512_bf16", "AVX512_BF16"), ("amx_bf16", "AMX"))


def _first_block(cpuinfo: str) -> dict[str, str]:
    """The `key: value` lines of the first processor in /proc/cpuinfo's text."""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        if not line.strip():
            if fields:
                break
            continue
        key, sep, value = line.partition(":")
        if sep:
            fields.setdefault(key.strip(), value.strip())
    return fields


def cpu_model(cpuinfo: str | None = None) -> str:
    """The CPU as every figure must name it: model name, family / model, and the vector
    units that set its peak, e.g. 'AMD EPYC (family 25 model 17; AVX-512, AVX512_BF16,
    no AMX)'. Virtual machines often hide the marketing name ('AMD EPYC'), so family,
    model and flags are what tell two kinds apart. `cpuinfo`: /proc/cpuinfo's text (read
    when None); without one, the platform's processor string or 'unknown'."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    f = _first_block(cpuinfo)
    name = f.get("model name") or platform.processor() or "unknown"
    if "flags" not in f:
        return name
    flags = set(f["flags"].split())
    units = [label if flag in flags else f"no {label}" for flag, label in _VECTOR_UNITS]
    where = f"family {f['cpu family']} model {f['model']}; " if "cpu family" in f else ""
    return f"{name} ({where}{', '.join(units)})"


def machine_info(**extra) -> dict:
    """CPU model, cores, load, versions and date: printed at the top of every benchmark."""
    import jax
    import numpy as np

    info = {
        "date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "device": str(jax.devices()[0]),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
    info.update(extra)
    return info


def timeit(fn, *args, min_time: float = 1.0, min_reps: int = 3, max_reps: int = 10_000):
    """Median seconds per call of ``fn(*args)`` after one warm-up call.

    The result of every call is passed through ``jax.block_until_ready`` (a no-op on
    torch tensors and other non-JAX values), so asynchronous dispatch is not timed.
    returns: (median_s, reps, first_call_s)
    """
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < min_reps or (
        time.perf_counter() - start < min_time and len(times) < max_reps
    ):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2], len(times), first


def write_json(name: str, payload: dict, out_dir: Path | str | None = None) -> Path:
    out = Path(out_dir) if out_dir is not None else RESULTS
    out.mkdir(parents=True, exist_ok=True)
    path = out / name
    path.write_text(json.dumps(payload, indent=1, default=float) + "\n")
    return path


def md_table(rows: list[dict], cols: list[tuple[str, str, str]]) -> str:
    """A Markdown table: cols = [(key, header, format spec)]."""
    head = "| " + " | ".join(h for _, h, _ in cols) + " |"
    sep = "|" + "|".join("---:" for _ in cols) + "|"
    lines = [head, sep]
    for r in rows:
        cells = []
        for key, _, spec in cols:
            v = r.get(key, "")
            cells.append(format(v, spec) if isinstance(v, int | float) and spec else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
