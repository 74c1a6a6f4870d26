"""The one evaluation loop (moec_jax.rl.rollout): a death is a failure in task and subgoal episodes,
success before death counts, and the plan functions of moec_jax.adapt.worlds."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import content, tasks
from envs.actions import NUM_ACTIONS
from moec_jax.adapt import worlds as worlds_lib
from moec_jax.rl import rollout as R
from moec_jax.scripted import planner
from moec_jax.scripted.plan_errors import PlanErrorConfig
from tests.conftest import flat_state, give, set_block

NOOP = 0  # any action: the agent stands in lava and dies on the first step


def _idle(params, key, ps, state, obs, cond):
    return jnp.zeros(obs.action_mask.shape[:1], jnp.int32), ps


@pytest.fixture(scope="module")
def dying(jit_reset, sp, params):
    """Two worlds: world 0 stands in lava with 1 health (dies on step 1), world 1 is safe."""
    s0, ts = jit_reset(jax.random.PRNGKey(0), params)
    flat = flat_state(s0, sp)
    lava = set_block(flat, flat.pos, "lava").replace(health=jnp.float32(1.0))
    states = jax.tree.map(lambda a, b: jnp.stack([a, b]), lava, flat)
    obs = jax.tree.map(lambda a: jnp.stack([a, a]), ts.observation)
    env_params = jax.tree.map(lambda a: jnp.stack([a, a]), params)
    return states, obs, env_params


@pytest.fixture(scope="module")
def run_fns(sp):
    task = jax.jit(lambda k, c, p: R.rollout(_idle, None, k, c, p, sp, 3)[0])
    sub = jax.jit(lambda k, c, p, r: R.rollout(_idle, None, k, c, p, sp, 3, rows=r)[0])
    return task, sub


def test_a_death_is_a_failure_even_if_the_target_appears_later(dying, run_fns):
    states, obs, env_params = dying
    task_run, sub_run = run_fns
    rows = jnp.asarray(np.stack([tasks.subgoal_row("mine", "logs", 1)] * 2))
    for mode in ("task", "subgoal"):
        c = R.rollout_init(states, obs, rows=rows if mode == "subgoal" else None)
        c = task_run(jax.random.PRNGKey(1), c, env_params) if mode == "task" else sub_run(jax.random.PRNGKey(1), c, env_params, rows)
        assert np.asarray(c.done).tolist()[0] and int(c.died_at[0]) >= 0 and not bool(c.success[0]), mode
        # The dead world now "holds" the target (a wooden pickaxe task / logs): nothing counts any more.
        held = give(jax.tree.map(lambda x: x[0], c.state), wooden_pickaxe=1, oak_log=3)
        c = c.replace(state=jax.tree.map(lambda a, b: a.at[0].set(b), c.state, held))
        c = task_run(jax.random.PRNGKey(2), c, env_params) if mode == "task" else sub_run(jax.random.PRNGKey(2), c, env_params, rows)
        assert not bool(c.success[0]) and int(c.steps[0]) <= 1, mode
        assert not bool(c.done[1]) and int(c.died_at[1]) == -1 and int(c.steps[1]) == 6, mode


def test_success_before_death_counts_and_subgoals_already_done_count_at_step_zero(dying, run_fns):
    states, obs, env_params = dying
    _, sub_run = run_fns
    rows = jnp.asarray(np.stack([tasks.subgoal_row("mine", "logs", 1)] * 2))
    held = jax.tree.map(lambda x: x[0], states)
    states = jax.tree.map(lambda a, b: a.at[0].set(b), states, give(held, oak_log=1))
    c = R.rollout_init(states, obs, rows=rows)
    assert c.success.tolist() == [True, False] and c.first.tolist() == [0, -1]
    c = sub_run(jax.random.PRNGKey(1), c, env_params, rows)
    assert bool(c.success[0]) and int(c.died_at[0]) >= 0  # solved, then died: still a success


def test_random_policy_picks_valid_actions(dying):
    _, obs, _ = dying
    mask = np.zeros((2, NUM_ACTIONS), bool)
    mask[:, [3, 7]] = True
    a, _ = R.random_policy(None, jax.random.PRNGKey(0), None, None, obs.replace(action_mask=jnp.asarray(mask)), None)
    assert set(np.asarray(a).tolist()) <= {3, 7}


def test_track_outcome_freezes_at_done():
    class TS:
        done = jnp.array([True, False, True])
        success = jnp.array([True, True, False])
    done, success, steps, live = R.track_outcome(jnp.array([False, False, True]), jnp.array([False, False, True]),
                                                 jnp.array([4, 4, 2]), TS)
    assert done.tolist() == [True, False, True] and success.tolist() == [True, True, True]
    assert steps.tolist() == [5, 5, 2] and live.tolist() == [True, True, False]


def test_plan_functions_of_make_worlds():
    names = ["stone_pickaxe", "wooden_pickaxe"]
    graph = worlds_lib.make_worlds(names, 3, 1500, 3000)
    from moec_jax import adapt
    fn = adapt.injected_plans(PlanErrorConfig(drop_rate=1.0, seed=3))  # the public API the run uses
    bad = worlds_lib.make_worlds(names, 3, 1500, 3000, plan_fn=fn)
    assert bad.n == graph.n == 6 and len(fn.injector.history) == 6
    assert all(any(e.kind == "drop" for e in errs) for _, errs in fn.injector.history)
    assert (np.asarray(bad.plan_lens) < np.asarray(graph.plan_lens)).all()  # one prerequisite dropped each

    class FakeLLM:
        calls = 0

        def plan(self, task, inventory=None, equipped=None, summary=""):
            FakeLLM.calls += 1
            return planner.plan_task(task), "llm"

    llm = worlds_lib.make_worlds(names, 3, 1500, 3000, plan_fn=adapt.llm_plans(FakeLLM()))
    assert FakeLLM.calls == 2  # once per task, cached across trials
    np.testing.assert_array_equal(np.asarray(llm.plans), np.asarray(graph.plans))
    assert content.TAG_NAMES  # the rows name real tags


def test_subgoal_episodes_run_past_the_tasks_step_limit(dying, run_fns):
    """Fig. 1 counts what is collected in a fixed budget: a world's own max_steps does not end it."""
    states, obs, env_params = dying
    _, sub_run = run_fns
    rows = jnp.asarray(np.stack([tasks.subgoal_row("mine", "logs", 1)] * 2))
    short = env_params.replace(max_steps=jnp.full((2,), 2, jnp.int32))
    c = sub_run(jax.random.PRNGKey(1), R.rollout_init(states, obs, rows=rows), short, rows)
    assert not bool(c.done[1]) and int(c.steps[1]) == 3


def test_per_world_keys_make_a_world_independent_of_its_batch(jit_reset, sp, params):
    """With per-world keys ``[N, 2]`` a world draws the same noise (its policy key and its world key) in
    any batch that holds it under the same key, and chunked calls continue the key sequence (step0)."""
    def _rand(p, key, ps, state, obs, cond):  # per-world keys [N, 2] -> one uniform action each
        return jax.vmap(lambda k: jax.random.randint(k, (), 0, NUM_ACTIONS))(key).astype(jnp.int32), ps

    states = jax.vmap(lambda k: jit_reset(k, params)[0])(jax.random.split(jax.random.PRNGKey(1), 3))
    p3 = jax.tree.map(lambda a: jnp.stack([a] * 3), params)
    c3 = R.rollout_init(states, jax.vmap(lambda k: jit_reset(k, params)[1].observation)(jax.random.split(jax.random.PRNGKey(1), 3)))
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    run = jax.jit(lambda k, c, p, t0: R.rollout(_rand, None, k, c, p, sp, 6, step0=t0)[0])
    full = run(keys, c3, p3, 0)
    one = jax.tree.map(lambda x: x[1:2], c3)
    alone = run(keys[1:2], one, jax.tree.map(lambda x: x[1:2], p3), 0)
    same = jax.tree.map(lambda a, b: np.array_equal(np.asarray(a[1]), np.asarray(b[0])), full.state, alone.state)
    assert all(jax.tree.leaves(same))
    assert not np.array_equal(np.asarray(full.state.mobs.pos[0]), np.asarray(full.state.mobs.pos[1])) or \
        not np.array_equal(np.asarray(full.state.pos[0]), np.asarray(full.state.pos[1]))  # the worlds differ
    # two chunks of 3 with step0 = 0, 3 equal one chunk of 6
    run3 = jax.jit(lambda k, c, p, t0: R.rollout(_rand, None, k, c, p, sp, 3, step0=t0)[0])
    two = run3(keys, run3(keys, c3, p3, 0), p3, 3)
    same = jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), np.asarray(b)), two.state, full.state)
    assert all(jax.tree.leaves(same))
