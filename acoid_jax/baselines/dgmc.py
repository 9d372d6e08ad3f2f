"""DGMC: Deep Graph Matching Consensus (Fey et al., ICLR 2020), dense variant.

Source graph G_s = the collaborator's received current-frame nodes, target graph
G_t = the ego's current frame (DGMC's softmax runs over the target for every source
node, which is our column distribution over ego nodes for every received node).

    Ŝ_0 = ψ1(G_s) ψ1(G_t)ᵀ                         (ψ1: the GCN-GM SplineCNN)
    for l in 0..L-1:
        S_l = softmax(Ŝ_l) (over the target)
        R_s ~ N(0, I) [O_s, r];   R_t = S_lᵀ R_s     (random indicator functions)
        d_ij = ψ2(R_s, G_s)_i − ψ2(R_t, G_t)_j       (ψ2: a SplineCNN over r channels)
        Ŝ_{l+1} = Ŝ_l + MLP(d_ij)                    (masked to valid (i, j))
    S_L = softmax(Ŝ_L);   loss = NLL(S_0) + NLL(S_L)

Agreement with the published code (rusty1s/deep-graph-matching-consensus on PyG's
SplineConv) on copied weights is tested in tests/test_dgmc_reference.py; the defaults
(init, test-time L, one training direction) are the reference's; `nll_eps` trains its
-log(S + eps) (no effect measured). See docs/baselines.md.

Bandwidth: ψ1 of the collaborator runs on its whole current frame (it embeds locally and
sends the embeddings of the query nodes); the consensus needs G_s's structure at the ego,
so the query nodes' positions in the sender's own frame travel with them and ψ2 runs on
the subgraph of RECEIVED nodes. In training every valid node is received.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import Array, lax

from acoid_jax import nn
from acoid_jax.baselines import common, gcn_gm
from acoid_jax.graph import Pair


@dataclasses.dataclass(frozen=True)
class Config:
    # ψ1 as the reference builds it (cartesian pseudo-coordinates, dropout 0.5), pinned:
    # GCN-GM's own defaults were chosen on validation for GCN-GM alone (issue 17)
    psi1: gcn_gm.Config = dataclasses.field(
        default_factory=lambda: gcn_gm.Config(pseudo="cartesian", dropout=0.5)
    )
    rnd_dim: int = 16  # random indicator channels r = ψ2 width (reference: 32-128; CPU cost)
    psi2_layers: int = 2  # SplineConv layers of ψ2 (DGMC: 2, cat=True, no dropout)
    train_steps: int = 10  # consensus iterations L in training (DGMC: 10)
    test_steps: int = 10  # ... in evaluation (DGMC's examples: the same 10)
    both_directions: bool = False  # also train ego->col (the reference: source->target only)
    init: str = "pyg"  # "pyg": PyG SplineConv / torch Linear draws (reference); "glorot"
    nll_eps: float = 0.0  # > 0: NLL = -log(S + eps) as the reference (1e-8); 0: exact


def init(key: Array, cfg: Config, feat_dim: int) -> dict:
    """ψ1 params as `gcn_gm.init` lays them out ({"net": ...}), ψ2, the consensus MLP;
    drawn as `cfg.init` says (with "glorot", ψ1 is exactly `gcn_gm.init(k1, ...)`)."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    c = cfg.psi1
    p = common.n_basis(c.pseudo, c.kernel_size)
    r = cfg.rnd_dim
    net = common.spline_net_init(k1, feat_dim, c.width, c.layers, p, cat=c.cat, init=cfg.init)
    return {
        "psi1": {"net": net},
        "psi2": common.spline_net_init(k2, r, r, cfg.psi2_layers, p, cat=True, init=cfg.init),
        "mlp": [common.linear_init(k3, r, r, cfg.init), common.linear_init(k4, r, 1, cfg.init)],
    }


def _geometry(frame_pos: Array, mask: Array, cfg: Config) -> common.Geometry:
    c = cfg.psi1
    return common.geometry(
        frame_pos, mask, pseudo=c.pseudo, radius=c.radius, kernel_size=c.kernel_size
    )


def refine(
    params: dict,
    s_hat0: Array,
    src: common.Frame,
    tgt: common.Frame,
    cfg: Config,
    noise: Array,
) -> Array:
    """The L consensus iterations from initial logits `s_hat0 [O_s, O_t]` (source rows).

    src, tgt: the two current frames, `src.mask` restricted to the received nodes;
    noise: [L, O_s, r] random indicators R_s (rows of masked nodes ignored).
    returns: Ŝ_L [O_s, O_t]
    """
    valid = src.mask[:, None] & tgt.mask[None, :]
    g_s, g_t = _geometry(src.pos, src.mask, cfg), _geometry(tgt.pos, tgt.mask, cfg)

    def iteration(s_hat, r_s):
        s = nn.masked_softmax(s_hat, valid, axis=-1)  # rows of non-source nodes are 0
        r_s = jnp.where(src.mask[:, None], r_s, 0.0)
        r_t = s.T @ r_s
        o_s = common.spline_net(params["psi2"], r_s, g_s, src.mask, cat=True)
        o_t = common.spline_net(params["psi2"], r_t, g_t, tgt.mask, cat=True)
        d = o_s[:, None, :] - o_t[None, :, :]
        h = jax.nn.relu(nn.dense(params["mlp"][0], d))
        update = nn.dense(params["mlp"][1], h)[..., 0]
        return s_hat + jnp.where(valid, update, 0.0), None

    s_hat_l, _ = lax.scan(iteration, s_hat0, noise)
    return s_hat_l


def scores(
    params: dict,
    pair: Pair,
    received: Array,
    cfg: Config,
    noise: Array,
    *,
    key: Array | None = None,
) -> tuple[Array, Array]:
    """Initial and refined logits (Ŝ_0, Ŝ_L), both [O_ego, O_col] (target rows).

    noise: [L, O_col, r] the random indicator functions R_s of the L iterations (rows of
    nodes that are not received are ignored); L = 0 gives Ŝ_L = Ŝ_0, the ψ1 matching.
    key: ψ1 training dropout (None in evaluation).
    """
    ego, col = common.current_frame(pair.ego), common.current_frame(pair.collab)
    src = col._replace(mask=received & col.mask)
    s_hat0 = gcn_gm.logits(params["psi1"], pair, cfg.psi1, key=key)  # [O_ego, O_col]
    return s_hat0, refine(params, s_hat0.T, src, ego, cfg, noise).T


def _noise(key: Array, steps: int, o: int, cfg: Config) -> Array:
    return common.normal(key, (steps, o, cfg.rnd_dim))


def _nll_sum(s0: Array, sl: Array, tgt_mask: Array, corr: Array, cfg: Config) -> Array:
    """Σ over the true matches of -log S_0 - log S_L, logits with target rows
    [O_t, O_s], truth corr [O_t, O_s] (DGMC's `loss(S_0) + loss(S_L)` before the mean)."""

    def nll(logits):
        log_p = common.column_log_probs(logits, tgt_mask)
        if cfg.nll_eps > 0:  # the reference's -log(S + EPS): no gradient once S << EPS
            log_p = jnp.log(jnp.exp(log_p) + cfg.nll_eps)
        return -jnp.sum(jnp.where(corr, log_p, 0.0))

    return nll(s0) + nll(sl) if cfg.train_steps > 0 else nll(s0)


def loss_parts(
    params: dict,
    pair: Pair,
    cfg: Config,
    *,
    key: Array,
    noise: Array | None = None,
    drop: tuple[Array, Array] | None = None,
) -> Array:
    """[2]: (Σ NLL of the true matches of S_0 and S_L, number of true matches), every
    valid node received; with `both_directions` both directions' sums and counts added.

    The reference's batch loss (NLL averaged over all matches of the batch) is
    Σ_pairs parts[0] / Σ_pairs parts[1]; `loss` is the per-pair ratio. noise: the random
    indicators, [L, O_col, r] (or [2, L, O, r] with `both_directions`, O_col = O_ego);
    drawn from `key` when None. key also draws ψ1's training dropout, unless `drop`
    gives it: (ego, collaborator) masks [O, C] on the input of ψ1's final linear, 0 or
    1 / (1 - dropout) (benchmarks/dgmc_reference.py feeds the reference's draws).
    """
    k_drop, k_a, k_b = jax.random.split(key, 3)
    ego, col = common.current_frame(pair.ego), common.current_frame(pair.collab)
    corr = common.true_matches(pair)  # [O_ego, O_col]
    n = jnp.sum(corr).astype(jnp.float32)
    if drop is None:
        s0 = gcn_gm.logits(params["psi1"], pair, cfg.psi1, key=k_drop)  # [O_ego, O_col]
    else:
        site = [None] * cfg.psi1.layers  # only the final linear's input is dropped
        h_e = gcn_gm.embed(params["psi1"], ego, cfg.psi1, drop=site + [drop[0]])
        s0 = h_e @ gcn_gm.embed(params["psi1"], col, cfg.psi1, drop=site + [drop[1]]).T
    o_ego, o_col = ego.mask.shape[0], col.mask.shape[0]
    if noise is None:
        noise_a = _noise(k_a, cfg.train_steps, o_col, cfg)
        noise_b = _noise(k_b, cfg.train_steps, o_ego, cfg) if cfg.both_directions else None
    else:
        noise_a, noise_b = (noise[0], noise[1]) if cfg.both_directions else (noise, None)
    # the ego receives: source = collaborator
    sl = refine(params, s0.T, col, ego, cfg, noise_a).T
    total = _nll_sum(s0, sl, ego.mask, corr, cfg)
    if not cfg.both_directions:
        return jnp.stack([total, n])
    # the collaborator receives: source = ego
    sl_b = refine(params, s0, ego, col, cfg, noise_b).T
    return jnp.stack([total + _nll_sum(s0.T, sl_b, col.mask, corr.T, cfg), 2.0 * n])


def loss(params: dict, pair: Pair, cfg: Config, *, key: Array) -> Array:
    """NLL(S_0) + NLL(S_L) with L = train_steps, each the mean over the pair's true
    matches (0 without any); every valid node is received. With `both_directions`, the
    mean over both directions, ψ1 computed once for both. See `loss_parts` for the
    reference's weighting (the mean over every match of a batch)."""
    total, n = loss_parts(params, pair, cfg, key=key)
    return total / jnp.maximum(n, 1.0)


def probs_given_noise(
    params: dict, pair: Pair, received: Array, cfg: Config, noise: Array
) -> Array:
    """`probs` with explicit random indicators `noise [L, O_col, r]` (tests, analysis)."""
    src = received & pair.collab.mask[-1]
    _, sl = scores(params, pair, src, cfg, noise)
    return common.column_probs(sl, pair.ego.mask[-1], src)


def probs(
    params: dict, pair: Pair, received: Array, cfg: Config, *, key: Array | None = None
) -> Array:
    """[O_ego, O_col] S_Lᵀ after `cfg.test_steps` iterations; 0 in non-received columns
    and invalid ego rows. `key` draws the random indicators (a fixed key if None)."""
    noise = _noise(common.default_key(key), cfg.test_steps, pair.collab.mask.shape[1], cfg)
    return probs_given_noise(params, pair, received, cfg, noise)
