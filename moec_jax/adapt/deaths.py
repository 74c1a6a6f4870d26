"""How each world's episode ended in death: what hurt the agent and who was acting (host-side
bookkeeping over the controller's trace, issue #17's "the report shows why").

VoxelCraft hurts the agent three ways (``envs.env.DAMAGE_SOURCES``): falls, lava and hostile mobs.  The
controller's trace carries the damage of every step by source (``hurt`` ``[T, N, 3]``) next to the code of
the head that chose the action (a memory slot, ``BASE`` or ``MACRO``) and the subgoal row.  ``LastSteps``
keeps each world's last ``window`` live steps across chunks, so when an episode is over its final stretch
can be read: the damage by source over it, the head acting on the last live step (the dying step of a world
that died) and the last memory expert that acted in it.

A death's *cause* is the source that dealt the most damage over the window (the last 30 live steps, the dying
one included; ``experiments.analysis.base_deaths`` looks at 31): the stretch that took the agent's last health, not
every point it lost in the episode (damage before the window is not counted).  ``killed_by`` is the source that
dealt the most on the dying step itself.  Ties go to the earlier source in ``DAMAGE_SOURCES``.  A death on
the very last allowed step is counted as ``limit`` by ``evaluation.world_ends`` and gets no record.
"""
from __future__ import annotations

import numpy as np

from envs import content
from envs.env import DAMAGE_SOURCES
from moec_jax.control import controller as C

WINDOW = 30
ACTORS = ("expert", "base", "macro")  # who chose the action on the last live step


class LastSteps:
    """Each world's last ``window`` live steps of a controller trace, fed chunk by chunk (host arrays: ``live``
    bool ``[T, N]``, ``expert`` i32 ``[T, N]``, ``row`` i32 ``[T, N, 3]``, ``hurt`` f32 ``[T, N, 3]``;
    ``Pipeline.episode`` feeds it the full batch's rows, ended worlds not live).

    After the episode, per world: ``damage`` f32 ``[N, 3]`` summed over the window by source, ``final`` f32
    ``[N, 3]`` the last live step's damage (a death's killing step), ``code`` i64 ``[N]`` the head code on the last
    live step (``controller.step``'s ``expert``; ``MACRO`` for a world that never played), ``tag`` i64 ``[N]`` the
    subgoal tag acted on there, ``last_expert`` i64 ``[N]`` the last memory slot that acted in the window (-1:
    none), ``seen`` i64 ``[N]`` the live steps in the window (< ``window`` for short episodes)."""

    def __init__(self, n: int, window: int = WINDOW):
        if window < 1:
            raise ValueError(f"window={window} must be >= 1")
        self.window = window
        self.live = np.zeros((window, n), bool)  # the tail of the trace fed so far (all steps, live or not)
        self.code = np.full((window, n), C.MACRO, np.int64)
        self.tag = np.zeros((window, n), np.int64)
        self.hurt = np.zeros((window, n, len(DAMAGE_SOURCES)), np.float32)
        self.damage = np.zeros((n, len(DAMAGE_SOURCES)), np.float32)
        self.final = np.zeros((n, len(DAMAGE_SOURCES)), np.float32)
        self.last_code = np.full(n, C.MACRO, np.int64)
        self.last_tag = np.zeros(n, np.int64)
        self.last_expert = np.full(n, -1, np.int64)
        self.seen = np.zeros(n, np.int64)

    def feed(self, trace: dict) -> None:
        live = np.asarray(trace["live"], bool)
        code = np.asarray(trace["expert"], np.int64)
        tag = np.asarray(trace["row"])[..., 1].astype(np.int64)
        hurt = np.asarray(trace["hurt"], np.float32)
        W, n = self.window, live.shape[1]
        # This chunk after the tail of the earlier ones: a world's last window of live steps may span both.
        lv, cd = np.concatenate([self.live, live]), np.concatenate([self.code, code])
        tg, ht = np.concatenate([self.tag, tag]), np.concatenate([self.hurt, hurt])
        played = live.any(0)  # the worlds whose last live step may have moved (a live step in this chunk)
        if played.any():
            w = np.nonzero(played)[0]
            # Live steps come first in an episode (a world does not come back once done), so the window of
            # a world's last W live steps is the last W rows up to its last live row, minus the non-live ones.
            last = lv.shape[0] - 1 - np.argmax(lv[::-1, w], axis=0)
            idx = last[None, :] - np.arange(W)[::-1, None]  # [W, w]: rows last - W + 1 .. last
            ok = (idx >= 0) & lv[np.clip(idx, 0, None), w[None, :]]
            rows = np.clip(idx, 0, None)
            self.damage[w] = np.where(ok[..., None], ht[rows, w[None, :]], 0).sum(0)
            self.final[w] = ht[last, w]
            self.last_code[w] = cd[last, w]
            self.last_tag[w] = tg[last, w]
            slots = np.where(ok & (cd[rows, w[None, :]] >= 0), cd[rows, w[None, :]], -1)
            has = (slots >= 0).any(0)
            latest = W - 1 - np.argmax((slots >= 0)[::-1], axis=0)
            self.last_expert[w] = np.where(has, slots[latest, np.arange(w.size)], -1)
            self.seen[w] = ok.sum(0)
        self.live, self.code, self.tag, self.hurt = lv[-W:], cd[-W:], tg[-W:], ht[-W:]

    def rows(self, sl: slice | None = None) -> dict:
        """The per-world arrays (all, or the rows ``sl``): ``damage``, ``final``, ``code``, ``tag``, ``last_expert``,
        ``seen``."""
        sl = slice(None) if sl is None else sl
        return {"damage": self.damage[sl].copy(), "final": self.final[sl].copy(), "code": self.last_code[sl].copy(), "tag": self.last_tag[sl].copy(),
                "last_expert": self.last_expert[sl].copy(), "seen": self.seen[sl].copy()}


def actor(code: int) -> str:
    """``ACTORS`` name of a head code (a memory slot, ``C.BASE`` or ``C.MACRO``)."""
    return "macro" if code == C.MACRO else "base" if code == C.BASE else "expert"


def cause(damage) -> str | None:
    """The source (``DAMAGE_SOURCES``) that dealt the most of ``damage`` f32 ``[3]``; ties to the earlier one;
    None where there was no damage."""
    damage = np.asarray(damage)
    return DAMAGE_SOURCES[int(np.argmax(damage))] if (damage > 0).any() else None


def world_deaths(last: dict, ends: list[str]) -> list[dict | None]:
    """Per world, for the worlds whose episode ``ends`` says ``died``: ``cause`` (most damage over the window),
    ``killed_by`` (most damage on the dying step; either None where there was none, which a death cannot have),
    ``by`` (``ACTORS``, on the dying step), ``slot`` (the memory slot acting then, else -1), ``subgoal`` (the tag
    acted on), ``expert_in_window`` (the last memory slot that acted in the final window, -1: none) and
    ``damage`` (by source over the window, ``DAMAGE_SOURCES``' order); None for the other worlds.  ``last``:
    ``LastSteps.rows`` (a record made before ``final`` was kept has ``killed_by`` None)."""
    if len(ends) != len(last["code"]):
        raise ValueError(f"{len(ends)} world ends for {len(last['code'])} worlds")
    out: list[dict | None] = []
    for w, end in enumerate(ends):
        if end != "died":
            out.append(None)
            continue
        code, dmg = int(last["code"][w]), np.asarray(last["damage"][w], float)
        final = last.get("final")
        out.append({"cause": cause(dmg), "killed_by": None if final is None else cause(final[w]), "by": actor(code), "slot": code if code >= 0 else -1,
                    "subgoal": content.TAG_NAMES[int(last["tag"][w])],
                    "expert_in_window": int(last["last_expert"][w]),
                    "damage": [round(float(x), 3) for x in dmg]})
    return out


def death_counts(deaths: list, keep=None) -> dict:
    """Counts over ``deaths`` (``world_deaths``' list; ``keep`` bool per world: only those): ``died``, ``cause``
    by source, ``by`` actor, ``expert_in_window`` (deaths with a memory expert acting in the final window) and
    ``expert_subgoal`` (deaths on an expert's step, by the subgoal tag it served, with their causes)."""
    rows = [d for i, d in enumerate(deaths) if d is not None and (keep is None or keep[i])]
    on_expert = {}
    for d in rows:
        if d["by"] == "expert":
            c = on_expert.setdefault(d["subgoal"], {s: 0 for s in DAMAGE_SOURCES})
            if d["cause"] is not None:
                c[d["cause"]] += 1
    return {"died": len(rows),
            "cause": {s: sum(d["cause"] == s for d in rows) for s in DAMAGE_SOURCES},
            "by": {a: sum(d["by"] == a for d in rows) for a in ACTORS},
            "expert_in_window": sum(d["expert_in_window"] >= 0 for d in rows),
            "expert_subgoal": dict(sorted(on_expert.items()))}
