"""Our DGMC agrees with the published DGMC (rusty1s/deep-graph-matching-consensus on
PyG's SplineConv) layer by layer on copied weights.

The reference side is PyG's own `SplineConv` (message passing, mean aggregation, root
`Linear`, bias, `reset_parameters`), `to_dense_batch` and `Cartesian`, with DGMC's
`SplineCNN` and the dense path of `DGMC.forward` / `DGMC.loss` re-expressed below as
plain torch modules (same operations, same order), the random indicator functions
injected instead of drawn. PyG's SplineConv calls a compiled kernel (pyg-lib's or
torch-spline-conv's `spline_basis` / `spline_weighting`); where neither is installed
(no wheel for this torch), a pure-torch version of the degree-1 kernel following
torch-spline-conv's definition stands in, checked here against hand-computed values of
that definition (and against the compiled one where it exists).

Skipped, with the reason shown by `-ra`, without torch / torch_geometric (bench extra).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch not installed (bench extra): DGMC not compared")
pytest.importorskip(
    "torch_geometric", reason="torch_geometric not installed (bench extra): DGMC not compared"
)

import torch.nn.functional as F  # noqa: E402
import torch_geometric.nn.conv.spline_conv as pyg_spline  # noqa: E402
import torch_geometric.transforms as T  # noqa: E402
from torch_geometric.data import Data  # noqa: E402
from torch_geometric.utils import to_dense_batch  # noqa: E402

from acoid_jax.baselines import common, dgmc, gcn_gm  # noqa: E402
from acoid_jax.graph import Pair, STGraph  # noqa: E402
from benchmarks.torch_spline import spline_basis, spline_weighting  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:We do not recommend using the non-optimized CPU")

B, TT, O, FEAT = 3, 2, 7, 5  # pairs, frames, slots, node features
RADIUS, KSIZE, STEPS = 60.0, 5, 3  # DGMC's SplineCNN fixes kernel_size=5
PSI1 = gcn_gm.Config(width=8, layers=2, kernel_size=KSIZE, radius=RADIUS, dropout=0.0)
CFG = dgmc.Config(psi1=PSI1, rnd_dim=4, psi2_layers=2, train_steps=STEPS, test_steps=STEPS)
EPS = 1e-8  # the reference's loss: -log(S + EPS)
RTOL, ATOL = 1e-4, 1e-5


@pytest.fixture(scope="module", autouse=True)
def spline_kernel():
    """PyG's compiled spline kernel, or the pure-torch one where none is installed."""
    compiled = pyg_spline.spline_basis is not None
    if not compiled:
        pyg_spline.spline_basis, pyg_spline.spline_weighting = spline_basis, spline_weighting
    yield compiled
    if not compiled:
        pyg_spline.spline_basis = pyg_spline.spline_weighting = None


def test_pure_torch_spline_kernel_follows_the_definition(spline_kernel):
    ks, opened = torch.tensor([5, 4]), torch.tensor([1, 0], dtype=torch.uint8)
    # u = (0.3, 0.8): open v0 = 1.2 (knots 1, 2), closed v1 = 3.2 (knots 3, 0 = 4 mod 4)
    # u = (1.0, 0.0): open v0 = 4 (knot 4, next wraps to 0 with weight 0), v1 = 0
    pseudo = torch.tensor([[0.3, 0.8], [1.0, 0.0]], dtype=torch.float64)
    basis, index = spline_basis(pseudo, ks, opened, 1)
    want_b = [[0.8 * 0.8, 0.2 * 0.8, 0.8 * 0.2, 0.2 * 0.2], [1.0, 0.0, 0.0, 0.0]]
    want_i = [[1 + 3 * 5, 2 + 3 * 5, 1 + 0 * 5, 2 + 0 * 5], [4, 0, 4 + 5, 0 + 5]]
    np.testing.assert_allclose(basis.numpy(), want_b, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(index.numpy(), want_i)
    x = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=torch.float64)
    w = torch.arange(20 * 2 * 1, dtype=torch.float64).reshape(20, 2, 1)
    out = spline_weighting(x, w, basis, index)
    want = [sum(b * (x[e] @ w[i]) for b, i in zip(basis[e], index[e], strict=True)) for e in (0, 1)]
    np.testing.assert_allclose(out.numpy(), torch.stack(want).numpy(), rtol=1e-12)
    if spline_kernel:  # the compiled kernel installed: ours must agree with it
        from pyg_lib.ops import spline_basis as compiled_basis

        b2, i2 = compiled_basis(pseudo, ks, opened, 1)
        np.testing.assert_allclose(b2.numpy(), basis.numpy(), rtol=1e-12)
        np.testing.assert_array_equal(i2.numpy(), index.numpy())


# ----------------------------------------------------------------------------------
# The reference, re-expressed from dgmc/models/spline.py and dgmc/models/dgmc.py.


class RefSplineCNN(torch.nn.Module):
    """dgmc.models.SplineCNN(in, out, dim, num_layers, cat, lin=True, dropout)."""

    def __init__(self, c_in, c_out, dim, num_layers, cat, dropout):
        super().__init__()
        self.in_channels, self.out_channels, self.cat, self.dropout = c_in, c_out, cat, dropout
        self.convs = torch.nn.ModuleList()
        c = c_in
        for _ in range(num_layers):
            self.convs.append(pyg_spline.SplineConv(c, c_out, dim, kernel_size=KSIZE))
            c = c_out
        self.final = torch.nn.Linear(c_in + num_layers * c_out if cat else c_out, c_out)

    def forward(self, x, edge_index, edge_attr):
        xs = [x]
        for conv in self.convs:
            xs.append(F.relu(conv(xs[-1], edge_index, edge_attr)))
        x = torch.cat(xs, dim=-1) if self.cat else xs[-1]
        x = F.dropout(x, p=self.dropout, training=self.training)
        return self.final(x)


def _masked_softmax(src, mask):
    return torch.softmax(src.masked_fill(~mask, float("-inf")), dim=-1).masked_fill(~mask, 0)


class RefDGMC(torch.nn.Module):
    """dgmc.models.DGMC(psi_1, psi_2, num_steps), dense variant (k = -1); `noise` is the
    list of the r_s that `torch.randn((B, N_s, R_in))` would draw in each iteration."""

    def __init__(self, psi_1, psi_2):
        super().__init__()
        self.psi_1, self.psi_2 = psi_1, psi_2
        r = psi_2.out_channels
        self.mlp = torch.nn.Sequential(
            torch.nn.Linear(r, r), torch.nn.ReLU(), torch.nn.Linear(r, 1)
        )

    def forward(self, src, tgt, noise):
        h_s = self.psi_1(src.x, src.edge_index, src.edge_attr)
        h_t = self.psi_1(tgt.x, tgt.edge_index, tgt.edge_attr)
        h_s, s_mask = to_dense_batch(h_s, src.batch, fill_value=0)
        h_t, t_mask = to_dense_batch(h_t, tgt.batch, fill_value=0)
        (b, n_s, _), n_t = h_s.size(), h_t.size(1)
        s_hat = h_s @ h_t.transpose(-1, -2)
        s_mask_2 = s_mask.view(b, n_s, 1) & t_mask.view(b, 1, n_t)
        s_0 = _masked_softmax(s_hat, s_mask_2)[s_mask]
        for r_s in noise:
            s = _masked_softmax(s_hat, s_mask_2)
            r_t = s.transpose(-1, -2) @ r_s
            o_s = self.psi_2(r_s[s_mask], src.edge_index, src.edge_attr)
            o_t = self.psi_2(r_t[t_mask], tgt.edge_index, tgt.edge_attr)
            o_s, o_t = _to_dense(o_s, s_mask), _to_dense(o_t, t_mask)
            d = o_s.view(b, n_s, 1, -1) - o_t.view(b, 1, n_t, -1)
            s_hat = s_hat + self.mlp(d).squeeze(-1).masked_fill(~s_mask_2, 0)
        s_l = _masked_softmax(s_hat, s_mask_2)[s_mask]
        return s_0, s_l

    @staticmethod
    def loss(s, y):
        return torch.mean(-torch.log(s[y[0], y[1]] + EPS))


def _to_dense(x, mask):
    out = x.new_zeros(tuple(mask.size()) + (x.size(-1),))
    out[mask] = x
    return out


# ----------------------------------------------------------------------------------
# Data: a batch of pairs with padding slots holding garbage, both sides' formats.


def _graph(rng, ids) -> STGraph:
    """One vehicle's window: the valid current-frame slots (random places) see `ids`."""
    n = len(ids)
    mask = np.zeros((TT, O), bool)
    slots = rng.choice(O, n, replace=False)
    mask[-1, slots] = True
    mask[0, rng.choice(O, 2, replace=False)] = True
    feat = rng.normal(scale=50.0, size=(TT, O, FEAT))  # garbage where invalid
    pos = rng.normal(scale=200.0, size=(TT, O, 3))
    obj = np.full((TT, O), -1, np.int32)
    feat[-1, slots] = rng.normal(size=(n, FEAT))
    pos[-1, slots] = rng.uniform(-45.0, 45.0, size=(n, 3))  # some pairs beyond RADIUS
    obj[-1, slots] = ids
    return STGraph(feat.astype(np.float32), pos.astype(np.float32), mask, obj)


def _pairs(seed: int) -> list[Pair]:
    """B pairs with different node and match counts (so the loss weightings differ)."""
    rng = np.random.default_rng(seed)
    pairs = []
    for n_e, n_c, shared in [(6, 5, 4), (4, 6, 1), (7, 3, 2)][:B]:
        ids = rng.permutation(20)
        e_ids = np.concatenate([ids[:shared], ids[5 : 5 + n_e - shared]])
        c_ids = np.concatenate([ids[:shared], ids[12 : 12 + n_c - shared]])
        pairs.append(Pair(_graph(rng, rng.permutation(e_ids)), _graph(rng, rng.permutation(c_ids))))
    return pairs


def _stack(pairs: list[Pair]) -> Pair:
    return jax.tree_util.tree_map(lambda *a: np.stack(a), *pairs)


def _to_pyg(graphs: list[STGraph], feats=None, pseudo: str = "cartesian"):
    """The current frames as one batched PyG graph: valid nodes in slot order, the
    radius graph (i != j, ‖p_j − p_i‖ <= RADIUS), and PyG's `Cartesian` applied to each
    graph alone (as a dataset transform is): `max_value=RADIUS` for our "cartesian", its
    default per-graph maximum for "cartesian_max"."""
    cart = T.Cartesian(max_value=RADIUS if pseudo == "cartesian" else None, cat=False)
    xs, attrs, eis, batch, start = [], [], [], [], 0
    for b, g in enumerate(graphs):
        valid = np.flatnonzero(g.mask[-1])
        pos = g.pos[-1, valid, :2]
        dist = np.linalg.norm(pos[None, :, :] - pos[:, None, :], axis=-1)
        tgt, src = np.nonzero((dist <= RADIUS) & ~np.eye(len(valid), dtype=bool))
        ei = torch.tensor(np.stack([src, tgt]), dtype=torch.long)  # row = source j
        one = cart(Data(pos=torch.tensor(pos), edge_index=ei, num_nodes=len(valid)))
        attrs.append(one.edge_attr.reshape(-1, 2))
        eis.append(ei + start)
        xs.append(torch.tensor(g.feat[-1, valid] if feats is None else feats[b][valid]))
        batch.append(torch.full((len(valid),), b))
        start += len(valid)
    x, attr = torch.cat(xs), torch.cat(attrs).float()
    return Data(x=x, edge_index=torch.cat(eis, 1), edge_attr=attr, batch=torch.cat(batch))


# ----------------------------------------------------------------------------------
# Weight copy: our nested dict <-> the reference's named parameters.


def _layout(params: dict) -> dict[str, np.ndarray]:
    """Our params under the reference's parameter names, in torch's layouts."""
    out = {}

    def net(prefix, p):
        for l, conv in enumerate(p["convs"]):
            out[f"{prefix}.convs.{l}.weight"] = conv["w"]  # [K, C_in, C_out] both
            out[f"{prefix}.convs.{l}.lin.weight"] = conv["root"].T  # torch: [C_out, C_in]
            out[f"{prefix}.convs.{l}.bias"] = conv["b"]
        out[f"{prefix}.final.weight"] = p["final"]["w"].T
        out[f"{prefix}.final.bias"] = p["final"]["b"]

    net("psi_1", params["psi1"]["net"])
    net("psi_2", params["psi2"])
    for name, lin in zip(("mlp.0", "mlp.2"), params["mlp"], strict=True):
        out[f"{name}.weight"] = lin["w"].T
        out[f"{name}.bias"] = lin["b"]
    return {k: np.asarray(v, np.float32) for k, v in out.items()}


def _reference(params: dict | None = None) -> RefDGMC:
    torch.manual_seed(0)
    psi_1 = RefSplineCNN(FEAT, PSI1.width, 2, PSI1.layers, cat=PSI1.cat, dropout=PSI1.dropout)
    psi_2 = RefSplineCNN(CFG.rnd_dim, CFG.rnd_dim, 2, CFG.psi2_layers, cat=True, dropout=0.0)
    model = RefDGMC(psi_1, psi_2)
    if params is not None:
        ours = _layout(params)
        names = dict(model.named_parameters())
        assert set(names) == set(ours), set(names) ^ set(ours)
        with torch.no_grad():
            for name, p in names.items():
                assert tuple(p.shape) == ours[name].shape, name
                p.copy_(torch.tensor(ours[name]))
    return model.eval()


@pytest.fixture(scope="module")
def setup():
    pairs = _pairs(3)
    params = jax.jit(dgmc.init, static_argnums=(1, 2))(jax.random.key(1), CFG, FEAT)
    # the reference's init scale: train the weights a little away from their draw is not
    # needed; randomise biases so they are exercised too
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.key(2), len(leaves))
    leaves = [
        x + 0.1 * jax.random.normal(k, x.shape) if x.ndim == 1 else x
        for x, k in zip(leaves, keys, strict=True)
    ]
    params = jax.tree_util.tree_unflatten(tree, leaves)
    noise = np.random.default_rng(4).normal(size=(B, STEPS, O, CFG.rnd_dim)).astype(np.float32)
    return pairs, params, noise, _reference(params)


def _ref_noise(pairs: list[Pair], noise: np.ndarray, n_s: int) -> list:
    """Our per-slot indicators [B, L, O, r] as the reference's r_s [B, N_s, r] per step
    (valid source slots compacted in slot order, zeros beyond)."""
    out = []
    for l in range(noise.shape[1]):
        r = np.zeros((len(pairs), n_s, noise.shape[-1]), np.float32)
        for b, p in enumerate(pairs):
            valid = np.flatnonzero(p.collab.mask[-1])
            r[b, : len(valid)] = noise[b, l, valid]
        out.append(torch.from_numpy(r))
    return out


def _compact(rows: np.ndarray, pairs: list[Pair], n_t: int) -> np.ndarray:
    """Ours [B, O_col, O_ego] (source rows) -> the reference's [Σ N_s, N_t]."""
    out = []
    for b, p in enumerate(pairs):
        vs, vt = np.flatnonzero(p.collab.mask[-1]), np.flatnonzero(p.ego.mask[-1])
        block = np.zeros((len(vs), n_t), np.float32)
        block[:, : len(vt)] = rows[b][vs][:, vt]
        out.append(block)
    return np.concatenate(out)


def _valid_rows(x: np.ndarray, graphs: list[STGraph]) -> np.ndarray:
    return np.concatenate([x[b][np.flatnonzero(g.mask[-1])] for b, g in enumerate(graphs)])


def _close(ours, ref, what: str) -> float:
    ref = ref.detach().numpy() if isinstance(ref, torch.Tensor) else np.asarray(ref)
    ours = np.asarray(ours)
    np.testing.assert_allclose(ours, ref, rtol=RTOL, atol=ATOL, err_msg=what)
    return float(np.max(np.abs(ours - ref)))


# ----------------------------------------------------------------------------------
# The comparisons.


@pytest.mark.parametrize("pseudo", ["cartesian", "cartesian_max"])
def test_psi1_and_psi2_agree_on_copied_weights(setup, pseudo):
    pairs, params, noise, ref = setup
    batch = _stack(pairs)
    psi1 = dataclasses.replace(PSI1, pseudo=pseudo)
    r_in = np.random.default_rng(5).normal(size=(B, O, CFG.rnd_dim)).astype(np.float32)

    @jax.jit
    @jax.vmap
    def ours(g, r):
        frame = common.current_frame(g)
        geom = common.geometry(
            frame.pos, frame.mask, pseudo=pseudo, radius=RADIUS, kernel_size=KSIZE
        )
        h1 = gcn_gm.embed(params["psi1"], frame, psi1)
        h2 = common.spline_net(params["psi2"], r, geom, frame.mask, cat=True)
        return h1, h2, h1 * ~frame.mask[:, None], h2 * ~frame.mask[:, None]

    for side in ("ego", "collab"):
        graphs = [getattr(p, side) for p in pairs]
        h1, h2, pad1, pad2 = (np.asarray(a) for a in ours(getattr(batch, side), r_in))
        assert not pad1.any() and not pad2.any()  # padding slots stay exactly zero
        d = _to_pyg(graphs, pseudo=pseudo)
        d2 = _to_pyg(graphs, feats=list(r_in), pseudo=pseudo)
        with torch.no_grad():
            _close(_valid_rows(h1, graphs), ref.psi_1(d.x, d.edge_index, d.edge_attr), "psi_1")
            _close(_valid_rows(h2, graphs), ref.psi_2(d2.x, d2.edge_index, d2.edge_attr), "psi_2")


def test_s0_and_sl_agree_on_copied_weights(setup):
    pairs, params, noise, ref = setup
    batch = _stack(pairs)

    @jax.jit
    @jax.vmap
    def ours(pair, nz):
        rec = pair.collab.mask[-1]
        s0, sl = dgmc.scores(params, pair, rec, CFG, nz)  # [O_ego, O_col] logits
        ego = pair.ego.mask[-1]
        return common.column_probs(s0, ego, rec).T, common.column_probs(sl, ego, rec).T

    s0, sl = (np.asarray(a) for a in ours(batch, noise))
    src, tgt = _to_pyg([p.collab for p in pairs]), _to_pyg([p.ego for p in pairs])
    n_s = int(max(p.collab.mask[-1].sum() for p in pairs))
    n_t = int(max(p.ego.mask[-1].sum() for p in pairs))
    with torch.no_grad():
        r0, rl = ref(src, tgt, _ref_noise(pairs, noise, n_s))
    _close(_compact(s0, pairs, n_t), r0, "S_0")
    _close(_compact(sl, pairs, n_t), rl, "S_L")
    assert np.abs(rl.numpy() - r0.numpy()).max() > 1e-3  # the consensus does move S


def _ref_y(pairs: list[Pair]) -> torch.Tensor:
    """The reference's y [2, #matches]: row in the batched source nodes, target index."""
    rows, cols, start = [], [], 0
    for p in pairs:
        vs, vt = np.flatnonzero(p.collab.mask[-1]), np.flatnonzero(p.ego.mask[-1])
        for a, s in enumerate(vs):
            hit = np.flatnonzero(p.ego.obj[-1, vt] == p.collab.obj[-1, s])
            if len(hit):
                rows.append(start + a)
                cols.append(int(hit[0]))
        start += len(vs)
    return torch.tensor([rows, cols], dtype=torch.long)


# gradients that are 0 by construction on both sides: ψ2's final bias cancels in
# o_s − o_t, the MLP's last bias shifts a whole softmax row
ZERO_GRAD = ("psi_2.final.bias", "mlp.2.bias")


def test_training_loss_and_gradients_agree(setup):
    """The reference's batch loss NLL(S_0) + NLL(S_L), each averaged over every match of
    the batch, one direction, equals Σ parts[0] / Σ parts[1] of `dgmc.loss_parts`, and
    so do the gradients; the per-pair mean (`dgmc.loss`) is a different weighting."""
    pairs, params, noise, ref = setup
    batch = _stack(pairs)
    key = jax.random.key(0)  # ψ1 dropout is 0 in CFG: the key draws nothing used

    def batch_parts(p):
        return jax.vmap(lambda pr, nz: dgmc.loss_parts(p, pr, CFG, key=key, noise=nz))(batch, noise)

    def ref_weighted(p):
        parts = batch_parts(p)
        return jnp.sum(parts[:, 0]) / jnp.sum(parts[:, 1])

    value, grads = jax.jit(jax.value_and_grad(ref_weighted))(params)
    parts = np.asarray(jax.jit(batch_parts)(params))
    assert np.all(parts[:, 1] == [4, 1, 2])  # true matches per pair
    per_pair = parts[:, 0] / parts[:, 1]  # what `dgmc.loss` returns (noise drawn there)

    src, tgt = _to_pyg([p.collab for p in pairs]), _to_pyg([p.ego for p in pairs])
    n_s = int(max(p.collab.mask[-1].sum() for p in pairs))
    ref.zero_grad()
    s0, sl = ref(src, tgt, _ref_noise(pairs, noise, n_s))
    y = _ref_y(pairs)
    assert y.shape[1] == int(parts[:, 1].sum())
    ref_loss = ref.loss(s0, y) + ref.loss(sl, y)
    ref_loss.backward()
    _close(value, ref_loss, "loss")
    ours_g = _layout(grads)
    named = dict(ref.named_parameters())
    assert set(ours_g) == set(named)
    for name, p in named.items():  # every one of the 20 tensors
        _close(ours_g[name], p.grad, f"d loss / d {name}")
        if name in ZERO_GRAD:
            assert np.abs(ours_g[name]).max() < 1e-6 and p.grad.abs().max() < 1e-6, name
        else:
            assert p.grad.abs().max() > 1e-5, name  # a real gradient was compared
    # the per-pair mean (fit's mean over `dgmc.loss`) weights a 1-match pair like a
    # 4-match one: a different number
    assert abs(float(np.mean(per_pair)) - ref_loss.item()) > 1e-2


def test_pyg_init_draws_at_the_reference_scale():
    """`init="pyg"` draws every weight from the reference's distribution: the same
    uniform bounds as a freshly reset reference module (PyG SplineConv, torch Linear)."""
    big = dataclasses.replace(CFG, psi1=dataclasses.replace(PSI1, width=32), rnd_dim=16)
    psi_1 = RefSplineCNN(FEAT, 32, 2, PSI1.layers, cat=PSI1.cat, dropout=0.0)
    psi_2 = RefSplineCNN(16, 16, 2, CFG.psi2_layers, cat=True, dropout=0.0)
    torch.manual_seed(0)
    model = RefDGMC(psi_1, psi_2)
    reference = {k: v.detach().numpy() for k, v in model.named_parameters()}
    for init in ("pyg", "glorot"):
        p = jax.jit(dgmc.init, static_argnums=(1, 2))(
            jax.random.key(0), dataclasses.replace(big, init=init), FEAT
        )
        ours = _layout(p)
        ratios = {}  # our largest |w| over the reference's bound
        for name, ref_w in reference.items():
            if not np.abs(ref_w).any():  # PyG's SplineConv bias: zeros
                assert init == "glorot" or not np.abs(ours[name]).any(), name
                continue
            bound = _torch_bound(name, reference)
            assert np.abs(ref_w).max() <= bound
            ratios[name] = float(np.abs(ours[name]).max()) / bound
        if init == "pyg":  # within the bound, and filling it where there are many draws
            assert all(r <= 1.0 + 1e-6 for r in ratios.values()), ratios
            assert all(r > 0.8 for n, r in ratios.items() if reference[n].size >= 16), ratios
        else:  # our previous draw: Glorot kernels 8.7x wider at 32 -> 32 channels, K = 25
            assert ratios["psi_1.convs.1.weight"] > 8.0, ratios
            assert ratios["psi_1.convs.1.lin.weight"] > 1.5, ratios


def _torch_bound(name: str, reference: dict[str, np.ndarray]) -> float:
    """The reference's uniform bound of parameter `name` (torch layouts)."""
    w = reference[name]
    if ".convs." in name and name.endswith(".weight") and ".lin." not in name:
        return 1.0 / math.sqrt(w.shape[0] * w.shape[1])  # SplineConv: uniform(K * C_in)
    if name.endswith(".bias"):  # torch Linear: U(±1/sqrt(fan_in)) for the bias too
        w = reference[name[: -len("bias")] + "weight"]
    return 1.0 / math.sqrt(w.shape[1])  # fan_in of a [C_out, C_in] weight


def _ref_batch_loss(ref, pairs, noise):
    src, tgt = _to_pyg([p.collab for p in pairs]), _to_pyg([p.ego for p in pairs])
    n_s = int(max(p.collab.mask[-1].sum() for p in pairs))
    s0, sl = ref(src, tgt, _ref_noise(pairs, noise, n_s))
    y = _ref_y(pairs)
    return ref.loss(s0, y) + ref.loss(sl, y)


@pytest.mark.parametrize("clip", [None, "below"])
def test_adam_steps_agree_with_torch_adam(setup, clip):
    """Two optimizer steps on copied weights and one batch: our `optim.adam` (what
    `baselines.fit` trains with) moves every weight as `torch.optim.Adam` (the reference's
    training loop) does. With a global-norm clip below the gradient norm, ours equals
    torch's Adam after `clip_grad_norm_` and no longer the unclipped reference: the clip
    (fit's default 10) is the one place the two update rules differ."""
    from acoid_jax import optim

    pairs, params, noise, _ = setup
    batch = _stack(pairs)
    key = jax.random.key(0)
    lr = 1e-3

    def batch_loss(p):
        parts = jax.vmap(lambda pr, nz: dgmc.loss_parts(p, pr, CFG, key=key, noise=nz))(
            batch, noise
        )
        return jnp.sum(parts[:, 0]) / jnp.sum(parts[:, 1])

    grad_fn = jax.jit(jax.grad(batch_loss))
    norm0 = float(optim.global_norm(grad_fn(params)))
    max_norm = None if clip is None else 0.5 * norm0
    opt = optim.adam(lr, clip_norm=max_norm)
    ours, state = params, opt.init(params)
    for _ in range(2):
        updates, state = opt.update(grad_fn(ours), state, ours)
        ours = optim.apply_updates(ours, updates)

    def torch_run(clip_to):
        ref = _reference(params).eval()
        t_opt = torch.optim.Adam(ref.parameters(), lr=lr)
        for _ in range(2):
            t_opt.zero_grad()
            _ref_batch_loss(ref, pairs, noise).backward()
            if clip_to is not None:
                torch.nn.utils.clip_grad_norm_(ref.parameters(), clip_to)
            t_opt.step()
        return {k: v.detach().numpy() for k, v in ref.named_parameters()}

    start, after = _layout(params), _layout(ours)
    same, plain = torch_run(max_norm), torch_run(None)
    moved = 0.0
    for name, ref_w in same.items():
        if name in ZERO_GRAD:  # Adam's first steps are ±lr on rounding noise: both bounded
            assert np.abs(after[name] - start[name]).max() <= 2 * lr + 1e-6, name
            continue
        _close(after[name], ref_w, f"{name} after 2 Adam steps")
        moved = max(moved, float(np.abs(after[name] - start[name]).max()))
    assert moved > 1.5 * lr  # two real steps were compared
    gap = max(float(np.abs(after[n] - plain[n]).max()) for n in same if n not in ZERO_GRAD)
    print(f"clip {max_norm} (|g| = {norm0:.3f}): max |ours - unclipped torch| {gap:.2e}")
    if clip is None:
        assert gap < 5e-5
    else:  # the clipped second step is a different update
        assert gap > 1e-4, gap


def test_training_on_shared_draws_agrees_with_the_published_dgmc():
    """The published DGMC itself (imported from `DGMC_SRC` or an installed `dgmc`,
    unmodified) and ours, trained side by side as `benchmarks/dgmc_reference.py
    --shared-draws` does: same init copied, same batches, ψ1 dropout 0.5, the reference's
    own torch draws (dropout masks, random indicators) fed into ours. The two batch
    losses agree at every step, so the trajectories are the same up to rounding."""
    import os
    import sys

    from benchmarks import dgmc_reference as bench

    src = os.environ.get("DGMC_SRC")
    try:
        DGMC, SplineCNN = bench.import_reference(src)
    except ImportError as e:
        pytest.skip(f"published DGMC not importable (set DGMC_SRC to a checkout): {e}")
    finally:
        if src and sys.path and sys.path[0] == src:
            sys.path.pop(0)
    train = _stack(_pairs(7) + _pairs(8))  # 6 pairs
    cfg = dataclasses.replace(
        CFG, psi1=dataclasses.replace(PSI1, dropout=0.5), nll_eps=EPS, train_steps=STEPS
    )
    params = jax.jit(dgmc.init, static_argnums=(1, 2))(jax.random.key(1), cfg, FEAT)
    model = bench.build_reference(DGMC, SplineCNN, cfg, FEAT, 0)
    bench.copy_into(model, params)
    step, _ = bench.shared_trainer(cfg, train, model, params, lr=1e-2, clip=None, ref_clip=None)
    order = common.batch_order(6, 3, 5, 0)
    losses = np.asarray([step(order[i]) for i in range(5)])  # [steps, (ours, ref)]
    np.testing.assert_allclose(losses[:, 0], losses[:, 1], rtol=1e-5, atol=1e-5)
    assert np.ptp(losses[:, 1]) > 1e-3  # the weights moved: real steps were compared
