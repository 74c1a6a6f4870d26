"""Behaviour-cloning refinement (App. A.4) on a tiny flax MLP head."""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from moec_jax import (
    BCBatch, MoECConfig, bc_loss, bc_refine, consolidate, create_memory, get_head, insert, refine_merged,
)

OBS, A, T = 8, 5, 100  # T not a multiple of the minibatch size: exercises padding


class MLPHead(nn.Module):
    @nn.compact
    def __call__(self, x):
        h = nn.tanh(nn.Dense(32)(x))
        return nn.Dense(A)(h), nn.Dense(1)(h)[..., 0]  # (logits, value), like a policy head


HEAD = MLPHead()


def apply_fn(params, obs):
    return HEAD.apply(params, obs["x"])


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(T, OBS)).astype(np.float32)
    teacher = rng.normal(size=(OBS, A))
    actions = np.argmax(x @ teacher, axis=-1).astype(np.int32)
    mask = rng.random((T, A)) < 0.7
    params = HEAD.init(jax.random.PRNGKey(1), jnp.zeros((1, OBS)))
    return params, BCBatch(obs={"x": jnp.asarray(x)}, actions=jnp.asarray(actions),
                           action_mask=jnp.asarray(mask))


@pytest.fixture(scope="module")
def refine():
    cfg = MoECConfig()
    return jax.jit(functools.partial(bc_refine, apply_fn, epochs=cfg.bc_epochs, minibatch_size=16),
                   static_argnames=())


def test_paper_settings_reduce_loss(data, refine):
    params, batch = data
    new, info = refine(params, batch, jax.random.PRNGKey(2), lr=MoECConfig().bc_lr)
    assert info.epoch_loss.shape == (3,)
    assert float(info.final_loss) < float(info.initial_loss)
    assert float(info.epoch_loss[-1]) < float(info.epoch_loss[0])
    assert jax.tree_util.tree_structure(new) == jax.tree_util.tree_structure(params)


def test_larger_lr_learns_the_teacher(data, refine):
    params, batch = data
    new, info = refine(params, batch, jax.random.PRNGKey(3), lr=1e-2)
    assert float(info.final_loss) < 0.7 * float(info.initial_loss)
    logits, _ = HEAD.apply(new, batch.obs["x"])
    masked = jnp.where(batch.action_mask | jax.nn.one_hot(batch.actions, A, dtype=bool), logits, -jnp.inf)
    acc = float((jnp.argmax(masked, -1) == batch.actions).mean())
    assert acc > 0.6


def test_action_mask_and_weight(data):
    params, batch = data
    only_taken = jax.nn.one_hot(batch.actions, A, dtype=bool)
    # all other actions masked out -> the taken action has probability 1 -> loss 0
    assert float(bc_loss(apply_fn, params, batch.obs, batch.actions, only_taken, jnp.ones(T))) < 1e-5
    # zero weight on half the samples == loss over the other half
    w = jnp.asarray(np.arange(T) < T // 2, jnp.float32)
    half = {"x": batch.obs["x"][: T // 2]}
    np.testing.assert_allclose(
        bc_loss(apply_fn, params, batch.obs, batch.actions, batch.action_mask, w),
        bc_loss(apply_fn, params, half, batch.actions[: T // 2], batch.action_mask[: T // 2], jnp.ones(T // 2)),
        rtol=1e-5)


def test_refine_merged_writes_back(data, refine):
    params, batch = data
    cfg = MoECConfig(capacity=4, embed_dim=3, history_len=4)
    mem = create_memory(4, params, 3, 4)
    ins = jax.jit(insert)
    mem, _ = ins(mem, 0, jnp.array([1.0, 0.0, 0.0]), params, 0)
    mem, _ = ins(mem, 0, jnp.array([1.0, 0.05, 0.0]), params, 1)
    mem, rep = jax.jit(consolidate, static_argnums=1)(mem, cfg)
    assert int(rep.count) == 1
    seen = []

    def batch_for_pair(i, j):
        seen.append((i, j))
        return batch

    f = functools.partial(refine, lr=1e-3)
    out, infos = refine_merged(mem, rep, f, batch_for_pair, jax.random.PRNGKey(4))
    assert seen == [(0, 1)] and len(infos) == 1
    before = jax.tree_util.tree_leaves(get_head(mem, 0))
    after = jax.tree_util.tree_leaves(get_head(out, 0))
    assert any(not np.allclose(a, b) for a, b in zip(before, after))
