"""API contracts: determinism, vmap == loop, no retracing, properties, auto-reset, tasks."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st_

from envs import VecEnv, actions as A, content, env as env_lib, tasks, batch_params
from envs.describe import describe

KEY = jax.random.PRNGKey(3)
T_SEQ = 48


def tree_equal(a, b):
    """Integer leaves equal exactly, float leaves to float32 rounding (vmap may fuse differently)."""
    def eq(x, y):
        x, y = np.asarray(x), np.asarray(y)
        if np.issubdtype(x.dtype, np.floating):
            return np.allclose(x, y, rtol=1e-6, atol=1e-6)
        return np.array_equal(x, y)
    return all(eq(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_reset_and_step_are_deterministic(jit_reset, jit_step, params):
    s1, _ = jit_reset(KEY, params)
    s2, _ = jit_reset(KEY, params)
    assert tree_equal(s1, s2)
    s3, _ = jit_reset(jax.random.PRNGKey(4), params)
    assert not np.array_equal(s1.blocks, s3.blocks)
    a = jnp.int32(A.FORWARD)
    assert tree_equal(jit_step(KEY, s1, a, params), jit_step(KEY, s2, a, params))


def test_vmapped_step_equals_loop(jit_reset, jit_step, params, sp):
    n = 3
    keys = jax.random.split(KEY, n)
    states = [jit_reset(k, params)[0] for k in keys]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *states)
    acts = jnp.array([A.FORWARD, A.ATTACK, A.action_id("craft_oak_planks")], jnp.int32)
    vstep = jax.jit(jax.vmap(lambda k, s, a: env_lib.step(k, s, a, params, sp)))
    vb, vts = vstep(keys, batch, acts)
    for i in range(n):
        si, tsi = jit_step(keys[i], states[i], acts[i], params)
        assert tree_equal(jax.tree.map(lambda x: x[i], (vb, vts)), (si, tsi))


def test_no_retracing_across_calls(jit_reset, jit_step, params):
    s, _ = jit_reset(KEY, params)
    other = tasks.task_params("iron_pickaxe")  # a different task: same shapes, no retrace
    s, _ = jit_step(KEY, s, jnp.int32(0), params)
    n = jit_step._cache_size()
    for i in range(4):
        s, _ = jit_step(jax.random.PRNGKey(i), s, jnp.int32(i), params if i % 2 else other)
    assert jit_step._cache_size() == n


@settings(max_examples=12, deadline=None)
@given(st_.lists(st_.integers(0, A.NUM_ACTIONS - 1), min_size=T_SEQ, max_size=T_SEQ), st_.integers(0, 2**16))
def test_random_action_sequences_keep_invariants(jit_rollout, jit_reset, params, sp, acts, seed):
    s0, _ = jit_reset(jax.random.PRNGKey(seed), params)
    # Give some items so crafting / placing / equipping paths run too.
    inv = s0.inventory.at[content.ITEM["oak_log"]].set(3).at[content.ITEM["dirt"]].set(2).at[
        content.ITEM["iron_helmet"]].set(1)
    states, ts = jit_rollout(jax.random.PRNGKey(seed + 1), s0.replace(inventory=inv), jnp.asarray(acts, jnp.int32), params)
    assert (np.asarray(states.inventory) >= 0).all(), "inventory never negative"
    for leaf in jax.tree.leaves((states, ts)):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.isfinite(np.asarray(leaf)).all(), "no NaN / inf"
    solid = content.TABLES["blk_solid"]
    blocks, pos = np.asarray(states.blocks), np.asarray(states.pos)
    for t in range(T_SEQ):
        x, y, z = pos[t]
        assert not solid[blocks[t, x, y, z]] and not solid[blocks[t, x, y + 1, z]], f"agent inside a block at t={t}"
    h = np.asarray(states.health)
    assert ((h >= 0) & (h <= 20)).all()


@pytest.fixture(scope="module")
def vec_fns(sp):
    vec = VecEnv(6, sp, num_resets=2)
    return vec, jax.jit(vec.reset), jax.jit(vec.step), jax.jit(vec.step_no_reset)


def test_auto_reset_gives_fresh_worlds_and_leaves_others(vec_fns, params):
    vec, reset, step, step_no_reset = vec_fns
    p = batch_params(params, 6)
    p = p.replace(init_inventory=p.init_inventory.at[3, content.ITEM["stick"]].set(5))  # world 3: another task
    s, _ = reset(KEY, p)
    # Three worlds finish in one step with 2 resets per step: the third takes the overflow path.
    done_mask = np.array([True, False, True, True, False, False])
    s = s.replace(step=jnp.where(jnp.asarray(done_mask), p.max_steps - 1, 0))
    a = jnp.zeros((6,), jnp.int32)
    s2, ts = step(KEY, s, a, p)
    ref, ref_ts = step_no_reset(jax.random.split(KEY)[0], s, a, p)
    assert np.array_equal(np.asarray(ts.truncated), done_mask)
    for i in range(6):
        si = jax.tree.map(lambda x: x[i], s2)
        if done_mask[i]:
            assert int(si.step) == 0 and not np.array_equal(si.blocks, s.blocks[i]), "a fresh world"
            np.testing.assert_array_equal(si.inventory, p.init_inventory[i])  # its own task's inventory
        else:
            assert tree_equal(si, jax.tree.map(lambda x: x[i], ref)), "others untouched"
    assert not np.array_equal(s2.blocks[0], s2.blocks[2]), "two finished worlds get different worlds"


@pytest.mark.slow
def test_full_reset_mode(sp, params):
    vec = VecEnv(4, sp, reset_mode="full")
    p = batch_params(params, 4)
    s, _ = jax.jit(vec.reset)(KEY, p)
    s = s.replace(step=jnp.full((4,), p.max_steps[0] - 1))
    s2, ts = jax.jit(vec.step)(KEY, s, jnp.zeros((4,), jnp.int32), p)
    assert (np.asarray(s2.step) == 0).all() and bool(ts.truncated.all())
    assert len({np.asarray(b).tobytes() for b in s2.blocks}) == 4


def test_vecenv_validates_arguments(sp):
    with pytest.raises(ValueError, match="reset_mode"):
        VecEnv(4, sp, reset_mode="sometimes")
    with pytest.raises(ValueError, match="num_envs"):
        VecEnv(0, sp)


def test_every_task_loads_with_its_initial_inventory(jit_reset):
    assert len(tasks.TASKS) == 77 and len(tasks.BENCHMARK_TASKS) == 73
    data = {t["name"]: t for t in content.DATA["tasks"]}
    keys = [jax.random.PRNGKey(i) for i in range(len(tasks.TASKS))]
    for t, k in zip(tasks.TASKS, keys[:6]):  # reset a few worlds; check all params
        s, _ = jit_reset(k, tasks.task_params(t))
        assert int(np.asarray(s.inventory).sum()) == sum(t.init_inventory.values())
    for t in tasks.TASKS:
        p = tasks.task_params(t)
        want = np.zeros(content.NUM_ITEMS, int)
        for n, c in data[t.name]["initial_inventory"].items():
            want[content.ITEM[n]] = c
        np.testing.assert_array_equal(np.asarray(p.init_inventory), want)
        assert int(p.max_steps) == (1500 if t.horizon == "short" else 12000)
        assert bool(p.require_equip) == (t.group == "Armor")
        assert abs(float(p.biome_probs.sum()) - 1) < 1e-6


def test_unknown_names_list_the_closest():
    with pytest.raises(KeyError, match="iron_pickaxe"):
        tasks.get_task("iron_pikaxe")
    with pytest.raises(KeyError, match="stick"):
        content.item_id("stik")
    with pytest.raises(KeyError, match="craft_stick"):
        A.action_id("craft_stik")
    with pytest.raises(KeyError, match="forest"):
        tasks.task_params("stick", biome="forrest")
    with pytest.raises(KeyError, match="mine"):
        tasks.subgoal_row("mien", "dirt")


def test_subgoal_rows_progress_and_completion(jit_reset, params):
    s0, _ = jit_reset(KEY, params)
    s0 = s0.replace(inventory=jnp.zeros_like(s0.inventory))
    s1 = s0.replace(inventory=s0.inventory.at[content.ITEM["birch_log"]].set(2))
    row = jnp.asarray(tasks.subgoal_row("mine", "logs", 2))
    assert int(tasks.subgoal_progress(s0, s1, row)) == 2 and bool(tasks.subgoal_done(s1, row))
    assert not bool(tasks.subgoal_done(s0, row))
    place = jnp.asarray(tasks.subgoal_row("place", "crafting_table", 1))
    s2 = s0.replace(placed=s0.placed.at[content.PLACEABLE.index("crafting_table")].set(1))
    assert bool(tasks.subgoal_done(s2, place)) and not bool(tasks.subgoal_done(s0, place))
    eq = jnp.asarray(tasks.subgoal_row("equip", "shield"))
    s3 = s0.replace(equipped=s0.equipped.at[2].set(content.ITEM["shield"]))
    assert bool(tasks.subgoal_done(s3, eq))
    flower = jnp.asarray(tasks.SUBGOALS["flower"])
    s4 = s0.replace(inventory=s0.inventory.at[content.ITEM["cornflower"]].set(1))
    assert bool(tasks.subgoal_done(s4, flower))


def test_brax_adapter_through_brax_wrappers(params, sp):
    from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper
    from envs.brax_adapter import BraxVoxelCraft

    benv = BraxVoxelCraft(params, sp)
    env = EpisodeWrapper(VmapWrapper(benv), episode_length=3, action_repeat=1)
    s = jax.jit(env.reset)(jax.random.split(KEY, 2))
    assert s.obs.shape == (2, benv.observation_size)
    step = jax.jit(env.step)
    act = jnp.zeros((2, benv.action_size)).at[:, A.FORWARD].set(1.0)
    for _ in range(3):
        s = step(s, act)
    assert np.asarray(s.done).all() and np.asarray(s.info["truncation"]).all()


def test_describe_mentions_the_essentials(jit_reset, params, sp):
    s, _ = jit_reset(KEY, params)
    text = describe(s, params, sp)
    for word in ("biome:", "inventory:", "health:", "nearby blocks:", "time:", "mobs"):
        assert word in text
