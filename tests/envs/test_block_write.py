"""The step's one block write (``env._write_block``): the same worlds as a break and a placement applied
one after the other, and no copy of the blocks array in a compiled rollout."""
from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np

from envs import actions as A, content, env as env_lib
from envs.types import EnvState

NO_WRITE = env_lib.BlockWrite(jnp.zeros((3,), jnp.int32), jnp.uint8(0), jnp.bool_(False))


def _one_write(key, state: EnvState, action) -> EnvState:
    state, mined = env_lib._attack(key, state, action)
    state, placed = env_lib._place(state, action)
    return env_lib._write_block(state, mined, placed)


def _two_writes(key, state: EnvState, action) -> EnvState:
    """The path ``_write_block`` replaced: break, then place on the blocks after the break."""
    state, mined = env_lib._attack(key, state, action)
    state = env_lib._write_block(state, mined, NO_WRITE)
    state, placed = env_lib._place(state, action)
    return env_lib._write_block(state, NO_WRITE, placed)


def test_one_write_equals_break_then_place(jit_reset, jit_step, params):
    """Every action from every state of a random walk with blocks to place: the states are equal leaf for leaf
    (blocks, heightmap, inventory, mobs, mining progress)."""
    inv = params.init_inventory.at[jnp.asarray([content.ITEM[n] for n in ("dirt", "cobblestone", "crafting_table")])].set(5)
    p = params.replace(init_inventory=inv)
    state, _ = jit_reset(jax.random.PRNGKey(0), p)
    states, key = [], jax.random.PRNGKey(1)
    attack_or_place = np.array([A.ATTACK, A.LOOK_DOWN, A.TURN_LEFT, A.FORWARD] + list(range(A.PLACE_START, A.EQUIP_START)))
    for t in range(40):
        key, ka, ks = jax.random.split(key, 3)
        a = int(jax.random.choice(ka, attack_or_place))
        state, _ = jit_step(ks, state, a, p)
        states.append(state)
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *states)
    acts = jnp.arange(A.NUM_ACTIONS)
    keys = jax.random.split(jax.random.PRNGKey(2), len(states))

    def both(k, s):
        each = lambda a: (_one_write(k, s, a), _two_writes(k, s, a))
        return jax.vmap(each)(acts)

    one, two = jax.jit(jax.vmap(both))(keys, batch)
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(one), jax.tree.leaves(two)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=jax.tree_util.keystr(path))
    changed = (np.asarray(one.blocks) != np.asarray(batch.blocks)[:, None]).any(axis=(2, 3, 4))
    assert changed[:, A.ATTACK].any() and changed[:, A.PLACE_START:A.EQUIP_START].any()  # both kinds of write happened


def test_compiled_rollout_does_not_copy_the_blocks(jit_reset, params, sp):
    """A scatter into ``blocks`` is in place only if nothing else reads the old array afterwards; the loop body
    of a vmapped rollout must not copy ``u8[N, X, Y, Z]`` (two copies per step cost two thirds of a step at
    1024 worlds).  One copy outside the loop (of the non-donated argument) is allowed."""
    n = 4
    p = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), params)
    state = jax.vmap(jit_reset, (0, 0))(jax.random.split(jax.random.PRNGKey(0), n), p)[0]

    def rollout(s, key):
        def body(s, k):
            a = jax.random.randint(k, (n,), 0, A.NUM_ACTIONS)
            return jax.vmap(lambda kk, ss, aa, pp: env_lib.step(kk, ss, aa, pp, sp))(jax.random.split(k, n), s, a, p)[0], None
        return jax.lax.scan(body, s, jax.random.split(key, 3))[0]

    hlo = jax.jit(rollout).lower(state, jax.random.PRNGKey(1)).compile().as_text()
    shape = "u8[%d,%s]" % (n, ",".join(str(d) for d in sp.shape))
    copies = [l for l in hlo.splitlines() if re.search(r"= %s\{[0-9,]+\} copy\(" % re.escape(shape), l)]
    assert len(copies) <= 1, copies
