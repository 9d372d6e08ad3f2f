"""Every command accepts `--config FILE` and `--section.key value`, and both take effect.

One subprocess per command (`python -m acoid_jax.<command>`), each given a TOML file and
an override on the command line; the test reads back what the command ran with (the
config it saved or printed, the metrics it wrote). Precedence everywhere: defaults <-
file <- overrides <- the command's own flags.
"""

import json
import os
import subprocess
import sys
import tomllib

import numpy as np
import pytest


def _run(tmp_path, command, *args, timeout=240):
    env = dict(os.environ, JAX_PLATFORMS="cpu", ACOID_JAX_CACHE=str(tmp_path / "xla"))
    return subprocess.run(
        [sys.executable, "-m", f"acoid_jax.{command}", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=tmp_path,  # relative defaults (data/logs, runs/...) stay in the test folder
        env=env,
        timeout=timeout,
    )


def _ok(r):
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def _toml(path, text: str):
    path.write_text(text)
    return path


def _embeddings(path, p=6, o=6, d=4, seed=0):
    rng = np.random.default_rng(seed)
    arrays = {}
    for s in ("ego", "col"):
        m = rng.normal(size=(p, o, d)).astype(np.float32)
        arrays[f"{s}_m"] = m / np.linalg.norm(m, axis=-1, keepdims=True)
        arrays[f"{s}_mask"] = rng.random((p, o)) < 0.75
        arrays[f"{s}_z"] = rng.normal(size=(p, d)).astype(np.float32)
        arrays[f"{s}_obj"] = np.stack([rng.permutation(8)[:o] for _ in range(p)])
    np.savez(path, **arrays)
    return path


def test_config(tmp_path):
    cfg = _toml(tmp_path / "c.toml", "[eval]\nscale = 7.5\n[sharing]\nrounds = 5\n")
    r = _ok(_run(tmp_path, "config", "--config", cfg, "--sharing.rounds", "2"))
    doc = tomllib.loads(r.stdout)
    assert doc["eval"]["scale"] == 7.5 and doc["sharing"]["rounds"] == 2  # override wins


def test_train(tmp_path):
    """train prints its resolved config before it reads the dataset; here it then stops
    at a missing dataset folder (exit 2), so no training is paid for."""
    cfg = _toml(tmp_path / "c.toml", "[model]\nwidth = 24\nheads = 3\n[train]\nsteps = 7\n")
    r = _run(tmp_path, "train", "--config", cfg, "--train.lr", "0.002", "--data", tmp_path / "no")
    assert r.returncode == 2 and "no dataset at" in r.stderr, r.stderr
    doc = tomllib.loads(r.stdout)  # the resolved config, all it printed
    assert doc["model"]["width"] == 24 and doc["model"]["heads"] == 3
    assert doc["train"]["steps"] == 7 and doc["train"]["lr"] == 0.002


def test_evaluate(tmp_path):
    emb = _embeddings(tmp_path / "e.npz")
    cfg = _toml(tmp_path / "c.toml", "[sharing]\nbudget = 2\nrounds = 4\n[eval]\ntau = 0.3\n")
    out = tmp_path / "m.json"
    args = ["--embeddings", emb, "--config", cfg, "--sharing.rounds", "2", "--policy", "ours"]
    _ok(_run(tmp_path, "evaluate", *args, "--out", out))
    doc = json.loads(out.read_text())
    assert doc["budgets"] == [2, 2] and doc["rounds"] == 2
    assert doc["tau"] == 0.3 and doc["tau_source"] == "config"


def test_sweep(tmp_path):
    emb = _embeddings(tmp_path / "e.npz")
    text = "[sharing]\nrounds = 5\n[eval]\nscale = 7.5\ntau = 0.3\n"
    cfg = _toml(tmp_path / "c.toml", text)
    out = tmp_path / "sw"
    args = ["--embeddings", emb, "--config", cfg, "--sharing.rounds", "2", "--budgets", "1:2"]
    _ok(_run(tmp_path, "sweep", *args, "--policy", "ours", "--no-plot", "--out", out))
    doc = json.loads((out / "sweep.json").read_text())
    c = doc["config"]
    assert (c["rounds"], c["scale"], c["tau_used"]) == (2, 7.5, 0.3)
    assert sorted({r["rounds"] for r in doc["rows"]}) == [1, 2]
    saved = tomllib.loads((out / "config.toml").read_text())
    assert saved["sharing"]["rounds"] == 2 and saved["eval"]["scale"] == 7.5
    # the command's own flags override the config: --rounds 1 beats the file and override
    _ok(_run(tmp_path, "sweep", *args, "--rounds", "1", "--no-plot", "--out", out))
    assert {r["rounds"] for r in json.loads((out / "sweep.json").read_text())["rows"]} == {1}


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """One short simulate run, configured by file and override: (folder, result)."""
    root = tmp_path_factory.mktemp("sim")
    cfg = _toml(root / "c.toml", '[sim]\nscenario = "normal-1"\nseconds = 6.0\n')
    args = ["--config", cfg, "--sim.hz", "5", "--seeds", "1"]
    r = _run(root, "simulate", *args, "--no-progress", "--no-pipeline", "--out", root / "logs")
    return root, r


def test_simulate(simulated):
    root, r = simulated
    _ok(r)
    saved = tomllib.loads((root / "logs" / "config.toml").read_text())["sim"]
    assert (saved["scenario"], saved["seconds"], saved["hz"]) == ("normal-1", 6.0, 5.0)
    (run,) = json.loads((root / "logs" / "summary.json").read_text())["runs"]
    assert run["frames"] == 30 and run["seed"] == 1  # 6 s at 5 Hz


def test_dataset(simulated, tmp_path):
    root, r = simulated
    _ok(r)
    log = root / "logs" / "normal-1_s1.mcap"
    cfg = _toml(
        tmp_path / "c.toml", f'[data]\nslots = 24\nstride = 2\ncache = "{tmp_path / "cache"}"\n'
    )
    args = ["--config", cfg, "--data.window", "3", "--train", log, "--json"]
    doc = json.loads(_ok(_run(tmp_path, "dataset", *args)).stdout)
    assert (doc["config"]["slots"], doc["config"]["stride"], doc["config"]["window"]) == (24, 2, 3)
    assert doc["folder"].startswith(str(tmp_path / "cache"))
