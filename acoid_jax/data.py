"""From MCAP logs to padded datasets of vehicle pairs, split by simulation run.

The pairs of each log come from :func:`acoid_jax.log_pairs.pairs_from_log` (every
`stride`-th frame, every two equipped vehicles within `comm_range` that share a
covisible object, both vehicles' last T frames slotted into static [T, O] grids); here
they are stacked into :class:`PairData` per split. Splits are by simulation run (seed),
never by frame of one run, so test windows share nothing with training windows.

A dataset is cached as ``<cache>/<name>-<hash>/{train,val,test}.npz`` plus a
``manifest.json`` (source logs and their hashes, the data config, counts, overflow
drops). The hash covers the logs' content and the data config, so changing either
builds a new dataset instead of silently reusing a stale one. Splits are written
uncompressed, so :func:`load_split` memory-maps them (``take`` reads a batch's rows, not
the split); the compressed splits of older caches still load, into RAM.

:func:`synthetic_pairs` makes a small dataset with the same fields *without* SUMO, for
unit tests of the learning machinery; it is never used for reported results.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from acoid_jax import npzmap
from acoid_jax.config import Config, DataConfig
from acoid_jax.graph import Detections, Pair, STGraph, slot_window, stack_graphs
from acoid_jax.log_pairs import (  # noqa: F401 (the features: re-exported)
    Counts,
    feature_dim,
    node_features,
    num_classes,
    pairs_from_log,
)
from acoid_jax.npzmap import InRamWarning as CompressedSplitWarning  # noqa: F401


class DataError(Exception):
    """A missing or corrupt dataset; the message names the file."""


class PairData(NamedTuple):
    """A batch of pairs (NumPy or JAX), leading axis P: a `graph.Pair` (`.pair`, what
    every model and baseline reads) plus where each pair comes from and the vehicles'
    poses; a loaded split's arrays may be read-only memory maps (`take` copies the rows
    it picks).

    ego, collab: STGraph with feat [P, T, O, F], pos [P, T, O, 3], mask [P, T, O], obj [P, T, O]
    run:  [P] int32  simulation seed the pair comes from
    step: [P] int32  frame index within that run
    ego_pose, col_pose: [P, 4] float64 (x, y, z, yaw) the two vehicles' ground-truth
        global poses at `step` (for visualisation only, never a model input); None in
        synthetic data and in datasets built before they were saved
    """

    ego: STGraph
    collab: STGraph
    run: np.ndarray
    step: np.ndarray
    ego_pose: np.ndarray | None = None
    col_pose: np.ndarray | None = None

    @property
    def pair(self) -> Pair:
        """The model's input: the two graphs (`graph.Pair`), without the provenance."""
        return Pair(self.ego, self.collab)

    @property
    def size(self) -> int:
        """Number of pairs P (a NamedTuple's own len() counts its fields)."""
        return int(self.run.shape[0])

    def take(self, index) -> PairData:
        """The pairs at `index` (an int array or slice)."""
        return PairData(
            STGraph(*(a[index] for a in self.ego)),
            STGraph(*(a[index] for a in self.collab)),
            self.run[index],
            self.step[index],
            None if self.ego_pose is None else self.ego_pose[index],
            None if self.col_pose is None else self.col_pose[index],
        )


def stack_pairs(items: Sequence[tuple]) -> PairData:
    """Stack (ego, collab, run, step[, ego pose, collab pose]) tuples into one PairData
    (poses only when every tuple has them)."""
    if not items:
        raise DataError("no pairs to stack: no two equipped vehicles shared an object")
    ego = stack_graphs([it[0] for it in items])
    col = stack_graphs([it[1] for it in items])
    run = np.array([it[2] for it in items], np.int32)
    step = np.array([it[3] for it in items], np.int32)
    poses = [None, None]
    if all(len(it) >= 6 for it in items):
        poses = [np.array([it[k] for it in items], np.float64).reshape(-1, 4) for k in (4, 5)]
    return PairData(ego, col, run, step, *poses)


# ----------------------------------------------------------------------------------
# Cache: .npz per split + manifest.

_FIELDS = ("feat", "pos", "mask", "obj")


def save_split(path: Path, data: PairData) -> None:
    """One split as an uncompressed .npz (memory-mappable: :mod:`acoid_jax.npzmap`)."""
    arrays = {f"ego_{k}": v for k, v in zip(_FIELDS, data.ego, strict=True)}
    arrays |= {f"col_{k}": v for k, v in zip(_FIELDS, data.collab, strict=True)}
    arrays |= {"run": data.run, "step": data.step}
    if data.ego_pose is not None and data.col_pose is not None:
        arrays |= {"ego_pose": data.ego_pose, "col_pose": data.col_pose}
    npzmap.write(path, arrays)


def load_split(path: str | Path, *, mmap: bool = True, verify: bool = True) -> PairData:
    """One cached split; a clear DataError if it is missing or corrupt.

    mmap: the arrays of an uncompressed split (every split written since 2026-12) are
    read-only memory maps, so `take` reads only a batch's rows; a compressed split's
    are read into RAM, with a CompressedSplitWarning naming the command that maps them.
    The values are the same either way. verify: check the mapped arrays' CRC-32 once
    while loading (a streamed read, as np.load does), so damage is a DataError here.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"dataset split not found: {path}")
    try:
        if mmap:
            data = _pair_data(npzmap.read(path, verify=verify))
        else:
            with np.load(path, allow_pickle=False) as z:
                npzmap.check_directory(z.zip)
                data = _pair_data(z)
    except Exception as err:  # zipfile, zlib, KeyError, ValueError: all mean corrupt
        raise DataError(f"dataset file {path} is corrupt or incomplete: {err}") from None
    _check_shapes(data, path)
    if mmap and not isinstance(data.ego.feat, np.memmap):  # every job holds it all in RAM
        fix = f"python -m acoid_jax.dataset --uncompress {path.parent}"
        npzmap.warn_in_ram(path, sum(a.nbytes for a in (*data.ego, *data.collab)), fix)
    return data


def _pair_data(z) -> PairData:
    """PairData from a mapping of saved arrays (np.load's NpzFile or a dict); poses in
    both or neither (built before the poses were saved), no other names."""
    poses = ("ego_pose", "col_pose")
    names, known = set(z), {f"{s}_{k}" for s in ("ego", "col") for k in _FIELDS}
    if names - known - {"run", "step", *poses} or len(names & set(poses)) == 1:
        raise DataError(f"unexpected set of arrays {sorted(names)}")
    ego = STGraph(*(z[f"ego_{k}"] for k in _FIELDS))
    col = STGraph(*(z[f"col_{k}"] for k in _FIELDS))
    got = [z[k] for k in poses] if poses[0] in names else [None, None]
    return PairData(ego, col, z["run"], z["step"], *got)


def _check_shapes(d: PairData, path: Path) -> None:
    """DataError unless the shapes agree: [P, T, O, F], [P, T, O, 3], [P, T, O] in both
    graphs, [P] run and step, [P, 4] poses."""
    n, mask, feat = d.run.shape[:1], d.ego.mask.shape, d.ego.feat.shape
    grid = n + mask[1:3]
    want = [("run", d.run, n), ("step", d.step, n)]
    for side, g in (("ego", d.ego), ("col", d.collab)):
        want += [(f"{side}_feat", g.feat, grid + feat[3:]), (f"{side}_pos", g.pos, grid + (3,))]
        want += [(f"{side}_mask", g.mask, grid), (f"{side}_obj", g.obj, grid)]
    if d.ego_pose is not None:
        want += [("ego_pose", d.ego_pose, n + (4,)), ("col_pose", d.col_pose, n + (4,))]
    ranks = d.run.ndim == 1 and len(mask) == 3 and len(feat) == 4
    for name, a, shape in want:
        if not ranks or a.shape != shape:
            raise DataError(
                f"dataset file {path} is corrupt: its arrays disagree in shape "
                f"({name} {a.shape}, ego_mask {mask}, ego_feat {feat}, run {d.run.shape})"
            )


def file_hash(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def dataset_key(logs: dict[str, list[Path]], cfg: DataConfig) -> str:
    h = hashlib.sha256(json.dumps(dataclasses.asdict(cfg), sort_keys=True).encode())
    for split in sorted(logs):
        for p in logs[split]:
            h.update(split.encode() + file_hash(p).encode())
    return h.hexdigest()[:12]


def summary_line(split: str, c: Counts) -> str:
    w = max(c.windows, 1)
    return (
        f"{split:>5}: {c.pairs} pairs, {c.objects / w:.1f} objects/window (current frame), "
        f"{c.covisible / w:.1f} covisible/window, overflow drops: {c.dropped_tracks} tracks "
        f"({c.dropped_nodes} detections)"
    )


def build(
    logs: dict[str, list[Path]], cfg: DataConfig, name: str, *, log=print
) -> tuple[Path, dict]:
    """Build (or reuse) the cached dataset for `logs` = {split: [log paths]}.

    returns: (dataset folder, manifest)
    """
    key = dataset_key(logs, cfg)
    folder = Path(cfg.cache) / f"{name}-{key}"
    manifest_path = folder / "manifest.json"
    if manifest_path.is_file():
        manifest = read_manifest(folder)
        log(f"dataset: reusing {folder}")
        for split, c in manifest["counts"].items():
            log(summary_line(split, Counts(**c)))
        return folder, manifest
    splits, counts, sources = {}, {}, {}
    for split, paths in logs.items():
        items, c = [], Counts()
        for p in paths:
            got, cp = pairs_from_log(p, cfg, _run_seed(p), poses=True)
            items += got
            c.add(cp)
        splits[split] = stack_pairs(items)
        counts[split] = c
        sources[split] = [{"path": str(p), "sha256": file_hash(p)} for p in paths]
        log(summary_line(split, c))
    manifest = write_dataset(folder, splits, cfg, name, counts=counts, sources=sources, key=key)
    return folder, manifest


def write_dataset(
    folder: str | Path,
    splits: dict[str, PairData],
    cfg: DataConfig,
    name: str,
    *,
    counts: dict[str, Counts] | None = None,
    sources: dict[str, list] | None = None,
    key: str = "",
) -> dict:
    """Write {split: PairData} and the manifest (last: its presence means complete)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    manifest = {
        "name": name,
        "key": key,
        "config": dataclasses.asdict(cfg),
        "splits": {},
        "counts": {},
        "sources": sources or {},
    }
    for split, d in splits.items():
        save_split(folder / f"{split}.npz", d)
        manifest["splits"][split] = f"{split}.npz"
        c = (counts or {}).get(split) or Counts(pairs=d.size, windows=2 * d.size)
        manifest["counts"][split] = dataclasses.asdict(c)
    tmp = folder / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=2))
    os.replace(tmp, folder / "manifest.json")
    return manifest


def read_manifest(folder: str | Path) -> dict:
    path = Path(folder) / "manifest.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"no dataset at {folder} (missing manifest.json)") from None
    except json.JSONDecodeError as err:
        raise DataError(f"dataset manifest {path} is corrupt: {err}") from None


def manifest_hash(manifest: dict) -> str:
    return hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()[:16]


def _run_seed(path: Path) -> int:
    from acoid_jax.io import read_metadata

    return int(read_metadata(path).get("seed", -1))


# ----------------------------------------------------------------------------------
# Logs for a config: simulate what is missing.


def _scenario(cfg: Config) -> str:
    return cfg.sim.net or cfg.sim.scenario


def log_path(cfg: Config, seed: int) -> Path:
    """Where the run of `seed` is logged; the name carries what the run depends on."""
    scen = Path(cfg.sim.net).name.split(".net.xml")[0] if cfg.sim.net else cfg.sim.scenario
    eq = f"-eq{cfg.sim.equipped}" if cfg.sim.equipped else ""
    noise = "".join(
        f"-{k}{v:g}"
        for k, v in (("pn", cfg.sim.pose_noise), ("dn", cfg.sim.detection_noise))
        if v != 1.0
    )  # the presets' own noise keeps the names of the logs written before the option
    tag = f"{scen}-s{seed}-{cfg.sim.seconds:g}s-{cfg.sim.sensor}-{cfg.sim.hz:g}hz{eq}{noise}"
    return Path(cfg.sim.logs) / f"{tag}.mcap"


def ensure_logs(cfg: Config, *, log=print) -> dict[str, list[Path]]:
    """{split: [log paths]}, simulating the runs that are not on disk yet."""
    seeds = {"train": cfg.data.train_seeds, "val": cfg.data.val_seeds, "test": cfg.data.test_seeds}
    overlap = set(cfg.data.train_seeds) & (set(cfg.data.val_seeds) | set(cfg.data.test_seeds))
    if overlap or set(cfg.data.val_seeds) & set(cfg.data.test_seeds):
        from acoid_jax.config import ConfigError

        raise ConfigError(f"data.*_seeds: splits must not share simulation runs, got {seeds}")
    if cfg.sim.osm:  # the user's OpenStreetMap file: converted once, then a sim.net run
        from acoid_jax.sim.osm import with_net

        cfg = with_net(cfg, log=log)
    missing = sorted({s for ss in seeds.values() for s in ss if not log_path(cfg, s).is_file()})
    if missing:
        log(
            f"simulating {len(missing)} run(s) of {cfg.sim.seconds:g} s of {_scenario(cfg)} "
            f"with {cfg.sim.workers} worker(s) -> {cfg.sim.logs}"
        )
        simulate(cfg, missing)
    return {split: [log_path(cfg, s) for s in ss] for split, ss in seeds.items()}


def simulate(cfg: Config, seeds: Sequence[int]) -> list[dict]:
    """Run the SUMO simulations of `seeds` in `cfg.sim.workers` spawned processes."""
    from acoid_jax.sim.batch import simulate_many

    Path(cfg.sim.logs).mkdir(parents=True, exist_ok=True)
    return simulate_many(cfg.sim, list(seeds), [log_path(cfg, s) for s in seeds])


# ----------------------------------------------------------------------------------
# Synthetic pairs (tests only).


def synthetic_pairs(
    n: int,
    *,
    window: int = 3,
    slots: int = 8,
    feat_dim: int = 8,
    seed: int = 0,
    noise: float = 0.3,
    p_detect: float = 0.85,
    nuisance: int = 0,
) -> PairData:
    """A small generated dataset with the fields of a real one -- SYNTHETIC, tests only.

    Each sample draws a street of objects with latent appearance vectors; two vehicles
    each see an overlapping random subset through feature noise and dropout, in their
    own rotated/translated frames. `nuisance` extra feature dimensions carry
    large view-specific noise, so a network must learn to ignore them. Learnable, but
    nothing like SUMO's statistics.
    """
    rng = np.random.default_rng(seed)
    items = []
    for k in range(n):
        n_obj = rng.integers(slots, 2 * slots)
        latent = rng.normal(size=(n_obj, feat_dim)).astype(np.float32)
        world = rng.uniform(-30, 30, size=(n_obj, 3)) * np.array([1, 1, 0])
        vel = rng.normal(scale=0.5, size=(n_obj, 3)) * np.array([1, 1, 0])
        graphs = []
        for _ in range(2):
            seen = rng.permutation(n_obj)[: rng.integers(slots // 2, slots + 1)]
            ang = rng.uniform(0, 2 * np.pi)
            rot = np.array(
                [[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]]
            )
            shift = rng.uniform(-10, 10, size=3) * np.array([1, 1, 0])
            frames = []
            for t in range(window):
                keep = seen[rng.random(len(seen)) < p_detect]
                if t == window - 1 and len(keep) == 0:
                    keep = seen[:1]
                pos = (world[keep] + t * vel[keep] - shift) @ rot.T
                feat = latent[keep] + rng.normal(scale=noise, size=(len(keep), feat_dim))
                junk = rng.normal(scale=3.0, size=(len(keep), nuisance))
                feat = np.concatenate([feat, junk], axis=1)
                frames.append(
                    Detections(
                        keep + 100 * k,
                        feat.astype(np.float32),
                        pos.astype(np.float32),
                        keep.astype(np.int64),
                    )
                )
            graphs.append(slot_window(frames, window, slots).graph)
        items.append((graphs[0], graphs[1], 0, k))
    return stack_pairs(items)
