"""Pretraining mechanics on a tiny synthetic demo set (random-policy transitions: a mechanics test, not a result)."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import tasks
from envs.types import BIOMES
from experiments import pretrain as pt
from experiments.demos import save_demos
from moec_jax.infra import metrics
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


def test_pretrain_bc_writes_checkpoint_and_card_and_loads_back(demo_path, tmp_path):
    cfg = pt.PretrainConfig(bc_steps=40, bc_batch=8, log_every=20, eval_steps=0, bc_lr=3e-3, net=NET)
    out = tmp_path / "backbone"
    lines = []
    with metrics.MetricsLogger(tmp_path / "logs") as ml:
        card = pt.pretrain(str(demo_path), str(out), cfg, log=lines.append, metrics=ml)
    hist = card["bc"]["history"]
    assert card["bc"]["steps"] == 40 and len(hist) == 2 and hist[-1]["loss"] < hist[0]["loss"]
    assert card["demos"]["transitions"] == T and card["demos"]["mix"]["dirt"]["plains"] == T // 2
    assert card["bc"]["heldout_transitions"] + card["bc"]["train_transitions"] == T
    on_disk = json.loads((out / "card.json").read_text())
    assert on_disk["bc"]["steps"] == 40 and on_disk["wall_s"] > 0
    policy, params = pt.load_pretrained(out)
    assert policy.cfg == NET and policy.sp == TINY and set(params) == {"backbone", "head"}
    assert card["params"]["total"]["params"] == sum(np.size(x) for x in jax.tree.leaves(params))
    # --log-dir / metrics: the BC curve as JSONL rows and TensorBoard scalars with the same tags and values.
    js, tb = metrics.read_jsonl(tmp_path / "logs"), metrics.read_tensorboard(tmp_path / "logs")
    assert set(js) == set(tb) == {"bc/loss", "bc/acc", "bc/heldout_loss", "bc/heldout_acc"}
    assert [s for s, _ in js["bc/loss"]] == [20, 40] and js["bc/loss"] == tb["bc/loss"]
    assert [v for _, v in js["bc/loss"]] == [h["loss"] for h in hist]


@pytest.mark.slow
def test_pretrain_with_ppo_and_eval_reports_success_by_subgoal_and_biome(demo_path, tmp_path):
    cfg = pt.PretrainConfig(bc_steps=10, bc_batch=8, log_every=10, ppo_updates=1, eval_worlds=1, eval_steps=6,
                            eval_chunk=6, net=NET, ppo=PPOConfig(num_envs=8, rollout_len=8, num_minibatches=2))
    card = pt.pretrain(str(demo_path), str(tmp_path / "b"), cfg, log=lambda s: None)
    assert card["ppo"]["updates"] == 1 and card["ppo"]["config"]["mode"] == "full"
    succ = card["eval"]["success"]
    assert set(succ) == set(tasks.SUBGOALS) and all(set(v) == set(BIOMES) for v in succ.values())
    assert all(0.0 <= r <= 1.0 for v in succ.values() for r in v.values())


def test_cli_rejects_bad_overrides_and_missing_demos(tmp_path):
    with pytest.raises(SystemExit):
        pt.main(["--bc-steps", "1", "--out", str(tmp_path / "x")])  # no --demos
    with pytest.raises(SystemExit):
        pt.main(["--set", "net.torsoo=3", "--bc-steps", "0"])
    cfg = pt.apply_overrides(pt.PretrainConfig(), ["bc_lr=0.01", "net.torso=64", "ppo.num_envs=8"])
    assert (cfg.bc_lr, cfg.net.torso, cfg.ppo.num_envs) == (0.01, 64, 8)
    with pytest.raises(ValueError, match="given twice"):
        pt.apply_overrides(pt.PretrainConfig(), ["bc_lr=0.01", "bc_lr=0.02"])


def test_cli_log_dir_opens_a_metrics_logger(tmp_path, monkeypatch):
    seen = {}

    def fake_pretrain(demos, out, cfg, metrics=None):
        seen["logger"] = metrics
        metrics.scalars(1, {"loss": 0.5}, prefix="bc")
        return {}

    monkeypatch.setattr(pt, "pretrain", fake_pretrain)
    log_dir = tmp_path / "logs"
    pt.main(["--bc-steps", "0", "--out", str(tmp_path / "b"), "--log-dir", str(log_dir)])
    assert isinstance(seen["logger"], metrics.MetricsLogger) and seen["logger"]._closed
    assert metrics.read_jsonl(log_dir) == metrics.read_tensorboard(log_dir) == {"bc/loss": [(1, 0.5)]}
    assert json.loads((log_dir / "notes.jsonl").read_text().splitlines()[0])["tag"] == "command"
