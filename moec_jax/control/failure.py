"""Failure detection for subgoal execution (paper App. A.3, "explicit failure signals").

The judge (Sec. 3.3, Eq. 8 / Eq. 20) is invoked "only upon explicit failure signals
(e.g., timeouts or repeated no-progress steps)" (App. A.3).  This module produces
those signals inside the jitted controller scan, per world, with static shapes:

* **timeout**: the current subgoal has run for ``budget`` steps, where
  ``budget = base[verb] + per_unit[verb] * remaining`` and ``remaining`` is how much
  of the subgoal's (absolute) count was still missing when it started;
* **no progress**: :func:`envs.tasks.subgoal_measure` has not risen above its best
  value for ``window[verb]`` consecutive steps (any rise resets the window);
* **infeasible**: an explicit signal from the caller, e.g. the macro executor's
  ``INFEASIBLE`` status (:mod:`moec_jax.scripted.macro`), which fails at once.

Per world the caller carries one :class:`FailureTracker` (a small named pytree) and
calls :func:`update` after every environment step.  All functions are pure and
elementwise over any leading batch shape (``row`` is ``[..., 3]``, scalars are
``[...]``); nothing is jitted here.  When a failure fires, the tracker restarts its
counters for the same subgoal (so a world does not fail again on the next step) and
``failures`` counts how often this subgoal has failed.

The failure context C_fail of App. A.3 is (i) the last 16-frame clip, (ii) the
environment state, (iii) the current subgoal.  The world state snapshot and the
clip are kept by the caller (they are large); :class:`FailureContext` holds the
small part the judge needs (subgoal row, inventory, equipment, stations in reach,
step, reason code), built by :func:`make_context`.
"""
from __future__ import annotations

import dataclasses
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import content, observation, tasks as task_lib
from envs.types import EnvState, StaticEnvParams

# Reason codes (i32), in precedence order when several hold on the same step.
REASON_NONE, REASON_INFEASIBLE, REASON_TIMEOUT, REASON_NO_PROGRESS = 0, 1, 2, 3
REASONS = ("none", "infeasible", "timeout", "no_progress")
NUM_VERBS = len(task_lib.VERBS)

# Defaults (not in paper: App. A.3 names the signals, not their thresholds; Table 5 only
# gives the task-level limits 1500 / 12000).  Motor subgoals walk, search and mine, so
# they get hundreds of steps; macro subgoals (craft / smelt / place / equip) are
# executed by the scripted macro executor and need only a few steps per unit (placing
# and picking up stations included).
DEFAULT_BUDGET = {"mine": 400, "collect": 400, "kill": 600, "craft": 60, "smelt": 60, "place": 40, "equip": 20}
DEFAULT_PER_UNIT = {"mine": 150, "collect": 150, "kill": 200, "craft": 4, "smelt": 4, "place": 10, "equip": 0}
DEFAULT_WINDOW = {"mine": 300, "collect": 300, "kill": 400, "craft": 40, "smelt": 40, "place": 30, "equip": 20}


def _verb_table(name: str, values: Mapping[str, int], lo: int) -> np.ndarray:
    unknown = [v for v in values if v not in task_lib.VERB]
    if unknown:
        raise content.unknown_name_error("verb", unknown[0], task_lib.VERBS)
    missing = [v for v in task_lib.VERBS if v not in values]
    if missing:
        raise ValueError(f"FailureConfig.{name} has no value for verb(s) {missing}; give all of {task_lib.VERBS}")
    out = np.zeros((NUM_VERBS,), np.int32)
    for v, x in values.items():
        if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < lo:
            raise ValueError(f"FailureConfig.{name}[{v!r}]={x!r} must be an int >= {lo}")
        out[task_lib.VERB[v]] = int(x)
    return out


@dataclasses.dataclass(frozen=True)
class FailureConfig:
    """Host-side thresholds of failure detection (App. A.3), one value per verb.

    budget: steps a subgoal may run before it times out (``>= 1``);
    per_unit: extra steps per missing unit of the subgoal's count (``>= 0``);
    window: steps without a rise of the subgoal measure that count as no progress (``>= 1``).
    ``overrides`` style: ``FailureConfig(budget={**DEFAULT_BUDGET, "mine": 800})``.
    """

    budget: Mapping[str, int] = dataclasses.field(default_factory=lambda: dict(DEFAULT_BUDGET))
    per_unit: Mapping[str, int] = dataclasses.field(default_factory=lambda: dict(DEFAULT_PER_UNIT))
    window: Mapping[str, int] = dataclasses.field(default_factory=lambda: dict(DEFAULT_WINDOW))

    def __post_init__(self):
        for name, lo in (("budget", 1), ("per_unit", 0), ("window", 1)):  # validate eagerly (NumPy only:
            _verb_table(name, getattr(self, name), lo)                      # constructing one does no device work)

    def __hash__(self):  # hashable despite the mappings, so that it can sit in a static jit argument
        return hash(tuple(tuple(sorted(dict(getattr(self, f)).items())) for f in ("budget", "per_unit", "window")))

    @classmethod
    def uniform(cls, budget: int, window: int, per_unit: int = 0) -> "FailureConfig":
        """The same thresholds for every verb (handy for tests and ablations)."""
        return cls(budget={v: budget for v in task_lib.VERBS}, per_unit={v: per_unit for v in task_lib.VERBS},
                   window={v: window for v in task_lib.VERBS})

    def params(self) -> "FailureParams":
        """The thresholds as a :class:`FailureParams` pytree of ``[NUM_VERBS]`` i32 arrays."""
        return FailureParams(budget=jnp.asarray(_verb_table("budget", self.budget, 1)),
                             per_unit=jnp.asarray(_verb_table("per_unit", self.per_unit, 0)),
                             window=jnp.asarray(_verb_table("window", self.window, 1)))


@struct.dataclass
class FailureParams:
    """Thresholds as arrays (traced, may be closed over or passed to jit).

    budget, per_unit, window: ``[NUM_VERBS]`` i32, indexed by ``envs.tasks.VERB``.
    """

    budget: jax.Array
    per_unit: jax.Array
    window: jax.Array


@struct.dataclass
class FailureTracker:
    """Per-world failure-detection state (all fields ``[...]`` over the batch shape).

    row ``[..., 3]`` i32 the subgoal being tracked (``planner.NOOP_ROW`` = none);
    start_step i32 the step it started (or restarted after a failure); budget i32
    its step budget; elapsed i32 steps since start; best i32 the highest
    :func:`envs.tasks.subgoal_measure` seen since start; since_progress i32 steps
    since ``best`` last rose; failures i32 how often this subgoal has failed.
    """

    row: jax.Array
    start_step: jax.Array
    budget: jax.Array
    elapsed: jax.Array
    best: jax.Array
    since_progress: jax.Array
    failures: jax.Array


def _verb(row: jax.Array) -> jax.Array:
    return jnp.clip(row[..., 0], 0, NUM_VERBS - 1)


def subgoal_budget(cfg: "FailureConfig", row, measure: int = 0) -> int:
    """Host-side: the step budget of subgoal ``row`` ``[3]`` started with ``measure`` of its count
    already there (App. A.3's timeout: ``budget[verb] + per_unit[verb] * missing units``)."""
    v = int(row[0])
    name = task_lib.VERBS[v] if 0 <= v < len(task_lib.VERBS) else None
    if name is None:
        raise ValueError(f"subgoal row {list(row)}: verb id {v} is not one of {list(task_lib.VERBS)}")
    return int(cfg.budget[name]) + int(cfg.per_unit[name]) * max(int(row[2]) - int(measure), 0)


def _budget(row: jax.Array, measure: jax.Array, fp: FailureParams) -> jax.Array:
    v = _verb(row)
    remaining = jnp.maximum(row[..., 2] - measure, 0)
    return fp.budget[v] + fp.per_unit[v] * remaining


def init_tracker(row: jax.Array, measure: jax.Array, step: jax.Array, fp: FailureParams) -> FailureTracker:
    """A tracker that starts subgoal ``row`` ``[..., 3]`` i32 now.

    ``measure`` ``[...]`` i32 is ``tasks.subgoal_measure(state, row)`` at the start,
    ``step`` ``[...]`` i32 the world's step counter.
    """
    row = jnp.asarray(row, jnp.int32)
    measure = jnp.asarray(measure, jnp.int32)
    step = jnp.broadcast_to(jnp.asarray(step, jnp.int32), measure.shape)
    zero = jnp.zeros_like(measure)
    return FailureTracker(row=row, start_step=step, budget=_budget(row, measure, fp), elapsed=zero,
                          best=measure, since_progress=zero, failures=zero)


def update(tracker: FailureTracker, row: jax.Array, measure: jax.Array, step: jax.Array, fp: FailureParams,
           active: jax.Array | None = None, infeasible: jax.Array | None = None):
    """One step of failure detection (App. A.3), after the environment step.

    Args:
      tracker: the world's :class:`FailureTracker`.
      row: ``[..., 3]`` i32 the subgoal now current (a different row than
        ``tracker.row`` restarts the tracker: the subgoal advanced or was replanned).
      measure: ``[...]`` i32 ``tasks.subgoal_measure(state, row)`` on the new state.
      step: ``[...]`` i32 the world's step counter.
      fp: thresholds (:meth:`FailureConfig.params`).
      active: ``[...]`` bool, worlds whose episode is running (default all); inactive
        worlds neither count nor fail.  Padding rows (verb < 0) never fail.
      infeasible: ``[...]`` bool explicit failure signal (e.g. macro ``INFEASIBLE``).

    Returns:
      (tracker, failed ``[...]`` bool, reason ``[...]`` i32 in ``REASON_*``).  A
      completed subgoal (measure >= count) never fails.  After a failure the tracker
      restarts its counters on the same subgoal and increments ``failures``.
    """
    row = jnp.asarray(row, jnp.int32)
    measure = jnp.asarray(measure, jnp.int32)
    step = jnp.broadcast_to(jnp.asarray(step, jnp.int32), measure.shape)
    active = jnp.ones(measure.shape, bool) if active is None else jnp.asarray(active, bool)
    infeasible = jnp.zeros(measure.shape, bool) if infeasible is None else jnp.asarray(infeasible, bool)
    new = (row != tracker.row).any(-1)
    fresh = init_tracker(row, measure, step, fp)
    # Continue the current subgoal.
    elapsed = tracker.elapsed + active.astype(jnp.int32)
    rose = measure > tracker.best
    best = jnp.maximum(tracker.best, measure)
    since = jnp.where(rose, 0, tracker.since_progress + active.astype(jnp.int32))
    v = _verb(row)
    live = active & (row[..., 0] >= 0) & (measure < row[..., 2])
    timeout = elapsed >= tracker.budget
    stalled = since >= fp.window[v]
    reason = jnp.where(infeasible, REASON_INFEASIBLE,
                       jnp.where(timeout, REASON_TIMEOUT, jnp.where(stalled, REASON_NO_PROGRESS, REASON_NONE)))
    # A new subgoal only fails on an explicit signal (its counters start now).
    reason = jnp.where(new, jnp.where(infeasible, REASON_INFEASIBLE, REASON_NONE), reason)
    reason = jnp.where(live, reason, REASON_NONE).astype(jnp.int32)
    failed = reason != REASON_NONE
    cont = FailureTracker(row=row, start_step=tracker.start_step, budget=tracker.budget, elapsed=elapsed,
                          best=best, since_progress=since, failures=tracker.failures)
    restarted = fresh.replace(failures=jnp.where(new, 0, tracker.failures) + 1)
    out = jax.tree.map(lambda f, r, c: _where(failed, r, _where(new, f, c)), fresh, restarted, cont)
    return out, failed, reason


def observe(tracker: FailureTracker, state: EnvState, row: jax.Array, fp: FailureParams,
            active: jax.Array | None = None, infeasible: jax.Array | None = None):
    """:func:`update` for one (unbatched) world, measuring ``row`` on ``state`` itself.

    ``vmap`` it over worlds.  Returns (tracker, failed bool, reason i32, measure i32).
    """
    measure = task_lib.subgoal_measure(state, row)
    tr, failed, reason = update(tracker, row, measure, state.step, fp, active, infeasible)
    return tr, failed, reason, measure


def _where(c, a, b):
    c = jnp.reshape(c, c.shape + (1,) * (a.ndim - c.ndim))
    return jnp.where(c, a, b)


@struct.dataclass
class FailureContext:
    """The small, fixed-shape part of C_fail (App. A.3) that goes to the judge.

    Fields (per world; a batch adds a leading ``[N]``): row ``[3]`` i32 subgoal
    (verb, tag, count); ptr i32 its index in the plan; inventory ``[NUM_ITEMS]`` i32;
    equipped ``[3]`` i32; fuel_credit f32; stations ``[2]`` bool (crafting table,
    furnace within reach); step i32; elapsed i32 steps on the subgoal; measure i32;
    reason i32 (``REASON_*``); failures i32 failures of this subgoal so far.
    """

    row: jax.Array
    ptr: jax.Array
    inventory: jax.Array
    equipped: jax.Array
    fuel_credit: jax.Array
    stations: jax.Array
    step: jax.Array
    elapsed: jax.Array
    measure: jax.Array
    reason: jax.Array
    failures: jax.Array


def make_context(state: EnvState, tracker_before: FailureTracker, row: jax.Array, reason: jax.Array,
                 sp: StaticEnvParams, ptr: jax.Array | int = 0) -> FailureContext:
    """C_fail of one (unbatched) world; ``vmap`` it.  ``tracker_before`` is the tracker
    passed *into* :func:`update` (its elapsed / failures describe the failed attempt)."""
    table, furnace = observation.stations_in_reach(observation.local_window(state.blocks, state.pos, sp), sp)
    return FailureContext(
        row=jnp.asarray(row, jnp.int32), ptr=jnp.asarray(ptr, jnp.int32), inventory=state.inventory,
        equipped=state.equipped, fuel_credit=jnp.asarray(state.fuel_credit, jnp.float32),
        stations=jnp.stack([table, furnace]), step=state.step, elapsed=tracker_before.elapsed + 1,
        measure=task_lib.subgoal_measure(state, row), reason=jnp.asarray(reason, jnp.int32),
        failures=tracker_before.failures)


def empty_context(n: int | None = None) -> FailureContext:
    """An all-zero context (``[n]``-batched when ``n`` is given), e.g. for a scan carry."""
    lead = () if n is None else (n,)
    z = lambda *s, d=jnp.int32: jnp.zeros(lead + s, d)
    return FailureContext(row=z(3), ptr=z(), inventory=z(content.NUM_ITEMS), equipped=z(3),
                          fuel_credit=z(d=jnp.float32), stations=z(2, d=bool), step=z(), elapsed=z(),
                          measure=z(), reason=z(), failures=z())
