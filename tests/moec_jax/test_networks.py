"""Backbone, Eq. 11 head, masked logits, stacked / per-world heads, parameter report."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import tasks
from moec_jax.nets.networks import MASKED_LOGIT, NetworkConfig, Policy, param_report, stack_heads
from moec_jax.core.routing import gather_heads
from tests.conftest import TINY

B = 5


@pytest.fixture(scope="module")
def pol_params():
    pol = Policy(sp=TINY)
    return pol, pol.init(jax.random.PRNGKey(0))


def random_obs(pol, key):
    obs = pol.dummy_obs((B,))
    k1, k2, k3 = jax.random.split(key, 3)
    return obs.replace(blocks=jax.random.randint(k1, obs.blocks.shape, 0, 30).astype(jnp.uint8),
                       inventory=jax.random.randint(k2, obs.inventory.shape, 0, 5),
                       action_mask=jax.random.uniform(k3, obs.action_mask.shape) < 0.5)


def test_shapes_and_masked_logits(pol_params):
    pol, params = pol_params
    obs = random_obs(pol, jax.random.PRNGKey(1))
    g = jnp.broadcast_to(jnp.asarray(tasks.SUBGOALS["dirt"]), (B, 3))
    logits, value = jax.jit(pol.apply)(params, obs, g)
    assert logits.shape == (B, pol.cfg.num_actions) and value.shape == (B,)
    assert logits.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(value)))
    np.testing.assert_array_equal(np.asarray(logits) == MASKED_LOGIT, ~np.asarray(obs.action_mask))
    p = jax.nn.softmax(logits)
    assert float(jnp.max(jnp.where(obs.action_mask, 0.0, p))) == 0.0
    # unbatched input works too
    l1, v1 = pol.apply(params, jax.tree.map(lambda x: x[0], obs), g[0])
    np.testing.assert_allclose(l1, logits[0], rtol=1e-5, atol=1e-5)


def test_subgoal_conditions_the_head_through_eq11(pol_params):
    pol, params = pol_params
    obs = random_obs(pol, jax.random.PRNGKey(2))
    z_o, z_g = pol.features(params["backbone"], obs, jnp.broadcast_to(jnp.asarray(tasks.SUBGOALS["dirt"]), (B, 3)))
    _, z_g2 = pol.features(params["backbone"], obs, jnp.broadcast_to(jnp.asarray(tasks.SUBGOALS["log"]), (B, 3)))
    assert z_o.shape == (B, pol.cfg.torso) and z_g.shape == (B, pol.cfg.goal_dim)
    assert not np.allclose(z_g, z_g2)
    # s_t = z_o + W z_g + b: with W = 0 the subgoal cannot change the output
    head = jax.tree.map(lambda x: x, params["head"])
    head["goal_proj"] = {"kernel": jnp.zeros_like(head["goal_proj"]["kernel"]), "bias": head["goal_proj"]["bias"]}
    a = pol.apply_head(head, z_o, z_g, obs.action_mask)
    b = pol.apply_head(head, z_o, z_g2, obs.action_mask)
    np.testing.assert_allclose(a[0], b[0]) and np.testing.assert_allclose(a[1], b[1])


def test_per_world_heads_match_single_head_application(pol_params):
    pol, params = pol_params
    K = 3
    heads = stack_heads([pol.init_head(jax.random.PRNGKey(10 + k)) for k in range(K)])
    assert jax.tree.structure(jax.tree.map(lambda x: x[0], heads)) == jax.tree.structure(params["head"])
    idx = jnp.array([2, 0, 1, 2, 0])
    obs = random_obs(pol, jax.random.PRNGKey(3))
    g = jnp.broadcast_to(jnp.asarray(tasks.SUBGOALS["seeds"]), (B, 3))
    logits, value = pol.apply_heads_per_world(params["backbone"], gather_heads(heads, idx), obs, g)
    for b in range(B):
        hb = jax.tree.map(lambda x: x[int(idx[b])], heads)
        lb, vb = pol.apply({"backbone": params["backbone"], "head": hb}, jax.tree.map(lambda x: x[b], obs), g[b])
        np.testing.assert_allclose(logits[b], lb, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(value[b], vb, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("tile", [1, 2, 8])
def test_routed_heads_equal_the_per_world_gather(pol_params, tile):
    """apply_routed (dense base head + grouped memory heads) == gathering every world's head."""
    pol, params = pol_params
    K, n = 4, 11
    heads = stack_heads([pol.init_head(jax.random.PRNGKey(20 + k)) for k in range(K)])
    idx = jnp.array([2, -1, 0, 2, 2, -1, 3, 2, 0, -1, 2])  # -1: the base head; slot 1 unused
    obs = pol.dummy_obs((n,))
    k1, k2 = jax.random.split(jax.random.PRNGKey(5))
    obs = obs.replace(blocks=jax.random.randint(k1, obs.blocks.shape, 0, 30).astype(jnp.uint8),
                      action_mask=jax.random.uniform(k2, obs.action_mask.shape) < 0.7)
    g = jnp.broadcast_to(jnp.asarray(tasks.SUBGOALS["log"]), (n, 3))
    run = jax.jit(lambda i: pol.apply_routed(params["backbone"], heads, params["head"], i, obs, g, tile))
    logits, value = run(idx)
    gathered = jax.tree.map(lambda h, b: jnp.where(
        (idx < 0).reshape((n,) + (1,) * (h.ndim - 1)), b[None], h[jnp.maximum(idx, 0)]), heads, params["head"])
    ref_l, ref_v = pol.apply_heads_per_world(params["backbone"], gathered, obs, g)
    np.testing.assert_allclose(logits, ref_l, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(value, ref_v, rtol=1e-5, atol=1e-5)
    # all on the base head: the grouped loop runs zero tiles
    l0, _ = run(jnp.full((n,), -1))
    np.testing.assert_allclose(l0, pol.apply(params, obs, g)[0], rtol=1e-5, atol=1e-5)


def test_param_report_counts_and_bytes(pol_params):
    pol, params = pol_params
    rep = param_report(params)
    n_head = sum(np.size(x) for x in jax.tree.leaves(params["head"]))
    assert rep["head"]["params"] == n_head and rep["head"]["bytes"] == 4 * n_head
    assert rep["total"]["params"] == rep["head"]["params"] + rep["backbone"]["params"]
    assert rep["head"]["mb"] < 1.0 < rep["paper_head_mb"]


def test_bad_network_config_names_field():
    with pytest.raises(ValueError, match="torso"):
        NetworkConfig(torso=0)
