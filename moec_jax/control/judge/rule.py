"""The rule judge (the default backend): deterministic NumPy over the failure context.
A failure whose subgoal is infeasible from the state is a planning error (psi = 0); otherwise the
controller failed a feasible subgoal (psi = 1)."""
from __future__ import annotations

import numpy as np

from envs import content, crafting
from envs import tasks as task_lib
from moec_jax.control.failure import REASONS
from moec_jax.control.judge.verdicts import (
    PSI_CONTROL,
    PSI_PLANNING,
    HostContext,
    Judgement,
)
from moec_jax.scripted import planner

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
            out[planner.canonical(content.TAG_NAMES[int(t)])] = int(c - counts[t])
    return out


def _produced_later(hc: HostContext, resources) -> list[str]:
    """Resources in ``resources`` that a plan step after ``hc.ptr`` produces."""
    if hc.plan is None:
        return []
    n = len(hc.plan) if hc.plan_len is None else int(hc.plan_len)
    later = set()
    for v, t, c in np.asarray(hc.plan)[hc.ptr + 1: n]:
        if 0 <= int(v) < len(task_lib.VERBS) and 0 <= int(t) < content.NUM_TAGS:
            later.add(planner.canonical(content.TAG_NAMES[int(t)]))
    return [r for r in resources if planner.canonical(r) in later]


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
        res = planner.canonical(content.TAG_NAMES[tag])
        inv = _held(hc)
        try:
            m = planner.method(res)
        except planner.PlanningError as e:
            return "unobtainable", {res: count}, str(e)
        if verb in task_lib.MOTOR_VERBS:
            if m[0] != "gather":
                return "bad_subgoal", {}, f"{sub}: {res} is made by {m[1]}, not gathered"
            tier = m[2]
            if tier > 0 and planner.held_tier(inv) < tier:
                pick = planner.PICKAXE_FOR_TIER[tier]
                return "tool_tier", {pick: 1}, f"{sub} needs a {pick} (tier {tier}), held tier {planner.held_tier(inv)}"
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
