"""Bad input on the command line: one ``error:`` line, exit 2, no traceback, nothing written.

Every cause of issue 14 fails before any simulation or JAX compile: each is checked by
the command's `main` in this process, and a few of them in a subprocess too (the exit
status and stderr a user sees; starting one costs about 3 s of importing JAX). Then
resume: a failed ``--resume`` keeps the run's config.toml, and metrics.jsonl has each
step once after a run is resumed from an earlier checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys

import pytest

from acoid_jax import config as C
from acoid_jax import data, train

TINY = ["--model.in_proj", "16", "--model.width", "16", "--model.heads", "2"]
TINY += ["--model.layers", "1", "--train.batch", "8", "--train.eval_every", "1000"]
TINY += ["--data.window", "3", "--data.slots", "6"]


def run_cli(module, *args, cwd):
    env = {**os.environ, "ACOID_JAX_CACHE": "off", "JAX_PLATFORMS": "cpu"}
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=180,
    )


def run_main(main, *args, cwd, capsys, monkeypatch):
    """`main(args)` in this process, run from `cwd`, as the CompletedProcess of a subprocess."""
    monkeypatch.chdir(cwd)
    code = main(list(args))
    got = capsys.readouterr()
    return subprocess.CompletedProcess(args, code, got.out, got.err)


def tree_digest(folder) -> dict:
    """{relative path: sha256} of every file under `folder` (its state, to compare)."""
    out = {}
    for root, _dirs, files in os.walk(folder):
        for name in files:
            p = os.path.join(root, name)
            with open(p, "rb") as f:
                out[os.path.relpath(p, folder)] = hashlib.sha256(f.read()).hexdigest()
    return out


def assert_user_error(res, needle):
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert needle in lines[0], (needle, lines[0])


@pytest.fixture
def run_dir(tmp_path):
    """A run folder as a finished run leaves it (its files must stay untouched)."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.toml").write_text(C.dumps(C.apply_overrides(C.Config(), TINY)))
    (run / "metrics.jsonl").write_text('{"step": 1, "loss": 1.0}\n')
    return run


CAUSES = [  # (args, what the one line must say)
    (["--sim.hz", "0"], "sim.hz"),
    (["--sim.seconds", "0"], "sim.seconds"),
    (["--sim.seconds", "-1"], "sim.seconds"),
    (["--sim.scenario", "nosuch"], "unknown scenario 'nosuch'"),
    (["--sim.net", "/missing.net.xml"], "network file not found: /missing.net.xml"),
    (["--sim.net", "city.osm"], "sim.net"),
    (["--data.stride", "0"], "data.stride"),
    (["--train.checkpoint_every", "0"], "train.checkpoint_every"),
    (["--train.eval_every", "0"], "train.eval_every"),
    (["--sharing.budget", "40"], "sharing.budget"),
    (["--sharing.lam", "1.5"], "sharing.lam"),
    (["--model.pool_ratio", "0"], "model.pool_ratio"),
    (["--config", "FOLDER"], "is a folder"),
    (["--config", "BINARY"], "not a text file"),
    (["--config", "missing.toml"], "not found"),
]


def _expand(args, tmp_path):
    (tmp_path / "folder").mkdir(exist_ok=True)
    (tmp_path / "binary").write_bytes(bytes(range(256)) * 4)
    names = {"FOLDER": str(tmp_path / "folder"), "BINARY": str(tmp_path / "binary")}
    return [names.get(a, a) for a in args]


@pytest.mark.parametrize("args, needle", CAUSES, ids=[" ".join(a) for a, _ in CAUSES])
def test_train_cli_bad_input(args, needle, tmp_path, run_dir, capsys, monkeypatch):
    args = _expand(args, tmp_path)
    before = tree_digest(tmp_path)
    res = run_main(train.main, "--out", str(run_dir), *args, cwd=tmp_path, capsys=capsys,
                   monkeypatch=monkeypatch)  # fmt: skip
    assert_user_error(res, needle)
    assert tree_digest(tmp_path) == before  # no run folder, log or cache touched


IN_A_PROCESS = [CAUSES[0], CAUSES[4], CAUSES[13]]  # a config rule, check_sim, --config


@pytest.mark.parametrize("args, needle", IN_A_PROCESS, ids=[" ".join(a) for a, _ in IN_A_PROCESS])
def test_train_cli_bad_input_in_a_process(args, needle, tmp_path, run_dir):
    args = _expand(args, tmp_path)
    before = tree_digest(tmp_path)
    res = run_cli("acoid_jax.train", "--out", str(run_dir), *args, cwd=tmp_path)
    assert_user_error(res, needle)
    assert tree_digest(tmp_path) == before


@pytest.mark.parametrize("args, needle", CAUSES[:4] + CAUSES[6:8] + CAUSES[-3:-1])
def test_config_cli_bad_input(args, needle, tmp_path, capsys, monkeypatch):
    # in this process: tests/test_config.py runs `python -m acoid_jax.config` itself
    res = run_main(C.main, *_expand(args, tmp_path), cwd=tmp_path, capsys=capsys,
                   monkeypatch=monkeypatch)  # fmt: skip
    assert_user_error(res, needle)


def test_train_out_below_a_file(tmp_path):
    (tmp_path / "afile").write_text("x")
    before = tree_digest(tmp_path)
    res = run_cli("acoid_jax.train", "--out", str(tmp_path / "afile" / "run"), cwd=tmp_path)
    assert_user_error(res, "not a folder")
    res = run_cli("acoid_jax.train", "--out", str(tmp_path / "afile"), cwd=tmp_path)
    assert_user_error(res, "not a folder")
    assert tree_digest(tmp_path) == before


def test_train_on_a_corrupt_log(tmp_path, run_dir):
    """A bit flip in the metadata record's "appearance_dim" (the KeyError of issue 14)."""
    from _tiny import TINY_SCENE

    from acoid_jax.sim import run_scenario

    summary = run_scenario(TINY_SCENE, 1.0, 0, str(tmp_path / "sim"), scene_hz=0)
    blob = bytearray(open(summary["path"], "rb").read())
    blob[blob.index(b'"appearance_dim"') + 3] ^= 1
    args = ["--sim.logs", str(tmp_path / "logs"), "--sim.seconds", "1", *TINY]
    args += ["--data.cache", str(tmp_path / "cache")]
    cfg = C.apply_overrides(train.default_config(), args)
    (tmp_path / "logs").mkdir()
    for seed in (*cfg.data.train_seeds, *cfg.data.val_seeds, *cfg.data.test_seeds):
        data.log_path(cfg, seed).write_bytes(bytes(blob))
    before = tree_digest(tmp_path)
    res = run_cli("acoid_jax.train", "--out", str(run_dir), *args, cwd=tmp_path)
    assert_user_error(res, "corrupt MCAP log (data section CRC mismatch")
    assert tree_digest(tmp_path) == before


# ----------------------------------------------------------------------------------
# Resume.


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds")
    kw = dict(window=3, slots=6, seed=0)
    for name, feat in (("ds8", 8), ("ds10", 10)):
        splits = {
            s: data.synthetic_pairs(16, feat_dim=feat, **kw) for s in ("train", "val", "test")
        }
        data.write_dataset(root / name, splits, C.DataConfig(window=3, slots=6), "synthetic")
    return root


def test_failed_resume_keeps_the_run_folder(datasets, tmp_path):
    cfg = C.apply_overrides(C.Config(), [*TINY, "--train.steps", "2"])
    run = tmp_path / "run"
    tr = data.load_split(datasets / "ds8" / "train.npz")
    train.train(cfg, tr, None, run, quiet=True)
    (run / "config.toml").write_text(C.dumps(cfg))
    before = tree_digest(run)
    base = ["--out", str(run), "--resume", *TINY, "--train.steps", "4"]
    for extra, needle in (
        (["--data", str(datasets / "ds8"), "--model.width", "32"], "another [model] config"),
        (["--data", str(datasets / "ds10")], "trained on 8 features per node"),
        (["--data", str(datasets / "ds8"), "--train.steps", "0"], "train.steps"),
    ):
        res = run_cli("acoid_jax.train", *base, *extra, cwd=tmp_path)
        assert_user_error(res, needle)
        assert tree_digest(run) == before, extra
    # a resume whose input is good still works and continues from step 2
    res = train.train(cfg, tr, None, run, quiet=True, resume=True, steps=4)
    assert res.step == 4 and C.load(run / "config.toml") == cfg


def test_metrics_have_each_step_once_after_resume(datasets, tmp_path):
    """Checkpoint at 3, rows to 6 written (then 'killed'), resumed from 3 up to 8."""
    cfg = C.apply_overrides(C.Config(), [*TINY, "--train.steps", "8"])
    tr = data.load_split(datasets / "ds8" / "train.npz")
    run = tmp_path / "run"
    train.train(cfg, tr, None, run, quiet=True, steps=3)
    shutil.copy(run / train.CHECKPOINT, tmp_path / "at3.npz")
    train.train(cfg, tr, None, run, quiet=True, resume=True, steps=6)
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"step": 7, "lo')  # the torn row of a kill mid-write
    shutil.copy(tmp_path / "at3.npz", run / train.CHECKPOINT)  # the last checkpoint: 3
    res = train.train(cfg, tr, None, run, quiet=True, resume=True)
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert res.step == 8 and steps == list(range(1, 9)), steps


def test_metrics_have_each_step_once_after_a_real_kill_9(datasets, tmp_path):
    """A training process killed with SIGKILL after its first checkpoints, then resumed:
    every step appears once in metrics.jsonl, and the resumed run reaches the same
    parameters as one that was never interrupted."""
    import signal
    import textwrap
    import time

    import numpy as np

    from acoid_jax import checkpoint

    run, ds = tmp_path / "run", datasets / "ds8"
    args = [*TINY, "--train.steps", "100000", "--train.checkpoint_every", "3"]
    script = textwrap.dedent(
        f"""
        from acoid_jax import config as C, data, train
        cfg = C.apply_overrides(C.Config(), {args!r})
        train.train(cfg, data.load_split({str(ds / "train.npz")!r}), None, {str(run)!r},
                    quiet=True)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=tmp_path)
    metrics = run / "metrics.jsonl"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:  # wait for a checkpoint and some rows past it
        if (run / train.CHECKPOINT).is_file() and metrics.is_file():
            if len(metrics.read_text().splitlines()) >= 8:
                break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    _, meta = checkpoint.read(run / train.CHECKPOINT)
    at = int(meta["step"])
    assert at >= 3 and at % 3 == 0
    cfg = C.apply_overrides(C.Config(), [*TINY, "--train.steps", str(at + 4)])
    tr = data.load_split(ds / "train.npz")
    res = train.train(cfg, tr, None, run, quiet=True, resume=True)
    steps = [json.loads(line)["step"] for line in metrics.read_text().splitlines()]
    assert steps == list(range(1, at + 5)), (at, steps)
    straight = train.train(cfg, tr, None, tmp_path / "straight", quiet=True)
    for a, b in zip(jax_leaves(res.params), jax_leaves(straight.params), strict=True):
        np.testing.assert_array_equal(a, b)


def jax_leaves(tree):
    import jax
    import numpy as np

    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]
