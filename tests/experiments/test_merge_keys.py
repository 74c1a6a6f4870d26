"""experiments.analysis.merge_keys: Eq. 23's two tests per same-subgoal pair, by hand; checkpoint leaves read
without a template; bad run directories fail with the path named."""

import numpy as np
import pytest

from envs import content
from experiments.analysis import merge_keys
from moec_jax.infra.checkpoint import CheckpointError, restore_leaves, save_checkpoint


def _leaves():
    K, D = 4, 3
    z = np.array([[1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1]], np.float32)  # slot 2 at 45 deg to 0 and 1
    zbar = np.array([[1, 0.1, 0], [0.1, 1, 0], [1, 1, 0], [0, 0, 1]], np.float32)
    return {".valid": np.array([True, True, True, False]), ".g": np.array([5, 5, 7, 5], np.int32),
            ".z": z, ".z_mean": zbar * 2.0,  # z_bar is not normalised in memory; the cosine is
            ".z_count": np.array([3, 1, 1, 0], np.int32), ".stats.usage": np.array([2, 0, 0, 0], np.int32),
            ".stats.success_rate": np.array([0.70, 0.72, 0.5, 0.0], np.float32)}


def test_pairs_by_hand():
    pairs = merge_keys.pairs_of(_leaves(), delta_merge=0.15, gamma_merge=0.05)
    assert len(pairs) == 1  # slot 2 has another subgoal, slot 3 is free
    p = pairs[0]
    assert p["slots"] == [0, 1] and p["subgoal"] == content.TAG_NAMES[5]
    assert p["cos_key"] == 0.0
    want = (1 * 0.1 + 0.1 * 1) / (1 + 0.01)  # cos of (1, .1, 0) and (.1, 1, 0)
    assert p["cos_zbar"] == pytest.approx(want, abs=1e-4)
    assert p["close"] is True and p["reliable"] is True  # 0.198 > 0.15, |0.70 - 0.72| < 0.05
    assert p["z_count"] == [3, 1] and p["usage"] == [2, 0]
    strict = merge_keys.pairs_of(_leaves(), delta_merge=0.2, gamma_merge=0.01)[0]
    assert strict["close"] is False and strict["reliable"] is False


def test_restore_leaves_round_trip(tmp_path):
    tree = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": {"c": np.array([1, 2], np.int32)}}
    save_checkpoint(tmp_path / "ck", {"memory": tree})
    got = restore_leaves(tmp_path / "ck", "memory")
    assert sorted(got) == ["['a']", "['b']['c']"]
    np.testing.assert_array_equal(got["['a']"], tree["a"])
    np.testing.assert_array_equal(got["['b']['c']"], tree["b"]["c"])
    with pytest.raises(CheckpointError, match="has no tree 'mono'"):
        restore_leaves(tmp_path / "ck", "mono")


def test_cli_names_a_directory_that_is_not_a_run(tmp_path, capsys):
    assert merge_keys.main([str(tmp_path)]) == 2
    assert str(tmp_path) in capsys.readouterr().err


def test_cli_refuses_an_out_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "f"
    f.write_text("x")
    with pytest.raises(SystemExit) as e:
        merge_keys.main([str(tmp_path), "--out", str(f)])
    assert e.value.code == 2 and "is a file" in capsys.readouterr().err
