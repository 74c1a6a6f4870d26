"""``benchmarks.ppo_replay``: a PPO update on the replay of recorded timesteps equals the update on the real
environment whose timesteps were recorded (same keys, so the same actions), in both modes."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import ppo_replay
from envs import tasks
from moec_jax.rl.ppo import PPO, PPOConfig, make_train


@pytest.mark.parametrize("mode", ["head_only", "full"])
def test_replayed_update_equals_the_real_one(sp, mode):
    cfg = PPOConfig(num_envs=4, rollout_len=8, num_minibatches=2, epochs=1, mode=mode, episode_steps=5)
    ppo = make_train(cfg, sp)
    key = jax.random.PRNGKey(0)
    params = ppo.policy.init(key)
    env_params = tasks.stack_params([tasks.task_params("oak_log", biome=("plains", "forest")[i % 2]) for i in range(4)])
    runner = ppo.init(key, params, env_params, jnp.asarray(tasks.SUBGOALS["log"]))
    rec = jax.jit(lambda r, k: ppo_replay.record(ppo, r, k))(runner, ppo_replay.rollout_key(runner))
    assert bool(rec["out"].truncated.any())  # the recording crosses episode ends (5-step cap), bootstraps included
    replay = PPO(cfg, ppo.policy, ppo_replay.ReplayEnv(4))
    r_runner = replay.init(key, params, rec).replace(key=runner.key, opt_state=runner.opt_state)
    real, m_real = jax.jit(ppo.update)(runner)
    rep, m_rep = jax.jit(replay.update)(r_runner)
    same = jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), np.asarray(b)), real.params, rep.params)
    assert all(jax.tree.leaves(same))
    moved = jax.tree.map(lambda a, b: bool(np.any(np.asarray(a) != np.asarray(b))), real.params, params)
    assert any(jax.tree.leaves(moved))  # the update did something
    for f in ("policy_loss", "value_loss", "episodes", "success_rate"):
        assert np.array_equal(np.asarray(getattr(m_real, f)), np.asarray(getattr(m_rep, f))), f
    assert int(rep.env.t) == cfg.rollout_len
