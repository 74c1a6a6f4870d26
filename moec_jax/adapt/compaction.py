"""Compaction of an episode's world batch: between scan chunks, the worlds whose episode has ended are
dropped and the live ones go on in a smaller batch (issue #18: in the default preset's evaluations only
22-35 % of the world-step rows of a scan are live; the rest step worlds that are already done).

A batch size is one of a short ladder (``batch_sizes``), so an episode compiles the controller scan for a
few shapes, not one per chunk.  Rows keep their worlds' order, and every world keeps its own action noise
and env keys (``ControllerSpec.worlds``, ``ControllerCarry.world``), so a compacted episode plays each world
as the full batch would: ``Pipeline.episode`` with ``compact_min > 0`` equals it on the same keys (tested).

Host-side NumPy bookkeeping between chunks (a gather and a scatter per compaction, a few per episode)."""
from __future__ import annotations

import numpy as np

import jax

from moec_jax.control import controller as C

# Trace fields whose rows of dropped worlds are not all zeros (``controller.step``'s trace).
_TRACE_FILL = {"ptr": -1, "ptr_acted": -1, "psi": -1, "expert": C.MACRO}


def batch_sizes(n: int, smallest: int, multiple: int = 1) -> tuple[int, ...]:
    """The batch sizes an episode of ``n`` worlds may shrink to, largest first: ``n``, then ``ceil(n / 2^k)``
    rounded up to ``multiple``, down to the last one >= ``smallest`` (``smallest <= 0``: ``(n,)``, no
    compaction)."""
    if smallest <= 0 or smallest >= n:
        return (n,)
    out, k = [n], 1
    while True:
        b = -(-n // 2 ** k)
        b = -(-b // multiple) * multiple
        if b < smallest or b >= out[-1]:
            return tuple(out)
        out.append(b)
        k += 1


def target_size(sizes: tuple[int, ...], live: int) -> int:
    """The smallest of ``sizes`` that holds ``live`` worlds."""
    return min(s for s in sizes if s >= live) if live <= sizes[0] else sizes[0]


def keep_rows(done: np.ndarray, size: int) -> np.ndarray:
    """int ``[size]``: the rows of a batch (``done`` bool ``[B]``) that go on, ascending: every live row,
    then done rows (the first ones) to fill ``size``."""
    live, ended = np.flatnonzero(~done), np.flatnonzero(done)
    if live.size > size:
        raise ValueError(f"{live.size} live worlds do not fit a batch of {size}")
    return np.sort(np.concatenate([live, ended[:size - live.size]]))


def per_world(carry: C.ControllerCarry) -> dict:
    """The carry's fields with a leading world axis (all but ``controller.EPISODE_FIELDS``), None ones out."""
    return {f.name: getattr(carry, f.name) for f in carry.__dataclass_fields__.values()
            if f.name not in C.EPISODE_FIELDS and getattr(carry, f.name) is not None}


def scatter(full: dict, ids: np.ndarray, part: dict) -> None:
    """Write the rows ``part`` (host pytrees ``[b, ...]``) of worlds ``ids`` into ``full`` (``[N, ...]``) in place."""
    for name, tree in part.items():
        if name == "world":
            continue
        jax.tree.map(lambda f, p: f.__setitem__(ids, p), full[name], tree)


def gather(full: dict, ids: np.ndarray) -> dict:
    """Rows ``ids`` of every per-world field of ``full`` (host pytrees)."""
    return {name: jax.tree.map(lambda x: x[ids], tree) for name, tree in full.items() if name != "world"}


def widen(trace: dict, ids: np.ndarray, n: int) -> dict:
    """A chunk's trace of a compacted batch (host arrays ``[T, b, ...]``) as the full batch's ``[T, n, ...]``:
    the rows of the dropped worlds are not live (``live`` False), with ``ptr`` / ``psi`` -1 and ``expert``
    MACRO, everything else 0."""
    out = {}
    for k, x in trace.items():
        x = np.asarray(x)
        w = np.full((x.shape[0], n) + x.shape[2:], _TRACE_FILL.get(k, 0), x.dtype)
        w[:, ids] = x
        out[k] = w
    return out
