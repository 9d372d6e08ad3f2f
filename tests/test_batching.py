"""The one padding rule of the host loops (acoid_jax.batching)."""

import numpy as np
import pytest

from acoid_jax.batching import padded_chunks


@pytest.mark.parametrize(("n", "batch"), [(1, 1), (1, 4), (5, 2), (8, 4), (9, 4)])
def test_chunks_cover_every_pair_once_with_a_fixed_shape(n, batch):
    chunks = list(padded_chunks(n, batch))
    assert all(c.index.shape == c.real.shape == (batch,) for c in chunks)
    real = np.concatenate([c.index[c.real] for c in chunks])
    np.testing.assert_array_equal(real, np.arange(n))
    pad = np.concatenate([c.index[~c.real] for c in chunks])
    assert np.all(pad == n - 1)  # padding repeats the last pair: a valid input
    assert len(chunks) == -(-n // batch)


@pytest.mark.parametrize(("n", "batch"), [(0, 4), (3, 0)])
def test_bad_sizes_are_refused(n, batch):
    with pytest.raises(ValueError, match="need n >= 1"):
        list(padded_chunks(n, batch))


def test_trace_counters_count_traces_not_calls():
    import jax
    import jax.numpy as jnp

    from acoid_jax import tracing

    key = ("test-program", object())
    f = jax.jit(lambda x: (tracing.count(key), x + 1)[1])
    for _ in range(3):
        f(jnp.ones(3))
    assert tracing.traces(key) == 1
    f(jnp.ones(4))  # a new shape: one more trace
    assert tracing.traces(key) == 2 and tracing.total("test-program") >= 2
