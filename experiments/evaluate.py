"""Evaluation protocol on VoxelCraft: T trials per task as parallel worlds, one episode each.

Success = the task's target obtained (and equipped for Armor) within its step limit
(Sec. 4.1).  Worlds are vmapped with per-world task params; each world runs exactly
one episode (no auto-reset) and its outcome is frozen at its first ``done``.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import env as env_lib, tasks as task_lib
from envs.types import StaticEnvParams
from experiments.io import Progress


@struct.dataclass
class EvalCarry:
    state: object
    obs: object
    done: jax.Array  # [N] bool, episode over
    success: jax.Array  # [N] bool, frozen at first done
    steps: jax.Array  # [N] i32 steps used


def random_policy(key, obs):
    """Uniform over the valid actions of each world (``obs.action_mask``)."""
    logits = jnp.where(obs.action_mask, 0.0, -jnp.inf)
    return jax.random.categorical(key, logits)


def make_eval_chunk(sp: StaticEnvParams, policy: Callable, chunk: int):
    """Jitted ``(key, carry, params) -> carry`` running ``chunk`` steps of all worlds."""

    def one(key, carry: EvalCarry, params):
        def body(c: EvalCarry, k):
            kp, ks = jax.random.split(k)
            n = c.done.shape[0]
            a = jax.vmap(policy)(jax.random.split(kp, n), c.obs)
            st, ts = jax.vmap(lambda kk, s, aa, p: env_lib.step(kk, s, aa, p, sp))(
                jax.random.split(ks, n), c.state, a, params)
            live = ~c.done
            return EvalCarry(state=st, obs=ts.observation, done=c.done | ts.done,
                             success=jnp.where(live, ts.success, c.success),
                             steps=c.steps + live.astype(jnp.int32)), None

        return jax.lax.scan(body, carry, jax.random.split(key, chunk))[0]

    return jax.jit(one)


def evaluate(task_names, trials: int, seed: int, sp: StaticEnvParams = StaticEnvParams(),
             policy: Callable = random_policy, chunk: int = 250, desc: str = "eval") -> dict:
    """Run ``trials`` seeded worlds per task; returns per-task and per-group results."""
    ts_ = [task_lib.get_task(n) for n in task_names]
    if trials < 1:
        raise ValueError(f"trials={trials} must be >= 1")
    world_tasks = [t for t in ts_ for _ in range(trials)]
    params = task_lib.stack_params([task_lib.task_params(t) for t in world_tasks])
    n = len(world_tasks)
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    state, ts = jax.jit(jax.vmap(lambda k, p: env_lib.reset(k, p, sp)))(keys, params)
    carry = EvalCarry(state=state, obs=ts.observation, done=jnp.zeros((n,), bool),
                      success=jnp.zeros((n,), bool), steps=jnp.zeros((n,), jnp.int32))
    step_chunk = make_eval_chunk(sp, policy, chunk)
    horizon = max(t.max_steps for t in ts_)
    key = jax.random.PRNGKey(seed + 1)
    with Progress(horizon, desc) as bar:
        for i in range(0, horizon, chunk):
            carry = step_chunk(jax.random.fold_in(key, i), carry, params)
            bar.update(chunk)
            if bool(carry.done.all()):
                bar.update(horizon)
                break
    succ = np.asarray(carry.success).reshape(len(ts_), trials)
    steps = np.asarray(carry.steps).reshape(len(ts_), trials)
    per_task = {}
    for t, s, st in zip(ts_, succ, steps):
        per_task[t.name] = {
            "group": t.group, "trials": trials, "successes": int(s.sum()), "success_rate": float(s.mean()),
            "mean_steps_when_solved": float(st[s].mean()) if s.any() else None, "max_steps": t.max_steps,
        }
    return {"tasks": per_task, "groups": group_table(per_task)}


def group_table(per_task: dict) -> dict:
    """Per group: mean and std (across tasks) of success rates, as in Table 1."""
    out = {}
    for g in task_lib.GROUPS:
        rates = [v["success_rate"] for v in per_task.values() if v["group"] == g]
        if rates:
            out[g] = {"tasks": len(rates), "mean": float(np.mean(rates)), "std": float(np.std(rates))}
    return out


def markdown_table(results: dict, title: str) -> str:
    lines = [f"## {title}", "", "| group | tasks | success % (mean ± std across tasks) |", "|---|---:|---:|"]
    for g, r in results["groups"].items():
        lines.append(f"| {g} | {r['tasks']} | {100 * r['mean']:.2f} ± {100 * r['std']:.2f} |")
    lines += ["", "| task | group | trials | success % | mean steps when solved |", "|---|---|---:|---:|---:|"]
    for name, r in results["tasks"].items():
        ms = f"{r['mean_steps_when_solved']:.0f}" if r["mean_steps_when_solved"] is not None else "-"
        lines.append(f"| {name} | {r['group']} | {r['trials']} | {100 * r['success_rate']:.1f} | {ms} |")
    return "\n".join(lines) + "\n"
