"""DAgger for the base controller (Ross et al., 2011): the learner acts, the privileged teacher labels.

The base controller executes a plan the way the MoEC controller does: the learned head acts on
motor subgoals (mine / collect / kill) and the macro executor on the rest.  Behaviour cloning on
the teacher's own trajectories only shows the learner states the teacher visits; DAgger rolls the
*learner* and asks the teacher, at every state the learner reaches, what it would do there.

The teacher's internal carry (:class:`~moec_jax.scripted.teacher.TeacherState`: plan pointer,
target, exploration goal, stuck counters, macro state) is **rolled alongside** the learner:
every step the teacher updates its carry from the learner's world state (:func:`relabel`), so its
label is what it would do from there, given what it already decided (its current target).  A carry
can also be **derived** from a bare world state (:func:`teacher_carry`: pointer at the first
subgoal that does not hold, no target yet, so the teacher searches afresh), which is what a
mid-episode start or a test needs.

``beta`` mixes in the teacher's own action (DAgger's beta_i: 1 = pure teacher demonstrations,
0 = pure learner); the action that is executed is the teacher's wherever the macro executor is in
charge (those steps are not recorded).  Everything is pure; the caller jits.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import env as env_lib
from envs import tasks as task_lib
from envs.types import EnvState, StaticEnvParams
from moec_jax.rl import rollout as rollout_lib
from moec_jax.rl import sampling
from moec_jax.scripted import macro as macro_lib, planner
from moec_jax.scripted import teacher as teacher_lib
from moec_jax.scripted.plans import advance_pointer


@struct.dataclass
class DaggerState:
    """Policy state of :func:`dagger_policy` for ``N`` worlds.

    teacher: the teachers' :class:`TeacherState` ``[N]`` rolled alongside the learner; label
    ``[N]`` i32 the teacher's action at the state the last action was chosen in; row ``[N, 3]``
    i32 the subgoal being executed there; learner_turn ``[N]`` bool the head (not the macro
    executor) was in charge; entropy ``[N]`` f32 the learner's policy entropy (nats) there;
    took_learner ``[N]`` bool the executed action was the learner's.
    """

    teacher: teacher_lib.TeacherState
    label: jax.Array
    row: jax.Array
    learner_turn: jax.Array
    entropy: jax.Array
    took_learner: jax.Array


def teacher_carry(plan: jax.Array, plan_len: jax.Array, state: EnvState) -> teacher_lib.TeacherState:
    """The teacher's carry derived from one world state alone: the plan ``[P, 3]``, the pointer
    at its first subgoal that does not hold in ``state``, no target (the next step searches)."""
    ts = teacher_lib.init_teacher(plan, plan_len, state)
    return ts.replace(ptr=advance_pointer(ts.plan, ts.ptr, ts.plan_len, state))


def relabel(key: jax.Array, ts: teacher_lib.TeacherState, state: EnvState, sp: StaticEnvParams,
            max_searches: int = 8, radius: int | None = None):
    """The teacher's labels at the learner's states ``state [N]``: ``(action [N] i32, carry, row
    [N, 3] i32, learner_turn [N] bool)``.  ``row`` is the subgoal the label is for and
    ``learner_turn`` says the head is in charge there (a motor subgoal with an idle macro
    executor); elsewhere the label is the macro executor's action.  ``radius``: the local teacher's
    search radius (``teacher.search_block``; None: the whole grid)."""
    learner_turn_prev = ~jax.vmap(macro_lib.busy)(ts.macro)
    action, new = teacher_lib.teacher_step_batch(key, ts, state, sp, max_searches, radius)
    rows = jax.vmap(teacher_lib.current_row)(new)
    turn = jax.vmap(macro_lib.is_motor)(rows) & learner_turn_prev
    return action, new, rows, turn


def init_state(plans: jax.Array, plan_lens: jax.Array, state: EnvState) -> DaggerState:
    """Policy state for worlds ``state [N]`` starting plans ``[N, P, 3]``."""
    n = plan_lens.shape[0]
    return DaggerState(teacher=jax.vmap(teacher_lib.init_teacher)(plans, plan_lens, state),
                       label=jnp.zeros((n,), jnp.int32), row=jnp.zeros((n, 3), jnp.int32),
                       learner_turn=jnp.zeros((n,), bool), entropy=jnp.zeros((n,), jnp.float32),
                       took_learner=jnp.zeros((n,), bool))


def masked_entropy(logits: jax.Array) -> jax.Array:
    """``[...]`` f32 entropy (nats) of ``softmax(logits)`` over the last axis; masked actions
    (logit ``-inf`` or very negative) contribute nothing."""
    logp = jax.nn.log_softmax(logits, -1)
    p = jnp.exp(logp)
    return -jnp.sum(jnp.where(p > 0, p * logp, 0.0), -1)


def dagger_policy(net, sp: StaticEnvParams, beta: float = 0.0, max_searches: int = 8, greedy: bool = False,
                  radius: int | None = None):
    """A :mod:`moec_jax.rl.rollout` policy function: the learner ``net`` (a
    :class:`~moec_jax.nets.networks.Policy`, params ``{"backbone", "head"}``) acts on motor subgoals,
    the teacher's macro executor elsewhere; with probability ``beta`` (per world and step) the
    teacher's action is executed instead of the learner's.  Its state is a :class:`DaggerState`;
    ``radius``: the labelling teacher's search radius (None: the whole grid)."""
    def act(params, key, ps: DaggerState, state, obs, cond):
        k_t, k_l, k_b = jax.random.split(key, 3)
        label, ts, rows, turn = relabel(k_t, ps.teacher, state, sp, max_searches, radius)
        logits, _ = net.apply(params, obs, rows)
        learner = sampling.first_argmax(logits, -1) if greedy else sampling.categorical(k_l, logits)
        take = turn & (jax.random.uniform(k_b, turn.shape) >= beta)
        action = jnp.where(take, learner, label).astype(jnp.int32)
        return action, DaggerState(teacher=ts, label=label, row=rows, learner_turn=turn,
                                   entropy=masked_entropy(logits), took_learner=take)
    return act


def record(c: rollout_lib.RolloutCarry, action, ps: DaggerState, live):
    """Trace of :func:`moec_jax.rl.rollout.rollout` for DAgger: the observation the action was chosen
    from, the teacher's label, the subgoal row, ``keep`` (a live step with the head in charge: the
    transitions to aggregate) and the learner's entropy there."""
    return {"obs": c.obs, "label": ps.label, "row": ps.row, "keep": live & ps.learner_turn,
            "entropy": ps.entropy, "took_learner": ps.took_learner}


def init_rollout(keys: jax.Array, params, plans: jax.Array, plan_lens: jax.Array,
                 sp: StaticEnvParams) -> rollout_lib.RolloutCarry:
    """Reset ``N`` worlds for task episodes with the DAgger state as ``carry.policy``."""
    state, first = jax.vmap(lambda k, p: env_lib.reset(k, p, sp))(keys, params)
    return rollout_lib.rollout_init(state, first.observation, policy_state=init_state(plans, plan_lens, state))


def plan_policy(net, sp: StaticEnvParams, greedy: bool = False):
    """The base controller on its own (no teacher): the head ``net`` acts on motor subgoals, the
    macro executor on the rest, the plan pointer moves past subgoals that hold.  Its state is a
    :class:`DaggerState` whose ``teacher`` field only keeps the plan, pointer and macro state
    (``label`` = the executed action), so :func:`record` traces it the same way."""
    def act(params, key, ps: DaggerState, state, obs, cond):
        ts = ps.teacher
        ts = ts.replace(ptr=jax.vmap(advance_pointer)(ts.plan, ts.ptr, ts.plan_len, state))
        rows = jax.vmap(teacher_lib.current_row)(ts)
        m_act, m_state, _ = jax.vmap(lambda s, r, m: macro_lib.macro_step(s, r, m, sp))(state, rows, ts.macro)
        turn = jax.vmap(macro_lib.is_motor)(rows) & ~jax.vmap(macro_lib.busy)(ts.macro)
        logits, _ = net.apply(params, obs, rows)
        learner = sampling.first_argmax(logits, -1) if greedy else sampling.categorical(key, logits)
        action = jnp.where(turn, learner, m_act).astype(jnp.int32)
        macro = jax.tree.map(lambda a, b: jnp.where(turn.reshape((-1,) + (1,) * (a.ndim - 1)), b, a), m_state, ts.macro)
        return action, DaggerState(teacher=ts.replace(macro=macro), label=action, row=rows, learner_turn=turn,
                                   entropy=masked_entropy(logits), took_learner=turn)
    return act


def teacher_plan_policy(sp: StaticEnvParams, max_searches: int = 8):
    """The scripted teacher with a :class:`DaggerState` (for tracing it like :func:`plan_policy`)."""
    def act(params, key, ps: DaggerState, state, obs, cond):
        label, ts, rows, turn = relabel(key, ps.teacher, state, sp, max_searches)
        return label, DaggerState(teacher=ts, label=label, row=rows, learner_turn=turn,
                                  entropy=jnp.zeros(turn.shape, jnp.float32), took_learner=jnp.zeros_like(turn))
    return act


def task_worlds(trials: int, step_cap: int, names=None):
    """(task names per world, EnvParams [N], plans [N, P, 3], plan lengths [N]) for ``trials``
    worlds per task (task-major), each capped at ``min(task limit, step_cap)`` steps."""
    names = names or [t.name for t in task_lib.tasks_in("all")]
    plans = {n: planner.plan_array(planner.plan_task(n)) for n in names}
    world = [n for n in names for _ in range(trials)]
    params = task_lib.stack_params([task_lib.task_params(n).replace(
        max_steps=jnp.int32(min(task_lib.get_task(n).max_steps, step_cap))) for n in world])
    rows = jnp.asarray(np.stack([plans[n][0] for n in world]))
    lens = jnp.asarray([plans[n][1] for n in world], jnp.int32)
    return world, params, rows, lens
