"""Shared pieces of the three studies of monolithic control in VoxelCraft (paper Sec. 4.4 Table 3 / Fig. 5, and Fig. 1).

    python -m experiments.studies sequential   [--out DIR] [--checkpoint PATH] [--set key=value ...]
                                               [--order seeds,dirt,flower,log] [--no-reverse]
    python -m experiments.studies head_vs_full [--out DIR] ... [--subgoals seeds,dirt]
    python -m experiments.studies spread       [--out DIR] ... [--subgoal log] [--trials N] [--steps N]
                                               [--count N] [--biome forest]

All three start from a base controller (``experiments.build.recipe.load_pretrained``; the shipped
``moec_jax/checkpoints/backbone`` plays STEVE-1's role) and are host functions returning a JSON-able dict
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
episodes; ``subgoal_batch`` and the subgoal->task table come from :mod:`experiments.build.recipe`).

Compiled functions are cached per (PPO object) and (policy, world shape, chunk): one PPO chunk per
(mode, num_envs), compiled ahead of time (``jax.jit(...).lower(...).compile()``, timed) and reused by
every stage and study in the process.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from envs import content, tasks
from envs.types import BIOMES, StaticEnvParams
from envs.wrappers import VecEnv
from experiments.build.recipe import subgoal_batch
from moec_jax.infra.io import Progress, write_json
from moec_jax.nets.networks import Policy
from moec_jax.rl import ppo as ppo_lib
from moec_jax.rl import rollout as rollout_lib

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


def check_subgoal(name: str, what: str = "subgoal") -> str:
    if name not in tasks.SUBGOALS:
        near = content.closest(name, tasks.SUBGOALS)
        raise ValueError(f"unknown {what} {name!r}" + (f"; closest: {', '.join(near)}" if near else "")
                         + f"; valid: {', '.join(tasks.SUBGOALS)}")
    return name


def check_subgoals(names, what: str) -> tuple[str, ...]:
    names = tuple(names)
    if not names:
        raise ValueError(f"{what}: needs at least one subgoal")
    for n in names:
        check_subgoal(n, what)
    if len(set(names)) != len(names):
        raise ValueError(f"{what} {names}: a subgoal appears twice")
    return names


def check_world(policy: Policy, sp: StaticEnvParams):
    if policy.sp.window != sp.window or policy.sp.mob_capacity != sp.mob_capacity:
        raise ValueError(f"the policy was built for window {policy.sp.window} / {policy.sp.mob_capacity} mobs but the "
                         f"world gives {sp.window} / {sp.mob_capacity}; pass the policy's StaticEnvParams")


def chunking(steps: int, max_chunk: int) -> tuple[int, int]:
    """(chunk, n) with chunk * n == steps and chunk <= max_chunk, n as small as possible."""
    n = max(1, -(-steps // max_chunk))
    while steps % n:
        n += 1
    return steps // n, n


# --------------------------------------------------------------------------- progress
class Tracker:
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
    ev = chunking(cfg.eval_steps, cfg.eval_chunk)[1]
    if study == "sequential":
        n = len(kw.get("order", DEFAULT_ORDER)) * (2 if kw.get("reverse", True) else 1)
        return ev + n * (cfg.ppo_updates + ev)
    if study == "head_vs_full":
        n = len(kw.get("subgoals", ("seeds", "dirt")))
        return ev + 2 * n * (cfg.ppo_updates + ev)
    if study == "spread":
        return chunking(kw.get("steps", 1500), cfg.eval_chunk)[1]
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


def rollout(policy, params, sp, key, env_params, rows, steps, max_chunk, tracker) -> rollout_lib.RolloutCarry:
    chunk, n = chunking(steps, max_chunk)
    init, run = _eval_fns(policy, sp, chunk)
    k0, key = jax.random.split(key)
    carry = init(*reset_worlds(sp, k0, env_params), rows)
    for i in range(n):
        carry = run(params, jax.random.fold_in(key, i), carry, env_params, rows)
        jax.block_until_ready(carry.success)
        tracker.update(1)
    return jax.device_get(carry)


def eval_worlds(cfg: StudyConfig):
    names = [s for s in tasks.SUBGOALS for _ in range(cfg.eval_trials)]
    biomes = [cfg.biomes[j % len(cfg.biomes)] for _ in tasks.SUBGOALS for j in range(cfg.eval_trials)]
    env_params, rows = subgoal_batch(names, biomes)
    return names, biomes, env_params, rows


def _eval_key(cfg: StudyConfig):
    return jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 0xE7A1)


def evaluate_subgoals(policy: Policy, params: dict, sp: StaticEnvParams, cfg: StudyConfig, tracker=None, worlds=None) -> dict:
    """The shared protocol (module docstring) -> ``{"subgoals": {subgoal: {success, mean_steps, died,
    worlds, success_by_biome}}, "wall_s"}``; success in [0, 1], mean_steps (first success step) over
    solved worlds (None if none), died = worlds whose agent died."""
    tracker = tracker or Tracker(None, 1, "")
    names, biomes, env_params, rows = worlds or eval_worlds(cfg)
    t0 = time.perf_counter()
    c = rollout(policy, params, sp, _eval_key(cfg), env_params, rows, cfg.eval_steps, cfg.eval_chunk, tracker)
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
def sha1(tree) -> str:
    h = hashlib.sha1()
    for leaf in jax.tree.leaves(jax.device_get(tree)):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def param_distance(a, b) -> float:
    return float(math.sqrt(sum(float(jnp.sum((x.astype(jnp.float32) - y.astype(jnp.float32)) ** 2))
                               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))))


class PPORun:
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


def study_meta(cfg: StudyConfig, extra: Optional[dict]) -> dict:
    m = {"config": asdict(cfg), "ppo_config": {k: v for k, v in asdict(cfg.ppo_config("full")).items() if k != "mode"},
         "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()], "cpu_count": os.cpu_count(),
         "platform": platform.platform(), "jax": jax.__version__, "created": time.strftime("%Y-%m-%d %H:%M:%S"),
         "eval_protocol": {"worlds_per_subgoal": cfg.eval_trials, "steps": cfg.eval_steps, "biomes": list(cfg.biomes),
                           "seed": cfg.seed, "policy": "sampled from the masked logits",
                           "success": "subgoal_done at some step while alive"}}
    m.update(extra or {})
    return m


def pct(x) -> Optional[float]:
    return None if x is None else round(100.0 * x, 1)


def fmt(x, nd=1) -> str:
    return "–" if x is None else f"{x:.{nd}f}"



# --------------------------------------------------------------------------- files and figures
def write_study(res: dict, out_dir, name: str, plot) -> None:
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


def figure(w, h):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(w, h))
    FigureCanvasAgg(fig)
    return fig
