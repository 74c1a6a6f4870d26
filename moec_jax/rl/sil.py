"""Self-imitation of a head's own successes (Oh et al. 2018, "Self-Imitation Learning"): not in the paper.

Issue #43: a new deep-ore expert's PPO sees a success in about one episode of seven, and Eq. 12 uses each
one for three epochs of one update and then forgets it.  SIL keeps the transitions whose discounted Monte
Carlo return is positive (with Eq. 13's reward: those followed by a success within their episode) in a
fixed-capacity buffer and, after every PPO update, takes ``steps`` extra gradient steps on minibatches drawn
from it with Oh et al.'s loss

    L_sil = E[ -log pi(a|s) * (R - V(s))_+ ]  +  beta * E[ 0.5 * (R - V(s))_+^2 ]

(their Eq. 2-4: imitate an action only where its return beat the critic's estimate; the value term pulls V
up to the returns seen).  The returns R are ``ppo.compute_gae``'s advantages with lambda = 1 and every value
0: R_t = r_t + gamma (1 - done_t) R_{t+1} within the rollout, 0 after its last step (with Eq. 13's non-negative
reward a lower bound, so a row kept for R > 0 has a success ahead of it in its own episode).

Static shapes throughout: the buffer is ``capacity`` rows with a count; new rows go in as a ring (oldest
overwritten), so its valid rows are always the first ``min(count, capacity)``.

Head-only PPO only (the experts' mode, Sec. 3.3): a row stores the frozen backbone's features, the
observation (for its action mask) and the action, so replaying it needs no backbone pass.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class SILBuffer:
    """``capacity`` rows: feats (z_o, z_g) and obs pytrees with leaves ``[C, ...]``, action i32 ``[C]``,
    ret f32 ``[C]`` (the discounted return R); count i32: rows ever inserted (valid rows: the first
    ``min(count, C)``); ptr i32: the next row to write."""

    feats: Any
    obs: Any
    action: jax.Array
    ret: jax.Array
    count: jax.Array
    ptr: jax.Array

    @property
    def capacity(self) -> int:
        return self.action.shape[0]

    def size(self) -> jax.Array:
        """i32 valid rows."""
        return jnp.minimum(self.count, self.capacity)


def empty(capacity: int, feats_like, obs_like) -> SILBuffer:
    """A zero buffer of ``capacity`` rows shaped like one row of ``feats_like`` / ``obs_like`` (leaves
    ``[B, ...]``; the leading axis is dropped)."""
    z = lambda t: jax.tree.map(lambda x: jnp.zeros((capacity,) + x.shape[1:], x.dtype), t)
    return SILBuffer(feats=z(feats_like), obs=z(obs_like), action=jnp.zeros((capacity,), jnp.int32),
                     ret=jnp.zeros((capacity,), jnp.float32), count=jnp.int32(0), ptr=jnp.int32(0))


def insert(buf: SILBuffer, feats, obs, action: jax.Array, ret: jax.Array, keep: jax.Array) -> SILBuffer:
    """Write the rows where ``keep`` (bool ``[B]``) into the ring, in order (leaves of feats / obs ``[B, ...]``).

    Row i goes to ``(ptr + rank_i) % capacity`` where rank_i counts the kept rows before it; unkept rows are
    dropped (a scatter with an out-of-range index).  More kept rows than ``capacity`` keep the last ones."""
    C = buf.capacity
    rank = jnp.cumsum(keep.astype(jnp.int32)) - 1
    n = keep.sum().astype(jnp.int32)
    # Rows older than the last C kept ones would be overwritten within this call: drop them (no write order
    # between duplicate scatter indices is defined).
    slot = jnp.where(keep & (rank >= n - C), (buf.ptr + rank) % C, C)

    def put(dst, src):
        return dst.at[slot].set(src, mode="drop")

    return SILBuffer(feats=jax.tree.map(put, buf.feats, feats), obs=jax.tree.map(put, buf.obs, obs),
                     action=put(buf.action, action), ret=put(buf.ret, ret),
                     count=buf.count + n, ptr=(buf.ptr + n) % C)


def sample(buf: SILBuffer, key: jax.Array, batch: int):
    """``batch`` rows drawn uniformly with replacement from the valid ones -> (feats, obs, action, ret, valid
    bool ``[batch]``); all rows invalid while the buffer is empty."""
    n = buf.size()
    idx = jax.random.randint(key, (batch,), 0, jnp.maximum(n, 1))
    take = lambda t: jax.tree.map(lambda x: jnp.take(x, idx, axis=0), t)
    return take(buf.feats), take(buf.obs), buf.action[idx], buf.ret[idx], jnp.broadcast_to(n > 0, (batch,))


def sil_loss(logits: jax.Array, value: jax.Array, action: jax.Array, ret: jax.Array, valid: jax.Array,
             value_coef: float):
    """Oh et al. 2018's self-imitation loss on a minibatch -> (total f32, (policy, value) f32).

    logits ``[B, A]`` (masked), value ``[B]``, action i32 ``[B]``, ret ``[B]`` returns, valid bool ``[B]``.
    policy = -sum(log pi(a|s) * stop_gradient((R - V)_+)) / n, value = 0.5 * sum((R - V)_+^2) / n over the n
    valid rows (0 when none); total = policy + value_coef * value."""
    logp = jnp.take_along_axis(jax.nn.log_softmax(logits, -1), action[:, None], -1)[:, 0]
    gap = jnp.where(valid, jnp.maximum(ret - value, 0.0), 0.0)
    n = jnp.maximum(valid.sum(), 1).astype(jnp.float32)
    policy = -jnp.sum(logp * jax.lax.stop_gradient(gap)) / n
    v = 0.5 * jnp.sum(gap ** 2) / n
    return policy + value_coef * v, (policy, v)
