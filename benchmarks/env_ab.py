"""The world step at two commits, side by side in one process: same worlds, same actions, equal outputs?

    python -m benchmarks.env_ab --ref ab5153a [--ref2 HEAD] [--worlds 64] [--steps 128] [--repeats 30] [--out F]

``--ref`` (and optionally ``--ref2``; default: the working tree) names git commits of this repository; each one's
``envs/`` is copied out of git into a temporary package (``envs_r0``, ``envs_r1``: its own modules, its own
``from envs ...`` imports rewritten), so both versions live in one process.  Each is compiled as one jitted scan
of ``--steps`` steps of ``--worlds`` vmapped worlds (oak-log tasks in plains and forest, as
``benchmarks.ppo_throughput``'s worlds) under the same fixed stream of actions (motor, place, equip and a few
craft actions); the calls alternate (``common.timed_side_by_side``) and ``ratio`` is the median of the
per-round time ratios (new over ref), which a drifting machine moves less than either time.  ``equal`` says
whether the two versions' final states and every step's time step are equal leaf for leaf (a change meant to
be exact must print ``true``).  Needs git and this repository's history.
"""
from __future__ import annotations

import argparse
import hashlib
import importlib
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import emit, machine_info, timed_side_by_side
from moec_jax.infra import prng

ROOT = Path(__file__).resolve().parents[1]


def _git(*args) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout


def load_envs(ref: str | None, tag: str):
    """(env, tasks, types) modules of ``envs/`` at git ``ref`` (None: the installed working tree)."""
    if ref is None:
        return [importlib.import_module(f"envs.{m}") for m in ("env", "tasks", "types")]
    d = Path(tempfile.mkdtemp(prefix=f"env_ab_{tag}_"))
    pkg = d / f"envs_{tag}"
    pkg.mkdir()
    for f in _git("ls-tree", "--name-only", ref, "envs/").split():
        if f.endswith(".py"):
            src = _git("show", f"{ref}:{f}")
            src = src.replace("from envs", f"from envs_{tag}").replace("import envs", f"import envs_{tag}")
            (pkg / os.path.basename(f)).write_text(src)
    os.symlink(ROOT / "envs" / "data", pkg / "data")  # the game data (not compared)
    sys.path.insert(0, str(d))
    return [importlib.import_module(f"envs_{tag}.{m}") for m in ("env", "tasks", "types")]


def actions(key, steps: int, n: int, num_actions: int, place_start: int, craft_start: int):
    """``[steps, n]`` i32: mostly motor actions, some place / equip, a few crafts (the same for both versions)."""
    k1, k2, k3 = jax.random.split(key, 3)
    motor = jax.random.randint(k1, (steps, n), 0, place_start)
    other = jax.random.randint(k2, (steps, n), place_start, num_actions)
    return jnp.where(jax.random.uniform(k3, (steps, n)) < 0.85, motor, other).astype(jnp.int32)


def build(mods, worlds: int, steps: int):
    """(compiled scan, its argument) of one version."""
    env, tasks, types = mods
    sp = types.StaticEnvParams()
    params = tasks.stack_params([tasks.task_params("oak_log", biome=("plains", "forest")[i % 2]) for i in range(worlds)])
    state, _ = jax.jit(jax.vmap(lambda k, p: env.reset(k, p, sp)))(jax.random.split(jax.random.PRNGKey(0), worlds), params)
    from envs import actions as A  # the action layout is part of the API both versions share
    acts = actions(jax.random.PRNGKey(3), steps, worlds, A.NUM_ACTIONS, A.PLACE_START, A.CRAFT_START)

    def run(state):
        def body(s, xa):
            k, a = xa
            s2, ts = jax.vmap(lambda k, s, a, p: env.step(k, s, a, p, sp))(jax.random.split(k, worlds), s, a, params)
            return s2, ts
        return jax.lax.scan(body, state, (jax.random.split(jax.random.PRNGKey(1), steps), acts))

    return jax.jit(run).lower(state).compile(), state


def digest(tree) -> str:
    return hashlib.sha1(b"".join(np.asarray(x).tobytes() for x in jax.tree.leaves(tree))).hexdigest()[:16]


def main(argv=None):
    prng.unroll_threefry_on_cpu()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ref", required=True, help="git commit of the reference envs/")
    ap.add_argument("--ref2", default=None, help="git commit of the new envs/ (default: the working tree)")
    ap.add_argument("--worlds", type=int, default=64)
    ap.add_argument("--steps", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--out", default=None, help="append the row as a JSON line here")
    a = ap.parse_args(argv)
    if min(a.worlds, a.steps, a.repeats) < 1:
        ap.error("--worlds, --steps and --repeats must be >= 1")
    for r in (a.ref, a.ref2):
        if r is not None and subprocess.run(["git", "rev-parse", "--verify", "--quiet", f"{r}^{{commit}}"], cwd=ROOT,
                                            capture_output=True).returncode != 0:
            ap.error(f"--ref {r!r} is not a commit of {ROOT}")
    if a.out:
        from moec_jax.infra import checks
        try:
            checks.writable_file(a.out, "--out")  # before any compile
        except ValueError as e:
            ap.error(str(e))
    names = {"ref": a.ref, "new": a.ref2 or "working tree"}
    built = {"ref": build(load_envs(a.ref, "r0"), a.worlds, a.steps),
             "new": build(load_envs(a.ref2, "r1"), a.worlds, a.steps)}
    res = timed_side_by_side({k: (f, (s,)) for k, (f, s) in built.items()}, a.repeats)
    ratios = [n / r for r, n in zip(res["ref"][1], res["new"][1])]
    row = {"ref": names["ref"], "new": names["new"],
           "ref_commit": _git("rev-parse", a.ref).strip(),
           "new_commit": _git("rev-parse", a.ref2).strip() if a.ref2 else _git("rev-parse", "HEAD").strip() + "+tree",
           "worlds": a.worlds, "steps": a.steps, "repeats": a.repeats,
           "ref_ms": float(np.median(res["ref"][1])) * 1e3, "new_ms": float(np.median(res["new"][1])) * 1e3,
           "ratio": float(np.median(ratios)), "ratio_rounds": [round(x, 3) for x in ratios],
           "equal": digest(res["ref"][2]) == digest(res["new"][2]),
           "digests": {k: digest(v[2]) for k, v in res.items()}, "machine": machine_info()}
    emit(row, a.out)


if __name__ == "__main__":
    main()
