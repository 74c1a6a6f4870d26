"""The one evaluation loop: ``N`` vmapped worlds, one episode each, driven by a policy function.

Every evaluation in the project goes through here or through :func:`track_outcome` (the MoEC
controller's scan, which also routes, runs the macro executor and calls the judge, books its
episode outcomes with it): the pretraining card, the monolithic-control studies, the random agent
and the teacher's evaluation and demonstrations.  So "success" means one thing everywhere:

* **task episodes** (``rows=None``): the task's target obtained (and equipped for Armor) before the
  episode ended; the episode ends at the task's step limit, at success, or when the agent dies
  (``TimeStep.done``), and its outcome is frozen at the first ``done``;
* **subgoal episodes** (``rows [N, 3]``): the subgoal's count reached while the agent is alive; the
  episode runs its full ``steps`` (Fig. 1 counts what is collected in a fixed budget, past the task's
  own step limit) unless the agent dies, after which nothing more counts.

A death is a failure in both: nothing obtained after (or on) the dying step counts.

A policy function has the signature::

    act(params, key, policy_state, env_state [N], obs [N], cond [N, 3] | None) -> (action [N] i32, policy_state)

``policy_state`` is whatever the policy carries (``None`` for a memoryless network; the teacher's
:class:`~moec_jax.scripted.teacher.TeacherState`); ``env_state`` is there for privileged policies
(the scripted teacher) and is ignored by learned ones.  Everything is pure; the caller jits.
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import env as env_lib, tasks as task_lib
from envs.types import EnvState, Observation, StaticEnvParams
from moec_jax.core.routing import apply_grouped
from moec_jax.rl import sampling

Act = Callable[..., tuple[jax.Array, Any]]


@struct.dataclass
class RolloutCarry:
    """Scan carry of :func:`rollout` for ``N`` worlds.

    state / obs: the worlds and the observation each next action is chosen from; policy: the
    policy's own state; done ``[N]`` bool (the episode is over); success ``[N]`` bool (frozen once
    done); steps ``[N]`` i32 steps taken while running; first ``[N]`` i32 the step index at which
    success first held (-1: never; 0: already at the start); died_at ``[N]`` i32 (-1: alive);
    measure0 / measure ``[N]`` i32 the subgoal's counted quantity at the start / now (while alive);
    collected ``[N]`` i32 the sum of its rises while alive (0 in task episodes).
    """

    state: EnvState
    obs: Observation
    policy: Any
    done: jax.Array
    success: jax.Array
    steps: jax.Array
    first: jax.Array
    died_at: jax.Array
    measure0: jax.Array
    measure: jax.Array
    collected: jax.Array


def track_outcome(done: jax.Array, success: jax.Array, steps: jax.Array, ts) -> tuple:
    """Task-episode bookkeeping after one step: ``(done, success, steps, live)`` (all ``[N]``).

    ``live`` = the episode was running when this step began; success is taken only from live
    steps and frozen at the first ``done`` (death, success or the step limit, ``TimeStep.done``)."""
    live = ~done
    return done | ts.done, jnp.where(live, ts.success, success), steps + live.astype(jnp.int32), live


def _measure(state: EnvState, rows) -> jax.Array:
    if rows is None:
        return jnp.zeros(state.step.shape, jnp.int32)
    return jax.vmap(task_lib.subgoal_measure)(state, rows)


def rollout_init(state: EnvState, obs: Observation, rows: jax.Array | None = None,
                 policy_state: Any = None) -> RolloutCarry:
    """The carry for worlds ``state [N]`` with observations ``obs``; ``rows [N, 3]`` for subgoal
    episodes (a subgoal that already holds counts as solved at step 0)."""
    n = state.step.shape[0]
    m = _measure(state, rows)
    solved = (m >= rows[:, 2]) if rows is not None else jnp.zeros((n,), bool)
    return RolloutCarry(state=state, obs=obs, policy=policy_state, done=jnp.zeros((n,), bool), success=solved,
                        steps=jnp.zeros((n,), jnp.int32), first=jnp.where(solved, 0, -1).astype(jnp.int32),
                        died_at=jnp.full((n,), -1, jnp.int32), measure0=m, measure=m,
                        collected=jnp.zeros((n,), jnp.int32))


def reset_init(keys: jax.Array, env_params, sp: StaticEnvParams, rows: jax.Array | None = None,
               policy_state: Any = None) -> RolloutCarry:
    """Fresh worlds (``keys [N, 2]``, per-world ``env_params``) and their carry."""
    state, ts = jax.vmap(lambda k, p: env_lib.reset(k, p, sp))(keys, env_params)
    return rollout_init(state, ts.observation, rows, policy_state)


def rollout(act: Act, params, key: jax.Array, carry: RolloutCarry, env_params, sp: StaticEnvParams, steps: int,
            rows: jax.Array | None = None, record: Callable | None = None, step0=0):
    """``steps`` (static) steps of every world in one ``lax.scan``: ``(carry, trace)``.

    Per step the key splits into the policy's key and the worlds' keys (``split(k_env, N)``).
    Per-world keys (``key [N, 2]``): world i's step-t key is ``fold_in(key[i], t)``, split into its
    policy key and its world key, so a world's noise does not depend on the rest of the batch
    (two batches holding the same world under the same key draw the same noise: common random
    numbers for paired comparisons); the policy then gets keys ``[N, 2]``; ``step0``: the first step's
    index t (a later chunk of the same episode continues the sequence).
    ``record(carry_before, action, policy_state_after, live) -> pytree`` builds the trace (e.g. the
    teacher's demonstrations); ``None``: no trace.  Finished worlds keep stepping (static shapes)
    but their outcome is frozen."""
    n = carry.done.shape[0]
    per_world = jnp.ndim(key) == 2

    def body(c: RolloutCarry, k):
        if per_world:
            ks = jax.vmap(jax.random.split)(jax.vmap(jax.random.fold_in, (0, None))(key, k))
            k_act, k_envs = ks[:, 0], ks[:, 1]
        else:
            k_act, k_env = jax.random.split(k)
            k_envs = jax.random.split(k_env, n)
        a, ps = act(params, k_act, c.policy, c.state, c.obs, rows)
        a = jnp.asarray(a, jnp.int32)
        state, ts = jax.vmap(lambda kk, s, aa, p: env_lib.step(kk, s, aa, p, sp))(
            k_envs, c.state, a, env_params)
        trace = record(c, a, ps, ~c.done) if record is not None else None
        if rows is None:
            done, success, n_steps, live = track_outcome(c.done, c.success, c.steps, ts)
            new = c.replace(state=state, obs=ts.observation, policy=ps, done=done, success=success, steps=n_steps,
                            first=jnp.where(live & ts.success & (c.first < 0), state.step, c.first),
                            died_at=jnp.where(live & (state.health <= 0), state.step, c.died_at))
            return new, trace
        live = ~c.done
        alive = live & (state.health > 0)
        m = _measure(state, rows)
        now = alive & (m >= rows[:, 2])
        new = c.replace(
            state=state, obs=ts.observation, policy=ps, done=c.done | ~alive,
            success=c.success | now, steps=c.steps + live.astype(jnp.int32),
            first=jnp.where(now & ~c.success, state.step, c.first),
            died_at=jnp.where(live & (state.health <= 0), state.step, c.died_at),
            measure=jnp.where(alive, m, c.measure),
            collected=c.collected + jnp.where(alive, jnp.maximum(m - c.measure, 0), 0))
        return new, trace

    xs = jnp.arange(steps) + step0 if per_world else jax.random.split(key, steps)
    return jax.lax.scan(body, carry, xs)


# --------------------------------------------------------------------------- policies
def network_policy(net, greedy: bool = False) -> Act:
    """A memoryless :class:`~moec_jax.nets.networks.Policy`: actions from the masked logits of
    ``net.apply(params, obs, cond)`` (sampled, or the arg-max with ``greedy``)."""
    def act(params, key, ps, state, obs, cond):
        logits, _ = net.apply(params, obs, cond)
        a = sampling.first_argmax(logits, -1) if greedy else sampling.categorical(key, logits)
        return a.astype(jnp.int32), ps
    return act


def per_world_policy(net, tile: int = 16) -> Act:
    """A :class:`~moec_jax.nets.networks.Policy` where world i acts with head ``index[i]`` of a stack:
    ``params = {"backbone": ..., "heads": leaves [K, ...], "index": i32 [N]}`` (every index in
    ``[0, K)``); per-world keys ``[N, 2]`` (see :func:`rollout`).  The heads are applied per tile of
    ``tile`` worlds (``routing.apply_grouped``), so a head shared by many worlds is read once per tile."""
    def act(params, key, ps, state, obs, cond):
        z_o, z_g = net.features(params["backbone"], obs, cond)
        logits, _ = apply_grouped(lambda h, x: net.apply_head(h, *x), params["heads"], params["index"],
                                  (z_o, z_g, obs.action_mask), tile)
        return jax.vmap(sampling.categorical)(key, logits).astype(jnp.int32), ps
    return act


def random_policy(params, key, ps, state, obs, cond):
    """Uniform over the valid actions of each world (``obs.action_mask``); one key per world."""
    n = obs.action_mask.shape[0]
    logits = jnp.where(obs.action_mask, 0.0, -jnp.inf)
    a = jax.vmap(sampling.categorical)(jax.random.split(key, n), logits)
    return a.astype(jnp.int32), ps


# --------------------------------------------------------------------------- host-side driver
def run_episodes(step_chunk: Callable, carry, key: jax.Array, horizon: int, chunk: int,
                 progress=None, key_of=None, on_chunk: Callable | None = None, stop: Callable | None = None):
    """The host side of every evaluation: call a jitted ``step_chunk(key, carry)`` (``chunk`` steps
    each) until every world is done (``carry.done`` all true) or ``horizon`` steps have run.

    ``key_of(key, i)`` derives chunk ``i``'s key (default ``fold_in(key, i)``); ``progress``: a
    callable taking steps done.  With ``on_chunk``, ``step_chunk`` returns ``(carry, aux)`` (e.g. the
    controller scan's trace) and ``on_chunk(carry, aux)`` sees every chunk's (the MoEC evaluation's
    expert-episode bookkeeping).  ``stop(carry)``: also end after a chunk where it is true (the subgoal-start
    snapshots, ``Pipeline.subgoal_starts``)."""
    key_of = key_of or jax.random.fold_in
    done = 0
    for i in range(-(-horizon // chunk)):
        out = step_chunk(key_of(key, i), carry)
        if on_chunk is not None:
            carry, aux = out
            on_chunk(carry, aux)
        else:
            carry = out
        done += chunk
        if progress is not None:
            progress(chunk)
        if bool(np.asarray(carry.done).all()) or (stop is not None and stop(carry)):
            break
    if progress is not None and done < horizon:
        progress(horizon - done)
    return carry


# --------------------------------------------------------------------------- summaries
def task_table(task_names, trials: int, success, steps, max_steps) -> dict:
    """Per task (worlds task-major, ``trials`` each): trials, successes, success rate, mean steps
    when solved and the step limit."""
    succ = np.asarray(success).reshape(len(task_names), trials)
    st = np.asarray(steps).reshape(len(task_names), trials)
    out = {}
    for i, name in enumerate(task_names):
        s = succ[i]
        out[name] = {"group": task_lib.get_task(name).group, "trials": trials, "successes": int(s.sum()),
                     "success_rate": float(s.mean()),
                     "mean_steps_when_solved": float(st[i][s].mean()) if s.any() else None,
                     "max_steps": int(np.asarray(max_steps).reshape(len(task_names), trials)[i, 0])}
    return out


def group_table(per_task: dict) -> dict:
    """Per group: mean and std (across tasks) of success rates, as in Table 1."""
    out = {}
    for g in task_lib.GROUPS:
        rates = [v["success_rate"] for v in per_task.values() if v["group"] == g]
        if rates:
            out[g] = {"tasks": len(rates), "mean": float(np.mean(rates)), "std": float(np.std(rates))}
    return out


def evaluate_tasks(task_names, trials: int, seed: int, sp: StaticEnvParams = StaticEnvParams(),
                   act: Act = random_policy, params=None, chunk: int = 250, progress=None) -> dict:
    """``trials`` seeded worlds per task, one task episode each, under the policy ``act`` (default:
    the random agent) -> ``{"tasks": {name: ...}, "groups": {group: mean / std}}`` (Table 1's shape).
    World ``i`` resets with ``split(PRNGKey(seed), N)[i]``; chunk ``i`` steps with
    ``fold_in(PRNGKey(seed + 1), i * chunk)``.  ``progress``: a callable taking steps done."""
    if trials < 1:
        raise ValueError(f"trials={trials} must be >= 1")
    tasks = [task_lib.get_task(n) for n in task_names]
    world_tasks = [t for t in tasks for _ in range(trials)]
    env_params = task_lib.stack_params([task_lib.task_params(t) for t in world_tasks])
    keys = jax.random.split(jax.random.PRNGKey(seed), len(world_tasks))
    carry = jax.jit(lambda k, p: reset_init(k, p, sp))(keys, env_params)
    step_chunk = jax.jit(lambda k, c: rollout(act, params, k, c, env_params, sp, chunk)[0])
    carry = run_episodes(step_chunk, carry, jax.random.PRNGKey(seed + 1), max(t.max_steps for t in tasks), chunk,
                         progress=progress, key_of=lambda k, i: jax.random.fold_in(k, i * chunk))
    per_task = task_table([t.name for t in tasks], trials, carry.success, carry.steps,
                          np.asarray(env_params.max_steps))
    return {"tasks": per_task, "groups": group_table(per_task)}
