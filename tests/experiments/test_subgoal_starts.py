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
    assert len(set(gen["world_hash"])) == 6  # and at their resets (the identity the run records)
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
    # the recorded identities: every head's three sets, and an evaluation's worlds, share no world
    hs = [t["start_worlds"]["hashes"] for t in h["trained"]]
    for t, x in zip(h["trained"], hs):
        assert len(x["bank"]) == t["start_worlds"]["bank"] and len(x["start"]) == len(x["decide_start"]) == cfg.adapt.own_copies
    ev = adapt.evaluate_frozen(pipe, worlds, cfg.trials, st.memory, seed=0)
    assert len(set(ev["world_hash"])) == worlds.n
    ov = starts_lib.start_overlaps([x for x, sp_ in zip(hs, split) if sp_["reached"] >= 2 * cfg.adapt.own_copies + 1],
                                   ev["world_hash"])
    assert ov["heads"] >= 1 and ov["bank_held"] == ov["decide_report"] == ov["evaluation"] == 0, ov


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


def test_start_overlaps_by_hand():
    heads = [{"bank": ["a", "b"], "start": ["c", "c"], "decide_start": ["d"]},  # disjoint
             {"bank": ["a", "e"], "start": ["e"], "decide_start": ["e"]},  # bank & held, decide & report
             {"bank": ["f"], "start": ["g"], "decide_start": ["h"]}]  # "g" is an evaluation world
    assert starts_lib.start_overlaps(heads, ["x", "g"]) == {"heads": 3, "bank_held": 1, "decide_report": 1,
                                                            "evaluation": 1}
    assert starts_lib.world_hashes(np.zeros((2, 2, 2, 2), np.uint8))[0] == starts_lib.world_hashes(np.zeros((1, 2, 2, 2), np.uint8))[0]


def test_trail_config_is_checked():
    from moec_jax.adapt.pipeline import PipelineConfig
    with pytest.raises(ValueError, match="ppo_trail_slots=2 needs ppo_starts='subgoal_start'"):
        PipelineConfig(ppo_trail_slots=2)
    with pytest.raises(ValueError, match="ppo_trail_slots=-1 must be >= 0"):
        PipelineConfig(ppo_starts="subgoal_start", ppo_trail_slots=-1)
    c = PipelineConfig(ppo_starts="subgoal_start", ppo_cfail_share=0.0, ppo_trail_slots=2)
    assert (c.bank_slots, c.trail_bank) == (3 + 2, 32)


def test_trail_starts_and_layout_by_hand():
    """Reverse-curriculum starts: only the bank's worlds whose segment succeeded, entries before the success, nearest
    first; the layout puts them in each bank world's first slots (near, then farther), C_fail worlds untouched."""
    ok = np.array([1, 0, 1, 1], bool)
    at = np.array([[10, 20, -1], [5, 6, 7], [40, 50, 60], [3, -1, -1]])
    end = np.array([25, 9, 55, 3])
    # world 0: 25-20=5, 25-10=15; world 1 failed; world 2: 55-50=5, 55-40=15 (60 is after the success);
    # world 3: its only entry is at the success step; world 2 is not in this head's bank in the second call
    assert starts_lib.trail_starts([0, 1, 2, 3], ok, at, end) == [(0, 1), (2, 1), (0, 0), (2, 0)]
    assert starts_lib.trail_starts([0, 1], ok, at, end) == [(0, 1), (0, 0)]
    lay = starts_lib.bank_layout(4, 1, 3, 5)  # [[-1,-1,-1],[0,3,1],[1,4,2],[2,0,3]]
    t = starts_lib.trail_layout(lay, 1, 2, 5, offset=8)  # runs [8, 9, 10] and [11, 12]
    assert t.tolist() == [[-1, -1, -1], [8, 11, 1], [9, 12, 2], [10, 11, 3]]
    assert np.array_equal(starts_lib.trail_layout(lay, 1, 2, 0, offset=8), lay)  # no trail: the bank as it was
    assert starts_lib.trail_layout(lay, 1, 2, 1, offset=8).tolist() == [[-1, -1, -1], [8, 3, 1], [8, 4, 2], [8, 0, 3]]


def test_trail_follows_the_segment_and_keeps_the_starts(setup):
    """With ``ppo_trail_slots`` the generation plays each world on through its subgoal: the start snapshots are those
    of the plain generation on the same keys; each ring entry lies after the start, at a multiple of the stride,
    before the success of a segment that succeeded, with the subgoal not yet done; a round's sets lay the trail out
    in the first slot of each PPO bank world."""
    import dataclasses
    from moec_jax.adapt.pipeline import Pipeline
    cfg, pipe, worlds = setup
    # a failure window as long as the episode, so the tiny random controller has the time to mine its dirt
    tcfg = dataclasses.replace(pipe.cfg, ppo_trail_slots=1, ppo_trail_len=4, ppo_trail_stride=3,
                               failure=dataclasses.replace(pipe.cfg.failure, window={v: 150 for v in pipe.cfg.failure.window},
                                                           budget={v: 150 for v in pipe.cfg.failure.budget}))
    tp = Pipeline(pipe.policy, pipe.base_params, pipe.cp.encoder, pipe.spec.enc_cfg, tcfg, worlds.n, log=lambda s: None)
    w, row = 0, np.asarray(worlds.plans)[0, 0]
    key, mem = jax.random.PRNGKey(8), pipe.empty_memory()
    plain = pipe.subgoal_starts(key, worlds, [w], [row], mem, per_context=8)
    gen = tp.subgoal_starts(key, worlds, [w], [row], mem, per_context=8)
    assert plain["trail"] is None and np.array_equal(gen["step"], plain["step"])
    for i in np.flatnonzero(gen["reached"]):
        assert _hash(gen["states"], i) == _hash(plain["states"], i)
    tr = gen["trail"]
    assert tr["at"].shape == (8, 4) and gen["env_steps"] >= plain["env_steps"]
    assert tr["ok"].any(), tr  # the tiny random controller does mine dirt
    for i in np.flatnonzero(tr["ok"]):
        for k in np.flatnonzero(tr["at"][i] >= 0):
            s = jax.tree.map(lambda x: jnp.asarray(x[i, k]), tr["states"])
            assert gen["step"][i] < tr["at"][i, k] < tr["end"][i] and tr["at"][i, k] % 3 == 0
            assert int(s.step) == tr["at"][i, k] and not bool(task_lib.subgoal_done(s, jnp.asarray(row)))
            assert int(s.biome) == int(gen["states"].biome[i])
    # the round's sets: the trail starts of each head come from its bank worlds and fill the first slot of each
    # bank world's row; the distinct-world count maps them to those worlds
    cfail = jax.tree.map(lambda x: jnp.stack([jnp.asarray(x[0])] * 2), gen["states"])
    bank, held, split, g2 = rounds_lib.subgoal_start_sets(tp, key, worlds, mem, [w, w], [row, row], cfail, 1)
    assert len(bank) == 4 and split[0]["trail"] == int(bank[2][0]) and 1 <= split[0]["trail_worlds"] <= len(split[0]["bank"])
    M = tcfg.ppo_start_bank
    for q in range(int(bank[2][0])):
        assert split[0]["bank"][int(bank[3][0, q])] in np.flatnonzero(g2["trail"]["ok"])
        ix = (M + q, int(bank[3][0, q]))
        a, b = (np.asarray(bank[0].blocks[0, i]) for i in ix)
        assert (a != b).mean() < 0.01 and int(bank[0].step[0, ix[0]]) > int(bank[0].step[0, ix[1]])  # the same
        # world, later, a few mined or placed cells apart
    params = jax.tree.map(lambda x: np.stack([np.asarray(x)[w]] * 2), worlds.params)
    st, _ = tp.start_states(jax.random.split(key, 2), cfail, params, bank=bank)
    E, Fc = tcfg.ppo_envs, tcfg.ppo_cfail_envs
    assert st.pos.shape[:3] == (2, E, tcfg.bank_slots) and tp._layout.shape == (2, E, tcfg.bank_slots)
    assert (tp._layout[0, Fc:, 0] < int(bank[1][0])).all()  # slot 0: trail starts, counted as their bank worlds
    for i in range(Fc, E):
        assert int(st.step[0, i, 0]) > int(g2["step"][split[0]["bank"][int(tp._layout[0, i, 0])]])
