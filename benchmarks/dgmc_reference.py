"""Our DGMC against the published DGMC, TRAINED on the same data, sizes and batches.

    python -m benchmarks.dgmc_reference --dgmc-src /path/to/deep-graph-matching-consensus \
        [--data data/cache/normal-1-9149f7cd40b3] [--steps 300 900] [--batch 16] \
        [--sides ours ref] [--clip 10|none] [--ref-clip none] [--nll-eps 1e-8] \
        [--test-steps 0 10 20] [--seed 0] [--shared-draws [--streams N]] [--out rows.json]

The reference is the published code (rusty1s/deep-graph-matching-consensus: `dgmc.DGMC`
and `dgmc.models.SplineCNN`, unmodified, on PyG's `SplineConv`), imported from
`--dgmc-src` (a checkout) or an installed `dgmc`. Two shims, neither touching its code:
`torch_scatter` (imported by dgmc.py for the sparse top-k variant only, not used here) is
stubbed when absent, and PyG's compiled degree-1 spline kernel (pyg-lib /
torch-spline-conv, no wheel for this torch) is replaced where missing by a pure-torch one
following torch-spline-conv's definition (the one tests/test_dgmc_reference.py checks),
written densely so that CPU training is affordable.

Same for both sides: the pairs of `--data` (train split for training), their current
frames (valid nodes in slot order), the radius graph (i != j, |p_j - p_i| <= radius),
PyG's `Cartesian(max_value=radius)` pseudo-coordinates (ours: pseudo="cartesian"; a
check on copied weights asserts the two S_0 agree before training), source = the
collaborator, target = the ego, the batches (`common.batch_order(n, batch, steps,
seed)`), lr, Adam (torch.optim.Adam / acoid_jax.optim.adam), the loss NLL(S_0) + NLL(S_L)
averaged over every true match of the batch (the reference's `train()` of
examples/pascal.py), sizes (ψ1: width, 2 SplineConvs, kernel 5, cat, dropout 0.5 before
the final linear; ψ2: r channels, 2 layers, cat, no dropout; L = 10 in training).
Each side draws its own init, dropout masks and random indicators from `--seed`.

`--shared-draws` trains the two side by side on the same random numbers instead: our
init (key `seed`) copied into the reference, the batches of `seed`, and per step the
reference's own draws from torch's generator (seeded `seed`; ψ1's dropout of x_s and
x_t, the L `randn` indicators) also fed into ours (`dgmc.loss_parts(noise=, drop=)`):
they are drawn ahead by the same calls, the generator put back, and after the
reference's unmodified step its state is asserted to be where the draws left it. On
such shared draws the two batch losses agree to ~1e-6 at first (tests/
test_dgmc_reference.py checks 5 steps); what remains (rounding, which 300 steps
amplify; ours' `--clip` and `--nll-eps`, the reference's none and 1e-8; evaluation's
fresh indicators, drawn per side) is the whole difference of the implementations, so
the paired difference (ours - ref) of each accuracy, per stream, is far less noisy than
comparing independently drawn runs. `--streams N` repeats over the streams seed ..
seed + N - 1 and prints mean ± sd of the paired differences; rows "ours", "ref", "diff".

Node accuracy (the issue's): over every collaborator node with a true ego match, the
share whose argmax over the ego's nodes of S_L (after L = `--test-steps` consensus
iterations, fresh random indicators, eval mode) is that match. Evaluated on val and
test at every step in `--steps`; choose L on val only. Prints a table; with `--out`
writes the rows as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
import types
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from acoid_jax import baselines, optim  # noqa: E402
from acoid_jax.baselines import common, dgmc  # noqa: E402
from acoid_jax.data import load_split  # noqa: E402
from acoid_jax.graph import Pair, STGraph  # noqa: E402
from benchmarks.torch_spline import spline_basis, spline_weighting  # noqa: E402

# ----------------------------------------------------------------------------------
# Data in both formats.


def node_truth(pairs) -> tuple[np.ndarray, np.ndarray]:
    """[P, O_col] the true ego slot of each collaborator slot (-1: none), and of it the
    index among the ego's valid nodes (the reference's dense target index)."""
    e_obj, c_obj = pairs.ego.obj[:, -1], pairs.collab.obj[:, -1]
    e_m, c_m = pairs.ego.mask[:, -1], pairs.collab.mask[:, -1]
    same = (c_obj[:, :, None] == e_obj[:, None, :]) & (c_obj[:, :, None] >= 0)
    same &= c_m[:, :, None] & e_m[:, None, :]
    slot = np.where(same.any(-1), same.argmax(-1), -1)
    rank = np.cumsum(e_m, -1) - 1  # slot -> index among valid ego nodes
    dense = np.where(slot >= 0, np.take_along_axis(rank, np.maximum(slot, 0), -1), -1)
    return slot, dense


class Graphs:
    """Per pair, both current frames as PyG tensors (x, edge_index, edge_attr)."""

    def __init__(self, pairs, radius: float):
        import torch
        import torch_geometric.transforms as T
        from torch_geometric.data import Data

        cart = T.Cartesian(max_value=radius, cat=False)
        self.sides = {}
        for side in ("collab", "ego"):
            g = getattr(pairs, side)
            out = []
            for p in range(g.mask.shape[0]):
                valid = np.flatnonzero(g.mask[p, -1])
                pos = g.pos[p, -1, valid, :2].astype(np.float64)
                dist = np.linalg.norm(pos[None] - pos[:, None], axis=-1)
                tgt, src = np.nonzero((dist <= radius) & ~np.eye(len(valid), dtype=bool))
                ei = torch.tensor(np.stack([src, tgt]), dtype=torch.long)  # row = source j
                one = cart(Data(pos=torch.tensor(pos), edge_index=ei, num_nodes=len(valid)))
                x = torch.tensor(g.feat[p, -1, valid], dtype=torch.float32)
                out.append((x, ei, one.edge_attr.reshape(-1, 2).float()))
            self.sides[side] = out
        slot, dense = node_truth(pairs)
        c_m = pairs.collab.mask[:, -1]
        # per pair: (source rows among the valid collaborator nodes, target indices)
        self.y = []
        for p in range(len(slot)):
            d = dense[p][c_m[p]]
            rows = np.flatnonzero(d >= 0)
            self.y.append((rows, d[rows]))

    def batch(self, idx):
        """(x_s, ei_s, attr_s, batch_s, x_t, ei_t, attr_t, batch_t), y [2, M]."""
        import torch

        out = []
        for side in ("collab", "ego"):
            xs, eis, attrs, bs, start = [], [], [], [], 0
            for b, p in enumerate(idx):
                x, ei, attr = self.sides[side][p]
                xs.append(x)
                eis.append(ei + start)
                attrs.append(attr)
                bs.append(torch.full((x.shape[0],), b, dtype=torch.long))
                start += x.shape[0]
            out += [torch.cat(xs), torch.cat(eis, 1), torch.cat(attrs), torch.cat(bs)]
        rows, cols, start = [], [], 0
        for p in idx:
            r, c = self.y[p]
            rows.append(r + start)
            cols.append(c)
            start += self.sides["collab"][p][0].shape[0]
        y = torch.tensor(np.stack([np.concatenate(rows), np.concatenate(cols)]), dtype=torch.long)
        return out, y


# ----------------------------------------------------------------------------------
# The reference.


def import_reference(src: str | None):
    """(DGMC, SplineCNN) of the published code; shims for the missing compiled parts."""
    import torch

    if src:
        sys.path.insert(0, src)
    try:
        import torch_scatter  # noqa: F401
    except ImportError:  # only the sparse top-k variant uses it
        stub = types.ModuleType("torch_scatter")
        stub.scatter_add = None
        sys.modules["torch_scatter"] = stub
    import torch_geometric.nn.conv.spline_conv as pyg_spline

    if pyg_spline.spline_basis is None:
        pyg_spline.spline_basis, pyg_spline.spline_weighting = spline_basis, spline_weighting
    from dgmc import DGMC
    from dgmc.models import SplineCNN

    del torch
    return DGMC, SplineCNN


def build_reference(DGMC, SplineCNN, cfg: dgmc.Config, feat_dim: int, seed: int):
    import torch

    torch.manual_seed(seed)
    c = cfg.psi1
    psi_1 = SplineCNN(feat_dim, c.width, 2, c.layers, cat=c.cat, dropout=c.dropout)
    psi_2 = SplineCNN(cfg.rnd_dim, cfg.rnd_dim, 2, cfg.psi2_layers, cat=True, dropout=0.0)
    return DGMC(psi_1, psi_2, num_steps=cfg.train_steps)


def copy_into(model, params) -> None:
    """Our params into the reference's modules (torch layouts)."""
    import torch

    named = dict(model.named_parameters())

    def put(name, v):
        with torch.no_grad():
            named[name].copy_(torch.tensor(np.asarray(v, np.float32)))

    for prefix, net in (("psi_1", params["psi1"]["net"]), ("psi_2", params["psi2"])):
        for i, conv in enumerate(net["convs"]):
            put(f"{prefix}.convs.{i}.weight", conv["w"])
            put(f"{prefix}.convs.{i}.lin.weight", np.asarray(conv["root"]).T)
            put(f"{prefix}.convs.{i}.bias", conv["b"])
        put(f"{prefix}.final.weight", np.asarray(net["final"]["w"]).T)
        put(f"{prefix}.final.bias", net["final"]["b"])
    for name, lin in zip(("mlp.0", "mlp.2"), params["mlp"], strict=True):
        put(f"{name}.weight", np.asarray(lin["w"]).T)
        put(f"{name}.bias", lin["b"])


def ref_accuracy(model, graphs: Graphs, n: int, steps: int, seed: int, chunk: int = 64) -> float:
    import torch

    model.eval()
    model.num_steps = steps
    torch.manual_seed(seed)
    hits = count = 0
    with torch.no_grad():
        for lo in range(0, n, chunk):
            args, y = graphs.batch(range(lo, min(lo + chunk, n)))
            _, s_l = model(*args)
            hits += int((s_l[y[0]].argmax(-1) == y[1]).sum())
            count += y.shape[1]
    return hits / max(count, 1)


def train_reference(args, cfg, train, evals, DGMC, SplineCNN, init_params=None):
    import torch

    torch.set_num_threads(args.threads)
    feat_dim = int(train.ego.feat.shape[-1])
    model = build_reference(DGMC, SplineCNN, cfg, feat_dim, args.seed)
    if init_params is not None:
        copy_into(model, init_params)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    graphs = Graphs(train, cfg.psi1.radius)
    order = common.batch_order(train.size, args.batch, max(args.steps), args.seed)
    rows, t0, losses = [], time.perf_counter(), []
    for step in range(max(args.steps)):
        model.train()
        model.num_steps = cfg.train_steps
        batch, y = graphs.batch(order[step])
        opt.zero_grad()
        s_0, s_l = model(*batch)
        loss = model.loss(s_0, y)
        loss = model.loss(s_l, y) + loss if model.num_steps > 0 else loss
        loss.backward()
        if args.ref_clip is not None:
            torch.nn.utils.clip_grad_norm_(model.parameters(), args.ref_clip)
        opt.step()
        losses.append(loss.item())
        if step + 1 in args.steps:
            row = {"side": "ref", "step": step + 1, "loss": float(np.mean(losses[-50:]))}
            for split, (g, n) in evals.items():
                for l in args.test_steps:
                    row[f"{split}_L{l}"] = ref_accuracy(model, g, n, l, args.seed + 1)
            row["train_s"] = time.perf_counter() - t0
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


# ----------------------------------------------------------------------------------
# Ours.


def our_accuracy_fn(cfg: dgmc.Config, steps: int):
    cfg = dataclasses.replace(cfg, test_steps=steps)

    @jax.jit
    def acc(params, pairs: Pair, truth, key):
        rec = pairs.collab.mask[:, -1]
        probs = common.batched_probs(dgmc, params, cfg, pairs, rec, key=key)
        pred = jnp.argmax(probs, axis=1)  # [P, O_col]: the ego slot of each column
        has = truth >= 0
        return jnp.sum((pred == truth) & has), jnp.sum(has)

    return acc


def train_ours(args, cfg, train, evals):
    fns = {l: our_accuracy_fn(cfg, l) for l in args.test_steps}
    rows, t0, at = [], time.perf_counter(), {"n": 0}

    def evaluate(params):
        at["n"] += 1
        out = {}
        for split, (pairs, truth) in evals.items():
            for l, fn in fns.items():
                h, c = fn(params, pairs, truth, jax.random.key(args.seed + 1))
                out[f"{split}_L{l}"] = float(h) / max(float(c), 1.0)
        return out

    every = math.gcd(*args.steps)
    res = baselines.fit(
        dgmc,
        cfg,
        train,
        steps=max(args.steps),
        batch=args.batch,
        lr=args.lr,
        seed=args.seed,
        clip_norm=args.clip,
        evaluate=evaluate,
        eval_every=every,
    )
    hist = res.history
    for r in hist:
        if "val_" + next(iter(evals)) + f"_L{args.test_steps[0]}" in r and r["step"] in args.steps:
            row = {"side": "ours", "step": r["step"]}
            last = hist[max(0, r["step"] - 50) : r["step"]]
            row["loss"] = float(np.mean([h["loss"] for h in last]))
            row |= {k[4:]: v for k, v in r.items() if k.startswith("val_")}
            rows.append(row)
            print(json.dumps(row), flush=True)
    rows[-1]["train_s"] = time.perf_counter() - t0
    return rows


# ----------------------------------------------------------------------------------
# Both sides on the same draws.


def reference_draws(graphs: Graphs, idx, cfg: dgmc.Config):
    """The random numbers the reference's training forward on batch `idx` will take from
    torch's global generator, drawn by the same calls in the same order (ψ1's dropout of
    x_s, then of x_t; the L `randn((B, N_s, r))` of the consensus), the generator then
    put back: ((m_s, m_t) dropout multipliers [N, C] or None, [L] indicators, the state
    the forward must leave)."""
    import torch
    import torch.nn.functional as F

    n_s = [graphs.sides["collab"][p][0].shape[0] for p in idx]
    n_t = [graphs.sides["ego"][p][0].shape[0] for p in idx]
    c = cfg.psi1
    width = graphs.sides["ego"][idx[0]][0].shape[1] + c.layers * c.width  # cat=True
    state = torch.get_rng_state()
    masks = None
    if c.dropout > 0:
        masks = [
            F.dropout(torch.ones(sum(n), width), p=c.dropout, training=True) for n in (n_s, n_t)
        ]
    rs = [torch.randn((len(idx), max(n_s), cfg.rnd_dim)) for _ in range(cfg.train_steps)]
    after = torch.get_rng_state()
    torch.set_rng_state(state)
    return masks, rs, after


def as_ours(pairs, masks, rs, cfg: dgmc.Config):
    """The reference's draws (compact rows of valid nodes) in our padded layout: noise
    [B, L, O_col, r], dropout multipliers (ego, collaborator) [B, O, C] (1 elsewhere)."""
    c_m, e_m = np.asarray(pairs.collab.mask[:, -1]), np.asarray(pairs.ego.mask[:, -1])
    b_n, o_c = c_m.shape
    noise = np.zeros((b_n, cfg.train_steps, o_c, cfg.rnd_dim), np.float32)
    for l, r in enumerate(rs):
        for b in range(b_n):
            noise[b, l, c_m[b]] = r[b, : c_m[b].sum()].numpy()
    width = pairs.ego.feat.shape[-1] + cfg.psi1.layers * cfg.psi1.width
    drop = []
    for m, valid in zip((masks or [None, None])[::-1], (e_m, c_m), strict=True):
        d = np.ones(valid.shape + (width,), np.float32)
        if m is not None:
            d[valid] = m.numpy()  # rows in batch then slot order: the compact order
        drop.append(d)
    return noise, tuple(drop)


def shared_trainer(cfg: dgmc.Config, train, model, params, *, lr, clip, ref_clip):
    """`step(idx) -> (our loss, the reference's loss)`: one Adam step of each side on the
    train pairs `idx`, the reference unmodified (its own draws from torch's generator),
    ours fed those draws (`dgmc.loss_parts(noise=, drop=)`). `state["params"]`: ours."""
    import torch

    graphs = Graphs(train, cfg.psi1.radius)
    opt = optim.adam(lr, clip_norm=clip)
    t_opt = torch.optim.Adam(model.parameters(), lr=lr)
    ego = STGraph(*(np.asarray(a) for a in train.ego))
    col = STGraph(*(np.asarray(a) for a in train.collab))
    unused = jax.random.key(0)  # loss_parts draws nothing once noise and drop are given

    def batch_loss(p, pairs, noise, drop):
        parts = jax.vmap(
            lambda pr, nz, dr: dgmc.loss_parts(p, pr, cfg, key=unused, noise=nz, drop=dr)
        )(pairs, noise, drop)
        tot = jnp.sum(parts, axis=0)
        return tot[0] / jnp.maximum(tot[1], 1.0)

    @jax.jit
    def our_step(p, opt_state, pairs, noise, drop):
        value, grads = jax.value_and_grad(batch_loss)(p, pairs, noise, drop)
        updates, opt_state = opt.update(grads, opt_state, p)
        return optim.apply_updates(p, updates), opt_state, value

    state = {"params": params, "opt": opt.init(params)}

    def step(idx):
        idx = list(idx)
        pairs = Pair(STGraph(*(a[idx] for a in ego)), STGraph(*(a[idx] for a in col)))
        masks, rs, after = reference_draws(graphs, idx, cfg)
        model.train()
        model.num_steps = cfg.train_steps
        batch, y = graphs.batch(idx)
        t_opt.zero_grad()
        s_0, s_l = model(*batch)
        loss = model.loss(s_0, y)
        loss = model.loss(s_l, y) + loss if cfg.train_steps > 0 else loss
        loss.backward()
        if ref_clip is not None:
            torch.nn.utils.clip_grad_norm_(model.parameters(), ref_clip)
        t_opt.step()
        assert torch.equal(torch.get_rng_state(), after), "the reference drew other numbers"
        noise, drop = as_ours(pairs, masks, rs, cfg)
        state["params"], state["opt"], value = our_step(
            state["params"], state["opt"], jax.tree_util.tree_map(jnp.asarray, pairs), noise, drop
        )
        return float(value), loss.item()

    return step, state


def train_shared(args, cfg, train, evals, DGMC, SplineCNN, seed: int) -> list[dict]:
    """One draw stream `seed`: our init (key `seed`) copied into the reference (torch
    seeded with `seed`, whose stream then gives both sides' training draws), batches of
    `seed`; rows ours / ref / diff (ours - ref) at every step in `--steps`."""
    import torch

    torch.set_num_threads(args.threads)
    feat_dim = int(train.ego.feat.shape[-1])
    k_init = jax.random.split(jax.random.key(seed))[0]
    params = jax.jit(dgmc.init, static_argnums=(1, 2))(k_init, cfg, feat_dim)
    model = build_reference(DGMC, SplineCNN, cfg, feat_dim, seed)
    copy_into(model, params)
    step, state = shared_trainer(
        cfg, train, model, params, lr=args.lr, clip=args.clip, ref_clip=args.ref_clip
    )
    fns = {l: our_accuracy_fn(cfg, l) for l in args.test_steps}
    order = common.batch_order(train.size, args.batch, max(args.steps), seed)
    losses, rows, t0 = [], [], time.perf_counter()
    for i in range(max(args.steps)):
        losses.append(step(order[i]))
        if i + 1 not in args.steps:
            continue
        last = np.asarray(losses[-50:])
        ours = {"side": "ours", "seed": seed, "step": i + 1, "loss": float(last[:, 0].mean())}
        ref = {"side": "ref", "seed": seed, "step": i + 1, "loss": float(last[:, 1].mean())}
        rng = torch.get_rng_state()  # evaluation: each side its own fresh indicators
        for split, ((pairs, truth), (g, n)) in evals.items():
            for l, fn in fns.items():
                h, c = fn(state["params"], pairs, truth, jax.random.key(seed + 1))
                ours[f"{split}_L{l}"] = float(h) / max(float(c), 1.0)
                ref[f"{split}_L{l}"] = ref_accuracy(model, g, n, l, seed + 1)
        torch.set_rng_state(rng)
        gap = np.abs(np.subtract(*np.asarray(losses[:10]).T)).max()
        diff = {"side": "diff", "seed": seed, "step": i + 1, "loss_gap_first10": float(gap)}
        diff |= {k: ours[k] - ref[k] for k in ours if k not in ("side", "seed", "step")}
        ours["train_s"] = ref["train_s"] = time.perf_counter() - t0
        for r in (ours, ref, diff):
            rows.append(r)
            print(json.dumps(r), flush=True)
    return rows


# ----------------------------------------------------------------------------------


def check_agreement(cfg, data, DGMC, SplineCNN, graphs: Graphs) -> float:
    """S_0 (L = 0) of ours and the reference on copied weights, 8 pairs: max |diff|."""
    import torch

    feat_dim = int(data.ego.feat.shape[-1])
    params = jax.jit(dgmc.init, static_argnums=(1, 2))(jax.random.key(3), cfg, feat_dim)
    model = build_reference(DGMC, SplineCNN, cfg, feat_dim, 0)
    copy_into(model, params)
    model.eval()
    model.num_steps = 0
    idx = list(range(8))
    args, _ = graphs.batch(idx)
    with torch.no_grad():
        s0_ref, _ = model(*args)
    pairs = Pair(*(STGraph(*(np.asarray(a)[idx] for a in g)) for g in (data.ego, data.collab)))
    c0 = dataclasses.replace(cfg, test_steps=0)
    probs = np.asarray(
        common.batched_probs(dgmc, params, c0, pairs, pairs.collab.mask[:, -1])
    )  # [P, O_ego, O_col]
    worst, start = 0.0, 0
    for b in range(len(idx)):
        vs = np.flatnonzero(pairs.collab.mask[b, -1])
        vt = np.flatnonzero(pairs.ego.mask[b, -1])
        ours = probs[b][vt][:, vs].T
        ref = s0_ref[start : start + len(vs), : len(vt)].numpy()
        worst = max(worst, float(np.abs(ours - ref).max()))
        start += len(vs)
    assert worst < 1e-4, f"S_0 of ours and the reference differ by {worst}"
    return worst


def shared(args, cfg, train, splits) -> None:
    """--shared-draws: `train_shared` over the streams, the table, mean ± sd of diff."""
    DGMC, SplineCNN = import_reference(args.dgmc_src)
    evals = {}
    for s, d in splits.items():
        pairs = Pair(*(STGraph(*(jnp.asarray(a) for a in g)) for g in (d.ego, d.collab)))
        evals[s] = ((pairs, jnp.asarray(node_truth(d)[0])), (Graphs(d, cfg.psi1.radius), d.size))
    first = args.splits[0]
    worst = check_agreement(cfg, splits[first], DGMC, SplineCNN, evals[first][1][0])
    print(f"S_0 on copied weights agrees: max |diff| {worst:.1e}")
    rows = []
    for seed in range(args.seed, args.seed + args.streams):
        rows += train_shared(args, cfg, train, evals, DGMC, SplineCNN, seed)
    cols = [f"{s}_L{l}" for s in args.splits for l in args.test_steps]
    print_table(
        rows,
        [("side", "side", "{}"), ("stream", "seed", "{}"), ("step", "step", "{}"),
         ("loss (last 50)", "loss", "{:+.3f}")],
        cols,
        lambda r: "{:+.4f}" if r["side"] == "diff" else "{:.4f}",
    )  # fmt: skip
    summary = []
    for step in args.steps:
        d = [r for r in rows if r["side"] == "diff" and r["step"] == step]
        row = {"step": step, "streams": len(d)}
        for c in ["loss"] + cols:
            v = np.asarray([r[c] for r in d])
            row[c] = [float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else float("nan")]
        summary.append(row)
        print(
            f"ours - ref, step {step}, {len(d)} streams (mean ± sd): "
            + ", ".join(f"{c} {row[c][0]:+.4f} ± {row[c][1]:.4f}" for c in cols)
        )
    if args.out:
        out = {"args": vars(args), "rows": rows, "summary": summary}
        Path(args.out).write_text(json.dumps(out, indent=1))


def print_table(rows: list[dict], head, cols: list[str], fmt) -> None:
    """rows as a Markdown table: `head` columns (title, key, format), then one column per
    name in `cols`, formatted by `fmt(row)`."""
    print("\n| " + " | ".join([t for t, _, _ in head] + cols) + " |")
    print("|" + "---|" * (len(head) + len(cols)))
    for r in rows:
        cells = [f.format(r[k]) for _, k, f in head] + [fmt(r).format(r[c]) for c in cols]
        print("| " + " | ".join(cells) + " |")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="data/cache/normal-1-9149f7cd40b3")
    ap.add_argument("--dgmc-src", default=os.environ.get("DGMC_SRC"))
    ap.add_argument("--steps", type=int, nargs="+", default=[300])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--rnd-dim", type=int, default=16)
    ap.add_argument("--train-steps", type=int, default=10)
    ap.add_argument("--test-steps", type=int, nargs="+", default=[0, 10])
    ap.add_argument("--sides", nargs="+", default=["ours", "ref"], choices=["ours", "ref"])
    clip = lambda s: None if s == "none" else float(s)  # noqa: E731
    ap.add_argument(
        "--clip",
        type=clip,
        default=10.0,
        help="ours: global-norm gradient clip ('none'; default: fit's 10)",
    )
    ap.add_argument(
        "--ref-clip",
        type=clip,
        default=None,
        help="the reference: clip_grad_norm_ ('none', the published loop: default)",
    )
    ap.add_argument(
        "--nll-eps",
        type=float,
        default=None,
        help="ours: dgmc.Config.nll_eps (default: dgmc's default)",
    )
    ap.add_argument("--same-init", action="store_true", help="copy our init into the reference")
    ap.add_argument(
        "--shared-draws",
        action="store_true",
        help="train both sides side by side on the same init, batches and random numbers",
    )
    ap.add_argument(
        "--streams", type=int, default=1, help="--shared-draws: draw streams seed..seed+N-1"
    )
    ap.add_argument("--splits", nargs="+", default=["val", "test"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    args = ap.parse_args(argv)
    args.steps = sorted(args.steps)

    psi1 = dataclasses.replace(dgmc.Config().psi1, width=args.width)  # the reference's ψ1
    cfg = dgmc.Config(psi1=psi1, rnd_dim=args.rnd_dim, train_steps=args.train_steps)
    if args.nll_eps is not None:
        cfg = dataclasses.replace(cfg, nll_eps=args.nll_eps)
    data = Path(args.data)
    train = load_split(data / "train.npz")
    splits = {s: load_split(data / f"{s}.npz") for s in args.splits}
    sizes = ", ".join(f"{s} {d.size}" for s, d in splits.items())
    print(f"data {data}: train {train.size}, {sizes}")
    print(f"cfg {cfg}; batch {args.batch}, lr {args.lr}, seed {args.seed}")
    print(f"clip: ours {args.clip}, reference {args.ref_clip}")
    rows = []
    if args.shared_draws:
        shared(args, cfg, train, splits)
        return
    if "ref" in args.sides:
        DGMC, SplineCNN = import_reference(args.dgmc_src)
        graphs = {s: (Graphs(d, psi1.radius), d.size) for s, d in splits.items()}
        first = args.splits[0]
        worst = check_agreement(cfg, splits[first], DGMC, SplineCNN, graphs[first][0])
        print(f"S_0 on copied weights agrees: max |diff| {worst:.1e}")
        init = None
        if args.same_init:
            init = jax.jit(dgmc.init, static_argnums=(1, 2))(
                jax.random.split(jax.random.key(args.seed))[0], cfg, int(train.ego.feat.shape[-1])
            )
        rows += train_reference(args, cfg, train, graphs, DGMC, SplineCNN, init)
    if "ours" in args.sides:
        evals = {}
        for s, d in splits.items():
            pairs = Pair(
                STGraph(*(jnp.asarray(a) for a in d.ego)),
                STGraph(*(jnp.asarray(a) for a in d.collab)),
            )
            evals[s] = (pairs, jnp.asarray(node_truth(d)[0]))
        rows += train_ours(args, cfg, train, evals)
    cols = [f"{s}_L{l}" for s in args.splits for l in args.test_steps]
    head = [("side", "side", "{}"), ("step", "step", "{}"), ("loss (last 50)", "loss", "{:.3f}")]
    print_table(rows, head, cols, lambda r: "{:.3f}")
    if args.out:
        Path(args.out).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
