"""The base controller's training recipe: behaviour cloning, multi-subgoal PPO and the subgoal card
(Sec. 3.1; STEVE-1's role in the paper), as functions that ``experiments.build.train_base`` and the
studies (``experiments.studies``) call.

* :func:`make_bc` / :func:`behaviour_cloning`: goal-conditioned behaviour cloning of backbone + head on
  the teacher's demonstrations (``experiments.build.demos`` format): cross-entropy of the masked logits
  (``moec_jax.core.bc.bc_loss``) on the teacher's action given (observation, subgoal row); Adam, random
  minibatches, 5% held out.
* :func:`multi_subgoal_ppo`: PPO with full fine-tuning (``moec_jax.rl.ppo``, mode ``full``) on the PPO
  mix: world i is conditioned on subgoal ``PPO_SUBGOALS[i % 4]`` in biome ``PPO_BIOMES[(i // 4) % 2]``
  (plains and forest only; the paper's base controller is weak in some contexts, Fig. 1).
* :func:`evaluate_card`: every subgoal of ``tasks.SUBGOALS`` in every biome of ``envs.types.BIOMES``,
  ``eval_worlds`` fresh worlds each, actions sampled from the policy; success = ``tasks.subgoal_done``
  held at some step.

``PretrainConfig`` holds the recipe's knobs (``moec_jax.infra.config.apply_overrides`` takes ``--set``
items for it: its fields, ``net.<field>`` for NetworkConfig, ``ppo.<field>`` for PPOConfig).  The older BC-only command that
lived here (``python -m experiments.pretrain``) is retired: ``experiments.build.train_base`` builds the
shipped base controller from these pieces.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs import tasks
from envs.types import BIOMES, StaticEnvParams
from experiments.build.demos import DemoSet
from moec_jax.nets.pretrained import DEFAULT_BACKBONE
from moec_jax.core.bc import bc_loss
from moec_jax.infra.metrics import NullLogger, log_ppo_row
from moec_jax.nets.networks import NetworkConfig, Policy
from moec_jax.rl import rollout as rollout_lib
from moec_jax.rl.ppo import PPOConfig, make_train, train

SUBGOAL_TASK = {"seeds": "wheat_seeds", "dirt": "dirt", "flower": "flower", "log": "oak_log"}
PPO_SUBGOALS = tuple(tasks.SUBGOALS)  # seeds, dirt, flower, log
PPO_BIOMES = ("plains", "forest")  # the other four biomes are left thin on purpose
DEFAULT_OUT = DEFAULT_BACKBONE


@dataclass(frozen=True)
class PretrainConfig:
    """bc_*: behaviour cloning (steps, minibatch, Adam lr, held-out fraction); ppo_updates: multi-subgoal
    PPO updates after BC (0 = none); eval_worlds / eval_steps: evaluation per (subgoal, biome); seed;
    log_every: BC steps per jitted chunk (one log line each); net: the network; ppo: the optional
    multi-subgoal PPO after BC."""

    bc_steps: int = 3000
    bc_batch: int = 256
    bc_lr: float = 1e-3
    holdout: float = 0.05
    ppo_updates: int = 0
    eval_worlds: int = 4
    eval_steps: int = 1500
    eval_chunk: int = 250
    seed: int = 0
    log_every: int = 250
    net: NetworkConfig = NetworkConfig()
    ppo: PPOConfig = PPOConfig()

    def __post_init__(self):
        for f in ("bc_steps", "ppo_updates", "eval_steps"):
            if getattr(self, f) < 0:
                raise ValueError(f"PretrainConfig.{f}={getattr(self, f)} must be >= 0")
        for f in ("bc_batch", "eval_worlds", "eval_chunk", "log_every"):
            if getattr(self, f) < 1:
                raise ValueError(f"PretrainConfig.{f}={getattr(self, f)} must be >= 1")
        if not 0.0 <= self.holdout < 0.5:
            raise ValueError(f"PretrainConfig.holdout={self.holdout} must be in [0, 0.5)")
        if not self.bc_lr > 0:
            raise ValueError(f"PretrainConfig.bc_lr={self.bc_lr} must be > 0")


def static_params_for(demos: DemoSet) -> StaticEnvParams:
    """The demos' StaticEnvParams (from ``meta``), checked against the stored observation shapes."""
    meta = demos.meta
    d = meta.get("static_env_params") or meta.get("static_params") or meta.get("sp")
    sp = StaticEnvParams(**d) if isinstance(d, dict) else None
    wx, wy, _ = demos.obs.blocks.shape[1:]
    m = demos.obs.mob_kind.shape[1]
    if sp is None:
        sp = StaticEnvParams(obs_radius=(wx - 1) // 2, obs_half_height=(wy - 1) // 2, mob_capacity=m)
    if sp.window != tuple(demos.obs.blocks.shape[1:]) or sp.mob_capacity != m:
        raise ValueError(f"demos: static params give window {sp.window} / {sp.mob_capacity} mobs but the stored "
                         f"observations are {tuple(demos.obs.blocks.shape[1:])} / {m}")
    return sp


def demo_mix(demos: DemoSet) -> dict:
    """Transitions per subgoal name and biome (the documented data mix)."""
    names = {tuple(int(x) for x in row): n for n, row in tasks.SUBGOALS.items()}
    out: dict = {}
    for row, b in zip(map(tuple, demos.subgoal.tolist()), demos.biome.tolist()):
        n = names.get(row, f"verb{row[0]}_tag{row[1]}_x{row[2]}")
        out.setdefault(n, {}).setdefault(BIOMES[b] if 0 <= b < len(BIOMES) else str(b), 0)
        out[n][BIOMES[b] if 0 <= b < len(BIOMES) else str(b)] += 1
    return out


# --------------------------------------------------------------------------- behaviour cloning
def make_bc(policy: Policy, lr, batch: int, steps_per_chunk: int, smoothing: float = 0.0):
    """-> (opt, chunk(params, opt_state, key, data) -> (params, opt_state, (loss [S], acc [S])), evaluate).
    ``lr``: a float or an optax schedule; ``smoothing``: label smoothing of ``bc_loss``."""
    opt = optax.adam(lr)

    def apply_fn(p, o):
        return policy.apply(p, o[0], o[1])

    def loss_fn(p, obs, g, a):
        logits = apply_fn(p, (obs, g))[0]
        loss = bc_loss(apply_fn, p, (obs, g), a, obs.action_mask, jnp.ones(a.shape, jnp.float32), smoothing)
        return loss, jnp.mean((jnp.argmax(logits, -1) == a).astype(jnp.float32))

    def chunk(params, opt_state, key, data):
        obs, g, a = data
        n = a.shape[0]

        def step(carry, k):
            p, s = carry
            idx = jax.random.randint(k, (batch,), 0, n)
            take = lambda x: jnp.take(x, idx, axis=0)
            (loss, acc), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                p, jax.tree.map(take, obs), take(g), take(a))
            upd, s = opt.update(grads, s, p)
            return (optax.apply_updates(p, upd), s), (loss, acc)

        (params, opt_state), out = jax.lax.scan(step, (params, opt_state), jax.random.split(key, steps_per_chunk))
        return params, opt_state, out

    def evaluate(params, data):
        obs, g, a = data
        return loss_fn(params, obs, g, a)

    return opt, chunk, evaluate


def _to_device(demos: DemoSet, idx: np.ndarray):
    obs = demos.as_jax()
    take = lambda x: jnp.asarray(np.asarray(x)[idx])
    return (jax.tree.map(take, obs), jnp.asarray(demos.subgoal[idx], jnp.int32), jnp.asarray(demos.action[idx], jnp.int32))


def behaviour_cloning(policy: Policy, params: dict, demos: DemoSet, cfg: PretrainConfig, key, log=print,
                      metrics=None, smoothing: float = 0.0) -> tuple:
    """BC of backbone + head.  Returns (params, info dict).  ``metrics``: a ``moec_jax.infra.metrics`` logger
    (``bc/loss``, ``bc/acc`` per chunk, ``bc/heldout_loss``, ``bc/heldout_acc`` at the end);
    ``smoothing``: label smoothing over the legal actions (``moec_jax.core.bc.bc_loss``)."""
    metrics = metrics or NullLogger()
    n = len(demos)
    rng = np.random.default_rng(cfg.seed)
    perm = rng.permutation(n)
    n_hold = int(round(cfg.holdout * n)) if n >= 20 else 0
    hold, tr = perm[:n_hold], perm[n_hold:]
    train_data = _to_device(demos, np.sort(tr))
    chunk_len = min(cfg.log_every, max(cfg.bc_steps, 1))
    opt, chunk, evaluate = make_bc(policy, cfg.bc_lr, cfg.bc_batch, chunk_len, smoothing)
    chunk, evaluate = jax.jit(chunk), jax.jit(evaluate)
    opt_state = opt.init(params)
    done, hist, t0 = 0, [], time.perf_counter()
    while done < cfg.bc_steps:
        key, k = jax.random.split(key)
        params, opt_state, (loss, acc) = chunk(params, opt_state, k, train_data)
        done += chunk_len
        hist.append({"step": done, "loss": float(loss.mean()), "acc": float(acc.mean())})
        if not np.isfinite(hist[-1]["loss"]):
            raise FloatingPointError(f"behaviour cloning: non-finite loss at step {done}")
        metrics.scalars(done, {"loss": hist[-1]["loss"], "acc": hist[-1]["acc"]}, prefix="bc")
        log(f"bc step {done}/{cfg.bc_steps}: loss {hist[-1]['loss']:.4f} acc {hist[-1]['acc']:.3f} "
            f"({time.perf_counter() - t0:.0f}s)")
    info = {"steps": done, "batch": cfg.bc_batch, "lr": cfg.bc_lr, "train_transitions": int(tr.size),
            "heldout_transitions": int(hold.size), "history": hist, "wall_s": time.perf_counter() - t0}
    if n_hold:
        hl, ha = evaluate(params, _to_device(demos, np.sort(hold)))
        info.update(heldout_loss=float(hl), heldout_acc=float(ha))
        metrics.scalars(done, {"heldout_loss": info["heldout_loss"], "heldout_acc": info["heldout_acc"]}, prefix="bc")
    return params, info


# --------------------------------------------------------------------------- PPO and evaluation
def subgoal_batch(names: list[str], biomes: list[str]):
    """(EnvParams [N], subgoal rows [N, 3]) for world i: subgoal names[i] in biome biomes[i]."""
    ps = [tasks.task_params(SUBGOAL_TASK[s], biome=b) for s, b in zip(names, biomes)]
    return tasks.stack_params(ps), jnp.asarray(np.stack([tasks.SUBGOALS[s] for s in names]))


def multi_subgoal_ppo(policy: Policy, params: dict, sp: StaticEnvParams, ppo_cfg: PPOConfig, updates: int, key,
                      log=print, metrics=None):
    """Full fine-tuning PPO on the PPO mix (module docstring).  Returns (params, info dict).
    ``metrics``: a ``moec_jax.infra.metrics`` logger (``ppo/<UpdateMetrics field>`` and ``ppo/sps`` per update)."""
    metrics = metrics or NullLogger()
    ppo_cfg = ppo_cfg.replace(mode="full")
    n = ppo_cfg.num_envs
    names = [PPO_SUBGOALS[i % len(PPO_SUBGOALS)] for i in range(n)]
    biomes = [PPO_BIOMES[(i // len(PPO_SUBGOALS)) % len(PPO_BIOMES)] for i in range(n)]
    env_params, rows = subgoal_batch(names, biomes)
    ppo = make_train(ppo_cfg, sp, policy=policy)
    runner = ppo.init(key, params, env_params, rows)
    t0 = time.perf_counter()

    def show(r):
        log(f"ppo update {r['update']}: success {r['success_rate']:.3f} over {r['episodes']:.0f} episodes, "
            f"entropy {r['entropy']:.3f}, kl {r['approx_kl']:.4f}, sps {r['sps']:.0f}")
        log_ppo_row(metrics, r)

    runner, hist = train(ppo, runner, num_updates=updates, log=show)
    info = {"updates": len(hist), "config": asdict(ppo_cfg), "subgoals": list(PPO_SUBGOALS),
            "biomes": list(PPO_BIOMES), "history": hist, "wall_s": time.perf_counter() - t0,
            "env_steps": len(hist) * ppo_cfg.batch_size}
    return runner.params, info


def evaluate_card(policy: Policy, params: dict, sp: StaticEnvParams, cfg: PretrainConfig, key, log=print) -> dict:
    """Success per subgoal by biome (subgoal episodes of :mod:`moec_jax.rl.rollout`: a death is a
    failure): ``{"success": {subgoal: {biome: rate}}, "mean_steps_to_success": ..., ...}``."""
    names = [s for s in tasks.SUBGOALS for b in BIOMES for _ in range(cfg.eval_worlds)]
    biomes = [b for s in tasks.SUBGOALS for b in BIOMES for _ in range(cfg.eval_worlds)]
    env_params, rows = subgoal_batch(names, biomes)
    chunk = min(cfg.eval_chunk, max(cfg.eval_steps, 1))
    act = rollout_lib.network_policy(policy)
    k0, key = jax.random.split(key)
    init = jax.jit(lambda k, p, r: rollout_lib.reset_init(jax.random.split(k, r.shape[0]), p, sp, rows=r))
    run = jax.jit(lambda prm, k, c, p, r: rollout_lib.rollout(act, prm, k, c, p, sp, chunk, rows=r)[0])
    carry = init(k0, env_params, rows)
    t0, done = time.perf_counter(), 0
    while done < cfg.eval_steps:
        key, k = jax.random.split(key)
        carry = run(params, k, carry, env_params, rows)
        done += chunk
        log(f"eval step {done}/{cfg.eval_steps}: solved {int(carry.success.sum())}/{len(names)} "
            f"({time.perf_counter() - t0:.0f}s)")
    solved, first, died = np.asarray(carry.success), np.asarray(carry.first), np.asarray(carry.died_at) >= 0
    succ, steps = {}, {}
    for s in tasks.SUBGOALS:
        succ[s], steps[s] = {}, {}
        for b in BIOMES:
            m = np.array([(n == s) and (bb == b) for n, bb in zip(names, biomes)])
            succ[s][b] = float(solved[m].mean())
            steps[s][b] = float(first[m & solved].mean()) if (m & solved).any() else None
    return {"success": succ, "mean_steps_to_success": steps, "worlds_per_cell": cfg.eval_worlds,
            "max_steps": done, "died": int(died.sum()), "policy": "sampled from the masked logits",
            "loop": "moec_jax.rl.rollout (subgoal episodes; a death is a failure)",
            "wall_s": time.perf_counter() - t0}
