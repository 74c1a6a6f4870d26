"""The judge as a host callback of the jitted controller scan (``io_callback`` under
``lax.cond(failed.any(), ...)``: no host round trip on steps where nothing failed), with the
optional replanning of psi = 0 worlds and the replanners."""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.experimental import io_callback

from envs import content
from envs import describe as describe_lib
from envs.types import StaticEnvParams
from moec_jax.control.failure import FailureContext
from moec_jax.control.judge.rule import RuleJudge
from moec_jax.control.judge.verdicts import (
    CODE,
    PSI_CONTROL,
    PSI_NONE,
    PSI_PLANNING,
    HostContext,
    Judgement,
    host_contexts,
)
from moec_jax.scripted import planner

log = logging.getLogger(__name__)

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
                 replan: Callable | None = None, capacity: int = planner.MAX_PLAN, send_states: bool = False):
        self.judge = judge if judge is not None else RuleJudge()
        # Whether failure states go to the host is fixed when the scan is traced: a callback whose judge
        # may later be swapped for one that reads the state text (``using``, the LLM judge) must say so.
        self.send_states = send_states
        self.sp = sp
        self.log = log
        self.replan = replan
        self.capacity = capacity
        self.calls = 0
        self.judged = 0
        self.stage: Any = None
        self.records: list[JudgeRecord] = []

    def wants_states(self, states) -> bool:
        """Whether the traced program sends the failure states to the host (decided at trace time)."""
        return states is not None and (self.send_states or getattr(self.judge, "needs_state_text", False))

    @contextlib.contextmanager
    def using(self, judge):
        """Within the block, verdicts come from ``judge`` (e.g. the LLM judge for one evaluation
        variant); the compiled program that holds this callback is not retraced, so a judge that reads the
        state text needs ``send_states=True`` at construction.  ``None``: no change."""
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
          memory_size: i32 scalar (e.g. ``memory.num_valid``), or ``[N]`` one per world (worlds with
            their own memory masks), recorded for the stage binning of Fig. 4 / Table 6.
        Returns:
          :class:`JudgeOutput`; ordinary steps take the ``skip`` branch of a
          ``lax.cond`` and make no host call.
        """
        n = failed.shape[0]
        want_states = self.wants_states(states)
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
        sizes = np.asarray(o["memory_size"])
        for hc in hcs:
            mem = int(sizes) if sizes.ndim == 0 else int(sizes[hc.world])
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
                self.log.add(j.psi, j.code, step=hc.step, stage=self.stage, memory_size=mem, world=hc.world,
                             source=j.source, reason=j.reason)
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
        except Exception as e:
            log.exception("judge %s raised for world %d (%s); using the rule judge",
                          getattr(self.judge, "name", type(self.judge).__name__), hc.world, hc.subgoal_text())
            reason = f"{type(e).__name__}: {str(e)[:160]}"
            try:
                return dataclasses.replace(RuleJudge().judge(hc), source="fallback", reason=reason)
            except Exception:
                log.exception("rule judge raised too; labelling world %d a control failure", hc.world)
                return Judgement(PSI_CONTROL, "control", "judge error", source="fallback", reason=reason)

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


def llm_replanner(llm_planner):
    """A replanner asking :class:`moec_jax.scripted.plan_errors.LLMPlanner` with the judge's summary
    (Sigma of Eq. 8); its own fallback is the graph planner."""
    def replan(inventory, equipped, goal, judgement) -> list[planner.Subgoal]:
        return llm_planner.plan(goal, inventory, equipped, summary=getattr(judgement, "summary", ""))[0]
    return replan


def default_replanner(inventory, equipped, goal, judgement) -> list[planner.Subgoal]:
    """The graph planner from the current inventory (psi = 0 -> replan, Sec. 3.3)."""
    from moec_jax.scripted.plan_errors import replan
    return replan(inventory, goal, equipped)
