"""Our optimizer: composable gradient transforms over arbitrary pytrees (optax-style).

A gradient transformation is a NamedTuple of two pure functions::

    tx = chain(clip_by_global_norm(1.0), scale_by_adam(), add_decayed_weights(1e-2),
               scale_by_learning_rate(warmup_cosine(1e-4, 500, 20_000)))
    state = tx.init(params)
    updates, state = tx.update(grads, state, params)
    params = apply_updates(params, updates)

`update(updates, state, params) -> (updates, state)` maps the incoming updates (the
gradients, for the first transform) to new ones; `chain` feeds each transform's output
to the next, in order, and its state is the tuple of theirs. Every state is a NamedTuple
of arrays, so it jits, shards and checkpoints exactly like the params.

The transforms:

* `clip_by_global_norm(max_norm)`: scale the whole tree so its global norm is at most
  `max_norm`; stateless.
* `scale_by_adam(b1, b2, eps)`: the Adam direction (Kingma & Ba 2015, Alg. 1), state
  `AdamState(count, mu, nu)`::

      mu_t = b1 mu_{t-1} + (1 - b1) g_t
      nu_t = b2 nu_{t-1} + (1 - b2) g_t^2
      out  = (mu_t / (1 - b1^t)) / (sqrt(nu_t / (1 - b2^t)) + eps)

* `add_decayed_weights(wd, mask)`: `out = u + wd * params` on the leaves `mask` selects
  (decoupled weight decay, Loshchilov & Hutter 2019); by default only weight matrices
  (`ndim >= 2`), not biases, norm scales or attention vectors. `mask=None`
  decays every leaf. Stateless.
* `scale_by_schedule(schedule)`: `out = schedule(count) * u`, count the number of
  earlier updates; state `ScheduleState(count)`. `scale_by_learning_rate(lr)` is the
  same with the sign flipped (descent) and `lr` a number or a schedule.
* `chain(*transforms)`: applies them left to right. Order matters: decay added after
  Adam is decoupled (AdamW); added before, it would pass through the moments (L2).

`adam(lr, b1, b2, eps, weight_decay, clip_norm, decay_mask)`, what train.py and the
baselines use, is the rule of the chain
clip_by_global_norm → scale_by_adam → add_decayed_weights → scale_by_learning_rate::

    update = -lr_t * (mu_t / (1 - b1^t)) / (sqrt(nu_t / (1 - b2^t)) + eps)
             - lr_t * wd * params

with the decay on every leaf unless `decay_mask` says otherwise (as it always was). It
shares the clip, the moment update and the mask with the transforms but writes the last
three steps as one expression, in the rounding order it has always had: the chain
divides before lr multiplies and adds wd * p before scaling, which moves each update by
about one ulp, and training amplifies that into different runs (a 1,000-step MLP
differs from step 10). Its state is `AdamState(count, mu, nu)`, the layout of every
checkpoint so far: `checkpoint.restore` matches leaves by path (opt_state/count,
opt_state/mu/..., opt_state/nu/...), so old run folders still `--resume`. A chain's
state is the tuple of its parts' states (paths opt_state/1/mu/...), not that layout.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

PyTree = Any
Schedule = Callable[[Array], Array]
Mask = Callable[[PyTree], PyTree]  # params -> tree of Python bools, like params


class GradientTransformation(NamedTuple):
    init: Callable[[PyTree], PyTree]  # params -> state
    update: Callable[..., tuple[PyTree, PyTree]]  # (updates, state, params) -> (updates, state)


# The name callers (train.py, baselines, benchmarks) type against.
Optimizer = GradientTransformation


class EmptyState(NamedTuple):
    """State of a stateless transform: no leaves, so nothing in a checkpoint."""


class AdamState(NamedTuple):
    count: Array  # [] int32, number of updates taken
    mu: PyTree  # first moments, like params
    nu: PyTree  # second moments, like params


class ScheduleState(NamedTuple):
    count: Array  # [] int32, number of updates taken (the schedule reads it before +1)


# ----------------------------------------------------------------------------------
# Schedules: step -> learning rate, traced-friendly.


def constant(lr: float) -> Schedule:
    """lr at every step."""
    return lambda step: jnp.asarray(lr, jnp.float32)


def warmup_cosine(peak: float, warmup_steps: int, total_steps: int, final: float = 0.0) -> Schedule:
    """Linear warm-up from 0 to `peak` over `warmup_steps`, then cosine decay to `final`
    at `total_steps` (held there afterwards)."""
    if total_steps <= warmup_steps:
        raise ValueError(f"total_steps ({total_steps}) must exceed warmup_steps ({warmup_steps})")

    def schedule(step):
        step = jnp.asarray(step, jnp.float32)
        warm = peak * step / max(warmup_steps, 1)
        frac = jnp.clip((step - warmup_steps) / (total_steps - warmup_steps), 0.0, 1.0)
        cos = final + 0.5 * (peak - final) * (1.0 + jnp.cos(math.pi * frac))
        return jnp.where(step < warmup_steps, warm, cos).astype(jnp.float32)

    return schedule


def _as_schedule(lr: float | Schedule) -> Schedule:
    return lr if callable(lr) else constant(lr)


# ----------------------------------------------------------------------------------
# Pytree helpers.


def global_norm(tree: PyTree) -> Array:
    """sqrt of the sum of squares of every leaf."""
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in leaves))


def clip_tree_by_global_norm(tree: PyTree, max_norm: float) -> PyTree:
    """Scale `tree` so its global norm is at most `max_norm` (unchanged if below)."""
    norm = global_norm(tree)
    scale = jnp.minimum(1.0, max_norm / jnp.maximum(norm, 1e-12))
    return jax.tree_util.tree_map(lambda x: x * scale.astype(x.dtype), tree)


def apply_updates(params: PyTree, updates: PyTree) -> PyTree:
    """params + updates, leaf by leaf."""
    return jax.tree_util.tree_map(lambda p, u: p + u.astype(p.dtype), params, updates)


def weight_matrices(params: PyTree) -> PyTree:
    """The default decay mask: True on leaves with ndim >= 2 (weights), False on
    vectors and scalars (biases, LayerNorm scales and offsets)."""
    return jax.tree_util.tree_map(lambda p: jnp.ndim(p) >= 2, params)


# ----------------------------------------------------------------------------------
# Transforms.


def identity() -> GradientTransformation:
    """Updates unchanged."""
    return GradientTransformation(lambda params: EmptyState(), lambda u, s, params=None: (u, s))


def chain(*transforms: GradientTransformation) -> GradientTransformation:
    """The transforms applied left to right; state is the tuple of their states."""

    def init(params):
        return tuple(t.init(params) for t in transforms)

    def update(updates, state, params=None):
        if len(state) != len(transforms):
            raise ValueError(f"chain of {len(transforms)} transforms got {len(state)} states")
        new = []
        for t, s in zip(transforms, state, strict=True):
            updates, s = t.update(updates, s, params)
            new.append(s)
        return updates, tuple(new)

    return GradientTransformation(init, update)


def clip_by_global_norm(max_norm: float) -> GradientTransformation:
    """Scale the updates so their global norm (over all leaves) is at most `max_norm`."""

    def update(updates, state, params=None):
        return clip_tree_by_global_norm(updates, max_norm), state

    return GradientTransformation(lambda params: EmptyState(), update)


def _moments(grads: PyTree, state: AdamState, b1: float, b2: float):
    """(AdamState after `grads`, 1 / (1 - b1^t), 1 / (1 - b2^t)): the one definition of
    the moment update, shared by `scale_by_adam` and `adam`."""
    count = state.count + 1
    mu = jax.tree_util.tree_map(lambda m, g: b1 * m + (1 - b1) * g, state.mu, grads)
    nu = jax.tree_util.tree_map(lambda v, g: b2 * v + (1 - b2) * g * g, state.nu, grads)
    t = count.astype(jnp.float32)
    return AdamState(count, mu, nu), 1.0 / (1.0 - b1**t), 1.0 / (1.0 - b2**t)


def scale_by_adam(b1: float = 0.9, b2: float = 0.999, eps: float = 1e-8) -> GradientTransformation:
    """The bias-corrected Adam direction m_hat / (sqrt(v_hat) + eps); see the module
    docstring. State AdamState(count, mu, nu), moments shaped like the params."""

    def init(params):
        zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
        return AdamState(jnp.zeros((), jnp.int32), zeros, zeros)

    def update(updates, state, params=None):
        new, mu_scale, nu_scale = _moments(updates, state, b1, b2)
        out = jax.tree_util.tree_map(
            lambda m, v: (m * mu_scale) / (jnp.sqrt(v * nu_scale) + eps), new.mu, new.nu
        )
        return out, new

    return GradientTransformation(init, update)


def _decay_selection(mask: PyTree | Mask | None, params: PyTree) -> PyTree:
    """A tree of Python bools like params: which leaves decay (None: all, False: none)."""
    if mask is None or mask is False:
        return jax.tree_util.tree_map(lambda p: mask is None, params)
    sel = mask(params) if callable(mask) else mask
    for leaf in jax.tree_util.tree_leaves(sel):
        # A traced or array mask would need a multiply by zero (and a Python `if`
        # cannot read it); masks are structure, known when the step is traced.
        if not isinstance(leaf, bool | np.bool_):
            raise TypeError(f"decay mask leaves must be Python bools, got {type(leaf).__name__}")
    return sel


def add_decayed_weights(
    weight_decay: float, mask: PyTree | Mask | None = weight_matrices
) -> GradientTransformation:
    """u + weight_decay * params on the leaves `mask` selects, u itself elsewhere.

    mask: a tree of Python bools like params, or a function params -> such a tree; by
    default `weight_matrices` (ndim >= 2: not biases, norm scales, attention vectors).
    None: every leaf. Unselected leaves are passed through, not multiplied by zero.
    """

    def update(updates, state, params=None):
        if not weight_decay:
            return updates, state
        if params is None:
            raise ValueError("add_decayed_weights needs params: update(updates, state, params)")
        sel = _decay_selection(mask, params)
        out = jax.tree_util.tree_map(
            lambda u, p, d: u + weight_decay * p if d else u, updates, params, sel
        )
        return out, state

    return GradientTransformation(lambda params: EmptyState(), update)


def scale_by_schedule(schedule: Schedule) -> GradientTransformation:
    """schedule(count) * u, count = number of earlier updates (0 at the first)."""

    def init(params):
        return ScheduleState(jnp.zeros((), jnp.int32))

    def update(updates, state, params=None):
        rate = schedule(state.count)
        # The rate in the updates' dtype, so a bf16 tree stays bf16 (as in optax).
        out = jax.tree_util.tree_map(lambda u: jnp.asarray(rate, u.dtype) * u, updates)
        return out, ScheduleState(state.count + 1)

    return GradientTransformation(init, update)


def scale_by_learning_rate(lr: float | Schedule) -> GradientTransformation:
    """-lr_t * u: the descent step; lr a number or a schedule of the step count."""
    schedule = _as_schedule(lr)
    return scale_by_schedule(lambda step: -schedule(step))


# ----------------------------------------------------------------------------------
# Adam: the chain's rule in one function, with the bits every run so far was made with.


def adam(
    lr: float | Schedule = 1e-4,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
    weight_decay: float = 0.0,
    clip_norm: float | None = None,
    decay_mask: PyTree | Mask | None = None,
) -> Optimizer:
    """Adam; with weight_decay > 0 it is AdamW (decay decoupled from the moments).

    The rule of chain(clip_by_global_norm(clip_norm), scale_by_adam(b1, b2, eps),
    add_decayed_weights(weight_decay, decay_mask), scale_by_learning_rate(lr)), in
    that order, with the same pieces (`clip_tree_by_global_norm`, `_moments`,
    `_decay_selection`), but the last three steps fused in one expression per leaf:
    ``-lr * m_hat / d - (lr * wd) * p``. The chain computes ``-lr * (m_hat / d + wd * p)``,
    the same number rounded differently (about one ulp of an update, every step), and
    training amplifies that: every run made before the transforms (Table I, Fig. 4)
    was made with these bits, so `adam` keeps them (tests/test_optim.py holds the old
    rule and checks it bitwise).

    clip_norm: clip the gradients to this global norm before the moments see them.
    decay_mask: which leaves decay; None (the default, as before the transforms) means
    every leaf, `weight_matrices` only those with ndim >= 2.
    State: AdamState(count, mu, nu), the layout of every checkpoint so far.
    """
    schedule = _as_schedule(lr)

    def update(grads: PyTree, state: AdamState, params: PyTree) -> tuple[PyTree, AdamState]:
        if clip_norm is not None:
            grads = clip_tree_by_global_norm(grads, clip_norm)
        new, mu_scale, nu_scale = _moments(grads, state, b1, b2)
        rate = schedule(state.count)
        decay = _decay_selection(decay_mask if weight_decay else False, params)

        def step(m, v, p, d):
            u = -rate * (m * mu_scale) / (jnp.sqrt(v * nu_scale) + eps)
            if d:
                u = u - rate * weight_decay * p
            return u.astype(p.dtype)

        updates = jax.tree_util.tree_map(step, new.mu, new.nu, params, decay)
        return updates, new

    return GradientTransformation(scale_by_adam(b1, b2, eps).init, update)


def adamw(lr: float | Schedule = 1e-4, weight_decay: float = 1e-2, **kw) -> Optimizer:
    """Adam with decoupled weight decay."""
    return adam(lr, weight_decay=weight_decay, **kw)
