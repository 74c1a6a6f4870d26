"""experiments.run: config validation, overrides, and the evaluation protocol on a tiny world."""
from __future__ import annotations

import numpy as np
import pytest

from experiments import config as C, run
from experiments.report import markdown_table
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
