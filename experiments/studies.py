"""Three studies of monolithic control in VoxelCraft (paper Sec. 4.4 Table 3 / Fig. 5, and Fig. 1).

    python -m experiments.studies sequential   [--out DIR] [--checkpoint PATH] [--set key=value ...]
                                               [--order seeds,dirt,flower,log] [--no-reverse]
    python -m experiments.studies head_vs_full [--out DIR] ... [--subgoals seeds,dirt]
    python -m experiments.studies spread       [--out DIR] ... [--subgoal log] [--trials N] [--steps N]
                                               [--count N] [--biome forest]

All three start from a base controller (``experiments.pretrain.load_pretrained``; the shipped
``checkpoints/backbone`` plays STEVE-1's role) and are host functions returning a JSON-able dict
(with a ``markdown`` string holding the table(s)); with ``out_dir`` each writes ``<study>.json``
(``moec_jax.infra.io.write_json``) and ``<study>.png`` (matplotlib, Agg canvas).

* :func:`sequential_finetune` (Table 3): one shared policy fine-tuned with full-parameter PPO
  (``PPOConfig(mode="full")``, Table 5 values from the PPOConfig defaults) on one more subgoal per
  stage.  **"Trained cumulatively" in our reading**: stage i continues training the *same weights*
  P_{i-1} on subgoal ``order[i]`` only (so P_i has seen the first i subgoals, one after another); the
  Adam state starts fresh at each stage (each stage is one fine-tuning run).  After each stage P_i
  is evaluated on every subgoal (the table shows the ones seen so far, "-" for the others, as the
  paper does; the JSON keeps all four), P_base once on all four.  Forward and reverse order.
  The paper's Table 3 cells look like item counts; ours are success % of count-1 subgoals.
* :func:`head_vs_full` (Fig. 5): per subgoal, no adaptation vs head-only PPO (``mode="head_only"``)
  vs full PPO with the same budget; success after adaptation, trainable parameter counts
  (``networks.param_report``) and the adaptation's wall time with compilation timed separately.
* :func:`outcome_spread` (Fig. 1): the base controller runs T independent worlds of one fixed
  subgoal row with a large count (``(mine, logs, 64)``: it never finishes) for a fixed number of
  steps; the number of target items per trial (``tasks.subgoal_measure``).

Evaluation protocol (shared by the first two): for every subgoal of ``tasks.SUBGOALS``,
``eval_trials`` fresh worlds, biome ``cfg.biomes[j % len(cfg.biomes)]`` for world j (plains, forest,
flower_forest by default: the biomes where all four subgoals exist; desert has none of them), up to
``eval_steps`` steps, actions sampled from the masked logits.  The worlds and the action keys come
from ``cfg.seed`` alone, so every policy of a study meets the same worlds; ``key`` drives training.
Success = ``tasks.subgoal_done`` held at some step *while the agent was alive*; a world whose agent
died counts as failed from then on (the one evaluation loop, :mod:`moec_jax.rl.rollout`, subgoal
episodes; ``subgoal_batch`` and the subgoal->task table come from :mod:`experiments.pretrain`).

Compiled functions are cached per (PPO object) and (policy, world shape, chunk): one PPO chunk per
(mode, num_envs), compiled ahead of time (``jax.jit(...).lower(...).compile()``, timed) and reused by
every stage and study in the process.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import math
import os
import platform
import sys
import time
import typing
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import content, tasks
from envs.types import BIOMES, StaticEnvParams
from envs.wrappers import VecEnv
from moec_jax.infra.io import Progress, write_json
from experiments.pretrain import DEFAULT_OUT, SUBGOAL_TASK, load_pretrained, subgoal_batch
from moec_jax.rl import ppo as ppo_lib, rollout as rollout_lib
from moec_jax.nets.networks import Policy, param_report
from moec_jax.scripted.plans import row_text

STUDIES = ("sequential", "head_vs_full", "spread")
DEFAULT_ORDER = ("seeds", "dirt", "flower", "log")
DEFAULT_BIOMES = ("plains", "forest", "flower_forest")  # every subgoal's resource exists in these
DEFAULT_OUT_DIR = "benchmarks/results/studies"
LABEL = {"seeds": "Seed", "dirt": "Dirt", "flower": "Flower", "log": "Log"}
PyTree = Any


# --------------------------------------------------------------------------- config
@dataclass(frozen=True)
class StudyConfig:
    """Budgets shared by the studies.

    ppo_updates: PPO updates per stage (sequential) / per adaptation run (head_vs_full);
    num_envs: PPO worlds (biomes cycled over ``biomes``); rollout_len: H (Table 5: 128);
    eval_trials: evaluation worlds per subgoal; eval_steps: steps per evaluation world (Table 5
    short limit 1500); eval_chunk: steps per jitted evaluation call (progress granularity);
    seed: evaluation worlds / action keys (and the CLI's training key); biomes: world biomes.
    The other PPO values are ``PPOConfig``'s defaults (Table 5 where the paper gives them).
    num_envs = 4 x eval_trials (the defaults) lets PPO and evaluation share one compiled world generator.
    """

    ppo_updates: int = 8
    num_envs: int = 48
    eval_trials: int = 12
    eval_steps: int = 1500
    eval_chunk: int = 250
    seed: int = 0
    rollout_len: int = 128
    biomes: tuple[str, ...] = DEFAULT_BIOMES

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "biomes":
                if not isinstance(v, tuple) or not v or not all(isinstance(b, str) for b in v):
                    raise ValueError(f"StudyConfig.biomes={v!r}: expected a non-empty tuple of biome names")
                for b in v:
                    if b not in BIOMES:
                        raise ValueError(f"StudyConfig.biomes: unknown biome {b!r}; closest: "
                                         f"{', '.join(content.closest(b, BIOMES)) or '-'}; valid: {', '.join(BIOMES)}")
                continue
            if not (isinstance(v, int) and not isinstance(v, bool)):
                raise ValueError(f"StudyConfig.{f.name}={v!r}: expected an int")
            lo = 0 if f.name == "seed" else 1
            if v < lo:
                raise ValueError(f"StudyConfig.{f.name}={v} must be >= {lo}")
        try:
            self.ppo_config("full")
        except ValueError as e:
            raise ValueError(f"StudyConfig gives an invalid PPOConfig: {e}") from None

    def ppo_config(self, mode: str) -> ppo_lib.PPOConfig:
        """Table 5 PPO (PPOConfig defaults) with this budget; one update per jitted chunk."""
        return ppo_lib.PPOConfig(num_envs=self.num_envs, rollout_len=self.rollout_len, mode=mode,
                                 updates_per_chunk=1, total_updates=self.ppo_updates)

    def replace(self, **kw) -> "StudyConfig":
        return dataclasses.replace(self, **kw)

    @classmethod
    def from_overrides(cls, items, base: "StudyConfig | None" = None) -> "StudyConfig":
        """``["ppo_updates=4", "biomes=plains,forest"]`` (or a dict) onto ``base``.  Unknown keys and
        bad values raise ValueError naming the closest valid keys / the expected type."""
        pairs = []
        for it in (items.items() if hasattr(items, "items") else items):
            if isinstance(it, str):
                if "=" not in it:
                    raise ValueError(f"--set {it!r} is not of the form key=value")
                it = it.split("=", 1)
            pairs.append((str(it[0]).strip(), it[1]))
        names = [f.name for f in dataclasses.fields(cls)]
        hints = typing.get_type_hints(cls)
        changes = {}
        for k, v in pairs:
            if k not in names:
                near = content.closest(k, names)
                raise ValueError(f"unknown StudyConfig key {k!r}" + (f"; closest: {', '.join(near)}" if near else "")
                                 + f"; valid keys: {', '.join(names)}")
            if k == "biomes":
                changes[k] = tuple(s.strip() for s in v.split(",") if s.strip()) if isinstance(v, str) else tuple(v)
            elif isinstance(v, str):
                try:
                    changes[k] = int(v.strip()) if hints[k] is int else v
                except ValueError:
                    raise ValueError(f"StudyConfig.{k}={v!r}: expected an int") from None
            else:
                changes[k] = v
        return dataclasses.replace(base or cls(), **changes)


def _check_subgoal(name: str, what: str = "subgoal") -> str:
    if name not in tasks.SUBGOALS:
        near = content.closest(name, tasks.SUBGOALS)
        raise ValueError(f"unknown {what} {name!r}" + (f"; closest: {', '.join(near)}" if near else "")
                         + f"; valid: {', '.join(tasks.SUBGOALS)}")
    return name


def _check_subgoals(names, what: str) -> tuple[str, ...]:
    names = tuple(names)
    if not names:
        raise ValueError(f"{what}: needs at least one subgoal")
    for n in names:
        _check_subgoal(n, what)
    if len(set(names)) != len(names):
        raise ValueError(f"{what} {names}: a subgoal appears twice")
    return names


def _check_world(policy: Policy, sp: StaticEnvParams):
    if policy.sp.window != sp.window or policy.sp.mob_capacity != sp.mob_capacity:
        raise ValueError(f"the policy was built for window {policy.sp.window} / {policy.sp.mob_capacity} mobs but the "
                         f"world gives {sp.window} / {sp.mob_capacity}; pass the policy's StaticEnvParams")


def _chunking(steps: int, max_chunk: int) -> tuple[int, int]:
    """(chunk, n) with chunk * n == steps and chunk <= max_chunk, n as small as possible."""
    n = max(1, -(-steps // max_chunk))
    while steps % n:
        n += 1
    return steps // n, n


# --------------------------------------------------------------------------- progress
class _Tracker:
    """``progress``: None/False (silent), True (own ``moec_jax.infra.io.Progress`` bar on stderr), or an
    object with ``update(n)`` (e.g. a caller's ``Progress`` sized with :func:`planned_units`)."""

    def __init__(self, progress, total: int, desc: str):
        self.own = Progress(total, desc) if progress is True else None
        self.bar = self.own or (progress if progress not in (None, False) else None)

    def __enter__(self):
        if self.own:
            self.own.__enter__()
        return self

    def __exit__(self, *exc):
        if self.own:
            self.own.__exit__(*exc)

    def update(self, n: int = 1):
        if self.bar is not None:
            self.bar.update(n)


def planned_units(study: str, cfg: StudyConfig, **kw) -> int:
    """Progress units a study reports (one per PPO update, one per evaluation chunk); ``kw``: the
    study's own arguments (order / reverse, subgoals, steps)."""
    ev = _chunking(cfg.eval_steps, cfg.eval_chunk)[1]
    if study == "sequential":
        n = len(kw.get("order", DEFAULT_ORDER)) * (2 if kw.get("reverse", True) else 1)
        return ev + n * (cfg.ppo_updates + ev)
    if study == "head_vs_full":
        n = len(kw.get("subgoals", ("seeds", "dirt")))
        return ev + 2 * n * (cfg.ppo_updates + ev)
    if study == "spread":
        return _chunking(kw.get("steps", 1500), cfg.eval_chunk)[1]
    raise ValueError(f"unknown study {study!r}; valid: {', '.join(STUDIES)}")


# --------------------------------------------------------------------------- evaluation
_CACHE: dict = {}


def reset_worlds(sp: StaticEnvParams, key, env_params):
    """Fresh worlds for batched ``env_params`` [N] -> (EnvState [N], Observation [N]); one jitted
    ``VecEnv.reset`` per world shape (compiled once per N), shared by evaluation and PPO init."""
    ck = ("reset", sp)
    if ck not in _CACHE:
        def reset(k, p):
            state, ts = VecEnv(jax.tree.leaves(p)[0].shape[0], sp).reset(k, p)
            return state, ts.observation
        _CACHE[ck] = jax.jit(reset)
    return _CACHE[ck](key, env_params)


def _eval_fns(policy: Policy, sp: StaticEnvParams, chunk: int):
    """Jitted (init(state, obs, rows), run(params, key, carry, env_params, rows)) of the one evaluation
    loop (:mod:`moec_jax.rl.rollout`, subgoal episodes: a death is a failure), cached per shape."""
    key = ("eval", policy, sp, chunk)
    if key not in _CACHE:
        act = rollout_lib.network_policy(policy)
        run = lambda prm, k, c, p, r: rollout_lib.rollout(act, prm, k, c, p, sp, chunk, rows=r)[0]  # noqa: E731
        _CACHE[key] = (jax.jit(lambda s, o, r: rollout_lib.rollout_init(s, o, rows=r)), jax.jit(run))
    return _CACHE[key]


def _rollout(policy, params, sp, key, env_params, rows, steps, max_chunk, tracker) -> rollout_lib.RolloutCarry:
    chunk, n = _chunking(steps, max_chunk)
    init, run = _eval_fns(policy, sp, chunk)
    k0, key = jax.random.split(key)
    carry = init(*reset_worlds(sp, k0, env_params), rows)
    for i in range(n):
        carry = run(params, jax.random.fold_in(key, i), carry, env_params, rows)
        jax.block_until_ready(carry.success)
        tracker.update(1)
    return jax.device_get(carry)


def _eval_worlds(cfg: StudyConfig):
    names = [s for s in tasks.SUBGOALS for _ in range(cfg.eval_trials)]
    biomes = [cfg.biomes[j % len(cfg.biomes)] for _ in tasks.SUBGOALS for j in range(cfg.eval_trials)]
    env_params, rows = subgoal_batch(names, biomes)
    return names, biomes, env_params, rows


def _eval_key(cfg: StudyConfig):
    return jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 0xE7A1)


def evaluate(policy: Policy, params: dict, sp: StaticEnvParams, cfg: StudyConfig, tracker=None, worlds=None) -> dict:
    """The shared protocol (module docstring) -> ``{"subgoals": {subgoal: {success, mean_steps, died,
    worlds, success_by_biome}}, "wall_s"}``; success in [0, 1], mean_steps (first success step) over
    solved worlds (None if none), died = worlds whose agent died."""
    tracker = tracker or _Tracker(None, 1, "")
    names, biomes, env_params, rows = worlds or _eval_worlds(cfg)
    t0 = time.perf_counter()
    c = _rollout(policy, params, sp, _eval_key(cfg), env_params, rows, cfg.eval_steps, cfg.eval_chunk, tracker)
    names, biomes = np.array(names), np.array(biomes)
    out = {}
    for s in tasks.SUBGOALS:
        m = names == s
        solved = c.success[m]
        out[s] = {"success": float(solved.mean()),
                  "mean_steps": float(c.first[m][solved].mean()) if solved.any() else None,
                  "died": int((c.died_at[m] >= 0).sum()), "worlds": int(m.sum()),
                  "success_by_biome": {b: float(c.success[m & (biomes == b)].mean())
                                       for b in cfg.biomes if (m & (biomes == b)).any()}}
    return {"subgoals": out, "wall_s": time.perf_counter() - t0}


# --------------------------------------------------------------------------- PPO plumbing
def _sha1(tree) -> str:
    h = hashlib.sha1()
    for leaf in jax.tree.leaves(jax.device_get(tree)):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _l2(a, b) -> float:
    return float(math.sqrt(sum(float(jnp.sum((x.astype(jnp.float32) - y.astype(jnp.float32)) ** 2))
                               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))))


class _PPORun:
    """One PPO object, its jitted init and its ahead-of-time compiled update chunk (cached per process)."""

    def __init__(self, policy: Policy, sp: StaticEnvParams, cfg: StudyConfig, mode: str):
        self.cfg = cfg
        self.ppo = ppo_lib.make_train(cfg.ppo_config(mode), sp, policy=policy)
        key = ("init", self.ppo)
        if key not in _CACHE:
            _CACHE[key] = jax.jit(self.ppo.init)
        self.init = _CACHE[key]

    def compiled_s(self) -> Optional[float]:
        """Seconds the update chunk took to compile (None if not compiled yet in this process)."""
        return _CACHE[("chunk", self.ppo)][1] if ("chunk", self.ppo) in _CACHE else None

    def compiled(self, runner) -> tuple[Any, float, bool]:
        """(compiled chunk, compile seconds, whether it came from the cache)."""
        key = ("chunk", self.ppo)
        cached = key in _CACHE
        if not cached:
            t0 = time.perf_counter()
            fn = jax.jit(self.ppo.update_chunk).lower(runner).compile()
            _CACHE[key] = (fn, time.perf_counter() - t0)
        fn, secs = _CACHE[key]
        return fn, secs, cached

    def adapt(self, params: dict, subgoal: str, key, tracker) -> tuple[dict, dict]:
        """``cfg.ppo_updates`` PPO updates on ``subgoal`` from ``params`` (fresh Adam state).
        -> (new params, info: timings, training curve, non-finite update if any)."""
        n = self.cfg.num_envs
        biomes = [self.cfg.biomes[i % len(self.cfg.biomes)] for i in range(n)]
        env_params, rows = subgoal_batch([subgoal] * n, biomes)
        k_world, k_init = jax.random.split(key)
        t0 = time.perf_counter()
        state, _ = reset_worlds(self.ppo.env.sp, k_world, env_params)
        runner = jax.block_until_ready(self.init(k_init, params, env_params, rows, state))
        init_s = time.perf_counter() - t0
        chunk, compile_s, cached = self.compiled(runner)
        nonfinite = None
        t0 = time.perf_counter()
        try:
            runner, hist = ppo_lib.train(self.ppo, runner, num_updates=self.cfg.ppo_updates, chunk_fn=chunk,
                                         log=lambda r: tracker.update(1))
        except ppo_lib.NonFiniteLossError as e:  # keep the last finite parameters, say so
            runner, hist, nonfinite = e.runner, [], e.update
        adapt_s = time.perf_counter() - t0
        keep = ("update", "success_rate", "episodes", "mean_return", "entropy", "approx_kl", "policy_loss",
                "value_loss", "sps")
        hist = [{k: r[k] for k in keep} for r in hist]
        sr = [r["success_rate"] for r in hist if r["episodes"] > 0]
        info = {"subgoal": subgoal, "mode": self.ppo.cfg.mode, "updates": int(runner.update),
                "env_steps": int(runner.update) * self.ppo.cfg.batch_size, "adapt_s": adapt_s,
                "per_update_s": adapt_s / max(1, int(runner.update)), "init_s": init_s,
                "compile_s": compile_s, "compile_cached": cached,
                "train_success_first": sr[0] if sr else None, "train_success_last": sr[-1] if sr else None,
                "nonfinite_at": nonfinite, "history": hist}
        return runner.params, info


def _meta(cfg: StudyConfig, extra: Optional[dict]) -> dict:
    m = {"config": asdict(cfg), "ppo_config": {k: v for k, v in asdict(cfg.ppo_config("full")).items() if k != "mode"},
         "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()], "cpu_count": os.cpu_count(),
         "platform": platform.platform(), "jax": jax.__version__, "created": time.strftime("%Y-%m-%d %H:%M:%S"),
         "eval_protocol": {"worlds_per_subgoal": cfg.eval_trials, "steps": cfg.eval_steps, "biomes": list(cfg.biomes),
                           "seed": cfg.seed, "policy": "sampled from the masked logits",
                           "success": "subgoal_done at some step while alive"}}
    m.update(extra or {})
    return m


def _pct(x) -> Optional[float]:
    return None if x is None else round(100.0 * x, 1)


def _fmt(x, nd=1) -> str:
    return "–" if x is None else f"{x:.{nd}f}"


# --------------------------------------------------------------------------- study 1: Table 3
def _stage_label(i: int, s: str) -> str:
    return f"P_{i + 1} ({LABEL[s]})" if i == 0 else f"P_{i + 1} (+{LABEL[s]})"


def sequential_finetune(policy: Policy, params: dict, sp: StaticEnvParams, cfg: StudyConfig, key,
                        order=DEFAULT_ORDER, progress=None, out_dir=None, reverse: bool = True,
                        meta: Optional[dict] = None) -> dict:
    """Table 3: sequential monolithic fine-tuning of one shared policy (module docstring).

    Stage i (i = 1..len(order)) continues full-parameter PPO from P_{i-1}'s weights (P_0 = ``params``)
    on ``order[i-1]`` alone for ``cfg.ppo_updates`` updates of ``cfg.num_envs`` worlds, then P_i is
    evaluated.  ``reverse``: also the reversed order, from the same base.  ``key``: training.
    Returns ``{"study", "base", "orders": {"forward"|"reverse": {"order", "stages", "table",
    "steps_table"}}, "markdown", "files", "wall_s", ...}``; ``table`` is the paper's layout:
    ``{"columns": order, "rows": [{"model": "P_base"|"P_1 (Seed)"|..., "cells": {subgoal: success % or
    None}}]}``.  Every stage records the SHA-1 of the params it started from and ended with.
    """
    t_start = time.perf_counter()
    _check_world(policy, sp)
    order = _check_subgoals(order, "order")
    orders = {"forward": order}
    if reverse:
        orders["reverse"] = tuple(reversed(order))
    run = _PPORun(policy, sp, cfg, "full")
    worlds = _eval_worlds(cfg)
    res = {"study": "sequential_finetune", "reading": "cumulative = continued full-parameter PPO of the same weights, "
           "one subgoal per stage, fresh Adam state per stage", **_meta(cfg, meta)}
    with _Tracker(progress, planned_units("sequential", cfg, order=order, reverse=reverse), "sequential") as tr:
        res["base"], res["orders"] = sequential_core(
            params, orders, lambda p, s, k: run.adapt(p, s, k, tr),
            lambda p: evaluate(policy, p, sp, cfg, tr, worlds), key)
    res["markdown"] = _sequential_md(res)
    res["wall_s"] = time.perf_counter() - t_start
    _write(res, out_dir, "sequential", _plot_sequential)
    return res


def sequential_core(params: dict, orders: dict, adapt, evaluate_fn, key) -> tuple[dict, dict]:
    """The study's bookkeeping with training and evaluation injected (pure host code).

    ``orders``: {name: subgoal tuple}; ``adapt(params, subgoal, key) -> (params, info)``;
    ``evaluate_fn(params) -> {"subgoals": {s: {"success", "mean_steps", ...}}, ...}``.  Stage i of an
    order calls ``adapt`` on stage i-1's output (the base params for stage 1), with key
    ``fold_in(fold_in(key, order index), i)``.  -> (base entry, {name: {"order", "stages", "table",
    "steps_table"}}).
    """
    base = evaluate_fn(params)
    base_sha = _sha1(params)
    out = {}
    for oi, (oname, seq) in enumerate(orders.items()):
        prev, prev_sha, stages = params, base_sha, []
        k_order = jax.random.fold_in(key, oi)
        for i, s in enumerate(seq):
            new, info = adapt(prev, s, jax.random.fold_in(k_order, i))
            ev = evaluate_fn(new)
            new_sha = _sha1(new)
            stages.append({"stage": i + 1, "model": _stage_label(i, s), "trained_on": s, "seen": list(seq[:i + 1]),
                           "start_params_sha1": prev_sha, "end_params_sha1": new_sha,
                           "param_l2_change": _l2(new, prev), "train": info, "eval": ev})
            prev, prev_sha = new, new_sha
        out[oname] = {"order": list(seq), "stages": stages, **_tables(seq, base, stages)}
    return {"eval": base, "params_sha1": base_sha}, out


def _tables(seq, base, stages) -> dict:
    def rows(field, conv):
        out = [{"model": "P_base", "cells": {s: conv(base["subgoals"][s][field]) for s in seq}}]
        for st in stages:
            out.append({"model": st["model"], "cells": {s: conv(st["eval"]["subgoals"][s][field]) if s in st["seen"]
                                                        else None for s in seq}})
        return {"columns": list(seq), "rows": out}

    r1 = lambda x: None if x is None else round(x, 1)
    return {"table": rows("success", _pct), "steps_table": rows("mean_steps", r1)}


def _sequential_md(res) -> str:
    c = res["config"]
    lines = [f"Sequential full-parameter fine-tuning (Table 3): success % over {c['eval_trials']} worlds per subgoal "
             f"({', '.join(c['biomes'])}), {c['eval_steps']} steps; {c['ppo_updates']} PPO updates x "
             f"{c['num_envs']} worlds x {c['rollout_len']} steps per stage. '–' = not trained on it yet."]
    for oname, o in res["orders"].items():
        t = o["table"]
        lines += ["", f"**{oname} order**", "", "| Model | " + " | ".join(LABEL[s] for s in t["columns"]) + " |",
                  "|---|" + "---:|" * len(t["columns"])]
        for row in t["rows"]:
            lines.append(f"| {row['model']} | " + " | ".join(_fmt(row["cells"][s]) for s in t["columns"]) + " |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- study 2: Fig. 5
def head_vs_full(policy: Policy, params: dict, sp: StaticEnvParams, cfg: StudyConfig, key,
                 subgoals=("seeds", "dirt"), progress=None, out_dir=None, meta: Optional[dict] = None) -> dict:
    """Fig. 5: per subgoal, base (no adaptation) vs head-only PPO vs full PPO, same budget, same
    training key for both modes; each adaptation starts from ``params``.

    Returns ``{"study", "subgoals", "base", "results": {subgoal: {"base"|"head_only"|"full": {"success",
    "mean_steps", ...}}}, "trainable_params": {mode: n}, "compile_s": {mode: s}, "markdown", "files",
    "wall_s", ...}``.  Adaptation entries carry ``train`` (``adapt_s``: the PPO updates only, compile
    excluded; ``compile_s``: the ahead-of-time compile of the update chunk, timed separately;
    ``init_s``: runner init) and ``backbone_unchanged`` (SHA-1 of the backbone equal to the base's).
    """
    t_start = time.perf_counter()
    _check_world(policy, sp)
    subgoals = _check_subgoals(subgoals, "subgoals")
    modes = ("head_only", "full")
    runs = {m: _PPORun(policy, sp, cfg, m) for m in modes}
    worlds = _eval_worlds(cfg)
    rep = param_report(params)
    trainable = {"base": 0, "head_only": rep["head"]["params"], "full": rep["total"]["params"]}
    res = {"study": "head_vs_full", "subgoals": list(subgoals), "trainable_params": trainable,
           "param_report": rep, **_meta(cfg, meta)}
    with _Tracker(progress, planned_units("head_vs_full", cfg, subgoals=subgoals), "head_vs_full") as tr:
        res["base"], res["results"] = head_core(
            params, subgoals, {m: (lambda p, s, k, r=r: r.adapt(p, s, k, tr)) for m, r in runs.items()},
            lambda p: evaluate(policy, p, sp, cfg, tr, worlds), key)
    for r in res["results"].values():
        for m in modes:
            r[m]["trainable_params"] = trainable[m]
    res["compile_s"] = {m: runs[m].compiled_s() for m in modes}
    res["markdown"] = _head_md(res)
    res["wall_s"] = time.perf_counter() - t_start
    _write(res, out_dir, "head_vs_full", _plot_head_vs_full)
    return res


def head_core(params: dict, subgoals, adapts: dict, evaluate_fn, key) -> tuple[dict, dict]:
    """Bookkeeping of :func:`head_vs_full` with training and evaluation injected (pure host code).
    ``adapts``: {mode: adapt(params, subgoal, key) -> (params, info)}, each called from ``params`` with
    the same key ``fold_in(key, subgoal index)``.  -> (base eval, {subgoal: {"base", mode...}})."""
    base = evaluate_fn(params)
    bb_sha = _sha1(params["backbone"])
    results = {}
    for si, s in enumerate(subgoals):
        k = jax.random.fold_in(key, si)
        results[s] = {"base": dict(base["subgoals"][s])}
        for m, adapt in adapts.items():
            new, info = adapt(params, s, k)
            ev = evaluate_fn(new)
            results[s][m] = {**ev["subgoals"][s], "train": info, "eval_wall_s": ev.get("wall_s"),
                             "other_subgoals": {o: v["success"] for o, v in ev["subgoals"].items() if o != s},
                             "backbone_unchanged": _sha1(new["backbone"]) == bb_sha,
                             "params_changed": _sha1(new) != _sha1(params)}
    return base, results


def _head_md(res) -> str:
    c, tp = res["config"], res["trainable_params"]
    lines = [f"Head-only vs full-parameter PPO (Fig. 5): {c['ppo_updates']} updates x {c['num_envs']} worlds x "
             f"{c['rollout_len']} steps each; success % over {c['eval_trials']} worlds ({', '.join(c['biomes'])}), "
             f"{c['eval_steps']} steps. Adapt s = the PPO updates, compile excluded (compile: head-only "
             f"{res['compile_s'].get('head_only', 0):.1f} s, full {res['compile_s'].get('full', 0):.1f} s).", "",
             "| Subgoal | Base % | Head-only % | Full % | Head-only adapt s | Full adapt s | Head-only params | Full params |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for s, r in res["results"].items():
        lines.append(f"| {LABEL[s]} | {_fmt(_pct(r['base']['success']))} | {_fmt(_pct(r['head_only']['success']))} | "
                     f"{_fmt(_pct(r['full']['success']))} | {r['head_only']['train']['adapt_s']:.1f} | "
                     f"{r['full']['train']['adapt_s']:.1f} | {tp['head_only']:,} | {tp['full']:,} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- study 3: Fig. 1
def spread_summary(measure0, measure, collected, died_at) -> dict:
    """Per-trial ``counts`` (measure at the end - at reset), ``collected``, ``died`` and their statistics."""
    counts = (np.asarray(measure) - np.asarray(measure0)).astype(int)
    collected = np.asarray(collected).astype(int)
    return {"counts": counts.tolist(), "collected": collected.tolist(),
            "died": [bool(d >= 0) for d in np.asarray(died_at)],
            "mean": float(counts.mean()), "std": float(counts.std()), "min": int(counts.min()),
            "max": int(counts.max()), "median": float(np.median(counts)), "zero_trials": int((counts == 0).sum()),
            "collected_mean": float(collected.mean())}


def outcome_spread(policy: Policy, params: dict, sp: StaticEnvParams, cfg: StudyConfig, key, subgoal: str = "log",
                   trials: int = 48, steps: int = 1500, count: int = 64, biome: str = "forest", progress=None,
                   out_dir=None, meta: Optional[dict] = None) -> dict:
    """Fig. 1: ``trials`` independent worlds (biome ``biome``, worlds from ``key``) of the fixed row
    (verb and tag of ``tasks.SUBGOALS[subgoal]``, count ``count``), ``steps`` steps each, actions
    sampled from the base policy.  The world's own task is given the same large count so nothing
    ends early.  Per trial: ``counts`` = subgoal measure at the end minus at reset (frozen at death),
    ``collected`` = sum of its positive increments (differs only if items were used up, e.g. logs
    crafted), ``died``.  48 trials by default: with the default StudyConfig (4 x 12 evaluation worlds)
    the compiled evaluation is shared with the other two studies in one process.  Returns ``{"study", "row", "counts", "collected", "mean", "std", "min",
    "max", ... "markdown", "files"}``.
    """
    t_start = time.perf_counter()
    _check_world(policy, sp)
    _check_subgoal(subgoal)
    if biome not in BIOMES:
        raise ValueError(f"unknown biome {biome!r}; closest: {', '.join(content.closest(biome, BIOMES)) or '-'}; "
                         f"valid: {', '.join(BIOMES)}")
    for name, v in (("trials", trials), ("steps", steps), ("count", count)):
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
            raise ValueError(f"outcome_spread: {name}={v!r} must be an int >= 1")
    base_row = tasks.SUBGOALS[subgoal]
    row = tasks.subgoal_row(tasks.VERBS[int(base_row[0])], content.TAG_NAMES[int(base_row[1])], count)
    p = tasks.task_params(SUBGOAL_TASK[subgoal], biome=biome)
    p = p.replace(target_count=jnp.int32(max(count, int(p.target_count))))
    env_params = tasks.stack_params([p] * trials)
    rows = jnp.asarray(np.stack([row] * trials))
    with _Tracker(progress, planned_units("spread", cfg, steps=steps), "spread") as tr:
        t0 = time.perf_counter()
        c = _rollout(policy, params, sp, key, env_params, rows, steps, cfg.eval_chunk, tr)
        roll_s = time.perf_counter() - t0
    res = {"study": "outcome_spread", "subgoal": subgoal, "row": [int(x) for x in row],
           "row_text": row_text(row), "biome": biome,
           "trials": trials, "steps": steps, **spread_summary(c.measure0, c.measure, c.collected, c.died_at),
           "rollout_s": roll_s, **_meta(cfg, meta)}
    res["markdown"] = _spread_md(res)
    res["wall_s"] = time.perf_counter() - t_start
    _write(res, out_dir, "spread", _plot_spread)
    return res


def _spread_md(res) -> str:
    return (f"Outcome spread of the base controller (Fig. 1): `{res['row_text']}` in {res['biome']}, "
            f"{res['trials']} worlds x {res['steps']} steps, items per trial (held at the end minus at reset).\n\n"
            "| trials | mean | std | min | median | max | trials with 0 | deaths |\n"
            "|---:|---:|---:|---:|---:|---:|---:|---:|\n"
            f"| {res['trials']} | {res['mean']:.2f} | {res['std']:.2f} | {res['min']} | {res['median']:.1f} | "
            f"{res['max']} | {res['zero_trials']} | {sum(res['died'])} |\n")


# --------------------------------------------------------------------------- files and figures
def _write(res: dict, out_dir, name: str, plot) -> None:
    if out_dir is None:
        res["files"] = {}
        return
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    res["files"] = {"json": str(out / f"{name}.json"), "png": str(out / f"{name}.png")}
    fig = plot(res)
    tmp = out / f".{name}.png.tmp"
    fig.savefig(tmp, dpi=120, format="png")
    os.replace(tmp, out / f"{name}.png")
    write_json(out / f"{name}.json", res)


def _figure(w, h):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig


def _plot_sequential(res):
    orders = list(res["orders"].values())
    fig = _figure(5.2 * len(orders), 3.4)
    for k, o in enumerate(orders):
        ax = fig.add_subplot(1, len(orders), k + 1)
        t = o["table"]
        cols, rows = t["columns"], t["rows"]
        grid = np.array([[np.nan if r["cells"][s] is None else r["cells"][s] for s in cols] for r in rows], float)
        ax.imshow(np.ma.masked_invalid(grid), cmap="YlGn", vmin=0, vmax=100, aspect="auto")
        for i in range(len(rows)):
            for j in range(len(cols)):
                ax.text(j, i, "–" if np.isnan(grid[i, j]) else f"{grid[i, j]:.1f}", ha="center", va="center", fontsize=9)
        ax.set_xticks(range(len(cols)), [LABEL[s] for s in cols])
        ax.set_yticks(range(len(rows)), [r["model"] for r in rows])
        ax.set_title(f"{' > '.join(LABEL[s] for s in cols)} (success %)", fontsize=9)
    fig.suptitle("Sequential full-parameter fine-tuning (cf. Table 3)", fontsize=10)
    fig.tight_layout()
    return fig


def _plot_head_vs_full(res):
    subs = res["subgoals"]
    fig = _figure(1.8 + 2.2 * len(subs), 3.6)
    ax = fig.add_subplot(1, 1, 1)
    w, x = 0.26, np.arange(len(subs))
    for j, (m, lab, col) in enumerate((("base", "Base (no adaptation)", "#9e9e9e"), ("head_only", "Head-only", "#2e7d32"),
                                       ("full", "Full para.", "#1565c0"))):
        vals = [100 * res["results"][s][m]["success"] for s in subs]
        bars = ax.bar(x + (j - 1) * w, vals, w, label=lab, color=col)
        if m != "base":
            for b, s in zip(bars, subs):
                ax.annotate(f"{res['results'][s][m]['train']['adapt_s']:.0f}s", (b.get_x() + w / 2, b.get_height()),
                            ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, [LABEL[s] for s in subs])
    ax.set_ylabel("success % after adaptation")
    ax.set_ylim(0, 118)
    ax.set_xlabel("bar labels: adaptation wall s (compile excluded)", fontsize=7)
    tp = res["trainable_params"]
    ax.set_title(f"Head-only ({tp['head_only']:,} params) vs full ({tp['full']:,}) PPO; "
                 f"{res['config']['ppo_updates']} updates (cf. Fig. 5)", fontsize=8)
    ax.legend(fontsize=7, loc="upper left", ncol=3)
    fig.tight_layout()
    return fig


def _plot_spread(res):
    fig = _figure(5.0, 3.2)
    ax = fig.add_subplot(1, 1, 1)
    c, died = np.asarray(res["counts"]), np.asarray(res.get("died", [False] * len(res["counts"])), bool)
    x = np.arange(1, len(c) + 1)
    ax.scatter(x[~died], c[~died], s=18, color="#1565c0", zorder=3, label="alive at the end")
    if died.any():
        ax.scatter(x[died], c[died], s=22, marker="x", color="#6d4c41", zorder=3, label="died (count frozen)")
    ax.axhline(res["mean"], color="#c62828", lw=1, label=f"mean {res['mean']:.2f} ± {res['std']:.2f}")
    ax.set_xlabel("trial")
    ax.set_ylabel("target items collected")
    ax.yaxis.get_major_locator().set_params(integer=True)
    ax.set_title(f"Base controller, `{res['row_text']}`, {res['biome']}, {res['steps']} steps (cf. Fig. 1)", fontsize=8)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------- CLI
def _names(text: str, what: str) -> tuple[str, ...]:
    return _check_subgoals([s.strip() for s in text.split(",") if s.strip()], what)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.studies", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="study", required=True, metavar="{" + ",".join(STUDIES) + "}")
    parsers = {}
    for name, help_ in (("sequential", "Table 3: sequential full fine-tuning"),
                        ("head_vs_full", "Fig. 5: head-only vs full PPO"),
                        ("spread", "Fig. 1: outcome spread of the base controller")):
        p = sub.add_parser(name, help=help_)
        p.add_argument("--out", default=DEFAULT_OUT_DIR, help=f"output folder (default {DEFAULT_OUT_DIR})")
        p.add_argument("--checkpoint", default=DEFAULT_OUT, help=f"base controller (default {DEFAULT_OUT})")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="StudyConfig field: " + ", ".join(f.name for f in dataclasses.fields(StudyConfig)))
        p.add_argument("--no-progress", action="store_true")
        parsers[name] = p
    parsers["sequential"].add_argument("--order", default=",".join(DEFAULT_ORDER))
    parsers["sequential"].add_argument("--no-reverse", action="store_true", help="skip the reversed order")
    parsers["head_vs_full"].add_argument("--subgoals", default="seeds,dirt")
    sp_ = parsers["spread"]
    sp_.add_argument("--subgoal", default="log")
    sp_.add_argument("--trials", type=int, default=48)
    sp_.add_argument("--steps", type=int, default=1500)
    sp_.add_argument("--count", type=int, default=64)
    sp_.add_argument("--biome", default="forest")
    a = ap.parse_args(argv)
    p = parsers[a.study]
    try:
        cfg = StudyConfig.from_overrides(a.set)
        kw = {}
        if a.study == "sequential":
            kw = {"order": _names(a.order, "--order"), "reverse": not a.no_reverse}
        elif a.study == "head_vs_full":
            kw = {"subgoals": _names(a.subgoals, "--subgoals")}
        else:
            _check_subgoal(a.subgoal, "--subgoal")
            if a.biome not in BIOMES:
                raise ValueError(f"--biome {a.biome!r}: closest {', '.join(content.closest(a.biome, BIOMES)) or '-'}; "
                                 f"valid: {', '.join(BIOMES)}")
            for n in ("trials", "steps", "count"):
                if getattr(a, n) < 1:
                    raise ValueError(f"--{n} {getattr(a, n)} must be >= 1")
            kw = {"subgoal": a.subgoal, "trials": a.trials, "steps": a.steps, "count": a.count, "biome": a.biome}
        if not Path(a.checkpoint).exists():
            raise ValueError(f"--checkpoint {a.checkpoint!r} does not exist")
    except (ValueError, KeyError) as e:
        p.error(str(e).strip('"'))
    policy, params = load_pretrained(a.checkpoint)
    meta = {"checkpoint": a.checkpoint, "command": "python -m experiments.studies " + " ".join(sys.argv[1:] if argv is None else argv)}
    fn = {"sequential": sequential_finetune, "head_vs_full": head_vs_full, "spread": outcome_spread}[a.study]
    res = fn(policy, params, policy.sp, cfg, jax.random.PRNGKey(cfg.seed), progress=not a.no_progress,
             out_dir=a.out, meta=meta, **kw)
    print(res["markdown"])
    print(f"wall {res['wall_s']:.0f} s; wrote {', '.join(res['files'].values())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
