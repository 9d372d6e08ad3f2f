"""--host-devices: the CPU split into N JAX devices (cli.use_host_devices)."""

import jax.numpy as jnp
import pytest

from acoid_jax import cli, data
from acoid_jax import config as C
from tests.test_train import TINY
from tests.test_train import run_cli as run_train


def test_train_cli_runs_on_two_host_devices(tmp_path):
    kw = dict(window=3, slots=6, feat_dim=8)
    splits = {"train": data.synthetic_pairs(32, seed=0, **kw)}
    splits |= {"val": data.synthetic_pairs(13, seed=1, **kw)}  # odd: not a multiple of 2
    splits |= {"test": data.synthetic_pairs(9, seed=2, **kw)}
    dcfg = C.DataConfig(window=3, slots=6, features="appearance")
    data.write_dataset(tmp_path / "ds", splits, dcfg, "synthetic")
    args = ["--data", str(tmp_path / "ds"), "--out", str(tmp_path / "run"), "--quiet"]
    args += ["--data.features", "appearance"]
    out = run_train(*args, "--host-devices", "2", *TINY, "--train.steps", "3")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "devices: 2 x cpu" in out.stdout
    assert "trained 3 steps (done)" in out.stdout and "| trained model |" in out.stdout


def test_zero_host_devices_is_a_user_error():
    out = run_train("--host-devices", "0")
    assert out.returncode == 2 and "--host-devices 0: expected a count >= 1" in out.stderr
    assert "Traceback" not in out.stderr


def test_host_devices_after_jax_started_is_a_user_error():
    cli.use_host_devices(None)  # no-op
    jnp.ones(2).block_until_ready()  # JAX's devices now exist in this process
    with pytest.raises(cli.UserError, match="already started its devices"):
        cli.use_host_devices(2)
