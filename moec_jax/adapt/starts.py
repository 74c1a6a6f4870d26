"""Start states of a new expert drawn from its failure's context (issue #43; ours, not the paper's).

Sec. 3.3 trains a new head from the failure point C_fail.  A head so trained learns C_fail's *world*; routing
sends it to the *start* of its subgoal (where its key z was taken) in new worlds of the same context.  So with
``ppo_starts="subgoal_start"`` a head's PPO worlds and its own-context check start where it will act: fresh worlds
of the failing world's task and context (its EnvParams: biome, time of day, inventory, rates), each with a new
reset key, played by the current controller until the failing subgoal starts, and snapshot at that routing step
(``Pipeline.subgoal_starts``; ``ControllerCarry.start_state``).

This module holds the host-side bookkeeping: which generated worlds go to the held-out check and which to the
PPO bank (disjoint), and how a bank is laid out over the PPO worlds (``SubgoalEnv``'s bank ``[N, S]``)."""
from __future__ import annotations

import hashlib

import numpy as np


def split_starts(reached, context, n_contexts: int, own_copies: int, bank: int) -> list[dict]:
    """Per context, which generated worlds (indices into ``reached``) serve which purpose.

    reached: bool ``[T]``, a generated world reached its subgoal's start; context: i32 ``[T]`` its context
    (0 ... n_contexts - 1); own_copies: worlds per held-out set; bank: PPO start worlds wanted (0: none).

    The first ``own_copies`` worlds that reached the start are the ``decide_start`` set, the next ``own_copies``
    the ``start`` (report) set, the rest the PPO bank: three disjoint sets of worlds.  With fewer worlds than
    that, the held-out sets keep two thirds of them (each set cycling its worlds) and the bank the rest; a bank
    with no world of its own is empty (``bank`` entries ``[]``: the head trains on C_fail alone).  A context
    with no world that reached the start gets empty lists (its check falls back to copies of C_fail).

    Returns per context {"decide_start": [own_copies], "start": [own_copies], "bank": [<= bank], "reached": int}.
    """
    reached, context = np.asarray(reached, bool), np.asarray(context)
    out = []
    for j in range(n_contexts):
        hits = np.flatnonzero(reached & (context == j))
        h = hits.size
        if h == 0:
            out.append({"decide_start": [], "start": [], "bank": [], "reached": 0})
            continue
        need = 2 * own_copies + (1 if bank else 0)
        held_n = 2 * own_copies if h >= need else max(1, (2 * h) // 3) if bank else h
        held, rest = hits[:held_n], hits[held_n:]
        half = max(1, held_n // 2)
        dec, rep = held[:half], held[half:] if held_n > 1 else held
        out.append({"decide_start": [int(dec[i % dec.size]) for i in range(own_copies)],
                    "start": [int(rep[i % rep.size]) for i in range(own_copies)],
                    "bank": [int(x) for x in rest[:bank]] if bank else [], "reached": int(h)})
    return out


def bank_layout(envs: int, cfail_envs: int, slots: int, bank_size: int) -> np.ndarray:
    """i32 ``[envs, slots]``: which start each PPO world's episodes begin from, ``-1`` for C_fail and ``b`` for
    bank entry b of ``bank_size``.  The first ``cfail_envs`` worlds restart at C_fail every episode (Sec. 3.3);
    bank world i's episode e starts from entry ``(i + e * (envs - cfail_envs)) % bank_size``, so the bank's
    entries are spread over the first episodes of all its worlds before any repeats.  An empty bank: C_fail."""
    out = np.full((envs, slots), -1, np.int32)
    e_b = envs - cfail_envs
    if bank_size and e_b:
        i, e = np.meshgrid(np.arange(e_b), np.arange(slots), indexing="ij")
        out[cfail_envs:] = (i + e * e_b) % bank_size
    return out


def distinct_seen(layout: np.ndarray, draws: np.ndarray) -> int:
    """Distinct start worlds a head's PPO episodes began from: ``layout`` ``[E, S]`` (``bank_layout``), ``draws``
    i32 ``[E]`` episodes begun per world (``SubgoalCarry.draws``; world i began from slots ``0 ... min(draws_i,
    S) - 1``, then cycled).  C_fail (``-1``) counts as one world."""
    seen = set()
    for i in range(layout.shape[0]):
        seen.update(int(x) for x in layout[i, :min(int(draws[i]), layout.shape[1])])
    return len(seen)


def trail_starts(bank, ok, at, end) -> list[tuple[int, int]]:
    """The reverse-curriculum starts of one head (``adapt.ppo_trail_slots``; ours): states part-way along the
    controller's own successful segments from the subgoal's start, in its bank worlds only (so they stay disjoint
    from the held-out check's worlds).

    bank: the head's PPO bank worlds (indices into the generation, ``split_starts``); ok bool ``[T]`` a world's
    subgoal was done after its start, at step end i32 ``[T]``; at i32 ``[T, K]`` its trail ring's step counters
    (-1: empty; ``Pipeline.subgoal_starts``' ``trail``).  -> ``(world, ring slot)`` pairs, nearest to the success
    first (steps ``end - at`` ascending; ties by world, then slot)."""
    ok, at, end = np.asarray(ok, bool), np.asarray(at), np.asarray(end)
    out = [(int(end[t] - at[t, k]), int(t), int(k)) for t in bank if ok[t]
           for k in range(at.shape[1]) if 0 <= at[t, k] < end[t]]
    return [(t, k) for _, t, k in sorted(out)]


def trail_layout(layout: np.ndarray, cfail_envs: int, trail_slots: int, trail_size: int, offset: int) -> np.ndarray:
    """``layout`` (``bank_layout`` ``[E, S]``) with each bank world's first ``trail_slots`` slots on trail starts
    (entries ``offset ... offset + trail_size - 1``, nearest to the success first, ``trail_starts``): the sorted
    trail is cut into ``trail_slots`` runs of about equal length, and slot t of bank world i takes entry
    ``i % len(run_t)`` of run t, so a world's episodes go from near the success, farther back, to the subgoal's
    start, and round again.  Slots whose run is empty (fewer trail starts than slots, or none) keep their
    subgoal-start entry.  -> a new i32 ``[E, S]``."""
    out = np.array(layout, np.int32)
    if not trail_size or not trail_slots:
        return out
    for t, run in enumerate(np.array_split(np.arange(trail_size), trail_slots)):
        if run.size:
            i = np.arange(out.shape[0] - cfail_envs)
            out[cfail_envs:, t] = offset + run[i % run.size]
    return out


def world_hashes(blocks) -> list[str]:
    """The identity of each world at its reset: the first 16 hex digits of the SHA-1 of its block grid (u8
    ``[N, X, Y, Z]``, host or device; terrain, ores and caves come from the world's reset key and params alone).
    -> N strings.  What the run records for every subgoal-start world and evaluation world (issue #43)."""
    b = np.ascontiguousarray(np.asarray(blocks))
    return [hashlib.sha1(b[i].tobytes()).hexdigest()[:16] for i in range(b.shape[0])]


def start_overlaps(heads, evaluation_hashes) -> dict:
    """Are a run's start worlds disjoint?  heads: each trained head's ``start_worlds["hashes"]`` ({"bank",
    "start", "decide_start"}: lists of ``world_hashes``); evaluation_hashes: the world hashes of every evaluation.
    -> {"heads": heads checked, "bank_held": heads whose PPO bank shares a world with its held-out sets,
    "decide_report": heads whose decision and report sets share one (``split_starts`` lets them only when its
    held-out worlds are a single one: one world reached the start, or two with a bank), "evaluation": heads any of whose start worlds is an evaluation world}."""
    ev = set(evaluation_hashes)
    out = {"heads": 0, "bank_held": 0, "decide_report": 0, "evaluation": 0}
    for h in heads:
        bank, rep, dec = (set(h.get(k, [])) for k in ("bank", "start", "decide_start"))
        out["heads"] += 1
        out["bank_held"] += bool(bank & (rep | dec))
        out["decide_report"] += bool(rep & dec)
        out["evaluation"] += bool((bank | rep | dec) & ev)
    return out
