"""Task worlds and seed streams of a MoEC run: ``trials`` worlds per task with the graph
planner's plan and Table 5's step limits, and keys derived from ``(seed, stream, *index)`` so a
resumed run repeats exactly what an uninterrupted one does."""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from envs import tasks as task_lib
from envs.types import EnvParams
from moec_jax.scripted import planner

ADAPT_STREAM, EVAL_STREAM, PPO_STREAM, BC_STREAM, OWN_STREAM, SOURCE_STREAM, START_STREAM = 1, 2, 3, 4, 5, 6, 7


@dataclass
class Worlds:
    """``N`` evaluation or adaptation worlds: task name per world, EnvParams ``[N]``,
    plans ``[N, P, 3]`` i32 and their lengths ``[N]``; ``contexts``: each world's context name
    (``envs.contexts``), or None where every world is its task's own (``source``)."""

    names: list
    params: EnvParams
    plans: jax.Array
    plan_lens: jax.Array
    contexts: list | None = None

    @property
    def n(self) -> int:
        return len(self.names)


def make_worlds(task_names, trials: int, step_limit_short: int, step_limit_long: int, plan_fn=None,
                contexts=None) -> Worlds:
    """``trials`` worlds per task (task-major), each with a plan and the task's step limit capped at
    ``step_limit_short`` / ``step_limit_long`` (Table 5).

    ``plan_fn(task, trial) -> list[Subgoal]`` makes each world's plan (default: the graph planner's
    plan of the task, the same for every trial); e.g. :func:`injected_plans` (planning errors on
    purpose) or :func:`llm_plans` (the LLM planner).  ``contexts``: context names (``envs.contexts``);
    trial ``j`` of every task is played in ``contexts[j % len(contexts)]``, so ``trials`` must be a
    multiple of their count (each (task, context) cell gets ``trials / len(contexts)`` worlds)."""
    from envs import contexts as contexts_lib
    if contexts is not None:
        contexts = [contexts_lib.get_context(c).name for c in contexts]
        if not contexts or trials % len(contexts):
            raise ValueError(f"trials={trials} must be a positive multiple of the {len(contexts)} contexts {contexts}")
    names, params, plans, lens, ctx_of = [], [], [], [], []
    for name in task_names:
        t = task_lib.get_task(name)
        limit = step_limit_short if t.horizon == "short" else step_limit_long
        graph = planner.plan_array(planner.plan_task(t)) if plan_fn is None else None
        by_ctx = {c: task_lib.task_params(t, context=c).replace(max_steps=jnp.int32(min(t.max_steps, limit)))
                  for c in (contexts or [None])}
        for trial in range(trials):
            c = None if contexts is None else contexts[trial % len(contexts)]
            rows, n = graph if plan_fn is None else planner.plan_array(plan_fn(t, trial))
            names.append(t.name)
            params.append(by_ctx[c])
            plans.append(rows)
            lens.append(n)
            ctx_of.append(c)
    return Worlds(names, task_lib.stack_params(params), jnp.asarray(np.stack(plans)),
                  jnp.asarray(lens, jnp.int32), None if contexts is None else ctx_of)


def injected_plans(config):
    """A ``plan_fn`` whose plans are the graph planner's with planning errors injected
    (:class:`moec_jax.scripted.plan_errors.PlanErrorInjector`, one seeded RNG over all worlds, so the
    same config gives the same corrupted plans); ``plan_fn.injector.history`` says what was done."""
    from moec_jax.scripted.plan_errors import PlanErrorInjector
    inj = PlanErrorInjector(config)

    def plan_fn(task, trial):
        return inj(planner.plan_task(task), inventory=dict(task.init_inventory))

    plan_fn.injector = inj
    return plan_fn


def llm_plans(llm_planner):
    """A ``plan_fn`` asking :class:`moec_jax.scripted.plan_errors.LLMPlanner` once per task (its
    replies are cached; a failed reply falls back to the graph planner, logged and counted in
    ``llm_planner.fallbacks``)."""
    cache = {}

    def plan_fn(task, trial):
        if task.name not in cache:
            cache[task.name] = llm_planner.plan(task, inventory=dict(task.init_inventory))[0]
        return cache[task.name]

    return plan_fn


def stream_key(seed: int, stream: int, *index: int) -> jax.Array:
    """A key for ``(seed, stream, *index)``: adaptation and evaluation never share seeds,
    and a resumed run derives exactly the keys of an uninterrupted one."""
    k = jax.random.fold_in(jax.random.PRNGKey(seed), stream)
    for i in index:
        k = jax.random.fold_in(k, i)
    return k
