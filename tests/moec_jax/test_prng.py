"""moec_jax.infra.prng: the unrolled Threefry lowering draws the same bits as JAX's rolled one, without the loop.

The registration is global to a process and cannot be undone, so the comparison runs in a subprocess: draws
and a world reset and step compiled first with JAX's lowering, then again after ``unroll_threefry_on_cpu``."""
from __future__ import annotations

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np
    from envs import env as env_lib, tasks
    from envs.types import StaticEnvParams
    from moec_jax.infra import prng
    sp = StaticEnvParams(size=12, height=24, sea_level=12, obs_radius=3, obs_half_height=3, mob_capacity=4, reach=2)
    params = tasks.task_params("wooden_pickaxe")

    def work(k):
        a, b = jax.random.split(k)
        s, ts = env_lib.reset(a, params, sp)
        s2, ts2 = env_lib.step(b, s, jnp.int32(3), params, sp)
        return (jax.random.uniform(a, (1001,)), jax.random.randint(b, (7, 3), 0, 100), jax.random.split(k, 5),
                jax.random.fold_in(k, 3), jax.random.categorical(a, jnp.zeros((4, 9))),
                jax.vmap(lambda kk: jax.random.normal(kk, (3,)))(jax.random.split(b, 64)), s2, ts2.observation)

    def draws(k):  # random calls alone: JAX lowers each hash as a loop on the CPU
        return jax.random.uniform(k, (9,)), jax.random.split(k, 3)

    keys = [jax.random.PRNGKey(s) for s in (0, 1, 12345, 2**31 - 1)]
    ref = [jax.jit(work)(k) for k in keys]
    assert "while" in jax.jit(draws).lower(keys[0]).as_text()
    assert prng.unroll_threefry_on_cpu() and not prng.unroll_threefry_on_cpu() and prng.is_unrolled()
    assert "while" not in jax.jit(lambda k: draws(k)).lower(keys[0]).as_text()
    again = jax.jit(lambda k: work(k))  # a new function: lowered with the unrolled rule
    for r, k in zip(ref, keys):
        n = again(k)
        assert jax.tree.all(jax.tree.map(lambda x, y: bool(np.array_equal(np.asarray(x), np.asarray(y))), r, n))
    print("ok")
""")


def test_unrolled_threefry_draws_the_same_bits_and_worlds():
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().endswith("ok")
