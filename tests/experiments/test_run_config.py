"""experiments.run: config validation, overrides, and the evaluation protocol on a tiny world."""
from __future__ import annotations

import json

import numpy as np
import pytest

from envs import tasks as task_lib

from experiments import config as C, report, run
from experiments.report import markdown_table
from moec_jax import adapt
from moec_jax.rl.rollout import evaluate_tasks


def test_presets_validate_and_overrides_convert():
    for name in C.PRESETS:
        assert C.preset(name).task_names()
    cfg = C.apply_overrides(C.preset("default"), ["trials=3", "tasks=Wooden,stick", "seed=7"])
    assert cfg.trials == 3 and cfg.seed == 7 and cfg.tasks == ("Wooden", "stick")
    assert len(cfg.task_names()) == 13  # stick is in Wooden: no duplicates
    with pytest.raises(ValueError, match="did you mean trials"):
        C.apply_overrides(cfg, ["trails=3"])
    nested = C.apply_overrides(cfg, ["adapt.moec.tau=0.2", "adapt.failure.budget=mine:800", "study.ppo_updates=2"])
    assert nested.adapt.moec.tau == 0.2 and nested.adapt.failure.budget["mine"] == 800 and nested.study.ppo_updates == 2
    assert C.load_run_config.__doc__ and C.RunConfig().to_dict()["adapt"]["moec"]["tau"] == 0.1
    with pytest.raises(ValueError, match="trials"):
        C.apply_overrides(cfg, ["trials=0"])
    with pytest.raises(ValueError, match="int"):
        C.apply_overrides(cfg, ["trials=many"])
    with pytest.raises(KeyError, match="Closest"):
        C.preset("papr")


def test_cli_rejects_bad_arguments_before_work(capsys):
    with pytest.raises(SystemExit):
        run.parse(["--tasks", "iron_pikaxe"])
    assert "iron_pickaxe" in capsys.readouterr().err


def test_evaluate_runs_one_episode_per_world(sp):
    res = evaluate_tasks(["dirt"], trials=2, seed=0, sp=sp, chunk=750)
    r = res["tasks"]["dirt"]
    assert r["trials"] == 2 and 0 <= r["successes"] <= 2 and r["max_steps"] == 1500
    assert res["groups"]["Subgoal"]["tasks"] == 1
    assert "| dirt | Subgoal | 2 |" in markdown_table(res, "t")


def test_repeated_set_accumulates_and_a_key_twice_is_an_error(capsys):
    cfg, _ = run.parse(["--set", "trials=5", "--set", "seed=3", "adapt_rounds=1"])
    assert (cfg.trials, cfg.seed, cfg.adapt_rounds) == (5, 3, 1)
    with pytest.raises(SystemExit):
        run.parse(["--set", "trials=5", "--set", "trials=6"])
    assert "given twice" in capsys.readouterr().err


def test_a_run_directory_without_finished_work_is_reused(tmp_path):
    d = tmp_path / "half"
    d.mkdir()
    (d / "config.json").write_text('{"name": "something else"}')
    assert not run.has_finished_work(d)
    (d / "evals").mkdir()
    (d / "evals" / "base.json").write_text("{}")
    assert run.has_finished_work(d)


def test_overrides_are_validated_together_whatever_their_order():
    d = C.preset("default")
    for pairs in (["adapt.moec.delta_novel=0.3", "thresholds=manual"], ["thresholds=manual", "adapt.moec.delta_novel=0.3"]):
        cfg = C.apply_overrides(d, pairs)
        assert cfg.moec_config().delta_novel == 0.3
    assert C.apply_overrides(d, ["adapt.consolidate=false"]).adapt.consolidate is False


def test_batched_variants_are_sized_by_what_can_share_an_episode(tmp_path):
    """``eval_copies`` is capped by the maskable variants of one protocol (the memory check uses that), and
    a config.json written before the field existed compares equal to today's defaults."""
    import json
    from experiments import config as cfg_lib, run, seeds
    d = cfg_lib.preset("default")
    assert run.max_batch(d) == 2  # base and moec, under each of the two protocols
    ab = cfg_lib.apply_overrides(d, ["ablations=groups,memory_size,llm_judge"])
    assert run.max_batch(ab) == 2 + 6 + 6  # the LLM-judge variant has its own judge, so it runs alone
    old = json.loads(json.dumps(d.to_dict()))
    del old["eval_copies"]
    assert cfg_lib.normalised(old) == json.loads(json.dumps(d.to_dict()))
    # Pooling two committed runs (written before eval_copies existed), one of them now marked eval_copies=2:
    # neither the missing key nor the batching is a difference; another trials count still is.
    from pathlib import Path
    root = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "runs"
    a, b = (seeds.load(root / f"default_s{s}_48a62ca") for s in (0, 1))
    assert "eval_copies" not in a[0]
    pooled = seeds.pool([a, ({**b[0], "eval_copies": 2}, b[1])])
    assert pooled["seeds"] == [0, 1]
    with pytest.raises(ValueError, match="trials"):
        seeds.pool([a, ({**b[0], "trials": 3}, b[1])])


def test_pooled_full_fine_tuning_pairs_count_the_worlds_by_hand():
    """Two committed seeds of the default preset with the monolithic baseline: the pooled pairs against full
    fine-tuning (MoEC's, and full fine-tuning's against the base) are the wins and losses over both seeds' worlds."""
    from pathlib import Path
    from experiments import seeds
    root = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "runs" / "updates_32_d88559a" / "full_ft"
    runs = [seeds.load(root / f"seed_{s}") for s in (0, 1)]
    paired = seeds.pool(runs)["protocols"]["held_out"]["paired"]
    ev = [r["evaluations"] for _, r in runs]
    for a, b in (("moec", "full_ft"), ("full_ft", "base")):
        x = [w for e in ev for w in e[a]["world_success"]]
        y = [w for e in ev for w in e[b]["world_success"]]
        wins, losses = sum(p and not q for p, q in zip(x, y)), sum(q and not p for p, q in zip(x, y))
        got = paired[f"{a}_vs_{b}"]
        assert (got["wins"], got["losses"], got["worlds"]) == (wins, losses, len(x))
        assert got["diff"] == pytest.approx((wins - losses) / len(x))
    assert paired["moec_vs_full_ft"]["wins"] > paired["moec_vs_full_ft"]["losses"]  # these two seeds: +34 / -6
    md = seeds.markdown(seeds.pool(runs))
    assert "- full_ft vs base, all 120 worlds" in md and "(each seed fine-tunes its own policy, so" in md


def test_pooled_per_task_table_matches_each_seeds_task_rates_and_counts_the_trials_bar():
    """The pooled per-task table maps worlds to tasks as ``make_worlds`` lays them out: each task's pooled
    rate equals the mean of the seeds' own per-task rates (equal trials per seed); hand-made worlds check the
    paired counts and issue #17's trial bar."""
    from pathlib import Path
    from experiments import seeds
    root = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "runs" / "default_3seeds_88819d6"
    runs = [seeds.load(root / f"seed_{s}") for s in (0, 1, 2)]
    pooled = seeds.pool(runs)["protocols"]["held_out"]
    table = pooled["tasks_moec_vs_base"]
    assert list(table) == C.preset("default").task_names()
    for name, t in table.items():
        assert t["trials"] == 18
        for v, key in (("base", "b"), ("moec", "a")):
            assert t[key] == pytest.approx(np.mean([r["evaluations"][v]["tasks"][name]["success_rate"] for _, r in runs]))
    assert sum(t["wins"] for t in table.values()) == pooled["paired"]["moec_vs_base"]["wins"]
    rows = [r["evaluations"]["moec"]["tasks"]["iron_pickaxe"] for _, r in runs]
    assert table["iron_pickaxe"]["expert_step_share"] == pytest.approx(
        sum(r["expert_steps"] for r in rows) / sum(r["expert_steps"] + r["base_steps"] + r["macro_steps"] for r in rows))
    assert pooled["trials_bar"] == {"min_trials": 50, "tasks_mixed": 9, "fewest_trials": 18, "met": False}
    # By hand: task a (3 worlds) base 1/3 -> mixed; task b (2 worlds) base 2/2 -> not mixed.
    t = seeds.per_task(["a", "a", "a", "b", "b"], [True, True, False, True, False], [True, False, False, True, True])
    assert t["a"] == {"trials": 3, "a": 2 / 3, "b": 1 / 3, "wins": 1, "losses": 0, "p_value": 1.0}
    assert (t["b"]["wins"], t["b"]["losses"]) == (0, 1)
    assert seeds.trials_bar(t, min_trials=3) == {"min_trials": 3, "tasks_mixed": 1, "fewest_trials": 3, "met": True}
    assert seeds.trials_bar(t, min_trials=4)["met"] is False
    assert seeds.trials_bar({"b": t["b"]})["met"] is False  # no task in (0, 1): nothing to meet, not met
    # The seed-level interval by hand: diffs 0.1, -0.1, 0.3 -> mean 0.1, sd 0.2, t(0.975, 2) = 4.3027.
    lo, hi = seeds.seed_interval([0.1, -0.1, 0.3])
    assert (lo, hi) == pytest.approx((0.1 - 4.3027 * 0.2 / np.sqrt(3), 0.1 + 4.3027 * 0.2 / np.sqrt(3)), abs=1e-4)
    assert seeds.seed_interval([0.1]) is None
    assert pooled["paired"]["moec_vs_base"]["diff_ci95_seeds"] == pytest.approx(
        seeds.seed_interval(pooled["paired"]["moec_vs_base"]["diff_per_seed"]))
    # A config this version cannot read (or a layout that does not match the evaluation) pools without the table.
    odd = [({**cfg, "removed_field": 1}, res) for cfg, res in runs]
    assert "tasks_moec_vs_base" not in seeds.pool(odd)["protocols"]["held_out"]
    cfg2, res2 = runs[2]
    assert seeds.world_tasks({**cfg2, "trials": 5}, res2["evaluations"]["base"]) is None
    # Per group: one task per group in the default preset, so a group's pooled counts are its task's.
    groups = pooled["groups"]
    assert list(groups) == [g for g in task_lib.GROUPS if g in groups] and len(groups) == 10
    it = groups["Iron"]
    assert it["mean"]["moec"] == pytest.approx(table["iron_pickaxe"]["a"])
    assert it["std"]["base"] == pytest.approx(np.std([r["evaluations"]["base"]["tasks"]["iron_pickaxe"]["success_rate"]
                                                      for _, r in runs], ddof=1))
    assert (it["moec_vs_base"]["wins"], it["moec_vs_base"]["losses"]) == (table["iron_pickaxe"]["wins"],
                                                                          table["iron_pickaxe"]["losses"])


def test_pooled_groups_by_hand_with_table2_variants():
    """Per group over two hand-made seeds, two tasks of one group and one of another, with a Table 2
    variant (``moec_w_log``) between the base and MoEC."""
    from experiments import seeds

    def ev(rates, worlds):
        tasks = {n: {"group": g, "success_rate": r} for (n, g), r in zip((("a", "G1"), ("b", "G1"), ("c", "G2")), rates)}
        return {"tasks": tasks, "world_success": worlds}

    per = [{"base": ev([1.0, 0.0, 0.5], [True, False, False, True]), "moec_w_log": ev([0.0, 0.0, 0.0], [False] * 4),
            "moec": ev([1.0, 1.0, 0.0], [True, True, False, False])},
           {"base": ev([0.0, 0.0, 1.0], [False, False, True, True]), "moec_w_log": ev([1.0, 1.0, 1.0], [True] * 4),
            "moec": ev([0.0, 1.0, 1.0], [False, True, True, True])}]
    assert seeds.table2_variants(per) == ["moec_w_log"]
    lay = ["a", "b", "c", "c"]  # task c has two worlds in each seed
    g = seeds.per_group(per, ["base", "moec_w_log", "moec"], [lay, lay])
    assert list(g) == ["G1", "G2"] and g["G1"]["tasks"] == 2
    assert g["G1"]["per_seed"] == {"base": [0.5, 0.0], "moec_w_log": [0.0, 1.0], "moec": [1.0, 0.5]}
    assert g["G1"]["mean"]["moec"] == pytest.approx(0.75) and g["G1"]["std"]["base"] == pytest.approx(np.std([0.5, 0], ddof=1))
    # G1's worlds (a, b in each seed): moec wins on b in seed 0 and on b in seed 1, never loses.
    assert g["G1"]["moec_vs_base"] == {"worlds": 4, "wins": 2, "losses": 0, "p_value": 0.5}
    assert (g["G2"]["moec_vs_base"]["wins"], g["G2"]["moec_vs_base"]["losses"]) == (0, 1)
    assert "moec_vs_base" not in seeds.per_group(per, ["base", "moec"], None)["G1"]


def test_pooled_report_averages_the_own_context_deaths_over_seeds():
    """Runs that record the own-context deaths pool them per seed; older runs pool without them."""
    import copy
    from pathlib import Path
    from experiments import seeds
    root = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "runs" / "default_3seeds_88819d6"
    runs = [seeds.load(root / f"seed_{s}") for s in (0, 1)]
    assert "own_context_deaths" not in seeds.pool(runs)["protocols"]["held_out"]
    runs = copy.deepcopy(runs)
    for (_, res), (before, after) in zip(runs, ((0.0, 0.25), (0.5, 0.25))):
        res["summary"]["own_context"]["inserted"].update(own_deaths_before=before, own_deaths_after=after,
                                                         fresh_deaths_before=0.0, fresh_deaths_after=0.125)
    pooled = seeds.pool(runs)
    d = pooled["protocols"]["held_out"]["own_context_deaths"]
    assert d["own_deaths_before"] == [0.0, 0.5] and d["fresh_deaths_after"] == [0.125, 0.125]
    assert "own context 25.0 -> 25.0 %, fresh worlds of the context 0.0 -> 12.5 %." in seeds.markdown(pooled)
    assert "own_context_by_tag" not in pooled  # the heads themselves do not record deaths in these runs


def test_own_context_by_tag_by_hand():
    from experiments import seeds

    def head(subgoal, inserted, ok, died):
        sets = {s: {"base": ok[0], "expert": ok[1]} for s in ("report", "fresh")}
        return {"subgoal": subgoal, "inserted": inserted,
                "own": {**sets, "deaths": {s: {"base": died[0], "expert": died[1]} for s in ("report", "fresh")}}}
    a = {"rounds": [{"trained": [head("mine iron_ore x3", True, (0.5, 1.0), (0.0, 0.25)),
                                 head("mine logs x1", False, (0.0, 0.0), (1.0, 1.0))]}]}
    b = {"rounds": [{"trained": [head("mine iron_ore x5", True, (0.0, 0.5), (0.5, 0.75))]}]}
    t = seeds.own_context_by_tag([a, b])
    assert list(t) == ["iron_ore", "logs"]
    assert (t["iron_ore"]["trained"], t["iron_ore"]["heads"]) == (2, 2)
    assert (t["logs"]["trained"], t["logs"]["heads"]) == (1, 0)  # trained, not inserted: no means
    assert t["logs"]["report"] == {"base": None, "expert": None}
    assert t["iron_ore"]["report"] == {"base": 0.25, "expert": 0.75}
    assert t["iron_ore"]["report_deaths"] == {"base": 0.25, "expert": 0.5}
    del b["rounds"][0]["trained"][0]["own"]["deaths"]
    assert seeds.own_context_by_tag([a, b]) is None  # a run from before the check counted deaths
    md = seeds.markdown({"seeds": [0], "runs": ["r"], "protocols": {}, "wall_s": [1.0],
                         "own_context_by_tag": seeds.own_context_by_tag([a])})
    assert "| iron_ore | 1 | 1 | 50.0 -> 100.0 | 0.0 -> 25.0 | 50.0 -> 100.0 | 0.0 -> 25.0 |" in md
    assert "| logs | 1 | 0 | - | - | - | - |" in md


def test_run_clock_records_compiles_per_process_and_stops_listening_when_closed(tmp_path):
    import jax
    import jax.numpy as jnp

    from experiments.report import compile_note

    clock = run.RunClock(tmp_path)
    jax.jit(lambda x: jnp.sin(x) * 3.25)(jnp.ones(7)).block_until_ready()  # a program no other test compiles
    got = dict(clock.compile)
    assert got["compiles"] >= 1 and got["compile_s"] > 0 and got["trace_s"] > 0
    clock.tick()
    clock.close()
    jax.jit(lambda x: jnp.cos(x) * 1.75)(jnp.ones(5)).block_until_ready()
    assert clock.compile == got  # closed: later compiles are not this run's
    saved = json.loads((tmp_path / "wall.json").read_text())
    assert saved["compile"] == [got] and len(saved["processes"]) == 1
    again = run.RunClock(tmp_path)  # a resumed process adds its own record
    again.close()
    meta = again.meta()
    assert meta["compile_processes"][0] == got and len(meta["compile_processes"]) == 2
    assert meta["compile"]["compiles"] == got["compiles"] + again.compile["compiles"]
    assert f"XLA compile {got['compile_s'] + again.compile['compile_s']:.0f} s" in compile_note(meta)
    assert compile_note({"wall_s": 1.0}) == ""  # runs from before the record


def test_resume_relocates_a_gone_checkouts_shipped_checkpoints_and_records_the_move(tmp_path):
    import dataclasses
    from moec_jax.nets.pretrained import DEFAULT_BACKBONE, DEFAULT_ENCODER
    gone = dataclasses.replace(C.preset("default"), backbone="/gone/checkout/moec_jax/checkpoints/backbone",
                               encoder_ckpt="/my/own/encoder")
    cfg, notes = C.relocate_shipped(gone)
    # The shipped backbone of a checkout that is gone -> this install's; a user's own path is left as saved.
    assert cfg.backbone == DEFAULT_BACKBONE and cfg.encoder_ckpt == "/my/own/encoder" != DEFAULT_ENCODER
    assert len(notes) == 1 and "/gone/checkout" in notes[0]
    assert C.relocate_shipped(cfg) == (cfg, [])  # an existing path is never moved
    (tmp_path / "config.json").write_text(json.dumps(gone.to_dict()))
    run.record_relocation(tmp_path, cfg)
    run.record_relocation(tmp_path, cfg)  # a second resume from the original config records it again, appended
    moved = run.meta(cfg, 0.0, tmp_path)["relocated"]
    assert [(m["field"], m["from"], m["to"]) for m in moved] == [
        ("backbone", "/gone/checkout/moec_jax/checkpoints/backbone", DEFAULT_BACKBONE)] * 2
    assert "relocated" not in run.meta(cfg, 0.0)


def test_route_gammas_are_validated_and_name_their_variants():
    d = C.preset("default")
    assert C.apply_overrides(d, ["route_gammas=0.55,0.9"]).route_gammas == (0.55, 0.9)
    assert adapt.route_variant(0.6) == "moec_route_0.60"
    for bad, needle in (("route_gammas=0.605", "two decimals"), ("route_gammas=0.6,0.6", "each once"),
                        ("route_gammas=1.5", "route_gammas: 1.5"), ("route_gammas=", "at least one")):
        with pytest.raises(ValueError, match=needle):
            C.apply_overrides(d, [bad])
    cfg = C.apply_overrides(d, ["ablations=route_radius", "route_gammas=0.7"])
    names = dict(run.variants(cfg, None))
    assert names["moec_route_0.70"] == {"memory": "all", "gamma_route": 0.7}
    assert cfg.with_routing(gamma_route=0.7).pipeline_config().moec.gamma_route == 0.7
    assert cfg.pipeline_config().moec.gamma_route == 0.5  # the run's own routing is untouched
    eq18 = dict(run.variants(C.apply_overrides(d, ["ablations=eq18_routing"]), None))
    assert eq18["moec_eq18"] == {"memory": "all", "routing_variant": "uncertainty"}
    both = C.apply_overrides(d, ["ablations=eq18_routing,llm_judge"]).with_routing(routing_variant="uncertainty")
    assert both.pipeline_config().moec.routing_variant == "uncertainty" and both.ablations == ("llm_judge",)
    with pytest.raises(ValueError, match="already is Eq. 18"):
        C.apply_overrides(d, ["ablations=eq18_routing", "adapt.moec.routing_variant=uncertainty"])


def test_shift_preset_targets_follow_the_written_rule_on_the_committed_measurements():
    """benchmarks/results/shift/SPLIT.md's rule, applied to its committed measurements, picks the preset's targets."""
    import json
    from pathlib import Path
    root = Path(__file__).resolve().parents[2] / "benchmarks/results/shift"
    card = json.loads((root / "contexts_card.json").read_text())["contexts"]
    keys = json.loads((root / "context_keys.json").read_text())["contexts"]
    tasks = C.SHIFT_TASKS

    def qualifies(c):
        v = card.get(c)
        if v is None or c not in keys:
            return False
        base = sum(v["tasks"][t]["base"] for t in tasks) / len(tasks)
        teacher = sum(v["tasks"][t]["teacher"] for t in tasks) / len(tasks)
        solves = all(v["tasks"][t]["teacher"] > 0 for t in tasks)
        return solves and 100 * (teacher - base) >= 25 and keys[c]["accuracy"] >= 0.9, 100 * (teacher - base)

    kinds = {"biome": ("taiga", "mountains"), "time": ("night", "hostile_night")}
    chosen = []
    for members in kinds.values():
        ok = [(qualifies(c)[1], c) for c in members if qualifies(c) and qualifies(c)[0]]
        chosen.append(max(ok)[1])
    assert tuple(chosen) == C.SHIFT_TARGETS
    p = C.preset("shift")
    assert p.contexts == C.SHIFT_TARGETS and p.source_contexts == ("source",) and "source" in p.protocols
    assert "full_ft" in p.baselines and p.trials % len(p.contexts) == 0
    assert all(task_lib.get_task(t).horizon == "short" for t in p.task_names())


def test_every_tool_that_replays_a_run_builds_its_protocol_worlds_in_their_contexts():
    """run.run_worlds / run.protocol_worlds: the one place a run's worlds are made (run, rundir and the replaying
    tools), so a shift run's replays play its target contexts, and its ``source`` protocol the source."""
    cfg = C.preset("shift")
    worlds = run.run_worlds(cfg)
    assert worlds.contexts == list(cfg.contexts) * (cfg.trials // 2) * len(cfg.task_names())
    by = run.protocol_worlds(cfg, worlds)
    assert by["held_out"] is worlds and by["rerun"] is worlds
    assert by["source"].contexts == ["source"] * worlds.n and by["source"].names == worlds.names
    assert run.run_worlds(C.preset("default")).contexts is None


def test_an_addition_to_a_finished_run_is_timed_apart_from_it(tmp_path):
    """Issue #46: a process resuming a finished run with new evaluations records its wall time under
    ``meta.additions[<what it changed>]``; ``meta.wall_s`` stays the run's own, with the run's commit and date."""
    import dataclasses

    from experiments import config as cfg_lib
    assert run.addition_name(tmp_path, cfg_lib.preset("paper")) is None  # nothing finished: it continues the run
    first = run.RunClock(tmp_path)
    first.tick()
    first.close()
    procs = json.loads((tmp_path / "wall.json").read_text())["processes"]  # what the run's last tick recorded
    head = {"wall_s": sum(procs), "wall_s_processes": procs}
    cfg = cfg_lib.preset("paper")
    write = lambda c, m: (tmp_path / "results.json").write_text(json.dumps({"meta": {**m, "config": c.to_dict()}}))  # noqa: E731
    write(cfg, {**head, "commit": "a" * 40, "date": "2026-12-24 00:00:00"})
    assert run.addition_name(tmp_path, cfg) == "resume"
    more = dataclasses.replace(cfg, ablation_episodes="all")
    name = run.addition_name(tmp_path, more)
    assert name == "ablation_episodes=all"
    both = dataclasses.replace(more, studies=("spread", "sequential"))
    assert run.addition_name(tmp_path, both) == "ablation_episodes=all studies=spread,sequential"
    add = run.RunClock(tmp_path, addition=name, headline={"commit": "a" * 40, "date": "2026-12-24 00:00:00"})
    add.close()
    m = add.meta()
    assert m["wall_s"] == head["wall_s"] and m["wall_s_processes"] == head["wall_s_processes"]
    assert m["commit"] == "a" * 40 and m["date"] == "2026-12-24 00:00:00"
    rec = m["additions"][name]
    assert len(rec["wall_s_processes"]) == 1 and rec["wall_s"] > 0 and len(rec["commits"]) == 1
    again = run.RunClock(tmp_path, addition=name)  # an interrupted addition resumed: its own second process
    again.close()
    m2 = again.meta()
    assert m2["wall_s"] == head["wall_s"] and len(m2["additions"][name]["wall_s_processes"]) == 2
    saved = json.loads((tmp_path / "wall.json").read_text())
    assert saved["processes"] == head["wall_s_processes"] and list(saved["additions"]) == [name]


def test_ablation_episodes_is_checked_and_the_paper_preset_defers():
    from experiments import config as cfg_lib
    p = cfg_lib.preset("paper")
    assert p.ablation_episodes == "shared" and p.studies == () and "llm_judge" not in p.ablations
    assert {"groups", "memory_size", "no_merge"} <= set(p.ablations)
    with pytest.raises(ValueError, match="ablation_episodes='some' is not one of"):
        cfg_lib.apply_overrides(p, ["ablation_episodes=some"])


def test_an_addition_takes_the_runs_own_time_from_its_results(tmp_path):
    """The headline time an addition keeps is the finished run's ``results.json`` meta, even where ``wall.json`` is
    gone or holds a garbled ``additions`` record."""
    head = {"wall_s": 12.5, "wall_s_processes": [10.0, 2.5], "compile_processes": [{"compiles": 3}, {"compiles": 1}],
            "commit": "b" * 40}
    (tmp_path / "wall.json").write_text(json.dumps({"processes": [1.0], "additions": ["not", "a", "dict"]}))
    clock = run.RunClock(tmp_path, addition="studies=spread", headline=head)
    clock.close()
    m = clock.meta()
    assert m["wall_s"] == 12.5 and m["wall_s_processes"] == [10.0, 2.5] and m["compile"]["compiles"] == 4
    assert m["commit"] == "b" * 40 and list(m["additions"]) == ["studies=spread"]
    (tmp_path / "wall.json").unlink()
    again = run.RunClock(tmp_path, addition="studies=spread", headline=head)
    again.close()
    assert again.meta()["wall_s"] == 12.5
