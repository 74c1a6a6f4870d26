"""The frozen evaluation's variants (Table 1, Table 2, Fig. 3, Fig. 6 and the ablations) as data, which
of them can share an episode, and the no-merge arm's shared prefix of rounds.

A variant is ``(name, how)``: ``how["memory"]`` is ``"empty"`` (the base controller), ``"all"`` (MoEC),
``"groups"`` (Table 2: the experts of the first groups of ``EXPERT_GROUPS``), ``"fraction"`` (Fig. 3: a
share of the slots) or ``"no_merge"`` (Fig. 6's arm without consolidation); further keys change what
else plays: ``params="mono"`` (full fine-tuning), ``judge="llm"``, ``plans="errors"``, a routing override
(``gamma_route``, ``routing_variant``; routing is compiled in, so such a variant needs its own pipeline),
and ``protocol`` (a protocol other than the headline one).

Research code evaluates an adapted memory's Table 2 variants without the CLI::

    from moec_jax import adapt
    todo = [(n, h) for n, h in adapt.variants(("held_out",), ablations=("groups",)) if adapt.is_maskable(h)]
    masks = np.stack([adapt.variant_mask(h, memory, seed) for _, h in todo])
    results = adapt.evaluate_variants(pipe, worlds, trials, memory, masks, seed, [n for n, _ in todo])

Host-side bookkeeping (NumPy), no device work.
"""
from __future__ import annotations

from typing import Callable, Iterable

import numpy as np

from moec_jax.adapt.evaluation import EXPERT_GROUPS, group_mask, size_mask

MEMORY_FRACTIONS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)  # Fig. 3's memory sizes
MAIN_VARIANTS = ("base", "full_ft", "moec")  # repeated under every further protocol
# The MoECConfig routing fields an evaluation variant may set (its own pipeline: routing is compiled in).
ROUTING_KEYS = ("gamma_route", "routing_variant")


def route_variant(gamma: float) -> str:
    """The ``route_radius`` ablation's variant name for fallback threshold ``gamma`` (``moec_route_0.70``)."""
    return f"moec_route_{float(gamma):.2f}"


def variants(protocols: Iterable[str], baselines: Iterable[str] = (), ablations: Iterable[str] = (),
             route_gammas: Iterable[float] = (), memory_fractions: Iterable[float] = MEMORY_FRACTIONS
             ) -> list[tuple[str, dict]]:
    """(name, how) of every evaluation, in report order.  ``protocols[0]`` is the headline protocol; the
    main variants (base, full_ft where ``"full_ft" in baselines``, moec) repeat under each further one as
    ``name@protocol``.  ``ablations``: any of ``no_merge`` (Fig. 6), ``groups`` (Table 2), ``memory_size``
    (Fig. 3), ``llm_judge``, ``plan_errors``, ``route_radius`` (one per ``route_gammas``), ``eq18_routing``
    (App. A.1's Eq. 18)."""
    protocols, baselines, ablations = tuple(protocols), tuple(baselines), tuple(ablations)
    headline = protocols[0]
    out = [("base", {"memory": "empty"})]
    if "full_ft" in baselines:
        out.append(("full_ft", {"memory": "empty", "params": "mono"}))
    out.append(("moec", {"memory": "all"}))
    for p in protocols[1:]:
        out += [(f"{n}@{p}", {**how, "protocol": p}) for n, how in list(out) if n in MAIN_VARIANTS]
    if "no_merge" in ablations:  # Fig. 6's arm without merging, evaluated (App. B.4: "no noticeable impact")
        out += [("moec_no_merge" if p == headline else f"moec_no_merge@{p}",
                 {"memory": "no_merge", **({} if p == headline else {"protocol": p})}) for p in protocols]
    if "groups" in ablations:
        for i, g in enumerate(EXPERT_GROUPS):
            out.append((f"moec_w_{g}", {"memory": "groups", "groups": tuple(list(EXPERT_GROUPS)[:i + 1])}))
    if "memory_size" in ablations:
        for f in memory_fractions:
            out.append((f"moec_mem_{int(round(100 * f))}", {"memory": "fraction", "fraction": f}))
    if "llm_judge" in ablations:
        out.append(("moec_llm_judge", {"memory": "all", "judge": "llm"}))
    if "plan_errors" in ablations:
        out.append(("base_plan_errors", {"memory": "empty", "plans": "errors"}))
        out.append(("moec_plan_errors", {"memory": "all", "plans": "errors"}))
    if "route_radius" in ablations:  # Sec. 3.2's fallback gamma, which the paper leaves open
        out += [(route_variant(g), {"memory": "all", "gamma_route": float(g)}) for g in route_gammas]
    if "eq18_routing" in ablations:  # App. A.1's variant
        out.append(("moec_eq18", {"memory": "all", "routing_variant": "uncertainty"}))
    return out


def is_main(name: str) -> bool:
    """A main variant (``MAIN_VARIANTS``, under any protocol: ``moec@rerun``), not an ablation."""
    return name.split("@", 1)[0] in MAIN_VARIANTS


def routing_of(how: dict) -> dict:
    """The routing overrides of a variant (``{}``: the run's own routing)."""
    return {k: how[k] for k in ROUTING_KEYS if k in how}


def protocol_of(how: dict, headline: str) -> str:
    """The protocol a variant plays under (``headline`` unless it names another)."""
    return how.get("protocol", headline)


def is_shipped(how: dict) -> bool:
    """The variant runs the shipped controller, judge, plans and routing."""
    return not {"params", "judge", "plans", *ROUTING_KEYS} & set(how)


def is_plain(how: dict, memory: str) -> bool:
    """The plain variant of ``memory`` (``all``: MoEC, ``empty``: the base controller)."""
    return how["memory"] == memory and is_shipped(how)


def is_maskable(how: dict) -> bool:
    """A variant that differs from MoEC only in which memory slots are live (batchable as a copy of one
    episode: ``adapt.evaluate_variants``)."""
    return how["memory"] in ("empty", "all", "groups", "fraction") and is_shipped(how)


def max_batch(todo: list[tuple[str, dict]], protocols: Iterable[str]) -> int:
    """The most variants of ``todo`` one batched evaluation episode can hold: the maskable ones of one protocol."""
    protocols = tuple(protocols)
    hows = [how for _, how in todo if is_maskable(how)]
    per = [sum(protocol_of(how, protocols[0]) == p for how in hows) for p in protocols]
    return max(per, default=1)


def variant_mask(how: dict, memory, seed: int) -> np.ndarray:
    """bool ``[K]``: the slots of the adapted ``memory`` a maskable variant keeps (``empty``: none;
    ``fraction``: ``adapt.size_mask`` with ``seed``)."""
    kind = how["memory"]
    if kind == "empty":
        return np.zeros(np.shape(memory.valid), bool)
    if kind == "all":
        return np.asarray(memory.valid)
    if kind == "groups":
        return group_mask(memory, how["groups"])
    if kind == "fraction":
        return size_mask(memory, how["fraction"], seed)
    raise ValueError(f"variant memory {kind!r} is not maskable; maskable: empty, all, groups, fraction")


def same_episodes(todo: list[tuple[str, dict]], memory, seed: int, proto: Callable[[dict], str]) -> dict[str, str]:
    """``{name: earlier name}`` for every maskable variant whose live slots and protocol equal an earlier
    variant's in ``todo`` (e.g. Fig. 3's 0 % memory and the base controller, its 100 % and MoEC, or two
    cumulative expert groups when a group has no experts): frozen routing reads only the live slots, so
    both play one episode, world for world.  proto: how -> protocol."""
    first, out = {}, {}
    for name, how in todo:
        if not is_maskable(how):
            continue
        sig = (proto(how), variant_mask(how, memory, seed).tobytes())
        if sig in first:
            out[name] = first[sig]
        else:
            first[sig] = name
    return out


def merge_free_rounds(history: list[dict]) -> int:
    """How many adaptation rounds from the first had no merge (``len(history)`` if none merged).  Until a
    consolidation pass merges something, the arm without merging (Fig. 6) is the same adaptation."""
    return next((i for i, h in enumerate(history) if h["merges"]), len(history))


def growth_curve(history: list[dict]) -> list[list[int]]:
    """The count curve (Fig. 6) a run without consolidation records for these rounds: one point per round
    after growth, (env steps, live experts).  Equal to the merging run's rounds only while nothing merged."""
    return [[h["env_steps"], h["experts"]] for h in history]
