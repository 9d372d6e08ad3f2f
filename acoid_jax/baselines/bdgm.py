"""BDGM: Bayesian deep graph matching (after Gao et al. 2021), by MC dropout.

The matching network is the GCN-GM SplineCNN with dropout at every hidden layer and
before the final linear, kept on at test time: each Monte Carlo pass draws one sample of
the weights (a dropout mask per channel, shared by every node of both graphs of the pair,
Gal & Ghahramani 2016), gives column distributions P_s over the ego's nodes, and the
prediction is their mean P̄. The uncertainty of received node j is the predictive
entropy of P̄_{:, j} (or the mutual information, the epistemic part), normalised by
log(#valid ego nodes) into [0, 1]; columns above `reject_threshold` (chosen on
validation) are rejected: set to 0, so they predict no correspondence. This is how the
method turns away non-covisible objects.

Training: the NLL of the true correspondences under one weight sample, plus
`outlier_weight` · KL(uniform ‖ P_{:, j}) for non-covisible collaborator nodes j, so
that a node with no counterpart yields a flat, high-entropy distribution (set 0 for a
pure MC-dropout model). See docs/baselines.md for what is reconstructed.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import Array

from acoid_jax.baselines import common, gcn_gm
from acoid_jax.graph import Pair, covisible

UNCERTAINTIES = ("entropy", "mutual_info")


@dataclasses.dataclass(frozen=True)
class Config:
    width: int = 64  # SplineCNN channels
    layers: int = 2  # SplineConv layers
    kernel_size: int = 5  # B-spline knots per pseudo-coordinate dim
    # cartesian | polar | distance: distance chosen on validation (issue 17; docs/baselines.md)
    pseudo: str = "distance"
    radius: float = 60.0  # metres
    cat: bool = True  # concatenate [x, h_1, ..., h_L] before the final linear
    dropout: float = 0.2  # MC dropout at every hidden layer and before the final linear
    mc_samples: int = 10  # stochastic passes in evaluation
    uncertainty: str = "entropy"  # entropy (predictive) | mutual_info (epistemic)
    reject_threshold: float = 1.0  # reject columns with uncertainty above it (1.0: none)
    outlier_weight: float = 0.1  # KL(uniform || P) weight on non-covisible nodes
    both_directions: bool = True  # train on col->ego and ego->col of every pair
    init: str = "glorot"  # or "pyg": PyG / torch draws

    def __post_init__(self):
        if self.uncertainty not in UNCERTAINTIES:
            raise ValueError(
                f"unknown uncertainty {self.uncertainty!r}; allowed: {', '.join(UNCERTAINTIES)}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.mc_samples < 1:
            raise ValueError(f"mc_samples must be >= 1, got {self.mc_samples}")


def net_config(cfg: Config) -> gcn_gm.Config:
    """The SplineCNN part as a GCN-GM config (its own dropout unused here)."""
    return gcn_gm.Config(
        width=cfg.width,
        layers=cfg.layers,
        kernel_size=cfg.kernel_size,
        pseudo=cfg.pseudo,
        radius=cfg.radius,
        cat=cfg.cat,
        dropout=0.0,
        init=cfg.init,
    )


def init(key: Array, cfg: Config, feat_dim: int) -> dict:
    return gcn_gm.init(key, net_config(cfg), feat_dim)


def sample_logits(params: dict, pair: Pair, cfg: Config, key: Array | None) -> Array:
    """h_ego h_colᵀ [O_ego, O_col] under one weight sample (key=None: the mean network)."""
    net = net_config(cfg)
    ego, col = common.current_frame(pair.ego), common.current_frame(pair.collab)
    drop = None
    if key is not None and cfg.dropout > 0:
        sites = common.spline_net_sites(params["net"], ego.feat.shape[-1], cat=cfg.cat)
        drop = common.dropout_masks(key, sites, [cfg.dropout] * len(sites), lead=())
    return gcn_gm.embed(params, ego, net, drop=drop) @ gcn_gm.embed(params, col, net, drop=drop).T


def _entropy(p: Array, axis: int = 0) -> Array:
    safe = jnp.where(p > 0, p, 1.0)
    return -jnp.sum(jnp.where(p > 0, p * jnp.log(safe), 0.0), axis=axis)


def predict(
    params: dict, pair: Pair, received: Array, cfg: Config, *, key: Array | None = None
) -> tuple[Array, Array]:
    """MC-dropout prediction before rejection.

    returns: (mean probabilities [O_ego, O_col], 0 outside received columns and invalid
    ego rows; uncertainty [O_col] in [0, 1], 0 for columns not received)
    """
    src = received & pair.collab.mask[-1]
    ego_mask = pair.ego.mask[-1]
    keys = jax.random.split(common.default_key(key), cfg.mc_samples)

    def one(k):
        return common.column_probs(sample_logits(params, pair, cfg, k), ego_mask, src)

    samples = jax.vmap(one)(keys)  # [S, O_ego, O_col]
    mean = jnp.mean(samples, axis=0)
    h = _entropy(mean)
    if cfg.uncertainty == "mutual_info":
        h = h - jnp.mean(jax.vmap(_entropy)(samples), axis=0)
    n = jnp.sum(ego_mask).astype(jnp.float32)
    log_n = jnp.log(jnp.maximum(n, 2.0))
    unc = jnp.where(src & (n > 1), jnp.clip(h / log_n, 0.0, 1.0), 0.0)
    return mean, unc


def reject(mean: Array, unc: Array, threshold: float | Array) -> Array:
    """Zero the columns whose uncertainty exceeds `threshold` (an array sweeps it)."""
    return jnp.where((unc <= threshold)[None, :], mean, 0.0)


def probs(
    params: dict,
    pair: Pair,
    received: Array,
    cfg: Config,
    *,
    key: Array | None = None,
    threshold: float | Array | None = None,
) -> Array:
    """[O_ego, O_col] mean MC-dropout probabilities of the received columns whose
    uncertainty is at most `threshold` (default `cfg.reject_threshold`); other columns
    and invalid ego rows are exactly 0. `key` draws the dropout samples (fixed if None)."""
    mean, unc = predict(params, pair, received, cfg, key=key)
    return reject(mean, unc, cfg.reject_threshold if threshold is None else threshold)


def _outlier_kl(log_p: Array, ego_mask: Array, outlier: Array) -> Array:
    """Mean over `outlier` columns of KL(uniform || p_j) = -log n - mean_i log p_ij."""
    n = jnp.maximum(jnp.sum(ego_mask), 1).astype(jnp.float32)
    ce = -jnp.sum(jnp.where(ego_mask[:, None], log_p, 0.0), axis=0) / n
    n_out = jnp.maximum(jnp.sum(outlier), 1).astype(jnp.float32)
    return jnp.sum(jnp.where(outlier, ce - jnp.log(n), 0.0)) / n_out


def loss(params: dict, pair: Pair, cfg: Config, *, key: Array) -> Array:
    """NLL of the true matches under one dropout sample, plus `outlier_weight` times the
    KL term on non-covisible nodes; with `both_directions`, the mean of both directions
    from the same sample and embeddings."""
    ego_mask, col_mask = pair.ego.mask[-1], pair.collab.mask[-1]
    lg = sample_logits(params, pair, cfg, key)  # [O_ego, O_col]
    corr = common.true_matches(pair)
    ego_cov, col_cov = covisible(pair)
    log_p = common.column_log_probs(lg, ego_mask)  # the ego receives
    total = common.match_nll(log_p, corr)
    if cfg.outlier_weight > 0:
        total = total + cfg.outlier_weight * _outlier_kl(log_p, ego_mask, col_mask & ~col_cov)
    if not cfg.both_directions:
        return total
    log_q = common.column_log_probs(lg.T, col_mask)  # the collaborator receives
    other = common.match_nll(log_q, corr.T)
    if cfg.outlier_weight > 0:
        other = other + cfg.outlier_weight * _outlier_kl(log_q, col_mask, ego_mask & ~ego_cov)
    return 0.5 * (total + other)
