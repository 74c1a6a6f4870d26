"""Expert episodes: the stretches of a controller trace in which one memory expert ran one
subgoal (host-side bookkeeping over the scan's trace), and the result of one controller episode."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from moec_jax.control import controller as C


class SegmentTracker:
    """Host-side: cuts each world's trace into *expert episodes*, the stretches in which one
    memory expert ran one subgoal (from its routing to the subgoal's end).  An episode
    succeeds when the plan pointer moves past the subgoal (or the task succeeds on it) and
    fails when failure detection fires, the world ends, or the horizon is reached.  Whether the
    pointer moved past it is read off ``ptr_acted`` (the subgoal a step acted on, before the judge's
    replan), not ``ptr``: a subgoal completed on the step before the judge replans its successor is a
    success (with ``ptr`` it read as a failure: ``ptr`` is -1 on a replanning step).

    Vectorised over worlds (issue #18): one pass of array operations per trace step, instead of a
    Python step per world and step; the episodes come out in the order of the per-world reading
    (world by world within a chunk), which the FIFO of each expert's stats depends on.  Per world:
    ``slot`` / ``ptr`` of the running episode (-1: none) and the ``(slot, ptr)`` a failure closed
    (not re-opened: the judge keeps C_fail and the subgoal goes on under the same decision)."""

    def __init__(self, n: int):
        self.slot = np.full(n, -1, np.int64)
        self.ptr = np.full(n, -1, np.int64)
        self.closed_slot = np.full(n, -1, np.int64)
        self.closed_ptr = np.full(n, -2, np.int64)
        self.episodes: list[tuple[int, bool]] = []
        self.worlds: list[int] = []  # the world of each episode

    def feed(self, trace: dict, success: np.ndarray, done: np.ndarray) -> None:
        """One chunk's trace ``[T, N]`` (``expert``, ``ptr``, ``ptr_acted``, ``failed``, ``live``);
        ``success`` / ``done`` ``[N]``: the carry after the chunk."""
        e, p, a = np.asarray(trace["expert"]), np.asarray(trace["ptr"]), np.asarray(trace["ptr_acted"])
        f, live = np.asarray(trace["failed"]), np.asarray(trace["live"])
        T = e.shape[0]
        closed = []  # (world, step, slot, ok)

        def close(mask, t, ok):
            w = np.nonzero(mask)[0]
            closed.append((w, np.full(w.size, t), self.slot[w].copy(), np.broadcast_to(ok, mask.shape)[w].copy()))
            self.slot[w] = -1
            self.ptr[w] = -1

        for t in range(T):
            code, ptr, lv = e[t], p[t], live[t]
            is_open = self.slot >= 0
            # Moved on (success: this step acted on a later subgoal) or replanned while on it (failure).
            moved = lv & is_open & (ptr != self.ptr)
            close(moved, t, a[t] > self.ptr)
            is_open = self.slot >= 0
            # Same subgoal, new decision: the world had been waiting for routing (more than max_routes
            # started on one step) and ran on its previous decision until now.
            switch = lv & is_open & (code != self.slot) & (code != C.MACRO)
            self.slot = np.where(switch, np.where(code >= 0, code, -1), self.slot)
            self.ptr = np.where(switch & (code >= 0), ptr, np.where(switch, -1, self.ptr))
            start = (lv & (self.slot < 0) & (code >= 0) & (ptr >= 0)
                     & ~((code == self.closed_slot) & (ptr == self.closed_ptr)))
            self.slot = np.where(start, code, self.slot)
            self.ptr = np.where(start, ptr, self.ptr)
            fail = lv & (self.slot >= 0) & np.asarray(f[t], bool)
            self.closed_slot = np.where(fail, self.slot, self.closed_slot)
            self.closed_ptr = np.where(fail, self.ptr, self.closed_ptr)
            close(fail, t, False)
        close(np.asarray(done, bool) & (self.slot >= 0), T, np.asarray(success, bool))  # ended in this chunk
        self._append(closed)

    def _append(self, closed) -> None:
        if not closed:
            return
        w, t, slot, ok = (np.concatenate(x) for x in zip(*closed))
        order = np.lexsort((t, w))  # world by world, in time
        self.episodes += [(int(s), bool(k)) for s, k in zip(slot[order], ok[order])]
        self.worlds += [int(x) for x in w[order]]

    def finish(self) -> list[tuple[int, bool]]:
        w = np.nonzero(self.slot >= 0)[0]
        self.episodes += [(int(s), False) for s in self.slot[w]]
        self.worlds += [int(x) for x in w]
        self.slot[w] = -1
        return self.episodes


class SubgoalFrom:
    """Host-side: the fate of one subgoal per world from one step on, read off the controller trace
    (``on_trace`` of ``Pipeline.episode``), to pair two evaluations of the same worlds at the step where
    they part (issue #17's counterfactual of an expert).

    With ``starts=None`` it finds each world's *first expert step* t0 (the first live step whose code is a
    memory slot) and records that ``slot`` and the subgoal it acted on, p0 = the trace's ``ptr_acted``
    there.  With ``starts=(t0, p0)`` (int ``[N]`` each; t0 = -1: none) it follows those subgoals instead,
    e.g. in the base controller's episode of the same worlds, and records the subgoal that episode acted on
    at t0 (``seen``; -3 where the world was not live at t0): ``agree = seen == p0`` where both episodes
    reached t0 on the same subgoal (the base plays the same resets and action noise, so the two are the
    same episode up to t0).

    A followed subgoal *resolves* at the first live step t >= t0 at which either the step acted on a later
    subgoal (``ptr_acted > p0``, t > t0: completed by step t - 1, ``steps = t - t0``) or the judge replanned
    while it was p0 (``ptr == -1``: failed, ``steps = t - t0 + 1``).  ``finish(success)`` resolves the rest
    by the task's outcome (an episode that ended on the subgoal completed it only if it solved the task;
    ``steps``: those played from t0 on).  ``ok`` bool ``[N]`` and ``steps`` int ``[N]`` are meaningful
    where ``t0 >= 0``; so are ``health`` and ``height`` ``[N]``, the trace's at the resolving step (the
    state acted in there: after a completed subgoal, the state it left), or at the last live step."""

    KEYS = ("expert", "ptr", "ptr_acted", "live", "health", "height")  # the trace fields it reads

    def __init__(self, n: int, starts: tuple | None = None):
        self.discover = starts is None
        self.t0 = np.full(n, -1, np.int64) if starts is None else np.asarray(starts[0], np.int64).copy()
        self.p0 = np.full(n, -1, np.int64) if starts is None else np.asarray(starts[1], np.int64).copy()
        self.slot = np.full(n, -1, np.int64)
        self.seen = np.full(n, -3, np.int64)
        self.ok = np.zeros(n, bool)
        self.steps = np.zeros(n, np.int64)
        self.resolved = np.zeros(n, bool)
        self.last_live = np.full(n, -1, np.int64)  # the last step each world played
        self.health = np.zeros(n, np.float32)
        self.height = np.zeros(n, np.int64)
        self._last = (np.zeros(n, np.float32), np.zeros(n, np.int64))  # health, height at the last live step
        self.t = 0  # steps fed so far

    def add_starts(self, t0, p0) -> None:
        """Follow mode, fed in lockstep with the episode that finds the starts (batched copies): take the starts
        found so far.  A world's start may be added (before its step is fed), never changed."""
        if self.discover:
            raise ValueError("add_starts is for a SubgoalFrom that follows starts, not one that finds them")
        t0, p0 = np.asarray(t0, np.int64), np.asarray(p0, np.int64)
        had = self.t0 >= 0
        changed = had & ((t0 != self.t0) | (p0 != self.p0))
        late = ~had & (t0 >= 0) & (t0 < self.t)
        if changed.any() or late.any():
            raise ValueError(f"starts changed in worlds {np.nonzero(changed)[0].tolist()} or were added for steps "
                             f"already fed in worlds {np.nonzero(late)[0].tolist()}")
        self.t0, self.p0 = t0.copy(), p0.copy()

    @property
    def agree(self) -> np.ndarray:
        """bool ``[N]``: the world has a start and reached it live on subgoal p0."""
        return (self.t0 >= 0) & (self.seen == self.p0)

    def feed(self, trace: dict) -> None:
        """One chunk's trace ``[T, N]`` (``expert``, ``ptr``, ``ptr_acted``, ``live``, ``health``, ``height``)."""
        e, p = np.asarray(trace["expert"]), np.asarray(trace["ptr"])
        a, live = np.asarray(trace["ptr_acted"]), np.asarray(trace["live"], bool)
        hp, ht = np.asarray(trace["health"]), np.asarray(trace["height"])
        for t in range(e.shape[0]):
            g = self.t + t
            if self.discover:
                first = (self.t0 < 0) & live[t] & (e[t] >= 0)
                self.t0 = np.where(first, g, self.t0)
                self.p0 = np.where(first, a[t], self.p0)
                self.slot = np.where(first, e[t], self.slot)
            self.seen = np.where((self.t0 == g) & live[t], a[t], self.seen)
            active = (self.t0 >= 0) & (g >= self.t0) & live[t] & ~self.resolved
            done = active & (g > self.t0) & (a[t] > self.p0)
            self.ok |= done
            self.steps = np.where(done, g - self.t0, self.steps)
            failed = active & ~done & (a[t] == self.p0) & (p[t] < 0)
            self.steps = np.where(failed, g - self.t0 + 1, self.steps)
            self.resolved |= done | failed
            self.health = np.where(done | failed, hp[t], self.health)
            self.height = np.where(done | failed, ht[t], self.height)
            self.last_live = np.where(live[t], g, self.last_live)
            self._last = (np.where(live[t], hp[t], self._last[0]), np.where(live[t], ht[t], self._last[1]))
        self.t += e.shape[0]

    def finish(self, success) -> None:
        """Resolve the subgoals still open at the episode's end by the task's outcome ``success`` ``[N]``."""
        rest = (self.t0 >= 0) & ~self.resolved
        self.ok = np.where(rest, np.asarray(success, bool), self.ok)
        self.steps = np.where(rest, np.maximum(self.last_live - self.t0 + 1, 0), self.steps)
        self.health = np.where(rest, self._last[0], self.health)
        self.height = np.where(rest, self._last[1], self.height)
        self.resolved |= rest


@dataclass
class EpisodeResult:
    """One controller episode of ``N`` worlds (host arrays).  usage ``[N, K + 2]`` steps per
    memory slot, then base head, then macro executor; expert_episodes [(slot, success)], with
    expert_worlds the world of each; carry the final controller carry (None for one copy of a batched
    episode, ``copy``); rows the batch size of each scan chunk (``V x N`` unless the episode was compacted,
    ``Pipeline.episode``); last the damage by source and the acting head over each world's last live steps
    (``deaths.LastSteps.rows``, what ``deaths.world_deaths`` reads)."""

    success: np.ndarray
    steps: np.ndarray
    ret: np.ndarray
    failures: np.ndarray
    planning: np.ndarray
    control: np.ndarray
    usage: np.ndarray
    expert_episodes: list
    env_steps: int
    carry: C.ControllerCarry | None
    expert_worlds: list | None = None
    rows: list | None = None
    last: dict | None = None  # each world's final stretch (``deaths.LastSteps.rows``)
    world_hash: list | None = None  # each row's world at its reset (``starts.world_hashes``)

    def copy(self, v: int, copies: int) -> "EpisodeResult":
        """Copy ``v`` of an episode of ``copies`` copies of ``N / copies`` worlds
        (``controller.ControllerSpec.copies``): its rows, its expert episodes in their order, world
        indices within the copy; no carry (the per-slot context sums and failure buffer are shared)."""
        n = self.success.shape[0] // copies
        rows = slice(v * n, (v + 1) * n)
        mine = [i for i, w in enumerate(self.expert_worlds) if w // n == v]
        steps = self.steps[rows]
        return EpisodeResult(success=self.success[rows], steps=steps, ret=self.ret[rows], failures=self.failures[rows],
                             planning=self.planning[rows], control=self.control[rows], usage=self.usage[rows],
                             expert_episodes=[self.expert_episodes[i] for i in mine], env_steps=int(steps.sum()),
                             carry=None, expert_worlds=[self.expert_worlds[i] - v * n for i in mine],
                             rows=None if self.rows is None else [r // copies for r in self.rows],
                             last=None if self.last is None else {k: x[rows] for k, x in self.last.items()},
                             world_hash=None if self.world_hash is None else self.world_hash[rows])
