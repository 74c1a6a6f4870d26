"""PPO as one jitted scan (Sec. 3.3, Eq. 12-13, App. A.3, Table 5).

PureJaxRL's layout (``make_train`` -> pure functions, one ``lax.scan`` over updates, rollout scan
over vmapped worlds, epochs x shuffled minibatches as nested scans) with named pytree carries and a
typed config.  Two modes on one code path (``PPOConfig.mode``):

* ``"head_only"``: the backbone phi is frozen (Sec. 3.3 / App. A.3: "only head parameters are
  updated"); gradients and optimiser state exist only for ``params["head"]``, so every backbone leaf
  stays bit-identical.  The backbone features (z_o, z_g) are computed once per rollout and reused
  by all epochs.
* ``"full"``: backbone and head are trained (the monolithic fine-tuning baselines, pretraining).

Defaults are Table 5 (``PPOConfig.from_moec`` maps ``MoECConfig``'s PPO fields).  Not in the paper,
chosen as in PureJaxRL and marked so: ``num_minibatches``, ``max_grad_norm=0.5``, Adam ``eps=1e-5``,
per-minibatch advantage normalisation, an unclipped value loss ``0.5 * (V - R)^2``.

Truncation vs termination (``compute_gae``): a terminated step bootstraps with 0; a truncated step
bootstraps with V of the episode's *final* observation, which the env adapter returns before its
auto-reset (``subgoal_env.StepOut.final_obs``); that extra value pass runs under ``lax.cond`` only
on steps where some world was truncated.

Non-finite losses: an update whose loss or new parameters are not finite is not applied (params and
optimiser state stay at the last finite values) and ``RunnerState.nonfinite_at`` records the update
index; the host driver :func:`train` raises :class:`NonFiniteLossError` naming it after the chunk.
Nothing here is jitted except by the host driver :func:`train` (``jax.jit(ppo.update_chunk)``).
"""
from __future__ import annotations

import dataclasses
import math
import time
import typing
from dataclasses import dataclass
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import optax
from flax import struct

from moec_jax.core.config import MoECConfig
from moec_jax.nets.networks import NetworkConfig, Policy
from moec_jax.infra.sharding import constrain_worlds
from moec_jax.rl import sampling, sil
from moec_jax.rl.subgoal_env import RESET_TO, SHAPING, SubgoalEnv

PyTree = Any
MODES = ("head_only", "full")


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (Table 5 defaults; see the module docstring for what is not in the paper).

    Batch per update: ``num_envs * rollout_len`` transitions, split into ``num_minibatches``.
    ``updates_per_chunk`` updates run in one jitted scan between host logging points;
    ``total_updates`` is what :func:`train` runs by default.
    """

    num_envs: int = 64  # not in paper
    rollout_len: int = 128  # H (Table 5, App. A.3)
    epochs: int = 3  # Table 5
    num_minibatches: int = 4  # not in paper
    discount: float = 0.99  # Table 5 gamma
    gae_lambda: float = 0.95  # Table 5
    clip_eps: float = 0.2  # Table 5
    lr: float = 3e-4  # Table 5
    vf_coef: float = 0.5  # Table 5 c_vf
    ent_coef: float = 0.01  # Table 5 c_ent
    max_grad_norm: float = 0.5  # not in paper (PureJaxRL)
    adam_eps: float = 1e-5  # not in paper (PureJaxRL)
    normalize_advantages: bool = True  # not in paper (PureJaxRL)
    # not in paper: the first ``critic_warmup`` updates train only the value branch (the head's ``v_hidden`` and
    # ``v_out``): a new expert's critic is the base head's, which behaviour cloning never trained, so its first
    # advantages are mostly critic noise; 0 (off) by default
    critic_warmup: int = 0
    mode: str = "head_only"  # 'head_only' (Sec. 3.3) | 'full'
    episode_steps: int = 1500  # Table 5 short-task step limit, per subgoal episode
    reset_to: str = "fresh"  # 'fresh' | 'initial' (restore the saved failure state)
    reset_mode: str = "optimistic"  # VecEnv fresh-world policy: 'optimistic' | 'full'
    shaping: str = "none"  # 'none' (Eq. 13 only) | 'progress' (heuristic) | 'target' (potential-based, ours); off by default
    shaping_coef: float = 0.0
    death_penalty: float = 0.0  # not in paper (Eq. 13 has none): subtracted on a dying step (SubgoalEnv)
    novelty_coef: float = 0.0  # not in paper: count-based exploration bonus per step (SubgoalEnv), 0: off
    # not in paper (issue #43): self-imitation of the rollouts' own successes (Oh et al. 2018, ``moec_jax.rl.sil``):
    # after each update, ``sil_steps`` gradient steps of sil_coef * L_sil on ``sil_batch`` rows drawn from a
    # ``sil_capacity``-row buffer of the transitions with a positive return; head_only only; 0: off
    sil_coef: float = 0.0
    sil_value_coef: float = 0.01  # Oh et al.'s beta
    sil_capacity: int = 4096
    sil_steps: int = 4
    sil_batch: int = 256
    updates_per_chunk: int = 1
    total_updates: int = 10
    # not in paper: transitions (obs, cond, action) of the latest update's rollout kept in
    # RunnerState.sample (0: none); the BC store of a new expert's trajectories (App. A.4)
    sample_size: int = 0

    def __post_init__(self):
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            v, kind = getattr(self, f.name), hints[f.name]
            ok = isinstance(v, bool) if kind is bool else (
                isinstance(v, int) and not isinstance(v, bool) if kind is int else
                isinstance(v, (int, float)) and not isinstance(v, bool) if kind is float else isinstance(v, kind))
            if not ok:
                raise ValueError(f"PPOConfig.{f.name}={v!r}: expected {kind.__name__}")
        positive = ("num_envs", "rollout_len", "epochs", "num_minibatches", "lr", "clip_eps",
                    "max_grad_norm", "adam_eps", "episode_steps", "updates_per_chunk", "total_updates")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"PPOConfig.{name}={getattr(self, name)!r} must be > 0")
        for name in ("discount", "gae_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"PPOConfig.{name}={getattr(self, name)!r} must be in [0, 1]")
        if self.sample_size < 0:
            raise ValueError(f"PPOConfig.sample_size={self.sample_size!r} must be >= 0")
        for name in ("sil_capacity", "sil_steps", "sil_batch"):
            if not getattr(self, name) >= 1:
                raise ValueError(f"PPOConfig.{name}={getattr(self, name)!r} must be >= 1")
        if self.sil_coef and self.mode != "head_only":
            raise ValueError(f"PPOConfig.sil_coef={self.sil_coef!r} needs mode='head_only' (its buffer keeps the "
                             f"frozen backbone's features); got mode={self.mode!r}")
        for name in ("vf_coef", "ent_coef", "shaping_coef", "death_penalty", "sil_coef", "sil_value_coef"):
            if not (getattr(self, name) >= 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"PPOConfig.{name}={getattr(self, name)!r} must be finite and >= 0")
        for name, allowed in (("mode", MODES), ("reset_to", RESET_TO), ("shaping", SHAPING),
                              ("reset_mode", ("optimistic", "full"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"PPOConfig.{name}={getattr(self, name)!r}; allowed one of {allowed}")
        if self.batch_size % self.num_minibatches:
            raise ValueError(f"PPOConfig: num_envs * rollout_len = {self.batch_size} is not divisible by "
                             f"num_minibatches={self.num_minibatches}")

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.rollout_len

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    def replace(self, **kw) -> "PPOConfig":
        return dataclasses.replace(self, **kw)

    @classmethod
    def from_moec(cls, cfg: MoECConfig, **kw) -> "PPOConfig":
        """Table 5 values from ``MoECConfig`` (epochs, discount, lambda, clip, lr, c_vf, c_ent, H); the episode
        length stays ``episode_steps`` (Table 5's short limit, 1500) unless given."""
        base = dict(epochs=cfg.ppo_epochs, discount=cfg.discount, gae_lambda=cfg.gae_lambda,
                    clip_eps=cfg.clip_eps, lr=cfg.ppo_lr, vf_coef=cfg.vf_coef, ent_coef=cfg.ent_coef,
                    rollout_len=cfg.rollout_len)
        base.update(kw)
        return cls(**base)


# --------------------------------------------------------------------------- pure pieces
def compute_gae(reward, value, terminated, truncated, final_value, last_value, discount: float, lam: float):
    """Generalised advantage estimation with separate termination and truncation.

    Args (all ``[T, N]`` unless noted): reward f32; value f32 V(o_t) of the observation acted on;
    terminated / truncated bool (episode ended at step t); final_value f32 V(final observation of the
    episode), read only where truncated; last_value ``[N]`` f32 V(o_T) after the last step.
    Bootstrap: 0 where terminated, final_value where truncated, else V(o_{t+1}); the GAE recursion is
    cut at every episode end.
    Returns (advantages [T, N], value targets [T, N] = advantages + value).
    """
    next_value = jnp.concatenate([value[1:], last_value[None]], 0)
    next_value = jnp.where(truncated, final_value, next_value)
    next_value = jnp.where(terminated, 0.0, next_value)
    delta = reward + discount * next_value - value
    cont = 1.0 - (terminated | truncated).astype(jnp.float32)

    def body(gae, xs):
        d, c = xs
        gae = d + discount * lam * c * gae
        return gae, gae

    _, adv = jax.lax.scan(body, jnp.zeros_like(last_value), (delta, cont), reverse=True)
    return adv, adv + value


@struct.dataclass
class LossInfo:
    """Scalars f32: total, policy (Eq. 12), value, entropy, approx_kl (E[(r-1) - log r]), clip_frac."""

    total: jax.Array
    policy: jax.Array
    value: jax.Array
    entropy: jax.Array
    approx_kl: jax.Array
    clip_frac: jax.Array


def ppo_loss(logits, value, action, old_logp, advantage, target, clip_eps: float, vf_coef: float,
             ent_coef: float, normalize_advantages: bool = True):
    """Clipped PPO objective (Eq. 12) + c_vf * value loss - c_ent * entropy (Table 5 coefficients).

    Args: logits [B, A] f32 (masked: invalid = -1e9); value [B]; action i32 [B]; old_logp [B];
    advantage [B]; target [B] value targets.
    L_pi = -mean(min(rho A, clip(rho, 1-eps, 1+eps) A)), rho = exp(logp - old_logp), A normalised to
    zero mean / unit std over the minibatch if ``normalize_advantages``;
    L_v = 0.5 * mean((V - target)^2); H = mean entropy of softmax(logits).
    Returns (total f32, LossInfo).
    """
    logp_all = jax.nn.log_softmax(logits, -1)
    logp = jnp.take_along_axis(logp_all, action[:, None], -1)[:, 0]
    if normalize_advantages:
        advantage = (advantage - advantage.mean()) / (advantage.std() + 1e-8)
    log_ratio = logp - old_logp
    ratio = jnp.exp(log_ratio)
    pg = -jnp.mean(jnp.minimum(ratio * advantage, jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * advantage))
    v_loss = 0.5 * jnp.mean((value - target) ** 2)
    p = jnp.exp(logp_all)
    entropy = jnp.mean(-jnp.sum(jnp.where(p > 0, p * logp_all, 0.0), -1))
    total = pg + vf_coef * v_loss - ent_coef * entropy
    info = LossInfo(total, pg, v_loss, entropy, jnp.mean((ratio - 1) - log_ratio),
                    jnp.mean((jnp.abs(ratio - 1) > clip_eps).astype(jnp.float32)))
    return total, info


# --------------------------------------------------------------------------- carries
@struct.dataclass
class Transition:
    """One rollout step for N worlds (leaves [N, ...]; stacked to [T, N, ...] by the scan).

    obs: the observation acted on; cond: subgoal rows i32 [N, 3]; feats: (z_o, z_g) in head_only
    mode else None; action i32; logp / value / reward f32; terminated / truncated / success bool;
    final_value f32 (V of the final observation where truncated, else 0); episode_return f32
    (the finished episode's return where it ended, else 0).
    """

    obs: Any
    cond: jax.Array
    feats: Any
    action: jax.Array
    logp: jax.Array
    value: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    success: jax.Array
    final_value: jax.Array
    episode_return: jax.Array


@struct.dataclass
class RunnerState:
    """Everything one training run carries between updates.

    params {"backbone", "head"}; opt_state over the trainable part; env: the adapter's carry;
    obs [N] next observation; ep_return f32 [N] running return; key; update i32 updates done;
    nonfinite_at i32 first update whose loss was not finite (-1: none); sample: ``cfg.sample_size``
    transitions {"obs", "cond" i32 [S, 3], "action" i32 [S]} drawn from the latest update's rollout
    (zeros before the first update; None when ``sample_size`` is 0); sil: the self-imitation buffer
    (``moec_jax.rl.sil.SILBuffer``; None when ``sil_coef`` is 0).
    """

    params: PyTree
    opt_state: PyTree
    env: Any
    obs: Any
    ep_return: jax.Array
    key: jax.Array
    update: jax.Array
    nonfinite_at: jax.Array
    sample: Any = None
    sil: Any = None  # sil.SILBuffer when cfg.sil_coef > 0, else None


@struct.dataclass
class UpdateMetrics:
    """Per update, f32 scalars.  mean_return / success_rate over episodes that finished in this
    rollout (0 when none did; ``episodes`` says how many); success = subgoal completed (Eq. 13)."""

    mean_return: jax.Array
    success_rate: jax.Array
    episodes: jax.Array
    reward_per_step: jax.Array
    policy_loss: jax.Array
    value_loss: jax.Array
    entropy: jax.Array
    approx_kl: jax.Array
    clip_frac: jax.Array
    total_loss: jax.Array
    grad_norm: jax.Array
    finite: jax.Array
    sil_loss: jax.Array  # the last self-imitation step's L_sil (0 when off)
    sil_rows: jax.Array  # valid rows in the self-imitation buffer after this update's rollout (0 when off)


class NonFiniteLossError(FloatingPointError):
    """A PPO update produced a non-finite loss; ``runner`` holds the last finite parameters."""

    def __init__(self, message: str, runner: RunnerState, update: int):
        super().__init__(message)
        self.runner = runner
        self.update = update


def _tree_finite(tree) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)


# --------------------------------------------------------------------------- the algorithm
@dataclass(frozen=True)
class PPO:
    """PPO over an env adapter and a policy (both hashable; the whole object is a static jit arg).

    env: ``init(key, ...) -> (carry, obs)``, ``condition(carry) -> cond``,
         ``step(key, carry, action) -> (carry, next_obs, StepOut)`` (see ``subgoal_env.SubgoalEnv``).
    policy: ``features(bb_params, obs, cond)``, ``head_from_features(head_params, feats, obs)
         -> (masked logits [N, A], value [N])``  (see ``networks.Policy``).
    """

    cfg: PPOConfig
    policy: Any
    env: Any
    mesh: Any = None  # a jax.sharding.Mesh: minibatches are constrained to its world axis (moec_jax.infra.sharding)

    def optimizer(self) -> optax.GradientTransformation:
        return optax.chain(optax.clip_by_global_norm(self.cfg.max_grad_norm),
                           optax.adam(self.cfg.lr, eps=self.cfg.adam_eps))

    def trainable(self, params: dict) -> PyTree:
        return params["head"] if self.cfg.mode == "head_only" else params

    def combine(self, params: dict, trainable: PyTree) -> dict:
        return {"backbone": params["backbone"], "head": trainable} if self.cfg.mode == "head_only" else trainable

    def init(self, key: jax.Array, params: dict, *env_args, **env_kwargs) -> RunnerState:
        """A RunnerState from initial ``params`` ({"backbone", "head"}) and the env adapter's init args
        (for SubgoalEnv: batched EnvParams [N], subgoal rows [N, 3], optional initial_states [N])."""
        if set(params) != {"backbone", "head"}:
            raise ValueError(f"params must be {{'backbone': ..., 'head': ...}}, got keys {sorted(params)}")
        k_env, k_run = jax.random.split(key)
        carry, obs = self.env.init(k_env, *env_args, **env_kwargs)
        n, S = self.cfg.num_envs, self.cfg.sample_size
        sample = None
        if S:
            sample = {"obs": jax.tree.map(lambda x: jnp.zeros((S,) + x.shape[1:], x.dtype), obs),
                      "cond": jnp.zeros((S, 3), jnp.int32), "action": jnp.zeros((S,), jnp.int32)}
        return RunnerState(params=params, opt_state=self.optimizer().init(self.trainable(params)), env=carry,
                           obs=obs, ep_return=jnp.zeros((n,), jnp.float32), key=k_run,
                           update=jnp.int32(0), nonfinite_at=jnp.int32(-1), sample=sample,
                           sil=self._sil_buffer(params, carry, obs))

    def _sil_buffer(self, params, carry, obs):
        """An empty ``sil.SILBuffer`` shaped like this policy's features and observations, or None (off)."""
        if not self.cfg.sil_coef:
            return None
        feats = jax.eval_shape(self.policy.features, params["backbone"], obs, self.env.condition(carry))
        return sil.empty(self.cfg.sil_capacity, feats, obs)

    def _value(self, params, obs, cond):
        return self.policy.head_from_features(params["head"], self.policy.features(params["backbone"], obs, cond), obs)[1]

    def _final_values(self, truncated, params, final_obs, cond):
        """f32 [N]: V(final observation) where a world was truncated (the bootstrap of GAE), else 0.

        Computed only on steps where some world truncated (``lax.cond``).  Under ``jax.vmap`` (the B
        experts' PPO in one program, ``Pipeline.train_heads``) a batched predicate would turn that cond
        into a select that runs the backbone on every step (30 % of the vmapped rollout, measured); the
        custom batching rule keeps one cond, on whether any world of any batch member truncated."""

        def values(t, p, o, c):
            return jnp.where(t, self._value(p, o, c), 0.0)

        @jax.custom_batching.custom_vmap
        def final_values(t, p, o, c):
            return jax.lax.cond(t.any(), lambda: values(t, p, o, c), lambda: jnp.zeros(t.shape, jnp.float32))

        @final_values.def_vmap
        def _rule(axis_size, in_batched, t, p, o, c):
            axes = [jax.tree.map(lambda b: 0 if b else None, ib) for ib in in_batched]
            batched = jax.vmap(values, in_axes=tuple(axes))
            zeros = jnp.zeros((axis_size,) + t.shape[int(bool(in_batched[0])):], jnp.float32)
            return jax.lax.cond(t.any(), lambda: batched(t, p, o, c), lambda: zeros), True

        return final_values(truncated, params, final_obs, cond)

    def rollout(self, runner: RunnerState, key: jax.Array):
        """H steps of N worlds in one scan -> (runner, Transition [T, N, ...], last_value [N])."""
        params, pol, env = runner.params, self.policy, self.env
        keep_feats = self.cfg.mode == "head_only"

        def step(r: RunnerState, k):
            k_act, k_env = jax.random.split(k)
            cond = env.condition(r.env)
            feats = pol.features(params["backbone"], r.obs, cond)
            logits, value = pol.head_from_features(params["head"], feats, r.obs)
            action = sampling.categorical(k_act, logits).astype(jnp.int32)
            logp = jnp.take_along_axis(jax.nn.log_softmax(logits, -1), action[:, None], -1)[:, 0]
            carry, next_obs, out = env.step(k_env, r.env, action, )
            final_value = self._final_values(out.truncated, params, out.final_obs, cond)
            ep_ret = r.ep_return + out.reward
            done = out.terminated | out.truncated
            tr = Transition(obs=r.obs, cond=cond, feats=feats if keep_feats else None, action=action, logp=logp,
                            value=value, reward=out.reward, terminated=out.terminated, truncated=out.truncated,
                            success=out.success, final_value=final_value,
                            episode_return=jnp.where(done, ep_ret, 0.0))
            return r.replace(env=carry, obs=next_obs, ep_return=jnp.where(done, 0.0, ep_ret)), tr

        runner, traj = jax.lax.scan(step, runner, jax.random.split(key, self.cfg.rollout_len))
        last_value = self._value(params, runner.obs, env.condition(runner.env))
        return runner, traj, last_value

    def _minibatch_loss(self, trainable, params, mb: Transition, adv, target):
        full = self.combine(params, trainable)
        feats = mb.feats if self.cfg.mode == "head_only" else self.policy.features(full["backbone"], mb.obs, mb.cond)
        logits, value = self.policy.head_from_features(full["head"], feats, mb.obs)
        c = self.cfg
        return ppo_loss(logits, value, mb.action, mb.logp, adv, target, c.clip_eps, c.vf_coef, c.ent_coef,
                        c.normalize_advantages)

    def update(self, runner: RunnerState, _=None):
        """One PPO update: rollout, GAE, ``epochs`` x shuffled minibatches.  -> (runner, UpdateMetrics)."""
        c, opt = self.cfg, self.optimizer()
        key, k_roll, k_perm = jax.random.split(runner.key, 3)
        runner = runner.replace(key=key)
        runner, traj, last_value = self.rollout(runner, k_roll)
        adv, target = compute_gae(traj.reward, traj.value, traj.terminated, traj.truncated, traj.final_value,
                                  last_value, c.discount, c.gae_lambda)
        flat = jax.tree.map(lambda x: x.reshape((c.batch_size,) + x.shape[2:]), (traj, adv, target))
        params = runner.params
        sample = runner.sample
        if c.sample_size:  # fold_in: a key of its own, the update's other draws unchanged
            idx = jax.random.choice(jax.random.fold_in(k_perm, 1), c.batch_size, (c.sample_size,),
                                    replace=c.batch_size < c.sample_size)
            sample = jax.tree.map(lambda x: jnp.take(x, idx, axis=0),
                                  {"obs": flat[0].obs, "cond": flat[0].cond.astype(jnp.int32),
                                   "action": flat[0].action})
        grad_fn = jax.value_and_grad(self._minibatch_loss, has_aux=True)
        warm = runner.update < c.critic_warmup  # critic-only update: every gradient but the value branch's is 0

        def minibatch(carry, idx):
            trainable, opt_state = carry
            mb, a, t = jax.tree.map(lambda x: jnp.take(x, idx, axis=0), flat)
            # With a mesh the minibatch rows are split over its world axis (a data-parallel loss whose
            # gradient the compiler all-reduces); identity without one.
            mb, a, t = constrain_worlds((mb, a, t), self.mesh)
            (_, info), grads = grad_fn(trainable, params, mb, a, t)
            if c.critic_warmup:  # (static) Adam's moments of a zeroed leaf stay 0, so it does not move at all
                grads = jax.tree_util.tree_map_with_path(
                    lambda path, g: g if is_value_leaf(path) else jnp.where(warm, jnp.zeros_like(g), g), grads)
            updates, opt_state = opt.update(grads, opt_state, trainable)
            return (optax.apply_updates(trainable, updates), opt_state), (info, optax.tree.norm(grads))

        def epoch(carry, k):
            perm = jax.random.permutation(k, c.batch_size).reshape(c.num_minibatches, c.minibatch_size)
            return jax.lax.scan(minibatch, carry, perm)

        start = (self.trainable(params), runner.opt_state)
        (trainable, opt_state), (info, gnorm) = jax.lax.scan(epoch, start, jax.random.split(k_perm, c.epochs))
        buf, sil_losses = runner.sil, jnp.zeros((1,), jnp.float32)
        if c.sil_coef:  # (static) fold_in: keys of its own, the update's other draws unchanged
            # Monte Carlo returns: GAE with lambda = 1 and no critic (moec_jax.rl.sil)
            zeros = jnp.zeros_like(traj.reward)
            ret, _ = compute_gae(traj.reward, zeros, traj.terminated, traj.truncated, zeros, zeros[0], c.discount, 1.0)
            ret = ret.reshape(-1)
            buf = sil.insert(buf, flat[0].feats, flat[0].obs, flat[0].action, ret, ret > 0)
            (trainable, opt_state), sil_losses = jax.lax.scan(
                lambda carry, k: self._sil_step(carry, k, params, buf, warm), (trainable, opt_state),
                jax.random.split(jax.random.fold_in(k_perm, 2), c.sil_steps))
        finite = (_tree_finite(info) & _tree_finite(sil_losses) & _tree_finite(trainable)
                  & (runner.nonfinite_at < 0))
        trainable, opt_state = jax.tree.map(lambda n, o: jnp.where(finite, n, o), (trainable, opt_state), start)
        done = traj.terminated | traj.truncated
        n_done = done.sum().astype(jnp.float32)
        per = jnp.maximum(n_done, 1.0)
        metrics = UpdateMetrics(
            mean_return=traj.episode_return.sum() / per, success_rate=(traj.success & done).sum() / per,
            episodes=n_done, reward_per_step=traj.reward.mean(), policy_loss=info.policy.mean(),
            value_loss=info.value.mean(), entropy=info.entropy.mean(), approx_kl=info.approx_kl.mean(),
            clip_frac=info.clip_frac.mean(), total_loss=info.total.mean(), grad_norm=gnorm.mean(),
            finite=finite.astype(jnp.float32), sil_loss=sil_losses[-1],
            sil_rows=(buf.size() if c.sil_coef else jnp.int32(0)).astype(jnp.float32))
        bad_now = ~finite & (runner.nonfinite_at < 0)
        runner = runner.replace(params=self.combine(params, trainable), opt_state=opt_state,
                                update=runner.update + 1, sample=sample, sil=buf,
                                nonfinite_at=jnp.where(bad_now, runner.update, runner.nonfinite_at))
        return runner, metrics

    def _sil_step(self, carry, key, params, buf, warm):
        """One self-imitation gradient step (``moec_jax.rl.sil``) on ``sil_batch`` rows of ``buf`` ->
        ((trainable, opt_state), L_sil f32); during a critic warm-up only the value branch moves, as in PPO's."""
        c, opt = self.cfg, self.optimizer()
        trainable, opt_state = carry
        feats, obs, action, ret, valid = sil.sample(buf, key, c.sil_batch)

        def loss(tr):
            logits, value = self.policy.head_from_features(self.combine(params, tr)["head"], feats, obs)
            total, _ = sil.sil_loss(logits, value, action, ret, valid, c.sil_value_coef)
            return c.sil_coef * total

        value, grads = jax.value_and_grad(loss)(trainable)
        if c.critic_warmup:
            grads = jax.tree_util.tree_map_with_path(
                lambda path, g: g if is_value_leaf(path) else jnp.where(warm, jnp.zeros_like(g), g), grads)
        updates, opt_state = opt.update(grads, opt_state, trainable)
        return (optax.apply_updates(trainable, updates), opt_state), value / c.sil_coef

    def update_chunk(self, runner: RunnerState):
        """``cfg.updates_per_chunk`` updates in one scan -> (runner, UpdateMetrics with leaves [K])."""
        return jax.lax.scan(self.update, runner, None, length=self.cfg.updates_per_chunk)


VALUE_LAYERS = ("v_hidden", "v_out")  # the head's value branch (networks.Head)


def is_value_leaf(path) -> bool:
    """Whether a parameter path (``jax.tree_util`` keys) lies in the head's value branch."""
    return any(getattr(k, "key", None) in VALUE_LAYERS for k in path)


def make_train(cfg: PPOConfig, sp, net: NetworkConfig | None = None, policy: Policy | None = None) -> PPO:
    """PPO on VoxelCraft subgoals: ``SubgoalEnv`` (Eq. 13 rewards) + ``networks.Policy``.

    Use: ``ppo = make_train(cfg, sp)``; ``runner = ppo.init(key, params, env_params_N, subgoal_N3,
    initial_states=None)``; ``chunk = jax.jit(ppo.update_chunk)``; or the host driver :func:`train`.
    """
    policy = policy or Policy(net or NetworkConfig(), sp)
    env = SubgoalEnv(cfg.num_envs, sp, reset_to=cfg.reset_to, reset_mode=cfg.reset_mode,
                     episode_steps=cfg.episode_steps, shaping=cfg.shaping, shaping_coef=cfg.shaping_coef,
                     shaping_gamma=cfg.discount,
                     death_penalty=cfg.death_penalty, novelty_coef=cfg.novelty_coef)
    return PPO(cfg, policy, env)


def train(ppo: PPO, runner: RunnerState, num_updates: Optional[int] = None, chunk_fn: Optional[Callable] = None,
          log: Optional[Callable[[dict], None]] = None, mesh=None):
    """Host driver: run ``num_updates`` (default ``cfg.total_updates``, rounded up to whole chunks).

    # WARN: host loop (jits ``ppo.update_chunk`` once unless ``chunk_fn`` is given).
    Between chunks: metrics to the host (one dict per update, with ``sps`` = env steps / wall second
    of its chunk; the first chunk's ``sps`` includes compilation, flagged ``compiled_in_chunk``) and
    the non-finite check.  Raises :class:`NonFiniteLossError` naming the update index.
    ``mesh`` (a ``jax.sharding.Mesh`` from ``moec_jax.infra.sharding.make_mesh``): the runner's worlds are
    split over its ``"worlds"`` axis, params and optimiser state replicated, and the chunk is jitted
    with those shardings (``sharding.jit_update_chunk``); same program, same results up to float
    reduction order.  ``num_envs`` must be a multiple of the device count.
    Returns (runner, list of per-update dicts).
    """
    if mesh is not None:
        from moec_jax.infra import sharding
        ppo = dataclasses.replace(ppo, mesh=mesh)
        runner = sharding.shard_runner(runner, mesh)
        chunk_fn = chunk_fn or sharding.jit_update_chunk(ppo, runner, mesh)
    chunk_fn = chunk_fn or jax.jit(ppo.update_chunk)
    k = ppo.cfg.updates_per_chunk
    total = ppo.cfg.total_updates if num_updates is None else num_updates
    history = []
    for ci in range(-(-total // k)):
        t0 = time.perf_counter()
        new, m = jax.block_until_ready(chunk_fn(runner))
        dt = time.perf_counter() - t0
        bad = int(new.nonfinite_at)
        if bad >= 0:
            raise NonFiniteLossError(
                f"PPO update {bad}: non-finite loss or parameters (mode={ppo.cfg.mode}); parameters and "
                f"optimiser state were kept from before update {bad}", new, bad)
        m = jax.device_get(m)
        sps = k * ppo.cfg.batch_size / dt
        for j in range(k):
            row = {f: float(getattr(m, f)[j]) for f in UpdateMetrics.__dataclass_fields__}
            row.update(update=int(new.update) - k + j, sps=sps, compiled_in_chunk=ci == 0)
            history.append(row)
            if log:
                log(row)
        runner = new
    return runner, history
