"""experiments.analysis.route_radius by hand: three made-up seeds of four worlds each, the pooled comparisons, the
selection of gamma* on two seeds and its test on the third."""
from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.analysis import route_radius
from experiments import stats

TASK = "wooden_pickaxe"


def _eval(success, expert_steps=10):
    return {"world_success": success, "world_death": [None] * len(success),
            "tasks": {TASK: {"trials": len(success), "group": "Wooden", "success_rate": float(np.mean(success)),
                             "expert_steps": expert_steps, "base_steps": 100 - expert_steps}}}


# seed -> variant -> world_success (4 worlds each)
WORLDS = {
    0: {"base": [0, 0, 1, 1], "moec": [1, 0, 1, 1], "moec_route_0.60": [1, 1, 1, 1], "moec_route_0.70": [0, 0, 1, 1]},
    1: {"base": [0, 1, 0, 1], "moec": [0, 1, 0, 1], "moec_route_0.60": [1, 1, 0, 1], "moec_route_0.70": [1, 1, 1, 1]},
    2: {"base": [1, 1, 0, 0], "moec": [1, 1, 1, 0], "moec_route_0.60": [1, 1, 0, 0], "moec_route_0.70": [1, 1, 1, 1]},
}


@pytest.fixture()
def runs(tmp_path):
    dirs = []
    for s, variants in WORLDS.items():
        d = tmp_path / f"s{s}"
        (d / "evals").mkdir(parents=True)
        (d / "config.json").write_text(json.dumps({"seed": s, "name": f"s{s}", "tasks": [TASK], "trials": 4}))
        for v, w in variants.items():
            (d / "evals" / f"{v}.json").write_text(json.dumps(_eval([bool(x) for x in w], 40 if v == "moec" else 20)))
        dirs.append(d)
    return dirs


def test_pooled_rows_and_the_select_then_confirm_rule_by_hand(runs, tmp_path):
    assert route_radius.main([*map(str, runs), "--out", str(tmp_path / "out"), "--confirm", "2"]) == 0
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    rows = {r["variant"]: r for r in res["all"]["rows"]}
    assert list(rows) == ["moec", "moec_route_0.60", "moec_route_0.70"]
    # 0.60 against the base over all 12 worlds: wins (s0 w0, w1; s1 w0), no losses -> +3 / -0, p = 2 / 8.
    c = rows["moec_route_0.60"]["vs_base"]
    assert (c["wins"], c["losses"]) == (3, 0) and c["p_value"] == pytest.approx(0.25)
    assert c["diff"] == pytest.approx(100 * 3 / 12)
    assert c["diff_per_seed"] == pytest.approx([50.0, 25.0, 0.0])
    half = 4.302652729911275 * np.std([50.0, 25.0, 0.0], ddof=1) / np.sqrt(3)  # t(0.975, 2)
    assert c["diff_ci95_seeds"] == pytest.approx([25.0 - half, 25.0 + half])
    lo, hi = stats.bootstrap_diff_ci([x for s in WORLDS for x in WORLDS[s]["moec_route_0.60"]],
                                     [x for s in WORLDS for x in WORLDS[s]["base"]])
    assert c["diff_ci95"] == pytest.approx([100 * lo, 100 * hi])
    c = rows["moec_route_0.70"]["vs_moec"]  # wins s1 w0, s1 w2, s2 w3; loses s0 w0
    assert rows["moec"]["vs_moec"] is None and (c["wins"], c["losses"]) == (3, 1)
    assert rows["moec"]["expert_steps"] == 120 and rows["moec"]["steps"] == 300
    assert res["all"]["per_seed"]["1"]["moec_route_0.70"] == 100.0
    # Selection on seeds 0-1: 0.60 is +3 / -0 against the base (+37.5 points), 0.70 +2 / -0 (+25.0), MoEC +1 / -0:
    # gamma* = 0.60, above MoEC; on seed 2 it is +0 / -1 against MoEC (world 2), so not better.
    sc = res["select_confirm"]
    assert sc["selection_seeds"] == [0, 1] and sc["confirmation_seeds"] == [2]
    assert sc["gamma_star"] == 0.6 and sc["candidates"] == [0.6, 0.7] and sc["selection_beats_moec"]
    assert (sc["primary"]["wins"], sc["primary"]["losses"]) == (0, 1) and not sc["better"]
    # Only 0.70 may be chosen: it is, whatever the others did.
    assert route_radius.main([*map(str, runs), "--out", str(tmp_path / "o2"), "--confirm", "2", "--candidates", "0.7"]) == 0
    assert json.loads((tmp_path / "o2" / "results.json").read_text())["select_confirm"]["gamma_star"] == 0.7
    assert "Per task" in (tmp_path / "out" / "report.md").read_text()


def test_route_radius_refuses_what_it_cannot_pool(runs, tmp_path, capsys):
    for argv, needle in (([str(runs[0]), "--out", str(runs[0])], "is one of the runs"),
                         ([*map(str, runs), "--out", str(tmp_path / "o"), "--confirm", "7"], "not among"),
                         ([*map(str, runs), "--out", str(tmp_path / "o"), "--confirm", "0", "1", "2"], "at least one"),
                         ([*map(str, runs), "--out", str(tmp_path / "o"), "--confirm", "2", "--candidates", "0.9"],
                          "were not evaluated"),
                         ([*map(str, runs), "--out", str(tmp_path / "o"), "--candidates", "0.6"], "needs --confirm"),
                         ([str(runs[0]), str(runs[0]), "--out", str(tmp_path / "o")], "given twice")):
        with pytest.raises(SystemExit):
            route_radius.main(argv)
        assert needle in capsys.readouterr().err
    (runs[1] / "evals" / "moec_route_0.60.json").unlink()
    (runs[1] / "evals" / "moec_route_0.70.json").unlink()
    with pytest.raises(SystemExit):
        route_radius.main([*map(str, runs), "--out", str(tmp_path / "o")])
    assert "no moec_route_" in capsys.readouterr().err
