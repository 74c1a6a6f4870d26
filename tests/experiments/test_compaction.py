"""Issue #18: compaction of an episode's world batch (``moec_jax.adapt.compaction``): the helpers by hand,
and a compacted episode against the full batch on the same keys."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import run
from moec_jax import adapt
from moec_jax.adapt import compaction
from moec_jax.control import controller as C
from moec_jax.core import memory as mem_lib

SETTINGS = ["trials=8", "adapt.chunk=50", "step_limit_short=150", "step_limit_long=150", "adapt.failure.budget=60",
            "adapt.failure.window=25", "adapt.failure.per_unit=0", "adapt.compact_min=8"]


def test_batch_sizes_rows_and_widened_traces_by_hand():
    assert compaction.batch_sizes(462, 64) == (462, 231, 116)
    assert compaction.batch_sizes(60, 16, multiple=4) == (60, 32, 16)
    assert compaction.batch_sizes(60, 0) == (60,) and compaction.batch_sizes(16, 16) == (16,)
    assert compaction.target_size((462, 231, 116), 117) == 231
    assert compaction.target_size((462, 231, 116), 3) == 116
    assert compaction.target_size((462, 231, 116), 462) == 462
    done = np.array([True, False, True, True, False, True])
    np.testing.assert_array_equal(compaction.keep_rows(done, 4), [0, 1, 2, 4])  # live rows 1, 4 plus the first done
    with pytest.raises(ValueError, match="3 live worlds do not fit a batch of 2"):
        compaction.keep_rows(np.zeros(3, bool), 2)
    trace = {"live": np.ones((2, 2), bool), "ptr": np.array([[3, 4], [3, 5]]), "expert": np.array([[0, 1], [0, 1]]),
             "row": np.ones((2, 2, 3), np.int32)}
    wide = compaction.widen(trace, np.array([1, 3]), 4)
    np.testing.assert_array_equal(wide["live"], [[False, True, False, True]] * 2)
    np.testing.assert_array_equal(wide["ptr"], [[-1, 3, -1, 4], [-1, 3, -1, 5]])
    np.testing.assert_array_equal(wide["expert"][:, [0, 2]], C.MACRO)
    assert wide["row"].shape == (2, 4, 3) and wide["row"][:, [0, 2]].sum() == 0
    full = {"a": np.zeros(4), "b": {"c": np.zeros((4, 2))}}
    compaction.scatter(full, np.array([2, 0]), {"a": np.array([5.0, 6.0]), "b": {"c": np.ones((2, 2))}, "world": None})
    np.testing.assert_array_equal(full["a"], [6, 0, 5, 0])
    np.testing.assert_array_equal(compaction.gather(full, np.array([0, 2]))["a"], [6, 5])


def test_action_noise_and_env_keys_follow_the_world_not_the_row():
    """A compacted batch's rows draw their worlds' rows of the whole batch's noise and keys."""
    key = jax.random.PRNGKey(4)
    logits = jax.random.normal(jax.random.PRNGKey(5), (10, 7))
    ids = jnp.array([1, 4, 5, 9], jnp.int32)
    np.testing.assert_array_equal(np.asarray(C.sample_actions(key, logits[ids], world=ids, worlds=10)),
                                  np.asarray(C.sample_actions(key, logits))[np.asarray(ids)])
    np.testing.assert_array_equal(np.asarray(C.world_keys(key, 4, world=ids, worlds=10)),
                                  np.asarray(C.world_keys(key, 10))[np.asarray(ids)])
    with pytest.raises(ValueError, match="worlds=5 must be 0 or a positive multiple of copies=2"):
        C.ControllerSpec(copies=2, worlds=5)


@pytest.fixture(scope="module")
def pipeline_and_worlds(ckpts, tmp_path_factory):
    cfg, _ = run.parse(["--tasks", "dirt", "wheat_seeds", "--set", *SETTINGS, f"backbone={ckpts / 'backbone'}",
                        f"encoder_ckpt={ckpts / 'encoder'}", f"out_root={tmp_path_factory.mktemp('runs')}"])
    worlds = adapt.make_worlds(cfg.task_names(), cfg.trials, cfg.step_limit_short, cfg.step_limit_long)
    # Every other world stops after the first chunk, so the other 8 go on in a batch of 8.
    limits = np.where(np.arange(worlds.n) % 2 == 0, cfg.adapt.chunk, np.asarray(worlds.params.max_steps))
    worlds = dataclasses.replace(worlds, params=worlds.params.replace(max_steps=jnp.asarray(limits, jnp.int32)))
    return cfg, run.build_pipeline(cfg, worlds.n), worlds


def _memory(pipe, worlds, scale: float = 0.5):
    """Experts keyed on the control failures of a base episode, perturbed copies of the base head."""
    res = pipe.episode(adapt.stream_key(0, adapt.EVAL_STREAM), worlds, pipe.empty_memory(), compact_min=0)
    n = min(int(res.carry.fail_n), 4)
    assert n >= 2, "the tiny world's base episode should have control failures"
    mem, base = pipe.empty_memory(), pipe.base_params["head"]
    for i in range(n):
        leaves, tree = jax.tree.flatten(base)
        ks = jax.random.split(jax.random.PRNGKey(100 + i), len(leaves))
        head = tree.unflatten([x + scale * jax.random.normal(k, x.shape, x.dtype) for x, k in zip(leaves, ks)])
        mem, _ = mem_lib.insert(mem, res.carry.fail_row[i, 1], res.carry.fail_z[i], head, jnp.int32(0))
    return mem


def test_compacted_episode_equals_the_full_batch(pipeline_and_worlds):
    """A compacted episode plays every world as the full batch does: outcomes, steps, usage, expert
    episodes, judge verdicts with their worlds, the failure buffer and the per-slot context sums, bitwise."""
    cfg, pipe, worlds = pipeline_and_worlds
    mem = _memory(pipe, worlds)
    key = adapt.stream_key(3, adapt.EVAL_STREAM)
    outs = []
    for compact_min in (0, None):  # the full batch, then the config's compaction
        a0, r0 = len(pipe.attribution.entries), len(pipe.judge.records)
        res = pipe.episode(key, worlds, mem, compact_min=compact_min)
        verdicts = [(e.world, e.psi, e.code, e.step) for e in pipe.attribution.entries[a0:]]
        records = [(r.world, r.step) for r in pipe.judge.records[r0:]]
        outs.append((res, verdicts, records))
    (full, v_full, r_full), (part, v_part, r_part) = outs
    assert full.rows == [16, 16, 16] and part.rows == [16, 8, 8]  # it did compact
    for f in ("success", "steps", "ret", "failures", "planning", "control", "usage"):
        np.testing.assert_array_equal(getattr(part, f), getattr(full, f), err_msg=f)
    assert part.expert_episodes == full.expert_episodes and part.expert_worlds == full.expert_worlds
    assert part.env_steps == full.env_steps
    assert v_part == v_full and r_part == r_full and len(v_full) > 0
    for f in ("fail_row", "fail_z", "fail_world", "fail_n", "slot_z_sum", "slot_z_n", "done", "success"):
        jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f),
                     getattr(part.carry, f), getattr(full.carry, f))
    # The worlds that played on have the same final state; one that left the batch is not stepped after it
    # ended (the full batch kept stepping it to the horizon).
    stayed = np.arange(worlds.n) % 2 == 1
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a)[stayed], np.asarray(b)[stayed]),
                 part.carry.state, full.carry.state)
    assert np.asarray(part.carry.state.step)[~stayed].max() == cfg.adapt.chunk
    assert part.carry.world is None
    # Not vacuous: memory experts ran, and judge verdicts came from worlds that played on in the batch of 8.
    assert full.usage[:, :-2].sum() > 0 and full.expert_episodes
    assert any(stayed[w] and step > cfg.adapt.chunk for w, _, _, step in v_full)
    with pytest.raises(ValueError, match="compact_min=4 must be 0"):
        pipe.episode(key, worlds, mem, compact_min=4)
