"""Issue #43's expert learner on a tiny world: start states drawn from the failure's context at the failing
subgoal's start (``ppo_starts="subgoal_start"``), every PPO episode of a bank world a new world, the held-out
check on worlds disjoint from training.  One pipeline (its compiled functions) is shared by every test here."""
from __future__ import annotations

import hashlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import contexts as contexts_lib, tasks as task_lib
from experiments import run
from moec_jax import adapt
from moec_jax.adapt import rounds as rounds_lib, starts as starts_lib
from moec_jax.adapt.pipeline import OWN_SETS_STARTS

TASKS = ("dirt", "wheat_seeds")
SETTINGS = ["trials=2", "adapt_rounds=1", "adapt.chunk=50", "adapt.ppo_envs=4", "adapt.ppo_updates=2",
            "adapt.max_new_experts=2", "step_limit_short=150", "step_limit_long=150", "adapt.failure.budget=60",
            "adapt.failure.window=25", "adapt.failure.per_unit=0", "thresholds=manual", "adapt.moec.delta_novel=0.05",
            "adapt.moec.delta_merge=0.877", "adapt.insert=always", "adapt.ppo_starts=subgoal_start",
            "adapt.ppo_cfail_share=0.25", "adapt.ppo_start_bank=5", "adapt.own_copies=3", "contexts=night_taiga"]


@pytest.fixture(scope="module")
def cache():
    return {}


@pytest.fixture(scope="module")
def setup(ckpts, cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    cfg, _ = run.parse(["--name", "starts", "--tasks", *TASKS, "--set", *SETTINGS, f"backbone={ckpts / 'backbone'}",
                        f"encoder_ckpt={ckpts / 'encoder'}", f"out_root={out}"])
    worlds = run.run_worlds(cfg)
    return cfg, run.build_pipeline(cfg, worlds.n, cache), worlds


def _hash(state, i) -> str:
    return hashlib.sha1(np.asarray(state.blocks[i]).tobytes()).hexdigest()


def test_split_layout_and_distinct_count_by_hand():
    reached = np.array([1, 1, 0, 1, 1, 1, 1, 1, 1, 0, 1], bool)
    ctx = np.array([0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1])
    s = starts_lib.split_starts(reached, ctx, 2, own_copies=2, bank=3)
    # context 0: hits 0, 1, 3, 4, 5, 6, 7, 8 -> decide 0 1, report 3 4, bank 5 6 7 (8 left over)
    assert s[0] == {"decide_start": [0, 1], "start": [3, 4], "bank": [5, 6, 7], "reached": 8}
    # context 1: one world reached: it serves the held-out sets, the bank is empty (C_fail alone)
    assert s[1] == {"decide_start": [10, 10], "start": [10, 10], "bank": [], "reached": 1}
    assert starts_lib.split_starts(np.zeros(3, bool), np.zeros(3), 1, 2, 3)[0]["reached"] == 0
    lay = starts_lib.bank_layout(4, 1, 3, 5)
    assert lay.tolist() == [[-1, -1, -1], [0, 3, 1], [1, 4, 2], [2, 0, 3]]
    assert (starts_lib.bank_layout(4, 4, 1, 5) == -1).all() and (starts_lib.bank_layout(4, 1, 2, 0) == -1).all()
    assert starts_lib.distinct_seen(lay, np.array([9, 1, 2, 1])) == 1 + 4  # C_fail, then 0, 1, 4, 2
    assert starts_lib.distinct_seen(lay, np.array([0, 3, 3, 3])) == 5


def test_subgoal_starts_are_new_worlds_of_the_context_at_the_subgoal(setup):
    """The generator's worlds: each one reached the requested subgoal (its controller's current row there), has the
    failing world's biome and the context's clock, the start inventory of its plan so far, and no two are alike."""
    cfg, pipe, worlds = setup
    ctx = contexts_lib.get_context("night_taiga")
    w, row = 1, np.asarray(worlds.plans)[1, 0]  # wheat_seeds' first subgoal
    gen = pipe.subgoal_starts(jax.random.PRNGKey(3), worlds, [w], [row], pipe.empty_memory(), per_context=6)
    assert gen["reached"].shape == (6,) and gen["reached"].sum() >= 4, gen["reached"]
    st = gen["states"]
    p = jax.tree.map(lambda x: np.asarray(x)[w], worlds.params)
    taiga = list(p.biome_probs).index(max(p.biome_probs))
    hashes = set()
    for i in np.flatnonzero(gen["reached"]):
        assert int(st.biome[i]) == taiga
        assert int(st.time[i]) == (ctx.start_time + int(st.step[i])) % int(p.day_length)
        assert int(gen["step"][i]) == int(st.step[i])
        assert np.array_equal(np.asarray(st.inventory[i]), np.asarray(p.init_inventory))  # the plan's first subgoal
        assert not bool(task_lib.subgoal_done(jax.tree.map(lambda x: jnp.asarray(x[i]), st), jnp.asarray(row)))
        hashes.add(_hash(st, i))
    assert len(hashes) == int(gen["reached"].sum())  # all different worlds
    assert gen["episodes"] == 2 and gen["env_steps"] > 0  # 6 worlds in batches of the pipeline's 4


def test_cfail_share_one_equals_the_cfail_only_path(setup, jit_reset):
    """With every PPO world on C_fail (``ppo_cfail_share=1``) the bank path trains exactly what today's C_fail-only
    path (``ppo_starts="spawn"``, no fresh worlds) trains on the same keys."""
    import dataclasses
    from moec_jax.adapt.pipeline import Pipeline
    cfg, pipe, worlds = setup
    B = pipe.cfg.max_new_experts
    params = jax.tree.map(lambda x: x[:B], worlds.params)
    states = jax.vmap(lambda k, p: jit_reset(k, p)[0])(jax.random.split(jax.random.PRNGKey(5), B), params)
    rows = np.asarray(worlds.plans)[:B, 0]
    keys = jax.random.split(jax.random.PRNGKey(6), B)
    heads = jax.tree.map(lambda x: jnp.stack([x] * B), pipe.base_params["head"])
    mk = lambda **kw: Pipeline(pipe.policy, pipe.base_params, pipe.cp.encoder, pipe.spec.enc_cfg,  # noqa: E731
                               dataclasses.replace(pipe.cfg, **kw), worlds.n, log=lambda s: None)
    one = mk(ppo_cfail_share=1.0)
    old = mk(ppo_starts="spawn", ppo_fresh_fraction=0.0)
    bank = (jax.tree.map(lambda x: jnp.stack([x] * 1, 1), states), np.zeros(B, np.int32))
    a = one.train_heads(keys, heads, states, params, rows, B, bank=bank)
    b = old.train_heads(keys, heads, states, params, rows, B)
    for (ha, ma, _), (hb, mb, _) in zip(a, b):
        assert all(jax.tree.leaves(jax.tree.map(lambda x, y: np.array_equal(np.asarray(x), np.asarray(y)), ha, hb)))
        assert ma["curve"] == mb["curve"] and ma["distinct_starts"] == 1


def test_round_trains_on_the_bank_and_decides_on_held_out_starts(setup, monkeypatch):
    """One round: every head's PPO bank and held-out sets are worlds that reached its subgoal's start, disjoint from
    each other and from the adaptation worlds; the check reports the subgoal-start sets and the decision reads
    ``decide_start``."""
    cfg, pipe, worlds = setup
    st = adapt.AdaptState(memory=pipe.empty_memory(), mono=None)
    seen = {}
    orig = rounds_lib.subgoal_start_sets

    def spy(*a, **k):
        seen["out"] = orig(*a, **k)
        return seen["out"]

    monkeypatch.setattr(rounds_lib, "subgoal_start_sets", spy)
    st = adapt.adapt_round(pipe, st, worlds, seed=0, monolithic=False)
    h = st.history[0]
    assert h["trained"], h
    bank, held, split, gen = seen["out"]
    for j, t in enumerate(h["trained"]):
        assert set(t["own"]) >= set(OWN_SETS_STARTS) and "fresh" not in t["own"]
        assert t["start_before"] == t["own"]["start"]["base"] and t["start_worlds"]["played"] == cfg.adapt.start_worlds
        d = adapt.insertion_decision(t["own"])
        assert d["better"] == (t["own"]["decide_start"]["expert"] > t["own"]["decide_start"]["base"])
        assert 1 <= t["ppo"]["distinct_starts"] <= 1 + t["start_worlds"]["bank"]
        if split[j]["reached"] >= 2 * cfg.adapt.own_copies + 1:
            b = {_hash(bank[0], (j, i)) for i in range(int(bank[1][j]))}
            hd = {_hash(held, (j, s, e)) for s in range(2) for e in range(cfg.adapt.own_copies)}
            assert b and not b & hd  # the PPO bank and the held-out check share no world
    assert "subgoal_starts" in h["wall_s"]


def test_decision_at_the_subgoal_start_reads_decide_start_alone():
    """With the subgoal-start check the decision is the head's success on ``decide_start`` against the base head's
    (strictly), the sign test on its paired copies; ``start`` (reported) and C_fail's copies do not decide."""
    def own(dec, rep=(0.0, 1.0), outcomes=None):
        o = {"decide": {"base": 0.0, "expert": 1.0}, "report": {"base": rep[0], "expert": rep[1]},
             "start": {"base": 0.9, "expert": 0.0}, "decide_start": {"base": dec[0], "expert": dec[1]},
             "deaths": {s: {"base": 0.0, "expert": 0.0} for s in OWN_SETS_STARTS}}
        if outcomes is not None:
            o["outcomes"] = {"decide_start": {"expert": outcomes[0], "base": outcomes[1]}}
        return o
    assert rounds_lib.decision_sets(own((0.2, 0.3))) == ("decide_start",)
    assert adapt.insertion_decision(own((0.2, 0.3)))["better"]
    assert not adapt.insertion_decision(own((0.3, 0.3)))["better"]  # a tie is not better
    assert not adapt.insertion_decision(own((0.5, 0.25)))["better"]  # C_fail's copies (1.0 vs 0.0) do not count
    wins = own((0.0, 0.5), outcomes=([True] * 4 + [False] * 4, [False] * 8))
    assert adapt.insertion_decision(wins, level=0.1)["p_better"] == pytest.approx(1 / 16)
    assert adapt.insertion_decision(wins, level=0.05)["better"] is False


def test_own_context_summary_reports_the_gain_at_the_subgoal_start():
    from experiments import report, seeds
    def head(tag, start, inserted=True):
        own = {"report": {"base": 0.5, "expert": 0.5}, "start": {"base": start[0], "expert": start[1]},
               "deaths": {"report": {"base": 0.0, "expert": 0.0}, "start": {"base": 0.25, "expert": 0.0}}}
        return {"task": "t", "subgoal": f"mine {tag} x1", "own": own, "own_before": 0.5, "own_after": 0.5,
                "inserted": inserted, "ppo": {"distinct_starts": 40}}
    ad = {"rounds": [{"round": 0, "trained": [head("diamond", (0.1, 0.3)), head("diamond", (0.2, 0.3)),
                                              head("gold_ore", (0.0, 0.5), inserted=False)]}]}
    s = report.own_context_summary(ad)
    assert s["inserted"]["subgoal_start"] == pytest.approx(15.0) and s["all"]["subgoal_start"] == pytest.approx(26.6667, abs=1e-3)
    assert "fresh_before" not in s["inserted"] and s["inserted"]["start_deaths_before"] == pytest.approx(0.25)
    by_tag = seeds.own_context_by_tag([ad])
    assert by_tag["diamond"]["subgoal_start"] == {"gain_points": pytest.approx(15.0), "heads_gaining_15": 1}
    assert "subgoal_start" not in by_tag["gold_ore"] and by_tag["gold_ore"]["trained"] == 1
    md = report.expert_table(ad)
    assert "played to the failing subgoal's start" in md and "(+15.0 points)" in md


def test_start_quorum_stops_a_batch_early(setup):
    """``start_quorum < 1``: a batch stops once that share of its worlds reached the subgoal or ended (the others
    count as not reached); never more steps than waiting for all of them."""
    import dataclasses
    cfg, pipe, worlds = setup
    w, row = 0, np.asarray(worlds.plans)[0, 1]  # dirt's second subgoal: later than the first
    full = pipe.subgoal_starts(jax.random.PRNGKey(8), worlds, [w], [row], pipe.empty_memory(), per_context=4)
    old = pipe.cfg
    try:
        pipe.cfg = dataclasses.replace(old, start_quorum=0.25)
        part = pipe.subgoal_starts(jax.random.PRNGKey(8), worlds, [w], [row], pipe.empty_memory(), per_context=4)
    finally:
        pipe.cfg = old
    assert part["env_steps"] <= full["env_steps"] and part["reached"].sum() <= full["reached"].sum()
    assert part["reached"].sum() >= 1 or bool(np.all(~full["reached"]))
    # the worlds that reached their start did so at the same step as in the full batch (the same episode so far)
    both = part["reached"] & full["reached"]
    assert np.array_equal(part["step"][both], full["step"][both])
