"""One pipeline for every method: config -> splits -> a fitted method -> τ chosen on the
validation split -> the evaluated split scored, as one `Score`.

    splits = pipeline.splits(cfg)                          # simulated and built if missing
    ours = pipeline.fit("ours", cfg, splits, seed=0, out="runs/x")
    dgmc = pipeline.fit("dgmc", cfg, splits, seed=0)
    for method in (ours, pipeline.Reference("appearance_mean"), dgmc):
        s = pipeline.score(method, cfg, splits)            # τ on "val", "test" scored
        print(s.method, s.tau.value, s.tau.source, s.row())

Methods: `Ours` (a trained model's params), `Reference` (a learning-free embedding of
`acoid_jax.diagnostics`), `Embedded` (embeddings computed once, e.g. ours scored under
two sharing policies) and `Baseline` (a fitted GCN-GM, DGMC or BDGM). The embedding
methods share query nodes by a sharing policy (`cfg.sharing.policy` unless given) and
are scored by `coid_eval`'s jitted programs; the baselines get random query nodes under
the same budgets (`baselines.protocol`). Every τ is chosen at the config's operating
point (`sharing.budget` nodes × `sharing.rounds` rounds) on the validation split, or is
`eval.tau` when the config sets one; the evaluated split is never looked at before it
is scored. A `grid` of per-round budgets [K, R] scores a whole sweep with that one τ.

Keys: the random policies draw from `key(seed)` when scoring and `key(seed + 1)` when
choosing τ, for every method.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from acoid_jax import (
    baselines,
    coid_eval,
    diagnostics,
    eval_inputs,
    run_folders,
    training,
)
from acoid_jax import config as config_lib
from acoid_jax import data as data_lib
from acoid_jax.baselines import protocol
from acoid_jax.embedding import embed_split
from acoid_jax.metrics import DIRECTIONS, Metrics
from acoid_jax.sharing import PairEmbeddings

METRICS = ("precision", "recall", "f1", "bis")  # a Score's row, besides tau and diagnostics
BASELINE_NAMES = ("gcn_gm", "dgmc", "bdgm")


# --------------------------------------------------------------------------- splits


def splits(
    cfg: config_lib.Config,
    data: str | Path | None = None,
    names: Sequence[str] | None = None,
    *,
    log=print,
) -> dict[str, data_lib.PairData]:
    """{split: PairData}: of the built dataset folder `data` (`names`, default every split
    of its manifest), or of `cfg`'s scenario, simulated and built where missing
    (`dataset.build`, cached under `data.cache`).

    A dataset built with a longer window than `cfg.data.window` = T gives its last T
    frames (`graph.last_frames`: the same graphs a rebuild at T would give), so one
    dataset serves every shorter window; a shorter one is a DataError."""
    if data is None:
        from acoid_jax import dataset  # the command's library part; it runs SUMO

        data, _ = dataset.build(cfg, None, log=log)
    if names is None:
        names = list(data_lib.read_manifest(Path(data)).get("splits", {}))
    got = eval_inputs.load_splits(data, names)[0]
    if cfg is None or not got:
        return got
    want, have = cfg.data.window, eval_inputs.window_of(got)
    if want > have:
        raise data_lib.DataError(
            f"dataset {data} holds windows of {have} frames; data.window = {want} needs a "
            "dataset built with at least that many"
        )
    if want < have:
        log(f"dataset {data}: windows of {have} frames, using the last {want} (data.window)")
        got = eval_inputs.last_frames(got, want)
    return got


def operating_point(cfg: config_lib.Config) -> np.ndarray:
    """`[R]` int32 budgets of the config's operating point (sharing.budget × rounds)."""
    return coid_eval.round_budgets(cfg.sharing.budget, cfg.sharing.rounds, cfg.sharing.k_max)


def budget_grid(budgets: Sequence[int], rounds: int) -> np.ndarray:
    """`[K, R]` int32: each budget k in every one of `rounds` rounds (a Fig. 4 sweep)."""
    return np.repeat(np.asarray(budgets, np.int32)[:, None], rounds, axis=1)


def _options(cfg: config_lib.Config, dustbin: float) -> dict:
    match = coid_eval.match_options(cfg.eval.matcher, cfg.eval.scale, dustbin)
    return dict(k_max=cfg.sharing.k_max, lam=cfg.sharing.lam, **match)


# --------------------------------------------------------------------------- methods


class Ours(NamedTuple):
    """Our model: embeddings of its trained params."""

    params: Any  # model.init's tree
    model: config_lib.ModelConfig
    name: str = "ours"


class Reference(NamedTuple):
    """A learning-free embedding (`diagnostics.REFERENCES`), scored like the model."""

    kind: str  # "appearance" or "appearance_mean"

    @property
    def name(self) -> str:
        return f"ref_{self.kind}"


class Embedded(NamedTuple):
    """A method's embeddings, computed once (`embed`), or loaded (precomputed .npz)."""

    name: str
    pairs: Mapping[str, PairEmbeddings]  # {split: embeddings}, m [P, O, D] ...


class Baseline(NamedTuple):
    """A fitted baseline of `acoid_jax.baselines` (`fit`)."""

    name: str  # "gcn_gm", "dgmc" or "bdgm"
    module: Any
    cfg: Any  # the module's frozen Config
    params: Any


def fit(
    name: str,
    cfg: config_lib.Config,
    data: Mapping[str, data_lib.PairData],
    *,
    seed: int,
    out: str | Path | None = None,
    steps: int | None = None,
    lr: float | None = None,
    options: Mapping[str, Any] | None = None,
) -> Ours | Baseline:
    """Train method `name` ("ours" or a baseline) on `data["train"]` with `seed`.

    Ours: `training.train` with train.seed = seed into the run folder `out` (validated on
    `data["val"]` where given). A baseline: `baselines.fit` at its defaults (`options`:
    fields of its Config to change), train.batch pairs per step, `steps` (default
    train.steps: the same budget as ours) and `lr` (default train.lr). A finished run
    of ours with the same training settings and data in `out` is loaded, not retrained
    (`run_folders.finished_ours`); an unfinished one is continued, a shorter run of the
    same settings extended (`run_folders.ours_resume_step`); another run there is
    trained over. A baseline that
    rejects uncertain queries (BDGM) gets its rejection threshold chosen on `data["val"]`
    where given, jointly with τ at the operating point (`protocol.choose_reject`), unless
    `options` sets it. With `out`, a baseline's training writes and resumes a run folder
    there (a finished run of the same settings is loaded, not retrained)."""
    if name == "ours":
        if out is None:
            raise ValueError("fit('ours', ...) needs out= (the run folder)")
        cfg = config_lib.update(cfg, "train", "seed", seed)
        params = run_folders.finished_ours(out, cfg, data["train"])
        if params is None:  # an unfinished run of the same settings is continued
            meta = run_folders.data_id(data["train"])
            resume = run_folders.ours_resume_step(out, cfg, data["train"]) is not None
            res = training.train(
                cfg, data["train"], data.get("val"), out, quiet=True, meta=meta, resume=resume
            )
            params = res.params
        return Ours(params, cfg.model)
    if name not in baselines.BASELINES:
        raise ValueError(f"unknown method {name!r}; allowed: ours, {', '.join(BASELINE_NAMES)}")
    module = baselines.BASELINES[name]
    options = dict(options or {})
    bcfg = dataclasses.replace(module.Config(), **options)
    how = {
        "steps": cfg.train.steps if steps is None else steps,
        "batch": cfg.train.batch,
        "lr": cfg.train.lr if lr is None else lr,
        "seed": seed,
    }
    run, resume = (None, False) if out is None else run_folders.baseline(out, name, bcfg, data, how)
    fitted = baselines.fit(module, bcfg, data["train"], **how, run=run, resume=resume)
    if hasattr(module, "reject") and "reject_threshold" not in options and "val" in data:
        # the draws choose_tau makes when scored with the same seed (every caller does);
        # with eval.tau set, the threshold is chosen for that τ
        point, val = operating_point(cfg), data["val"].pair
        taus = None if cfg.eval.tau is None else [float(cfg.eval.tau)]
        u, _, _ = protocol.choose_reject(
            module, fitted.params, bcfg, val, point, taus=taus, seed=seed + 1,
            k_max=cfg.sharing.k_max,
        )  # fmt: skip
        bcfg = dataclasses.replace(bcfg, reject_threshold=u)
    return Baseline(name, module, bcfg, fitted.params)


def embed(
    method,
    cfg: config_lib.Config,
    data: Mapping[str, data_lib.PairData] | None,
    names: Sequence[str],
    *,
    batch: int = 64,
) -> Embedded:
    """The embeddings of splits `names` of an embedding method (`Embedded`: itself); ours
    embeds each split in groups of slot capacity when `cfg.train.buckets` is set (the
    same embeddings, `embedding.embed_split`)."""
    if isinstance(method, Embedded):
        return method
    out = {}
    for s in dict.fromkeys(names):
        if data is None or s not in data:
            continue
        if isinstance(method, Ours):
            caps = training.capacities(cfg.train, data[s])
            out[s] = embed_split(method.params, method.model, data[s], batch, caps)
        elif isinstance(method, Reference):
            out[s] = diagnostics.reference_embeddings(data[s], method.kind, cfg.data.features)
        else:
            raise TypeError(f"not an embedding method: {type(method).__name__}")
    return Embedded(method.name, out)


# --------------------------------------------------------------------------- scores


class Tau(NamedTuple):
    """A match threshold and where it came from."""

    value: float
    source: str  # the split it was chosen on ("val"), "config" (eval.tau) or "default"
    f1: float | None  # the pooled F1 at τ where it was chosen (embedding methods)


class Score(NamedTuple):
    """One method scored on one split with one τ."""

    method: str  # "ours", "ref_appearance", "dgmc", ...
    policy: str  # how query nodes were chosen: "ours", "ours_ne" or "random"
    split: str  # the scored split
    metrics: Metrics  # NumPy; [R, 3] (DIRECTIONS) after 1..R rounds, bytes [R]; grid [K, R, ...]
    budgets: np.ndarray  # [R] int32 nodes per round (a grid: [K, R])
    tau: Tau
    diagnostics: dict[str, float]  # of the split: node_acc (+ retrieval_auc: embeddings)

    def row(self, direction: str = "col_to_ego") -> dict[str, float]:
        """{precision, recall, f1, bis} after the last round in `direction` (the paper's:
        collaborator -> ego), tau, and the diagnostics: one CSV row."""
        if self.budgets.ndim != 1:
            raise ValueError("row() is for one operating point, not a grid")
        d = DIRECTIONS.index(direction)
        vals = {k: float(getattr(self.metrics, k)[-1, d]) for k in METRICS}
        return vals | {"tau": self.tau.value} | dict(self.diagnostics)


def _need(data, name: str, what: str):
    if data is None or name not in data:
        have = ", ".join(data or ()) or "none"
        raise ValueError(f"no {name!r} split to {what} (have: {have})")
    return data[name]


def choose_tau(
    method,
    cfg: config_lib.Config,
    data: Mapping[str, data_lib.PairData] | None = None,
    *,
    val: str = "val",
    seed: int = 0,
    dustbin: float = 1.0,
    batch: int = 64,
) -> Tau:
    """τ of `method`: `eval.tau` when the config sets it, else the best F1 on split `val`
    at the operating point (`sharing.policy` for embedding methods, random query nodes
    for baselines)."""
    if cfg.eval.tau is not None:
        return Tau(float(cfg.eval.tau), "config", None)
    point = operating_point(cfg)
    if isinstance(method, Baseline):
        pairs = _need(data, val, "choose tau on")
        tau = protocol.choose_tau(
            method.module,
            method.params,
            method.cfg,
            pairs.pair,
            point,
            seed=seed + 1,
            k_max=cfg.sharing.k_max,
        )
        return Tau(tau, val, None)
    emb = embed(method, cfg, data, [val], batch=batch)
    pairs = _need(emb.pairs, val, "choose tau on")
    ch = coid_eval.choose_tau(pairs, point, cfg.sharing.policy, seed=seed, **_options(cfg, dustbin))
    return Tau(float(ch.tau), val, float(ch.f1))


def score(
    method,
    cfg: config_lib.Config,
    data: Mapping[str, data_lib.PairData] | None = None,
    *,
    policy: str | None = None,
    grid=None,
    split: str = "test",
    val: str = "val",
    seed: int = 0,
    tau: Tau | None = None,
    dustbin: float = 1.0,
    batch: int = 64,
    pair_batch: int | None = None,
    diagnose: bool = True,
) -> Score:
    """Score `method` on `data[split]` at the config's operating point (or at every row of
    `grid [K, R]`), τ from `choose_tau` on `data[val]` unless a `tau` chosen so is given
    (e.g. one τ for two policies of one model). `data`: {split: PairData}; an `Embedded`
    method needs none. policy: the sharing policy of an embedding method (default
    sharing.policy); baselines always get random query nodes. diagnose: the budget-free
    diagnostics of `data[split]` (node accuracy; and retrieval AUC for the embedding
    methods), else {}; pair_batch: pairs per sweep chunk (memory)."""
    b = operating_point(cfg) if grid is None else np.asarray(grid, np.int32)
    rows = b[None] if grid is None else b
    if isinstance(method, Baseline):
        if policy not in (None, "random"):
            raise ValueError(f"baselines get random query nodes, not policy {policy!r}")
        tau = tau or choose_tau(method, cfg, data, val=val, seed=seed)
        test = _need(data, split, "score")
        met = _baseline_metrics(method, cfg, test, rows, tau.value, seed)
        policy, diag = "random", {}
        if diagnose:  # no budget, no τ; protocol.node_accuracy's own key
            pairs = test.pair
            diag["node_acc"] = protocol.node_accuracy(
                method.module, method.params, method.cfg, pairs
            )
    else:
        names = [split] if tau is not None or cfg.eval.tau is not None else [val, split]
        emb = embed(method, cfg, data, names, batch=batch)
        tau = tau or choose_tau(emb, cfg, val=val, seed=seed, dustbin=dustbin)
        pairs = _need(emb.pairs, split, "score")
        policy = policy or cfg.sharing.policy
        kw = _options(cfg, dustbin)
        met = coid_eval.sweep_metrics(
            pairs, rows, policy, tau.value, seed=seed, pair_batch=pair_batch, **kw
        )
        method, diag = emb, diagnostics.diagnose(pairs) if diagnose else {}
    if grid is None:
        met = jax.tree.map(lambda x: x[0], met)
    return Score(method.name, policy, split, met, b, tau, diag)


def _baseline_metrics(method: Baseline, cfg, data, rows: np.ndarray, tau: float, seed: int):
    """Metrics [K, R, 3] of a baseline at every row of `rows [K, R]`, random query nodes."""
    pairs = data.pair
    out = [
        protocol.evaluate(
            method.module,
            method.params,
            method.cfg,
            pairs,
            r,
            tau,
            seed=seed,
            k_max=cfg.sharing.k_max,
        )[0]
        for r in rows
    ]
    return jax.tree.map(lambda *x: np.stack([np.asarray(a) for a in x]), *out)
