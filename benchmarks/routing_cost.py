"""Routing cost vs memory capacity K (Sec. 3.2 "Complexity and Benefits").

Run: ``python -m benchmarks.routing_cost [--repeats 30] [--capacities 1,16,64,256,1024]``

For a batch of B = 256 worlds and a full memory of K experts it times, with
jitted functions (compile excluded, median of repeats, block_until_ready,
all K and functions timed round-robin in one process):

* ``route``:  ``moec_jax.route`` for all B worlds (one [B, D] x [D, K] matmul,
  subgoal mask, masked softmax, argmax, fallback), full RouteResult out.
* ``decisions``: ``moec_jax.route_decisions`` routing only M = 16 worlds that
  start a subgoal this step ([M, D] x [D, K]); the paper routes once per
  subgoal (context "when subgoal g_i begins", Sec. 3.2), not per env step.
* ``gather``: ``routed_head_params`` (one ``jnp.take`` per head leaf + base-head select).
* ``step_route_all``: policy step = backbone MLP over [B, obs_dim] + route all
  B worlds + gather + the routed heads applied per world (vmap over params).
* ``step_cached``: backbone + gather + heads on cached decisions (no routing).
* ``step_decisions``: backbone + ``route_decisions`` (M worlds) + gather + heads.
* ``step_no_memory``: backbone + one shared head (no expert memory at all).

Prints one JSON line per K and a summary line, and writes
``benchmarks/results/routing_cost.{json,md}``. The bar (issue #3): routing
under 5% of a policy step at K = 1024 and the policy step flat in K within 1.5x.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import flax.linen as nn
import jax
import jax.numpy as jnp

from benchmarks.common import machine_info
from moec_jax import (
    MoECConfig, RouteCache, create_memory, gather_heads, route, route_decisions, routed_head_params,
    select_head_params,
)

B = 256          # worlds per decision
D = 512          # context embedding (MineCLIP, App. A.2)
OBS_DIM = 1024   # backbone input
FEAT = 256       # backbone output = head input
N_ACTIONS = 110  # action logits
N_SUBGOALS = 32
RESULTS = os.path.join(os.path.dirname(__file__), "results")


class Head(nn.Module):
    """Expert head: 256 -> 256 hidden -> 110 action logits + 1 value."""

    @nn.compact
    def __call__(self, x):
        h = nn.relu(nn.Dense(256, name="hidden")(x))
        return nn.Dense(N_ACTIONS, name="logits")(h), nn.Dense(1, name="value")(h)[..., 0]


class Backbone(nn.Module):
    """Stand-in frozen backbone: obs_dim -> 1024 -> 256 MLP (far cheaper than STEVE-1)."""

    @nn.compact
    def __call__(self, x):
        h = nn.relu(nn.Dense(1024)(x))
        return nn.relu(nn.Dense(FEAT)(h))


HEAD, BACKBONE = Head(), Backbone()


def build(capacity: int, seed: int = 0):
    key = jax.random.PRNGKey(seed)
    k_head, k_bb, k_mem, k_g, k_z, k_obs, k_r = jax.random.split(key, 7)
    head = HEAD.init(k_head, jnp.zeros((1, FEAT)))
    backbone = BACKBONE.init(k_bb, jnp.zeros((1, OBS_DIM)))
    mem = create_memory(capacity, head, D, 20)

    @jax.jit
    def fill(mem):
        keys = jax.random.split(k_mem, len(jax.tree_util.tree_leaves(mem.heads)))
        leaves, tree = jax.tree_util.tree_flatten(mem.heads)
        leaves = [0.05 * jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves)]
        z = jax.random.normal(k_z, (capacity, D))
        z = z / jnp.linalg.norm(z, axis=-1, keepdims=True)
        st = mem.stats.replace(returns=jax.random.uniform(k_r, mem.stats.returns.shape),
                               count=jnp.full((capacity,), 20, jnp.int32))
        return mem.replace(g=jax.random.randint(k_g, (capacity,), 0, N_SUBGOALS), z=z, z_mean=z,
                           heads=jax.tree_util.tree_unflatten(tree, leaves), stats=st,
                           valid=jnp.ones((capacity,), bool))

    mem = fill(mem)
    kq1, kq2, kq3 = jax.random.split(k_obs, 3)
    # 90% of worlds sit near a stored expert of their subgoal (route to it), 10% are
    # novel contexts of a random subgoal (fall back to the base head)
    near = jax.random.randint(kq1, (B,), 0, capacity)
    novel = jnp.arange(B) % 10 == 0
    g = jnp.where(novel, jax.random.randint(kq3, (B,), 0, N_SUBGOALS), mem.g[near])
    z = jnp.where(novel[:, None], jax.random.normal(kq3, (B, D)),
                  mem.z[near] + 0.02 * jax.random.normal(kq2, (B, D)))
    obs = jax.random.normal(k_obs, (B, OBS_DIM))
    return mem, head, backbone, g, z, obs


def make_fns(cfg: MoECConfig, max_decisions: int):
    def heads_apply(params, feats):
        logits, value = jax.vmap(lambda p, f: HEAD.apply(p, f[None]))(params, feats)
        return logits[:, 0], value[:, 0]

    def route_fn(mem, g, z):
        return route(mem, g, z, cfg)

    def decisions_fn(mem, cache, need, g, z):
        return route_decisions(mem, cache, need, g, z, cfg, max_decisions)[:2]

    def gather_fn(mem, r, base):
        return routed_head_params(mem, r, base)

    def step_route_all(mem, base, backbone, g, z, obs):
        """Route every world at every step, then apply the routed heads."""
        feats = BACKBONE.apply(backbone, obs)
        r = route(mem, g, z, cfg)
        return heads_apply(routed_head_params(mem, r, base), feats), r.index

    def step_cached(mem, base, backbone, cache, obs):
        """Policy step on cached decisions: backbone + per-world head gather + apply, no routing."""
        feats = BACKBONE.apply(backbone, obs)
        params = select_head_params(gather_heads(mem.heads, cache.index), base, cache.used_base)
        return heads_apply(params, feats)

    def step_decisions(mem, base, backbone, cache, need, g, z, obs):
        """Route only worlds starting a subgoal (<= max_decisions per step), then step."""
        feats = BACKBONE.apply(backbone, obs)
        cache, pending, _ = route_decisions(mem, cache, need, g, z, cfg, max_decisions)
        params = select_head_params(gather_heads(mem.heads, cache.index), base, cache.used_base)
        return heads_apply(params, feats), cache, pending

    def step_no_memory(base, backbone, obs):
        """Backbone + one shared head: a policy without an expert memory."""
        return HEAD.apply(base, BACKBONE.apply(backbone, obs))

    return dict(route=jax.jit(route_fn), decisions=jax.jit(decisions_fn), gather=jax.jit(gather_fn),
                step_route_all=jax.jit(step_route_all), step_cached=jax.jit(step_cached),
                step_decisions=jax.jit(step_decisions), step_no_memory=jax.jit(step_no_memory))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--capacities", default="1,16,64,256,1024")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--max-decisions", type=int, default=16)
    ap.add_argument("--out", default=None, metavar="DIR",
                    help="write routing_cost.json and routing_cost.md into DIR (e.g. benchmarks/results); "
                         "default: print the JSON lines only")
    args = ap.parse_args(argv)
    try:
        caps = [int(c) for c in args.capacities.split(",")]
    except ValueError:
        ap.error(f"--capacities {args.capacities!r} must be comma-separated integers >= 1, e.g. 1,16,64")
    if not caps or min(caps) < 1:
        ap.error(f"--capacities {args.capacities!r} must be comma-separated integers >= 1, e.g. 1,16,64")
    if args.repeats < 1:
        ap.error(f"--repeats={args.repeats} must be >= 1")
    if not 1 <= args.max_decisions <= B:
        ap.error(f"--max-decisions={args.max_decisions} must be in [1, {B}] (the batch)")
    if args.out:
        from moec_jax.infra import checks
        try:
            checks.writable_dir(args.out, "--out")
        except ValueError as e:
            ap.error(str(e))
    M = args.max_decisions
    cfg = MoECConfig(embed_dim=D)
    fns = make_fns(cfg, M)

    # Build every K first and time them interleaved (round-robin over K and
    # function), so drifting background load on a shared machine hits all alike.
    cases = {}
    for K in caps:
        mem, head, backbone, g, z, obs = build(K)
        r = fns["route"](mem, g, z)
        cache = RouteCache(index=r.index, used_base=r.used_base)
        need = jnp.zeros((B,), bool).at[jnp.arange(0, B, B // M)].set(True)  # M worlds decide this step
        cases[K] = dict(
            route=(mem, g, z), decisions=(mem, cache, need, g, z), gather=(mem, r, head),
            step_route_all=(mem, head, backbone, g, z, obs), step_cached=(mem, head, backbone, cache, obs),
            step_decisions=(mem, head, backbone, cache, need, g, z, obs),
            step_no_memory=(head, backbone, obs))
        cases[K]["_fallback"] = float(r.used_base.mean())
    names = list(fns)
    for K in caps:  # compile + warm
        for n in names:
            jax.block_until_ready(fns[n](*cases[K][n]))
            jax.block_until_ready(fns[n](*cases[K][n]))
    times = {(K, n): [] for K in caps for n in names}
    for _ in range(args.repeats):
        for K in caps:
            for n in names:
                t0 = time.perf_counter()
                jax.block_until_ready(fns[n](*cases[K][n]))
                times[(K, n)].append(time.perf_counter() - t0)
    med = {k: 1e3 * statistics.median(v) for k, v in times.items()}

    rows = []
    for K in caps:
        t = {n: med[(K, n)] for n in names}
        row = dict(K=K, batch=B, max_decisions=M,
                   route_ms=t["route"], route_us_per_world=1e3 * t["route"] / B,
                   route_decisions_ms=t["decisions"], gather_ms=t["gather"],
                   step_route_all_ms=t["step_route_all"], step_cached_ms=t["step_cached"],
                   step_decisions_ms=t["step_decisions"], step_no_memory_ms=t["step_no_memory"],
                   route_share_of_step=t["route"] / t["step_route_all"],
                   route_all_added_over_cached=t["step_route_all"] / t["step_cached"] - 1.0,
                   decisions_share_of_step=t["decisions"] / t["step_decisions"],
                   decisions_added_over_cached=t["step_decisions"] / t["step_cached"] - 1.0,
                   fallback_fraction=cases[K]["_fallback"])
        rows.append(row)
        print(json.dumps({"kind": "routing_cost", **{k: (round(v, 5) if isinstance(v, float) else v)
                                                      for k, v in row.items()}}), flush=True)

    def ratio(key):
        v = [r[key] for r in rows]
        return max(v) / min(v)

    last = rows[-1]
    summary = dict(
        kind="routing_cost_summary",
        ratio_max_over_min=dict(route=ratio("route_ms"), route_decisions=ratio("route_decisions_ms"),
                                step_route_all=ratio("step_route_all_ms"), step_cached=ratio("step_cached_ms"),
                                step_decisions=ratio("step_decisions_ms")),
        at_max_K=dict(K=last["K"], route_share_of_step=last["route_share_of_step"],
                      decisions_share_of_step=last["decisions_share_of_step"]),
        bar=dict(
            route_every_world_share_lt_5pct=last["route_share_of_step"] < 0.05,
            route_decisions_share_lt_5pct=last["decisions_share_of_step"] < 0.05,
            step_route_all_flat_within_1p5x=ratio("step_route_all_ms") <= 1.5,
            step_decisions_flat_within_1p5x=ratio("step_decisions_ms") <= 1.5),
        config=dict(batch=B, embed_dim=D, obs_dim=OBS_DIM, head="256->256->110+1", backbone="1024->1024->256",
                    n_subgoals=N_SUBGOALS, repeats=args.repeats, max_decisions=M, tau=cfg.tau,
                    beta=cfg.beta, gamma_route=cfg.gamma_route, routing_variant=cfg.routing_variant),
        machine=machine_info(),
    )
    print(json.dumps(summary), flush=True)
    if args.out:
        write_results(rows, summary, args.out)
    return rows, summary


def write_results(rows, summary, out_dir=RESULTS):
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "routing_cost.json"), "w") as f:
        json.dump(dict(rows=rows, summary=summary), f, indent=2)
    m, c, bar = summary["machine"], summary["config"], summary["bar"]
    ratios = summary["ratio_max_over_min"]
    M = c["max_decisions"]
    ok = lambda b: "met" if b else "NOT met"  # noqa: E731
    lines = [
        "# Routing cost vs memory capacity K",
        "",
        f"Produced by `python -m benchmarks.routing_cost`. Batch of {B} worlds, D = {D}, full memory, "
        f"{N_SUBGOALS} subgoals; expert head 256->256->110 logits + value gathered per world; "
        f"stand-in backbone MLP {OBS_DIM}->1024->256. Jitted, compile excluded, median of "
        f"{c['repeats']} calls, all K and functions timed round-robin in one process.",
        "",
        f"Machine: {m['cpu']}, {m['cpu_count']} CPUs (shared with another job; 1/5/15-min load average at end "
        f"{', '.join(f'{x:.1f}' for x in m['load_average_at_end'] or [])}), {m['platform']}, backend {m['jax_backend']}; jax {m['versions']['jax']}, "
        f"flax {m['versions']['flax']}, numpy {m['versions']['numpy']}, python {m['versions']['python']}.",
        "",
        "Columns: `route` = `moec_jax.route` for all B worlds (full RouteResult); "
        f"`decide` = `route_decisions` for M = {M} worlds starting a subgoal; `gather` = per-world head "
        "params (`jnp.take` per leaf + base select); `step/all` = backbone + route all B + gather + heads; "
        "`step/cached` = backbone + gather + heads on cached decisions (no routing); "
        f"`step/decide` = backbone + route M = {M} + gather + heads; `no memory` = backbone + one shared head.",
        "",
        "| K | route ms | route us/world | decide ms | gather ms | step/all ms | step/cached ms "
        "| step/decide ms | no memory ms | route / step/all | decide / step/decide |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['K']} | {r['route_ms']:.3f} | {r['route_us_per_world']:.2f} | {r['route_decisions_ms']:.3f} "
            f"| {r['gather_ms']:.2f} | {r['step_route_all_ms']:.2f} | {r['step_cached_ms']:.2f} "
            f"| {r['step_decisions_ms']:.2f} | {r['step_no_memory_ms']:.2f} "
            f"| {100 * r['route_share_of_step']:.1f}% | {100 * r['decisions_share_of_step']:.1f}% |")
    lines += [
        "",
        "max/min over K: " + ", ".join(f"{k} {v:.2f}x" for k, v in ratios.items()) + ".",
        "",
        "Under the background load, step timings move by ~5% between runs, so differences between "
        "the step columns smaller than that are noise; the route and decide columns are timed on their own. "
        "The policy step is dominated by the per-world head gather (B x ~95k floats) and the backbone, "
        "neither of which depends on K.",
        "",
        f"Bar at K = {rows[-1]['K']} (routing < 5% of a policy step; step flat in K within 1.5x):",
        "",
        f"- routing every world every step: share {100 * rows[-1]['route_share_of_step']:.1f}% "
        f"({ok(bar['route_every_world_share_lt_5pct'])}); step flat {ratios['step_route_all']:.2f}x "
        f"({ok(bar['step_route_all_flat_within_1p5x'])})",
        f"- routing at subgoal starts, M = {M} per step: share {100 * rows[-1]['decisions_share_of_step']:.1f}% "
        f"({ok(bar['route_decisions_share_lt_5pct'])}); step flat {ratios['step_decisions']:.2f}x "
        f"({ok(bar['step_decisions_flat_within_1p5x'])})",
        "",
    ]
    with open(os.path.join(out_dir, "routing_cost.md"), "w") as f:
        f.write("\n".join(lines))


def rewrite_markdown():
    """Regenerate routing_cost.md from routing_cost.json (no re-measurement)."""
    with open(os.path.join(RESULTS, "routing_cost.json")) as f:
        data = json.load(f)
    write_results(data["rows"], data["summary"])


if __name__ == "__main__":
    main()
