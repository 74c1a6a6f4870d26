"""experiments.watch: a tiny base controller is rolled out and written as a non-empty GIF with one
overlay per frame; the shipped checkpoint loads as the base controller; bad paths fail before any
compile with a clear message."""
from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest
from PIL import Image

from experiments import watch
from moec_jax.nets.pretrained import DEFAULT_BACKBONE
from moec_jax.control import controller as C
from moec_jax.nets.networks import NetworkConfig, Policy
from tests.conftest import TINY


def test_watch_writes_a_gif_of_a_tiny_run_with_overlays(jit_reset, params, tmp_path):
    policy = Policy(NetworkConfig(torso=32, head_hidden=32), TINY)
    controller = watch.base_controller(policy, policy.init(jax.random.PRNGKey(0)))
    state = jit_reset(jax.random.PRNGKey(0), params)[0]
    out = tmp_path / "w.gif"
    summary = watch.watch(None, "wooden_pickaxe", out, steps=5, size=32, judge="none", initial_state=state,
                          controller=controller, log=lambda s: None)
    im = Image.open(out)
    assert out.stat().st_size > 0 and im.n_frames == summary["frames"] == summary["steps_shown"] == 5
    assert summary["acting_steps"] == {"base head": 5} and summary["plan"][0] == "mine logs x3"
    assert "empty memory" in summary["controller"]
    # The overlay: subgoal and who acts, per frame; outcomes from the records.
    rec = {"fp": np.zeros((3, 4, 4, 3), np.uint8), "td": np.zeros((3, 4, 4, 3), np.uint8),
           "expert": np.array([C.BASE, C.MACRO, 2]), "ptr": np.array([0, 1, 1]), "plan_len": np.array([2, 2, 2]),
           "row": np.array([[0, 1, 1], [3, 2, 1], [3, 2, 1]]), "measure": np.array([1, 0, 0]),
           "failed": np.array([False, False, True]), "psi": np.array([-1, -1, 0]), "live": np.array([True] * 3),
           "done": np.array([False, False, True]), "success": np.array([False, False, False]),
           "health": np.array([20.0, 20.0, 0.0]), "step": np.array([1, 2, 3]), "task": "x", "plan": [],
           "done_at": 2, "judge_calls": 1}
    mem = type("M", (), {"g": np.array([-1, -1, 5])})()
    lines, summ = watch.annotate(rec, mem)
    texts = [[t for t, _ in f] for f in lines]
    assert texts[0][2] == "acting: base head" and texts[1][2] == "acting: macro executor"
    assert texts[2][2].startswith("acting: expert #2") and texts[1][1].startswith("subgoal 2/2: craft")
    assert [o["outcome"] for o in summ["outcomes"]] == ["done", "failed", "died"]
    assert "planning error" in texts[2][-2] and texts[2][-1] == "died @3"


def test_watch_loads_the_shipped_checkpoint_as_the_base_controller():
    spec, cp, memory, what = watch.load_controller(DEFAULT_BACKBONE)
    assert "empty memory" in what and spec.encoder == "symbolic" and not np.asarray(memory.valid).any()
    shapes = jax.eval_shape(spec.net.init, jax.random.PRNGKey(0))
    assert jax.tree.structure(cp.base_head) == jax.tree.structure(shapes["head"])
    assert jax.tree.structure(memory.heads) == jax.tree.structure(shapes["head"])


def test_watch_cli_rejects_bad_paths_before_compiling(tmp_path, capsys):
    with pytest.raises(SystemExit):
        watch.main([str(tmp_path / "nope")])
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        watch.main([str(tmp_path)])
    assert "neither a checkpoint" in capsys.readouterr().err
    (tmp_path / "results.json").write_text("{}")
    assert watch.check_path(tmp_path) == "run"
    with pytest.raises(SystemExit):
        watch.main([str(tmp_path), "--task", "wooden_pickax"])
    assert "wooden_pickaxe" in capsys.readouterr().err
