"""`--distributed` training: two processes on this machine agree with one.

Two processes (one CPU device each) meet through `jax.distributed.initialize` at a
localhost coordinator (the CLI's `train.init_distributed`) and train a tiny model on a
tiny synthetic dataset into one shared run folder; a third, single process, the training
command on two host devices (`python -m acoid_jax.train --host-devices 2`), trains the
same run and reports on it. The two processes must end with identical losses and params,
equal to the single process's to float tolerance, and only process 0 may write the run
folder. The whole command (`python -m acoid_jax.train --distributed`, final
report included) is the slow test. Bad flag combinations are user errors (exit 2).
"""

import argparse
import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from acoid_jax import checkpoint, cli, config, data, train

STEPS = 4
CFG = [  # a tiny model, a few steps; train.py's tiny config of tests/test_train.py
    *("--model.in_proj", "16", "--model.width", "16", "--model.heads", "2"),
    *("--model.layers", "1", "--train.batch", "8", "--train.steps", str(STEPS)),
    *("--train.lr", "3e-3", "--train.eval_every", "1000", "--train.max_minutes", "0"),
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _env(devices: int | None, cache) -> dict:
    """The environment of a process with `devices` CPU devices (None: the command's own
    --host-devices decides)."""
    env = dict(os.environ)
    env.update(JAX_PLATFORMS="cpu", ACOID_JAX_CACHE=str(cache))
    env["XLA_FLAGS"] = os.environ.get("ACOID_TEST_XLA_FLAGS", "")  # conftest's, nothing else
    if devices is not None:
        env["XLA_FLAGS"] += f" --xla_force_host_platform_device_count={devices}"
    return env


def _start(cmds, envs) -> list[subprocess.Popen]:
    return [
        subprocess.Popen(c, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for c, e in zip(cmds, envs, strict=True)
    ]


def _wait(procs, timeout=240) -> list[str]:
    """The stdouts of `procs` (each must exit 0); every one is ended on the way out."""
    outs = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=timeout)
            assert p.returncode == 0, err[-3000:]
            outs.append(out)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return outs


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("dist")
    kw = dict(window=3, slots=6, feat_dim=8)
    splits = {
        "train": data.synthetic_pairs(32, seed=0, **kw),
        "val": data.synthetic_pairs(13, seed=1, **kw),  # odd: not a multiple of 2 devices
        "test": data.synthetic_pairs(9, seed=2, **kw),
    }
    dcfg = config.DataConfig(window=3, slots=6, features="appearance")
    data.write_dataset(root / "ds", splits, dcfg, "synthetic")
    return root


# One training process: with n > 1 processes the CLI's init_distributed first, then
# train.train into the run folder `out`; the params it ends with go to `dump` (outside).
SCRIPT = """
import argparse, json, sys
import jax, numpy as np
from acoid_jax import config, data, train
port, pid, n, ds, out, dump, overrides = sys.argv[1:8]
if int(n) > 1:
    train.init_distributed(argparse.Namespace(
        distributed=True, coordinator=f"localhost:{port}", num_processes=int(n),
        process_id=int(pid)))
cfg = config.apply_overrides(config.Config(), json.loads(overrides))
res = train.train(cfg, data.load_split(f"{ds}/train.npz"), None, out, quiet=True)
np.savez(dump, *[np.asarray(x) for x in jax.tree.leaves(res.params)])
print(json.dumps(dict(devices=jax.device_count(), procs=jax.process_count(),
                      losses=[r["loss"] for r in res.history], step=res.step)))
"""


def test_two_processes_agree_with_one(dataset, tmp_path):
    """Two processes of one device each = one process of two devices (the same sharded
    step, so the same per-device batch): identical losses, params to float noise. The one
    process is the training command on two host devices, which also reports on the run
    (its validation and test splits are odd: not a multiple of the devices)."""
    ds, port, overrides = dataset / "ds", _free_port(), json.dumps(CFG)

    def cmd(pid, n, run, dump):
        args = (port, pid, n, ds, tmp_path / run, tmp_path / dump, overrides)
        return [sys.executable, "-c", SCRIPT, *map(str, args)]

    cmds = [cmd(i, 2, "run", f"params{i}.npz") for i in range(2)]
    cmds.append(
        [sys.executable, "-m", "acoid_jax.train", "--data", str(ds), "--out", str(tmp_path / "ref")]
        + [*CFG, "--data.features", "appearance", "--host-devices", "2", "--quiet"]
    )
    envs = [_env(1, dataset / "xla")] * 2 + [_env(None, dataset / "xla")]
    *printed, report = _wait(_start(cmds, envs))
    outs = [json.loads(out.strip().splitlines()[-1]) for out in printed]
    assert [(o["devices"], o["procs"], o["step"]) for o in outs] == [(2, 2, STEPS)] * 2
    assert "devices: 2 x cpu" in report
    assert f"trained {STEPS} steps (done)" in report and "| trained model |" in report
    assert outs[0]["losses"] == outs[1]["losses"]  # the two processes agree exactly
    ref = [json.loads(r) for r in (tmp_path / "ref" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in ref] == list(range(1, STEPS + 1))
    np.testing.assert_allclose(outs[0]["losses"], [r["loss"] for r in ref], rtol=1e-6, atol=1e-7)
    got = [np.load(tmp_path / f) for f in ("params0.npz", "params1.npz")]
    assert len(got[0].files) == len(got[1].files) > 0
    for name in got[0].files:
        np.testing.assert_array_equal(got[0][name], got[1][name])
    # process 0 alone writes the run folder: every step's row once, its checkpoint
    rows = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(r)["step"] for r in rows] == list(range(1, STEPS + 1))
    two, meta = checkpoint.read(tmp_path / "run" / train.CHECKPOINT)
    one, _ = checkpoint.read(tmp_path / "ref" / train.CHECKPOINT)
    assert meta["step"] == STEPS
    params = sorted(k for k in one if k.startswith("params/"))
    assert params and params == sorted(k for k in two if k.startswith("params/"))
    assert len(params) == len(got[0].files)
    for name in params:
        np.testing.assert_allclose(two[name], one[name], rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_cli_two_processes(dataset):
    """The whole command (train, final report) in two processes, and in one over two
    devices: the same report table, one writer. About 3 minutes on the 2-core machine."""
    root, ds = dataset, dataset / "ds"
    port = _free_port()
    dist = ["--distributed", "--coordinator", f"localhost:{port}", "--num-processes", "2"]
    cli_args = [*CFG, "--data.features", "appearance", "--sharing.budget", "2"]
    cli_args += ["--sharing.rounds", "2", "--quiet"]

    def cmd(out):
        return [sys.executable, "-m", "acoid_jax.train", "--data", str(ds), "--out", str(out)]

    cmds = [[*cmd(root / "multi"), *cli_args, *dist, "--process-id", str(i)] for i in range(2)]
    cmds.append([*cmd(root / "single"), *cli_args])
    envs = [_env(1, root / "xla"), _env(1, root / "xla"), _env(2, root / "xla")]
    p0, p1, single = _wait(_start(cmds, envs))
    for out in (p0, p1, single):
        assert "devices: 2 x cpu" in out and f"trained {STEPS} steps (done)" in out, out
    assert _table(p0) == _table(p1) == _table(single)
    rows = (root / "multi" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(r)["step"] for r in rows] == list(range(1, STEPS + 1))
    assert (root / "multi" / "eval.json").is_file()


def _table(stdout: str) -> str:
    """The printed CoID table: from its first Markdown row to the verdict line."""
    lines = stdout.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| policy"))
    end = next(i for i, line in enumerate(lines) if line.startswith("verdict"))
    return "\n".join(lines[start : end + 1])


@pytest.mark.parametrize(
    "flags,msg",
    [
        (dict(coordinator="localhost:1234"), "need --distributed"),
        (dict(distributed=True, num_processes=2), "together"),
        (dict(distributed=True, num_processes=2, process_id=2), "must be in 0..1"),
        (dict(distributed=True, num_processes=0, process_id=0), "must be >= 1"),
        (
            dict(distributed=True, coordinator="localhost", num_processes=1, process_id=0),
            "HOST:PORT",
        ),
        (dict(distributed=True, coordinator="h:0", num_processes=1, process_id=0), "HOST:PORT"),
    ],
)
def test_bad_distributed_flags_are_user_errors(flags, msg):
    args = argparse.Namespace(
        **(dict(distributed=False, coordinator=None, num_processes=None, process_id=None) | flags)
    )
    with pytest.raises(cli.UserError, match=msg):
        train.init_distributed(args)


def test_bad_distributed_flags_exit_2(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("ACOID_JAX_CACHE", "off")  # leave the suite's compile cache alone
    argv = ["--distributed", "--num-processes", "2", "--process-id", "5", "--out", str(tmp_path)]
    assert train.main(argv) == 2
    err = capsys.readouterr().err
    assert "--process-id must be in 0..1" in err and "Traceback" not in err
    assert not any(tmp_path.iterdir())  # nothing written
