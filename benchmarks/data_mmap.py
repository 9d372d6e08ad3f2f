"""Loading a dataset split in RAM vs memory-mapped: peak RSS and time per `take`.

    python -m benchmarks.data_mmap COMPRESSED.npz UNCOMPRESSED.npz [--out DIR]

COMPRESSED is a split as the caches before 2026-12-15 hold it (np.savez_compressed),
UNCOMPRESSED the same split as `data.save_split` writes it now (e.g. made with
`npzmap.copy_stored`; never convert a cache other jobs are reading). Each mode runs in
its own process: load the split, take 10 random batches of 32 pairs (the RSS peak,
`ru_maxrss`, and its anonymous / file-backed parts are read after them), then time 1000
more takes. "cold" first evicts the file's pages from the page cache (posix_fadvise
DONTNEED, that file only), so the takes read from disk; "warm" first reads the whole
file. Writes data_mmap.json (benchmarks/results/ or --out).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

MODES = {  # name: (which file, load_split keyword arguments, page cache: cold/warm/as is)
    "ram, compressed (old cache)": ("compressed", {"mmap": False}, ""),
    "ram, uncompressed": ("uncompressed", {"mmap": False}, ""),
    "mmap, verify (the default)": ("uncompressed", {}, "cold"),
    "mmap, no verify, warm cache": ("uncompressed", {"verify": False}, "warm"),
    "mmap, no verify, cold cache": ("uncompressed", {"verify": False}, "cold"),
}
TAKES = 1000  # timed takes after the 10 of the RSS peak


def _status() -> dict:
    """This process's RSS split (MB): anonymous (the heap) and file-backed (mapped pages
    of the page cache: counted in ru_maxrss, but clean and reclaimable)."""
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            key = line.split(":")[0]
            if key in ("RssAnon", "RssFile"):
                out[f"{key.lower()}_mb"] = int(line.split()[1]) / 1024
    return out


def _one(path: str, kwargs: dict, cache: str) -> dict:
    import numpy as np

    from acoid_jax import data

    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    fd = os.open(path, os.O_RDONLY)
    if cache == "cold":
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    elif cache == "warm":  # every page in the page cache, as after a full read
        while os.read(fd, 8 << 20):
            pass
    os.close(fd)
    t0 = time.perf_counter()
    split = data.load_split(path, **kwargs)
    load_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    for _ in range(10):
        split.take(rng.choice(split.size, 32, replace=False))
    peak, split_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, _status()
    times = []
    for _ in range(TAKES):
        idx = rng.choice(split.size, 32, replace=False)
        t0 = time.perf_counter()
        split.take(idx)
        times.append(time.perf_counter() - t0)
    times.sort()
    return {
        "pairs": split.size,
        "load_s": load_s,
        "rss_before_load_mb": base / 1024,
        "peak_rss_mb": peak / 1024,
        **split_rss,
        "take32_median_ms": 1e3 * times[len(times) // 2],
        "take32_p90_ms": 1e3 * times[int(0.9 * len(times))],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("compressed")
    p.add_argument("uncompressed")
    p.add_argument("--out", default=None)
    p.add_argument("--_one", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args._one:  # a child: one mode
        which, kwargs, cache = MODES[args._one]
        print(json.dumps(_one(getattr(args, which), kwargs, cache)))
        return 0
    from benchmarks import machine_info, md_table, write_json

    rows = []
    for mode in MODES:
        cmd = [sys.executable, "-m", "benchmarks.data_mmap", args.compressed, args.uncompressed]
        out = subprocess.run([*cmd, "--_one", mode], capture_output=True, text=True, check=True)
        rows.append({"mode": mode} | json.loads(out.stdout.strip().splitlines()[-1]))
        print(rows[-1], flush=True)
    cols = [
        ("mode", "mode", ""),
        ("load_s", "load s", ".2f"),
        ("peak_rss_mb", "peak RSS MB", ".0f"),
    ]
    cols += [("rssanon_mb", "of it anon MB", ".0f"), ("rssfile_mb", "file MB", ".0f")]
    cols += [("take32_median_ms", "take(32) ms median", ".2f"), ("take32_p90_ms", "p90", ".2f")]
    print(md_table(rows, cols))
    sizes = {k: os.path.getsize(getattr(args, k)) for k in ("compressed", "uncompressed")}
    info = machine_info(files={k: getattr(args, k) for k in sizes}, file_bytes=sizes)
    print(write_json("data_mmap.json", {"machine": info, "rows": rows}, args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
