"""experiments.analysis.arms: two settings compared on the same worlds, by hand (no JAX work)."""
import json

import numpy as np
import pytest

from experiments.analysis import arms


def _run(seed, base, moec, penalty=0.0, trials=None):
    ev = lambda ws: {"tasks": {"t": {"success_rate": float(np.mean(ws))}}, "world_success": ws}  # noqa: E731
    cfg = {"seed": seed, "name": f"p{penalty}_s{seed}", "out_root": "runs", "trials": trials or len(base),
           "protocols": ["held_out"], "adapt": {"ppo_death_penalty": penalty}}
    return cfg, {"evaluations": {"base": ev(base), "moec": ev(moec)}, "summary": {}, "meta": {"wall_s": 1.0}}


def test_arms_pair_the_same_worlds_across_settings_by_hand():
    base0, base1 = [True, False, False, True], [False, False, True, True]
    a = [_run(0, base0, [True, False, False, False]), _run(1, base1, [False, False, True, True])]
    b = [_run(1, base1, [True, False, True, True], 1.0), _run(0, base0, [True, True, False, True], 1.0)]  # any order
    out = arms.compare(a, b)
    assert out["seeds"] == [0, 1] and out["config_diff"] == ["adapt.ppo_death_penalty"]
    e = out["protocols"]["held_out"]
    assert e["worlds"] == 8 and e["rates"] == {"base": 0.5, "a": 0.375, "b": 0.75}
    ba = e["b_vs_a"]  # B wins seed 0's worlds 1 and 3 and seed 1's world 0, loses none
    assert (ba["wins"], ba["losses"], ba["p_value"]) == (3, 0, pytest.approx(0.25))
    assert ba["diff"] == pytest.approx(0.375) and ba["diff_per_seed"] == pytest.approx([0.5, 0.25])
    lo, hi = ba["diff_ci95_seeds"]  # t interval of [0.5, 0.25]: mean 0.375, sd 0.1768, t_0.975(1) = 12.706
    assert lo == pytest.approx(0.375 - 12.706 * 0.1768 / np.sqrt(2), abs=1e-3) and hi == pytest.approx(0.375 + 1.5885, abs=1e-3)
    assert (e["a_vs_base"]["wins"], e["a_vs_base"]["losses"]) == (0, 1)
    assert (e["b_vs_base"]["wins"], e["b_vs_base"]["losses"]) == (2, 0)
    md = arms.markdown(out)
    assert "| B moec vs A moec | +37.5 | +3 / -0 | 0.25 |" in md
    assert "`adapt.ppo_death_penalty` (A 0.0, B 1.0)" in md and "A moec 37.5 %, B moec 75.0 %" in md


def test_arms_refuse_runs_that_did_not_play_the_same_worlds():
    a = [_run(0, [True, False], [True, True])]
    with pytest.raises(ValueError, match=r"seeds differ: A has \[0\], B has \[1\]"):
        arms.compare(a, [_run(1, [True, False], [True, True], 1.0)])
    with pytest.raises(ValueError, match="base evaluations differ"):
        arms.compare(a, [_run(0, [False, False], [True, True], 1.0)])
    with pytest.raises(ValueError, match=r"differ in \['trials'\]"):
        arms.compare(a, [_run(0, [True, False], [True, True], 1.0, trials=3)])
    with pytest.raises(ValueError, match="seed 0 twice"):
        arms.compare(a, [_run(0, [True, False], [True, True]), _run(0, [True, False], [True, True])])
    with pytest.raises(ValueError, match="lacks the 'base' or 'full_ft'"):
        arms.compare(a, [_run(0, [True, False], [True, True], 1.0)], variant="full_ft")


def test_arms_cli_writes_results_and_refuses_bad_input(tmp_path, capsys):
    for name, run in (("a0", _run(0, [True, False], [False, False])), ("b0", _run(0, [True, False], [True, True], 1.0))):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text(json.dumps(run[0]))
        (tmp_path / name / "results.json").write_text(json.dumps(run[1]))
    assert arms.main(["--a", str(tmp_path / "a0"), "--b", str(tmp_path / "b0"), "--out", str(tmp_path / "out")]) == 0
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    assert res["protocols"]["held_out"]["b_vs_a"]["wins"] == 2 and res["command"].startswith("python -m experiments.analysis.arms")
    assert "B moec vs A moec" in (tmp_path / "out" / "report.md").read_text()
    with pytest.raises(SystemExit):
        arms.main(["--a", str(tmp_path / "nope"), "--b", str(tmp_path / "b0"), "--out", str(tmp_path / "o2")])
    assert "is not a finished run directory" in capsys.readouterr().err
    (tmp_path / "afile").write_text("x")
    with pytest.raises(SystemExit):
        arms.main(["--a", str(tmp_path / "a0"), "--b", str(tmp_path / "b0"), "--out", str(tmp_path / "afile")])
    assert "is a file, not a directory" in capsys.readouterr().err


def test_arms_pair_deaths_world_by_world_by_hand():
    lava, mob = {"cause": "lava"}, {"cause": "mob"}
    da = [None, lava, mob, None, lava, None]  # arm A's episodes: died in worlds 1, 2, 4
    db = [mob, lava, lava, None, None, lava]  # arm B's: 0, 1, 2, 5
    got = arms.deaths_paired(da, db)
    assert got["died"] == {"only_a": 1, "only_b": 2, "both": 2, "p_value": 1.0}
    assert got["lava"] == {"only_a": 1, "only_b": 2, "both": 1, "p_value": 1.0}  # world 2: mob in A, lava in B
    assert got["mob"] == {"only_a": 1, "only_b": 1, "both": 0, "p_value": 1.0}
    assert got["fall"] == {"only_a": 0, "only_b": 0, "both": 0, "p_value": 1.0}


def test_arms_with_deaths_and_a_second_protocol_by_hand():
    def dead(cause, by, subgoal, slot):  # a world_death row as moec_jax.adapt.deaths.world_deaths writes it
        return {"cause": cause, "killed_by": cause, "by": by, "slot": slot, "subgoal": subgoal,
                "expert_in_window": slot, "damage": [0.0, 20.0 * (cause == "lava"), 20.0 * (cause == "mob")]}

    def run(penalty, moec, moec_rr, deaths):
        cfg, res = _run(0, [True, False, True], moec, penalty)
        cfg["protocols"] = ["held_out", "rerun"]
        ev = res["evaluations"]
        ev["base@rerun"] = {"world_success": [False, False, True], "world_death": [None, dead("mob", "base", "logs", -1), None]}
        ev["moec@rerun"] = {"world_success": moec_rr, "world_death": deaths}
        ev["base"]["world_death"] = [None] * 3
        ev["moec"]["world_death"] = [None] * 3
        return cfg, res
    lava = dead("lava", "expert", "iron_ore", 2)
    a = run(0.0, [True, False, True], [False, False, True], [lava, None, None])
    b = run(1.0, [True, True, True], [True, True, True], [None, None, None])
    out = arms.compare([a], [b])
    rr = out["protocols"]["rerun"]  # the @rerun evaluations, paired the same way
    assert rr["rates"] == {"base": pytest.approx(1 / 3), "a": pytest.approx(1 / 3), "b": 1.0}
    assert (rr["b_vs_a"]["wins"], rr["b_vs_a"]["losses"]) == (2, 0) and rr["b_vs_a"]["diff"] == pytest.approx(2 / 3)
    lo, hi = rr["b_vs_a"]["diff_ci95"]
    # a resample of the 3 worlds draws k of the 2 won worlds: diff k / 3, P(k = 0) = 1/27 > 2.5 %, P(k = 3) = 8/27
    assert (lo, hi) == (pytest.approx(0.0), pytest.approx(1.0))
    assert rr["deaths_paired"]["died"] == {"only_a": 1, "only_b": 0, "both": 0, "p_value": 1.0}
    assert rr["deaths_paired"]["lava"]["only_a"] == 1 and rr["deaths_paired"]["mob"]["only_a"] == 0
    assert rr["deaths_a"]["moec"]["died"] == 1 and rr["deaths_b"]["moec"]["died"] == 0
    assert rr["deaths_a"]["moec"]["expert_subgoal"] == {"iron_ore": {"fall": 0, "lava": 1, "mob": 0}}
    assert rr["deaths_a"]["base"]["cause"]["mob"] == 1
    assert out["protocols"]["held_out"]["deaths_paired"]["died"]["both"] == 0
    md = arms.markdown(out)
    assert "## Protocol `rerun` (3 worlds)" in md and "| lava | 1 | 0 | 0 | 1.00 |" in md
    short = run(1.0, [True, True], [True, True, True], [None] * 3)  # a moec list one world short
    with pytest.raises(ValueError, match=r"arm B's 'moec' world_success has 2 worlds, its base 3"):
        arms.compare([a], [short])
