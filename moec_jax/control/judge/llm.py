"""The LLM judge (App. A.3): an OpenAI-compatible endpoint at temperature 0 with a fixed prompt,
replies cached by prompt hash, and a logged rule-judge fallback on any failure or malformed reply."""
from __future__ import annotations

import dataclasses
import logging

import numpy as np

from envs import content
from moec_jax.control.failure import REASONS
from moec_jax.control.judge.rule import RuleJudge
from moec_jax.control.judge.verdicts import (
    PLANNING_CODES,
    PSI_PLANNING,
    PSI_CONTROL,
    SUMMARY_CODES,
    HostContext,
    Judgement,
)
from moec_jax.infra.llm_client import (
    ChatClient,
    LLMError,
    ResponseCache,
    extract_json,
    prompt_hash,
)

log = logging.getLogger(__name__)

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
        """One verdict; never raises: any failure (endpoint down or hung, breaker open, a reply that is
        not a verdict, a nesting too deep to parse, a poisoned cache entry) falls back to the rule
        judge with ``source="fallback"`` and the ``reason``."""
        try:
            msgs = judge_messages(hc)
            key = prompt_hash(self.client.config.model, msgs)
        except Exception as e:  # noqa: BLE001 - a broken context must not stop the run
            return self._fallback(hc, e)
        hit = self.cache.get(key)
        if hit is not None:
            try:
                return Judgement(_checked(hit, "psi"), _checked(hit, "code"), _checked(hit, "summary"),
                                 source="llm-cache")
            except (KeyError, TypeError, ValueError) as e:
                log.warning("LLM judge cache entry %s is not a verdict (%s); evicting it", key[:12], e)
                self.cache.delete(key)
        try:
            parsed = parse_judge_reply(self.client.complete(msgs))
        except (LLMError, ValueError, RecursionError, TypeError, KeyError) as e:
            return self._fallback(hc, e)
        self.cache.put(key, parsed)
        return Judgement(parsed["psi"], parsed["code"], parsed["summary"], source="llm")

    def _fallback(self, hc: HostContext, e: BaseException) -> Judgement:
        self.fallbacks += 1
        reason = f"{type(e).__name__}: {str(e)[:160]}"
        log.warning("LLM judge failed for world %d (%s): %s; falling back to the rule judge",
                    hc.world, hc.subgoal_text(), reason)
        return dataclasses.replace(self.fallback.judge(hc), source="fallback", reason=reason)


def _checked(hit, field: str):
    """A field of a cached verdict, type-checked (a poisoned cache must not become a verdict)."""
    v = hit[field]
    if field == "psi" and (isinstance(v, bool) or v not in (PSI_PLANNING, PSI_CONTROL)):
        raise ValueError(f"psi={v!r}")
    if field == "code" and v not in SUMMARY_CODES:
        raise ValueError(f"code={v!r}")
    if field == "summary" and not isinstance(v, str):
        raise TypeError(f"summary={v!r}")
    return v
