"""Our DGMC against the published DGMC, TRAINED on the same data, sizes and batches.

    python -m benchmarks.dgmc_reference --dgmc-src /path/to/deep-graph-matching-consensus \
        [--data data/cache/normal-1-9149f7cd40b3] [--steps 300 900] [--batch 16] \
        [--sides ours ref] [--clip 10|none] [--ref-clip none] [--nll-eps 1e-8] \
        [--test-steps 0 10 20] [--seed 0] [--out rows.json]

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

from acoid_jax import baselines  # noqa: E402
from acoid_jax.baselines import common, dgmc, gcn_gm  # noqa: E402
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
    ap.add_argument("--splits", nargs="+", default=["val", "test"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    args = ap.parse_args(argv)
    args.steps = sorted(args.steps)

    psi1 = gcn_gm.Config(width=args.width)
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
    print("\n| side | step | loss (last 50) | " + " | ".join(cols) + " |")
    print("|---|---|---|" + "---|" * len(cols))
    for r in rows:
        print(
            f"| {r['side']} | {r['step']} | {r['loss']:.3f} | "
            + " | ".join(f"{r[c]:.3f}" for c in cols)
            + " |"
        )
    if args.out:
        Path(args.out).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
