"""``experiments.analysis.start_gain`` by hand."""
from __future__ import annotations

import json

import pytest

from experiments.analysis import start_gain


def _run(path, rows):
    path.mkdir()
    (path / "results.json").write_text(json.dumps({"summary": {"experts": rows}}))


def test_gains_by_target_per_run_and_pooled(tmp_path, capsys):
    h = lambda sg, b, a: {"subgoal": sg, "start_before": b, "start_after": a}  # noqa: E731
    _run(tmp_path / "a", [h("mine diamond x3", 0.1, 0.3), h("mine logs x4", 0.5, 0.5), {"subgoal": "mine redstone x1"}])
    _run(tmp_path / "b", [h("mine redstone x1", 0.2, 0.1), h("craft stick x1", 0.0, 0.5)])
    assert start_gain.main([str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    out = json.loads(capsys.readouterr().out)
    a = out["runs"][str(tmp_path / "a")]
    assert a["tagged_heads"] == 1 and a["tagged_gain_points"] == pytest.approx(20.0) and a["all_heads"] == 2
    pooled = out["pooled"]
    assert pooled["tagged_heads"] == 2 and pooled["tagged_gain_points"] == pytest.approx(5.0)
    assert pooled["all_heads"] == 4 and pooled["all_gain_points"] == pytest.approx(15.0)
    assert start_gain.gains([], ("diamond",))["tagged_gain_points"] is None
    with pytest.raises(SystemExit):
        start_gain.main([str(tmp_path / "missing")])
