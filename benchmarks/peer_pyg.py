"""Ours (jit(vmap), JAX) against the same network built from PyTorch Geometric's layers.

    python -m benchmarks.peer_pyg [--quick] [--batches 1 64 256] [--threads 2]

The peer is the network of acoid_jax.model from PyG's own modules, fed the same graphs
in PyG's sparse edge-index form, with the weights copied from ours:
- ``Linear(F, in_proj, bias=False)`` (Eq. 1), then per layer a ``HeteroConv`` over the
  edge types (n, spat, n) and (n, temp, n) of ``TransformerConv(heads=4, concat=True,
  edge_dim=1, root_weight=True, beta=False)`` with ``aggr=None`` (stacked per type, as
  PyG's own HANConv groups its relations), ReLU, and HAN semantic attention (a small
  module: PyG has no standalone one); padded grid cells are simply absent.
- ``ASAPooling(width, ratio=0.2)`` on the spatial and on the temporal edge set (it adds
  the self-loops itself), ``global_mean_pool`` readout, z = sum_Psi beta^Psi z^Psi.
  ASAPooling's ``SelectTopK`` has a learnable projection (score = tanh(w phi / |w|)):
  with w = +1 it ranks by the fitness phi, as ASAP's paper and ours do.
- Spatial edges: valid nodes of one frame, i != j, attribute |p_i - p_j|; temporal
  edges: valid nodes of one slot, attribute t_j - t_i (edge j -> i).
- The training objective is acoid_jax.losses.coid_loss (paper form) ported to torch on
  dense [B, O, D] current-frame embeddings scattered back from the node list, Adam with
  global-norm clipping 1.0 (torch.optim.Adam + clip_grad_norm_), lr 1e-4.

Agreement of (m, z, beta), of the loss and of the gradients is ASSERTED before anything
is timed. Ours is timed jitted and vmapped; the peer eagerly (forward under
torch.no_grad). Both use the same cores: torch.set_num_threads(N) and XLA's CPU client
(which runs on every core, here N = 2). Host-side conversion to PyG's form is timed
apart and not included in the peer's numbers. Writes benchmarks/results/peer_pyg.{json,md}.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

# libgomp's default ACTIVE wait policy spins on every parallel region; on a shared,
# loaded 2-core machine that made torch's 2-thread forward 3-50x slower than 1 thread
# (measured: B=1 1.70 s vs 0.03 s). PASSIVE is the peer's best setting here; set it
# before torch is imported (an explicit OMP_WAIT_POLICY in the environment wins).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

if __package__ in (None, ""):  # run as a script: make `benchmarks` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax
import numpy as np

from acoid_jax import graph as graph_lib
from acoid_jax import model, train
from acoid_jax.config import ModelConfig, TrainConfig
from acoid_jax.data import synthetic_pairs
from benchmarks import RESULTS, machine_info, md_table, timeit, write_json

T, O, F = 5, 32, 64
PAPER = ModelConfig(in_proj=256, width=128, heads=4, layers=3, pool_ratio=0.2)
SPAT, TEMP = ("n", "spat", "n"), ("n", "temp", "n")


def _require_torch():
    try:
        import torch
        import torch_geometric
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise SystemExit(
            f"peer_pyg needs the bench extra ({e}); install with "
            "`pip install torch==2.13.0 torch-geometric` (2.13.0 is the CPU wheel on disk)"
        ) from None
    # ASAPooling's graph coarsening uses torch's (beta) sparse CSR tensors: say it once
    # in the docs, not at every call.
    warnings.filterwarnings("ignore", message="Sparse (CSR tensor support|invariant checks)")
    return torch, torch_geometric


# ----------------------------------------------------------------------------------
# Graphs: the padded grid -> PyG's node list and edge index (host side, NumPy).


def to_pyg(g: graph_lib.STGraph, distance_scale: float) -> dict:
    """A batch of grid graphs [B, T, O, ...] as one PyG-style disjoint union.

    The spatial edge attribute is the distance over `distance_scale` (pass the model
    config's, so both networks see the same attribute as model.embed does).

    returns dict of torch tensors: x [N, F], batch [N], cell [N] (flat index into
    B*T*O), edge_index/edge_attr per edge type ([2, E] src -> dst, [E, 1]), num_graphs.
    """
    import torch

    mask = np.asarray(g.mask)
    b, t, o = mask.shape
    feat, pos = np.asarray(g.feat), np.asarray(g.pos)
    cell = np.flatnonzero(mask.reshape(-1))
    nid = np.full(mask.size, -1, np.int64)
    nid[cell] = np.arange(cell.size)
    nid = nid.reshape(b, t, o)
    eye_o, eye_t = np.eye(o, dtype=bool), np.eye(t, dtype=bool)
    # spatial (b, t, i) <- (b, t, j)
    sb, st, si, sj = np.nonzero(mask[:, :, :, None] & mask[:, :, None, :] & ~eye_o)
    s_attr = np.linalg.norm(pos[sb, st, si] - pos[sb, st, sj], axis=-1) / distance_scale
    # temporal (b, i, o) <- (b, j, o)
    mt = mask.transpose(0, 2, 1)  # [B, O, T]
    tb, to_, ti, tj = np.nonzero(mt[:, :, :, None] & mt[:, :, None, :] & ~eye_t)
    t_attr = (tj - ti).astype(np.float32)

    def ei(src, dst):
        return torch.from_numpy(np.stack([src, dst]).astype(np.int64))

    return {
        "x": torch.from_numpy(feat.reshape(-1, feat.shape[-1])[cell].astype(np.float32)),
        "batch": torch.from_numpy(np.repeat(np.arange(b), t * o)[cell]),
        "cell": torch.from_numpy(cell),
        "edge_index": {
            SPAT: ei(nid[sb, st, sj], nid[sb, st, si]),
            TEMP: ei(nid[tb, tj, to_], nid[tb, ti, to_]),
        },
        "edge_attr": {
            SPAT: torch.from_numpy(s_attr.astype(np.float32)[:, None]),
            TEMP: torch.from_numpy(t_attr[:, None]),
        },
        "num_graphs": b,
        "shape": (b, t, o),
    }


# ----------------------------------------------------------------------------------
# The peer network from PyG modules.


def build_peer(cfg: ModelConfig, feat_dim: int):
    """The PyG network (random init; `copy_weights` fills it from ours)."""
    torch, _ = _require_torch()
    from torch import nn
    from torch_geometric.nn import ASAPooling, HeteroConv, TransformerConv, global_mean_pool
    from torch_geometric.utils import scatter

    act = {"relu": torch.relu, "gelu": nn.functional.gelu, "tanh": torch.tanh}[cfg.activation]

    def l2n(x):  # acoid_jax.nn.l2_normalize
        return x * torch.rsqrt(torch.clamp((x * x).sum(-1, keepdim=True), min=1e-12))

    class Semantic(nn.Module):
        """HAN semantic attention over the stacked edge types, per graph."""

        def __init__(self, width):
            super().__init__()
            self.lin = nn.Linear(width, width)
            self.q = nn.Parameter(torch.zeros(width))

        def forward(self, h, inc, batch, num_graphs):  # h [N, 2, D], inc [N, 2]
            score = torch.tanh(self.lin(h)) @ self.q  # [N, 2]
            inc = inc.to(h.dtype)
            tot = scatter(score * inc, batch, 0, dim_size=num_graphs, reduce="sum")
            cnt = scatter(inc, batch, 0, dim_size=num_graphs, reduce="sum")
            return torch.softmax(tot / torch.clamp(cnt, min=1.0), dim=-1)  # [B, 2]

    class Peer(nn.Module):
        def __init__(self):
            super().__init__()
            d = cfg.width // cfg.heads
            self.proj = nn.Linear(feat_dim, cfg.in_proj, bias=False)
            self.convs = nn.ModuleList()
            self.sems = nn.ModuleList()
            fan_in = cfg.in_proj
            for _ in range(cfg.layers):
                conv = {
                    et: TransformerConv(
                        fan_in,
                        d,
                        heads=cfg.heads,
                        concat=True,
                        beta=False,
                        edge_dim=1,
                        root_weight=True,
                    )
                    for et in (SPAT, TEMP)
                }
                self.convs.append(HeteroConv(conv, aggr=None))
                self.sems.append(Semantic(cfg.width))
                fan_in = cfg.width
            self.pools = nn.ModuleList(
                [ASAPooling(cfg.width, ratio=cfg.pool_ratio) for _ in (SPAT, TEMP)]
            )
            for p in self.pools:  # rank by fitness (see the module docstring)
                p.select.weight.data.fill_(1.0)
                p.select.weight.requires_grad_(False)

        def forward(self, data):
            batch, nb = data["batch"], data["num_graphs"]
            ei, ea = data["edge_index"], data["edge_attr"]
            n = data["x"].shape[0]
            inc = torch.stack(
                [torch.bincount(ei[et][1], minlength=n) > 0 for et in (SPAT, TEMP)], dim=-1
            )
            x = self.proj(data["x"])
            beta = None
            last = len(self.convs) - 1
            for i, (conv, sem) in enumerate(zip(self.convs, self.sems, strict=True)):
                h = conv({"n": x}, ei, edge_attr_dict=ea)["n"]  # [N, 2, D]
                h = act(h) if i < last or cfg.last_activation else h  # as model.embed
                beta = sem(h, inc, batch, nb)
                x = (beta[batch][:, :, None] * h).sum(1)
            m = l2n(x) if cfg.normalize else x
            zs = []
            for pool, et in zip(self.pools, (SPAT, TEMP), strict=True):
                xp, _, _, bp, _ = pool(m, ei[et], batch=batch)
                zs.append(global_mean_pool(xp, bp, size=nb))
            z = beta[:, :1] * zs[0] + beta[:, 1:] * zs[1]
            z = l2n(z) if cfg.normalize else z
            return m, z, beta

    return Peer()


def _param_map(net) -> list:
    """(torch parameter, function of our params giving its value) for every parameter."""

    def lin(path, bias):  # our dense {"w": [in, out], "b"} -> torch Linear
        def get(p, path=path):
            for k in path:
                p = p[k]
            return p

        out = [(lambda p, g=get: g(p)["w"].T, "weight")]
        if bias:
            out.append((lambda p, g=get: g(p)["b"], "bias"))
        return out

    rows = []

    def add(module, path, bias=True):
        for fn, name in lin(path, bias):
            rows.append((getattr(module, name), fn, (*path, name)))

    add(net.proj, ("proj",), bias=False)
    for i, (conv, sem) in enumerate(zip(net.convs, net.sems, strict=True)):
        for et in (SPAT, TEMP):
            tc = conv.convs[et]
            psi = et[1]
            for mod, key in (
                (tc.lin_query, "W_q"),
                (tc.lin_key, "W_k"),
                (tc.lin_value, "W_v"),
                (tc.lin_skip, "W_skip"),
            ):
                add(mod, ("layers", i, psi, key))
            rows.append(
                (
                    tc.lin_edge.weight,
                    lambda p, i=i, s=psi: p["layers"][i][s]["w_e"][:, None],
                    ("layers", i, psi, "w_e"),
                )
            )
        add(sem.lin, ("layers", i, "sem", "W_b"))
        rows.append((sem.q, lambda p, i=i: p["layers"][i]["sem"]["q"], ("layers", i, "q")))
    for pool, psi in zip(net.pools, ("spat", "temp"), strict=True):
        add(pool.lin, ("pool", psi, "lin"))
        rows.append(
            (
                pool.att.weight,
                lambda p, s=psi: np.concatenate([p["pool"][s]["att_q"], p["pool"][s]["att_x"]])[
                    None
                ],
                ("pool", psi, "att.weight"),
            )
        )
        rows.append(
            (pool.att.bias, lambda p, s=psi: p["pool"][s]["att_b"][None], ("pool", psi, "att.b"))
        )
        add(pool.gnn_score.lin1, ("pool", psi, "le_1"))
        add(pool.gnn_score.lin2, ("pool", psi, "le_2"), bias=False)
        add(pool.gnn_score.lin3, ("pool", psi, "le_3"))
    return rows


def copy_weights(params, net) -> None:
    """Fill the peer's parameters from ours (every trainable parameter, checked)."""
    import torch

    rows = _param_map(net)
    covered = {id(t) for t, _, _ in rows}
    missing = [n for n, p in net.named_parameters() if p.requires_grad and id(p) not in covered]
    if missing:
        raise RuntimeError(f"peer parameters without a counterpart in ours: {missing}")
    params = _numpy(params)  # host arrays: no eager (compiled) JAX op per parameter
    with torch.no_grad():
        for tensor, fn, path in rows:
            val = torch.from_numpy(np.array(fn(params), np.float32))
            if val.shape != tensor.shape:
                raise RuntimeError(f"{path}: ours {tuple(val.shape)} vs peer {tuple(tensor.shape)}")
            tensor.copy_(val)


def _numpy(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def init_params(key, cfg: ModelConfig, feat_dim: int):
    """model.init, jitted (eager init compiles one small program per random op)."""
    return jax.jit(model.init, static_argnums=(1, 2))(key, cfg, feat_dim)


def peer_embed_dense(net, data) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The peer's (m [B, T, O, D] with zeros on padded cells, z [B, D], beta [B, 2])."""
    import torch

    with torch.no_grad():
        m, z, beta = net(data)
        return _dense(m, data).numpy(), z.numpy(), beta.numpy()


def _dense(m, data):
    b, t, o = data["shape"]
    out = m.new_zeros(b * t * o, m.shape[-1]).index_put((data["cell"],), m)
    return out.reshape(b, t, o, -1)


# ----------------------------------------------------------------------------------
# The training objective in torch (acoid_jax.losses.coid_loss, kind="paper").


def _masked_lse(x, mask):
    import torch

    low = torch.finfo(x.dtype).min
    xm = torch.where(mask, x, torch.full_like(x, low))
    any_ = mask.any(-1)
    mx = xm.max(-1, keepdim=True).values.detach()
    mx = torch.where(any_[..., None], mx, torch.zeros_like(mx))
    s = torch.where(mask, torch.exp(xm - mx), torch.zeros_like(x)).sum(-1)
    lse = torch.log(torch.where(any_, s, torch.ones_like(s))) + mx[..., 0]
    return torch.where(any_, lse, torch.zeros_like(lse)), any_


def _circle(anchors, amask, cands, pos, neg, gamma, dp_, dn_):
    """[B, A, D], [B, A], [B, N, D], [B, A, N] x2 -> [B] summed over valid anchors."""
    import torch
    import torch.nn.functional as tf

    pos, neg = pos & amask[..., None], neg & amask[..., None]
    sq = (
        (anchors * anchors).sum(-1)[..., :, None]
        + (cands * cands).sum(-1)[..., None, :]
        - 2.0 * anchors @ cands.transpose(-1, -2)
    ).clamp(min=0.0)
    ok = sq > 0
    dist = torch.where(ok, torch.sqrt(torch.where(ok, sq, torch.ones_like(sq))), 0.0 * sq)
    dp, dn = dist - dp_, dn_ - dist
    logits = torch.where(pos, gamma * dp * dp, gamma * dn * dn)
    lse, any_ = _masked_lse(logits, pos | neg)
    terms = torch.where(any_, tf.softplus(lse), torch.zeros_like(lse))
    return torch.where(amask, terms, torch.zeros_like(terms)).sum(-1)


@jax.jit
def _labels_jit(pairs):
    return jax.vmap(graph_lib.correspondence)(pairs), jax.vmap(graph_lib.covisible)(pairs)


def labels(pairs: graph_lib.Pair) -> dict:
    """Current-frame masks, correspondences and covisibility as torch bool tensors."""
    import torch

    corr, (cov_e, cov_c) = _numpy(_labels_jit(pairs))

    def t(a):
        return torch.from_numpy(np.array(a))  # a writable copy

    return {
        "mask_e": t(np.asarray(pairs.ego.mask)[:, -1]),
        "mask_c": t(np.asarray(pairs.collab.mask)[:, -1]),
        "corr": t(corr),
        "cov_e": t(cov_e),
        "cov_c": t(cov_c),
    }


def peer_loss(net, data, lab, tcfg: TrainConfig):
    """Mean over pairs of coid_loss; `data` holds the B ego graphs then the B collabs."""
    import torch

    m, z, _ = net(data)
    md = _dense(m, data)[:, -1]  # [2B, O, D], current frame
    b = md.shape[0] // 2
    m_e, m_c, z_e, z_c = md[:b], md[b:], z[:b], z[b:]
    me, mc = lab["mask_e"], lab["mask_c"]
    corr = lab["corr"] & me[:, :, None] & mc[:, None, :]
    cov_e, cov_c = lab["cov_e"] & me, lab["cov_c"] & mc
    kw = (tcfg.gamma, tcfg.delta_p, tcfg.delta_n)
    ct = corr.transpose(1, 2)
    l1 = _circle(m_c, mc, m_e, ct, me[:, None] & ~ct, *kw)
    l2 = _circle(m_e, me, m_c, corr, mc[:, None] & ~corr, *kw)
    has_c, has_e = mc.any(-1, keepdim=True), me.any(-1, keepdim=True)
    l3 = _circle(z_c[:, None], has_c, m_e, cov_e[:, None], (me & ~cov_e)[:, None], *kw)
    l4 = _circle(z_e[:, None], has_e, m_c, cov_c[:, None], (mc & ~cov_c)[:, None], *kw)
    return torch.mean(0.25 * (l1 + l2 + l3 + l4))


def _both_sides(pairs: graph_lib.Pair) -> graph_lib.STGraph:
    return jax.tree_util.tree_map(
        lambda a, b: np.concatenate([np.asarray(a), np.asarray(b)]), pairs.ego, pairs.collab
    )


# ----------------------------------------------------------------------------------
# Agreement (asserted before timing; also the test in tests/test_peer_pyg.py).


def check_agreement(
    cfg: ModelConfig = PAPER,
    n: int = 8,
    slots: int = O,
    window: int = T,
    feat_dim: int = F,
    seed: int = 0,
    tol: float = 1e-4,
    grads: bool = True,
) -> dict:
    """Embed the same graphs with ours and the weight-copied peer; assert they agree.

    returns the max abs differences {"m", "z", "beta", "loss", "grad"} (relative for
    the gradient: max |g_ours - g_peer| / max |g_ours| over every parameter).
    """
    torch, _ = _require_torch()
    pairs_d = synthetic_pairs(n, window=window, slots=slots, feat_dim=feat_dim, seed=seed)
    pairs = pairs_d.pair
    params = init_params(jax.random.key(seed), cfg, feat_dim)
    net = build_peer(cfg, feat_dim)
    copy_weights(params, net)
    g = pairs.ego
    m, z, beta = jax.jit(jax.vmap(lambda gg: model.embed(params, gg, cfg)))(g)
    pm, pz, pb = peer_embed_dense(net, to_pyg(g, cfg.distance_scale))
    diff = {
        "m": float(np.max(np.abs(np.asarray(m) - pm))),
        "z": float(np.max(np.abs(np.asarray(z) - pz))),
        "beta": float(np.max(np.abs(np.asarray(beta) - pb))),
    }
    if grads:
        tcfg = TrainConfig(loss="paper")  # the loss the peer ports (coid_loss, paper form)
        vg = jax.jit(jax.value_and_grad(train.batch_objective, has_aux=True), static_argnums=(2, 3))
        (loss, _), gr = vg(params, pairs, cfg, tcfg)
        net.zero_grad()
        ploss = peer_loss(net, to_pyg(_both_sides(pairs), cfg.distance_scale), labels(pairs), tcfg)
        ploss.backward()
        ploss = float(ploss.detach())
        diff["loss"] = abs(float(loss) - ploss) / max(abs(float(loss)), 1e-6)
        worst, scale = 0.0, 0.0
        gr = _numpy(gr)
        for tensor, fn, _path in _param_map(net):
            ours = np.array(fn(gr), np.float32)
            peer = tensor.grad.numpy() if tensor.grad is not None else np.zeros_like(ours)
            worst = max(worst, float(np.max(np.abs(ours - peer))))
            scale = max(scale, float(np.max(np.abs(ours))))
        diff["grad"] = worst / max(scale, 1e-12)
    bad = {k: v for k, v in diff.items() if not v <= tol * (10 if k == "grad" else 1)}
    if bad:
        raise AssertionError(f"ours and the PyG peer disagree: {bad} (tol {tol})")
    return diff


# ----------------------------------------------------------------------------------
# Timing.


def bench(batches, threads: int, min_time: float, min_reps: int, train_batches) -> dict:
    torch, pyg = _require_torch()
    torch.set_num_threads(threads)
    cfg, tcfg = PAPER, TrainConfig(loss="paper")  # the peer ports the paper form
    params = init_params(jax.random.key(0), cfg, F)
    net = build_peer(cfg, F)
    copy_weights(params, net)
    rows = []
    big = synthetic_pairs(max(batches + train_batches), window=T, slots=O, feat_dim=F, seed=1)
    embed = jax.jit(jax.vmap(lambda p, g: model.embed(p, g, cfg), in_axes=(None, 0)))
    opt = train.make_optimizer(tcfg)
    stepper = train.make_stepper(opt, cfg, tcfg)
    for b in batches:
        d = big.take(np.arange(b))
        g = d.ego
        t0 = time.perf_counter()
        data = to_pyg(g, cfg.distance_scale)
        conv_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        compiled = embed.lower(params, g).compile()
        compile_s = time.perf_counter() - t0
        ours, ours_n, _ = timeit(compiled, params, g, min_time=min_time, min_reps=min_reps)

        def peer_fwd(data=data):
            with torch.no_grad():
                return net(data)

        peer, peer_n, _ = timeit(peer_fwd, min_time=min_time, min_reps=min_reps)
        rows.append(
            dict(
                kind="embed",
                batch=b,
                graphs=b,
                ours_s=ours,
                peer_s=peer,
                ours_reps=ours_n,
                peer_reps=peer_n,
                ours_graphs_s=b / ours,
                peer_graphs_s=b / peer,
                speedup=peer / ours,
                ours_compile_s=compile_s,
                convert_s=conv_s,
                valid_nodes=int(np.asarray(g.mask).sum()),
            )
        )
        _print_row(rows[-1])
    for b in train_batches:
        d = big.take(np.arange(b))
        pairs = d.pair
        t0 = time.perf_counter()
        data, lab = to_pyg(_both_sides(pairs), cfg.distance_scale), labels(pairs)
        conv_s = time.perf_counter() - t0
        state = opt.init(params)
        t0 = time.perf_counter()
        step = stepper.step.lower(params, state, pairs).compile()
        compile_s = time.perf_counter() - t0
        # ours: params/state fed back each call would change nothing in cost; keep fixed.
        ours, ours_n, _ = timeit(step, params, state, pairs, min_time=min_time, min_reps=min_reps)
        topt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=tcfg.lr)
        trainable = [p for p in net.parameters() if p.requires_grad]

        def peer_step(data=data, lab=lab, topt=topt, trainable=trainable):
            topt.zero_grad(set_to_none=True)
            loss = peer_loss(net, data, lab, tcfg)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(trainable, tcfg.clip_norm)
            topt.step()
            return loss.detach()

        peer, peer_n, _ = timeit(peer_step, min_time=min_time, min_reps=min_reps)
        copy_weights(params, net)  # undo the peer's updates for the next batch size
        rows.append(
            dict(
                kind="train",
                batch=b,
                graphs=2 * b,
                ours_s=ours,
                peer_s=peer,
                ours_reps=ours_n,
                peer_reps=peer_n,
                ours_graphs_s=2 * b / ours,
                peer_graphs_s=2 * b / peer,
                speedup=peer / ours,
                ours_compile_s=compile_s,
                convert_s=conv_s,
                valid_nodes=int(np.asarray(d.ego.mask).sum() + np.asarray(d.collab.mask).sum()),
            )
        )
        _print_row(rows[-1])
    return {
        "torch": torch.__version__,
        "torch_geometric": pyg.__version__,
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "rows": rows,
    }


def _print_row(r: dict) -> None:
    unit = "pairs" if r["kind"] == "train" else "graphs"
    print(
        f"{r['kind']:5s} B={r['batch']:4d} ({unit}) ours {1e3 * r['ours_s']:9.2f} ms "
        f"({r['ours_graphs_s']:8.1f} graphs/s)  PyG {1e3 * r['peer_s']:9.2f} ms "
        f"({r['peer_graphs_s']:7.1f} graphs/s)  speed-up ours/peer {r['speedup']:6.1f}x  "
        f"[reps {r['ours_reps']}/{r['peer_reps']}, convert {1e3 * r['convert_s']:.0f} ms]",
        flush=True,
    )


def _markdown(res: dict) -> str:
    info = res["info"]
    lines = [
        "# Ours (JAX, jit(vmap)) vs the same network in PyTorch Geometric (eager)",
        "",
        f"Command: `{res['command']}`  ",
        f"Date: {info['date']}; CPU: {info['cpu']}, {info['cores']} cores "
        f"(1-min load {info['load_avg_1m']} at start); jax {info['jax']}, "
        f"torch {res['torch']}, torch_geometric {res['torch_geometric']}; "
        f"torch threads {res['torch_threads']} (interop {res['torch_interop_threads']}, "
        f"OMP_WAIT_POLICY={info.get('omp_wait_policy')}), XLA CPU on the same cores.",
        "",
        "Model: T=5, O=32, F=64 -> 256, width 128, 4 heads, 3 layers, ASAP ratio 0.2 "
        "(synthetic_pairs graphs). Weight-copy agreement before timing (max abs diff): "
        + ", ".join(f"{k} {v:.1e}" for k, v in res["agreement"].items())
        + " (loss and grad relative).",
        "",
        "`embed`: B graphs, forward (peer under torch.no_grad). `train`: B pairs = 2B graphs, "
        "forward + backward + Adam (clip 1.0). speed-up = peer time / ours (>1: ours faster).",
        "",
        md_table(
            res["rows"],
            [
                ("kind", "what", ""),
                ("batch", "B", "d"),
                ("ours_s", "ours s", ".4f"),
                ("peer_s", "PyG s", ".4f"),
                ("ours_graphs_s", "ours graphs/s", ".1f"),
                ("peer_graphs_s", "PyG graphs/s", ".1f"),
                ("speedup", "ours/PyG speed-up", ".1f"),
                ("ours_compile_s", "ours compile s", ".1f"),
                ("convert_s", "to-PyG s (untimed)", ".3f"),
            ],
        ),
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 64, 256])
    ap.add_argument(
        "--train-batches",
        nargs="+",
        type=int,
        default=None,
        help="pairs per train step (default: --batches; with --quick those <= 64)",
    )
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--min-time", type=float, default=3.0, help="seconds timed per point")
    ap.add_argument("--quick", action="store_true", help="min 1 rep (+ warm-up), 0.5 s per point")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)
    torch, pyg = _require_torch()
    torch.set_num_threads(args.threads)
    min_time, min_reps = (0.5, 1) if args.quick else (args.min_time, 3)
    info = machine_info(
        torch=torch.__version__,
        torch_geometric=pyg.__version__,
        omp_wait_policy=os.environ.get("OMP_WAIT_POLICY"),
    )
    print(" ".join(f"{k}={v}" for k, v in info.items()), flush=True)
    t0 = time.perf_counter()
    agreement = check_agreement(PAPER, n=8)
    print(
        "agreement ours vs PyG (max abs diff; loss, grad relative): "
        + ", ".join(f"{k} {v:.2e}" for k, v in agreement.items())
        + f"  [{time.perf_counter() - t0:.1f} s]",
        flush=True,
    )
    res = bench(
        args.batches,
        args.threads,
        min_time,
        min_reps,
        args.train_batches
        if args.train_batches is not None
        else [b for b in args.batches if not (args.quick and b > 64)],
    )
    res = {
        "info": info,
        "command": "python -m benchmarks.peer_pyg " + " ".join(argv or sys.argv[1:]),
        "agreement": agreement,
        **res,
    }
    path = write_json("peer_pyg.json", res, args.out)
    (Path(args.out) / "peer_pyg.md").write_text(_markdown(res))
    print(f"wrote {path} and peer_pyg.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
