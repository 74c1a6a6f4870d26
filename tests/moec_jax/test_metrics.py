"""MetricsLogger: JSONL rows and TensorBoard event files read back with their tags, steps and values; progress bars in logs."""
from __future__ import annotations

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

from moec_jax.infra import metrics


def test_logger_writes_jsonl_and_tensorboard_that_read_back(tmp_path):
    with metrics.MetricsLogger(tmp_path / "log") as ml:
        ml.scalars(0, {"loss": 1.5, "acc": np.float32(0.25)}, prefix="bc")
        ml.scalars(10, {"loss": jnp.float32(0.5), "acc": 0.75}, prefix="bc")
        ml.scalars(3, {"experts": jnp.int32(4), "bad": float("nan")}, prefix="memory/")
        ml.scalars(np.int64(4), {"sps": 123.0, "adapt/return": 1.0})
        assert ml.rows == 4
    rows = [json.loads(l) for l in (tmp_path / "log" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 10, 3, 4]
    assert all(isinstance(r["wall_time"], float) for r in rows)
    assert rows[2]["scalars"] == {"memory/experts": 4.0, "memory/bad": None}
    js = metrics.read_jsonl(tmp_path / "log")
    assert js["bc/loss"] == [(0, 1.5), (10, 0.5)] and js["adapt/return"] == [(4, 1.0)]
    tb = metrics.read_tensorboard(tmp_path / "log")
    assert set(tb) == {"bc/loss", "bc/acc", "memory/experts", "memory/bad", "sps", "adapt/return"}
    assert tb["bc/acc"] == [(0, 0.25), (10, 0.75)] and tb["sps"] == [(4, 123.0)]
    assert math.isnan(tb["memory/bad"][0][1])


def test_logger_validates_and_null_logger(tmp_path):
    with pytest.raises(ValueError, match="backends"):
        metrics.MetricsLogger(tmp_path, backends=("wandb",))
    ml = metrics.MetricsLogger(tmp_path / "j", backends=("jsonl",))
    with pytest.raises(ValueError, match="'x'.*shape"):
        ml.scalars(0, {"x": np.zeros(3)})
    with pytest.raises(ValueError, match="step"):
        ml.scalars(1.5, {"x": 1.0})
    metrics.log_ppo_row(ml, {"update": 7, "entropy": 2.0, "sps": 10.0, "compiled_in_chunk": True})
    ml.close()
    with pytest.raises(RuntimeError, match="closed"):
        ml.scalars(0, {"x": 1.0})
    assert metrics.read_jsonl(tmp_path / "j") == {"ppo/entropy": [(7, 2.0)], "ppo/sps": [(7, 10.0)]}
    assert not list((tmp_path / "j").glob("events.*"))
    with metrics.open_logger(None) as nl:
        assert nl.scalars(0, {"x": 1.0}) == {}


def test_nested_progress_bars_write_no_cursor_escapes_to_a_log():
    """In a non-terminal (a log file, CI) nested bars must not move the cursor (ESC [ A), which
    would garble the log; every bar still ends at its total."""
    import io as _io
    from moec_jax.infra.io import Progress
    log = _io.StringIO()
    with Progress(2, "outer", stream=log) as outer:
        for _ in range(2):
            with Progress(3, "inner", stream=log) as inner:
                inner.update(5)  # clipped at the total
            outer.update(1)
    text = log.getvalue()
    assert "\x1b[" not in text
    assert "outer: 100%" in text and text.count("inner: 100%") == 2
