"""What a judge says (Eq. 8 / Eq. 20): psi, the summary codes of Sigma, one world's
:class:`Judgement`, and the host-side :class:`HostContext` every judge reads."""
from __future__ import annotations

import dataclasses

import jax
import numpy as np

from envs import content
from envs import tasks as task_lib
from moec_jax.control.failure import FailureContext
from moec_jax.scripted import planner
from moec_jax.scripted.plans import row_text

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
    reason: str = ""  # why a fallback happened (the endpoint's or the parser's error), else empty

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
