"""GCN-GM: graph matching with SplineCNN node embeddings (Fey et al. 2018).

Each vehicle embeds its current-frame objects with a SplineCNN over its spatial
neighbours (continuous degree-1 B-spline kernels over pseudo-coordinates of the
neighbours' offsets in its own frame), h = ψ(G). For received collaborator node j the
ego's distribution over its own nodes is softmax_i(h_i · h'_j); training maximises the
likelihood of the true correspondences (the ψ1 stage of DGMC, Fey et al. 2020).

Bandwidth: the collaborator embeds its whole current frame locally and sends the
embeddings of the (randomly chosen) query nodes; the ego scores them against its own.
See docs/baselines.md.
"""

from __future__ import annotations

import dataclasses

import jax
from jax import Array

from acoid_jax.baselines import common
from acoid_jax.graph import Pair


@dataclasses.dataclass(frozen=True)
class Config:
    width: int = 64  # SplineCNN channels (DGMC: 256 on PascalVOC)
    layers: int = 2  # SplineConv layers (DGMC: 2)
    kernel_size: int = 5  # B-spline knots per pseudo-coordinate dim (DGMC: 5)
    pseudo: str = "cartesian"  # cartesian | polar | distance (see common.geometry)
    radius: float = 60.0  # metres; neighbours beyond it are no edge
    cat: bool = True  # concatenate [x, h_1, ..., h_L] before the final linear
    # before the final linear, training only: 0 chosen on validation at Table I's budget
    # (DGMC's 0.5 cost 4-7 points of node accuracy; docs/baselines.md, issue 17)
    dropout: float = 0.0
    both_directions: bool = True  # train on col->ego and ego->col of every pair
    init: str = "glorot"  # or "pyg": PyG / torch draws (DGMC's ψ1 follows DGMC's own init)


def init(key: Array, cfg: Config, feat_dim: int) -> dict:
    p = common.n_basis(cfg.pseudo, cfg.kernel_size)
    net = common.spline_net_init(
        key, feat_dim, cfg.width, cfg.layers, p, cat=cfg.cat, init=cfg.init
    )
    return {"net": net}


def embed(params: dict, frame: common.Frame, cfg: Config, *, drop=None) -> Array:
    """Node embeddings of one current frame, [O, width] (0 at invalid slots)."""
    geom = common.geometry(
        frame.pos, frame.mask, pseudo=cfg.pseudo, radius=cfg.radius, kernel_size=cfg.kernel_size
    )
    return common.spline_net(params["net"], frame.feat, geom, frame.mask, cat=cfg.cat, drop=drop)


def _train_drop(params: dict, frame: common.Frame, cfg: Config, key: Array):
    sites = common.spline_net_sites(params["net"], frame.feat.shape[-1], cat=cfg.cat)
    rates = [0.0] * (len(sites) - 1) + [cfg.dropout]
    return common.dropout_masks(key, sites, rates, lead=(frame.mask.shape[0],))


def logits(params: dict, pair: Pair, cfg: Config, *, key: Array | None = None) -> Array:
    """h_ego h_colᵀ, [O_ego, O_col]. With `key`, training dropout is applied."""
    ego, col = common.current_frame(pair.ego), common.current_frame(pair.collab)
    if key is None or cfg.dropout <= 0:
        d_e = d_c = None
    else:
        k_e, k_c = jax.random.split(key)
        d_e, d_c = _train_drop(params, ego, cfg, k_e), _train_drop(params, col, cfg, k_c)
    return embed(params, ego, cfg, drop=d_e) @ embed(params, col, cfg, drop=d_c).T


def loss(params: dict, pair: Pair, cfg: Config, *, key: Array) -> Array:
    """NLL of the true correspondences, every current-frame node of both sides visible;
    with `both_directions`, the mean of both directions from the same embeddings."""
    lg = logits(params, pair, cfg, key=key)
    if cfg.both_directions:
        return common.two_way_nll(lg, pair)
    log_p = common.column_log_probs(lg, pair.ego.mask[-1])
    return common.match_nll(log_p, common.true_matches(pair))


def probs(
    params: dict, pair: Pair, received: Array, cfg: Config, *, key: Array | None = None
) -> Array:
    """[O_ego, O_col]: per received collaborator node, a distribution over the ego's
    valid current-frame nodes; 0 in other columns and at invalid ego rows. `key` is
    unused (evaluation is deterministic)."""
    del key
    src = received & pair.collab.mask[-1]
    return common.column_probs(logits(params, pair, cfg), pair.ego.mask[-1], src)
