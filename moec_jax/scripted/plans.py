"""Plan rows: the ``[P, 3]`` i32 plan arrays (verb, tag, count) the controller and the teacher
walk, the pointer that moves past subgoals that already hold, and the one text form of a row
(``"mine logs x3"``) used by logs, reports, the judge and the viewers."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import content, tasks as task_lib
from envs.types import EnvState
from moec_jax.scripted.planner import NOOP_ROW

ADVANCE_PER_STEP = 4  # subgoals that can be found already done in one step


def plan_row(plan: jax.Array, ptr: jax.Array, plan_len: jax.Array) -> jax.Array:
    """``[3]`` i32 row ``ptr`` of a ``[P, 3]`` plan (:data:`NOOP_ROW` once the plan is done)."""
    live = ptr < plan_len
    return jnp.where(live, plan[jnp.clip(ptr, 0, plan.shape[0] - 1)], jnp.asarray(NOOP_ROW))


def advance_pointer(plan: jax.Array, ptr: jax.Array, plan_len: jax.Array, state: EnvState) -> jax.Array:
    """i32 plan pointer moved past subgoals that already hold in ``state`` (a few per step)."""
    def body(_, p):
        done = task_lib.subgoal_done(state, plan_row(plan, p, plan_len)) & (p < plan_len)
        return p + done.astype(jnp.int32)
    return jax.lax.fori_loop(0, ADVANCE_PER_STEP, body, ptr)


def row_text(row) -> str:
    """Host-side text of one row ``[3]``: ``"mine logs x3"``; ``"(plan done)"`` for the padding row,
    ``"invalid row [...]"`` for a row whose verb or tag is out of range."""
    verb, tag, count = (int(v) for v in row)
    if verb < 0:
        return "(plan done)"
    if verb >= len(task_lib.VERBS) or not 0 <= tag < content.NUM_TAGS:
        return f"invalid row {[verb, tag, count]}"
    return f"{task_lib.VERBS[verb]} {content.TAG_NAMES[tag]} x{count}"
