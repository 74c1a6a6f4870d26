"""Behaviour-cloning refinement of merged experts (Sec. 3.4, App. A.4).

After interpolation (Eq. 15 / 24) the merged head pi_m is refined by
behaviour cloning on trajectories from both parents, for E = 3 epochs with
Adam at lr 1e-4 (App. A.4 / B.1). ``bc_refine`` is generic: the head's apply
function comes from the caller (networks are defined elsewhere).
"""

from __future__ import annotations

from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import optax
from flax import struct

from moec_jax.core.consolidation import MergeReport
from moec_jax.core.memory import ExpertMemory, get_head, set_head

PyTree = Any


@struct.dataclass
class BCBatch:
    """Parents' trajectories, T samples.

    obs:         pytree with leaves [T, ...], passed to ``apply_fn`` per minibatch.
    actions:     int32[T] actions the parents took.
    action_mask: bool[T, A] legal actions, or None (all legal). The taken
                 action is always treated as legal.
    weight:      float32[T] per-sample weight (0 = padding), or None (all 1).
    """

    obs: PyTree
    actions: jnp.ndarray
    action_mask: Optional[jnp.ndarray] = None
    weight: Optional[jnp.ndarray] = None


@struct.dataclass
class BCInfo:
    """epoch_loss float32[E] mean minibatch loss per epoch (before each step);
    initial_loss / final_loss float32[] full-batch loss before / after refinement."""

    epoch_loss: jnp.ndarray
    initial_loss: jnp.ndarray
    final_loss: jnp.ndarray


def _logits(apply_fn, params, obs):
    out = apply_fn(params, obs)
    return out[0] if isinstance(out, (tuple, list)) else out


def bc_loss(apply_fn: Callable, params: PyTree, obs: PyTree, actions, action_mask, weight, smoothing: float = 0.0):
    """Weighted cross-entropy of the head's masked logits to the taken actions.

    Args: actions int32[M], action_mask bool[M, A] or None, weight float32[M]; smoothing: label
    smoothing over the legal actions (0 = the paper's plain cross-entropy; the base controller's
    pretraining uses it to keep the policy's entropy off zero, see ``experiments.build.train_base``).
    Returns float32[] sum_m w_m * l_m / max(sum_m w_m, 1e-8) with
    l_m = (1 - smoothing) * (-log pi(a_m | o_m)) + smoothing * mean_{a legal} (-log pi(a | o_m)).
    """
    logits = _logits(apply_fn, params, obs)
    A = logits.shape[-1]
    taken = jax.nn.one_hot(actions, A, dtype=bool)
    if action_mask is not None:
        logits = jnp.where(action_mask | taken, logits, -1e9)
    logp = jax.nn.log_softmax(logits, axis=-1)
    nll = -jnp.sum(jnp.where(taken, logp, 0.0), axis=-1)
    if smoothing:
        legal = jnp.ones_like(taken) if action_mask is None else (action_mask | taken)
        uniform = -jnp.sum(jnp.where(legal, logp, 0.0), -1) / jnp.maximum(legal.sum(-1), 1)
        nll = (1.0 - smoothing) * nll + smoothing * uniform
    return jnp.sum(nll * weight) / jnp.maximum(jnp.sum(weight), 1e-8)


def bc_refine(apply_fn: Callable, params: PyTree, batch: BCBatch, key: jax.Array,
              epochs: int = 3, lr: float = 1e-4, minibatch_size: int = 64):
    """Refine head ``params`` by behaviour cloning on ``batch`` (App. A.4).

    Each epoch shuffles the T samples with a key split from ``key`` and takes
    ceil(T / minibatch_size) Adam steps; the last minibatch is padded with
    zero-weight samples so shapes are static. ``epochs`` and
    ``minibatch_size`` must be static under jit (``functools.partial``), as
    must ``apply_fn``.

    Args:
      apply_fn: (params, obs[M, ...]) -> logits float32[M, A] (or a tuple whose
        first element is the logits, e.g. (logits, value)).
      params: head parameters (one head, no K axis).
      batch: BCBatch with T samples.
      key: PRNG key.
    Returns:
      (params, BCInfo).
    """
    T = batch.actions.shape[0]
    M = minibatch_size
    nb = -(-T // M)
    pad = nb * M - T
    weight = jnp.ones((T,), jnp.float32) if batch.weight is None else batch.weight.astype(jnp.float32)
    opt = optax.adam(lr)

    def full_loss(p):
        return bc_loss(apply_fn, p, batch.obs, batch.actions, batch.action_mask, weight)

    def take(x, idx):
        return jnp.take(x, idx, axis=0)

    def minibatch_step(carry, mb):
        p, opt_state = carry
        idx, w = mb
        obs = jax.tree_util.tree_map(lambda x: take(x, idx), batch.obs)
        mask = None if batch.action_mask is None else take(batch.action_mask, idx)
        loss, grads = jax.value_and_grad(
            lambda q: bc_loss(apply_fn, q, obs, take(batch.actions, idx), mask, w))(p)
        updates, opt_state = opt.update(grads, opt_state, p)
        return (optax.apply_updates(p, updates), opt_state), loss

    def epoch(carry, k):
        perm = jax.random.permutation(k, T)
        idx = jnp.concatenate([perm, jnp.zeros((pad,), perm.dtype)]).reshape(nb, M)
        w = jnp.concatenate([weight[perm], jnp.zeros((pad,), jnp.float32)]).reshape(nb, M)
        carry, losses = jax.lax.scan(minibatch_step, carry, (idx, w))
        return carry, losses.mean()

    initial = full_loss(params)
    (params, _), epoch_loss = jax.lax.scan(
        epoch, (params, opt.init(params)), jax.random.split(key, epochs))
    return params, BCInfo(epoch_loss=epoch_loss, initial_loss=initial, final_loss=full_loss(params))


def refine_merged(memory: ExpertMemory, report: MergeReport,
                  refine_fn: Callable[[PyTree, BCBatch, jax.Array], tuple],
                  batch_for_pair: Callable[[int, int], BCBatch], key: jax.Array):
    """Host loop: BC-refine every merged head of ``report`` in place.

    # WARN: not jittable (Python loop over report.count, host callbacks for data).

    Args:
      refine_fn: (params, batch, key) -> (params, BCInfo), typically
        ``jax.jit(functools.partial(bc_refine, apply_fn, epochs=cfg.bc_epochs,
        lr=cfg.bc_lr, minibatch_size=cfg.bc_minibatch_size))``.
      batch_for_pair: (i, j) -> BCBatch of both parents' trajectories.
    Returns:
      (memory, list of BCInfo, one per merge).
    """
    infos = []
    pairs = jax.device_get(report.pairs)
    for r in range(int(report.count)):
        i, j = int(pairs[r, 0]), int(pairs[r, 1])
        key, sub = jax.random.split(key)
        params, info = refine_fn(get_head(memory, i), batch_for_pair(i, j), sub)
        memory = set_head(memory, i, params)
        infos.append(info)
    return memory, infos
