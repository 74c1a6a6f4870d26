"""orbax checkpoints: round trip of params + optimiser state + run state, mismatch and corrupt errors, atomicity."""
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from moec_jax.infra import checkpoint as ck
from moec_jax.nets.networks import NetworkConfig, Policy
from tests.conftest import TINY

NET = NetworkConfig(torso=32, head_hidden=32)


@pytest.fixture(scope="module")
def state():
    params = Policy(NET, TINY).init(jax.random.PRNGKey(0))
    opt = optax.chain(optax.clip_by_global_norm(0.5), optax.adam(1e-3))
    opt_state = opt.init(params)
    grads = jax.tree.map(jnp.ones_like, params)
    _, opt_state = opt.update(grads, opt_state, params)  # non-trivial moments and count
    return params, opt_state


def same(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.array_equal(np.asarray(x), np.asarray(y)) and np.asarray(x).dtype == np.asarray(y).dtype for x, y in zip(la, lb))


def test_round_trip_params_opt_state_and_run_state(tmp_path, state):
    params, opt_state = state
    path = ck.save_checkpoint(tmp_path / "ck", {"params": params, "opt_state": opt_state},
                              run_state={"update": 7, "env_steps": 1234}, config={"lr": 1e-3, "mode": "full"})
    trees, manifest = ck.restore_checkpoint(path, {"params": params, "opt_state": opt_state})
    assert same(trees["params"], params) and same(trees["opt_state"], opt_state)
    assert type(trees["opt_state"][1][0]) is type(opt_state[1][0])  # optax NamedTuples come back
    assert manifest["run_state"] == {"update": 7, "env_steps": 1234} and manifest["config"]["mode"] == "full"
    # abstract templates work, and a subset of trees can be read
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params)
    assert same(ck.restore_checkpoint(path, {"params": abstract})[0]["params"], params)
    # overwrite replaces atomically, leaving no temporary directories
    ck.save_checkpoint(path, {"params": params}, run_state={"update": 8})
    assert ck.load_manifest(path)["run_state"]["update"] == 8 and "opt_state" not in ck.load_manifest(path)["trees"]
    assert sorted(os.listdir(tmp_path)) == ["ck"]


def test_mismatched_structure_or_shape_names_path_and_difference(tmp_path, state):
    params, _ = state
    path = ck.save_checkpoint(tmp_path / "ck", {"params": params})
    wider = Policy(NetworkConfig(torso=32, head_hidden=48), TINY).init(jax.random.PRNGKey(0))
    with pytest.raises(ck.CheckpointError, match=r"ck.*\['head'\]\['pi_hidden'\]\['kernel'\]: saved shape \(32, 32\) != expected \(32, 48\)"):
        ck.restore_checkpoint(path, {"params": wider})
    fewer = {"backbone": params["backbone"], "head": {k: v for k, v in params["head"].items() if k != "v_out"}}
    with pytest.raises(ck.CheckpointError, match=r"saved but not expected.*v_out"):
        ck.restore_checkpoint(path, {"params": fewer})
    f64 = jax.tree.map(lambda x: np.asarray(x, np.float64), params)
    with pytest.raises(ck.CheckpointError, match="dtype float32 != expected float64"):
        ck.restore_checkpoint(path, {"params": f64})
    with pytest.raises(ck.CheckpointError, match="has no tree 'opt_state'"):
        ck.restore_checkpoint(path, {"opt_state": params})


def test_missing_or_corrupt_checkpoint_fails_naming_path(tmp_path, state):
    params, _ = state
    with pytest.raises(ck.CheckpointError, match="does not exist"):
        ck.restore_checkpoint(tmp_path / "nope", {"params": params})
    path = ck.save_checkpoint(tmp_path / "ck", {"params": params})
    (path / "manifest.json").write_text("{not json")
    with pytest.raises(ck.CheckpointError, match=r"ck.*unreadable"):
        ck.load_manifest(path)
    path = ck.save_checkpoint(tmp_path / "ck2", {"params": params})
    for root, _, files in os.walk(path / "params"):
        for f in files:
            if "manifest" in f or f.startswith("d") or root.endswith("d"):
                os.remove(os.path.join(root, f))
    import shutil
    shutil.rmtree(path / "params" / "d", ignore_errors=True)
    with pytest.raises(ck.CheckpointError, match=r"ck2.*could not be read|ck2.*corrupt"):
        ck.restore_checkpoint(path, {"params": params})


def test_failed_write_leaves_no_checkpoint(tmp_path, state, monkeypatch):
    params, _ = state
    good = ck.save_checkpoint(tmp_path / "ck", {"params": params}, run_state={"v": 1})

    def boom(self, *a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(ck.ocp.StandardCheckpointer, "save", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        ck.save_checkpoint(good, {"params": params}, run_state={"v": 2})
    with pytest.raises(RuntimeError):
        ck.save_checkpoint(tmp_path / "new", {"params": params})
    assert sorted(os.listdir(tmp_path)) == ["ck"]  # the old one intact, no partial new one
    assert ck.load_manifest(good)["run_state"] == {"v": 1}


def test_a_corrupt_read_ends_with_our_message_not_orbax_noise(tmp_path):
    """After a failed orbax read, tensorstore's callbacks for the closed event loop used to print
    "Event loop is closed" tracebacks at exit, after our error.  The noise was intermittent, so three
    fresh interpreters each read a checkpoint whose OCDBT manifest is garbage."""
    import shutil
    import subprocess
    import sys
    from moec_jax.nets.pretrained import DEFAULT_BACKBONE
    bad = tmp_path / "bad"
    shutil.copytree(DEFAULT_BACKBONE, bad)
    (bad / "params" / "manifest.ocdbt").write_bytes(os.urandom(50))
    code = ("import sys\nfrom moec_jax.nets.pretrained import load_pretrained\ntry:\n    load_pretrained(sys.argv[1])\n"
            "except Exception as e:\n    print('ERROR', type(e).__name__, file=sys.stderr, flush=True)\n    sys.exit(2)\n")
    for _ in range(3):
        p = subprocess.run([sys.executable, "-c", code, str(bad)], capture_output=True, text=True, timeout=120)
        assert p.returncode == 2 and p.stderr.strip().splitlines()[-1] == "ERROR CheckpointError", p.stderr[-800:]
        assert "Event loop is closed" not in p.stderr
