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
    fails when failure detection fires, the world ends, or the horizon is reached.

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
        """One chunk's trace ``[T, N]``; ``success`` / ``done`` ``[N]``: the carry after the chunk."""
        e, p = np.asarray(trace["expert"]), np.asarray(trace["ptr"])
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
            moved = lv & is_open & (ptr != self.ptr)  # moved on (success) or replanned (ptr = -1: failure)
            close(moved, t, ptr > self.ptr)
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


@dataclass
class EpisodeResult:
    """One controller episode of ``N`` worlds (host arrays).  usage ``[N, K + 2]`` steps per
    memory slot, then base head, then macro executor; expert_episodes [(slot, success)], with
    expert_worlds the world of each; carry the final controller carry (None for one copy of a batched
    episode, ``copy``); rows the batch size of each scan chunk (``V x N`` unless the episode was compacted,
    ``Pipeline.episode``)."""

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
                             rows=None if self.rows is None else [r // copies for r in self.rows])
