"""The expert-level evidence of issue #17 by hand: the failure-context calibration of the gates, the
evaluation protocols' keys, and the per-expert report (own context, PPO curve, routing in evaluation)."""
from __future__ import annotations

import numpy as np
import pytest

from experiments.analysis import expert_curves
from experiments import report
from moec_jax import adapt


def test_failure_context_thresholds_by_hand():
    # Three failures on one subgoal (verb 1, tag 7) and one on another: the same-subgoal pairs are
    # (0, 1), (0, 2), (1, 2) with cosines 0.6, 0.0, 0.8 (median 0.6); the other subgoal is ignored.
    rows = np.array([[1, 7, 1], [1, 7, 1], [1, 7, 1], [1, 9, 1]])
    z = np.array([[1.0, 0.0], [0.6, 0.8], [0.0, 1.0], [1.0, 0.0]])
    out = expert_curves.failure_thresholds(rows, z * 3.0)  # keys need not be unit length
    assert out["pairs"] == 3
    assert out["delta_novel"] == pytest.approx(0.4)  # 1 - median cosine
    assert out["delta_merge"] == pytest.approx(0.6 + 0.10)  # 1 - delta_novel + the paper's 0.85 - 0.75
    assert out["cos_quantiles"]["0.5"] == pytest.approx(0.6)
    assert expert_curves.failure_thresholds(rows[:1], z[:1]) == {"pairs": 0}


def test_protocol_keys():
    assert np.array_equal(np.asarray(adapt.protocol_key("held_out", 3)),
                          np.asarray(adapt.stream_key(3, adapt.EVAL_STREAM)))
    # Sec. 4.1's re-run: the first adaptation round's worlds, reset.
    assert np.array_equal(np.asarray(adapt.protocol_key("rerun", 3)),
                          np.asarray(adapt.stream_key(3, adapt.ADAPT_STREAM, 0)))
    with pytest.raises(ValueError, match="held_out"):
        adapt.protocol_key("heldout", 3)


def _trained(subgoal, inserted, slot, curve, before, after):
    t = {"task": "t", "subgoal": subgoal, "context": {"biome": "plains", "time": 0, "below_surface": 2},
         "inserted": inserted, "ppo": {"success_rate": curve[-1], "curve": {"success_rate": curve}},
         "own": {"fresh": {"base": 0.1, "expert": 0.2}, "budget": 100}, "own_before": before, "own_after": after}
    if slot is not None:
        t["slot"] = slot
    return t


def test_expert_rows_join_the_evaluation_routing_by_slot():
    ad = {"rounds": [
        {"round": 0, "trained": [_trained("mine logs x1", True, 0, [0.0, 0.5], 0.25, 0.5),
                                 _trained("mine dirt x1", False, None, [0.0, 0.0], 0.5, 0.25)], "merges": []},
        # round 1 reuses slot 0's neighbour 1 and merges 1 into 0
        {"round": 1, "trained": [_trained("mine logs x1", True, 1, [1.0, 1.0], 0.5, 1.0)],
         "merges": [{"kept": 0, "freed": 1}]}]}
    ev = {"experts": {"0": {"episodes": 4, "successes": 3, "steps": 120}}}
    rows = report.expert_rows(ad, ev)
    assert [r["slot"] for r in rows] == [0, None, 1]
    assert (rows[0]["eval_episodes"], rows[0]["eval_successes"], rows[0]["eval_steps"]) == (4, 3, 120)
    assert "eval_episodes" not in rows[1]  # not inserted: never routed
    assert rows[2]["eval_episodes"] == 0 and rows[2]["merged_away"] is True
    assert rows[0]["ppo_curve"] == [0.0, 0.5]
    md = report.expert_table(ad, ev)
    assert "4 (75 %), 120 steps" in md and "| 0 / 50 |" in md
    s = report.summary({}, ad)
    assert [e["own_after"] for e in s["experts"]] == [0.5, 0.25, 1.0]
    assert s["merges"] == 1


def test_expert_table_shows_the_own_context_deaths_where_the_run_records_them():
    ad = {"rounds": [{"round": 0, "trained": [_trained("mine iron_ore x3", True, 0, [0.5], 0.25, 0.75),
                                              _trained("mine logs x1", True, 1, [1.0], 0.5, 1.0)], "merges": []}]}
    md = report.expert_table(ad)
    assert "died" not in md and "Died" not in md  # a run from before the check counted deaths
    assert "own_deaths_before" not in report.own_context_summary(ad)["inserted"]
    deaths = ({"report": {"base": 0.0, "expert": 0.25}, "fresh": {"base": 0.125, "expert": 0.5}},
              {"report": {"base": 0.5, "expert": 0.0}, "fresh": {"base": 0.0, "expert": 0.0}})
    for t, d in zip(ad["rounds"][0]["trained"], deaths):
        t["own"]["deaths"] = d
    md = report.expert_table(ad)
    assert "| died, own / fresh |" in md
    assert "| 0 -> 25 / 12 -> 50 |" in md and "| 50 -> 0 / 0 -> 0 |" in md
    s = report.own_context_summary(ad)["inserted"]
    assert s["own_deaths_before"] == pytest.approx(0.25) and s["own_deaths_after"] == pytest.approx(0.125)
    assert s["fresh_deaths_before"] == pytest.approx(0.0625) and s["fresh_deaths_after"] == pytest.approx(0.25)
    assert "Died within the budget: own context 25.0% -> 12.5%, fresh worlds 6.2% -> 25.0%." in md


def _own(decide, decide_fresh, deaths=None):
    """An own-context check record: success rates (base, expert) on the two decision sets, and their death rates."""
    own = {"decide": {"base": decide[0], "expert": decide[1]},
           "decide_fresh": {"base": decide_fresh[0], "expert": decide_fresh[1]}}
    if deaths is not None:
        own["deaths"] = {"decide": {"base": deaths[0][0], "expert": deaths[0][1]},
                         "decide_fresh": {"base": deaths[1][0], "expert": deaths[1][1]}}
    return own


def test_insertion_decision_and_policies_by_hand():
    from moec_jax.adapt.rounds import admits
    from moec_jax.adapt.rounds import insertion_decision as decide

    def insertion_decision(own):  # the rates' verdicts (these records carry no per-copy outcomes: p_better None)
        d = decide(own)
        assert d.pop("p_better") is None
        return d
    # Seed 0's round-1 iron head of the three-round preset (slot 7, `seed_0_b1b347f`): better on both decision sets, but it died on
    # 3 of the 16 fresh decision worlds where the base head died on 1 (rates per set of 16; no death on C_fail's).
    iron = insertion_decision(_own((0.8125, 1.0), (0.5625, 0.75), ((0.0, 0.0), (0.0625, 0.1875))))
    assert iron == {"better": True, "safe": False}
    assert admits("always", iron) and admits("if_better", iron) and not admits("if_better_safe", iron)
    # Better and dying no more often (equal deaths count as safe): every policy admits it.
    ok = insertion_decision(_own((0.25, 0.5), (0.5, 0.5), ((0.125, 0.0), (0.0, 0.125))))
    assert ok == {"better": True, "safe": True} and admits("if_better_safe", ok)
    # Wins C_fail's copies, loses fresh worlds of its context: not better, even though it is safe.
    by_heart = insertion_decision(_own((0.0, 1.0), (0.625, 0.0625), ((0.0, 0.0), (0.0, 0.0))))
    assert by_heart == {"better": False, "safe": True}
    assert admits("always", by_heart) and not admits("if_better", by_heart) and not admits("if_better_safe", by_heart)
    # Equal success is not better.
    assert insertion_decision(_own((0.5, 0.5), (0.5, 0.5)))["better"] is False
    # Records from before deaths were counted: safe is unknown, and if_better_safe refuses to guess.
    old = insertion_decision(_own((0.0, 0.5), (0.5, 0.5)))
    assert old == {"better": True, "safe": None} and admits("if_better", old)
    with pytest.raises(ValueError, match="death counts"):
        admits("if_better_safe", old)
    with pytest.raises(ValueError, match="'sometimes'"):
        admits("sometimes", ok)


def test_insertion_sign_test_refuses_a_tie_and_needs_a_strict_paired_improvement():
    """PipelineConfig.insert_level: a one-sided exact sign test on the paired decision copies."""
    from moec_jax.adapt.rounds import insertion_decision, one_sided_sign_p
    assert one_sided_sign_p(0, 0) == 1.0 and one_sided_sign_p(3, 3) == pytest.approx(42 / 64)
    assert one_sided_sign_p(5, 0) == pytest.approx(1 / 32) and one_sided_sign_p(6, 1) == pytest.approx(8 / 128)

    def own(expert, base):  # decide: the first 4 copies, decide_fresh: the rest
        rate = lambda x: sum(x) / len(x)  # noqa: E731
        return {"decide": {"expert": rate(expert[:4]), "base": rate(base[:4])},
                "decide_fresh": {"expert": rate(expert[4:]), "base": rate(base[4:])},
                "outcomes": {"decide": {"expert": expert[:4], "base": base[:4]},
                             "decide_fresh": {"expert": expert[4:], "base": base[4:]}}}

    T, F = True, False
    tie = own([T, F, T, F, T, F, T, F], [F, T, F, T, T, F, T, F])  # 2 wins, 2 losses: rates equal
    assert insertion_decision(tie, 0.1)["better"] is False and insertion_decision(tie)["p_better"] == pytest.approx(11 / 16)
    one_up = own([T, T, F, F, T, T, F, F], [T, F, F, F, T, T, F, F])  # better by rates, 1 win 0 losses: p = 0.5
    assert insertion_decision(one_up)["better"] is True and insertion_decision(one_up, 0.1)["better"] is False
    clear = own([T, T, T, T, T, T, T, F], [F, F, F, F, F, T, F, F])  # 6 wins, 0 losses: p = 1/64
    assert insertion_decision(clear, 0.05)["better"] is True
    assert insertion_decision(clear)["p_better"] == pytest.approx(1 / 64)
    with pytest.raises(ValueError, match="outcomes"):
        insertion_decision({k: v for k, v in clear.items() if k != "outcomes"}, 0.1)


def test_insert_policy_is_checked_by_name():
    from moec_jax.adapt.pipeline import PipelineConfig
    assert PipelineConfig(insert="if_better_safe").insert == "if_better_safe"
    with pytest.raises(ValueError, match="if_better_safe"):
        PipelineConfig(insert="if_safe")


def test_expert_table_says_why_a_head_was_refused():
    ad = {"rounds": [{"round": 0, "trained": [_trained("mine iron_ore x3", False, None, [0.5], 0.25, 0.75),
                                              _trained("mine logs x1", False, None, [0.0], 0.5, 0.25),
                                              _trained("mine dirt x1", True, 0, [1.0], 0.5, 1.0),
                                              _trained("mine sand x1", False, None, [1.0], 0.5, 1.0)],
                      "merges": []}]}
    a, b, c, d = ad["rounds"][0]["trained"]
    a.update(better_on_decide=True, safe_on_decide=False, admitted=False)
    b.update(better_on_decide=False, safe_on_decide=True, admitted=False)
    c.update(better_on_decide=True, safe_on_decide=True, admitted=True)
    # d: a record from before the decision was stored (no "admitted"): no reason is invented.
    rows = report.expert_rows(ad)
    assert [r["refused"] for r in rows] == ["dies more", "not better", None, None]
    md = report.expert_table(ad)
    assert "| no (dies more) |" in md and "| no (not better) |" in md and "| yes |" in md and "| no |" in md


def test_world_experts_by_hand():
    from types import SimpleNamespace

    from moec_jax.adapt.evaluation import world_experts
    # 3 worlds, memory of 2 slots (usage columns: slot 0, slot 1, base head, macro executor).
    usage = np.array([[0, 5, 7, 1],   # world 0: 5 steps on slot 1
                      [0, 0, 9, 2],   # world 1: base head only
                      [3, 4, 0, 0]])  # world 2: both slots
    res = SimpleNamespace(usage=usage, expert_episodes=[(1, True), (0, False), (1, True), (1, False)],
                          expert_worlds=[0, 2, 2, 2])
    assert world_experts(res) == [[[1, 5, 1, 1]], [], [[0, 3, 1, 0], [1, 4, 2, 1]]]


def test_subgoal_from_follows_the_first_expert_subgoal_and_pairs_it_by_hand():
    from moec_jax.adapt.episodes import SubgoalFrom
    B, M = -1, -2  # base head, macro executor

    def trace(cols):  # per world (codes, ptr_acted, ptr after the step, live) over 6 steps -> [T, N] arrays
        e, a, p, lv = (np.array([c[k] for c in cols]).T for k in range(4))
        return {"expert": e, "ptr_acted": a, "ptr": p, "live": lv.astype(bool),
                "health": np.full(e.shape, 20.0, np.float32), "height": np.zeros(e.shape, np.int64)}

    ones = [1] * 6
    moec_cols = [
        # w0: base on subgoal 0, slot 2 takes subgoal 1 at step 2; step 4 acts on subgoal 2: done in 2 steps.
        ([B, B, 2, 2, 2, B], [0, 0, 1, 1, 2, 2], [0, 0, 1, 1, 2, 2], ones),
        # w1: slot 0 at step 1 on subgoal 0; the judge replans at step 3: failed, 3 steps (1, 2, 3).
        ([B, 0, 0, 0, B, B], [0] * 6, [0, 0, 0, -1, 0, 0], ones),
        # w2: never an expert.
        ([B, M, B, B, B, B], [0] * 6, [0] * 6, ones),
        # w3: slot 1 from step 0 on subgoal 0; the world ends after step 3 still on it (task solved).
        ([1, 1, 1, 1, 0, 0], [0] * 6, [0] * 6, [1, 1, 1, 1, 0, 0]),
        # w4: slot 3 at step 1, replanned on that very step: failed in 1 step.
        ([B, 3, B, B, B, B], [0] * 6, [0, -1, 0, 0, 0, 0], ones),
        # w5: slot 0 at step 0; subgoal 0 done by step 1 and the next one replans at step 2: still done.
        ([0, 0, B, B, B, B], [0, 0, 1, 0, 0, 0], [0, 0, -1, 0, 0, 0], ones),
        # w6: slot 1 at step 3 on subgoal 0.
        ([B, B, B, 1, 1, 1], [0] * 6, [0] * 6, ones),
    ]
    moec = SubgoalFrom(7)
    tr = trace(moec_cols)
    for a, b in ((0, 3), (3, 6)):  # two chunks
        moec.feed({k: v[a:b] for k, v in tr.items()})
    moec.finish([True, False, False, True, False, False, False])
    assert moec.t0.tolist() == [2, 1, -1, 0, 1, 0, 3] and moec.slot.tolist() == [2, 0, -1, 1, 3, 0, 1]
    assert moec.p0.tolist() == [1, 0, -1, 0, 0, 0, 0]
    has = [0, 1, 3, 4, 5, 6]
    assert moec.ok[has].tolist() == [True, False, True, False, True, False]
    assert moec.steps[has].tolist() == [2, 3, 4, 1, 2, 3]
    # The state left behind: health / height at the resolving step (w0: step 4), else at the last live one (w3: 3).
    hp = np.tile(np.arange(6, dtype=np.float32)[:, None] + 10, (1, 7))
    hp[:, 3] += 100
    again = SubgoalFrom(7)
    again.feed(tr | {"health": hp, "height": -hp.astype(np.int64)})
    again.finish([True, False, False, True, False, False, False])
    assert again.health[[0, 3]].tolist() == [14.0, 113.0] and again.height[0] == -14
    # The base's episode of the same worlds, followed from MoEC's starts.
    base_cols = [
        ([B] * 6, [0, 0, 1, 1, 1, 1], [0, 0, 1, 1, 1, 1], ones),  # w0: subgoal 1 never done, task failed
        ([B] * 6, [0, 0, 1, 1, 1, 1], [0, 0, 1, 1, 1, 1], ones),  # w1: done at step 2 (1 step)
        ([B] * 6, [0] * 6, [0] * 6, ones),
        ([B] * 6, [0, 1, 1, 1, 1, 1], [0, 1, 1, 1, 1, 1], ones),  # w3: done in 1 step
        ([B] * 6, [0] * 6, [0, -1, 0, 0, 0, 0], ones),  # w4: the base replans at t0 too, acting on subgoal 0
        ([B] * 6, [0, 0, 0, 0, 0, 0], [0] * 6, ones),  # w5: never done, task failed
        ([B] * 6, [0, 0, 0, -1, -1, -1], [0, 0, 0, -1, -1, -1], [1, 1, 1, 0, 0, 0]),  # w6: not live at t0
    ]
    base = SubgoalFrom(7, (moec.t0, moec.p0))
    base.feed(trace(base_cols))
    base.finish([False, True, False, True, False, False, False])
    assert base.agree.tolist() == [True, True, False, True, True, True, False]  # w2: no start; w6: not live at t0
    assert base.ok[[0, 1, 3, 4, 5]].tolist() == [False, True, True, False, False]
    assert base.steps[[0, 1, 3, 4, 5]].tolist() == [4, 1, 1, 1, 6]


def test_expert_attribution_pairs_each_slot_with_the_base_on_its_worlds():
    # 6 worlds: slot 3 ran on worlds 0, 1, 2 (world 2 with slot 5 too), slot 5 on 2 and 3; 4, 5 ran no slot.
    used = [[[3, 10, 1, 1]], [[3, 4, 1, 0]], [[3, 2, 1, 1], [5, 6, 1, 1]], [[5, 8, 2, 0]], [], []]
    ev = {"moec": {"world_experts": used, "world_success": [True, False, True, False, True, False]},
          "base": {"world_success": [False, True, False, True, True, False]}}
    at = report.expert_attribution(ev)
    s3, s5 = at["slots"]["3"], at["slots"]["5"]
    assert (s3["worlds"], s3["successes"], s3["ref_successes"], s3["wins"], s3["losses"]) == (3, 2, 1, 2, 1)
    assert s3["p_value"] == pytest.approx(1.0)  # 3 discordant, min 1: 2 * (1 + 3) / 8 = 1
    assert (s3["alone"]["worlds"], s3["alone"]["wins"], s3["alone"]["losses"]) == (2, 1, 1)
    assert (s5["worlds"], s5["wins"], s5["losses"], s5["alone"]["worlds"], s5["alone"]["losses"]) == (2, 1, 1, 1, 1)
    assert at["none"] == {"worlds": 2, "successes": 1, "ref_successes": 1, "wins": 0, "losses": 0, "p_value": 1.0}
    ad = {"rounds": [{"round": 0, "trained": [_trained("mine logs x1", True, 3, [1.0], 0.0, 1.0)], "merges": []}]}
    ev["moec"]["experts"] = {"3": {"episodes": 3, "successes": 2, "steps": 16}}
    assert report.expert_rows(ad, ev["moec"], at)[0]["eval_vs_base"] == s3
    assert "| 3: 2 vs 1 (+2/-1, p = 1.00); alone 2: 1 vs 1 |" in report.expert_table(ad, ev["moec"], at)
    assert report.summary(ev, ad)["experts"][0]["eval_vs_base"] == s3
    assert "consistent with both playing the same episode" in report.attribution_note(ev)[0]
    ev["moec"]["world_success"][5] = True  # an unrouted world that differs: the note must say so
    assert "they differ although no expert ran" in report.attribution_note(ev)[0]
    assert report.expert_attribution({"moec": {"world_success": [True]}, "base": {"world_success": [True]}}) is None


def _run(seed, base, moec, rerun_moec):
    ev = lambda ws: {"tasks": {"t": {"success_rate": float(np.mean(ws))}}, "world_success": ws}  # noqa: E731
    cfg = {"seed": seed, "name": f"s{seed}", "out_root": "runs", "trials": len(base), "protocols": ["held_out", "rerun"]}
    res = {"evaluations": {"base": ev(base), "moec": ev(moec), "base@rerun": ev(base), "moec@rerun": ev(rerun_moec)},
           "summary": {"own_context": {"inserted": {"gain_points": 10.0 * (seed + 1)}}, "merges": seed},
           "meta": {"wall_s": 100.0}}
    return cfg, res


def test_seeds_pool_worlds_across_seeds_and_refuse_mixed_configurations():
    from experiments import seeds
    runs = [_run(0, [True, False, False, True], [True, True, False, True], [True] * 4),
            _run(1, [False, False, True, True], [True, False, True, True], [False] * 4)]
    out = seeds.pool(runs)
    h = out["protocols"]["held_out"]
    assert h["per_seed"]["base"] == [0.5, 0.5] and h["per_seed"]["moec"] == [0.75, 0.75]
    assert h["mean"]["moec"] == pytest.approx(0.75) and h["std"]["moec"] == pytest.approx(0.0)
    pr = h["paired"]["moec_vs_base"]
    assert (pr["wins"], pr["losses"], pr["both"], pr["worlds"]) == (2, 0, 4, 8)  # the 8 worlds of both seeds
    assert pr["p_value"] == pytest.approx(0.5) and pr["diff_per_seed"] == [0.25, 0.25]
    r = out["protocols"]["rerun"]["paired"]["moec_vs_base"]
    assert (r["wins"], r["losses"]) == (2, 2)
    assert h["own_context_gain_points"] == [10.0, 20.0] and h["merges"] == [0, 1]
    assert "moec vs base, all 8 worlds" in seeds.markdown(out)
    assert "experts_by_tag" not in h and h["runs_without_world_experts"] == 2  # no per-world records
    assert "do not record which experts each world ran" in seeds.markdown(out)
    # With the records: seed 0's world 1 ran a logs expert (slot 2), seed 1's worlds 0 and 2 the iron_ore
    # expert (slot 0), world 2 the logs one (slot 1) too.
    runs[0][1]["evaluations"]["moec"]["world_experts"] = [[], [[2, 5, 1, 1]], [], []]
    runs[0][1]["adaptation"] = {"memory": {"logs": [{"slot": 2}]}}
    runs[1][1]["evaluations"]["moec"]["world_experts"] = [[[0, 3, 1, 0]], [], [[0, 1, 1, 0], [1, 2, 1, 1]], []]
    runs[1][1]["adaptation"] = {"memory": {"iron_ore": [{"slot": 0}], "logs": [{"slot": 1}]}}
    bt = seeds.pool(runs)["protocols"]["held_out"]["experts_by_tag"]
    assert {t: (c["worlds"], c["successes"], c["ref_successes"], c["wins"], c["losses"]) for t, c in bt.items()} == {
        "logs": (2, 2, 1, 1, 0), "iron_ore": (2, 2, 1, 1, 0), "(no expert)": (5, 3, 3, 0, 0)}
    assert "| iron_ore | 2 | 2 | 1 | +1 / -0 |" in seeds.markdown(seeds.pool(runs))
    bad = _run(2, [True], [True], [True])
    bad[0]["trials"] = 9
    with pytest.raises(ValueError, match="trials"):
        seeds.pool([runs[0], bad])
    with pytest.raises(ValueError, match="repeat"):
        seeds.pool([runs[0], runs[0]])


def test_seeds_pool_runs_that_read_the_shipped_checkpoints_from_different_checkouts():
    from experiments import seeds
    from experiments.config import shipped_checkpoint
    runs = [_run(0, [True, False], [True, True], [True, True]), _run(1, [False, True], [True, True], [False, True])]
    runs[0][0].update(backbone="/work/a/moec_jax/checkpoints/backbone", encoder_ckpt="/work/a/moec_jax/checkpoints/encoder")
    runs[1][0].update(backbone="/srv/b/moec_jax/checkpoints/backbone", encoder_ckpt="/srv/b/moec_jax/checkpoints/encoder")
    assert seeds.pool(runs)["protocols"]["held_out"]["paired"]["moec_vs_base"]["worlds"] == 4
    assert shipped_checkpoint("/work/a/moec_jax/checkpoints/backbone") == "moec_jax/checkpoints/backbone"
    assert shipped_checkpoint("/work/a/my_ckpts/backbone") is None
    runs[1][0]["backbone"] = "/srv/b/my_ckpts/backbone"  # a checkpoint of one's own is another configuration
    with pytest.raises(ValueError, match="backbone"):
        seeds.pool(runs)
    runs[1][0]["backbone"] = "/srv/b/moec_jax/checkpoints/encoder"  # the shipped encoder is not the backbone
    with pytest.raises(ValueError, match="backbone"):
        seeds.pool(runs)


def test_seeds_pool_moec_against_its_arm_without_merging_where_every_run_has_it():
    from experiments import seeds
    runs = [_run(0, [True, False], [True, True], [True, True]), _run(1, [False, True], [True, True], [False, True])]
    assert "moec_vs_moec_no_merge" not in seeds.pool(runs)["protocols"]["held_out"]["paired"]
    nm = lambda ws: {"tasks": {"t": {"success_rate": float(np.mean(ws))}}, "world_success": ws}  # noqa: E731
    runs[0][1]["evaluations"]["moec_no_merge"] = nm([False, True])  # seed 0: one world each way
    assert "moec_no_merge" not in seeds.pool(runs)["protocols"]["held_out"]["mean"]  # seed 1 has no such arm
    runs[1][1]["evaluations"]["moec_no_merge"] = nm([True, True])  # seed 1: nothing merged, the same worlds
    h = seeds.pool(runs)["protocols"]["held_out"]
    pr = h["paired"]["moec_vs_moec_no_merge"]
    assert (pr["wins"], pr["losses"], pr["both"], pr["worlds"]) == (1, 0, 3, 4)
    assert pr["diff_per_seed"] == [0.5, 0.0] and h["mean"]["moec_no_merge"] == pytest.approx(0.75)
    assert "moec vs moec_no_merge, all 4 worlds" in seeds.markdown(seeds.pool(runs))


def test_merge_gate_table_names_the_gate_that_failed():
    from experiments import report
    ad = {"rounds": [{"round": 1, "consolidation_passes": 2, "merge_gates": [
        {"subgoal": "iron_ore", "slots": [1, 7], "cos": 0.637, "success": [0.68, 0.75], "close": True,
         "reliable": False}]}, {"round": 0, "merge_gates": []}]}
    md = report.merge_gate_table(ad, 0.611, 0.05)
    assert "| 1 | 2 | iron_ore | 1, 7 | 0.637 | 0.68 / 0.75 | yes | no |" in md and "delta_merge = 0.611" in md
    assert report.merge_gate_table({"rounds": [{"round": 0}]}, 0.611, 0.05) == ""  # runs before the record


def test_first_expert_rows_and_counts_by_hand():
    from types import SimpleNamespace

    from experiments.analysis import expert_attribution as ea, first_expert as fe
    assert adapt.world_ends([True, False, False], [5, 5, 10], [10, 10, 10]) == ["solved", "died", "limit"]
    # 4 worlds: w0 and w1 ran slot 2 first, w2 slot 0; w3 no expert.  w1's base episode did not agree at t0.
    moec = SimpleNamespace(t0=np.array([3, 4, 0, -1]), slot=np.array([2, 2, 0, -1]), ok=np.array([True, True, False, False]),
                           steps=np.array([10, 7, 30, 0]), health=np.array([8.0, 1, 2, 3]), height=np.array([5, 1, 2, 3]))
    base = SimpleNamespace(agree=np.array([True, False, True, False]), ok=np.array([True, False, True, False]),
                           steps=np.array([20, 0, 12, 0]), health=np.array([18.0, 1, 2, 3]), height=np.array([9, 1, 2, 3]))
    evals = {"moec": {"world_success": [False, True, True, False],
                      "world_end": adapt.world_ends([False, True, True, False], [50, 9, 40, 100], [100] * 4)},
             "base": {"world_success": [True, False, False, False],
                      "world_end": adapt.world_ends([True, False, False, False], [30, 100, 100, 100], [100] * 4)}}
    rows, agree = fe.first_expert_rows(moec, base, evals, {2: "logs", 0: "iron_ore"})
    assert agree == {"started": 3, "agree": 2} and [r["world"] for r in rows] == [0, 2]
    assert rows[0] == {"world": 0, "slot": 2, "tag": "logs", "sub_ok": True, "sub_ref_ok": True, "steps": 10,
                            "ref_steps": 20, "ok": False, "ref_ok": True, "health": 8.0, "ref_health": 18.0,
                            "height": 5, "ref_height": 9, "end": "died", "ref_end": "solved", "death": None,
                            "ref_death": None}
    assert (rows[1]["end"], rows[1]["ref_end"]) == ("solved", "limit")
    c = fe.first_expert_counts(rows)
    assert (c["subgoal"]["successes"], c["subgoal"]["ref_successes"], c["subgoal"]["losses"]) == (1, 2, 1)
    assert c["subgoal"]["median_steps_both"] == [10.0, 20.0]  # only w0 completed it in both
    assert c["subgoal"]["mean_health_both"] == [8.0, 18.0] and c["subgoal"]["mean_height_both"] == [5.0, 9.0]
    assert (c["task"]["wins"], c["task"]["losses"]) == (1, 1)
    assert c["task"]["losses_by_end"] == {"died": 1, "limit": 0} and c["task"]["wins_by_ref_end"] == {"died": 0, "limit": 1}
    assert fe.first_expert_counts([])["subgoal"]["median_steps_both"] is None


def test_deaths_by_depth_by_hand(tmp_path):
    from experiments.analysis import expert_attribution as ea, first_expert as fe

    def row(height, ref_height, end, ref_end, sub=(True, True), tag="iron_ore"):
        return {"sub_ok": sub[0], "sub_ref_ok": sub[1], "height": height, "ref_height": ref_height, "end": end,
                "ref_end": ref_end, "tag": tag}
    rows = ([row(5, 9, "died", "solved")] * 3 + [row(5, 9, "limit", "died")]  # left deeper: MoEC 3, base 1
            + [row(9, 9, "solved", "died")] * 2 + [row(10, 9, "died", "limit")]  # as high or higher: 1 / 2
            + [row(5, 9, "died", "died"), row(5, 9, "solved", "limit"),  # no discordant death
               row(5, 9, "died", "solved", sub=(True, False))])  # subgoal not completed by both: left out
    d = fe.deaths_by_depth(rows)
    assert d["deeper"] == {"moec_died": 3, "base_died": 1, "p_value": 0.625}  # 2 * (1 + 4) / 16
    assert d["not_deeper"] == {"moec_died": 1, "base_died": 2, "p_value": 1.0}
    # Fisher's exact two-sided on [[3, 1], [1, 2]]: tables with margins (4, 3; 4, 3) and P <= P(observed).
    from math import comb
    p = [comb(4, a) * comb(3, 4 - a) / comb(7, 4) for a in range(1, 5)]  # a = the top-left cell
    assert abs(d["p_value"] - sum(x for x in p if x <= p[2] + 1e-12)) < 1e-9
    assert fe.deaths_by_depth([{"sub_ok": True, "sub_ref_ok": True, "end": "died", "ref_end": "solved"}]) is None
    assert fe.deaths_by_depth([])["p_value"] == 1.0
    # --repool: the pooled first-expert part made again from a saved attribution's rows, nothing re-played.
    base = {"world": 0, "slot": 1, "steps": 10, "ref_steps": 20, "ok": False, "ref_ok": True, "health": 20.0,
            "ref_health": 20.0}
    saved = {"command": "python -m experiments.analysis.expert_attribution runs/a", "commit": "abc", "protocol": "held_out",
             "wall_s": 1.0, "machine": {"cpu": "x"},
             "pooled": {"by_tag": {}, "none": {"worlds": 0, "successes": 0, "ref_successes": 0, "wins": 0, "losses": 0,
                                               "p_value": 1.0}},
             "runs": {"a": {"seed": 0, "experts": [], "none": {"worlds": 0, "successes": 0, "ref_successes": 0,
                                                               "wins": 0, "losses": 0, "p_value": 1.0},
                            "reproduced": {v: {"equal": True, "worlds_differing": 0} for v in ("base", "moec")},
                            "first_agree": {"started": 4, "agree": 4},
                            "first_rows": [base | r for r in rows[:4]]}}}
    src = tmp_path / "in.json"
    src.write_text(__import__("json").dumps(saved))
    out = ea.main(["--repool", str(src), "--out", str(tmp_path / "out")])
    assert out["pooled"]["deaths_by_depth"]["all"]["deeper"]["moec_died"] == 3
    assert out["pooled"]["first_agree"] == {"started": 4, "agree": 4}
    assert out["repooled"]["command"].endswith(f"--out {tmp_path / 'out'}")
    md = (tmp_path / "out" / "expert_attribution.md").read_text()
    assert "| iron_ore | 3 / 1 | 0.62 |" in md and "Pooled again" in md
    with pytest.raises(SystemExit):
        ea.main(["--repool", str(src)])  # no --out


def test_deaths_by_cause_and_the_report_death_table_by_hand():
    from experiments.analysis import first_expert as fe

    def death(cause, by="base", window=-1):
        return {"cause": cause, "by": by, "slot": 0 if by == "expert" else -1, "subgoal": "iron_ore",
                "expert_in_window": window, "damage": [0.0, 0.0, 0.0]}

    def row(end, ref_end, d=None, rd=None, sub=(True, True), tag="iron_ore"):
        return {"sub_ok": sub[0], "sub_ref_ok": sub[1], "end": end, "ref_end": ref_end, "death": d, "ref_death": rd,
                "tag": tag, "height": 0, "ref_height": 0, "steps": 1, "ref_steps": 1, "ok": False, "ref_ok": False,
                "health": 20.0, "ref_health": 20.0}
    rows = ([row("died", "solved", death("lava", "expert", 0))] * 5 + [row("died", "limit", death("mob", "base", 3))]
            + [row("solved", "died", rd=death("mob"))] * 2 + [row("limit", "died", rd=death("fall", "macro"))]
            + [row("died", "died", death("lava"), death("lava")),  # both died of lava: no source differs
               row("died", "died", death("lava"), death("mob")),  # both died: MoEC of lava, the base of a mob
               row("died", "solved", death("lava"), sub=(False, True))])  # first subgoal not completed by both
    d = fe.deaths_by_cause(rows)
    assert (d["worlds"], d["moec_died"], d["base_died"]) == (11, 6, 3)  # only one died: 6 MoEC, 3 base
    assert d["p_value"] == pytest.approx(2 * sum(__import__("math").comb(9, k) for k in range(4)) / 2 ** 9)
    assert d["cause"]["lava"] == {"moec_died": 6, "base_died": 0, "p_value": 0.03125}  # 2 / 2^6
    assert d["cause"]["mob"] == {"moec_died": 1, "base_died": 3, "p_value": 0.625}  # 2 (1 + 4) / 2^4
    assert d["cause"]["fall"] == {"moec_died": 0, "base_died": 1, "p_value": 1.0}
    assert d["moec_by"] == {"expert": 5, "base": 1, "macro": 0} and d["moec_expert_in_window"] == 6
    assert d["base_by"] == {"expert": 0, "base": 2, "macro": 1}
    # Without the death records (made before them): no table.
    assert fe.deaths_by_cause([row("died", "solved")]) is None
    md = "\n".join(fe.markdown(fe.pool(rows, {"started": 12, "agree": 12}), "## h"))
    assert "| iron_ore | 11 | 6 / 3 | 0.51 | 0 / 1 | 1.00 | 6 / 0 | 0.03 | 1 / 3 | 0.62 | 5 / 1 / 0 (6) |" in md
    # Per evaluation: every death by cause and by the head on the dying step.
    evals = {"base": {"world_death": [None, death("mob"), death("fall", "macro")]},
             "moec": {"world_death": [death("lava", "expert", 1), None, None]}}
    counts = report.death_table_counts(evals)
    assert counts["base"]["cause"] == {"fall": 1, "lava": 0, "mob": 1} and counts["moec"]["by"]["expert"] == 1
    table = report.death_table(counts)
    assert "| base | 2 | 1 | 0 | 1 | 0 | 1 | 1 | 0 | - |" in table
    assert "| moec | 1 | 0 | 1 | 0 | 1 | 0 | 0 | 1 | iron_ore 1 (lava 1) |" in table
    assert report.death_table_counts({"base": {}}) == {}


def _hand_first_expert_evals():
    """MoEC's and the base's evaluations of 3 worlds with their first_expert records, read by real
    ``SubgoalFrom``s off hand traces.  w0: slot 2 takes subgoal 0 at t=1 and completes it by t=2 (the base by
    t=1); w1: no expert; w2: slot 0 takes subgoal 0 at t=0 and is replanned at t=2 (the base never resolves it
    and solves the task)."""
    from experiments.analysis import first_expert as fe

    def trace(expert, acted, ptr):
        T = len(expert)
        return {"expert": np.array(expert), "ptr": np.array(ptr), "ptr_acted": np.array(acted),
                "live": np.ones((T, 3), bool), "health": np.full((T, 3), 20.0), "height": np.tile([5, 9, 7], (T, 1))}
    m = adapt.SubgoalFrom(3)
    m.feed(trace([[-1, -1, 0], [2, -1, 0], [2, -1, 0], [-2, -1, 0]],
                 [[0, 0, 0], [0, 0, 0], [0, 0, 0], [1, 0, 0]], [[0, 0, 0], [0, 0, 0], [0, 0, -1], [1, 0, 0]]))
    m.finish([True, False, False])
    b = adapt.SubgoalFrom(3, (m.t0, m.p0))
    b.feed(trace([[-1, -1, -1]] * 4, [[0, 0, 0], [0, 0, 0], [1, 0, 0], [1, 0, 0]], [[0, 0, 0], [0, 0, 0], [1, 0, 0], [1, 0, 0]]))
    b.finish([True, False, True])
    evals = {"moec": {"world_success": [True, False, False], "world_end": ["solved", "limit", "died"],
                      "first_expert": fe.record(m)},
             "base": {"world_success": [True, False, True], "world_end": ["solved", "limit", "solved"],
                      "first_expert": fe.record(b)}}
    return evals


def test_first_expert_records_pair_each_world_from_the_saved_evaluations():
    import json

    from experiments.analysis import first_expert as fe
    evals = json.loads(json.dumps(_hand_first_expert_evals()))  # through JSON, as a run saves them
    rows, agree = fe.from_evals(evals, {2: "logs", 0: "iron_ore"})
    assert agree == {"started": 2, "agree": 2}
    assert [(r["world"], r["slot"], r["tag"], r["sub_ok"], r["sub_ref_ok"], r["steps"], r["ref_steps"], r["end"],
             r["ref_end"]) for r in rows] == [(0, 2, "logs", True, True, 2, 1, "solved", "solved"),
                                              (2, 0, "iron_ore", False, True, 3, 4, "died", "solved")]
    pooled = fe.pool(rows, agree)
    assert pooled["first_all"]["task"]["losses"] == 1 and pooled["first_all"]["subgoal"]["losses"] == 1
    assert pooled["first_all"]["task"]["losses_by_end"] == {"died": 1, "limit": 0}
    md = "\n".join(fe.markdown(pooled, "## heading"))
    assert md.startswith("## heading") and "| iron_ore | 1 | 0 | 1 | +0 / -1 | 1.00 |" in md
    # A base evaluation that followed other starts is left out there; records missing: no pairing at all.
    bad = json.loads(json.dumps(evals))
    bad["base"]["first_expert"]["t0"][2] = 1
    assert fe.from_evals(bad, {})[1] == {"started": 2, "agree": 1}
    del bad["base"]["first_expert"]
    assert fe.from_evals(bad, {}) is None
    with pytest.raises(ValueError, match="lacks"):
        fe.from_record({"t0": [0]})


def test_report_carries_the_first_expert_pairing_per_slot():
    evals = _hand_first_expert_evals()
    for e in evals.values():
        e["tasks"] = {"wooden_pickaxe": {"success_rate": 0.5, "group": "Wooden"}}
    ad = {"rounds": [{"round": 0, "trained": [{"subgoal": "mine logs x1", "slot": 2, "inserted": True, "own_before": 0.0,
                                               "own_after": 0.5, "own": {"fresh": {"base": 0.0, "expert": 0.5}}}]}],
          "memory": {"logs": [{"slot": 2}], "iron_ore": [{"slot": 0}]}}
    first = report.first_expert_pooled(evals, ad)
    assert set(first["by_slot"]) == {"0", "2"} and first["by_slot"]["2"]["task"]["worlds"] == 1
    s = report.summary(evals, ad)
    assert s["first_expert"]["first_agree"] == {"started": 2, "agree": 2}
    assert s["experts"][0]["first_vs_base"]["subgoal"]["successes"] == 1
    md = report.expert_table(ad, None, None, first)
    assert "as first expert: MoEC vs base" in md and "1: subgoal 1 vs 1, task 1 vs 1 (+0/-0, p = 1.00)" in md
    assert report.first_expert_pooled({"moec": {}, "base": {}}, ad) is None
    assert "as first expert" not in report.expert_table(ad)


def test_seeds_pool_the_first_expert_pairing_over_runs():
    from experiments import seeds
    hand = _hand_first_expert_evals()
    runs = [_run(s, hand["base"]["world_success"], hand["moec"]["world_success"], [True] * 3) for s in (0, 1)]
    assert "first_expert" not in seeds.pool(runs)["protocols"]["held_out"]  # runs without the records
    for _, res in runs:
        for v in ("moec", "base"):
            res["evaluations"][v] |= {k: hand[v][k] for k in ("first_expert", "world_end")}
        res["adaptation"] = {"memory": {"logs": [{"slot": 2}], "iron_ore": [{"slot": 0}]}}
    out = seeds.pool(runs)
    fx = out["protocols"]["held_out"]["first_expert"]
    assert fx["first_agree"] == {"started": 4, "agree": 4} and fx["first_all"]["task"]["losses"] == 2
    assert fx["first_by_tag"]["logs"]["subgoal"]["worlds"] == 2
    assert "### Each world's first expert against the base from the same step, pooled over seeds" in seeds.markdown(out)
    assert "deaths" not in out["protocols"]["held_out"]  # runs without world_death
    assert out["protocols"]["held_out"]["runs_without_world_death"] == 2 and "no death table" in seeds.markdown(out)
    lava = {"cause": "lava", "by": "expert", "slot": 0, "subgoal": "iron_ore", "expert_in_window": 0, "damage": [0, 9, 0]}
    for _, res in runs:
        res["evaluations"]["moec"]["world_death"] = [None, None, lava]
        res["evaluations"]["base"]["world_death"] = [None, None, None]
    out = seeds.pool(runs)
    d = out["protocols"]["held_out"]["deaths"]
    assert d["moec"]["died"] == 2 and d["moec"]["cause"]["lava"] == 2 and d["moec"]["by"]["expert"] == 2
    assert d["base"]["died"] == 0
    assert "| moec | 2 | 0 | 2 | 0 | 2 | 0 | 0 | 2 | iron_ore 2 (lava 2) |" in seeds.markdown(out)
    # An expert subgoal only one seed has is summed over that seed.
    runs[1][1]["evaluations"]["moec"]["world_death"] = [None, lava | {"subgoal": "logs", "cause": "mob"}, lava]
    d = seeds.pool(runs)["protocols"]["held_out"]["deaths"]["moec"]["expert_subgoal"]
    assert d == {"iron_ore": {"fall": 0, "lava": 2, "mob": 0}, "logs": {"fall": 0, "lava": 0, "mob": 1}}


def test_batched_copies_read_first_experts_as_separate_evaluations_would():
    """Two copies (MoEC rows 0-2, base rows 3-5) of one random trace, fed in chunks: the lockstep readers give
    the records of a MoEC reader and a base reader fed their own rows; a lone base copy follows saved starts."""
    import json

    from experiments.analysis import first_expert as fe
    from experiments import run
    rng = np.random.default_rng(3)
    n, T = 3, 12
    trace = {"expert": rng.choice([-2, -1, 0, 1], size=(T, 2 * n)), "ptr": rng.integers(-1, 3, (T, 2 * n)),
             "ptr_acted": rng.integers(0, 3, (T, 2 * n)), "live": rng.random((T, 2 * n)) < 0.9,
             "health": rng.uniform(0, 20, (T, 2 * n)).astype(np.float32), "height": rng.integers(0, 20, (T, 2 * n)),
             "entropy": np.zeros((T, 2 * n))}
    chunks = [slice(0, 5), slice(5, 12)]
    hows = [{"memory": "all"}, {"memory": "empty"}]
    subs = run.first_expert_copies(hows, n)
    for c in chunks:
        subs.feed({k: v[c] for k, v in trace.items()})
    m, b = adapt.SubgoalFrom(n), None
    for c in chunks:
        m.feed({k: v[c, :n] for k, v in trace.items()})
    b = adapt.SubgoalFrom(n, (m.t0, m.p0))
    for c in chunks:
        b.feed({k: v[c, n:] for k, v in trace.items()})
    for sub in (m, b, *subs.subs.values()):
        sub.finish(np.zeros(n, bool))
    assert m.discover and (m.t0 >= 0).any()  # the trace has first experts to follow
    assert json.dumps(fe.record(subs.subs[0])) == json.dumps(fe.record(m))
    assert json.dumps(fe.record(subs.subs[1])) == json.dumps(fe.record(b))
    # MoEC already evaluated (resumed): the base copy alone follows its saved starts.
    lone = run.first_expert_copies([{"memory": "empty"}, {"memory": "groups"}], n, (m.t0, m.p0))
    for c in chunks:
        lone.feed({k: np.concatenate([v[c, n:], v[c, :n]], 1) for k, v in trace.items()})
    lone.subs[0].finish(np.zeros(n, bool))
    assert json.dumps(fe.record(lone.subs[0])) == json.dumps(fe.record(b))
    assert run.first_expert_copies([{"memory": "empty"}], n) is None  # nothing to follow
    # A follower's starts may be added before their step, never changed.
    f = adapt.SubgoalFrom(n, (np.full(n, -1), np.full(n, -1)))
    f.add_starts([2, -1, -1], [0, -1, -1])
    with pytest.raises(ValueError, match="changed"):
        f.add_starts([3, -1, -1], [0, -1, -1])
    f.feed({k: v[:5, :n] for k, v in trace.items()})
    with pytest.raises(ValueError, match="already fed"):
        f.add_starts([2, 4, -1], [0, 0, -1])
    with pytest.raises(ValueError, match="follows starts"):
        adapt.SubgoalFrom(n).add_starts([0] * n, [0] * n)


def test_first_expert_records_of_the_wrong_length_and_repool_arguments_are_refused(tmp_path):
    from experiments.analysis import expert_attribution as ea, first_expert as fe
    from experiments import seeds
    evals = _hand_first_expert_evals()
    evals["base"]["world_success"] = evals["base"]["world_success"][:2]
    with pytest.raises(ValueError, match="differ in length"):
        fe.from_evals(evals, {})
    src = tmp_path / "a.json"
    src.write_text("{}")
    for extra in (["--protocol", "rerun"], ["--compact-min", "0"]):
        with pytest.raises(SystemExit):
            ea.main(["--repool", str(src), "--out", str(tmp_path / "o"), *extra])
    with pytest.raises(SystemExit):  # not an attribution
        ea.main(["--repool", str(src), "--out", str(tmp_path / "o")])
    hand = _hand_first_expert_evals()
    runs = [_run(s, hand["base"]["world_success"], hand["moec"]["world_success"], [True] * 3) for s in (0, 1)]
    out = seeds.pool(runs)
    assert out["protocols"]["held_out"]["runs_without_first_expert"] == 2
    assert "do not record each world's first expert" in seeds.markdown(out)


def test_per_task_rows_follow_the_run_task_order():
    ev = {"base": {"tasks": {"a": {"success_rate": 0.5, "group": "G", "trials": 2},
                             "b": {"success_rate": 1.0, "group": "G", "trials": 2}}}}
    rows = lambda md: [line.split(" | ")[0] for line in md.splitlines()[2:]]  # noqa: E731
    assert rows(report.per_task(ev, ["base"], ["b", "a"])) == ["| b", "| a"]
    assert rows(report.per_task(ev, ["base"])) == ["| a", "| b"]  # the evaluation's own order


def test_report_summaries_recomputed_from_a_committed_run(tmp_path):
    """``python -m experiments.report RUN --summaries`` makes the saved summaries again from the evaluations: a
    committed run's come back equal but for the fields added since (``deaths_by_cause``: None without the
    records) and the task means' last bit (now an order-free ``math.fsum``; the run summed in its task order)."""
    import json
    import shutil
    from pathlib import Path
    src = Path(__file__).parents[2] / "benchmarks/results/runs/default_s0_51cfab9"
    run = tmp_path / "run"
    shutil.copytree(src, run)
    assert report.main([str(run), "--summaries"]) == 0
    old, new = (json.loads((d / "results.json").read_text()) for d in (src, run))
    assert new["summary"]["first_expert"].pop("deaths_by_cause") is None
    for p in new["summaries"].values():
        p["first_expert"].pop("deaths_by_cause")
    for a, b in [(new["summary"], old["summary"]), *zip(new["summaries"].values(), old["summaries"].values())]:
        for v in ("base", "moec"):
            assert a.pop(v) == pytest.approx(b.pop(v), rel=1e-15, abs=0)
    assert new == old
    # The committed report names the analysis commands where they lived when it was written.
    committed = (src / "report.md").read_text().replace("experiments.expert_attribution",
                                                         "experiments.analysis.expert_attribution")
    assert (run / "report.md").read_text().splitlines()[1:] == committed.splitlines()[1:]
