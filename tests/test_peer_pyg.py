"""The PyTorch Geometric peer (benchmarks/peer_pyg.py) computes exactly our network.

Runs only where the `bench` extra (torch, torch_geometric) is installed; CI installs the
test extra alone, so there it is skipped with the reason shown by `-ra`.
"""

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch", reason="torch not installed (bench extra): PyG peer not checked")
pytest.importorskip(
    "torch_geometric", reason="torch_geometric not installed (bench extra): PyG peer not checked"
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from acoid_jax.config import ModelConfig  # noqa: E402
from benchmarks import peer_pyg  # noqa: E402

TINY = ModelConfig(in_proj=16, width=8, heads=2, layers=2, pool_ratio=0.2)


def test_weight_copy_agreement():
    """m, z, beta, the loss and every gradient agree after copying our weights."""
    diff = peer_pyg.check_agreement(TINY, n=3, slots=6, window=3, feat_dim=5, tol=1e-4)
    assert set(diff) == {"m", "z", "beta", "loss", "grad"}
    assert all(np.isfinite(v) for v in diff.values())


def test_edge_index_conversion():
    """Spatial edges: valid nodes of a frame, i != j, |p_i - p_j|; temporal: t_j - t_i."""
    from acoid_jax.graph import STGraph

    mask = np.array([[[True, True, False]], [[True, False, True]]])  # [B=2, T=1, O=3]
    mask = np.concatenate([mask, mask], axis=1)  # T=2
    mask[0, 1, 1] = False
    b, t, o = mask.shape
    pos = np.arange(b * t * o * 3, dtype=np.float32).reshape(b, t, o, 3)
    g = STGraph(np.ones((b, t, o, 2), np.float32), pos, mask, np.zeros((b, t, o), np.int32))
    d = peer_pyg.to_pyg(g, distance_scale=2.0)
    n = int(mask.sum())
    assert d["x"].shape == (n, 2)
    cells = d["cell"].numpy()
    s_ei = d["edge_index"][peer_pyg.SPAT].numpy()
    t_ei = d["edge_index"][peer_pyg.TEMP].numpy()
    # frame sizes: graph 0: 2, 1; graph 1: 2, 2 -> 2 + 0 + 2 + 2 directed spatial edges
    assert s_ei.shape[1] == 6
    # slots seen twice: graph 0 slot 0; graph 1 slots 0 and 2 -> 2 edges each
    assert t_ei.shape[1] == 6
    flat_pos = pos.reshape(-1, 3)[cells]
    src, dst = s_ei
    dist = np.linalg.norm(flat_pos[dst] - flat_pos[src], axis=-1) / 2.0
    np.testing.assert_allclose(d["edge_attr"][peer_pyg.SPAT].numpy()[:, 0], dist, rtol=1e-6)
    tt = (cells // o) % t
    src, dst = t_ei
    np.testing.assert_array_equal(d["edge_attr"][peer_pyg.TEMP].numpy()[:, 0], tt[src] - tt[dst])
    # no edge leaves its graph
    gid = cells // (t * o)
    assert (gid[s_ei[0]] == gid[s_ei[1]]).all() and (gid[t_ei[0]] == gid[t_ei[1]]).all()
