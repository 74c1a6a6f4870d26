"""DAgger's relabelling (the teacher's action at the learner's state), the mixed policy, the
entropy and label-smoothing helpers, and the base card's segment bookkeeping."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import flat_state, give

from envs import actions as A
from envs import content, tasks
from experiments.build import base_card
from moec_jax.core.bc import bc_loss
from moec_jax.nets.networks import NetworkConfig, Policy
from moec_jax.scripted import dagger, planner

B = content.BLOCK


def _plan(*subgoals):
    rows, n = planner.plan_array([planner.Subgoal(*s) for s in subgoals])
    return jnp.asarray(rows), jnp.int32(n)


@pytest.fixture(scope="module")
def hand_states(sp, jit_reset, params):
    """Flat worlds: a log right in front at head height, one behind, one three cells ahead, and
    logs already held (the plan's next subgoal is a craft)."""
    st = flat_state(jit_reset(jax.random.PRNGKey(0), params)[0], sp)
    p = st.pos
    def with_log(dx):
        return st.replace(blocks=st.blocks.at[p[0] + dx, p[1] + 1, p[2]].set(B["oak_log"]))
    held = give(with_log(3), oak_log=2)
    return [with_log(1), with_log(-3), with_log(3), held]


@pytest.fixture(scope="module")
def relabel_fn(sp):
    return jax.jit(lambda k, ts, s: dagger.relabel(k, ts, s, sp, max_searches=8))


def test_relabel_gives_the_teachers_action_on_hand_built_states(hand_states, relabel_fn):
    plan, n = _plan(("mine", "logs", 1), ("craft", "oak_planks", 4))
    states = jax.tree.map(lambda *x: jnp.stack(x), *hand_states)
    ts = jax.vmap(lambda s: dagger.teacher_carry(plan, n, s))(states)
    # The derived carry: the pointer skips subgoals that already hold, and no target is chosen yet.
    np.testing.assert_array_equal(np.asarray(ts.ptr), [0, 0, 0, 1])
    assert (np.asarray(ts.target_kind) == 0).all()
    action, new, rows, turn = relabel_fn(jax.random.PRNGKey(1), ts, states)
    action = np.asarray(action)
    assert action[0] == A.ATTACK                      # the log is in front of the head: hit it
    assert action[1] in (A.TURN_LEFT, A.TURN_RIGHT)    # behind: turn round
    assert action[2] == A.FORWARD                     # ahead: walk to it
    np.testing.assert_array_equal(np.asarray(turn), [True, True, True, False])  # craft: the macro's turn
    assert tuple(np.asarray(rows)[3]) == tuple(np.asarray(plan)[1])
    # The carry rolls on: the teacher now holds the log it chose as its target.
    np.testing.assert_array_equal(np.asarray(new.target)[0], np.asarray(hand_states[0].pos) + [1, 1, 0])


@pytest.fixture(scope="module")
def tiny_policy(sp):
    net = Policy(NetworkConfig(torso=32, head_hidden=32, tag_embed=8, verb_embed=4, item_embed=4, mob_hidden=8), sp)
    return net, net.init(jax.random.PRNGKey(0))


@pytest.mark.parametrize("beta", [0.0, 1.0])
def test_dagger_policy_executes_the_learner_or_the_teacher(sp, hand_states, tiny_policy, beta):
    from envs import env as env_lib
    from envs import observation
    net, prm = tiny_policy
    plan, n = _plan(("mine", "logs", 1), ("craft", "oak_planks", 4))
    states = jax.tree.map(lambda *x: jnp.stack(x), *hand_states)
    p = tasks.task_params("wooden_pickaxe")
    obs = jax.vmap(lambda s: observation.observe(s, p, sp, env_lib.place_cell(s)[1]))(states)
    ps = dagger.init_state(jnp.stack([plan] * 4), jnp.stack([n] * 4), states)
    act = dagger.dagger_policy(net, sp, beta=beta, greedy=True)
    a, out = jax.jit(lambda k, ps, s, o: act(prm, k, ps, s, o, None))(jax.random.PRNGKey(2), ps, states, obs)
    a, label, turn = np.asarray(a), np.asarray(out.label), np.asarray(out.learner_turn)
    greedy = np.asarray(jnp.argmax(net.apply(prm, obs, out.row)[0], -1))
    assert (a[~turn] == label[~turn]).all()  # the macro executor's steps are the teacher's
    expect = label if beta == 1.0 else np.where(turn, greedy, label)
    np.testing.assert_array_equal(a, expect)
    np.testing.assert_array_equal(np.asarray(out.took_learner), turn & (beta == 0.0))


def test_masked_entropy_against_numpy():
    logits = jnp.array([[0.0, 1.0, -1e9, 2.0], [5.0, -jnp.inf, -jnp.inf, -jnp.inf]])
    p = np.exp([0.0, 1.0, 2.0]) / np.exp([0.0, 1.0, 2.0]).sum()
    np.testing.assert_allclose(np.asarray(dagger.masked_entropy(logits)), [-(p * np.log(p)).sum(), 0.0], rtol=1e-5)


def test_bc_loss_label_smoothing_by_hand():
    logits = jnp.array([[1.0, 2.0, 3.0, 0.0]])
    mask = jnp.array([[True, True, True, False]])
    apply_fn = lambda prm, o: logits
    lp = np.log(np.exp([1.0, 2.0, 3.0]) / np.exp([1.0, 2.0, 3.0]).sum())
    got = bc_loss(apply_fn, None, None, jnp.array([1]), mask, jnp.ones(1), smoothing=0.1)
    np.testing.assert_allclose(float(got), 0.9 * -lp[1] + 0.1 * -lp.mean(), rtol=1e-5)
    plain = bc_loss(apply_fn, None, None, jnp.array([1]), mask, jnp.ones(1))
    np.testing.assert_allclose(float(plain), -lp[1], rtol=1e-5)


def test_world_segments_book_each_motor_run():
    mine = tasks.subgoal_row("mine", "logs", 3)
    craft = tasks.subgoal_row("craft", "oak_planks", 4)
    iron = tasks.subgoal_row("mine", "iron_ore", 3)
    ptr = np.array([0, 0, 0, 1, 2, 2, 2, 2])
    row = np.array([mine] * 3 + [craft] + [iron] * 4)
    turn = np.array([1, 1, 1, 0, 1, 1, 1, 1], bool)
    ent = np.array([0.5, 0.7, 0.9, 0.0, 0.1, 0.1, 0.3, 0.3])
    day = np.array([1, 1, 1, 1, 0, 0, 0, 0], bool)
    depth = np.array([0.6, 0.6, 0.6, 0.6, 0.2, 0.2, 0.2, 0.2])  # feet at 12 cells, then 4 (sea level 10)
    segs = base_card.world_segments(ptr, row, turn, ent, day, depth, won=False, height=20, sea_level=10)
    assert [s["subgoal"] for s in segs] == ["mine logs", "mine iron_ore"]
    assert segs[0]["solved"] and not segs[1]["solved"]  # the last one ran out without the task won
    assert segs[0]["steps"] == 3 and segs[1]["steps"] == 4
    assert (segs[0]["light"], segs[0]["depth"]) == ("day", "surface")
    assert (segs[1]["light"], segs[1]["depth"]) == ("night", "underground")  # 4 <= 10 - 3
    np.testing.assert_allclose(segs[0]["entropy"], 0.7)
    assert base_card.world_segments(ptr, row, turn, ent, day, depth, won=True, height=20, sea_level=10)[1]["solved"]


def test_local_teacher_searches_only_within_its_radius(sp, hand_states):
    from moec_jax.scripted import teacher
    st = hand_states[2]  # one log, three cells ahead
    tag = jnp.int32(content.TAG["logs"])
    found_all, cell = teacher.search_block(st, tag, sp)
    found_3, cell_3 = teacher.search_block(st, tag, sp, radius=3)
    found_2, _ = teacher.search_block(st, tag, sp, radius=2)
    assert bool(found_all) and bool(found_3) and not bool(found_2)
    np.testing.assert_array_equal(np.asarray(cell), np.asarray(cell_3))
