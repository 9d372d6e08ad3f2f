"""`chunked_vmap(fn, chunk)`: vmap over a large batch as a loop over fixed-size chunks.

A vmapped attention keeps [B, ...] intermediates per op; past a few dozen graphs they
leave the CPU's caches and every op runs from memory (embed throughput fell from
B = 64 to B = 256, issue 13). Looping `lax.map` over chunks of `chunk` graphs keeps
one chunk's working set, inside one compiled program, with the same values as the
plain vmap. Traced code (jit-friendly); the batch size is static.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp


def chunked_vmap(fn: Callable, chunk: int) -> Callable:
    """`jax.vmap(fn)` over the leading axis B of every argument (pytrees), computed as
    ceil(B / chunk) sequential chunks (the last padded by repeating the last entry,
    the padding dropped from the result); B <= chunk, or chunk <= 0, is the plain vmap."""

    def run(*args):
        b = jax.tree.leaves(args)[0].shape[0]
        if chunk <= 0 or b <= chunk:
            return jax.vmap(fn)(*args)
        n = -(-b // chunk)
        pad = n * chunk - b

        def split(a):
            if pad:
                a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)])
            return a.reshape(n, chunk, *a.shape[1:])

        out = jax.lax.map(lambda xs: jax.vmap(fn)(*xs), jax.tree.map(split, args))
        return jax.tree.map(lambda a: a.reshape(n * chunk, *a.shape[2:])[:b], out)

    return run
