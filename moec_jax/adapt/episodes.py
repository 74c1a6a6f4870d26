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
    fails when failure detection fires, the world ends, or the horizon is reached."""

    def __init__(self, n: int):
        self.open = [None] * n  # (slot, ptr) of the running expert episode
        self.closed_key = [None] * n  # (slot, ptr) closed by a failure: not re-opened
        self.episodes: list[tuple[int, bool]] = []

    def feed(self, trace: dict, success: np.ndarray, done: np.ndarray) -> None:
        """One chunk's trace ``[T, N]``; ``success`` / ``done`` ``[N]``: the carry after the chunk."""
        e, p = np.asarray(trace["expert"]), np.asarray(trace["ptr"])
        f, live = np.asarray(trace["failed"]), np.asarray(trace["live"])
        for w in range(e.shape[1]):
            for t in np.nonzero(live[:, w])[0]:
                self._step(w, int(e[t, w]), int(p[t, w]), bool(f[t, w]))
            if done[w] and self.open[w] is not None:  # the world ended in this chunk (maybe on its last step)
                self._close(w, bool(success[w]))

    def _step(self, w, code, ptr, failed):
        cur = self.open[w]
        if cur is not None and ptr != cur[1]:
            self._close(w, ptr > cur[1])  # moved on (success) or replanned (ptr = -1: failure)
            cur = None
        if cur is not None and code != cur[0] and code != C.MACRO:
            # Same subgoal, new decision: the world had been waiting for routing (more than max_routes
            # started on one step) and ran on its previous decision until now.
            self.open[w] = cur = (code, ptr) if code >= 0 else None
        if cur is None and code >= 0 and ptr >= 0 and (code, ptr) != self.closed_key[w]:
            self.open[w] = cur = (code, ptr)
        if cur is not None and failed:
            self.closed_key[w] = cur
            self._close(w, False)

    def _close(self, w, ok):
        self.episodes.append((self.open[w][0], bool(ok)))
        self.open[w] = None

    def finish(self) -> list[tuple[int, bool]]:
        for w in range(len(self.open)):
            if self.open[w] is not None:
                self._close(w, False)
        return self.episodes


@dataclass
class EpisodeResult:
    """One controller episode of ``N`` worlds (host arrays).  usage ``[N, K + 2]`` steps per
    memory slot, then base head, then macro executor; expert_episodes [(slot, success)]."""

    success: np.ndarray
    steps: np.ndarray
    ret: np.ndarray
    failures: np.ndarray
    planning: np.ndarray
    control: np.ndarray
    usage: np.ndarray
    expert_episodes: list
    env_steps: int
    carry: C.ControllerCarry
