"""MoEC end to end on a tiny world: one adaptation cycle grows an expert with the memory's shapes
intact, evaluation is frozen and separate from adaptation, and a killed + resumed run equals an
uninterrupted one.  One pipeline (its compiled functions) is shared by every test here."""
from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import config as cfg_lib, run
from envs import tasks as task_lib
from moec_jax import adapt
from moec_jax.adapt import state as adapt_state
from moec_jax.core import memory as mem_lib

TASKS = ("dirt", "wheat_seeds")
SETTINGS = ["trials=2", "adapt_rounds=2", "adapt.chunk=50", "adapt.ppo_envs=4", "adapt.ppo_updates=1",
            "adapt.max_new_experts=2", "step_limit_short=150", "step_limit_long=150", "adapt.failure.budget=60",
            "adapt.failure.window=25", "adapt.failure.per_unit=0", "thresholds=manual", "adapt.moec.delta_novel=0.05",
            "adapt.moec.delta_merge=0.877", "adapt.moec.consolidate_every=1", "adapt.insert=always",
            # the learner before issue #43 (C_fail copies and fresh worlds at the spawn): its own semantics are tested
            # here, the subgoal-start learner in test_subgoal_starts.py
            "adapt.ppo_starts=spawn"]


@pytest.fixture(scope="module")
def cache():
    return {}


def _argv(ckpts, out, name, extra=()):
    return ["--name", name, "--tasks", *TASKS, "--set", *SETTINGS, f"backbone={ckpts / 'backbone'}",
            f"encoder_ckpt={ckpts / 'encoder'}", f"out_root={out}", *extra]


def test_presets_validate_and_bad_arguments_fail_before_work(capsys, tmp_path):
    d = cfg_lib.preset("default")
    assert d.agent == "moec" and d.encoder == "symbolic"
    groups = {task_lib.get_task(n).group for n in d.task_names()}
    assert groups == set(task_lib.GROUPS)  # at least one task per group
    assert cfg_lib.preset("paper").task_names().__len__() == 77
    assert d.moec_config().delta_novel == pytest.approx(0.489)  # the symbolic encoder, calibrated on failure contexts
    assert cfg_lib.apply_overrides(d, ["thresholds=calibrated"]).moec_config().delta_novel == pytest.approx(0.917)
    with pytest.raises(ValueError, match="tau"):
        cfg_lib.apply_overrides(d, ["adapt.moec.tau=-1"])
    with pytest.raises(ValueError, match="thresholds=manual"):
        cfg_lib.apply_overrides(d, ["adapt.moec.delta_novel=0.3"])
    assert cfg_lib.apply_overrides(d, ["thresholds=paper"]).moec_config().delta_novel == 0.25
    with pytest.raises(ValueError, match="ablations"):
        cfg_lib.apply_overrides(d, ["ablations=groups,nonsense"])
    for argv, needle in ((["--set", "adapt.encoder=mineclip"], "encoder"), (["--set", "trials=2", "--set", "trials=3"], "twice"), (["--set", "backbone=/nope"], "no checkpoint"),
                         (["--resume", str(tmp_path)], "config.json"), (["--set", "devices=64"], "devices=64"), (["--resume", str(tmp_path), "--seed", "1"],
                                                                       "do not combine"),
                         (["--resume", str(tmp_path), "--set", "ablations=groups", "trials=3"], "--set trials=3")):
        with pytest.raises(SystemExit):
            run.parse(argv)
        assert needle in capsys.readouterr().err


def test_segment_tracker_cuts_expert_episodes():
    # world 0: expert 3 runs subgoal 0 and completes it (ptr 0 -> 1), then expert 5 fails on subgoal 1;
    # world 1: base head (-1) then macro (-2): no expert episodes; world 2: expert 1 until the horizon;
    # world 3: waits on its previous decision (2) for one step, is routed to 4, and completes subgoal 0;
    # world 4: expert 6 fails and is replanned (ptr -1 on that step): one failed episode, not two;
    # world 5: expert 7 finishes the task on the chunk's last step (done, success);
    # world 6: expert 8 completes subgoal 0 and the judge replans subgoal 1 on the very next step (ptr -1,
    # ptr_acted 1): a success, not a failure.
    expert = np.array([[3, -1, 1, 2, 6, 7, 8], [3, -1, 1, 4, 6, 7, 8], [5, -2, 1, 4, 6, 7, -2], [5, -2, 1, 4, 6, 7, -2]])
    ptr = np.array([[0, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, -1, 0, 0], [1, 1, 0, 0, 0, 0, -1], [1, 1, 0, 1, 0, 0, 0]])
    acted = np.where(ptr < 0, 0, ptr)  # the replanning steps acted on subgoal 0 (world 4) and 1 (world 6)
    acted[2, 6] = 1
    failed = np.zeros((4, 7), bool)
    failed[3, 0] = failed[1, 4] = failed[2, 6] = True
    live = np.ones((4, 7), bool)
    seg = adapt.SegmentTracker(7)
    done = np.array([False, False, False, False, False, True, False])
    success = np.array([False, False, False, False, False, True, False])
    seg.feed({"expert": expert, "ptr": ptr, "ptr_acted": acted, "failed": failed, "live": live}, success, done)
    eps = seg.finish()
    # world 3's expert 4 then starts subgoal 1 (still open at the end: a failure)
    assert sorted(e for e in eps if e[0] != 6) == [(1, False), (3, True), (4, False), (4, True), (5, False),
                                                   (7, True), (8, True)]
    assert eps.count((6, False)) == 2  # the replanned failure, then the re-routed subgoal left open at the end


@pytest.fixture(scope="module")
def pipeline_and_worlds(ckpts, cache, tmp_path_factory):
    cfg, _ = run.parse(_argv(ckpts, tmp_path_factory.mktemp("runs"), "p"))
    worlds = adapt.make_worlds(cfg.task_names(), cfg.trials, cfg.step_limit_short, cfg.step_limit_long)
    return cfg, run.build_pipeline(cfg, worlds.n, cache), worlds


def own_sum(t, head):
    return t["own"]["decide"][head] + t["own"]["decide_fresh"][head]


def test_one_adaptation_round_grows_an_expert_and_keeps_memory_shapes(pipeline_and_worlds):
    cfg, pipe, worlds = pipeline_and_worlds
    mem0 = pipe.empty_memory()
    st = adapt.AdaptState(memory=mem0, mono=dict(pipe.base_params))
    st = adapt.adapt_round(pipe, st, worlds, seed=0, monolithic=True)
    h = st.history[0]
    assert h["control"] > 0 and len(h["inserted"]) >= 1, h
    # Every control failure of the episode is kept as a candidate (none dropped at this size), and
    # the buffered snapshots name the worlds they came from.
    assert h["control_failures_kept"] == h["control"] and h["control_failures_dropped"] == 0
    assert h["control_failure_worlds"] <= worlds.n and h["growth_candidates"] >= h["distinct_candidates"] >= 1
    assert int(np.asarray(st.memory.valid).sum()) >= 1
    # Eq. 23's gates for every remaining same-subgoal pair are in the round's record (the report's "why").
    g = np.asarray(st.memory.g)[np.asarray(st.memory.valid)]
    n_pairs = sum(int(c) * (int(c) - 1) // 2 for c in np.unique(g, return_counts=True)[1])
    assert len(h["merge_gates"]) == min(n_pairs, 10)
    d = pipe.cfg.moec.delta_merge  # (cos is rounded to 4 digits in the record: skip pairs at the threshold)
    assert all(x["close"] == (x["cos"] > d) for x in h["merge_gates"] if abs(x["cos"] - d) > 1e-3)
    assert h["consolidation_passes"] in (0, 1, 2)
    same = jax.tree.map(lambda a, b: (a.shape, a.dtype) == (b.shape, b.dtype), mem0, st.memory)
    assert all(jax.tree.leaves(same))
    slot = h["inserted"][0]
    # stats_k: the inserted expert's FIFO holds its held-out outcomes on the decide fresh worlds of its
    # context (the last history_len); it has its own BC store.
    t0 = next(t for t in h["trained"] if t.get("inserted"))
    seq = t0["own"]["outcomes"]["decide_fresh"]["expert"][-pipe.cfg.moec.history_len:]
    assert int(st.memory.stats.count[slot]) == len(seq) == min(pipe.cfg.own_copies, pipe.cfg.moec.history_len)
    assert slot in st.bc_store and t0["slot"] == slot
    assert float(np.asarray(st.memory.stats.successes[slot]).sum()) == sum(seq)
    assert t0["better_on_decide"] == (own_sum(t0, "expert") > own_sum(t0, "base")
                                      and t0["own"]["decide_fresh"]["expert"] >= t0["own"]["decide_fresh"]["base"])
    # The insertion policy's verdict is stored with every trained head, and only admitted heads went in.
    for t in h["trained"]:
        assert t["admitted"] == adapt.admits(pipe.cfg.insert, adapt.insertion_decision(t["own"]))
        assert t["safe_on_decide"] == adapt.insertion_decision(t["own"])["safe"]
        assert not t["inserted"] or t["admitted"]
    # The monolithic baseline trained its backbone on the same contexts; MoEC's backbone is untouched.
    moved = jax.tree.map(lambda a, b: bool(jnp.any(a != b)), st.mono["backbone"], pipe.base_params["backbone"])
    assert any(jax.tree.leaves(moved))
    # Evaluation: frozen (memory bit-identical afterwards), one episode per evaluation world, and
    # seeded apart from adaptation (different starting worlds).
    before = jax.tree.map(np.asarray, st.memory)
    res = adapt.evaluate_frozen(pipe, worlds, cfg.trials, st.memory, cfg.seed)
    assert all(jax.tree.leaves(jax.tree.map(lambda a, b: np.array_equal(a, np.asarray(b)), before, st.memory)))
    assert res["episodes"] == worlds.n and sum(t["trials"] for t in res["tasks"].values()) == worlds.n
    # Each world's steps: within its limit, and together the steps the tasks' usage counted.
    limits = np.asarray(worlds.params.max_steps)
    assert len(res["world_steps"]) == worlds.n and all(0 < s <= m for s, m in zip(res["world_steps"], limits))
    assert sum(res["world_steps"]) == sum(t["expert_steps"] + t["base_steps"] + t["macro_steps"]
                                          for t in res["tasks"].values())
    # How each ended: solved, or not and before its limit (died), or at it.
    assert res["world_end"] == ["solved" if ok else "died" if s < m else "limit"
                                for ok, s, m in zip(res["world_success"], res["world_steps"], limits)]
    # A death record exactly where the episode died; the dying step itself took the last health, so its window
    # holds some damage.
    assert [d is not None for d in res["world_death"]] == [e == "died" for e in res["world_end"]]
    assert all(sum(d["damage"]) > 0 and d["cause"] in ("fall", "lava", "mob") for d in res["world_death"] if d)
    # Per expert in the evaluation: its routed episodes add up to the episode count, its steps to the tasks'.
    ex = res["experts"]
    assert sum(e["episodes"] for e in ex.values()) == res["expert_episodes"]
    assert sum(e["steps"] for e in ex.values()) == sum(t["expert_steps"] for t in res["tasks"].values())
    assert all(0 <= e["successes"] <= e["episodes"] and int(k) in h["inserted"] for k, e in ex.items())
    assert pipe._run._cache_size() == 1  # one compile for every chunk of every episode (one-device mesh)
    k_eval = adapt.stream_key(0, adapt.EVAL_STREAM)
    k_adapt = adapt.stream_key(0, adapt.ADAPT_STREAM, 0)
    assert not np.array_equal(np.asarray(k_eval), np.asarray(k_adapt))


def test_consolidation_fires_at_the_first_idle_point_of_a_round(pipeline_and_worlds):
    """Two same-subgoal experts with one context key (a constructed mergeable pair) are merged at
    the round's first idle point, the end of the controller episode, before growth (Sec. 3.4:
    every T_c steps at the first idle point; T_c = 1 here)."""
    from moec_jax.core import memory as mem_lib
    cfg, pipe, worlds = pipeline_and_worlds
    mem = pipe.empty_memory()
    g = jnp.int32(int(np.asarray(worlds.plans)[0, 0, 1]))  # the first task's first subgoal tag
    z = jax.random.normal(jax.random.PRNGKey(7), (mem.z.shape[-1],))
    for _ in range(2):
        mem, _ = mem_lib.insert(mem, g, z, pipe.base_params["head"], jnp.int32(0))
    st = adapt.AdaptState(memory=mem, mono=None)
    st = adapt.adapt_round(pipe, st, worlds, seed=3, monolithic=False, consolidate=True)
    merges = st.history[0]["merges"]
    assert [m["at"] for m in merges][:1] == ["after the episode"], merges
    assert {merges[0]["kept"], merges[0]["freed"]} == {0, 1}
    assert st.last_consolidation > 0


def _attack_and_idle_own_context(pipe, state, params):
    """The own-context check of ``mine dirt x1`` from ``state`` for two heads: the base head biased to always
    attack, and to do nothing."""
    from envs import actions as A
    base = pipe.base_params["head"]

    def biased(action):
        b = jnp.zeros_like(base["pi_out"]["bias"]).at[action].set(30.0)
        return {**base, "pi_out": {**base["pi_out"], "bias": b}}

    row = task_lib.subgoal_row("mine", "dirt", 1)
    return pipe.own_context(jax.random.PRNGKey(1), {"attack": biased(A.ATTACK), "idle": biased(A.NOOP)}, state,
                            params, row)


def test_own_context_check_tells_a_head_that_succeeds_from_one_that_fails(pipeline_and_worlds, sp, jit_reset):
    """The own-context check on a hand-built context (flat world, looking down at grass, subgoal
    ``mine dirt``): a head that always attacks succeeds on every held-out copy of C_fail, one that
    never acts on none; both sets (decide / report) and the fresh worlds are measured."""
    from conftest import flat_state
    cfg, pipe, worlds = pipeline_and_worlds
    params = jax.tree.map(lambda x: x[0], worlds.params)
    state = flat_state(jit_reset(jax.random.PRNGKey(0), params)[0], sp).replace(pitch=jnp.int32(2))
    out = _attack_and_idle_own_context(pipe, state, params)
    assert out["budget"] == 60  # the test's failure budget, nothing of the count held yet
    for name in ("decide", "report"):
        assert out[name] == {"attack": 1.0, "idle": 0.0}, out
        assert out["deaths"][name] == {"attack": 0.0, "idle": 0.0}, out["deaths"]  # nothing can hurt the agent here
    assert set(out["fresh"]) == {"attack", "idle"} and out["fresh"]["idle"] == 0.0
    assert set(out["died"]) == set(out["outcomes"]) == set(out["deaths"])


def test_own_context_check_counts_the_copies_that_die(pipeline_and_worlds, sp, jit_reset):
    """A C_fail above lava at 1 health (``mine dirt``; the dirt lies under the lava): every copy of it dies
    on its first step under either head, so its death rate is 1 and its success 0; a copy that died did not
    succeed, in every set (the fresh worlds are new worlds of the context, not this one)."""
    from conftest import flat_state
    cfg, pipe, worlds = pipeline_and_worlds
    params = jax.tree.map(lambda x: x[0], worlds.params)
    state = flat_state(jit_reset(jax.random.PRNGKey(0), params)[0], sp, top="lava").replace(
        pitch=jnp.int32(2), health=jnp.float32(1.0))
    out = _attack_and_idle_own_context(pipe, state, params)
    for name in ("decide", "report"):
        assert out[name] == {"attack": 0.0, "idle": 0.0}, out
        assert out["deaths"][name] == {"attack": 1.0, "idle": 1.0}, out["deaths"]
    for name, heads in out["died"].items():
        for h, died in heads.items():
            won = out["outcomes"][name][h]
            assert len(died) == len(won) == cfg.adapt.own_copies
            assert not any(d and w for d, w in zip(died, won)), (name, h)
            assert out["deaths"][name][h] == np.mean(died)
    # At full health the idle agent burns for a few steps before it dies: a death within a budget of 60 steps,
    # but not within one of 2 (the copy is still alive when its budget ends, so it neither succeeded nor died).
    import copy
    import dataclasses
    from moec_jax.control import failure as failure_lib
    healthy = state.replace(health=jnp.float32(20.0))
    for budget, want in ((60, 1.0), (2, 0.0)):
        p = copy.copy(pipe)  # the same compiled pieces, another failure budget
        p.cfg = dataclasses.replace(pipe.cfg, failure=failure_lib.FailureConfig.uniform(budget, budget))
        out = _attack_and_idle_own_context(p, healthy, params)
        assert out["budget"] == budget
        for name in ("decide", "report"):
            assert out[name]["idle"] == 0.0 and out["deaths"][name]["idle"] == want, (budget, out["deaths"])


def test_own_context_check_with_compaction_equals_the_full_batch(pipeline_and_worlds, sp, jit_reset):
    """``own_compact_min``: the decided copies leave the own-context batch between calls, and every copy's
    outcome is the full batch's (two contexts whose budgets span one and three calls, a head that succeeds
    at once, the base head and a perturbed one)."""
    import copy
    import dataclasses
    from conftest import flat_state
    from envs import actions as A
    from moec_jax.control import failure as failure_lib
    cfg, pipe, worlds = pipeline_and_worlds
    params = jax.tree.map(lambda x: x[0], worlds.params)
    s0 = jit_reset(jax.random.PRNGKey(0), params)[0]
    flat = flat_state(s0, sp).replace(pitch=jnp.int32(2))
    base = pipe.base_params["head"]
    attack = {**base, "pi_out": {**base["pi_out"], "bias": jnp.zeros_like(base["pi_out"]["bias"]).at[A.ATTACK].set(30.0)}}
    leaves, tree = jax.tree.flatten(base)
    noisy = tree.unflatten([x + 0.5 * jax.random.normal(jax.random.PRNGKey(7 + i), x.shape, x.dtype)
                            for i, x in enumerate(leaves)])
    stack = lambda *xs: jax.tree.map(lambda *ys: jnp.stack(ys), *xs)  # noqa: E731
    states, env_params = stack(flat, s0), stack(params, params)
    rows = np.stack([task_lib.subgoal_row("mine", "dirt", 1), task_lib.subgoal_row("collect", "wheat_seeds", 1)])
    heads = {h: stack(p, p) for h, p in (("attack", attack), ("base", base), ("noisy", noisy))}
    keys = jax.random.split(jax.random.PRNGKey(3), 2)

    def check(min_rows):
        p = copy.copy(pipe)  # the same compiled pieces; budgets of one call (mine) and three (collect)
        p.cfg = dataclasses.replace(pipe.cfg, own_compact_min=min_rows, failure=failure_lib.FailureConfig(
            budget={v: 250 if v == "collect" else 60 for v in task_lib.VERBS},
            per_unit={v: 0 for v in task_lib.VERBS}, window=dict(pipe.cfg.failure.window)))
        seen = []
        if p._own_step_b is None:  # build the compiled pieces, then watch the batch sizes
            p.own_contexts(keys, heads, states, env_params, rows, 2)
        step = p._own_step_b
        p._own_step_b = lambda hw, wk, *a: (seen.append(int(wk.shape[0])), step(hw, wk, *a))[1]
        out = p.own_contexts(keys, heads, states, env_params, rows, 2)
        pipe._own_args_b, pipe._own_init_b, pipe._own_step_b = p._own_args_b, p._own_init_b, step
        return out, seen

    full, full_sizes = check(0)
    part, part_sizes = check(96)
    assert len(set(full_sizes)) == 1 and part_sizes[0] == full_sizes[0] and min(part_sizes) < full_sizes[0]
    assert [o["budget"] for o in full] == [60, 250]
    assert part == full
    outs = [x for o in full for s in o["outcomes"].values() for v in s.values() for x in v]
    assert any(outs) and not all(outs)  # mixed outcomes: some copies decided early, some ran to the budget
    # Deaths through the compaction path: the first context above lava at 1 health dies on its first step, so
    # its copies leave the batch at the first compaction while the collect copies run on.
    states = stack(flat_state(s0, sp, top="lava").replace(pitch=jnp.int32(2), health=jnp.float32(1.0)), s0)
    full, full_sizes = check(0)
    part, part_sizes = check(96)
    assert min(part_sizes) < full_sizes[0] and part == full
    for name in ("decide", "report"):
        assert all(all(d) for d in full[0]["died"][name].values()), full[0]["died"][name]
    with pytest.raises(ValueError, match="own_compact_min"):
        dataclasses.replace(pipe.cfg, own_compact_min=-1)


def test_killed_and_resumed_run_matches_uninterrupted(ckpts, cache, tmp_path, monkeypatch):
    assert run.main(_argv(ckpts, tmp_path, "whole"), cache=cache) == 0
    whole = json.loads((tmp_path / "whole" / "results.json").read_text())

    real = adapt_state.save_state
    calls = {"n": 0}

    def save_then_die(path, st):
        real(path, st)
        calls["n"] += 1
        if calls["n"] == 1:
            raise KeyboardInterrupt("simulated kill after round 1")

    monkeypatch.setattr(adapt_state, "save_state", save_then_die)
    with pytest.raises(KeyboardInterrupt):  # and its evaluations batched: base and MoEC as copies of one episode
        run.main(_argv(ckpts, tmp_path, "cut", extra=["eval_copies=2"]), cache=cache)
    assert not (tmp_path / "cut" / "results.json").exists()
    first = json.loads((tmp_path / "cut" / "wall.json").read_text())["processes"]
    assert len(first) == 1 and first[0] > 0  # the killed process's time, up to its last finished round
    # A kill during a checkpoint write leaves a temporary round behind: resume removes it.
    junk = tmp_path / "cut" / "adapt" / "round_002.tmp-deadbeef"
    junk.mkdir()
    (junk / "half_written").write_text("x")
    assert run.main(["--resume", str(tmp_path / "cut")], cache=cache) == 0
    assert not junk.exists()
    cut = json.loads((tmp_path / "cut" / "results.json").read_text())
    procs = cut["meta"]["wall_s_processes"]
    assert len(procs) == 2 and procs[0] == pytest.approx(first[0])
    assert cut["meta"]["wall_s"] == pytest.approx(sum(procs))  # summed across the kill and the resume
    assert len(cut["meta"]["compile_processes"]) == 2  # and the compile record of each process
    no_wall = lambda ev: {k: {f: x for f, x in v.items() if f not in ("wall_s", "batch")} for k, v in ev.items()}  # noqa: E731
    assert no_wall(cut["evaluations"]) == no_wall(whole["evaluations"])
    # The batched path ran, one episode per protocol (the default preset has two).
    assert cut["evaluations"]["moec"]["batch"]["variants"] == ["moec", "base"]  # MoEC first: the base follows it
    assert cut["evaluations"]["base@rerun"]["batch"]["variants"] == ["moec@rerun", "base@rerun"]
    assert "batch" not in whole["evaluations"]["moec"]
    no_round_wall = lambda rs: [{k: v for k, v in r.items() if k != "wall_s"} for r in rs]  # noqa: E731
    assert no_round_wall(cut["adaptation"]["rounds"]) == no_round_wall(whole["adaptation"]["rounds"])
    assert cut["adaptation"]["count_curve"] == whole["adaptation"]["count_curve"]
    report = (tmp_path / "cut" / "report.md").read_text()
    assert "Table 1" in report and (tmp_path / "cut" / "fig_groups.png").stat().st_size > 0
    # A finished run gains evaluations on resume (Table 2's expert groups); its adaptation and its earlier
    # evaluations are loaded, not repeated.
    assert run.main(["--resume", str(tmp_path / "cut"), "--set", "ablations=groups,no_merge"], cache=cache) == 0
    more = json.loads((tmp_path / "cut" / "results.json").read_text())
    # Fig. 6's arm without merging: nothing merged in this run, so it is the main adaptation (run.run_no_merge).
    assert not any(h["merges"] for h in more["adaptation"]["rounds"])
    assert more["adaptation"]["count_curve_no_merge"] == adapt.growth_curve(more["adaptation"]["rounds"])
    assert not (tmp_path / "cut" / "adapt_no_merge").exists()
    assert {f"moec_w_{g}" for g in adapt.EXPERT_GROUPS} <= set(more["evaluations"])
    # Groups whose live slots equal an earlier variant's are that variant's episode, copied (run.same_episodes).
    copied = {g: more["evaluations"][f"moec_w_{g}"].get("same_episode_as") for g in adapt.EXPERT_GROUPS}
    for g, src in copied.items():
        if src is not None:
            ev_g, ev_src = more["evaluations"][f"moec_w_{g}"], more["evaluations"][src]
            assert ev_g["world_success"] == ev_src["world_success"] and ev_g["wall_s"] == 0.0
    assert any(src is not None for src in copied.values())  # six cumulative groups over this tiny run's experts
    assert {k: more["evaluations"][k] for k in cut["evaluations"]} == cut["evaluations"]
    assert more["adaptation"]["rounds"] == cut["adaptation"]["rounds"]
    # the addition is timed apart: the run's own wall time and processes are the two of before (issue #46)
    assert more["meta"]["wall_s_processes"] == cut["meta"]["wall_s_processes"]
    assert more["meta"]["wall_s"] == cut["meta"]["wall_s"] and more["meta"]["commit"] == cut["meta"]["commit"]
    added = more["meta"]["additions"]["ablations=groups,no_merge"]
    assert len(added["wall_s_processes"]) == 1 and added["wall_s"] > 0
    assert "Additions to the finished run" in (tmp_path / "cut" / "report.md").read_text()
    assert "Table 2" in (tmp_path / "cut" / "report.md").read_text()
    # Each expert against the base on its own worlds, from the run's records and re-played from its checkpoints.
    from experiments.analysis import expert_attribution
    from experiments import report as report_lib
    ev = more["evaluations"]
    assert len(ev["moec"]["world_experts"]) == len(ev["moec"]["world_success"])
    at = report_lib.expert_attribution(ev)
    assert at["none"]["wins"] == at["none"]["losses"] == 0  # no expert ran: the base's episode
    out = expert_attribution.main([str(tmp_path / "cut"), "--out", str(tmp_path / "attr"), "--compact-min", "0"])
    r = out["runs"]["cut"]
    assert r["reproduced"]["base"]["equal"] and r["reproduced"]["moec"]["equal"]
    assert {str(e["slot"]): {k: e[k] for k in at["slots"][str(e["slot"])]} for e in r["experts"]} == at["slots"]
    ag = out["pooled"]["first_agree"]
    assert ag["agree"] == ag["started"] == len(r["first_rows"])  # both episodes agree up to each first expert
    assert sum(e["first"]["task"]["worlds"] for e in r["experts"]) == ag["started"]
    assert (tmp_path / "attr" / "expert_attribution.md").read_text().startswith("# Experts against the base")
    # The run's own first-expert records (read while it evaluated, batched here) give the re-play's rows.
    from experiments.analysis import first_expert
    rows, agree = first_expert.from_evals(ev, report_lib.slot_tags(more["adaptation"]["memory"]))
    assert rows == r["first_rows"] and agree == r["first_agree"]
    assert more["summary"]["first_expert"]["first_agree"] == agree
    assert "## Each world's first expert against the base" in (tmp_path / "cut" / "report.md").read_text()
    # The routing-radius ablation on resume: at the run's own gamma (0.5) it plays MoEC's episode world for
    # world (here the cached pipeline: the same routing config is the same compiled pipeline), and a larger
    # gamma reaches the routing: fewer steps on experts.
    assert run.main(["--resume", str(tmp_path / "cut"), "--set", "ablations=groups,no_merge,route_radius,eq18_routing",
                     "route_gammas=0.5,0.95"], cache=cache) == 0
    rr = json.loads((tmp_path / "cut" / "results.json").read_text())["evaluations"]
    same = ("world_success", "world_steps", "world_experts", "tasks")
    assert {k: rr["moec_route_0.50"][k] for k in same} == {k: rr["moec"][k] for k in same}
    assert report_lib.expert_share(rr["moec"])[0] > 0
    assert report_lib.expert_share(rr["moec_route_0.95"])[0] < report_lib.expert_share(rr["moec"])[0]
    assert rr["moec_route_0.95"]["gamma_route"] == 0.95
    assert {k: rr[k] for k in more["evaluations"]} == more["evaluations"]  # earlier evaluations reused
    assert "## Routing radius" in (tmp_path / "cut" / "report.md").read_text()
    # App. A.1's Eq. 18 routing over the same frozen memory: its own pipeline, recorded as such.
    assert rr["moec_eq18"]["routing_variant"] == "uncertainty" and len(rr["moec_eq18"]["world_success"]) == len(
        rr["moec"]["world_success"])
    assert "## Uncertainty-aware routing" in (tmp_path / "cut" / "report.md").read_text()
    from experiments.analysis import route_radius
    assert route_radius.main([str(tmp_path / "cut"), "--out", str(tmp_path / "rr")]) == 0
    rows = json.loads((tmp_path / "rr" / "results.json").read_text())["all"]["rows"]
    assert [r["variant"] for r in rows] == ["moec", "moec_route_0.50", "moec_route_0.95", "moec_eq18"]
    assert rows[1]["vs_moec"]["wins"] == rows[1]["vs_moec"]["losses"] == 0
    with pytest.raises(SystemExit):  # only seed 0 is there: nothing left to select gamma on
        route_radius.main([str(tmp_path / "cut"), "--out", str(tmp_path / "rr"), "--confirm", "0"])


def test_sign_test_and_paired_counts_by_hand():
    from experiments import report
    assert report.sign_test(3, 0) == pytest.approx(0.25)  # 2 * (1/2)^3
    assert report.sign_test(10, 2) == pytest.approx(2 * (1 + 12 + 66) / 4096)
    assert report.sign_test(0, 0) == 1.0
    ev = {"base": {"world_success": [True, False, False, True]}, "moec": {"world_success": [True, True, True, False]}}
    pr = report.paired(ev, "moec")
    assert {k: pr[k] for k in ("wins", "losses", "both", "worlds", "p", "p_value")} == {
        "wins": 2, "losses": 1, "both": 1, "worlds": 4, "p": 1.0, "p_value": 1.0}
    assert pr["diff"] == pytest.approx(0.25)  # 3/4 - 2/4
    # Bootstrap of the paired difference: degenerate cases by hand, and one seeded case against a NumPy
    # reference written out here.
    assert report.bootstrap_diff_ci([1, 0, 1], [1, 0, 1]) == [0.0, 0.0]
    assert report.bootstrap_diff_ci([1, 1, 1], [0, 0, 0]) == [1.0, 1.0]
    a, b = np.array([1, 1, 0, 1, 0, 1, 1, 0]), np.array([0, 1, 0, 0, 0, 1, 0, 0])
    idx = np.random.default_rng(0).integers(0, 8, (10000, 8))
    ref = np.quantile((a - b)[idx].mean(1), [0.025, 0.975])
    assert report.bootstrap_diff_ci(a, b) == pytest.approx(list(ref))
    lo, hi = report.bootstrap_diff_ci(a, b)
    assert lo <= (a - b).mean() <= hi and lo > 0  # 3 wins, 0 losses: the interval excludes 0
    s = report.summary({"base": {"tasks": {"t": {"success_rate": 0.5}}, "world_success": [True, False, False, True]},
                        "moec": {"tasks": {"t": {"success_rate": 0.75}}, "world_success": [True, True, True, False]}},
                       {"rounds": [{"merges": [{"kept": 1}]}, {"merges": []}]})
    assert s["base"] == 0.5 and s["moec"] == 0.75 and s["merges"] == 1 and s["protocol"] == "held_out"
    assert s["paired"]["moec_vs_base"]["wins"] == 2 and "moec_vs_full_ft" not in s["paired"]


def test_plan_errors_ablation_runs_end_to_end_and_is_reported(ckpts, cache, tmp_path):
    """Injected planning errors reach the judge through the run: both variants are evaluated on the same
    worlds with corrupted plans, what was injected is recorded, and the report has the section."""
    argv = _argv(ckpts, tmp_path, "pe", extra=["adapt_rounds=1", "ablations=plan_errors", "plan_errors.swap_rate=0",
                                               "plan_errors.count_rate=0", "plan_errors.drop_rate=1.0"])
    argv = [a for a in argv if a != "adapt_rounds=2"]
    argv[argv.index("wheat_seeds")] = "stick"  # a plan with prerequisites to drop (same world count: one compile)
    assert run.main(argv, cache=cache) == 0
    res = json.loads((tmp_path / "pe" / "results.json").read_text())
    ev = res["evaluations"]
    assert {"base_plan_errors", "moec_plan_errors"} <= set(ev)
    injected = ev["moec_plan_errors"]["injected"]
    assert len(injected) == len(TASKS) * 2 and any("drop" in e for e in injected)
    assert ev["moec_plan_errors"]["world_success"] != [] and "judge" in ev["moec_plan_errors"]
    assert "Planning errors on purpose" in (tmp_path / "pe" / "report.md").read_text()


def test_context_shift_run_adapts_on_targets_and_evaluates_the_source_too(ckpts, cache, tmp_path):
    """The context-shift track end to end on the tiny world: adaptation and the held-out evaluation play the
    target contexts (trial j of a task in contexts[j % 2]), the ``source`` protocol plays the same tasks in the
    source context on a stream of its own, and results, report and pooling say it per context."""
    argv = _argv(ckpts, tmp_path, "shift", extra=["adapt_rounds=1", "contexts=taiga,night",
                                                  "protocols=held_out,source", "baselines=full_ft"])
    argv = [a for a in argv if a != "adapt_rounds=2"]
    assert run.main(argv, cache=cache) == 0
    res = json.loads((tmp_path / "shift" / "results.json").read_text())
    ev = res["evaluations"]
    assert {"base", "moec", "full_ft", "base@source", "moec@source", "full_ft@source"} <= set(ev)
    assert ev["moec"]["world_context"] == ["taiga", "night"] * len(TASKS)
    assert set(ev["moec"]["contexts"]) == {"taiga", "night"} and ev["moec"]["contexts"]["taiga"]["worlds"] == len(TASKS)
    assert ev["moec@source"]["world_context"] == ["source"] * 2 * len(TASKS)
    # The source protocol's worlds are other worlds (their own stream), not the targets' with other params.
    assert ev["base@source"]["world_steps"] != ev["base"]["world_steps"] or ev["base@source"] != ev["base"]
    md = (tmp_path / "shift" / "report.md").read_text()
    assert "## Per context (success %)" in md and "| source | `source` |" in md and "`night`" in md
    from experiments import seeds
    cfg = json.loads((tmp_path / "shift" / "config.json").read_text())
    other = json.loads(json.dumps(res))
    pooled = seeds.pool([(cfg, res), ({**cfg, "seed": 1, "name": "shift1"}, other)])
    ctx = pooled["protocols"]["held_out"]["contexts"]
    assert set(ctx) == {"taiga", "night"} and ctx["night"]["moec_vs_base"]["diff_per_seed"][0] == pytest.approx(
        100 * (ev["moec"]["contexts"]["night"]["success_rate"] - ev["base"]["contexts"]["night"]["success_rate"]))
    assert set(pooled["protocols"]["source"]["contexts"]) == {"source"}
    assert "moec_vs_full_ft" in pooled["protocols"]["source"]["paired"]
    assert "| `night` |" in seeds.markdown(pooled)
    cells = pooled["protocols"]["held_out"]["task_contexts_moec_vs_base"]
    assert set(cells) == {f"{t} @ {c}" for t in TASKS for c in ("taiga", "night")}
    assert all(v["trials"] == 2 for v in cells.values())  # one world per task and context, two seeds


@pytest.mark.slow  # one more pipeline compile (about 50 s); the plan functions and the validation are tested by default
def test_llm_planner_run_end_to_end_against_a_local_endpoint(ckpts, cache, tmp_path, monkeypatch):
    """planner=llm: the first plans (and the judge's replans) come from an OpenAI-compatible endpoint,
    here a local server that answers with the right one-subgoal plan for the task it is asked about."""
    import http.server
    import threading

    asked = []

    class Handler(http.server.BaseHTTPRequestHandler):
        def log_message(self, *a):
            pass

        def do_POST(self):
            body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            user = body["messages"][-1]["content"]
            asked.append(user)
            step = {"verb": "collect", "target": "wheat_seeds", "count": 1} if "wheat_seeds" in user else \
                {"verb": "mine", "target": "dirt", "count": 1}
            reply = {"choices": [{"message": {"role": "assistant", "content": json.dumps({"plan": [step]})}}]}
            data = json.dumps(reply).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        monkeypatch.setenv("MOEC_LLM_BASE_URL", f"http://127.0.0.1:{srv.server_address[1]}/v1")
        monkeypatch.setenv("MOEC_LLM_MODEL", "local-test")
        argv = [a for a in _argv(ckpts, tmp_path, "llm", extra=["adapt_rounds=1", "planner=llm", "baselines="])
                if a != "adapt_rounds=2"]
        assert run.main(argv, cache=cache) == 0
    finally:
        srv.shutdown()
        srv.server_close()
    res = json.loads((tmp_path / "llm" / "results.json").read_text())
    assert res["meta"]["config"]["planner"] == "llm" and {"base", "moec"} <= set(res["evaluations"])
    assert any("wheat_seeds" in u for u in asked) and any("dirt" in u for u in asked)  # once per task, cached


def test_ppo_start_states_mix_fail_copies_and_fresh_worlds_of_the_context(pipeline_and_worlds, sp, jit_reset):
    """A new expert's PPO worlds: the first ``n - n_fresh`` restore C_fail exactly, the rest are new
    worlds of its context (C_fail's biome, time of day and inventory, step 0, other terrain), reset
    from their own keys (the pipeline's one compiled reset, in chunks, equals a reset per world)."""
    from moec_jax.adapt.pipeline import fresh_start_args
    cfg, pipe, worlds = pipeline_and_worlds
    params = jax.tree.map(lambda x: x[0], worlds.params)
    state = jit_reset(jax.random.PRNGKey(3), params)[0]
    state = state.replace(inventory=state.inventory.at[5].set(3), time=jnp.int32(777), step=jnp.int32(40))
    one = lambda t: jax.tree.map(lambda x: jnp.asarray(x)[None], t)  # noqa: E731
    states, p = jax.tree.map(lambda x: x[0], pipe.start_states(one(jax.random.PRNGKey(4)), one(state), one(params)))
    assert states.pos.shape == (4, 3) and p.max_steps.shape == (4,)
    for i in (0, 1):
        same = jax.tree.map(lambda a, b, i=i: np.array_equal(np.asarray(a[i]), np.asarray(b)), states, state)
        assert all(jax.tree.leaves(same))
    for i in (2, 3):
        assert int(states.biome[i]) == int(state.biome) and int(states.time[i]) == 777 % int(params.day_length)
        assert np.array_equal(np.asarray(states.inventory[i]), np.asarray(state.inventory))
        assert int(states.step[i]) == 0 and not np.array_equal(np.asarray(states.blocks[i]), np.asarray(state.blocks))
    assert pipe.cfg.ppo_fresh_starts == 2  # ppo_envs = 4, half of them fresh by default
    keys, fresh_p = fresh_start_args(jax.random.PRNGKey(4), state, params, 2)
    for i in (0, 1):
        alone = jit_reset(keys[i], jax.tree.map(lambda x, i=i: x[i], fresh_p))[0]
        same = jax.tree.map(lambda a, b, i=i: np.array_equal(np.asarray(a[2 + i]), np.asarray(b)), states, alone)
        assert all(jax.tree.leaves(same)), i


def test_vmapped_expert_ppo_equals_sequential_ppo_per_head(pipeline_and_worlds, jit_reset):
    """``train_heads`` (all new heads in one vmapped program) gives each head what ``train_head`` gives
    it alone with the same key: the same parameters up to float reduction order, the same curve."""
    cfg, pipe, worlds = pipeline_and_worlds
    B = pipe.cfg.max_new_experts
    params = jax.tree.map(lambda x: x[:B], worlds.params)
    states = jax.vmap(lambda k, p: jit_reset(k, p)[0])(jax.random.split(jax.random.PRNGKey(5), B), params)
    rows = np.asarray(worlds.plans)[:B, 0]
    keys = jax.random.split(jax.random.PRNGKey(6), B)
    base = pipe.base_params["head"]
    heads = jax.tree.map(lambda x: jnp.stack([x] * B), base)
    ticks = []
    vm = pipe.train_heads(keys, heads, states, params, rows, B, progress=ticks.append)
    assert sum(ticks) == B * pipe.cfg.ppo_updates  # the PPO bar counts every head-update once
    for j in range(B):
        take = lambda t, j=j: jax.tree.map(lambda x: x[j], t)  # noqa: E731
        p, m, sample = pipe.train_head(keys[j], "head_only", {"backbone": pipe.base_params["backbone"], "head": base},
                                       take(states), take(params), rows[j])
        close = jax.tree.map(lambda a, b: np.allclose(np.asarray(a), np.asarray(b), atol=1e-5), vm[j][0], p["head"])
        assert all(jax.tree.leaves(close)), j
        moved = jax.tree.map(lambda a, b: bool(np.any(np.asarray(a) != np.asarray(b))), p["head"], base)
        assert any(jax.tree.leaves(moved))  # PPO changed the head (the comparison is not of two no-ops)
        assert vm[j][1]["curve"]["episodes"] == m["curve"]["episodes"] and vm[j][1]["episode_cap"] == m["episode_cap"]
        assert np.array_equal(vm[j][2]["action"], sample["action"])


def test_padding_rows_do_not_change_the_real_experts(pipeline_and_worlds, jit_reset):
    """Padding rows of the vmapped expert PPO (n < B real experts) get an episode cap they never reach,
    so they do not truncate and force the truncation bootstrap on every step; the real rows' results
    are bitwise those of padding rows capped at 1 step (the old caps, which truncated every step)."""
    from moec_jax.adapt.pipeline import PAD_EPISODE_CAP
    cfg, pipe, worlds = pipeline_and_worlds
    B = pipe.cfg.max_new_experts
    n = B - 1
    assert n >= 1
    params = jax.tree.map(lambda x: x[:B], worlds.params)
    states = jax.vmap(lambda k, p: jit_reset(k, p)[0])(jax.random.split(jax.random.PRNGKey(5), B), params)
    rows = np.asarray(worlds.plans)[:B, 0]
    keys = jax.random.split(jax.random.PRNGKey(7), B)
    heads = jax.tree.map(lambda x: jnp.stack([x] * B), pipe.base_params["head"])
    runners, limits = pipe.expert_runners(keys, heads, states, params, rows, n)
    assert limits.shape == (B, pipe.cfg.ppo_envs)  # a cap per PPO world (each from its own start state)
    assert (limits[n:] == PAD_EPISODE_CAP).all() and ((0 < limits[:n]) & (limits[:n] < PAD_EPISODE_CAP)).all()
    # a real row truncates within the rollout, so both versions run the batched bootstrap with different padding
    assert limits[:n].max() < pipe.cfg.moec.rollout_len
    old = runners.replace(env=runners.env.replace(limit=runners.env.limit.at[n:].set(1)))
    new, m_new = pipe.advance_experts(runners)
    old, m_old = pipe.advance_experts(old)
    for a, b in zip(jax.tree.leaves((new.params["head"], new.sample)), jax.tree.leaves((old.params["head"], old.sample))):
        assert np.array_equal(np.asarray(a)[:n], np.asarray(b)[:n])
    for f in ("episodes", "success_rate", "mean_return", "policy_loss"):
        assert np.array_equal(np.asarray(getattr(m_new, f))[:n], np.asarray(getattr(m_old, f))[:n]), f
    for a, b in zip(jax.tree.leaves((new.obs, new.ep_return)), jax.tree.leaves((old.obs, old.ep_return))):
        assert np.array_equal(np.asarray(a)[:n], np.asarray(b)[:n])
    # the old caps made the padding rows end an episode on every step; the new ones end only on termination
    # (the subgoal done, death, or the world's task solved)
    assert np.all(np.asarray(m_old.episodes)[n:] == pipe.cfg.moec.rollout_len * pipe.cfg.ppo_envs)
    assert np.all(np.asarray(m_new.episodes)[n:] < np.asarray(m_old.episodes)[n:])


def test_ppo_runs_in_whole_chunks_and_reports_each():
    """``ppo_chunk`` divides the update count (one compiled scan length); ``_chunked`` calls the chunk
    until the count is reached, ticks progress per call and concatenates metrics along the update axis."""
    from moec_jax.adapt.pipeline import PPO_CHUNK_MAX, _chunked, ppo_chunk
    from moec_jax.rl.ppo import UpdateMetrics
    assert [ppo_chunk(u) for u in (1, 7, 8, 12, 48, 50)] == [1, 7, 8, 6, 8, 5]
    assert all(u % ppo_chunk(u) == 0 and ppo_chunk(u) <= PPO_CHUNK_MAX for u in range(1, 200))
    fields = UpdateMetrics.__dataclass_fields__

    def chunk(r, k=4, b=3):  # runner = updates done; metrics leaves [b, k] (vmapped over b heads)
        return r + k, UpdateMetrics(**{f: np.tile(np.arange(r, r + k, dtype=np.float32), (b, 1)) for f in fields})

    ticks = []
    r, m = _chunked(chunk, 0, 12, ticks.append, axis=1)
    assert r == 12 and ticks == [4, 4, 4]
    assert np.array_equal(m.policy_loss, np.tile(np.arange(12, dtype=np.float32), (3, 1)))


class _ScalarTracker:
    """The per-world, per-step reading of expert episodes (the tracker before issue #18's vectorisation),
    kept as the reference the vectorised ``SegmentTracker`` must equal."""

    def __init__(self, n):
        self.open, self.closed_key, self.episodes = [None] * n, [None] * n, []

    def feed(self, trace, success, done):
        e, p, a, f, live = (np.asarray(trace[k]) for k in ("expert", "ptr", "ptr_acted", "failed", "live"))
        for w in range(e.shape[1]):
            for t in np.nonzero(live[:, w])[0]:
                code, ptr, cur = int(e[t, w]), int(p[t, w]), self.open[w]
                if cur is not None and ptr != cur[1]:
                    self._close(w, int(a[t, w]) > cur[1])
                    cur = None
                if cur is not None and code != cur[0] and code != -2:
                    self.open[w] = cur = (code, ptr) if code >= 0 else None
                if cur is None and code >= 0 and ptr >= 0 and (code, ptr) != self.closed_key[w]:
                    self.open[w] = cur = (code, ptr)
                if cur is not None and f[t, w]:
                    self.closed_key[w] = cur
                    self._close(w, False)
            if done[w] and self.open[w] is not None:
                self._close(w, bool(success[w]))

    def _close(self, w, ok):
        self.episodes.append((self.open[w][0], bool(ok)))
        self.open[w] = None

    def finish(self):
        for w in range(len(self.open)):
            if self.open[w] is not None:
                self._close(w, False)
        return self.episodes


def test_vectorised_segment_tracker_equals_the_per_world_reading_on_random_traces():
    """Random controller traces (experts, base head, macro; plan pointers that advance, stall or are
    replanned to -1; failures; worlds that end mid-chunk), fed in several chunks: the same episodes in
    the same order as the scalar reference."""
    rng = np.random.default_rng(0)
    for trial in range(20):
        n, T, chunks = int(rng.integers(1, 9)), int(rng.integers(1, 30)), int(rng.integers(1, 4))
        ref, vec = _ScalarTracker(n), adapt.SegmentTracker(n)
        ptr = np.zeros(n, np.int64)
        for _ in range(chunks):
            expert = rng.choice([-2, -1, 0, 1, 2, 3], size=(T, n), p=[0.2, 0.2, 0.2, 0.2, 0.1, 0.1])
            steps, acted = [], []
            for t in range(T):  # advance (ptr_acted), then perhaps a replan (ptr -1)
                ptr = np.where(ptr < 0, 0, np.where(rng.random(n) < 0.15, ptr + 1, ptr))
                acted.append(ptr.copy())
                ptr = np.where(rng.random(n) < 0.05, -1, ptr)
                steps.append(ptr.copy())
            trace = {"expert": expert, "ptr": np.stack(steps), "ptr_acted": np.stack(acted),
                     "failed": rng.random((T, n)) < 0.1, "live": rng.random((T, n)) < 0.9}
            done, success = rng.random(n) < 0.3, rng.random(n) < 0.5
            ref.feed(trace, success, done)
            vec.feed(trace, success, done)
        assert vec.finish() == ref.finish(), trial


def test_a_trained_expert_succeeds_where_the_base_head_mostly_fails(pipeline_and_worlds, sp, jit_reset):
    """A tiny-world failure context (flat world, looking down at grass, ``mine dirt x1`` within a 60-step
    budget) where the base head rarely attacks: head-only PPO from that context (C_fail copies and fresh
    worlds of it, the round's vmapped trainer) makes a head that measurably succeeds on held-out copies."""
    from conftest import flat_state
    from envs import actions as A
    cfg, pipe, worlds = pipeline_and_worlds
    params = jax.tree.map(lambda x: x[0], worlds.params)
    state = flat_state(jit_reset(jax.random.PRNGKey(0), params)[0], sp).replace(pitch=jnp.int32(2))
    base = pipe.base_params["head"]
    weak = {**base, "pi_out": {**base["pi_out"], "bias": jnp.zeros_like(base["pi_out"]["bias"]).at[A.ATTACK].set(0.5)}}
    row = np.asarray(task_lib.subgoal_row("mine", "dirt", 1))
    B = pipe.cfg.max_new_experts
    stack = lambda t: jax.tree.map(lambda x: jnp.stack([jnp.asarray(x)] * B), t)  # noqa: E731
    keys = jax.random.split(jax.random.PRNGKey(11), B)
    runners, limits = pipe.expert_runners(keys, stack(weak), stack(state), stack(params), np.stack([row] * B), 1)
    for _ in range(16):
        runners, m = pipe.advance_experts(runners)
    trained = jax.tree.map(lambda x: x[0], runners.params["head"])
    out = pipe.own_context(jax.random.PRNGKey(12), {"base": weak, "expert": trained}, state, params, row)
    assert out["report"]["base"] <= 0.6, out
    assert out["report"]["expert"] >= out["report"]["base"] + 0.25, out


def _memory_from_failures(pipe, worlds, seed: int = 0, scale: float = 0.5):
    """A memory of experts keyed on the control failures of one base episode (up to 4), each a
    perturbed copy of the base head, so routing sends worlds to them and they act unlike the base."""
    res = pipe.episode(adapt.stream_key(seed, adapt.EVAL_STREAM), worlds, pipe.empty_memory())
    n = min(int(res.carry.fail_n), 4)
    assert n >= 2, "the tiny world's base episode should have control failures"
    mem = pipe.empty_memory()
    base = pipe.base_params["head"]
    for i in range(n):
        leaves, tree = jax.tree.flatten(base)
        ks = jax.random.split(jax.random.PRNGKey(100 + i), len(leaves))
        head = tree.unflatten([x + scale * jax.random.normal(k, x.shape, x.dtype) for x, k in zip(leaves, ks)])
        mem, _ = mem_lib.insert(
            mem, res.carry.fail_row[i, 1], res.carry.fail_z[i], head, jnp.int32(0))
    return mem


def test_batched_variants_equal_separate_evaluations(pipeline_and_worlds):
    """Issue #18: variants that differ only in their memory mask (base = empty, a group, all) played as
    copies in one episode give each variant the evaluation a separate run gives it, field for field."""
    cfg, pipe, worlds = pipeline_and_worlds
    mem = _memory_from_failures(pipe, worlds)
    valid = np.asarray(mem.valid)
    half = valid & (np.arange(valid.size) < int(valid.sum()) // 2)
    masks = np.stack([np.zeros_like(valid), half, valid])
    names = ["base", "moec_half", "moec"]
    # Two batches of two copies (the compiled scan of the run test's eval_copies=2 serves both); MoEC's
    # full memory sits beside the empty mask in one and beside half the experts in the other.
    batched = adapt.evaluate_variants(pipe, worlds, cfg.trials, mem, masks[[0, 2]], cfg.seed, names[::2])
    other = adapt.evaluate_variants(pipe, worlds, cfg.trials, mem, masks[[1, 2]], cfg.seed, names[1:])
    assert other[1] == batched[1]  # a copy's episode does not depend on its neighbour
    batched = [batched[0], other[0], batched[1]]
    separate = [adapt.evaluate_frozen(pipe, worlds, cfg.trials, pipe.empty_memory(), cfg.seed, desc="base")]
    separate += [adapt.evaluate_frozen(pipe, worlds, cfg.trials, adapt.restrict_memory(mem, m), cfg.seed, desc=nm)
                 for m, nm in zip(masks[1:], names[1:])]
    for b, s, m in zip(batched, separate, masks):
        assert b.pop("experts_live") == int(m.sum())
        assert b == s
    # The adapted memory with no live slot plays the base controller's episode (why run.same_episodes may copy
    # Fig. 3's 0 % point and empty expert groups from the base evaluation instead of re-playing them).
    none_live = adapt.evaluate_frozen(pipe, worlds, cfg.trials, adapt.restrict_memory(mem, masks[0]), cfg.seed, desc="base")
    assert none_live == separate[0]
    # Not vacuous: the full memory's experts ran, and the variants did not all play the same episode.
    assert sum(t["expert_steps"] for t in batched[2]["tasks"].values()) > 0
    assert sum(t["expert_steps"] for t in batched[0]["tasks"].values()) == 0
    assert batched[0]["experts"] == {} and batched[2]["experts"] != batched[1]["experts"]
    # The judge's verdicts of the batched episode are labelled by variant, with worlds within the copy.
    staged = {e.stage for e in pipe.attribution.entries}
    assert set(names) <= staged and all(0 <= e.world < worlds.n for e in pipe.attribution.entries)
    with pytest.raises(ValueError, match="masks must be bool"):
        pipe.episode(adapt.stream_key(0, adapt.EVAL_STREAM), worlds, mem, masks=np.ones((2, 3), bool))


def test_no_merge_arm_shares_the_main_rounds_before_the_first_merge(pipeline_and_worlds, tmp_path):
    """Fig. 6's arm without consolidation (run.run_no_merge) equals that arm adapted from scratch, both when it
    is the main adaptation outright (no merge) and when it continues from the main arm's checkpoint."""
    import dataclasses
    cfg, pipe, worlds = pipeline_and_worlds
    quiet = lambda *a, **k: None  # noqa: E731
    main = run.run_adaptation(pipe, cfg, worlds, tmp_path / "a" / "adapt", consolidate=True, monolithic=False,
                              label="adapt", log=quiet, pin_merge_free=True)
    scratch = run.run_adaptation(pipe, cfg, worlds, tmp_path / "b" / "adapt_no_merge", consolidate=False,
                                 monolithic=False, label="no merge", log=quiet)
    f = adapt.merge_free_rounds(main.history)
    # The main arm keeps the checkpoint its no-merge arm would start from.
    assert f == 0 or (tmp_path / "a" / "adapt" / f"round_{f:03d}").exists()
    # Whatever merged in the main arm, pretend a merge in its last round: the no-merge arm then loads the main
    # arm's checkpoint before it and plays that round itself (the "continue" path) ...
    logs = []
    fake = dataclasses.replace(main, history=[*main.history[:-1], {**main.history[-1], "merges": [{"kept": 0}]}])
    cont = run.run_no_merge(pipe, cfg, worlds, fake, tmp_path / "a", monolithic=False, log=logs.append) if f else None
    same = lambda x, y: all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(x), jax.tree.leaves(y)))  # noqa: E731
    for st in [s for s in (cont,) if s is not None]:
        assert any("continuing from" in m for m in logs)
        assert st.count_curve == scratch.count_curve and st.env_steps == scratch.env_steps
        assert same(st.memory, scratch.memory)
    # ... and with no merge at all it is the main adaptation, with the curve a run without merging records.
    if f == len(main.history):
        outright = run.run_no_merge(pipe, cfg, worlds, main, tmp_path / "c", monolithic=False, log=logs.append)
        assert outright.count_curve == scratch.count_curve and same(outright.memory, scratch.memory)
        assert not (tmp_path / "c" / "adapt_no_merge").exists()  # nothing was re-played
    assert cont is not None  # the continue path ran: nothing merges in this tiny run's first round


def test_no_merge_arm_is_evaluated_on_its_own_memory(pipeline_and_worlds, tmp_path):
    """The ``no_merge`` ablation evaluates Fig. 6's arm without merging (``moec_no_merge``) on MoEC's worlds
    with that arm's memory, and the report pairs it with MoEC (App. B.4's "no noticeable impact"); where the
    main adaptation merged nothing, the two arms are one memory and its evaluation is MoEC's, copied."""
    import dataclasses
    from experiments import report
    cfg, pipe, worlds = pipeline_and_worlds
    cfg = dataclasses.replace(cfg, ablations=("no_merge",), baselines=(), protocols=("held_out",))
    assert [n for n, _ in run.variants(cfg, None)] == ["base", "moec", "moec_no_merge"]
    mem = _memory_from_failures(pipe, worlds)
    valid = np.asarray(mem.valid)
    half = valid & (np.arange(valid.size) < int(valid.sum()) // 2)
    merged = adapt.AdaptState(memory=mem, mono=None, round=1, history=[{"merges": [{"kept": 0}]}])
    # A merge happened: the arm without merging plays its own memory (here half of MoEC's experts).
    arm = adapt.AdaptState(memory=adapt.restrict_memory(mem, half), mono=None, round=1, history=[{"merges": []}])
    ev = run.run_evaluations(pipe, cfg, worlds, merged, tmp_path / "a", log=lambda *a: None, no_merge=arm)
    own = adapt.evaluate_frozen(pipe, worlds, cfg.trials, adapt.restrict_memory(mem, half), cfg.seed)
    assert "same_episode_as" not in ev["moec_no_merge"]
    assert ev["moec_no_merge"]["experts_live"] == int(half.sum()) < ev["moec"]["experts_live"]
    assert ev["moec_no_merge"]["world_success"] == own["world_success"]
    assert ev["moec_no_merge"]["tasks"] == own["tasks"]
    pr = report.summary(ev, {"rounds": merged.history})["paired"]["moec_vs_moec_no_merge"]
    a, b = ev["moec"]["world_success"], ev["moec_no_merge"]["world_success"]
    assert (pr["wins"], pr["losses"]) == (sum(x and not y for x, y in zip(a, b)), sum(y and not x for x, y in zip(a, b)))
    lines = report.merge_effect({"evaluations": ev}, cfg)
    assert any(f"+{pr['wins']} / -{pr['losses']} for MoEC" in s for s in lines)
    # Nothing merged: the arm is the main adaptation, so MoEC's evaluation is copied, not re-played.
    still = dataclasses.replace(merged, history=[{"merges": []}])
    ev2 = run.run_evaluations(pipe, cfg, worlds, still, tmp_path / "b", log=lambda *a: None, no_merge=still)
    assert ev2["moec_no_merge"]["same_episode_as"] == "moec" and ev2["moec_no_merge"]["wall_s"] == 0.0
    assert ev2["moec_no_merge"]["world_success"] == ev2["moec"]["world_success"]
    assert any("nothing merged" in s for s in report.merge_effect({"evaluations": ev2}, cfg))
    with pytest.raises(ValueError, match="without merging"):
        run.run_evaluations(pipe, cfg, worlds, merged, tmp_path / "c", log=lambda *a: None)


def test_shared_ablation_episodes_defer_own_episode_variants_to_an_addition(pipeline_and_worlds, tmp_path):
    """Issue #46: with ``ablation_episodes=shared`` (the paper preset's headline) an ablation variant plays only if
    it repeats a main variant's live slots (Fig. 3's 0 % is the base's episode, 100 % MoEC's); the others are left
    out and listed as deferred, and the addition (``ablation_episodes=all``, same folder) plays exactly those,
    loading the main evaluations instead of re-playing them."""
    import dataclasses
    cfg, pipe, worlds = pipeline_and_worlds
    cfg = dataclasses.replace(cfg, ablations=("memory_size",), baselines=(), protocols=("held_out",),
                              ablation_episodes="shared")
    mem = _memory_from_failures(pipe, worlds)
    st = adapt.AdaptState(memory=mem, mono=None, round=1, history=[{"merges": []}])
    quiet = lambda *a: None  # noqa: E731
    ev = run.run_evaluations(pipe, cfg, worlds, st, tmp_path, log=quiet)
    names = [n for n, _ in run.variants(cfg, st)]
    assert set(ev) == {"base", "moec", "moec_mem_0", "moec_mem_100"}
    assert ev["moec_mem_0"]["same_episode_as"] == "base" and ev["moec_mem_100"]["same_episode_as"] == "moec"
    deferred = [n for n in names if n not in ev]
    assert deferred and not any(adapt.is_main(n) for n in deferred)  # the masks of 20-80 % differ from 0 and 100
    assert not any((tmp_path / "evals" / f"{n}.json").exists() for n in deferred)
    walls = {n: ev[n]["wall_s"] for n in ev}
    more = run.run_evaluations(pipe, dataclasses.replace(cfg, ablation_episodes="all"), worlds, st, tmp_path, log=quiet)
    assert set(more) == set(names)
    assert {n: more[n]["wall_s"] for n in ev} == walls  # loaded from evals/, not re-played
    assert all("same_episode_as" in more[n] or more[n]["wall_s"] > 0 for n in deferred)
    # the no-merge arm after a merge, under shared: deferred (no arm given), not an error
    merged = dataclasses.replace(st, history=[{"merges": [{"kept": 0}]}])
    nm = dataclasses.replace(cfg, ablations=("no_merge",))
    ev3 = run.run_evaluations(pipe, nm, worlds, merged, tmp_path / "nm", log=quiet)
    assert set(ev3) == {"base", "moec"}
