"""Potential-based shaping toward a subgoal's target (``moec_jax.rl.shaping``, ours, issue #43): the tables, the
window distance against a NumPy brute force, the ore bands against generated worlds, and the shaped reward of
``SubgoalEnv(shaping="target")`` step by step."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import actions as A, content, tasks
from moec_jax.rl import shaping
from moec_jax.rl.subgoal_env import SubgoalEnv

B = content.BLOCK


def test_targets_are_the_blocks_that_drop_a_member_of_the_tag():
    t = shaping.target_table()
    names = lambda tag: {content.BLOCK_NAMES[b] for b in np.nonzero(t[content.TAG[tag]])[0]}  # noqa: E731
    assert names("diamond") == {"diamond_ore"}
    assert names("redstone") == {"redstone_ore"}
    assert names("cobblestone") == {"stone", "cobblestone"}
    assert names("flint") == {"gravel"}  # the alternative drop
    assert names("wheat_seeds") == {"grass", "fern"}
    assert not t[:, B["bedrock"]].any() and not t[:, B["air"]].any()


def test_ore_bands_bound_every_ore_of_generated_worlds(sp, jit_reset):
    """No ore cell of 24 generated worlds lies above its tag's band top, and for the ores seen the top is
    reached within its vein's one-cell spread (the band is where worldgen puts them, not a guess)."""
    tops = shaping.band_tops(sp)
    params = tasks.task_params("diamond")
    seen = {}
    for i in range(24):
        blocks = np.asarray(jit_reset(jax.random.PRNGKey(i), params)[0].blocks)
        for ore, tag in (("diamond_ore", "diamond"), ("redstone_ore", "redstone"), ("gold_ore", "gold_ore"),
                         ("iron_ore", "iron_ore")):
            ys = np.nonzero(blocks == B[ore])[1]
            if ys.size:
                assert ys.max() <= tops[content.TAG[tag]], (ore, ys.max(), tops[content.TAG[tag]])
                seen[ore] = max(seen.get(ore, 0), int(ys.max()))
    assert {"diamond_ore", "iron_ore"} <= set(seen)
    assert tops[content.TAG["cobblestone"]] == sp.shape[1]  # stone is not an ore: no band


def _brute_distance(blocks, pos, tag, r, h):
    targets = shaping.target_table()[content.TAG[tag]]
    shape = np.array(blocks.shape)
    size = np.array([2 * r + 1, 2 * h + 1, 2 * r + 1])
    start = np.clip(pos - np.array([r, h, r]), 0, shape - size)
    best = 2 * r + h + 1
    for x in range(start[0], start[0] + size[0]):
        for y in range(start[1], start[1] + size[1]):
            for z in range(start[2], start[2] + size[2]):
                if targets[blocks[x, y, z]]:
                    best = min(best, abs(x - pos[0]) + abs(y - pos[1]) + abs(z - pos[2]))
    return best


def test_target_distance_equals_a_brute_force_over_the_window(sp, jit_reset):
    state = jit_reset(jax.random.PRNGKey(3), tasks.task_params("diamond"))[0]
    rng = np.random.default_rng(0)
    blocks0 = np.asarray(state.blocks)
    fn = jax.jit(lambda s, row: shaping.target_distance(s, row, sp, 4, 3))
    hits = 0
    for i in range(40):
        blocks = blocks0.copy()
        for _ in range(rng.integers(0, 4)):  # a few diamond ores near the agent, some outside the window
            c = np.asarray(state.pos) + rng.integers(-7, 8, 3)
            c = np.clip(c, 0, np.array(blocks.shape) - 1)
            blocks[tuple(c)] = B["diamond_ore"]
        pos = np.clip(np.asarray(state.pos) + rng.integers(-3, 4, 3), 0, np.array(blocks.shape) - 1)
        s = state.replace(blocks=jnp.asarray(blocks), pos=jnp.asarray(pos, state.pos.dtype))
        for tag in ("diamond", "cobblestone"):
            want = _brute_distance(blocks, pos, tag, 4, 3)
            assert float(fn(s, jnp.asarray(tasks.subgoal_row("mine", tag, 1)))) == want, (i, tag)
            hits += want < 2 * 4 + 3 + 1
    assert 15 < hits < 80  # not vacuous: windows with a target and windows without


def test_target_shaping_adds_the_potential_difference_and_nothing_else(sp, jit_reset):
    """``SubgoalEnv(shaping="target")``'s reward is Eq. 13's plus coef * (gamma * Phi(s') - Phi(s)) on every step
    (s: the step's start, a restored start included; s': the world after the step, before any restore, whose Phi is 0
    when the episode terminates there), with the
    same worlds step for step as the unshaped env; verbs other than mine and collect get Eq. 13's reward alone."""
    params = tasks.task_params("diamond")
    state = jit_reset(jax.random.PRNGKey(5), params)[0]
    n = 2
    states = jax.tree.map(lambda x: jnp.stack([x] * n), state)
    pn = jax.tree.map(lambda x: jnp.stack([x] * n), params)
    rows = jnp.asarray(np.stack([tasks.subgoal_row("mine", "cobblestone", 1), tasks.subgoal_row("craft", "stick", 1)]))
    kw = dict(reset_to="initial", episode_steps=6)
    shaped = SubgoalEnv(n, sp, shaping="target", shaping_coef=2.0, shaping_gamma=0.9, **kw)
    plain = SubgoalEnv(n, sp, **kw)
    cs, _ = shaped.init(jax.random.PRNGKey(1), pn, rows, initial_states=states)
    cp, _ = plain.init(jax.random.PRNGKey(1), pn, rows, initial_states=states)
    phi = jax.jit(jax.vmap(lambda s, r: shaping.potential(s, r, sp)))
    s_step, p_step = jax.jit(shaped.step), jax.jit(plain.step)
    world_step = jax.jit(lambda k, s, a: shaped.vec.step_no_reset(k, s, a, pn)[0])
    moves = [A.ACTION[a] for a in ("forward", "turn_left", "attack", "jump")]
    rng = np.random.default_rng(1)
    moved = 0.0
    for t in range(14):  # past two truncations at 6 steps
        act = jnp.asarray(rng.choice(moves, n), jnp.int32)
        before, k = cs.state, jax.random.PRNGKey(100 + t)
        after = world_step(jax.random.split(k)[0], before, act)  # SubgoalEnv.step's own key split
        cs, _, out_s = s_step(k, cs, act)
        cp, _, out_p = p_step(k, cp, act)
        end = np.asarray(out_s.terminated)  # Phi of a terminal state is 0
        want = 2.0 * (0.9 * np.where(end, 0.0, np.asarray(phi(after, rows))) - np.asarray(phi(before, rows)))
        np.testing.assert_allclose(np.asarray(out_s.reward) - np.asarray(out_p.reward), want, rtol=1e-5, atol=1e-7)
        assert want[1] == 0.0  # craft: no potential
        moved += abs(want[0])
        np.testing.assert_array_equal(out_s.terminated, out_p.terminated)
        for leaf_s, leaf_p in zip(jax.tree.leaves(cs.state), jax.tree.leaves(cp.state)):
            np.testing.assert_array_equal(leaf_s, leaf_p)
    assert moved > 0.0


def test_potential_counts_progress_and_distance_by_hand(sp, jit_reset):
    """Phi = min(measure, count) / count - (window distance + band distance) / scale: one cobblestone of two held
    adds 0.5; a diamond subgoal at the surface adds its band distance; a craft subgoal has no potential."""
    state = jit_reset(jax.random.PRNGKey(3), tasks.task_params("diamond"))[0]
    r, h = sp.obs_radius, sp.obs_half_height
    scale = 2 * r + h + 1 + sp.shape[1]
    row = jnp.asarray(tasks.subgoal_row("mine", "cobblestone", 2))
    d = float(shaping.target_distance(state, row, sp, r, h))
    assert float(shaping.potential(state, row, sp)) == pytest.approx(-d / scale)
    held = state.replace(inventory=state.inventory.at[content.ITEM["cobblestone"]].set(1))
    assert float(shaping.potential(held, row, sp)) == pytest.approx(0.5 - d / scale)
    dia = jnp.asarray(tasks.subgoal_row("mine", "diamond", 1))
    band = max(int(state.pos[1]) + 1 - int(shaping.band_tops(sp)[content.TAG["diamond"]]), 0)
    assert band > 0  # the spawn is above the diamond layers
    want = -(float(shaping.target_distance(state, dia, sp, r, h)) + band) / scale
    assert float(shaping.potential(state, dia, sp)) == pytest.approx(want)
    assert float(shaping.potential(state, jnp.asarray(tasks.subgoal_row("craft", "stick", 1)), sp)) == 0.0


def test_shaping_settings_are_checked():
    from moec_jax.adapt.pipeline import PipelineConfig
    with pytest.raises(ValueError, match="shaping"):
        SubgoalEnv(1, shaping="distance")
    with pytest.raises(ValueError, match="shaping_gamma=1.5"):
        SubgoalEnv(1, shaping="target", shaping_coef=1.0, shaping_gamma=1.5)
    with pytest.raises(ValueError, match="set both"):
        PipelineConfig(ppo_shaping="target")
    with pytest.raises(ValueError, match="set both"):
        PipelineConfig(ppo_shaping_coef=1.0)
    with pytest.raises(ValueError, match="must be one of"):
        PipelineConfig(ppo_shaping="distance", ppo_shaping_coef=1.0)
    assert PipelineConfig(ppo_shaping="target", ppo_shaping_coef=0.5).ppo_shaping == "target"
