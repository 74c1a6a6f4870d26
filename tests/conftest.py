"""Shared fixtures: a tiny world and its compiled reset/step, compiled once per session."""
from __future__ import annotations

import os

# Most of this suite's time is XLA compiling small programs on 2 cores.  LLVM's -O0 backend compiles them
# faster and the tiny worlds still run quickly unoptimised (the README's test section: 742 s vs 1,086 s for the
# suite on the 2-core CI machine).  Tests only, set before JAX starts its backend (and inherited by the CLI subprocesses);
# the library, runs and benchmarks keep XLA's defaults.  MOEC_TEST_XLA_OPT=1 keeps the default level.
if os.environ.get("MOEC_TEST_XLA_OPT") != "1" and "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import jax  # noqa: E402
import jax.numpy as jnp
import numpy as np
import pytest

from envs import content, env as env_lib, tasks
from envs.types import EnvParams, StaticEnvParams

TINY = StaticEnvParams(size=12, height=24, sea_level=12, obs_radius=3, obs_half_height=3, mob_capacity=4, reach=2)


@pytest.fixture(scope="session")
def sp():
    return TINY


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory, sp):
    """A freshly initialised tiny base controller and encoder, saved like the shipped ones (the run tests)."""
    from moec_jax.nets import encoder as enc_lib, pretrained
    from moec_jax.nets.networks import Policy
    d = tmp_path_factory.mktemp("ckpt")
    policy = Policy(sp=sp)
    params = policy.init(jax.random.PRNGKey(0))
    pretrained.save_pretrained(d / "backbone", params, policy, {"note": "test"}, {"note": "random init"})
    ecfg = enc_lib.EncoderConfig()
    enc = {"clip": enc_lib.init_clip_model(jax.random.PRNGKey(1), ecfg),
           "symbolic": enc_lib.init_symbolic(jax.random.PRNGKey(2), ecfg.embed_dim)}
    pretrained.save_encoder(d / "encoder", enc, ecfg)
    return d


@pytest.fixture(scope="session")
def params():
    return tasks.task_params("wooden_pickaxe").replace(hostile_spawn_rate=jnp.float32(0.0))


@pytest.fixture(scope="session")
def jit_reset(sp):
    return jax.jit(lambda k, p: env_lib.reset(k, p, sp))


@pytest.fixture(scope="session")
def jit_step(sp):
    return jax.jit(lambda k, s, a, p: env_lib.step(k, s, a, p, sp))


@pytest.fixture(scope="session")
def jit_rollout(sp):
    """(key, state, actions[T], params) -> stacked states over T steps (one jitted scan)."""
    def rollout(key, state, acts, p):
        def body(s, xs):
            k, a = xs
            s, ts = env_lib.step(k, s, a, p, sp)
            return s, (s, ts)
        return jax.lax.scan(body, state, (jax.random.split(key, acts.shape[0]), acts))[1]
    return jax.jit(rollout)


B = content.BLOCK


def flat_state(state, sp, ground: int = 6, top: str = "grass_block", fill: str = "dirt"):
    """Replace a world with a flat one: bedrock, stone up to ground-3, ``fill``, ``top``.

    The agent stands at the centre on top of the ground facing +x, level; no mobs.
    """
    X, Y, Z = sp.shape
    wy = np.arange(Y)[None, :, None] - sp.pad_y
    blocks = np.where(wy < ground - 3, B["stone"], np.where(wy < ground - 1, B[fill], np.where(wy < ground, B[top], B["air"])))
    blocks = np.where(wy < 0, B["bedrock"], blocks) * np.ones((X, 1, Z), int)
    blocks[:, :, : sp.pad] = B["border"]
    blocks[:, :, sp.pad + sp.size:] = B["border"]
    blocks[: sp.pad] = B["border"]
    blocks[sp.pad + sp.size:] = B["border"]
    blocks = jnp.asarray(blocks, jnp.uint8)
    c = sp.pad + sp.size // 2
    from envs import worldgen
    return state.replace(
        blocks=blocks, heightmap=worldgen.column_heights(blocks),
        pos=jnp.array([c, ground + sp.pad_y, c], jnp.int32), yaw=jnp.int32(0), pitch=jnp.int32(1),
        mobs=state.mobs.replace(kind=jnp.zeros_like(state.mobs.kind)),
        inventory=jnp.zeros_like(state.inventory), mine_target=jnp.full((3,), -1, jnp.int32),
        mine_hits=jnp.int32(0),
    )


def give(state, **items):
    inv = state.inventory
    for n, c in items.items():
        inv = inv.at[content.ITEM[n]].set(c)
    return state.replace(inventory=inv)


def set_block(state, cell, name):
    x, y, z = (int(v) for v in cell)
    return state.replace(blocks=state.blocks.at[x, y, z].set(B[name]))


def count_blocks(state, name):
    return int((np.asarray(state.blocks) == B[name]).sum())
