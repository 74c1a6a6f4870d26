"""Scripted teacher and macro executor on the tiny world (one compiled rollout, shared)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import flat_state, give
from envs import actions as A
from envs import content, env as env_lib, observation, tasks
from experiments.build import demos, make_demos
from moec_jax.scripted import macro, planner, teacher

N_WORLDS, STEPS = 8, 300


@pytest.fixture(scope="module")
def rollout_fn(sp):
    """Jitted (key, carry, params) -> (carry, trace) for 8 worlds x 300 steps (compiled once)."""
    return make_demos.jitted_rollout(sp, STEPS, 4, True)


def _carry(sp, keys, params, plans):
    rows = jnp.asarray(np.stack([planner.plan_array(p)[0] for p in plans]))
    lens = jnp.asarray([len(p) for p in plans], jnp.int32)
    return teacher.init_rollout(keys, params, rows, lens, sp)


def _subgoal_params(name, biome):
    p = tasks.task_params(name, biome=biome)
    return p.replace(hostile_spawn_rate=jnp.float32(0.0), max_steps=jnp.int32(STEPS))


def test_teacher_finishes_each_short_subgoal(sp, rollout_fn):
    cases = [("oak_log", "forest"), ("dirt", "plains"), ("wheat_seeds", "plains"), ("flower", "flower_forest")]
    worlds = [c for c in cases for _ in range(2)]
    params = tasks.stack_params([_subgoal_params(n, b) for n, b in worlds])
    plans = [planner.plan_task(n) for n, _ in worlds]
    carry = _carry(sp, jax.random.split(jax.random.PRNGKey(3), N_WORLDS), params, plans)
    carry, (obs, act, rows, live) = rollout_fn(jax.random.PRNGKey(4), carry, params)
    succ = np.asarray(carry.success)
    assert succ.all(), dict(zip([n for n, _ in worlds], succ))
    # The recorded trace is aligned: live until done, every live action valid under the mask.
    steps = np.asarray(carry.steps)
    assert (np.asarray(live).sum(0) == steps).all()
    mask = np.asarray(obs.action_mask)
    a = np.asarray(act)
    valid = np.take_along_axis(mask, a[..., None], -1)[..., 0]
    assert valid[np.asarray(live)].all()


def test_macro_replay_from_raw_materials(sp, rollout_fn, jit_reset):
    """Given the raw materials of its plan, the macro executor alone reaches the target, without moving."""
    names = ["wooden_pickaxe", "iron_pickaxe", "cooked_beef", "golden_boots"] * 2
    plans, params, states = [], [], []
    for i, n in enumerate(names):
        plan = planner.plan_task(n)
        raw = {}
        for g in plan:
            if g.verb in tasks.MOTOR_VERBS:
                item = planner.TAG_GATHER.get(planner.canonical(g.target), planner.canonical(g.target))
                raw[item] = max(raw.get(item, 0), g.count)
        p = tasks.task_params(n).replace(hostile_spawn_rate=jnp.float32(0.0), max_steps=jnp.int32(STEPS))
        st, _ = jit_reset(jax.random.PRNGKey(i), p)
        st = give(flat_state(st, sp), **{**raw, **tasks.get_task(n).init_inventory})
        plans.append(plan)
        params.append(p)
        states.append(st)
    params = tasks.stack_params(params)
    state = jax.tree.map(lambda *xs: jnp.stack(xs), *states)
    carry = _carry(sp, jax.random.split(jax.random.PRNGKey(0), N_WORLDS), params, plans)
    obs = jax.vmap(lambda s, p: observation.observe(s, p, sp, env_lib.place_cell(s)[1]))(state, params)
    carry = carry.replace(state=state, obs=obs, policy=jax.vmap(teacher.init_teacher)(carry.policy.plan,
                                                                                     carry.policy.plan_len, state))
    out, (obs, act, rows, live) = rollout_fn(jax.random.PRNGKey(1), carry, params)
    assert np.asarray(out.success).all(), dict(zip(names, np.asarray(out.success)))
    moves = np.isin(np.asarray(act), [A.FORWARD, A.BACK, A.JUMP]) & np.asarray(live)
    assert not moves.any()
    np.testing.assert_array_equal(np.asarray(out.state.pos), np.asarray(state.pos))
    assert not np.asarray(out.policy.failed).any()


def test_macro_reports_infeasible_and_places_stations(sp, params, jit_reset):
    st, _ = jit_reset(jax.random.PRNGKey(0), params)
    st = flat_state(st, sp)
    step = jax.jit(lambda s, r, m: macro.macro_step(s, r, m, sp))
    row = jnp.asarray(tasks.subgoal_row("craft", "wooden_pickaxe", 1))
    # Planks but no sticks: infeasible (a planning error for the judge).
    a, m, status = step(give(st, oak_planks=8, crafting_table=1), row, macro.MacroState.init())
    assert int(status) == macro.INFEASIBLE and int(a) == A.NOOP
    # Everything but no table in reach: place the held table first, remembering where.
    a, m, status = step(give(st, oak_planks=3, stick=2, crafting_table=1), row, macro.MacroState.init())
    assert int(status) == macro.RUNNING and int(a) == A.action_id("place_crafting_table")
    assert bool(m.pending[0])
    # No table item either: craft one from planks.
    a, _, status = step(give(st, oak_planks=7, stick=2), row, macro.MacroState.init())
    assert int(a) == A.action_id("craft_crafting_table") and int(status) == macro.RUNNING
    # Equip and done.
    erow = jnp.asarray(tasks.subgoal_row("equip", "iron_helmet", 1))
    a, _, status = step(give(st, iron_helmet=1), erow, macro.MacroState.init())
    assert int(a) == A.action_id("equip_iron_helmet")
    done = st.replace(equipped=st.equipped.at[0].set(content.ITEM["iron_helmet"]))
    _, _, status = step(done, erow, macro.MacroState.init())
    assert int(status) == macro.DONE


def test_block_match_tables():
    assert teacher.BLOCK_MATCH[content.tag_id("logs"), content.BLOCK["birch_log"]]
    assert not teacher.BLOCK_MATCH[content.tag_id("oak_log"), content.BLOCK["birch_log"]]
    assert teacher.BLOCK_MATCH[content.tag_id("dirt"), content.BLOCK["grass_block"]]
    assert teacher.BLOCK_MATCH[content.tag_id("wheat_seeds"), content.BLOCK["grass"]]
    assert not teacher.BLOCK_MATCH[content.tag_id("crafting_table"), content.BLOCK["crafting_table"]]
    assert teacher.MOB_MATCH[content.tag_id("white_wool"), content.MOB["sheep"]]
    assert teacher.MOB_MATCH[content.tag_id("string"), content.MOB["spider"]]
    assert not teacher.MOB_MATCH[content.tag_id("beef"), content.MOB["pig"]]


def test_make_demos_collects_a_loadable_dataset(sp, rollout_fn, tmp_path):
    """Demonstrations: only motor steps of solved episodes, one start flag per episode, npz round trip."""
    eps = [(make_demos.SUBGOAL[n], b, False) for n, b in
           [("dirt", "plains"), ("seeds", "plains"), ("log", "forest"), ("flower", "flower_forest")] * 2]
    parts, stats = make_demos.collect(eps, sp, STEPS, N_WORLDS, seed=0, max_searches=4)
    assert sum(v for (_, _, k), v in stats.items() if k == "episodes") == 8
    solved = sum(v for (_, _, k), v in stats.items() if k == "solved")
    assert len(parts) == solved >= 6
    obs, action, subgoal, start, biome, table = make_demos.assemble(parts, stats)
    assert start.sum() == len(parts) and start[0]
    assert (subgoal[:, 0] <= tasks.VERB["kill"]).all()
    assert obs.blocks.shape == (len(action),) + sp.window and obs.blocks.dtype == np.uint8
    assert np.take_along_axis(obs.action_mask, action[:, None], 1).all()
    path = tmp_path / "d.npz"
    demos.save_demos(path, obs, action, subgoal, start, biome, {"table": table})
    back = demos.load_demos(path)
    assert len(back) == len(action) and back.meta["table"] == table
    np.testing.assert_array_equal(back.obs.blocks, obs.blocks)
    np.testing.assert_array_equal(back.action, action)
    with pytest.raises(FileNotFoundError, match="make_demos"):
        demos.load_demos(tmp_path / "missing.npz")
