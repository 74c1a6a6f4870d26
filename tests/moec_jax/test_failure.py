"""Failure detection (App. A.3): timeouts, no-progress windows, resets, context; hand-made measure sequences."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import content, tasks
from envs.types import EnvState, Mobs
from moec_jax.control import failure
from moec_jax.scripted import planner
from tests.conftest import TINY, flat_state, give, set_block

LOG3 = tasks.subgoal_row("mine", "logs", 3)
STICK4 = tasks.subgoal_row("craft", "stick", 4)


def hand_state(sp=TINY) -> EnvState:
    """A flat TINY world built without ``env.reset`` (no compile): agent at the centre, no mobs."""
    m = sp.mob_capacity
    z = lambda *s, d=jnp.int32: jnp.zeros(s, d)
    mobs = Mobs(kind=z(m), pos=z(m, 3), health=z(m, d=jnp.float32), sheared=z(m, d=bool), cooldown=z(m))
    s = EnvState(blocks=jnp.zeros(sp.shape, jnp.uint8), heightmap=z(sp.shape[0], sp.shape[2]), pos=z(3),
                 yaw=jnp.int32(0), pitch=jnp.int32(1), health=jnp.float32(20), inventory=z(content.NUM_ITEMS),
                 equipped=z(3), fuel_credit=jnp.float32(0), mine_target=jnp.full((3,), -1, jnp.int32),
                 mine_hits=jnp.int32(0), airborne=jnp.int32(0), fall_dist=jnp.int32(0), mobs=mobs,
                 time=jnp.int32(0), step=jnp.int32(0), biome=jnp.int32(0), kills=z(content.NUM_MOB_TYPES),
                 placed=z(len(content.PLACEABLE)), success=jnp.bool_(False))
    return flat_state(s, sp)


@pytest.fixture(scope="module")
def fp():
    return failure.FailureConfig.uniform(budget=10, window=4).params()


@pytest.fixture(scope="module")
def run_measures():
    """jit((fp, rows [T, N, 3], measures [T, N], active [T, N], infeasible [T, N])) -> failed, reason [T, N]."""
    def run(fp, rows, measures, active, infeasible):
        n = rows.shape[1]
        tr = failure.init_tracker(rows[0], measures[0], jnp.zeros((n,), jnp.int32), fp)

        def body(tr, xs):
            t, row, m, a, inf = xs
            tr, failed, reason = failure.update(tr, row, m, t, fp, active=a, infeasible=inf)
            return tr, (failed, reason, tr.failures)

        steps = jnp.arange(1, rows.shape[0])
        return jax.lax.scan(body, tr, (steps, rows[1:], measures[1:], active[1:], infeasible[1:]))[1]
    return jax.jit(run)


def _go(run, fp, measures, rows=None, active=None, infeasible=None):
    m = np.asarray(measures, np.int32)
    if m.ndim == 1:
        m = m[:, None]
    t, n = m.shape
    rows = np.broadcast_to(LOG3, (t, n, 3)) if rows is None else np.asarray(rows)
    active = np.ones((t, n), bool) if active is None else np.asarray(active)
    infeasible = np.zeros((t, n), bool) if infeasible is None else np.asarray(infeasible)
    failed, reason, fails = run(fp, jnp.asarray(rows, jnp.int32), jnp.asarray(m), jnp.asarray(active),
                                jnp.asarray(infeasible))
    return np.asarray(failed), np.asarray(reason), np.asarray(fails)


def test_no_progress_window_fires_after_window_steps(run_measures, fp):
    failed, reason, _ = _go(run_measures, fp, [0] * 9)  # 8 updates
    # Window 4: the 4th update without a rise fails (step index 3 of the updates), then restarts.
    assert failed[:, 0].tolist() == [False, False, False, True, False, False, False, True]
    assert (reason[failed] == failure.REASON_NO_PROGRESS).all()


def test_progress_resets_the_window(run_measures, fp):
    # Rises at updates 2 and 5 (0-based); stall windows restart there.
    m = [0, 0, 0, 1, 1, 1, 2, 2, 2, 2, 2]
    failed, _, _ = _go(run_measures, fp, m)
    assert not failed[:8, 0].any()
    assert failed[:, 0].tolist().index(True) == 9  # window (4) updates after the last rise, at update 5
    # A drop in the measure (items consumed) is no progress, and does not lower the bar.
    failed, _, _ = _go(run_measures, fp, [1, 2, 1, 2, 2, 2, 2])
    assert failed[:, 0].tolist().index(True) == 4


def test_timeout_even_with_progress(run_measures):
    fp = failure.FailureConfig.uniform(budget=6, window=100).params()
    row = tasks.subgoal_row("mine", "logs", 50)
    m = np.arange(12)  # a rise every step, but the count is 50
    failed, reason, fails = _go(run_measures, fp, m, rows=np.broadcast_to(row, (12, 1, 3)))
    assert failed[:, 0].tolist().index(True) == 5  # 6th update
    assert reason[5, 0] == failure.REASON_TIMEOUT
    assert failed[:, 0].sum() == 1 and fails[-1, 0] == 1  # restarted after the failure


def test_budget_grows_with_the_missing_count():
    fp = failure.FailureConfig.uniform(budget=10, window=100, per_unit=5).params()
    tr = failure.init_tracker(jnp.asarray(LOG3), jnp.int32(1), jnp.int32(0), fp)
    assert int(tr.budget) == 10 + 5 * 2
    cfg = failure.FailureConfig()
    tr = failure.init_tracker(jnp.asarray(STICK4), jnp.int32(0), jnp.int32(0), cfg.params())
    assert int(tr.budget) == failure.DEFAULT_BUDGET["craft"] + 4 * failure.DEFAULT_PER_UNIT["craft"]


def test_done_inactive_padding_and_new_rows_never_fail(run_measures, fp):
    t = 9
    # World 0: done at once (measure 3 >= count 3). World 1: inactive. World 2: padding row.
    # World 3: the row changes every 3 steps (new subgoals restart the counters).
    rows = np.broadcast_to(LOG3, (t, 4, 3)).copy()
    rows[:, 2] = planner.NOOP_ROW
    for k in range(t):
        rows[k, 3] = tasks.subgoal_row("mine", "logs", 3 + k // 3)
    m = np.zeros((t, 4), np.int32)
    m[:, 0] = 3
    active = np.ones((t, 4), bool)
    active[:, 1] = False
    failed, _, _ = _go(run_measures, fp, m, rows=rows, active=active)
    assert not failed.any()


def test_explicit_infeasible_signal_fails_at_once(run_measures, fp):
    inf = np.zeros((5, 1), bool)
    inf[2, 0] = True
    failed, reason, fails = _go(run_measures, fp, [0] * 5, infeasible=inf)
    assert failed[:, 0].tolist() == [False, True, False, False]
    assert reason[1, 0] == failure.REASON_INFEASIBLE and fails[1, 0] == 1


def test_worlds_are_independent_in_a_batch(run_measures, fp):
    m = np.zeros((9, 3), np.int32)
    m[:, 1] = np.arange(9) // 2  # steady progress, never stalls 4 steps
    m[4:, 2] = 1  # one rise, at update 3
    failed, _, _ = _go(run_measures, fp, m)
    assert failed[:, 0].tolist().index(True) == 3
    assert not failed[:, 1].any()
    assert failed[:, 2].tolist().index(True) == 7


def test_config_is_hashable_and_compares_by_value():
    a, b = failure.FailureConfig(), failure.FailureConfig(budget=dict(failure.DEFAULT_BUDGET))
    assert a == b and hash(a) == hash(b)
    assert failure.FailureConfig.uniform(5, 3) != a


def test_bad_config_is_rejected():
    with pytest.raises(KeyError, match="verb"):
        failure.FailureConfig(budget={**failure.DEFAULT_BUDGET, "dig": 3})
    with pytest.raises(ValueError, match="window"):
        failure.FailureConfig(window={**failure.DEFAULT_WINDOW, "mine": 0})
    with pytest.raises(ValueError, match="no value"):
        failure.FailureConfig(budget={"mine": 3})
    with pytest.raises(ValueError, match="int"):
        failure.FailureConfig.uniform(budget=2.5, window=3)


def test_context_from_a_state():
    s = hand_state()
    s = give(s, oak_planks=3, stick=2)
    x, y, z = (int(v) for v in s.pos)
    s = set_block(s, (x + 1, y, z), "crafting_table")
    fp = failure.FailureConfig().params()
    row = jnp.asarray(tasks.subgoal_row("craft", "wooden_pickaxe", 1))
    tr = failure.init_tracker(row, jnp.int32(0), jnp.int32(0), fp)
    ctx = failure.make_context(s, tr, row, failure.REASON_TIMEOUT, TINY, ptr=4)
    assert ctx.stations.tolist() == [True, False]
    assert int(ctx.inventory[content.ITEM["stick"]]) == 2 and int(ctx.ptr) == 4
    assert int(ctx.reason) == failure.REASON_TIMEOUT and ctx.row.tolist() == row.tolist()
    batched = failure.empty_context(5)
    assert batched.inventory.shape == (5, content.NUM_ITEMS) and batched.stations.dtype == bool
    # observe(): the measure is taken on the state itself.
    tr2, failed, reason, measure = failure.observe(tr, s, row, fp)
    assert int(measure) == 0 and not bool(failed) and int(tr2.elapsed) == 1
