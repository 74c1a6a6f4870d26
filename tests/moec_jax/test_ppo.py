"""PPO (Eq. 12-13, Table 5): GAE and loss against NumPy, head-only freezing, learning, retracing, NaN guard."""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import batch_params, env as env_lib, tasks
from moec_jax import MoECConfig
from moec_jax.infra.config import apply_overrides
from moec_jax.nets.networks import Policy
from moec_jax.rl.ppo import NonFiniteLossError, PPOConfig, compute_gae, make_train, ppo_loss, train
from tests.conftest import TINY, flat_state


# --------------------------------------------------------------------------- config
def test_defaults_are_table5():
    c, m = PPOConfig(), MoECConfig()
    assert (c.epochs, c.discount, c.gae_lambda, c.clip_eps, c.lr, c.vf_coef, c.ent_coef, c.rollout_len) == (
        3, 0.99, 0.95, 0.2, 3e-4, 0.5, 0.01, 128)
    assert PPOConfig.from_moec(m) == c and c.episode_steps == 1500  # Table 5's short limit
    assert apply_overrides(PPOConfig(), ["lr=1e-3", "mode=full"]).lr == 1e-3


@pytest.mark.parametrize("kw, match", [({"mode": "both"}, "mode"), ({"num_minibatches": 3}, "divisible"),
                                       ({"discount": 1.5}, "discount"), ({"lr": 0.0}, "lr"),
                                       ({"death_penalty": -1.0}, "death_penalty"),
                                       ({"sil_coef": 1.0, "mode": "full"}, "head_only"),
                                       ({"sil_steps": 0}, "sil_steps"), ({"sil_coef": -1.0}, "sil_coef")])
def test_bad_config_names_field(kw, match):
    with pytest.raises(ValueError, match=match):
        PPOConfig(**kw)
    with pytest.raises(ValueError, match="valid keys"):
        apply_overrides(PPOConfig(), {"learning_rate": "1"})


# --------------------------------------------------------------------------- GAE
def gae_numpy(r, v, term, trunc, fv, last, g, lam):
    T, N = r.shape
    adv = np.zeros((T, N))
    for n in range(N):
        a = 0.0
        for t in reversed(range(T)):
            nxt = last[n] if t == T - 1 else v[t + 1, n]
            if trunc[t, n]:
                nxt = fv[t, n]
            if term[t, n]:
                nxt = 0.0
            delta = r[t, n] + g * nxt - v[t, n]
            a = delta + (0.0 if (term[t, n] or trunc[t, n]) else g * lam * a)
            adv[t, n] = a
    return adv, adv + v


def test_gae_matches_numpy_loop_with_termination_and_truncation():
    rng = np.random.default_rng(0)
    T, N = 9, 4
    r = (rng.random((T, N)) < 0.3).astype(np.float32)
    v = rng.normal(size=(T, N)).astype(np.float32)
    term = rng.random((T, N)) < 0.15
    trunc = (rng.random((T, N)) < 0.15) & ~term
    term[3, 0], trunc[5, 0] = True, True  # both kinds in one world
    fv = rng.normal(size=(T, N)).astype(np.float32)
    last = rng.normal(size=(N,)).astype(np.float32)
    adv, tgt = compute_gae(*map(jnp.asarray, (r, v, term, trunc, fv, last)), 0.99, 0.95)
    ref_adv, ref_tgt = gae_numpy(r, v, term, trunc, fv, last, 0.99, 0.95)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(tgt, ref_tgt, rtol=1e-5, atol=1e-5)


def test_gae_hand_computed_truncation_bootstraps_final_value():
    # One world, T = 2, gamma = 0.5, lambda = 1.  Step 0 is truncated with V(final obs) = 4:
    #   A_0 = r_0 + 0.5 * 4 - V_0 = 0 + 2 - 1 = 1 (no carry-over from step 1).
    # Step 1 terminates with reward 1:  A_1 = 1 + 0 - V_1 = 1 - 3 = -2.
    adv, tgt = compute_gae(jnp.array([[0.0], [1.0]]), jnp.array([[1.0], [3.0]]), jnp.array([[False], [True]]),
                           jnp.array([[True], [False]]), jnp.array([[4.0], [0.0]]), jnp.array([9.0]), 0.5, 1.0)
    np.testing.assert_allclose(np.asarray(adv)[:, 0], [1.0, -2.0])
    np.testing.assert_allclose(np.asarray(tgt)[:, 0], [2.0, 1.0])


# --------------------------------------------------------------------------- loss
def test_ppo_loss_on_fixed_batch_matches_hand_computation():
    # Two samples, three actions; action 2 of sample 1 is masked (-1e9).
    logits = np.array([[0.0, np.log(3.0), 0.0], [np.log(2.0), np.log(2.0), -1e9]], np.float32)
    # pi(.|0) = (0.2, 0.6, 0.2); pi(.|1) = (0.5, 0.5, 0)
    action = np.array([1, 0])
    old_logp = np.log(np.array([0.4, 0.5], np.float32))  # rho = (1.5, 1.0)
    adv = np.array([2.0, -1.0], np.float32)  # unnormalised
    value, target = np.array([0.5, 0.0], np.float32), np.array([1.5, 2.0], np.float32)
    total, info = ppo_loss(jnp.asarray(logits), jnp.asarray(value), jnp.asarray(action), jnp.asarray(old_logp),
                           jnp.asarray(adv), jnp.asarray(target), 0.2, 0.5, 0.01, normalize_advantages=False)
    # L_pi = -mean(min(1.5*2, 1.2*2), min(1.0*-1, 1.0*-1)) = -mean(2.4, -1) = -0.7
    # L_v = 0.5 * mean(1^2, 2^2) = 1.25
    # H = mean(-(2*0.2 ln 0.2 + 0.6 ln 0.6), ln 2) = mean(0.950271, 0.693147) = 0.821709
    ent = np.mean([-(2 * 0.2 * np.log(0.2) + 0.6 * np.log(0.6)), np.log(2.0)])
    np.testing.assert_allclose(info.policy, -0.7, rtol=1e-5)
    np.testing.assert_allclose(info.value, 1.25, rtol=1e-6)
    np.testing.assert_allclose(info.entropy, ent, rtol=1e-5)
    np.testing.assert_allclose(total, -0.7 + 0.5 * 1.25 - 0.01 * ent, rtol=1e-5)
    np.testing.assert_allclose(info.clip_frac, 0.5)  # |1.5 - 1| > 0.2 for sample 0 only
    kl = np.mean([(1.5 - 1) - np.log(1.5), 0.0])
    np.testing.assert_allclose(info.approx_kl, kl, rtol=1e-4)
    # With normalisation the advantages become (1, -1) (population std).
    _, info_n = ppo_loss(jnp.asarray(logits), jnp.asarray(value), jnp.asarray(action), jnp.asarray(old_logp),
                         jnp.asarray(adv), jnp.asarray(target), 0.2, 0.5, 0.01)
    np.testing.assert_allclose(info_n.policy, -np.mean([1.2 * 1.0, -1.0]), rtol=1e-4)


# --------------------------------------------------------------------------- training
TRACES = []


@dataclass(frozen=True)
class CountingPolicy(Policy):
    """Policy whose feature function records each trace (a Python side effect runs only when traced)."""

    def features(self, bb, obs, cond):
        TRACES.append(1)
        return super().features(bb, obs, cond)


N_ENVS = 16


@pytest.fixture(scope="module")
def setup():
    """Head-only PPO on ``mine dirt`` from a flat world saved state, the agent looking down (a short
    subgoal: look at the grass block, attack twice); episodes restart from the saved state."""
    cfg = PPOConfig(num_envs=N_ENVS, rollout_len=32, num_minibatches=2, updates_per_chunk=3, total_updates=6,
                    mode="head_only", episode_steps=24, reset_to="initial", lr=1e-3)
    ppo = make_train(cfg, TINY, policy=CountingPolicy(sp=TINY))
    params = ppo.policy.init(jax.random.PRNGKey(0))
    p = tasks.task_params("dirt").replace(hostile_spawn_rate=jnp.float32(0.0))
    s0, _ = jax.jit(lambda k: env_lib.reset(k, p, TINY))(jax.random.PRNGKey(3))
    s0 = flat_state(s0, TINY).replace(pitch=jnp.int32(2))
    init = jax.tree.map(lambda x: jnp.broadcast_to(x, (N_ENVS,) + x.shape), s0)
    runner = ppo.init(jax.random.PRNGKey(1), params, batch_params(p, N_ENVS), jnp.asarray(tasks.SUBGOALS["dirt"]),
                      initial_states=init)
    return ppo, jax.jit(ppo.update_chunk), runner


@pytest.fixture(scope="module")
def trained(setup):
    ppo, chunk, runner0 = setup
    traces = []
    counting = lambda r: (out := chunk(r), traces.append(len(TRACES)))[0]
    runner, hist = train(ppo, runner0, chunk_fn=counting)
    return runner0, runner, hist, traces


def test_learning_raises_subgoal_success(trained):
    _, runner, hist, _ = trained
    first, last = hist[0]["success_rate"], np.mean([h["success_rate"] for h in hist[-2:]])
    assert last >= 0.8 and last > first + 0.3, [round(h["success_rate"], 3) for h in hist]
    assert all(h["finite"] == 1.0 for h in hist) and int(runner.update) == 6


def test_head_only_leaves_every_backbone_leaf_bit_identical(trained):
    runner0, runner, _, _ = trained
    b0, b1 = jax.tree.leaves(runner0.params["backbone"]), jax.tree.leaves(runner.params["backbone"])
    assert len(b0) == len(b1) > 0
    assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(b0, b1))
    h0, h1 = jax.tree.leaves(runner0.params["head"]), jax.tree.leaves(runner.params["head"])
    assert any(not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(h0, h1))
    # the optimiser state covers the head only
    n_opt = sum(np.size(x) for x in jax.tree.leaves(runner.opt_state))
    n_head = sum(np.size(x) for x in h0)
    assert n_opt < 3 * n_head


def test_no_retracing_across_updates(trained):
    *_, traces = trained
    assert len(traces) == 2 and traces[0] > 0 and traces[1] == traces[0], traces


def test_kept_sample_is_drawn_from_the_rollout_without_changing_training(setup, trained):
    """``sample_size``: the runner keeps that many transitions of its latest rollout (the BC store's
    sample) from a key of its own, so the trained parameters equal those of a run that keeps none."""
    ppo, _, runner0 = setup
    runner0_ref, runner_ref, _, _ = trained
    ppo_s = make_train(ppo.cfg.replace(sample_size=20), TINY, policy=ppo.policy)
    r = ppo_s.init(jax.random.PRNGKey(1), runner0.params, batch_params(
        tasks.task_params("dirt").replace(hostile_spawn_rate=jnp.float32(0.0)), N_ENVS),
        jnp.asarray(tasks.SUBGOALS["dirt"]), initial_states=runner0.env.initial)
    assert r.sample["action"].shape == (20,) and not np.asarray(r.sample["action"]).any()  # zeros before any update
    chunk = jax.jit(ppo_s.update_chunk)
    r, _ = chunk(r)
    first = np.asarray(r.sample["action"])
    r, _ = chunk(r)
    same = jax.tree.map(lambda a, b: np.array_equal(np.asarray(a), np.asarray(b)), r.params, runner_ref.params)
    assert all(jax.tree.leaves(same))  # the sample's key is its own: training is unchanged
    assert np.array_equal(np.asarray(r.sample["cond"]), np.broadcast_to(np.asarray(tasks.SUBGOALS["dirt"]), (20, 3)))
    assert not np.array_equal(first, np.asarray(r.sample["action"]))  # redrawn from each new rollout
    assert jax.tree.leaves(r.sample["obs"])[0].shape[0] == 20


def test_nonfinite_loss_stops_with_the_update_step_and_keeps_params(setup):
    ppo, chunk, runner0 = setup
    head = jax.tree.map(lambda x: x, runner0.params["head"])
    head["pi_out"]["bias"] = head["pi_out"]["bias"].at[0].set(jnp.nan)
    bad = runner0.replace(params={**runner0.params, "head": head}, update=jnp.int32(5))
    with pytest.raises(NonFiniteLossError, match="PPO update 5") as e:
        train(ppo, bad, num_updates=3, chunk_fn=chunk)
    kept = e.value.runner
    assert e.value.update == 5 and int(kept.nonfinite_at) == 5
    for a, b in zip(jax.tree.leaves(bad.params), jax.tree.leaves(kept.params)):
        assert np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)


def test_subgoal_env_caps_each_world_at_its_own_limit(sp, jit_reset, params):
    """Per-world episode caps (each expert's failure budget): world 0 truncates after 3 steps,
    world 1 after 5, and both restart from their saved state."""
    from envs import actions as A
    from moec_jax.rl.subgoal_env import SubgoalEnv
    env = SubgoalEnv(2, sp, reset_to="initial", episode_steps=100)
    state = jit_reset(jax.random.PRNGKey(0), params)[0]
    states = jax.tree.map(lambda x: jnp.stack([x, x]), state)
    p2 = jax.tree.map(lambda x: jnp.stack([x, x]), params)
    row = tasks.subgoal_row("mine", "diamond", 1)  # not reachable in 6 steps
    carry, _ = env.init(jax.random.PRNGKey(1), p2, row, initial_states=states, limits=jnp.array([3, 5]))
    step = jax.jit(env.step)
    truncs = []
    for t in range(6):
        carry, _, out = step(jax.random.PRNGKey(t), carry, jnp.full((2,), A.NOOP, jnp.int32))
        truncs.append(np.asarray(out.truncated))
    truncs = np.array(truncs)
    np.testing.assert_array_equal(np.flatnonzero(truncs[:, 0]), [2, 5])  # every third step
    np.testing.assert_array_equal(np.flatnonzero(truncs[:, 1]), [4])
    np.testing.assert_array_equal(np.asarray(carry.ep_len), [0, 1])


def test_subgoal_env_bank_starts_each_episode_from_the_next_world(sp, jit_reset, params):
    """A bank ``initial_states [N, S]`` (issue #43): world i's episode e starts from ``bank[i, e % S]`` with that
    start's own cap (``limits [N, S]``), so its first S episodes are S different worlds."""
    from envs import actions as A
    from moec_jax.rl.subgoal_env import SubgoalEnv
    env = SubgoalEnv(2, sp, reset_to="initial", episode_steps=100)
    worlds = [jit_reset(jax.random.PRNGKey(10 + i), params)[0] for i in range(6)]
    bank = jax.tree.map(lambda *xs: jnp.stack(xs).reshape((2, 3) + xs[0].shape), *worlds)
    p2 = jax.tree.map(lambda x: jnp.stack([x, x]), params)
    row = tasks.subgoal_row("mine", "diamond", 1)  # not reachable in these steps
    caps = jnp.array([[1, 2, 1], [2, 2, 2]])
    carry, obs = env.init(jax.random.PRNGKey(1), p2, row, initial_states=bank, limits=caps)
    step = jax.jit(env.step)
    which = lambda c: [next(k for k in range(6) if np.array_equal(np.asarray(c.state.blocks[i]),  # noqa: E731
                                                                   np.asarray(worlds[k].blocks))) for i in range(2)]
    starts = [which(carry)]
    for t in range(5):
        carry, _, out = step(jax.random.PRNGKey(t), carry, jnp.full((2,), A.NOOP, jnp.int32))
        starts.append(which(carry) if bool(out.truncated.any()) else None)
    # world 0: caps 1, 2, 1 -> restarts after steps 1, 3, 4, 5 from slots 1, 2, 0, 1 (worlds 1, 2, 0, 1)
    assert [s[0] for s in starts if s is not None][:1] == [0] and starts[1][0] == 1 and starts[3][0] == 2
    assert starts[4][0] == 0 and starts[5][0] == 1
    assert starts[2][1] == 4 and starts[4][1] == 5  # world 1: every second step, slots 1, 2
    np.testing.assert_array_equal(np.asarray(carry.draws), [5, 3])


def test_subgoal_env_restore_equals_the_select_over_all_worlds(sp, jit_reset, params):
    """``SubgoalEnv._restore`` (scatter of at most ``restore_rows`` finished worlds, else a select) gives the
    worlds of ``_where(done, start, state)``, with and without a bank, for 0, 1, k, k + 1 and all finished."""
    from moec_jax.rl.subgoal_env import SubgoalEnv, _where, observe_states
    n, S = 32, 3
    env = SubgoalEnv(n, sp, reset_to="initial")
    k = env.restore_rows
    assert k == 2
    one = jit_reset(jax.random.PRNGKey(0), params)[0]
    grow = lambda x, m: jnp.broadcast_to(x, (m,) + x.shape)  # noqa: E731
    state = jax.tree.map(lambda x: grow(x, n), one)
    state = state.replace(step=jnp.arange(n, dtype=jnp.int32), pos=state.pos + jnp.arange(n)[:, None] % 3)
    bank = jax.tree.map(lambda x: grow(x, n * S).reshape((n, S) + x.shape), one)
    bank = bank.replace(step=1000 + jnp.arange(n * S, dtype=jnp.int32).reshape(n, S),
                        blocks=bank.blocks.at[:, :, 0, 0, 0].set(jnp.arange(n * S, dtype=jnp.uint8).reshape(n, S)))
    p_n = jax.tree.map(lambda x: grow(x, n), params)
    obs = observe_states(state, p_n, sp)
    flat = lambda t: jax.tree.map(lambda x: x.reshape((n * S,) + x.shape[2:]), t)  # noqa: E731
    bank_obs = jax.tree.map(lambda x: x.reshape((n, S) + x.shape[1:]),
                            observe_states(flat(bank), jax.tree.map(lambda x: jnp.repeat(x, S, 0), p_n), sp))
    slot = jnp.arange(n, dtype=jnp.int32) % S
    rows = jnp.arange(n)
    first = lambda t: jax.tree.map(lambda x: x[:, 1], t)  # noqa: E731
    restore = jax.jit(env._restore)
    rng = np.random.default_rng(0)
    for m in (0, 1, k, k + 1, n):
        done = jnp.asarray(np.isin(np.arange(n), rng.choice(n, m, replace=False)))
        for ini, ini_obs, sl in ((bank, bank_obs, slot), (first(bank), first(bank_obs), None)):
            got = restore(done, state, obs, ini, ini_obs, sl)
            pick = (lambda t: jax.tree.map(lambda x: x[rows, sl], t)) if sl is not None else (lambda t: t)
            want = (_where(done, pick(ini), state), _where(done, pick(ini_obs), obs))
            for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
            assert int((np.asarray(got[0].step) >= 1000).sum()) == m
    # Under vmap (the experts' PPO): one member with few finished and one with many, each as the select gives.
    dones = jnp.stack([jnp.asarray(np.arange(n) < 1), jnp.asarray(np.arange(n) < k + 3)])
    two = lambda t: jax.tree.map(lambda x: jnp.stack([x, x]), t)  # noqa: E731
    got = jax.jit(jax.vmap(env._restore))(dones, two(state), two(obs), two(bank), two(bank_obs), two(slot))
    for b in range(2):
        want = (_where(dones[b], jax.tree.map(lambda x: x[rows, slot], bank), state),
                _where(dones[b], jax.tree.map(lambda x: x[rows, slot], bank_obs), obs))
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
            np.testing.assert_array_equal(np.asarray(x)[b], np.asarray(y))
    # both members within restore_rows: the scatter path, batched
    few_dones = jnp.stack([jnp.asarray(np.arange(n) < 1), jnp.asarray(np.arange(n) < k)])
    got = jax.jit(jax.vmap(env._restore, in_axes=(0, 0, 0, None, None, None)))(
        few_dones, two(state), two(obs), bank, bank_obs, slot)
    for b in range(2):
        want = _where(few_dones[b], jax.tree.map(lambda x: x[rows, slot], bank), state)
        for x, y in zip(jax.tree.leaves(got[0]), jax.tree.leaves(want)):
            np.testing.assert_array_equal(np.asarray(x)[b], np.asarray(y))


def test_subgoal_env_death_penalty_only_on_the_dying_step(sp, jit_reset, params):
    """``death_penalty`` (not in the paper, off by default): world 0 stands in lava with 4 health and dies on the
    first step (reward -0.5 there, terminated); world 1 with full health takes lava damage and lives (reward 0);
    the default env gives the dying world 0, as Eq. 13 does."""
    from envs import actions as A, env as env_lib
    from moec_jax.rl.subgoal_env import SubgoalEnv
    state = jit_reset(jax.random.PRNGKey(0), params)[0]
    lava = state.replace(blocks=state.blocks.at[tuple(np.asarray(state.pos))].set(env_lib.B["lava"]))
    states = jax.tree.map(lambda x: jnp.stack([x, x]), lava)
    states = states.replace(health=jnp.array([4.0, 20.0], jnp.float32))
    p2 = jax.tree.map(lambda x: jnp.stack([x, x]), params)
    row = tasks.subgoal_row("mine", "diamond", 1)
    noop = jnp.full((2,), A.NOOP, jnp.int32)
    got = {}
    for pen in (0.0, 0.5):
        env = SubgoalEnv(2, sp, reset_to="initial", episode_steps=100, death_penalty=pen)
        carry, _ = env.init(jax.random.PRNGKey(1), p2, row, initial_states=states)
        _, _, out = jax.jit(env.step)(jax.random.PRNGKey(2), carry, noop)
        got[pen] = out
    np.testing.assert_array_equal(np.asarray(got[0.5].reward), [-0.5, 0.0])
    np.testing.assert_array_equal(np.asarray(got[0.0].reward), [0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(got[0.5].terminated), [True, False])
    with pytest.raises(ValueError, match="death_penalty"):
        SubgoalEnv(2, sp, death_penalty=float("nan"))


def test_critic_warmup_moves_only_the_value_branch_then_everything(setup):
    """PPOConfig.critic_warmup: the first updates change the head's v_hidden / v_out and nothing else (the
    other leaves bit-identical, Adam's moments of a zeroed gradient stay 0); the next update moves the policy."""
    from moec_jax.rl.ppo import is_value_leaf
    ppo, _, runner0 = setup
    warm = make_train(ppo.cfg.replace(critic_warmup=2, updates_per_chunk=1), TINY, policy=ppo.policy)
    step = jax.jit(warm.update)
    r1, _ = step(runner0)
    r2, _ = step(r1)
    r3, _ = step(r2)

    def moved(a, b):
        flat_a = jax.tree_util.tree_flatten_with_path(a.params["head"])[0]
        flat_b = jax.tree.leaves(b.params["head"])
        return {jax.tree_util.keystr(p): not np.array_equal(np.asarray(x), np.asarray(y))
                for (p, x), y in zip(flat_a, flat_b)}, {jax.tree_util.keystr(p): is_value_leaf(p) for p, _ in flat_a}

    for a, b in ((runner0, r1), (r1, r2)):
        m, value = moved(a, b)
        assert any(m[k] for k in m if value[k]) and not any(m[k] for k in m if not value[k]), m
    m, value = moved(r2, r3)
    assert any(m[k] for k in m if not value[k]), m  # past the warm-up the policy trains too
    assert all(np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(jax.tree.leaves(runner0.params["backbone"]), jax.tree.leaves(r3.params["backbone"])))


def test_self_imitation_fills_its_buffer_from_successes_and_trains_only_the_head(setup, trained):
    """PPOConfig.sil_coef > 0 (moec_jax.rl.sil): the buffer holds this run's transitions that a success followed
    (their returns positive, at most 1), the head moves away from the plain PPO run's, the backbone not at all;
    off (the ``trained`` fixture) the runner carries no buffer and reports 0."""
    ppo, _, runner0 = setup
    _, runner_ref, hist_ref, _ = trained
    assert runner_ref.sil is None and all(h["sil_rows"] == 0.0 and h["sil_loss"] == 0.0 for h in hist_ref)
    on = make_train(ppo.cfg.replace(sil_coef=1.0, sil_capacity=256, sil_batch=32, sil_steps=2), TINY, policy=ppo.policy)
    r = on.init(jax.random.PRNGKey(1), runner0.params, batch_params(
        tasks.task_params("dirt").replace(hostile_spawn_rate=jnp.float32(0.0)), N_ENVS),
        jnp.asarray(tasks.SUBGOALS["dirt"]), initial_states=runner0.env.initial)
    assert int(r.sil.size()) == 0
    r, hist = train(on, r, num_updates=6)
    rows = [h["sil_rows"] for h in hist]
    assert rows[0] > 0 and rows == sorted(rows) and rows[-1] <= 256, rows
    n = int(r.sil.size())
    ret = np.asarray(r.sil.ret)[:n]
    assert (ret > 0).all() and (ret <= 1.0).all()
    assert all(np.isfinite(h["sil_loss"]) for h in hist) and all(h["finite"] == 1.0 for h in hist)
    assert all(np.array_equal(np.asarray(a), np.asarray(b))
               for a, b in zip(jax.tree.leaves(runner0.params["backbone"]), jax.tree.leaves(r.params["backbone"])))
    assert any(not np.array_equal(np.asarray(a), np.asarray(b))
               for a, b in zip(jax.tree.leaves(runner_ref.params["head"]), jax.tree.leaves(r.params["head"])))


def test_subgoal_env_novelty_bonus_counts_cells_per_episode(sp, jit_reset, params):
    """``novelty_coef`` (not in the paper, off by default): novelty_coef / sqrt(visits of the agent's cell this
    episode); standing still earns 0.5, 0.5/sqrt(2), 0.5/sqrt(3); the count restarts with the next episode;
    the default env has no visit counts and gives Eq. 13's reward alone."""
    from envs import actions as A
    from moec_jax.rl.subgoal_env import SubgoalEnv
    state = jit_reset(jax.random.PRNGKey(0), params)[0]
    states = jax.tree.map(lambda x: jnp.stack([x]), state)
    p1 = jax.tree.map(lambda x: jnp.stack([x]), params)
    row = tasks.subgoal_row("mine", "diamond", 1)  # not reachable in three steps: the reward is the bonus alone
    noop = jnp.full((1,), A.NOOP, jnp.int32)
    env = SubgoalEnv(1, sp, reset_to="initial", episode_steps=3, novelty_coef=0.5)
    carry, _ = env.init(jax.random.PRNGKey(1), p1, row, initial_states=states)
    step = jax.jit(env.step)
    rewards = []
    for t in range(4):
        carry, _, out = step(jax.random.PRNGKey(2 + t), carry, noop)
        rewards.append(float(out.reward[0]))
    np.testing.assert_allclose(rewards, [0.5, 0.5 / np.sqrt(2), 0.5 / np.sqrt(3), 0.5], rtol=1e-6)  # truncated at 3
    assert int(carry.visits.sum()) == 1  # the new episode's first step
    plain = SubgoalEnv(1, sp, reset_to="initial", episode_steps=3)
    c0, _ = plain.init(jax.random.PRNGKey(1), p1, row, initial_states=states)
    assert c0.visits is None and float(jax.jit(plain.step)(jax.random.PRNGKey(2), c0, noop)[2].reward[0]) == 0.0
    with pytest.raises(ValueError, match="novelty_coef"):
        SubgoalEnv(1, sp, novelty_coef=-1.0)
