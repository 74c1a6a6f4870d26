"""Threefry-2x32 unrolled on the CPU: the same random bits, without a loop per random call.

JAX lowers its default PRNG's hash (``jax.extend.random.threefry2x32_p``) on the CPU as a ``fori_loop`` of five
iterations (four rounds each), to keep compile times short; on GPU and TPU it is unrolled.  Under XLA's CPU
runtime every such loop is a ``while`` thunk whose per-iteration dispatch costs far more than its few integer
ops, and every ``jax.random`` call site (``split``, ``fold_in``, ``uniform``, ``randint``, ``categorical``) is
one.  A VoxelCraft step has a few dozen: profiled on a 2-core AMD EPYC, the hash loops were about half of a
64-world PPO rollout's time (``docs/benchmarks.md``, "PPO at its own limit").

:func:`unroll_threefry_on_cpu` registers, for the CPU platform only, a lowering of the same primitive with
the rounds written out (Salmon et al. 2011's Threefry-2x32, 20 rounds, key injection every four, as JAX's own
unrolled lowering).  The bits are the same, so every key, draw, world and result is the same (tested against
JAX's lowering); only the compiled program differs.  It is explicit and global to the process, like an XLA
flag: entry points (``experiments.run``, the benchmarks) call it once before compiling; a library user calls it
or not.  Functions compiled before the call keep the loop.
"""
from __future__ import annotations

import numpy as np

_ROTATIONS = (np.array([13, 15, 26, 6], np.uint32), np.array([17, 29, 16, 24], np.uint32))
_state = {"registered": False}


def _rotl(v, d):
    d = np.uint32(d)
    return (v << d) | (v >> (np.uint32(32) - d))


def threefry2x32_unrolled(key1, key2, x1, x2):
    """Threefry-2x32 of the counters ``(x1, x2)`` under the key ``(key1, key2)``: uint32 arrays of one shape
    (keys broadcast), -> the two uint32 output words.  20 rounds, a key injection after every four."""
    ks = (key1, key2, key1 ^ key2 ^ np.uint32(0x1BD11BDA))
    x0, x1_ = x1 + ks[0], x2 + ks[1]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x0 = x0 + x1_
            x1_ = _rotl(x1_, r) ^ x0
        x0 = x0 + ks[(i + 1) % 3]
        x1_ = x1_ + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x0, x1_


def unroll_threefry_on_cpu() -> bool:
    """Lower ``threefry2x32_p`` unrolled on the CPU from now on (idempotent).  -> True if this call registered it."""
    if _state["registered"]:
        return False
    from jax.extend.random import threefry2x32_p
    from jax.interpreters import mlir
    mlir.register_lowering(threefry2x32_p, mlir.lower_fun(threefry2x32_unrolled, multiple_results=True),
                           platform="cpu")
    _state["registered"] = True
    return True


def is_unrolled() -> bool:
    return _state["registered"]
