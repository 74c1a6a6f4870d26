"""Judge (Sec. 3.3, Eq. 8 / 20; App. A.3): rule labels, the host callback in a jitted scan, the LLM
backend against a local chat-completions server, the planning-error injector and replanning,
and the attribution log (Fig. 4 / Table 6).  No external network."""
from __future__ import annotations

import http.server
import json
import logging
import socket
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import content, tasks
from moec_jax.control import attribution, failure, judge
from moec_jax.scripted import plan_errors, planner
from moec_jax.control.judge import CODE, PSI_CONTROL, PSI_NONE, PSI_PLANNING, HostContext
from moec_jax.infra.llm_client import ChatClient, LLMConfig, ResponseCache
from moec_jax.scripted.planner import Subgoal
from tests.conftest import TINY, give, set_block
from tests.moec_jax.test_failure import hand_state

RULE = judge.RuleJudge()


def _j(sub, inv=None, **kw):
    return RULE.judge(HostContext.make(sub, inv, **kw))


# --------------------------------------------------------------------------- rule judge
def test_missing_pickaxe_for_iron_ore_is_a_planning_error():
    j = _j(Subgoal("mine", "iron_ore", 3), {"wooden_pickaxe": 1, "stick": 2})
    assert (j.psi, j.code) == (PSI_PLANNING, "tool_tier") and j.missing == {"stone_pickaxe": 1}
    j = _j(Subgoal("mine", "cobblestone", 3))
    assert (j.psi, j.code) == (PSI_PLANNING, "tool_tier") and j.missing == {"wooden_pickaxe": 1}
    j = _j(Subgoal("mine", "iron_ore", 3), {"stone_pickaxe": 1})
    assert (j.psi, j.code) == (PSI_CONTROL, "control")


def test_missing_sticks_for_a_craft_is_a_planning_error():
    j = _j(Subgoal("craft", "wooden_pickaxe", 1), {"oak_planks": 3}, stations=(True, False))
    assert (j.psi, j.code) == (PSI_PLANNING, "missing_ingredient") and j.missing == {"stick": 2}
    j = _j(Subgoal("craft", "stick", 4), {"oak_log": 2})
    assert (j.psi, j.code) == (PSI_PLANNING, "missing_ingredient") and j.missing == {"planks": 2}
    # Everything there: a failure to craft is the executor's (control).
    j = _j(Subgoal("craft", "wooden_pickaxe", 1), {"oak_planks": 3, "stick": 2}, stations=(True, False))
    assert (j.psi, j.code) == (PSI_CONTROL, "control")


def test_stations_and_fuel():
    pick = Subgoal("craft", "wooden_pickaxe", 1)
    # No table in reach, none held, and 3 planks are too few to craft one.
    assert _j(pick, {"oak_planks": 3, "stick": 2}).code == "no_station"
    assert _j(pick, {"oak_planks": 3, "stick": 2, "crafting_table": 1}).psi == PSI_CONTROL
    assert _j(pick, {"oak_planks": 7, "stick": 2}).psi == PSI_CONTROL  # the executor can craft a table
    ingot = Subgoal("smelt", "iron_ingot", 1)
    assert _j(ingot, {"iron_ore": 1, "coal": 1}).code == "no_station"
    assert _j(ingot, {"iron_ore": 1, "coal": 1, "furnace": 1}).psi == PSI_CONTROL
    assert _j(ingot, {"iron_ore": 1}, stations=(False, True)).code == "no_fuel"
    assert _j(ingot, {"iron_ore": 1}, stations=(False, True), fuel_credit=2.0).psi == PSI_CONTROL
    assert _j(Subgoal("equip", "shield", 1)).code == "missing_ingredient"
    assert _j(Subgoal("equip", "shield", 1), {"shield": 1}).psi == PSI_CONTROL
    assert _j(Subgoal("place", "crafting_table", 1)).code == "missing_ingredient"


def test_wrong_order_unobtainable_and_bad_subgoals():
    plan = planner.plan_target("stick")  # mine logs > craft planks > craft stick
    swapped = [plan[0], plan[2], plan[1]]
    rows, n = planner.plan_array(swapped)
    j = _j(swapped[1], {"oak_log": 1}, plan=rows, plan_len=n, ptr=1)
    assert (j.psi, j.code) == (PSI_PLANNING, "wrong_order")
    assert _j(Subgoal("mine", "bone", 1)).code == "unobtainable"
    assert _j(Subgoal("mine", "stick", 1)).code == "bad_subgoal"
    assert _j(Subgoal("craft", "cobblestone", 1)).code == "bad_subgoal"
    assert _j(planner.NOOP_ROW).code == "bad_subgoal"


def test_rule_judge_on_a_real_state():
    """Stuck next to the target with the right tool -> control; the same without the pickaxe -> planning."""
    s = hand_state()
    x, y, z = (int(v) for v in s.pos)
    s = set_block(s, (x + 1, y, z), "stone")  # right in front of the agent
    row = jnp.asarray(tasks.subgoal_row("mine", "cobblestone", 1))
    fp = failure.FailureConfig().params()
    tr = failure.init_tracker(row, jnp.int32(0), jnp.int32(0), fp)
    with_tool = jax.tree.map(lambda a: a[None], failure.make_context(give(s, wooden_pickaxe=1), tr, row,
                                                                      failure.REASON_NO_PROGRESS, TINY))
    without = jax.tree.map(lambda a: a[None], failure.make_context(s, tr, row, failure.REASON_NO_PROGRESS, TINY))
    (hc,) = judge.host_contexts(with_tool, [True])
    assert RULE.judge(hc).psi == PSI_CONTROL
    (hc,) = judge.host_contexts(without, [True])
    assert (RULE.judge(hc).psi, RULE.judge(hc).code) == (PSI_PLANNING, "tool_tier")


# --------------------------------------------------------------------------- host callback in a jitted scan
N_WORLDS, T_STEPS = 4, 10
ROWS = np.stack([Subgoal("mine", "iron_ore", 1).row(), Subgoal("craft", "stick", 4).row(),
                 Subgoal("mine", "logs", 1).row(), Subgoal("mine", "cobblestone", 2).row()])
GOAL_TAGS = np.array([content.TAG["iron_ingot"], content.TAG["stick"], content.TAG["logs"], content.TAG["stone_pickaxe"]])


def _scan_fn(cb):
    def run(pattern, ctx, plan, plan_len, goal):
        def body(c, f):
            out = cb(f, ctx, plan=plan, plan_len=plan_len, goal=goal, memory_size=c)
            return c + 1, (out.psi, out.code, out.plan, out.plan_len, out.replanned)
        return jax.lax.scan(body, jnp.int32(0), pattern)[1]
    return jax.jit(run)


@pytest.fixture(scope="module")
def scan_setup():
    log = attribution.AttributionLog()
    cb = judge.JudgeCallback(judge.RuleJudge(), sp=TINY, log=log, replan=judge.default_replanner)
    return cb, _scan_fn(cb), log


def _inputs():
    inv = np.zeros((N_WORLDS, content.NUM_ITEMS), np.int32)
    inv[3, content.ITEM["wooden_pickaxe"]] = 1  # world 3 holds the right tool -> control
    ctx = failure.empty_context(N_WORLDS).replace(row=jnp.asarray(ROWS), inventory=jnp.asarray(inv),
                                                  reason=jnp.full((N_WORLDS,), failure.REASON_TIMEOUT))
    plans = np.stack([planner.plan_array([Subgoal(*("mine", "logs", 1))])[0]] * N_WORLDS)
    goal = (jnp.asarray(GOAL_TAGS), jnp.ones((N_WORLDS,), jnp.int32), jnp.zeros((N_WORLDS,), bool))
    return ctx, jnp.asarray(plans), jnp.ones((N_WORLDS,), jnp.int32), goal


def test_callback_runs_only_on_failure_steps(scan_setup):
    cb, run, log = scan_setup
    pattern = np.zeros((T_STEPS, N_WORLDS), bool)
    pattern[1, 0] = pattern[4, 1] = pattern[4, 3] = pattern[8, 2] = True
    calls0, judged0 = cb.calls, cb.judged
    psi, code, plan, plan_len, replanned = (np.asarray(a) for a in run(jnp.asarray(pattern), *_inputs()))
    assert cb.calls - calls0 == int(pattern.any(1).sum()) == 3
    assert cb.judged - judged0 == int(pattern.sum()) == 4
    assert (psi[~pattern] == PSI_NONE).all() and (code[~pattern] == 0).all()
    assert psi[1, 0] == PSI_PLANNING and code[1, 0] == CODE["tool_tier"]
    assert psi[4, 1] == PSI_PLANNING and code[4, 1] == CODE["missing_ingredient"]
    assert psi[4, 3] == PSI_CONTROL and code[4, 3] == CODE["control"]
    assert psi[8, 2] == PSI_CONTROL
    # psi = 0 worlds were replanned from their inventory; the others keep their plan.
    assert replanned[1, 0] and replanned[4, 1] and not replanned[4, 3] and not replanned[8, 2]
    new = [Subgoal(tasks.VERBS[v], content.TAG_NAMES[t], int(c)) for v, t, c in plan[1, 0, : plan_len[1, 0]]]
    assert new == planner.plan_target("iron_ingot")
    assert planner.replay(new, np.zeros(content.NUM_ITEMS, np.int32))[2] is None
    assert plan_len[2, 2] == 1 and (plan[0, 0] == planner.plan_array([Subgoal("mine", "logs", 1)])[0]).all()
    # Records and the attribution log saw the same verdicts, with the memory size operand.
    recs = cb.records[-4:]
    assert [(r.world, r.memory_size) for r in recs] == [(0, 1), (1, 4), (3, 4), (2, 8)]
    assert recs[0].new_plan and "stone_pickaxe" in " ".join(recs[0].new_plan)
    assert len(log) >= 4 and log.entries[-1].psi == PSI_CONTROL


def test_no_failure_means_no_host_call(scan_setup):
    cb, run, _ = scan_setup
    calls0 = cb.calls
    psi = np.asarray(run(jnp.zeros((T_STEPS, N_WORLDS), bool), *_inputs())[0])
    assert cb.calls == calls0 and (psi == PSI_NONE).all()


def test_a_broken_judge_does_not_abort_the_scan(caplog):
    class Broken:
        name = "broken"

        def judge(self, hc):
            raise RuntimeError("boom")

    cb = judge.JudgeCallback(Broken(), sp=TINY)
    ctx = failure.empty_context(2).replace(row=jnp.asarray(ROWS[:2]))

    @jax.jit
    def run(pattern):
        return jax.lax.scan(lambda c, f: (c, cb(f, ctx).psi), 0, pattern)[1]

    with caplog.at_level(logging.ERROR, logger="moec_jax.control.judge"):
        psi = np.asarray(run(jnp.array([[True, False], [False, False]])))
    assert psi.tolist() == [[PSI_PLANNING, PSI_NONE], [PSI_NONE, PSI_NONE]]  # the rule judge's label
    assert "boom" in caplog.text and cb.calls == 1


# --------------------------------------------------------------------------- LLM backend, local server
class _Handler(http.server.BaseHTTPRequestHandler):
    def log_message(self, *a):
        pass

    def do_POST(self):
        srv = self.server
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        srv.requests.append({"body": body, "auth": self.headers.get("Authorization")})
        mode = srv.modes.pop(0) if srv.modes else srv.mode
        if mode == "sleep":
            time.sleep(1.0)
        if mode == "500":
            self.send_response(500)
            self.end_headers()
            return
        content_text = {"good": json.dumps({"psi": srv.psi, "summary": "stuck on terrain", "code": "control"}),
                        "fenced": "```json\n" + json.dumps({"psi": 0, "summary": "no pickaxe", "code": "tool_tier"}) + "\n```",
                        "malformed": "I think this is a control failure.",
                        "bad_psi": json.dumps({"psi": 2, "summary": "?"}),
                        "plan": json.dumps({"plan": srv.plan}),
                        "sleep": json.dumps({"psi": 1, "summary": "late"})}.get(mode)
        reply = {"choices": [{"message": {"role": "assistant", "content": content_text}}]} if content_text else {"oops": 1}
        data = json.dumps(reply).encode()
        try:
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)
        except (BrokenPipeError, ConnectionResetError):
            pass


@pytest.fixture(scope="module")
def server():
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    srv.daemon_threads = True
    srv.requests, srv.modes, srv.mode, srv.psi, srv.plan = [], [], "good", 1, []
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield srv
    srv.shutdown()
    srv.server_close()


def _reset(srv, mode="good", modes=(), psi=1):
    srv.requests.clear()
    srv.mode, srv.modes, srv.psi = mode, list(modes), psi


def _url(srv):
    return f"http://127.0.0.1:{srv.server_address[1]}/v1"


def _client(url, **kw):
    kw = {"timeout_s": 2.0, "retries": 0, "backoff_s": 0.0, **kw}  # generous: the CPU is shared
    return ChatClient(LLMConfig(base_url=url, model="test-model", **kw), sleep=lambda s: None)


# A failure the rule judge calls planning / tool_tier, so a fallback is visible in the label.
HC = HostContext.make(Subgoal("mine", "iron_ore", 1), {"wooden_pickaxe": 1}, state_text="biome: plains")


def test_llm_good_reply_and_cache(server):
    _reset(server, "good", psi=1)
    j = judge.LLMJudge(_client(_url(server), api_key="sk-test"))
    v = j.judge(HC)
    assert (v.psi, v.code, v.source) == (PSI_CONTROL, "control", "llm") and v.summary == "stuck on terrain"
    (req,) = server.requests
    assert req["body"]["temperature"] == 0 and req["body"]["model"] == "test-model"
    assert req["auth"] == "Bearer sk-test"
    msgs = req["body"]["messages"]
    assert "PLANNING error" in msgs[0]["content"] and "mine iron_ore x1" in msgs[1]["content"]
    assert "biome: plains" in msgs[1]["content"]
    v2 = j.judge(HC)  # same prompt: served from the cache, no second request
    assert len(server.requests) == 1 and (v2.psi, v2.source) == (PSI_CONTROL, "llm-cache")
    _reset(server, "fenced")
    v3 = j.judge(HostContext.make(Subgoal("mine", "iron_ore", 2), {}))
    assert (v3.psi, v3.code) == (PSI_PLANNING, "tool_tier")


@pytest.mark.parametrize("mode", ["malformed", "bad_psi", "protocol", "sleep", "500"])
def test_llm_bad_replies_fall_back_to_the_rule_judge(server, mode, caplog):
    _reset(server, mode)
    j = judge.LLMJudge(_client(_url(server), timeout_s=0.2 if mode == "sleep" else 2.0))
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="moec_jax.control.judge"):
        v = j.judge(HC)
    if mode == "sleep":
        assert time.monotonic() - t0 < 0.9  # the client gives up after 0.2 s, not after the server's 1 s
    assert (v.psi, v.code, v.source) == (PSI_PLANNING, "tool_tier", "fallback")
    assert "falling back to the rule judge" in caplog.text and j.fallbacks == 1
    assert len(j.cache) == 0  # failures are not cached


def test_llm_refused_connection_falls_back(caplog):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    j = judge.LLMJudge(_client(f"http://127.0.0.1:{port}/v1", retries=2, breaker_failures=2))
    with caplog.at_level(logging.WARNING, logger="moec_jax.control.judge"):
        v = j.judge(HC)
        assert (v.psi, v.source) == (PSI_PLANNING, "fallback")
        assert j.client.requests == 3  # first try + 2 retries
        j.judge(HostContext.make(Subgoal("mine", "diamond", 1), {}))
        # Two failed completions open the breaker: the third fails fast without a request.
        j.judge(HostContext.make(Subgoal("mine", "gold_ore", 1), {}))
    assert j.client.requests == 6 and j.fallbacks == 3
    assert "circuit breaker open" in caplog.text


def test_llm_retries_a_server_error(server):
    _reset(server, "good", modes=["500"], psi=0)
    j = judge.LLMJudge(_client(_url(server), retries=1))
    v = j.judge(HC)
    assert len(server.requests) == 2 and (v.psi, v.code, v.source) == (PSI_PLANNING, "planning", "llm")


def test_llm_cache_file_is_shared_across_judges(server, tmp_path):
    path = tmp_path / "cache" / "judge.json"
    _reset(server, "good", psi=1)
    judge.LLMJudge(_client(_url(server), cache_path=str(path))).judge(HC)
    assert path.exists() and len(json.loads(path.read_text())) == 1
    assert not list(path.parent.glob(".llm_cache.*"))  # no temporary file left behind
    v = judge.LLMJudge(_client(_url(server), cache_path=str(path))).judge(HC)
    assert len(server.requests) == 1 and v.source == "llm-cache"
    path.write_text("{not json")
    assert len(ResponseCache(path)) == 0  # a corrupt cache is ignored, not fatal


def test_llm_judge_in_the_scan_gets_the_state_description(server):
    _reset(server, "good", psi=1)
    cb = judge.JudgeCallback(judge.LLMJudge(_client(_url(server))), sp=TINY)
    s = hand_state()
    states = jax.tree.map(lambda a: jnp.stack([a, a]), s)
    ctx = failure.empty_context(2).replace(row=jnp.asarray(ROWS[:2]))

    @jax.jit
    def run(pattern, states):
        return jax.lax.scan(lambda c, f: (c, cb(f, ctx, states=states).psi), 0, pattern)[1]

    psi = np.asarray(run(jnp.array([[False, False], [False, True]]), states))
    assert psi.tolist() == [[PSI_NONE, PSI_NONE], [PSI_NONE, PSI_CONTROL]]
    (req,) = server.requests
    assert "nearby blocks:" in req["body"]["messages"][1]["content"]


def test_llm_config_and_backends():
    cfg = LLMConfig.from_env({"MOEC_LLM_BASE_URL": "http://h:1/v1", "MOEC_LLM_MODEL": "m", "MOEC_LLM_API_KEY": "secret",
                              "MOEC_LLM_TIMEOUT": "3"})
    assert (cfg.base_url, cfg.model, cfg.api_key, cfg.timeout_s) == ("http://h:1/v1", "m", "secret", 3.0)
    assert "secret" not in repr(cfg)
    with pytest.raises(ValueError, match="MOEC_LLM_BASE_URL"):
        LLMConfig.from_env({})
    with pytest.raises(ValueError, match="timeout_s"):
        LLMConfig(base_url="http://h", model="m", timeout_s=0)
    with pytest.raises(KeyError, match="judge backend"):
        judge.make_judge("gpt")
    assert isinstance(judge.make_judge("rule"), judge.RuleJudge)
    assert isinstance(judge.make_judge("llm", base_url="http://h:1/v1", model="m"), judge.LLMJudge)


# --------------------------------------------------------------------------- planner side
def test_llm_planner_valid_plan_and_fallback(server, caplog):
    _reset(server, "plan")
    server.plan = [{"verb": "mine", "target": "logs", "count": 1}, {"verb": "craft", "target": "planks", "count": 4}]
    p = plan_errors.LLMPlanner(_client(_url(server)))
    plan, src = p.plan("oak_planks")
    assert src == "llm" and [str(g) for g in plan] == ["mine logs x1", "craft planks x4"]
    server.plan = [{"verb": "dig", "target": "logs", "count": 1}]  # unknown verb -> graph planner
    with caplog.at_level(logging.WARNING, logger="moec_jax.scripted.plan_errors"):
        plan, src = p.plan("stick")
    assert src == "graph" and plan == planner.plan_target("stick") and "falling back" in caplog.text


@pytest.mark.parametrize("kind", plan_errors.ERROR_KINDS)
def test_injected_errors_are_caught_by_replay_and_replanning_recovers(kind):
    """Inject each kind into several plans; replay reports a shortfall; the rule judge calls the
    failure a planning error; replanning from the inventory at that point replays cleanly."""
    cfg = plan_errors.PlanErrorConfig(**{f"{kind}_rate": 1.0}, seed=3)
    inj = plan_errors.PlanErrorInjector(cfg)
    for name in ("wooden_pickaxe", "stone_pickaxe", "furnace", "iron_ingot", "iron_helmet"):
        goal = plan_errors.as_goal(name)
        t = tasks.TASK.get(name)
        inv0 = tasks.inventory_vector(t.init_inventory) if t else np.zeros(content.NUM_ITEMS, np.int32)
        clean = planner.plan_target(goal.target, goal.count, inv0, equip=goal.equip)
        bad = inj(clean, inv0)
        (err,) = inj.history[-1][1]
        assert err.kind == kind and bad != clean
        assert planner.replay(bad, inv0)[2] is not None, (name, err)
        # Where the world fails (the macro executor crafts a missing table itself).
        inv, credit, short = plan_errors.executor_replay(bad, inv0)
        assert short is not None, (name, err)
        i, missing = short
        # The failing subgoal from the inventory reached so far is a planning error for the judge.
        row = bad[i].row()
        v = RULE.judge(HostContext(row=row, inventory=inv.astype(np.int32), equipped=np.zeros(3, np.int32),
                                   fuel_credit=credit, stations=np.zeros(2, bool)))
        assert v.psi == PSI_PLANNING, (name, err, v)
        # psi = 0 -> replan from the current inventory; the new plan replays and reaches the goal.
        new = plan_errors.replan(inv, goal)
        inv2, _, short2 = planner.replay(new, inv)
        assert short2 is None, (name, err, new)
        assert planner.np_tag_counts(inv2)[content.tag_id(goal.target)] >= goal.count


def test_injector_rates_and_determinism():
    plan = planner.plan_target("stone_pickaxe")
    none = plan_errors.PlanErrorInjector(plan_errors.PlanErrorConfig(seed=1))
    assert none(plan) == plan and none.history[-1][1] == []
    a = plan_errors.PlanErrorInjector(plan_errors.PlanErrorConfig(0.2, 0.2, 0.2, seed=7))
    b = plan_errors.PlanErrorInjector(plan_errors.PlanErrorConfig(0.2, 0.2, 0.2, seed=7))
    assert [a(plan) for _ in range(10)] == [b(plan) for _ in range(10)]
    hits = sum(bool(e) for _, e in a.history)
    assert 0 < hits < 10
    for bad in (-0.1, 1.5, True):
        with pytest.raises(ValueError, match="drop_rate"):
            plan_errors.PlanErrorConfig(drop_rate=bad)


def test_replan_counts_equipped_items():
    eq = np.array([0, 0, content.ITEM["shield"]], np.int32)
    assert plan_errors.replan(np.zeros(content.NUM_ITEMS, np.int32), plan_errors.Goal("shield", 1, True), eq) == []
    assert plan_errors.replan({"stick": 4}, "stick") == []


# --------------------------------------------------------------------------- attribution (Fig. 4 / Table 6)
def test_attribution_shares_by_memory_stage(tmp_path):
    log = attribution.AttributionLog()
    for mem, psi in [(1, 1), (2, 1), (2, 0), (5, 1), (5, 0), (6, 0), (9, 0), (10, 0), (10, 0), (10, 1)]:
        log.add(psi, "control" if psi else "missing_ingredient", memory_size=mem)
    staged = log.stage_by_memory()
    sh = staged.shares()
    assert list(sh) == ["Early", "Mid", "Late"]
    assert sh["Early"]["n"] == 3 and sh["Early"]["control"] == pytest.approx(2 / 3)
    assert sh["Mid"]["planning"] == pytest.approx(2 / 3) and sh["Late"]["planning"] == pytest.approx(0.75)
    md = staged.to_markdown()
    assert md.splitlines()[0] == "| | Early | Mid | Late |" and "| Planner | 33% | 67% | 75% |" in md
    assert sum(v["n"] for v in staged.sample(2, seed=0).shares().values()) == 6
    log.add_batch(np.array([-1, 0, 1]), np.array([0, CODE["tool_tier"], CODE["control"]]), stage="x")
    assert log.shares()["x"]["codes"] == {"tool_tier": 1, "control": 1}
    log.save(tmp_path / "attr.jsonl")
    assert attribution.AttributionLog.load(tmp_path / "attr.jsonl").shares() == log.shares()
    with pytest.raises(ValueError, match="psi"):
        log.add(2, "control")


def test_tracker_context_and_callback_wired_in_one_scan():
    """The controller's wiring: tracker -> failed -> C_fail -> callback (-> replan), on frozen states.

    World 0 must mine cobblestone without a pickaxe (planning, replanned), world 1 holds the
    pickaxe but makes no progress (control), world 2's subgoal is already done (never fails).
    """
    s = hand_state()
    states = jax.tree.map(lambda *a: jnp.stack(a), s, give(s, wooden_pickaxe=1), give(s, oak_log=2))
    rows = jnp.asarray(np.stack([Subgoal("mine", "cobblestone", 1).row()] * 2 + [Subgoal("mine", "logs", 1).row()]))
    plan = jnp.asarray(np.stack([planner.plan_array([Subgoal("mine", "cobblestone", 1)])[0]] * 3))
    plan_len = jnp.ones((3,), jnp.int32)
    goal = (jnp.full((3,), content.TAG["cobblestone"]), jnp.ones((3,), jnp.int32), jnp.zeros((3,), bool))
    fp = failure.FailureConfig.uniform(budget=100, window=3).params()
    cb = judge.JudgeCallback(judge.RuleJudge(), sp=TINY, replan=judge.default_replanner)

    @jax.jit
    def run(states):
        measure0 = jax.vmap(tasks.subgoal_measure)(states, rows)
        tr0 = failure.init_tracker(rows, measure0, states.step, fp)

        def body(tr, _):
            tr_new, failed, reason, _ = jax.vmap(lambda t, st, r: failure.observe(t, st, r, fp))(tr, states, rows)
            ctx = jax.vmap(lambda st, t, r, rs: failure.make_context(st, t, r, rs, TINY))(states, tr, rows, reason)
            out = cb(failed, ctx, plan=plan, plan_len=plan_len, goal=goal)
            return tr_new, (failed, out.psi, out.replanned, out.plan_len)

        return jax.lax.scan(body, tr0, None, length=7)[1]

    failed, psi, replanned, new_len = (np.asarray(a) for a in run(states))
    assert failed[:, 0].tolist() == [False, False, True, False, False, True, False]
    assert (failed[:, 1] == failed[:, 0]).all() and not failed[:, 2].any()
    assert cb.calls == 2 and cb.judged == 4
    assert psi[2].tolist() == [PSI_PLANNING, PSI_CONTROL, PSI_NONE]
    assert replanned[2].tolist() == [True, False, False]
    assert new_len[2, 0] == len(planner.plan_target("cobblestone")) and new_len[2, 1] == 1


def test_llm_hard_deadline_bounds_anything_that_blocks(caplog, monkeypatch):
    client = _client("http://127.0.0.1:9/v1", timeout_s=0.05)
    monkeypatch.setattr(client, "_post", lambda data, headers: time.sleep(3.0))  # e.g. a stuck DNS lookup
    j = judge.LLMJudge(client)
    t0 = time.monotonic()
    with caplog.at_level(logging.WARNING, logger="moec_jax.control.judge"):
        v = j.judge(HC)
    assert time.monotonic() - t0 < 2.0 and v.source == "fallback" and "hard deadline" in caplog.text


# --------------------------------------------------------------------------- verdict sources (issue: no silent fallbacks)
def test_fallbacks_are_recorded_with_their_reason_and_reported():
    from experiments.report import judge_note
    dead = judge.LLMJudge(_client("http://127.0.0.1:9/v1", timeout_s=0.2))  # nothing listens on port 9
    log = attribution.AttributionLog()
    cb = judge.JudgeCallback(dead, log=log)
    v = cb._judge_one(HC)
    assert v.source == "fallback" and v.reason.startswith("LLMError") and (v.psi, v.code) == (PSI_PLANNING, "tool_tier")
    log.add(v.psi, v.code, source=v.source, reason=v.reason)
    log.add(PSI_CONTROL, "control", source="llm")
    s = log.sources()
    assert s["counts"] == {"fallback": 1, "llm": 1} and s["fallback_reasons"] == {"LLMError": 1}
    note = judge_note("moec_llm_judge", {"judge": {"backend": "llm", **s}})
    assert "1 of 2 verdicts fell back" in note and "LLMError" in note and "not an LLM-judge result" in note
    all_fb = judge_note("x", {"judge": {"backend": "llm", "counts": {"fallback": 3}, "fallback_reasons": {"LLMError": 3}}})
    assert "All verdicts fell back" in all_fb


def test_llm_judge_never_raises_on_poisoned_cache_or_deep_json(server, tmp_path, monkeypatch):
    _reset(server, "good", psi=1)
    j = judge.LLMJudge(_client(_url(server)))
    key = judge.llm.prompt_hash(j.client.config.model, judge.judge_messages(HC))
    j.cache.put(key, {"psi": "both", "code": 7})  # a poisoned entry
    v = j.judge(HC)
    assert v.source == "llm" and key in j.cache and j.cache.get(key)["psi"] == 1  # evicted and refetched
    monkeypatch.setattr(j.client, "complete", lambda msgs: "[" * 100000 + "]" * 100000)
    j.cache.delete(key)
    v = j.judge(HC)
    assert v.source == "fallback" and v.reason  # a reply nested too deep to parse is a logged fallback


def test_default_llm_settings_cost_seconds_not_minutes():
    c = LLMConfig(base_url="http://h:1/v1", model="m")
    per_verdict = c.timeout_s * (c.retries + 1) + c.backoff_s * c.retries
    assert per_verdict * c.breaker_failures <= 30.0, (per_verdict, c.breaker_failures)


def test_a_callback_that_may_swap_in_the_llm_judge_sends_states_from_the_start():
    rule_only = judge.JudgeCallback(judge.RuleJudge(), sp=TINY)
    may_swap = judge.JudgeCallback(judge.RuleJudge(), sp=TINY, send_states=True)
    states = object()
    assert not rule_only.wants_states(states) and may_swap.wants_states(states) and not may_swap.wants_states(None)
    with rule_only.using(judge.LLMJudge(_client("http://127.0.0.1:9/v1"))):
        assert rule_only.wants_states(states)  # what a fresh trace would do; a compiled one would not
