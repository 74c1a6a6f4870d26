"""``experiments.analysis.step_limits`` by hand: which long-task successes a step cap cuts off."""
from experiments.analysis.step_limits import cut_off


def test_cut_off_counts_successes_after_the_cap_on_long_tasks_only():
    ev = {"tasks": {"dirt": {"trials": 2, "max_steps": 1500}, "iron_pickaxe": {"trials": 3, "max_steps": 12000}},
          "world_steps": [10, 1400, 2000, 3001, 12000], "world_success": [True, True, True, True, False]}
    res = cut_off(ev, 3000, ["dirt", "iron_pickaxe"])  # worlds task-major in the run's order
    assert list(res["tasks"]) == ["iron_pickaxe"]  # dirt is a short task
    assert res["tasks"]["iron_pickaxe"] == {"worlds": 3, "max_steps": 12000, "solved": 2, "solved_within_cap": 1}
    assert res["total"] == {"worlds": 3, "solved": 2, "solved_within_cap": 1}
