"""Contexts as data (envs.contexts): each context's worlds have the biome, time and rates it asks for,
checked over a batch of tiny worlds; unknown names fail with the closest valid ones."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import content, contexts, mobs as mobs_lib, tasks
from envs.types import BIOMES

N = 64  # worlds per batch


@pytest.fixture(scope="module")
def batch_reset(jit_reset):
    keys = jax.random.split(jax.random.PRNGKey(3), N)
    return jax.jit(jax.vmap(jit_reset, in_axes=(0, None))), keys


def test_source_is_the_task_own_world_and_every_field_is_applied():
    assert contexts.get_context("source").is_source
    own = tasks.task_params("wooden_pickaxe")
    src = tasks.task_params("wooden_pickaxe", context="source")
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(own), jax.tree.leaves(src)))
    p = tasks.task_params("cooked_beef", context="hostile_night")
    assert int(p.start_time) == contexts.NIGHT_START
    assert float(p.hostile_spawn_rate) == pytest.approx(4 * contexts.HOSTILE_RATE)
    assert np.array_equal(p.biome_probs, own.biome_probs * 0 + tasks.task_params("cooked_beef").biome_probs)
    assert float(tasks.task_params("iron_pickaxe", context="scarce_ores").ore_abundance) == 0.5
    mob = contexts.Context("cows", "two more cows", mobs={"cow": 2})
    assert int(tasks.task_params("cooked_beef", context=mob).task_mobs[content.mob_id("cow")]) == (
        int(tasks.task_params("cooked_beef").task_mobs[content.mob_id("cow")]) + 2)


def test_unknown_context_names_the_closest_ones():
    with pytest.raises(KeyError, match="Closest valid names: night_taiga"):
        tasks.task_params("wooden_pickaxe", context="night_tiaga")
    with pytest.raises(KeyError, match="biome"):
        contexts.Context("x", "bad biome", biomes={"jungle": 1.0})
    with pytest.raises(ValueError, match="both set the biome"):
        tasks.task_params("wooden_pickaxe", biome="plains", context="taiga")
    with pytest.raises(ValueError, match="start_time"):
        contexts.Context("x", "bad time", start_time=5000)


@pytest.mark.parametrize("name", ["source", "night_taiga", "mountains"])
def test_worlds_of_a_context_have_its_biome_and_time(name, batch_reset):
    reset, keys = batch_reset
    ctx = contexts.get_context(name)
    state, _ = reset(keys, tasks.task_params("wooden_pickaxe", context=name))
    biome = np.asarray(state.biome)
    time = np.asarray(state.time)
    assert (time == (ctx.start_time or 0)).all()
    if ctx.biomes is None:  # the task's own: plains or forest, each with probability 1/2
        assert set(biome) <= {BIOMES.index("plains"), BIOMES.index("forest")}
        k = int((biome == BIOMES.index("plains")).sum())
        assert 16 <= k <= 48, k  # binomial(64, 1/2): outside [16, 48] with probability < 1e-4
    else:
        assert (biome == BIOMES.index(next(iter(ctx.biomes)))).all()
    assert len({np.asarray(state.blocks)[i].tobytes() for i in range(N)}) == N  # every world its own


def test_hostile_pressure_spawns_more_mobs_in_the_dark(jit_reset, sp):
    """spawn_hostile over many keys from one dark state: the spawn frequency follows the context's rate."""
    state, _ = jit_reset(jax.random.PRNGKey(0), tasks.task_params("wooden_pickaxe", context="night"))
    state = state.replace(mobs=state.mobs.replace(kind=jnp.zeros_like(state.mobs.kind)))  # every slot free
    keys = jax.random.split(jax.random.PRNGKey(1), 4000)

    def spawned(name):
        p = tasks.task_params("wooden_pickaxe", context=name)
        out = jax.vmap(lambda k: mobs_lib.spawn_hostile(k, state.mobs, state, jnp.bool_(False), p, sp))(keys)
        before = int((np.asarray(state.mobs.kind) > 0).sum())
        return int(((np.asarray(out.kind) > 0).sum(-1) > before).sum())  # keys whose step spawned a mob

    night, hostile = spawned("night"), spawned("hostile_night")
    assert night > 0 and 2.5 <= hostile / night <= 6.5, (night, hostile)  # rates 0.02 and 0.08


def test_scarce_ores_make_fewer_ore_blocks():
    """At the default world size (in tiny worlds every ore sits at its per-world floor of veins)."""
    from envs import worldgen
    from envs.types import StaticEnvParams
    sp = StaticEnvParams()
    gen = jax.jit(jax.vmap(lambda k, a: worldgen.generate(k, jnp.int32(0), a, sp)[0], in_axes=(0, None)))
    keys = jax.random.split(jax.random.PRNGKey(4), 16)
    ores = [content.BLOCK[b] for b in ("coal_ore", "iron_ore", "gold_ore", "redstone_ore", "diamond_ore")]

    def count(name):
        a = tasks.task_params("iron_pickaxe", context=name).ore_abundance
        return float(np.isin(np.asarray(gen(keys, a)), ores).sum(axis=(1, 2, 3)).mean())

    assert count("scarce_ores") < 0.85 * count("source")


def test_the_table_lists_every_context():
    md = contexts.table_markdown()
    assert all(f"`{n}`" in md for n in contexts.NAMES) and len(md.splitlines()) == len(contexts.NAMES) + 2


def test_key_separation_by_hand():
    """experiments.analysis.context_keys.separation: leave-one-out nearest centroids on made-up keys."""
    from experiments.analysis.context_keys import separation
    a = np.array([[1.0, 0.0], [0.9, 0.1], [0.95, -0.05]])
    b = np.array([[0.0, 1.0], [0.1, 0.9], [-0.05, 0.95]])
    r = separation(a / np.linalg.norm(a, axis=1, keepdims=True), b / np.linalg.norm(b, axis=1, keepdims=True))
    assert r["accuracy"] == 1.0 and r["separates"] and r["cos_across"] < 0.2 < 0.9 < r["cos_within"]
    same = separation(a, a.copy())  # one distribution twice: no world is nearer its own side's centroid
    assert same["accuracy"] <= 0.5 and not same["separates"]
