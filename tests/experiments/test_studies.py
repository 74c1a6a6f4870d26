"""experiments.studies: bookkeeping with injected fakes (fast), and the three studies end to end on the
TINY world with a fresh tiny policy (``slow``: three XLA programs with world generation; no learning
is asserted)."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import tasks
from experiments import studies as st
from moec_jax.infra.config import apply_overrides
from moec_jax.nets.networks import NetworkConfig, Policy
from tests.conftest import TINY

NET = NetworkConfig(torso=32, head_hidden=32, mob_hidden=8, verb_embed=4, tag_embed=4, item_embed=4)
# 8 PPO worlds = 8 evaluation worlds (4 subgoals x 2) = 8 spread trials: one compiled world generator
# and one compiled evaluation chunk for all three studies.
CFG = st.StudyConfig(ppo_updates=2, num_envs=8, rollout_len=8, eval_trials=2, eval_steps=8, eval_chunk=4,
                     biomes=("plains", "forest"))


class Count:
    def __init__(self):
        self.n = 0

    def update(self, n=1):
        self.n += n


def fake_params(v=0.0):
    return {"backbone": {"w": jnp.full((3,), v)}, "head": {"w": jnp.full((2,), v)}}


def fake_eval(p):
    """Success rises with the head weight (a stand-in; any deterministic function of the params)."""
    x = float(p["head"]["w"][0])
    return {"subgoals": {s: {"success": min(1.0, 0.1 * x + 0.01 * i), "mean_steps": 10.0 + i if x else None}
                         for i, s in enumerate(tasks.SUBGOALS)}, "wall_s": 0.0}


# --------------------------------------------------------------------------- fast
def test_config_validation_and_overrides():
    for bad, msg in (({"ppo_updates": 0}, "ppo_updates"), ({"biomes": ("desrt",)}, "closest: desert"),
                     ({"num_envs": True}, "expected an int"), ({"num_envs": 3, "rollout_len": 5}, "divisible"),
                     ({"biomes": ()}, "non-empty"), ({"seed": -1}, "seed=-1 must be >= 0")):
        with pytest.raises(ValueError, match=msg):
            st.StudyConfig(**bad)
    c = apply_overrides(st.StudyConfig(), ["ppo_updates=3", "biomes=plains,taiga"])
    assert c.ppo_updates == 3 and c.biomes == ("plains", "taiga")
    with pytest.raises(ValueError, match="did you mean ppo_updates"):
        apply_overrides(st.StudyConfig(), ["ppo_update=3"])
    with pytest.raises(ValueError, match="cannot convert to int"):
        apply_overrides(st.StudyConfig(), ["seed=x"])
    assert st.chunking(1500, 250) == (250, 6) and st.chunking(7, 4) == (1, 7) and st.chunking(3, 250) == (3, 1)
    p = CFG.ppo_config("full")
    assert (p.mode, p.num_envs, p.rollout_len, p.total_updates, p.epochs, p.lr, p.clip_eps) == (
        "full", 8, 8, 2, 3, 3e-4, 0.2)


def test_sequential_core_chains_stages_and_builds_paper_table(tmp_path):
    calls = []

    def adapt(p, s, k):  # records the params each stage starts from
        calls.append((st.sha1(p), s))
        return jax.tree.map(lambda x: x + 1.0, p), {"subgoal": s}

    base_p = fake_params()
    orders = {"forward": ("seeds", "dirt", "flower"), "reverse": ("flower", "dirt", "seeds")}
    base, out = st.sequential_core(base_p, orders, adapt, fake_eval, jax.random.PRNGKey(0))
    assert base["params_sha1"] == st.sha1(base_p) and [s for _, s in calls] == list(orders["forward"] + orders["reverse"])
    for name, seq in orders.items():
        stages, prev = out[name]["stages"], st.sha1(base_p)
        for i, stg in enumerate(stages):
            assert stg["start_params_sha1"] == prev != stg["end_params_sha1"]
            assert stg["end_params_sha1"] == st.sha1(fake_params(i + 1.0)) and stg["seen"] == list(seq[:i + 1])
            prev = stg["end_params_sha1"]
        t = out[name]["table"]
        assert t["columns"] == list(seq)
        assert [r["model"] for r in t["rows"]] == ["P_base"] + [
            f"P_1 ({st.LABEL[seq[0]]})", f"P_2 (+{st.LABEL[seq[1]]})", f"P_3 (+{st.LABEL[seq[2]]})"]
        assert t["rows"][1]["cells"][seq[1]] is None and t["rows"][3]["cells"][seq[0]] == 30.0 + (
            list(tasks.SUBGOALS).index(seq[0]))
        assert out[name]["steps_table"]["rows"][0]["cells"][seq[0]] is None  # base: x = 0 -> never solved
    res = {"study": "sequential_finetune", **st.study_meta(CFG, None), "base": base, "orders": out}
    res["markdown"] = st.sequential_markdown(res)
    assert "| P_3 (+Flower) | 30.0 | 31.0 | 32.0 |" in res["markdown"] and "| P_1 (Seed) | 10.0 | – | – |" in res["markdown"]
    st.write_study(res, tmp_path, "sequential", st.plot_sequential)
    assert json.loads((tmp_path / "sequential.json").read_text())["orders"]["reverse"]["table"] == out["reverse"]["table"]
    assert (tmp_path / "sequential.png").read_bytes()[:4] == b"\x89PNG"


def test_head_core_flags_backbone_and_writes_figure(tmp_path):
    def head_only(p, s, k):
        return {"backbone": p["backbone"], "head": jax.tree.map(lambda x: x + 2.0, p["head"])}, {"adapt_s": 1.5}

    def full(p, s, k):
        return jax.tree.map(lambda x: x + 1.0, p), {"adapt_s": 3.0}

    base, results = st.head_core(fake_params(), ("seeds", "dirt"), {"head_only": head_only, "full": full}, fake_eval,
                                 jax.random.PRNGKey(0))
    for s in ("seeds", "dirt"):
        r = results[s]
        assert r["head_only"]["backbone_unchanged"] and r["head_only"]["params_changed"]
        assert not r["full"]["backbone_unchanged"] and r["base"]["success"] < r["full"]["success"] < r["head_only"]["success"]
        assert set(r["head_only"]["other_subgoals"]) == set(tasks.SUBGOALS) - {s}
    res = {"study": "head_vs_full", "subgoals": ["seeds", "dirt"], "base": base, "results": results,
           "trainable_params": {"base": 0, "head_only": 2, "full": 5}, "compile_s": {"head_only": 1.0, "full": 2.0},
           **st.study_meta(CFG, None)}
    md = st.head_markdown(res)
    assert "| Seed | 0.0 | 20.0 | 10.0 | 1.5 | 3.0 | 2 | 5 |" in md
    st.write_study(res, tmp_path, "head_vs_full", st.plot_head_vs_full)
    assert (tmp_path / "head_vs_full.png").stat().st_size > 0 and (tmp_path / "head_vs_full.json").exists()


def test_spread_summary_and_figure(tmp_path):
    s = st.spread_summary(np.array([0, 1, 0]), np.array([3, 1, 7]), np.array([4, 0, 7]), np.array([-1, 5, -1]))
    assert s["counts"] == [3, 0, 7] and s["collected"] == [4, 0, 7] and s["died"] == [False, True, False]
    assert (s["min"], s["max"], s["zero_trials"]) == (0, 7, 1) and abs(s["mean"] - 10 / 3) < 1e-9
    res = {"study": "outcome_spread", "row_text": "mine logs x64", "biome": "forest", "trials": 3, "steps": 10, **s}
    assert "| 3 | 3.33 |" in st.spread_markdown(res)
    st.write_study(res, tmp_path, "spread", st.plot_spread)
    assert json.loads((tmp_path / "spread.json").read_text())["counts"] == [3, 0, 7]
    assert (tmp_path / "spread.png").stat().st_size > 0


def test_planned_units_and_tracker():
    assert st.planned_units("sequential", CFG) == 2 + 8 * (2 + 2)
    assert st.planned_units("sequential", CFG, order=("dirt",), reverse=False) == 2 + (2 + 2)
    assert st.planned_units("head_vs_full", CFG, subgoals=("dirt",)) == 2 + 2 * (2 + 2)
    assert st.planned_units("spread", CFG, steps=10) == 5  # 10 steps in equal chunks of <= 4: 5 x 2
    with pytest.raises(ValueError, match="valid: sequential"):
        st.planned_units("sequentail", CFG)
    c = Count()
    with st.Tracker(c, 5, "x") as tr:
        tr.update(2)
    assert c.n == 2


def test_cli_errors_before_any_work(capsys):
    for argv, msg in ((["sequentail"], "invalid choice"), (["spread", "--set", "eval_trial=3"], "did you mean eval_trials"),
                      (["head_vs_full", "--subgoals", "seeds,drit"], "closest: dirt"),
                      (["sequential", "--order", "dirt,dirt"], "appears twice"),
                      (["spread", "--set", "eval_steps=0"], "eval_steps=0 must be >= 1"),
                      (["spread", "--biome", "desrt"], "closest desert"),
                      (["spread", "--checkpoint", "/nonexistent"], "does not exist")):
        with pytest.raises(SystemExit) as e:
            st.main(argv)
        assert e.value.code == 2 and msg in capsys.readouterr().err, argv


# --------------------------------------------------------------------------- slow: the real thing on TINY
@pytest.fixture(scope="module")
def base():
    policy = Policy(NET, TINY)
    return policy, jax.jit(policy.init)(jax.random.PRNGKey(0))


@pytest.mark.slow
def test_sequential_end_to_end(base, tmp_path):
    bar = Count()
    res = st.sequential_finetune(*base, TINY, CFG, jax.random.PRNGKey(1), order=("dirt", "log"), progress=bar,
                                 out_dir=tmp_path)
    assert bar.n == st.planned_units("sequential", CFG, order=("dirt", "log"))
    for o in res["orders"].values():  # P_1 starts from the base, P_2 from P_1's end, and each changes the params
        prev = st.sha1(base[1])
        for s in o["stages"]:
            assert s["start_params_sha1"] == prev != s["end_params_sha1"] and s["param_l2_change"] > 0
            assert s["train"]["updates"] == 2 and s["train"]["mode"] == "full" and s["train"]["nonfinite_at"] is None
            prev = s["end_params_sha1"]
    for r in res["orders"]["reverse"]["table"]["rows"]:
        assert all(v is None or 0 <= v <= 100 for v in r["cells"].values())
    assert json.loads((tmp_path / "sequential.json").read_text())["orders"]["forward"]["order"] == ["dirt", "log"]
    assert (tmp_path / "sequential.png").exists()


@pytest.mark.slow
def test_head_vs_full_end_to_end(base, tmp_path):
    res = st.head_vs_full(*base, TINY, CFG, jax.random.PRNGKey(2), subgoals=("dirt",), out_dir=tmp_path)
    r = res["results"]["dirt"]
    assert r["head_only"]["backbone_unchanged"] and r["head_only"]["params_changed"]
    assert not r["full"]["backbone_unchanged"]
    tp = res["trainable_params"]
    assert 0 < tp["head_only"] < tp["full"] == sum(np.size(x) for x in jax.tree.leaves(base[1]))
    for m in ("head_only", "full"):
        t = r[m]["train"]
        assert t["adapt_s"] > 0 and t["compile_s"] > 0 and t["updates"] == 2 and 0 <= r[m]["success"] <= 1
    assert set(res["compile_s"]) == {"head_only", "full"} and (tmp_path / "head_vs_full.png").exists()


@pytest.mark.slow
def test_outcome_spread_end_to_end(base, tmp_path):
    res = st.outcome_spread(*base, TINY, CFG, jax.random.PRNGKey(3), subgoal="log", trials=8, steps=8, count=64,
                            out_dir=tmp_path)
    c = res["counts"]
    assert len(c) == 8 and all(isinstance(x, int) and 0 <= x <= 8 for x in c)
    assert res["row_text"] == "mine logs x64" and res["min"] <= res["mean"] <= res["max"]
    assert all(x >= y for x, y in zip(res["collected"], c))
    assert json.loads((tmp_path / "spread.json").read_text())["counts"] == c
