"""``experiments.analysis.paper_cost`` by hand: phases, shared episodes counted once, the linear model."""
import pytest

from experiments.analysis.paper_cost import cost_table, markdown


def _results():
    return {
        "meta": {"wall_s": 1000.0, "config": {"trials": 2, "tasks": ["a", "b"]}, "commit": "abc"},
        "adaptation": {"rounds": [
            {"round": 0, "wall_s": {"episode": 100.0, "subgoal_starts": 50.0, "ppo": 80.0, "own_context": 20.0},
             "trained": [1, 2, 3]},
            {"round": 1, "wall_s": {"episode": 60.0, "ppo": 40.0}, "trained": [1]},
        ]},
        "evaluations": {
            "base": {"wall_s": 90.0},
            "moec": {"wall_s": 110.0},
            "moec@rerun": {"wall_s": 0.0, "same_episode_as": "moec"},
            "moec_llm_judge": {"skipped": "no LLM endpoint configured"},
            "groups_ab": {"wall_s": 30.0, "batch": {"variants": ["groups_ab", "no_merge"], "wall_s": 60.0}},
            "no_merge": {"wall_s": 30.0, "batch": {"variants": ["groups_ab", "no_merge"], "wall_s": 60.0}},
        },
        "studies": {"spread": {"wall_s": 200.0}},
    }


def test_phases_totals_and_extrapolation():
    res = cost_table(_results(), 10)
    rows = {r["phase"]: r for r in res["rows"]}
    assert rows["round 0: episode"]["at_target_s"] == pytest.approx(500.0)  # x 10/2
    assert rows["round 0: ppo"]["at_target_s"] == 80.0 and rows["round 0: ppo"]["new_heads"] == 3
    assert "eval moec@rerun" not in rows  # shares moec's episodes
    assert "eval moec_llm_judge" not in rows and res["skipped_evaluations"] == {"moec_llm_judge": "no LLM endpoint configured"}
    assert rows["eval groups_ab + no_merge"]["wall_s"] == 60.0  # the batch once
    assert rows["eval groups_ab + no_merge"]["group"] == "addition" and rows["eval base"]["group"] == "headline"
    rest = 1000.0 - (100 + 50 + 80 + 20 + 60 + 40 + 90 + 110 + 60 + 200)
    assert rows["rest of the process (start, loading, report, figures)"]["wall_s"] == pytest.approx(rest)
    head = res["totals"]["headline"]
    assert head["measured_s"] == pytest.approx(100 + 50 + 80 + 20 + 60 + 40 + 90 + 110 + rest)
    assert head["at_target_s"] == pytest.approx(5 * (100 + 60 + 90 + 110) + 50 + 80 + 20 + 40 + rest)
    assert res["totals"]["additions"]["at_target_s"] == pytest.approx(5 * 60 + 200)
    assert res["totals"]["all"]["measured_s"] == pytest.approx(1000.0)
    assert "| **headline** |" in markdown(res)


def test_bad_inputs_name_the_value():
    with pytest.raises(ValueError, match="trials=0"):
        cost_table(_results(), 0)
    bad = _results()
    bad["adaptation"]["rounds"][0]["wall_s"]["mystery"] = 1.0
    with pytest.raises(ValueError, match="mystery"):
        cost_table(bad, 10)


def test_additions_timed_apart_keep_the_headline_its_own_wall():
    """A run whose additions ran as their own processes (``meta.additions``): the headline total is meta.wall_s,
    the additions' total the sum of their walls, each with its own rest."""
    res = _results()
    res["meta"]["wall_s"] = 700.0  # the run's own process: rounds 350 + base and moec 200 + rest 150
    res["meta"]["additions"] = {"ablation_episodes=all": {"wall_s": 100.0}, "studies=spread": {"wall_s": 250.0}}
    t = cost_table(res, 2)
    rows = {r["phase"]: r for r in t["rows"]}
    assert rows["rest of the process (start, loading, report, figures)"]["wall_s"] == pytest.approx(150.0)
    assert t["totals"]["headline"]["measured_s"] == pytest.approx(700.0)
    assert t["totals"]["additions"]["measured_s"] == pytest.approx(350.0)  # 60 + 200 + their rest 90
    assert t["totals"]["all"]["measured_s"] == pytest.approx(1050.0)
