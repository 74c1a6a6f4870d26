"""The base recipe's mechanics (experiments.build.recipe) on a tiny synthetic demo set (random-policy transitions: a mechanics test, not a result)."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import tasks
from envs.types import BIOMES
from experiments.build import recipe as pt
from experiments.build.demos import load_demos, save_demos
from moec_jax.infra import metrics
from moec_jax.infra.config import apply_overrides
from moec_jax.nets.pretrained import load_pretrained, save_pretrained
from moec_jax.nets.networks import NetworkConfig
from moec_jax.rl.ppo import PPOConfig
from tests.conftest import TINY

T = 24


def synthetic_obs(n: int, seed: int = 0):
    """Random observations with the env's shapes and dtypes (no world needed)."""
    rng = np.random.default_rng(seed)
    obs = pt.Policy(NetworkConfig(), TINY).dummy_obs((n,))
    mask = rng.random(obs.action_mask.shape) < 0.3
    mask[:, :10] = True  # motor actions are always valid
    return obs.replace(blocks=rng.integers(0, 30, obs.blocks.shape).astype(np.uint8),
                       inventory=rng.integers(0, 4, obs.inventory.shape).astype(np.int32),
                       agent=rng.random(obs.agent.shape).astype(np.float32), action_mask=mask)


@pytest.fixture(scope="module")
def demo_path(tmp_path_factory):
    """T transitions: the 'teacher' attacks when block (0,0,0) is odd, else moves forward."""
    obs = synthetic_obs(T)
    acts = np.where(np.asarray(obs.blocks)[:, 0, 0, 0] % 2 == 1, 8, 1).astype(np.int32)
    rows = np.stack([tasks.SUBGOALS["dirt"]] * (T // 2) + [tasks.SUBGOALS["log"]] * (T - T // 2))
    start = np.zeros(T, bool)
    start[[0, T // 2]] = True
    path = tmp_path_factory.mktemp("demos") / "tiny.npz"
    save_demos(path, jax.device_get(obs), acts, rows, start, np.zeros(T, np.int32),
               {"static_env_params": dataclasses.asdict(TINY), "note": "synthetic, test only"})
    return path


NET = NetworkConfig(torso=32, head_hidden=32)


def test_behaviour_cloning_lowers_the_loss_logs_it_and_saves_a_loadable_checkpoint(demo_path, tmp_path):
    cfg = pt.PretrainConfig(bc_steps=40, bc_batch=8, log_every=20, eval_steps=0, bc_lr=3e-3, net=NET)
    demos = load_demos(demo_path)
    policy = pt.Policy(NET, pt.static_params_for(demos))
    params = jax.jit(policy.init)(jax.random.PRNGKey(0))
    with metrics.MetricsLogger(tmp_path / "logs") as ml:
        params, bc = pt.behaviour_cloning(policy, params, demos, cfg, jax.random.PRNGKey(1), lambda s: None, ml)
    hist = bc["history"]
    assert bc["steps"] == 40 and len(hist) == 2 and hist[-1]["loss"] < hist[0]["loss"]
    assert bc["heldout_transitions"] + bc["train_transitions"] == T
    assert pt.demo_mix(demos)["dirt"]["plains"] == T // 2
    out = save_pretrained(tmp_path / "backbone", params, policy, {"bc_steps": 40}, {"bc": bc})
    assert json.loads((out / "card.json").read_text())["bc"]["steps"] == 40
    policy2, params2 = load_pretrained(out)
    assert policy2.cfg == NET and policy2.sp == TINY and set(params2) == {"backbone", "head"}
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(params2)))
    # metrics: the BC curve as JSONL rows and TensorBoard scalars with the same tags and values.
    js, tb = metrics.read_jsonl(tmp_path / "logs"), metrics.read_tensorboard(tmp_path / "logs")
    assert set(js) == set(tb) == {"bc/loss", "bc/acc", "bc/heldout_loss", "bc/heldout_acc"}
    assert [s for s, _ in js["bc/loss"]] == [20, 40] and js["bc/loss"] == tb["bc/loss"]
    assert [v for _, v in js["bc/loss"]] == [h["loss"] for h in hist]


@pytest.mark.slow
def test_multi_subgoal_ppo_and_card_report_success_by_subgoal_and_biome(tmp_path):
    cfg = pt.PretrainConfig(eval_worlds=1, eval_steps=6, eval_chunk=6, net=NET)
    policy = pt.Policy(NET, TINY)
    params = jax.jit(policy.init)(jax.random.PRNGKey(0))
    ppo = PPOConfig(num_envs=8, rollout_len=8, num_minibatches=2)
    params, info = pt.multi_subgoal_ppo(policy, params, TINY, ppo, 1, jax.random.PRNGKey(1), lambda s: None)
    assert info["updates"] == 1 and info["config"]["mode"] == "full"
    succ = pt.evaluate_card(policy, params, TINY, cfg, jax.random.PRNGKey(2), lambda s: None)["success"]
    assert set(succ) == set(tasks.SUBGOALS) and all(set(v) == set(BIOMES) for v in succ.values())
    assert all(0.0 <= r <= 1.0 for v in succ.values() for r in v.values())


def test_recipe_config_takes_dotted_overrides():
    cfg = apply_overrides(pt.PretrainConfig(), ["bc_lr=0.01", "net.torso=64", "ppo.num_envs=8"])
    assert (cfg.bc_lr, cfg.net.torso, cfg.ppo.num_envs) == (0.01, 64, 8)
    with pytest.raises(ValueError, match="given twice"):
        apply_overrides(pt.PretrainConfig(), ["bc_lr=0.01", "bc_lr=0.02"])
