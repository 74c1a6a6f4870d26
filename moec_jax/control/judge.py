"""The judge F_judge (paper Sec. 3.3, Eq. 8; App. A.3, Eq. 20) and its host callback.

    (psi, Sigma) <- F_judge(C_fail),  psi in {0, 1}

with the paper's convention: **psi = 0 is a planning error** (the system replans),
**psi = 1 a control failure** (targeted control adaptation: expert growth, Sec. 3.3 /
App. A.3).  Sigma is a diagnostic summary used for plan repair; here it is an
integer summary code per world (:data:`SUMMARY_CODES`) plus host-side text kept in
:attr:`JudgeCallback.records`.

Backends (:func:`make_judge`):

* ``"rule"`` (:class:`RuleJudge`, default): deterministic NumPy over the failure
  context.  A failure whose subgoal is infeasible from the state is a planning error:
  a missing ingredient, a pickaxe tier too low for the target block, a station that is
  neither in reach, held, nor craftable, missing smelting fuel, a subgoal that comes
  before the plan step producing what it needs (wrong order), or a subgoal that is not
  executable at all.  Otherwise (the subgoal was feasible and the controller did not
  achieve it) it is a control error.
* ``"llm"`` (:class:`LLMJudge`): an OpenAI-compatible chat endpoint
  (:mod:`moec_jax.infra.llm_client`) at temperature 0 with a fixed prompt enumerating
  planning vs control failure patterns (App. A.3), fed the host-side text description
  of the failure state (:func:`envs.describe.describe`), the subgoal and inventory;
  it expects ``{"psi": 0|1, "summary": "..."}``.  Replies are cached by prompt hash;
  any failure or malformed reply falls back (logged) to the rule judge.

:class:`JudgeCallback` calls a judge from inside a jitted ``lax.scan`` through
``jax.experimental.io_callback``, wrapped in ``lax.cond(failed.any(), ...)`` so that
steps on which no world failed make no host round trip (App. A.3: the judge is
invoked only upon explicit failure signals).  Optionally it also replans the worlds
judged psi = 0 from their current inventory (:func:`moec_jax.scripted.plan_errors.replan`) and
returns their new fixed-shape plans.

Wiring inside the controller's scan body (``N`` worlds, batch level, not under ``vmap``)::

    fp = failure.FailureConfig().params()
    cb = JudgeCallback(make_judge("rule"), sp, log=AttributionLog(), replan=default_replanner)
    ...
    tr_new, failed, reason, _ = jax.vmap(lambda t, s, r: failure.observe(t, s, r, fp, live_t))(
        tr, state, row)                                     # live_t: episode running
    ctx = jax.vmap(lambda s, t, r, rs, p: failure.make_context(s, t, r, rs, sp, p))(
        state, tr, row, reason, ptr)
    out = cb(failed, ctx, states=state, plan=plan, plan_len=plan_len,
             goal=(params.target_tag, params.target_count, params.require_equip),
             memory_size=memory.num_valid(mem))
    plan, plan_len = out.plan, out.plan_len
    ptr = jnp.where(out.replanned, 0, ptr)                  # psi = 0: follow the new plan
    grow = out.psi == PSI_CONTROL                           # psi = 1: growth gate (Eq. 9-10)

(``states`` is only transferred when the judge wants the text description, i.e. the
LLM judge; the rule judge gets the small :class:`FailureContext` alone.)
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.experimental import io_callback

from envs import content, crafting, describe as describe_lib, tasks as task_lib
from envs.types import StaticEnvParams
from moec_jax.scripted import planner
from moec_jax.scripted.plans import row_text
from moec_jax.control.failure import REASONS, FailureContext
from moec_jax.infra.llm_client import ChatClient, LLMConfig, LLMError, ResponseCache, extract_json, prompt_hash

log = logging.getLogger(__name__)

PSI_PLANNING, PSI_CONTROL, PSI_NONE = 0, 1, -1  # Eq. 8 / Eq. 20: 0 planning, 1 control; -1 not judged
SUMMARY_CODES = (
    "none",                # 0: not judged (the world did not fail this step)
    "control",             # 1: the subgoal was feasible; execution failed (psi = 1)
    "missing_ingredient",  # 2: a recipe input / the item to place or equip is not held
    "tool_tier",           # 3: the held pickaxe tier is too low for the target block
    "no_station",          # 4: crafting table / furnace neither in reach, held nor craftable
    "no_fuel",             # 5: smelting without fuel or fuel credit
    "wrong_order",         # 6: what the subgoal needs is produced by a later plan step
    "unobtainable",        # 7: nothing in this world produces the target
    "bad_subgoal",         # 8: the subgoal is not executable as written (wrong verb, padding row)
    "planning",            # 9: planning error without a more specific code (LLM)
)
CODE = {c: i for i, c in enumerate(SUMMARY_CODES)}
PLANNING_CODES = tuple(c for c in SUMMARY_CODES if c not in ("none", "control"))


@dataclasses.dataclass(frozen=True)
class Judgement:
    """One world's verdict: psi (Eq. 8), summary code, text summary Sigma, missing resources, source."""

    psi: int
    code: str
    summary: str
    missing: dict = dataclasses.field(default_factory=dict)
    source: str = "rule"  # rule | llm | llm-cache | fallback

    def __post_init__(self):
        if self.psi not in (PSI_PLANNING, PSI_CONTROL):
            raise ValueError(f"psi must be 0 (planning) or 1 (control), got {self.psi!r}")
        if self.code not in CODE:
            raise content.unknown_name_error("summary code", self.code, SUMMARY_CODES)


@dataclasses.dataclass
class HostContext:
    """C_fail of one world on the host (NumPy views of :class:`FailureContext`).

    ``plan`` (optional ``[P, 3]`` rows, ``plan_len``) enables the wrong-order check;
    ``state_text`` (optional) is ``envs.describe.describe`` of the failure state.
    """

    row: np.ndarray
    inventory: np.ndarray
    equipped: np.ndarray
    fuel_credit: float
    stations: np.ndarray
    reason: int = 2  # failure.REASON_TIMEOUT
    step: int = 0
    elapsed: int = 0
    measure: int = 0
    ptr: int = 0
    failures: int = 0
    plan: np.ndarray | None = None
    plan_len: int | None = None
    state_text: str | None = None
    world: int = 0

    @classmethod
    def make(cls, subgoal: planner.Subgoal | np.ndarray, inventory=None, *, equipped=(0, 0, 0), fuel_credit=0.0,
             stations=(False, False), **kw) -> "HostContext":
        """Build one by hand (tests, tools): ``subgoal`` a Subgoal or row, ``inventory`` a dict or array."""
        row = subgoal.row() if isinstance(subgoal, planner.Subgoal) else np.asarray(subgoal, np.int32)
        if isinstance(inventory, dict):
            inv = task_lib.inventory_vector(inventory)
        elif inventory is None:
            inv = np.zeros((content.NUM_ITEMS,), np.int32)
        else:
            inv = np.asarray(inventory, np.int32)
        eq = np.asarray([content.ITEM[e] if isinstance(e, str) else int(e) for e in equipped], np.int32)
        return cls(row=row, inventory=inv, equipped=eq, fuel_credit=float(fuel_credit),
                   stations=np.asarray(stations, bool), **kw)

    def subgoal_text(self) -> str:
        return row_text(self.row)

    def inventory_text(self) -> str:
        return ", ".join(f"{content.ITEM_NAMES[i]} x{int(c)}" for i, c in enumerate(self.inventory) if c > 0) or "empty"


def host_contexts(ctx: FailureContext, mask, plan=None, plan_len=None, texts=None) -> list[HostContext]:
    """:class:`HostContext` for each world ``i`` with ``mask[i]`` from a batched ``[N]`` context."""
    c = jax.tree.map(np.asarray, ctx)
    out = []
    for i in np.flatnonzero(np.asarray(mask)):
        out.append(HostContext(
            row=c.row[i], inventory=c.inventory[i], equipped=c.equipped[i], fuel_credit=float(c.fuel_credit[i]),
            stations=c.stations[i], reason=int(c.reason[i]), step=int(c.step[i]), elapsed=int(c.elapsed[i]),
            measure=int(c.measure[i]), ptr=int(c.ptr[i]), failures=int(c.failures[i]),
            plan=None if plan is None else np.asarray(plan)[i],
            plan_len=None if plan_len is None else int(np.asarray(plan_len)[i]),
            state_text=None if texts is None else texts[i], world=int(i)))
    return out


# --------------------------------------------------------------------------- rule judge
_TB = content.TABLES
_TABLE, _FURNACE = content.ITEM["crafting_table"], content.ITEM["furnace"]
_CRAFT_TABLE_RECIPE = next(j for j, r in enumerate(content.RECIPES) if r.name == "craft_crafting_table")


def _held(hc: HostContext) -> np.ndarray:
    inv = np.asarray(hc.inventory, np.int64).copy()
    for e in np.asarray(hc.equipped).reshape(-1):
        if int(e) > 0:
            inv[int(e)] += 1
    return inv


def _short_inputs(inv: np.ndarray, j: int) -> dict:
    counts = planner.np_tag_counts(inv)
    out = {}
    for t, c in zip(_TB["rec_in_tag"][j], _TB["rec_in_cnt"][j]):
        if c > 0 and counts[t] < c:
            out[planner._canonical(content.TAG_NAMES[int(t)])] = int(c - counts[t])
    return out


def _produced_later(hc: HostContext, resources) -> list[str]:
    """Resources in ``resources`` that a plan step after ``hc.ptr`` produces."""
    if hc.plan is None:
        return []
    n = len(hc.plan) if hc.plan_len is None else int(hc.plan_len)
    later = set()
    for v, t, c in np.asarray(hc.plan)[hc.ptr + 1: n]:
        if 0 <= int(v) < len(task_lib.VERBS) and 0 <= int(t) < content.NUM_TAGS:
            later.add(planner._canonical(content.TAG_NAMES[int(t)]))
    return [r for r in resources if planner._canonical(r) in later]


class RuleJudge:
    """Deterministic, offline judge over the failure context (App. A.3 patterns as rules)."""

    name = "rule"
    needs_state_text = False

    def judge(self, hc: HostContext) -> Judgement:
        planning = self._planning(hc)
        if planning is None:
            why = REASONS[hc.reason] if 0 <= hc.reason < len(REASONS) else str(hc.reason)
            return Judgement(PSI_CONTROL, "control",
                             f"control error: {hc.subgoal_text()} was feasible from the state but failed ({why} "
                             f"after {hc.elapsed} steps, measure {hc.measure})")
        code, missing, text = planning
        later = _produced_later(hc, missing) if code in ("missing_ingredient", "tool_tier", "no_station") else []
        if later:
            code, text = "wrong_order", text + f"; {', '.join(later)} is produced by a later plan step"
        return Judgement(PSI_PLANNING, code, f"planning error: {text}", missing)

    def _planning(self, hc: HostContext):
        """(code, missing, text) when the subgoal is infeasible from the state, else None."""
        v, tag, count = (int(x) for x in hc.row)
        sub = hc.subgoal_text()
        if not 0 <= v < len(task_lib.VERBS) or not 0 <= tag < content.NUM_TAGS or count < 1:
            return "bad_subgoal", {}, f"{sub} is not a subgoal"
        verb = task_lib.VERBS[v]
        res = planner._canonical(content.TAG_NAMES[tag])
        inv = _held(hc)
        try:
            m = planner.method(res)
        except planner.PlanningError as e:
            return "unobtainable", {res: count}, str(e)
        if verb in task_lib.MOTOR_VERBS:
            if m[0] != "gather":
                return "bad_subgoal", {}, f"{sub}: {res} is made by {m[1]}, not gathered"
            tier = m[2]
            if tier > 0 and planner._held_tier(inv) < tier:
                pick = planner.PICKAXE_FOR_TIER[tier]
                return "tool_tier", {pick: 1}, f"{sub} needs a {pick} (tier {tier}), held tier {planner._held_tier(inv)}"
            return None
        if verb in ("place", "equip"):
            item = content.ITEM.get(res)
            if item is None or inv[item] < 1:
                return "missing_ingredient", {res: 1}, f"{sub} but no {res} is held"
            return None
        # craft / smelt
        if m[0] != "craft":
            return "bad_subgoal", {}, f"{sub}: {res} is gathered ({m[1]}), not crafted"
        recipes = [int(j) for j in crafting.RECIPES_BY_TAG[content.TAG[res]] if j >= 0]
        ok = planner.np_can_craft(inv.astype(np.int32), hc.fuel_credit, True, True)
        table_near, furnace_near = bool(hc.stations[0]), bool(hc.stations[1])
        runnable = [j for j in recipes if ok[j]]
        if runnable:
            j = runnable[0]
            if _TB["rec_table"][j] and not table_near and inv[_TABLE] < 1:
                table_ok = planner.np_can_craft(inv.astype(np.int32), hc.fuel_credit, False, False)[_CRAFT_TABLE_RECIPE]
                if not table_ok:
                    return "no_station", {"crafting_table": 1}, \
                        f"{sub} needs a crafting_table: none in reach, none held, and too few planks to craft one"
            if _TB["rec_furnace"][j] and not furnace_near and inv[_FURNACE] < 1:
                return "no_station", {"furnace": 1}, f"{sub} needs a furnace: none in reach and none held"
            return None
        shorts = [(_short_inputs(inv, j), j) for j in recipes]
        best, j = min(shorts, key=lambda s: (len(s[0]), sum(s[0].values())))
        if not best:  # every input is there: smelting fuel is what is missing
            return "no_fuel", {planner.FUEL: 1}, f"{sub} has its inputs but no fuel (credit {hc.fuel_credit:.2f})"
        have = planner.np_tag_counts(inv)
        parts = ", ".join(f"{r} x{c} more (have {int(have[content.TAG[r]])})" for r, c in best.items())
        return "missing_ingredient", best, f"{sub} lacks {parts}"


# --------------------------------------------------------------------------- LLM judge
JUDGE_PROMPT = """You are the failure judge of a hierarchical agent in a Minecraft-like voxel world \
(Minecraft 1.16 items, recipes and tool tiers). A planner issued subgoals; a low-level controller \
executes them (motor subgoals mine/collect/kill with a learned policy; craft/smelt/place/equip with a \
scripted executor). The current subgoal failed (timeout, no progress, or the executor found it infeasible). \
Decide whether the failure is a PLANNING error or a CONTROL error.

PLANNING error (psi = 0), the subgoal could not succeed from this state whatever the controller did:
- a recipe input is missing or too few (e.g. crafting sticks without planks, a pickaxe without sticks);
- the held pickaxe tier is too low for the target block (stone needs wooden_pickaxe, iron_ore needs \
stone_pickaxe, diamond/gold/redstone ore need iron_pickaxe);
- a needed station (crafting_table for 3x3 recipes, furnace for smelting) is not in reach, not held and \
cannot be crafted;
- smelting without fuel;
- subgoals in the wrong order (a consumer before its producer), a wrong count, or a target that does not \
exist in this world.
CONTROL error (psi = 1), the subgoal was feasible and the controller failed to execute it:
- stuck against terrain, walking in circles, falling, drowning, burning in lava, killed or chased by mobs;
- next to the target with the right tool but not mining / hitting it, or facing the wrong way;
- searching too long for a resource that is nearby, losing track of a mob.

Reply with JSON only: {"psi": 0 or 1, "summary": "<one sentence for plan repair>", \
"code": "<one of: """ + ", ".join(SUMMARY_CODES[1:]) + """>"}"""


def judge_messages(hc: HostContext) -> list[dict]:
    """The fixed system prompt and the user message describing C_fail (App. A.3)."""
    why = REASONS[hc.reason] if 0 <= hc.reason < len(REASONS) else str(hc.reason)
    stations = [n for n, s in zip(("crafting_table", "furnace"), np.asarray(hc.stations)) if s]
    lines = [f"Failed subgoal: {hc.subgoal_text()} (failure signal: {why} after {hc.elapsed} steps; "
             f"the counted quantity is {hc.measure}; failures of this subgoal before: {hc.failures})",
             f"Inventory: {hc.inventory_text()}",
             f"Equipped: {', '.join(content.ITEM_NAMES[int(e)] for e in hc.equipped if int(e) > 0) or 'nothing'}",
             f"Stations in reach: {', '.join(stations) or 'none'}; fuel credit {hc.fuel_credit:.2f}"]
    if hc.plan is not None:
        n = len(hc.plan) if hc.plan_len is None else int(hc.plan_len)
        rows = [HostContext(row=r, inventory=hc.inventory, equipped=hc.equipped, fuel_credit=0.0,
                            stations=hc.stations).subgoal_text() for r in np.asarray(hc.plan)[:n]]
        lines.append("Plan: " + " > ".join(f"[{s}]" if i == hc.ptr else s for i, s in enumerate(rows)))
    if hc.state_text:
        lines.append("State:\n" + hc.state_text)
    return [{"role": "system", "content": JUDGE_PROMPT}, {"role": "user", "content": "\n".join(lines)}]


def parse_judge_reply(text: str) -> dict:
    """``{"psi", "summary", "code"}`` from a reply; ValueError when malformed."""
    obj = extract_json(text)
    if not isinstance(obj, dict) or "psi" not in obj:
        raise ValueError(f"reply is not an object with psi: {text[:200]!r}")
    psi = obj["psi"]
    if isinstance(psi, str) and psi.strip() in ("0", "1"):
        psi = int(psi)
    if isinstance(psi, bool) or psi not in (0, 1):
        raise ValueError(f"psi must be 0 or 1, got {obj['psi']!r}")
    summary = obj.get("summary", "")
    if not isinstance(summary, str):
        raise ValueError(f"summary must be a string, got {summary!r}")
    code = obj.get("code")
    if psi == PSI_CONTROL:
        code = "control"
    elif code not in PLANNING_CODES:
        code = "planning"
    return {"psi": int(psi), "summary": summary, "code": code}


class LLMJudge:
    """LLM judge (App. A.3: GPT-4o, fixed prompt, temperature 0) with a logged rule-judge fallback.

    ``fallbacks`` counts the verdicts that came from the fallback.
    """

    name = "llm"
    needs_state_text = True

    def __init__(self, client: ChatClient, fallback: RuleJudge | None = None, cache: ResponseCache | None = None):
        self.client = client
        self.fallback = fallback or RuleJudge()
        self.cache = cache if cache is not None else ResponseCache(client.config.cache_path)
        self.fallbacks = 0

    def judge(self, hc: HostContext) -> Judgement:
        msgs = judge_messages(hc)
        key = prompt_hash(self.client.config.model, msgs)
        hit = self.cache.get(key)
        if hit is not None:
            return Judgement(hit["psi"], hit["code"], hit["summary"], source="llm-cache")
        try:
            parsed = parse_judge_reply(self.client.complete(msgs))
        except (LLMError, ValueError) as e:
            self.fallbacks += 1
            log.warning("LLM judge failed for world %d (%s): %s; falling back to the rule judge",
                        hc.world, hc.subgoal_text(), e)
            return dataclasses.replace(self.fallback.judge(hc), source="fallback")
        self.cache.put(key, parsed)
        return Judgement(parsed["psi"], parsed["code"], parsed["summary"], source="llm")


JUDGE_BACKENDS = ("rule", "llm")


def make_judge(backend: str = "rule", *, config: LLMConfig | None = None, **llm_overrides: Any):
    """A judge by name: ``"rule"`` or ``"llm"`` (``config`` or ``MOEC_LLM_*`` env + overrides)."""
    if backend == "rule":
        return RuleJudge()
    if backend == "llm":
        cfg = config if config is not None else LLMConfig.from_env(**llm_overrides)
        return LLMJudge(ChatClient(cfg))
    raise content.unknown_name_error("judge backend", backend, JUDGE_BACKENDS)


# --------------------------------------------------------------------------- host callback
@struct.dataclass
class JudgeOutput:
    """What :meth:`JudgeCallback.__call__` returns inside the scan (leading ``[N]``).

    psi i32 (0 planning, 1 control, -1 not judged); code i32 index into
    :data:`SUMMARY_CODES` (0 when not judged); when replanning is on: plan
    ``[N, P, 3]`` i32 rows (the input plan where not replanned), plan_len i32,
    replanned bool (a psi = 0 world got a new plan: reset its plan pointer), else None.
    """

    psi: jax.Array
    code: jax.Array
    plan: jax.Array | None = None
    plan_len: jax.Array | None = None
    replanned: jax.Array | None = None


@dataclasses.dataclass
class JudgeRecord:
    call: int  # host callback invocation index
    world: int
    step: int
    memory_size: int
    stage: Any
    judgement: Judgement
    new_plan: list | None = None


class JudgeCallback:
    """Calls ``judge`` from a jitted scan only on steps where some world failed.

    Host-side state: ``calls`` (how many times the host function ran), ``judged``
    (worlds judged), ``records`` (one :class:`JudgeRecord` per judged world, with the
    text summary), ``stage`` (a label the driver may set between jitted calls; stored
    in records and in ``log``), ``log`` an optional
    :class:`moec_jax.control.attribution.AttributionLog` fed every verdict.

    ``replan``: ``None`` (no replanning) or a callable ``(inventory [I], equipped [3],
    goal: plan_errors.Goal, judgement) -> list[Subgoal]`` (e.g. :func:`default_replanner`,
    or one that injects errors / asks the LLM planner).

    The host function never raises into the jitted program: a judge exception is logged
    and that world gets psi = 1 / ``control`` from the rule judge, or psi = 1 if that fails too.
    """

    def __init__(self, judge=None, sp: StaticEnvParams = StaticEnvParams(), log=None,
                 replan: Callable | None = None, capacity: int = planner.MAX_PLAN):
        self.judge = judge if judge is not None else RuleJudge()
        self.sp = sp
        self.log = log
        self.replan = replan
        self.capacity = capacity
        self.calls = 0
        self.judged = 0
        self.stage: Any = None
        self.records: list[JudgeRecord] = []

    @contextlib.contextmanager
    def using(self, judge):
        """Within the block, verdicts come from ``judge`` (e.g. the LLM judge for one evaluation
        variant); the compiled program that holds this callback is not retraced.  ``None``: no change."""
        old = self.judge
        self.judge = judge if judge is not None else old
        try:
            yield self
        finally:
            self.judge = old

    # ---- inside jit
    def __call__(self, failed: jax.Array, ctx: FailureContext, *, states=None, plan: jax.Array | None = None,
                 plan_len: jax.Array | None = None, goal=None, memory_size: jax.Array | int = 0) -> JudgeOutput:
        """Judge the failing worlds; jittable, call it at the batch level (do not ``vmap`` it).

        Args:
          failed: ``[N]`` bool, worlds whose subgoal failed this step (:func:`moec_jax.control.failure.update`).
          ctx: ``[N]``-batched :class:`FailureContext` (rows of non-failing worlds are ignored).
          states: optional ``[N]`` ``EnvState`` (the failure snapshots); sent to the host only
            when the judge wants the text description (LLM judge).
          plan, plan_len: optional ``[N, P, 3]`` i32 plans and ``[N]`` lengths (wrong-order
            check, LLM prompt, and the pass-through when replanning).
          goal: optional ``(target_tag [N] i32, target_count [N] i32, require_equip [N] bool)``
            (e.g. from ``EnvParams``); with ``replan`` set, psi = 0 worlds are replanned.
          memory_size: i32 scalar (e.g. ``memory.num_valid``), recorded for the stage
            binning of Fig. 4 / Table 6.
        Returns:
          :class:`JudgeOutput`; ordinary steps take the ``skip`` branch of a
          ``lax.cond`` and make no host call.
        """
        n = failed.shape[0]
        want_states = states is not None and getattr(self.judge, "needs_state_text", False)
        replanning = self.replan is not None and goal is not None and plan is not None and plan_len is not None
        if replanning and plan.shape[1] != self.capacity:
            raise ValueError(f"plan capacity {plan.shape[1]} != JudgeCallback.capacity {self.capacity}")
        ops = dict(failed=failed, ctx=ctx, states=states if want_states else None,
                   plan=plan, plan_len=plan_len, goal=None if goal is None else tuple(goal),
                   memory_size=jnp.asarray(memory_size, jnp.int32))
        i32 = jax.ShapeDtypeStruct((n,), jnp.int32)
        shapes = JudgeOutput(psi=i32, code=i32)
        if replanning:
            shapes = shapes.replace(plan=jax.ShapeDtypeStruct(plan.shape, jnp.int32), plan_len=i32,
                                    replanned=jax.ShapeDtypeStruct((n,), jnp.bool_))

        def call(o):
            return io_callback(functools.partial(self._host, replanning=replanning), shapes, o, ordered=True)

        def skip(o):
            out = JudgeOutput(psi=jnp.full((n,), PSI_NONE, jnp.int32), code=jnp.zeros((n,), jnp.int32))
            if replanning:
                out = out.replace(plan=o["plan"].astype(jnp.int32), plan_len=o["plan_len"].astype(jnp.int32),
                                  replanned=jnp.zeros((n,), bool))
            return out

        return jax.lax.cond(failed.any(), call, skip, ops)

    # ---- on the host
    def _host(self, o, replanning: bool = False) -> JudgeOutput:
        self.calls += 1
        try:
            return self._host_body(o, replanning)
        except Exception:  # an exception here would abort the jitted run
            log.exception("judge callback failed; labelling the failing worlds control failures")
            failed = np.asarray(o["failed"])
            out = JudgeOutput(psi=np.where(failed, PSI_CONTROL, PSI_NONE).astype(np.int32),
                              code=np.where(failed, CODE["control"], 0).astype(np.int32))
            if replanning:
                out = out.replace(plan=np.asarray(o["plan"], np.int32), plan_len=np.asarray(o["plan_len"], np.int32),
                                  replanned=np.zeros(failed.shape, bool))
            return out

    def _host_body(self, o, replanning: bool) -> JudgeOutput:
        failed = np.asarray(o["failed"])
        n = failed.shape[0]
        psi = np.full((n,), PSI_NONE, np.int32)
        code = np.zeros((n,), np.int32)
        texts = self._texts(o["states"], failed)
        hcs = host_contexts(o["ctx"], failed, o["plan"], o["plan_len"], texts)
        if replanning:
            new_plan = np.asarray(o["plan"], np.int32).copy()
            new_len = np.asarray(o["plan_len"], np.int32).copy()
            replanned = np.zeros((n,), bool)
        mem = int(np.asarray(o["memory_size"]))
        for hc in hcs:
            j = self._judge_one(hc)
            psi[hc.world], code[hc.world] = j.psi, CODE[j.code]
            rec = JudgeRecord(self.calls - 1, hc.world, hc.step, mem, self.stage, j)
            if replanning and j.psi == PSI_PLANNING:
                got = self._replan_one(hc, o["goal"], j)
                if got is not None:
                    new_plan[hc.world], new_len[hc.world], plan_list = got
                    replanned[hc.world] = True
                    rec.new_plan = [str(g) for g in plan_list]
            self.records.append(rec)
            if self.log is not None:
                self.log.add(j.psi, j.code, step=hc.step, stage=self.stage, memory_size=mem, world=hc.world)
        self.judged += len(hcs)
        out = JudgeOutput(psi=psi, code=code)
        if replanning:
            out = out.replace(plan=new_plan, plan_len=new_len, replanned=replanned)
        return out

    def _texts(self, states, failed):
        if states is None:
            return None
        texts = [None] * failed.shape[0]
        for i in np.flatnonzero(failed):
            try:
                texts[i] = describe_lib.describe(jax.tree.map(lambda x: np.asarray(x)[i], states), sp=self.sp)
            except Exception:  # a description is a nicety; never stop the run for it
                log.exception("describe() failed for world %d", i)
        return texts

    def _judge_one(self, hc: HostContext) -> Judgement:
        try:
            return self.judge.judge(hc)
        except Exception:
            log.exception("judge %s raised for world %d (%s); using the rule judge",
                          getattr(self.judge, "name", type(self.judge).__name__), hc.world, hc.subgoal_text())
            try:
                return dataclasses.replace(RuleJudge().judge(hc), source="fallback")
            except Exception:
                log.exception("rule judge raised too; labelling world %d a control failure", hc.world)
                return Judgement(PSI_CONTROL, "control", "judge error", source="fallback")

    def _replan_one(self, hc: HostContext, goal, j: Judgement):
        from moec_jax.scripted.plan_errors import Goal
        tags, counts, equips = (np.asarray(g) for g in goal)
        w = hc.world
        g = Goal(content.TAG_NAMES[int(tags[w])], int(counts[w]), bool(equips[w]))
        try:
            plan = self.replan(hc.inventory, hc.equipped, g, j)
            rows, n = planner.plan_array(plan, self.capacity)
        except Exception as e:  # unreachable target, plan too long, a broken replanner
            log.warning("replanning world %d for %s failed: %s; keeping its plan", w, g, e)
            return None
        return rows, n, plan


def default_replanner(inventory, equipped, goal, judgement) -> list[planner.Subgoal]:
    """The graph planner from the current inventory (psi = 0 -> replan, Sec. 3.3)."""
    from moec_jax.scripted.plan_errors import replan
    return replan(inventory, goal, equipped)
