"""Smoke test of benchmarks/pose_overhead.py: its main on a tiny synthetic dataset (4
pairs with poses, 8 slots) and a tiny model writes a JSON with every timed program's
times (positive, finite), the ratios, each program traced once and nothing compiled while
warm. The fused pose program (F) and pose_from_match (P_eval) are skipped: their compiles
alone would double the test's time (tests/test_pose_eval.py covers them)."""

import json
import math

import numpy as np

from acoid_jax import config, data
from benchmarks import pose_overhead

TINY_MODEL = ["--model.in_proj", "8", "--model.width", "8", "--model.heads", "2"]
TINY_MODEL += ["--model.layers", "1"]


def _dataset(folder, n=4):
    d = data.synthetic_pairs(n, window=2, slots=8, feat_dim=8, seed=0)
    rng = np.random.default_rng(0)
    poses = [np.c_[rng.uniform(-50, 50, (n, 3)), rng.uniform(-np.pi, np.pi, n)] for _ in "ec"]
    d = d._replace(ego_pose=poses[0], col_pose=poses[1])
    data.write_dataset(folder, {"test": d}, config.DataConfig(), "synthetic")
    return folder


def test_main_writes_positive_finite_times(tmp_path, capsys):
    folder = _dataset(tmp_path / "ds")
    out = tmp_path / "out"
    argv = ["--data", str(folder), "--tau", "0.1", "--min-time", "0", "--min-reps", "2"]
    argv += ["--skip", "P_eval", "F", "--out", str(out)]
    assert pose_overhead.main([*argv, *TINY_MODEL]) == 0
    doc = json.loads((out / "pose_overhead.json").read_text())
    assert doc["machine"]["cpu"] and doc["setup"]["pairs"] == 4
    assert doc["setup"]["budgets"] == [4, 4, 4] and doc["setup"]["policy"] == "ours"
    rows = {r["name"]: r for r in doc["rows"]}
    assert set(rows) == {"E", "E_split", "C", "P", "F0"}
    for r in rows.values():
        for k in ("us_per_pair", "pairs_per_s", "median_s", "first_call_s"):
            assert math.isfinite(r[k]) and r[k] > 0, (r["name"], k, r[k])
        assert math.isfinite(r["compile_s"]) and r["compile_s"] >= 0
        assert r["reps"] >= 2 and r["traces"] == 1, r
    assert doc["warm_xla_compiles"] == 0
    for k in ("P/(E+C)", "P/C", "P/(E_split+C)"):
        assert math.isfinite(doc["ratios"][k]) and doc["ratios"][k] > 0
    assert doc["target"]["max"] == 0.2 and isinstance(doc["target"]["met"], bool)
    assert doc["sanity"]["ground_truth_poses"] and doc["sanity"]["corr_per_pair"] >= 0
    assert "P/(E+C)" in capsys.readouterr().out
