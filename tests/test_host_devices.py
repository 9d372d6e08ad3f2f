"""--host-devices: the CPU split into N JAX devices (cli.use_host_devices). The training
command on two host devices runs in tests/test_distributed.py, as the one process that
two processes of one device each must agree with."""

import jax.numpy as jnp
import pytest

from acoid_jax import cli, train


def test_zero_host_devices_is_a_user_error(capsys, monkeypatch):
    monkeypatch.setenv("ACOID_JAX_CACHE", "off")  # leave the suite's compile cache alone
    assert train.main(["--host-devices", "0"]) == 2
    err = capsys.readouterr().err
    assert "--host-devices 0: expected a count >= 1" in err and "Traceback" not in err


def test_host_devices_after_jax_started_is_a_user_error():
    cli.use_host_devices(None)  # no-op
    jnp.ones(2).block_until_ready()  # JAX's devices now exist in this process
    with pytest.raises(cli.UserError, match="already started its devices"):
        cli.use_host_devices(2)
