"""benchmarks/chunk_schedule.py: its unrolled and independent schedules compute the
library's micro-batched gradient (`stepper.batch_gradient`: the chunks' mean gradient
and loss, their summed aux), on a toy objective whose gradient is known, and its three
steps are built; a schedule it does not know is an error."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from acoid_jax import config
from acoid_jax import stepper as stepper_lib
from benchmarks import chunk_schedule as C


def _objective(params, batch, key=None):
    """Mean over the batch of (w . x_i)^2 / 2 and a count: d/dw = mean x_i (w . x_i)."""
    pred = batch["x"] @ params["w"]
    return jnp.mean(0.5 * pred**2), {"n": jnp.sum(batch["x"][:, 0] > 0)}


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(4)
    return {"w": jnp.asarray(rng.standard_normal(3), jnp.float32)}, {
        "x": jnp.asarray(rng.standard_normal((8, 3)), jnp.float32)
    }


@pytest.mark.parametrize("schedule", ["unrolled", "independent"])
def test_schedules_give_the_library_gradient(case, schedule):
    params, batch = case
    lib = jax.jit(lambda p, b: stepper_lib.batch_gradient(_objective, p, b, None, 2))
    got = jax.jit(lambda p, b: C.chunk_gradient(_objective, p, b, 2, schedule))(params, batch)
    ref = lib(params, batch)
    x, w = np.asarray(batch["x"]), np.asarray(params["w"])
    exact = (x * (x @ w)[:, None]).mean(0)  # 4 chunks of 2: the mean of their means
    np.testing.assert_allclose(got[0]["w"], exact, rtol=1e-5)
    np.testing.assert_allclose(got[0]["w"], ref[0]["w"], rtol=1e-6)
    np.testing.assert_allclose(got[1], np.mean(0.5 * (x @ w) ** 2), rtol=1e-5)
    assert int(got[2]["n"]) == int(ref[2]["n"]) == int(np.sum(x[:, 0] > 0))


def test_every_schedule_has_a_step(monkeypatch):
    monkeypatch.setattr(C.training, "objective", lambda mcfg, tcfg: _objective)
    progs = C.steps(config.ModelConfig(), config.TrainConfig())
    assert tuple(progs) == C.SCHEDULES and all(callable(f) for f in progs.values())


def test_an_unknown_schedule_is_an_error(case):
    with pytest.raises(ValueError, match="schedule"):
        C.chunk_gradient(_objective, *case, 2, "parallel")
