"""``experiments.analysis.paper_table``: a run's Table 1 / Table 2 beside the paper's, by hand on a made-up run."""
from __future__ import annotations

import json

import pytest

from experiments.analysis import paper_table


def _run(tmp_path):
    # chain and shears (Iron), bowl (Wooden): 4 trials each, worlds task-major in the config's task order
    succ = {"base": {"bowl": [1, 1, 1, 0], "chain": [0, 0, 1, 0], "shears": [1, 0, 0, 0]},
            "moec": {"bowl": [1, 1, 1, 1], "chain": [1, 1, 1, 0], "shears": [1, 0, 0, 0]}}
    order = ["bowl", "chain", "shears"]
    ev = {n: {"tasks": {t: {"success_rate": sum(w) / 4, "trials": 4} for t, w in s.items()},
              "world_success": [bool(x) for t in order for x in s[t]]} for n, s in succ.items()}
    res = {"evaluations": ev, "meta": {"config": {"tasks": order}}}
    (tmp_path / "results.json").write_text(json.dumps(res))
    return res


def test_groups_tasks_and_paired_counts_by_hand(tmp_path):
    tab = paper_table.tables(_run(tmp_path))
    iron = tab["table1"]["Iron"]
    assert iron["ours"]["base"] == {"mean": 25.0, "std": 0.0, "tasks": 2}
    assert iron["ours"]["moec"]["mean"] == pytest.approx(50.0) and iron["ours"]["moec"]["std"] == pytest.approx(25.0)
    assert iron["moec_vs_base"]["moec"] == {"wins": 2, "losses": 0, "worlds": 8, "p_value": 0.5}
    assert tab["table1"]["Wooden"]["moec_vs_base"]["moec"]["wins"] == 1
    assert tab["table1"]["Diamond"]["ours"] == {}  # no task of the group in the run
    assert iron["paper"]["moec"] == {"mean": 46.28, "std": 9.78}
    assert tab["table2"]["chain"]["ours"] == {"base": 25.0, "moec": 75.0}
    assert tab["table2"]["chain"]["paper"] == {"base": 33.90, "log": 37.29, "stone": 47.46, "iron": 45.76, "moec": 45.76}
    md = paper_table.markdown(tab)
    assert "| Iron | 2 | 25.0 ± 0.0 | 50.0 ± 25.0 | +2 / -0, 0.5 | 46.3 ± 9.8 |" in md
    assert "| diamond_axe | Diamond | · / 4.2 | · / 4.2 | · / 2.8 | · / 5.6 | · / - | · / - | · / 8.4 | · / 8.4 |" in md
    assert "| chain | Iron | 25.0 / 33.9 | · / 37.3 |" in md


def test_command_writes_both_files_and_refuses_a_run_without_moec(tmp_path, capsys):
    _run(tmp_path)
    assert paper_table.main([str(tmp_path), "--out", str(tmp_path / "o")]) == 0
    assert json.loads((tmp_path / "o" / "paper_table.json").read_text())["tasks"] == 3
    assert (tmp_path / "o" / "paper_table.md").read_text().startswith("Table 1, held-out worlds")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "results.json").write_text(json.dumps({"evaluations": {}}))
    with pytest.raises(SystemExit) as e:
        paper_table.main([str(tmp_path / "bad")])
    assert e.value.code == 2 and "no MoEC evaluation" in capsys.readouterr().err
